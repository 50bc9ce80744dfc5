//! The neural method of Choi et al. (IEEE Access 2021): [`NeuralBirth`] (the generator MLP on every
//! voxel with density > 0) and [`NeuralAdvector`] (the velocity-modifier MLP on the 7-point velocity
//! stencil at the flake plus the flake velocity). docs/neural.md has the decision rule and units.
//!
//! Units: the networks see velocities in **voxels per frame** (`world velocity · dt / voxel size`,
//! per axis) and output Δv in voxels per frame — per frame or per substep, as the model's
//! `modifier_step` says. Features are written straight into the kernels' tile buffers (a
//! [`fireflakes_nn::Features`] closure), so no feature array is ever built.
//!
//! Determinism: every random number is a [`Counter`] keyed by `(seed, frame, voxel key or flake id,
//! stream)`; work is split into fixed chunks (of voxels or flakes) whose results are concatenated in
//! order, so the output does not depend on the thread count.

use crate::advect::{AdvectContext, Advector, MotionParams, PackedField};
use crate::emit::{spawn_in_voxel, voxel_key, Births, EmitContext, Emitter};
use crate::vfield::{self, VelField};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::state::ASH;
use fireflakes_base::flakes::Flakes;
use fireflakes_base::rng::{Counter, Stream};
#[cfg(target_arch = "x86_64")]
use fireflakes_nn::kernels::amx;
use fireflakes_nn::{kernels, Exec, Head, Isa, Kernel, Model, ModifierArch, ModifierStep};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// Voxels per birth work item (fixed: the split never depends on the thread count).
pub const VOXEL_CHUNK: usize = 1 << 15;
/// Flakes per advection work item.
pub const FLAKE_CHUNK: usize = 1024;

/// How the generator's p(born) becomes a birth (`--birth-mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum BirthMode {
    /// The paper's rule: born where the classifier says so, p > the model's `birth_threshold`.
    #[default]
    Classifier,
    /// Correct the 1:1 balanced classifier with the prior π (`birth_prior`):
    /// p' = pπ / (pπ + (1−p)(1−π)), then a Bernoulli(p') draw.
    Prior,
}

/// Who moves ash flakes under the neural method (`--ash-motion`; docs/neural.md).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AshMotion {
    /// The network's Δv, as for burning flakes (the default).
    #[default]
    Network,
    /// The physics method's own integrator (`ash_frame`).
    Physics,
}
fireflakes_base::choices!(AshMotion { Network = "network": "the network's Δv moves ash too, as it moves burning flakes (the paper's method; no extra cost)", Physics = "physics": "ash moves by the physics method's own integrator (drag, lift, gravity on its packed field): physically right ash, ≈ +25 % CPU and one more field (32 B per voxel) on frames with ash" });
fireflakes_base::choices!(BirthMode { Classifier = "classifier": "the paper's rule: born where p(born) > the model's birth_threshold", Prior = "prior": "correct the balanced classifier with the prior birth rate, then a Bernoulli draw" });

/// The prior birth rate π stored in a model's `birth_prior` metadata: a number, or an object with
/// one of the keys `pi`, `birth_rate`, `rate`, `born_fraction`, `prior`. `Ok(None)` when the model
/// has none; an error (the sentence, for the caller to put after the model's name) when it has one
/// that is not a probability strictly inside (0, 1) — never a silent default.
pub fn model_prior(m: &Model) -> std::result::Result<Option<f32>, String> {
    let v = &m.meta.birth_prior;
    if v.is_null() {
        return Ok(None);
    }
    let x = v.as_f64().map(|x| ("birth_prior", x)).or_else(|| {
        ["pi", "birth_rate", "rate", "born_fraction", "prior"]
            .iter()
            .find_map(|k| v.get(k).and_then(|x| x.as_f64()).map(|x| (*k, x)))
    });
    match x {
        None => Err(format!("birth_prior metadata {v} has no prior number")),
        Some((_, x)) if fireflakes_base::limits::OPEN_UNIT.contains(x) => Ok(Some(x as f32)),
        Some((k, x)) => Err(format!(
            "birth_prior metadata {k} = {x} is not a probability in (0, 1)"
        )),
    }
}

/// Substeps per frame the modifier was trained with (`training.substeps_per_frame`), if recorded.
pub fn model_substeps(m: &Model) -> Option<u32> {
    let v = m
        .meta
        .training
        .get("substeps_per_frame")
        .or_else(|| m.meta.training.get("substeps"))?;
    v.as_u64()
        .and_then(|s| u32::try_from(s).ok())
        .filter(|&s| s > 0)
}

/// A run whose step is not the one the modifier was trained at ([`step_mismatch`]).
#[derive(Clone, Debug, PartialEq)]
pub struct StepMismatch {
    /// What differs, after "MODEL was ": "trained with frames of …", both steps, the ratio or
    /// the substep counts.
    pub what: String,
    /// Frames per second at time scale 1 that give the training step (`fps / time_scale`).
    pub trained_fps: f64,
    /// The same for this run.
    pub run_fps: f64,
    /// A per-substep model's substep count (it must be the run's too); `None` per frame.
    pub trained_substeps: Option<u32>,
}

/// The modifier's Δv is the drag, lift and buoyancy over the step it was trained at
/// (`training.fps`, `training.time_scale`, `training.substeps_per_frame`), in voxels per frame. A
/// run stepping another fire time per frame than the training (`time_scale / fps`, off by more
/// than 1 %), or, for a per-substep model, with another substep count (the terms scale
/// differently with dt and the substep: the same dt / substeps is not the same Δv), gets the
/// training step's Δv: a plausible but wrong motion. `None` when the step matches, or when the
/// model does not record it (a per-substep model without its substep count included). Not
/// checked: the voxel size (the training scenes' against the run's).
pub fn step_mismatch(m: &Model, fps: f32, time_scale: f32, substeps: u32) -> Option<StepMismatch> {
    let t = &m.meta.training;
    let num = |k: &str| {
        t.get(k)
            .and_then(|v| v.as_f64())
            .filter(|x| x.is_finite() && *x > 0.0)
    };
    let (tf, tt) = (num("fps")?, num("time_scale")?);
    let step = m.meta.modifier_step;
    let ts = match step {
        ModifierStep::Substep => Some(model_substeps(m)?),
        ModifierStep::Frame => None,
    };
    let (trained, here) = (tt / tf, time_scale as f64 / fps as f64);
    let r = here / trained;
    let dt_off = (r - 1.0).abs() > 0.01;
    let subs_off = ts.is_some_and(|n| n != substeps);
    if !dt_off && !subs_off {
        return None;
    }
    let what = |n: Option<u32>| match n {
        Some(n) => format!(", {n} substeps per frame"),
        None => String::new(),
    };
    let mut differs = Vec::new();
    if dt_off {
        differs.push(format!("{r:.3}× the training frame step"));
    }
    if let (true, Some(n)) = (subs_off, ts) {
        differs.push(format!("{substeps} substeps per frame instead of {n}"));
    }
    Some(StepMismatch {
        what: format!(
            "trained with frames of {} (fps {tf}, time scale {tt}{}), this run steps frames of {} (fps {fps}, time scale {time_scale}{}): {}; its Δv is the drag, lift and buoyancy over the training step, so the flakes will not move as the physics would",
            fmt_step(trained),
            what(ts),
            fmt_step(here),
            what(ts.map(|_| substeps)),
            differs.join(", ")
        ),
        trained_fps: tf / tt,
        run_fps: fps as f64 / time_scale as f64,
        trained_substeps: ts,
    })
}

/// A step in seconds as `1/N s` (N to 3 decimals: 1/96 s, 1/95.904 s).
fn fmt_step(x: f64) -> String {
    format!("1/{} s", ((1.0 / x) * 1e3).round() / 1e3)
}

/// Death rules a model learned from caches carries (`training.deaths`): the run uses them for
/// every rule the user does not set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ModelDeaths {
    /// Longest life, seconds.
    pub max_age: Option<f32>,
    /// `life = max_age · (1 − life_spread · U)`.
    pub life_spread: Option<f32>,
    /// Flakes slower than this (world units/s) die.
    pub min_speed: Option<f32>,
    /// Voxels around the frame's box inside which flakes live.
    pub domain_padding: Option<f32>,
}

/// The death rules in the model's `training.deaths` (every field optional; values that are not
/// finite non-negative numbers are ignored).
pub fn model_deaths(m: &Model) -> ModelDeaths {
    let d = m.meta.training.get("deaths");
    let get = |k: &str| {
        d.and_then(|d| d.get(k))
            .and_then(|v| v.as_f64())
            .filter(|x| x.is_finite() && *x >= 0.0)
            .map(|x| x as f32)
    };
    ModelDeaths {
        max_age: get("max_age").filter(|&x| x > 0.0),
        life_spread: get("life_spread").filter(|&x| x <= 1.0),
        min_speed: get("min_speed"),
        domain_padding: get("domain_padding_voxels"),
    }
}

/// `world/s → voxels/frame` factor per axis.
#[inline]
fn to_vox(fire: &FireFrame, dt: f32) -> [f32; 3] {
    [0, 1, 2].map(|a| (dt as f64 / fire.transform.voxel_size[a]) as f32)
}

/// How the field's axes map into the networks' frame, which is **Y up** (the frame they were
/// trained in): `net[a] = sign[a] · field[axis[a]]`, a proper rotation by quarter turns taking the
/// field's up axis to +Y. A Z-up field (Blender) is turned a quarter about X, (x, y, z) → (x, z, −y).
///
/// Rotations by quarter turns only permute and negate components, so the networks see exactly the
/// features (bit for bit) of the field rotated to Y up, and Δv turned back is exactly the rotated
/// Δv: a Z-up run gives the rotated Y-up run's flakes. Resolved once per run; the Y-up frame runs
/// the unrotated code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct NetFrame {
    /// The field axis feeding network axis `a`.
    axis: [usize; 3],
    /// Whether network axis `a` is the negated field axis.
    neg: [bool; 3],
}

impl Default for NetFrame {
    fn default() -> Self {
        NetFrame::Y_UP
    }
}

impl NetFrame {
    /// The field is Y up: features as they are.
    pub const Y_UP: NetFrame = NetFrame {
        axis: [0, 1, 2],
        neg: [false; 3],
    };

    /// The rotation taking `up` (a direction along an axis: ±x, ±y or ±z, any length) to +Y;
    /// `None` when `up` is not along an axis (quarter turns cannot map it to +Y exactly).
    pub fn for_up(up: [f32; 3]) -> Option<NetFrame> {
        let along: Vec<usize> = (0..3).filter(|&a| up[a] != 0.0).collect();
        let &[u] = along.as_slice() else {
            return None;
        };
        if !up[u].is_finite() {
            return None;
        }
        let pos = up[u] > 0.0;
        let (axis, neg) = match (u, pos) {
            (1, true) => ([0, 1, 2], [false, false, false]),
            // half turn about x: (x, −y, −z)
            (1, false) => ([0, 1, 2], [false, true, true]),
            // quarter turn about x: (x, z, −y)
            (2, true) => ([0, 2, 1], [false, false, true]),
            // (x, −z, y)
            (2, false) => ([0, 2, 1], [false, true, false]),
            // quarter turn about z: (−y, x, z)
            (0, true) => ([1, 0, 2], [true, false, false]),
            // (y, −x, z)
            _ => ([1, 0, 2], [false, true, false]),
        };
        Some(NetFrame { axis, neg })
    }

    /// Whether the field is already Y up.
    pub fn is_identity(&self) -> bool {
        *self == NetFrame::Y_UP
    }

    fn sign(&self, a: usize) -> f32 {
        if self.neg[a] {
            -1.0
        } else {
            1.0
        }
    }

    /// A field vector in the networks' frame.
    pub fn to_net(&self, v: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| self.sign(a) * v[self.axis[a]])
    }

    /// A network-frame vector back in the field's frame.
    pub fn from_net(&self, v: [f32; 3]) -> [f32; 3] {
        let mut out = [0f32; 3];
        for a in 0..3 {
            out[self.axis[a]] = self.sign(a) * v[a];
        }
        out
    }

    /// The per-axis `world/s → voxels/frame` factors `k` (field axes) as the factors of the
    /// network axes with the signs folded in: `sign·(u·k) = u·(sign·k)` exactly.
    fn net_factors(&self, k: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| self.sign(a) * k[self.axis[a]])
    }

    /// The field components feeding the network axes (a permutation of `v`).
    fn net_slices<'a>(&self, v: [&'a [f32]; 3]) -> [&'a [f32]; 3] {
        self.axis.map(|f| v[f])
    }

    /// For each network stencil slot (centre, −x, +x, −y, +y, −z, +z of the network's axes), the
    /// field stencil slot holding that neighbour: the neighbour above stays the neighbour above.
    fn stencil_slots(&self) -> [usize; 7] {
        let mut s = [0usize; 7];
        for a in 0..3 {
            let f = 1 + 2 * self.axis[a];
            let (minus, plus) = if self.neg[a] { (f + 1, f) } else { (f, f + 1) };
            s[1 + 2 * a] = minus;
            s[2 + 2 * a] = plus;
        }
        s
    }

    /// Turn the modifier's Δv rows (`dv[k·c + n]`, network axes) back into the field's axes.
    fn dv_from_net(&self, dv: &mut [f32], c: usize) {
        if self.is_identity() {
            return;
        }
        let mut net = [0f32; 3 * FLAKE_CHUNK];
        net[..3 * c].copy_from_slice(&dv[..3 * c]);
        for a in 0..3 {
            let (src, f) = (&net[a * c..(a + 1) * c], self.axis[a]);
            let dst = &mut dv[f * c..(f + 1) * c];
            if self.neg[a] {
                dst.iter_mut().zip(src).for_each(|(d, &x)| *d = -x);
            } else {
                dst.copy_from_slice(src);
            }
        }
    }
}

/// The Y-up frame `g` as a Z-up source (Blender) stores the same fire: turned a quarter about x,
/// field (X, Y, Z) = (x', −z', y') of `g`'s (x', y', z') — grids, velocities, box and transform
/// (for tests and comparisons of the up-axis handling).
pub fn turn_to_z_up(g: &FireFrame) -> FireFrame {
    use fireflakes_base::field::{IndexBox, Transform};
    let [nx, ny, nz] = g.dims.as_array();
    let (b, t) = (g.bbox.min, g.transform);
    let bbox = IndexBox::new(
        [b[0], -(b[2] + nz as i32 - 1), b[1]],
        [b[0] + nx as i32 - 1, -b[2], b[1] + ny as i32 - 1],
    );
    let transform = Transform {
        voxel_size: [t.voxel_size[0], t.voxel_size[2], t.voxel_size[1]],
        origin: [t.origin[0], -t.origin[2], t.origin[1]],
    };
    let dims = fireflakes_base::field::Dims::new([nx, nz, ny]);
    let grid = |src: &[f32], sign: f32| -> Vec<f32> {
        (0..src.len())
            .map(|n| {
                let [i, j, k] = dims.ijk(n);
                sign * src[g.dims.idx(i, k, nz - 1 - j)]
            })
            .collect()
    };
    FireFrame {
        frame: g.frame,
        bbox,
        dims,
        transform,
        density: grid(&g.density, 1.0),
        temperature: grid(&g.temperature, 1.0),
        vel: [
            grid(&g.vel[0], 1.0),
            grid(&g.vel[2], -1.0),
            grid(&g.vel[1], 1.0),
        ],
        flame: g.flame.as_deref().map(|f| grid(f, 1.0)),
        fuel: g.fuel.as_deref().map(|f| grid(f, 1.0)),
    }
}

#[derive(Default)]
struct BirthChunk {
    cand: Vec<u32>,
    p: Vec<f32>,
    births: Births,
    amount_r: Vec<f32>,
}

/// The generator as the birth stage.
pub struct NeuralBirth {
    pub model: Arc<Model>,
    pub mode: BirthMode,
    /// p(born) threshold of [`BirthMode::Classifier`] (default: the model's `birth_threshold`).
    pub threshold: f32,
    /// π of [`BirthMode::Prior`].
    pub prior: f32,
    /// The artist's `--amount` TH: a classified birth survives if r ≤ TH, r from
    /// `Counter(seed, frame, voxel, Stream::Amount)`.
    pub amount: f32,
    /// The kernel path; the generator runs on its f32 path ([`Isa::f32_path`]: births never
    /// depend on bf16).
    pub isa: Isa,
    /// The field's axes in the generator's (Y-up) frame: its velocity features are rotated.
    pub frame: NetFrame,
    work: Mutex<Vec<BirthChunk>>,
}

impl NeuralBirth {
    /// Classifier mode with the model's threshold, its prior (or 0.5) and amount 1.
    pub fn new(model: Arc<Model>) -> Self {
        let threshold = model.meta.birth_threshold;
        // the classifier mode never uses the prior; the prior mode takes it from the model only
        // through `model_prior`, which refuses a bad one
        let prior = model_prior(&model).ok().flatten().unwrap_or(0.5);
        NeuralBirth {
            model,
            mode: BirthMode::Classifier,
            threshold,
            prior,
            amount: 1.0,
            isa: Isa::detect(),
            frame: NetFrame::Y_UP,
            work: Mutex::new(Vec::new()),
        }
    }

    /// Check the values (named by their flags).
    pub fn validate(&self) -> Result<()> {
        if !(self.threshold > 0.0 && self.threshold < 1.0) {
            return Err(Error::param("birth_threshold", "must be in (0, 1)"));
        }
        if !(self.prior > 0.0 && self.prior < 1.0) {
            return Err(Error::param("birth_prior", "must be in (0, 1)"));
        }
        // a scale on the keyed amount after calibration may exceed 1 (r ≤ TH·a(f)·m)
        if !(self.amount >= 0.0 && self.amount.is_finite()) {
            return Err(Error::param("amount", "must be finite and ≥ 0"));
        }
        Ok(())
    }

    /// Whether the classifier (before `--amount`) makes voxel `key` a birth.
    #[inline]
    fn classified(&self, p: f32, seed: u64, frame: i64, key: u64) -> bool {
        match self.mode {
            BirthMode::Classifier => p > self.threshold,
            BirthMode::Prior => {
                let pi = self.prior;
                let num = p * pi;
                let q = num / (num + (1.0 - p) * (1.0 - pi));
                Counter::new(seed, frame, key, Stream::Birth).uniform() < q
            }
        }
    }

    /// Runs the generator over the frame in fixed voxel chunks; for every classified birth
    /// calls `on_birth(chunk, ijk, key)`.
    fn run_chunks(&self, ctx: &EmitContext, want_r: bool, spawn: bool) -> Vec<BirthChunk> {
        let f = ctx.cur;
        let n = f.len();
        let nchunks = n.div_ceil(VOXEL_CHUNK);
        let mut work = {
            let mut w = self.work.lock().unwrap_or_else(|e| e.into_inner());
            std::mem::take(&mut *w)
        };
        work.resize_with(nchunks, BirthChunk::default);
        // the velocity features in the network's axes (a permutation; signs folded into k)
        let k = self.frame.net_factors(to_vox(f, ctx.dt));
        let vel = self
            .frame
            .net_slices([&f.vel[0][..], &f.vel[1][..], &f.vel[2][..]]);
        let model = &*self.model;
        let isa = self.isa.f32_path();
        work.par_iter_mut().enumerate().for_each(|(c, ch)| {
            ch.cand.clear();
            ch.births.clear();
            ch.amount_r.clear();
            let lo = c * VOXEL_CHUNK;
            let hi = (lo + VOXEL_CHUNK).min(n);
            candidates(&f.density[lo..hi], lo as u32, &mut ch.cand);
            let m = ch.cand.len();
            if m == 0 {
                return;
            }
            ch.p.resize(m, 0.0);
            let cand = &ch.cand;
            let fill = |t0: usize, cnt: usize, buf: &mut [f32], s: usize| {
                for (j, &v) in cand[t0..t0 + cnt].iter().enumerate() {
                    let v = v as usize;
                    buf[j] = vel[0][v] * k[0];
                    buf[s + j] = vel[1][v] * k[1];
                    buf[2 * s + j] = vel[2][v] * k[2];
                    buf[3 * s + j] = f.temperature[v];
                    buf[4 * s + j] = f.density[v];
                }
            };
            kernels::with_thread_scratch(model.generator.max_width(), |sc| {
                model.infer(
                    Head::BirthProbability,
                    m,
                    &fill,
                    &mut ch.p,
                    &mut Exec::caller(sc).with_isa(isa),
                );
            });
            // the candidates rise: a row cursor instead of two divisions each
            let mut at = f.dims.cursor(lo);
            for (&v, &p) in ch.cand.iter().zip(&ch.p) {
                let ijk = at.ijk(v as usize);
                let key = voxel_key(crate::emit::global_index(f, ijk));
                if !self.classified(p, ctx.seed, ctx.frame, key) {
                    continue;
                }
                let r = Counter::new(ctx.seed, ctx.frame, key, Stream::Amount).uniform();
                // the frame's keyed amount and the mask scale the kept fraction (ember::emission)
                let scale = ctx.birth_scale(ijk);
                if want_r && scale > 0.0 {
                    ch.amount_r.push(r / scale);
                }
                if spawn && r <= self.amount * scale {
                    spawn_in_voxel(ctx, ijk, 1, &mut ch.births);
                }
            }
        });
        work
    }

    fn give_back(&self, work: Vec<BirthChunk>) {
        *self.work.lock().unwrap_or_else(|e| e.into_inner()) = work;
    }

    /// The ratios `r / (a(f)·m)` of every classified birth of this frame that the frame's amount
    /// and mask allow at all (in voxel order; `r` its `Stream::Amount` number), appended to `out`:
    /// with `amount = TH`, exactly the candidates with ratio ≤ TH are born (without keys or mask
    /// the ratio is `r`).
    pub fn amount_candidates(&self, ctx: &EmitContext, out: &mut Vec<f32>) {
        let work = self.run_chunks(ctx, true, false);
        for ch in &work {
            out.extend_from_slice(&ch.amount_r);
        }
        self.give_back(work);
    }
}

/// Appends `base + i` for every `i` with `density[i] > 0` (NaN is not), in rising order: the
/// generator's candidate voxels. Eight voxels at a time: a group with none (the empty air
/// around a fire) costs one test, a group of eight one block of indices; mixed groups go bit
/// by bit. The same indices as the plain loop (whose scan and pushes were the largest part of a
/// fireball frame's birth; BENCHMARKS.md, issue 14 wave 24).
fn candidates(density: &[f32], base: u32, out: &mut Vec<u32>) {
    let mut groups = density.chunks_exact(8);
    let mut at = base;
    for g in &mut groups {
        let mut m = 0u32;
        for (j, &rho) in g.iter().enumerate() {
            m |= u32::from(rho > 0.0) << j;
        }
        if m == 0xff {
            out.extend(at..at + 8);
        } else {
            while m != 0 {
                out.push(at + m.trailing_zeros());
                m &= m - 1;
            }
        }
        at += 8;
    }
    for (j, &rho) in groups.remainder().iter().enumerate() {
        if rho > 0.0 {
            out.push(at + j as u32);
        }
    }
}

impl Emitter for NeuralBirth {
    fn emit(&self, ctx: &EmitContext, out: &mut Births) {
        out.clear();
        let work = self.run_chunks(ctx, false, true);
        for ch in &work {
            out.append(&ch.births);
        }
        self.give_back(work);
    }
    /// The generator classifies the voxels of the current frame only.
    fn needs_prev(&self) -> bool {
        false
    }
}

/// The `--amount` that gives exactly `target` births, from the ratios of every classified
/// birth of the run ([`NeuralBirth::amount_candidates`] over the frames): the `target`-th smallest
/// ratio (when there are fewer candidates than `target`: 1, or the largest ratio if that is above
/// 1 — keyed amounts; 0 for `target = 0`). Returns (TH, candidates).
pub fn calibrate_amount(rs: &mut [f32], target: u64) -> (f32, usize) {
    let n = rs.len();
    if target == 0 {
        return (0.0, n);
    }
    if target as usize >= n {
        return (rs.iter().copied().fold(1.0, f32::max), n);
    }
    let t = target as usize - 1;
    let (_, th, _) = rs.select_nth_unstable_by(t, |a, b| a.total_cmp(b));
    (*th, n)
}

/// The velocity modifier as the advection stage.
pub struct NeuralAdvector {
    pub model: Arc<Model>,
    /// Rate at which a flake heats towards the fire temperature at its voxel, 1/s.
    pub heat_rate: f32,
    /// Radiative cooling, 1/s.
    pub cool_rate: f32,
    /// The modifier's kernel path (default: [`Kernel::Auto`] on this CPU).
    pub isa: Isa,
    /// The field's axes in the modifier's (Y-up) frame: the stencil and the flake velocity are
    /// rotated into it, Δv back.
    pub frame: NetFrame,
    /// The frame's halo-padded velocity field (rebuilt per frame, buffers kept).
    field: Mutex<VelField>,
    /// Whether the gather uses the padded field (`None`: when there are at least
    /// [`FIELD_FLAKES_PER_VOXEL`] flakes per padded voxel); the same bits either way on the f32
    /// paths.
    padded: Option<bool>,
    /// The physics method's motion coefficients. With [`AshMotion::Physics`], ash flakes
    /// (`state::ASH`, the ember life cycle) are not moved by the network, whose training never
    /// saw them: they move by the physics integrator with these coefficients (its temperature
    /// rates are `heat_rate` and `cool_rate` above), exactly as under `--method physics`
    /// (`ash_frame`).
    pub motion: MotionParams,
    /// Who moves ash flakes: the network ([`AshMotion::Network`], the default) or the physics
    /// integrator with [`Self::motion`] ([`AshMotion::Physics`], `--ash-motion physics`).
    pub ash_motion: AshMotion,
    /// The frame's packed field the ash flakes' physics moves sample (built only on a frame
    /// with ash; buffer kept).
    ash_field: Mutex<PackedField>,
}

/// Flakes per padded voxel from which the padded field pays for its build (one pass over the grid
/// per frame) against the clamped gather from the frame's own arrays (measured: bench at
/// 65×130×130, 10k flakes = 0.009 per voxel spent most of its time building the field).
pub const FIELD_FLAKES_PER_VOXEL: f64 = 1.0 / 16.0;

impl NeuralAdvector {
    pub fn new(model: Arc<Model>) -> Self {
        let m = crate::advect::MotionParams::default();
        NeuralAdvector {
            model,
            heat_rate: m.heat_rate,
            cool_rate: m.cool_rate,
            isa: Kernel::Auto.resolve().unwrap_or_else(|_| Isa::detect()),
            frame: NetFrame::Y_UP,
            field: Mutex::new(VelField::default()),
            padded: None,
            motion: m,
            ash_motion: AshMotion::Network,
            ash_field: Mutex::new(PackedField::default()),
        }
    }
}

/// One frame of an ash flake under the neural method: the physics method's own motion
/// (`PhysicsAdvector`: per substep the integrator, then the explicit ember terms with the
/// physics' weight, then the collision response), so ash moves exactly as under
/// `--method physics`. `extra` is the flake's wind + turbulence of the frame (held over the
/// substeps, as both methods do).
#[allow(clippy::too_many_arguments)]
#[inline(never)] // its own symbol in a profile (its cost per ash flake: BENCHMARKS.md)
fn ash_frame(
    m: &MotionParams,
    field: &PackedField,
    ctx: &AdvectContext,
    extra: [f32; 3],
    p: &mut [f32; 3],
    v: &mut [f32; 3],
    t: &mut f32,
    st: &mut u8,
) {
    let steps = ctx.substeps.max(1);
    let h = ctx.dt / steps as f32;
    for _ in 0..steps {
        let before = *v;
        let p0 = *p;
        m.substep(h, p, v, t, |x| field.sample(x));
        if let Some(f) = ctx.forces {
            let u = crate::ember::fire_velocity(ctx.fire, *p);
            f.kick(h, 0.5, p, v, before, u, extra, *st);
        }
        if let Some(c) = ctx.collider {
            c.resolve(h, p0, p, v, st);
        }
    }
}

/// The paper's modifier (24 inputs, every layer ≤ 32 wide) rewritten for the AMX gather: inputs in
/// the padded field's layout — stencil point `p` axis `a` at input `4p + a`, the flake velocity at
/// 28..31, inputs `4p + 3` and 31 unused (zero weights) — taking raw voxels/frame (the input
/// normalisation folded into layer 1: `W·diag(1/σ)`, `b − W·(μ/σ)`) and giving Δv in voxels/frame
/// (the output scale folded into the last layer: `σ·W`, `σ·b + μ`). The same function in exact
/// arithmetic; `None` for any other network.
///
/// The extended modifier (26 inputs) also takes its two temperatures in the unused slots, already
/// normalised by the gather (`(T − μ)/σ` in f32, then bf16: the mean is removed before the
/// rounding): the flake's at input 31, the fire's at its voxel in the centre point's fourth lane
/// (input 3). The local modifiers ([`ModifierArch::Local`], 30 inputs, and
/// [`ModifierArch::LocalExtended`], 32) take their 6 local inputs, normalised the same way, in the
/// fourth lanes of stencil points 1..6 (inputs 7, 11, …, 27): every one of the 32 inputs is used.
#[cfg(target_arch = "x86_64")]
fn tile_net(model: &Model) -> Option<amx::Net> {
    let m = &model.modifier;
    let (ni, no) = (&model.mod_in_norm, &model.mod_out_norm);
    let inputs = m.in_dim();
    let arch = ModifierArch::ALL
        .into_iter()
        .find(|a| a.inputs() == inputs)?;
    if arch != model.meta.modifier_inputs || m.out_dim() != 3 || ni.dim() != inputs || no.dim() != 3
    {
        return None;
    }
    let mut layers = m.layers.clone();
    let l0 = &m.layers[0];
    let r: Vec<f64> = ni.std.iter().map(|&s| (1.0 / s) as f64).collect();
    let mut first = fireflakes_nn::Dense::zeros(32, l0.out_dim);
    for o in 0..l0.out_dim {
        let mut shift = 0f64;
        for f in 0..24 {
            let col = if f < 21 {
                4 * (f / 3) + f % 3
            } else {
                28 + f - 21
            };
            let w = l0.weight(o, f) as f64 * r[f];
            first.w[o * 32 + col] = w as f32;
            shift += w * ni.mean[f] as f64;
        }
        if arch.has_temperatures() {
            // normalised by the gather: the weights as they are
            first.w[o * 32 + TILE_FLAKE_T] = l0.weight(o, 24);
            first.w[o * 32 + TILE_FIRE_T] = l0.weight(o, 25);
        }
        if arch.has_local() {
            let base = local_base(arch);
            for j in 0..6 {
                first.w[o * 32 + tile_local_col(j)] = l0.weight(o, base + j);
            }
        }
        first.b[o] = (l0.b[o] as f64 - shift) as f32;
    }
    layers[0] = first;
    let last = layers.last_mut()?;
    for o in 0..3 {
        let (mu, s) = (no.mean[o] as f64, no.std[o] as f64);
        for i in 0..last.in_dim {
            let w = &mut last.w[o * last.in_dim + i];
            *w = (*w as f64 * s) as f32;
        }
        last.b[o] = (last.b[o] as f64 * s + mu) as f32;
    }
    amx::Net::new(&fireflakes_nn::Mlp { layers })
}

/// The folded network's inputs of the extended modifier's flake temperature (row 15, high half) and
/// fire temperature (the centre point's fourth lane: row 1, high half).
#[cfg(target_arch = "x86_64")]
const TILE_FLAKE_T: usize = 31;
#[cfg(target_arch = "x86_64")]
const TILE_FIRE_T: usize = 3;

/// The folded network's input of local input `j` (0..6): the fourth lane of stencil point `j + 1`.
#[cfg(target_arch = "x86_64")]
const fn tile_local_col(j: usize) -> usize {
    4 * (j + 1) + 3
}

/// The local inputs of 16 consecutive flakes (the group `n / 16` of flake `n`), one row of 16 per
/// input: flake `n`'s input `j` is `tile[n / 16][j][n % 16]` (what the vector loops load and store
/// as they are; no loop transposes).
type LocTile = [[f32; 16]; 6];

/// The first of a local modifier's 6 local inputs: after the paper's 24 and the temperatures.
fn local_base(arch: ModifierArch) -> usize {
    if arch.has_temperatures() {
        26
    } else {
        24
    }
}

/// The local inputs ([`local_inputs`]' definition) of `c` flakes at `p`, in the network's axes
/// (offset components permuted and signed, the velocity × `kn`), into `out`, read from where the
/// stencil reads: the padded field (`src` padded; its f32 form, or its bf16 words when `bf16`, the
/// AMX path) or the frame's arrays (× `kn` at the read, bf16-rounded when `bf16`: the padded
/// words' values). The local coordinate is the padded field's (`p·inv_h − off`,
/// [`VelField::axis_voxel`]'s arithmetic), so the offset is measured from the voxel the gather
/// reads. The 8 trilinear corners are those of [`FireFrame::sample_vel`] with the same weights
/// summed in the same order: the padded field's halo repeats the faces, so the padded corner
/// `i0 + 1` is the clamped corner `min(i0 + 1, d − 1)` bit for bit. What differs from
/// [`local_inputs`] is only where `k` is applied (`Σ w·(u·k)` here, `(Σ w·u)·k` there: rounding),
/// and on AMX the bf16 corners.
///
/// Returns how many flakes the AVX-512 loop did (a multiple of 16 from the start; 0 without it).
/// With `vox = Some((pad, lin))` it also wrote their padded and unpadded voxels
/// ([`VelField::voxels`]' integers: it computes the same voxel per axis anyway), and the caller
/// runs [`VelField::voxels`] on the rest.
#[allow(clippy::too_many_arguments)]
fn local_rows(
    src: Src,
    field: &VelField,
    frame: NetFrame,
    kn: [f32; 3],
    bf16: bool,
    vector: bool,
    p: [&[f32]; 3],
    c: usize,
    out: &mut [LocTile],
    vox: Option<(&mut [u32], &mut [u32])>,
) -> usize {
    let unbf = |x: u64| f32::from_bits(((x & 0xffff) as u32) << 16);
    let round = |x: f32| f32::from_bits((vfield::bf16(x) as u32) << 16);
    // the AVX-512 loop on the padded field (the same bits), the scalar one on the rest
    let mut n0 = 0;
    #[cfg(target_arch = "x86_64")]
    if let (true, Src::Padded(..)) = (vector && vfield::avx512f() && vector_fits(field), src) {
        // SAFETY: AVX-512F checked; the field holds the form `bf16` names (built for this
        // frame); the slices hold c flakes
        n0 = unsafe { local_rows_avx512(field, frame, bf16, p, c, out, vox) };
    } else if let (true, false, Src::Padded(..)) =
        (vector && vfield::avx2() && vector_fits(field), bf16, src)
    {
        // SAFETY: AVX2 checked; the field holds its f32 form (built for this frame, `bf16`
        // false); the slices hold c flakes
        n0 = unsafe { local_rows_avx2(field, frame, p, c, out, vox) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = vox;
    let _ = vector;
    let n = n0..c;
    match src {
        Src::Padded(..) if bf16 => {
            let bf = &field.bf[..];
            local_rows_from(field, frame, p, n, out, true, |i| {
                let w = bf[i];
                [unbf(w), unbf(w >> 16), unbf(w >> 32)]
            })
        }
        Src::Padded(..) => {
            let f4 = &field.f4[..];
            local_rows_from(field, frame, p, n, out, true, |i| {
                let v = f4[i];
                [v[0], v[1], v[2]]
            })
        }
        Src::Direct(_, vel, _) if bf16 => local_rows_from(field, frame, p, n, out, false, |i| {
            [0, 1, 2].map(|a| round(vel[a][i] * kn[a]))
        }),
        Src::Direct(_, vel, _) => local_rows_from(field, frame, p, n, out, false, |i| {
            [vel[0][i] * kn[0], vel[1][i] * kn[1], vel[2][i] * kn[2]]
        }),
    }
    n0
}

/// [`local_rows`] with the corner values of voxel index `i` (padded when `padded`, else the
/// frame's) from `read`, in the network's axes and voxels/frame.
#[inline(always)]
fn local_rows_from(
    field: &VelField,
    frame: NetFrame,
    p: [&[f32]; 3],
    range: std::ops::Range<usize>,
    out: &mut [LocTile],
    padded: bool,
    read: impl Fn(usize) -> [f32; 3],
) {
    let d = field.d;
    let dims = if padded { field.pd } else { d };
    let stride = [1, dims[0], dims[0] * dims[1]];
    let hi = d.map(|x| (x - 1) as f32);
    for n in range {
        let mut off = [0f32; 3];
        // per axis: the two corner indices' terms and the weight of the upper one
        let mut ix = [[0usize; 2]; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let x = p[a][n];
            let q = x * field.inv_h[a] - field.off[a];
            let vox = field.axis_voxel(a, x) as usize;
            // local_inputs: the offset clamped into the voxel (NaN → 0)
            let o = q - vox as f32;
            off[a] = if o.is_nan() { 0.0 } else { o.clamp(-0.5, 0.5) };
            // FireFrame::corners at vox + off: clamped to the centres (≥ 0, so floor is the
            // truncation: no libm call), the upper corner clamped into the box — in the padded
            // field the halo voxel i0 + 2 holds the face's value when i0 = d − 1
            let y = (vox as f32 + off[a]).clamp(0.0, hi[a]);
            let i0 = y as usize;
            f[a] = y - i0 as f32;
            ix[a] = if padded {
                [(i0 + 1) * stride[a], (i0 + 2) * stride[a]]
            } else {
                [i0 * stride[a], (i0 + 1).min(d[a] - 1) * stride[a]]
            };
        }
        let w = fireflakes_base::field::trilinear_weights(f);
        let mut s = [0f32; 3];
        for (m, wm) in w.iter().enumerate() {
            let v = read(ix[0][m & 1] + ix[1][(m >> 1) & 1] + ix[2][m >> 2]);
            s[0] += wm * v[0];
            s[1] += wm * v[1];
            s[2] += wm * v[2];
        }
        let o = frame.to_net(off);
        let t = &mut out[n / 16];
        for (j, x) in [o[0], o[1], o[2], s[0], s[1], s[2]].into_iter().enumerate() {
            t[j][n % 16] = x;
        }
    }
}

/// The padded field is within [`local_rows_avx512`]'s index arithmetic: its length in 32-bit
/// gather indices and every axis's last centre exact in f32. A larger field (a thin 1 × 11 × 2²⁴
/// box is under the default voxel budget) takes the scalar loop, which gives the same bits.
fn vector_fits(field: &VelField) -> bool {
    field.pd.iter().product::<usize>() < 1 << 29 && field.d.iter().all(|&x| x <= 1 << 24)
}

/// AVX-512 [`local_rows_from`] from the padded field (its bf16 words when `bf16`, else its f32
/// form), 16 flakes at a time: the same bits as the scalar loop (its arithmetic in its order, no
/// FMA; `max(q, 0)` maps NaN to 0 like `f32::max`, the unsigned truncation saturates, NaN offsets
/// masked to 0, `min`/`max` keep the scalar clamps' signed zeros). The bf16 corners are read by
/// 64-bit gathers (one voxel's word per lane, 8 lanes: half the loads of two 32-bit gathers) and
/// split into x, y, z by two `vpermt2d`. With `vox`, also the flakes' padded and unpadded voxels
/// ([`VelField::voxels`]' integers). Returns the flakes done (a multiple of 16); the caller's
/// scalar loop does the rest.
///
/// # Safety
/// AVX-512F; the field's form holds its padded length; `p` and `out` (and `vox`'s slices) hold
/// ≥ `c` flakes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn local_rows_avx512(
    field: &VelField,
    frame: NetFrame,
    bf16: bool,
    p: [&[f32]; 3],
    c: usize,
    out: &mut [LocTile],
    mut vox: Option<(&mut [u32], &mut [u32])>,
) -> usize {
    use std::arch::x86_64::*;
    let len = field.pd.iter().product::<usize>();
    assert!(if bf16 { field.bf.len() } else { field.f4.len() } >= len && len < 1 << 29);
    // every axis's last centre d − 1 exact in f32 (the clamp below relies on it: a larger axis
    // would round d − 1 up to d and its upper corner would fall outside the halo)
    assert!(field.d.iter().all(|&x| x <= 1 << 24));
    assert!(p.iter().all(|x| x.len() >= c) && 16 * out.len() >= c);
    assert!(vox
        .as_ref()
        .is_none_or(|(a, b)| a.len() >= c && b.len() >= c));
    // the unpadded strides of `lin`
    let dst = [1, field.d[0], field.d[0] * field.d[1]].map(|s| _mm512_set1_epi32(s as i32));
    // 32-bit elements 2n (x | y << 16) and 2n + 1 (z | w << 16) of the 64-bit lanes of two
    // registers (lanes 0..8, then 8..16)
    let (even, odd) = (
        _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0),
        _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1),
    );
    let inv = field.inv_h.map(|x| _mm512_set1_ps(x));
    let off = field.off.map(|x| _mm512_set1_ps(x));
    let (half, nhalf, z, one) = (
        _mm512_set1_ps(0.5),
        _mm512_set1_ps(-0.5),
        _mm512_setzero_ps(),
        _mm512_set1_ps(1.0),
    );
    let dmax = field.d.map(|x| _mm512_set1_epi32(x as i32 - 1));
    let hi = field.d.map(|x| _mm512_set1_ps((x - 1) as f32));
    let st = [1, field.pd[0], field.pd[0] * field.pd[1]];
    let stv = st.map(|s| _mm512_set1_epi32(s as i32));
    let one_i = _mm512_set1_epi32(1);
    let sgn = [0, 1, 2].map(|a| _mm512_set1_ps(frame.sign(a)));
    let high16 = _mm512_set1_epi32(0xffff_0000u32 as i32);
    let mut n = 0;
    while n + 16 <= c {
        let mut o = [z; 3];
        let mut f = [z; 3];
        let mut base = _mm512_setzero_si512();
        let (mut pad, mut lin) = (_mm512_setzero_si512(), _mm512_setzero_si512());
        for a in 0..3 {
            // SAFETY: n + 16 ≤ c ≤ p[a].len()
            let x = unsafe { _mm512_loadu_ps(p[a].as_ptr().add(n)) };
            let q = _mm512_sub_ps(_mm512_mul_ps(x, inv[a]), off[a]);
            // VelField::axis_voxel
            let v = _mm512_min_epu32(
                _mm512_cvttps_epu32(_mm512_max_ps(_mm512_add_ps(q, half), z)),
                dmax[a],
            );
            let vf = _mm512_cvtepu32_ps(v);
            // VelField::voxels: Σ (v + 1)·padded stride, Σ v·stride (exact integers)
            pad = _mm512_add_epi32(pad, _mm512_mullo_epi32(_mm512_add_epi32(v, one_i), stv[a]));
            lin = _mm512_add_epi32(lin, _mm512_mullo_epi32(v, dst[a]));
            let d = _mm512_sub_ps(q, vf);
            let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(d, d);
            o[a] = _mm512_mask_mov_ps(_mm512_max_ps(_mm512_min_ps(d, half), nhalf), nan, z);
            let y = _mm512_max_ps(_mm512_min_ps(_mm512_add_ps(vf, o[a]), hi[a]), z);
            let i0 = _mm512_cvttps_epu32(y);
            f[a] = _mm512_sub_ps(y, _mm512_cvtepu32_ps(i0));
            base = _mm512_add_epi32(
                base,
                _mm512_mullo_epi32(_mm512_add_epi32(i0, one_i), stv[a]),
            );
        }
        let g = f.map(|x| _mm512_sub_ps(one, x));
        let mut s = [z; 3];
        for m in 0..8 {
            let (bx, by, bz) = (m & 1, (m >> 1) & 1, m >> 2);
            let w = _mm512_mul_ps(
                _mm512_mul_ps(
                    if bx == 1 { f[0] } else { g[0] },
                    if by == 1 { f[1] } else { g[1] },
                ),
                if bz == 1 { f[2] } else { g[2] },
            );
            let idx = _mm512_add_epi32(
                base,
                _mm512_set1_epi32((bx * st[0] + by * st[1] + bz * st[2]) as i32),
            );
            // SAFETY: every corner is a padded voxel (i0 + 1 ≤ d and i0 + 2 ≤ d + 1 per axis) of
            // a form holding the padded length (asserted)
            let v = unsafe {
                if bf16 {
                    let ptr = field.bf.as_ptr();
                    let lo = _mm512_i32gather_epi64::<8>(_mm512_castsi512_si256(idx), ptr.cast());
                    let hi = _mm512_i32gather_epi64::<8>(
                        _mm512_extracti64x4_epi64::<1>(idx),
                        ptr.cast(),
                    );
                    let xy = _mm512_permutex2var_epi32(lo, even, hi);
                    let zw = _mm512_permutex2var_epi32(lo, odd, hi);
                    [
                        _mm512_castsi512_ps(_mm512_slli_epi32::<16>(xy)),
                        _mm512_castsi512_ps(_mm512_and_si512(xy, high16)),
                        _mm512_castsi512_ps(_mm512_slli_epi32::<16>(zw)),
                    ]
                } else {
                    let ptr = field.f4.as_ptr() as *const f32;
                    let i4 = _mm512_slli_epi32::<2>(idx);
                    [0, 1, 2].map(|c| {
                        _mm512_i32gather_ps::<4>(
                            _mm512_add_epi32(i4, _mm512_set1_epi32(c)),
                            ptr.cast(),
                        )
                    })
                }
            };
            for c in 0..3 {
                s[c] = _mm512_add_ps(s[c], _mm512_mul_ps(w, v[c]));
            }
        }
        if let Some((pv, lv)) = vox.as_mut() {
            // SAFETY: n + 16 ≤ c ≤ their lengths (asserted)
            unsafe {
                _mm512_storeu_si512(pv.as_mut_ptr().add(n) as *mut _, pad);
                _mm512_storeu_si512(lv.as_mut_ptr().add(n) as *mut _, lin);
            }
        }
        // n is a multiple of 16: the group's rows as they are
        let t = &mut out[n / 16];
        for a in 0..3 {
            // SAFETY: 16 floats each
            unsafe {
                _mm512_storeu_ps(t[a].as_mut_ptr(), _mm512_mul_ps(sgn[a], o[frame.axis[a]]));
                _mm512_storeu_ps(t[3 + a].as_mut_ptr(), s[a]);
            }
        }
        n += 16;
    }
    n
}

/// 8 flakes' `[x, y, z, _]` (one 128-bit vector each) as the rows x, y, z of 8 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn transpose8x3(r: [std::arch::x86_64::__m128; 8]) -> [std::arch::x86_64::__m256; 3] {
    use std::arch::x86_64::*;
    // q[i] = [flake i | flake i + 4]
    let q = [
        _mm256_set_m128(r[4], r[0]),
        _mm256_set_m128(r[5], r[1]),
        _mm256_set_m128(r[6], r[2]),
        _mm256_set_m128(r[7], r[3]),
    ];
    let (t0, t1) = (
        _mm256_unpacklo_ps(q[0], q[1]),
        _mm256_unpacklo_ps(q[2], q[3]),
    );
    let (t2, t3) = (
        _mm256_unpackhi_ps(q[0], q[1]),
        _mm256_unpackhi_ps(q[2], q[3]),
    );
    [
        _mm256_shuffle_ps::<0x44>(t0, t1),
        _mm256_shuffle_ps::<0xee>(t0, t1),
        _mm256_shuffle_ps::<0x44>(t2, t3),
    ]
}

/// AVX2 [`local_rows_from`] from the padded field's f32 form, 8 flakes at a time and 16 per
/// step (so the count done is a multiple of 16): the per-axis arithmetic of
/// [`local_rows_avx512`] on 8 lanes (the same bits as the scalar loop: its operations in its
/// order, no FMA; the unsigned truncation of `VelField::axis_voxel` as a float clamp to
/// `d − 1` before a signed one, the same integer), then each flake's 8 corners as 128-bit
/// `(x, y, z, 0)` loads summed with `w·v` per lane (the scalar loop's sum, lane by lane), and
/// the 8 sums transposed into the rows. With `vox`, also the flakes' padded and unpadded voxels.
/// Returns the flakes done.
///
/// # Safety
/// AVX2; the field's f32 form holds its padded length; `p` and `out` (and `vox`'s slices) hold
/// ≥ `c` flakes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn local_rows_avx2(
    field: &VelField,
    frame: NetFrame,
    p: [&[f32]; 3],
    c: usize,
    out: &mut [LocTile],
    mut vox: Option<(&mut [u32], &mut [u32])>,
) -> usize {
    use std::arch::x86_64::*;
    let len = field.pd.iter().product::<usize>();
    assert!(field.f4.len() >= len && len < 1 << 29);
    assert!(field.d.iter().all(|&x| x <= 1 << 24));
    assert!(p.iter().all(|x| x.len() >= c) && 16 * out.len() >= c);
    assert!(vox
        .as_ref()
        .is_none_or(|(a, b)| a.len() >= c && b.len() >= c));
    let dst = [1, field.d[0], field.d[0] * field.d[1]].map(|s| _mm256_set1_epi32(s as i32));
    let inv = field.inv_h.map(|x| _mm256_set1_ps(x));
    let off = field.off.map(|x| _mm256_set1_ps(x));
    let (half, nhalf, z) = (
        _mm256_set1_ps(0.5),
        _mm256_set1_ps(-0.5),
        _mm256_setzero_ps(),
    );
    let one = _mm256_set1_ps(1.0);
    // d − 1 exact in f32 (asserted): the clamp of the voxel before the truncation
    let hi = field.d.map(|x| _mm256_set1_ps((x - 1) as f32));
    let st = [1, field.pd[0], field.pd[0] * field.pd[1]];
    let stv = st.map(|s| _mm256_set1_epi32(s as i32));
    let one_i = _mm256_set1_epi32(1);
    let sgn = [0, 1, 2].map(|a| _mm256_set1_ps(frame.sign(a)));
    let f4 = field.f4.as_ptr();
    // the corner offsets in voxels: +x by +1, the rest by row / plane pointers
    let (sy, sz) = (st[1], st[2]);
    let mut n = 0;
    while n + 16 <= c {
        for h in [n, n + 8] {
            let mut o = [z; 3];
            let mut f = [z; 3];
            let mut base = _mm256_setzero_si256();
            let (mut pad, mut lin) = (_mm256_setzero_si256(), _mm256_setzero_si256());
            for a in 0..3 {
                // SAFETY: h + 8 ≤ c ≤ p[a].len()
                let x = unsafe { _mm256_loadu_ps(p[a].as_ptr().add(h)) };
                let q = _mm256_sub_ps(_mm256_mul_ps(x, inv[a]), off[a]);
                // VelField::axis_voxel: max(q + ½, 0) (NaN → 0), truncated, min d − 1; the
                // clamp to d − 1 in f32 first (exact) gives the same integer as the unsigned
                // truncation's saturation then min
                let qv = _mm256_min_ps(_mm256_max_ps(_mm256_add_ps(q, half), z), hi[a]);
                let v = _mm256_cvttps_epi32(qv);
                let vf = _mm256_cvtepi32_ps(v);
                pad = _mm256_add_epi32(pad, _mm256_mullo_epi32(_mm256_add_epi32(v, one_i), stv[a]));
                lin = _mm256_add_epi32(lin, _mm256_mullo_epi32(v, dst[a]));
                let d = _mm256_sub_ps(q, vf);
                let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(d, d);
                let cl = _mm256_max_ps(_mm256_min_ps(d, half), nhalf);
                o[a] = _mm256_andnot_ps(nan, cl);
                let y = _mm256_max_ps(_mm256_min_ps(_mm256_add_ps(vf, o[a]), hi[a]), z);
                let i0 = _mm256_cvttps_epi32(y);
                f[a] = _mm256_sub_ps(y, _mm256_cvtepi32_ps(i0));
                base = _mm256_add_epi32(
                    base,
                    _mm256_mullo_epi32(_mm256_add_epi32(i0, one_i), stv[a]),
                );
            }
            let g = f.map(|x| _mm256_sub_ps(one, x));
            let mut w = [[0f32; 8]; 8];
            for (m, wm) in w.iter_mut().enumerate() {
                let (bx, by, bz) = (m & 1, (m >> 1) & 1, m >> 2);
                let v = _mm256_mul_ps(
                    _mm256_mul_ps(
                        if bx == 1 { f[0] } else { g[0] },
                        if by == 1 { f[1] } else { g[1] },
                    ),
                    if bz == 1 { f[2] } else { g[2] },
                );
                // SAFETY: 8 floats
                unsafe { _mm256_storeu_ps(wm.as_mut_ptr(), v) };
            }
            let mut bi = [0u32; 8];
            // SAFETY: 8 u32
            unsafe { _mm256_storeu_si256(bi.as_mut_ptr() as *mut _, base) };
            // (loops, not closures: a closure would not inherit the target feature)
            let mut s = [_mm_setzero_ps(); 8];
            for (i, acc) in s.iter_mut().enumerate() {
                // SAFETY: every corner is a padded voxel (i0 + 1 ≤ d and i0 + 2 ≤ d + 1 per
                // axis) of the f32 form (asserted to hold the padded length)
                unsafe {
                    let p0 = f4.add(bi[i] as usize) as *const f32;
                    let rows = [p0, p0.add(4 * sy), p0.add(4 * sz), p0.add(4 * (sy + sz))];
                    for (m, wm) in w.iter().enumerate() {
                        let v = _mm_loadu_ps(rows[m >> 1].add(4 * (m & 1)));
                        *acc = _mm_add_ps(*acc, _mm_mul_ps(_mm_set1_ps(wm[i]), v));
                    }
                }
            }
            let sv = transpose8x3(s);
            if let Some((pv, lv)) = vox.as_mut() {
                // SAFETY: h + 8 ≤ c ≤ their lengths (asserted)
                unsafe {
                    _mm256_storeu_si256(pv.as_mut_ptr().add(h) as *mut _, pad);
                    _mm256_storeu_si256(lv.as_mut_ptr().add(h) as *mut _, lin);
                }
            }
            let t = &mut out[h / 16];
            let l = h % 16;
            for a in 0..3 {
                // SAFETY: lanes l..l + 8 of 16-float rows (l is 0 or 8)
                unsafe {
                    _mm256_storeu_ps(
                        t[a].as_mut_ptr().add(l),
                        _mm256_mul_ps(sgn[a], o[frame.axis[a]]),
                    );
                    _mm256_storeu_ps(t[3 + a].as_mut_ptr().add(l), sv[a]);
                }
            }
        }
        n += 16;
    }
    n
}

/// Samples per AMX call (the kernel's buffers stay in L1).
#[cfg(target_arch = "x86_64")]
const AMX_CALL: usize = 128;

/// A thread's buffers of the AMX gather: the A tiles of a chunk and the kernel's buffers.
#[cfg(target_arch = "x86_64")]
struct TileBufs {
    tiles: Vec<amx::Tile>,
    buf: amx::Buf,
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    static TILE_BUFS: std::cell::RefCell<Option<TileBufs>> = const { std::cell::RefCell::new(None) };
}

/// Where the gather reads the stencil: the padded field (7 reads at fixed offsets) or the frame's
/// own arrays (clamped neighbours, × k at the read: the same f32 values). Both in the network's
/// axes ([`NetFrame`]): components permuted, signs in `k`, neighbour slots permuted.
#[derive(Clone, Copy)]
enum Src<'a> {
    /// The field and the offsets of the network's stencil slots in it.
    Padded(&'a VelField, [isize; 7]),
    /// The frame, its velocity components in the network's order, the field slot of each
    /// network slot.
    Direct(&'a FireFrame, [&'a [f32]; 3], [usize; 7]),
}

impl Src<'_> {
    /// The 7 stencil voxels of a flake (the network's centre, −x, +x, −y, +y, −z, +z) in
    /// voxels/frame (f32), from its padded index `pad` or unpadded index `lin`.
    #[inline]
    fn stencil(&self, pad: u32, lin: u32, k: [f32; 3]) -> [[f32; 3]; 7] {
        match *self {
            Src::Padded(f, st) => {
                let ctr = pad as isize;
                // the padded index of an interior voxel ± one step stays inside the field
                st.map(|o| {
                    let v = f.f4[(ctr + o) as usize];
                    [v[0], v[1], v[2]]
                })
            }
            Src::Direct(fire, vel, slots) => direct_stencil(fire, vel, slots, lin, k),
        }
    }
}

/// The clamped 7-point stencil of unpadded voxel `lin` from the frame's arrays (components `vel`,
/// slots permuted by `slots`), × k.
#[inline]
fn direct_stencil(
    fire: &FireFrame,
    vel: [&[f32]; 3],
    slots: [usize; 7],
    lin: u32,
    k: [f32; 3],
) -> [[f32; 3]; 7] {
    let d = fire.dims.as_array();
    let (sy, sz) = (d[0], d[0] * d[1]);
    let lin = lin as usize;
    let (i, jj, kk) = (lin % d[0], (lin / d[0]) % d[1], lin / sz);
    let nb = [
        lin,
        lin - usize::from(i > 0),
        lin + usize::from(i + 1 < d[0]),
        lin - if jj > 0 { sy } else { 0 },
        lin + if jj + 1 < d[1] { sy } else { 0 },
        lin - if kk > 0 { sz } else { 0 },
        lin + if kk + 1 < d[2] { sz } else { 0 },
    ];
    slots.map(|f| {
        let m = nb[f];
        [vel[0][m] * k[0], vel[1][m] * k[1], vel[2][m] * k[2]]
    })
}

/// The [`ModifierArch::Local`] inputs of a flake at local coordinate `q` (voxel units, field
/// axes) whose voxel is `vox`: its offset from the voxel's centre, each component clamped into
/// −0.5..=0.5 (NaN → 0: a flake outside the box, or a NaN one, sits on the face of the voxel it is
/// clamped into, or at its centre), then the fire velocity trilinearly interpolated
/// ([`FireFrame::sample_vel`]) at that clamped position, × `k` (world/s → voxels/frame). Training
/// ([`crate::train::dataset::record_local_inputs`]) computes them with this function; inference
/// (`local_rows`) computes the same corners and weights from the field the stencil reads, with `k`
/// applied per corner (the same bits for k = 1, tested on every path, at the faces and outside).
pub fn local_inputs(fire: &FireFrame, q: [f32; 3], vox: [usize; 3], k: [f32; 3]) -> [f32; 6] {
    let off = [0, 1, 2].map(|a| {
        let o = q[a] - vox[a] as f32;
        if o.is_nan() {
            0.0
        } else {
            o.clamp(-0.5, 0.5)
        }
    });
    let u = fire.sample_vel([0, 1, 2].map(|a| vox[a] as f32 + off[a]));
    [
        off[0],
        off[1],
        off[2],
        u[0] * k[0],
        u[1] * k[1],
        u[2] * k[2],
    ]
}

/// The extended modifier's temperatures for the AMX gather: the chunk's flake temperatures, the
/// frame's temperature grid, and the (μ, 1/σ) of inputs 24 (flake) and 25 (fire).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct TileTemps<'a> {
    flake: &'a [f32],
    fire: &'a [f32],
    norm: [(f32, f32); 2],
}

/// The local modifiers' inputs for the AMX gather: the chunk's [`local_rows`] and the (μ, 1/σ)
/// of each.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct TileLocal<'a> {
    rows: &'a [LocTile],
    norm: [(f32, f32); 6],
}

/// The CPU has what [`gather_tile_avx512`] uses (AVX-512F/BW/BF16; cached by std).
#[cfg(target_arch = "x86_64")]
fn tile_gather_features() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512bf16")
}

/// Writes the AMX input tiles of `c` flakes, one 64-byte row per flake: words 0..6 = the 7 stencil
/// voxels' bf16 (x, y, z, 0) (the padded field's words as they are), word 7 = the flake velocity
/// in voxels/frame (x, y, z, 0). With `temps` (the extended modifier) the centre point's fourth
/// lane is the fire's normalised temperature at the flake's voxel (the padded field's fourth lane,
/// or computed the same way) and word 7's the flake's; the other points' fourth lanes stay 0, or
/// with `local` (the local modifiers) hold the 6 normalised local inputs. Rows past `c` in the
/// last tile are zero. Returns how many tiles the AVX-512 gather wrote (the rest: the scalar loop).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn gather_tiles(
    src: Src,
    pad: &[u32],
    lin: &[u32],
    v: [&[f32]; 3],
    k: [f32; 3],
    temps: Option<TileTemps>,
    local: Option<TileLocal>,
    c: usize,
    tiles: &mut [amx::Tile],
    vector: bool,
) -> usize {
    // `vector` asks for the AVX-512 gather; the CPU's features are checked here too, so this safe
    // function never runs it without them
    let vector = vector && tile_gather_features();
    let pair = |x: f32, y: f32| vfield::bf16(x) as u64 | (vfield::bf16(y) as u64) << 16;
    // the fourth lane (a temperature or 0) only at the centre
    const LOW48: u64 = (1 << 48) - 1;
    let mut vectored = 0;
    for (j, t) in tiles[..c.div_ceil(16)].iter_mut().enumerate() {
        let t = t.rows_mut();
        let n0 = 16 * j;
        let m = (c - n0).min(16);
        if let (true, 16, Src::Padded(field, st)) = (vector, m, src) {
            let r = n0..n0 + 16;
            let tf = temps.map(|tp| (&tp.flake[r.clone()], tp.norm[0].0, tp.norm[0].1));
            // the local inputs of this tile's 16 flakes (group j) and their (μ, 1/σ)
            let lanes = local.map(|l| (&l.rows[j], l.norm));
            // SAFETY: AVX-512F/BW/BF16 checked above (`vector`); 16 flakes in every slice.
            let done = unsafe {
                gather_tile_avx512(
                    &field.bf,
                    st,
                    &pad[r.clone()],
                    v.map(|x| &x[r.clone()]),
                    k,
                    tf,
                    lanes,
                    t,
                )
            };
            if done {
                vectored += 1;
                continue;
            }
        }
        for (s, row) in t[..m].iter_mut().enumerate() {
            let n = n0 + s;
            // the fourth lanes of points 1..6: the normalised local inputs, or 0
            let lane = |p: usize| -> f32 {
                local.map_or(0.0, |l| {
                    let (mu, r) = l.norm[p - 1];
                    (l.rows[n / 16][p - 1][n % 16] - mu) * r
                })
            };
            match src {
                Src::Padded(field, st) => {
                    let ctr = pad[n] as isize;
                    for (p, &o) in st.iter().enumerate() {
                        // the padded index of an interior voxel ± one step stays inside
                        let x = field.bf[(ctr + o) as usize];
                        row[p] = if p == 0 {
                            x
                        } else {
                            (x & LOW48) | (vfield::bf16(lane(p)) as u64) << 48
                        };
                    }
                }
                Src::Direct(fire, vel, slots) => {
                    let w0 = temps.map_or(0.0, |tp| {
                        let (mu, r) = tp.norm[1];
                        (tp.fire[lin[n] as usize] - mu) * r
                    });
                    for (p, w) in direct_stencil(fire, vel, slots, lin[n], k)
                        .iter()
                        .enumerate()
                    {
                        let l3 = if p == 0 { w0 } else { lane(p) };
                        row[p] = pair(w[0], w[1]) | pair(w[2], l3) << 32;
                    }
                }
            }
            let tf = temps.map_or(0.0, |tp| {
                let (mu, r) = tp.norm[0];
                (tp.flake[n] - mu) * r
            });
            row[7] = pair(v[0][n] * k[0], v[1][n] * k[1]) | pair(v[2][n] * k[2], tf) << 32;
        }
        for row in t[m..].iter_mut() {
            *row = [0; 8];
        }
    }
    vectored
}

/// A full tile of [`gather_tiles`] from the padded field with AVX-512: each flake's 7 stencil
/// words moved by one gather (the same bits), the velocity and flake-temperature pairs converted
/// by `vcvtneps2bf16` (the bits of `vfield::bf16`, tested in vfield); `lanes` (the local
/// modifiers: the tile's 16 flakes' 6 local inputs and their (μ, 1/σ)) normalised 16 flakes at a
/// time (sub then mul, the scalar loop's arithmetic), converted the same way and moved into the
/// fourth lanes of words 1..6 by one `vpermt2w`, one `vpermw` and one `vpternlogq`. Returns false
/// (nothing written) when an index would fall outside the field, so the checked scalar loop runs.
///
/// # Safety
/// AVX-512F, AVX-512BW and AVX-512 BF16 are available; every slice holds at least 16 values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn gather_tile_avx512(
    bf: &[u64],
    st: [isize; 7],
    pad: &[u32],
    v: [&[f32]; 3],
    k: [f32; 3],
    tf: Option<(&[f32], f32, f32)>,
    lanes: Option<(&LocTile, [(f32, f32); 6])>,
    t: &mut [[u64; 8]; 16],
) -> bool {
    use std::arch::x86_64::*;
    assert!(pad.len() >= 16 && v.iter().all(|x| x.len() >= 16));
    assert!(tf.is_none_or(|t| t.0.len() >= 16));
    let (omin, omax) = (st.iter().min().copied(), st.iter().max().copied());
    let (omin, omax) = (omin.unwrap_or(0), omax.unwrap_or(0));
    if bf.len() >= i32::MAX as usize || omin < i32::MIN as isize || omax > i32::MAX as isize {
        return false;
    }
    // SAFETY: 16 values in every slice (asserted); the gathers read indexes checked against the
    // field's length below; the stores write 64-byte rows of `t`.
    unsafe {
        let idx = _mm512_loadu_si512(pad.as_ptr() as *const _);
        let (lo, hi) = (
            _mm512_reduce_min_epu32(idx) as isize,
            _mm512_reduce_max_epu32(idx) as isize,
        );
        if lo + omin < 0 || hi + omax >= bf.len() as isize {
            return false;
        }
        let cv = |x: __m512| -> __m512i {
            _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(
                _mm512_cvtneps_pbh(x),
            ))
        };
        let vk = |a: usize| _mm512_mul_ps(_mm512_loadu_ps(v[a].as_ptr()), _mm512_set1_ps(k[a]));
        let r14 = _mm512_or_si512(cv(vk(0)), _mm512_slli_epi32::<16>(cv(vk(1))));
        let mut r15 = cv(vk(2));
        if let Some((tt, m, r)) = tf {
            // (t − m)·r: sub then mul, the scalar gather's arithmetic
            let x = _mm512_sub_ps(_mm512_loadu_ps(tt.as_ptr()), _mm512_set1_ps(m));
            let x = _mm512_mul_ps(x, _mm512_set1_ps(r));
            r15 = _mm512_or_si512(r15, _mm512_slli_epi32::<16>(cv(x)));
        }
        // word 7 of every flake: (r14, r15) as one u64
        let mut vel = [0u64; 16];
        let (w_lo, w_hi) = (
            _mm512_unpacklo_epi32(r14, r15),
            _mm512_unpackhi_epi32(r14, r15),
        );
        // unpack works per 128-bit lane: lo holds flakes 0,1 | 4,5 | 8,9 | 12,13, hi the others
        let first =
            _mm512_permutex2var_epi64(w_lo, _mm512_set_epi64(11, 10, 3, 2, 9, 8, 1, 0), w_hi);
        let second =
            _mm512_permutex2var_epi64(w_lo, _mm512_set_epi64(15, 14, 7, 6, 13, 12, 5, 4), w_hi);
        _mm512_storeu_si512(vel.as_mut_ptr() as *mut _, first);
        _mm512_storeu_si512(vel.as_mut_ptr().add(8) as *mut _, second);
        // the fourth lane of points 1..6 masked to 0; word 7 (the velocity, set before) kept
        let keep = _mm512_set_epi64(-1, LOW48_I, LOW48_I, LOW48_I, LOW48_I, LOW48_I, LOW48_I, -1);
        let offs = _mm512_set_epi64(
            0,
            st[6] as i64,
            st[5] as i64,
            st[4] as i64,
            st[3] as i64,
            st[2] as i64,
            st[1] as i64,
            st[0] as i64,
        );
        // the local inputs as bf16 words, 32 per register: [l0 | l1], [l2 | l3], [l4 | l5]
        let loc = lanes.map(|(l, norm)| {
            let h: [__m256i; 6] = std::array::from_fn(|j| {
                let x = _mm512_sub_ps(_mm512_loadu_ps(l[j].as_ptr()), _mm512_set1_ps(norm[j].0));
                let x = _mm512_mul_ps(x, _mm512_set1_ps(norm[j].1));
                std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(x))
            });
            [0, 2, 4].map(|j| _mm512_inserti64x4::<1>(_mm512_castsi256_si512(h[j]), h[j + 1]))
        });
        // flake s's input j goes to 16-bit element 4(j + 1) + 3 (the fourth lane of word j + 1):
        // elements 7, 11, 15, 19 ← elements s, 16 + s, 32 + s, 48 + s of the pair of registers
        // ([l0|l1], [l2|l3]) (one two-table `vpermt2w`), elements 23, 27 ← elements s, 16 + s of
        // [l4|l5] (one `vpermw`); one index vector (+ s per flake) for both
        let mut ix = [0i16; 32];
        for (e, v) in [(11, 16), (15, 32), (19, 48), (27, 16)] {
            ix[e] = v;
        }
        let ix = _mm512_loadu_si512(ix.as_ptr() as *const _);
        let masks: [__mmask32; 2] = [
            (1 << 7) | (1 << 11) | (1 << 15) | (1 << 19),
            (1 << 23) | (1 << 27),
        ];
        let base = bf.as_ptr();
        for (s, row) in t.iter_mut().enumerate() {
            let ip = _mm512_add_epi64(_mm512_set1_epi64(pad[s] as i64), offs);
            let g = _mm512_mask_i64gather_epi64::<8>(
                _mm512_setzero_si512(),
                0x7f,
                ip,
                base as *const _,
            );
            let w = _mm512_mask_set1_epi64(g, 0x80, vel[s] as i64);
            let w = if let Some(l) = loc {
                // the local inputs in the fourth lanes of words 1..6 (0 elsewhere)
                let i = _mm512_add_epi16(ix, _mm512_set1_epi16(s as i16));
                let x = _mm512_maskz_permutex2var_epi16(masks[0], l[0], i, l[1]);
                let x = _mm512_mask_permutexvar_epi16(x, masks[1], i, l[2]);
                // (w & keep) | x
                _mm512_ternarylogic_epi64::<0xEA>(w, keep, x)
            } else {
                _mm512_and_si512(w, keep)
            };
            _mm512_storeu_si512(row.as_mut_ptr() as *mut _, w);
        }
    }
    true
}

/// The low 48 bits (x, y, z of a stencil word) as an i64 lane.
#[cfg(target_arch = "x86_64")]
const LOW48_I: i64 = (1 << 48) - 1;

impl Advector for NeuralAdvector {
    /// Per substep: Δv = modifier(stencil(voxel of p), v) in voxels/frame; v += Δv; p += v·dt_sub.
    /// A per-frame model ([`ModifierStep::Frame`]) evaluates Δv once at the start of the frame and
    /// adds Δv / substeps before each substep's move.
    fn advect(&self, ctx: &AdvectContext, flakes: &mut Flakes) {
        let fire = ctx.fire;
        if fire.is_empty() {
            return;
        }
        let steps = ctx.substeps.max(1);
        let h = ctx.dt / steps as f32;
        // network evaluations per frame, and moves per evaluation
        // what the model's Δv spans: its file's `modifier_step`
        let (evals, moves) = match self.model.meta.modifier_step {
            ModifierStep::Substep => (steps, 1),
            ModifierStep::Frame => (1, steps),
        };
        let share = 1.0 / moves as f32;
        let k = to_vox(fire, ctx.dt);
        let kinv = k.map(|x| 1.0 / x);
        // the features in the network's (Y-up) axes, resolved once per frame: the components
        // permuted, the signs folded into the factors (exact), the neighbour slots permuted
        let frame = self.frame;
        let kn = frame.net_factors(k);
        let slots = frame.stencil_slots();
        let vel_net = frame.net_slices([&fire.vel[0][..], &fire.vel[1][..], &fire.vel[2][..]]);
        let model = &*self.model;
        // the extended modifier also sees the flake's and the fire's temperature
        let arch = model.meta.modifier_inputs;
        let extended = arch.has_temperatures();
        // the local modifiers also see the flake's offset in its voxel and the fire velocity there
        let local = arch.has_local();
        let isa = self.isa;
        // the vector voxel index / move on every path but the scalar reference (same bits)
        let vector = isa != Isa::Scalar;
        // the AMX path with the network prepared once per frame for the gathered tiles (else the
        // generic inference, which packs the network itself)
        #[cfg(target_arch = "x86_64")]
        let tnet = if isa == Isa::Amx {
            tile_net(model)
        } else {
            None
        };
        #[cfg(target_arch = "x86_64")]
        let tnet = tnet.as_ref();
        // the AVX-512 tile gather (the same bits as the scalar loop; `Isa::Amx` implies the CPU
        // has it, checked again here)
        #[cfg(target_arch = "x86_64")]
        let vector_gather = vector && tile_gather_features();
        #[cfg(not(target_arch = "x86_64"))]
        let tnet: Option<&()> = None;
        let mut guard = self.field.lock().unwrap_or_else(|e| e.into_inner());
        // a function of the flake count and the grid only (never of threads or chunking)
        let padded = self.padded.unwrap_or(
            flakes.len() as f64 >= VelField::padded_len(fire) as f64 * FIELD_FLAKES_PER_VOXEL,
        );
        // the extended modifier's (μ, 1/σ) of inputs 24 (flake temperature) and 25 (fire's),
        // the normalize_tile arithmetic
        let tnorm: [(f32, f32); 2] = if extended {
            let ni = &model.mod_in_norm;
            [24, 25].map(|f| (ni.mean[f], 1.0 / ni.std[f]))
        } else {
            [(0.0, 1.0); 2]
        };
        // the local modifiers' (μ, 1/σ) of their 6 local inputs (the AMX gather normalises them)
        #[cfg(target_arch = "x86_64")]
        let lnorm: [(f32, f32); 6] = if local {
            let ni = &model.mod_in_norm;
            let b = local_base(arch);
            std::array::from_fn(|j| (ni.mean[b + j], 1.0 / ni.std[b + j]))
        } else {
            [(0.0, 1.0); 6]
        };
        guard.geometry(fire);
        if padded {
            // the AMX gather of the extended modifier reads the fire temperature from the field
            let w = (extended && tnet.is_some())
                .then(|| (&fire.temperature[..], tnorm[1].0, tnorm[1].1));
            // one evaluation per frame (a per-frame model): only the rows and planes the
            // flakes' stencils read now (the rest is never read); several (per substep): the
            // flakes move between them, so the whole field
            if evals == 1 {
                let [rows, planes] = guard.flake_box(&flakes.py, &flakes.pz);
                guard.rebuild_box(fire, vel_net, kn, tnet.is_some(), w, rows, planes);
            } else {
                guard.rebuild(fire, vel_net, kn, tnet.is_some(), w);
            }
        }
        let field = &*guard;
        let src = if padded {
            let st = field.stencil();
            Src::Padded(field, slots.map(|f| st[f]))
        } else {
            Src::Direct(fire, vel_net, slots)
        };
        let width = model.modifier.max_width();
        let (heat, cool) = (self.heat_rate, self.cool_rate);
        let rate = heat + cool;
        let decay = (-rate * h).exp();
        let collider = ctx.collider;
        let forces = ctx.forces;
        // with `--ash-motion physics`, ash flakes (the ember life cycle's `state::ASH`) move by
        // the physics integrator, not by the network (its training never saw them;
        // docs/neural.md): the physics' packed field is built only on a frame that has ash, so a
        // run without ash does exactly what it did
        let ash_guard = (self.ash_motion == AshMotion::Physics
            && flakes
                .state
                .as_deref()
                .is_some_and(|s| s.iter().any(|&b| b & ASH != 0)))
        .then(|| {
            let mut g = self.ash_field.lock().unwrap_or_else(|e| e.into_inner());
            g.rebuild(fire);
            g
        });
        let ash_field: Option<&PackedField> = ash_guard.as_deref();
        let ash_motion = MotionParams {
            heat_rate: heat,
            cool_rate: cool,
            ..self.motion
        };
        let mv = if moves > 1 {
            // v_s = v0 + (s/m)·Δv for s = 1..=m: Σ v_s·h = h·(m·v0 + (m+1)/2·Δv)
            vfield::Move {
                k,
                kinv,
                h,
                moves,
                ramp: (moves as f32 + 1.0) * 0.5 * h,
                decay_m: decay.powi(moves as i32),
                heat,
                rate,
            }
        } else {
            vfield::Move {
                k,
                kinv,
                h,
                moves,
                ramp: h,
                decay_m: decay,
                heat,
                rate,
            }
        };
        let Flakes {
            px,
            py,
            pz,
            vx,
            vy,
            vz,
            temperature,
            age,
            state,
            ..
        } = flakes;
        let states =
            crate::ember::collide::state_chunks(state.as_deref_mut(), px.len(), FLAKE_CHUNK);
        (
            px.par_chunks_mut(FLAKE_CHUNK),
            py.par_chunks_mut(FLAKE_CHUNK),
            pz.par_chunks_mut(FLAKE_CHUNK),
            vx.par_chunks_mut(FLAKE_CHUNK),
            vy.par_chunks_mut(FLAKE_CHUNK),
            vz.par_chunks_mut(FLAKE_CHUNK),
            temperature.par_chunks_mut(FLAKE_CHUNK),
            age.par_chunks_mut(FLAKE_CHUNK),
            states.into_par_iter(),
        )
            .into_par_iter()
            .for_each(|(px, py, pz, vx, vy, vz, tt, age, mut st)| {
                CHUNK_BUFS.with(|cb| {
                    let c = px.len();
                    // this thread's buffers (every value read below is written first for this
                    // chunk: no zeroing per chunk)
                    let mut cb = cb.borrow_mut();
                    let ChunkBufs {
                        dv,
                        pad,
                        lin,
                        extra,
                        loc,
                    } = &mut *cb;
                    let (dv, pad, lin) = (&mut dv[..], &mut pad[..], &mut lin[..]);
                    // wind + turbulence at every flake, held over the frame's substeps
                    if let Some(f) = forces {
                        for n in 0..c {
                            extra[n] = f.air_extra([px[n], py[n], pz[n]]);
                        }
                    }
                    // this chunk's ash flakes at the start of the frame: the network's moves
                    // below pass them by (the closed-form pass moves them, then they are put
                    // back), the physics integrator moves them after
                    let ash: Vec<usize> = match (ash_field, st.as_deref()) {
                        (Some(_), Some(s)) => (0..c).filter(|&n| s[n] & ASH != 0).collect(),
                        _ => Vec::new(),
                    };
                    let ash_start: Vec<([f32; 3], [f32; 3], f32)> = ash
                        .iter()
                        .map(|&n| ([px[n], py[n], pz[n]], [vx[n], vy[n], vz[n]], tt[n]))
                        .collect();
                    let is_ash = |s: &Option<&mut [u8]>, n: usize| {
                        !ash.is_empty() && s.as_deref().is_some_and(|s| s[n] & ASH != 0)
                    };
                    for _ in 0..evals {
                        // the local inputs; their AVX-512 loop also gives the voxels of the
                        // flakes it does (the same integers)
                        let n0 = if local {
                            local_rows(
                                src,
                                field,
                                frame,
                                kn,
                                tnet.is_some(),
                                vector,
                                [&*px, &*py, &*pz],
                                c,
                                loc,
                                Some((&mut *pad, &mut *lin)),
                            )
                        } else {
                            0
                        };
                        // the voxel of every other flake (clamped into the box), padded and
                        // unpadded
                        field.voxels(
                            [&px[n0..], &py[n0..], &pz[n0..]],
                            &mut pad[n0..],
                            &mut lin[n0..],
                            vector,
                        );
                        let loc = &loc[..];
                        match tnet {
                            #[cfg(target_arch = "x86_64")]
                            Some(net) => TILE_BUFS.with(|b| {
                                // phase split: gather the whole chunk, then the network in calls
                                // of AMX_CALL samples (no tile is loaded right after its stores)
                                let mut b = b.borrow_mut();
                                let b = b.get_or_insert_with(|| TileBufs {
                                    tiles: vec![amx::Tile::ZERO; FLAKE_CHUNK / 16],
                                    buf: amx::Buf::new(AMX_CALL),
                                });
                                let v = frame.net_slices([&*vx, &*vy, &*vz]);
                                let temps = extended.then_some(TileTemps {
                                    flake: &*tt,
                                    fire: &fire.temperature,
                                    norm: tnorm,
                                });
                                let lt = local.then_some(TileLocal {
                                    rows: loc,
                                    norm: lnorm,
                                });
                                gather_tiles(
                                    src,
                                    pad,
                                    lin,
                                    v,
                                    kn,
                                    temps,
                                    lt,
                                    c,
                                    &mut b.tiles,
                                    vector_gather,
                                );
                                let mut t0 = 0;
                                while t0 < c {
                                    let m = (c - t0).min(AMX_CALL);
                                    amx::run_tiles(
                                        net,
                                        &b.tiles[t0 / 16..],
                                        m,
                                        &mut dv[t0..3 * c],
                                        c,
                                        &mut b.buf,
                                    );
                                    t0 += m;
                                }
                            }),
                            _ => kernels::with_thread_scratch(width, |sc| {
                                let fill = Stencil {
                                    src,
                                    pad,
                                    lin,
                                    v: frame.net_slices([&*vx, &*vy, &*vz]),
                                    k: kn,
                                    extended: extended.then_some((&*tt, &fire.temperature[..])),
                                    local: local.then_some(loc),
                                    vector,
                                };
                                model.infer(
                                    Head::DeltaV,
                                    c,
                                    &fill,
                                    &mut dv[..3 * c],
                                    &mut Exec::caller(sc).with_isa(isa),
                                );
                            }),
                        }
                        // Δv from the network's axes back into the field's (exact)
                        frame.dv_from_net(dv, c);
                        if forces.is_none() && collider.is_none() {
                            // no per-move terms: every move of a flake in closed form, one
                            // vectorisable pass (a per-substep model has one move per evaluation:
                            // the same arithmetic as the general loop below)
                            vfield::integrate(
                                &mv,
                                &fire.temperature,
                                &lin[..c],
                                &dv[..3 * c],
                                c,
                                [&mut *px, &mut *py, &mut *pz],
                                [&mut *vx, &mut *vy, &mut *vz],
                                &mut *tt,
                                vector,
                            );
                            continue;
                        }
                        if moves > 1 {
                            dv[..3 * c].iter_mut().for_each(|d| *d *= share);
                        }
                        for n in 0..c {
                            if is_ash(&st, n) {
                                continue;
                            }
                            // t relaxes towards heat·T/(heat+cool) (exact for frozen T)
                            let t_fire = fire.temperature[lin[n] as usize];
                            let eq = if rate > 0.0 {
                                heat * t_fire / rate
                            } else {
                                0.0
                            };
                            for _ in 0..moves {
                                let p0 = [px[n], py[n], pz[n]];
                                let v0 = [vx[n], vy[n], vz[n]];
                                // v (voxels/frame) += Δv, back to world/s
                                vx[n] = (vx[n] * k[0] + dv[n]) * kinv[0];
                                vy[n] = (vy[n] * k[1] + dv[c + n]) * kinv[1];
                                vz[n] = (vz[n] * k[2] + dv[2 * c + n]) * kinv[2];
                                px[n] += vx[n] * h;
                                py[n] += vy[n] * h;
                                pz[n] += vz[n] * h;
                                tt[n] = eq + (tt[n] - eq) * decay;
                                // after the network's Δv and the move: the explicit ember terms,
                                // then keep the flake outside obstacles
                                let mut p = [px[n], py[n], pz[n]];
                                let mut v = [vx[n], vy[n], vz[n]];
                                let mut b = st.as_deref().map_or(0, |s| s[n]);
                                if let Some(f) = forces {
                                    let u = crate::ember::fire_velocity(fire, p);
                                    f.kick(h, 1.0, &mut p, &mut v, v0, u, extra[n], b);
                                }
                                if let Some(col) = collider {
                                    col.resolve(h, p0, &mut p, &mut v, &mut b);
                                }
                                [px[n], py[n], pz[n]] = p;
                                [vx[n], vy[n], vz[n]] = v;
                                if let Some(s) = st.as_deref_mut() {
                                    s[n] = b;
                                }
                            }
                        }
                    }
                    if let Some(field) = ash_field {
                        for (&n, &(mut p, mut v, mut t)) in ash.iter().zip(&ash_start) {
                            let s = st.as_deref_mut().expect("ash has a state column");
                            let e = if forces.is_some() { extra[n] } else { [0.0; 3] };
                            ash_frame(
                                &ash_motion,
                                field,
                                ctx,
                                e,
                                &mut p,
                                &mut v,
                                &mut t,
                                &mut s[n],
                            );
                            [px[n], py[n], pz[n]] = p;
                            [vx[n], vy[n], vz[n]] = v;
                            tt[n] = t;
                        }
                    }
                    for a in age.iter_mut() {
                        *a += ctx.dt;
                    }
                })
            });
    }
}

/// A thread's per-chunk buffers of [`NeuralAdvector::advect`]: Δv (3 rows), the padded and
/// unpadded voxel of every flake, the held wind + turbulence, the local modifiers' local inputs.
struct ChunkBufs {
    dv: Vec<f32>,
    pad: Vec<u32>,
    lin: Vec<u32>,
    extra: Vec<[f32; 3]>,
    loc: Vec<LocTile>,
}

thread_local! {
    static CHUNK_BUFS: std::cell::RefCell<ChunkBufs> = std::cell::RefCell::new(ChunkBufs {
        dv: vec![0.0; 3 * FLAKE_CHUNK],
        pad: vec![0; FLAKE_CHUNK],
        lin: vec![0; FLAKE_CHUNK],
        extra: vec![[0.0; 3]; FLAKE_CHUNK],
        loc: vec![[[0.0; 16]; 6]; FLAKE_CHUNK / 16],
    });
}

/// The modifier's features of a chunk of flakes: the 7-point stencil of the fire velocity at each
/// flake's voxel (the padded field: the clamped neighbours, in voxels/frame) and the flake
/// velocity in voxels/frame; normalised in the same pass as the gather (the same arithmetic as
/// gathering, then [`fireflakes_nn::Normalizer::normalize_tile`]).
struct Stencil<'a> {
    src: Src<'a>,
    /// Padded and unpadded voxel of every flake.
    pad: &'a [u32],
    lin: &'a [u32],
    v: [&'a [f32]; 3],
    /// world/s → voxels/frame per axis.
    k: [f32; 3],
    /// The extended modifier's inputs 24/25: the flake's temperature and the fire's temperature
    /// (raw; normalised in the same pass as the gather like the other inputs).
    extended: Option<(&'a [f32], &'a [f32])>,
    /// The local modifiers' last 6 inputs of every flake ([`local_rows`], raw).
    local: Option<&'a [LocTile]>,
    /// Whether the AVX2 loop may run (every path but the scalar reference; the same bits).
    vector: bool,
}

impl Stencil<'_> {
    /// The features of flakes `t0..t0 + c`, each `(x − mr.0)·mr.1` (the `normalize_tile`
    /// arithmetic; `(0, 1)` pairs give the raw values exactly).
    #[inline]
    fn write(&self, t0: usize, c: usize, buf: &mut [f32], s: usize, mr: &[(f32, f32); 32]) {
        let base = if self.extended.is_some() { 26 } else { 24 };
        let k = self.k;
        let mut j0 = 0;
        #[cfg(target_arch = "x86_64")]
        if self.vector && vfield::avx2() && !vfield::avx512f() {
            // SAFETY: AVX2 checked; `buf` holds the features' rows at stride s ≥ c (the
            // Features contract), the sources hold t0 + c flakes
            j0 = unsafe { self.write_avx2(t0, c, buf, s, mr) };
        }
        for j in j0..c {
            let n = t0 + j;
            let w = self.src.stencil(self.pad[n], self.lin[n], k);
            for (p, v) in w.iter().enumerate() {
                for a in 0..3 {
                    let f = 3 * p + a;
                    buf[f * s + j] = (v[a] - mr[f].0) * mr[f].1;
                }
            }
            for a in 0..3 {
                let f = 21 + a;
                buf[f * s + j] = (self.v[a][n] * k[a] - mr[f].0) * mr[f].1;
            }
            if let Some((tt, temperature)) = self.extended {
                buf[24 * s + j] = (tt[n] - mr[24].0) * mr[24].1;
                buf[25 * s + j] = (temperature[self.lin[n] as usize] - mr[25].0) * mr[25].1;
            }
            if let Some(l) = self.local {
                for (i, row) in l[n / 16].iter().enumerate() {
                    let f = base + i;
                    buf[f * s + j] = (row[n % 16] - mr[f].0) * mr[f].1;
                }
            }
        }
    }
}

impl Stencil<'_> {
    /// [`Stencil::write`] of the padded field's f32 form, 8 flakes at a time (flakes
    /// `t0..t0 + 8·(c / 8)`, `t0` a multiple of 8; else nothing): each flake's 7 stencil voxels
    /// as 128-bit `(x, y, z, 0)` loads, transposed into rows of 8 flakes, then the scalar loop's
    /// `(x − μ)·r` (sub then mul) on 8 lanes; the velocity, temperatures and local inputs from
    /// their rows. The same bits as the scalar loop. Returns the flakes done (0 when the source
    /// is the frame's arrays or an index would leave the field or the temperature grid: the
    /// checked scalar loop runs).
    ///
    /// # Safety
    /// AVX2; `buf` holds the features' rows at stride `s ≥ c`; every source holds `t0 + c`
    /// flakes.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn write_avx2(
        &self,
        t0: usize,
        c: usize,
        buf: &mut [f32],
        s: usize,
        mr: &[(f32, f32); 32],
    ) -> usize {
        use std::arch::x86_64::*;
        let Src::Padded(field, st) = self.src else {
            return 0;
        };
        let m = c / 8 * 8;
        if m == 0 || !t0.is_multiple_of(8) || s < c {
            return 0;
        }
        let dim = if self.extended.is_some() { 26 } else { 24 }
            + if self.local.is_some() { 6 } else { 0 };
        assert!(buf.len() >= (dim - 1) * s + c);
        let r = t0..t0 + m;
        let (pad, lin) = (&self.pad[r.clone()], &self.lin[r.clone()]);
        let (omin, omax) = (
            st.iter().min().copied().unwrap_or(0),
            st.iter().max().copied().unwrap_or(0),
        );
        // two plain folds (they vectorise; one fold of a pair did not)
        let lo = pad.iter().fold(u32::MAX, |a, &x| a.min(x));
        let hi = pad.iter().fold(0, |a, &x| a.max(x));
        if lo as isize + omin < 0 || hi as isize + omax >= field.f4.len() as isize {
            return 0;
        }
        if let Some((tt, temp)) = self.extended {
            // the gather below takes i32 indices: a grid past 2^31 voxels takes the scalar loop
            if tt.len() < t0 + m
                || temp.len() > i32::MAX as usize
                || lin.iter().any(|&l| l as usize >= temp.len())
            {
                return 0;
            }
        }
        assert!(self.v.iter().all(|x| x.len() >= t0 + m));
        assert!(self.local.is_none_or(|l| 16 * l.len() >= t0 + m));
        // (loops and a macro, not closures: a closure would not inherit the target feature)
        let mut nr = [(_mm256_setzero_ps(), _mm256_setzero_ps()); 32];
        for (v, &(mu, r)) in nr.iter_mut().zip(mr) {
            *v = (_mm256_set1_ps(mu), _mm256_set1_ps(r));
        }
        macro_rules! norm {
            ($x:expr, $f:expr) => {
                _mm256_mul_ps(_mm256_sub_ps($x, nr[$f].0), nr[$f].1)
            };
        }
        let f4 = field.f4.as_ptr() as *const f32;
        let bp = buf.as_mut_ptr();
        let base = if self.extended.is_some() { 26 } else { 24 };
        let mut j = 0;
        while j < m {
            let n = t0 + j;
            // SAFETY: every stencil index is inside the f32 form (checked above); the stores
            // write columns j..j + 8 ≤ c of rows f < dim at stride s ≥ c; the loads read flakes
            // n..n + 8 ≤ t0 + m of every source (asserted or checked above)
            unsafe {
                let mut ctr = [f4; 8];
                for (i, q) in ctr.iter_mut().enumerate() {
                    *q = f4.add(4 * pad[j + i] as usize);
                }
                for (p, &o) in st.iter().enumerate() {
                    let mut v = [_mm_setzero_ps(); 8];
                    for (x, q) in v.iter_mut().zip(&ctr) {
                        *x = _mm_loadu_ps(q.offset(4 * o));
                    }
                    let rows = transpose8x3(v);
                    for (a, x) in rows.into_iter().enumerate() {
                        let f = 3 * p + a;
                        _mm256_storeu_ps(bp.add(f * s + j), norm!(x, f));
                    }
                }
                for a in 0..3 {
                    let f = 21 + a;
                    let x = _mm256_mul_ps(
                        _mm256_loadu_ps(self.v[a].as_ptr().add(n)),
                        _mm256_set1_ps(self.k[a]),
                    );
                    _mm256_storeu_ps(bp.add(f * s + j), norm!(x, f));
                }
                if let Some((tt, temp)) = self.extended {
                    _mm256_storeu_ps(
                        bp.add(24 * s + j),
                        norm!(_mm256_loadu_ps(tt.as_ptr().add(n)), 24),
                    );
                    let li = _mm256_loadu_si256(lin.as_ptr().add(j) as *const _);
                    let tf = _mm256_i32gather_ps::<4>(temp.as_ptr(), li);
                    _mm256_storeu_ps(bp.add(25 * s + j), norm!(tf, 25));
                }
                if let Some(l) = self.local {
                    let g = &l[n / 16];
                    for (i, row) in g.iter().enumerate() {
                        let f = base + i;
                        let x = _mm256_loadu_ps(row.as_ptr().add(n % 16));
                        _mm256_storeu_ps(bp.add(f * s + j), norm!(x, f));
                    }
                }
            }
            j += 8;
        }
        m
    }
}

impl fireflakes_nn::Features for Stencil<'_> {
    fn fill(&self, t0: usize, c: usize, buf: &mut [f32], stride: usize) {
        // x − 0 and · 1 are exact: the raw features
        self.write(t0, c, buf, stride, &[(0.0, 1.0); 32]);
    }

    fn fill_normalized(
        &self,
        norm: &fireflakes_nn::Normalizer,
        t0: usize,
        c: usize,
        buf: &mut [f32],
        stride: usize,
    ) {
        let dim = if self.extended.is_some() { 26 } else { 24 }
            + if self.local.is_some() { 6 } else { 0 };
        if norm.dim() != dim {
            self.fill(t0, c, buf, stride);
            norm.normalize_tile(buf, stride, c);
            return;
        }
        // the (mean, 1/std) pairs normalize_tile uses (past `dim`: unused)
        let mr: [(f32, f32); 32] = std::array::from_fn(|f| {
            if f < dim {
                (norm.mean[f], 1.0 / norm.std[f])
            } else {
                (0.0, 1.0)
            }
        });
        self.write(t0, c, buf, stride, &mr);
    }
}

/// Input normalisation and the NaN policy, applied to every frame after reading.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputPolicy {
    /// Factor on the temperature grid (mantaflow heat 0..1.75 → the tool's 0..~2.5 scale).
    pub temperature_scale: f32,
    /// Factor on the density grid.
    pub density_scale: f32,
    pub nan: NanPolicy,
}

impl Default for InputPolicy {
    fn default() -> Self {
        InputPolicy {
            temperature_scale: 1.0,
            density_scale: 1.0,
            nan: NanPolicy::Error,
        }
    }
}

/// What to do with NaN/Inf voxels (`--nan`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum NanPolicy {
    /// `Error::NonFinite` naming the file, the grid, the count and the first voxel (global index).
    #[default]
    Error,
    /// Replace them with 0.
    Zero,
}

fireflakes_base::choices!(NanPolicy { Error = "error": "stop, naming the file, grid, count and first voxel", Zero = "zero": "replace NaN/Inf voxels with 0" });

/// Apply the NaN policy (first, on the raw values) and the scales to a frame read from `path`:
/// [`crate::input_pass::prepare_input`] with velocity factor 1 (the maxima dropped).
pub fn apply_input_policy(
    fire: &mut FireFrame,
    path: &std::path::Path,
    pol: &InputPolicy,
) -> Result<()> {
    crate::input_pass::prepare_input(fire, path, pol, 1.0).map(drop)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emit::SpawnParams;
    use crate::pipeline::{step, Params, State};
    use fireflakes_firesim::plume::{plume_frame, PlumeParams};

    /// The grouped candidate scan gives the plain loop's indices: every length 0–40 (empty
    /// groups, full groups, a tail), densities with ±0, negatives, NaN, ±inf and subnormals.
    #[test]
    fn candidate_scan_is_the_plain_loop() {
        let vals = [
            0.0,
            -0.0,
            1.0,
            -1.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-40,
            0.5,
        ];
        let mut x = 0x2545_f491_4f6c_dd1du64;
        for len in 0..=40usize {
            for fill in [0.0, 0.3, 0.9, 1.0] {
                let d: Vec<f32> = (0..len)
                    .map(|_| {
                        x ^= x << 13;
                        x ^= x >> 7;
                        x ^= x << 17;
                        let u = (x >> 40) as f32 / (1u64 << 24) as f32;
                        if u < fill {
                            vals[(x % vals.len() as u64) as usize]
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let base = (len as u32) * 1000;
                let want: Vec<u32> = (0..len)
                    .filter(|&i| d[i] > 0.0)
                    .map(|i| base + i as u32)
                    .collect();
                let mut got = vec![7];
                candidates(&d, base, &mut got);
                assert_eq!(got[0], 7, "appends");
                assert_eq!(&got[1..], &want[..], "len {len} fill {fill}");
            }
        }
        // all positive: whole groups as blocks
        let mut got = Vec::new();
        candidates(&[2.0; 19], 5, &mut got);
        assert_eq!(got, (5..24).collect::<Vec<u32>>());
    }

    fn model() -> Arc<Model> {
        Arc::new(Model::untrained(7))
    }

    /// Fields past the AVX-512 local gather's index arithmetic take the scalar loop instead of
    /// reaching its asserts (a thin 1 × 11 × 2^24 box is under the default voxel budget).
    #[test]
    fn oversized_fields_leave_the_vector_local_gather() {
        let field = |d: [usize; 3]| VelField {
            d,
            pd: d.map(|x| x + 2),
            ..Default::default()
        };
        assert!(vector_fits(&field([65, 130, 130])));
        assert!(vector_fits(&field([1, 1, 1 << 24])));
        // 3 × 13 × (2^24 + 2) padded voxels ≥ 2^29
        assert!(!vector_fits(&field([1, 11, 1 << 24])));
        assert!(!vector_fits(&field([1, 1, (1 << 24) + 1])));
        // the largest cube under the limit and the first over it (≈ 812³ padded)
        assert!(vector_fits(&field([810, 810, 810])));
        assert!(!vector_fits(&field([812, 812, 812])));
    }

    fn run(threads: usize, amount: f32, frames: i64) -> State {
        run_on(
            threads,
            amount,
            frames,
            NeuralAdvector::new(model()).isa,
            model(),
        )
    }

    fn run_on(threads: usize, amount: f32, frames: i64, isa: Isa, m: Arc<Model>) -> State {
        let pp = PlumeParams::small();
        let mut birth = NeuralBirth::new(m.clone());
        birth.amount = amount;
        birth.isa = isa;
        let mut adv = NeuralAdvector::new(m);
        adv.isa = isa;
        let params = Params {
            seed: 5,
            ..Params::default()
        };
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let mut st = State::new();
                for f in 1..=frames {
                    step(&params, &mut st, plume_frame(&pp, f), &birth, &adv).unwrap();
                }
                st
            })
    }

    #[test]
    fn classifier_rule_matches_a_direct_evaluation() {
        let pp = PlumeParams::small();
        let fire = plume_frame(&pp, 3);
        let m = model();
        let birth = NeuralBirth::new(m.clone());
        let spawn = SpawnParams::default();
        let dt = 1.0 / 24.0;
        let ctx = EmitContext {
            frame: 3,
            seed: 1,
            dt,
            cur: &fire,
            prev: None,
            spawn: &spawn,
            amount: 1.0,
            mask: None,
        };
        let mut out = Births::new();
        birth.emit(&ctx, &mut out);
        // direct: every voxel with density > 0, features in voxels/frame, p > 0.5
        let k = dt / fire.voxel_size() as f32;
        let mut expect = Vec::new();
        for n in 0..fire.len() {
            if fire.density[n] > 0.0 {
                let x = [
                    fire.vel[0][n] * k,
                    fire.vel[1][n] * k,
                    fire.vel[2][n] * k,
                    fire.temperature[n],
                    fire.density[n],
                ];
                let mut p = [0f32];
                let mut sc = m.scratch();
                m.infer(
                    Head::BirthProbability,
                    1,
                    &fireflakes_nn::Soa::new(&x, 1),
                    &mut p,
                    &mut Exec::caller(&mut sc),
                );
                if p[0] > 0.5 {
                    expect.push(n as u32);
                }
            }
        }
        assert!(!expect.is_empty() && expect.len() < fire.len());
        assert_eq!(out.voxel, expect);
        // amount thins by exactly the r ≤ TH rule
        let mut rs = Vec::new();
        birth.amount_candidates(&ctx, &mut rs);
        assert_eq!(rs.len(), expect.len());
        let mut thin = NeuralBirth::new(m);
        thin.amount = 0.25;
        thin.emit(&ctx, &mut out);
        assert_eq!(out.len(), rs.iter().filter(|&&r| r <= 0.25).count());
        let (th, _) = calibrate_amount(&mut rs.clone(), 100);
        thin.amount = th;
        thin.emit(&ctx, &mut out);
        assert_eq!(out.len(), 100);
    }

    #[test]
    fn neural_run_is_identical_for_one_and_two_threads() {
        let a = run(1, 0.05, 8);
        let b = run(2, 0.05, 8);
        assert!(a.flakes.len() > 10, "{}", a.flakes.len());
        assert!(a.next_id > 100, "{}", a.next_id);
        assert_eq!(a.flakes, b.flakes);
        assert!(a.flakes.check());
        assert!(a.stats.iter().all(|s| s.born > 0));
        let fewer = run(1, 0.01, 8);
        assert!(fewer.stats[0].born < a.stats[0].born);
    }

    /// Under the ember life cycle an ash flake (`state::ASH`) moves by the physics integrator, not
    /// by the network: its position, velocity, temperature and state after a frame are those
    /// `PhysicsAdvector` gives it, bit for bit, with the explicit terms (wind, turbulence,
    /// gravity) on and off (the closed-form pass of a per-frame model), for a per-substep and a
    /// per-frame local-extended model on every kernel path, 1 and 2 threads; the burning flakes
    /// beside them get the bits they get when no flake is ash (the network's pass is theirs).
    #[test]
    fn ash_moves_by_the_physics_integrator_and_burning_flakes_keep_their_bits() {
        use crate::advect::PhysicsAdvector;
        use crate::ember::{EmberParams, Forces};
        let fire = plume_frame(&PlumeParams::small(), 6);
        let (lo, hi) = fire.world_bounds();
        let mut c = Counter::new(11, 0, 0, Stream::Training);
        let mut fl = Flakes::default();
        // three chunks, the last one partial; every third flake is ash
        let n = 2 * FLAKE_CHUNK + 300;
        for id in 0..n as u32 {
            fl.push(fireflakes_base::flakes::Flake {
                p: [0, 1, 2].map(|a| lo[a] + (hi[a] - lo[a]) * (0.1 + 0.8 * c.uniform())),
                v: [0, 1, 2].map(|_| c.normal()),
                temperature: 0.3 * c.uniform(),
                age: 0.0,
                life: 10.0,
                pscale: 0.01,
                id,
            });
        }
        fl.track_state();
        let mut burning = fl.clone();
        for (k, s) in fl.state.as_mut().unwrap().iter_mut().enumerate() {
            if k % 3 == 0 {
                *s = ASH;
            }
        }
        let m = MotionParams::default();
        let e = EmberParams {
            wind: [0.4, 0.0, -0.2],
            turbulence: 0.5,
            ..EmberParams::ember()
        };
        let windy = Forces::for_frame(&e, &m, 3, 0.25, true);
        assert!(windy.is_some());
        let mut per_frame = lively_model_with(5, 2, ModifierArch::LocalExtended);
        per_frame.meta.modifier_step = ModifierStep::Frame;
        let models = [Arc::new(lively_model(7, 3)), Arc::new(per_frame)];
        let physics = PhysicsAdvector::new(m);
        for forces in [windy.as_ref(), None] {
            let ctx = AdvectContext {
                frame: 6,
                seed: 3,
                dt: 1.0 / 24.0,
                substeps: 4,
                fire: &fire,
                collider: None,
                forces,
            };
            let mut want = fl.clone();
            physics.advect(&ctx, &mut want);
            for model in &models {
                for isa in Isa::available() {
                    let with = |ash_motion: AshMotion| {
                        let mut adv = NeuralAdvector::new(model.clone());
                        adv.isa = isa;
                        adv.ash_motion = ash_motion;
                        adv
                    };
                    let (adv, net_adv) = (with(AshMotion::Physics), with(AshMotion::Network));
                    let on_with = |adv: &NeuralAdvector, threads: usize, f: &Flakes| {
                        let mut f = f.clone();
                        rayon::ThreadPoolBuilder::new()
                            .num_threads(threads)
                            .build()
                            .unwrap()
                            .install(|| adv.advect(&ctx, &mut f));
                        f
                    };
                    let on = |threads: usize, f: &Flakes| on_with(&adv, threads, f);
                    let got = on(2, &fl);
                    assert_eq!(got, on(1, &fl), "{}: 1 vs 2 threads", isa.name());
                    let alone = on(2, &burning);
                    let what =
                        |k: usize| format!("{} forces {}, flake {k}", isa.name(), forces.is_some());
                    let bits = |f: &Flakes, k: usize| {
                        [
                            f.px[k],
                            f.py[k],
                            f.pz[k],
                            f.vx[k],
                            f.vy[k],
                            f.vz[k],
                            f.temperature[k],
                            f.age[k],
                        ]
                        .map(f32::to_bits)
                    };
                    for k in 0..n {
                        let (g, w) = if k % 3 == 0 {
                            (&want, "physics")
                        } else {
                            (&alone, "burning alone")
                        };
                        assert_eq!(bits(&got, k), bits(g, k), "{} vs {w}", what(k));
                        assert_eq!(got.state_of(k), g.state_of(k), "{}", what(k));
                    }
                    // the network does move the ash differently (the test can fail)
                    let k = (0..n)
                        .step_by(3)
                        .find(|&k| bits(&alone, k) != bits(&want, k));
                    assert!(k.is_some(), "{}", what(0));
                    // the default (`--ash-motion network`): the network moves the ash too, the
                    // burning flakes' bits are the same either way
                    let net = on_with(&net_adv, 2, &fl);
                    for k in 0..n {
                        if k % 3 != 0 {
                            assert_eq!(bits(&net, k), bits(&got, k), "network {}", what(k));
                        }
                    }
                    let k = k.unwrap();
                    assert_ne!(bits(&net, k), bits(&want, k), "network {}", what(k));
                }
            }
        }
        // a frame without ash does not build the physics' field, nor one with ash under the
        // default ash motion
        let ctx = AdvectContext {
            frame: 6,
            seed: 3,
            dt: 1.0 / 24.0,
            substeps: 4,
            fire: &fire,
            collider: None,
            forces: windy.as_ref(),
        };
        let mut adv = NeuralAdvector::new(models[0].clone());
        adv.advect(&ctx, &mut fl.clone());
        assert!(adv.ash_field.lock().unwrap().data.is_empty());
        adv.ash_motion = AshMotion::Physics;
        adv.advect(&ctx, &mut burning);
        assert!(adv.ash_field.lock().unwrap().data.is_empty());
        adv.advect(&ctx, &mut fl.clone());
        assert!(!adv.ash_field.lock().unwrap().data.is_empty());
    }

    /// An untrained model (`seed`) whose modifier moves flakes like a trained one: weights × 0.3,
    /// biases N(0, 0.05²) from the counter RNG (`noise`), output scale 0.05.
    fn lively_model(seed: u64, noise: u64) -> Model {
        lively_model_with(seed, noise, ModifierArch::Paper)
    }

    /// [`lively_model`] with the given modifier inputs.
    fn lively_model_with(seed: u64, noise: u64, arch: ModifierArch) -> Model {
        lively_model_sized(seed, noise, arch, &fireflakes_nn::paper_hidden())
    }

    /// [`lively_model_with`] with the given hidden layer sizes of the modifier.
    fn lively_model_sized(seed: u64, noise: u64, arch: ModifierArch, hidden: &[usize]) -> Model {
        let mut m = Model::untrained_with(seed, arch);
        m.modifier = fireflakes_nn::Mlp::he_init(&arch.dims_with(hidden), seed ^ 0x6d6f_6469);
        m.meta.modifier_arch = m.modifier.arch();
        let mut c = Counter::new(noise, 0, 0, Stream::Training);
        for l in &mut m.modifier.layers {
            l.w.iter_mut().for_each(|w| *w *= 0.3);
            l.b.iter_mut().for_each(|b| *b = c.normal() * 0.05);
        }
        m.mod_out_norm.std = vec![0.05; 3];
        m
    }

    /// Every kernel path: 1 and 2 threads give the same bytes; the f32 paths give the same bytes
    /// as each other; against the scalar path after 8 frames of a trained-looking model, f32
    /// positions are within 1e-3 voxel and AMX (bf16) positions within 0.5 voxel at the 99th
    /// percentile (bf16 keeps 8 bits; the error grows along the trajectory, perf notes: one frame
    /// ≤ 0.05 voxel) with the same births.
    #[test]
    fn every_kernel_path_is_thread_independent_and_close_to_scalar() {
        // the tests here that loop over the paths run this CPU's only: the others named
        Isa::name_the_paths_not_run(
            "the neural advection tests that loop over Isa::available() (and the AVX-512 \
             gathers and local rows)",
        );
        let m = lively_model(7, 3);
        let m = Arc::new(m);
        let scalar = run_on(1, 0.05, 8, Isa::Scalar, m.clone());
        assert!(scalar.flakes.len() > 50, "{}", scalar.flakes.len());
        let h = PlumeParams::small().voxel_size as f32;
        let mut f32_bytes = None;
        for isa in Isa::available() {
            let a = run_on(1, 0.05, 8, isa, m.clone());
            let b = run_on(2, 0.05, 8, isa, m.clone());
            assert_eq!(a.flakes, b.flakes, "{}: 1 vs 2 threads", isa.name());
            if matches!(isa, Isa::Avx2Fma | Isa::Avx512) {
                match &f32_bytes {
                    None => f32_bytes = Some(a.flakes.clone()),
                    Some(f) => assert_eq!(&a.flakes, f, "{} vs the other f32 path", isa.name()),
                }
            }
            assert_eq!(
                a.flakes.id,
                scalar.flakes.id,
                "{}: births differ",
                isa.name()
            );
            let mut d: Vec<f32> = (0..a.flakes.len())
                .map(|n| {
                    let dx = a.flakes.px[n] - scalar.flakes.px[n];
                    let dy = a.flakes.py[n] - scalar.flakes.py[n];
                    let dz = a.flakes.pz[n] - scalar.flakes.pz[n];
                    (dx * dx + dy * dy + dz * dz).sqrt() / h
                })
                .collect();
            d.sort_by(f32::total_cmp);
            let p99 = d[d.len() * 99 / 100];
            let bound = if isa.is_bf16() { 0.5 } else { 1e-3 };
            assert!(p99 <= bound, "{}: p99 |Δp| {p99} voxels", isa.name());
        }
    }

    /// Flakes inside, on the faces of the box, in and beyond the halo, and at ±inf/NaN positions
    /// or velocities: every path runs them (no panic, no out-of-bounds read), the f32 paths give
    /// the same bits as each other, and finite flakes are within the stated bounds of the scalar
    /// path (f32: 1e-5 relative; AMX: 0.05 voxel and 5 % of the velocity change, one frame),
    /// for a per-substep and a per-frame model, 1 and 2 threads, whole or cut into two calls;
    /// for the paper's 24-input modifier, the extended 26-input one and the local 30- and 32-input
    /// ones (all on AMX's gathered tiles).
    #[test]
    fn edge_halo_and_non_finite_flakes_agree_on_every_path() {
        let paper = fireflakes_nn::paper_hidden();
        for arch in ModifierArch::ALL {
            edge_halo_and_non_finite_flakes_agree_on_every_path_with(arch, &paper);
        }
        // other hidden sizes (`train --modifier-hidden`): one layer, two narrow ones, and one
        // wider than the AMX tiles (that path then runs the f32 inference)
        for (arch, hidden) in [
            (ModifierArch::Paper, &[12][..]),
            (ModifierArch::Extended, &[12]),
            (ModifierArch::LocalExtended, &[16, 8]),
            (ModifierArch::Local, &[40, 5]),
        ] {
            edge_halo_and_non_finite_flakes_agree_on_every_path_with(arch, hidden);
        }
    }

    /// [`edge_halo_and_non_finite_flakes_agree_on_every_path`] for one modifier architecture (the
    /// extended one also sees the flake's and the fire's temperature: the flakes' temperatures
    /// vary) and hidden layer sizes.
    fn edge_halo_and_non_finite_flakes_agree_on_every_path_with(
        arch: ModifierArch,
        hidden: &[usize],
    ) {
        let mut base = lively_model_sized(11, 4, arch, hidden);
        base.validate(&fireflakes_base::error::Subject::named("t"))
            .unwrap();
        let dim = arch.inputs();
        base.mod_in_norm.mean = (0..dim).map(|f| 0.1 * (f % 3) as f32).collect();
        base.mod_in_norm.std = (0..dim).map(|f| 0.5 + 0.05 * f as f32).collect();
        // the AMX path runs the gathered tiles for every layer up to 32 wide (not the generic
        // inference)
        #[cfg(target_arch = "x86_64")]
        assert_eq!(
            tile_net(&base).is_some(),
            hidden
                .iter()
                .all(|&w| w <= fireflakes_nn::kernels::amx::MAX_DIM),
            "{arch:?} {hidden:?}"
        );
        let fire = plume_frame(&PlumeParams::small(), 4);
        let h = fire.voxel_size() as f32;
        let (lo, hi) = fire.world_bounds();
        let mid = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
        let mut fl = Flakes::default();
        let push = |fl: &mut Flakes, p: [f32; 3], v: [f32; 3]| {
            let id = fl.len() as u32;
            fl.push(fireflakes_base::flakes::Flake {
                p,
                v,
                temperature: 0.2 + 0.013 * (id % 97) as f32,
                age: 0.0,
                life: 10.0,
                pscale: 0.01,
                id,
            });
        };
        for n in 0..1500 {
            // a grid through the box and 3 voxels beyond it on every side
            let u = [n % 17, (n / 17) % 11, (n / 187) % 9].map(|x| x as f32);
            let p = [0, 1, 2].map(|a| {
                let t = u[a] / [16.0, 10.0, 8.0][a];
                lo[a] - 3.0 * h + t * (hi[a] - lo[a] + 6.0 * h)
            });
            push(&mut fl, p, [0.1 * u[0], -0.05 * u[1], 0.2]);
        }
        for a in 0..3 {
            for x in [lo[a], hi[a], lo[a] - 0.5 * h, hi[a] + 0.5 * h, lo[a] + h] {
                let mut p = mid;
                p[a] = x;
                push(&mut fl, p, [0.0; 3]);
            }
        }
        let finite = fl.len();
        for x in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for a in 0..3 {
                let mut p = mid;
                p[a] = x;
                push(&mut fl, p, [0.0; 3]);
                let mut v = [0.0; 3];
                v[a] = x;
                push(&mut fl, mid, v);
            }
        }
        for step in [ModifierStep::Substep, ModifierStep::Frame] {
            let mut m = base.clone();
            m.meta.modifier_step = step;
            let m = Arc::new(m);
            let run_with = |isa: Isa, threads: usize, split: bool, padded: Option<bool>| {
                let mut adv = NeuralAdvector::new(m.clone());
                adv.isa = isa;
                adv.padded = padded;
                let ctx = AdvectContext {
                    frame: 4,
                    seed: 0,
                    dt: 1.0 / 24.0,
                    substeps: 4,
                    fire: &fire,
                    collider: None,
                    forces: None,
                };
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap()
                    .install(|| {
                        if split {
                            // the same flakes in two calls (chunk boundaries elsewhere)
                            let cut = 700;
                            let mut a = fl.select(&(0..cut).collect::<Vec<_>>());
                            let mut b = fl.select(&(cut..fl.len()).collect::<Vec<_>>());
                            adv.advect(&ctx, &mut a);
                            adv.advect(&ctx, &mut b);
                            a.extend_from(&b);
                            a
                        } else {
                            let mut f = fl.clone();
                            adv.advect(&ctx, &mut f);
                            f
                        }
                    })
            };
            // the padded field (forced: these few flakes would read the arrays directly)
            let run =
                |isa: Isa, threads: usize, split: bool| run_with(isa, threads, split, Some(true));
            let scalar = run(Isa::Scalar, 1, false);
            let bits = |f: &Flakes| -> Vec<u32> {
                [&f.px, &f.py, &f.pz, &f.vx, &f.vy, &f.vz, &f.temperature]
                    .iter()
                    .flat_map(|c| c.iter().map(|x| x.to_bits()))
                    .collect()
            };
            let mut f32_bits = None;
            for isa in Isa::available() {
                let a = run(isa, 1, false);
                // the direct gather from the frame's arrays gives the same bits on every path
                let direct = run_with(isa, 2, false, Some(false));
                assert_eq!(
                    bits(&a),
                    bits(&direct),
                    "{arch:?} {step:?} {}: padded vs direct",
                    isa.name()
                );
                for (t, split) in [(2, false), (2, true), (1, true)] {
                    let b = run(isa, t, split);
                    assert_eq!(
                        bits(&a),
                        bits(&b),
                        "{arch:?} {step:?} {}: {t} threads, split {split}",
                        isa.name()
                    );
                }
                if matches!(isa, Isa::Avx2Fma | Isa::Avx512) {
                    match &f32_bits {
                        None => f32_bits = Some(bits(&a)),
                        Some(f) => assert_eq!(&bits(&a), f, "{step:?} {}", isa.name()),
                    }
                }
                for n in 0..a.len() {
                    let (p, q) = (
                        [a.px[n], a.py[n], a.pz[n]],
                        [scalar.px[n], scalar.py[n], scalar.pz[n]],
                    );
                    if n >= finite {
                        // the non-finite flakes stay non-finite on every path
                        assert_eq!(
                            p.iter().all(|x| x.is_finite()),
                            q.iter().all(|x| x.is_finite()),
                            "{step:?} {} flake {n}: {p:?} vs {q:?}",
                            isa.name()
                        );
                        continue;
                    }
                    // the velocity change of the frame on the scalar path (world/s)
                    let dv_scale = [
                        scalar.vx[n] - fl.vx[n],
                        scalar.vy[n] - fl.vy[n],
                        scalar.vz[n] - fl.vz[n],
                    ]
                    .iter()
                    .fold(0f32, |m, d| m.max(d.abs()));
                    for a0 in 0..3 {
                        let e = (p[a0] - q[a0]).abs();
                        let (v, w) = (
                            [a.vx[n], a.vy[n], a.vz[n]][a0],
                            [scalar.vx[n], scalar.vy[n], scalar.vz[n]][a0],
                        );
                        if isa.is_bf16() {
                            assert!(
                                e <= 0.05 * h,
                                "{arch:?} {step:?} flake {n}: |Δp| {} voxels",
                                e / h
                            );
                            assert!(
                                (v - w).abs() <= 0.05 * dv_scale + 0.01 * h * 24.0,
                                "{arch:?} {step:?} flake {n}: v {v} vs {w}"
                            );
                        } else {
                            assert!(
                                e <= 1e-5 * (1.0 + q[a0].abs()),
                                "{step:?} {} flake {n}: {p:?} vs {q:?}",
                                isa.name()
                            );
                            assert!(
                                (v - w).abs() <= 1e-5 * (1.0 + w.abs()),
                                "{step:?} {} flake {n}",
                                isa.name()
                            );
                        }
                    }
                }
            }
        }
    }

    /// The padded field is built only in the rows and planes the flakes read: after a frame
    /// with flakes everywhere, a frame with fast flakes in a small box (and one NaN flake) gives
    /// the bits of the direct gather from that frame's arrays on every path (no stale voxel of
    /// the previous frame is read), for the paper's and the extended modifier once per frame and
    /// for a per-substep model (whose flakes leave the frame's starting box between
    /// evaluations).
    #[test]
    fn the_partly_rebuilt_field_never_reads_the_previous_frame() {
        let (a, b) = (
            plume_frame(&PlumeParams::small(), 2),
            plume_frame(&PlumeParams::small(), 6),
        );
        assert_eq!(a.dims, b.dims);
        let (lo, hi) = b.world_bounds();
        let flakes = |box_lo: f32, box_hi: f32, nan: bool| {
            let mut fl = Flakes::default();
            for n in 0..600u32 {
                let u = [n % 7, (n / 7) % 9, n / 63].map(|x| x as f32);
                let p = [0, 1, 2].map(|ax| {
                    let t = box_lo + (box_hi - box_lo) * u[ax] / [6.0, 8.0, 9.0][ax];
                    lo[ax] + t * (hi[ax] - lo[ax])
                });
                // fast: several voxels in the frame, so a per-substep model's later
                // evaluations read voxels outside the box of the frame's start
                fl.push(fireflakes_base::flakes::Flake {
                    p,
                    v: [0, 1, 2].map(|ax| [2.0, 3.0, -2.5][ax] * (hi[ax] - lo[ax])),
                    temperature: 0.3 + 0.01 * (n % 13) as f32,
                    age: 0.0,
                    life: 10.0,
                    pscale: 0.01,
                    id: n,
                });
            }
            if nan {
                let mut p = [0, 1, 2].map(|ax| 0.5 * (lo[ax] + hi[ax]));
                p[1] = f32::NAN;
                fl.push(fireflakes_base::flakes::Flake {
                    p,
                    v: [0.0; 3],
                    temperature: 0.5,
                    age: 0.0,
                    life: 10.0,
                    pscale: 0.01,
                    id: 600,
                });
            }
            fl
        };
        let ctx = |fire| AdvectContext {
            frame: 4,
            seed: 0,
            dt: 1.0 / 24.0,
            substeps: 4,
            fire,
            collider: None,
            forces: None,
        };
        let bits = |f: &Flakes| -> Vec<u32> {
            [&f.px, &f.py, &f.pz, &f.vx, &f.vy, &f.vz, &f.temperature]
                .iter()
                .flat_map(|c| c.iter().map(|x| x.to_bits()))
                .collect()
        };
        for (arch, step) in [
            (ModifierArch::Paper, ModifierStep::Frame),
            (ModifierArch::Extended, ModifierStep::Frame),
            (ModifierArch::Local, ModifierStep::Frame),
            (ModifierArch::LocalExtended, ModifierStep::Frame),
            (ModifierArch::Paper, ModifierStep::Substep),
            (ModifierArch::Local, ModifierStep::Substep),
        ] {
            let mut m = lively_model_with(5, 2, arch);
            m.meta.modifier_step = step;
            let m = Arc::new(m);
            for isa in Isa::available() {
                for nan in [false, true] {
                    let mut adv = NeuralAdvector::new(m.clone());
                    adv.isa = isa;
                    adv.padded = Some(true);
                    adv.advect(&ctx(&a), &mut flakes(-0.1, 1.1, false));
                    let mut got = flakes(0.4, 0.6, nan);
                    adv.advect(&ctx(&b), &mut got);
                    let mut direct = NeuralAdvector::new(m.clone());
                    direct.isa = isa;
                    direct.padded = Some(false);
                    let mut want = flakes(0.4, 0.6, nan);
                    direct.advect(&ctx(&b), &mut want);
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{arch:?} {step:?} {} nan {nan}",
                        isa.name()
                    );
                }
            }
        }
    }

    #[test]
    fn advector_applies_dv_in_voxels_per_frame() {
        // a modifier with zero weights and output mean (1, 0, -2) voxels/frame per substep
        let mut m = Model::untrained(1);
        for l in &mut m.modifier.layers {
            l.w.iter_mut().for_each(|w| *w = 0.0);
            l.b.iter_mut().for_each(|b| *b = 0.0);
        }
        m.mod_out_norm.mean = vec![1.0, 0.0, -2.0];
        let adv = NeuralAdvector::new(Arc::new(m));
        let fire = plume_frame(&PlumeParams::small(), 2);
        let h = fire.voxel_size() as f32;
        let mut fl = Flakes::default();
        let (lo, hi) = fire.world_bounds();
        let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
        fl.push(fireflakes_base::flakes::Flake {
            p: c,
            v: [0.0; 3],
            temperature: 0.0,
            age: 0.0,
            life: 10.0,
            pscale: 0.01,
            id: 0,
        });
        let dt = 1.0 / 24.0;
        let ctx = AdvectContext {
            frame: 2,
            seed: 0,
            dt,
            substeps: 2,
            fire: &fire,
            collider: None,
            forces: None,
        };
        adv.advect(&ctx, &mut fl);
        // after 2 substeps v = 2·(1,0,-2) voxels/frame; p moved (1 + 2)·(1,0,-2)·h/2
        let v = [fl.vx[0], fl.vy[0], fl.vz[0]];
        let want = [2.0 * h / dt, 0.0, -4.0 * h / dt];
        for a in 0..3 {
            assert!((v[a] - want[a]).abs() <= 1e-4 * want[0].abs(), "{v:?}");
        }
        let dp = [fl.px[0] - c[0], fl.py[0] - c[1], fl.pz[0] - c[2]];
        let wantp = [1.5 * h, 0.0, -3.0 * h];
        for a in 0..3 {
            assert!((dp[a] - wantp[a]).abs() <= 1e-4, "{dp:?} {wantp:?}");
        }
        assert!((fl.age[0] - dt).abs() < 1e-7);
        assert!(fl.temperature[0] > 0.0);
    }

    #[test]
    fn a_bad_model_prior_is_an_error_not_a_default() {
        let mut m = Model::untrained(3);
        assert_eq!(model_prior(&m), Ok(None));
        for (v, key) in [
            (serde_json::json!(0.0), "birth_prior"),
            (serde_json::json!(1.0), "birth_prior"),
            (serde_json::json!({"birth_rate": -0.5}), "birth_rate"),
            (serde_json::json!({"pi": 1.5}), "pi"),
        ] {
            m.meta.birth_prior = v;
            let e = model_prior(&m).unwrap_err();
            assert!(e.contains(key) && e.contains("not a probability"), "{e}");
        }
        m.meta.birth_prior = serde_json::json!("half");
        assert!(model_prior(&m).unwrap_err().contains("no prior number"));
    }

    #[test]
    fn a_run_at_another_step_than_the_models_training_is_named() {
        let mut m = Model::untrained(1);
        m.meta.training =
            serde_json::json!({ "substeps_per_frame": 4, "fps": 24.0, "time_scale": 1.0 });
        let w = |m: &Model, fps: f32, ts: f32, subs: u32| {
            step_mismatch(m, fps, ts, subs).map(|x| x.what)
        };
        // per substep: the frame step and the substep count must both be the training's
        assert_eq!(w(&m, 24.0, 1.0, 4), None);
        assert_eq!(
            w(&m, 48.0, 2.0, 4),
            None,
            "the same step from another fps and time scale"
        );
        assert_eq!(w(&m, 23.976, 1.0, 4), None, "within 1 %");
        let thirty = w(&m, 30.0, 1.0, 4).expect("30 fps is 0.8× the step");
        assert!(
            thirty.starts_with("trained with frames of 1/24 s (fps 24, time scale 1, 4 substeps per frame), this run steps frames of 1/30 s")
                && thirty.contains("0.800× the training frame step"),
            "{thirty}"
        );
        let s = step_mismatch(&m, 30.0, 1.0, 4).unwrap();
        assert_eq!(
            (s.trained_fps, s.run_fps, s.trained_substeps),
            (24.0, 30.0, Some(4))
        );
        assert!(w(&m, 24.0, 1.0, 8)
            .unwrap()
            .contains("8 substeps per frame instead of 4"));
        // the same dt / substeps is not the same Δv (buoyancy, lift and drag scale differently)
        let half = w(&m, 48.0, 1.0, 2).expect("48 fps with 2 substeps");
        assert!(half.contains("0.500×") && half.contains("2 substeps per frame instead of 4"));
        assert_eq!(step_mismatch(&m, 24.0, 0.5, 4).unwrap().run_fps, 48.0);
        // per frame: the substeps only split the move
        m.meta.modifier_step = ModifierStep::Frame;
        assert_eq!(w(&m, 24.0, 1.0, 8), None);
        let pal = w(&m, 25.0, 1.0, 4).expect("25 fps is 0.96× the frame");
        assert!(
            pal.contains("frames of 1/24 s (fps 24, time scale 1), this run")
                && pal.contains("0.960×"),
            "{pal}"
        );
        // a model that does not record its step: nothing to compare
        m.meta.training = serde_json::json!({ "substeps_per_frame": 4 });
        assert_eq!(w(&m, 30.0, 1.0, 4), None);
        // a per-substep model without its substep count: neither
        m.meta.modifier_step = ModifierStep::Substep;
        m.meta.training = serde_json::json!({ "fps": 24.0, "time_scale": 1.0 });
        assert_eq!(w(&m, 24.0, 1.0, 4), None);
    }

    #[test]
    fn a_per_frame_model_applies_dv_once_per_frame_spread_over_the_substeps() {
        // zero weights, output mean (1, 0, -2) voxels/frame; metadata: Δv per frame
        let mut m = Model::untrained(1);
        for l in &mut m.modifier.layers {
            l.w.iter_mut().for_each(|w| *w = 0.0);
            l.b.iter_mut().for_each(|b| *b = 0.0);
        }
        m.mod_out_norm.mean = vec![1.0, 0.0, -2.0];
        m.meta.modifier_step = ModifierStep::Frame;
        m.meta.training = serde_json::json!({ "substeps_per_frame": 4 });
        let adv = NeuralAdvector::new(Arc::new(m));
        assert_eq!(adv.model.meta.modifier_step, ModifierStep::Frame);
        let fire = plume_frame(&PlumeParams::small(), 2);
        let h = fire.voxel_size() as f32;
        let (lo, hi) = fire.world_bounds();
        let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
        let mut fl = Flakes::default();
        fl.push(fireflakes_base::flakes::Flake {
            p: c,
            v: [0.0; 3],
            temperature: 0.0,
            age: 0.0,
            life: 10.0,
            pscale: 0.01,
            id: 0,
        });
        let dt = 1.0 / 24.0;
        for substeps in [1u32, 4] {
            let mut f = fl.clone();
            let ctx = AdvectContext {
                frame: 2,
                seed: 0,
                dt,
                substeps,
                fire: &fire,
                collider: None,
                forces: None,
            };
            adv.advect(&ctx, &mut f);
            // one frame: v = (1, 0, -2) voxels/frame whatever the substeps
            let v = [f.vx[0], f.vy[0], f.vz[0]];
            let want = [h / dt, 0.0, -2.0 * h / dt];
            for a in 0..3 {
                assert!(
                    (v[a] - want[a]).abs() <= 1e-4 * want[0],
                    "{substeps}: {v:?}"
                );
            }
            // position: the ramp v_s = s/S·Δv gives Δp = Δv·(S+1)/(2S) voxels
            let r = (substeps + 1) as f32 / (2 * substeps) as f32;
            let dp = [f.px[0] - c[0], f.py[0] - c[1], f.pz[0] - c[2]];
            let wantp = [r * h, 0.0, -2.0 * r * h];
            for a in 0..3 {
                assert!(
                    (dp[a] - wantp[a]).abs() <= 1e-5,
                    "{substeps}: {dp:?} {wantp:?}"
                );
            }
        }
        // deaths from the metadata; nonsense values are ignored
        let mut m = Model::untrained(2);
        m.meta.training = serde_json::json!({ "deaths": {
            "max_age": 0.9, "life_spread": 0.4, "min_speed": -1.0, "domain_padding_voxels": 3.5 } });
        let d = model_deaths(&m);
        assert_eq!(
            d,
            ModelDeaths {
                max_age: Some(0.9),
                life_spread: Some(0.4),
                min_speed: None,
                domain_padding: Some(3.5)
            }
        );
        assert_eq!(m.meta.modifier_step, ModifierStep::Substep);
    }

    #[test]
    fn the_extended_modifier_sees_the_flake_and_fire_temperature_as_inputs_24_and_25() {
        // a network that copies input 24 to Δvx and input 25 to Δvy through ReLU units (both
        // temperatures are ≥ 0) and ignores the paper's 24: the advector must put the flake's
        // temperature and the fire's at its voxel there
        let mut m = Model::untrained_with(3, ModifierArch::Extended);
        assert_eq!(m.modifier.in_dim(), 26);
        for l in &mut m.modifier.layers {
            l.w.iter_mut().for_each(|w| *w = 0.0);
            l.b.iter_mut().for_each(|b| *b = 0.0);
        }
        let ls = &mut m.modifier.layers;
        ls[0].w[24] = 1.0; // unit 0 ← input 24 (row-major out × in)
        let i0 = ls[0].in_dim;
        ls[0].w[i0 + 25] = 1.0; // unit 1 ← input 25
        for l in ls.iter_mut().skip(1) {
            let i = l.in_dim;
            l.w[0] = 1.0;
            l.w[i + 1] = 1.0;
        }
        m.meta.modifier_step = ModifierStep::Frame;
        m.validate(&fireflakes_base::error::Subject::named("t"))
            .unwrap();
        let mut adv = NeuralAdvector::new(Arc::new(m));
        // an f32 path: the layout is checked to 1e-5 (the AMX path rounds activations to bf16)
        adv.isa = Isa::detect();
        let fire = plume_frame(&PlumeParams::small(), 2);
        let (lo, hi) = fire.world_bounds();
        let mut fl = Flakes::default();
        let mut want = Vec::new();
        for (n, f) in [0.3f32, 0.5, 0.7].into_iter().enumerate() {
            let p = [0, 1, 2].map(|a| lo[a] + f * (hi[a] - lo[a]));
            fl.push(fireflakes_base::flakes::Flake {
                p,
                v: [0.0; 3],
                temperature: 0.25 + n as f32,
                age: 0.0,
                life: 10.0,
                pscale: 0.01,
                id: n as u32,
            });
            let v = fire.voxel_of(fire.world_to_local(p));
            want.push((
                0.25 + n as f32,
                fire.temperature[fire.dims.idx(v[0], v[1], v[2])],
            ));
        }
        assert!(want.iter().any(|w| w.1 > 0.1), "{want:?}");
        let dt = 1.0 / 24.0;
        let ctx = AdvectContext {
            frame: 2,
            seed: 0,
            dt,
            substeps: 1,
            fire: &fire,
            collider: None,
            forces: None,
        };
        adv.advect(&ctx, &mut fl);
        let h = fire.voxel_size() as f32;
        for (n, (t, tf)) in want.into_iter().enumerate() {
            // Δv (voxels/frame) = (t_flake, t_fire, 0) → world/s · dt / h
            let got = [fl.vx[n] * dt / h, fl.vy[n] * dt / h, fl.vz[n] * dt / h];
            assert!((got[0] - t).abs() < 1e-5, "{n}: {got:?} vs {t}");
            assert!((got[1] - tf).abs() < 1e-5, "{n}: {got:?} vs {tf}");
            assert!(got[2].abs() < 1e-6, "{n}: {got:?}");
        }
    }

    /// The local gather itself ([`local_rows`]) on every source form — the padded field's f32
    /// form, its bf16 words (AMX), the frame's arrays in f32 and bf16 — against
    /// [`local_inputs`] (the training features' function) at the same local coordinate, for
    /// positions inside the box, on its faces and corners, in and beyond the halo, ±inf and NaN,
    /// in the Y-up and the Z-up network frame, the scalar and the AVX-512 / AVX2 loop (the same
    /// bits):
    /// with k = 1 (the signs of the frame exact) and
    /// velocities bf16 holds exactly, the same bits (the same corners, weights and sums: the
    /// halo is `FireFrame::corners`' clamping); with the frame's k within 1e-6 of the largest
    /// |u·k| (f32: where k is applied) or 2^-8 of it (bf16: the corners' rounding).
    fn local_gather_matches_local_inputs(fire: &FireFrame, fac: [f32; 3]) {
        let round = |x: f32| f32::from_bits((vfield::bf16(x) as u32) << 16);
        let mut exact = fire.clone();
        for c in exact.vel.iter_mut() {
            c.iter_mut().for_each(|x| *x = round(*x));
        }
        let d = fire.dims.as_array();
        // local coordinates per axis: beyond, the halo, the faces, inside, ±inf, NaN
        let along = |a: usize| -> Vec<f32> {
            let e = (d[a] - 1) as f32;
            vec![
                -3.0,
                -0.75,
                -0.5,
                -0.25,
                0.0,
                0.3,
                0.5 * e + 0.37,
                e - 0.5,
                e,
                e + 0.25,
                e + 0.5,
                e + 2.0,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::NAN,
            ]
        };
        let mut pts = Vec::new();
        for x in along(0) {
            for y in along(1) {
                for z in along(2) {
                    pts.push(fire.local_to_world([x, y, z]));
                }
            }
        }
        let p: [Vec<f32>; 3] = [0, 1, 2].map(|a| pts.iter().map(|q| q[a]).collect());
        let p = [&p[0][..], &p[1][..], &p[2][..]];
        let n = pts.len();
        for up in [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] {
            let frame = NetFrame::for_up(up).unwrap();
            for (f, k) in [(&exact, [1.0f32; 3]), (fire, fac)] {
                let kn = frame.net_factors(k);
                let vel = frame.net_slices([&f.vel[0][..], &f.vel[1][..], &f.vel[2][..]]);
                let vmax = (0..f.len())
                    .flat_map(|i| (0..3).map(move |a| (vel[a][i] * kn[a]).abs()))
                    .fold(0f32, f32::max);
                for bf16 in [false, true] {
                    let mut field = VelField::default();
                    field.rebuild(f, vel, kn, bf16, None);
                    let st = field.stencil();
                    let slots = frame.stencil_slots();
                    for src in [
                        Src::Padded(&field, slots.map(|s| st[s])),
                        Src::Direct(f, vel, slots),
                    ] {
                        // flake m's inputs out of the groups of 16
                        let rows = |t: &[LocTile]| -> Vec<[f32; 6]> {
                            (0..n)
                                .map(|m| std::array::from_fn(|j| t[m / 16][j][m % 16]))
                                .collect()
                        };
                        let mut out = vec![[[f32::NAN; 16]; 6]; n.div_ceil(16)];
                        local_rows(src, &field, frame, kn, bf16, false, p, n, &mut out, None);
                        let out = rows(&out);
                        // the AVX-512 loop (where the CPU has it): the scalar loop's bits
                        let mut vec_out = vec![[[f32::NAN; 16]; 6]; n.div_ceil(16)];
                        let (mut pad, mut lin) = (vec![u32::MAX; n], vec![u32::MAX; n]);
                        let n0 = local_rows(
                            src,
                            &field,
                            frame,
                            kn,
                            bf16,
                            true,
                            p,
                            n,
                            &mut vec_out,
                            Some((&mut pad, &mut lin)),
                        );
                        let vec_out = rows(&vec_out);
                        // the voxels it gave: VelField::voxels' (scalar loop) for those flakes
                        let (mut pad_s, mut lin_s) = (vec![0; n], vec![0; n]);
                        field.voxels(p, &mut pad_s, &mut lin_s, false);
                        assert_eq!(n0 % 16, 0);
                        assert_eq!(
                            &pad[..n0],
                            &pad_s[..n0],
                            "up {up:?} bf16 {bf16}: padded voxels"
                        );
                        assert_eq!(&lin[..n0], &lin_s[..n0], "up {up:?} bf16 {bf16}: voxels");
                        assert!(pad[n0..].iter().chain(&lin[n0..]).all(|&x| x == u32::MAX));
                        #[cfg(target_arch = "x86_64")]
                        if matches!(src, Src::Padded(..))
                            && (vfield::avx512f() || (vfield::avx2() && !bf16))
                        {
                            // the vector loop (AVX-512, or AVX2 on the f32 form) took every
                            // full group
                            assert_eq!(n0, n / 16 * 16, "up {up:?} bf16 {bf16}");
                        }
                        assert_eq!(
                            out.iter()
                                .flat_map(|r| r.map(f32::to_bits))
                                .collect::<Vec<_>>(),
                            vec_out
                                .iter()
                                .flat_map(|r| r.map(f32::to_bits))
                                .collect::<Vec<_>>(),
                            "up {up:?} k {k:?} bf16 {bf16}: vector vs scalar loop"
                        );
                        for (m, got) in out.iter().enumerate() {
                            let q = [0, 1, 2].map(|a| p[a][m] * field.inv_h[a] - field.off[a]);
                            let vox = field.ijk([p[0][m], p[1][m], p[2][m]]).map(|x| x as usize);
                            let l = local_inputs(f, q, vox, k);
                            let o = frame.to_net([l[0], l[1], l[2]]);
                            let u = frame.to_net([l[3], l[4], l[5]]);
                            let want = [o[0], o[1], o[2], u[0], u[1], u[2]];
                            let what = format!(
                                "up {up:?} k {k:?} bf16 {bf16} padded {} at {:?}",
                                matches!(src, Src::Padded(..)),
                                pts[m].map(|x| x.to_bits())
                            );
                            // the offsets: the same bits always
                            assert_eq!(
                                got[..3].iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                                want[..3].iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                                "{what}"
                            );
                            if k == [1.0; 3] {
                                assert_eq!(
                                    got.map(f32::to_bits),
                                    want.map(f32::to_bits),
                                    "{what}: {got:?} vs {want:?}"
                                );
                            } else {
                                let tol = if bf16 { vmax / 256.0 } else { 1e-6 * vmax };
                                for a in 3..6 {
                                    assert!(
                                        (got[a] - want[a]).abs() <= tol,
                                        "{what}: {got:?} vs {want:?}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// The AVX-512 tile gather writes the scalar loop's words bit for bit: the 7 stencil words,
    /// the velocity (and flake temperature) word, and the local modifiers' 6 normalised bf16 lanes
    /// (`vpermt2w` / `vpermw` / ternlog placement) — for the local inputs `local_rows` gives at flakes through the box and
    /// beyond it, and for tiles of special values (±0, subnormals, the bf16 rounding ties, ±inf,
    /// NaN, huge values that overflow when normalised); with and without the temperatures.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_tile_gather_writes_the_scalar_loops_words() {
        if !tile_gather_features() {
            fireflakes_base::skipped(
                "the_vector_tile_gather_writes_the_scalar_loops_words",
                "this CPU lacks AVX-512F/BW/BF16 (only the scalar tile gather runs here)",
            );
            return;
        }
        let fire = plume_frame(&PlumeParams::small(), 4);
        let (lo, hi) = fire.world_bounds();
        let h = fire.voxel_size() as f32;
        let frame = NetFrame::Y_UP;
        let kn = frame.net_factors([0.7, 1.3, 0.9]);
        let vel = frame.net_slices([&fire.vel[0][..], &fire.vel[1][..], &fire.vel[2][..]]);
        let tnorm = [(0.3f32, 1.7f32), (0.2, 0.6)];
        let mut field = VelField::default();
        field.rebuild(
            &fire,
            vel,
            kn,
            true,
            Some((&fire.temperature[..], tnorm[1].0, tnorm[1].1)),
        );
        let st = field.stencil();
        let src = Src::Padded(&field, frame.stencil_slots().map(|s| st[s]));
        // 40 full tiles and a tail of 7 (the scalar loop either way)
        let c = 16 * 40 + 7;
        let p: [Vec<f32>; 3] = [0, 1, 2].map(|a| {
            (0..c)
                .map(|n| {
                    let t = ((n * [7, 11, 13][a]) % 97) as f32 / 96.0;
                    lo[a] - 2.0 * h + t * (hi[a] - lo[a] + 4.0 * h)
                })
                .collect()
        });
        let p = [&p[0][..], &p[1][..], &p[2][..]];
        let v: [Vec<f32>; 3] = [0, 1, 2].map(|a| {
            (0..c)
                .map(|n| 0.01 * (n % 23) as f32 - 0.1 * a as f32)
                .collect()
        });
        let v = [&v[0][..], &v[1][..], &v[2][..]];
        let tt: Vec<f32> = (0..c).map(|n| 0.05 * (n % 31) as f32).collect();
        let (mut pad, mut lin) = (vec![0u32; c], vec![0u32; c]);
        field.voxels(p, &mut pad, &mut lin, false);
        let mut loc = vec![[[0f32; 16]; 6]; c.div_ceil(16)];
        local_rows(src, &field, frame, kn, true, false, p, c, &mut loc, None);
        // tiles 30..39: special values (the last tile keeps local_rows' values)
        let special = [
            0.0,
            -0.0,
            1e-40,
            -1e-40,
            f32::MIN_POSITIVE,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            -(1.0 + 1.0 / 256.0),
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7fa0_0001),
            3e38,
            -3e38,
            f32::MAX,
        ];
        for (g, t) in loc[30..40].iter_mut().enumerate() {
            for (j, row) in t.iter_mut().enumerate() {
                for (l, x) in row.iter_mut().enumerate() {
                    *x = special[(l + 3 * j + 5 * g) % special.len()];
                }
            }
        }
        let lnorm: [(f32, f32); 6] =
            std::array::from_fn(|j| (0.1 * j as f32 - 0.2, 0.5 + 0.3 * j as f32));
        for (temps, local) in [(false, true), (true, true), (true, false), (false, false)] {
            let tp = temps.then_some(TileTemps {
                flake: &tt,
                fire: &fire.temperature,
                norm: tnorm,
            });
            let lt = local.then_some(TileLocal {
                rows: &loc,
                norm: lnorm,
            });
            let [(scalar, none), (vector, taken)] = [false, true].map(|vector| {
                let mut tiles = vec![amx::Tile::ZERO; c.div_ceil(16)];
                let taken = gather_tiles(src, &pad, &lin, v, kn, tp, lt, c, &mut tiles, vector);
                let rows = tiles
                    .iter_mut()
                    .flat_map(|t| *t.rows_mut())
                    .collect::<Vec<[u64; 8]>>();
                (rows, taken)
            });
            for (n, (a, b)) in scalar.iter().zip(&vector).enumerate() {
                assert_eq!(a, b, "temps {temps} local {local}: row {n}");
            }
            // and the vector side really was the AVX-512 gather: it takes every full tile here
            assert_eq!((none, taken), (0, c / 16), "temps {temps} local {local}");
            // the lanes are there (not all zero) when the local inputs are
            let lanes = scalar.iter().any(|r| r[1..7].iter().any(|w| w >> 48 != 0));
            assert_eq!(lanes, local, "temps {temps} local {local}");
        }
    }

    /// The local modifiers' last 6 inputs are the training features of the flake's state: a
    /// network that passes 3 of them to Δv (shifted positive by the input normalisation, shifted
    /// back by the output's) gives, on every path, [`crate::train::dataset::record_local_inputs`]
    /// of a record at the flake's position and voxel — the function the training samples are made
    /// with — within 1e-5 voxel (f32 paths; the AMX path's bf16 within 1 %) for flakes inside the
    /// box, on its faces, outside it and at a NaN position; the velocity inputs are
    /// not the stencil's centre (the interpolation is not a no-op).
    #[test]
    fn the_local_modifier_sees_the_training_features_of_the_flakes_position() {
        use crate::train::dataset::{record_local_inputs, vpf_factor};
        let fire = plume_frame(&PlumeParams::small(), 4);
        let (lo, hi) = fire.world_bounds();
        let dt = 1.0 / 24.0;
        let fac = vpf_factor(dt, fire.transform.voxel_size);
        let mut fl = Flakes::default();
        let mut c = Counter::new(9, 0, 0, Stream::Training);
        for n in 0..300u32 {
            let p = match n {
                // outside the box, on a face, a NaN coordinate
                0 => [
                    lo[0] - 0.3 * (hi[0] - lo[0]),
                    hi[1] + 1.0,
                    0.5 * (lo[2] + hi[2]),
                ],
                1 => [lo[0], 0.5 * (lo[1] + hi[1]), hi[2]],
                2 => [0.5 * (lo[0] + hi[0]), f32::NAN, 0.5 * (lo[2] + hi[2])],
                _ => [0, 1, 2].map(|a| lo[a] + (0.15 + 0.7 * c.uniform()) * (hi[a] - lo[a])),
            };
            fl.push(fireflakes_base::flakes::Flake {
                p,
                v: [0.0; 3],
                temperature: 0.5,
                age: 0.0,
                life: 10.0,
                pscale: 0.01,
                id: n,
            });
        }
        let want: Vec<[f32; 6]> = (0..fl.len())
            .map(|n| {
                let p = [fl.px[n], fl.py[n], fl.pz[n]];
                let v = fire.voxel_of(fire.world_to_local(p));
                let r = crate::advect::StepRecord {
                    id: n as u32,
                    frame: 4,
                    substep: 0,
                    voxel: fire.dims.idx(v[0], v[1], v[2]) as u32,
                    stencil: fire.vel_stencil(v),
                    v_before: [0.0; 3],
                    v_after: [0.0; 3],
                    p_before: p,
                    temperature: 0.5,
                    h: dt,
                };
                record_local_inputs(&r, &fire, fac)
            })
            .collect();
        // the interpolated velocity differs from the voxel centre's (not a no-op)
        let centre_differs = (3..fl.len())
            .filter(|&n| {
                let v = fire.voxel_of(fire.world_to_local([fl.px[n], fl.py[n], fl.pz[n]]));
                let u = fire.vel_stencil(v)[0];
                (0..3).any(|a| (u[a] * fac[a] - want[n][3 + a]).abs() > 1e-3)
            })
            .count();
        assert!(centre_differs > 200, "{centre_differs}");
        assert!(
            want[2].iter().all(|x| x.is_finite()) && want[2][1] == 0.0,
            "{:?}",
            want[2]
        );
        assert!(want[0][0] == -0.5 && want[0][1] == 0.5, "{:?}", want[0]);
        local_gather_matches_local_inputs(&fire, fac);
        for arch in [ModifierArch::Local, ModifierArch::LocalExtended] {
            let base = local_base(arch);
            for (half, shift) in [(0usize, 1.0f32), (1, 8.0)] {
                let mut m = Model::untrained_with(3, arch);
                for l in &mut m.modifier.layers {
                    l.w.iter_mut().for_each(|w| *w = 0.0);
                    l.b.iter_mut().for_each(|b| *b = 0.0);
                }
                let ls = &mut m.modifier.layers;
                let i0 = ls[0].in_dim;
                for a in 0..3 {
                    ls[0].w[a * i0 + base + 3 * half + a] = 1.0; // unit a ← local input
                }
                for l in ls.iter_mut().skip(1) {
                    let i = l.in_dim;
                    for a in 0..3 {
                        l.w[a * i + a] = 1.0;
                    }
                }
                // x̂ = x + shift > 0 through the ReLUs; Δv = ŷ − shift
                for a in 0..3 {
                    m.mod_in_norm.mean[base + 3 * half + a] = -shift;
                }
                m.mod_out_norm.mean = vec![-shift; 3];
                m.meta.modifier_step = ModifierStep::Frame;
                m.validate(&fireflakes_base::error::Subject::named("t"))
                    .unwrap();
                let m = Arc::new(m);
                for isa in Isa::available() {
                    for padded in [false, true] {
                        let mut adv = NeuralAdvector::new(m.clone());
                        adv.isa = isa;
                        adv.padded = Some(padded);
                        let mut got = fl.clone();
                        let ctx = AdvectContext {
                            frame: 4,
                            seed: 0,
                            dt,
                            substeps: 1,
                            fire: &fire,
                            collider: None,
                            forces: None,
                        };
                        adv.advect(&ctx, &mut got);
                        for n in 0..fl.len() {
                            let d = [got.vx[n] * fac[0], got.vy[n] * fac[1], got.vz[n] * fac[2]];
                            for a in 0..3 {
                                let w = want[n][3 * half + a];
                                let tol = if isa.is_bf16() {
                                    0.01 * (shift + w.abs())
                                } else {
                                    1e-5 * (shift + w.abs())
                                };
                                assert!(
                                    (d[a] - w).abs() <= tol,
                                    "{arch:?} {} padded {padded} flake {n} input {}: {} vs {w}",
                                    isa.name(),
                                    base + 3 * half + a,
                                    d[a]
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// Flakes of the Y-up frame in the Z-up field's axes (positions and velocities).
    fn flakes_to_z_up(fl: &Flakes) -> Flakes {
        let z = NetFrame::for_up([0.0, 0.0, 1.0]).unwrap();
        let mut out = fl.clone();
        for n in 0..fl.len() {
            let p = z.from_net([fl.px[n], fl.py[n], fl.pz[n]]);
            let v = z.from_net([fl.vx[n], fl.vy[n], fl.vz[n]]);
            [out.px[n], out.py[n], out.pz[n]] = p;
            [out.vx[n], out.vy[n], out.vz[n]] = v;
        }
        out
    }

    fn bits(f: &Flakes) -> Vec<[u32; 7]> {
        (0..f.len())
            .map(|n| {
                [
                    f.px[n],
                    f.py[n],
                    f.pz[n],
                    f.vx[n],
                    f.vy[n],
                    f.vz[n],
                    f.temperature[n],
                ]
                .map(f32::to_bits)
            })
            .collect()
    }

    #[test]
    fn net_frames_are_proper_rotations_taking_up_to_y() {
        for (up, want) in [
            ([0.0, 1.0, 0.0], [0.0, 1.0, 0.0]),
            ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0]),
            ([0.0, 0.0, -2.0], [0.0, 1.0, 0.0]),
            ([3.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
            ([-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
            ([0.0, -1.0, 0.0], [0.0, 1.0, 0.0]),
        ] {
            let r = NetFrame::for_up(up).unwrap();
            let u = up.map(|x: f32| x.signum() * (x != 0.0) as u8 as f32);
            assert_eq!(r.to_net(u), want, "{up:?}");
            // det +1: e_x × e_y = e_z survives the map
            let [ex, ey, ez] =
                [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].map(|e| r.to_net(e));
            let cross = [
                ex[1] * ey[2] - ex[2] * ey[1],
                ex[2] * ey[0] - ex[0] * ey[2],
                ex[0] * ey[1] - ex[1] * ey[0],
            ];
            assert_eq!(cross, ez, "{up:?}");
            let v = [0.25, -1.5, 7.0];
            assert_eq!(r.from_net(r.to_net(v)), v);
            // the stencil slots are the neighbours along the mapped directions
            let dir = |slot: usize| -> [f32; 3] {
                let mut d = [0.0; 3];
                if slot > 0 {
                    d[(slot - 1) / 2] = if slot % 2 == 1 { -1.0 } else { 1.0 };
                }
                d
            };
            let slots = r.stencil_slots();
            for (p, &f) in slots.iter().enumerate() {
                assert_eq!(r.to_net(dir(f)), dir(p), "{up:?} slot {p}");
            }
        }
        // the Blender frame: a quarter turn about x, (x, y, z) → (x, z, −y)
        let z = NetFrame::for_up([0.0, 0.0, 1.0]).unwrap();
        assert_eq!(z.to_net([1.0, 2.0, 3.0]), [1.0, 3.0, -2.0]);
        assert!(NetFrame::for_up([0.0, 1.0, 0.0]).unwrap().is_identity());
        assert_eq!(NetFrame::for_up([0.0, 1.0, 1.0]), None);
        assert_eq!(NetFrame::for_up([0.0; 3]), None);
    }

    /// The modifier on a Z-up field gives exactly (bit for bit) the rotated flakes of the same
    /// fire stored Y up, on every kernel path, over 4 frames of 2 substeps (per-substep and
    /// per-frame models, the closed-form and the general loop); without the rotation it does not.
    /// A local model (offset and interpolation weights computed in the field's own axes) gives
    /// the rotated flakes within 1e-5 voxel on the f32 paths and 0.05 voxel at the 99th
    /// percentile on AMX (bf16 rounding of inputs that differ in their last bits).
    #[test]
    fn a_z_up_field_advects_exactly_the_rotated_y_up_flakes() {
        let pp = PlumeParams::small();
        // births of the Y-up frame 2 (every classified voxel), moving
        let birth = NeuralBirth::new(Arc::new(Model::untrained(7)));
        let spawn = SpawnParams::default();
        let fire2 = plume_frame(&pp, 2);
        let mut out = Births::new();
        birth.emit(
            &EmitContext {
                frame: 2,
                seed: 1,
                dt: 1.0 / 24.0,
                cur: &fire2,
                prev: None,
                spawn: &spawn,
                amount: 1.0,
                mask: None,
            },
            &mut out,
        );
        let start = out.flakes;
        assert!(start.len() > 200, "{}", start.len());
        let frames: Vec<(FireFrame, FireFrame)> = (2..=5)
            .map(|f| {
                let g = plume_frame(&pp, f);
                let z = turn_to_z_up(&g);
                (g, z)
            })
            .collect();
        let z_frame = NetFrame::for_up([0.0, 0.0, 1.0]).unwrap();
        for (arch, step) in [
            (ModifierArch::Paper, ModifierStep::Substep),
            (ModifierArch::Paper, ModifierStep::Frame),
            (ModifierArch::Local, ModifierStep::Frame),
        ] {
            let mut m = lively_model_with(7, 3, arch);
            m.meta.modifier_step = step;
            let m = Arc::new(m);
            for isa in Isa::available() {
                let run = |frame: NetFrame, z_up: bool, general: bool| -> Flakes {
                    let mut a = NeuralAdvector::new(m.clone());
                    a.isa = isa;
                    a.frame = frame;
                    let mut fl = if z_up {
                        flakes_to_z_up(&start)
                    } else {
                        start.clone()
                    };
                    // an obstacle far away: the general per-move loop, no effect on the motion
                    let sdf = crate::ember::grid::WorldGrid::new(
                        "far",
                        fireflakes_base::field::IndexBox::from_dims([2, 2, 2]),
                        fireflakes_base::field::Transform::uniform(1.0),
                        vec![1e6; 8],
                        crate::ember::grid::Outside::Value(1e6),
                    )
                    .unwrap();
                    let far = crate::ember::collide::Collider::new(
                        &sdf,
                        None,
                        0.0,
                        crate::ember::collide::CollisionParams::default(),
                    );
                    for (g, z) in &frames {
                        let ctx = AdvectContext {
                            frame: g.frame,
                            seed: 0,
                            dt: 1.0 / 24.0,
                            substeps: 2,
                            fire: if z_up { z } else { g },
                            collider: general.then_some(&far),
                            forces: None,
                        };
                        a.advect(&ctx, &mut fl);
                    }
                    fl
                };
                for general in [false, true] {
                    let y = run(NetFrame::Y_UP, false, general);
                    let z = run(z_frame, true, general);
                    let what = format!("{arch:?} {} {step:?} general {general}", isa.name());
                    assert!(
                        y.py.iter().zip(&start.py).any(|(a, b)| a != b),
                        "{what}: nothing moved"
                    );
                    let h = pp.voxel_size as f32;
                    let yz = flakes_to_z_up(&y);
                    if arch.has_local() {
                        let mut d: Vec<f32> = (0..yz.len())
                            .map(|n| {
                                let (a, b) =
                                    ([z.px[n], z.py[n], z.pz[n]], [yz.px[n], yz.py[n], yz.pz[n]]);
                                (0..3).fold(0f32, |m, k| m.max((a[k] - b[k]).abs())) / h
                            })
                            .collect();
                        d.sort_by(f32::total_cmp);
                        let (p99, max) = (d[d.len() * 99 / 100], d[d.len() - 1]);
                        if isa.is_bf16() {
                            assert!(p99 <= 0.05, "{what}: p99 {p99} voxels");
                        } else {
                            assert!(max <= 1e-5, "{what}: max {max} voxels");
                        }
                    } else {
                        assert_eq!(bits(&z), bits(&yz), "{what}");
                    }
                    // not a no-op: the Z-up field seen as if it were Y up moves differently
                    let wrong = run(NetFrame::Y_UP, true, general);
                    let off = (0..wrong.len())
                        .filter(|&n| {
                            let w = [wrong.px[n], wrong.py[n], wrong.pz[n]];
                            let r = [z.px[n], z.py[n], z.pz[n]];
                            (0..3).any(|a| (w[a] - r[a]).abs() > 0.01 * h)
                        })
                        .count();
                    assert!(off > wrong.len() / 2, "{what}: {off} of {}", wrong.len());
                }
            }
        }
    }

    /// The generator on a Z-up field classifies exactly the voxels the Y-up field does (its
    /// velocity features rotated into Y up); without the rotation it classifies other voxels.
    #[test]
    fn a_z_up_field_gives_the_generator_the_rotated_features() {
        let pp = PlumeParams::small();
        let g = plume_frame(&pp, 4);
        let z = turn_to_z_up(&g);
        let spawn = SpawnParams::default();
        let births = |fire: &FireFrame, frame: NetFrame, isa: Isa| -> Vec<u32> {
            let mut b = NeuralBirth::new(model());
            b.isa = isa;
            b.frame = frame;
            let mut out = Births::new();
            let ctx = EmitContext {
                frame: 4,
                seed: 1,
                dt: 1.0 / 24.0,
                cur: fire,
                prev: None,
                spawn: &spawn,
                amount: 1.0,
                mask: None,
            };
            b.emit(&ctx, &mut out);
            let mut v = out.voxel;
            v.sort_unstable();
            v
        };
        let [_, _, nz] = g.dims.as_array();
        let z_frame = NetFrame::for_up([0.0, 0.0, 1.0]).unwrap();
        for isa in Isa::available() {
            let y = births(&g, NetFrame::Y_UP, isa);
            assert!(y.len() > 50 && y.len() < g.len(), "{}", y.len());
            // each Y-up voxel (i, j, k) is the Z-up voxel (i, nz − 1 − k, j)
            let mut want: Vec<u32> = y
                .iter()
                .map(|&v| {
                    let [i, j, k] = g.dims.ijk(v as usize);
                    z.dims.idx(i, nz - 1 - k, j) as u32
                })
                .collect();
            want.sort_unstable();
            assert_eq!(births(&z, z_frame, isa), want, "{}", isa.name());
            assert_ne!(births(&z, NetFrame::Y_UP, isa), want, "{}", isa.name());
        }
    }

    #[test]
    fn prior_mode_and_policies() {
        let pi = 0.01f32;
        let mut m = Model::untrained(3);
        m.meta.birth_prior = serde_json::json!({ "pi": pi });
        let m = Arc::new(m);
        assert_eq!(model_prior(&m), Ok(Some(pi)));
        let mut b = NeuralBirth::new(m.clone());
        b.mode = BirthMode::Prior;
        let fire = plume_frame(&PlumeParams::small(), 4);
        let spawn = SpawnParams::default();
        let ctx = EmitContext {
            frame: 4,
            seed: 9,
            dt: 1.0 / 24.0,
            cur: &fire,
            prev: None,
            spawn: &spawn,
            amount: 1.0,
            mask: None,
        };
        let mut out = Births::new();
        b.emit(&ctx, &mut out);
        let c = NeuralBirth::new(m);
        let mut cl = Births::new();
        c.emit(&ctx, &mut cl);
        assert!(out.len() < cl.len() / 5, "{} vs {}", out.len(), cl.len());
        // NaN policy
        let mut f = plume_frame(&PlumeParams::small(), 4);
        f.temperature[17] = f32::NAN;
        let e = apply_input_policy(&mut f.clone(), "x.vdb".as_ref(), &InputPolicy::default())
            .unwrap_err();
        let s = e.to_string();
        assert!(s.contains("x.vdb") && s.contains("temperature"), "{s}");
        let pol = InputPolicy {
            nan: NanPolicy::Zero,
            temperature_scale: 2.0,
            ..InputPolicy::default()
        };
        let t18 = f.temperature[18];
        apply_input_policy(&mut f, "x.vdb".as_ref(), &pol).unwrap();
        assert_eq!(f.temperature[17], 0.0);
        assert_eq!(f.temperature[18], 2.0 * t18);
    }
}
