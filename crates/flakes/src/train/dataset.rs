//! Training datasets built from the physics method (docs/networks.md, "Datasets").
//!
//! A [`SceneCollector`] runs the physics pipeline ([`pipeline::step_recorded`]) over the frames of one
//! scene as they arrive and keeps:
//!
//! - **generator samples**: per frame, every voxel with density > 0 is *evaluated*; a voxel where the
//!   physics emitter gave birth this frame is a positive (label 1), any other evaluated voxel a
//!   negative. Features `vx, vy, vz` (voxels/frame), `temperature`, `density`. 1:1 balance: every
//!   positive is kept (at most [`DatasetConfig::max_positives_per_frame`] and at most as many as there
//!   are negatives in the frame, chosen by the smallest sampling key), and exactly as many negatives are drawn — the ones with the smallest sampling keys
//!   `Counter(seed, frame, voxel_key, Stream::Training)`, i.e. a uniform sample without replacement
//!   that does not depend on traversal order or threads.
//! - **modifier samples**: one per flake and advection substep ([`StepRecord`]): the 7-point fire
//!   velocity stencil at the flake's voxel (21) and the flake velocity before the substep (3) →
//!   Δv = v(after substep) − v(before). All in voxels per frame: `v · dt / voxel_size` per axis
//!   ([`vpf_factor`]). The speed |v_flake| is binned ([`DatasetConfig::speed_bins`] bins of
//!   [`DatasetConfig::speed_bin_width`] voxels/frame, the last one open) and each bin of a scene keeps
//!   at most `bin_cap` samples (smallest keys `Counter(seed ^ MOD_SALT, frame, id·2^16 + substep)`),
//!   which flattens the speed histogram per scene as Choi et al. did.
//!
//! - **rollout samples** (optional, [`SceneCollector::with_rollout`]): the same modifier samples from
//!   a second run of the scene moved by a neural model, labelled with the physics' Δv from the
//!   states that run visits ([`RolloutAdvector`]; DAgger's data aggregation).
//!
//! [`Dataset::from_scenes`] concatenates the scenes and cuts both sets to their maxima (smallest keys
//! again, positives and negatives separately so the 1:1 balance survives).

use crate::advect::{AdvectContext, Advector, MotionParams, PhysicsAdvector, StepRecord};
use crate::emit::{global_index, voxel_key, PhysicsBirth};
use crate::neural::NeuralAdvector;
use crate::pipeline::{self, Params, State};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::Flakes;
use fireflakes_base::rng::{Counter, Stream};
use fireflakes_nn::{Model, ModifierArch, ModifierStep};
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// Generator input width.
pub const GEN_DIM: usize = 5;
/// Modifier input width of the paper's architecture.
pub const MOD_DIM: usize = 24;
/// Widest modifier input ([`ModifierArch::LocalExtended`]): the width samples are stored with
/// (the paper's 24, the two temperatures, the 6 local inputs); a dataset keeps its
/// architecture's columns ([`sample_columns`]).
pub const MOD_MAX: usize = 32;

/// The stored sample's columns an architecture's inputs are, in input order: the paper's 24, the
/// temperatures (24, 25) for [`ModifierArch::Extended`] and [`ModifierArch::LocalExtended`], the
/// offset and interpolated velocity (26..32) for [`ModifierArch::Local`] and
/// [`ModifierArch::LocalExtended`].
pub fn sample_columns(arch: ModifierArch) -> Vec<usize> {
    let mut c: Vec<usize> = (0..MOD_DIM).collect();
    if arch.has_temperatures() {
        c.extend([MOD_DIM, MOD_DIM + 1]);
    }
    if arch.has_local() {
        c.extend(MOD_DIM + 2..MOD_MAX);
    }
    debug_assert_eq!(c.len(), arch.inputs());
    c
}
/// Modifier output width.
pub const MOD_OUT: usize = 3;
/// Salt that separates the modifier sampling keys from the generator's.
pub const MOD_SALT: u64 = 0x4d4f_4444_4154_4131;
/// Salt of the rollout samples' keys ([`SceneCollector::with_rollout`]), so they never share a
/// key with the physics run's samples of the same flake id and frame.
pub const ROLLOUT_SALT: u64 = 0x524f_4c4c_4f55_5431;
/// Salt of the ash samples' keys ([`AshRecording`]), so they never share a key with the paper
/// run's samples of the same flake id and frame.
pub const ASH_SALT: u64 = 0x4153_4852_4543_3031;
/// Salt of the perturbed-state samples ([`DatasetConfig::modifier_perturb`]): their keys and the
/// draw of each flake's velocity factor, so they never share a key with the physics run's samples
/// of the same flake id and frame.
pub const PERTURB_SALT: u64 = 0x5045_5254_5552_4231;

/// A second recording of every scene beside the paper one (`--ash-samples`): the same frames,
/// births and death rules under the ember life cycle `ember`, of which only the records of flakes
/// that are **ash** at the start of the frame are kept — the states (cold flakes falling against the
/// flow) the paper run never has. Its samples get their own speed bins and per-bin cap
/// ([`DatasetConfig::ash_bin_cap`]) and their own overall cut (`max_samples`), so the paper run's
/// samples are exactly those of a dataset without it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AshRecording {
    /// Ash modifier samples kept overall at most.
    pub max_samples: usize,
    /// The life cycle of the second run (`run`'s ember preset).
    pub ember: crate::ember::EmberParams,
}

/// Per-axis factor from world units/s to voxels per frame: `dt / voxel_size[a]`.
#[inline]
pub fn vpf_factor(dt: f32, voxel_size: [f64; 3]) -> [f32; 3] {
    [0, 1, 2].map(|a| (dt as f64 / voxel_size[a]) as f32)
}

/// `v` (world units/s) in voxels per frame.
#[inline]
pub fn to_vpf(v: [f32; 3], f: [f32; 3]) -> [f32; 3] {
    [v[0] * f[0], v[1] * f[1], v[2] * f[2]]
}

/// How the datasets are sampled and the physics run that labels them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetConfig {
    /// Seed of the physics run and of every sampling key.
    pub seed: u64,
    /// Pipeline parameters (fps, substeps, death rules) of the physics run.
    pub params: Params,
    pub birth: PhysicsBirth,
    pub motion: MotionParams,
    /// Positives kept per frame at most.
    pub max_positives_per_frame: usize,
    /// Generator samples kept overall at most (half born, half not).
    pub max_generator_samples: usize,
    /// Modifier samples kept overall at most.
    pub max_modifier_samples: usize,
    /// Speed bins of the modifier balance (the last bin is open-ended).
    pub speed_bins: usize,
    /// Width of a speed bin, voxels/frame.
    pub speed_bin_width: f32,
    /// Modifier targets per substep (Δv of one physics substep) or per frame (Δv over the whole
    /// frame, from the flake's state at the start of the frame): what the trained model's
    /// `modifier_step` says.
    #[serde(default)]
    pub modifier_step: ModifierStep,
    /// What the modifier sees (`--modifier-arch`); not serialised for the paper's inputs (the
    /// metadata of paper models stays as before).
    #[serde(default, skip_serializing_if = "ModifierArch::is_paper")]
    pub modifier_arch: ModifierArch,
    /// The model whose rollout states are labelled too (`--modifier-rollout`, as given; the
    /// collector gets the model itself from [`SceneCollector::with_rollout`]); not serialised
    /// when there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modifier_rollout: Option<String>,
    /// Perturbed-state labels (`--modifier-perturb F`): each frame the physics also advects a
    /// copy of its flakes whose velocities are scaled by `1 + F·u`, `u` uniform in [−1, 1) per
    /// flake and frame (keyed by [`PERTURB_SALT`]), and labels each with the physics' Δv from
    /// that state, so the modifier sees how the physics pulls a flake that is slower or faster
    /// than its own run back towards the flow. The samples share the speed bins and caps of the
    /// physics run's. Not serialised when there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modifier_perturb: Option<f32>,
    /// The ember recording whose ash records are added ([`AshRecording`]); not serialised when
    /// there is none (the metadata of earlier versions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ash: Option<AshRecording>,
}

impl Default for DatasetConfig {
    /// Birth chance 1 (every qualifying voxel gives birth: the "high birth chance" of the paper),
    /// the pipeline defaults otherwise (24 fps, 4 substeps), 20k positives per frame, 2M generator
    /// and 1.5M modifier samples, 16 speed bins of 0.25 voxels/frame, per-substep Δv targets (the embedded model's).
    fn default() -> Self {
        DatasetConfig {
            seed: 0,
            params: Params::default(),
            birth: PhysicsBirth {
                birth_chance: 1.0,
                ..PhysicsBirth::default()
            },
            motion: MotionParams::default(),
            max_positives_per_frame: 20_000,
            max_generator_samples: 2_000_000,
            max_modifier_samples: 1_500_000,
            speed_bins: 16,
            speed_bin_width: 0.25,
            modifier_step: ModifierStep::Substep,
            modifier_arch: ModifierArch::Paper,
            modifier_rollout: None,
            modifier_perturb: None,
            ash: None,
        }
    }
}

impl DatasetConfig {
    /// The per-scene, per-bin cap for `scenes` scenes: `ceil(2 · max_modifier_samples / (scenes ·
    /// bins))` (assumes about half the bins of a scene are populated; the global cut trims the rest).
    pub fn bin_cap(&self, scenes: usize) -> usize {
        (2 * self.max_modifier_samples).div_ceil((scenes * self.speed_bins).max(1))
    }

    /// The per-scene, per-bin cap of the ash samples for `scenes` scenes ([`AshRecording`]): the
    /// same rule as [`Self::bin_cap`] with `ash.max_samples`; 0 without an ash recording.
    pub fn ash_bin_cap(&self, scenes: usize) -> usize {
        self.ash.map_or(0, |a| {
            (2 * a.max_samples).div_ceil((scenes * self.speed_bins).max(1))
        })
    }

    /// The speed bin of a flake speed (voxels/frame).
    #[inline]
    pub fn speed_bin(&self, speed: f32) -> usize {
        let b = (speed / self.speed_bin_width).floor();
        if b.is_finite() && b >= 0.0 {
            (b as usize).min(self.speed_bins - 1)
        } else {
            self.speed_bins - 1
        }
    }

    /// Check the sampling values (named by their flags).
    pub fn validate(&self) -> Result<()> {
        self.params.validate()?;
        if self.speed_bins == 0 {
            return Err(Error::param("speed_bins", "must be at least 1"));
        }
        if !(self.speed_bin_width > 0.0 && self.speed_bin_width.is_finite()) {
            return Err(Error::param("speed_bin_width", "must be > 0"));
        }
        if self.max_generator_samples < 2 || self.max_modifier_samples == 0 {
            return Err(Error::param(
                "max_samples",
                "must allow at least 2 generator and 1 modifier sample",
            ));
        }
        if self.max_positives_per_frame == 0 {
            return Err(Error::param("max_positives_per_frame", "must be ≥ 1"));
        }
        if let Some(f) = self.modifier_perturb {
            fireflakes_base::limits::PERTURB_SPREAD
                .check(f)
                .map_err(|m| {
                    Error::param(
                        "modifier_perturb",
                        format!("the velocity factor's spread {m}"),
                    )
                })?;
        }
        if let Some(a) = &self.ash {
            if a.max_samples == 0 {
                return Err(Error::param("ash_samples", "must be at least 1"));
            }
            if !self.params.ember.is_paper() {
                return Err(Error::param(
                    "ash_samples",
                    "the ash come from a second recording under the ember life cycle, beside a \
                     main recording under the paper preset (preset paper)",
                ));
            }
            if !a.ember.extinguish_temperature.is_finite() {
                return Err(Error::param(
                    "ash_samples",
                    "the second recording's life cycle never puts a flake out (extinguish \
                     temperature −∞): it would have no ash",
                ));
            }
            a.ember.validate()?;
        }
        Ok(())
    }
}

/// Keeps the `cap` items with the smallest keys (ties: the earlier pushed).
#[derive(Clone, Debug)]
pub(crate) struct BottomK<T> {
    cap: usize,
    items: Vec<(u64, u64, T)>,
    pushed: u64,
}

impl<T> BottomK<T> {
    pub(crate) fn new(cap: usize) -> Self {
        BottomK {
            cap,
            items: Vec::new(),
            pushed: 0,
        }
    }
    pub(crate) fn push(&mut self, key: u64, t: T) {
        self.pushed += 1;
        if self.cap == 0 {
            return;
        }
        self.items.push((key, self.pushed, t));
        if self.items.len() >= 2 * self.cap.max(4096) {
            self.shrink();
        }
    }
    fn shrink(&mut self) {
        if self.items.len() > self.cap {
            self.items
                .select_nth_unstable_by_key(self.cap, |e| (e.0, e.1));
            self.items.truncate(self.cap);
        }
    }
    pub(crate) fn into_sorted(mut self) -> Vec<(u64, T)> {
        self.shrink();
        self.items.sort_unstable_by_key(|e| (e.0, e.1));
        self.items.into_iter().map(|(k, _, t)| (k, t)).collect()
    }
}

/// What [`sample_generator_frame`] found and kept in one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GeneratorFrame {
    /// Voxels with density > 0.
    pub evaluated: u64,
    /// Evaluated voxels marked born.
    pub positives: u64,
    pub positives_kept: u64,
    pub negatives_kept: u64,
}

/// The balanced generator samples of one frame, appended to `out`: every voxel with density > 0 is
/// evaluated; `born[n]` (dense index) marks the positives. Every positive is kept (at most
/// `max_positives` and at most as many as there are negatives, by the smallest sampling key
/// `Counter(seed, frame, voxel_key, Stream::Training)`), and exactly as many negatives, again by
/// the smallest keys: a uniform sample without replacement that does not depend on traversal
/// order or threads. Features `vx vy vz` in voxels per frame (`fac` from [`vpf_factor`]),
/// `temperature`, `density`.
pub fn sample_generator_frame(
    seed: u64,
    max_positives: usize,
    fire: &FireFrame,
    fac: [f32; 3],
    born: &[bool],
    out: &mut Vec<GenSample>,
) -> GeneratorFrame {
    let frame = fire.frame;
    let key_of = |n: usize| {
        let ijk = fire.dims.ijk(n);
        Counter::new(
            seed,
            frame,
            voxel_key(global_index(fire, ijk)),
            Stream::Training,
        )
        .next_u64()
    };
    let (mut evaluated, mut positives) = (0u64, 0u64);
    for n in 0..fire.len() {
        if fire.density[n] > 0.0 {
            evaluated += 1;
            positives += u64::from(born[n]);
        }
    }
    // exact 1:1: at most as many positives as there are negatives to pair them with
    let keep = (max_positives as u64).min(evaluated - positives) as usize;
    let mut pos = BottomK::new(keep);
    for n in 0..fire.len() {
        if fire.density[n] > 0.0 && born[n] {
            pos.push(key_of(n), n);
        }
    }
    let pos = pos.into_sorted();
    let mut neg = BottomK::new(pos.len());
    if !pos.is_empty() {
        for n in 0..fire.len() {
            if fire.density[n] > 0.0 && !born[n] {
                neg.push(key_of(n), n);
            }
        }
    }
    let neg = neg.into_sorted();
    let feat = |n: usize| {
        let v = to_vpf([fire.vel[0][n], fire.vel[1][n], fire.vel[2][n]], fac);
        [v[0], v[1], v[2], fire.temperature[n], fire.density[n]]
    };
    for &(k, n) in &pos {
        out.push((k, feat(n), 1));
    }
    for &(k, n) in &neg {
        out.push((k, feat(n), 0));
    }
    GeneratorFrame {
        evaluated,
        positives,
        positives_kept: pos.len() as u64,
        negatives_kept: neg.len() as u64,
    }
}

/// One generator sample: `(key, features, label)`.
pub type GenSample = (u64, [f32; GEN_DIM], u8);
/// One modifier sample: `(key, features, Δv)`.
pub type ModSample = (u64, [f32; MOD_MAX], [f32; MOD_OUT]);

/// What one frame contributed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameCounts {
    pub frame: i64,
    /// Voxels with density > 0.
    pub evaluated: u64,
    /// Evaluated voxels where the physics emitter gave birth (before the per-frame cap).
    pub positives: u64,
    /// Positives and negatives kept.
    pub positives_kept: u64,
    pub negatives_kept: u64,
    /// Flakes born and alive after the frame.
    pub born: u64,
    pub alive: u64,
    /// Substep records of the frame (modifier candidates).
    pub records: u64,
    /// Substep records of the rollout's flakes (0 without a rollout).
    #[serde(default)]
    pub rollout_records: u64,
    /// Flakes alive in the rollout after the frame.
    #[serde(default)]
    pub rollout_alive: u64,
    /// Substep records of the frame's perturbed copy (0 without perturbation).
    #[serde(default)]
    pub perturb_records: u64,
    /// Substep records of the ash recording's flakes that were ash at the start of the frame
    /// (0 without one), and its flakes alive after the frame.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ash_records: u64,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ash_alive: u64,
}

/// One frame of a rollout ([`SceneCollector::with_rollout`]): the mean Δv over the frame that the
/// rollout's model gave its flakes and the mean Δv the physics method gives the same flakes from
/// the same states (voxels/frame, before the ember terms; the whole frame whatever the model's
/// step). Their difference is the model's signed error on the states it visits itself.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RolloutFrame {
    pub frame: i64,
    /// Flakes advected (alive at the start of the frame's advection, births included).
    pub flakes: u64,
    pub dv_model: [f64; 3],
    pub dv_physics: [f64; 3],
}

/// Per-scene counts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneCounts {
    pub name: String,
    pub frames: usize,
    pub evaluated: u64,
    pub positives: u64,
    pub positives_kept: u64,
    pub negatives_kept: u64,
    pub born: u64,
    pub records: u64,
    /// Modifier samples kept per speed bin (after the per-bin cap).
    pub modifier_per_bin: Vec<u64>,
    /// Modifier candidates per speed bin (before the cap): the natural speed histogram.
    pub records_per_bin: Vec<u64>,
    /// Substep records of the rollout (included in `records_per_bin`; 0 without a rollout).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub rollout_records: u64,
    /// The rollout's frames (empty without a rollout).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rollout: Vec<RolloutFrame>,
    /// Substep records of the perturbed copies ([`DatasetConfig::modifier_perturb`]; included in
    /// `records_per_bin`; 0 without perturbation).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub perturb_records: u64,
    /// The ash recording ([`AshRecording`]; 0 / empty without one): its substep records of ash
    /// flakes, its candidates per speed bin (before the cap) and the samples kept per bin.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ash_records: u64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ash_records_per_bin: Vec<u64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ash_per_bin: Vec<u64>,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

impl SceneCounts {
    /// Natural birth rate π = positives / evaluated voxels.
    pub fn birth_rate(&self) -> f64 {
        if self.evaluated == 0 {
            0.0
        } else {
            self.positives as f64 / self.evaluated as f64
        }
    }
}

/// The samples of one scene.
#[derive(Clone, Debug)]
pub struct SceneData {
    pub counts: SceneCounts,
    pub generator: Vec<GenSample>,
    pub modifier: Vec<ModSample>,
    /// The ash recording's modifier samples ([`AshRecording`]; empty without one).
    pub ash: Vec<ModSample>,
}

/// Runs the physics method over one scene's frames and collects both datasets.
pub struct SceneCollector {
    cfg: DatasetConfig,
    state: State,
    advector: PhysicsAdvector,
    recs: Vec<StepRecord>,
    /// The records of the frame's perturbed copy ([`DatasetConfig::modifier_perturb`]).
    perturbed: Vec<StepRecord>,
    generator: Vec<GenSample>,
    bins: Vec<BottomK<([f32; MOD_MAX], [f32; MOD_OUT])>>,
    counts: SceneCounts,
    born_mask: Vec<bool>,
    rollout: Option<Rollout>,
    ash: Option<AshRun>,
}

/// The ash recording's run ([`AshRecording`]): its own state, advector, records and bins.
struct AshRun {
    params: Params,
    state: State,
    advector: PhysicsAdvector,
    recs: Vec<StepRecord>,
    /// The records of the flakes that were ash at the start of the frame.
    keep: Vec<StepRecord>,
    /// Those flakes' ids, sorted.
    ids: Vec<u32>,
    bins: Vec<BottomK<([f32; MOD_MAX], [f32; MOD_OUT])>>,
}

/// A second run of the scene beside the physics one: the same physics births and death rules, a
/// neural model's motion ([`RolloutAdvector`]).
struct Rollout {
    state: State,
    advector: RolloutAdvector,
}

/// Moves the flakes with a neural model and records, for every flake and substep, what the
/// physics method would do over the frame from the same state: the physics advector runs on a
/// copy of the flakes (every substep recorded, as in the physics run), then the neural advector
/// moves the flakes themselves. Used for DAgger-style datasets ([`SceneCollector::with_rollout`]):
/// the labels are the physics' Δv on the states the model visits, not only on the physics' own.
pub struct RolloutAdvector {
    pub physics: PhysicsAdvector,
    pub neural: NeuralAdvector,
    /// The physics records of the last [`Advector::advect`] call (flake order, then substep).
    pub recs: Mutex<Vec<StepRecord>>,
    /// The last call's means ([`RolloutFrame`]; `frame` from the context).
    pub last: Mutex<RolloutFrame>,
}

impl RolloutAdvector {
    /// The physics advector with `motion`; the neural one with `model` and the same heating and
    /// cooling rates. Its kernel path is the f32 path of the detected one ([`fireflakes_nn::Isa::f32_path`]):
    /// the samples a training machine collects do not depend on whether it has AMX (bf16), and
    /// AVX2 and AVX-512 machines give the same bits.
    pub fn new(motion: MotionParams, model: Arc<Model>) -> Self {
        let mut neural = NeuralAdvector::new(model);
        neural.isa = neural.isa.f32_path();
        neural.heat_rate = motion.heat_rate;
        neural.cool_rate = motion.cool_rate;
        RolloutAdvector {
            physics: PhysicsAdvector::new(motion),
            neural,
            recs: Mutex::new(Vec::new()),
            last: Mutex::new(RolloutFrame::default()),
        }
    }
}

impl Advector for RolloutAdvector {
    fn advect(&self, ctx: &AdvectContext, flakes: &mut Flakes) {
        let mut copy = flakes.clone();
        let mut recs = self.recs.lock().unwrap_or_else(|e| e.into_inner());
        recs.clear();
        self.physics
            .advect_recording(ctx, &mut copy, Some(&mut recs));
        let v0 = [flakes.vx.clone(), flakes.vy.clone(), flakes.vz.clone()];
        self.neural.advect(ctx, flakes);
        let fac = vpf_factor(ctx.dt, ctx.fire.transform.voxel_size);
        let mut f = RolloutFrame {
            frame: ctx.frame,
            flakes: flakes.len() as u64,
            ..RolloutFrame::default()
        };
        let (vm, vp) = (
            [&flakes.vx, &flakes.vy, &flakes.vz],
            [&copy.vx, &copy.vy, &copy.vz],
        );
        for a in 0..3 {
            for n in 0..flakes.len() {
                f.dv_model[a] += f64::from((vm[a][n] - v0[a][n]) * fac[a]);
                f.dv_physics[a] += f64::from((vp[a][n] - v0[a][n]) * fac[a]);
            }
            let d = flakes.len().max(1) as f64;
            f.dv_model[a] /= d;
            f.dv_physics[a] /= d;
        }
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = f;
    }
}

/// The physics advector of a [`DatasetConfig::modifier_perturb`] recording: each call first
/// advects a copy of the flakes whose velocities are scaled by [`perturb_factor`] (its records
/// into `recs.1`), then the flakes themselves exactly as [`PhysicsAdvector`] does (into `recs.0`),
/// so the physics run and its samples are those of a recording without perturbation.
struct PerturbRecorder<'a> {
    physics: &'a PhysicsAdvector,
    spread: f32,
    seed: u64,
    recs: Mutex<(Vec<StepRecord>, Vec<StepRecord>)>,
}

/// The velocity factor of flake `id` in `frame` under `--modifier-perturb spread`: `1 + spread·u`,
/// `u` uniform in [−1, 1) from `Counter(seed ^ PERTURB_SALT, frame, id)`.
pub fn perturb_factor(seed: u64, spread: f32, frame: i64, id: u32) -> f32 {
    let u = Counter::new(seed ^ PERTURB_SALT, frame, u64::from(id), Stream::Training).uniform();
    1.0 + spread * (2.0 * u - 1.0)
}

impl Advector for PerturbRecorder<'_> {
    fn advect(&self, ctx: &AdvectContext, flakes: &mut Flakes) {
        let mut g = self.recs.lock().unwrap_or_else(|e| e.into_inner());
        let (main, perturbed) = &mut *g;
        let mut copy = flakes.clone();
        for n in 0..copy.len() {
            let k = perturb_factor(self.seed, self.spread, ctx.frame, copy.id[n]);
            copy.vx[n] *= k;
            copy.vy[n] *= k;
            copy.vz[n] *= k;
        }
        self.physics
            .advect_recording(ctx, &mut copy, Some(perturbed));
        self.physics.advect_recording(ctx, flakes, Some(main));
    }
}

/// Bins the modifier samples of a frame's records (`recs`, flake order then substep): one per
/// record, or per flake and frame (first and last substep) for per-frame targets. Keys
/// `Counter(seed ^ salt, frame, id·2^16 + substep)`. Returns the number of records.
#[allow(clippy::too_many_arguments)]
fn bin_records(
    cfg: &DatasetConfig,
    recs: &[StepRecord],
    fire: &FireFrame,
    fac: [f32; 3],
    salt: u64,
    bins: &mut [BottomK<([f32; MOD_MAX], [f32; MOD_OUT])>],
    per_bin: &mut [u64],
) {
    let per_frame = cfg.modifier_step == ModifierStep::Frame;
    let mut k = 0;
    while k < recs.len() {
        let k0 = k;
        let r = &recs[k];
        // a flake's substeps are consecutive records (substep 0, 1, …)
        let mut last = k;
        if per_frame {
            while last + 1 < recs.len()
                && recs[last + 1].id == r.id
                && recs[last + 1].substep > recs[last].substep
            {
                last += 1;
            }
        }
        k = last + 1;
        let (x, y) = if per_frame {
            frame_sample(&recs[k0..=last], fac)
        } else {
            modifier_sample(r, fac)
        };
        let x = extend_sample(
            &x,
            r.temperature,
            fire.temperature[r.voxel as usize],
            record_local_inputs(r, fire, fac),
        );
        let speed = (x[21] * x[21] + x[22] * x[22] + x[23] * x[23]).sqrt();
        if !x.iter().chain(&y).all(|v| v.is_finite()) {
            continue;
        }
        let b = cfg.speed_bin(speed);
        per_bin[b] += 1;
        let key = Counter::new(
            cfg.seed ^ salt,
            r.frame,
            (u64::from(r.id) << 16) | u64::from(r.substep),
            Stream::Training,
        )
        .next_u64();
        bins[b].push(key, (x, y));
    }
}

impl SceneCollector {
    /// A collector for scene `name`; `bin_cap` modifier samples per speed bin at most (see
    /// [`DatasetConfig::bin_cap`]). With `cfg.ash` the scene is also recorded under its ember life
    /// cycle, keeping [`DatasetConfig::ash_bin_cap`]`(1)` ash samples per bin (one scene; set the
    /// cap for several with [`Self::with_ash_cap`]).
    pub fn new(name: &str, cfg: &DatasetConfig, bin_cap: usize) -> Result<Self> {
        cfg.validate()?;
        let params = Params {
            seed: cfg.seed,
            ..cfg.params
        };
        let ash = cfg.ash.map(|a| AshRun {
            params: Params {
                ember: a.ember,
                ..params
            },
            state: State::new(),
            advector: PhysicsAdvector::new(cfg.motion),
            recs: Vec::new(),
            keep: Vec::new(),
            ids: Vec::new(),
            bins: (0..cfg.speed_bins)
                .map(|_| BottomK::new(cfg.ash_bin_cap(1)))
                .collect(),
        });
        let ash_bins = if ash.is_some() { cfg.speed_bins } else { 0 };
        Ok(SceneCollector {
            cfg: DatasetConfig {
                params,
                ..cfg.clone()
            },
            state: State::new(),
            advector: PhysicsAdvector::new(cfg.motion),
            recs: Vec::new(),
            perturbed: Vec::new(),
            generator: Vec::new(),
            bins: (0..cfg.speed_bins).map(|_| BottomK::new(bin_cap)).collect(),
            counts: SceneCounts {
                name: name.to_string(),
                modifier_per_bin: vec![0; cfg.speed_bins],
                records_per_bin: vec![0; cfg.speed_bins],
                ash_records_per_bin: vec![0; ash_bins],
                ash_per_bin: vec![0; ash_bins],
                ..SceneCounts::default()
            },
            born_mask: Vec::new(),
            rollout: None,
            ash,
        })
    }

    /// At most `cap` ash samples per speed bin ([`DatasetConfig::ash_bin_cap`] for the number of
    /// scenes); no effect without an ash recording. Call before the first frame.
    pub fn with_ash_cap(mut self, cap: usize) -> Self {
        if let Some(a) = self.ash.as_mut() {
            a.bins.iter_mut().for_each(|b| *b = BottomK::new(cap));
        }
        self
    }

    /// Also runs the scene with `model`'s motion (the physics births and death rules) and adds,
    /// per flake and frame of that run, the physics' Δv from the flake's state there as a modifier
    /// sample ([`RolloutAdvector`]): DAgger's data aggregation, one round. The samples go into the
    /// same speed bins and caps as the physics run's (keys salted with [`ROLLOUT_SALT`]), so a
    /// full bin keeps about half of each; [`SceneCounts::rollout`] gets the per-frame means.
    pub fn with_rollout(mut self, model: Arc<Model>) -> Self {
        self.rollout = Some(Rollout {
            state: State::new(),
            advector: RolloutAdvector::new(self.cfg.motion, model),
        });
        self
    }

    /// One frame (velocity in world units/s): physics birth + advection with recording, then the
    /// samples of the frame (and the rollout's frame, if any).
    pub fn push(&mut self, fire: FireFrame) -> Result<FrameCounts> {
        let shadow = self.rollout.is_some().then(|| fire.clone());
        let ash_fire = self.ash.is_some().then(|| fire.clone());
        let cfg = &self.cfg;
        self.recs.clear();
        self.perturbed.clear();
        let st = match cfg.modifier_perturb {
            None => pipeline::step_recorded(
                &cfg.params,
                &mut self.state,
                fire,
                &cfg.birth,
                &self.advector,
                &mut self.recs,
            )?,
            Some(spread) => {
                let rec = PerturbRecorder {
                    physics: &self.advector,
                    spread,
                    seed: cfg.seed,
                    recs: Mutex::new((
                        std::mem::take(&mut self.recs),
                        std::mem::take(&mut self.perturbed),
                    )),
                };
                let st = pipeline::step(&cfg.params, &mut self.state, fire, &cfg.birth, &rec);
                (self.recs, self.perturbed) =
                    rec.recs.into_inner().unwrap_or_else(|e| e.into_inner());
                st?
            }
        };
        let fire = self
            .state
            .prev
            .as_ref()
            .expect("step_recorded keeps the frame");
        let dt = cfg.params.dt();
        let fac = vpf_factor(dt, fire.transform.voxel_size);
        let frame = fire.frame;
        let mut fc = FrameCounts {
            frame,
            born: st.born,
            alive: st.alive,
            records: self.recs.len() as u64,
            ..FrameCounts::default()
        };

        // generator: label = a birth in the voxel this frame
        self.born_mask.clear();
        self.born_mask.resize(fire.len(), false);
        for &v in &self.state.births.voxel {
            self.born_mask[v as usize] = true;
        }
        let g = sample_generator_frame(
            cfg.seed,
            cfg.max_positives_per_frame,
            fire,
            fac,
            &self.born_mask,
            &mut self.generator,
        );
        fc.evaluated = g.evaluated;
        fc.positives = g.positives;
        fc.positives_kept = g.positives_kept;
        fc.negatives_kept = g.negatives_kept;

        // modifier: one sample per flake and substep, or per flake and frame
        bin_records(
            cfg,
            &self.recs,
            fire,
            fac,
            MOD_SALT,
            &mut self.bins,
            &mut self.counts.records_per_bin,
        );

        // the perturbed copy: the same flakes at other speeds, labelled by the physics
        if cfg.modifier_perturb.is_some() {
            bin_records(
                cfg,
                &self.perturbed,
                fire,
                fac,
                MOD_SALT ^ PERTURB_SALT,
                &mut self.bins,
                &mut self.counts.records_per_bin,
            );
            fc.perturb_records = self.perturbed.len() as u64;
            self.counts.perturb_records += fc.perturb_records;
        }

        // the rollout: the same frame with the model's motion, labelled by the physics
        if let (Some(r), Some(sf)) = (self.rollout.as_mut(), shadow) {
            let rs = pipeline::step(&cfg.params, &mut r.state, sf, &cfg.birth, &r.advector)?;
            let rfire = r.state.prev.as_ref().expect("step keeps the frame");
            let recs = r.advector.recs.lock().unwrap_or_else(|e| e.into_inner());
            bin_records(
                cfg,
                &recs,
                rfire,
                fac,
                MOD_SALT ^ ROLLOUT_SALT,
                &mut self.bins,
                &mut self.counts.records_per_bin,
            );
            fc.rollout_records = recs.len() as u64;
            fc.rollout_alive = rs.alive;
            self.counts.rollout_records += fc.rollout_records;
            let last = *r.advector.last.lock().unwrap_or_else(|e| e.into_inner());
            self.counts.rollout.push(last);
        }

        // the ash recording: the same frame under the ember life cycle; only the records of the
        // flakes that were ash when it began (burning flakes are the paper run's)
        if let (Some(a), Some(af)) = (self.ash.as_mut(), ash_fire) {
            let fl = &a.state.flakes;
            a.ids.clear();
            a.ids
                .extend((0..fl.len()).filter(|&n| fl.is_ash(n)).map(|n| fl.id[n]));
            a.ids.sort_unstable();
            a.recs.clear();
            let st = pipeline::step_recorded(
                &a.params,
                &mut a.state,
                af,
                &cfg.birth,
                &a.advector,
                &mut a.recs,
            )?;
            let ids = &a.ids;
            a.keep.clear();
            a.keep.extend(
                a.recs
                    .iter()
                    .filter(|r| ids.binary_search(&r.id).is_ok())
                    .copied(),
            );
            let afire = a
                .state
                .prev
                .as_ref()
                .expect("step_recorded keeps the frame");
            bin_records(
                cfg,
                &a.keep,
                afire,
                fac,
                MOD_SALT ^ ASH_SALT,
                &mut a.bins,
                &mut self.counts.ash_records_per_bin,
            );
            fc.ash_records = a.keep.len() as u64;
            fc.ash_alive = st.alive;
            self.counts.ash_records += fc.ash_records;
        }

        let c = &mut self.counts;
        c.frames += 1;
        c.evaluated += fc.evaluated;
        c.positives += fc.positives;
        c.positives_kept += fc.positives_kept;
        c.negatives_kept += fc.negatives_kept;
        c.born += fc.born;
        c.records += fc.records;
        Ok(fc)
    }

    /// The scene's samples and counts.
    pub fn finish(self) -> SceneData {
        let mut counts = self.counts;
        let mut modifier = Vec::new();
        for (b, bin) in self.bins.into_iter().enumerate() {
            let v = bin.into_sorted();
            counts.modifier_per_bin[b] = v.len() as u64;
            modifier.extend(v.into_iter().map(|(k, (x, y))| (k, x, y)));
        }
        let mut ash = Vec::new();
        for (b, bin) in self.ash.into_iter().flat_map(|a| a.bins).enumerate() {
            let v = bin.into_sorted();
            counts.ash_per_bin[b] = v.len() as u64;
            ash.extend(v.into_iter().map(|(k, (x, y))| (k, x, y)));
        }
        SceneData {
            counts,
            generator: self.generator,
            modifier,
            ash,
        }
    }
}

/// The stored sample: the paper's 24 features, then the [`ModifierArch::Extended`] ones — the
/// flake temperature and the fire temperature at its voxel at the start of the step (grid units)
/// —, then the [`ModifierArch::Local`] ones ([`crate::neural::local_inputs`]: the offset in the
/// voxel, voxels, and the interpolated fire velocity, voxels/frame). A dataset keeps its
/// architecture's [`sample_columns`].
pub fn extend_sample(
    x: &[f32; MOD_DIM],
    flake_t: f32,
    fire_t: f32,
    local: [f32; 6],
) -> [f32; MOD_MAX] {
    let mut e = [0.0f32; MOD_MAX];
    e[..MOD_DIM].copy_from_slice(x);
    e[MOD_DIM] = flake_t;
    e[MOD_DIM + 1] = fire_t;
    e[MOD_DIM + 2..].copy_from_slice(&local);
    e
}

/// The [`ModifierArch::Local`] inputs of a record (the flake's state at the start of its step):
/// [`crate::neural::local_inputs`] at its position and voxel, in voxels/frame by `fac`.
pub fn record_local_inputs(r: &StepRecord, fire: &FireFrame, fac: [f32; 3]) -> [f32; 6] {
    let q = fire.world_to_local(r.p_before);
    crate::neural::local_inputs(fire, q, fire.dims.ijk(r.voxel as usize), fac)
}

/// The per-frame modifier sample of one flake from its substep records of the frame (`recs`,
/// substep order, at least one): `x` = the stencil at the voxel and the velocity at the start of
/// the frame, `y` = the sum over the substeps of the integrator's own Δv (`v_after − v_before` of
/// each record), voxels per frame. When the records chain (each substep starts where the previous
/// one ended: no explicit term between them, as under the paper preset) that sum is computed as
/// v(end of frame) − v(start), the label of earlier versions bit for bit; under the ember life
/// cycle the explicit terms applied after each substep (gravity on ash, wind, turbulence,
/// flutter, collisions: [`crate::ember::Forces`]) break the chain and are left out of the label,
/// since the neural advector applies them itself outside the network.
pub fn frame_sample(recs: &[StepRecord], fac: [f32; 3]) -> ([f32; MOD_DIM], [f32; MOD_OUT]) {
    let (first, last) = (&recs[0], &recs[recs.len() - 1]);
    let whole = StepRecord {
        v_after: last.v_after,
        ..*first
    };
    let (x, y) = modifier_sample(&whole, fac);
    if recs.windows(2).all(|w| w[1].v_before == w[0].v_after) {
        return (x, y);
    }
    let mut d = [0.0f32; 3];
    for r in recs {
        for (a, d) in d.iter_mut().enumerate() {
            *d += r.v_after[a] - r.v_before[a];
        }
    }
    (x, to_vpf(d, fac))
}

/// The modifier features and target of one substep record, in voxels per frame (`fac` from
/// [`vpf_factor`]): `x = [stencil (7×3), v_before]`, `y = v_after − v_before`.
pub fn modifier_sample(r: &StepRecord, fac: [f32; 3]) -> ([f32; MOD_DIM], [f32; MOD_OUT]) {
    let mut x = [0.0f32; MOD_DIM];
    for (p, s) in r.stencil.iter().enumerate() {
        let v = to_vpf(*s, fac);
        x[3 * p..3 * p + 3].copy_from_slice(&v);
    }
    let vb = to_vpf(r.v_before, fac);
    x[21..24].copy_from_slice(&vb);
    let d = [0, 1, 2].map(|a| r.v_after[a] - r.v_before[a]);
    (x, to_vpf(d, fac))
}

/// Both datasets of all scenes, feature-major (`x[f * n + s]`) as `nn::train` wants.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    pub gen_x: Vec<f32>,
    pub gen_y: Vec<u8>,
    pub n_gen: usize,
    /// Feature-major `mod_dim × n_mod`.
    pub mod_x: Vec<f32>,
    pub mod_y: Vec<f32>,
    pub n_mod: usize,
    /// Modifier inputs per sample (the architecture's [`ModifierArch::inputs`]).
    pub mod_dim: usize,
    /// The last `n_ash` modifier samples are the ash recording's ([`AshRecording`]; 0 without).
    pub n_ash: usize,
    pub scenes: Vec<SceneCounts>,
}

fn cut<T>(mut v: Vec<(u64, usize, T)>, max: usize) -> Vec<(u64, usize, T)> {
    if v.len() > max {
        v.select_nth_unstable_by_key(max, |e| (e.0, e.1));
        v.truncate(max);
    }
    v.sort_unstable_by_key(|e| (e.0, e.1));
    v
}

impl Dataset {
    /// Concatenates the scenes (in order) and cuts to `cfg.max_generator_samples` (half positives,
    /// half negatives) and `cfg.max_modifier_samples` by the smallest sampling keys. The ash
    /// samples ([`AshRecording`]) are cut to their own `max_samples` and come after the others,
    /// which are those of the same scenes without an ash recording.
    pub fn from_scenes(scenes: Vec<SceneData>, cfg: &DatasetConfig) -> Dataset {
        let mut pos = Vec::new();
        let mut neg = Vec::new();
        let mut mods = Vec::new();
        let mut ash = Vec::new();
        let mut counts = Vec::new();
        for s in scenes {
            counts.push(s.counts);
            for (k, x, y) in s.generator {
                let i = pos.len() + neg.len();
                if y == 1 {
                    pos.push((k, i, x));
                } else {
                    neg.push((k, i, x));
                }
            }
            for (k, x, y) in s.modifier {
                let i = mods.len();
                mods.push((k, i, (x, y)));
            }
            for (k, x, y) in s.ash {
                let i = ash.len();
                ash.push((k, i, (x, y)));
            }
        }
        let half = cfg.max_generator_samples / 2;
        let pos = cut(pos, half);
        let neg = cut(neg, half);
        let mut mods = cut(mods, cfg.max_modifier_samples);
        let ash = cut(ash, cfg.ash.map_or(0, |a| a.max_samples));
        let n_ash = ash.len();
        mods.extend(ash);
        let n_gen = pos.len() + neg.len();
        let mut gen_x = vec![0.0f32; GEN_DIM * n_gen];
        let mut gen_y = Vec::with_capacity(n_gen);
        for (s, (x, y)) in pos
            .iter()
            .map(|e| (&e.2, 1u8))
            .chain(neg.iter().map(|e| (&e.2, 0u8)))
            .enumerate()
        {
            for f in 0..GEN_DIM {
                gen_x[f * n_gen + s] = x[f];
            }
            gen_y.push(y);
        }
        let n_mod = mods.len();
        let cols = sample_columns(cfg.modifier_arch);
        let mod_dim = cols.len();
        let mut mod_x = vec![0.0f32; mod_dim * n_mod];
        let mut mod_y = vec![0.0f32; MOD_OUT * n_mod];
        for (s, (_, _, (x, y))) in mods.iter().enumerate() {
            for (f, &col) in cols.iter().enumerate() {
                mod_x[f * n_mod + s] = x[col];
            }
            for f in 0..MOD_OUT {
                mod_y[f * n_mod + s] = y[f];
            }
        }
        Dataset {
            gen_x,
            gen_y,
            n_gen,
            mod_x,
            mod_y,
            n_mod,
            mod_dim,
            n_ash,
            scenes: counts,
        }
    }

    /// Positive generator samples.
    pub fn positives(&self) -> usize {
        self.gen_y.iter().filter(|&&y| y == 1).count()
    }

    /// Natural birth rate over all scenes: Σ positives / Σ evaluated voxels.
    pub fn birth_rate(&self) -> f64 {
        let (p, e) = self
            .scenes
            .iter()
            .fold((0u64, 0u64), |a, s| (a.0 + s.positives, a.1 + s.evaluated));
        if e == 0 {
            0.0
        } else {
            p as f64 / e as f64
        }
    }

    /// Sample counts as JSON (for the model metadata).
    pub fn counts_json(&self) -> serde_json::Value {
        let pos = self.positives();
        let mut v = serde_json::json!({
            "generator": {"born": pos, "not_born": self.n_gen - pos, "total": self.n_gen},
            "modifier": {"total": self.n_mod},
            "scenes": self.scenes,
        });
        if self.n_ash > 0 {
            v["modifier"]["ash"] = self.n_ash.into();
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The physics with only the flow's pull (no quadratic drag, lift or buoyancy): in a uniform
    /// flow dv/dτ = c_flow (u − v), which the integrator solves exactly.
    fn flow_only() -> MotionParams {
        MotionParams {
            c_buoy: 0.0,
            c_lift: 0.0,
            c_drag: 0.0,
            ..MotionParams::default()
        }
    }
    use fireflakes_base::field::{IndexBox, Transform};

    /// A 12×12×12 frame of uniform flow `u` (world/s) with a hot, dense 6³ core.
    fn uniform_frame(frame: i64, u: [f32; 3], h: f64) -> FireFrame {
        let mut f = FireFrame::zeroed(
            frame,
            IndexBox::from_dims([12, 12, 12]),
            Transform::uniform(h),
        );
        for n in 0..f.len() {
            let [i, j, k] = f.dims.ijk(n);
            for (g, ua) in f.vel.iter_mut().zip(u) {
                g[n] = ua;
            }
            let core = (3..9).contains(&i) && (3..9).contains(&j) && (3..9).contains(&k);
            f.density[n] = if core {
                1.0
            } else {
                0.05 * ((i + j + k) % 3) as f32
            };
            f.temperature[n] = if core { 1.0 + 0.3 * frame as f32 } else { 0.1 };
        }
        f
    }

    #[test]
    fn voxels_per_frame_by_hand() {
        // 2 world/s at 24 fps on voxels of 0.05: 2 / 24 / 0.05 = 1.6667 voxels/frame
        let f = vpf_factor(1.0 / 24.0, [0.05, 0.1, 0.025]);
        let v = to_vpf([2.0, 2.0, -3.0], f);
        assert!((v[0] - 1.666_666_7).abs() < 1e-5, "{v:?}");
        assert!((v[1] - 0.833_333_3).abs() < 1e-5, "{v:?}");
        assert!((v[2] + 5.0).abs() < 1e-5, "{v:?}");
    }

    /// Each architecture keeps its columns of the stored 32-wide sample, in its input order: the
    /// local ones skip the temperatures unless extended; the record's local inputs are stored
    /// last (the offset of a record at a voxel centre + (0.25, −0.5, 0.1) voxel and the uniform
    /// flow there in voxels/frame).
    #[test]
    fn architectures_keep_their_columns_of_the_stored_sample() {
        let fire = uniform_frame(1, [0.5, -1.0, 0.25], 0.1);
        let fac = vpf_factor(0.05, fire.transform.voxel_size);
        let vox = [2usize, 3, 1];
        let q = [2.25f32, 2.5, 1.1];
        let r = StepRecord {
            id: 0,
            frame: 1,
            substep: 0,
            voxel: fire.dims.idx(vox[0], vox[1], vox[2]) as u32,
            stencil: fire.vel_stencil(vox),
            v_before: [0.0; 3],
            v_after: [0.0; 3],
            p_before: fire.local_to_world(q),
            temperature: 0.7,
            h: 0.05,
        };
        let l = record_local_inputs(&r, &fire, fac);
        let want = [0.25, -0.5, 0.1, 0.25, -0.5, 0.125];
        for (a, (x, w)) in l.iter().zip(want).enumerate() {
            assert!((x - w).abs() < 1e-5, "{a}: {l:?}");
        }
        let (x, _) = modifier_sample(&r, fac);
        let e = extend_sample(&x, 0.7, 0.3, l);
        for arch in ModifierArch::ALL {
            let cols = sample_columns(arch);
            assert_eq!(cols.len(), arch.inputs(), "{arch:?}");
            let got: Vec<f32> = cols.iter().map(|&c| e[c]).collect();
            let mut want: Vec<f32> = x.to_vec();
            if arch.has_temperatures() {
                want.extend([0.7, 0.3]);
            }
            if arch.has_local() {
                want.extend(l);
            }
            assert_eq!(got, want, "{arch:?}");
        }
    }

    /// The local inputs' interpolated velocity against an independent value: in a field linear
    /// in the position, u(q) = a + B·q, trilinear interpolation is exact, so at any point between
    /// voxel centres the input is k·(a + B·q); in the outer half of a boundary voxel the position
    /// is held at the last centre (the field is not extrapolated), and the offset is q − voxel.
    #[test]
    fn local_inputs_interpolate_a_linear_field_exactly() {
        let dims = [7usize, 6, 5];
        let mut f = FireFrame::zeroed(1, IndexBox::from_dims(dims), Transform::uniform(0.1));
        let a = [0.5f32, -1.0, 0.25];
        let b = [[0.2f32, -0.1, 0.05], [0.0, 0.3, -0.2], [0.1, 0.1, 0.4]];
        let lin = |q: [f32; 3]| {
            [0, 1, 2].map(|c| a[c] + b[c][0] * q[0] + b[c][1] * q[1] + b[c][2] * q[2])
        };
        for n in 0..f.len() {
            let [i, j, k] = f.dims.ijk(n);
            let u = lin([i as f32, j as f32, k as f32]);
            for c in 0..3 {
                f.vel[c][n] = u[c];
            }
        }
        let k = [2.0f32, 0.5, -1.0];
        // (q, the point the field is sampled at): interior points between centres, points just
        // inside the last centre, and points in the outer half of a boundary voxel
        let cases: [([f32; 3], [f32; 3]); 5] = [
            ([2.3, 1.7, 3.45], [2.3, 1.7, 3.45]),
            ([0.1, 4.9, 0.5], [0.1, 4.9, 0.5]),
            ([5.99, 0.01, 3.2], [5.99, 0.01, 3.2]),
            ([-0.3, 2.2, 1.0], [0.0, 2.2, 1.0]),
            ([6.4, 5.45, 4.2], [6.0, 5.0, 4.0]),
        ];
        for (q, at) in cases {
            let vox = [0, 1, 2].map(|c| ((q[c] + 0.5).floor().max(0.0) as usize).min(dims[c] - 1));
            let l = crate::neural::local_inputs(&f, q, vox, k);
            let want_u = lin(at);
            for c in 0..3 {
                let off = q[c] - vox[c] as f32;
                assert!((l[c] - off).abs() < 1e-5, "offset {c} at {q:?}: {l:?}");
                let w = k[c] * want_u[c];
                assert!(
                    (l[3 + c] - w).abs() < 1e-5,
                    "velocity {c} at {q:?}: {l:?}, want {w}"
                );
            }
        }
    }

    #[test]
    fn modifier_sample_units() {
        let r = StepRecord {
            id: 3,
            frame: 1,
            substep: 0,
            voxel: 0,
            stencil: [[1.2, 0.0, -2.4]; 7],
            v_before: [0.6, 1.2, 0.0],
            v_after: [1.2, 0.0, 0.12],
            p_before: [0.0; 3],
            temperature: 1.0,
            h: 0.01,
        };
        // dt = 0.05 s, voxel 0.1 → factor 0.5
        let (x, y) = modifier_sample(&r, vpf_factor(0.05, [0.1; 3]));
        for p in 0..7 {
            assert_eq!(&x[3 * p..3 * p + 3], &[0.6, 0.0, -1.2]);
        }
        assert_eq!(&x[21..], &[0.3, 0.6, 0.0]);
        assert!(
            (y[0] - 0.3).abs() < 1e-6 && (y[1] + 0.6).abs() < 1e-6 && (y[2] - 0.06).abs() < 1e-6
        );
    }

    #[test]
    fn generator_is_balanced_and_labels_match_physics_births() {
        let cfg = DatasetConfig {
            birth: PhysicsBirth {
                birth_chance: 0.5,
                ..DatasetConfig::default().birth
            },
            seed: 9,
            ..DatasetConfig::default()
        };
        let mut c = SceneCollector::new("t", &cfg, 1000).unwrap();
        // an independent physics run with the same parameters gives the births to compare with
        let mut st = State::new();
        let adv = PhysicsAdvector::new(cfg.motion);
        let params = Params {
            seed: 9,
            ..cfg.params
        };
        let mut total = (0u64, 0u64);
        for fr in 1..=4 {
            let fire = uniform_frame(fr, [0.5, 1.0, 0.0], 0.1);
            let fc = c.push(fire.clone()).unwrap();
            let mut rec = Vec::new();
            pipeline::step_recorded(&params, &mut st, fire.clone(), &cfg.birth, &adv, &mut rec)
                .unwrap();
            let mut born: Vec<u32> = st.births.voxel.clone();
            born.sort_unstable();
            born.dedup();
            assert!(born.len() > 20, "frame {fr}: {} births", born.len());
            assert!(born.len() < 216, "birth chance 0.5: not every core voxel");
            assert_eq!(fc.positives, born.len() as u64);
            assert_eq!(fc.positives_kept, fc.negatives_kept, "1:1 per frame");
            assert_eq!(
                fc.evaluated,
                fire.density.iter().filter(|&&d| d > 0.0).count() as u64
            );
            assert_eq!(fc.records, rec.len() as u64);
            total.0 += fc.positives;
            total.1 += fc.evaluated;
            // every sample maps (by its key) to one evaluated voxel, with that voxel's features
            // and label = "the physics run gave birth there"
            let fac = vpf_factor(params.dt(), fire.transform.voxel_size);
            let by_key: std::collections::HashMap<u64, usize> = (0..fire.len())
                .filter(|&n| fire.density[n] > 0.0)
                .map(|n| {
                    let k = voxel_key(global_index(&fire, fire.dims.ijk(n)));
                    (Counter::new(9, fr, k, Stream::Training).next_u64(), n)
                })
                .collect();
            let start = c.generator.len() - (fc.positives_kept + fc.negatives_kept) as usize;
            let mut seen = std::collections::HashSet::new();
            for (k, x, y) in &c.generator[start..] {
                let n = by_key[k];
                assert!(seen.insert(n), "voxel {n} sampled twice");
                assert_eq!(*y == 1, born.binary_search(&(n as u32)).is_ok());
                let v = [0, 1, 2].map(|a| fire.vel[a][n] * fac[a]);
                assert_eq!(x, &[v[0], v[1], v[2], fire.temperature[n], fire.density[n]]);
            }
            assert_eq!(
                c.generator[start..].iter().filter(|s| s.2 == 1).count(),
                born.len()
            );
        }
        let data = c.finish();
        let pos = data.generator.iter().filter(|s| s.2 == 1).count();
        assert_eq!(2 * pos, data.generator.len());
        assert_eq!(data.counts.positives, total.0);
        let ds = Dataset::from_scenes(vec![data], &cfg);
        assert_eq!(2 * ds.positives(), ds.n_gen);
        assert!((ds.birth_rate() - total.0 as f64 / total.1 as f64).abs() < 1e-12);
        // the global cut keeps the balance
        let small = DatasetConfig {
            max_generator_samples: 40,
            ..cfg.clone()
        };
        let mut c3 = SceneCollector::new("t", &small, 1000).unwrap();
        for fr in 1..=4 {
            c3.push(uniform_frame(fr, [0.5, 1.0, 0.0], 0.1)).unwrap();
        }
        let d3 = Dataset::from_scenes(vec![c3.finish()], &small);
        assert_eq!((d3.n_gen, d3.positives()), (40, 20));
        // deterministic: a second run gives identical samples
        let mut c2 = SceneCollector::new("t", &cfg, 1000).unwrap();
        for fr in 1..=4 {
            c2.push(uniform_frame(fr, [0.5, 1.0, 0.0], 0.1)).unwrap();
        }
        let ds2 = Dataset::from_scenes(vec![c2.finish()], &cfg);
        assert_eq!(ds.gen_x, ds2.gen_x);
        assert_eq!(ds.mod_x, ds2.mod_x);
    }

    #[test]
    fn uniform_flow_modifier_targets() {
        // uniform flow, no quadratic drag, lift or buoyancy: dv/dτ = c_flow (u − v), which the
        // integrator solves exactly: Δv = (u − v)(1 − e^{−c_flow h}) per substep of h, and so
        // (u − v)(1 − e^{−c_flow dt}) over the frame's substeps together. The flow turns between
        // frames, so flakes born in frame 1 (v = u1) relax towards u2 afterwards.
        for step in [ModifierStep::Substep, ModifierStep::Frame] {
            let cfg = DatasetConfig {
                motion: flow_only(),
                seed: 2,
                modifier_step: step,
                ..DatasetConfig::default()
            };
            let h = 0.1;
            let flows = [[0.6, 1.2, -0.3], [-0.6, 0.6, 0.9], [-0.6, 0.6, 0.9]];
            let mut c = SceneCollector::new("u", &cfg, 100_000).unwrap();
            let mut st = State::new();
            let adv = PhysicsAdvector::new(cfg.motion);
            let params = Params {
                seed: 2,
                ..cfg.params
            };
            let fac = vpf_factor(params.dt(), [h; 3]);
            // 0.6 world/s · (1/24) s / 0.1 = 0.25 voxels/frame
            assert!((to_vpf(flows[0], fac)[0] - 0.25).abs() < 1e-6);
            let mut recs = Vec::new();
            for (fr, u) in (1..=3).zip(flows) {
                let fire = uniform_frame(fr, u, h);
                c.push(fire.clone()).unwrap();
                pipeline::step_recorded(&params, &mut st, fire, &cfg.birth, &adv, &mut recs)
                    .unwrap();
            }
            let data = c.finish();
            let per_flake = match step {
                ModifierStep::Substep => 1,
                ModifierStep::Frame => params.substeps as usize,
            };
            assert_eq!(
                data.modifier.len() * per_flake,
                recs.len(),
                "no cap reached"
            );
            let hs = params.dt() / params.substeps as f32 * per_flake as f32;
            let g = 1.0 - (-cfg.motion.c_flow * hs).exp();
            let mut moving = 0;
            for (_, x, y) in &data.modifier {
                let u = &x[0..3];
                assert!(
                    flows.iter().any(|f| {
                        let fv = to_vpf(*f, fac);
                        (0..7).all(|p| (0..3).all(|a| (x[3 * p + a] - fv[a]).abs() < 1e-6))
                    }),
                    "stencil is not a uniform flow: {x:?}"
                );
                for a in 0..3 {
                    let want = (u[a] - x[21 + a]) * g;
                    assert!(
                        (y[a] - want).abs() < 2e-6,
                        "{step:?}: Δv {y:?} vs {want} ({x:?})"
                    );
                }
                if y.iter().any(|d| d.abs() > 1e-3) {
                    moving += 1;
                }
            }
            assert!(moving > 100, "only {moving} samples with a real Δv");
            // the targets are the recorded Δv converted (per frame: the paper preset's records
            // chain, so the label is v(end) − v(start) of the first and last substep, the label
            // of earlier versions bit for bit)
            let mut want: Vec<[f32; 3]> = match step {
                ModifierStep::Substep => recs.iter().map(|r| modifier_sample(r, fac).1).collect(),
                ModifierStep::Frame => recs
                    .chunks(per_flake)
                    .map(|g| {
                        assert!(g.iter().all(|r| r.id == g[0].id && r.frame == g[0].frame));
                        let whole = StepRecord {
                            v_after: g[per_flake - 1].v_after,
                            ..g[0]
                        };
                        let old = modifier_sample(&whole, fac);
                        assert_eq!(frame_sample(g, fac), old);
                        old.1
                    })
                    .collect(),
            };
            let mut got: Vec<[f32; 3]> = data.modifier.iter().map(|s| s.2).collect();
            let ord = |a: &[f32; 3], b: &[f32; 3]| {
                (a[0], a[1], a[2]).partial_cmp(&(b[0], b[1], b[2])).unwrap()
            };
            want.sort_by(ord);
            got.sort_by(ord);
            assert_eq!(want, got, "{step:?}");
            // the extended inputs 24, 25: the flake temperature at the start of the step and
            // the fire temperature at its voxel then
            let frames: Vec<FireFrame> = (1..=3)
                .zip(flows)
                .map(|(fr, u)| uniform_frame(fr, u, h))
                .collect();
            let mut want_t: Vec<[u32; 2]> = recs
                .chunks(per_flake)
                .map(|g| {
                    let fire = &frames[(g[0].frame - 1) as usize];
                    [
                        g[0].temperature.to_bits(),
                        fire.temperature[g[0].voxel as usize].to_bits(),
                    ]
                })
                .collect();
            let mut got_t: Vec<[u32; 2]> = data
                .modifier
                .iter()
                .map(|s| [s.1[24].to_bits(), s.1[25].to_bits()])
                .collect();
            want_t.sort_unstable();
            got_t.sort_unstable();
            assert_eq!(want_t, got_t, "{step:?}");
            assert!(got_t.iter().any(|t| t[0] != 0 && t[1] != 0));
        }
    }

    /// The bits of a sample's features and label (a multiset key).
    fn sample_bits(x: &[f32; MOD_MAX], y: &[f32; MOD_OUT]) -> Vec<u32> {
        x.iter().chain(y).map(|v| v.to_bits()).collect()
    }

    #[test]
    fn an_ash_recording_adds_exactly_the_ember_runs_ash_records_with_their_own_cap() {
        // a uniform updraft; under the test's life cycle every flake goes out at the end of its
        // first frame and falls as ash from then on (no flake dies: no minimum speed, 5 frames
        // under the 3 s age limit)
        let motion = flow_only();
        let ember = crate::ember::EmberParams {
            extinguish_temperature: 1e6,
            ..crate::ember::EmberParams::paper()
        };
        let paper = DatasetConfig {
            motion,
            seed: 5,
            modifier_step: ModifierStep::Frame,
            params: Params {
                motion,
                min_speed: 0.0,
                ..Params::default()
            },
            ..DatasetConfig::default()
        };
        let mixed = DatasetConfig {
            ash: Some(AshRecording {
                max_samples: 7,
                ember,
            }),
            ..paper.clone()
        };
        let ember_only = DatasetConfig {
            params: Params {
                ember,
                ..paper.params
            },
            ..paper.clone()
        };
        let run = |cfg: &DatasetConfig, ash_cap: usize| {
            let mut c = SceneCollector::new("u", cfg, 100_000)
                .unwrap()
                .with_ash_cap(ash_cap);
            let fc: Vec<FrameCounts> = (1..=5)
                .map(|fr| c.push(uniform_frame(fr, [0.0, 0.5, 0.0], 0.1)).unwrap())
                .collect();
            (c.finish(), fc)
        };
        let (p, pfc) = run(&paper, 0);
        let (m, mfc) = run(&mixed, 100_000);
        let (e, efc) = run(&ember_only, 0);
        // the paper recording is untouched: the same samples, counts and frames
        assert_eq!(m.generator, p.generator);
        assert_eq!(m.modifier, p.modifier);
        let plain = SceneCounts {
            ash_records: 0,
            ash_records_per_bin: Vec::new(),
            ash_per_bin: Vec::new(),
            ..m.counts.clone()
        };
        assert_eq!(plain, p.counts);
        assert!(p.ash.is_empty() && p.counts.ash_per_bin.is_empty());
        // the ash records are those of the flakes alive (all ash) after the ember run's previous
        // frame, one per substep
        let subs = u64::from(paper.params.substeps);
        for k in 0..5 {
            let prev = if k == 0 { 0 } else { efc[k - 1].alive };
            assert_eq!(mfc[k].ash_records, subs * prev, "frame {}", k + 1);
            assert_eq!(mfc[k].ash_alive, efc[k].alive);
            assert_eq!(
                (mfc[k].born, mfc[k].alive, mfc[k].records),
                (pfc[k].born, pfc[k].alive, pfc[k].records)
            );
        }
        assert!(m.counts.ash_records > 100, "{:?}", m.counts);
        // …and as samples they are the ember-only dataset's minus its newborn flakes' (one per
        // flake born in the frame), bit for bit
        let mut pool: std::collections::HashMap<Vec<u32>, usize> = Default::default();
        for (_, x, y) in &e.modifier {
            *pool.entry(sample_bits(x, y)).or_default() += 1;
        }
        for (_, x, y) in &m.ash {
            let n = pool
                .get_mut(&sample_bits(x, y))
                .expect("an ember-run sample");
            assert!(*n > 0, "an ash sample twice");
            *n -= 1;
        }
        let born: u64 = efc.iter().map(|f| f.born).sum();
        assert_eq!(e.modifier.len() as u64 - m.ash.len() as u64, born);
        assert_eq!(m.ash.len() as u64, m.counts.ash_records / subs);
        assert_eq!(m.counts.ash_per_bin, m.counts.ash_records_per_bin);
        // their own per-bin cap keeps the smallest keys of each bin
        let (c, _) = run(&mixed, 3);
        let bin = |x: &[f32; MOD_MAX]| {
            mixed.speed_bin((x[21] * x[21] + x[22] * x[22] + x[23] * x[23]).sqrt())
        };
        let mut want = Vec::new();
        for b in 0..mixed.speed_bins {
            let mut v: Vec<_> = m.ash.iter().filter(|s| bin(&s.1) == b).collect();
            v.sort_by_key(|s| s.0);
            want.extend(v.into_iter().take(3).map(|s| s.0));
            let r = c.counts.ash_records_per_bin[b];
            assert_eq!(c.counts.ash_per_bin[b], r.min(3), "bin {b}");
        }
        let mut got: Vec<u64> = c.ash.iter().map(|s| s.0).collect();
        got.sort_unstable();
        want.sort_unstable();
        assert_eq!(got, want);
        assert!(c.counts.ash_records_per_bin.iter().any(|&r| r > 3));
        assert_eq!(c.modifier, p.modifier);
        // the dataset: the paper samples as without the recording, then the ash cut to 7
        let (dp, dm) = (
            Dataset::from_scenes(vec![p], &paper),
            Dataset::from_scenes(vec![m], &mixed),
        );
        assert_eq!((dm.n_ash, dm.n_mod), (7, dp.n_mod + 7));
        assert_eq!((&dm.gen_x, &dm.gen_y), (&dp.gen_x, &dp.gen_y));
        for f in 0..dm.mod_dim {
            assert_eq!(
                dm.mod_x[f * dm.n_mod..f * dm.n_mod + dp.n_mod],
                dp.mod_x[f * dp.n_mod..(f + 1) * dp.n_mod],
                "feature {f}"
            );
        }
        assert_eq!(dm.counts_json()["modifier"]["ash"], 7);
        assert!(dp.counts_json()["modifier"].get("ash").is_none());
        // an ash recording beside an ember main recording, or one that never puts a flake out, is
        // refused by field
        for bad in [
            DatasetConfig {
                params: ember_only.params,
                ..mixed.clone()
            },
            DatasetConfig {
                ash: Some(AshRecording {
                    max_samples: 7,
                    ember: crate::ember::EmberParams::paper(),
                }),
                ..mixed.clone()
            },
            DatasetConfig {
                ash: Some(AshRecording {
                    max_samples: 0,
                    ember,
                }),
                ..mixed.clone()
            },
        ] {
            match bad.validate() {
                Err(Error::Param { field, .. }) => assert_eq!(field, "ash_samples"),
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn ember_frame_labels_are_the_integrators_own_dv_without_the_gravity_kicks() {
        // still air, linear drag only (dv/dτ = −c_flow·v, solved exactly: v ← v·e^{−c h} per
        // substep), every flake goes out at the end of its first frame and falls as ash: after each
        // substep the ember kick adds gravity, −g·φ(c_flow, h) along y (the kick's own drag terms
        // cancel in still air without wind). The per-frame label must be the drag part alone,
        // Σ_s v_s·(e^{−c h} − 1) over the substeps' start velocities v_s (which the kicks move),
        // not v(end) − v(start), which would hold the kicks of substeps 0..2.
        let motion = flow_only();
        let ember = crate::ember::EmberParams {
            extinguish_temperature: 1e6,
            ..crate::ember::EmberParams::paper()
        };
        let cfg = DatasetConfig {
            motion,
            seed: 3,
            modifier_step: ModifierStep::Frame,
            params: Params {
                ember,
                motion,
                min_speed: 0.0,
                ..Params::default()
            },
            ..DatasetConfig::default()
        };
        let h = 0.1;
        let mut c = SceneCollector::new("ash", &cfg, 100_000).unwrap();
        for fr in 1..=3 {
            c.push(uniform_frame(fr, [0.0; 3], h)).unwrap();
        }
        let data = c.finish();
        let p = cfg.params;
        let fac = vpf_factor(p.dt(), [h; 3]);
        let hs = p.dt() / p.substeps as f32;
        let e = (-motion.c_flow * hs).exp();
        // the kick of one substep, voxels/frame
        let kick = -ember.gravity * crate::ember::phi(motion.c_flow, hs) * fac[1];
        let (mut falling, mut worst) = (0, 0.0f32);
        // the ash chain from the frame's start velocity: (label, v(end) − v(start))
        let chain = |v0: [f32; 3]| {
            let (mut v, mut label) = (v0, [0.0f32; 3]);
            for s in 0..p.substeps {
                for a in 0..3 {
                    label[a] += v[a] * (e - 1.0);
                    v[a] *= e;
                }
                if s + 1 < p.substeps {
                    v[1] += kick;
                }
            }
            (label, [0, 1, 2].map(|a| v[a] - v0[a]))
        };
        for (_, x, y) in &data.modifier {
            let v0 = [x[21], x[22], x[23]];
            let (want, whole) = chain(v0);
            if v0 == [0.0; 3] && *y == [0.0; 3] {
                // born this frame (still air, not ash yet): no kick, no Δv
                continue;
            }
            for a in 0..3 {
                worst = worst.max((y[a] - want[a]).abs());
            }
            falling += 1;
            // the label of earlier versions, v(end) − v(start), would hold three kicks
            assert!(
                (whole[1] - y[1] - 3.0 * kick).abs() < 1e-5 && kick < -1e-3,
                "{whole:?} vs {y:?} (kick {kick})"
            );
        }
        assert!(worst < 1e-5, "label off by {worst}");
        assert!(falling > 100, "only {falling} falling ash samples");
    }

    /// A per-frame model whose modifier gives Δv = 0 exactly (last layer and output mean zero).
    fn still_model() -> Model {
        let mut m = Model::untrained(5);
        let l = m.modifier.layers.last_mut().unwrap();
        l.w.iter_mut().for_each(|w| *w = 0.0);
        l.b.iter_mut().for_each(|b| *b = 0.0);
        m.mod_out_norm.mean = vec![0.0; 3];
        m.meta.modifier_step = ModifierStep::Frame;
        m
    }

    /// A sheared, hot flow in frame 4 (every physics term — drag, lift from the vorticity,
    /// buoyancy — acts) and `count` flakes along a diagonal through it, `s` voxels apart per
    /// step (scaled from the rollout test's 40 flakes), ids 7n + 1.
    fn sheared_case(count: u32, s: f32) -> (FireFrame, Flakes) {
        let mut fire = uniform_frame(4, [0.0; 3], 0.1);
        for n in 0..fire.len() {
            let [i, j, k] = fire.dims.ijk(n);
            fire.vel[0][n] = 0.3 * j as f32 - 0.1 * k as f32;
            fire.vel[1][n] = 0.8 + 0.05 * i as f32;
            fire.vel[2][n] = -0.2 * i as f32 + 0.07 * j as f32;
        }
        let mut flakes = Flakes::new();
        for n in 0..count {
            let t = s * n as f32;
            let q = [2.3 + 0.17 * t, 3.1 + 0.11 * t, 6.0 - 0.09 * t];
            flakes.push(fireflakes_base::flakes::Flake {
                p: fire.local_to_world(q),
                v: [0.4 - 0.02 * t, 0.1 * (n % 5) as f32, -0.3],
                temperature: 0.2 + 0.03 * t,
                age: 0.0,
                life: 3.0,
                pscale: 0.01,
                id: 7 * n + 1,
            });
        }
        (fire, flakes)
    }

    /// The advection context of [`sheared_case`]'s frame: 24 fps, 4 substeps, no collider or forces.
    fn sheared_ctx(fire: &FireFrame) -> AdvectContext<'_> {
        AdvectContext {
            frame: fire.frame,
            seed: 0,
            dt: 1.0 / 24.0,
            substeps: 4,
            fire,
            collider: None,
            forces: None,
        }
    }

    #[test]
    fn rollout_advector_labels_the_models_states_with_the_physics_step() {
        let (fire, mut flakes) = sheared_case(40, 1.0);
        let motion = MotionParams::default();
        let mut model = Model::untrained(11);
        model.meta.modifier_step = ModifierStep::Frame;
        let model = Arc::new(model);
        let adv = RolloutAdvector::new(motion, model.clone());
        let ctx = sheared_ctx(&fire);
        let start = flakes.clone();
        adv.advect(&ctx, &mut flakes);
        // the flakes moved as the neural advector moves them on the f32 path (never bf16) …
        let mut neural = start.clone();
        let mut na = NeuralAdvector::new(model);
        assert!(!adv.neural.isa.is_bf16(), "{}", adv.neural.isa.name());
        na.isa = na.isa.f32_path();
        na.heat_rate = motion.heat_rate;
        na.cool_rate = motion.cool_rate;
        na.advect(&ctx, &mut neural);
        assert_eq!(flakes, neural);
        // … and the records are the physics' substeps from the same states
        let mut phys = start.clone();
        let mut want = Vec::new();
        PhysicsAdvector::new(motion).advect_recording(&ctx, &mut phys, Some(&mut want));
        let recs = adv.recs.lock().unwrap().clone();
        assert_eq!(recs, want);
        assert_eq!(recs.len(), 4 * 40);
        for (n, g) in recs.chunks(4).enumerate() {
            assert_eq!(
                g[0].v_before,
                start.get(n).v,
                "flake {n}: the label starts at its state"
            );
            assert_eq!(g[3].v_after, phys.get(n).v);
        }
        // the model and the physics disagree here, and the means say by how much
        let fac = vpf_factor(ctx.dt, fire.transform.voxel_size);
        let last = *adv.last.lock().unwrap();
        assert_eq!((last.frame, last.flakes), (4, 40));
        for a in 0..3 {
            let col = |f: &Flakes| match a {
                0 => f.vx.clone(),
                1 => f.vy.clone(),
                _ => f.vz.clone(),
            };
            let (v0, vm, vp) = (col(&start), col(&neural), col(&phys));
            let m: f64 = (0..40)
                .map(|n| f64::from((vm[n] - v0[n]) * fac[a]))
                .sum::<f64>()
                / 40.0;
            let p: f64 = (0..40)
                .map(|n| f64::from((vp[n] - v0[n]) * fac[a]))
                .sum::<f64>()
                / 40.0;
            assert!((last.dv_model[a] - m).abs() < 1e-9 && (last.dv_physics[a] - p).abs() < 1e-9);
        }
        assert!(
            (0..3).any(|a| (last.dv_model[a] - last.dv_physics[a]).abs() > 1e-3),
            "{last:?}"
        );
    }

    /// The turning uniform flow of the rollout and perturbation tests: voxels of 0.1, frames 1–3,
    /// the flow turns after frame 1.
    const TURNING_FLOWS: [[f32; 3]; 3] = [[0.6, 1.2, -0.3], [-0.6, 0.6, 0.9], [-0.6, 0.6, 0.9]];

    /// Per-frame samples, seed 3, only the Stokes term: the physics Δv over a frame is
    /// (u − v)(1 − e^{−c_flow dt}) from ANY state.
    fn stokes_cfg() -> DatasetConfig {
        DatasetConfig {
            motion: flow_only(),
            seed: 3,
            modifier_step: ModifierStep::Frame,
            ..DatasetConfig::default()
        }
    }

    /// `cfg`'s collector (changed by `with`) over [`TURNING_FLOWS`]: the frames' counts and the data.
    fn collect_turning(
        cfg: &DatasetConfig,
        with: impl FnOnce(SceneCollector) -> SceneCollector,
    ) -> (Vec<FrameCounts>, SceneData) {
        let mut c = with(SceneCollector::new("t", cfg, 100_000).unwrap());
        let fcs: Vec<FrameCounts> = (1..=3)
            .zip(TURNING_FLOWS)
            .map(|(fr, u)| c.push(uniform_frame(fr, u, 0.1)).unwrap())
            .collect();
        (fcs, c.finish())
    }

    #[test]
    fn rollout_samples_are_physics_labels_on_the_rollouts_states() {
        // the turning Stokes flow: the rollout's model never changes a velocity, so its flakes
        // born in frame 1 still have v = u1 at the start of frame 3, where the physics flakes have
        // relaxed towards u2.
        let cfg = stokes_cfg();
        let (h, flows) = (0.1, TURNING_FLOWS);
        let (plain_fc, plain) = collect_turning(&cfg, |c| c);
        let (fcs, data) = collect_turning(&cfg, |c| c.with_rollout(Arc::new(still_model())));
        let params = Params {
            seed: 3,
            ..cfg.params
        };
        let fac = vpf_factor(params.dt(), [h; 3]);
        let g = 1.0 - (-cfg.motion.c_flow * params.dt()).exp();
        let (u1, u2) = (to_vpf(flows[0], fac), to_vpf(flows[1], fac));
        // the physics run is unchanged by the rollout beside it
        for (a, b) in plain_fc.iter().zip(&fcs) {
            assert_eq!((a.born, a.alive, a.records), (b.born, b.alive, b.records));
            assert_eq!(a.rollout_records, 0);
            // same births and death rules: the rollout has the same flakes
            assert_eq!(b.rollout_alive, b.alive);
            assert_eq!(b.rollout_records, b.records);
        }
        let born1 = fcs[0].born as usize;
        assert!(born1 > 20, "{born1}");
        assert_eq!(fcs[0].alive as usize, born1, "nobody dies in frame 1");
        let recs: u64 = fcs.iter().map(|f| f.records + f.rollout_records).sum();
        assert_eq!(data.modifier.len() as u64 * 4, recs, "every record kept");
        assert_eq!(plain.modifier.len() * 2, data.modifier.len());
        assert_eq!(data.counts.rollout_records, recs / 2);
        // every label is the physics step from the sample's own state
        let close = |a: &[f32], b: &[f32; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-6);
        for (_, x, y) in &data.modifier {
            for a in 0..3 {
                let want = (x[a] - x[21 + a]) * g;
                assert!((y[a] - want).abs() < 2e-6, "Δv {y:?} vs {want} ({x:?})");
            }
        }
        // state (flow u2, v = u1): the physics run has it once per frame-1 flake (frame 2), the
        // rollout twice (frames 2 and 3, its flakes keep v = u1)
        let lagging = |d: &SceneData| {
            d.modifier
                .iter()
                .filter(|(_, x, _)| close(&x[0..3], &u2) && close(&x[21..24], &u1))
                .count()
        };
        assert_eq!(lagging(&plain), born1);
        assert_eq!(lagging(&data), 3 * born1);
        // the per-frame means: the model gives 0; the physics the relaxation of those states
        let r = &data.counts.rollout;
        assert_eq!(r.len(), 3);
        assert!(r.iter().all(|f| f.dv_model == [0.0; 3]));
        assert!(r[0].dv_physics.iter().all(|d| d.abs() < 1e-6), "{:?}", r[0]);
        let n3 = r[2].flakes as f64;
        assert_eq!(n3 as u64, fcs[1].alive + fcs[2].born);
        // frame 3: born1 flakes at v = u1, the rest at v = u2 (born in frames 2 and 3)
        let want_y = f64::from((u2[1] - u1[1]) * g) * born1 as f64 / n3;
        assert!(
            (r[2].dv_physics[1] - want_y).abs() < 1e-5,
            "{:?} vs {want_y}",
            r[2]
        );
        // the counts round-trip through the metadata's JSON
        let j = serde_json::to_value(&data.counts).unwrap();
        let back: SceneCounts = serde_json::from_value(j).unwrap();
        assert_eq!(back, data.counts);
        let pj = serde_json::to_value(&plain.counts).unwrap();
        assert!(pj.get("rollout").is_none() && pj.get("rollout_records").is_none());
    }

    #[test]
    fn perturb_recorder_labels_scaled_copies_and_moves_the_flakes_as_the_physics() {
        let (fire, flakes) = sheared_case(300, 0.13);
        let physics = PhysicsAdvector::new(MotionParams::default());
        let ctx = sheared_ctx(&fire);
        let spread = 0.2;
        let run = |threads: usize| {
            let rec = PerturbRecorder {
                physics: &physics,
                spread,
                seed: 9,
                recs: Mutex::new((Vec::new(), Vec::new())),
            };
            let mut f = flakes.clone();
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| rec.advect(&ctx, &mut f));
            let (main, pert) = rec.recs.into_inner().unwrap();
            (f, main, pert)
        };
        let (moved, main, pert) = run(1);
        assert_eq!(
            run(2),
            (moved.clone(), main.clone(), pert.clone()),
            "1 vs 2 threads"
        );
        // the flakes and their records are the physics' own, bit for bit
        let mut want = flakes.clone();
        let mut want_recs = Vec::new();
        physics.advect_recording(&ctx, &mut want, Some(&mut want_recs));
        assert_eq!(moved, want);
        assert_eq!(main, want_recs);
        // the perturbed records are the physics' from the copy scaled by each flake's factor
        let mut copy = flakes.clone();
        let mut ks = Vec::new();
        for n in 0..copy.len() {
            let k = perturb_factor(9, spread, 4, copy.id[n]);
            assert!((1.0 - spread..1.0 + spread).contains(&k), "{k}");
            ks.push(k);
            copy.vx[n] *= k;
            copy.vy[n] *= k;
            copy.vz[n] *= k;
        }
        let mut want_pert = Vec::new();
        physics.advect_recording(&ctx, &mut copy, Some(&mut want_pert));
        assert_eq!(pert, want_pert);
        assert_eq!(pert.len(), 4 * 300);
        for (n, g) in pert.chunks(4).enumerate() {
            assert_eq!(g[0].id, flakes.id[n]);
            assert_eq!(g[0].p_before, flakes.get(n).p, "flake {n}: same position");
            let v = flakes.get(n).v;
            assert_eq!(
                g[0].v_before,
                v.map(|c| c * ks[n]),
                "flake {n}: scaled velocity"
            );
        }
        // the factors spread over the interval: mean ≈ 1, both sides, other seeds other factors
        let mean = ks.iter().map(|&k| f64::from(k)).sum::<f64>() / ks.len() as f64;
        assert!((mean - 1.0).abs() < 0.03, "{mean}");
        assert!(
            ks.iter().any(|&k| k < 0.9) && ks.iter().any(|&k| k > 1.1),
            "{ks:?}"
        );
        assert_ne!(
            perturb_factor(9, spread, 4, 1),
            perturb_factor(10, spread, 4, 1)
        );
        assert_ne!(
            perturb_factor(9, spread, 4, 1),
            perturb_factor(9, spread, 5, 1)
        );
    }

    #[test]
    fn perturbed_samples_are_physics_labels_and_leave_the_physics_run_alone() {
        // the turning Stokes flow: every label can be checked
        let base = stokes_cfg();
        let (plain_fc, plain) = collect_turning(&base, |c| c);
        let perturbed = DatasetConfig {
            modifier_perturb: Some(0.25),
            ..base.clone()
        };
        let (fcs, data) = collect_turning(&perturbed, |c| c);
        for (a, b) in plain_fc.iter().zip(&fcs) {
            assert_eq!((a.born, a.alive, a.records), (b.born, b.alive, b.records));
            assert_eq!(a.perturb_records, 0);
            assert_eq!(
                b.perturb_records, b.records,
                "one perturbed copy of every flake"
            );
        }
        assert_eq!(plain.modifier.len() * 2, data.modifier.len());
        assert_eq!(data.counts.perturb_records, data.counts.records);
        // the physics run's own samples are all there, unchanged
        let key = |x: &[f32; MOD_MAX], y: &[f32; MOD_OUT]| {
            x.iter().chain(y).map(|v| v.to_bits()).collect::<Vec<u32>>()
        };
        let mut all: Vec<Vec<u32>> = data.modifier.iter().map(|(_, x, y)| key(x, y)).collect();
        all.sort();
        for (_, x, y) in &plain.modifier {
            assert!(all.binary_search(&key(x, y)).is_ok(), "{x:?}");
        }
        // every label, perturbed or not, is the physics step from its sample's own state
        let params = Params {
            seed: 3,
            ..base.params
        };
        let g = 1.0 - (-base.motion.c_flow * params.dt()).exp();
        for (_, x, y) in &data.modifier {
            for a in 0..3 {
                let want = (x[a] - x[21 + a]) * g;
                assert!((y[a] - want).abs() < 2e-6, "Δv {y:?} vs {want} ({x:?})");
            }
        }
        // the perturbed half: speeds spread around the physics run's, within ±25 %
        let speed = |x: &[f32; MOD_MAX]| (x[21] * x[21] + x[22] * x[22] + x[23] * x[23]).sqrt();
        let mut sp: Vec<f32> = plain.modifier.iter().map(|(_, x, _)| speed(x)).collect();
        sp.sort_by(f32::total_cmp);
        let (lo, hi) = (sp[0], sp[sp.len() - 1]);
        let (mut slower, mut faster) = (0, 0);
        for (_, x, _) in &data.modifier {
            let s = speed(x);
            assert!(
                s >= 0.75 * lo - 1e-6 && s <= 1.25 * hi + 1e-6,
                "{s} outside"
            );
            slower += usize::from(s < 0.95 * lo);
            faster += usize::from(s > 1.05 * hi);
        }
        assert!(slower > 5 && faster > 5, "{slower} slower, {faster} faster");
        // the spread is in the metadata, and a config without it serialises as before
        let j = serde_json::to_value(DatasetConfig {
            modifier_perturb: Some(0.25),
            ..base.clone()
        })
        .unwrap();
        assert_eq!(j["modifier_perturb"], serde_json::json!(0.25));
        assert!(serde_json::to_value(&base)
            .unwrap()
            .get("modifier_perturb")
            .is_none());
        let cj = serde_json::to_value(&plain.counts).unwrap();
        assert!(cj.get("perturb_records").is_none());
        // out-of-range spreads are refused by name
        for bad in [0.0, -0.1, 1.5, f32::NAN, f32::INFINITY] {
            let cfg = DatasetConfig {
                modifier_perturb: Some(bad),
                ..base.clone()
            };
            match cfg.validate() {
                Err(Error::Param { field, .. }) => assert_eq!(field, "modifier_perturb"),
                other => panic!("{bad}: {other:?}"),
            }
        }
        DatasetConfig {
            modifier_perturb: Some(1.0),
            ..base
        }
        .validate()
        .unwrap();
    }

    #[test]
    fn speed_bins_cap_and_balance() {
        let cfg = DatasetConfig {
            speed_bins: 4,
            speed_bin_width: 0.1,
            ..DatasetConfig::default()
        };
        assert_eq!(cfg.speed_bin(0.05), 0);
        assert_eq!(cfg.speed_bin(0.25), 2);
        assert_eq!(cfg.speed_bin(9.0), 3);
        assert_eq!(cfg.speed_bin(f32::NAN), 3);
        let mut c = SceneCollector::new("b", &cfg, 5).unwrap();
        for fr in 1..=3 {
            c.push(uniform_frame(fr, [0.6, 1.2, -0.3], 0.1)).unwrap();
        }
        let d = c.finish();
        for b in 0..4 {
            assert!(d.counts.modifier_per_bin[b] <= 5);
            assert_eq!(
                d.counts.modifier_per_bin[b],
                d.counts.records_per_bin[b].min(5)
            );
        }
        assert_eq!(
            d.modifier.len() as u64,
            d.counts.modifier_per_bin.iter().sum::<u64>()
        );
        let mut k = BottomK::new(3);
        for (key, v) in [(5u64, 'a'), (1, 'b'), (9, 'c'), (1, 'd'), (0, 'e')] {
            k.push(key, v);
        }
        let v: Vec<char> = k.into_sorted().into_iter().map(|e| e.1).collect();
        assert_eq!(v, vec!['e', 'b', 'd']);
    }
}
