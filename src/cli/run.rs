//! `fireflakes run`: read a fire sequence, spawn and move flakes, write a cache per frame.
//!
//! The run's flags are defined once, in groups that `run`, `calibrate` and `farm` flatten as they
//! need them: [`InputArgs`] (the fire sequence and how it is read), [`NeuralArgs`] (the neural
//! method's amount and model), [`PhysicsArgs`] (the physics method's birth and motion), [`FlakeArgs`]
//! (seed, time, spawn attributes, deaths, domain) and [`OutputArgs`] (caches, checkpoints,
//! statistics: `run` only).

use super::choice::choice;
use super::gridargs::GridArgs;
use super::value;
use super::{Progress, ProgressMode};
use anyhow::Context;
use fireflakes::advect::MotionParams;
use fireflakes::ember::emission::Keys;
use fireflakes::emit::{FirstFrame, PhysicsBirth, SpawnParams};
use fireflakes::grids::{EmberInputs, GridSource};
use fireflakes::input::{FireInput, Units};
use fireflakes::limits;
use fireflakes::math::{parse_box, parse_floats};
use fireflakes::neural::{AshMotion, BirthMode, InputPolicy, NanPolicy};
use fireflakes::nn::{Kernel, Model};
use fireflakes::pipeline::{Bounds, Params, VelocityUnit};
use fireflakes::sequence::Missing;
use fireflakes::session::{
    Chunk, Control, DeathsExplicit, Event, Method, ModelSource, NeuralSpec, Observer, OutputSpec,
    RunSpec, Session,
};
use fireflakes::source::{Given, Source, SourceRequest, UpAxis};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;

fn parse_vec3(s: &str) -> Result<[f32; 3], String> {
    parse_floats::<3>(s, "x,y,z")
}

fn parse_amount(s: &str) -> Result<Keys, String> {
    Keys::parse(s, "amount").map_err(|e| match e {
        fireflakes::Error::Param { msg, .. } => msg,
        e => e.to_string(),
    })
}

fn parse_bounds(s: &str) -> Result<Bounds, String> {
    parse_box(s).map(|(min, max)| Bounds { min, max })
}

/// The fire sequence and how it is read (run, calibrate, farm).
#[derive(clap::Args, Debug, Clone)]
#[command(next_help_heading = "Input")]
pub struct InputArgs {
    /// Input fire sequence, e.g. 'fire.$F4.vdb' (frame tokens $F, $F4, ####, %04d, @), or one .vdb.
    #[arg(long, value_name = "PATTERN")]
    pub input: String,
    /// Frames to run, default every frame of the input on disk. Syntax: A-B (inclusive), A-BxS
    /// (every S-th frame from A), single frames and lists A,B,C-D, negative frames -5--1.
    #[arg(long, value_parser = value::frame_list, value_name = "LIST", allow_hyphen_values = true)]
    pub frames: Option<String>,
    /// What to do with requested frames that are not on disk.
    #[arg(long, value_parser = choice::<Missing>(), default_value = "error")]
    pub missing: Missing,
    #[command(flatten)]
    pub grid: GridArgs,
    /// Which solver wrote the input: sets grid names, velocity and time units, the temperature
    /// scale and the up axis. `auto` recognises it from metadata and grids and measures the
    /// velocity and temperature scales from the data; the flags below override it.
    #[arg(long, value_parser = choice::<Source>(), default_value = "auto")]
    pub source: Source,
    /// Refuse to run (exit 2) when the data contradicts the units by more than 3×, or the run's
    /// step (fps, time scale, substeps) is not the one the neural model was trained at (default:
    /// warn).
    #[arg(long)]
    pub strict: bool,
    /// Unit of the input velocity grid (default: from --source).
    #[arg(long, value_parser = choice::<VelocityUnit>())]
    pub velocity_unit: Option<VelocityUnit>,
    /// Solver time units per frame, for --velocity-unit voxels-per-time-unit (mantaflow's dt;
    /// dimensionless; default: measured from the data, else 1).
    #[arg(long, value_parser = value::f32_in(limits::TIME_UNITS_PER_FRAME), value_name = "UNITS")]
    pub time_units_per_frame: Option<f32>,
    /// Extra factor on the input velocity, after the unit conversion (dimensionless; default:
    /// measured from the data for sources whose magnitude is unknown, else 1).
    #[arg(long, value_parser = value::f32_in(limits::FINITE), value_name = "FACTOR")]
    pub velocity_scale: Option<f32>,
    /// Factor on the input temperature, dimensionless (default: from --source, or measured: the
    /// burning voxels' 95th percentile mapped onto the built-in solver's; mantaflow heat ≈ 1.4).
    #[arg(long, value_parser = value::f32_in(limits::FINITE), value_name = "FACTOR")]
    pub temperature_scale: Option<f32>,
    /// Factor on the input density (dimensionless).
    #[arg(long, value_parser = value::f32_in(limits::FINITE), value_name = "FACTOR", default_value_t = 1.0)]
    pub density_scale: f32,
    /// NaN/Inf voxels in the input: error (naming file, grid, voxel) or replace with zero.
    #[arg(long, value_parser = choice::<NanPolicy>(), default_value = "error")]
    pub nan: NanPolicy,
    /// Frames per second of the sequence (frames/s; default: the input's fireflakes_fps
    /// metadata, else 24).
    #[arg(long, value_parser = value::f32_in(limits::FPS), value_name = "FPS")]
    pub fps: Option<f32>,
}

impl InputArgs {
    /// The library's description of the input.
    pub fn fire_input(&self) -> anyhow::Result<FireInput> {
        let mut input = FireInput::new(self.input.clone());
        if let Some(f) = &self.frames {
            input = input.with_frame_list(f)?;
        }
        input.missing = self.missing;
        input.names = self.grid.names();
        input.bbox = self.grid.bbox;
        input.max_voxels = self.grid.max_voxels;
        input.units = Units {
            velocity_unit: self.velocity_unit.unwrap_or_default(),
            time_units_per_frame: self.time_units_per_frame.unwrap_or(1.0),
            velocity_scale: self.velocity_scale.unwrap_or(1.0),
        };
        input.policy = InputPolicy {
            temperature_scale: self.temperature_scale.unwrap_or(1.0),
            density_scale: self.density_scale,
            nan: self.nan,
        };
        input.fps = self.fps();
        input.source = Some(self.source_request(false));
        Ok(input)
    }

    /// The --fps flag, or 24 until the source detection reads the input's metadata.
    pub fn fps(&self) -> f32 {
        self.fps.unwrap_or(24.0)
    }

    /// What the user fixed, for the source detection; `up_direction`: `--up` was given.
    pub fn source_request(&self, up_direction: bool) -> SourceRequest {
        SourceRequest {
            source: self.source,
            strict: self.strict,
            given: Given {
                velocity_unit: self.velocity_unit,
                time_units_per_frame: self.time_units_per_frame,
                velocity_scale: self.velocity_scale,
                temperature_scale: self.temperature_scale,
                fps: self.fps,
                up_direction,
                names: self.grid.user_names(),
            },
        }
    }
}

/// The neural method's settings (run, calibrate, farm).
#[derive(clap::Args, Debug, Clone)]
#[command(next_help_heading = "Neural method")]
pub struct NeuralArgs {
    /// The model file (.safetensors from `fireflakes train`); default: the built-in model.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// The artist's amount (dimensionless): neural TH in [0, 1] (a classified birth survives if
    /// r ≤ TH), physics a factor ≥ 0 on the birth chance; keyframes 'F:V,F:V' (e.g.
    /// '1:0.05,48:0.3') are linear between keys and held outside.
    #[arg(long, value_name = "TH|F:V,…", value_parser = parse_amount, default_value = "1")]
    pub amount: Keys,
    /// Calibrate --amount so the run's frames give exactly N births in total (flakes).
    #[arg(long, value_name = "N")]
    pub target_count: Option<u64>,
    /// How p(born) becomes a birth.
    #[arg(long, value_parser = choice::<BirthMode>(), default_value = "classifier")]
    pub birth_mode: BirthMode,
    /// p(born) threshold of --birth-mode classifier, a probability in [0, 1] (default: the
    /// model's).
    #[arg(long, value_parser = value::f32_in(limits::OPEN_UNIT), value_name = "P")]
    pub birth_threshold: Option<f32>,
    /// Prior π of --birth-mode prior, a probability in (0, 1) (default: the model's birth_prior).
    #[arg(long, value_parser = value::f32_in(limits::OPEN_UNIT), value_name = "P")]
    pub birth_prior: Option<f32>,
    /// Who moves a flake that has gone out (ash, under the ember life cycle): the network, as
    /// it moves burning flakes (its training never saw ash), or the physics method's own
    /// integrator (drag, lift, gravity), at ≈ +25 % CPU and one more field (32 B per voxel) on
    /// frames with ash (docs/neural.md).
    #[arg(long, value_parser = choice::<AshMotion>(), default_value = "network")]
    pub ash_motion: AshMotion,
    #[command(flatten)]
    pub kernel: KernelArgs,
}

/// The neural kernel choice (run, calibrate, farm, bench).
#[derive(clap::Args, Debug, Clone)]
pub struct KernelArgs {
    /// The velocity modifier's kernel path. The run key, checkpoints and --stats record the path
    /// it resolves to (amx, f32 or scalar): a resume on another path is refused. Same machine and
    /// kernel → same bytes for any thread count and chunking; across CPU models only f32 and
    /// scalar give the same bytes (docs/networks.md).
    #[arg(long, value_parser = choice::<Kernel>(), default_value = "auto")]
    pub kernel: Kernel,
}

impl NeuralArgs {
    /// The keyframed amount, `None` when constant (then it is `NeuralSpec::amount`).
    fn keys(&self) -> Option<Keys> {
        (!self.amount.is_constant()).then(|| self.amount.clone())
    }

    fn spec(&self) -> NeuralSpec {
        NeuralSpec {
            model: match &self.model {
                Some(p) => ModelSource::File(p.clone()),
                None => ModelSource::Embedded,
            },
            mode: self.birth_mode,
            ash_motion: self.ash_motion,
            kernel: self.kernel.kernel,
            threshold: self.birth_threshold,
            prior: self.birth_prior,
            // keyed: the keys are the per-frame factor and TH scales them (1 uncalibrated)
            amount: if self.amount.is_constant() {
                self.amount.at(0)
            } else {
                1.0
            },
            target_count: self.target_count,
        }
    }
}

/// The physics method's births and forces (run, farm).
#[derive(clap::Args, Debug, Clone)]
#[command(next_help_heading = "Physics method")]
pub struct PhysicsArgs {
    /// Minimum fire temperature of an emitting voxel (temperature units of the input).
    #[arg(long, value_parser = value::f32_in(limits::NOT_NAN), value_name = "T", default_value_t = PhysicsBirth::default().birth_temperature)]
    pub birth_temperature: f32,
    /// Minimum |ΔE| since the previous frame, E = ρ(½|u|² + c_T·T) (density × (world/s)²).
    #[arg(long, value_parser = value::f32_in(limits::NOT_NAN), value_name = "E", default_value_t = PhysicsBirth::default().birth_energy)]
    pub birth_energy: f32,
    /// Expected births per qualifying voxel per frame (flakes; a probability when ≤ 1).
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "N", default_value_t = PhysicsBirth::default().birth_chance)]
    pub birth_chance: f32,
    /// c_T: weight of the temperature in the energy, (world/s)² per temperature unit.
    #[arg(long, value_parser = value::f32_in(limits::FINITE), value_name = "C", default_value_t = PhysicsBirth::default().c_temperature)]
    pub birth_energy_temperature_weight: f32,
    /// Energy change of the first frame of the run (no previous frame).
    #[arg(long, value_parser = choice::<FirstFrame>(), default_value = "empty")]
    pub first_frame: FirstFrame,
    /// Linear (Stokes) flow coupling, 1/s.
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "RATE", default_value_t = MotionParams::default().c_flow)]
    pub c_flow: f32,
    /// Quadratic drag, 1/world unit.
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "C", default_value_t = MotionParams::default().c_drag)]
    pub c_drag: f32,
    /// Lift c_lift·t·(v × ω), per temperature unit.
    #[arg(long, value_parser = value::f32_in(limits::FINITE), value_name = "C", default_value_t = MotionParams::default().c_lift)]
    pub c_lift: f32,
    /// Buoyancy, world units/s² per temperature unit.
    #[arg(long, value_parser = value::f32_in(limits::FINITE), value_name = "C", default_value_t = MotionParams::default().c_buoy)]
    pub c_buoy: f32,
    /// Up direction x,y,z (world axes; normalised; default: the source's up axis, 0,1,0 or 0,0,1).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    pub up: Option<[f32; 3]>,
}

/// Flake settings of both methods: seed, time, heat, spawn attributes, deaths, domain (run, farm).
#[derive(clap::Args, Debug, Clone)]
#[command(next_help_heading = "Flakes")]
pub struct FlakeArgs {
    /// Seed of every random decision (any unsigned 64-bit integer).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulated seconds per real second (dimensionless; 0.5: slow motion).
    #[arg(long, value_parser = value::f32_in(limits::TIME_SCALE), value_name = "FACTOR", default_value_t = 1.0)]
    pub time_scale: f32,
    /// Rate at which a flake heats towards the fire temperature, 1/s.
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "RATE", default_value_t = MotionParams::default().heat_rate)]
    pub heat_rate: f32,
    /// Rate of radiative cooling, 1/s.
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "RATE", default_value_t = MotionParams::default().cool_rate)]
    pub cool_rate: f32,
    /// Advection substeps per frame (neural default: the model's training value, else 4).
    #[arg(long, value_parser = value::u32_in(limits::SUBSTEPS), value_name = "N")]
    pub substeps: Option<u32>,
    /// Flakes slower than this die, world units/s [default: a learned model's fitted value, else
    /// 0.05].
    #[arg(long, value_parser = value::f32_in(limits::NON_NEGATIVE), value_name = "SPEED")]
    pub min_speed: Option<f32>,
    /// Longest flake life, seconds ('inf': no limit) [default: a learned model's fitted value,
    /// else 3].
    #[arg(long, value_parser = value::f32_in(limits::MAX_AGE), value_name = "SECONDS")]
    pub max_age: Option<f32>,
    /// Relative spread of the life, 0..1 (dimensionless): life = max_age·(1 − spread·U)
    /// [default: a learned model's fitted value, else 0.5].
    #[arg(long, value_parser = value::f32_in(limits::UNIT), value_name = "SPREAD")]
    pub life_spread: Option<f32>,
    /// Median flake radius, world units (default: 0.1 × voxel size).
    #[arg(long, value_parser = value::f32_in(limits::POSITIVE_SCALE), value_name = "RADIUS")]
    pub pscale: Option<f32>,
    /// Log-normal spread of the radius (σ of ln radius, dimensionless).
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "SIGMA", default_value_t = SpawnParams::default().pscale_spread)]
    pub pscale_spread: f32,
    /// World box xmin,ymin,zmin,xmax,ymax,zmax (world units) outside which flakes die (default:
    /// the frame's box).
    #[arg(long, value_name = "BOX", value_parser = parse_bounds, allow_hyphen_values = true)]
    pub domain: Option<Bounds>,
    /// Voxels added around the frame's box when --domain is not given (voxels) [default: a
    /// learned model's fitted value, else 0].
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), value_name = "VOXELS")]
    pub domain_padding: Option<f32>,
}

/// Where a run's results go (run only).
#[derive(clap::Args, Debug, Clone)]
#[command(next_help_heading = "Output")]
pub struct OutputArgs {
    /// Output cache pattern, e.g. 'flakes/fl.$F4.bgeo'; the extension picks the format (.bgeo,
    /// .bgeo.gz, .geo, .geo.gz, .ply, .usda, .vdb). A .usda without a frame token is one animated
    /// layer (time samples per frame).
    #[arg(long, value_name = "PATTERN", alias = "out")]
    pub output: Option<String>,
    /// Also write a colour per flake (ember ramp of the temperature).
    #[arg(long)]
    pub with_cd: bool,
    /// Up axis of the caches (default: the input's, from --source): the USD layer declares it,
    /// and the flakes are turned a quarter about X when it differs from the input's (positions,
    /// velocities, w; orient composed with the turn).
    #[arg(long, value_parser = choice::<UpAxis>())]
    pub up_axis: Option<UpAxis>,
    /// PLY output as `format ascii 1.0` instead of binary little-endian.
    #[arg(long)]
    pub ply_ascii: bool,
    /// Write the flake state after every frame to DIR (for --resume).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: Option<PathBuf>,
    /// Continue from the checkpoint in --checkpoint DIR: it must hold the frame before the first
    /// frame to run (or one of the run's frames: a retry continues after the last frame written),
    /// written with the same settings and input; else exit 2 ("no checkpoint for frame N in DIR",
    /// or the setting that differs).
    #[arg(long, requires = "checkpoint")]
    pub resume: bool,
    /// Like --resume, but start from the first frame when DIR holds no checkpoint (only for a run
    /// that starts at the first frame: not for --chunk K/N with K > 1).
    #[arg(long, requires = "checkpoint", conflicts_with = "resume")]
    pub resume_or_start: bool,
    /// Run only part K of N of the frames (contiguous parts, sizes differing by at most one); the
    /// farm jobs run `--frames LIST --chunk K/N` for K = 1..N, each K > 1 with --resume.
    #[arg(long, value_name = "K/N")]
    pub chunk: Option<String>,
    /// Write per-frame statistics (born, died, alive, mean speed, timings) as JSON
    /// (docs/json.md, fireflakes.stats/1).
    #[arg(long, value_name = "FILE")]
    pub stats: Option<PathBuf>,
    /// Frames the reader may have read ahead beyond the next one (0-8): each holds one frame's
    /// fire arrays in memory (4 bytes × 5-7 grids per voxel: 22 MB at 65×130×130, 670 MB at
    /// 256×512×256); 1 keeps both cores busy while reads and frames vary in length, 0 holds the
    /// least memory. The results do not depend on it.
    #[arg(long, value_name = "FRAMES", default_value_t = fireflakes::session::READ_AHEAD,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new()
              .range(0..=fireflakes::session::READ_AHEAD_MAX as u64))]
    pub read_ahead: usize,
}

/// Everything `fireflakes run` takes.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Which method makes the flakes.
    #[arg(long, value_parser = choice::<Method>(), default_value = "neural", help_heading = "Method")]
    pub method: Method,
    #[command(flatten)]
    pub neural: NeuralArgs,
    /// Take --amount from a calibration file (fireflakes.calibration/1 JSON, written by
    /// `calibrate --output FILE`; the farm jobs' Calibrate step writes it once for every chunk).
    #[arg(
        long,
        value_name = "FILE",
        conflicts_with_all = ["amount", "target_count"],
        help_heading = "Neural method"
    )]
    pub amount_from: Option<PathBuf>,
    #[command(flatten)]
    pub physics: PhysicsArgs,
    #[command(flatten)]
    pub flakes: FlakeArgs,
    #[command(flatten)]
    pub output: OutputArgs,
    #[command(flatten)]
    pub ember: super::ember::EmberArgs,
}

/// The largest calibration file read.
const MAX_CALIBRATION_BYTES: u64 = 1 << 20;

/// The `amount` of a fireflakes.calibration/1 file (checked: the schema, a number in [0, 1]).
/// `amount_bits` (the f32's bits, when present) gives it exactly: a decimal read through f64 could
/// round to a neighbouring f32, and the run would then differ from one with `--target-count`.
pub fn read_calibration(path: &Path) -> anyhow::Result<f32> {
    use std::io::Read;
    let what = || format!("--amount-from {}", path.display());
    let mut text = String::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX_CALIBRATION_BYTES).read_to_string(&mut text))
        .with_context(what)?;
    let doc: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("not a calibration file (JSON: {e})"))
        .with_context(what)?;
    if doc["schema"] != "fireflakes.calibration/1" {
        anyhow::bail!(
            "{}: not a calibration file (schema {}, expected \"fireflakes.calibration/1\")",
            what(),
            doc["schema"]
        );
    }
    match doc["amount"].as_f64() {
        Some(a) if (0.0..=1.0).contains(&a) => match doc.get("amount_bits") {
            None => Ok(a as f32),
            Some(b) => match b.as_u64().and_then(|b| u32::try_from(b).ok()) {
                Some(bits) if (f32::from_bits(bits) as f64 - a).abs() <= 1e-6 * a.max(1e-3) => {
                    Ok(f32::from_bits(bits))
                }
                _ => anyhow::bail!(
                    "{}: \"amount_bits\" {b} is not the bits of \"amount\" {a} (edit both or remove amount_bits)",
                    what()
                ),
            },
        },
        _ => anyhow::bail!(
            "{}: \"amount\" is {}, expected a number in [0, 1]",
            what(),
            doc["amount"]
        ),
    }
}

/// The method-independent parameters of the flags (seed, time, spawn, deaths, domain).
fn params(input: &InputArgs, f: &FlakeArgs, ember: fireflakes::ember::EmberParams) -> Params {
    Params {
        seed: f.seed,
        fps: input.fps(),
        time_scale: f.time_scale,
        substeps: f.substeps.unwrap_or(Params::default().substeps),
        min_speed: f.min_speed.unwrap_or(Params::default().min_speed),
        spawn: SpawnParams {
            pscale: f.pscale,
            pscale_spread: f.pscale_spread,
            max_age: f.max_age.unwrap_or(SpawnParams::default().max_age),
            life_spread: f.life_spread.unwrap_or(SpawnParams::default().life_spread),
        },
        domain: f.domain,
        domain_padding: f.domain_padding.unwrap_or(0.0),
        ember,
        // the session copies the run's motion coefficients here
        motion: MotionParams::default(),
    }
}

/// Which death rules the flags set (a learned model's fitted rules fill the others).
fn deaths_explicit(f: &FlakeArgs) -> DeathsExplicit {
    DeathsExplicit {
        max_age: f.max_age.is_some(),
        life_spread: f.life_spread.is_some(),
        min_speed: f.min_speed.is_some(),
        domain_padding: f.domain_padding.is_some() || f.domain.is_some(),
    }
}

impl RunArgs {
    /// The library's description of the run these flags ask for (checked by the library).
    pub fn spec(&self) -> anyhow::Result<RunSpec> {
        let p = &self.physics;
        let o = &self.output;
        let mut input = self.input.fire_input()?;
        input.source = Some(self.input.source_request(p.up.is_some()));
        let spec = RunSpec {
            input,
            output: o.output.as_ref().map(|pat| OutputSpec {
                pattern: pat.clone(),
                ply_ascii: o.ply_ascii,
                with_cd: o.with_cd,
                up_axis: o.up_axis,
            }),
            method: self.method,
            neural: NeuralSpec {
                amount: match &self.amount_from {
                    Some(p) => read_calibration(p)?,
                    None => self.neural.spec().amount,
                },
                ..self.neural.spec()
            },
            birth: PhysicsBirth {
                birth_temperature: p.birth_temperature,
                birth_energy: p.birth_energy,
                birth_chance: p.birth_chance,
                c_temperature: p.birth_energy_temperature_weight,
                first_frame: p.first_frame,
            },
            motion: MotionParams {
                c_flow: p.c_flow,
                c_drag: p.c_drag,
                c_lift: p.c_lift,
                c_buoy: p.c_buoy,
                up: p.up.unwrap_or([0.0, 1.0, 0.0]),
                heat_rate: self.flakes.heat_rate,
                cool_rate: self.flakes.cool_rate,
            },
            params: params(&self.input, &self.flakes, self.ember.params()),
            substeps_explicit: self.flakes.substeps.is_some(),
            deaths_explicit: deaths_explicit(&self.flakes),
            checkpoint: o.checkpoint.clone(),
            resume: o.resume || o.resume_or_start,
            start_if_no_checkpoint: o.resume_or_start,
            chunk: o.chunk.as_deref().map(Chunk::parse).transpose()?,
            stats: o.stats.clone(),
            read_ahead: o.read_ahead,
            ember: EmberInputs {
                collision: self.ember.collision.clone(),
                mask: self.ember.emit_mask.clone(),
                amount: self.neural.keys(),
            },
        };
        spec.validate()?;
        Ok(spec)
    }
}

/// The model of `--model`, or the built-in one.
pub fn load_model(path: Option<&Path>) -> anyhow::Result<Model> {
    match path {
        Some(p) => Ok(Model::load(p).with_context(|| format!("--model {}", p.display()))?),
        None => Ok(Model::embedded_default()),
    }
}

/// Everything `fireflakes calibrate` takes: the input, the neural settings, the seed and time.
#[derive(clap::Args, Debug, Clone)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub input: InputArgs,
    #[command(flatten)]
    pub neural: NeuralArgs,
    /// Seed of every random decision (must be the run's).
    #[arg(long, default_value_t = 0, help_heading = "Flakes")]
    pub seed: u64,
    /// Simulated seconds per real second (dimensionless; must be the run's).
    #[arg(
        long,
        value_parser = value::f32_in(limits::TIME_SCALE),
        value_name = "FACTOR",
        default_value_t = 1.0,
        help_heading = "Flakes"
    )]
    pub time_scale: f32,
    /// The run's emission mask, if it has one (embers; see `run --emit-mask`).
    #[arg(long, value_name = "FILE.vdb[:GRID]", value_parser = super::ember::parse_source, help_heading = "Embers")]
    pub emit_mask: Option<GridSource>,
    /// Print JSON (docs/json.md, fireflakes.calibration/1).
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON (fireflakes.calibration/1) to FILE, atomically, for `run --amount-from
    /// FILE`.
    #[arg(long, value_name = "FILE", alias = "out")]
    pub output: Option<PathBuf>,
}

impl CalibrateArgs {
    /// The run a calibration belongs to (no output, no checkpoint).
    pub fn spec(&self) -> anyhow::Result<RunSpec> {
        let mut spec = RunSpec::new(self.input.fire_input()?);
        spec.neural = self.neural.spec();
        spec.params.seed = self.seed;
        spec.params.fps = self.input.fps();
        spec.params.time_scale = self.time_scale;
        spec.ember.amount = self.neural.keys();
        spec.ember.mask = self.emit_mask.clone();
        spec.validate()?;
        Ok(spec)
    }
}

/// `fireflakes calibrate`: print the --amount giving --target-count births over the frames.
pub fn calibrate_cmd(a: &CalibrateArgs) -> anyhow::Result<ExitCode> {
    if a.neural.target_count.is_none() {
        anyhow::bail!("--target-count: required by calibrate");
    }
    let c = Session::new(a.spec()?)?
        .calibrate()?
        .expect("a target count was given");
    let doc = serde_json::json!({"schema": "fireflakes.calibration/1", "amount": c.amount, "amount_bits": c.amount.to_bits(), "target_count": c.target, "candidates": c.candidates, "births": c.births});
    if let Some(p) = &a.output {
        fireflakes::atomic::write_bytes(p, format!("{doc}\n").as_bytes())
            .with_context(|| format!("--output {}", p.display()))?;
    }
    if a.json {
        println!("{doc}");
    } else {
        println!("amount {:?}", c.amount);
        eprintln!(
            "{} classified births over the frames; --amount {:?} keeps {}",
            c.candidates, c.amount, c.births
        );
    }
    Ok(ExitCode::SUCCESS)
}
/// Progress and messages of a run on the terminal.
struct Terminal {
    mode: ProgressMode,
    bar: Mutex<Option<Progress>>,
}

impl Observer for Terminal {
    fn on_event(&self, e: &Event<'_>) -> Control {
        match e {
            Event::Calibrated {
                target,
                amount,
                candidates,
            } => eprintln!(
                "--target-count {target}: --amount {amount:?} ({candidates} classified births)"
            ),
            Event::Resumed {
                after_frame,
                flakes,
                frames_left,
            } => eprintln!(
                "resuming after frame {after_frame} ({flakes} flakes, {frames_left} frames left)"
            ),
            Event::Started { frames } => {
                *self.bar.lock().unwrap() = Some(Progress::new(self.mode, *frames as u64, "frames"))
            }
            Event::Frame { stats, .. } => {
                if let Some(b) = self.bar.lock().unwrap().as_mut() {
                    b.inc(&format!(
                        "frame {} born {} alive {}",
                        stats.frame, stats.born, stats.alive
                    ));
                }
            }
        }
        Control::Continue
    }
}

pub fn run(args: &RunArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    if args.output.output.is_none() {
        anyhow::bail!("--output: required");
    }
    // the source measurement, when the units do not depend on it, on the frames the run reads
    // (its warnings after the run)
    let mut session = Session::new_deferring(args.spec()?)?;
    let mut warned = false;
    let mut line = String::new();
    if let Some(d) = &session.spec().input.detection {
        line = d.line();
        eprintln!("{line}");
        for w in &d.warnings {
            eprintln!("warning: {w}");
            warned = true;
        }
    }
    for w in session.warnings() {
        eprintln!("warning: {w}");
    }
    let term = Terminal {
        mode: progress,
        bar: Mutex::new(None),
    };
    let result = session.run(&term);
    if let Some(b) = term.bar.lock().unwrap().take() {
        b.finish();
    }
    let report = result?;
    if let Some(d) = &session.spec().input.detection {
        // what the measurement on the run's frames added (the measured speed)
        if d.line() != line {
            eprintln!("{}", d.line());
        }
        for w in d.warnings.iter().filter(|_| !warned) {
            eprintln!("warning: {w}");
        }
    }
    eprint!("{}", report.summary());
    Ok(ExitCode::SUCCESS)
}
#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn parse(extra: &[&str]) -> RunArgs {
        let mut v = vec![
            "fireflakes",
            "run",
            "--input",
            "a.$F4.vdb",
            "--output",
            "b.$F4.ply",
        ];
        v.extend_from_slice(extra);
        match crate::cli::Cli::try_parse_from(v).unwrap().command {
            crate::cli::Command::Run(a) => *a,
            _ => unreachable!(),
        }
    }

    #[test]
    fn the_default_preset_is_ember_and_paper_turns_every_term_off() {
        use fireflakes::ember::EmberParams;
        let e = parse(&[]).spec().unwrap().params.ember;
        assert_eq!(e, EmberParams::ember());
        assert!(e.extinguish_temperature == 0.2 && e.tumble && e.burn_rate > 0.0);
        // the library's run has the same default as the command line
        let lib = RunSpec::new(fireflakes::input::FireInput::new("a.$F4.vdb"));
        assert_eq!(lib.params.ember, e);
        let p = parse(&["--preset", "paper"]).spec().unwrap().params.ember;
        assert!(p.is_paper(), "{p:?}");
        // a flag overrides the preset it is given with
        let t = parse(&["--preset", "paper", "--tumble", "on"]);
        assert!(t.spec().unwrap().params.ember.tumble);
        let t = parse(&["--tumble", "off"]).spec().unwrap().params.ember;
        assert!(!t.tumble && t.extinguish_temperature == 0.2);
        // the run key's `params.ember` is the preset's flag
        assert_eq!(crate::cli::flag_for("ember").as_deref(), Some("--preset"));
    }

    #[test]
    fn flags_become_validated_params() {
        let a = parse(&[
            "--up",
            "0,0,2",
            "--max-age",
            "inf",
            "--domain",
            "-1,-1,-1,1,2,3",
            "--birth-chance",
            "2.5",
        ]);
        let spec = a.spec().unwrap();
        let (p, b, m) = (spec.params, spec.birth, spec.motion);
        assert_eq!(m.up, [0.0, 0.0, 2.0]);
        assert!(p.spawn.max_age.is_infinite());
        assert_eq!(p.domain.unwrap().max, [1.0, 2.0, 3.0]);
        assert_eq!(b.birth_chance, 2.5);
        assert_eq!(
            b,
            PhysicsBirth {
                birth_chance: 2.5,
                ..PhysicsBirth::default()
            }
        );
        let e = parse(&["--up", "0,0,0"]).spec().unwrap_err();
        assert_eq!(
            crate::cli::describe(&e),
            "--up: must be a finite, non-zero vector"
        );
        // the parser refuses a negative drag before the library sees it, naming the flag
        let Err(e) = crate::cli::Cli::try_parse_from([
            "fireflakes",
            "run",
            "--input",
            "a.$F4.vdb",
            "--output",
            "b.$F4.ply",
            "--c-drag=-1",
        ]) else {
            panic!("--c-drag=-1 must be refused");
        };
        let e = e.to_string();
        assert!(e.contains("--c-drag") && e.contains("≥ 0, got -1"), "{e}");
        assert!(parse_bounds("0,0,0,1,1").is_err());
        assert!(parse_vec3("1,nan,0").is_err());
    }
}
