//! The whole run of a fire sequence as one type: what the CLI's `run`, the farm jobs, the Blender
//! add-on (through the CLI) and any other front end drive.
//!
//! [`Session::new`] checks a [`RunSpec`] and resolves its frames; [`Session::run`] then
//!
//! 1. calibrates `--amount` for a target count (one generator-only pass over the frames),
//! 2. restores the flake state from the checkpoint when resuming,
//! 3. steps the frames with a prefetching reader thread (frame N+1 is read while N is computed,
//!    one frame in flight) and a writer thread (the cache, then the checkpoint, after every frame),
//! 4. reports every stage to an [`Observer`] (which may stop the run), and
//! 5. writes the statistics JSON and returns a [`RunReport`].
//!
//! The I/O is behind two small traits ([`FrameSource`], [`FrameSink`]) so tests and other front
//! ends can feed frames from memory; by default frames come from a [`FireInput`] (OpenVDB) and go
//! to a [`CacheSink`] (any cache format by extension).

use crate::advect::{Advector, MotionParams, PhysicsAdvector};
use crate::base::choice::Choice;
use crate::cache::{self, CacheMeta};
use crate::checkpoint::{key_difference, Checkpoint, InputFingerprint};
use crate::ember::{EmberParams, FrameInputs};
use crate::emit::{EmitContext, Emitter, PhysicsBirth};
use crate::error::{Error, Result, Subject};
use crate::field::FireFrame;
use crate::flakes::Flakes;
use crate::grids::{EmberGrids, EmberInputs, FrameGrids};
use crate::input::{FireInput, FrameFile};
use crate::input_pass::InputMaxima;
use crate::math::above;
use crate::neural::{
    calibrate_amount, model_deaths, model_substeps, AshMotion, BirthMode, NetFrame, NeuralAdvector,
    NeuralBirth,
};
use crate::nn::{Isa, Kernel, Model};
use crate::pipeline::{self, FrameStats, Params, State};
use crate::sequence::Sequence;
use crate::source::UpAxis;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Which method makes the flakes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Method {
    /// The two MLPs of Choi et al. 2021 (docs/neural.md).
    Neural,
    /// The physically based simulation of Kim et al. 2017 (docs/physics.md).
    Physics,
}

fireflakes_base::choices!(Method {
    Neural = "neural": "the two networks of Choi et al. 2021 (docs/neural.md)",
    Physics = "physics": "the physically based simulation of Kim et al. 2017 (docs/physics.md)",
});

/// Where the neural method's networks come from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ModelSource {
    /// `models/default.safetensors`, embedded in the binary.
    Embedded,
    /// A `.safetensors` file written by `fireflakes train`.
    File(PathBuf),
}

impl ModelSource {
    pub fn load(&self) -> Result<Model> {
        self.load_hashed().map(|(m, _)| m)
    }

    /// The model and the FNV-1a 64 hash of its file's bytes (hex), which the run key records: a
    /// model replaced at the same path is another model.
    pub fn load_hashed(&self) -> Result<(Model, String)> {
        match self {
            ModelSource::Embedded => Ok((
                Model::embedded_default(),
                format!(
                    "{:016x}",
                    crate::checkpoint::fnv1a64(crate::nn::DEFAULT_MODEL_BYTES)
                ),
            )),
            ModelSource::File(p) => {
                // the same capped read as `Model::load` (`--model /dev/zero` must not fill memory)
                let bytes =
                    crate::base::bytes::read_file(p, crate::nn::MAX_MODEL_BYTES, "model file")
                        .map_err(|e| Error::read(p, e))?;
                let m = Model::from_bytes(&bytes, p)?;
                Ok((m, format!("{:016x}", crate::checkpoint::fnv1a64(&bytes))))
            }
        }
    }
}

/// One of N contiguous parts of a run's frames (a farm chunk): `--chunk K/N`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Chunk {
    /// 1-based.
    pub index: u32,
    pub count: u32,
}

impl Chunk {
    /// The most chunks a run may be split into.
    pub const MAX: u32 = 10_000;

    /// Parse "K/N".
    pub fn parse(s: &str) -> Result<Chunk> {
        let bad = || {
            Error::param(
                "chunk",
                format!("{s:?}: expected K/N with 1 ≤ K ≤ N, e.g. 2/5"),
            )
        };
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let index: u32 = k.trim().parse().map_err(|_| bad())?;
        let count: u32 = n.trim().parse().map_err(|_| bad())?;
        let c = Chunk { index, count };
        c.validate()?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        if self.index < 1 || self.index > self.count || self.count > Chunk::MAX {
            return Err(Error::param(
                "chunk",
                format!(
                    "{}/{}: expected K/N with 1 ≤ K ≤ N ≤ {}",
                    self.index,
                    self.count,
                    Chunk::MAX
                ),
            ));
        }
        Ok(())
    }

    /// The index range of this chunk in a list of `n` frames: part k of N has frames
    /// The first `n mod N` parts have `⌊n/N⌋ + 1` frames, the others `⌊n/N⌋` (sizes differ by at
    /// most one, the earlier parts larger; with `farm --chunk-size S` no part has more than S).
    pub fn range(&self, n: usize) -> std::ops::Range<usize> {
        let (k, c) = (self.index as usize - 1, self.count as usize);
        let (base, extra) = (n / c, n % c);
        let start = |k: usize| k * base + k.min(extra);
        start(k)..start(k + 1)
    }
}

/// The neural method's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeuralSpec {
    pub model: ModelSource,
    pub mode: BirthMode,
    /// p(born) threshold of the classifier mode (`None`: the model's).
    pub threshold: Option<f32>,
    /// Prior π of the prior mode (`None`: the model's `birth_prior`).
    pub prior: Option<f32>,
    /// The artist's amount TH in [0, 1] (the paper's `th_random`).
    pub amount: f32,
    /// Calibrate the amount so the run's frames give exactly this many births.
    pub target_count: Option<u64>,
    /// The velocity modifier's kernel path (the run key records the path it resolves to: a
    /// checkpoint is resumed only on the same one).
    pub kernel: Kernel,
    /// Who moves ash flakes (`--ash-motion`; the run key records `physics`).
    pub ash_motion: AshMotion,
}

impl NeuralSpec {
    /// The kernel path on this CPU (an error naming `kernel` when the choice cannot run here).
    pub fn isa(&self) -> Result<Isa> {
        self.kernel.resolve().map_err(|m| Error::param("kernel", m))
    }
}

impl Default for NeuralSpec {
    fn default() -> Self {
        NeuralSpec {
            model: ModelSource::Embedded,
            mode: BirthMode::Classifier,
            threshold: None,
            prior: None,
            amount: 1.0,
            target_count: None,
            kernel: Kernel::Auto,
            ash_motion: AshMotion::Network,
        }
    }
}

/// Which of the death rules in [`Params`] the user set (`false`: a learned model's fitted value,
/// if it has one, replaces the default).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DeathsExplicit {
    pub max_age: bool,
    pub life_spread: bool,
    pub min_speed: bool,
    /// `--domain-padding` or `--domain`.
    pub domain_padding: bool,
}

/// Where the caches go.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutputSpec {
    /// Output pattern; the extension picks the format.
    pub pattern: String,
    /// PLY as text instead of binary little endian.
    pub ply_ascii: bool,
    /// Also write a colour per flake.
    pub with_cd: bool,
    /// The caches' up axis (`None`: the input's, from the source detection, else Y). Points are
    /// rotated when it differs from the input's.
    pub up_axis: Option<UpAxis>,
}

impl OutputSpec {
    pub fn new(pattern: impl Into<String>) -> Self {
        OutputSpec {
            pattern: pattern.into(),
            ply_ascii: false,
            with_cd: false,
            up_axis: None,
        }
    }
}

/// Everything a run needs.
#[derive(Clone, Debug)]
pub struct RunSpec {
    pub input: FireInput,
    pub output: Option<OutputSpec>,
    pub method: Method,
    pub neural: NeuralSpec,
    pub birth: PhysicsBirth,
    pub motion: MotionParams,
    /// Method-independent parameters (seed, fps, substeps, deaths, spawn attributes, domain).
    pub params: Params,
    /// `true` when `params.substeps` was chosen by the user; otherwise a neural model's training
    /// value replaces it.
    pub substeps_explicit: bool,
    /// The death rules the user chose; the others come from a learned model's `training.deaths`
    /// when it has them (models trained from caches, docs/training.md).
    pub deaths_explicit: DeathsExplicit,
    /// Write the flake state after every frame into this directory.
    pub checkpoint: Option<PathBuf>,
    /// Continue from the checkpoint in [`RunSpec::checkpoint`]; without one the run fails (unless
    /// [`RunSpec::start_if_no_checkpoint`]).
    pub resume: bool,
    /// With [`RunSpec::resume`]: start from the run's first frame when the directory holds no
    /// checkpoint (`--resume-or-start`). Only for a run that starts at the first frame of the job.
    pub start_if_no_checkpoint: bool,
    /// Run only this part of the frames (the checkpoint key records the whole frame list).
    pub chunk: Option<Chunk>,
    /// Write per-frame statistics as JSON here.
    pub stats: Option<PathBuf>,
    /// Frames the reader thread may have read ahead of the compute thread beyond the one it
    /// holds (0: a rendezvous: the reader reads frame N+1 while N is computed and hands it over
    /// when N is done; 1: it may also have read N+2). Each costs a frame's arrays; no effect on
    /// the results.
    pub read_ahead: usize,
    /// Collision SDF, emission mask and keyframed amount (the ember parameters are in
    /// `params.ember`).
    pub ember: EmberInputs,
}

impl RunSpec {
    /// A neural run of `input` with every default of `fireflakes run`, including its ember
    /// preset ([`EmberParams::ember`]: flakes go out, fall as ash, shrink and tumble). For the
    /// published methods set `params.ember = EmberParams::paper()` (the [`Params::default`]).
    pub fn new(input: FireInput) -> Self {
        RunSpec {
            input,
            output: None,
            method: Method::Neural,
            neural: NeuralSpec::default(),
            birth: PhysicsBirth::default(),
            motion: MotionParams::default(),
            params: Params {
                ember: EmberParams::ember(),
                ..Params::default()
            },
            substeps_explicit: false,
            deaths_explicit: DeathsExplicit::default(),
            checkpoint: None,
            resume: false,
            start_if_no_checkpoint: false,
            chunk: None,
            stats: None,
            read_ahead: READ_AHEAD,
            ember: EmberInputs::default(),
        }
    }

    /// The amount factor `a(f)` of frame `frame` that the frame's births see (ember::emission):
    /// the keyed amount if keyed; otherwise the constant `--amount` for physics (a factor on the
    /// birth chance) and 1 for neural (whose constant TH is `NeuralBirth::amount`).
    pub fn frame_amount(&self, frame: i64) -> f32 {
        match (&self.ember.amount, self.method) {
            (Some(k), _) => k.at(frame),
            (None, Method::Physics) => self.neural.amount,
            (None, Method::Neural) => 1.0,
        }
    }

    /// Check every value that does not depend on the files (errors name the field).
    pub fn validate(&self) -> Result<()> {
        self.params.validate()?;
        self.input.validate()?;
        if self.read_ahead > READ_AHEAD_MAX {
            return Err(Error::param(
                "read_ahead",
                format!("{}: at most {READ_AHEAD_MAX} frames", self.read_ahead),
            ));
        }
        if self.method == Method::Neural {
            self.neural.isa()?;
        }
        let b = &self.birth;
        let m = &self.motion;
        for (field, v) in [
            ("birth_chance", b.birth_chance),
            ("c_temperature", b.c_temperature),
            ("c_flow", m.c_flow),
            ("c_drag", m.c_drag),
            ("c_lift", m.c_lift),
            ("c_buoy", m.c_buoy),
            ("heat_rate", m.heat_rate),
            ("cool_rate", m.cool_rate),
        ] {
            if !v.is_finite() {
                return Err(Error::param(field, format!("must be finite, got {v}")));
            }
        }
        for (field, v) in [
            ("birth_chance", b.birth_chance),
            ("c_flow", m.c_flow),
            ("c_drag", m.c_drag),
            ("heat_rate", m.heat_rate),
            ("cool_rate", m.cool_rate),
        ] {
            if v < 0.0 {
                return Err(Error::param(field, format!("must be ≥ 0, got {v}")));
            }
        }
        // NaN thresholds would silently emit nothing: refuse them (±∞ are allowed)
        for (field, v) in [
            ("birth_temperature", b.birth_temperature),
            ("birth_energy", b.birth_energy),
        ] {
            if v.is_nan() {
                return Err(Error::param(field, "must be a number"));
            }
        }
        let up = crate::math::norm(m.up);
        if !above(up, 0.0) || !up.is_finite() {
            return Err(Error::param("up", "must be a finite, non-zero vector"));
        }
        if self.method == Method::Neural && NetFrame::for_up(m.up).is_none() {
            return Err(Error::param(
                "up",
                format!(
                    "{:?} is not along an axis: the neural method turns its Y-up networks by quarter turns, so up must be ±x, ±y or ±z",
                    m.up
                ),
            ));
        }
        if self.neural.target_count.is_some() && self.method != Method::Neural {
            return Err(Error::param(
                "target_count",
                "only the neural method can be calibrated to a count",
            ));
        }
        if self.resume && self.checkpoint.is_none() {
            return Err(Error::param("resume", "needs a checkpoint directory"));
        }
        // amounts: a factor ≥ 0 on the physics birth chance; the neural kept fraction TH in [0, 1]
        let a = &self.neural.amount;
        let top = match self.method {
            Method::Neural => 1.0,
            Method::Physics => f32::INFINITY,
        };
        if !(*a >= 0.0 && *a <= top && a.is_finite()) {
            return Err(Error::param(
                "amount",
                format!("must be in [0, {top}], got {a}"),
            ));
        }
        if let Some(k) = &self.ember.amount {
            if k.max() > top {
                return Err(Error::param(
                    "amount",
                    format!(
                        "keys must be in [0, {top}] for the {} method, got {k}",
                        self.method.name()
                    ),
                ));
            }
        }
        if self.start_if_no_checkpoint && !self.resume {
            return Err(Error::param(
                "start_if_no_checkpoint",
                "only applies when resuming",
            ));
        }
        if let Some(c) = &self.chunk {
            c.validate()?;
        }
        Ok(())
    }

    /// Every setting that shapes the result (the run key): a checkpoint written with one key is
    /// only resumed with the same key, and `--stats` records it. `model` is the model file's
    /// content hash (`None`: physics); `job_frames` the whole frame list of a chunked run.
    fn key(
        &self,
        params: &Params,
        amount: f32,
        model: Option<&str>,
        job_frames: Option<Vec<i64>>,
    ) -> serde_json::Value {
        let n = &self.input.names;
        let mut key = serde_json::json!({
            "method": self.method.name(),
            "params": params,
            "birth": self.birth,
            "motion": self.motion,
            "model": model,
            "amount": amount,
            "target_count": self.neural.target_count,
            "birth_mode": self.neural.mode,
            "birth_threshold": self.neural.threshold,
            "birth_prior": self.neural.prior,
            "policy": self.input.policy,
            "velocity": self.input.units,
            "input": {
                "grids": {
                    "density": n.density,
                    "temperature": n.temperature,
                    "vel": n.vel,
                    "flame": n.flame,
                    "fuel": n.fuel,
                },
                "bbox": self.input.bbox,
                "missing": self.input.missing.name(),
                "frames": job_frames,
            },
            "output": self.output.as_ref().map(|o| serde_json::json!({
                "pattern": o.pattern,
                "ply_ascii": o.ply_ascii,
                "with_cd": o.with_cd,
            })),
        });
        // the ember inputs (collision, mask, keyed amount) only when given: a paper run's key is
        // that of earlier versions
        if self.ember != EmberInputs::default() {
            key["ember"] = serde_json::json!(self.ember);
        }
        // the modifier's kernel path: bf16 (amx) and f32 give different bits
        if self.method == Method::Neural {
            key["kernel"] =
                serde_json::json!(self.neural.isa().map_or("unavailable", Kernel::recorded));
            // `--ash-motion physics`: kept ash moves by the physics integrator, not by the
            // network (recorded only then, so the network's runs resume as before; whenever ash
            // is kept, since any extinction temperature, even +inf, can make ash)
            let e = &params.ember;
            if self.neural.ash_motion == AshMotion::Physics && e.ash != crate::ember::AshMode::Kill
            {
                key["ash_motion"] = serde_json::json!("physics");
            }
        }
        key
    }
}

/// The library field a run-key path stands for (the CLI maps fields to flags).
fn key_field(path: &str) -> String {
    let leaf = path.rsplit('.').next().unwrap_or(path);
    match path {
        "input.grids.density" => "density_grid".into(),
        "input.grids.temperature" => "temperature_grid".into(),
        "input.grids.vel" => "vel_grid".into(),
        "input.grids.flame" => "flame_grid".into(),
        "input.grids.fuel" => "fuel_grid".into(),
        "input.frames" => "frames".into(),
        p if p.starts_with("output") => "output".into(),
        _ => leaf.to_string(),
    }
}

/// Reads the fire of one frame (in world units per second, policy applied).
pub trait FrameSource: Sync {
    fn read(&self, frame: &FrameFile) -> Result<FireFrame>;
    /// [`FrameSource::read`] into the arrays of `reuse`, a frame the run is done with (the
    /// default drops it and reads into new arrays).
    fn read_reusing(&self, frame: &FrameFile, reuse: Option<FireFrame>) -> Result<FireFrame> {
        drop(reuse);
        self.read(frame)
    }
    /// The fingerprint the checkpoint records for the frame's file (`None`: not a file).
    fn fingerprint(&self, frame: &FrameFile) -> Option<InputFingerprint> {
        InputFingerprint::of(frame.frame, &frame.path)
    }
    /// [`FrameSource::read_reusing`] that first shows the raw frame to `sample` (a deferred
    /// source measurement, [`crate::source::Deferred`]), which may take its flame and fuel
    /// arrays (the run's reader keeps them for the next sampled read; the frame goes on without
    /// them either way). The default does not (the measurement then reads the frame itself at
    /// the end).
    fn read_sampled(
        &self,
        frame: &FrameFile,
        reuse: Option<FireFrame>,
        sample: &mut dyn FnMut(&mut FireFrame),
    ) -> Result<FireFrame> {
        let _ = sample;
        self.read_reusing(frame, reuse)
    }
    /// [`FrameSource::read_reusing`] (with `sample`: [`FrameSource::read_sampled`]) and the
    /// maxima the run reports for the frame ([`InputStats`]). The default measures them in a
    /// read of the frame after it; a [`FireInput`] in the pass that applies its policy and
    /// units. The run calls this on its reader thread, so the compute thread does not walk the
    /// frame for them.
    fn read_measured(
        &self,
        frame: &FrameFile,
        reuse: Option<FireFrame>,
        sample: Option<&mut dyn FnMut(&mut FireFrame)>,
    ) -> Result<(FireFrame, InputMaxima)> {
        let fire = match sample {
            Some(s) => self.read_sampled(frame, reuse, s)?,
            None => self.read_reusing(frame, reuse)?,
        };
        let m = InputMaxima::of(&fire);
        Ok((fire, m))
    }
}

impl FrameSource for FireInput {
    fn read(&self, f: &FrameFile) -> Result<FireFrame> {
        FireInput::read(self, f.frame, &f.path)
    }
    fn read_reusing(&self, f: &FrameFile, reuse: Option<FireFrame>) -> Result<FireFrame> {
        FireInput::read_reusing(self, f.frame, &f.path, reuse)
    }
    fn read_sampled(
        &self,
        f: &FrameFile,
        reuse: Option<FireFrame>,
        sample: &mut dyn FnMut(&mut FireFrame),
    ) -> Result<FireFrame> {
        FireInput::read_reusing_sampled(self, f.frame, &f.path, reuse, sample)
    }
    fn read_measured(
        &self,
        f: &FrameFile,
        reuse: Option<FireFrame>,
        sample: Option<&mut dyn FnMut(&mut FireFrame)>,
    ) -> Result<(FireFrame, InputMaxima)> {
        FireInput::read_measured(self, f.frame, &f.path, reuse, sample)
    }
}

/// Receives the flakes after every frame.
pub trait FrameSink: Send + Sync {
    /// Write frame `frame`'s flakes; `voxel_size` is the fire's (VDB points use it).
    fn write(&self, frame: i64, flakes: &Flakes, voxel_size: f64) -> Result<()>;
    /// [`FrameSink::write`] of the writer thread's own copy of the flakes: a sink may change it
    /// while it writes (turn it to another up axis in place) but leaves it as it was given (a
    /// checkpoint is written from it next).
    fn write_mut(&self, frame: i64, flakes: &mut Flakes, voxel_size: f64) -> Result<()> {
        self.write(frame, flakes, voxel_size)
    }
    /// Whether [`FrameSink::prepare`] prepares this run's frames (asked once, before the run).
    fn prepares(&self) -> bool {
        false
    }
    /// The part of frame `frame`'s write that reads the flakes, done now (on the compute
    /// thread) for a format whose encoding then needs nothing else ([`cache::prepare`]: the
    /// grid of VDB points); the writer thread writes it. A run whose sink [`prepares`] keeps no
    /// copy of the flakes for its writer. `Ok(None)`: [`FrameSink::write`] takes the flakes.
    /// `flakes` are the run's own: a sink may change them while it prepares but leaves them as
    /// they were given.
    ///
    /// [`prepares`]: FrameSink::prepares
    fn prepare(
        &self,
        _frame: i64,
        _flakes: &mut Flakes,
        _voxel_size: f64,
    ) -> Result<Option<cache::Prepared>> {
        Ok(None)
    }
    /// Every frame was written: complete the output (an animated layer is written here). Not
    /// called for a failed or cancelled run.
    fn finish(&self) -> Result<()> {
        Ok(())
    }
}

/// Caches by extension (the default sink of a run with an output).
#[derive(Clone, Debug)]
pub struct CacheSink {
    pub output: Sequence,
    pub fps: f64,
    pub ply_ascii: bool,
    pub with_cd: bool,
    /// The up axis of the input's points and of the caches (rotated when they differ).
    pub input_up: UpAxis,
    pub up_axis: UpAxis,
}

/// Flakes turned in place from one up axis to another ([`turn_up`]); dropping it turns them
/// back to the bits they had.
pub struct Turned<'a> {
    flakes: &'a mut Flakes,
    /// (from, to) of the turn made, and the orientation columns before it.
    undo: Option<(UpAxis, UpAxis, Option<Orientations>)>,
}

/// The four orientation columns (qx qy qz qw) of flakes.
type Orientations = [Vec<f32>; 4];

impl std::ops::Deref for Turned<'_> {
    type Target = Flakes;
    fn deref(&self) -> &Flakes {
        self.flakes
    }
}

impl Drop for Turned<'_> {
    fn drop(&mut self) {
        if let Some((from, to, q)) = self.undo.take() {
            turn_vectors(self.flakes, to, from);
            if let (Some(s), Some([qx, qy, qz, qw])) = (self.flakes.spin.as_mut(), q) {
                (s.qx, s.qy, s.qz, s.qw) = (qx, qy, qz, qw);
            }
        }
    }
}

/// The vectors of `f` (positions, velocities, angular velocities) turned from up axis `from` to
/// `to`: a quarter turn about X, exact (a swap and a negation), so turning back restores the bits.
fn turn_vectors(f: &mut Flakes, from: UpAxis, to: UpAxis) {
    if from == to {
        return;
    }
    let turn = |y: &mut [f32], z: &mut [f32]| {
        for (y, z) in y.iter_mut().zip(z.iter_mut()) {
            let (a, b) = (*y, *z);
            match to {
                // Y up → Z up: (x, y, z) → (x, −z, y)
                UpAxis::Z => (*y, *z) = (-b, a),
                // Z up → Y up: (x, y, z) → (x, z, −y)
                UpAxis::Y => (*y, *z) = (b, -a),
            }
        }
    };
    turn(&mut f.py, &mut f.pz);
    turn(&mut f.vy, &mut f.vz);
    if let Some(s) = f.spin.as_mut() {
        turn(&mut s.wy, &mut s.wz);
    }
}

/// Turn flakes in place from up axis `from` to `to`: a quarter turn about X of the positions,
/// velocities and angular velocities, and the orientations composed with it (`r ⊗ q`, `r` the
/// turn's quaternion: a flake lying flat in the input lies flat in the output). Dropping the
/// result turns them back bit for bit (the vectors turn exactly; the orientation columns are
/// kept and put back), so a cache writer can turn the copy a checkpoint is written from next.
/// Memory: the four orientation columns (16 B per flake), not a copy of the flakes.
pub fn turn_up(flakes: &mut Flakes, from: UpAxis, to: UpAxis) -> Turned<'_> {
    if from == to {
        return Turned { flakes, undo: None };
    }
    turn_vectors(flakes, from, to);
    let q = flakes.spin.as_mut().map(|s| {
        let old = [s.qx.clone(), s.qy.clone(), s.qz.clone(), s.qw.clone()];
        // r = (±sin 45°, 0, 0, cos 45°): +90° about X takes Y up to Z up, −90° back
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let rx = if to == UpAxis::Z { h } else { -h };
        let rw = h;
        for k in 0..s.qx.len() {
            let (x, y, z, w) = (s.qx[k], s.qy[k], s.qz[k], s.qw[k]);
            s.qx[k] = rw * x + rx * w;
            s.qy[k] = rw * y - rx * z;
            s.qz[k] = rw * z + rx * y;
            s.qw[k] = rw * w - rx * x;
        }
        old
    });
    Turned {
        flakes,
        undo: Some((from, to, q)),
    }
}

impl CacheSink {
    fn meta(&self, frame: i64, voxel_size: f64) -> CacheMeta {
        CacheMeta {
            frame,
            fps: self.fps,
            ply_ascii: self.ply_ascii,
            with_cd: self.with_cd,
            voxel_size,
        }
    }
}

impl CacheSink {
    /// Write `flakes`, already turned to the caches' up axis.
    fn write_turned(&self, frame: i64, flakes: &Flakes, voxel_size: f64) -> Result<()> {
        let meta = self.meta(frame, voxel_size);
        let path = self.output.path_for(frame);
        match cache::format_for(&path)? {
            cache::Format::Usda => cache::usd::write_with_up(&path, flakes, &meta, self.up_axis),
            _ => cache::write(&path, flakes, &meta),
        }
    }
}

impl FrameSink for CacheSink {
    fn write(&self, frame: i64, flakes: &Flakes, voxel_size: f64) -> Result<()> {
        if self.input_up == self.up_axis {
            return self.write_turned(frame, flakes, voxel_size);
        }
        // a caller's flakes that must stay as they are: turned in a copy
        self.write_mut(frame, &mut flakes.clone(), voxel_size)
    }
    fn write_mut(&self, frame: i64, flakes: &mut Flakes, voxel_size: f64) -> Result<()> {
        let turned = turn_up(flakes, self.input_up, self.up_axis);
        self.write_turned(frame, &turned, voxel_size)
    }
    fn prepares(&self) -> bool {
        cache::format_for(&self.output.path_for(0)).is_ok_and(cache::prepares)
    }
    fn prepare(
        &self,
        frame: i64,
        flakes: &mut Flakes,
        voxel_size: f64,
    ) -> Result<Option<cache::Prepared>> {
        let meta = self.meta(frame, voxel_size);
        let path = self.output.path_for(frame);
        cache::prepare(&path, &turn_up(flakes, self.input_up, self.up_axis), &meta)
    }
}

/// One animated `.usda` for the whole run (`--output flakes.usda` without a frame token): every
/// frame becomes time samples; [`FrameSink::finish`] writes the layer atomically.
pub struct AnimationSink {
    sink: CacheSink,
    writer: std::sync::Mutex<Option<cache::usd::UsdAnimationWriter>>,
}

impl AnimationSink {
    pub fn new(sink: CacheSink) -> Result<Self> {
        let path = sink.output.path_for(0);
        let w = cache::usd::UsdAnimationWriter::create_with_up(
            &path,
            &sink.meta(0, 0.0),
            sink.up_axis,
        )?;
        Ok(AnimationSink {
            sink,
            writer: std::sync::Mutex::new(Some(w)),
        })
    }
}

impl FrameSink for AnimationSink {
    fn write(&self, frame: i64, flakes: &Flakes, voxel_size: f64) -> Result<()> {
        if self.sink.input_up == self.sink.up_axis {
            return self.add_turned(frame, flakes);
        }
        self.write_mut(frame, &mut flakes.clone(), voxel_size)
    }
    fn write_mut(&self, frame: i64, flakes: &mut Flakes, _: f64) -> Result<()> {
        let turned = turn_up(flakes, self.sink.input_up, self.sink.up_axis);
        self.add_turned(frame, &turned)
    }
    fn finish(&self) -> Result<()> {
        let w = self.writer.lock().unwrap_or_else(|e| e.into_inner()).take();
        match w {
            Some(w) => w.finish(),
            None => Ok(()),
        }
    }
}

impl AnimationSink {
    /// Add frame `frame`'s flakes, already turned to the layer's up axis.
    fn add_turned(&self, frame: i64, flakes: &Flakes) -> Result<()> {
        let mut g = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        match g.as_mut() {
            Some(w) => w.add_frame(frame, flakes),
            None => Err(Error::invalid(
                self.sink.output.path_for(0),
                "the animated layer was already finished",
            )),
        }
    }
}

/// The files a run reads (its input frames and its model file), to refuse outputs over them.
fn input_ids(spec: &RunSpec, frames: &[FrameFile]) -> crate::atomic::Inputs {
    let mut ids = crate::atomic::Inputs::new();
    for f in frames {
        ids.add(&f.path);
    }
    if let (Method::Neural, ModelSource::File(p)) = (spec.method, &spec.neural.model) {
        ids.add(p);
    }
    ids
}

/// What a run tells its observer.
#[derive(Clone, Debug, PartialEq)]
pub enum Event<'a> {
    /// `--target-count` calibrated the amount.
    Calibrated {
        target: u64,
        amount: f32,
        candidates: usize,
    },
    /// The state was restored from a checkpoint.
    Resumed {
        after_frame: i64,
        flakes: usize,
        frames_left: usize,
    },
    /// Stepping starts: `frames` frames to compute.
    Started { frames: usize },
    /// A frame was computed (its cache may still be being written).
    Frame {
        stats: &'a FrameStats,
        done: usize,
        total: usize,
    },
}

/// Whether the run goes on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    Continue,
    /// Stop after the current frame; the run returns [`Error::Cancelled`].
    Stop,
}

/// Receives a run's events (progress bars, logs, a GUI's cancel button).
pub trait Observer: Sync {
    fn on_event(&self, event: &Event<'_>) -> Control;
}

/// An observer that ignores everything.
#[derive(Clone, Copy, Debug, Default)]
pub struct Quiet;

impl Observer for Quiet {
    fn on_event(&self, _: &Event<'_>) -> Control {
        Control::Continue
    }
}

/// Bytes of frames the `--target-count` calibration pass keeps for the run by default
/// ([`Session::set_calibration_keep`]): 4 frames of 65×130×130 with flame and fuel (31 MB each),
/// held at the start of the run while few flakes are alive, so a run's peak memory grows by at
/// most this much (BENCHMARKS.md "Run": each kept frame saves one read of the second pass).
pub const CALIBRATION_KEEP_BYTES: u64 = 128 << 20;

/// A frame the calibration pass read and kept for the run, with the fingerprint of its file taken
/// before that read.
struct Kept {
    frame: i64,
    fire: FireFrame,
    maxima: InputMaxima,
    print: Option<InputFingerprint>,
}

/// The bytes of a frame's grids.
fn frame_bytes(f: &FireFrame) -> u64 {
    let grids = 5 + u64::from(f.flame.is_some()) + u64::from(f.fuel.is_some());
    f.len() as u64 * 4 * grids
}

/// The default of [`RunSpec::read_ahead`] (`run --read-ahead`).
pub const READ_AHEAD: usize = 1;

/// The most frames `run --read-ahead` takes (each holds a frame's arrays).
pub const READ_AHEAD_MAX: usize = 8;

/// Frames the reader thread keeps of those the compute thread gave back ([`SpareFrames`]): the
/// pipeline holds three (the one read, the one stepped, and the previous one for the physics
/// birth; the generator's frames go back at the end of their step, `Emitter::needs_prev`), so
/// more than two back at once are frames it no longer needs.
const SPARE_FRAMES: usize = 2;

/// The frames the compute thread gave back to the reader thread, kept until a read fills one:
/// a read that finds none allocates its frame afresh (zeroed: a page fault and the kernel's
/// zeroing per 4 KiB of every grid), so every frame back is kept, not only the last one, up to
/// [`SPARE_FRAMES`] (the ones with the least room go). A read fills every voxel of its box, so
/// which frame it takes never shows in the values; it takes the one with the most room (the
/// fewest arrays allocated afresh when the boxes differ).
#[derive(Debug, Default)]
struct SpareFrames(Vec<FireFrame>);

impl SpareFrames {
    /// Room of `f`: the voxels its grids hold without allocating (its five grids have one length
    /// and grow together).
    fn room(f: &FireFrame) -> usize {
        f.density.capacity()
    }
    fn give(&mut self, back: impl IntoIterator<Item = FireFrame>) {
        self.0.extend(back);
        if self.0.len() > SPARE_FRAMES {
            self.0.sort_by_key(|f| std::cmp::Reverse(Self::room(f)));
            self.0.truncate(SPARE_FRAMES);
        }
    }
    fn take(&mut self) -> Option<FireFrame> {
        let i = (0..self.0.len()).max_by_key(|&i| Self::room(&self.0[i]))?;
        Some(self.0.swap_remove(i))
    }
}

/// Flake snapshots the writer thread may hold (the one it writes and the ones waiting): each is a
/// copy of every flake column, the largest memory of a run with many flakes.
const WRITE_SNAPSHOTS: usize = 1;

/// What the writer thread reports per frame: the frame, the ms its cache (and checkpoint) took,
/// and the ms since the frame loop started when they were written ([`FrameStats::done_ms`]).
type Written = (i64, f64, f64);

/// What the writer thread sent back (each written snapshot's result and its buffer), kept by the
/// compute thread: the buffers to fill next and the results to take into the frame statistics.
struct Returns {
    drx: std::sync::mpsc::Receiver<(Result<Written>, Flakes)>,
    /// Snapshots sent to the writer and not back yet.
    in_flight: usize,
    spare: Vec<Flakes>,
    results: Vec<Result<Written>>,
    /// Time spent waiting for the writer to send a buffer back.
    waited_ms: f64,
}

impl Returns {
    /// Take in what the writer has sent back so far.
    fn collect(&mut self) {
        while let Ok((r, b)) = self.drx.try_recv() {
            self.back(r, b);
        }
    }
    fn back(&mut self, r: Result<Written>, b: Flakes) {
        self.in_flight -= 1;
        self.spare.push(b);
        self.results.push(r);
    }
    /// A buffer for the next snapshot, waiting for the writer while [`WRITE_SNAPSHOTS`] are out
    /// (a new one while fewer are in use); `None` when the writer has stopped.
    fn free_buffer(&mut self) -> Option<Flakes> {
        self.collect();
        if self.in_flight >= WRITE_SNAPSHOTS {
            let t = Instant::now();
            let r = self.drx.recv();
            self.waited_ms += t.elapsed().as_secs_f64() * 1e3;
            let (r, b) = r.ok()?;
            self.back(r, b);
        }
        Some(self.spare.pop().unwrap_or_default())
    }
}

/// [`Returns`] as the step's snapshot source.
struct WriterReturns(std::sync::Mutex<Returns>);

impl WriterReturns {
    /// After the last job was sent (the writer's channel closed): the time spent waiting for
    /// the writer's buffers, and every result not yet taken in, then the writer's remaining ones
    /// as it sends them until it ends.
    fn finish(self) -> (f64, impl Iterator<Item = Result<Written>>) {
        let rt = self.0.into_inner().unwrap_or_else(|p| p.into_inner());
        let rest = rt
            .results
            .into_iter()
            .chain(rt.drx.into_iter().map(|(r, _)| r));
        (rt.waited_ms, rest)
    }
}

impl crate::ember::SnapshotSource for WriterReturns {
    fn buffer(&self) -> Option<Flakes> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .free_buffer()
    }
}

/// Per-frame input statistics (for choosing --temperature-scale / velocity units).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct InputStats {
    pub frame: i64,
    pub max_temperature: f32,
    pub max_density: f32,
    /// Largest |velocity| in voxels per frame.
    pub max_speed_voxels_per_frame: f32,
}

impl InputStats {
    /// The statistics of frame `f` as it is (one read of its grids).
    pub fn of(f: &FireFrame, dt: f32) -> Self {
        Self::from_maxima(f.frame, &InputMaxima::of(f), dt, f.voxel_size())
    }

    /// The statistics of a frame of `voxel_size` from the maxima its read measured
    /// ([`FrameSource::read_measured`]): the speed `√(max |v|²) · dt / voxel_size`.
    pub fn from_maxima(frame: i64, m: &InputMaxima, dt: f32, voxel_size: f64) -> Self {
        InputStats {
            frame,
            max_temperature: m.temperature,
            max_density: m.density,
            max_speed_voxels_per_frame: m.speed_squared.sqrt() * dt / voxel_size as f32,
        }
    }
}

/// The result of `--target-count`: the amount TH that gives the target, and how many classified
/// births there were to choose from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Calibration {
    pub target: u64,
    pub amount: f32,
    pub candidates: usize,
    /// The births the amount keeps: `min(target, candidates)`.
    pub births: u64,
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct RunReport {
    pub method: Method,
    /// The calibrated amount, when the run had a target count.
    pub calibration: Option<Calibration>,
    /// The checkpoint frame the run resumed after.
    pub resumed_after: Option<i64>,
    /// One entry per frame computed by this run.
    pub stats: Vec<FrameStats>,
    pub inputs: Vec<InputStats>,
    pub wall_ms: f64,
    /// Time the compute thread waited for the reader.
    pub wait_read_ms: f64,
    /// Where the pipeline's threads waited for each other (the overlap of read, compute, write).
    pub waits: PipelineWaits,
}

/// Where the run's three stages waited for each other, in ms summed over the run (`--stats`
/// `"pipeline"`): the compute thread for the reader (the next frame not read yet) and for the
/// writer (the flake snapshot buffer not back yet), the reader for the compute thread (a read
/// frame held until it is taken) and the writer for the compute thread (no snapshot to write).
/// A stage that never waits is the one the run's wall time follows. `read_ahead` is the run's
/// [`RunSpec::read_ahead`], beside the waits it shapes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PipelineWaits {
    pub compute_waited_for_read_ms: f64,
    pub compute_waited_for_write_ms: f64,
    pub read_waited_for_compute_ms: f64,
    pub write_waited_for_compute_ms: f64,
    pub read_ahead: usize,
    /// What the writer thread was given of each frame.
    pub writer_input: WriterInput,
}

/// What a run's writer thread is given of each frame ([`PipelineWaits::writer_input`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WriterInput {
    /// No output and no checkpoint: the writer only reports the frames (no copy is made).
    #[default]
    Nothing,
    /// A copy of the frame's flakes (made by the step's compaction): every output format but
    /// `.vdb` (with `--checkpoint`, the writer saves the checkpoint from it too).
    Snapshot,
    /// The frame's cache built on the compute thread ([`FrameSink::prepare`]: the points grid
    /// of a `.vdb` output), and with `--checkpoint` the checkpoint written there into its
    /// temporary file (the writer commits it after the cache): the flakes are held once.
    Prepared,
}

impl RunReport {
    /// The paper's Table 1 for this run plus a one-line wall-time summary.
    pub fn summary(&self) -> String {
        let mut s = pipeline::summary_table(self.method.name(), &self.stats);
        s.push_str(&format!(
            "wall {:.1} ms for {} frames ({:.2} ms/frame; main thread waited {:.1} ms for reads, {:.1} ms for writes; the reader waited {:.1} ms, the writer {:.1} ms)\n",
            self.wall_ms,
            self.stats.len(),
            self.wall_ms / self.stats.len().max(1) as f64,
            self.wait_read_ms,
            self.waits.compute_waited_for_write_ms,
            self.waits.read_waited_for_compute_ms,
            self.waits.write_waited_for_compute_ms
        ));
        s
    }
}

/// A checked run, ready to go.
pub struct Session {
    spec: RunSpec,
    /// Every frame of the run (all chunks).
    job: Vec<FrameFile>,
    /// The frames this session covers (its chunk; all of `job` without one).
    frames: Vec<FrameFile>,
    source: Box<dyn FrameSource>,
    sink: Option<Box<dyn FrameSink>>,
    model: Option<Arc<Model>>,
    grids: EmberGrids,
    /// The model file's content hash (hex FNV-1a 64).
    model_hash: Option<String>,
    /// Bytes of calibration frames kept for the run ([`Session::set_calibration_keep`]).
    calibration_keep: u64,
    /// The source measurement left to the run ([`Session::new_deferring`]).
    deferred: Option<crate::source::Deferred>,
    /// What the run will do but may not be what was meant ([`Session::warnings`]).
    warnings: Vec<String>,
    /// With strict: the model's step against the run's, refused when the run starts.
    strict_step: Option<(Subject, String)>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("spec", &self.spec)
            .field("frames", &self.frames.len())
            .finish()
    }
}

impl Session {
    /// Check `spec`, resolve its input frames on disk, check the output pattern and load the model.
    /// Nothing is read or written yet.
    pub fn new(spec: RunSpec) -> Result<Session> {
        Session::open(spec, false)
    }

    /// [`Session::new`] that leaves the source measurement to the run when the units do not
    /// depend on it ([`crate::source::resolve_spec_deferring`]): the run samples the measured
    /// frames as it reads them (each file read once), and [`Session::run`] completes the
    /// detection (`spec().input.detection`, its warnings, `--stats`) at the end, with the values
    /// measuring first gives.
    pub fn new_deferring(spec: RunSpec) -> Result<Session> {
        Session::open(spec, true)
    }

    fn open(mut spec: RunSpec, defer: bool) -> Result<Session> {
        spec.input.fps = spec.params.fps;
        spec.validate()?;
        let frames = spec.input.resolve()?;
        let deferred = if defer {
            crate::source::resolve_spec_deferring(&mut spec, &frames)?
        } else {
            crate::source::resolve_spec(&mut spec, &frames)?;
            None
        };
        let sink: Option<Box<dyn FrameSink>> = match &spec.output {
            Some(o) => {
                let output = Sequence::parse(&o.pattern)
                    .map_err(|e| Error::param("output", e.to_string()))?;
                // the cache format, before anything is read; an unknown one named by the
                // pattern given (its frame-0 name is no file of the run)
                cache::format_for(&output.path_for(0)).map_err(|e| {
                    let named = cache::format_for(std::path::Path::new(&o.pattern)).err();
                    Error::param("output", named.unwrap_or(e).to_string())
                })?;
                let animated = output.is_single()
                    && cache::format_for(&output.path_for(0))? == cache::Format::Usda;
                if animated && spec.resume {
                    return Err(Error::param(
                        "output",
                        format!(
                            "{} is one animated layer; resuming needs per-frame caches (put a frame token in the name, e.g. flakes.$F4.usda)",
                            o.pattern
                        ),
                    ));
                }
                if output.is_single() && frames.len() > 1 && !animated {
                    return Err(Error::param(
                        "output",
                        format!(
                            "{} has no frame token ($F4, ####, %04d) but the run writes {} frames",
                            o.pattern,
                            frames.len()
                        ),
                    ));
                }
                // an output must never replace an input (the same path, a hard link, a symlink)
                let inputs = input_ids(&spec, &frames);
                for f in &frames {
                    crate::atomic::refuse_overwrite(&inputs, "output", &output.path_for(f.frame))?;
                }
                let input_up = spec
                    .input
                    .detection
                    .as_ref()
                    .map_or(UpAxis::Y, |d| d.up_axis);
                let sink = CacheSink {
                    output,
                    fps: spec.params.fps as f64,
                    ply_ascii: o.ply_ascii,
                    with_cd: o.with_cd,
                    input_up,
                    up_axis: o.up_axis.unwrap_or(input_up),
                };
                if animated {
                    Some(Box::new(AnimationSink::new(sink)?))
                } else {
                    Some(Box::new(sink))
                }
            }
            None => None,
        };
        let inputs = input_ids(&spec, &frames);
        if let Some(p) = &spec.stats {
            crate::atomic::refuse_overwrite(&inputs, "stats", p)?;
        }
        if let Some(d) = &spec.checkpoint {
            crate::atomic::refuse_overwrite(&inputs, "checkpoint", &crate::checkpoint::path_in(d))?;
        }
        let source: Box<dyn FrameSource> = Box::new(spec.input.clone());
        let mut s = Session::with_io(spec, frames, source, sink)?;
        s.deferred = deferred;
        Ok(s)
    }

    /// A session over any frame source and sink (frames from memory, flakes to a test's vector).
    pub fn with_io(
        spec: RunSpec,
        frames: Vec<FrameFile>,
        source: Box<dyn FrameSource>,
        sink: Option<Box<dyn FrameSink>>,
    ) -> Result<Session> {
        spec.validate()?;
        let mut spec = spec;
        let up = crate::math::norm(spec.motion.up);
        spec.motion.up = spec.motion.up.map(|x| x / up);
        let job = frames;
        let frames = match spec.chunk {
            None => job.clone(),
            Some(c) => {
                if c.count as usize > job.len() {
                    return Err(Error::param(
                        "chunk",
                        format!(
                            "{}/{}: more chunks than the run's {} frame(s)",
                            c.index,
                            c.count,
                            job.len()
                        ),
                    ));
                }
                let r = c.range(job.len());
                if r.start > 0 && !spec.resume {
                    return Err(Error::param(
                        "chunk",
                        format!(
                            "{}/{} starts at frame {} and continues from the checkpoint of frame {}: it needs --resume",
                            c.index, c.count, job[r.start].frame, job[r.start - 1].frame
                        ),
                    ));
                }
                job[r].to_vec()
            }
        };
        let (model, model_hash) = match spec.method {
            Method::Neural => {
                let (m, h) = spec.neural.model.load_hashed()?;
                (Some(Arc::new(m)), Some(h))
            }
            Method::Physics => (None, None),
        };
        // static collision / mask grids are read (and checked) here, before any frame
        let grids = EmberGrids::open(&spec.ember, spec.input.max_voxels)?;
        let mut s = Session {
            spec,
            job,
            frames,
            source,
            sink,
            model,
            grids,
            model_hash,
            calibration_keep: CALIBRATION_KEEP_BYTES,
            deferred: None,
            warnings: Vec::new(),
            strict_step: None,
        };
        // the modifier's training step against this run's (a model trained at another frame
        // rate, time scale or substep count moves the flakes plausibly but wrong): a warning,
        // and with strict a refusal when the run starts (calibrating only counts births, which
        // do not depend on the step)
        if let Some(m) = &s.model {
            let p = s.params();
            let (name, subject) = match &s.spec.neural.model {
                ModelSource::File(f) => (f.display().to_string(), Subject::File(f.clone())),
                ModelSource::Embedded => (
                    "the embedded default model".to_string(),
                    Subject::named("the embedded default model"),
                ),
            };
            if let Some(w) = crate::neural::step_mismatch(m, p.fps, p.time_scale, p.substeps) {
                let subs = |n: Option<u32>| n.map_or(String::new(), |n| format!(" --substeps {n}"));
                let advice = format!(
                    "give --fps and --time-scale with fps / time scale = {}{}, or train a model at this step (train --fps {}{})",
                    w.trained_fps,
                    w.trained_substeps
                        .map_or(String::new(), |n| format!(" and --substeps {n}")),
                    w.run_fps,
                    subs(w.trained_substeps.map(|_| p.substeps)),
                );
                if s.spec.input.source.as_ref().is_some_and(|r| r.strict) {
                    s.strict_step = Some((
                        subject,
                        format!(
                            "the run's step contradicts the model's (strict): it was {}; {advice}",
                            w.what
                        ),
                    ));
                }
                s.warnings.push(format!("{name} was {}; {advice}", w.what));
            }
        }
        Ok(s)
    }

    /// What the run will do but may not be what the user meant, known before it starts (a
    /// modifier trained at another step); the binary prints them, `--stats` records them. The
    /// source detection's own warnings are in `spec().input.detection`.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    pub fn spec(&self) -> &RunSpec {
        &self.spec
    }

    /// The input frames this run covers (its chunk).
    pub fn frames(&self) -> &[FrameFile] {
        &self.frames
    }

    /// Every input frame of the run (all chunks).
    pub fn job_frames(&self) -> &[FrameFile] {
        &self.job
    }

    /// The run key of this session (every setting that shapes the result).
    fn run_key(&self, params: &Params, amount: f32) -> serde_json::Value {
        self.spec.key(
            params,
            amount,
            self.model_hash.as_deref(),
            self.spec
                .chunk
                .map(|_| self.job.iter().map(|f| f.frame).collect()),
        )
    }

    /// The run's parameters with the model's substep count and fitted death rules applied (for
    /// every one the user did not set).
    pub fn params(&self) -> Params {
        let mut p = self.spec.params;
        // the ember terms use the run's motion coefficients (up normalised by `with_io`)
        p.motion = self.spec.motion;
        let Some(m) = &self.model else {
            return p;
        };
        if !self.spec.substeps_explicit {
            if let Some(s) = model_substeps(m) {
                p.substeps = s;
            }
        }
        let d = model_deaths(m);
        let x = self.spec.deaths_explicit;
        let pick = |explicit: bool, fitted: Option<f32>, v: &mut f32| {
            if let (false, Some(f)) = (explicit, fitted) {
                *v = f;
            }
        };
        pick(x.max_age, d.max_age, &mut p.spawn.max_age);
        pick(x.life_spread, d.life_spread, &mut p.spawn.life_spread);
        pick(x.min_speed, d.min_speed, &mut p.min_speed);
        if p.domain.is_none() {
            pick(x.domain_padding, d.domain_padding, &mut p.domain_padding);
        }
        p
    }

    fn neural_birth(&self, model: Arc<Model>, amount: f32) -> Result<NeuralBirth> {
        let n = &self.spec.neural;
        // a value that came from the model is the model's fault: the error names the model file
        // and its metadata, not a flag the user never gave
        let model_subject = || match &n.model {
            ModelSource::File(p) => Subject::File(p.clone()),
            ModelSource::Embedded => Subject::named("the embedded default model"),
        };
        let from_model = model.meta.birth_threshold;
        if n.threshold.is_none() && !crate::limits::OPEN_UNIT.contains(from_model as f64) {
            return Err(Error::invalid(
                model_subject(),
                format!("birth_threshold metadata {from_model} is not in (0, 1)"),
            ));
        }
        let model_prior = if n.mode == BirthMode::Prior && n.prior.is_none() {
            match crate::neural::model_prior(&model) {
                Ok(Some(p)) => Some(p),
                Ok(None) => {
                    return Err(Error::invalid(
                        model_subject(),
                        "has no birth_prior metadata, which the prior birth mode needs",
                    ))
                }
                Err(m) => return Err(Error::invalid(model_subject(), m)),
            }
        } else {
            None
        };
        let mut b = NeuralBirth::new(model);
        b.isa = n.isa()?;
        b.mode = n.mode;
        if let Some(t) = n.threshold {
            b.threshold = t;
        }
        if let Some(p) = n.prior.or(model_prior) {
            b.prior = p;
        }
        b.amount = amount;
        b.frame = self.net_frame()?;
        b.validate()?;
        Ok(b)
    }

    /// The input's axes in the networks' Y-up frame: from the up direction (the source's up axis,
    /// or `--up`), so a Z-up input's buoyancy is learnt buoyancy along +Z.
    fn net_frame(&self) -> Result<NetFrame> {
        NetFrame::for_up(self.spec.motion.up).ok_or_else(|| {
            Error::param(
                "up",
                "the neural method needs an up direction along an axis (±x, ±y or ±z): its networks are turned by quarter turns",
            )
        })
    }

    /// The amount giving `spec.neural.target_count` births over the frames: one generator-only
    /// pass; the N-th smallest `Stream::Amount` number of the classified births is the exact TH.
    pub fn calibrate(&self) -> Result<Option<Calibration>> {
        Ok(self.calibrate_keeping(0)?.0)
    }

    /// [`Session::calibrate`], keeping the frames it read that this session's run reads first,
    /// within [`Session::set_calibration_keep`]'s byte budget, so the run does not read them again.
    ///
    /// The candidates do not depend on the order the frames are read in (TH is the N-th smallest
    /// ratio of all of them), so the pass reads the job's frames outside this session first and
    /// then this session's frames last to first, keeping the most recent reads: what is kept at
    /// the end is the run's first frames, in frame order.
    fn calibrate_keeping(&self, budget: u64) -> Result<(Option<Calibration>, Vec<Kept>)> {
        let (Some(target), Some(model)) = (self.spec.neural.target_count, &self.model) else {
            return Ok((None, Vec::new()));
        };
        let params = self.params();
        let b = self.neural_birth(model.clone(), self.spec.neural.amount)?;
        let mut rs = Vec::new();
        let mine = |f: &FrameFile| self.frames.iter().any(|g| g.frame == f.frame);
        let order: Vec<(&FrameFile, bool)> = self
            .job
            .iter()
            .filter(|f| !mine(f))
            .map(|f| (f, false))
            .chain(self.frames.iter().rev().map(|f| (f, true)))
            .collect();
        // newest read last; the oldest are dropped first when over budget
        let mut kept: std::collections::VecDeque<Kept> = std::collections::VecDeque::new();
        let mut kept_bytes = 0u64;
        // over every frame of the run, so each chunk finds the same amount
        for (f, keep) in order {
            let print = if keep && budget > 0 {
                self.source.fingerprint(f)
            } else {
                None
            };
            let (fire, maxima) = self.source.read_measured(f, None, None)?;
            let grids = self.grids.frame(f.frame, false)?;
            let ctx = EmitContext {
                frame: f.frame,
                seed: params.seed,
                dt: params.dt(),
                cur: &fire,
                prev: None,
                spawn: &params.spawn,
                amount: self.spec.frame_amount(f.frame),
                mask: grids.mask.as_deref(),
            };
            b.amount_candidates(&ctx, &mut rs);
            drop(grids);
            let bytes = frame_bytes(&fire);
            if keep && bytes <= budget {
                kept_bytes += bytes;
                kept.push_back(Kept {
                    frame: f.frame,
                    fire,
                    maxima,
                    print,
                });
                while kept_bytes > budget {
                    let k = kept
                        .pop_front()
                        .expect("over budget means something is kept");
                    kept_bytes -= frame_bytes(&k.fire);
                }
            }
        }
        let (amount, candidates) = calibrate_amount(&mut rs, target);
        let mut kept: Vec<Kept> = kept.into();
        kept.reverse();
        Ok((
            Some(Calibration {
                target,
                amount,
                candidates,
                births: target.min(candidates as u64),
            }),
            kept,
        ))
    }

    /// Keep up to `bytes` of the frames the `--target-count` calibration pass reads for the run
    /// that follows it (default [`CALIBRATION_KEEP_BYTES`]; 0 reads every frame twice).
    pub fn set_calibration_keep(&mut self, bytes: u64) {
        self.calibration_keep = bytes;
    }

    /// Run every frame (see the module documentation).
    pub fn run(&mut self, obs: &dyn Observer) -> Result<RunReport> {
        if let Some((subject, msg)) = &self.strict_step {
            return Err(Error::invalid(subject.clone(), msg.clone()));
        }
        let wall = Instant::now();
        let (calibration, mut kept) = self.calibrate_keeping(self.calibration_keep)?;
        if let Some(c) = &calibration {
            obs.on_event(&Event::Calibrated {
                target: c.target,
                amount: c.amount,
                candidates: c.candidates,
            });
        }
        // with keys the per-frame factor is the keyed amount and TH is a scale on it (1 uncalibrated)
        let base = if self.spec.ember.amount.is_some() {
            1.0
        } else {
            self.spec.neural.amount
        };
        let amount = calibration.map_or(base, |c| c.amount);
        let params = self.params();
        let (emitter, advector): (Box<dyn Emitter>, Box<dyn Advector>) = match &self.model {
            None => (
                Box::new(self.spec.birth),
                Box::new(PhysicsAdvector::new(self.spec.motion)),
            ),
            Some(model) => {
                let b = self.neural_birth(model.clone(), amount)?;
                let mut a = NeuralAdvector::new(model.clone());
                a.isa = self.spec.neural.isa()?;
                a.frame = self.net_frame()?;
                a.heat_rate = self.spec.motion.heat_rate;
                a.cool_rate = self.spec.motion.cool_rate;
                // with --ash-motion physics, ash moves by the physics integrator with the run's
                // motion coefficients
                a.motion = self.spec.motion;
                a.ash_motion = self.spec.neural.ash_motion;
                (Box::new(b), Box::new(a))
            }
        };
        let key = self.run_key(&params, amount);
        let mut state = State::new();
        let mut todo: Vec<FrameFile> = self.frames.clone();
        let mut resumed_after = None;
        let mut inputs_read: Vec<InputFingerprint> = Vec::new();
        if self.spec.resume {
            if let Some(c) = self.resume_point(&key)? {
                todo.retain(|f| f.frame > c.frame);
                // the previous fire frame (birth energy, transform check), re-read from the input
                if let Some(prev) = self.input_file(c.frame)? {
                    state.prev = Some(match kept.iter().position(|k| k.frame == c.frame) {
                        Some(i) => kept.remove(i).fire,
                        None => self.source.read(&prev)?,
                    });
                }
                state.flakes = c.flakes;
                state.next_id = c.next_id;
                state.frame = Some(c.frame);
                inputs_read = c.inputs;
                resumed_after = Some(c.frame);
                obs.on_event(&Event::Resumed {
                    after_frame: c.frame,
                    flakes: state.flakes.len(),
                    frames_left: todo.len(),
                });
            }
        }
        // the kept calibration frames this run still reads, in its order
        kept.retain(|k| todo.iter().any(|f| f.frame == k.frame));
        obs.on_event(&Event::Started { frames: todo.len() });
        let mut inputs = Vec::new();
        let mut waits = PipelineWaits {
            read_ahead: self.spec.read_ahead,
            ..PipelineWaits::default()
        };
        // the deferred source measurement samples the frames it wants on the reader thread
        let mut deferred = self.deferred.take();
        let result = self.step_all(
            deferred.as_mut(),
            &params,
            &mut state,
            &todo,
            &*emitter,
            &*advector,
            &key,
            inputs_read,
            obs,
            &mut inputs,
            &mut waits,
            kept,
        );
        let report = RunReport {
            method: self.spec.method,
            calibration,
            resumed_after,
            stats: std::mem::take(&mut state.stats),
            inputs,
            wall_ms: wall.elapsed().as_secs_f64() * 1e3,
            wait_read_ms: waits.compute_waited_for_read_ms,
            waits,
        };
        let result = result.and_then(|_| match &self.sink {
            Some(k) => k.finish(),
            None => Ok(()),
        });
        // the deferred source measurement: the frames the run did not read, then the detection;
        // after a failed run too, so that its stats hold the measured values as when measuring
        // first (the run's own error stays the one reported)
        let result = match deferred {
            Some(d) => {
                let finished = d.finish();
                let finished = finished.map(|d| self.spec.input.detection = Some(d));
                result.and(finished)
            }
            None => result,
        };
        if let Some(p) = &self.spec.stats {
            self.write_stats(p, &report, &params, amount)?;
        }
        result?;
        Ok(report)
    }

    /// The files of `frames` in this run's input (the run's own list first, then the sequence
    /// with the missing-frame policy); frames without a file are left out.
    fn input_files(&self, frames: &[i64]) -> Result<Vec<FrameFile>> {
        let (known, other): (Vec<i64>, Vec<i64>) = frames
            .iter()
            .partition(|f| self.job.iter().any(|j| j.frame == **f));
        let mut out: Vec<FrameFile> = self
            .job
            .iter()
            .filter(|j| known.contains(&j.frame))
            .cloned()
            .collect();
        if !other.is_empty() {
            let seq = self.spec.input.sequence()?;
            let missing = match self.spec.input.missing {
                crate::sequence::Missing::Error => crate::sequence::Missing::Skip,
                m => m,
            };
            out.extend(
                seq.resolve(Some(&other), missing)?
                    .into_iter()
                    .filter(|s| s.path.exists())
                    .map(|s| FrameFile {
                        frame: s.frame,
                        path: s.path,
                    }),
            );
        }
        out.sort_by_key(|f| f.frame);
        Ok(out)
    }

    /// The file of one frame of this run's input, if there is one.
    fn input_file(&self, frame: i64) -> Result<Option<FrameFile>> {
        Ok(self.input_files(&[frame])?.into_iter().next())
    }

    /// The checkpoint to continue from, checked: written with the same settings (else the error
    /// names the first setting that differs), from the same input files, at the frame right before
    /// this run's first frame — or at one of this run's frames (a retry continues after the last
    /// frame written). `None`: no checkpoint and `start_if_no_checkpoint` (start from the first
    /// frame).
    fn resume_point(&self, key: &serde_json::Value) -> Result<Option<Checkpoint>> {
        let dir = self.spec.checkpoint.as_deref().expect("validated");
        let d = dir.display();
        let first = self.frames[0].frame;
        let last = self.frames[self.frames.len() - 1].frame;
        let pos = self.job.iter().position(|f| f.frame == first).unwrap_or(0);
        // the frame whose state this run starts from, when the whole frame list is known
        let need = (pos > 0).then(|| self.job[pos - 1].frame);
        let Some(c) = Checkpoint::load(dir)? else {
            if self.spec.start_if_no_checkpoint && need.is_none() {
                return Ok(None);
            }
            let why = match (need, self.spec.chunk) {
                (Some(p), Some(ch)) => format!(
                    "chunk {}/{} continues from the state after frame {p}, which the chunks before it write: run them first with the same --checkpoint",
                    ch.index, ch.count
                ),
                _ => "--resume continues a run from its checkpoint; start without --resume (or with --resume-or-start)".into(),
            };
            return Err(Error::param(
                "resume",
                format!("no checkpoint for frame {first} in {d} ({why})"),
            ));
        };
        // the checkpoint's key went through JSON text, and serde_json's default float parser may
        // land one ulp off: compare with this run's key after the same trip (an f32 amount of
        // 0.018397987 read back as …85495 against …85498 is the same setting)
        let key: serde_json::Value =
            serde_json::from_str(&key.to_string()).expect("the run key is JSON");
        // the ember inputs are recorded only when given: compare them field by field (so the
        // difference names the collision, mask or amount keys rather than the whole group)
        let (mut was_key, mut key) = (c.key.clone(), key);
        for k in [&mut was_key, &mut key] {
            if let Some(m) = k.as_object_mut() {
                m.entry("ember")
                    .or_insert_with(|| serde_json::json!(EmberInputs::default()));
            }
        }
        if let Some((path, was, now)) = key_difference(&was_key, &key) {
            // `params.ember` is recorded only when not the paper's (every term off)
            let name = |v: String| match (path.as_str(), v.as_str()) {
                ("params.ember", "(not recorded)") => {
                    "(not recorded: the paper's, every ember term off)".to_string()
                }
                ("ash_motion", "(not recorded)") => {
                    "(not recorded: network, the default)".to_string()
                }
                _ => v,
            };
            let (was, now) = (name(was), name(now));
            return Err(Error::param(
                key_field(&path),
                format!(
                    "the checkpoint in {d} was written with {path} = {was}, this run has {now}; resume with the same setting or start again without --resume"
                ),
            ));
        }
        let inside = self.frames.iter().any(|f| f.frame == c.frame);
        if !inside && Some(c.frame) != need {
            if c.frame > last {
                return Err(Error::invalid(
                    dir,
                    format!(
                        "the checkpoint is at frame {}, past this run's last frame {last} (did a later chunk already run?)",
                        c.frame
                    ),
                ));
            }
            let gap: Vec<i64> = match need {
                Some(_) => self
                    .job
                    .iter()
                    .map(|f| f.frame)
                    .filter(|&f| f > c.frame && f < first)
                    .collect(),
                None => {
                    // no frame list beyond this run: the run's own step (else the checkpoint's)
                    let step = match (&self.frames[..], &c.inputs[..]) {
                        ([a, b, ..], _) => b.frame - a.frame,
                        (_, [.., a, b]) => b.frame - a.frame,
                        _ => 1,
                    }
                    .max(1);
                    // an input frame on disk between the checkpoint and this run was skipped;
                    // with none there, nothing was — asked only where the chunks already ran a
                    // sparse list (the checkpoint's own inputs more than one frame apart: a
                    // sparse sequence 1, 8, 16 chunked as `1,8` and `16`, where the step alone
                    // would have asked for frame 15) or where gaps are skipped anyway (`--missing
                    // skip`); a dense run continuing past frames absent on disk (not written
                    // yet?) is refused by its step, and so is a single file (every frame is it)
                    let sparse = matches!(&c.inputs[..], [.., a, b] if b.frame - a.frame > 1)
                        || self.spec.input.missing == crate::sequence::Missing::Skip;
                    let skipped_on_disk = || -> Option<Vec<i64>> {
                        let seq = self.spec.input.sequence().ok().filter(|q| !q.is_single())?;
                        let on_disk = seq.discover().ok()?;
                        Some(
                            on_disk
                                .into_iter()
                                .filter(|&f| f > c.frame && f < first)
                                .collect(),
                        )
                    };
                    if c.frame + step == first {
                        Vec::new()
                    } else if let Some(g) = sparse.then(skipped_on_disk).flatten() {
                        g
                    } else {
                        let mut g = Vec::new();
                        let mut f = c.frame + step;
                        while f < first && g.len() < 1_000_000 {
                            g.push(f);
                            f += step;
                        }
                        g
                    }
                }
            };
            if c.frame < first && !gap.is_empty() {
                return Err(Error::invalid(
                    dir,
                    format!(
                        "the checkpoint is at frame {} but this run starts at frame {first}: frame(s) {}..={} were never run (chunks must be contiguous)",
                        c.frame,
                        gap[0],
                        gap[gap.len() - 1]
                    ),
                ));
            }
            if c.frame >= first || need.is_some() {
                return Err(Error::invalid(
                    dir,
                    format!(
                        "the checkpoint is at frame {}, which is not a frame of this run (frames {first}..={last})",
                        c.frame
                    ),
                ));
            }
        }
        // the inputs read so far are the same files, unchanged
        let frames: Vec<i64> = c.inputs.iter().map(|i| i.frame).collect();
        let now = self.input_files(&frames)?;
        for rec in &c.inputs {
            let cur = now
                .iter()
                .find(|f| f.frame == rec.frame)
                .and_then(|f| self.source.fingerprint(f));
            match cur {
                Some(n) if n.size == rec.size && n.mtime_ns == rec.mtime_ns => {}
                Some(n) => {
                    return Err(Error::invalid(
                        &n.path,
                        format!(
                            "input frame {} is not the file the checkpoint in {d} was written from ({} bytes modified at {} ns then, {} bytes modified at {} ns now): resume with the same input, or start again without --resume",
                            rec.frame, rec.size, rec.mtime_ns, n.size, n.mtime_ns
                        ),
                    ))
                }
                None => {
                    return Err(Error::invalid(
                        crate::error::Subject::named(format!(
                            "input {}",
                            self.spec.input.pattern
                        )),
                        format!(
                            "has no frame {} but the checkpoint in {d} was written from it ({})",
                            rec.frame,
                            rec.path.display()
                        ),
                    ))
                }
            }
        }
        Ok(Some(c))
    }

    #[allow(clippy::too_many_arguments)]
    fn step_all(
        &self,
        deferred: Option<&mut crate::source::Deferred>,
        params: &Params,
        state: &mut State,
        todo: &[FrameFile],
        emitter: &dyn Emitter,
        advector: &dyn Advector,
        key: &serde_json::Value,
        mut inputs_read: Vec<InputFingerprint>,
        obs: &dyn Observer,
        inputs: &mut Vec<InputStats>,
        waits: &mut PipelineWaits,
        kept: Vec<Kept>,
    ) -> Result<()> {
        // the frames' `done_ms` count from here
        let t0 = Instant::now();
        struct WriteJob {
            frame: i64,
            /// The frame's flakes, or an empty buffer when `prepared` holds the frame's cache.
            flakes: Flakes,
            prepared: Option<cache::Prepared>,
            /// With `prepared`, the frame's checkpoint written under its temporary name from the
            /// live flakes, committed once the cache is written.
            checkpoint: Option<crate::atomic::Staged>,
            /// The ms the compute thread spent preparing them (counted as the frame's write).
            prepare_ms: f64,
            next_id: u32,
            voxel_size: f64,
            inputs: Vec<InputFingerprint>,
        }
        let source = &*self.source;
        let grids = &self.grids;
        let sink = self.sink.as_deref();
        let ckdir = self.spec.checkpoint.as_deref();
        // the sink's format encodes from a structure built from the flakes (VDB points' grid):
        // built on the compute thread after the step and handed to the writer, so no snapshot
        // of the flakes is kept; the checkpoint, if any, is then written on the compute thread
        // too (into its temporary file) and committed by the writer after the cache
        let prepared_writes = sink.is_some_and(|k| k.prepares());
        let writer_input = if prepared_writes {
            WriterInput::Prepared
        } else if sink.is_some() || ckdir.is_some() {
            WriterInput::Snapshot
        } else {
            WriterInput::Nothing
        };
        waits.writer_input = writer_input;
        std::thread::scope(|s| {
            // reader: frame N+1 (fire, collision and mask grids) is read while N is computed;
            // a channel of read_ahead frames (0: a rendezvous, the reader holds frame N+1 until
            // the compute thread takes it, then starts the next; 1, the default: it may have
            // N+2 read too, so a slow read or a frame's serial moments leave no core idle)
            // the frame, its input maxima (measured on this thread: the compute thread does
            // not walk the frame for them), its grids, the read's ms and its fingerprint
            type Read = (
                FireFrame,
                InputMaxima,
                FrameGrids,
                f64,
                Option<InputFingerprint>,
            );
            let (rtx, rrx) = std::sync::mpsc::sync_channel::<Result<Read>>(self.spec.read_ahead);
            // frames the compute thread is done with go back to the reader, which fills the next
            // frames into their arrays (no allocation, page faults or zeroing per frame)
            let (ftx, frx) = std::sync::mpsc::channel::<FireFrame>();
            // each thread returns how long it waited for the compute thread
            // named threads (ps -L, top -H, perf --sort comm): ff-reader, ff-writer; the isolated
            // reader process is ff-isolated (cpp/isolated.cpp)
            // (a thread the system refuses is an error naming it, not a panic: crate::base::thread)
            let reader = crate::base::thread::spawn_scoped(s, "ff-reader", move || {
                let mut deferred = deferred;
                let mut waited = 0.0f64;
                let mut hand_over = |r: Result<Read>| {
                    let t = Instant::now();
                    let sent = rtx.send(r).is_ok();
                    waited += t.elapsed().as_secs_f64() * 1e3;
                    sent
                };
                let mut kept = std::collections::VecDeque::from(kept);
                let mut spares = SpareFrames::default();
                // the flame and fuel arrays of the last sampled read, for the next one
                let mut raw: (Option<Vec<f32>>, Option<Vec<f32>>) = Default::default();
                for (i, f) in todo.iter().enumerate() {
                    let t = Instant::now();
                    // a frame the calibration pass kept (its fingerprint from before that read)
                    let k = match kept.front() {
                        Some(k) if k.frame == f.frame => kept.pop_front(),
                        _ => None,
                    };
                    if let Some(k) = k {
                        let r = grids.frame(f.frame, true).map(|g| {
                            let ms = t.elapsed().as_secs_f64() * 1e3;
                            (k.fire, k.maxima, g, ms, k.print)
                        });
                        let stop = r.is_err();
                        if !hand_over(r) || stop {
                            break;
                        }
                        continue;
                    }
                    // the fingerprint is taken before the read: a file changed while it is read
                    // does not match it afterwards
                    let print = source.fingerprint(f);
                    spares.give(frx.try_iter());
                    let mut reuse = spares.take();
                    // a frame the deferred source measurement reads: sampled on the way (only
                    // this thread touches the measurement until the run is over); its flame and
                    // fuel grids (the measurement's, not the run's) are read into the arrays of
                    // the last sampled read, which the sample takes back for the next one
                    let read = match deferred.as_mut() {
                        Some(d) if d.wants(f) => {
                            let lent = match reuse.as_mut() {
                                Some(r) if r.flame.is_none() && r.fuel.is_none() => {
                                    (r.flame, r.fuel) = std::mem::take(&mut raw);
                                    r.flame.is_some() || r.fuel.is_some()
                                }
                                _ => false,
                            };
                            let kept = &mut raw;
                            let mut sample = |fire: &mut FireFrame| {
                                d.sample(f, fire);
                                *kept = (fire.flame.take(), fire.fuel.take());
                            };
                            let read = source.read_measured(f, reuse, Some(&mut sample));
                            // a source that did not sample: the arrays lent come back here, not
                            // with the frame to the compute thread
                            read.map(|(mut fire, m)| {
                                if lent && matches!(raw, (None, None)) {
                                    raw = (fire.flame.take(), fire.fuel.take());
                                }
                                (fire, m)
                            })
                        }
                        _ => source.read_measured(f, reuse, None),
                    };
                    if !deferred
                        .as_ref()
                        .is_some_and(|d| todo[i + 1..].iter().any(|g| d.wants(g)))
                    {
                        // no sampled read to come: the arrays go
                        raw = Default::default();
                    }
                    let r = read.and_then(|(fire, maxima)| {
                        let g = grids.frame(f.frame, true)?;
                        Ok((fire, maxima, g, t.elapsed().as_secs_f64() * 1e3, print))
                    });
                    let stop = r.is_err();
                    if !hand_over(r) || stop {
                        break;
                    }
                    // the measurement's fit once its last frame is sampled, while the compute
                    // thread works on that frame (not serially after the run)
                    if let Some(d) = deferred.as_mut() {
                        d.measure_when_sampled();
                    }
                }
                waited
            })?;
            // writer: caches (then the checkpoint) on their own thread, from a snapshot of the
            // flakes; it hands the snapshot's buffers back, and at most WRITE_SNAPSHOTS are in
            // flight (the compute thread waits for the writer rather than allocating another)
            let (wtx, wrx) = std::sync::mpsc::channel::<WriteJob>();
            let (dtx, drx) = std::sync::mpsc::channel::<(Result<Written>, Flakes)>();
            let writer = crate::base::thread::spawn_scoped(s, "ff-writer", move || {
                let mut waited = 0.0f64;
                loop {
                    let t = Instant::now();
                    let Ok(job) = wrx.recv() else { break };
                    waited += t.elapsed().as_secs_f64() * 1e3;
                    let t = Instant::now();
                    let mut flakes = job.flakes;
                    let mut r = match (job.prepared, sink) {
                        (Some(p), _) => p.write(),
                        (None, Some(k)) => k.write_mut(job.frame, &mut flakes, job.voxel_size),
                        (None, None) => Ok(()),
                    };
                    if r.is_ok() {
                        if let Some(staged) = job.checkpoint {
                            r = staged.commit();
                        } else if let Some(dir) = ckdir {
                            let c = Checkpoint {
                                key: key.clone(),
                                frame: job.frame,
                                next_id: job.next_id,
                                flakes,
                                inputs: job.inputs,
                            };
                            r = c.save(dir);
                            flakes = c.flakes;
                        }
                    }
                    let stop = r.is_err();
                    let r = r.map(|_| {
                        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
                        (job.frame, ms(t) + job.prepare_ms, ms(t0))
                    });
                    if dtx.send((r, flakes)).is_err() || stop {
                        break;
                    }
                }
                waited
            })?;
            let mut done = 0usize;
            // the writer's returned snapshot buffers; the step's compaction takes one to fill
            // with the frame's flakes in the same pass (waiting for the writer while
            // WRITE_SNAPSHOTS are out, as the copy after the step did)
            let returns = WriterReturns(std::sync::Mutex::new(Returns {
                drx,
                in_flight: 0,
                spare: Vec::new(),
                results: Vec::new(),
                waited_ms: 0.0,
            }));
            let lock = || returns.0.lock().unwrap_or_else(|p| p.into_inner());
            let absorb = |r: Result<Written>, state: &mut State| -> Result<()> {
                let (f, ms, done_ms) = r?;
                if let Some(st) = state.stats.iter_mut().rev().find(|s| s.frame == f) {
                    st.times.write = ms;
                    st.done_ms = done_ms;
                }
                Ok(())
            };
            for k in 0..todo.len() {
                let t = Instant::now();
                let Ok(r) = rrx.recv() else { break };
                waits.compute_waited_for_read_ms += t.elapsed().as_secs_f64() * 1e3;
                let (fire, maxima, grids, read_ms, print) = r?;
                if let Some(p) = print {
                    inputs_read.push(p);
                }
                inputs.push(InputStats::from_maxima(
                    fire.frame,
                    &maxima,
                    params.dt(),
                    fire.voxel_size(),
                ));
                let voxel_size = fire.voxel_size();
                let fi = FrameInputs {
                    amount: self.spec.frame_amount(fire.frame),
                    mask: grids.mask.as_deref(),
                    collider: grids.collider.as_deref(),
                    collider_prev: grids.collider_prev.as_deref(),
                    snapshot: (writer_input == WriterInput::Snapshot).then_some(&returns),
                };
                state.recycle = true;
                let st = pipeline::step_with(params, &fi, state, fire, emitter, advector)?;
                if let Some(old) = state.retired.take() {
                    let _ = ftx.send(old);
                }
                if let Some(last) = state.stats.last_mut() {
                    last.times.read = read_ms;
                }
                let mut rt = lock();
                rt.collect();
                // the compaction's copy; or (the writer gone, a prepared write, or nothing to
                // write) a buffer once the writer is done with the last frame, and the frame's
                // cache prepared now or the flakes copied into it (it stays empty for a
                // prepared write and for a run that writes nothing)
                let mut prepared = None;
                let mut checkpoint = None;
                let mut prepare_ms = 0.0;
                let snapshot = match state.snapshot.take() {
                    Some(s) => Some(s),
                    None => match rt.free_buffer() {
                        None => None,
                        Some(mut b) => {
                            if prepared_writes {
                                let t = Instant::now();
                                prepared = match sink {
                                    Some(k) => {
                                        k.prepare(st.frame, &mut state.flakes, voxel_size)?
                                    }
                                    None => None,
                                };
                                if let (Some(dir), Some(_)) = (ckdir, &prepared) {
                                    checkpoint = Some(crate::checkpoint::stage(
                                        dir,
                                        key,
                                        st.frame,
                                        state.next_id,
                                        &state.flakes,
                                        &inputs_read,
                                    )?);
                                }
                                prepare_ms = t.elapsed().as_secs_f64() * 1e3;
                            }
                            if prepared.is_none() && writer_input != WriterInput::Nothing {
                                b.copy_from(&state.flakes);
                            }
                            Some(b)
                        }
                    },
                };
                for r in std::mem::take(&mut rt.results) {
                    absorb(r, state)?;
                    done += 1;
                }
                let Some(snapshot) = snapshot else { break };
                rt.in_flight += 1;
                drop(rt);
                if wtx
                    .send(WriteJob {
                        frame: st.frame,
                        flakes: snapshot,
                        prepared,
                        // the writer saves a checkpoint from the snapshot unless one is staged
                        inputs: if ckdir.is_some() && checkpoint.is_none() {
                            inputs_read.clone()
                        } else {
                            Vec::new()
                        },
                        checkpoint,
                        prepare_ms,
                        next_id: state.next_id,
                        voxel_size,
                    })
                    .is_err()
                {
                    break;
                }
                let control = obs.on_event(&Event::Frame {
                    stats: &st,
                    done: k + 1,
                    total: todo.len(),
                });
                if control == Control::Stop {
                    drop(wtx);
                    let (waited, rest) = returns.finish();
                    waits.compute_waited_for_write_ms += waited;
                    for r in rest {
                        absorb(r, state)?;
                    }
                    return Err(Error::Cancelled { frame: st.frame });
                }
            }
            drop(wtx);
            let t = Instant::now();
            let (waited, rest) = returns.finish();
            waits.compute_waited_for_write_ms += waited;
            for r in rest {
                absorb(r, state)?;
                done += 1;
            }
            waits.compute_waited_for_write_ms += t.elapsed().as_secs_f64() * 1e3;
            // the loop may have ended early (the writer gone: a panic in the sink); the reader
            // may then be blocked handing over the next frame or waiting for returned arrays:
            // close both channels so it ends, then join (a panic in either thread is passed on
            // as the scope would)
            drop(rrx);
            drop(ftx);
            let joined = |h: std::thread::ScopedJoinHandle<'_, f64>| {
                h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
            };
            waits.read_waited_for_compute_ms = joined(reader);
            waits.write_waited_for_compute_ms = joined(writer);
            if done != todo.len() {
                return Err(Error::invalid(
                    crate::error::Subject::named("the cache writer"),
                    format!("stopped after {done} of {} frames", todo.len()),
                ));
            }
            Ok(())
        })
    }

    /// Write the statistics JSON atomically.
    fn write_stats(
        &self,
        path: &Path,
        report: &RunReport,
        params: &Params,
        amount: f32,
    ) -> Result<()> {
        let key = self.run_key(params, amount);
        let doc = serde_json::json!({
            "schema": "fireflakes.stats/1",
            "method": self.spec.method.name(),
            "params": key["params"],
            "birth": key["birth"],
            "motion": key["motion"],
            "run": key,
            "summary": pipeline::summarize(&report.stats),
            "wall_ms": report.wall_ms,
            "pipeline": report.waits,
            "input": report.inputs,
            "source": self.spec.input.detection,
            "warnings": self.warnings,
            "frames": report.stats,
        });
        let bytes = serde_json::to_vec_pretty(&doc).expect("statistics serialise");
        crate::atomic::write_bytes(path, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emit::PhysicsBirth;
    use crate::plume::{plume_frame, PlumeParams};
    use std::sync::Mutex;

    struct Plume(PlumeParams, Option<i64>);
    impl FrameSource for Plume {
        fn read(&self, f: &FrameFile) -> Result<FireFrame> {
            if Some(f.frame) == self.1 {
                return Err(Error::MissingFrame {
                    path: f.path.clone(),
                    frame: f.frame,
                });
            }
            let mut fire = plume_frame(&self.0, f.frame);
            fire.frame = f.frame;
            Ok(fire)
        }
    }
    #[derive(Default)]
    struct Memory(Mutex<Vec<(i64, usize)>>);
    impl FrameSink for Arc<Memory> {
        fn write(&self, frame: i64, flakes: &Flakes, _: f64) -> Result<()> {
            self.0.lock().unwrap().push((frame, flakes.len()));
            Ok(())
        }
    }
    struct Frames(Mutex<Vec<i64>>);
    impl Observer for Frames {
        fn on_event(&self, e: &Event<'_>) -> Control {
            if let Event::Frame { stats, .. } = e {
                self.0.lock().unwrap().push(stats.frame);
            }
            Control::Continue
        }
    }

    fn frames(r: std::ops::RangeInclusive<i64>) -> Vec<FrameFile> {
        r.map(|frame| FrameFile {
            frame,
            path: PathBuf::from(format!("fire.{frame:04}.vdb")),
        })
        .collect()
    }

    fn physics_spec() -> RunSpec {
        let mut spec = RunSpec::new(FireInput::new("fire.$F4.vdb"));
        spec.method = Method::Physics;
        spec.birth = PhysicsBirth {
            birth_chance: 0.5,
            ..PhysicsBirth::default()
        };
        spec
    }

    /// The pipeline's waits: with a writer that takes 120 ms per frame, the compute thread waits
    /// for it (each snapshot buffer comes back only when its frame is written, and the last
    /// write is waited for) and the reader, holding the next frame, waits for the compute
    /// thread; the sums are in the report, its summary line and `--stats` (`"pipeline"`).
    #[test]
    fn the_report_says_where_the_pipeline_waited() {
        struct Slow;
        impl FrameSink for Slow {
            fn write(&self, _: i64, _: &Flakes, _: f64) -> Result<()> {
                std::thread::sleep(std::time::Duration::from_millis(120));
                Ok(())
            }
        }
        let dir = std::env::temp_dir().join(format!("ff-waits-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut spec = physics_spec();
        spec.stats = Some(dir.join("stats.json"));
        // a rendezvous (with the default read-ahead the reader would park frame 7 in the
        // channel and never wait on three frames)
        spec.read_ahead = 0;
        let mut s = Session::with_io(
            spec,
            frames(5..=7),
            Box::new(Plume(PlumeParams::small(), None)),
            Some(Box::new(Slow)),
        )
        .unwrap();
        let rep = s.run(&Quiet).unwrap();
        let w = rep.waits;
        // three writes of ≥ 120 ms: the compute thread waits for (at least) the last one, and
        // the reader holds frames 6 and 7 while it waits for the first two
        assert!(w.compute_waited_for_write_ms >= 100.0, "{w:?}");
        assert!(w.read_waited_for_compute_ms >= 100.0, "{w:?}");
        assert!(w.compute_waited_for_write_ms < rep.wall_ms, "{w:?}");
        assert!(rep.summary().contains(&format!(
            "{:.1} ms for writes",
            w.compute_waited_for_write_ms
        )));
        let doc: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("stats.json")).unwrap()).unwrap();
        // the same sums in the file (serde_json's default float parser may land one ulp off the
        // written shortest form, so within 1e-12 relative, not bit for bit)
        let same = |got: Option<f64>, want: f64| {
            let got = got.expect("a number in the stats file");
            assert!(
                (got - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        };
        same(
            doc["pipeline"]["compute_waited_for_write_ms"].as_f64(),
            w.compute_waited_for_write_ms,
        );
        same(
            doc["pipeline"]["read_waited_for_compute_ms"].as_f64(),
            w.read_waited_for_compute_ms,
        );
        assert_eq!(doc["pipeline"]["read_ahead"].as_u64(), Some(0));
        assert_eq!(doc["pipeline"]["writer_input"], "snapshot");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Frames 5–8 of the small physics plume into `sink`, run by `f` on a thread named
    /// `ff-test-compute`: what `f` returns, within 60 s (longer fails the test as a stall after
    /// `what`).
    fn run_on_a_thread<T: Send + 'static>(
        sink: Box<dyn FrameSink>,
        what: &str,
        f: impl FnOnce(Session) -> T + Send + 'static,
    ) -> T {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("ff-test-compute".into())
            .spawn(move || {
                let s = Session::with_io(
                    physics_spec(),
                    frames(5..=8),
                    Box::new(Plume(PlumeParams::small(), None)),
                    Some(sink),
                )
                .unwrap();
                let _ = tx.send(f(s));
            })
            .unwrap();
        rx.recv_timeout(std::time::Duration::from_secs(60))
            .unwrap_or_else(|_| panic!("the run did not end within 60 s after {what} (a stall)"))
    }

    /// A sink that prepares its frames (as a `.vdb` output does) is asked to on the compute
    /// thread and never given a copy of the flakes to write; the writer thread writes what it
    /// prepared. An error preparing frame 7 ends the run with that error: the frames before
    /// it are written whole, frame 7 is not, and nothing waits for ever.
    #[test]
    fn a_preparing_sink_prepares_on_the_compute_thread_and_its_error_ends_the_run() {
        struct Prep {
            dir: PathBuf,
            log: Mutex<Vec<String>>,
        }
        impl FrameSink for Arc<Prep> {
            fn write(&self, frame: i64, _: &Flakes, _: f64) -> Result<()> {
                self.log.lock().unwrap().push(format!("write {frame}"));
                Ok(())
            }
            fn prepares(&self) -> bool {
                true
            }
            fn prepare(
                &self,
                frame: i64,
                flakes: &mut Flakes,
                voxel_size: f64,
            ) -> Result<Option<cache::Prepared>> {
                if frame == 7 {
                    return Err(Error::invalid(
                        Subject::named("the test's sink"),
                        "refuses frame 7",
                    ));
                }
                let on = std::thread::current().name().unwrap_or("").to_string();
                self.log
                    .lock()
                    .unwrap()
                    .push(format!("prepare {frame} ({} flakes) on {on}", flakes.len()));
                let meta = CacheMeta {
                    frame,
                    fps: 24.0,
                    ply_ascii: false,
                    with_cd: false,
                    voxel_size,
                };
                cache::prepare(&self.dir.join(format!("fl.{frame}.vdb")), flakes, &meta)
            }
        }
        let dir = std::env::temp_dir().join(format!("ff-prepare-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sink = Arc::new(Prep {
            dir: dir.clone(),
            log: Mutex::new(Vec::new()),
        });
        let r = run_on_a_thread(
            Box::new(sink.clone()),
            "its sink refused a frame",
            |mut s| s.run(&Quiet).map(|r| r.waits.writer_input),
        );
        let e = r.expect_err("the sink's refusal of frame 7 was not passed on");
        assert!(e.to_string().contains("refuses frame 7"), "{e}");
        let log = sink.log.lock().unwrap().clone();
        assert_eq!(log.len(), 2, "{log:?}");
        for (line, frame) in log.iter().zip([5, 6]) {
            assert!(line.starts_with(&format!("prepare {frame} (")), "{log:?}");
            assert!(line.ends_with("on ff-test-compute"), "{log:?}");
        }
        for frame in [5, 6] {
            let f = crate::vdb::read_points(&dir.join(format!("fl.{frame}.vdb"))).unwrap();
            let want: usize = log[frame as usize - 5]
                .split(['(', ' '])
                .nth(3)
                .unwrap()
                .parse()
                .unwrap();
            assert_eq!(f.len(), want, "frame {frame}");
            assert!(frame == 5 || want > 0, "{log:?}");
        }
        assert!(!dir.join("fl.7.vdb").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A sink that panics on frame 2 of 4 ends the writer thread early: the run passes the
    /// panic on (it does not wait for ever for the reader, which holds the next frame).
    #[test]
    fn a_panicking_sink_is_passed_on_not_waited_for() {
        struct Panics;
        impl FrameSink for Panics {
            fn write(&self, frame: i64, _: &Flakes, _: f64) -> Result<()> {
                assert_ne!(frame, 6, "the test's sink fails at frame 6");
                Ok(())
            }
        }
        let panicked = run_on_a_thread(Box::new(Panics), "its sink panicked", |mut s| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let _ = s.run(&Quiet);
            }))
            .is_err()
        });
        assert!(panicked, "the sink's panic was not passed on");
    }

    /// A `.vdb` output's grid built on the compute thread (and its checkpoint written there,
    /// committed by the writer) gives the bytes of the snapshot path: the same sink with
    /// `prepares` false writes the same caches and the same checkpoint, for the physics and the
    /// ember state the plume makes.
    #[test]
    fn a_prepared_vdb_write_and_staged_checkpoint_are_the_snapshots_bytes() {
        struct NoPrepare(CacheSink);
        impl FrameSink for NoPrepare {
            fn write(&self, frame: i64, flakes: &Flakes, voxel_size: f64) -> Result<()> {
                self.0.write(frame, flakes, voxel_size)
            }
        }
        let dir = std::env::temp_dir().join(format!("ff-prepared-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = dir.join("run");
        let sink = || CacheSink {
            output: Sequence::parse(&out.join("fl.$F4.vdb").to_string_lossy()).unwrap(),
            fps: 24.0,
            ply_ascii: false,
            with_cd: true,
            input_up: UpAxis::Y,
            up_axis: UpAxis::Y,
        };
        let mut files = Vec::new();
        for (k, prepared) in [false, true].into_iter().enumerate() {
            let mut spec = physics_spec();
            spec.checkpoint = Some(out.join("ck"));
            let sink: Box<dyn FrameSink> = if prepared {
                Box::new(sink())
            } else {
                Box::new(NoPrepare(sink()))
            };
            let mut s = Session::with_io(
                spec,
                frames(3..=8),
                Box::new(Plume(PlumeParams::small(), None)),
                Some(sink),
            )
            .unwrap();
            let r = s.run(&Quiet).unwrap();
            let want = if prepared {
                WriterInput::Prepared
            } else {
                WriterInput::Snapshot
            };
            assert_eq!(r.waits.writer_input, want);
            assert!(r.stats.last().unwrap().alive > 0);
            // the same paths for both runs (the run key holds the output's): the first run's
            // files move aside
            let kept = dir.join(format!("kept-{k}"));
            std::fs::rename(&out, &kept).unwrap();
            let mut names: Vec<_> = std::fs::read_dir(&kept)
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .collect();
            names.sort();
            let mut all: Vec<(String, Vec<u8>)> = names
                .iter()
                .filter(|n| n.to_string_lossy().ends_with(".vdb"))
                .map(|n| {
                    let p = kept.join(n);
                    (n.to_string_lossy().into_owned(), std::fs::read(p).unwrap())
                })
                .collect();
            assert_eq!(all.len(), 6, "{names:?}");
            let ck = kept.join("ck").join(crate::checkpoint::FILE_NAME);
            all.push(("checkpoint".into(), std::fs::read(&ck).unwrap()));
            // nothing else in the checkpoint folder (a staged file left behind)
            assert_eq!(std::fs::read_dir(kept.join("ck")).unwrap().count(), 1);
            files.push(all);
        }
        assert_eq!(files[0].len(), files[1].len());
        for (a, b) in files[0].iter().zip(&files[1]) {
            assert_eq!(a.0, b.0);
            assert!(
                a.1 == b.1,
                "{} differs between the snapshot and the prepared write",
                a.0
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `q` applied to `v` (`q v q*`).
    fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
        let [x, y, z, w] = q.map(f64::from);
        let v = v.map(f64::from);
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let t = cross([x, y, z], v).map(|c| 2.0 * c);
        let u = cross([x, y, z], t);
        [0, 1, 2].map(|i| (v[i] + w * t[i] + u[i]) as f32)
    }

    fn bits(f: &Flakes) -> Vec<Vec<u32>> {
        let mut cols: Vec<&Vec<f32>> = vec![&f.px, &f.py, &f.pz, &f.vx, &f.vy, &f.vz];
        if let Some(s) = &f.spin {
            cols.extend([&s.qx, &s.qy, &s.qz, &s.qw, &s.wx, &s.wy, &s.wz]);
        }
        cols.iter()
            .map(|c| c.iter().map(|v| v.to_bits()).collect())
            .collect()
    }

    /// Turning flakes to the other up axis turns every vector (positions, velocities, angular
    /// velocities) a quarter about X and composes every orientation with that turn — a flake
    /// lying flat (its local Y on the input's up) lies flat on the output's up, and each local
    /// axis turns as the points do — and undoing it restores every bit (−0, ∞, a NaN payload).
    #[test]
    fn turning_up_turns_points_vectors_and_orientations_and_undoes_to_the_bits() {
        let mut f = Flakes::default();
        for i in 0..5u32 {
            f.push(crate::flakes::Flake {
                p: [i as f32, 1.5 - i as f32, 0.25 * i as f32],
                v: [0.5, -2.0 * i as f32, 3.0],
                temperature: 1.0,
                age: 0.0,
                life: 2.0,
                pscale: 0.01,
                id: i,
            });
        }
        f.py[1] = -0.0;
        f.pz[2] = f32::INFINITY;
        f.vy[3] = f32::from_bits(0x7fc0_1234);
        f.track_spin();
        {
            let s = f.spin.as_mut().unwrap();
            let qs = [
                [0.0, 0.0, 0.0, 1.0],
                [0.3, -0.5, 0.1, 0.8],
                [-0.7, 0.1, 0.7, 0.1],
                [0.0, 1.0, 0.0, 0.0],
                [0.5, 0.5, -0.5, 0.5],
            ];
            for (k, q) in qs.iter().enumerate() {
                let n = q.iter().map(|c: &f32| c * c).sum::<f32>().sqrt();
                (s.qx[k], s.qy[k], s.qz[k], s.qw[k]) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
                (s.wx[k], s.wy[k], s.wz[k]) = (k as f32, 2.0 - k as f32, -0.5);
            }
        }
        let before = bits(&f);
        for (from, to) in [(UpAxis::Y, UpAxis::Z), (UpAxis::Z, UpAxis::Y)] {
            let orig = f.clone();
            // the turn of a vector: Y up → Z up (x, −z, y); Z up → Y up (x, z, −y)
            let turn = |v: [f32; 3]| match to {
                UpAxis::Z => [v[0], -v[2], v[1]],
                UpAxis::Y => [v[0], v[2], -v[1]],
            };
            {
                let t = turn_up(&mut f, from, to);
                let (s, so) = (t.spin.as_ref().unwrap(), orig.spin.as_ref().unwrap());
                for k in 0..5 {
                    let p = turn([orig.px[k], orig.py[k], orig.pz[k]]);
                    assert_eq!(
                        [t.px[k], t.py[k], t.pz[k]].map(f32::to_bits),
                        p.map(f32::to_bits)
                    );
                    let v = turn([orig.vx[k], orig.vy[k], orig.vz[k]]);
                    assert_eq!(
                        [t.vx[k], t.vy[k], t.vz[k]].map(f32::to_bits),
                        v.map(f32::to_bits)
                    );
                    assert_eq!(
                        [s.wx[k], s.wy[k], s.wz[k]],
                        turn([so.wx[k], so.wy[k], so.wz[k]])
                    );
                    let q = [s.qx[k], s.qy[k], s.qz[k], s.qw[k]];
                    let qo = [so.qx[k], so.qy[k], so.qz[k], so.qw[k]];
                    for axis in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] {
                        let want = turn(rotate(qo, axis));
                        let got = rotate(q, axis);
                        for c in 0..3 {
                            assert!(
                                (got[c] - want[c]).abs() < 1e-6,
                                "flake {k}: {got:?} vs {want:?}"
                            );
                        }
                    }
                    assert!((q.iter().map(|c| c * c).sum::<f32>() - 1.0).abs() < 1e-6);
                }
                // the identity orientation (flake 0), lying flat on the input's up: flat on the
                // output's
                let up = |a: UpAxis| match a {
                    UpAxis::Y => [0.0, 1.0, 0.0],
                    UpAxis::Z => [0.0, 0.0, 1.0],
                };
                let n = rotate([s.qx[0], s.qy[0], s.qz[0], s.qw[0]], up(from));
                for c in 0..3 {
                    assert!((n[c] - up(to)[c]).abs() < 1e-6, "{n:?}");
                }
            }
            assert_eq!(
                bits(&f),
                before,
                "turning back {from:?} -> {to:?} changed a bit"
            );
        }
        // no turn: nothing changes, nothing kept
        let t = turn_up(&mut f, UpAxis::Z, UpAxis::Z);
        assert!(t.undo.is_none());
        drop(t);
        assert_eq!(bits(&f), before);
    }

    /// A cache sink that turns its caches to another up axis writes the same file from its own
    /// copy (`write_mut`, turned in place and back) as from a shared one (`write`, turned in a
    /// clone), and leaves its copy as it was.
    #[test]
    fn a_turning_sink_writes_the_same_file_in_place_and_leaves_the_flakes_as_they_were() {
        let dir = std::env::temp_dir().join(format!("ff-turn-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut f = Flakes::default();
        for i in 0..40u32 {
            f.push(crate::flakes::Flake {
                p: [0.1 * i as f32, 0.2, -0.05 * i as f32],
                v: [0.0, 1.0 + i as f32, 0.5],
                temperature: 0.8,
                age: 0.1,
                life: 3.0,
                pscale: 0.02,
                id: i,
            });
        }
        f.track_spin();
        f.spin.as_mut().unwrap().qx[3] = 0.6;
        f.spin.as_mut().unwrap().qw[3] = 0.8;
        let before = bits(&f);
        for ext in ["bgeo", "ply", "usda", "vdb"] {
            let sink = |name: &str| CacheSink {
                output: Sequence::parse(&dir.join(format!("{name}.$F4.{ext}")).to_string_lossy())
                    .unwrap(),
                fps: 24.0,
                ply_ascii: false,
                with_cd: false,
                input_up: UpAxis::Y,
                up_axis: UpAxis::Z,
            };
            sink("shared").write(1, &f, 0.1).unwrap();
            sink("own").write_mut(1, &mut f, 0.1).unwrap();
            assert_eq!(bits(&f), before, "{ext}");
            let read = |name: &str| std::fs::read(dir.join(format!("{name}.0001.{ext}"))).unwrap();
            // (a VDB file's content UUID is a hash of its bytes: equal files too)
            assert!(read("shared") == read("own"), "{ext}");
            let back = cache::read(&dir.join(format!("own.0001.{ext}"))).unwrap();
            let k = back.id.iter().position(|&i| i == 7).unwrap();
            assert!((back.py[k] - 0.35).abs() < 1e-6 && (back.pz[k] - 0.2).abs() < 1e-6);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The frames the reader may read ahead change nothing but the timing: the same flakes in
    /// every frame for 0, 1 (the default) and 3; more than READ_AHEAD_MAX is refused by name.
    #[test]
    #[allow(clippy::let_and_return)] // the guard must drop before `keep`
    fn read_ahead_changes_no_result() {
        struct Keep(Mutex<Vec<(i64, Flakes)>>);
        impl FrameSink for Arc<Keep> {
            fn write(&self, frame: i64, flakes: &Flakes, _: f64) -> Result<()> {
                self.0.lock().unwrap().push((frame, flakes.clone()));
                Ok(())
            }
        }
        let pp = PlumeParams::small();
        let run = |read_ahead: usize| {
            let keep = Arc::new(Keep(Mutex::new(Vec::new())));
            let mut spec = physics_spec();
            spec.read_ahead = read_ahead;
            let mut s = Session::with_io(
                spec,
                frames(3..=10),
                Box::new(Plume(pp, None)),
                Some(Box::new(keep.clone())),
            )
            .unwrap();
            s.run(&Quiet).unwrap();
            let written = std::mem::take(&mut *keep.0.lock().unwrap());
            written
        };
        let base = run(0);
        assert_eq!(base.len(), 8);
        assert!(!base[7].1.is_empty());
        for ra in [1, 3] {
            assert_eq!(run(ra), base, "read_ahead {ra}");
        }
        let mut spec = physics_spec();
        spec.read_ahead = READ_AHEAD_MAX + 1;
        let e = spec.validate().unwrap_err().to_string();
        assert!(e.contains("read_ahead") && e.contains("at most 8"), "{e}");
    }

    #[test]
    fn session_reads_steps_and_writes_every_frame() {
        let pp = PlumeParams::small();
        let mem = Arc::new(Memory::default());
        let obs = Frames(Mutex::new(Vec::new()));
        let mut s = Session::with_io(
            physics_spec(),
            frames(5..=9),
            Box::new(Plume(pp, None)),
            Some(Box::new(mem.clone())),
        )
        .unwrap();
        let rep = s.run(&obs).unwrap();
        let seen = obs.0.lock().unwrap().clone();
        assert_eq!(seen, vec![5, 6, 7, 8, 9]);
        let written = mem.0.lock().unwrap().clone();
        assert_eq!(written.iter().map(|w| w.0).collect::<Vec<_>>(), seen);
        for (w, st) in written.iter().zip(&rep.stats) {
            assert_eq!(w.1 as u64, st.alive);
            assert!(st.times.read > 0.0);
        }
        // each frame's done_ms: after its own write, in frame order, within the run's wall
        let done: Vec<f64> = rep.stats.iter().map(|s| s.done_ms).collect();
        assert!(
            done[0] >= rep.stats[0].times.write && done[0] > 0.0,
            "{done:?}"
        );
        assert!(done.windows(2).all(|w| w[0] <= w[1]), "{done:?}");
        assert!(done[4] <= rep.wall_ms, "{done:?} {}", rep.wall_ms);
        assert!(written[4].1 > 0);
        // the same run through step() directly gives the same flakes
        let spec = physics_spec();
        let adv = PhysicsAdvector::new(spec.motion);
        let mut st2 = State::new();
        for f in 5..=9 {
            pipeline::step(
                &spec.params,
                &mut st2,
                plume_frame(&pp, f),
                &spec.birth,
                &adv,
            )
            .unwrap();
        }
        assert_eq!(
            rep.stats.iter().map(|s| s.alive).collect::<Vec<_>>(),
            st2.stats.iter().map(|s| s.alive).collect::<Vec<_>>()
        );
        assert_eq!(rep.stats.last().unwrap().alive, st2.flakes.len() as u64);
    }

    /// The reader thread gets the frames the run is done with back (to read into their arrays):
    /// frame 1 is handed back before frame 4 is read, so at least one read reuses a frame (most
    /// do; how many depends on the threads' timing); reading frame f, never f − 1 (being stepped)
    /// — f − 2 when step f − 1 finished before the read began, else an older one (ownership moves
    /// through the channel, so a frame still in use cannot be handed back); and the flakes are
    /// those of a run without reuse.
    #[test]
    fn frames_the_run_is_done_with_go_back_to_the_reader() {
        struct Reusing(PlumeParams, Mutex<Vec<(i64, Option<i64>)>>);
        impl FrameSource for Reusing {
            fn read(&self, f: &FrameFile) -> Result<FireFrame> {
                self.read_reusing(f, None)
            }
            fn read_reusing(&self, f: &FrameFile, reuse: Option<FireFrame>) -> Result<FireFrame> {
                self.1
                    .lock()
                    .unwrap()
                    .push((f.frame, reuse.map(|r| r.frame)));
                let mut fire = plume_frame(&self.0, f.frame);
                fire.frame = f.frame;
                Ok(fire)
            }
        }
        let pp = PlumeParams::small();
        let src = Arc::new(Reusing(pp, Mutex::new(Vec::new())));
        struct Shared(Arc<Reusing>);
        impl FrameSource for Shared {
            fn read(&self, f: &FrameFile) -> Result<FireFrame> {
                self.0.read(f)
            }
            fn read_reusing(&self, f: &FrameFile, reuse: Option<FireFrame>) -> Result<FireFrame> {
                self.0.read_reusing(f, reuse)
            }
        }
        let run = |source: Box<dyn FrameSource>| {
            let mem = Arc::new(Memory::default());
            let mut s = Session::with_io(
                physics_spec(),
                frames(1..=10),
                source,
                Some(Box::new(mem.clone())),
            )
            .unwrap();
            s.run(&Quiet).unwrap();
            let w = mem.0.lock().unwrap().clone();
            w
        };
        let with = run(Box::new(Shared(src.clone())));
        let without = run(Box::new(Plume(pp, None)));
        assert_eq!(with, without);
        let reads = src.1.lock().unwrap().clone();
        assert_eq!(reads.len(), 10);
        for &(f, r) in &reads {
            if let Some(r) = r {
                assert!(r <= f - 2, "frame {f} read into frame {r}'s arrays");
            }
        }
        let reused = reads.iter().filter(|r| r.1.is_some()).count();
        assert!(reused >= 1, "no read reused a frame: {reads:?}");
        assert!(reads[..2].iter().all(|r| r.1.is_none()), "{reads:?}");
    }

    /// The reader's spare frames: a read takes the one with the most room, every frame back is
    /// kept (two back before a read: the second is there for the next read, not dropped), and
    /// past [`SPARE_FRAMES`] the ones with the least room go.
    #[test]
    fn spare_frames_keep_what_comes_back_and_give_the_roomiest() {
        use crate::field::{IndexBox, Transform};
        let t = Transform {
            voxel_size: [1.0; 3],
            origin: [0.0; 3],
        };
        let frame =
            |k: i64, nx: i32| FireFrame::zeroed(k, IndexBox::new([0; 3], [nx - 1, 0, 0]), t);
        let mut sp = SpareFrames::default();
        assert!(sp.take().is_none());
        sp.give([frame(1, 8), frame(2, 16)]);
        assert_eq!(sp.take().map(|f| f.frame), Some(2));
        assert_eq!(sp.take().map(|f| f.frame), Some(1));
        assert!(sp.take().is_none());
        sp.give([frame(3, 4), frame(4, 32), frame(5, 8)]);
        sp.give([frame(6, 2)]);
        assert_eq!(sp.0.len(), SPARE_FRAMES);
        let mut left: Vec<i64> = std::iter::from_fn(|| sp.take()).map(|f| f.frame).collect();
        left.truncate(2);
        assert_eq!(left, vec![4, 5]);
    }

    /// A Z-up input (the plume turned as Blender stores it) run with up Z: the neural method's
    /// births are the Y-up run's voxel for voxel (the same count every frame) and its flakes rise
    /// along +Z as the Y-up run's rise along +Y (the networks see the fire turned into their Y-up
    /// frame). Seen as if it were Y up, the learnt buoyancy pushes along +Y, sideways.
    #[test]
    fn the_neural_method_follows_a_z_up_input() {
        struct ZUp(PlumeParams);
        impl FrameSource for ZUp {
            fn read(&self, f: &FrameFile) -> Result<FireFrame> {
                let mut fire = plume_frame(&self.0, f.frame);
                fire.frame = f.frame;
                Ok(crate::neural::turn_to_z_up(&fire))
            }
        }
        #[derive(Default)]
        struct Last(Mutex<Option<Flakes>>);
        impl FrameSink for Arc<Last> {
            fn write(&self, _: i64, flakes: &Flakes, _: f64) -> Result<()> {
                *self.0.lock().unwrap() = Some(flakes.clone());
                Ok(())
            }
        }
        let run = |z_up: bool, up: [f32; 3]| -> (Vec<u64>, Flakes) {
            let mut spec = RunSpec::new(FireInput::new("fire.$F4.vdb"));
            assert_eq!(spec.method, Method::Neural);
            spec.motion.up = up;
            let sink = Arc::new(Last::default());
            let src: Box<dyn FrameSource> = if z_up {
                Box::new(ZUp(PlumeParams::small()))
            } else {
                Box::new(Plume(PlumeParams::small(), None))
            };
            let mut s =
                Session::with_io(spec, frames(1..=10), src, Some(Box::new(sink.clone()))).unwrap();
            let rep = s.run(&Quiet).unwrap();
            let born = rep.stats.iter().map(|s| s.born).collect();
            let last = sink.0.lock().unwrap().take().unwrap();
            (born, last)
        };
        let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let (born_y, y) = run(false, [0.0, 1.0, 0.0]);
        let (born_z, z) = run(true, [0.0, 0.0, 1.0]);
        let (born_w, wrong) = run(true, [0.0, 1.0, 0.0]);
        assert!(y.len() > 100, "{}", y.len());
        assert_eq!(born_y, born_z);
        let (rise_y, rise_z) = (mean(&y.vy), mean(&z.vz));
        let (side_y, side_z) = (mean(&y.vz), -mean(&z.vy));
        let (rise_w, side_w) = (mean(&wrong.vz), -mean(&wrong.vy));
        eprintln!(
            "Y up: rise {rise_y:.4} side {side_y:.4}; Z up: rise {rise_z:.4} side {side_z:.4}; \
             Z up seen as Y up: rise {rise_w:.4} side {side_w:.4}, births {born_w:?} vs {born_y:?}"
        );
        assert!(rise_y > 0.0, "{rise_y}");
        assert!(
            (rise_z - rise_y).abs() < 0.03 * rise_y,
            "{rise_z} vs {rise_y}"
        );
        assert!(
            (side_z - side_y).abs() < 0.03 * rise_y,
            "{side_z} vs {side_y}"
        );
        // without the turn (measured: rise −15 %, sideways drift 0.07 → −0.28, other births)
        assert_ne!(born_w, born_y);
        assert!(rise_w < 0.95 * rise_y, "{rise_w} vs {rise_y}");
        assert!(
            (side_w - side_y).abs() > 0.1 * rise_y,
            "{side_w} vs {side_y}"
        );
    }

    /// A run without a sink or a checkpoint hands its writer nothing (no copy of the flakes
    /// per frame) and computes what a run with a sink does.
    #[test]
    fn a_run_without_a_sink_copies_nothing_and_computes_the_same() {
        let alive = |sink: Option<Box<dyn FrameSink>>| {
            let mut s = Session::with_io(
                physics_spec(),
                frames(1..=4),
                Box::new(Plume(PlumeParams::small(), None)),
                sink,
            )
            .unwrap();
            let r = s.run(&Quiet).unwrap();
            let alive: Vec<usize> = r.stats.iter().map(|f| f.alive as usize).collect();
            (alive, r.waits.writer_input)
        };
        let mem = Arc::new(Memory::default());
        let (with, wi) = alive(Some(Box::new(mem.clone())));
        let (without, wo) = alive(None);
        assert_eq!((wi, wo), (WriterInput::Snapshot, WriterInput::Nothing));
        assert_eq!(with, without);
        assert!(with[3] > 0, "{with:?}");
        let written: Vec<usize> = mem.0.lock().unwrap().iter().map(|w| w.1).collect();
        assert_eq!(written, with);
    }

    #[test]
    fn a_failing_reader_stops_the_run_with_its_error() {
        let mut s = Session::with_io(
            physics_spec(),
            frames(1..=3),
            Box::new(Plume(PlumeParams::small(), Some(2))),
            None,
        )
        .unwrap();
        let e = s.run(&Quiet).unwrap_err();
        assert!(e.to_string().contains("fire.0002.vdb"), "{e}");
    }

    #[test]
    fn an_observer_can_stop_the_run() {
        struct StopAt(i64);
        impl Observer for StopAt {
            fn on_event(&self, e: &Event<'_>) -> Control {
                match e {
                    Event::Frame { stats, .. } if stats.frame == self.0 => Control::Stop,
                    _ => Control::Continue,
                }
            }
        }
        let mem = Arc::new(Memory::default());
        let mut s = Session::with_io(
            physics_spec(),
            frames(1..=6),
            Box::new(Plume(PlumeParams::small(), None)),
            Some(Box::new(mem.clone())),
        )
        .unwrap();
        let e = s.run(&StopAt(3)).unwrap_err();
        assert!(matches!(e, Error::Cancelled { frame: 3 }), "{e}");
        // every computed frame's cache was still written
        assert_eq!(
            mem.0
                .lock()
                .unwrap()
                .iter()
                .map(|w| w.0)
                .collect::<Vec<_>>(),
            vec![1, 2, 3]
        );
    }

    #[test]
    fn bad_parameters_name_their_field() {
        let mut spec = physics_spec();
        spec.motion.c_drag = -1.0;
        let e = spec.validate().unwrap_err();
        assert!(
            matches!(&e, Error::Param { field, .. } if field == "c_drag"),
            "{e}"
        );
        let mut spec = physics_spec();
        spec.motion.up = [0.0; 3];
        assert!(
            matches!(spec.validate().unwrap_err(), Error::Param { field, .. } if field == "up")
        );
        let mut spec = physics_spec();
        spec.neural.target_count = Some(5);
        assert!(matches!(
            spec.validate().unwrap_err(),
            Error::Param { field, .. } if field == "target_count"
        ));
    }

    #[test]
    fn chunks_partition_the_frames_contiguously() {
        for n in 1..=40usize {
            for count in 1..=n as u32 {
                let mut next = 0;
                let mut sizes = Vec::new();
                for index in 1..=count {
                    let r = Chunk { index, count }.range(n);
                    assert_eq!(r.start, next, "{index}/{count} of {n}");
                    next = r.end;
                    sizes.push(r.len());
                }
                assert_eq!(next, n);
                let (lo, hi) = (sizes.iter().min().unwrap(), sizes.iter().max().unwrap());
                assert!(*lo >= 1 && hi - lo <= 1, "{sizes:?}");
                assert!(
                    sizes.windows(2).all(|w| w[0] >= w[1]),
                    "earlier larger: {sizes:?}"
                );
            }
        }
        assert_eq!(Chunk { index: 1, count: 3 }.range(16), 0..6);
        assert_eq!(Chunk { index: 3, count: 3 }.range(16), 11..16);
        assert_eq!(Chunk::parse(" 2/5").unwrap(), Chunk { index: 2, count: 5 });
        for bad in ["0/3", "4/3", "3", "a/b", "1/10001", "-1/2"] {
            assert!(
                matches!(Chunk::parse(bad), Err(Error::Param { field, .. }) if field == "chunk"),
                "{bad}"
            );
        }
    }

    /// Plume frames, counting the reads of each frame.
    struct Counted(PlumeParams, Mutex<Vec<i64>>);
    impl FrameSource for Counted {
        fn read(&self, f: &FrameFile) -> Result<FireFrame> {
            self.1.lock().unwrap().push(f.frame);
            let mut fire = plume_frame(&self.0, f.frame);
            fire.frame = f.frame;
            Ok(fire)
        }
        fn fingerprint(&self, f: &FrameFile) -> Option<InputFingerprint> {
            Some(InputFingerprint {
                frame: f.frame,
                path: f.path.clone(),
                size: 1000 + f.frame as u64,
                mtime_ns: 7,
            })
        }
    }
    /// Every flake of every frame written.
    #[derive(Default)]
    struct Caches(Mutex<Vec<(i64, Flakes)>>);
    impl FrameSink for Arc<Caches> {
        fn write(&self, frame: i64, flakes: &Flakes, _: f64) -> Result<()> {
            self.0.lock().unwrap().push((frame, flakes.clone()));
            Ok(())
        }
    }

    /// A `--target-count` run over `job` (this session: `chunk`), keeping `keep` bytes of
    /// calibration frames: (the caches written, the frames read in order, the calibration).
    fn target_run(
        keep: u64,
        job: std::ops::RangeInclusive<i64>,
        chunk: Option<(Chunk, &Path)>,
    ) -> (Vec<(i64, Flakes)>, Vec<i64>, Calibration) {
        let mut spec = RunSpec::new(FireInput::new("fire.$F4.vdb"));
        spec.neural.target_count = Some(300);
        if let Some((c, dir)) = chunk {
            spec.chunk = Some(c);
            spec.checkpoint = Some(dir.to_path_buf());
            spec.resume = c.index > 1;
        }
        let caches = Arc::new(Caches::default());
        let src = Arc::new(Counted(PlumeParams::small(), Mutex::new(Vec::new())));
        struct Shared(Arc<Counted>);
        impl FrameSource for Shared {
            fn read(&self, f: &FrameFile) -> Result<FireFrame> {
                self.0.read(f)
            }
            fn fingerprint(&self, f: &FrameFile) -> Option<InputFingerprint> {
                self.0.fingerprint(f)
            }
        }
        let mut s = Session::with_io(
            spec,
            frames(job),
            Box::new(Shared(src.clone())),
            Some(Box::new(caches.clone())),
        )
        .unwrap();
        s.set_calibration_keep(keep);
        let rep = s.run(&Quiet).unwrap();
        let written = caches.0.lock().unwrap().clone();
        let reads = src.1.lock().unwrap().clone();
        (written, reads, rep.calibration.unwrap())
    }

    #[test]
    fn calibration_frames_kept_for_the_run_give_the_same_caches() {
        let one = {
            let f = plume_frame(&PlumeParams::small(), 1);
            frame_bytes(&f)
        };
        // every frame read twice: once calibrating (last to first), once running
        let (base, reads, cal) = target_run(0, 1..=6, None);
        assert_eq!(reads, [6, 5, 4, 3, 2, 1, 1, 2, 3, 4, 5, 6]);
        assert!(cal.candidates > 300, "{cal:?}");
        assert_eq!(
            base.iter().map(|w| w.0).collect::<Vec<_>>(),
            [1, 2, 3, 4, 5, 6]
        );
        assert!(base[5].1.len() > 100);
        // a budget of 2.5 frames keeps frames 1 and 2; a large one every frame
        for (keep, again) in [(one * 5 / 2, vec![3, 4, 5, 6]), (one * 100, vec![])] {
            let (w, reads, c) = target_run(keep, 1..=6, None);
            assert_eq!(c, cal);
            let mut want = vec![6, 5, 4, 3, 2, 1];
            want.extend(again);
            assert_eq!(reads, want, "keep {keep}");
            assert_eq!(w, base, "keep {keep}");
        }
    }

    #[test]
    fn chunked_target_runs_keep_only_their_own_frames() {
        let one = frame_bytes(&plume_frame(&PlumeParams::small(), 1));
        let (base, _, cal) = target_run(0, 1..=6, None);
        let dir = tempfile::tempdir().unwrap();
        let mut all = Vec::new();
        for (index, reads_want) in [
            (1, vec![4, 5, 6, 3, 2, 1, 3]),
            (2, vec![1, 2, 3, 6, 5, 4, 3, 6]),
        ] {
            let c = Chunk { index, count: 2 };
            let (w, reads, c2) = target_run(one * 2, 1..=6, Some((c, dir.path())));
            assert_eq!(c2, cal);
            // chunk 2 re-reads frame 3 (the previous frame of its resume point)
            assert_eq!(reads, reads_want, "chunk {index}");
            all.extend(w);
        }
        assert_eq!(all, base);
    }

    #[test]
    fn a_resume_matches_a_key_whose_floats_went_through_json_text() {
        // serde_json's default parser reads this f32 amount's f64 back one ulp off
        let dir = tempfile::tempdir().unwrap();
        let pp = PlumeParams::small();
        let spec = |resume: bool| {
            let mut s = physics_spec();
            s.neural.amount = 0.018_397_987;
            s.checkpoint = Some(dir.path().to_path_buf());
            s.resume = resume;
            s
        };
        let mut a =
            Session::with_io(spec(false), frames(1..=2), Box::new(Plume(pp, None)), None).unwrap();
        a.run(&Quiet).unwrap();
        let mut b =
            Session::with_io(spec(true), frames(3..=4), Box::new(Plume(pp, None)), None).unwrap();
        let r = b.run(&Quiet).unwrap();
        assert_eq!(r.stats.iter().map(|s| s.frame).collect::<Vec<_>>(), [3, 4]);
        // a real difference is still named
        let mut c = spec(true);
        c.neural.amount = 0.5;
        let mut c = Session::with_io(c, frames(3..=4), Box::new(Plume(pp, None)), None).unwrap();
        let e = c.run(&Quiet).unwrap_err();
        assert!(
            matches!(&e, Error::Param { field, .. } if field == "amount"),
            "{e}"
        );
    }
}
