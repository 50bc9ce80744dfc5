//! `fireflakes train`: build scenes (or read `--input` sequences), the datasets, train both networks,
//! write the model, per-epoch CSVs and PNG curves.

use super::choice::choice;
use super::gridargs::GridArgs;
use super::value;
use super::{Progress, ProgressMode};
use anyhow::Context;
use fireflakes::advect::MotionParams;
use fireflakes::emit::PhysicsBirth;
use fireflakes::firesim::{self, SceneParams};
use fireflakes::limits;
use fireflakes::neural::NanPolicy;
use fireflakes::nn::{Model, ModifierArch, ModifierStep, TrainConfig};
use fireflakes::pipeline::{self, Params, VelocityUnit};
use fireflakes::sequence::{Missing, Sequence};
use fireflakes::train::caches::FlakeTimeUnit;
use fireflakes::train::{self, Dataset, DatasetConfig, Metrics, SceneCollector, TrainSettings};
use fireflakes::vdb;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Built-in training scenes, comma-separated (see `fireflakes scene --help`).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "attack,down,hellfire,rotating-fireball"
    )]
    pub scenes: Vec<String>,
    /// Fire sequences on disk to train on as well (repeatable), e.g. 'fire.$F4.vdb'. With --input and
    /// no explicit --scenes only the sequences are used.
    #[arg(long)]
    pub input: Vec<String>,
    /// Resolution of the built-in scenes, NXxNYxNZ.
    #[arg(long, default_value = "33x65x65")]
    pub res: String,
    /// Number of frames per built-in scene, a count N (frames 1..=N).
    #[arg(long, value_parser = value::usize_in(limits::SCENE_FRAMES), value_name = "N", default_value_t = 60)]
    pub frames: usize,
    /// Held-out scenes evaluated with the trained model (built like the training scenes);
    /// the metrics go into the model's validation metadata.
    #[arg(long, value_delimiter = ',')]
    pub eval_scenes: Vec<String>,
    /// Output model file (safetensors).
    #[arg(long, value_name = "FILE", alias = "out")]
    pub output: PathBuf,
    /// Epochs of both networks (overrides --generator-epochs / --modifier-epochs).
    #[arg(long, value_parser = value::usize_in(limits::EPOCHS))]
    pub epochs: Option<usize>,
    /// Training epochs of the generator (passes over its dataset).
    #[arg(long, value_parser = value::usize_in(limits::EPOCHS), value_name = "N", default_value_t = TrainConfig::generator_fast().epochs)]
    pub generator_epochs: usize,
    /// Training epochs of the velocity modifier (passes over its dataset).
    #[arg(long, value_parser = value::usize_in(limits::EPOCHS), value_name = "N", default_value_t = TrainConfig::modifier_fast().epochs)]
    pub modifier_epochs: usize,
    /// Generator learning rate (the paper's is 1e-5; see docs/networks.md).
    #[arg(long, value_parser = value::f32_in(limits::LEARNING_RATE), default_value_t = TrainConfig::generator_fast().lr)]
    pub lr_generator: f32,
    /// Modifier learning rate (the paper's is 1e-4).
    #[arg(long, value_parser = value::f32_in(limits::LEARNING_RATE), default_value_t = TrainConfig::modifier_fast().lr)]
    pub lr_modifier: f32,
    /// Minibatch size of both networks.
    #[arg(long, value_parser = value::usize_in(limits::BATCH), default_value_t = 50_000)]
    pub batch: usize,
    /// AdamW weight decay of both networks.
    #[arg(long, value_parser = value::f32_in(limits::FINITE_NON_NEGATIVE), default_value_t = TrainConfig::generator_fast().weight_decay)]
    pub weight_decay: f32,
    /// Maximum modifier samples (the generator keeps at most 4/3 as many, half born / half not).
    #[arg(long, value_parser = value::usize_in(limits::SAMPLES), default_value_t = 1_500_000)]
    pub max_samples: usize,
    /// Positives kept per frame at most.
    #[arg(long, value_parser = value::usize_in(limits::SAMPLES), default_value_t = 20_000)]
    pub max_positives_per_frame: usize,
    /// Speed bins of the modifier balance.
    #[arg(long, value_parser = value::usize_in(limits::SPEED_BINS), default_value_t = 16)]
    pub speed_bins: usize,
    /// Width of a speed bin, voxels/frame.
    #[arg(long, value_parser = value::f32_in(limits::POSITIVE_SCALE), default_value_t = 0.25)]
    pub speed_bin_width: f32,
    /// Physics birth chance of the labelling run, expected births per qualifying voxel per frame
    /// (high, so births are frequent).
    #[arg(long, value_parser = value::f32_in(limits::POSITIVE_SCALE), default_value_t = 1.0)]
    pub birth_chance: f32,
    /// Physics advection substeps per frame of the labelling run (stored in the model; a
    /// per-substep model is applied with the same count).
    #[arg(long, value_parser = value::u32_in(limits::SUBSTEPS), default_value_t = Params::default().substeps)]
    pub substeps: u32,
    /// The ember life cycle of the labelling run: paper (the default: every ember term off, the
    /// datasets of earlier versions) or ember (`run`'s default: flakes go out and fall as ash, so
    /// the modifier sees ash states; its labels stay the integrator's own Δv, without the explicit
    /// ember terms, which the neural method applies itself).
    #[arg(long, value_parser = choice::<super::ember::Preset>(), default_value = "paper")]
    pub preset: super::ember::Preset,
    /// Also record every scene under the ember preset and add up to N modifier samples from that
    /// run's ash (flakes that went out: cold, falling against the flow, states the paper run never
    /// has), speed-balanced with their own per-bin cap. The paper run's samples stay exactly those
    /// of the same command without this flag; burning flakes of the ember run are not used. With
    /// --preset paper only; one more physics recording per scene (the fire simulation is shared:
    /// ≈ +10 % of the dataset time for L2's recipe).
    #[arg(long, value_parser = value::usize_in(limits::SAMPLES), value_name = "N")]
    pub ash_samples: Option<usize>,
    /// Modifier targets: Δv over a whole frame (applied once per frame, the paper's definition) or
    /// over one physics substep (applied per substep).
    #[arg(long, value_parser = choice::<ModifierStep>(), default_value = "substep")]
    pub modifier_step: ModifierStep,
    /// Modifier inputs: the paper's 24 (fire velocity stencil + flake velocity) or extended (+ the
    /// flake's temperature and the fire temperature at its voxel; same hidden sizes). Recorded in
    /// the model (file version 3 for extended: older builds refuse it).
    #[arg(long, value_parser = choice::<ModifierArch>(), default_value = "paper")]
    pub modifier_arch: ModifierArch,
    /// Hidden layer sizes of the velocity modifier, comma-separated (the paper's 30,24,12).
    /// Narrower layers advect faster and may follow the physics less closely: measure with
    /// `compare` (docs/fidelity.md) before using such a model. Recorded in the model's
    /// `modifier_arch`, where the model reader takes the layer sizes from (any sizes).
    #[arg(
        long,
        value_name = "UNITS",
        value_delimiter = ',',
        value_parser = value::usize_in(limits::HIDDEN_WIDTH),
        default_value = "30,24,12"
    )]
    pub modifier_hidden: Vec<usize>,
    /// Also learn from a neural run with this model (DAgger, one round): every training scene is
    /// run a second time with the physics births and this model's motion, and each of its flakes
    /// gets the physics' Δv from its state there as a modifier sample (same speed bins and caps
    /// as the physics run's samples). The per-frame mean Δv of the model and of the physics on
    /// those states goes into the metadata (sample_counts.scenes[].rollout) and to stderr.
    #[arg(long, value_name = "FILE")]
    pub modifier_rollout: Option<PathBuf>,
    /// Also learn from perturbed states: each frame the physics advects a second copy of its
    /// flakes with every velocity scaled by 1 + F·u (u uniform in [−1, 1) per flake and frame) and
    /// labels each with the physics' Δv from there, so the modifier learns how the physics pulls
    /// a flake that is slower or faster than the flow back towards it (same speed bins and caps
    /// as the physics run's samples). F is a fraction in (0, 1], e.g. 0.1.
    #[arg(long, value_name = "F", value_parser = value::f32_in(limits::PERTURB_SPREAD))]
    pub modifier_perturb: Option<f32>,
    /// Longest flake life in the physics run, seconds.
    #[arg(long, value_parser = value::f32_in(limits::MAX_AGE), default_value_t = 3.0)]
    pub max_age: f32,
    /// Frames per second of the built-in scenes and --input (frames/s).
    #[arg(long, value_parser = value::f32_in(limits::FPS), default_value_t = 24.0)]
    pub fps: f32,
    /// Seed of scenes, physics, sampling, split and initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Directory for generator.csv, modifier.csv and curves.png.
    #[arg(long)]
    pub curves: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Unit of the --input / --fire velocity grid.
    #[arg(long, value_parser = choice::<VelocityUnit>(), default_value = "world-per-second")]
    pub velocity_unit: VelocityUnit,
    #[command(flatten)]
    pub grid: GridArgs,

    /// Learn from existing caches: a fire sequence (repeatable; paired in order with --flakes),
    /// e.g. 'shotA/fire.$F4.vdb'. Both networks learn the flakes of the paired cache instead of
    /// the physics method (docs/training.md).
    #[arg(long, value_name = "PATTERN")]
    pub fire: Vec<String>,
    /// The flake cache of the --fire at the same position ('shotA/embers.$F4.bgeo'; .bgeo,
    /// .bgeo.gz, .geo, .geo.gz, .ply, .usda, .vdb). Flakes are followed by their id attribute (id,
    /// flake_id or ids).
    #[arg(long, value_name = "PATTERN")]
    pub flakes: Vec<String>,
    /// Frames of every --fire/--flakes pair to learn from (default: every frame on disk, which
    /// must be the same contiguous range on both sides); a list like 1-12, 1001-1100.
    #[arg(long, value_name = "LIST")]
    pub cache_frames: Option<String>,
    /// Fraction of every pair's frames (its last ones) held out for validation, never trained on.
    #[arg(long, default_value_t = 0.2)]
    pub holdout_frames: f64,
    /// Hold out whole pairs instead (repeatable, 1-based position of the --fire/--flakes pair);
    /// the other pairs are then trained on every frame.
    #[arg(long, value_name = "N")]
    pub holdout_pair: Vec<usize>,
    /// After training, run the model over this fire sequence (repeatable, paired with
    /// --eval-flakes), calibrated to the reference's births, and print the `compare` metrics.
    #[arg(long, value_name = "PATTERN")]
    pub eval_fire: Vec<String>,
    /// The reference flake cache of the --eval-fire at the same position.
    #[arg(long, value_name = "PATTERN")]
    pub eval_flakes: Vec<String>,
    /// Time unit of the flake caches' v, age and life.
    #[arg(long, value_parser = choice::<FlakeTimeUnit>(), default_value = "second")]
    pub flake_time_unit: FlakeTimeUnit,
    /// Map a birth to the voxel of its first position, not back along −v·age to where it was born.
    #[arg(long)]
    pub no_back_projection: bool,
    /// Solver time units per frame of the --fire velocity, for --velocity-unit
    /// voxels-per-time-unit (mantaflow's dt).
    #[arg(long, default_value_t = 1.0)]
    pub time_units_per_frame: f32,
    /// Extra factor on the --fire velocity (after the unit conversion).
    #[arg(long, default_value_t = 1.0)]
    pub velocity_scale: f32,
    /// Factor on the --fire temperature (mantaflow heat 0..1.75: about 1.4).
    #[arg(long, default_value_t = 1.0)]
    pub temperature_scale: f32,
    /// Factor on the --fire density.
    #[arg(long, default_value_t = 1.0)]
    pub density_scale: f32,
    /// NaN/Inf voxels in the --fire input: error (naming file, grid, voxel) or replace with zero.
    #[arg(long, value_parser = choice::<NanPolicy>(), default_value = "error")]
    pub nan: NanPolicy,
}

enum Source {
    Scene(String),
    Input(String),
}

impl Source {
    fn name(&self) -> String {
        match self {
            Source::Scene(s) => s.clone(),
            Source::Input(p) => p.clone(),
        }
    }
}

fn sources(args: &TrainArgs, scenes: &[String]) -> Vec<Source> {
    let mut v: Vec<Source> = scenes.iter().cloned().map(Source::Scene).collect();
    v.extend(args.input.iter().cloned().map(Source::Input));
    v
}

fn scenes_given() -> bool {
    std::env::args().any(|a| a == "--scenes" || a.starts_with("--scenes="))
}

/// Runs the physics method over every source and collects the datasets.
fn build(
    args: &TrainArgs,
    srcs: &[Source],
    cfg: &DatasetConfig,
    res: [usize; 3],
    progress: ProgressMode,
    what: &str,
    rollout: Option<&Arc<Model>>,
) -> anyhow::Result<Dataset> {
    let mut frames_total = 0u64;
    let mut inputs = Vec::new();
    for s in srcs {
        match s {
            Source::Scene(_) => frames_total += args.frames as u64,
            Source::Input(p) => {
                let seq = Sequence::parse(p).with_context(|| format!("--input {p}"))?;
                let fs = seq.resolve(None, Missing::Error)?;
                if fs.is_empty() {
                    anyhow::bail!("--input: no frames of {p} found on disk");
                }
                // the recording steps one frame per file: a gap would compress the fire's time
                let on_disk: Vec<i64> = fs.iter().map(|f| f.frame).collect();
                if let Some(&(a, b)) = fireflakes::sequence::gaps(&on_disk).first() {
                    anyhow::bail!(
                        "--input {p}: frame {a}: {} does not exist (a gap between frames {} and {} on disk)",
                        seq.path_for(a).display(),
                        a - 1,
                        b + 1
                    );
                }
                frames_total += fs.len() as u64;
                inputs.push(fs);
            }
        }
    }
    let bin_cap = cfg.bin_cap(srcs.len());
    let ash_cap = cfg.ash_bin_cap(srcs.len());
    let mut bar = Progress::new(progress, frames_total, what);
    let mut data = Vec::new();
    let mut inputs = inputs.into_iter();
    for s in srcs {
        let mut col = SceneCollector::new(&s.name(), cfg, bin_cap)?.with_ash_cap(ash_cap);
        if let Some(m) = rollout {
            col = col.with_rollout(m.clone());
        }
        match s {
            Source::Scene(name) => {
                let spec = firesim::preset(name).context("--scenes")?;
                let sp = SceneParams {
                    res,
                    frames: args.frames,
                    fps: args.fps,
                    seed: args.seed,
                    ..SceneParams::new(&spec)
                };
                firesim::simulate(&spec, &sp, |f| {
                    let fc = col.push(f)?;
                    let mut shadow = match rollout {
                        Some(_) => format!(" (rollout {})", fc.rollout_alive),
                        None => String::new(),
                    };
                    if cfg.ash.is_some() {
                        shadow +=
                            &format!(" (ember {}, ash records {})", fc.ash_alive, fc.ash_records);
                    }
                    if cfg.modifier_perturb.is_some() {
                        shadow += &format!(" (perturbed records {})", fc.perturb_records);
                    }
                    bar.inc(&format!(
                        "{name} frame {} born {} alive {}{shadow}",
                        fc.frame, fc.born, fc.alive
                    ));
                    Ok(())
                })?;
            }
            Source::Input(p) => {
                let fs = inputs.next().expect("one list per input");
                for src in fs {
                    let mut fire = vdb::read_frame(&src.path, &args.grid.read_options(src.frame))?;
                    fire.frame = src.frame;
                    let factor = pipeline::velocity_factor(
                        args.velocity_unit,
                        fire.voxel_size(),
                        args.fps,
                        1.0,
                        1.0,
                    );
                    pipeline::scale_velocity(&mut fire, factor);
                    let fc = col.push(fire)?;
                    bar.inc(&format!("{p} frame {} born {}", fc.frame, fc.born));
                }
            }
        }
        data.push(col.finish());
    }
    bar.finish();
    Ok(Dataset::from_scenes(data, cfg))
}

pub(super) fn config(args: &TrainArgs) -> anyhow::Result<(DatasetConfig, TrainSettings)> {
    if !(args.birth_chance > 0.0 && args.birth_chance.is_finite()) {
        anyhow::bail!("--birth-chance: must be > 0");
    }
    if args.frames == 0 {
        anyhow::bail!("--frames: must be at least 1");
    }
    if let Err(e) = limits::HIDDEN_LAYERS.check(args.modifier_hidden.len() as u64) {
        anyhow::bail!("--modifier-hidden: the number of hidden layers {e}");
    }
    let params = Params {
        seed: args.seed,
        fps: args.fps,
        substeps: args.substeps,
        spawn: fireflakes::emit::SpawnParams {
            max_age: args.max_age,
            ..Params::default().spawn
        },
        ember: args.preset.params(),
        ..Params::default()
    };
    let cfg = DatasetConfig {
        seed: args.seed,
        params,
        birth: PhysicsBirth {
            birth_chance: args.birth_chance,
            ..PhysicsBirth::default()
        },
        motion: MotionParams::default(),
        max_positives_per_frame: args.max_positives_per_frame,
        max_generator_samples: args.max_samples.saturating_mul(4) / 3,
        max_modifier_samples: args.max_samples,
        speed_bins: args.speed_bins,
        speed_bin_width: args.speed_bin_width,
        modifier_step: args.modifier_step,
        modifier_arch: args.modifier_arch,
        modifier_rollout: args
            .modifier_rollout
            .as_ref()
            .map(|p| p.display().to_string()),
        modifier_perturb: args.modifier_perturb,
        ash: args.ash_samples.map(|n| train::AshRecording {
            max_samples: n,
            ember: super::ember::Preset::Ember.params(),
        }),
    };
    cfg.validate()?;
    let (ge, me) = match args.epochs {
        Some(e) => (e, e),
        None => (args.generator_epochs, args.modifier_epochs),
    };
    let settings = TrainSettings {
        generator: TrainConfig {
            lr: args.lr_generator,
            weight_decay: args.weight_decay,
            batch: args.batch,
            epochs: ge,
            seed: args.seed.wrapping_add(1),
            ..TrainConfig::generator_fast()
        },
        modifier: TrainConfig {
            lr: args.lr_modifier,
            weight_decay: args.weight_decay,
            batch: args.batch,
            epochs: me,
            seed: args.seed.wrapping_add(2),
            ..TrainConfig::modifier_fast()
        },
        seed: args.seed,
        modifier_hidden: args.modifier_hidden.clone(),
        ..TrainSettings::default()
    };
    Ok((cfg, settings))
}

/// One line per rollout scene: records, and the mean Δv_y of the model against the physics on the
/// rollout's states over thirds of the frames (voxels/frame).
fn rollout_summary(sc: &fireflakes::train::SceneCounts) -> String {
    let n = sc.rollout.len();
    let parts: Vec<String> = (0..3)
        .filter_map(|q| {
            let fr = &sc.rollout[q * n / 3..(q + 1) * n / 3];
            let w: u64 = fr.iter().map(|f| f.flakes).sum();
            (w > 0).then(|| {
                let mean = |g: &dyn Fn(&fireflakes::train::RolloutFrame) -> f64| {
                    fr.iter().map(|f| g(f) * f.flakes as f64).sum::<f64>() / w as f64
                };
                format!(
                    "frames {}-{} model {:+.4} physics {:+.4}",
                    fr[0].frame,
                    fr[fr.len() - 1].frame,
                    mean(&|f| f.dv_model[1]),
                    mean(&|f| f.dv_physics[1])
                )
            })
        })
        .collect();
    format!(
        "rollout {}: {} records; mean Δv_y (voxels/frame) on the rollout's states: {}",
        sc.name,
        sc.rollout_records,
        parts.join(", ")
    )
}

fn metrics_json(m: &Metrics) -> serde_json::Value {
    serde_json::to_value(m).unwrap_or_default()
}

pub fn run(args: &TrainArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    if !args.flakes.is_empty() || !args.fire.is_empty() {
        return super::train_caches::run(args, progress);
    }
    if !args.eval_fire.is_empty() || !args.eval_flakes.is_empty() {
        anyhow::bail!("--eval-fire/--eval-flakes: only with --fire/--flakes (use --eval-scenes)");
    }
    let start = Instant::now();
    let res = firesim::parse_res(&args.res)?;
    let scenes: Vec<String> = if !args.input.is_empty() && !scenes_given() {
        Vec::new()
    } else {
        args.scenes
            .iter()
            .filter(|s| !s.is_empty())
            .cloned()
            .collect()
    };
    for s in scenes.iter().chain(&args.eval_scenes) {
        firesim::preset(s).context("--scenes/--eval-scenes")?;
    }
    let srcs = sources(args, &scenes);
    if srcs.is_empty() {
        anyhow::bail!("--scenes/--input: nothing to train on");
    }
    let (cfg, settings) = config(args)?;
    // fail on an unwritable output before the long work
    if let Some(parent) = args.output.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            anyhow::bail!("--out: directory {} does not exist", parent.display());
        }
    }

    let rollout = match &args.modifier_rollout {
        Some(p) => {
            let m =
                Model::load(p).with_context(|| format!("--modifier-rollout {}", p.display()))?;
            // a per-substep model moves its flakes as `run` moves them: at its own count
            if m.meta.modifier_step == ModifierStep::Substep {
                if let Some(s) =
                    fireflakes::neural::model_substeps(&m).filter(|&s| s != args.substeps)
                {
                    anyhow::bail!(
                        "--modifier-rollout {}: a per-substep model trained with {s} substeps per frame; give --substeps {s}",
                        p.display()
                    );
                }
            }
            // and at its own step: a rollout at another fps is not the motion `run` gives
            let ts = Params::default().time_scale;
            if let Some(w) = fireflakes::neural::step_mismatch(&m, args.fps, ts, args.substeps) {
                anyhow::bail!(
                    "--modifier-rollout {} was {}; give --fps {}{}, or a rollout model trained at --fps {}",
                    p.display(),
                    w.what,
                    w.trained_fps,
                    w.trained_substeps
                        .map_or(String::new(), |n| format!(" --substeps {n}")),
                    w.run_fps
                );
            }
            Some(Arc::new(m))
        }
        None => None,
    };
    let ds = build(args, &srcs, &cfg, res, progress, "frames", rollout.as_ref())?;
    let t_data = start.elapsed().as_secs_f64();
    if ds.n_gen < 10 || ds.n_mod < 10 {
        anyhow::bail!(
            "the physics run gave only {} generator and {} modifier samples; use more --frames, a \
             larger --res or a higher --birth-chance",
            ds.n_gen,
            ds.n_mod
        );
    }
    let ash = match cfg.ash {
        Some(_) => format!(" ({} of them from the ember recording's ash)", ds.n_ash),
        None => String::new(),
    };
    eprintln!(
        "dataset: generator {} samples ({} born), modifier {} samples{ash}, birth rate {:.5}, {:.1} s",
        ds.n_gen,
        ds.positives(),
        ds.n_mod,
        ds.birth_rate(),
        t_data
    );
    for sc in ds.scenes.iter().filter(|s| !s.rollout.is_empty()) {
        eprintln!("{}", rollout_summary(sc));
    }

    let total_epochs = (settings.generator.epochs + settings.modifier.epochs) as u64;
    let mut bar = Progress::new(progress, total_epochs, "epochs");
    let t_train = Instant::now();
    let trained = train::train(&ds, &cfg, &settings, |m| {
        let detail = match (m.balanced_accuracy, m.mse, m.mse_zero) {
            (Some(b), _, _) => format!(
                "{} epoch {} balanced accuracy {b:.4}",
                m.net.name(),
                m.epoch
            ),
            (_, Some(e), Some(z)) => {
                format!(
                    "{} epoch {} mse {e:.3e} (zero {z:.3e})",
                    m.net.name(),
                    m.epoch
                )
            }
            _ => format!("{} epoch {}", m.net.name(), m.epoch),
        };
        bar.inc(&detail);
    })?;
    bar.finish();
    let t_train = t_train.elapsed().as_secs_f64();
    let mut model: Model = trained.model;

    // held-out scenes
    let mut held = serde_json::Map::new();
    for name in &args.eval_scenes {
        let src = [Source::Scene(name.clone())];
        let eval_cfg = DatasetConfig { ..cfg.clone() };
        let eds = build(args, &src, &eval_cfg, res, progress, name, None)?;
        let m = train::evaluate(&model, &eds);
        eprintln!(
            "held-out {name}: balanced accuracy {:.4}, modifier MSE {:.4e} vs {:.4e} for Δv = 0 (ratio {:.4})",
            m.balanced_accuracy, m.mse, m.mse_zero, m.mse_ratio
        );
        held.insert(name.clone(), metrics_json(&m));
    }
    model.meta.validation = serde_json::json!({
        "holdout": metrics_json(&trained.validation),
        "held_out_scenes": held,
    });
    // the command line, with the program as `fireflakes` (not the build path)
    let command: Vec<String> = std::iter::once("fireflakes".to_string())
        .chain(std::env::args().skip(1))
        .collect();
    let t = &mut model.meta.training;
    t["command"] = command.join(" ").into();
    t["scenes"] = scenes.clone().into();
    t["inputs"] = args.input.clone().into();
    t["resolution"] = res.to_vec().into();
    t["frames_per_scene"] = args.frames.into();
    t["seed"] = args.seed.into();
    t["dataset_seconds"] = t_data.into();
    t["train_seconds"] = t_train.into();
    t["generator_samples_per_second"] = trained.generator.samples_per_second.into();
    t["modifier_samples_per_second"] = trained.modifier.samples_per_second.into();
    if let (Some(p), Some(m)) = (&args.modifier_rollout, &rollout) {
        t["modifier_rollout"] = serde_json::json!({
            "file": p.display().to_string(),
            "modifier_step": m.meta.modifier_step,
            "modifier_inputs": m.meta.modifier_inputs,
            "command": m.meta.training.get("command").cloned().unwrap_or_default(),
            "what": "every scene run a second time with the physics births and death rules and \
                     this model's motion; each of its flakes labelled with the physics' Δv from its \
                     state there (same speed bins and caps as the physics samples)",
        });
    }
    model.meta.training_scenes = srcs.iter().map(|s| s.name()).collect();
    model
        .save(&args.output)
        .with_context(|| format!("--output {}", args.output.display()))?;

    let mut curve_files = Vec::new();
    if let Some(dir) = &args.curves {
        curve_files = train::write_curves(dir, &trained.generator, &trained.modifier)
            .with_context(|| format!("--curves {}", dir.display()))?;
    }
    let v = &trained.validation;
    let summary = serde_json::json!({
        "schema": "fireflakes.train/1",
        "model": args.output,
        "scenes": model.meta.training_scenes,
        "sample_counts": trained.counts,
        "validation": model.meta.validation,
        "birth_rate": ds.birth_rate(),
        "curves": curve_files,
        "seconds": start.elapsed().as_secs_f64(),
    });
    if args.json {
        println!("{summary}");
    } else {
        println!(
            "trained {}: generator balanced accuracy {:.4} ({} validation samples), modifier MSE {:.4e} vs {:.4e} for Δv = 0 ({:.3}×, {} samples), {:.1} s",
            args.output.display(),
            v.balanced_accuracy,
            v.generator_samples,
            v.mse,
            v.mse_zero,
            v.mse_ratio,
            v.modifier_samples,
            start.elapsed().as_secs_f64()
        );
    }
    Ok(ExitCode::SUCCESS)
}
