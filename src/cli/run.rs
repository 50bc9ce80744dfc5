//! `fireflakes run`: read a fire sequence, spawn and move flakes, write a cache per frame.

use super::choice::choice;
use super::gridargs::GridArgs;
use super::{Progress, ProgressMode};
use anyhow::Context;
use fireflakes::advect::MotionParams;
use fireflakes::emit::{FirstFrame, PhysicsBirth, SpawnParams};
use fireflakes::ember::emission::Keys;
use fireflakes::grids::EmberInputs;
use fireflakes::input::{FireInput, Units};
use fireflakes::math::{parse_box, parse_floats};
use fireflakes::neural::{BirthMode, InputPolicy, NanPolicy};
use fireflakes::nn::Model;
use fireflakes::pipeline::{Bounds, Params, VelocityUnit};
use fireflakes::sequence::Missing;
use fireflakes::session::{
    Control, Event, Method, ModelSource, NeuralSpec, Observer, OutputSpec, RunSpec, Session,
};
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
    #[arg(long, value_parser = choice::<Method>(), default_value = "neural")]
    pub method: Method,
    /// Neural: the model file (.safetensors from `fireflakes train`); default: the built-in model.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// The artist's amount: neural TH in [0, 1] (a classified birth survives if r ≤ TH), physics a
    /// factor on the birth chance; keyframes 'F:V,F:V' (e.g. '1:0.05,48:0.3') are linear between
    /// keys and held outside.
    #[arg(long, value_name = "TH|F:V,…", value_parser = parse_amount, default_value = "1")]
    pub amount: Keys,
    /// Neural: calibrate --amount so the run's frames give exactly N births in total.
    #[arg(long, value_name = "N")]
    pub target_count: Option<u64>,
    /// Neural: how p(born) becomes a birth.
    #[arg(long, value_parser = choice::<BirthMode>(), default_value = "classifier")]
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
    #[arg(long, value_parser = choice::<NanPolicy>(), default_value = "error")]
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
    #[arg(long, value_parser = choice::<Missing>(), default_value = "error")]
    pub missing: Missing,
    #[command(flatten)]
    pub grid: GridArgs,

    /// Unit of the input velocity grid.
    #[arg(long, value_parser = choice::<VelocityUnit>(), default_value = "world-per-second")]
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
    #[arg(long, value_parser = choice::<FirstFrame>(), default_value = "empty")]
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
    #[command(flatten)]
    pub ember: super::ember::EmberArgs,
}

impl RunArgs {
    /// The library's description of the run these flags ask for (checked by the library).
    pub fn spec(&self) -> anyhow::Result<RunSpec> {
        let mut input = FireInput::new(self.input.clone());
        if let Some(f) = &self.frames {
            input = input.with_frame_list(f)?;
        }
        input.missing = self.missing;
        input.names = self.grid.names();
        input.bbox = self.grid.bbox;
        input.max_voxels = self.grid.max_voxels;
        input.units = Units {
            velocity_unit: self.velocity_unit,
            time_units_per_frame: self.time_units_per_frame,
            velocity_scale: self.velocity_scale,
        };
        input.policy = InputPolicy {
            temperature_scale: self.temperature_scale,
            density_scale: self.density_scale,
            nan: self.nan,
        };
        input.fps = self.fps;
        let spec = RunSpec {
            input,
            output: self.output.as_ref().map(|p| OutputSpec {
                pattern: p.clone(),
                ply_ascii: self.ply_ascii,
                with_cd: self.with_cd,
            }),
            method: self.method,
            neural: NeuralSpec {
                model: match &self.model {
                    Some(p) => ModelSource::File(p.clone()),
                    None => ModelSource::Embedded,
                },
                mode: self.birth_mode,
                threshold: self.birth_threshold,
                prior: self.birth_prior,
                amount: if self.amount.is_constant() {
                    self.amount.at(0)
                } else {
                    1.0
                },
                target_count: self.target_count,
            },
            birth: PhysicsBirth {
                birth_temperature: self.birth_temperature,
                birth_energy: self.birth_energy,
                birth_chance: self.birth_chance,
                c_temperature: self.birth_energy_temperature_weight,
                first_frame: self.first_frame,
            },
            motion: MotionParams {
                c_flow: self.c_flow,
                c_drag: self.c_drag,
                c_lift: self.c_lift,
                c_buoy: self.c_buoy,
                up: self.up,
                heat_rate: self.heat_rate,
                cool_rate: self.cool_rate,
            },
            params: Params {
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
                ember: self.ember.params(),
                motion: MotionParams::default(),
            },
            substeps_explicit: self.substeps.is_some(),
            checkpoint: self.checkpoint.clone(),
            resume: self.resume,
            stats: self.stats.clone(),
            ember: EmberInputs {
                collision: self.ember.collision.clone(),
                mask: self.ember.emit_mask.clone(),
                amount: (!self.amount.is_constant()).then(|| self.amount.clone()),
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
    if a.run.target_count.is_none() {
        anyhow::bail!("--target-count: required by calibrate");
    }
    let mut spec = a.run.spec()?;
    // calibration reads and writes no cache
    spec.output = None;
    spec.checkpoint = None;
    spec.resume = false;
    spec.stats = None;
    let c = Session::new(spec)?
        .calibrate()?
        .expect("a target count was given");
    if a.json {
        println!(
            "{}",
            serde_json::json!({"amount": c.amount, "target_count": c.target, "candidates": c.candidates, "births": c.births})
        );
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
    if args.output.is_none() {
        anyhow::bail!("--output: required");
    }
    let mut session = Session::new(args.spec()?)?;
    let term = Terminal {
        mode: progress,
        bar: Mutex::new(None),
    };
    let result = session.run(&term);
    if let Some(b) = term.bar.lock().unwrap().take() {
        b.finish();
    }
    let report = result?;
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
        let e = parse(&["--c-drag=-1"]).spec().unwrap_err();
        assert_eq!(crate::cli::describe(&e), "--c-drag: must be ≥ 0, got -1");
        assert!(parse_bounds("0,0,0,1,1").is_err());
        assert!(parse_vec3("1,nan,0").is_err());
    }
}
