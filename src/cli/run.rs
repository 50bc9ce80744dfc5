//! `fireflakes run`: read a fire sequence, spawn and move flakes, write a cache per frame.

// `!(x >= t)` is deliberate: NaN must fail every test.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use super::{Progress, ProgressMode};
use anyhow::Context;
use fireflakes::advect::{Advector, MotionParams, PhysicsAdvector};
use fireflakes::checkpoint::Checkpoint;
use fireflakes::emit::{EmitContext, Emitter};
use fireflakes::emit::{FirstFrame, PhysicsBirth, SpawnParams};
use fireflakes::field::FireFrame;
use fireflakes::flakes::Flakes;
use fireflakes::neural::{BirthMode, InputPolicy, NanPolicy, NeuralAdvector, NeuralBirth};
use fireflakes::nn::Model;
use fireflakes::pipeline::{self, Bounds, FrameStats, Params, State, VelocityUnit};
use fireflakes::sequence::{self, Missing, Sequence};
use fireflakes::vdb;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use super::gridargs::GridArgs;
use std::path::PathBuf;
use std::process::ExitCode;

/// Which method makes the flakes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The two MLPs of Choi et al. 2021 (docs/neural.md).
    Neural,
    /// The physically based simulation of Kim et al. 2017 (docs/physics.md).
    Physics,
}

fn parse_vec3(s: &str) -> Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([*a, *b, *c]),
        _ => Err(format!("expected three finite numbers x,y,z, got {s:?}")),
    }
}

fn parse_bounds(s: &str) -> Result<Bounds, String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
        return Err(format!(
            "expected six finite numbers xmin,ymin,zmin,xmax,ymax,zmax, got {s:?}"
        ));
    }
    Ok(Bounds {
        min: [v[0], v[1], v[2]],
        max: [v[3], v[4], v[5]],
    })
}

#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// Input fire sequence, e.g. 'fire.$F4.vdb' ($F, $F4, #### and %04d frame tokens).
    #[arg(long)]
    pub input: String,
    /// Output cache pattern; the extension picks the format (.bgeo, .bgeo.gz, .geo, .geo.gz, .ply,
    /// .usda, .vdb).
    #[arg(long)]
    pub output: Option<String>,
    /// Frame range A-B (inclusive); default: every frame of the input on disk.
    #[arg(long)]
    pub frames: Option<String>,
    #[arg(long, value_enum, default_value_t = Method::Neural)]
    pub method: Method,
    /// Neural: the model file (.safetensors from `fireflakes train`); default: the built-in model.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Neural: the artist's amount TH in [0, 1]: a classified birth survives if r ≤ TH.
    #[arg(long, default_value_t = 1.0)]
    pub amount: f32,
    /// Neural: calibrate --amount so the run's frames give exactly N births in total.
    #[arg(long, value_name = "N")]
    pub target_count: Option<u64>,
    /// Neural: how p(born) becomes a birth.
    #[arg(long, value_enum, default_value_t = BirthMode::Classifier)]
    pub birth_mode: BirthMode,
    /// Neural: p(born) threshold of --birth-mode classifier (default: the model's).
    #[arg(long)]
    pub birth_threshold: Option<f32>,
    /// Neural: prior π of --birth-mode prior (default: the model's birth_prior).
    #[arg(long)]
    pub birth_prior: Option<f32>,
    /// Factor on the input temperature (mantaflow heat 0..1.75: about 1.4).
    #[arg(long, default_value_t = 1.0)]
    pub temperature_scale: f32,
    /// Factor on the input density.
    #[arg(long, default_value_t = 1.0)]
    pub density_scale: f32,
    /// NaN/Inf voxels in the input: error (naming file, grid, voxel) or replace with zero.
    #[arg(long, value_enum, default_value_t = NanPolicy::Error)]
    pub nan: NanPolicy,
    /// Write the flake state after every frame to DIR (for --resume).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: Option<PathBuf>,
    /// Continue from the checkpoint in --checkpoint DIR (frames up to it are skipped; no checkpoint:
    /// start from scratch).
    #[arg(long, requires = "checkpoint")]
    pub resume: bool,
    /// Also write a colour per flake (ember ramp of the temperature).
    #[arg(long)]
    pub with_cd: bool,
    /// PLY output as `format ascii 1.0` instead of binary little-endian.
    #[arg(long)]
    pub ply_ascii: bool,
    /// Seed of every random decision.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames per second of the sequence.
    #[arg(long, default_value_t = 24.0)]
    pub fps: f32,
    /// Simulated seconds per real second (0.5: slow motion).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f32,
    /// Write per-frame statistics (born, died, alive, mean speed, timings) as JSON.
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// What to do with frames missing on disk.
    #[arg(long, value_enum, default_value_t = Missing::Error)]
    pub missing: Missing,
    #[command(flatten)]
    pub grid: GridArgs,

    /// Unit of the input velocity grid.
    #[arg(long, value_enum, default_value_t = VelocityUnit::WorldPerSecond)]
    pub velocity_unit: VelocityUnit,
    /// Solver time units per frame, for --velocity-unit voxels-per-time-unit (mantaflow's dt).
    #[arg(long, default_value_t = 1.0)]
    pub time_units_per_frame: f32,
    /// Extra factor on the input velocity (after the unit conversion).
    #[arg(long, default_value_t = 1.0)]
    pub velocity_scale: f32,

    /// Minimum fire temperature of an emitting voxel.
    #[arg(long, default_value_t = PhysicsBirth::default().birth_temperature)]
    pub birth_temperature: f32,
    /// Minimum |ΔE| since the previous frame, E = ρ(½|u|² + c_T·T).
    #[arg(long, default_value_t = PhysicsBirth::default().birth_energy)]
    pub birth_energy: f32,
    /// Expected births per qualifying voxel per frame (a probability when ≤ 1).
    #[arg(long, default_value_t = PhysicsBirth::default().birth_chance)]
    pub birth_chance: f32,
    /// c_T: weight of the temperature in the energy, (world/s)² per temperature unit.
    #[arg(long, default_value_t = PhysicsBirth::default().c_temperature)]
    pub birth_energy_temperature_weight: f32,

    /// Energy change of the first frame of the run (no previous frame).
    #[arg(long, value_enum, default_value_t = FirstFrame::Empty)]
    pub first_frame: FirstFrame,

    /// Linear (Stokes) flow coupling, 1/s.
    #[arg(long, default_value_t = MotionParams::default().c_flow)]
    pub c_flow: f32,
    /// Quadratic drag, 1/world unit.
    #[arg(long, default_value_t = MotionParams::default().c_drag)]
    pub c_drag: f32,
    /// Lift c_lift·t·(v × ω), per temperature unit.
    #[arg(long, default_value_t = MotionParams::default().c_lift)]
    pub c_lift: f32,
    /// Buoyancy, world units/s² per temperature unit.
    #[arg(long, default_value_t = MotionParams::default().c_buoy)]
    pub c_buoy: f32,
    /// Up direction x,y,z (normalised).
    #[arg(long, value_parser = parse_vec3, default_value = "0,1,0", allow_hyphen_values = true)]
    pub up: [f32; 3],
    /// Rate at which a flake heats towards the fire temperature, 1/s.
    #[arg(long, default_value_t = MotionParams::default().heat_rate)]
    pub heat_rate: f32,
    /// Rate of radiative cooling, 1/s.
    #[arg(long, default_value_t = MotionParams::default().cool_rate)]
    pub cool_rate: f32,
    /// Advection substeps per frame (neural default: the model's training value, else 4).
    #[arg(long)]
    pub substeps: Option<u32>,

    /// Flakes slower than this (world units/s) die.
    #[arg(long, default_value_t = Params::default().min_speed)]
    pub min_speed: f32,
    /// Longest flake life in seconds ('inf': no limit).
    #[arg(long, default_value_t = SpawnParams::default().max_age)]
    pub max_age: f32,
    /// Relative spread of the life (0..1): life = max_age·(1 − spread·U).
    #[arg(long, default_value_t = SpawnParams::default().life_spread)]
    pub life_spread: f32,
    /// Median flake radius in world units (default: 0.1 × voxel size).
    #[arg(long)]
    pub pscale: Option<f32>,
    /// Log-normal spread of the radius.
    #[arg(long, default_value_t = SpawnParams::default().pscale_spread)]
    pub pscale_spread: f32,
    /// World box xmin,ymin,zmin,xmax,ymax,zmax outside which flakes die (default: the frame's box).
    #[arg(long, value_parser = parse_bounds, allow_hyphen_values = true)]
    pub domain: Option<Bounds>,
    /// Voxels added around the frame's box when --domain is not given.
    #[arg(long, default_value_t = 0.0)]
    pub domain_padding: f32,
}

impl RunArgs {
    /// The library parameters these flags describe (validated).
    pub fn params(&self) -> anyhow::Result<(Params, PhysicsBirth, MotionParams)> {
        let params = Params {
            seed: self.seed,
            fps: self.fps,
            time_scale: self.time_scale,
            substeps: self.substeps.unwrap_or(Params::default().substeps),
            min_speed: self.min_speed,
            spawn: SpawnParams {
                pscale: self.pscale,
                pscale_spread: self.pscale_spread,
                max_age: self.max_age,
                life_spread: self.life_spread,
            },
            domain: self.domain,
            domain_padding: self.domain_padding,
        };
        params.validate()?;
        let up_len = (self.up[0].powi(2) + self.up[1].powi(2) + self.up[2].powi(2)).sqrt();
        if !(up_len > 0.0) {
            anyhow::bail!("--up: must not be the zero vector");
        }
        let finite = [
            ("--birth-chance", self.birth_chance),
            (
                "--birth-energy-temperature-weight",
                self.birth_energy_temperature_weight,
            ),
            ("--c-flow", self.c_flow),
            ("--c-drag", self.c_drag),
            ("--c-lift", self.c_lift),
            ("--c-buoy", self.c_buoy),
            ("--heat-rate", self.heat_rate),
            ("--cool-rate", self.cool_rate),
            ("--time-units-per-frame", self.time_units_per_frame),
            ("--velocity-scale", self.velocity_scale),
            ("--temperature-scale", self.temperature_scale),
            ("--density-scale", self.density_scale),
        ];
        for (flag, v) in finite {
            if !v.is_finite() {
                anyhow::bail!("{flag}: must be finite, got {v}");
            }
        }
        for (flag, v) in [
            ("--birth-chance", self.birth_chance),
            ("--c-flow", self.c_flow),
            ("--c-drag", self.c_drag),
            ("--heat-rate", self.heat_rate),
            ("--cool-rate", self.cool_rate),
        ] {
            if v < 0.0 {
                anyhow::bail!("{flag}: must be ≥ 0, got {v}");
            }
        }
        if !(self.time_units_per_frame > 0.0) {
            anyhow::bail!("--time-units-per-frame: must be > 0");
        }
        // NaN thresholds would silently emit nothing: refuse them (±∞ are allowed)
        for (flag, v) in [
            ("--birth-temperature", self.birth_temperature),
            ("--birth-energy", self.birth_energy),
        ] {
            if v.is_nan() {
                anyhow::bail!("{flag}: must be a number");
            }
        }
        let birth = PhysicsBirth {
            birth_temperature: self.birth_temperature,
            birth_energy: self.birth_energy,
            birth_chance: self.birth_chance,
            c_temperature: self.birth_energy_temperature_weight,
            first_frame: self.first_frame,
        };
        let motion = MotionParams {
            c_flow: self.c_flow,
            c_drag: self.c_drag,
            c_lift: self.c_lift,
            c_buoy: self.c_buoy,
            up: self.up.map(|x| x / up_len),
            heat_rate: self.heat_rate,
            cool_rate: self.cool_rate,
        };
        Ok((params, birth, motion))
    }
}

/// The model of `--model`, or the built-in one.
pub fn load_model(path: Option<&Path>) -> anyhow::Result<Model> {
    match path {
        Some(p) => Ok(Model::load(p).with_context(|| format!("--model {}", p.display()))?),
        None => Ok(default_model()),
    }
}

/// The built-in model (`models/default.safetensors`, embedded in the binary).
pub fn default_model() -> Model {
    Model::embedded_default()
}

/// Per-frame input statistics (for choosing --temperature-scale / velocity units).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct InputStats {
    pub frame: i64,
    pub max_temperature: f32,
    pub max_density: f32,
    /// Largest |velocity| in voxels per frame.
    pub max_speed_voxels_per_frame: f32,
}

fn input_stats(f: &FireFrame, dt: f32) -> InputStats {
    use rayon::prelude::*;
    let mx = |g: &[f32]| {
        g.par_chunks(1 << 16)
            .map(|c| c.iter().fold(0f32, |a, &b| a.max(b)))
            .reduce(|| 0.0, f32::max)
    };
    let n = f.len();
    let sp = (0..n.div_ceil(1 << 16))
        .into_par_iter()
        .map(|c| {
            let mut m = 0f32;
            for i in c << 16..((c + 1) << 16).min(n) {
                let s = f.vel[0][i].powi(2) + f.vel[1][i].powi(2) + f.vel[2][i].powi(2);
                m = m.max(s);
            }
            m
        })
        .reduce(|| 0.0, f32::max);
    InputStats {
        frame: f.frame,
        max_temperature: mx(&f.temperature),
        max_density: mx(&f.density),
        max_speed_voxels_per_frame: sp.sqrt() * dt / f.voxel_size() as f32,
    }
}

/// Everything a run needs, built from the flags.
pub struct Setup {
    pub params: Params,
    pub emitter: Box<dyn Emitter>,
    pub advector: Box<dyn Advector>,
    /// The parameters that shape the result, as text (checkpoint key).
    pub key: String,
    pub method: Method,
}

impl RunArgs {
    pub fn policy(&self) -> InputPolicy {
        InputPolicy {
            temperature_scale: self.temperature_scale,
            density_scale: self.density_scale,
            nan: self.nan,
        }
    }

    /// Read frame `f` from `path` with the grid names, unit conversion, NaN policy and scales.
    pub fn read_fire(&self, path: &Path, f: i64) -> fireflakes::Result<FireFrame> {
        let mut fire = vdb::read_frame(path, &self.grid.read_options(f))?;
        fire.frame = f;
        fireflakes::neural::apply_input_policy(&mut fire, path, &self.policy())?;
        let factor = pipeline::velocity_factor(
            self.velocity_unit,
            fire.voxel_size(),
            self.fps,
            self.time_units_per_frame,
            self.velocity_scale,
        );
        pipeline::scale_velocity(&mut fire, factor);
        Ok(fire)
    }

    /// The neural birth stage (amount not yet calibrated).
    pub fn neural_birth(&self, model: Arc<Model>) -> anyhow::Result<NeuralBirth> {
        let mut b = NeuralBirth::new(model);
        b.mode = self.birth_mode;
        if let Some(t) = self.birth_threshold {
            b.threshold = t;
        }
        if let Some(p) = self.birth_prior {
            b.prior = p;
        }
        b.amount = self.amount;
        b.validate()?;
        Ok(b)
    }

    pub fn setup(&self, amount: Option<f32>) -> anyhow::Result<Setup> {
        let (mut params, birth, motion) = self.params()?;
        let (emitter, advector): (Box<dyn Emitter>, Box<dyn Advector>) = match self.method {
            Method::Physics => (Box::new(birth), Box::new(PhysicsAdvector::new(motion))),
            Method::Neural => {
                let model = Arc::new(load_model(self.model.as_deref())?);
                if self.substeps.is_none() {
                    if let Some(s) = fireflakes::neural::model_substeps(&model) {
                        params.substeps = s;
                    }
                }
                let mut b = self.neural_birth(model.clone())?;
                if let Some(a) = amount {
                    b.amount = a;
                }
                let mut a = NeuralAdvector::new(model);
                a.heat_rate = motion.heat_rate;
                a.cool_rate = motion.cool_rate;
                (Box::new(b), Box::new(a))
            }
        };
        let key = serde_json::json!({
            "method": format!("{:?}", self.method),
            "params": params,
            "birth": birth,
            "motion": motion,
            "model": self.model,
            "amount": amount.unwrap_or(self.amount),
            "birth_mode": self.birth_mode,
            "birth_threshold": self.birth_threshold,
            "birth_prior": self.birth_prior,
            "policy": self.policy(),
            "velocity": [format!("{:?}", self.velocity_unit), self.time_units_per_frame.to_string(), self.velocity_scale.to_string()],
        })
        .to_string();
        Ok(Setup {
            params,
            emitter,
            advector,
            key,
            method: self.method,
        })
    }
}

/// The input frames of a run (resolved on disk).
fn input_frames(args: &RunArgs) -> anyhow::Result<Vec<(i64, PathBuf)>> {
    let input = Sequence::parse(&args.input).context("--input")?;
    let wanted = args
        .frames
        .as_deref()
        .map(sequence::parse_frames)
        .transpose()?;
    let sources = input.resolve(wanted.as_deref(), args.missing)?;
    if sources.is_empty() {
        anyhow::bail!("--input: no frames of {} found on disk", args.input);
    }
    Ok(sources.into_iter().map(|s| (s.frame, s.path)).collect())
}

/// `--target-count N`: one generator-only pass over the frames; the N-th smallest `Stream::Amount`
/// number of the classified births is the exact TH. Returns (TH, candidates).
pub fn calibrate(args: &RunArgs, target: u64) -> anyhow::Result<(f32, usize)> {
    if args.method != Method::Neural {
        anyhow::bail!("--target-count: only for --method neural");
    }
    let (params, _, _) = args.params()?;
    let model = Arc::new(load_model(args.model.as_deref())?);
    let b = args.neural_birth(model)?;
    let mut rs = Vec::new();
    for (f, path) in input_frames(args)? {
        let fire = args.read_fire(&path, f)?;
        let ctx = EmitContext {
            frame: f,
            seed: params.seed,
            dt: params.dt(),
            cur: &fire,
            prev: None,
            spawn: &params.spawn,
        };
        b.amount_candidates(&ctx, &mut rs);
    }
    Ok(fireflakes::neural::calibrate_amount(&mut rs, target))
}

#[derive(clap::Args, Debug, Clone)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// `fireflakes calibrate`: print the --amount giving --target-count births over the frames.
pub fn calibrate_cmd(a: &CalibrateArgs) -> anyhow::Result<ExitCode> {
    let Some(n) = a.run.target_count else {
        anyhow::bail!("--target-count: required by calibrate");
    };
    let (th, cand) = calibrate(&a.run, n)?;
    let births = n.min(cand as u64);
    if a.json {
        println!(
            "{}",
            serde_json::json!({"amount": th, "target_count": n, "candidates": cand, "births": births})
        );
    } else {
        println!("amount {th:?}");
        eprintln!("{cand} classified births over the frames; --amount {th:?} keeps {births}");
    }
    Ok(ExitCode::SUCCESS)
}

/// Write the statistics JSON atomically.
fn write_stats(
    path: &Path,
    stats: &[FrameStats],
    inputs: &[InputStats],
    args: &RunArgs,
    setup: &Setup,
    wall_ms: f64,
) -> anyhow::Result<()> {
    let key: serde_json::Value = serde_json::from_str(&setup.key)?;
    let doc = serde_json::json!({
        "method": format!("{:?}", args.method).to_lowercase(),
        "params": key["params"],
        "birth": key["birth"],
        "motion": key["motion"],
        "run": key,
        "summary": pipeline::summarize(stats),
        "wall_ms": wall_ms,
        "input": inputs,
        "frames": stats,
    });
    let bytes = serde_json::to_vec_pretty(&doc)?;
    fireflakes::atomic::write_bytes(path, &bytes)
        .with_context(|| format!("--stats {}", path.display()))?;
    Ok(())
}

struct WriteJob {
    frame: i64,
    flakes: Flakes,
    next_id: u32,
    voxel_size: f64,
}

pub fn run(args: &RunArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let wall = Instant::now();
    let Some(out_pat) = args.output.as_deref() else {
        anyhow::bail!("--output: required");
    };
    let output = Sequence::parse(out_pat).context("--output")?;
    // check the cache format before reading anything
    fireflakes::cache::format_for(&output.path_for(0)).context("--output")?;
    let frames = input_frames(args)?;
    if output.is_single() && frames.len() > 1 {
        anyhow::bail!(
            "--output: {} has no frame token ($F4, ####, %04d) but the run writes {} frames",
            out_pat,
            frames.len()
        );
    }
    let amount = match args.target_count {
        Some(n) => {
            let (th, cand) = calibrate(args, n)?;
            eprintln!("--target-count {n}: --amount {th:?} ({cand} classified births)");
            Some(th)
        }
        None => None,
    };
    let setup = args.setup(amount)?;
    let params = setup.params;
    let mut state = State::new();
    let mut todo = frames.clone();
    if args.resume {
        let dir = args.checkpoint.as_deref().unwrap();
        if let Some(c) = Checkpoint::load(dir)? {
            if c.key != setup.key {
                anyhow::bail!(
                    "--resume: the checkpoint in {} was written with different parameters",
                    dir.display()
                );
            }
            let first = frames[0].0;
            if c.frame < first - 1 {
                anyhow::bail!(
                    "--resume: the checkpoint is at frame {} but the run starts at frame {first} (frames {}..{} are missing)",
                    c.frame,
                    c.frame + 1,
                    first - 1
                );
            }
            todo.retain(|(f, _)| *f > c.frame);
            // the previous fire frame (birth energy, transform check), re-read from the input
            let input = Sequence::parse(&args.input).context("--input")?;
            let pp = input.path_for(c.frame);
            if pp.exists() {
                state.prev = Some(args.read_fire(&pp, c.frame)?);
            }
            state.flakes = c.flakes;
            state.next_id = c.next_id;
            state.frame = Some(c.frame);
            eprintln!(
                "resuming after frame {} ({} flakes, {} frames left)",
                c.frame,
                state.flakes.len(),
                todo.len()
            );
        }
    }
    let mut bar = Progress::new(progress, todo.len() as u64, "frames");
    let mut inputs = Vec::new();
    let mut wait_read = 0.0f64;
    let result: anyhow::Result<()> = std::thread::scope(|s| {
        // reader: frame N+1 is read while N is computed (bounded: one frame in flight)
        let (rtx, rrx) = std::sync::mpsc::sync_channel::<fireflakes::Result<(FireFrame, f64)>>(1);
        let todo_r = todo.clone();
        s.spawn(move || {
            for (f, path) in todo_r {
                let t = Instant::now();
                let r = args
                    .read_fire(&path, f)
                    .map(|fire| (fire, t.elapsed().as_secs_f64() * 1e3));
                let stop = r.is_err();
                if rtx.send(r).is_err() || stop {
                    break;
                }
            }
        });
        // writer: caches (then the checkpoint) on their own thread
        let (wtx, wrx) = std::sync::mpsc::sync_channel::<WriteJob>(2);
        let (dtx, drx) = std::sync::mpsc::channel::<fireflakes::Result<(i64, f64)>>();
        let key = setup.key.clone();
        let ckdir = args.checkpoint.clone();
        let fps = args.fps as f64;
        let with_cd = args.with_cd;
        let ply_ascii = args.ply_ascii;
        let output = &output;
        s.spawn(move || {
            for job in wrx {
                let t = Instant::now();
                let meta = fireflakes::cache::CacheMeta {
                    frame: job.frame,
                    fps,
                    ply_ascii,
                    with_cd,
                    voxel_size: job.voxel_size,
                };
                let mut r =
                    fireflakes::cache::write(&output.path_for(job.frame), &job.flakes, &meta);
                if r.is_ok() {
                    if let Some(dir) = &ckdir {
                        r = Checkpoint {
                            key: key.clone(),
                            frame: job.frame,
                            next_id: job.next_id,
                            flakes: job.flakes,
                        }
                        .save(dir);
                    }
                }
                let stop = r.is_err();
                if dtx
                    .send(r.map(|_| (job.frame, t.elapsed().as_secs_f64() * 1e3)))
                    .is_err()
                    || stop
                {
                    break;
                }
            }
        });
        let mut done = 0usize;
        let absorb = |r: fireflakes::Result<(i64, f64)>, state: &mut State| -> anyhow::Result<()> {
            let (f, ms) = r?;
            if let Some(st) = state.stats.iter_mut().rev().find(|s| s.frame == f) {
                st.times.write = ms;
            }
            Ok(())
        };
        for _ in 0..todo.len() {
            let t = Instant::now();
            let Ok(r) = rrx.recv() else { break };
            wait_read += t.elapsed().as_secs_f64() * 1e3;
            let (fire, read_ms) = r?;
            inputs.push(input_stats(&fire, params.dt()));
            let voxel_size = fire.voxel_size();
            let st = pipeline::step(&params, &mut state, fire, &*setup.emitter, &*setup.advector)?;
            if let Some(last) = state.stats.last_mut() {
                last.times.read = read_ms;
            }
            if wtx
                .send(WriteJob {
                    frame: st.frame,
                    flakes: state.flakes.clone(),
                    next_id: state.next_id,
                    voxel_size,
                })
                .is_err()
            {
                break;
            }
            while let Ok(r) = drx.try_recv() {
                absorb(r, &mut state)?;
                done += 1;
            }
            bar.inc(&format!(
                "frame {} born {} alive {}",
                st.frame, st.born, st.alive
            ));
        }
        drop(wtx);
        for r in drx.iter() {
            absorb(r, &mut state)?;
            done += 1;
        }
        if done != todo.len() {
            anyhow::bail!("the writer stopped after {done} of {} frames", todo.len());
        }
        Ok(())
    });
    bar.finish();
    let wall_ms = wall.elapsed().as_secs_f64() * 1e3;
    if let Some(p) = &args.stats {
        write_stats(p, &state.stats, &inputs, args, &setup, wall_ms)?;
    }
    result?;
    let name = format!("{:?}", setup.method).to_lowercase();
    eprint!("{}", pipeline::summary_table(&name, &state.stats));
    eprintln!(
        "wall {:.1} ms for {} frames ({:.2} ms/frame; main thread waited {:.1} ms for reads)",
        wall_ms,
        state.stats.len(),
        wall_ms / state.stats.len().max(1) as f64,
        wait_read
    );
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
        let (p, b, m) = a.params().unwrap();
        assert_eq!(m.up, [0.0, 0.0, 1.0]);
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
        let e = parse(&["--up", "0,0,0"]).params().unwrap_err();
        assert!(e.to_string().contains("--up"), "{e}");
        let e = parse(&["--c-drag=-1"]).params().unwrap_err();
        assert!(e.to_string().contains("--c-drag"), "{e}");
        assert!(parse_bounds("0,0,0,1,1").is_err());
        assert!(parse_vec3("1,nan,0").is_err());
    }
}
