//! The per-frame pipeline shared by both methods: birth → advection → death, with statistics and
//! per-stage timings (docs/physics.md, "Pipeline").

use crate::advect::{AdvectContext, Advector, MotionParams, PhysicsAdvector, StepRecord};
use crate::ember::collide::Collider;
use crate::ember::{self, EmberParams, FrameInputs};
use crate::emit::{Births, EmitContext, Emitter, SpawnParams};
use fireflakes_base::error::{Error, Result, Subject};
use fireflakes_base::field::{FireFrame, Transform};
use fireflakes_base::flakes::state as flake_state;
use fireflakes_base::flakes::Flakes;
use fireflakes_base::limits;
use fireflakes_base::math::median;
use fireflakes_base::math::{above, at_least, below};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// World-space axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl Bounds {
    #[inline]
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }
}

/// Method-independent run parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Params {
    pub seed: u64,
    /// Frames per second of the sequence.
    pub fps: f32,
    /// Simulated seconds per real second (1: real time; 0.5: slow motion).
    pub time_scale: f32,
    /// Advection substeps per frame.
    pub substeps: u32,
    /// Flakes slower than this (world units/s) die.
    pub min_speed: f32,
    /// Attributes at birth, including `max_age` (life).
    pub spawn: SpawnParams,
    /// Flakes outside die; `None`: the world bounds of the current frame's dense box, grown by
    /// `domain_padding` voxels on every side.
    pub domain: Option<Bounds>,
    /// Voxels added around the frame's box when `domain` is `None`.
    pub domain_padding: f32,
    /// The ember terms beyond the paper (default: all off; not serialised then, so a paper run's
    /// run key is that of earlier versions).
    #[serde(default, skip_serializing_if = "EmberParams::is_paper")]
    pub ember: EmberParams,
    /// The motion coefficients the ember terms use (drag rate, up): the physics method's own
    /// [`MotionParams`], which the session sets here from the same flags (not serialised: the run
    /// key records them once, as `motion`).
    #[serde(skip)]
    pub motion: MotionParams,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            seed: 0,
            fps: 24.0,
            time_scale: 1.0,
            substeps: 4,
            min_speed: 0.05,
            spawn: SpawnParams::default(),
            domain: None,
            domain_padding: 0.0,
            ember: EmberParams::default(),
            motion: MotionParams::default(),
        }
    }
}

impl Params {
    /// Seconds of simulated time per frame.
    pub fn dt(&self) -> f32 {
        self.time_scale / self.fps
    }
    /// Check the values (named by their flags).
    pub fn validate(&self) -> Result<()> {
        limits::FPS
            .check(self.fps)
            .map_err(|m| Error::param("fps", m))?;
        limits::TIME_SCALE
            .check(self.time_scale)
            .map_err(|m| Error::param("time_scale", m))?;
        if self.substeps == 0 || self.substeps > 1000 {
            return Err(Error::param("substeps", "must be in 1..=1000"));
        }
        if !at_least(self.min_speed, 0.0) {
            return Err(Error::param("min_speed", "must be ≥ 0"));
        }
        if !above(self.spawn.max_age, 0.0) {
            return Err(Error::param("max_age", "must be > 0 (inf: no limit)"));
        }
        if !(0.0..=1.0).contains(&self.spawn.life_spread) {
            return Err(Error::param("life_spread", "must be in [0, 1]"));
        }
        if let Some(p) = self.spawn.pscale {
            if !(p > 0.0 && p.is_finite()) {
                return Err(Error::param("pscale", "must be > 0"));
            }
        }
        if !(self.spawn.pscale_spread >= 0.0 && self.spawn.pscale_spread.is_finite()) {
            return Err(Error::param("pscale_spread", "must be ≥ 0"));
        }
        if !(self.domain_padding >= 0.0 && self.domain_padding.is_finite()) {
            return Err(Error::param("domain_padding", "must be ≥ 0"));
        }
        if let Some(b) = self.domain {
            if (0..3).any(|a| !below(b.min[a], b.max[a])) {
                return Err(Error::param(
                    "domain",
                    "min must be below max on every axis",
                ));
            }
        }
        self.ember.validate()
    }
}

/// Wall-clock milliseconds per stage of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    pub read: f64,
    pub birth: f64,
    pub advect: f64,
    pub write: f64,
}

/// What happened in one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameStats {
    pub frame: i64,
    pub born: u64,
    pub died: u64,
    pub alive: u64,
    /// World units per second, over the flakes alive after the frame.
    pub mean_speed: f64,
    pub mean_temperature: f64,
    /// Flakes alive after the frame that are ash (0 without a life cycle).
    #[serde(default)]
    pub ash: u64,
    pub times: StageTimes,
    /// Wall-clock milliseconds from the start of the frame loop (after a `--target-count`
    /// calibration pass) until this frame's cache and checkpoint were written: the interval
    /// between two frames' `done_ms` is what the pipeline takes per frame in its steady state.
    /// 0 where nothing is written (a step without a writer).
    #[serde(default)]
    pub done_ms: f64,
}

/// The pipeline's state between frames.
#[derive(Clone, Debug, Default)]
pub struct State {
    pub flakes: Flakes,
    /// The previous frame, kept when the emitter reads it ([`Emitter::needs_prev`]).
    pub prev: Option<FireFrame>,
    /// The previous frame's number and transform (the next frame's check), also when its grids
    /// were not kept.
    pub prev_transform: Option<(i64, Transform)>,
    /// The next id to give a newborn (ids are never reused within a run).
    pub next_id: u32,
    /// The last frame stepped (None before the first).
    pub frame: Option<i64>,
    pub stats: Vec<FrameStats>,
    /// The last frame's births (with the voxel each came from), for the generator dataset.
    pub births: Births,
    /// Keep the frame `prev` held before each step in [`State::retired`] instead of dropping it
    /// (a reader that fills new frames into old arrays takes it from there).
    pub recycle: bool,
    /// With [`State::recycle`]: the frame the last step replaced as `prev`.
    pub retired: Option<FireFrame>,
    /// After a step given a [`FrameInputs::snapshot`] source: the copy of [`State::flakes`] its
    /// compaction made in the same pass ([`Flakes::gather_order_copy`]), for the caller to take;
    /// `None` when the step made none.
    pub snapshot: Option<Flakes>,
    /// Buffers of the kill/re-order pass, kept between frames (no per-frame allocation of
    /// flake-sized vectors).
    scratch: StepScratch,
}

/// The kill/re-order pass's buffers: the new order, the spare columns (whose u32 spare holds
/// every flake's slab until the order is made: one flake-sized u32 buffer less) and the slab
/// sort's per-chunk runs.
#[derive(Clone, Debug, Default)]
struct StepScratch {
    order: Vec<u32>,
    gather: fireflakes_base::flakes::GatherScratch,
    slab: SlabScratch,
}

impl State {
    pub fn new() -> Self {
        Self::default()
    }
}

/// Puts `fl` in the order a frame of the pipeline leaves its survivors in ([`slab_order`] in
/// `fire`'s grid), e.g. for benchmarks of seeded flakes.
pub fn sort_by_slab(fire: &FireFrame, fl: &mut Flakes) {
    let slab = Slab::of_frame(fire);
    let slabs: Vec<u32> = fl
        .pz
        .par_iter()
        .with_min_len(4096)
        .map(|&z| slab.of(z))
        .collect();
    fl.gather_order(&slab_order(&slabs, slab.nz));
}

pub use crate::survive::DEAD_SLAB;
use crate::survive::{Cols, Slab, Survival};

/// The flakes' new order after a frame: the survivors (slab ≠ [`DEAD_SLAB`]) sorted by slab with a
/// stable counting sort (within a slab, the previous order). The order is a function of the flake
/// data only (never of threads or chunking), ids are unchanged, and flakes near each other in z
/// sit near each other in memory, so the next frame's stencil reads hit cache.
pub fn slab_order(slabs: &[u32], nslabs: usize) -> Vec<u32> {
    let mut order = Vec::new();
    slab_order_into(slabs, nslabs, &mut order);
    order
}

/// [`slab_order`] into `order` (its buffer reused).
///
/// Flakes arrive in runs of one slab (the previous frame's order, broken where a flake crossed
/// a layer, then the newborn: 4.6 flakes per run in a 600k-flake frame of fireball). The count
/// keeps four histograms (flakes `i mod 4`), so a run's increments do not form one counter's
/// store-to-load chain; the scatter writes a group of eight flakes of one slab as one block of
/// consecutive indices, other groups flake by flake. (Until wave 24 both passes went run by
/// run through a list of the runs: 2× slower on such short runs, BENCHMARKS.md.) Chunks of the
/// flakes are counted and scattered on the rayon pool, each chunk into its own ranges of the
/// slabs (the stable order: slab by slab, chunk by chunk within a slab), so the order is the same
/// for any thread count and any chunking.
pub fn slab_order_into(slabs: &[u32], nslabs: usize, order: &mut Vec<u32>) {
    slab_order_with(slabs, nslabs, order, &mut SlabScratch::default());
}

/// The per-chunk buffers of [`slab_order_with`] (each chunk's count per slab, four histograms
/// while it counts), kept between calls: a frame's sort then allocates nothing once they are
/// large enough. What they hold between calls is never read: every call clears them first.
#[derive(Clone, Debug, Default)]
pub struct SlabScratch {
    parts: Vec<Vec<u32>>,
}

/// [`slab_order_into`] through the buffers of `scratch` (the same order).
pub fn slab_order_with(
    slabs: &[u32],
    nslabs: usize,
    order: &mut Vec<u32>,
    scratch: &mut SlabScratch,
) {
    // chunks large enough that counting the slabs (four histograms of nslabs + 1 counters each,
    // cleared and summed per chunk) stays small next to them: ≤ 1 counter per 4 flakes
    let chunk = (slabs.len() / rayon::current_num_threads().max(1))
        .max(64 * 1024)
        .max(16 * (nslabs + 1));
    slab_order_chunked(slabs, nslabs, order, chunk, scratch);
}

/// [`slab_order_with`] with chunks of `chunk` flakes (≥ 1).
fn slab_order_chunked(
    slabs: &[u32],
    nslabs: usize,
    order: &mut Vec<u32>,
    chunk: usize,
    scratch: &mut SlabScratch,
) {
    assert!(slabs.len() <= u32::MAX as usize, "flake index past u32");
    let chunk = chunk.max(1);
    // per chunk: its count per slab, in buffers kept from the last call (more of them than
    // chunks stay for a later call)
    let nchunks = slabs.len().div_ceil(chunk);
    if scratch.parts.len() < nchunks {
        scratch.parts.resize_with(nchunks, Default::default);
    }
    let parts = &mut scratch.parts[..nchunks];
    parts
        .par_iter_mut()
        .zip(slabs.par_chunks(chunk))
        .for_each(|(k, part)| count_slabs(part, nslabs, k));
    // offsets: slab by slab, chunk by chunk
    let mut at = 0u32;
    for s in 0..nslabs {
        for k in parts.iter_mut() {
            let n = k[s];
            k[s] = at;
            at += n;
        }
    }
    order.clear();
    order.resize(at as usize, 0);
    let out = SharedOut(order.as_mut_ptr(), order.len());
    parts
        .par_iter_mut()
        .zip(slabs.par_chunks(chunk))
        .enumerate()
        .for_each(|(c, (next, part))| {
            // SAFETY: the offsets give every survivor of every chunk its own position below
            // `order.len()` (this chunk's flakes of slab `s` fill its range of that slab, from
            // its offset to the next chunk's or slab's), so no two writes meet
            unsafe { out.scatter(part, (c * chunk) as u32, next) };
        });
}

/// `k` becomes the count of `part`'s flakes in each of the `nslabs` slabs (the dead not
/// counted). Four histograms for the flakes at `i mod 4`, summed at the end: flakes of one slab
/// follow each other in runs (4.6 flakes on average in a 600k-flake frame of fireball), and one
/// counter's increments would form a store-to-load chain. A slab past the last that is not
/// [`DEAD_SLAB`] (a broken caller) panics, as an index out of its bounds.
fn count_slabs(part: &[u32], nslabs: usize, k: &mut Vec<u32>) {
    // bin 0 takes the dead (DEAD_SLAB + 1 wraps to 0), bin s + 1 slab s
    let w = nslabs + 1;
    k.clear();
    k.resize(4 * w, 0);
    let bin = |s: u32| s.wrapping_add(1) as usize;
    {
        let (h0, rest) = k.split_at_mut(w);
        let (h1, rest) = rest.split_at_mut(w);
        let (h2, h3) = rest.split_at_mut(w);
        let mut q = part.chunks_exact(4);
        for g in &mut q {
            h0[bin(g[0])] += 1;
            h1[bin(g[1])] += 1;
            h2[bin(g[2])] += 1;
            h3[bin(g[3])] += 1;
        }
        for &s in q.remainder() {
            h0[bin(s)] += 1;
        }
    }
    // slab s's four bins into k[s] (rising s: bin s + 1 of the first histogram is read before
    // k[s + 1] is written)
    for s in 0..nslabs {
        k[s] = k[s + 1] + k[w + s + 1] + k[2 * w + s + 1] + k[3 * w + s + 1];
    }
    k.truncate(nslabs);
}

/// `order`'s buffer, written at disjoint positions by the chunks of [`slab_order_into`].
struct SharedOut(*mut u32, usize);
// SAFETY: only `scatter` at disjoint positions (the caller's guarantee) goes through it
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// Write `base + i` at position `next[s]` for each flake `i` of `part` in slab `s` (in
    /// `part`'s order, each slab's position then advanced); the dead (any slab past
    /// `next`'s, i.e. [`DEAD_SLAB`]) are skipped.
    ///
    /// # Safety
    /// For each slab `s`, `next[s]` + the count of `part`'s flakes in `s` ≤ the buffer's length,
    /// and no other thread writes or reads those positions meanwhile.
    unsafe fn scatter(&self, part: &[u32], base: u32, next: &mut [u32]) {
        // eight flakes at a time: all of one slab (a run: eight consecutive indices at once),
        // else one by one
        let mut groups = part.chunks_exact(8);
        let mut i = base;
        for g in &mut groups {
            let s = g[0];
            if g.iter().all(|&t| t == s) {
                if let Some(k) = next.get_mut(s as usize) {
                    let at = *k as usize;
                    assert!(at + 8 <= self.1, "slab order past its buffer");
                    let dst = std::slice::from_raw_parts_mut(self.0.add(at), 8);
                    for (t, d) in dst.iter_mut().enumerate() {
                        *d = i + t as u32;
                    }
                    *k += 8;
                }
            } else {
                for (t, &s) in g.iter().enumerate() {
                    self.put(next, s, i + t as u32);
                }
            }
            i += 8;
        }
        for (t, &s) in groups.remainder().iter().enumerate() {
            self.put(next, s, i + t as u32);
        }
    }

    /// Write `value` at `next[s]` and advance it (nothing for a dead flake: `s` past `next`).
    ///
    /// # Safety
    /// As [`SharedOut::scatter`].
    #[inline]
    unsafe fn put(&self, next: &mut [u32], s: u32, value: u32) {
        if let Some(k) = next.get_mut(s as usize) {
            let at = *k as usize;
            assert!(at < self.1, "slab order past its buffer");
            *self.0.add(at) = value;
            *k += 1;
        }
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn frame_path(f: &FireFrame) -> Subject {
    Subject::named(format!("frame {}", f.frame))
}

/// Check that a frame's grids are consistent (and consistent with the previous frame: its
/// number and transform).
fn check_frame(fire: &FireFrame, prev: Option<(i64, &Transform)>) -> Result<()> {
    let n = fire.dims.len();
    if fire.dims.as_array() != fire.bbox.dims() {
        return Err(Error::invalid(
            frame_path(fire),
            "dense dims do not match the index box",
        ));
    }
    for (name, g) in fire.scalar_grids() {
        if g.len() != n {
            return Err(Error::invalid(
                frame_path(fire),
                format!("grid {name} has {} values for {n} voxels", g.len()),
            ));
        }
    }
    if fire.transform.voxel_size.iter().any(|&h| !above(h, 0.0)) {
        return Err(Error::invalid(frame_path(fire), "voxel size must be > 0"));
    }
    if let Some((pframe, ptransform)) = prev {
        if *ptransform != fire.transform {
            return Err(Error::not_supported(
                frame_path(fire),
                format!(
                    "the transform changed since frame {pframe} ({ptransform:?} → {:?}); energy changes need one voxel grid",
                    fire.transform
                ),
            ));
        }
    }
    Ok(())
}

/// One frame with a generic advector (no per-frame ember inputs).
pub fn step(
    params: &Params,
    state: &mut State,
    fire: FireFrame,
    emitter: &dyn Emitter,
    advector: &dyn Advector,
) -> Result<FrameStats> {
    step_with(
        params,
        &FrameInputs::default(),
        state,
        fire,
        emitter,
        advector,
    )
}

/// One frame with a generic advector and the frame's ember inputs (keyed amount, emission mask,
/// collision SDF).
pub fn step_with(
    params: &Params,
    inputs: &FrameInputs,
    state: &mut State,
    fire: FireFrame,
    emitter: &dyn Emitter,
    advector: &dyn Advector,
) -> Result<FrameStats> {
    step_impl(params, inputs, state, fire, emitter, |ctx, fl| {
        advector.advect(ctx, fl)
    })
}

/// One frame with the physics advector, appending a [`StepRecord`] per flake and substep to `rec`
/// (the velocity-modifier dataset). `state.births` holds the frame's births afterwards.
pub fn step_recorded(
    params: &Params,
    state: &mut State,
    fire: FireFrame,
    emitter: &dyn Emitter,
    advector: &PhysicsAdvector,
    rec: &mut Vec<StepRecord>,
) -> Result<FrameStats> {
    step_impl(
        params,
        &FrameInputs::default(),
        state,
        fire,
        emitter,
        |ctx, fl| advector.advect_recording(ctx, fl, Some(rec)),
    )
}

fn step_impl(
    params: &Params,
    inputs: &FrameInputs,
    state: &mut State,
    fire: FireFrame,
    emitter: &dyn Emitter,
    advect: impl FnOnce(&AdvectContext, &mut Flakes),
) -> Result<FrameStats> {
    params.validate()?;
    // the kept previous frame (a resume sets it) or the last step's number and transform
    let prev = match &state.prev {
        Some(p) => Some((p.frame, &p.transform)),
        None => state.prev_transform.as_ref().map(|(f, t)| (*f, t)),
    };
    check_frame(&fire, prev)?;
    if !(inputs.amount >= 0.0 && inputs.amount.is_finite()) {
        return Err(Error::param(
            "amount",
            format!(
                "frame {}: must be finite and ≥ 0, got {}",
                fire.frame, inputs.amount
            ),
        ));
    }
    let dt = params.dt();
    let frame = fire.frame;
    let em = &params.ember;
    // the optional flake columns this run tracks
    if em.tumble {
        state.flakes.track_spin();
    }
    if em.needs_state(inputs.collider.is_some()) {
        state.flakes.track_state();
    }

    // birth
    let t0 = Instant::now();
    let ectx = EmitContext {
        frame,
        seed: params.seed,
        dt,
        cur: &fire,
        prev: state.prev.as_ref(),
        spawn: &params.spawn,
        amount: inputs.amount,
        mask: inputs.mask,
    };
    emitter.emit(&ectx, &mut state.births);
    let born = state.births.len() as u64;
    if u64::from(state.next_id) + born > u64::from(u32::MAX) {
        return Err(Error::invalid(
            frame_path(&fire),
            "flake ids exhausted (more than 2^32 births in one run)",
        ));
    }
    for (k, id) in state.births.flakes.id.iter_mut().enumerate() {
        *id = state.next_id + k as u32;
    }
    state.next_id += born as u32;
    let first_born = state.flakes.len();
    state.flakes.extend_from(&state.births.flakes);
    if em.tumble {
        ember::orient_births(params.seed, &mut state.flakes, first_born);
    }
    let t_birth = ms(t0);

    // advection (collisions after every substep), the ember terms, death
    let t1 = Instant::now();
    let collider = inputs
        .collider
        .map(|g| Collider::new(g, inputs.collider_prev, dt, em.collision));
    let forces = ember::Forces::for_frame(
        em,
        &params.motion,
        params.seed,
        (frame as f64 * dt as f64) as f32,
        state.flakes.state.is_some(),
    );
    let actx = AdvectContext {
        frame,
        seed: params.seed,
        dt,
        substeps: params.substeps,
        fire: &fire,
        collider: collider.as_ref(),
        forces: forces.as_ref(),
    };
    advect(&actx, &mut state.flakes);
    ember::end_frame(
        &ember::FramePass {
            fire: &fire,
            motion: &params.motion,
            ember: em,
            forces: forces.as_ref(),
            dt,
        },
        &mut state.flakes,
    );
    let domain = params.domain.unwrap_or_else(|| {
        let (min, max) = fire.world_bounds();
        let pad = [0, 1, 2].map(|a| params.domain_padding * fire.transform.voxel_size[a] as f32);
        Bounds {
            min: [0, 1, 2].map(|a| min[a] - pad[a]),
            max: [0, 1, 2].map(|a| max[a] + pad[a]),
        }
    });
    let fl = &state.flakes;
    let min2 = params.min_speed * params.min_speed;
    let kill_ash = em.ash == ember::AshMode::Kill;
    // one pass: the slab (z voxel layer of this frame's grid) of every surviving flake, or
    // `DEAD_SLAB` for a flake that dies; then a stable counting sort by slab is the compaction
    let rule = Survival {
        domain,
        min2,
        kill_ash,
        slab: Slab::of_frame(&fire),
    };
    let mut sc = std::mem::take(&mut state.scratch);
    // in parallel chunks of the columns (the same slabs for any thread count)
    let n = fl.len();
    sc.gather.id.resize(n, 0);
    const KEEP_CHUNK: usize = 4096;
    sc.gather
        .id
        .par_chunks_mut(KEEP_CHUNK)
        .enumerate()
        .for_each(|(k, out)| {
            let r = k * KEEP_CHUNK..k * KEEP_CHUNK + out.len();
            let cols = Cols {
                p: [&fl.px[r.clone()], &fl.py[r.clone()], &fl.pz[r.clone()]],
                v: [&fl.vx[r.clone()], &fl.vy[r.clone()], &fl.vz[r.clone()]],
                age: &fl.age[r.clone()],
                life: &fl.life[r.clone()],
                temperature: &fl.temperature[r.clone()],
                state: fl.state.as_deref().map(|s| &s[r.clone()]),
            };
            // the vector loop where the CPU has it (the same slabs)
            rule.pass(&cols, out, true);
        });
    let before = fl.len();
    slab_order_with(&sc.gather.id, rule.slab.nz, &mut sc.order, &mut sc.slab);
    state.snapshot = inputs.snapshot.and_then(|s| s.buffer());
    match state.snapshot.as_mut() {
        Some(copy) => state
            .flakes
            .gather_order_copy(&sc.order, &mut sc.gather, copy),
        None => state.flakes.gather_order_with(&sc.order, &mut sc.gather),
    }
    state.scratch = sc;
    let died = (before - state.flakes.len()) as u64;
    let t_advect = ms(t1);

    let (mean_speed, mean_temperature, ash) = frame_means(&state.flakes);
    let stats = FrameStats {
        frame,
        born,
        died,
        alive: state.flakes.len() as u64,
        mean_speed,
        mean_temperature,
        ash,
        times: StageTimes {
            read: 0.0,
            birth: t_birth,
            advect: t_advect,
            write: 0.0,
        },
        done_ms: 0.0,
    };
    state.prev_transform = Some((frame, fire.transform));
    // the frame stays for the next step's birth when the emitter reads it; else it goes back
    // now (with a previous frame a resume had read)
    let old = if emitter.needs_prev() {
        state.prev.replace(fire)
    } else {
        state.prev = None;
        Some(fire)
    };
    if state.recycle {
        state.retired = old;
    }
    state.frame = Some(frame);
    state.stats.push(stats);
    Ok(stats)
}

/// The mean speed, the mean temperature and the ash count of `fl` in one pass over the columns
/// (the compute thread's last serial pass of a frame): the same sums in the same order as
/// [`Flakes::mean_speed`], [`Flakes::mean_temperature`] and [`Flakes::ash_count`], so the same
/// values bit for bit, with the two f64 sums' add chains side by side instead of one pass each.
pub fn frame_means(fl: &Flakes) -> (f64, f64, u64) {
    let n = fl.len();
    if n == 0 {
        return (0.0, 0.0, 0);
    }
    // the neutral element `Sum for f64` folds from (the sums stay those of `.sum()`)
    let zero: f64 = std::iter::empty::<f64>().sum();
    let (mut speed, mut temp) = (zero, zero);
    let (vx, vy, vz, t) = (&fl.vx[..n], &fl.vy[..n], &fl.vz[..n], &fl.temperature[..n]);
    let speed_of = |k: usize| {
        let (a, b, c) = (vx[k] as f64, vy[k] as f64, vz[k] as f64);
        (a * a + b * b + c * c).sqrt()
    };
    // eight speeds at a time (independent: vector square roots, which bound the scalar loop),
    // then added one by one in order, so the sums are the same as the plain loop's
    const B: usize = 8;
    let whole = n / B * B;
    for k0 in (0..whole).step_by(B) {
        let (x, y, z) = (&vx[k0..k0 + B], &vy[k0..k0 + B], &vz[k0..k0 + B]);
        let mut sp = [0f64; B];
        for j in 0..B {
            let (a, b, c) = (x[j] as f64, y[j] as f64, z[j] as f64);
            sp[j] = a * a + b * b + c * c;
        }
        sqrt8(&mut sp);
        for (j, &v) in sp.iter().enumerate() {
            speed += v;
            temp += t[k0 + j] as f64;
        }
    }
    for k in whole..n {
        speed += speed_of(k);
        temp += t[k] as f64;
    }
    let ash = fl.state.as_ref().map_or(0, |s| {
        s.iter().filter(|&&b| b & flake_state::ASH != 0).count()
    });
    (speed / n as f64, temp / n as f64, ash as u64)
}

/// The square roots of eight values in place (correctly rounded, as `f64::sqrt`): two at a time
/// with SSE2 (every x86-64 CPU has it; the compiler keeps this loop scalar otherwise).
fn sqrt8(v: &mut [f64; 8]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_loadu_pd, _mm_sqrt_pd, _mm_storeu_pd};
        for p in v.chunks_exact_mut(2) {
            // SAFETY: SSE2 is part of x86-64; `p` holds two f64 (unaligned loads and stores)
            unsafe { _mm_storeu_pd(p.as_mut_ptr(), _mm_sqrt_pd(_mm_loadu_pd(p.as_ptr()))) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    for x in v.iter_mut() {
        *x = x.sqrt();
    }
}

/// Per-stage medians over frames, in ms/frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub frames: usize,
    pub total_born: u64,
    pub max_alive: u64,
    pub median: StageTimes,
    /// Median of birth + advection.
    pub median_compute: f64,
    /// Median of the whole frame (read + birth + advect + write).
    pub median_total: f64,
}

pub fn summarize(stats: &[FrameStats]) -> Summary {
    let col = |f: fn(&FrameStats) -> f64| median(stats.iter().map(f).collect());
    Summary {
        frames: stats.len(),
        total_born: stats.iter().map(|s| s.born).sum(),
        max_alive: stats.iter().map(|s| s.alive).max().unwrap_or(0),
        median: StageTimes {
            read: col(|s| s.times.read),
            birth: col(|s| s.times.birth),
            advect: col(|s| s.times.advect),
            write: col(|s| s.times.write),
        },
        median_compute: col(|s| s.times.birth + s.times.advect),
        median_total: col(|s| s.times.read + s.times.birth + s.times.advect + s.times.write),
    }
}

/// A text table like the paper's Table 1: per-stage median ms/frame for a method.
pub fn summary_table(method: &str, stats: &[FrameStats]) -> String {
    let s = summarize(stats);
    let mut t = String::new();
    t.push_str(&format!(
        "{:<10} {:>7} {:>10} {:>10} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "method",
        "frames",
        "born",
        "max alive",
        "read",
        "birth",
        "advect",
        "write",
        "compute",
        "total"
    ));
    t.push_str(&format!(
        "{:<10} {:>7} {:>10} {:>10} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}\n",
        method,
        s.frames,
        s.total_born,
        s.max_alive,
        s.median.read,
        s.median.birth,
        s.median.advect,
        s.median.write,
        s.median_compute,
        s.median_total
    ));
    t.push_str("(median ms/frame per stage; compute = birth + advect)\n");
    t
}

/// How input velocities are expressed (`--velocity-unit`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum VelocityUnit {
    /// World units per second (Houdini, EmberGen, the built-in solver).
    #[default]
    WorldPerSecond,
    /// Voxels per frame.
    VoxelsPerFrame,
    /// Voxels per solver time unit, with `time_units_per_frame` solver time units per frame
    /// (mantaflow: `s.timestep`/frame, cells per time unit).
    VoxelsPerTimeUnit,
}

fireflakes_base::choices!(VelocityUnit { WorldPerSecond = "world-per-second": "world units per second (Houdini, EmberGen, the built-in solver)", VoxelsPerFrame = "voxels-per-frame": "voxels per frame", VoxelsPerTimeUnit = "voxels-per-time-unit": "voxels per solver time unit (mantaflow), with --time-units-per-frame" });

/// The factor that turns input velocities into world units per second:
/// `world/s = input · factor · velocity_scale`.
pub fn velocity_factor(
    unit: VelocityUnit,
    voxel_size: f64,
    fps: f32,
    time_units_per_frame: f32,
    velocity_scale: f32,
) -> f32 {
    let base = match unit {
        VelocityUnit::WorldPerSecond => 1.0,
        VelocityUnit::VoxelsPerFrame => voxel_size * fps as f64,
        VelocityUnit::VoxelsPerTimeUnit => voxel_size * time_units_per_frame as f64 * fps as f64,
    };
    (base * velocity_scale as f64) as f32
}

/// Multiply a frame's velocity by `factor` (parallel, in place).
pub fn scale_velocity(fire: &mut FireFrame, factor: f32) {
    if factor == 1.0 {
        return;
    }
    for c in &mut fire.vel {
        c.par_iter_mut()
            .with_min_len(1 << 14)
            .for_each(|x| *x *= factor);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::advect::MotionParams;

    /// The one-pass frame statistics equal the three separate passes bit for bit: random flakes
    /// (±0 and negative temperatures, a NaN speed, some ash), all temperatures −0, one flake, none.
    #[test]
    fn frame_means_are_the_separate_passes_bit_for_bit() {
        use fireflakes_base::flakes::Flake;
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut fl = Flakes::new();
        for id in 0..5000u32 {
            let mut u = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 40) as f32 / (1u64 << 24) as f32 * 8.0 - 4.0
            };
            let temperature = match id % 7 {
                0 => -0.0,
                1 => 0.0,
                _ => u() * 300.0,
            };
            let v = [u(), u(), if id == 77 { f32::NAN } else { u() }];
            fl.push(Flake {
                p: [u(), u(), u()],
                v,
                temperature,
                age: 0.0,
                life: 1.0,
                pscale: 0.01,
                id,
            });
        }
        let separate = |f: &Flakes| {
            (
                f.mean_speed().to_bits(),
                f.mean_temperature().to_bits(),
                f.ash_count() as u64,
            )
        };
        let fused = |f: &Flakes| {
            let (s, t, a) = frame_means(f);
            (s.to_bits(), t.to_bits(), a)
        };
        assert_eq!(fused(&fl), separate(&fl));
        // without the NaN speed (a finite sum to compare too)
        fl.vz[77] = 1.0;
        assert_eq!(fused(&fl), separate(&fl));
        fl.track_state();
        for (k, s) in fl.state.as_mut().unwrap().iter_mut().enumerate() {
            *s = if k % 3 == 0 { flake_state::ASH } else { 0 };
        }
        assert_eq!(fused(&fl), separate(&fl));
        assert_eq!(frame_means(&fl).2, 1667);
        let mut neg = fl.clone();
        neg.temperature.iter_mut().for_each(|t| *t = -0.0);
        assert_eq!(fused(&neg), separate(&neg));
        let one = fl.select(&[5]);
        assert_eq!(fused(&one), separate(&one));
        assert_eq!(fused(&Flakes::new()), separate(&Flakes::new()));
        // every length around the blocks of eight speeds (a tail of 0..7 after whole blocks)
        for n in [7usize, 8, 9, 15, 16, 17, 4093, 4999] {
            let part = fl.select(&(0..n).collect::<Vec<_>>());
            assert_eq!(fused(&part), separate(&part), "{n} flakes");
        }
    }
    use crate::emit::PhysicsBirth;
    use fireflakes_firesim::plume::{plume_frame, PlumeParams};

    fn run_frames(
        pp: &PlumeParams,
        params: &Params,
        frames: std::ops::RangeInclusive<i64>,
    ) -> State {
        let birth = PhysicsBirth {
            birth_chance: 0.3,
            ..PhysicsBirth::default()
        };
        let adv = PhysicsAdvector::new(MotionParams::default());
        let mut st = State::new();
        for f in frames {
            step(params, &mut st, plume_frame(pp, f), &birth, &adv).unwrap();
        }
        st
    }

    /// An emitter that does not read the previous frame (as the generator): each frame goes
    /// back at the end of its step ([`State::retired`]) instead of staying as `prev`, and the
    /// next frame's transform check still runs, for it and for the physics birth that keeps
    /// its frame; a previous frame a resume had set is let go at the first step.
    #[test]
    fn frames_go_back_at_once_when_the_emitter_does_not_read_the_previous_one() {
        struct CurrentOnly;
        impl Emitter for CurrentOnly {
            fn emit(&self, _: &EmitContext, out: &mut Births) {
                out.clear();
            }
            fn needs_prev(&self) -> bool {
                false
            }
        }
        let pp = PlumeParams::small();
        let params = Params::default();
        let adv = PhysicsAdvector::new(MotionParams::default());
        let physics = PhysicsBirth::default();
        for (name, em) in [
            ("current only", &CurrentOnly as &dyn Emitter),
            ("physics", &physics),
        ] {
            let keeps = em.needs_prev();
            let mut st = State {
                recycle: true,
                // as a resume sets it
                prev: Some(plume_frame(&pp, 1)),
                ..State::new()
            };
            for f in 2..=3 {
                step(&params, &mut st, plume_frame(&pp, f), em, &adv).unwrap();
                assert_eq!(
                    st.prev.as_ref().map(|p| p.frame),
                    keeps.then_some(f),
                    "{name}"
                );
                assert_eq!(
                    st.retired.take().map(|p| p.frame),
                    Some(if keeps { f - 1 } else { f }),
                    "{name}, frame {f}"
                );
                assert_eq!(st.prev_transform.map(|(k, _)| k), Some(f), "{name}");
            }
            let mut moved = plume_frame(&pp, 4);
            moved.transform.origin[0] += 0.5;
            let e = step(&params, &mut st, moved, em, &adv).unwrap_err();
            assert!(
                e.to_string()
                    .contains("the transform changed since frame 3"),
                "{name}: {e}"
            );
        }
    }

    #[test]
    fn slab_order_is_a_stable_permutation_of_the_survivors() {
        let slabs = [3, DEAD_SLAB, 0, 3, 1, DEAD_SLAB, 0, 2, 1, 3];
        assert_eq!(slab_order(&slabs, 4), vec![2, 6, 4, 8, 7, 0, 3, 9]);
        assert!(slab_order(&[DEAD_SLAB; 5], 4).is_empty());
        assert!(slab_order(&[], 1).is_empty());
    }

    /// The chunked sort is the plain stable sort of the survivors by slab, for any chunk size
    /// (chunk edges inside runs and inside the scatter's groups of eight, one flake per chunk,
    /// one chunk) and thread count, with long runs of one slab and with short ones (a frame
    /// of fireball: 4.6 flakes per run).
    #[test]
    fn slab_order_chunks_are_the_stable_sort() {
        for max_run in [40.0, 3.0] {
            slab_order_chunks_are_the_stable_sort_with(max_run);
        }
    }

    /// A slab past the last that is not `DEAD_SLAB` is a broken caller: it panics (as an index
    /// out of bounds) instead of dropping the flake as dead.
    #[test]
    #[should_panic]
    fn a_slab_past_the_last_panics() {
        let mut got = Vec::new();
        slab_order_chunked(&[0, 1, 3, 1], 3, &mut got, 2, &mut SlabScratch::default());
    }

    fn slab_order_chunks_are_the_stable_sort_with(max_run: f32) {
        use fireflakes_base::rng::{Counter, Stream};
        let mut c = Counter::new(5, 0, 0, Stream::Training);
        let nslabs = 37;
        // runs of 1..max_run flakes of one slab (some dead), then scattered newborn
        let mut slabs = Vec::new();
        while slabs.len() < 150_000 {
            let s = if c.uniform() < 0.1 {
                DEAD_SLAB
            } else {
                (c.uniform() * nslabs as f32) as u32 % nslabs as u32
            };
            let run = 1 + (c.uniform() * max_run) as usize;
            slabs.extend(std::iter::repeat_n(s, run));
        }
        for _ in 0..5000 {
            slabs.push((c.uniform() * nslabs as f32) as u32 % nslabs as u32);
        }
        let mut want: Vec<u32> = (0..slabs.len() as u32)
            .filter(|&i| slabs[i as usize] != DEAD_SLAB)
            .collect();
        want.sort_by_key(|&i| slabs[i as usize]); // stable
        let mut got = vec![7u32; 3];
        // one scratch for every call below: each starts from the buffers (runs, counts, more
        // chunks than it needs) the call before left, and must give what a fresh one gives
        let mut sc = SlabScratch::default();
        for chunk in [
            1,
            2,
            7,
            8,
            9,
            39,
            40,
            1000,
            65_536,
            slabs.len(),
            slabs.len() + 1,
            3,
        ] {
            slab_order_chunked(&slabs, nslabs, &mut got, chunk, &mut sc);
            assert_eq!(got, want, "chunk {chunk}");
            let mut fresh = Vec::new();
            slab_order_chunked(
                &slabs,
                nslabs,
                &mut fresh,
                chunk,
                &mut SlabScratch::default(),
            );
            assert_eq!(fresh, want, "chunk {chunk}, fresh scratch");
        }
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| slab_order_into(&slabs, nslabs, &mut got));
            assert_eq!(got, want, "{threads} threads");
            pool.install(|| slab_order_with(&slabs, nslabs, &mut got, &mut sc));
            assert_eq!(got, want, "{threads} threads, reused scratch");
        }
        // every slab dead, none, one slab for all, fewer slabs than the stale counts: through
        // the scratch the 150k flakes left (stale runs in the chunks past the new ones' end)
        slab_order_chunked(&[DEAD_SLAB; 100], 3, &mut got, 7, &mut sc);
        assert!(got.is_empty());
        slab_order_chunked(&[2; 100], 3, &mut got, 7, &mut sc);
        assert_eq!(got, (0..100).collect::<Vec<u32>>());
        slab_order_chunked(&[1, 0, 1, 0, 2], 3, &mut got, 2, &mut sc);
        assert_eq!(got, vec![1, 3, 0, 2, 4]);
        slab_order_chunked(&[], 3, &mut got, 2, &mut sc);
        assert!(got.is_empty());
        // and the 150k again after the small ones (stale short counts, the chunks regrown)
        slab_order_chunked(&slabs, nslabs, &mut got, 39, &mut sc);
        assert_eq!(got, want, "after the small sorts");
        // a gather by the order moves every column with its id
        let pp = PlumeParams::small();
        let params = Params {
            seed: 4,
            ..Params::default()
        };
        let st = run_frames(&pp, &params, 1..=6);
        let mut fl = st.flakes.clone();
        fl.track_state();
        for (n, s) in fl.state.as_mut().unwrap().iter_mut().enumerate() {
            *s = (n % 7) as u8;
        }
        let before = fl.clone();
        sort_by_slab(&plume_frame(&pp, 6), &mut fl);
        assert_eq!(fl.len(), before.len());
        assert!(fl.check());
        let mut ids = fl.id.clone();
        ids.sort_unstable();
        let mut want = before.id.clone();
        want.sort_unstable();
        assert_eq!(ids, want, "not a permutation");
        for n in 0..fl.len() {
            let k = before.id.iter().position(|&i| i == fl.id[n]).unwrap();
            assert_eq!(fl.get(n), before.get(k));
            assert_eq!(
                fl.state.as_ref().unwrap()[n],
                before.state.as_ref().unwrap()[k]
            );
        }
    }

    #[test]
    fn ids_are_sequential_and_stats_are_consistent() {
        let pp = PlumeParams::small();
        let params = Params {
            seed: 3,
            ..Params::default()
        };
        let birth = PhysicsBirth {
            birth_chance: 0.3,
            ..PhysicsBirth::default()
        };
        let adv = PhysicsAdvector::new(MotionParams::default());
        let mut st = State::new();
        let mut alive = 0u64;
        for f in 1..=12 {
            let s = step(&params, &mut st, plume_frame(&pp, f), &birth, &adv).unwrap();
            assert_eq!(s.alive, alive + s.born - s.died);
            alive = s.alive;
            assert_eq!(s.alive as usize, st.flakes.len());
            assert!(st.flakes.check());
        }
        assert_eq!(st.stats.len(), 12);
        assert!(
            st.stats[0].born > 0,
            "first frame compared with an empty fire"
        );
        let total: u64 = st.stats.iter().map(|s| s.born).sum();
        assert!(total > 100, "{total}");
        assert_eq!(st.next_id as u64, total);
        // survivors are in slab order (z layer of the last frame's grid; within a slab the
        // previous frame's order); ids are unique
        let slab = Slab::of_frame(&plume_frame(&pp, 12));
        let slabs: Vec<u32> = st.flakes.pz.iter().map(|&z| slab.of(z)).collect();
        assert!(slabs.windows(2).all(|w| w[0] <= w[1]), "not in slab order");
        assert!(
            slabs
                .iter()
                .collect::<std::collections::BTreeSet<_>>()
                .len()
                > 3
        );
        let ids: std::collections::BTreeSet<u32> = st.flakes.id.iter().copied().collect();
        assert_eq!(ids.len(), st.flakes.len());
        // every flake is in the domain, fast enough and young enough
        let (lo, hi) = plume_frame(&pp, 12).world_bounds();
        for n in 0..st.flakes.len() {
            let fl = st.flakes.get(n);
            assert!((0..3).all(|a| fl.p[a] >= lo[a] && fl.p[a] <= hi[a]));
            assert!(fl.age < fl.life);
        }
        assert!(st.stats.iter().skip(3).all(|s| s.mean_speed > 0.1));
        let table = summary_table("physics", &st.stats);
        assert!(table.contains("physics") && table.contains(&total.to_string()));
        let json = serde_json::to_string(&st.stats).unwrap();
        let back: Vec<FrameStats> = serde_json::from_str(&json).unwrap();
        assert_eq!(back.len(), st.stats.len());
        for (b, s) in back.iter().zip(&st.stats) {
            assert_eq!(
                (b.frame, b.born, b.died, b.alive),
                (s.frame, s.born, s.died, s.alive)
            );
            assert!((b.mean_speed - s.mean_speed).abs() <= 1e-12 * s.mean_speed.max(1.0));
            assert!((b.times.advect - s.times.advect).abs() <= 1e-12 * s.times.advect.max(1.0));
        }
    }

    #[test]
    fn the_same_seed_gives_identical_flakes_with_one_and_two_threads() {
        let pp = PlumeParams::small();
        let params = Params {
            seed: 11,
            ..Params::default()
        };
        let go = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
                .install(|| run_frames(&pp, &params, 1..=10))
        };
        let a = go(1);
        let b = go(2);
        assert!(a.flakes.len() > 20, "{}", a.flakes.len());
        assert_eq!(a.flakes, b.flakes);
        assert_eq!(a.next_id, b.next_id);
        let c = run_frames(&pp, &Params { seed: 12, ..params }, 1..=10);
        assert_ne!(a.flakes, c.flakes);
    }

    #[test]
    fn flakes_rise_and_die_by_age_and_speed() {
        let pp = PlumeParams::small();
        let params = Params {
            seed: 1,
            spawn: SpawnParams {
                max_age: 0.25,
                life_spread: 0.0,
                ..SpawnParams::default()
            },
            ..Params::default()
        };
        let st = run_frames(&pp, &params, 1..=20);
        // life 0.25 s at 24 fps: no flake older than 6 frames survives
        assert!(st.flakes.age.iter().all(|&a| a < 0.25));
        let mean_vy: f32 = st.flakes.vy.iter().sum::<f32>() / st.flakes.len().max(1) as f32;
        assert!(mean_vy > 0.3, "flakes should rise: {mean_vy}");
        // a huge min speed kills everything
        let st = run_frames(
            &pp,
            &Params {
                min_speed: 1e6,
                ..params
            },
            1..=4,
        );
        assert_eq!(st.flakes.len(), 0);
        assert!(st.stats[3].born > 0 && st.stats[3].died == st.stats[3].born);
    }

    #[test]
    fn bad_params_and_frames_are_named_errors() {
        let pp = PlumeParams::small();
        let birth = PhysicsBirth::default();
        let adv = PhysicsAdvector::new(MotionParams::default());
        let mut st = State::new();
        let bad = Params {
            fps: 0.0,
            ..Params::default()
        };
        let e = step(&bad, &mut st, plume_frame(&pp, 1), &birth, &adv).unwrap_err();
        assert!(
            matches!(&e, Error::Param { field, .. } if field == "fps"),
            "{e}"
        );
        let mut f = plume_frame(&pp, 1);
        f.temperature.pop();
        let e = step(&Params::default(), &mut st, f, &birth, &adv).unwrap_err();
        assert!(e.to_string().contains("temperature"), "{e}");
        step(
            &Params::default(),
            &mut st,
            plume_frame(&pp, 1),
            &birth,
            &adv,
        )
        .unwrap();
        let mut f = plume_frame(&pp, 2);
        f.transform.voxel_size = [1.0; 3];
        let e = step(&Params::default(), &mut st, f, &birth, &adv).unwrap_err();
        assert!(e.to_string().contains("frame 2"), "{e}");
    }

    #[test]
    fn velocity_units() {
        // mantaflow: 2 cells per time unit, 0.5 time units per frame, 24 fps, voxel 0.1
        let f = velocity_factor(VelocityUnit::VoxelsPerTimeUnit, 0.1, 24.0, 0.5, 1.0);
        assert!((2.0 * f - 2.4).abs() < 1e-6);
        let f = velocity_factor(VelocityUnit::VoxelsPerFrame, 0.1, 24.0, 0.5, 2.0);
        assert!((f - 4.8).abs() < 1e-6);
        assert_eq!(
            velocity_factor(VelocityUnit::WorldPerSecond, 0.1, 24.0, 0.5, 1.0),
            1.0
        );
        let mut fr = plume_frame(&PlumeParams::small(), 1);
        let v0 = fr.vel[1][100];
        scale_velocity(&mut fr, 3.0);
        assert_eq!(fr.vel[1][100], 3.0 * v0);
    }
}
