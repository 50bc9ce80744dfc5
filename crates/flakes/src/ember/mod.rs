//! Embers beyond the paper (docs/physics.md, "Embers"): the life cycle (extinguish → ash, burning
//! shrink), gravity and flutter for ash, tumbling, wind and curl-noise turbulence, SDF collisions,
//! and emission control (mask, keyframed amount). Both methods share all of it:
//!
//! - **after every substep** of either method's own motion (the network's Δv or the physics
//!   integrator), [`collide::Collider::resolve`] keeps flakes outside obstacles;
//! - **after the frame's motion**, [`end_frame`] applies the explicit terms — life-cycle
//!   transitions, shrink, wind/turbulence/gravity/flutter as accelerations through the flake's drag,
//!   tumbling — in one pass over the flakes;
//! - **at birth**, [`emission`] scales the birth chance / kept fraction and [`orient_births`] gives
//!   tumbling flakes a random orientation.
//!
//! The method's own Δv never sees these terms, so the velocity-modifier dataset (recorded from the
//! physics integrator) stays the paper's. [`EmberParams::default`] is the paper (every term off,
//! no optional flake columns); [`EmberParams::ember`] the `ember` preset of the CLI.

pub mod collide;
pub mod emission;
pub mod grid;
pub mod tumble;
pub mod turbulence;

use crate::advect::MotionParams;
use collide::CollisionParams;
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::{state, Flakes};
use fireflakes_base::math::{cross, dot, norm};
use fireflakes_base::rng::{Counter, Stream};
use grid::WorldGrid;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use turbulence::Turbulence;

/// What happens to a flake that goes out (`--ash`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum AshMode {
    /// It stays as ash: no glow, falls under gravity and drag.
    #[default]
    Keep,
    /// It is removed when it goes out.
    Kill,
}

fireflakes_base::choices!(AshMode { Keep = "keep": "the flake stays as ash that falls under gravity and drag", Kill = "kill": "the flake is removed when it goes out" });

/// The ember parameters of a run (method-independent; part of [`crate::pipeline::Params`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EmberParams {
    /// A burning flake whose temperature falls below this goes out (−∞: never, the paper).
    pub extinguish_temperature: f32,
    pub ash: AshMode,
    /// Burning flakes shrink: `pscale ← pscale·e^{−burn_rate·Δτ}` (1/s).
    pub burn_rate: f32,
    /// Gravity on ash, world units/s² along −up (burning flakes: the buoyancy term is the net force).
    pub gravity: f32,
    /// Flutter of ash plates, 1/world units: normal drag `C·|v_r|` of the card and the torque that
    /// turns it broadside (`C²`, needs tumbling); 0: none.
    pub flutter: f32,
    /// Track `orient` and `w` and tumble the flakes with the fire's vorticity.
    pub tumble: bool,
    /// Rate (1/s) at which the angular velocity relaxes towards half the local vorticity.
    pub spin_damping: f32,
    /// Wind, world units/s, added to the air velocity the flakes' drag pulls them towards.
    pub wind: [f32; 3],
    /// RMS speed of the curl-noise turbulence added to the air velocity, world units/s (0: off).
    pub turbulence: f32,
    /// Spatial frequency of the turbulence, 1/world units.
    pub turbulence_frequency: f32,
    /// Response at collision surfaces (used when the run has a collision SDF).
    pub collision: CollisionParams,
}

impl Default for EmberParams {
    /// The paper: every ember term off.
    fn default() -> Self {
        EmberParams {
            extinguish_temperature: f32::NEG_INFINITY,
            ash: AshMode::Keep,
            burn_rate: 0.0,
            gravity: 9.81,
            flutter: 0.0,
            tumble: false,
            spin_damping: 2.0,
            wind: [0.0; 3],
            turbulence: 0.0,
            turbulence_frequency: 2.0,
            collision: CollisionParams::default(),
        }
    }
}

impl EmberParams {
    /// The paper's behaviour (same as `default()`).
    pub fn paper() -> Self {
        Self::default()
    }

    /// The `ember` preset: flakes go out below 0.2, ash falls (Earth's gravity, world units taken
    /// as metres) and flutters, burning flakes shrink at 0.15/s, everything tumbles.
    pub fn ember() -> Self {
        EmberParams {
            extinguish_temperature: 0.2,
            burn_rate: 0.15,
            flutter: 2.0,
            tumble: true,
            ..Self::default()
        }
    }

    /// Whether these are the paper's (every term off): `*self == EmberParams::paper()`.
    pub fn is_paper(&self) -> bool {
        *self == Self::paper()
    }

    /// Whether the run tracks the `state` column.
    pub fn needs_state(&self, collisions: bool) -> bool {
        self.extinguish_temperature.is_finite() || collisions
    }

    /// Whether anything happens after the frame's motion.
    /// Check the values (errors name the field).
    pub fn validate(&self) -> Result<()> {
        if self.extinguish_temperature.is_nan() {
            return Err(Error::param(
                "extinguish_temperature",
                "must be a number (-inf: never)",
            ));
        }
        for (field, v) in [
            ("burn_rate", self.burn_rate),
            ("flutter", self.flutter),
            ("spin_damping", self.spin_damping),
            ("turbulence", self.turbulence),
            ("friction", self.collision.friction),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(Error::param(
                    field,
                    format!("must be finite and ≥ 0, got {v}"),
                ));
            }
        }
        if !self.gravity.is_finite() {
            return Err(Error::param("gravity", "must be finite"));
        }
        if self.wind.iter().any(|w| !w.is_finite()) {
            return Err(Error::param("wind", "must be finite"));
        }
        let f = self.turbulence_frequency;
        if !(f > 0.0 && f.is_finite()) {
            return Err(Error::param(
                "turbulence_frequency",
                format!("must be > 0, got {f}"),
            ));
        }
        let e = self.collision.bounce;
        if !(0.0..=1.0).contains(&e) {
            return Err(Error::param(
                "bounce",
                format!("must be in [0, 1], got {e}"),
            ));
        }
        Ok(())
    }
}

/// Per-frame data of the ember terms that comes from files (the session reads them), and where
/// the step's compaction takes a buffer for a snapshot of the frame's flakes.
#[derive(Clone, Copy, Debug)]
pub struct FrameInputs<'a> {
    /// The frame's keyed amount `a(f)` (1 when not keyed).
    pub amount: f32,
    /// Emission mask in [0, 1].
    pub mask: Option<&'a WorldGrid>,
    /// Collision SDF of this frame, and of the previous frame of a moving obstacle.
    pub collider: Option<&'a WorldGrid>,
    pub collider_prev: Option<&'a WorldGrid>,
    /// Asked once per step, just before the compaction, for a buffer that the compaction fills
    /// with the frame's final flakes in the same pass ([`Flakes::gather_order_copy`]); the copy
    /// is in [`crate::pipeline::State::snapshot`] after the step. `None`: no copy.
    pub snapshot: Option<&'a dyn SnapshotSource>,
}

/// A source of snapshot buffers for [`FrameInputs::snapshot`] (a cache writer's returned
/// buffers: the session waits there for its writer, as it would before copying).
pub trait SnapshotSource: Sync {
    /// A buffer to fill (any contents: its columns are reused), or `None` for no copy this frame.
    fn buffer(&self) -> Option<Flakes>;
}

impl std::fmt::Debug for dyn SnapshotSource + '_ {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SnapshotSource")
    }
}

impl Default for FrameInputs<'_> {
    fn default() -> Self {
        FrameInputs {
            amount: 1.0,
            mask: None,
            collider: None,
            collider_prev: None,
            snapshot: None,
        }
    }
}

/// A random uniform orientation for every flake of `flakes` from index `from` on, keyed by its id
/// (`Counter(seed, 0, id, Stream::Orient)`), with zero angular velocity.
pub fn orient_births(seed: u64, flakes: &mut Flakes, from: usize) {
    flakes.track_spin();
    let Flakes { id, spin, .. } = flakes;
    let s = spin.as_mut().expect("tracked above");
    for n in from..id.len() {
        let mut c = Counter::new(seed, 0, id[n] as u64, Stream::Orient);
        let q = tumble::uniform_rotation(c.uniform(), c.uniform(), c.uniform());
        s.qx[n] = q[0];
        s.qy[n] = q[1];
        s.qz[n] = q[2];
        s.qw[n] = q[3];
        s.wx[n] = 0.0;
        s.wy[n] = 0.0;
        s.wz[n] = 0.0;
    }
}

/// The explicit accelerations applied after every substep of either method (docs/physics.md,
/// "Wind and turbulence", "Ash"): the difference between the drag of the air (fire `u` + extra
/// `e` = wind + turbulence, held at its frame-start value over the frame's substeps) and the drag
/// of the fire alone that the method already applied, plus gravity on ash:
///
/// ```text
/// D(r) = (c_flow + c_drag·|r|)·r,   v_m = ½(v_before + v_after)
/// a = D(u + e − v_m) − D(u − v_m) + g_ash
/// Δv = a·(1 − e^{−k h})/k,  k = c_flow + c_drag·|u + e − v_m|,   p += w·h·Δv   (w: the method's position weight)
/// ```
///
/// A flake in uniform wind then settles at the wind speed to O(h²) (the method's drag and this
/// correction add up to the drag of the air); under gravity at the terminal velocity to O(h)
/// (0.5 % at 24 fps with 4 substeps, halving with h: the method's drag rate within the substep is
/// taken at the relaxed velocity).
#[derive(Clone, Copy, Debug)]
pub struct Forces {
    pub c_flow: f32,
    pub c_drag: f32,
    /// Gravity on ash (world units/s², along −up).
    pub gravity: [f32; 3],
    pub wind: [f32; 3],
    pub turbulence: Option<Turbulence>,
    /// Seconds since frame 0 at the start of the frame (turbulence time).
    pub time: f32,
}

impl Forces {
    /// The forces of a frame starting at `time`, or `None` when nothing would act (the advectors
    /// then skip the pass). `ash_possible`: the run tracks ember state.
    pub fn for_frame(
        e: &EmberParams,
        m: &MotionParams,
        seed: u64,
        time: f32,
        ash_possible: bool,
    ) -> Option<Forces> {
        let turbulence = (e.turbulence > 0.0)
            .then(|| Turbulence::new(seed, e.turbulence, e.turbulence_frequency));
        let gravity = if ash_possible {
            [0, 1, 2].map(|a| -e.gravity * m.up[a])
        } else {
            [0.0; 3]
        };
        let any = turbulence.is_some() || e.wind != [0.0; 3] || gravity != [0.0; 3];
        any.then_some(Forces {
            c_flow: m.c_flow,
            c_drag: m.c_drag,
            gravity,
            wind: e.wind,
            turbulence,
            time,
        })
    }

    /// Wind + turbulence at `p` (world units/s), once per flake and frame.
    #[inline]
    pub fn air_extra(&self, p: [f32; 3]) -> [f32; 3] {
        match &self.turbulence {
            None => self.wind,
            Some(t) => {
                let u = t.velocity(p, self.time);
                [0, 1, 2].map(|a| self.wind[a] + u[a])
            }
        }
    }

    /// One substep's kick (type docs) for a flake with state bits `st` in fire velocity `u`; `v0`
    /// is its velocity before the substep (the drag rate is taken at the substep's mean velocity,
    /// `½(v0 + v)`, which makes the fixed point second-order accurate in `h`). Stuck flakes are
    /// left alone.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub fn kick(
        &self,
        h: f32,
        w: f32,
        p: &mut [f32; 3],
        v: &mut [f32; 3],
        v0: [f32; 3],
        u: [f32; 3],
        extra: [f32; 3],
        st: u8,
    ) {
        if st & state::STUCK != 0 {
            return;
        }
        let ash = st & state::ASH != 0;
        let vm = [0, 1, 2].map(|a| 0.5 * (v0[a] + v[a]));
        // relative to the air (fire + extra) and to the fire alone
        let ra = [0, 1, 2].map(|a| u[a] + extra[a] - vm[a]);
        let rf = [0, 1, 2].map(|a| u[a] - vm[a]);
        let ka = self.c_flow + self.c_drag * norm(ra);
        let kf = self.c_flow + self.c_drag * norm(rf);
        let ph = phi(ka, h);
        for a in 0..3 {
            // the drag of the air minus the drag of the fire the method already applied
            let acc = ka * ra[a] - kf * rf[a] + if ash { self.gravity[a] } else { 0.0 };
            let dv = acc * ph;
            v[a] += dv;
            p[a] += w * h * dv;
        }
    }
}

/// The fire velocity at the voxel nearest to `p` (zero outside the frame's box).
#[inline]
pub fn fire_velocity(fire: &FireFrame, p: [f32; 3]) -> [f32; 3] {
    fire_at(fire, p, false).0
}

/// Everything [`end_frame`] looks at.
#[derive(Clone, Copy, Debug)]
pub struct FramePass<'a> {
    pub fire: &'a FireFrame,
    pub motion: &'a MotionParams,
    pub ember: &'a EmberParams,
    /// The frame's forces (the air velocity seen by flutter), if any.
    pub forces: Option<&'a Forces>,
    /// Seconds of the frame.
    pub dt: f32,
}

/// Flakes per work item of [`end_frame`].
const CHUNK: usize = 2048;

/// One chunk of the columns [`end_frame`] changes.
struct View<'a> {
    px: &'a [f32],
    py: &'a [f32],
    pz: &'a [f32],
    vx: &'a mut [f32],
    vy: &'a mut [f32],
    vz: &'a mut [f32],
    t: &'a [f32],
    pscale: &'a mut [f32],
    state: Option<&'a mut [u8]>,
    spin: Option<[&'a mut [f32]; 7]>,
}

fn views(f: &mut Flakes) -> Vec<View<'_>> {
    let Flakes {
        px,
        py,
        pz,
        vx,
        vy,
        vz,
        temperature,
        pscale,
        state,
        spin,
        ..
    } = f;
    let mut st = state.as_mut().map(|s| s.chunks_mut(CHUNK));
    let mut sp = spin.as_mut().map(|s| {
        [
            s.qx.chunks_mut(CHUNK),
            s.qy.chunks_mut(CHUNK),
            s.qz.chunks_mut(CHUNK),
            s.qw.chunks_mut(CHUNK),
            s.wx.chunks_mut(CHUNK),
            s.wy.chunks_mut(CHUNK),
            s.wz.chunks_mut(CHUNK),
        ]
    });
    let mut out = Vec::new();
    let cols = px
        .chunks(CHUNK)
        .zip(py.chunks(CHUNK))
        .zip(pz.chunks(CHUNK))
        .zip(vx.chunks_mut(CHUNK))
        .zip(vy.chunks_mut(CHUNK))
        .zip(vz.chunks_mut(CHUNK))
        .zip(temperature.chunks(CHUNK))
        .zip(pscale.chunks_mut(CHUNK));
    for (((((((px, py), pz), vx), vy), vz), t), pscale) in cols {
        let state = st.as_mut().and_then(|i| i.next());
        let spin = sp.as_mut().map(|its| {
            let mut k = its
                .iter_mut()
                .map(|i| i.next().expect("spin columns in step"));
            [(); 7].map(|_| k.next().expect("seven spin columns"))
        });
        out.push(View {
            px,
            py,
            pz,
            vx,
            vy,
            vz,
            t,
            pscale,
            state,
            spin,
        });
    }
    out
}

/// The fire velocity and vorticity at the voxel nearest to `p` (zero outside the frame's box).
#[inline]
fn fire_at(fire: &FireFrame, p: [f32; 3], want_curl: bool) -> ([f32; 3], [f32; 3]) {
    let q = fire.world_to_local(p);
    let d = fire.dims.as_array();
    let mut ijk = [0usize; 3];
    for a in 0..3 {
        let r = (q[a] + 0.5).floor();
        if !(r >= 0.0 && r < d[a] as f32) {
            return ([0.0; 3], [0.0; 3]);
        }
        ijk[a] = r as usize;
    }
    let n = fire.dims.idx(ijk[0], ijk[1], ijk[2]);
    let u = [fire.vel[0][n], fire.vel[1][n], fire.vel[2][n]];
    let w = if want_curl {
        fire.curl_at(ijk)
    } else {
        [0.0; 3]
    };
    (u, w)
}

/// `(1 − e^{−k h})/k` (→ h for k → 0).
#[inline]
pub fn phi(k: f32, h: f32) -> f32 {
    let kh = k * h;
    if kh > 1e-3 {
        (1.0 - (-kh).exp()) / k
    } else {
        h * (1.0 - 0.5 * kh + kh * kh / 6.0)
    }
}

/// The terms after a frame's motion (module docs; formulas in docs/physics.md): life-cycle
/// transitions, shrink, the flutter of ash plates, tumbling. Pure per flake, so the result does
/// not depend on the thread count.
pub fn end_frame(pass: &FramePass, flakes: &mut Flakes) {
    let e = pass.ember;
    let life = e.extinguish_temperature.is_finite() || e.burn_rate > 0.0;
    if !(life || e.tumble) || flakes.is_empty() {
        return;
    }
    let dt = pass.dt;
    let shrink = (-e.burn_rate * dt).exp();
    let t_ext = e.extinguish_temperature;
    let fire = pass.fire;
    let forces = pass.forces;
    views(flakes).into_par_iter().for_each(|mut c| {
        for n in 0..c.px.len() {
            let mut st = c.state.as_ref().map_or(0, |s| s[n]);
            // life cycle: out below the extinguish temperature (never re-lit), shrink while burning
            if st & state::ASH == 0 {
                if c.t[n] < t_ext {
                    st |= state::ASH;
                } else {
                    c.pscale[n] *= shrink;
                }
            }
            if let Some(s) = c.state.as_mut() {
                s[n] = st;
            }
            let Some(s) = c.spin.as_mut() else { continue };
            let ash = st & state::ASH != 0;
            let stuck = st & state::STUCK != 0;
            let p = [c.px[n], c.py[n], c.pz[n]];
            let mut v = [c.vx[n], c.vy[n], c.vz[n]];
            let (u, w_fire) = fire_at(fire, p, true);
            let mut q = [s[0][n], s[1][n], s[2][n], s[3][n]];
            let nrm = tumble::normal(q);
            let mut torque = [0.0; 3];
            if ash && !stuck && e.flutter > 0.0 {
                // the air the flake moves through: fire + wind + turbulence
                let extra = forces.map_or([0.0; 3], |f| f.air_extra(p));
                let air = [0, 1, 2].map(|a| u[a] + extra[a]);
                // plate normal drag: the velocity along the card's normal relaxes at C·|v_r|
                let vr = [0, 1, 2].map(|a| v[a] - air[a]);
                let vn = dot(vr, nrm);
                let f = 1.0 - (-e.flutter * norm(vr) * dt).exp();
                for a in 0..3 {
                    v[a] -= vn * f * nrm[a];
                }
                c.vx[n] = v[0];
                c.vy[n] = v[1];
                c.vz[n] = v[2];
                // the torque that turns the card broadside to the relative air: C² (n·v_r)(n × v_r)
                let vr = [0, 1, 2].map(|a| v[a] - air[a]);
                let g = e.flutter * e.flutter * dot(nrm, vr);
                let x = cross(nrm, vr);
                torque = [g * x[0], g * x[1], g * x[2]];
            }
            let target = if stuck {
                [0.0; 3]
            } else {
                [0.5 * w_fire[0], 0.5 * w_fire[1], 0.5 * w_fire[2]]
            };
            let mut w = [s[4][n], s[5][n], s[6][n]];
            tumble::spin_step(&mut q, &mut w, target, torque, e.spin_damping, dt);
            for a in 0..4 {
                s[a][n] = q[a];
            }
            for a in 0..3 {
                s[4 + a][n] = w[a];
            }
        }
    });
}

#[cfg(test)]
mod tests;
