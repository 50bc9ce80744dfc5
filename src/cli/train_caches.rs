//! `fireflakes train --fire … --flakes …`: learn both networks from existing fire + flake caches
//! (a studio's own ember simulation), validate on held-out frames or pairs, and optionally compare
//! the trained model's run with reference caches (`--eval-fire/--eval-flakes`). docs/training.md.

use super::train::{config, TrainArgs};
use super::{Progress, ProgressMode};
use anyhow::{bail, Context};
use fireflakes::input::{FireInput, Units};
use fireflakes::learn::{self, Evaluation, PairedFrame};
use fireflakes::neural::InputPolicy;
use fireflakes::nn::Model;
use fireflakes::pipeline::Params;
use fireflakes::sequence::parse_frames;
use fireflakes::session::{ModelSource, Quiet, RunSpec};
use fireflakes::train::caches::{CacheCollector, CacheConfig, CacheCounts, DeathStats};
use fireflakes::train::{self, Dataset};
use std::process::ExitCode;
use std::time::Instant;

/// A fire input with the train command's grid, unit and policy flags.
fn fire_input(args: &TrainArgs, pattern: &str) -> FireInput {
    let mut input = FireInput::new(pattern);
    input.names = args.grid.names();
    input.bbox = args.grid.bbox;
    input.max_voxels = args.grid.max_voxels;
    input.units = Units {
        velocity_unit: args.velocity_unit,
        time_units_per_frame: args.time_units_per_frame,
        velocity_scale: args.velocity_scale,
    };
    input.policy = InputPolicy {
        temperature_scale: args.temperature_scale,
        density_scale: args.density_scale,
        nan: args.nan,
    };
    input.fps = args.fps;
    input
}

type Pair = (FireInput, String, Vec<PairedFrame>);

/// The paired frames of every `--fire`/`--flakes` (or `--eval-…`) pair; `flags` names them in
/// messages, `field` is the flake pattern's library field.
fn pairs(
    args: &TrainArgs,
    fire: &[String],
    flakes: &[String],
    flags: (&str, &str),
    field: &str,
    frames: Option<&[i64]>,
) -> anyhow::Result<Vec<Pair>> {
    let mut out = Vec::new();
    for (f, l) in fire.iter().zip(flakes) {
        let input = fire_input(args, f);
        input.validate()?;
        let frames = learn::pair_frames(&input, l, frames, field)
            .with_context(|| format!("{} {f} / {} {l}", flags.0, flags.1))?;
        out.push((input, l.clone(), frames));
    }
    Ok(out)
}

fn eval_json(e: &Evaluation) -> serde_json::Value {
    let s = &e.summary;
    serde_json::json!({
        "reference_births": e.reference_births,
        "births": s.total_born_b,
        "amount": e.amount,
        "born_median_rel_error": s.born_median_rel_error,
        "born_median_rel_error_birth_frames": e.born_median_rel_error_birth_frames,
        "alive_median_rel_error": s.alive_median_rel_error,
        "mean_speed_median_rel_error": s.mean_speed_median_rel_error,
        "occupancy_overlap_median": s.occupancy_overlap_median,
        "w1_position_median": s.w1_position_median,
        "w1_speed_median": s.w1_speed_median,
        "frames": s.frames,
    })
}

fn eval_line(label: &str, e: &Evaluation) -> String {
    let s = &e.summary;
    format!(
        "{label}: births {} / reference {}; median rel. error born {:.3} ({:.3} over frames with \
         births), alive {:.3}, mean speed {:.3}; occupancy overlap {:.3}; W1 position {:.4}, speed {:.3}",
        s.total_born_b,
        e.reference_births,
        s.born_median_rel_error,
        e.born_median_rel_error_birth_frames,
        s.alive_median_rel_error,
        s.mean_speed_median_rel_error,
        s.occupancy_overlap_median,
        s.w1_position_median,
        s.w1_speed_median
    )
}

pub fn run(args: &TrainArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    if args.fire.len() != args.flakes.len() {
        bail!(
            "--fire/--flakes: give them in pairs ({} --fire, {} --flakes)",
            args.fire.len(),
            args.flakes.len()
        );
    }
    if args.eval_fire.len() != args.eval_flakes.len() {
        bail!(
            "--eval-fire/--eval-flakes: give them in pairs ({} --eval-fire, {} --eval-flakes)",
            args.eval_fire.len(),
            args.eval_flakes.len()
        );
    }
    if !args.input.is_empty()
        || std::env::args().any(|a| a == "--scenes" || a.starts_with("--scenes="))
    {
        bail!("--fire/--flakes: learns from caches only; --scenes/--input train from the physics method (one or the other)");
    }
    if args.modifier_arch != fireflakes::nn::ModifierArch::Paper {
        bail!(
            "--modifier-arch: learning from caches trains the paper's inputs only (the caches' \
             flake temperature is not learned); the extended modifier trains from the physics \
             method (--scenes/--input)"
        );
    }
    if args.modifier_rollout.is_some() {
        bail!(
            "--modifier-rollout: labels a neural run's states with the physics method, so it trains \
             from --scenes/--input, not from caches"
        );
    }
    if args.modifier_perturb.is_some() {
        bail!(
            "--modifier-perturb: labels perturbed states with the physics method, so it trains \
             from --scenes/--input, not from caches"
        );
    }
    if args.ash_samples.is_some() {
        bail!(
            "--ash-samples: records the physics method under the ember preset, so it trains from \
             --scenes/--input, not from caches"
        );
    }
    if !(0.0..1.0).contains(&args.holdout_frames) {
        bail!(
            "--holdout-frames: must be in [0, 1), got {}",
            args.holdout_frames
        );
    }
    for &n in &args.holdout_pair {
        if n == 0 || n > args.fire.len() {
            bail!(
                "--holdout-pair: {n} is not a pair (1..={})",
                args.fire.len()
            );
        }
    }
    if !args.holdout_pair.is_empty() && args.holdout_pair.len() == args.fire.len() {
        bail!("--holdout-pair: every pair is held out, nothing is left to train on");
    }
    let (dcfg, settings) = config(args)?;
    let cfg = CacheConfig {
        seed: args.seed,
        fps: args.fps,
        time_scale: 1.0,
        time_unit: args.flake_time_unit,
        back_project: !args.no_back_projection,
        substeps: args.substeps,
        max_positives_per_frame: dcfg.max_positives_per_frame,
        max_generator_samples: dcfg.max_generator_samples,
        max_modifier_samples: dcfg.max_modifier_samples,
        speed_bins: dcfg.speed_bins,
        speed_bin_width: dcfg.speed_bin_width,
    };
    cfg.validate()?;
    if let Some(parent) = args.output.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            bail!("--output: directory {} does not exist", parent.display());
        }
    }
    let frames = args
        .cache_frames
        .as_deref()
        .map(parse_frames)
        .transpose()
        .context("--cache-frames")?;
    let sets = pairs(
        args,
        &args.fire,
        &args.flakes,
        ("--fire", "--flakes"),
        "flakes",
        frames.as_deref(),
    )?;
    let evals = pairs(
        args,
        &args.eval_fire,
        &args.eval_flakes,
        ("--eval-fire", "--eval-flakes"),
        "eval_flakes",
        None,
    )?;

    // datasets
    let bin_cap = cfg.bin_cap(sets.len());
    let total: u64 = sets.iter().map(|s| s.2.len() as u64).sum();
    let mut bar = Progress::new(progress, total, "frames");
    let (mut tr, mut va, mut counts) = (Vec::new(), Vec::new(), Vec::<CacheCounts>::new());
    let mut deaths = DeathStats::default();
    let mut holdout_desc = Vec::new();
    for (i, (input, flakes, frames)) in sets.iter().enumerate() {
        let n = frames.len();
        let holdout_from = if args.holdout_pair.contains(&(i + 1)) {
            Some(i64::MIN)
        } else if args.holdout_pair.is_empty() && args.holdout_frames > 0.0 && n >= 3 {
            let k = ((args.holdout_frames * n as f64).ceil() as usize).clamp(1, n - 2);
            Some(frames[n - k].frame)
        } else {
            None
        };
        holdout_desc.push(match holdout_from {
            Some(i64::MIN) => serde_json::json!({"pair": i + 1, "validation": "all frames"}),
            Some(f) => serde_json::json!({"pair": i + 1, "validation_from_frame": f}),
            None => serde_json::json!({"pair": i + 1, "validation": "none"}),
        });
        let mut col = CacheCollector::new(flakes, &cfg, bin_cap, holdout_from)?;
        learn::collect(input, frames, &mut col, |c| {
            bar.inc(&format!(
                "{flakes} frame {} alive {} born {}",
                c.frame, c.alive, c.born
            ));
        })
        .with_context(|| format!("--fire {} / --flakes {flakes}", input.pattern))?;
        let (t, v, c) = col.finish()?;
        bar.inc(&format!("{flakes} done"));
        deaths.merge(&c.deaths);
        tr.push(t);
        va.push(v);
        counts.push(c);
    }
    bar.finish();
    let sampling = cfg.sampling();
    let val_frac = (sets.len() > 1 && !args.holdout_pair.is_empty()) || args.holdout_frames > 0.0;
    let train_ds = Dataset::from_scenes(tr, &sampling);
    let val_ds = Dataset::from_scenes(va, &sampling);
    let t_data = start.elapsed().as_secs_f64();
    if train_ds.n_gen < 10 || train_ds.n_mod < 10 {
        bail!(
            "the caches gave only {} generator and {} modifier training samples: they need flakes \
             with ids followed over several frames, and births on voxels with density > 0",
            train_ds.n_gen,
            train_ds.n_mod
        );
    }
    let read_frames: u64 = total;
    let samples = (train_ds.n_gen + val_ds.n_gen + train_ds.n_mod + val_ds.n_mod) as f64;
    eprintln!(
        "dataset from caches: {} frames, generator {} + {} validation samples ({} born), modifier \
         {} + {} validation samples, birth rate {:.5}, velocities from {}, {:.1} s ({:.0} frames/s, \
         {:.0} samples/s)",
        read_frames,
        train_ds.n_gen,
        val_ds.n_gen,
        train_ds.positives(),
        train_ds.n_mod,
        val_ds.n_mod,
        train_ds.birth_rate(),
        velocity_source(&counts),
        t_data,
        read_frames as f64 / t_data.max(1e-9),
        samples / t_data.max(1e-9)
    );
    if val_frac && (val_ds.n_gen == 0 || val_ds.n_mod == 0) {
        eprintln!(
            "warning: the held-out frames gave no {} validation samples",
            if val_ds.n_gen == 0 {
                "generator"
            } else {
                "modifier"
            }
        );
    }

    // training
    let total_epochs = (settings.generator.epochs + settings.modifier.epochs) as u64;
    let mut bar = Progress::new(progress, total_epochs, "epochs");
    let t_train = Instant::now();
    let trained = train::train_from_caches(&train_ds, &val_ds, &cfg, &deaths, &settings, |m| {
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
    let command: Vec<String> = std::iter::once("fireflakes".to_string())
        .chain(std::env::args().skip(1))
        .collect();
    let t = &mut model.meta.training;
    t["command"] = command.join(" ").into();
    t["fire"] = args.fire.clone().into();
    t["flakes"] = args.flakes.clone().into();
    t["velocity"] = velocity_source(&counts).into();
    t["births"] = serde_json::json!({
        "definition": "ids not in the previous frame (a sequence's first frame: every flake, or \
                       those with age ≤ 1.5 frames when the cache has age)",
        "voxel": if cfg.back_project {
            "the voxel of P − v·min(age, Δt) (P − v·Δt without age): where the flake was born"
        } else {
            "the voxel of the first position (--no-back-projection)"
        },
        "off_grid": counts.iter().flat_map(|c| &c.frames).map(|f| f.born_off_grid).sum::<u64>(),
        "total": counts.iter().flat_map(|c| &c.frames).map(|f| f.born).sum::<u64>(),
    });
    t["holdout"] = holdout_desc.into();
    t["sequences"] = serde_json::to_value(
        counts
            .iter()
            .map(|c| {
                serde_json::json!({
                    "flakes": c.name,
                    "frames": c.frames.len(),
                    "born": c.frames.iter().map(|f| f.born).sum::<u64>(),
                    "pairs": c.frames.iter().map(|f| f.pairs).sum::<u64>(),
                    "birth_samples": c.frames.iter().map(|f| f.birth_samples).sum::<u64>(),
                    "frames_velocity_attribute": c.frames_velocity_attribute,
                    "frames_velocity_differences": c.frames_velocity_differences,
                })
            })
            .collect::<Vec<_>>(),
    )?;
    t["seed"] = args.seed.into();
    t["dataset_seconds"] = t_data.into();
    t["dataset_samples_per_second"] = (samples / t_data.max(1e-9)).into();
    t["train_seconds"] = t_train.into();
    t["generator_samples_per_second"] = trained.generator.samples_per_second.into();
    t["modifier_samples_per_second"] = trained.modifier.samples_per_second.into();
    model.meta.training_scenes = args.flakes.clone();
    model
        .save(&args.output)
        .with_context(|| format!("--output {}", args.output.display()))?;

    // evaluation against reference caches
    let mut eval_out = Vec::new();
    let mut curve_files = Vec::new();
    for (i, (input, flakes, frames)) in evals.iter().enumerate() {
        let mut spec = RunSpec::new(input.clone());
        spec.params = Params {
            seed: args.seed,
            fps: args.fps,
            ..Params::default()
        };
        spec.neural.model = ModelSource::File(args.output.clone());
        let (learned, _) = learn::evaluate_run(spec.clone(), frames, &Quiet)
            .with_context(|| format!("--eval-fire {} / --eval-flakes {flakes}", input.pattern))?;
        // the built-in model with the same death rules, so the networks are what differs
        let mut base = spec;
        base.neural.model = ModelSource::Embedded;
        let d = fireflakes::neural::model_deaths(&model);
        if let Some(x) = d.max_age {
            base.params.spawn.max_age = x;
        }
        if let Some(x) = d.life_spread {
            base.params.spawn.life_spread = x;
        }
        if let Some(x) = d.min_speed {
            base.params.min_speed = x;
        }
        if let Some(x) = d.domain_padding {
            base.params.domain_padding = x;
        }
        let (default, _) = learn::evaluate_run(base, frames, &Quiet)
            .with_context(|| format!("--eval-fire {} / --eval-flakes {flakes}", input.pattern))?;
        eprintln!("eval {flakes}:");
        eprintln!("  {}", eval_line("trained model", &learned));
        eprintln!("  {}", eval_line("default model", &default));
        if let Some(dir) = &args.curves {
            std::fs::create_dir_all(dir).with_context(|| format!("--curves {}", dir.display()))?;
            let p = dir.join(format!("eval-{}.png", i + 1));
            super::compare::plot(&learned.frames, "reference", "trained")
                .save_png(&p)
                .with_context(|| format!("--curves {}", dir.display()))?;
            curve_files.push(p);
        }
        eval_out.push(serde_json::json!({
            "fire": input.pattern,
            "flakes": flakes,
            "trained": eval_json(&learned),
            "default_model": eval_json(&default),
            "frames": learned.frames.iter().zip(&default.frames).map(|(f, d)| serde_json::json!({
                "frame": f.frame,
                "reference": {"born": f.a.born, "alive": f.a.alive, "mean_speed": f.a.mean_speed},
                "trained": {"born": f.b.born, "alive": f.b.alive, "mean_speed": f.b.mean_speed,
                            "occupancy_overlap": f.occupancy_overlap},
                "default_model": {"born": d.b.born, "alive": d.b.alive, "mean_speed": d.b.mean_speed,
                                  "occupancy_overlap": d.occupancy_overlap},
            })).collect::<Vec<_>>(),
        }));
    }
    model.meta.validation = serde_json::json!({
        "holdout": serde_json::to_value(trained.validation)?,
        "eval": eval_out.iter().map(|e| serde_json::json!({
            "fire": e["fire"], "flakes": e["flakes"], "trained": e["trained"],
            "default_model": e["default_model"] })).collect::<Vec<_>>(),
    });
    if !eval_out.is_empty() {
        model
            .save(&args.output)
            .with_context(|| format!("--output {}", args.output.display()))?;
    }
    if let Some(dir) = &args.curves {
        let mut files = train::write_curves(dir, &trained.generator, &trained.modifier)
            .with_context(|| format!("--curves {}", dir.display()))?;
        files.extend(curve_files);
        curve_files = files;
    }
    let v = &trained.validation;
    let summary = serde_json::json!({
        "schema": "fireflakes.train-caches/1",
        "model": args.output,
        "flakes": args.flakes,
        "sample_counts": trained.counts,
        "validation": model.meta.validation,
        "deaths": model.meta.training["deaths"],
        "birth_rate": train_ds.birth_rate(),
        "eval": eval_out,
        "curves": curve_files,
        "dataset_seconds": t_data,
        "train_seconds": t_train,
        "seconds": start.elapsed().as_secs_f64(),
    });
    if args.json {
        println!("{summary}");
    } else {
        println!(
            "trained {} from {} cache pair(s): generator balanced accuracy {:.4} on {} held-out \
             samples, modifier MSE {:.4e} vs {:.4e} for Δv = 0 ({:.3}×, {} held-out samples), {:.1} s",
            args.output.display(),
            sets.len(),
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

fn velocity_source(counts: &[CacheCounts]) -> &'static str {
    let a: usize = counts.iter().map(|c| c.frames_velocity_attribute).sum();
    let d: usize = counts.iter().map(|c| c.frames_velocity_differences).sum();
    match (a > 0, d > 0) {
        (true, false) => "the v attribute",
        (false, true) => "positions (central differences)",
        (true, true) => "the v attribute where present, else positions (central differences)",
        (false, false) => "nothing (no frames)",
    }
}
