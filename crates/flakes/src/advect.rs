//! Motion: moving every live flake over one frame.
//!
//! Both methods implement [`Advector`]. The physics model is seed eq. 4 of Kim et al. as
//! reconstructed in docs/physics.md (per unit mass, i.e. an acceleration):
//!
//! ```text
//! a = c_flow·v′ + c_drag·|v′|²·v′/|v′| + c_lift·t·(v × ω) + c_buoy·t·up,   v′ = u(p) − v
//! dt/dτ = heat·(T(p) − t) − cool·t
//! ```
//!
//! with `u`, `ω = ∇×u`, `T` the fire velocity, vorticity and temperature sampled trilinearly at the
//! flake (zero outside the dense box, like an OpenVDB grid's background), `v` the flake velocity and
//! `t` its temperature. Integration: substeps of an exponential midpoint scheme (drag is integrated
//! exactly for a frozen drag rate, so it is unconditionally stable; constant forces integrate
//! exactly).

use crate::ember::collide::Collider;
use crate::ember::Forces;
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::{ChunkMut, Flakes};
use fireflakes_base::math::above;
pub(crate) use fireflakes_base::math::{cross, norm};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Mutex;

/// Everything an advector may look at for one frame.
#[derive(Clone, Copy, Debug)]
pub struct AdvectContext<'a> {
    pub frame: i64,
    pub seed: u64,
    /// Seconds of simulated time to advance (one frame).
    pub dt: f32,
    /// Substeps per frame (≥ 1).
    pub substeps: u32,
    pub fire: &'a FireFrame,
    /// The obstacle: after every substep flakes are put back outside it
    /// ([`crate::ember::collide`]). The pipeline tracks the `state` column when it is set.
    pub collider: Option<&'a Collider<'a>>,
    /// The explicit accelerations applied after every substep's own Δv (wind, turbulence,
    /// gravity on ash: [`crate::ember::Forces`]); `None` when there are none.
    pub forces: Option<&'a Forces>,
}

/// The motion stage of a method.
pub trait Advector: Sync {
    /// Advance every flake by `ctx.dt`: velocity, position, temperature and age. Flakes are not
    /// removed here (the pipeline applies the death rules).
    fn advect(&self, ctx: &AdvectContext, flakes: &mut Flakes);
}

/// One substep of one flake, for the velocity-modifier dataset.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub id: u32,
    pub frame: i64,
    /// Substep number within the frame (0-based).
    pub substep: u32,
    /// Dense linear index of the voxel holding the flake at the start of the substep.
    pub voxel: u32,
    /// `FireFrame::vel_stencil` at that voxel: centre, −x, +x, −y, +y, −z, +z (world units/s).
    pub stencil: [[f32; 3]; 7],
    /// Flake velocity before and after the substep (world units/s).
    pub v_before: [f32; 3],
    pub v_after: [f32; 3],
    /// Flake position at the start of the substep (world units): the [`fireflakes_nn::ModifierArch::Local`]
    /// inputs' offset in the voxel and interpolated fire velocity. Required when a record is
    /// read back (no default: a record without it would give the local inputs of the origin).
    pub p_before: [f32; 3],
    /// Flake temperature at the start of the substep.
    pub temperature: f32,
    /// Substep length in seconds.
    pub h: f32,
}

/// The coefficients of the motion model (docs/physics.md has units and the reasoning).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionParams {
    /// Linear (Stokes) coupling to the flow, 1/s: the flow-following term `c_flow·(u − v)`.
    pub c_flow: f32,
    /// Quadratic (Newton) drag, 1/world unit.
    pub c_drag: f32,
    /// Lift (Magnus-like), per unit temperature: `c_lift·t·(v × ω)`.
    pub c_lift: f32,
    /// Buoyancy, world units/s² per unit temperature.
    pub c_buoy: f32,
    /// Unit up vector (default +y).
    pub up: [f32; 3],
    /// Rate (1/s) at which a flake's temperature relaxes towards the local fire temperature.
    pub heat_rate: f32,
    /// Rate (1/s) of radiative cooling towards the ambient 0.
    pub cool_rate: f32,
}

impl Default for MotionParams {
    fn default() -> Self {
        MotionParams {
            c_flow: 2.0,
            c_drag: 0.5,
            c_lift: 0.2,
            c_buoy: 0.6,
            up: [0.0, 1.0, 0.0],
            heat_rate: 1.5,
            cool_rate: 0.7,
        }
    }
}

/// The fire state seen by a flake at one point.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sample {
    /// Fire velocity, world units/s.
    pub u: [f32; 3],
    /// Vorticity ∇×u, 1/s.
    pub w: [f32; 3],
    /// Fire temperature.
    pub t: f32,
}

#[inline(always)]
fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline(always)]
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline(always)]
fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

impl MotionParams {
    /// The drag rate `k = c_flow + c_drag·|v′|` (1/s): the drag terms are `k·v′`.
    #[inline(always)]
    pub fn drag_rate(&self, v: [f32; 3], s: &Sample) -> f32 {
        self.c_flow + self.c_drag * norm(sub(s.u, v))
    }
    /// The non-drag acceleration: lift `c_lift·t·(v × ω)` plus buoyancy `c_buoy·t·up`.
    #[inline(always)]
    pub fn body_accel(&self, v: [f32; 3], t: f32, s: &Sample) -> [f32; 3] {
        add(
            scale(cross(v, s.w), self.c_lift * t),
            scale(self.up, self.c_buoy * t),
        )
    }
    /// The full acceleration of eq. 4 (for inspection and tests; the integrator splits it).
    pub fn acceleration(&self, v: [f32; 3], t: f32, s: &Sample) -> [f32; 3] {
        add(
            scale(sub(s.u, v), self.drag_rate(v, s)),
            self.body_accel(v, t, s),
        )
    }

    /// Exact solution over `h` of `dv/dτ = k (u − v) + a` for constant `k, u, a`.
    #[inline(always)]
    fn relax(v: [f32; 3], u: [f32; 3], k: f32, a: [f32; 3], h: f32) -> [f32; 3] {
        let kh = k * h;
        let e = (-kh).exp();
        // (1 − e^{−kh})/k, series near 0 to avoid cancellation
        let phi = if kh > 1e-3 {
            (1.0 - e) / k
        } else {
            h * (1.0 - 0.5 * kh + kh * kh / 6.0)
        };
        add(add(u, scale(sub(v, u), e)), scale(a, phi))
    }

    /// Exact solution over `h` of `dt/dτ = heat (T − t) − cool t` for constant `T`.
    #[inline(always)]
    fn relax_temp(&self, t: f32, fire_t: f32, h: f32) -> f32 {
        let r = self.heat_rate + self.cool_rate;
        if !above(r, 0.0) {
            return t;
        }
        let eq = self.heat_rate * fire_t / r;
        eq + (t - eq) * (-r * h).exp()
    }

    /// One substep of length `h` for one flake: exponential midpoint. `sample` gives the fire state
    /// at a world position.
    #[inline(always)]
    pub fn substep(
        &self,
        h: f32,
        p: &mut [f32; 3],
        v: &mut [f32; 3],
        t: &mut f32,
        sample: impl Fn([f32; 3]) -> Sample,
    ) {
        let hh = 0.5 * h;
        let s0 = sample(*p);
        let v_half = Self::relax(
            *v,
            s0.u,
            self.drag_rate(*v, &s0),
            self.body_accel(*v, *t, &s0),
            hh,
        );
        let t_half = self.relax_temp(*t, s0.t, hh);
        let p_half = add(*p, scale(add(*v, v_half), 0.5 * hh));
        let s1 = sample(p_half);
        let v_new = Self::relax(
            *v,
            s1.u,
            self.drag_rate(v_half, &s1),
            self.body_accel(v_half, t_half, &s1),
            h,
        );
        *t = self.relax_temp(*t, s1.t, h);
        *p = add(*p, scale(add(*v, v_new), 0.5 * h));
        *v = v_new;
    }
}

/// Velocity, vorticity and temperature of a frame interleaved per voxel (`[u, ω, T, 0]`, 32 bytes),
/// so one trilinear lookup touches one cache line per corner.
#[derive(Clone, Debug, Default)]
pub struct PackedField {
    pub data: Vec<[f32; 8]>,
    dims: [usize; 3],
    /// local = world · inv_h − offset
    inv_h: [f32; 3],
    offset: [f32; 3],
}

impl PackedField {
    /// Fill from `fire` (parallel over z-slabs), reusing the allocation.
    #[inline(never)] // once per frame; its own symbol in a profile
    pub fn rebuild(&mut self, fire: &FireFrame) {
        let d = fire.dims;
        self.dims = d.as_array();
        let t = &fire.transform;
        for a in 0..3 {
            self.inv_h[a] = (1.0 / t.voxel_size[a]) as f32;
            self.offset[a] = (t.origin[a] / t.voxel_size[a] + fire.bbox.min[a] as f64) as f32;
        }
        self.data.resize(d.len(), [0.0; 8]);
        let plane = d.nx * d.ny;
        if plane == 0 {
            return;
        }
        let h = fire.transform.voxel_size;
        let [u, v, w] = &fire.vel;
        let temp = &fire.temperature;
        // central differences, one-sided at the box faces (exactly FireFrame::curl_at)
        let nb = |i: usize, n: usize| -> (usize, usize, f32) {
            let lo = i.saturating_sub(1);
            let hi = (i + 1).min(n - 1);
            (lo, hi, (hi - lo) as f32)
        };
        self.data
            .par_chunks_mut(plane)
            .enumerate()
            .for_each(|(k, slab)| {
                let (k0, k1, sz) = nb(k, d.nz);
                let hz = sz * h[2] as f32;
                for j in 0..d.ny {
                    let (j0, j1, sy) = nb(j, d.ny);
                    let hy = sy * h[1] as f32;
                    let row = d.idx(0, j, k);
                    let (ry0, ry1) = (d.idx(0, j0, k), d.idx(0, j1, k));
                    let (rz0, rz1) = (d.idx(0, j, k0), d.idx(0, j, k1));
                    let out = &mut slab[d.nx * j..d.nx * (j + 1)];
                    for (i, o) in out.iter_mut().enumerate() {
                        let (i0, i1, sx) = nb(i, d.nx);
                        let hx = sx * h[0] as f32;
                        let n = row + i;
                        let dd = |g: &[f32], a: usize, b: usize, s: f32| -> f32 {
                            if s == 0.0 {
                                0.0
                            } else {
                                (g[b] - g[a]) / s
                            }
                        };
                        let dx = |g: &[f32]| dd(g, row + i0, row + i1, hx);
                        let dy = |g: &[f32]| dd(g, ry0 + i, ry1 + i, hy);
                        let dz = |g: &[f32]| dd(g, rz0 + i, rz1 + i, hz);
                        *o = [
                            u[n],
                            v[n],
                            w[n],
                            dy(w) - dz(v),
                            dz(u) - dx(w),
                            dx(v) - dy(u),
                            temp[n],
                            0.0,
                        ];
                    }
                }
            });
    }

    pub fn new(fire: &FireFrame) -> Self {
        let mut f = PackedField::default();
        f.rebuild(fire);
        f
    }

    /// Trilinear sample at a world position; corners outside the box count as zero (background).
    #[inline]
    pub fn sample(&self, p: [f32; 3]) -> Sample {
        if self.data.is_empty() {
            return Sample::default();
        }
        let mut idx = [[0usize; 2]; 3];
        let mut wt = [[0f32; 2]; 3];
        for a in 0..3 {
            let n = self.dims[a] as i32;
            let q = p[a] * self.inv_h[a] - self.offset[a];
            // far away (|q| beyond the box by more than a voxel) or NaN: every weight is 0
            if !(q > -1.0 && q < n as f32) {
                return Sample::default();
            }
            // floor without a libm call: q > −1, so truncation then a correction for q < 0
            let t = q as i32;
            let i0 = if (t as f32) > q { t - 1 } else { t };
            let f = q - i0 as f32;
            // corners outside the box get weight 0 (their index is clamped, never read with weight)
            let w0 = if i0 >= 0 { 1.0 - f } else { 0.0 };
            let w1 = if i0 + 1 < n { f } else { 0.0 };
            idx[a] = [i0.max(0) as usize, (i0 + 1).min(n - 1) as usize];
            wt[a] = [w0, w1];
        }
        let (nx, nxy) = (self.dims[0], self.dims[0] * self.dims[1]);
        let mut acc = [0f32; 8];
        for (&iz, &wz) in idx[2].iter().zip(&wt[2]) {
            if wz == 0.0 {
                continue;
            }
            for (&iy, &wy) in idx[1].iter().zip(&wt[1]) {
                let wyz = wy * wz;
                if wyz == 0.0 {
                    continue;
                }
                for (&ix, &wx) in idx[0].iter().zip(&wt[0]) {
                    let w = wx * wyz;
                    let c = &self.data[ix + nx * iy + nxy * iz];
                    for ch in 0..8 {
                        acc[ch] += w * c[ch];
                    }
                }
            }
        }
        Sample {
            u: [acc[0], acc[1], acc[2]],
            w: [acc[3], acc[4], acc[5]],
            t: acc[6],
        }
    }
}

/// The physics motion model of Kim et al. (eq. 4, reconstructed).
#[derive(Debug, Default)]
pub struct PhysicsAdvector {
    pub motion: MotionParams,
    field: Mutex<PackedField>,
}

/// Flakes per rayon task (fixed, so work split never depends on the thread count).
pub const CHUNK: usize = 1024;

impl PhysicsAdvector {
    pub fn new(motion: MotionParams) -> Self {
        PhysicsAdvector {
            motion,
            field: Mutex::new(PackedField::default()),
        }
    }

    /// Advance all flakes; with `rec`, append one [`StepRecord`] per flake and substep (flake order,
    /// then substep order).
    pub fn advect_recording(
        &self,
        ctx: &AdvectContext,
        flakes: &mut Flakes,
        rec: Option<&mut Vec<StepRecord>>,
    ) {
        let mut field = self.field.lock().unwrap_or_else(|e| e.into_inner());
        field.rebuild(ctx.fire);
        let field: &PackedField = &field;
        let m = self.motion;
        let steps = ctx.substeps.max(1);
        let h = ctx.dt / steps as f32;
        let fire = ctx.fire;
        let recording = rec.is_some();
        let collider = ctx.collider;
        let forces = ctx.forces;
        let recs: Vec<Vec<StepRecord>> = flakes
            .chunks_mut(CHUNK)
            .into_par_iter()
            .map(|c| {
                let ChunkMut {
                    px,
                    py,
                    pz,
                    vx,
                    vy,
                    vz,
                    temperature: tt,
                    age,
                    id,
                    mut state,
                    ..
                } = c;
                let mut out = Vec::new();
                if recording {
                    out.reserve(px.len() * steps as usize);
                }
                for n in 0..px.len() {
                    let mut p = [px[n], py[n], pz[n]];
                    let mut v = [vx[n], vy[n], vz[n]];
                    let mut t = tt[n];
                    let mut st = state.as_ref().map_or(0, |s| s[n]);
                    // wind + turbulence at the flake, held over the frame's substeps
                    let extra = forces.map(|f| f.air_extra(p));
                    for s in 0..steps {
                        let before = v;
                        let t0 = t;
                        let p0 = p;
                        let voxel = if recording {
                            Some(fire.voxel_of(fire.world_to_local(p)))
                        } else {
                            None
                        };
                        m.substep(h, &mut p, &mut v, &mut t, |x| field.sample(x));
                        if let Some(vox) = voxel {
                            out.push(StepRecord {
                                id: id[n],
                                frame: ctx.frame,
                                substep: s,
                                voxel: fire.dims.idx(vox[0], vox[1], vox[2]) as u32,
                                stencil: fire.vel_stencil(vox),
                                v_before: before,
                                v_after: v,
                                p_before: p0,
                                temperature: t0,
                                h,
                            });
                        }
                        // after the substep (and its record): the explicit ember terms, then keep
                        // the flake outside obstacles
                        if let (Some(f), Some(e)) = (forces, extra) {
                            let u = crate::ember::fire_velocity(fire, p);
                            f.kick(h, 0.5, &mut p, &mut v, before, u, e, st);
                        }
                        if let Some(c) = collider {
                            c.resolve(h, p0, &mut p, &mut v, &mut st);
                        }
                    }
                    [px[n], py[n], pz[n]] = p;
                    [vx[n], vy[n], vz[n]] = v;
                    tt[n] = t;
                    age[n] += ctx.dt;
                    if let Some(s) = state.as_mut() {
                        s[n] = st;
                    }
                }
                out
            })
            .collect();
        if let Some(rec) = rec {
            for r in recs {
                rec.extend_from_slice(&r);
            }
        }
    }
}

impl Advector for PhysicsAdvector {
    fn advect(&self, ctx: &AdvectContext, flakes: &mut Flakes) {
        self.advect_recording(ctx, flakes, None);
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use fireflakes_base::field::{IndexBox, Transform};
    use fireflakes_base::flakes::Flake;

    fn only(m: MotionParams) -> MotionParams {
        MotionParams {
            c_flow: 0.0,
            c_drag: 0.0,
            c_lift: 0.0,
            c_buoy: 0.0,
            heat_rate: 0.0,
            cool_rate: 0.0,
            ..m
        }
    }

    fn run(
        m: &MotionParams,
        steps: usize,
        h: f32,
        p: &mut [f32; 3],
        v: &mut [f32; 3],
        t: &mut f32,
        s: Sample,
    ) {
        for _ in 0..steps {
            m.substep(h, p, v, t, |_| s);
        }
    }

    #[test]
    fn linear_drag_converges_to_the_flow_at_the_analytic_rate() {
        let m = MotionParams {
            c_flow: 3.0,
            ..only(MotionParams::default())
        };
        let u = [1.0, 2.0, -0.5];
        let s = Sample {
            u,
            ..Sample::default()
        };
        let (mut p, mut v, mut t) = ([0.0; 3], [0.0; 3], 1.0);
        // v(τ) = u (1 − e^{−cτ}), x(τ) = u (τ − (1 − e^{−cτ})/c)
        let tau = 0.8f32;
        run(&m, 40, tau / 40.0, &mut p, &mut v, &mut t, s);
        let e = (-3.0f32 * tau).exp();
        for a in 0..3 {
            let ve = u[a] * (1.0 - e);
            let xe = u[a] * (tau - (1.0 - e) / 3.0);
            assert!((v[a] - ve).abs() < 1e-5, "v {a}: {} vs {ve}", v[a]);
            // the trapezoidal position update is second order: error ~ h² c² x / 12
            assert!(
                (p[a] - xe).abs() < 2e-4 * u[a].abs(),
                "x {a}: {} vs {xe}",
                p[a]
            );
        }
        // and it is stable with huge steps (no overshoot past the flow)
        let (mut p, mut v, mut t) = ([0.0; 3], [0.0; 3], 1.0);
        run(&m, 3, 10.0, &mut p, &mut v, &mut t, s);
        for a in 0..3 {
            assert!((v[a] - u[a]).abs() < 1e-5);
        }
    }

    #[test]
    fn quadratic_drag_converges_at_the_analytic_rate() {
        // dv'/dτ = −c |v'| v'  ⇒  |v'|(τ) = s₀ / (1 + c s₀ τ)
        let c = 0.7;
        let m = MotionParams {
            c_drag: c,
            ..only(MotionParams::default())
        };
        let u = [0.0, 4.0, 3.0]; // |u| = 5, flake at rest: s₀ = 5
        let s = Sample {
            u,
            ..Sample::default()
        };
        let (mut p, mut v, mut t) = ([0.0; 3], [0.0; 3], 0.0);
        let n = 100;
        let h = 0.02;
        let mut worst = 0.0f32;
        for i in 1..=n {
            m.substep(h, &mut p, &mut v, &mut t, |_| s);
            let tau = i as f32 * h;
            let expect = 5.0 / (1.0 + c * 5.0 * tau);
            let got = norm(sub(u, v));
            worst = worst.max(((got - expect) / expect).abs());
            // direction of v′ unchanged
            assert!(v[0].abs() < 1e-6 && (v[1] * 3.0 - v[2] * 4.0).abs() < 1e-4);
        }
        assert!(worst < 2e-3, "relative error {worst}");
        // displacement: x(τ) = u τ − û ln(1 + c s₀ τ)/c
        let tau = n as f32 * h;
        let back = (1.0 + c * 5.0 * tau).ln() / c;
        let xe = [0.0, 4.0 * tau - 0.8 * back, 3.0 * tau - 0.6 * back];
        for a in 0..3 {
            assert!((p[a] - xe[a]).abs() < 5e-3, "{a}: {} vs {}", p[a], xe[a]);
        }
    }

    #[test]
    fn buoyancy_alone_gives_the_analytic_rise() {
        // constant temperature: y = ½ c_b t₀ τ²
        let m = MotionParams {
            c_buoy: 0.9,
            ..only(MotionParams::default())
        };
        let s = Sample::default();
        let (mut p, mut v, mut t) = ([0.0; 3], [0.0; 3], 1.5);
        run(&m, 10, 0.1, &mut p, &mut v, &mut t, s);
        let a = 0.9 * 1.5;
        assert!((p[1] - 0.5 * a * 1.0).abs() < 1e-5, "{p:?}");
        assert!((v[1] - a).abs() < 1e-5);
        assert_eq!([p[0], p[2], v[0], v[2]], [0.0; 4]);
        // cooling flake: t = t₀ e^{−kτ}, v = c t₀ (1 − e^{−kτ})/k, y = c t₀ (τ/k − (1 − e^{−kτ})/k²)
        let k = 1.3;
        let m = MotionParams { cool_rate: k, ..m };
        let (mut p, mut v, mut t) = ([0.0; 3], [0.0; 3], 1.5);
        let tau = 2.0f32;
        run(&m, 50, tau / 50.0, &mut p, &mut v, &mut t, s);
        let e = (-k * tau).exp();
        let c0 = 0.9 * 1.5;
        assert!((t - 1.5 * e).abs() < 1e-5);
        let ve = c0 * (1.0 - e) / k;
        let ye = c0 * (tau / k - (1.0 - e) / (k * k));
        assert!((v[1] - ve).abs() < 1e-3 * ve, "{} vs {ve}", v[1]);
        assert!((p[1] - ye).abs() < 1e-3 * ye, "{} vs {ye}", p[1]);
    }

    #[test]
    fn flake_temperature_relaxes_to_the_fire_equilibrium() {
        let m = MotionParams {
            heat_rate: 2.0,
            cool_rate: 0.5,
            ..only(MotionParams::default())
        };
        let s = Sample {
            t: 1.0,
            ..Sample::default()
        };
        let (mut p, mut v, mut t) = ([0.0; 3], [0.0; 3], 0.0);
        run(&m, 8, 0.125, &mut p, &mut v, &mut t, s);
        // t(τ) = T·heat/(heat+cool)·(1 − e^{−(heat+cool)τ})
        let expect = 0.8 * (1.0 - (-2.5f32).exp());
        assert!((t - expect).abs() < 1e-6, "{t} vs {expect}");
    }

    #[test]
    fn lift_is_perpendicular_to_the_velocity() {
        let m = MotionParams {
            c_lift: 0.4,
            ..only(MotionParams::default())
        };
        let s = Sample {
            u: [0.3, -0.2, 0.1],
            w: [0.5, -1.0, 2.0],
            t: 0.0,
        };
        for v in [[1.0, 0.0, 0.0], [0.3, -2.0, 0.7], [-1.0, 1.0, 5.0]] {
            let a = m.body_accel(v, 1.2, &s);
            let dot = a[0] * v[0] + a[1] * v[1] + a[2] * v[2];
            assert!(dot.abs() < 1e-5 * norm(a) * norm(v), "{dot}");
            // and perpendicular to ω
            let dw = a[0] * s.w[0] + a[1] * s.w[1] + a[2] * s.w[2];
            assert!(dw.abs() < 1e-5 * norm(a) * norm(s.w));
            assert!(norm(a) > 0.1);
        }
        // integrated: uniform ω = (0,0,Ω), v rotates clockwise at c·t·Ω with constant speed
        let om = 2.0;
        let s = Sample {
            u: [0.0; 3],
            w: [0.0, 0.0, om],
            t: 0.0,
        };
        let (mut p, mut v, mut t) = ([0.0; 3], [1.0, 0.0, 0.0], 1.0);
        let tau = 1.0;
        run(&m, 200, tau / 200.0, &mut p, &mut v, &mut t, s);
        let ang = 0.4 * om * tau;
        assert!((norm(v) - 1.0).abs() < 1e-4, "{}", norm(v));
        assert!(
            (v[0] - ang.cos()).abs() < 1e-4 && (v[1] + ang.sin()).abs() < 1e-4,
            "{v:?}"
        );
    }

    fn uniform_frame(u: [f32; 3], temp: f32, dims: [usize; 3]) -> FireFrame {
        let mut f = FireFrame::zeroed(3, IndexBox::from_dims(dims), Transform::uniform(0.25));
        for n in 0..f.len() {
            f.vel[0][n] = u[0];
            f.vel[1][n] = u[1];
            f.vel[2][n] = u[2];
            f.temperature[n] = temp;
            f.density[n] = 1.0;
        }
        f
    }

    #[test]
    fn packed_field_samples_match_the_frame_and_fade_outside() {
        let f = fireflakes_firesim::plume::plume_frame(
            &fireflakes_firesim::plume::PlumeParams::small(),
            3,
        );
        let pf = PackedField::new(&f);
        for q in [[3.3, 7.9, 5.5], [8.0, 20.25, 7.5], [0.0, 0.0, 0.0]] {
            let s = pf.sample(f.local_to_world(q));
            let u = f.sample_vel(q);
            for a in 0..3 {
                assert!((s.u[a] - u[a]).abs() < 1e-5, "{q:?} {a}");
            }
            assert!((s.t - f.sample(&f.temperature, q)).abs() < 1e-5);
            let w = f.curl_at(f.voxel_of(q));
            if q.iter().all(|x| x.fract() == 0.0) {
                assert_eq!(s.w, w);
            }
        }
        for n in 0..f.len() {
            let ijk = f.dims.ijk(n);
            assert_eq!(&pf.data[n][3..6], &f.curl_at(ijk)[..], "{ijk:?}");
        }
        // half a voxel outside the last centre: half the boundary value; far away: zero
        let g = uniform_frame([2.0, 0.0, 0.0], 1.0, [4, 4, 4]);
        let pg = PackedField::new(&g);
        let s = pg.sample(g.local_to_world([3.5, 1.0, 1.0]));
        assert!((s.u[0] - 1.0).abs() < 1e-6, "{s:?}");
        assert_eq!(
            pg.sample(g.local_to_world([50.0, 1.0, 1.0])),
            Sample::default()
        );
        assert_eq!(pg.sample([f32::NAN, 0.0, 0.0]), Sample::default());
    }

    fn flakes_in(f: &FireFrame, n: usize) -> Flakes {
        let mut fl = Flakes::new();
        let d = f.dims.as_array();
        for i in 0..n {
            let q = [
                (i * 7 % d[0]) as f32 + 0.3,
                (i * 13 % d[1]) as f32 - 0.2,
                (i * 5 % d[2]) as f32,
            ];
            fl.push(Flake {
                p: f.local_to_world(q),
                v: [0.1 * (i % 3) as f32, 0.0, -0.05],
                temperature: 0.5,
                age: 0.0,
                life: 3.0,
                pscale: 0.01,
                id: i as u32,
            });
        }
        fl
    }

    #[test]
    fn advect_moves_flakes_with_the_grid_flow_and_records_substeps() {
        // big uniform box, flake in the middle: drag towards u, as the analytic case
        let u = [0.0, 1.0, 0.0];
        let f = uniform_frame(u, 0.0, [20, 20, 20]);
        let m = MotionParams {
            c_flow: 2.0,
            ..only(MotionParams::default())
        };
        let adv = PhysicsAdvector::new(m);
        let mut fl = Flakes::new();
        fl.push(Flake {
            p: f.local_to_world([10.0, 5.0, 10.0]),
            life: 9.0,
            id: 77,
            ..Flake::default()
        });
        let ctx = AdvectContext {
            frame: 3,
            seed: 1,
            dt: 0.25,
            substeps: 5,
            fire: &f,
            collider: None,
            forces: None,
        };
        let mut rec = Vec::new();
        adv.advect_recording(&ctx, &mut fl, Some(&mut rec));
        let ve = 1.0 - (-0.5f32).exp();
        assert!((fl.vy[0] - ve).abs() < 1e-5, "{}", fl.vy[0]);
        assert!((fl.age[0] - 0.25).abs() < 1e-7);
        assert_eq!(rec.len(), 5);
        assert_eq!(rec[0].v_before, [0.0; 3]);
        assert_eq!(rec[4].v_after, [fl.vx[0], fl.vy[0], fl.vz[0]]);
        for w in rec.windows(2) {
            assert_eq!(w[0].v_after, w[1].v_before);
            assert_eq!(w[1].substep, w[0].substep + 1);
        }
        assert_eq!(rec[0].stencil, [u; 7]);
        assert_eq!(rec[0].id, 77);
        assert_eq!(rec[0].voxel as usize, f.dims.idx(10, 5, 10));
        assert!((rec[0].h - 0.05).abs() < 1e-8);
    }

    #[test]
    fn advect_is_identical_with_one_and_two_threads() {
        let f = fireflakes_firesim::plume::plume_frame(
            &fireflakes_firesim::plume::PlumeParams::small(),
            9,
        );
        let adv = PhysicsAdvector::new(MotionParams::default());
        let ctx = AdvectContext {
            frame: 9,
            seed: 5,
            dt: 1.0 / 24.0,
            substeps: 3,
            fire: &f,
            collider: None,
            forces: None,
        };
        let go = |n| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap();
            pool.install(|| {
                let mut fl = flakes_in(&f, 5000);
                let mut rec = Vec::new();
                adv.advect_recording(&ctx, &mut fl, Some(&mut rec));
                (fl, rec)
            })
        };
        let (a, ra) = go(1);
        let (b, rb) = go(2);
        assert_eq!(a, b);
        assert_eq!(ra, rb);
        assert_eq!(ra.len(), 5000 * 3);
        // the unrecorded path gives the same flakes
        let mut c = flakes_in(&f, 5000);
        adv.advect(&ctx, &mut c);
        assert_eq!(a, c);
        assert_ne!(a, flakes_in(&f, 5000));
    }
}
