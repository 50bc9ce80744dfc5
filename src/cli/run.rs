//! `fireflakes run`: read a fire sequence, spawn and move flakes, write a cache per frame.

use super::{Progress, ProgressMode};
use anyhow::Context;
use fireflakes::advect::{MotionParams, PhysicsAdvector};
use fireflakes::cache::{self, CacheMeta};
use fireflakes::emit::{FirstFrame, PhysicsBirth, SpawnParams};
use fireflakes::pipeline::{self, Bounds, FrameStats, Params, State, VelocityUnit};
use fireflakes::sequence::{self, Missing, Sequence};
use fireflakes::vdb;

use super::gridargs::GridArgs;
use std::path::PathBuf;
use std::process::ExitCode;

/// Which method makes the flakes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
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
    /// Output cache pattern; the extension picks the format (.bgeo, .bgeo.gz, .geo, .ply, .usda).
    #[arg(long)]
    pub output: String,
    /// Frame range A-B (inclusive); default: every frame of the input on disk.
    #[arg(long)]
    pub frames: Option<String>,
    #[arg(long, value_enum, default_value_t = Method::Physics)]
    pub method: Method,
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
    /// Also write a colour per flake (Cd) derived from its temperature.
    #[arg(long)]
    pub cd: bool,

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
    /// Advection substeps per frame.
    #[arg(long, default_value_t = Params::default().substeps)]
    pub substeps: u32,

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
            substeps: self.substeps,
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

/// Write the statistics JSON atomically.
fn write_stats(path: &PathBuf, stats: &[FrameStats], args: &RunArgs) -> anyhow::Result<()> {
    let (params, birth, motion) = args.params()?;
    let doc = serde_json::json!({
        "method": format!("{:?}", args.method).to_lowercase(),
        "params": params,
        "birth": birth,
        "motion": motion,
        "summary": pipeline::summarize(stats),
        "frames": stats,
    });
    let bytes = serde_json::to_vec_pretty(&doc)?;
    fireflakes::atomic::write_bytes(path, &bytes)
        .with_context(|| format!("--stats {}", path.display()))?;
    Ok(())
}

pub fn run(args: &RunArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let (params, birth, motion) = args.params()?;
    let advector = PhysicsAdvector::new(motion);
    let input = Sequence::parse(&args.input).context("--input")?;
    let output = Sequence::parse(&args.output).context("--output")?;
    let wanted = args
        .frames
        .as_deref()
        .map(sequence::parse_frames)
        .transpose()?;
    // check the cache format before reading anything
    cache::format_for(&output.path_for(0)).context("--output")?;
    let sources = input.resolve(wanted.as_deref(), args.missing)?;
    if sources.is_empty() {
        anyhow::bail!("--input: no frames of {} found on disk", args.input);
    }
    if output.is_single() && sources.len() > 1 {
        anyhow::bail!(
            "--output: {} has no frame token ($F4, ####, %04d) but the run writes {} frames",
            args.output,
            sources.len()
        );
    }
    let paths: std::collections::BTreeMap<i64, PathBuf> =
        sources.iter().map(|s| (s.frame, s.path.clone())).collect();
    let mut bar = Progress::new(progress, sources.len() as u64, "frames");
    let mut state = State::new();
    let voxel_size = std::cell::Cell::new(0.1f64);
    let result = pipeline::run_sequence(
        &params,
        &mut state,
        sources.iter().map(|s| s.frame),
        &birth,
        &advector,
        |f| {
            let mut fire = vdb::read_frame(&paths[&f], &args.grid.read_options(f))?;
            let factor = pipeline::velocity_factor(
                args.velocity_unit,
                fire.voxel_size(),
                args.fps,
                args.time_units_per_frame,
                args.velocity_scale,
            );
            pipeline::scale_velocity(&mut fire, factor);
            voxel_size.set(fire.voxel_size());
            Ok(fire)
        },
        |f, flakes| {
            let meta = CacheMeta {
                frame: f,
                fps: args.fps as f64,
                voxel_size: voxel_size.get(),
                with_cd: args.cd,
                ..CacheMeta::default()
            };
            cache::write(&output.path_for(f), flakes, &meta)
        },
        |s| {
            bar.inc(&format!(
                "frame {} born {} alive {}",
                s.frame, s.born, s.alive
            ))
        },
    );
    bar.finish();
    if let Some(p) = &args.stats {
        write_stats(p, &state.stats, args)?;
    }
    result?;
    eprint!("{}", pipeline::summary_table("physics", &state.stats));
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
