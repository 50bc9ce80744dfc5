//! Birth: where and how many flakes a fire frame emits.
//!
//! Both methods (physics and neural) implement [`Emitter`]. An emitter only decides *how many* flakes
//! each voxel gives birth to; placing them (jitter), their initial velocity/temperature and their
//! drawn attributes (pscale, life) are shared: [`spawn_in_voxel`]. Formulas and defaults:
//! docs/physics.md.
//!
//! Determinism: every random number is a [`Counter`] keyed by `(seed, frame, voxel key, stream)`,
//! where the voxel key is the *global* VDB index of the voxel ([`voxel_key`]), so the result does not
//! depend on thread count, on the dense box of the frame or on how a run was split into chunks. Work
//! is split into z-slabs and the slabs' results are concatenated in slab order.

use crate::ember::grid::WorldGrid;
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::{Flake, Flakes};
use fireflakes_base::math::{above, at_least};
use fireflakes_base::rng::{Counter, Stream};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Per-flake attributes drawn at birth (shared by both methods).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SpawnParams {
    /// Median flake radius in world units; `None`: 0.1 × the voxel edge.
    pub pscale: Option<f32>,
    /// Log-normal spread of the radius: `pscale · exp(pscale_spread · N(0,1))`.
    pub pscale_spread: f32,
    /// Longest life in seconds (flakes die when `age ≥ life`); `f32::INFINITY`: no age limit
    /// (the `life` attribute is then `f32::MAX`).
    pub max_age: f32,
    /// Relative spread of the life: `life = max_age · (1 − life_spread · U[0,1))`.
    pub life_spread: f32,
}

impl Default for SpawnParams {
    fn default() -> Self {
        SpawnParams {
            pscale: None,
            pscale_spread: 0.3,
            max_age: 3.0,
            life_spread: 0.5,
        }
    }
}

/// Everything an emitter may look at for one frame.
#[derive(Clone, Copy, Debug)]
pub struct EmitContext<'a> {
    pub frame: i64,
    pub seed: u64,
    /// Seconds of simulated time per frame.
    pub dt: f32,
    pub cur: &'a FireFrame,
    /// The previous frame of the sequence (None for the first frame of a run).
    pub prev: Option<&'a FireFrame>,
    pub spawn: &'a SpawnParams,
    /// The frame's keyed amount `a(f)` (1: not keyed): multiplies the birth chance (physics) or the
    /// kept fraction (neural). See [`crate::ember::emission`].
    pub amount: f32,
    /// Emission mask in [0, 1] (world-space grid), multiplying the same.
    pub mask: Option<&'a WorldGrid>,
}

impl EmitContext<'_> {
    /// `a(f) · m(voxel centre)`: the factor on the birth chance or kept fraction of voxel `ijk`.
    #[inline]
    pub fn birth_scale(&self, ijk: [usize; 3]) -> f32 {
        match self.mask {
            None => self.amount,
            Some(m) => {
                let p = self
                    .cur
                    .local_to_world([ijk[0] as f32, ijk[1] as f32, ijk[2] as f32]);
                self.amount * m.sample(p).clamp(0.0, 1.0)
            }
        }
    }
}

/// The flakes born in one frame, in deterministic voxel order (z-slab, then y, then x, then the
/// birth's number within its voxel), with the dense linear index of the voxel each came from.
/// `flakes.id` is 0 here: the pipeline assigns ids after concatenation.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Births {
    pub flakes: Flakes,
    /// Per born flake: `cur.dims.idx(i, j, k)` of the voxel it was born in.
    pub voxel: Vec<u32>,
}

impl Births {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn len(&self) -> usize {
        self.voxel.len()
    }
    pub fn is_empty(&self) -> bool {
        self.voxel.is_empty()
    }
    pub fn clear(&mut self) {
        self.flakes.clear();
        self.voxel.clear();
    }
    pub fn append(&mut self, other: &Births) {
        self.flakes.extend_from(&other.flakes);
        self.voxel.extend_from_slice(&other.voxel);
    }
}

/// The birth stage of a method.
pub trait Emitter: Sync {
    /// Clear `out` and fill it with this frame's births.
    fn emit(&self, ctx: &EmitContext, out: &mut Births);
    /// Whether [`emit`](Emitter::emit) reads the grids of [`EmitContext::prev`]. A pipeline
    /// whose emitter does not hands each frame back at the end of its step instead of keeping
    /// it for the next one (a frame's grids less in memory: 22 MB at 65×130×130); the next
    /// frame's transform check needs only the previous frame's number and transform.
    fn needs_prev(&self) -> bool {
        true
    }
}

/// A 64-bit key for a voxel from its global index (21 bits per axis, two's complement wrapped):
/// unique for any index within ±2^20, independent of the frame's dense box.
#[inline]
pub fn voxel_key(global: [i32; 3]) -> u64 {
    let m = (1u64 << 21) - 1;
    (global[0] as u64 & m) | ((global[1] as u64 & m) << 21) | ((global[2] as u64 & m) << 42)
}

/// Global VDB index of a dense voxel of `f`.
#[inline]
pub fn global_index(f: &FireFrame, ijk: [usize; 3]) -> [i32; 3] {
    [0, 1, 2].map(|a| f.bbox.min[a] + ijk[a] as i32)
}

/// Append `count` flakes born in voxel `ijk` of `ctx.cur` to `out`: position uniformly jittered
/// inside the voxel (`Stream::Jitter`), velocity and temperature sampled (trilinear) from the fire at
/// that position, pscale and life drawn per flake (`Stream::Attributes`), age 0, id 0.
pub fn spawn_in_voxel(ctx: &EmitContext, ijk: [usize; 3], count: u32, out: &mut Births) {
    if count == 0 {
        return;
    }
    let f = ctx.cur;
    let key = voxel_key(global_index(f, ijk));
    let lin = f.dims.idx(ijk[0], ijk[1], ijk[2]) as u32;
    let mut jit = Counter::new(ctx.seed, ctx.frame, key, Stream::Jitter);
    let mut att = Counter::new(ctx.seed, ctx.frame, key, Stream::Attributes);
    let sp = ctx.spawn;
    let pscale0 = sp.pscale.unwrap_or(0.1 * f.voxel_size() as f32);
    for _ in 0..count {
        let q = [
            ijk[0] as f32 + jit.uniform() - 0.5,
            ijk[1] as f32 + jit.uniform() - 0.5,
            ijk[2] as f32 + jit.uniform() - 0.5,
        ];
        let pscale = pscale0 * (sp.pscale_spread * att.normal()).exp();
        let r = att.uniform();
        // no age limit: the largest finite f32 (text caches cannot hold ∞)
        let life = if sp.max_age.is_finite() {
            sp.max_age * (1.0 - sp.life_spread.clamp(0.0, 1.0) * r)
        } else {
            f32::MAX
        };
        out.flakes.push(Flake {
            p: f.local_to_world(q),
            v: f.sample_vel(q),
            temperature: f.sample(&f.temperature, q),
            age: 0.0,
            life,
            pscale,
            id: 0,
        });
        out.voxel.push(lin);
    }
}

/// Run `per_voxel(ijk, linear index) -> birth count` over every voxel in z-slabs in parallel, spawn
/// the flakes, and concatenate the slabs in order into `out` (cleared first). Shared by both methods.
pub fn emit_by_slabs<F>(ctx: &EmitContext, out: &mut Births, per_voxel: F)
where
    F: Fn([usize; 3], usize) -> u32 + Sync,
{
    out.clear();
    let d = ctx.cur.dims;
    let slabs: Vec<Births> = (0..d.nz)
        .into_par_iter()
        .map(|k| {
            let mut b = Births::new();
            for j in 0..d.ny {
                for i in 0..d.nx {
                    let n = d.idx(i, j, k);
                    let c = per_voxel([i, j, k], n);
                    spawn_in_voxel(ctx, [i, j, k], c, &mut b);
                }
            }
            b
        })
        .collect();
    for s in &slabs {
        out.append(s);
    }
}

/// The energy change of a run's first frame, which has no previous frame (`--first-frame`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum FirstFrame {
    /// Compare with an empty fire (energy 0): right when the sequence starts at ignition.
    #[default]
    Empty,
    /// No energy change, so no births (for runs starting in the middle of a burning fire).
    Skip,
}

fireflakes_base::choices!(FirstFrame { Empty = "empty": "compare with an empty fire (energy 0): right when the sequence starts at ignition", Skip = "skip": "no energy change, so no births (runs starting in a burning fire)" });

/// Kim et al.'s three birth parameters plus the energy definition (docs/physics.md).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhysicsBirth {
    /// Minimum fire temperature of an emitting voxel.
    pub birth_temperature: f32,
    /// Minimum |ΔE| (energy density change since the previous frame) of an emitting voxel.
    pub birth_energy: f32,
    /// Expected births per qualifying voxel per frame: `floor(c)` births plus one more with
    /// probability `frac(c)` (a plain probability when ≤ 1).
    pub birth_chance: f32,
    /// Weight of the temperature in the energy density `E = ρ (½|u|² + c_T·T)`, in (world/s)² per
    /// unit of temperature.
    pub c_temperature: f32,
    /// The energy change of a frame without a previous frame.
    pub first_frame: FirstFrame,
}

impl Default for PhysicsBirth {
    fn default() -> Self {
        PhysicsBirth {
            birth_temperature: 0.5,
            birth_energy: 0.1,
            birth_chance: 0.08,
            c_temperature: 1.0,
            first_frame: FirstFrame::Empty,
        }
    }
}

impl PhysicsBirth {
    /// Energy density of a voxel: `ρ (½|u|² + c_T·T)`.
    #[inline]
    pub fn energy(&self, f: &FireFrame, n: usize) -> f32 {
        let (u, v, w) = (f.vel[0][n], f.vel[1][n], f.vel[2][n]);
        f.density[n] * (0.5 * (u * u + v * v + w * w) + self.c_temperature * f.temperature[n])
    }

    /// |ΔE| at dense voxel `ijk` of `cur` against the same global voxel of `prev` (0 energy where
    /// `prev` does not cover it). Without a previous frame: `|E|` ([`FirstFrame::Empty`]) or 0
    /// ([`FirstFrame::Skip`]).
    #[inline]
    pub fn energy_change(
        &self,
        cur: &FireFrame,
        prev: Option<&FireFrame>,
        ijk: [usize; 3],
        n: usize,
    ) -> f32 {
        let e = self.energy(cur, n);
        let Some(p) = prev else {
            return match self.first_frame {
                FirstFrame::Empty => e.abs(),
                FirstFrame::Skip => 0.0,
            };
        };
        let g = global_index(cur, ijk);
        let pd = p.dims.as_array();
        let mut l = [0usize; 3];
        for a in 0..3 {
            let x = g[a] - p.bbox.min[a];
            if x < 0 || x as usize >= pd[a] {
                return e.abs();
            }
            l[a] = x as usize;
        }
        (e - self.energy(p, p.dims.idx(l[0], l[1], l[2]))).abs()
    }

    /// Births for one voxel (the three tests of Kim et al.), the chance scaled by the frame's
    /// amount and the mask ([`EmitContext::birth_scale`]).
    #[inline]
    pub fn count(&self, ctx: &EmitContext, ijk: [usize; 3], n: usize) -> u32 {
        let f = ctx.cur;
        let rho = f.density[n];
        // `!(x >= t)` so NaN never passes and +∞ thresholds emit nothing
        if !above(rho, 0.0) || !at_least(f.temperature[n], self.birth_temperature) {
            return 0;
        }
        if !at_least(self.energy_change(f, ctx.prev, ijk, n), self.birth_energy) {
            return 0;
        }
        let c = self.birth_chance * ctx.birth_scale(ijk);
        if !above(c, 0.0) || !c.is_finite() {
            return 0;
        }
        let base = c.floor();
        let frac = c - base;
        let mut r = Counter::new(
            ctx.seed,
            ctx.frame,
            voxel_key(global_index(f, ijk)),
            Stream::Birth,
        );
        base as u32 + u32::from(r.uniform() < frac)
    }
}

impl Emitter for PhysicsBirth {
    fn emit(&self, ctx: &EmitContext, out: &mut Births) {
        emit_by_slabs(ctx, out, |ijk, n| self.count(ctx, ijk, n));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::field::{IndexBox, Transform};
    use fireflakes_firesim::plume::{plume_frame, PlumeParams};

    fn ctx<'a>(
        cur: &'a FireFrame,
        prev: Option<&'a FireFrame>,
        spawn: &'a SpawnParams,
    ) -> EmitContext<'a> {
        EmitContext {
            frame: cur.frame,
            seed: 42,
            dt: 1.0 / 24.0,
            cur,
            prev,
            spawn,
            amount: 1.0,
            mask: None,
        }
    }

    fn small_plume(frame: i64) -> FireFrame {
        plume_frame(&PlumeParams::small(), frame)
    }

    #[test]
    fn zero_density_voxels_never_emit() {
        let sp = SpawnParams::default();
        let prev = small_plume(1);
        let mut cur = small_plume(2);
        // every voxel hot and with energy change, but density zero in the lower half (k < nz/2)
        let d = cur.dims;
        for n in 0..d.len() {
            cur.temperature[n] = 5.0;
            cur.vel[1][n] += 3.0;
            if d.ijk(n)[2] < d.nz / 2 {
                cur.density[n] = 0.0;
            } else {
                cur.density[n] = 1.0;
            }
        }
        let b = PhysicsBirth {
            birth_temperature: 0.0,
            birth_energy: 0.0,
            birth_chance: 3.0,
            c_temperature: 1.0,
            first_frame: FirstFrame::Empty,
        };
        let mut out = Births::new();
        b.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
        // birth_chance = 3 is an integer: exactly 3 per dense voxel
        assert_eq!(out.len(), 3 * d.len() / 2);
        for &v in &out.voxel {
            let n = v as usize;
            assert!(cur.density[n] > 0.0);
            assert!(d.ijk(n)[2] >= d.nz / 2);
        }
        assert!(out.flakes.check());
    }

    #[test]
    fn infinite_thresholds_emit_nothing() {
        let sp = SpawnParams::default();
        let prev = small_plume(1);
        let cur = small_plume(2);
        let mut out = Births::new();
        let base = PhysicsBirth {
            birth_temperature: 0.0,
            birth_energy: 0.0,
            birth_chance: 1.0,
            c_temperature: 1.0,
            first_frame: FirstFrame::Empty,
        };
        base.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
        let all = out.len();
        assert!(
            all > 100,
            "the plume must emit with zero thresholds ({all})"
        );
        for b in [
            PhysicsBirth {
                birth_temperature: f32::INFINITY,
                ..base
            },
            PhysicsBirth {
                birth_energy: f32::INFINITY,
                ..base
            },
            PhysicsBirth {
                birth_chance: 0.0,
                ..base
            },
        ] {
            b.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
            assert_eq!(out.len(), 0, "{b:?}");
        }
    }

    #[test]
    fn births_sit_in_their_voxel_with_the_local_fire_state() {
        let sp = SpawnParams::default();
        let prev = small_plume(4);
        let cur = small_plume(5);
        let b = PhysicsBirth {
            birth_chance: 2.5,
            birth_energy: 0.0,
            ..PhysicsBirth::default()
        };
        let mut out = Births::new();
        b.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
        assert!(out.len() > 50);
        let mut per_voxel = std::collections::BTreeMap::new();
        for n in 0..out.len() {
            let fl = out.flakes.get(n);
            let q = cur.world_to_local(fl.p);
            let ijk = cur.dims.ijk(out.voxel[n] as usize);
            for a in 0..3 {
                assert!((q[a] - ijk[a] as f32).abs() <= 0.5 + 1e-4, "{q:?} {ijk:?}");
            }
            let u = cur.sample_vel(q);
            assert_eq!(fl.v, u);
            assert_eq!(fl.temperature, cur.sample(&cur.temperature, q));
            assert!(fl.pscale > 0.0 && fl.life > 0.5 * sp.max_age && fl.life <= sp.max_age);
            *per_voxel.entry(out.voxel[n]).or_insert(0u32) += 1;
        }
        // 2.5 per voxel: 2 or 3 each, mean close to 2.5
        assert!(per_voxel.values().all(|&c| c == 2 || c == 3));
        let mean = out.len() as f64 / per_voxel.len() as f64;
        assert!((mean - 2.5).abs() < 0.15, "{mean}");
        // voxel order is non-decreasing in (k, j, i), i.e. in the linear index
        assert!(out.voxel.windows(2).all(|w| w[0] <= w[1]));
    }

    #[test]
    fn birth_chance_is_the_probability() {
        // uniform hot voxels whose energy jumps: the fraction that emits ≈ birth_chance
        let bbox = IndexBox::from_dims([40, 40, 40]);
        let prev = FireFrame::zeroed(0, bbox, Transform::uniform(0.1));
        let mut cur = FireFrame::zeroed(1, bbox, Transform::uniform(0.1));
        cur.density.iter_mut().for_each(|x| *x = 1.0);
        cur.temperature.iter_mut().for_each(|x| *x = 1.0);
        let sp = SpawnParams::default();
        let b = PhysicsBirth {
            birth_temperature: 1.0,
            birth_energy: 1.0, // E = 1·(0 + 1·1) = 1 ≥ 1
            birth_chance: 0.2,
            c_temperature: 1.0,
            first_frame: FirstFrame::Empty,
        };
        let mut out = Births::new();
        b.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
        let p = out.len() as f64 / cur.len() as f64;
        // binomial standard error sqrt(0.16/64000) ≈ 0.0016
        assert!((p - 0.2).abs() < 0.01, "{p}");
        // no previous frame: compared with an empty fire (same as prev = zeros) or skipped
        let mut again = Births::new();
        b.emit(&ctx(&cur, None, &sp), &mut again);
        assert_eq!(again, out);
        let skip = PhysicsBirth {
            first_frame: FirstFrame::Skip,
            ..b
        };
        skip.emit(&ctx(&cur, None, &sp), &mut again);
        assert_eq!(again.len(), 0);
        // energy threshold just above the change: nothing
        let b2 = PhysicsBirth {
            birth_energy: 1.0001,
            ..b
        };
        b2.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
        assert_eq!(out.len(), 0);
    }

    #[test]
    fn energy_change_maps_prev_by_global_index() {
        let t = Transform::uniform(1.0);
        let mut prev = FireFrame::zeroed(0, IndexBox::new([0, 0, 0], [3, 3, 3]), t);
        let mut cur = FireFrame::zeroed(1, IndexBox::new([2, 0, 0], [5, 3, 3]), t);
        let b = PhysicsBirth::default();
        // global voxel (3,1,1): prev local (3,1,1), cur local (1,1,1)
        let np = prev.dims.idx(3, 1, 1);
        prev.density[np] = 2.0;
        prev.vel[0][np] = 1.0; // E = 2·0.5 = 1
        let nc = cur.dims.idx(1, 1, 1);
        cur.density[nc] = 1.0;
        cur.temperature[nc] = 3.0; // E = 3
        let de = b.energy_change(&cur, Some(&prev), [1, 1, 1], nc);
        assert!((de - 2.0).abs() < 1e-6, "{de}");
        // global (5,1,1) is outside prev: change is the whole energy
        let nc = cur.dims.idx(3, 1, 1);
        cur.density[nc] = 1.0;
        cur.temperature[nc] = 0.5;
        let de = b.energy_change(&cur, Some(&prev), [3, 1, 1], nc);
        assert!((de - 0.5).abs() < 1e-6, "{de}");
    }

    #[test]
    fn same_seed_same_births_with_one_and_two_threads() {
        let sp = SpawnParams::default();
        let prev = small_plume(7);
        let cur = small_plume(8);
        let b = PhysicsBirth {
            birth_chance: 0.7,
            ..PhysicsBirth::default()
        };
        let run = |n: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap();
            pool.install(|| {
                let mut out = Births::new();
                b.emit(&ctx(&cur, Some(&prev), &sp), &mut out);
                out
            })
        };
        let a = run(1);
        let c = run(2);
        assert!(a.len() > 10);
        assert_eq!(a, c);
        // a different seed gives different births
        let mut other = Births::new();
        let mut cx = ctx(&cur, Some(&prev), &sp);
        cx.seed = 43;
        b.emit(&cx, &mut other);
        assert_ne!(a.flakes.px, other.flakes.px);
    }
}
