//! Datasets from existing fire + flake caches: a studio's own ember simulation (a Houdini POP
//! network, an EmberGen export, an in-house solver) as the teacher instead of the physics method
//! (`fireflakes train --fire … --flakes …`; docs/training.md).
//!
//! A [`CacheCollector`] takes the frames of one sequence in order, each as the fire frame (world
//! units/s, the tool's unit handling applied) and the flake cache of the same frame, and keeps:
//!
//! - **identity**: flakes are followed across frames by their id (`id`, `flake_id` or `ids`); a
//!   frame without an id attribute, with a repeated id, or with a non-finite position or velocity is
//!   an error naming the file and frame.
//! - **velocities** `v_k` (world units/s) from the `v` attribute when the frame has one, otherwise
//!   from positions by central differences `(P_{k+1} − P_{k−1}) / 2Δt` (one-sided at a flake's first
//!   or last frame; none for a flake seen in one frame only). `Δt` = simulated seconds per frame.
//! - **births** of frame k: ids not in frame k−1 (in a sequence's first frame every flake, or, when
//!   the cache has `age`, the flakes with age ≤ 1.5 Δt). Each is mapped to the voxel of its birth
//!   position `p₀ = P − v·a`, `a = min(age, Δt)` when the cache has `age`, else `a = Δt` (the tool's
//!   own convention: a flake is born at the start of the frame it first appears in and has moved for
//!   that frame). Voxels with density > 0 holding a birth are the generator's positives; the
//!   balanced 1:1 sampling is the physics datasets' ([`sample_generator_frame`]).
//! - **modifier samples**, one per frame per flake, Δv over one frame: for an id in frames k−1 and
//!   k, `x = [fire-k velocity stencil at the voxel of P_{k−1}, v_{k−1}]`, `y = v_k − v_{k−1}`; for a
//!   birth of frame k, `x = [stencil at the voxel of p₀, u_k(p₀)]`, `y = v_k − u_k(p₀)` (the run
//!   spawns a flake with the fire velocity and moves it for its birth frame). Voxels per frame,
//!   speed-balanced per sequence like the physics datasets.
//! - **death statistics**: deaths are not learned; [`DeathStats`] collects what the caches show
//!   (life or age, the slowest flake, how far outside the fire's box flakes live) and [`fit_deaths`]
//!   turns them into the rules the run applies.
//!
//! Frames at or after [`CacheCollector::holdout_from`] go to a separate validation set.

use super::dataset::{
    sample_generator_frame, to_vpf, vpf_factor, BottomK, DatasetConfig, GenSample, ModSample,
    SceneCounts, SceneData, MOD_DIM, MOD_MAX, MOD_OUT, MOD_SALT,
};
use crate::neural::ModelDeaths;
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use fireflakes_base::flakes::Flakes;
use fireflakes_base::rng::{Counter, Stream};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;

pub use fireflakes_caches::Attributes;

/// Unit of time of the flake caches' `v`, `age` and `life` (`--flake-time-unit`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum FlakeTimeUnit {
    /// `v` in world units per second, `age`/`life` in seconds (Houdini, the tool's own caches).
    #[default]
    Second,
    /// `v` in world units per frame, `age`/`life` in frames.
    Frame,
}

fireflakes_base::choices!(FlakeTimeUnit { Second = "second": "v in world units per second, age and life in seconds (Houdini, fireflakes)", Frame = "frame": "v in world units per frame, age and life in frames" });

/// How a dataset is built from caches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CacheConfig {
    /// Seed of every sampling key.
    pub seed: u64,
    /// Frames per second of the sequences.
    pub fps: f32,
    /// Simulated seconds per real second (`Δt = time_scale / fps`).
    pub time_scale: f32,
    pub time_unit: FlakeTimeUnit,
    /// Move a newborn back along its velocity to its birth position (see the module docs).
    pub back_project: bool,
    /// Position substeps per frame the run uses with the learned per-frame Δv (model metadata).
    pub substeps: u32,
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
}

impl Default for CacheConfig {
    fn default() -> Self {
        let d = DatasetConfig::default();
        CacheConfig {
            seed: 0,
            fps: 24.0,
            time_scale: 1.0,
            time_unit: FlakeTimeUnit::Second,
            back_project: true,
            substeps: 4,
            max_positives_per_frame: d.max_positives_per_frame,
            max_generator_samples: d.max_generator_samples,
            max_modifier_samples: d.max_modifier_samples,
            speed_bins: d.speed_bins,
            speed_bin_width: d.speed_bin_width,
        }
    }
}

impl CacheConfig {
    /// Simulated seconds per frame.
    pub fn dt(&self) -> f32 {
        self.time_scale / self.fps
    }

    /// The sampling limits as the physics datasets' config ([`super::Dataset::from_scenes`]).
    pub fn sampling(&self) -> DatasetConfig {
        DatasetConfig {
            seed: self.seed,
            max_positives_per_frame: self.max_positives_per_frame,
            max_generator_samples: self.max_generator_samples,
            max_modifier_samples: self.max_modifier_samples,
            speed_bins: self.speed_bins,
            speed_bin_width: self.speed_bin_width,
            ..DatasetConfig::default()
        }
    }

    /// Check the values (named by their fields).
    pub fn validate(&self) -> Result<()> {
        if !(self.fps > 0.0 && self.fps.is_finite()) {
            return Err(Error::param(
                "fps",
                format!("must be > 0, got {}", self.fps),
            ));
        }
        if !(self.time_scale > 0.0 && self.time_scale.is_finite()) {
            return Err(Error::param(
                "time_scale",
                format!("must be > 0, got {}", self.time_scale),
            ));
        }
        if self.substeps == 0 || self.substeps > 1000 {
            return Err(Error::param("substeps", "must be in 1..=1000"));
        }
        let mut s = self.sampling();
        s.params.fps = self.fps;
        s.validate()
    }

    /// The per-sequence, per-bin cap of the modifier samples for `sequences` sequences.
    pub fn bin_cap(&self, sequences: usize) -> usize {
        self.sampling().bin_cap(sequences)
    }
}

/// One frame of a flake cache as read.
#[derive(Clone, Debug)]
pub struct FlakeFrame {
    pub frame: i64,
    /// The file it was read from (named by errors).
    pub path: PathBuf,
    pub flakes: Flakes,
    pub attrs: Attributes,
}

/// What the caches show about deaths (merged over sequences with [`DeathStats::merge`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeathStats {
    /// Largest and smallest `life` attribute (seconds), over flakes that had one.
    pub life_max: Option<f32>,
    pub life_min: Option<f32>,
    /// Oldest age (seconds) seen in the last frame of a flake that disappeared before the end of
    /// its sequence.
    pub age_at_death_max: Option<f32>,
    /// Most frames a flake that disappeared was seen in (for caches without `age`).
    pub frames_at_death_max: Option<u32>,
    /// Slowest flake (world units/s) over every frame with a velocity.
    pub speed_min: Option<f32>,
    /// Farthest a flake was seen outside its fire frame's box, in voxels (0: never outside).
    pub outside_voxels_max: f32,
    /// Flakes that disappeared between two frames.
    pub deaths: u64,
}

impl Default for DeathStats {
    fn default() -> Self {
        DeathStats {
            life_max: None,
            life_min: None,
            age_at_death_max: None,
            frames_at_death_max: None,
            speed_min: None,
            outside_voxels_max: 0.0,
            deaths: 0,
        }
    }
}

fn opt(a: Option<f32>, b: Option<f32>, f: fn(f32, f32) -> f32) -> Option<f32> {
    match (a, b) {
        (Some(x), Some(y)) => Some(f(x, y)),
        (x, None) => x,
        (None, y) => y,
    }
}

impl DeathStats {
    pub fn merge(&mut self, o: &DeathStats) {
        self.life_max = opt(self.life_max, o.life_max, f32::max);
        self.life_min = opt(self.life_min, o.life_min, f32::min);
        self.age_at_death_max = opt(self.age_at_death_max, o.age_at_death_max, f32::max);
        self.frames_at_death_max = match (self.frames_at_death_max, o.frames_at_death_max) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, None) => a,
            (None, b) => b,
        };
        self.speed_min = opt(self.speed_min, o.speed_min, f32::min);
        self.outside_voxels_max = self.outside_voxels_max.max(o.outside_voxels_max);
        self.deaths += o.deaths;
    }
}

/// The death rules the run of a learned model applies, from the caches' statistics (`dt`: seconds
/// per frame), and a sentence saying how each was chosen:
///
/// - `max_age`, `life_spread`: from the `life` attribute, `max_age = max life`,
///   `life_spread = 1 − min life / max life`; without `life`, `max_age` = the oldest age seen at a
///   death + one frame (or, without `age`, the most frames a dead flake was seen in + one, × Δt) and
///   `life_spread = 0`; no deaths and no `life`: no age rule is fitted (the run's default applies).
/// - `min_speed`: the slowest flake seen (a cache with a minimum-speed rule never shows a slower
///   one; a cache without one gives a small value that rarely acts).
/// - `domain_padding`: how far outside the frame's fire box flakes were seen, in voxels, rounded
///   up to 0.1 voxel (the run's domain is the frame's box grown by it).
pub fn fit_deaths(s: &DeathStats, dt: f32) -> (ModelDeaths, String) {
    let mut how = Vec::new();
    let (max_age, life_spread) = match (s.life_max, s.life_min) {
        (Some(hi), Some(lo)) if hi > 0.0 => {
            how.push(format!(
                "max_age = largest life attribute ({hi:.4} s), life_spread = 1 − smallest/largest ({lo:.4} s)"
            ));
            (Some(hi), Some((1.0 - lo / hi).clamp(0.0, 1.0)))
        }
        _ => match (s.age_at_death_max, s.frames_at_death_max) {
            (Some(a), _) => {
                how.push(format!(
                    "max_age = oldest age at a death ({a:.4} s) + one frame, life_spread = 0 (no life attribute)"
                ));
                (Some(a + dt), Some(0.0))
            }
            (None, Some(n)) => {
                how.push(format!(
                    "max_age = (most frames a dead flake was seen in ({n}) + 1) × Δt, life_spread = 0 (no age or life attribute)"
                ));
                (Some((n + 1) as f32 * dt), Some(0.0))
            }
            (None, None) => {
                how.push("no age rule: no life attribute and no flake died".into());
                (None, None)
            }
        },
    };
    let min_speed = s.speed_min.map(|v| v.max(0.0));
    if let Some(v) = min_speed {
        how.push(format!(
            "min_speed = slowest flake seen ({v:.4} world units/s)"
        ));
    }
    // rounded up to 0.1 voxel (less a hair, so 2.5000002 stays 2.5)
    let pad = ((s.outside_voxels_max * 10.0 - 1e-3).ceil() / 10.0).max(0.0);
    how.push(format!(
        "domain_padding = farthest a flake was seen outside its frame's fire box ({pad:.1} voxels)"
    ));
    (
        ModelDeaths {
            max_age,
            life_spread,
            min_speed,
            domain_padding: Some(pad),
        },
        how.join("; "),
    )
}

/// What one frame contributed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CacheFrameCounts {
    pub frame: i64,
    /// In the validation set.
    pub validation: bool,
    pub alive: u64,
    pub born: u64,
    pub died: u64,
    /// Births whose voxel (after back-projection) is outside the fire box or has density 0: not a
    /// generator positive.
    pub born_off_grid: u64,
    /// Voxels with density > 0 and the positives among them.
    pub evaluated: u64,
    pub positives: u64,
    pub positives_kept: u64,
    pub negatives_kept: u64,
    /// Modifier candidates: flake pairs (k−1 → k) and births with a velocity.
    pub pairs: u64,
    pub birth_samples: u64,
    /// Velocities from the `v` attribute (else from positions).
    pub velocity_attribute: bool,
}

/// Per-sequence counts beyond [`SceneCounts`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CacheCounts {
    pub name: String,
    pub frames: Vec<CacheFrameCounts>,
    pub deaths: DeathStats,
    /// Frames whose velocities came from the `v` attribute, and from positions.
    pub frames_velocity_attribute: usize,
    pub frames_velocity_differences: usize,
    /// Births moved back along their velocity (`age` present or not).
    pub births_back_projected: u64,
}

/// One frame in the window.
struct Entry {
    frame: i64,
    flakes: Flakes,
    attrs: Attributes,
    index: HashMap<u32, u32>,
    /// World units/s; `None` until computed (and for flakes seen in one frame only without `v`).
    v: Vec<Option<[f32; 3]>>,
}

/// The samples of one part (training or validation) of a sequence.
struct Part {
    counts: SceneCounts,
    generator: Vec<GenSample>,
    bins: Vec<BottomK<([f32; MOD_MAX], [f32; MOD_OUT])>>,
}

impl Part {
    fn new(name: &str, cfg: &CacheConfig, bin_cap: usize) -> Part {
        Part {
            counts: SceneCounts {
                name: name.to_string(),
                modifier_per_bin: vec![0; cfg.speed_bins],
                records_per_bin: vec![0; cfg.speed_bins],
                ..SceneCounts::default()
            },
            generator: Vec::new(),
            bins: (0..cfg.speed_bins).map(|_| BottomK::new(bin_cap)).collect(),
        }
    }

    fn finish(self) -> SceneData {
        let mut counts = self.counts;
        let mut modifier: Vec<ModSample> = Vec::new();
        for (b, bin) in self.bins.into_iter().enumerate() {
            let v = bin.into_sorted();
            counts.modifier_per_bin[b] = v.len() as u64;
            modifier.extend(v.into_iter().map(|(k, (x, y))| (k, x, y)));
        }
        SceneData {
            counts,
            generator: self.generator,
            modifier,
            ash: Vec::new(),
        }
    }
}

/// Builds the datasets of one fire + flake sequence, frame by frame (two fire frames and three
/// flake frames in memory).
pub struct CacheCollector {
    cfg: CacheConfig,
    /// Frames ≥ this go to the validation set (`None`: none; `Some(i64::MIN)`: all).
    pub holdout_from: Option<i64>,
    fires: VecDeque<FireFrame>,
    window: VecDeque<Entry>,
    train: Part,
    val: Part,
    counts: CacheCounts,
    /// id → (first frame seen) for the flakes of the last frame.
    first_seen: HashMap<u32, i64>,
    last_frame: Option<i64>,
    born_mask: Vec<bool>,
}

impl CacheCollector {
    /// A collector for sequence `name`; `bin_cap` modifier samples per speed bin and part at most
    /// ([`CacheConfig::bin_cap`]).
    pub fn new(
        name: &str,
        cfg: &CacheConfig,
        bin_cap: usize,
        holdout_from: Option<i64>,
    ) -> Result<Self> {
        cfg.validate()?;
        Ok(CacheCollector {
            cfg: cfg.clone(),
            holdout_from,
            fires: VecDeque::new(),
            window: VecDeque::new(),
            train: Part::new(name, cfg, bin_cap),
            val: Part::new(&format!("{name} (validation)"), cfg, bin_cap),
            counts: CacheCounts {
                name: name.to_string(),
                ..CacheCounts::default()
            },
            first_seen: HashMap::new(),
            last_frame: None,
            born_mask: Vec::new(),
        })
    }

    /// The counts so far (frames are finished one frame late).
    pub fn counts(&self) -> &CacheCounts {
        &self.counts
    }

    /// Frame `flakes.frame`: the fire (velocity in world units/s) and the flakes of the same frame.
    /// Frames must come in order without gaps. The frame before it is finished now (its samples
    /// need this frame's positions); returns that frame's counts.
    pub fn push(
        &mut self,
        fire: FireFrame,
        flakes: FlakeFrame,
    ) -> Result<Option<CacheFrameCounts>> {
        let frame = flakes.frame;
        if fire.frame != frame {
            return Err(Error::invalid(
                &flakes.path,
                format!("frame {frame}: paired with fire frame {}", fire.frame),
            ));
        }
        if let Some(last) = self.last_frame {
            if frame != last + 1 {
                return Err(Error::invalid(
                    &flakes.path,
                    format!(
                        "frame {frame} follows frame {last}: frames {}..{} are missing (a sequence \
                         must be contiguous)",
                        last + 1,
                        frame - 1
                    ),
                ));
            }
        }
        if let Some(prev) = self.fires.back() {
            if prev.transform != fire.transform {
                return Err(Error::not_supported(
                    &flakes.path,
                    format!(
                        "frame {frame}: the fire's transform changed since frame {}",
                        prev.frame
                    ),
                ));
            }
        }
        let entry = check_frame(flakes)?;
        self.last_frame = Some(frame);
        self.fires.push_back(fire);
        self.window.push_back(entry);
        // window: [k−1], k, k+1 → finish k
        if self.window.len() >= 2 {
            let k = self.window.len() - 2;
            let c = self.finish_frame(k)?;
            if self.window.len() == 3 {
                self.window.pop_front();
            }
            self.fires.pop_front();
            return Ok(Some(c));
        }
        Ok(None)
    }

    /// Finishes the last frame; the training and validation samples and the counts.
    pub fn finish(mut self) -> Result<(SceneData, SceneData, CacheCounts)> {
        if !self.window.is_empty() {
            let k = self.window.len() - 1;
            self.finish_frame(k)?;
        }
        Ok((self.train.finish(), self.val.finish(), self.counts))
    }

    /// Velocities of window entry `k` (from `v`, else from the neighbours' positions).
    fn velocities(&mut self, k: usize) {
        let dt = self.cfg.dt();
        let vfac = match self.cfg.time_unit {
            FlakeTimeUnit::Second => 1.0,
            FlakeTimeUnit::Frame => 1.0 / dt,
        };
        let (before, rest) = self.window.make_contiguous().split_at_mut(k);
        let (cur, after) = rest.split_first_mut().expect("k is in the window");
        let prev = before.last().filter(|e| e.frame == cur.frame - 1);
        let next = after.first();
        let f = &cur.flakes;
        let n = f.len();
        cur.v = if cur.attrs.velocity {
            (0..n)
                .map(|i| Some([f.vx[i] * vfac, f.vy[i] * vfac, f.vz[i] * vfac]))
                .collect()
        } else {
            let pos = |e: &Entry, id: u32| {
                e.index.get(&id).map(|&j| {
                    let j = j as usize;
                    [e.flakes.px[j], e.flakes.py[j], e.flakes.pz[j]]
                })
            };
            (0..n)
                .map(|i| {
                    let p = [f.px[i], f.py[i], f.pz[i]];
                    let id = f.id[i];
                    let a = prev.and_then(|e| pos(e, id));
                    let b = next.and_then(|e| pos(e, id));
                    let d = |x: [f32; 3], y: [f32; 3], t: f32| [0, 1, 2].map(|c| (y[c] - x[c]) / t);
                    match (a, b) {
                        (Some(a), Some(b)) => Some(d(a, b, 2.0 * dt)),
                        (None, Some(b)) => Some(d(p, b, dt)),
                        (Some(a), None) => Some(d(a, p, dt)),
                        (None, None) => None,
                    }
                })
                .collect()
        };
    }

    fn finish_frame(&mut self, k: usize) -> Result<CacheFrameCounts> {
        self.velocities(k);
        let cfg = self.cfg.clone();
        let dt = cfg.dt();
        let afac = match cfg.time_unit {
            FlakeTimeUnit::Second => 1.0,
            FlakeTimeUnit::Frame => dt,
        };
        let fire = &self.fires[0];
        let cur = &self.window[k];
        let prev = (k > 0)
            .then(|| &self.window[k - 1])
            .filter(|e| e.frame == cur.frame - 1);
        let frame = cur.frame;
        debug_assert_eq!(fire.frame, frame);
        let validation = self.holdout_from.is_some_and(|h| frame >= h);
        let fac = vpf_factor(dt, fire.transform.voxel_size);
        let f = &cur.flakes;
        let n = f.len();
        let mut fc = CacheFrameCounts {
            frame,
            validation,
            alive: n as u64,
            velocity_attribute: cur.attrs.velocity,
            ..CacheFrameCounts::default()
        };
        if cur.attrs.velocity {
            self.counts.frames_velocity_attribute += 1;
        } else {
            self.counts.frames_velocity_differences += 1;
        }

        // births and their voxels
        self.born_mask.clear();
        self.born_mask.resize(fire.len(), false);
        let mut births: Vec<(usize, [f32; 3])> = Vec::new();
        for i in 0..n {
            let id = f.id[i];
            let new = match prev {
                Some(p) => !p.index.contains_key(&id),
                None => !cur.attrs.age || f.age[i] * afac <= 1.5 * dt,
            };
            if !new {
                continue;
            }
            let p = [f.px[i], f.py[i], f.pz[i]];
            let p0 = match (cfg.back_project, cur.v[i]) {
                (true, Some(v)) => {
                    let a = if cur.attrs.age {
                        (f.age[i] * afac).clamp(0.0, dt)
                    } else {
                        dt
                    };
                    self.counts.births_back_projected += 1;
                    [0, 1, 2].map(|c| p[c] - v[c] * a)
                }
                _ => p,
            };
            births.push((i, p0));
            let q = fire.world_to_local(p0);
            let on = fire.contains_local(q) && {
                let ijk = fire.voxel_of(q);
                let lin = fire.dims.idx(ijk[0], ijk[1], ijk[2]);
                let ok = fire.density[lin] > 0.0;
                if ok {
                    self.born_mask[lin] = true;
                }
                ok
            };
            if !on {
                fc.born_off_grid += 1;
            }
        }
        fc.born = births.len() as u64;
        let part = if validation {
            &mut self.val
        } else {
            &mut self.train
        };
        let g = sample_generator_frame(
            cfg.seed,
            cfg.max_positives_per_frame,
            fire,
            fac,
            &self.born_mask,
            &mut part.generator,
        );
        fc.evaluated = g.evaluated;
        fc.positives = g.positives;
        fc.positives_kept = g.positives_kept;
        fc.negatives_kept = g.negatives_kept;

        // modifier samples
        let push_sample = |part: &mut Part, x: [f32; MOD_DIM], y: [f32; MOD_OUT], key: u64| {
            if !x.iter().chain(&y).all(|v| v.is_finite()) {
                return false;
            }
            // caches train the paper's inputs only (their flake temperature is not learned)
            let x = super::dataset::extend_sample(&x, 0.0, 0.0, [0.0; 6]);
            let speed = (x[21] * x[21] + x[22] * x[22] + x[23] * x[23]).sqrt();
            let b = speed_bin(speed, cfg.speed_bins, cfg.speed_bin_width);
            part.counts.records_per_bin[b] += 1;
            part.bins[b].push(key, (x, y));
            true
        };
        let sample = |at: [f32; 3], v_from: [f32; 3], v_to: [f32; 3], sampled_u: bool| {
            let q = fire.world_to_local(at);
            let st = fire.vel_stencil(fire.voxel_of(q));
            let mut x = [0.0f32; MOD_DIM];
            for (s, u) in st.iter().enumerate() {
                x[3 * s..3 * s + 3].copy_from_slice(&to_vpf(*u, fac));
            }
            let v0 = if sampled_u {
                fire.sample_vel(q)
            } else {
                v_from
            };
            x[21..24].copy_from_slice(&to_vpf(v0, fac));
            let d = [0, 1, 2].map(|c| v_to[c] - v0[c]);
            (x, to_vpf(d, fac))
        };
        let key = |id: u32, tag: u64| {
            Counter::new(
                cfg.seed ^ MOD_SALT,
                frame,
                (u64::from(id) << 16) | tag,
                Stream::Training,
            )
            .next_u64()
        };
        if let Some(p) = prev {
            for j in 0..p.flakes.len() {
                let id = p.flakes.id[j];
                let (Some(&i), Some(v0)) = (cur.index.get(&id), p.v[j]) else {
                    continue;
                };
                let Some(v1) = cur.v[i as usize] else {
                    continue;
                };
                let at = [p.flakes.px[j], p.flakes.py[j], p.flakes.pz[j]];
                let (x, y) = sample(at, v0, v1, false);
                if push_sample(part, x, y, key(id, 0)) {
                    fc.pairs += 1;
                }
            }
        }
        for &(i, p0) in &births {
            let Some(v1) = cur.v[i] else { continue };
            let (x, y) = sample(p0, [0.0; 3], v1, true);
            if push_sample(part, x, y, key(f.id[i], 1)) {
                fc.birth_samples += 1;
            }
        }

        // death statistics
        let ds = &mut self.counts.deaths;
        let (lo, hi) = fire.world_bounds();
        let h = fire.transform.voxel_size;
        for i in 0..n {
            if cur.attrs.life {
                let l = f.life[i] * afac;
                if l.is_finite() {
                    ds.life_max = opt(ds.life_max, Some(l), f32::max);
                    ds.life_min = opt(ds.life_min, Some(l), f32::min);
                }
            }
            if let Some(v) = cur.v[i] {
                let s = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                ds.speed_min = opt(ds.speed_min, Some(s), f32::min);
            }
            let p = [f.px[i], f.py[i], f.pz[i]];
            for c in 0..3 {
                let out = (lo[c] - p[c]).max(p[c] - hi[c]) / h[c] as f32;
                ds.outside_voxels_max = ds.outside_voxels_max.max(out);
            }
        }
        if let Some(p) = prev {
            for j in 0..p.flakes.len() {
                let id = p.flakes.id[j];
                if cur.index.contains_key(&id) {
                    continue;
                }
                fc.died += 1;
                ds.deaths += 1;
                if p.attrs.age {
                    let a = p.flakes.age[j] * afac;
                    if a.is_finite() {
                        ds.age_at_death_max = opt(ds.age_at_death_max, Some(a), f32::max);
                    }
                }
                if let Some(&first) = self.first_seen.get(&id) {
                    let frames = (p.frame - first + 1) as u32;
                    ds.frames_at_death_max =
                        Some(ds.frames_at_death_max.map_or(frames, |m| m.max(frames)));
                }
            }
        }
        // first-seen frames of the flakes alive now
        let mut seen = HashMap::with_capacity(n);
        for &id in &f.id {
            seen.insert(id, self.first_seen.get(&id).copied().unwrap_or(frame));
        }
        self.first_seen = seen;

        let c = &mut part.counts;
        c.frames += 1;
        c.evaluated += fc.evaluated;
        c.positives += fc.positives;
        c.positives_kept += fc.positives_kept;
        c.negatives_kept += fc.negatives_kept;
        c.born += fc.born;
        c.records += fc.pairs + fc.birth_samples;
        self.counts.frames.push(fc);
        Ok(fc)
    }
}

/// The speed bin of a flake speed (voxels/frame): `bins` bins of `width`, the last open-ended.
fn speed_bin(speed: f32, bins: usize, width: f32) -> usize {
    let b = (speed / width).floor();
    if b.is_finite() && b >= 0.0 {
        (b as usize).min(bins - 1)
    } else {
        bins - 1
    }
}

/// Checks one flake frame (ids present and unique, finite positions and velocities) and indexes it.
fn check_frame(ff: FlakeFrame) -> Result<Entry> {
    let FlakeFrame {
        frame,
        path,
        flakes,
        attrs,
    } = ff;
    let n = flakes.len();
    if n > 0 && attrs.id.is_none() {
        return Err(Error::invalid(
            &path,
            format!(
                "frame {frame}: no id attribute (looked for {}): flakes cannot be followed from \
                 frame to frame; export a unique id per flake (docs/training.md)",
                fireflakes_caches::ID_NAMES.join(", ")
            ),
        ));
    }
    let mut index = HashMap::with_capacity(n);
    for (i, &id) in flakes.id.iter().enumerate() {
        if let Some(j) = index.insert(id, i as u32) {
            return Err(Error::invalid(
                &path,
                format!(
                    "frame {frame}: id {id} appears twice (points {j} and {i}); ids must be unique \
                     within a frame"
                ),
            ));
        }
    }
    for i in 0..n {
        let p = [flakes.px[i], flakes.py[i], flakes.pz[i]];
        if !p.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid(
                &path,
                format!(
                    "frame {frame}: flake {i} (id {}) has a non-finite position {p:?}",
                    flakes.id[i]
                ),
            ));
        }
        if attrs.velocity {
            let v = [flakes.vx[i], flakes.vy[i], flakes.vz[i]];
            if !v.iter().all(|x| x.is_finite()) {
                return Err(Error::invalid(
                    &path,
                    format!(
                        "frame {frame}: flake {i} (id {}) has a non-finite velocity {v:?}",
                        flakes.id[i]
                    ),
                ));
            }
        }
    }
    Ok(Entry {
        frame,
        v: vec![None; n],
        flakes,
        attrs,
        index,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::field::{IndexBox, Transform};
    use fireflakes_base::flakes::Flake;

    /// A 10³ frame of uniform flow `u` (world/s), density 1 everywhere, voxel `h`.
    fn fire(frame: i64, u: [f32; 3], h: f64) -> FireFrame {
        let mut f = FireFrame::zeroed(
            frame,
            IndexBox::from_dims([10, 10, 10]),
            Transform::uniform(h),
        );
        for n in 0..f.len() {
            for a in 0..3 {
                f.vel[a][n] = u[a];
            }
            f.density[n] = 1.0;
            f.temperature[n] = 1.0;
        }
        f
    }

    fn flake(id: u32, p: [f32; 3], v: [f32; 3], age: f32) -> Flake {
        Flake {
            p,
            v,
            temperature: 0.5,
            age,
            life: 1.0,
            pscale: 0.01,
            id,
        }
    }

    fn frame_of(frame: i64, fl: &[Flake], attrs: &Attributes) -> FlakeFrame {
        let mut f = Flakes::new();
        for x in fl {
            f.push(*x);
        }
        FlakeFrame {
            frame,
            path: PathBuf::from(format!("em.{frame:04}.bgeo")),
            flakes: f,
            attrs: attrs.clone(),
        }
    }

    fn all_attrs() -> Attributes {
        Attributes {
            id: Some("id".into()),
            velocity: true,
            age: true,
            life: true,
            temperature: true,
            pscale: true,
        }
    }

    #[test]
    fn ballistic_flakes_give_exact_targets_from_v_and_from_differences() {
        // flakes under constant acceleration g: v(t) = v0 + g t, p(t) = p0 + v0 t + g t²/2. Central
        // differences of positions are exact for a parabola: (p(t+Δ) − p(t−Δ))/2Δ = v(t); so both
        // velocity sources give Δv = g·Δt per frame.
        let h = 0.1;
        let dt = 1.0 / 24.0f32;
        let g = [0.0, -2.4f32, 1.2];
        let cfg = CacheConfig::default();
        let u = [0.3, 0.6, 0.0];
        let traj = |id: u32, t: f32| {
            let p0 = [0.2 + 0.05 * id as f32, 0.2, 0.3];
            let v0 = [0.1, 0.9, -0.2];
            let p = [0, 1, 2].map(|c| p0[c] + v0[c] * t + 0.5 * g[c] * t * t);
            let v = [0, 1, 2].map(|c| v0[c] + g[c] * t);
            (p, v)
        };
        for velocity in [true, false] {
            let attrs = Attributes {
                velocity,
                ..all_attrs()
            };
            let mut c = CacheCollector::new("b", &cfg, 1000, None).unwrap();
            for fr in 1..=5i64 {
                // flake 0 from frame 1, flake 1 born in frame 3
                let mut fl = Vec::new();
                for (id, born) in [(0u32, 1i64), (1, 3)] {
                    if fr >= born {
                        let t = (fr - born + 1) as f32 * dt;
                        let (p, v) = traj(id, t);
                        fl.push(flake(id, p, v, t));
                    }
                }
                c.push(fire(fr, u, h), frame_of(fr, &fl, &attrs)).unwrap();
            }
            let (train, val, counts) = c.finish().unwrap();
            assert!(val.modifier.is_empty() && val.generator.is_empty());
            let fc = &counts.frames;
            assert_eq!(
                fc.iter().map(|f| f.born).collect::<Vec<_>>(),
                [1, 0, 1, 0, 0]
            );
            assert_eq!(fc.iter().map(|f| f.pairs).sum::<u64>(), 4 + 2);
            let fac = vpf_factor(dt, [h; 3]);
            let dv = to_vpf([g[0] * dt, g[1] * dt, g[2] * dt], fac);
            let mut pairs = 0;
            for (_, x, y) in &train.modifier {
                // the stencil is the uniform flow
                for s in 0..7 {
                    for a in 0..3 {
                        assert!((x[3 * s + a] - to_vpf(u, fac)[a]).abs() < 1e-5);
                    }
                }
                let birth = (0..3).all(|a| (x[21 + a] - x[a]).abs() < 1e-6);
                if birth {
                    continue; // the birth samples: v_k − u(p₀)
                }
                pairs += 1;
                // interior frames: exact for both sources; one-sided ends (differences only) are
                // off by g·Δt/2
                let err = (0..3).map(|a| (y[a] - dv[a]).abs()).fold(0.0, f32::max);
                if velocity {
                    assert!(err < 1e-4, "{y:?} vs {dv:?}");
                } else {
                    assert!(err < 0.5 * 1.01 * dv[1].abs() + 1e-4, "{y:?} vs {dv:?}");
                }
            }
            assert_eq!(pairs, 6);
            if !velocity {
                // interior pairs (both ends central) are exact: frames 2→3 and 3→4 of flake 0
                let exact = train
                    .modifier
                    .iter()
                    .filter(|(_, x, y)| {
                        !(0..3).all(|a| (x[21 + a] - x[a]).abs() < 1e-6)
                            && (0..3).all(|a| (y[a] - dv[a]).abs() < 1e-4)
                    })
                    .count();
                assert_eq!(exact, 2, "{:?}", train.modifier);
            }
        }
    }

    #[test]
    fn births_are_back_projected_to_their_voxel() {
        // a flake first seen at x = 0.53 with v = 2.4 world/s and age Δt was born at
        // x = 0.53 − 0.1 = 0.43: voxel 4 (voxel 0.1), not voxel 5 (its position)
        let h = 0.1;
        let dt = 1.0 / 24.0;
        let cfg = CacheConfig::default();
        let mut c = CacheCollector::new("p", &cfg, 1000, None).unwrap();
        let a = all_attrs();
        c.push(fire(1, [0.0; 3], h), frame_of(1, &[], &a)).unwrap();
        let f = flake(7, [0.53, 0.52, 0.52], [2.4, 0.0, 0.0], dt);
        c.push(fire(2, [0.0; 3], h), frame_of(2, &[f], &a)).unwrap();
        let (train, _, counts) = c.finish().unwrap();
        assert_eq!(counts.frames[1].born, 1);
        assert_eq!(counts.frames[1].positives, 1);
        assert_eq!(counts.births_back_projected, 1);
        // the positive's features are those of voxel (4, 5, 5): the key tells which voxel
        let pos: Vec<_> = train.generator.iter().filter(|s| s.2 == 1).collect();
        assert_eq!(pos.len(), 1);
        let fire2 = fire(2, [0.0; 3], h);
        let key = |ijk: [usize; 3]| {
            Counter::new(
                0,
                2,
                crate::emit::voxel_key(crate::emit::global_index(&fire2, ijk)),
                Stream::Training,
            )
            .next_u64()
        };
        assert_eq!(pos[0].0, key([4, 5, 5]));
        // without back-projection: voxel (5, 5, 5)
        let cfg = CacheConfig {
            back_project: false,
            ..CacheConfig::default()
        };
        let mut c = CacheCollector::new("p", &cfg, 1000, None).unwrap();
        c.push(fire(1, [0.0; 3], h), frame_of(1, &[], &a)).unwrap();
        c.push(fire(2, [0.0; 3], h), frame_of(2, &[f], &a)).unwrap();
        let (train, _, _) = c.finish().unwrap();
        let pos: Vec<_> = train.generator.iter().filter(|s| s.2 == 1).collect();
        assert_eq!(pos[0].0, key([5, 5, 5]));
    }

    #[test]
    fn holdout_deaths_and_bad_frames() {
        let h = 0.1;
        let dt = 1.0 / 24.0f32;
        let cfg = CacheConfig::default();
        let a = all_attrs();
        let mut c = CacheCollector::new("d", &cfg, 1000, Some(4)).unwrap();
        // flake 1 lives frames 1–3 (age 3Δt at death), flake 2 from frame 2 on; lives 0.8 / 1.0
        for fr in 1..=5i64 {
            let mut fl = Vec::new();
            if fr <= 3 {
                let mut x = flake(1, [0.5, 0.5, 0.5], [0.3, 0.0, 0.0], fr as f32 * dt);
                x.life = 0.8;
                fl.push(x);
            }
            if fr >= 2 {
                // flake 2 drifts outside the box (which ends at 0.95) by 2.5 voxels at frame 5
                let x = if fr == 5 { 1.2 } else { 0.6 };
                fl.push(flake(
                    2,
                    [x, 0.5, 0.5],
                    [0.3, 0.1, 0.0],
                    (fr - 1) as f32 * dt,
                ));
            }
            c.push(fire(fr, [0.0; 3], h), frame_of(fr, &fl, &a))
                .unwrap();
        }
        let (train, val, counts) = c.finish().unwrap();
        assert_eq!(train.counts.frames, 3);
        assert_eq!(val.counts.frames, 2);
        assert!(counts.frames.iter().all(|f| f.validation == (f.frame >= 4)));
        let d = counts.deaths;
        assert_eq!(d.deaths, 1);
        assert_eq!(d.life_max, Some(1.0));
        assert_eq!(d.life_min, Some(0.8));
        assert!((d.age_at_death_max.unwrap() - 3.0 * dt).abs() < 1e-6);
        assert_eq!(d.frames_at_death_max, Some(3));
        assert!((d.speed_min.unwrap() - 0.3).abs() < 1e-6);
        assert!((d.outside_voxels_max - 2.5).abs() < 1e-4, "{d:?}");
        let (m, how) = fit_deaths(&d, dt);
        assert_eq!(m.max_age, Some(1.0));
        assert!((m.life_spread.unwrap() - 0.2).abs() < 1e-6);
        assert_eq!(m.domain_padding, Some(2.5));
        assert!(how.contains("life"), "{how}");
        // without life: the oldest age at a death + a frame; without age: frames
        let (m, _) = fit_deaths(
            &DeathStats {
                life_max: None,
                life_min: None,
                ..d
            },
            dt,
        );
        assert!((m.max_age.unwrap() - 4.0 * dt).abs() < 1e-6);
        let (m, _) = fit_deaths(
            &DeathStats {
                life_max: None,
                life_min: None,
                age_at_death_max: None,
                ..d
            },
            dt,
        );
        assert!((m.max_age.unwrap() - 4.0 * dt).abs() < 1e-6);
        assert_eq!(m.life_spread, Some(0.0));

        // bad frames: no id, a repeated id, NaN position, a gap
        let push2 = |second: FlakeFrame| {
            let mut c = CacheCollector::new("x", &cfg, 10, None).unwrap();
            c.push(fire(1, [0.0; 3], h), frame_of(1, &[], &a)).unwrap();
            let fr = second.frame;
            c.push(fire(fr, [0.0; 3], h), second)
                .map(|_| ())
                .unwrap_err()
                .to_string()
        };
        let one = [flake(3, [0.5; 3], [0.0; 3], 0.0)];
        let e = push2(frame_of(
            2,
            &one,
            &Attributes {
                id: None,
                ..a.clone()
            },
        ));
        assert!(
            e.contains("em.0002.bgeo") && e.contains("frame 2") && e.contains("no id"),
            "{e}"
        );
        let e = push2(frame_of(2, &[one[0], one[0]], &a));
        assert!(
            e.contains("em.0002.bgeo") && e.contains("id 3 appears twice"),
            "{e}"
        );
        let e = push2(frame_of(
            2,
            &[flake(3, [f32::NAN, 0.5, 0.5], [0.0; 3], 0.0)],
            &a,
        ));
        assert!(
            e.contains("frame 2") && e.contains("non-finite position"),
            "{e}"
        );
        let e = push2(frame_of(4, &one, &a));
        assert!(
            e.contains("em.0004.bgeo") && e.contains("frames 2..3 are missing"),
            "{e}"
        );
        // an empty frame needs no id attribute
        let mut c = CacheCollector::new("x", &cfg, 10, None).unwrap();
        c.push(
            fire(1, [0.0; 3], h),
            frame_of(1, &[], &Attributes::default()),
        )
        .unwrap();
    }
}
