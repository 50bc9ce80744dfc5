//! Training the two networks from the physics method: datasets ([`dataset`]), the 80/20 split, both
//! trainings, validation metrics, the model metadata and the loss curves (`fireflakes train`).
//! docs/networks.md ("Datasets", "Training", "The default model") has the conventions.

pub mod caches;
pub mod dataset;

pub use fireflakes_nn::DEFAULT_MODEL_BYTES;

pub use dataset::{
    modifier_sample, perturb_factor, to_vpf, vpf_factor, AshRecording, Dataset, DatasetConfig,
    FrameCounts, RolloutAdvector, RolloutFrame, SceneCollector, SceneCounts, SceneData, GEN_DIM,
    MOD_DIM, MOD_MAX, MOD_OUT,
};

use crate::plot::{figure, Chart};
use fireflakes_base::error::Result;
use fireflakes_nn::{
    gather_soa, split_holdout, train_generator, train_modifier_arch, EpochMetrics, Exec, Head,
    Model, ModelMeta, ModifierArch, ModifierStep, Soa, TrainConfig, TrainReport,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Fraction of each dataset held out for validation.
pub const HOLDOUT: f64 = 0.2;

/// Optimiser settings of both networks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSettings {
    pub generator: TrainConfig,
    pub modifier: TrainConfig,
    /// Hold-out fraction ([`HOLDOUT`]).
    pub holdout: f64,
    /// Seed of the split (the networks' seeds are in their configs).
    pub seed: u64,
    /// Hidden layer sizes of the velocity modifier (the paper's 30, 24, 12 unless set; files
    /// record the result in `modifier_arch`).
    #[serde(default = "fireflakes_nn::paper_hidden")]
    pub modifier_hidden: Vec<usize>,
}

impl Default for TrainSettings {
    fn default() -> Self {
        TrainSettings {
            generator: TrainConfig::generator_fast(),
            modifier: TrainConfig::modifier_fast(),
            holdout: HOLDOUT,
            seed: 0,
            modifier_hidden: fireflakes_nn::paper_hidden(),
        }
    }
}

/// Metrics of a model on a dataset.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub generator_samples: usize,
    /// Fraction classified right with p(born) > `birth_threshold`.
    pub accuracy: f64,
    /// Mean of the recalls of the classes present.
    pub balanced_accuracy: f64,
    /// Recall of the born class (true positive rate) and of the not-born class.
    pub recall_born: f64,
    pub recall_not_born: f64,
    pub modifier_samples: usize,
    /// Mean squared Δv error over samples and components, (voxels/frame)².
    pub mse: f64,
    /// The same for predicting Δv = 0.
    pub mse_zero: f64,
    /// `mse / mse_zero`.
    pub mse_ratio: f64,
}

/// Evaluates `model` on feature-major data (raw features; the model normalises).
#[allow(clippy::too_many_arguments)]
pub fn evaluate_arrays(
    model: &Model,
    gen_x: &[f32],
    gen_y: &[u8],
    n_gen: usize,
    mod_x: &[f32],
    mod_y: &[f32],
    n_mod: usize,
) -> Metrics {
    let mut m = Metrics {
        generator_samples: n_gen,
        modifier_samples: n_mod,
        ..Metrics::default()
    };
    if n_gen > 0 {
        let mut p = vec![0.0f32; n_gen];
        model.infer(
            Head::BirthProbability,
            n_gen,
            &Soa::new(gen_x, n_gen),
            &mut p,
            &mut Exec::pool(),
        );
        let t = model.meta.birth_threshold;
        let mut cm = [[0u64; 2]; 2];
        for (s, &y) in gen_y[..n_gen].iter().enumerate() {
            cm[y as usize][usize::from(p[s] > t)] += 1;
        }
        let rec = |y: usize| {
            let n = cm[y][0] + cm[y][1];
            (n > 0).then(|| cm[y][y] as f64 / n as f64)
        };
        let r: Vec<f64> = [rec(0), rec(1)].into_iter().flatten().collect();
        m.accuracy = (cm[0][0] + cm[1][1]) as f64 / n_gen as f64;
        m.balanced_accuracy = r.iter().sum::<f64>() / r.len().max(1) as f64;
        m.recall_born = rec(1).unwrap_or(0.0);
        m.recall_not_born = rec(0).unwrap_or(0.0);
    }
    if n_mod > 0 {
        let mut d = vec![0.0f32; 3 * n_mod];
        model.infer(
            Head::DeltaV,
            n_mod,
            &Soa::new(mod_x, n_mod),
            &mut d,
            &mut Exec::pool(),
        );
        let (mut e, mut z) = (0.0f64, 0.0f64);
        for (p, t) in d.iter().zip(&mod_y[..3 * n_mod]) {
            e += ((p - t) as f64).powi(2);
            z += (*t as f64).powi(2);
        }
        m.mse = e / (3 * n_mod) as f64;
        m.mse_zero = z / (3 * n_mod) as f64;
        m.mse_ratio = if m.mse_zero > 0.0 {
            m.mse / m.mse_zero
        } else {
            0.0
        };
    }
    m
}

/// [`evaluate_arrays`] on a whole dataset.
pub fn evaluate(model: &Model, ds: &Dataset) -> Metrics {
    evaluate_arrays(
        model, &ds.gen_x, &ds.gen_y, ds.n_gen, &ds.mod_x, &ds.mod_y, ds.n_mod,
    )
}

/// A trained model and what its training measured.
#[derive(Clone, Debug)]
pub struct Trained {
    pub model: Model,
    pub generator: TrainReport,
    pub modifier: TrainReport,
    /// Metrics on the held-out 20 %.
    pub validation: Metrics,
    pub counts: serde_json::Value,
}

/// Trains both networks on `train` (calling `on_epoch` after every epoch of either), evaluating
/// every epoch on `val` (may be empty), and assembles the model (tensors and normalisation; the
/// metadata is the defaults, the callers fill it). Returns the model, both reports and the
/// metrics on `val`.
pub fn fit(
    train: &Dataset,
    val: &Dataset,
    settings: &TrainSettings,
    mut on_epoch: impl FnMut(&EpochMetrics),
) -> Result<(Model, TrainReport, TrainReport, Metrics)> {
    let gval = (val.n_gen > 0).then_some((&val.gen_x[..], &val.gen_y[..], val.n_gen));
    let (gen, gen_norm, grep) = train_generator(
        &train.gen_x,
        &train.gen_y,
        train.n_gen,
        &settings.generator,
        gval,
        &mut on_epoch,
    )?;
    let mval = (val.n_mod > 0).then_some((&val.mod_x[..], &val.mod_y[..], val.n_mod));
    let arch = arch_of(train.mod_dim)?;
    let (modi, nin, nout, mrep) = train_modifier_arch(
        &train.mod_x,
        &train.mod_y,
        train.n_mod,
        arch,
        &settings.modifier_hidden,
        &settings.modifier,
        mval,
        &mut on_epoch,
    )?;
    let mut meta = ModelMeta::default();
    meta.set_modifier_inputs(arch);
    // the layer sizes the network has (the hidden ones may be other than the paper's)
    meta.modifier_arch = modi.arch();
    let model = Model {
        generator: gen,
        gen_norm,
        modifier: modi,
        mod_in_norm: nin,
        mod_out_norm: nout,
        meta,
    };
    let validation = evaluate(&model, val);
    Ok((model, grep, mrep, validation))
}

/// The modifier architecture whose input width a dataset has.
fn arch_of(mod_dim: usize) -> Result<ModifierArch> {
    ModifierArch::ALL
        .into_iter()
        .find(|a| a.inputs() == mod_dim)
        .ok_or_else(|| {
            fireflakes_base::error::Error::param(
                "modifier_arch",
                format!("no modifier architecture takes {mod_dim} inputs"),
            )
        })
}

/// The samples `gi` (generator) and `mi` (modifier) of `ds` as a dataset of their own.
fn subset(ds: &Dataset, gi: &[usize], mi: &[usize]) -> Dataset {
    Dataset {
        gen_x: gather_soa(&ds.gen_x, GEN_DIM, ds.n_gen, gi),
        gen_y: gather_soa(&ds.gen_y, 1, ds.n_gen, gi),
        n_gen: gi.len(),
        mod_x: gather_soa(&ds.mod_x, ds.mod_dim, ds.n_mod, mi),
        mod_y: gather_soa(&ds.mod_y, MOD_OUT, ds.n_mod, mi),
        n_mod: mi.len(),
        mod_dim: ds.mod_dim,
        n_ash: 0,
        scenes: Vec::new(),
    }
}

/// Splits both datasets (`settings.holdout` held out), trains both networks (calling `on_epoch`
/// after every epoch of either) and assembles the model: tensors, normalisation, and the metadata
/// that follows from the data (`training_scenes`, `sample_counts`, `validation`, `birth_prior`,
/// `modifier_output_units`, `training` with the optimiser settings and `dataset`). The caller adds
/// what it knows beyond that (command line, scene parameters) to `meta.training`.
pub fn train(
    ds: &Dataset,
    data_cfg: &DatasetConfig,
    settings: &TrainSettings,
    on_epoch: impl FnMut(&EpochMetrics),
) -> Result<Trained> {
    let (gtr, gva) = split_holdout(ds.n_gen, settings.holdout, settings.seed);
    // the ash recording's samples (the last n_ash) are split on their own, so the other samples'
    // split is that of the same dataset without them
    let n_main = ds.n_mod - ds.n_ash;
    let (mut mtr, mut mva) = split_holdout(n_main, settings.holdout, settings.seed ^ 0x4d4f_4431);
    if ds.n_ash > 0 {
        let (atr, ava) = split_holdout(ds.n_ash, settings.holdout, settings.seed ^ 0x4153_4831);
        mtr.extend(atr.into_iter().map(|i| n_main + i));
        mva.extend(ava.into_iter().map(|i| n_main + i));
    }
    let tr = subset(ds, &gtr, &mtr);
    let va = subset(ds, &gva, &mva);
    let (mut model, grep, mrep, validation) = fit(&tr, &va, settings, on_epoch)?;
    let mut counts = ds.counts_json();
    counts["generator"]["train"] = gtr.len().into();
    counts["generator"]["validation"] = gva.len().into();
    counts["modifier"]["train"] = mtr.len().into();
    counts["modifier"]["validation"] = mva.len().into();
    let m = &mut model.meta;
    m.training_scenes = ds.scenes.iter().map(|s| s.name.clone()).collect();
    m.sample_counts = counts.clone();
    m.validation = serde_json::json!({ "holdout": validation });
    m.modifier_step = data_cfg.modifier_step;
    let per = match data_cfg.modifier_step {
        ModifierStep::Frame => "voxels/frame per frame",
        ModifierStep::Substep => "voxels/frame per substep",
    };
    m.modifier_output_units = vec![per.into(); 3];
    m.birth_prior = serde_json::json!({
        "birth_rate": ds.birth_rate(),
        "definition": "positives / evaluated voxels (density > 0) over all training frames, \
                       before the 1:1 balancing; the generator was trained on balanced data",
        "per_scene": ds.scenes.iter().map(|s| (s.name.clone(), s.birth_rate().into()))
            .collect::<serde_json::Map<String, serde_json::Value>>(),
        "physics_birth_chance": data_cfg.birth.birth_chance,
    });
    m.training = serde_json::json!({
        "substeps_per_frame": data_cfg.params.substeps,
        "fps": data_cfg.params.fps,
        "time_scale": data_cfg.params.time_scale,
        "velocity_unit": "voxels/frame = world units/s · dt / voxel size (per axis), dt = time_scale / fps",
        "delta_v": match data_cfg.modifier_step {
            ModifierStep::Frame if data_cfg.ash.is_some() => "the sum over the physics run's \
                substeps_per_frame substeps of the integrator's own Δv (v after − v before each \
                substep), voxels/frame: for the paper recording's samples that is v(end of the \
                frame) − v(start); for the ash recording's (dataset.ash) the explicit ember terms \
                (gravity on ash, wind and turbulence after each substep, flutter at the end of the \
                frame) are not in it, the neural method applies them itself; the neural advector \
                evaluates it once per frame (modifier_step = frame) and adds Δv/substeps before \
                each position substep",
            ModifierStep::Frame if !data_cfg.params.ember.is_paper() => "the sum over the physics \
                run's substeps_per_frame substeps of the integrator's own Δv (v after − v before \
                each substep), voxels/frame: the explicit ember terms (gravity on ash, wind and \
                turbulence after each substep, flutter at the end of the frame) are not in it, the \
                neural method applies them itself; the neural advector evaluates it once per frame (modifier_step = frame) \
                and adds Δv/substeps before each position substep",
            ModifierStep::Frame => "v(end of the frame) − v(start of the frame), voxels/frame, from \
                the physics run's substeps_per_frame substeps; the neural advector evaluates it once per \
                frame (modifier_step = frame) and adds Δv/substeps before each position substep",
            ModifierStep::Substep => "v(after one substep) − v(before), voxels/frame; the neural \
                advector applies substeps_per_frame substeps per frame",
        },
        "generator": settings.generator,
        "modifier": settings.modifier,
        "modifier_hidden": settings.modifier_hidden,
        "holdout": settings.holdout,
        "split_seed": settings.seed,
        "dataset": data_cfg,
    });
    Ok(Trained {
        model,
        generator: grep,
        modifier: mrep,
        validation,
        counts,
    })
}

/// Trains both networks from cache datasets ([`caches`]): `train` and `val` (the held-out frames
/// or sequences, may be empty) and fills the metadata of a per-frame model: `modifier_step =
/// frame`, `substeps_per_frame` (position substeps of the run), `deaths` (fitted, the run
/// applies them), the birth prior of the caches and the dataset description. The caller adds the
/// command line and the sources.
pub fn train_from_caches(
    train: &Dataset,
    val: &Dataset,
    cfg: &caches::CacheConfig,
    deaths: &caches::DeathStats,
    settings: &TrainSettings,
    on_epoch: impl FnMut(&EpochMetrics),
) -> Result<Trained> {
    let (mut model, grep, mrep, validation) = fit(train, val, settings, on_epoch)?;
    let mut counts = train.counts_json();
    let vpos = val.positives();
    counts["generator"]["train"] = train.n_gen.into();
    counts["generator"]["validation"] = val.n_gen.into();
    counts["generator"]["validation_born"] = vpos.into();
    counts["modifier"]["train"] = train.n_mod.into();
    counts["modifier"]["validation"] = val.n_mod.into();
    counts["validation_scenes"] = serde_json::to_value(&val.scenes).unwrap_or_default();
    let (fitted, how) = caches::fit_deaths(deaths, cfg.dt());
    let m = &mut model.meta;
    m.training_scenes = train.scenes.iter().map(|s| s.name.clone()).collect();
    m.sample_counts = counts.clone();
    m.validation = serde_json::json!({ "holdout": validation });
    m.modifier_step = ModifierStep::Frame;
    m.modifier_output_units = vec!["voxels/frame per frame".into(); 3];
    m.birth_prior = serde_json::json!({
        "birth_rate": train.birth_rate(),
        "definition": "voxels (density > 0) holding a birth / evaluated voxels over the training \
                       frames of the flake caches, before the 1:1 balancing",
        "per_scene": train.scenes.iter().map(|s| (s.name.clone(), s.birth_rate().into()))
            .collect::<serde_json::Map<String, serde_json::Value>>(),
    });
    m.training = serde_json::json!({
        "source": "caches",
        "substeps_per_frame": cfg.substeps,
        "fps": cfg.fps,
        "time_scale": cfg.time_scale,
        "velocity_unit": "voxels/frame = world units/s · dt / voxel size (per axis), dt = time_scale / fps",
        "delta_v": "v(frame k) − v(frame k−1) of the same id, voxels/frame, features at the \
                    position of frame k−1 in the fire of frame k; the run evaluates the modifier \
                    once per frame and adds Δv/substeps_per_frame before each position substep",
        "deaths": {
            "max_age": fitted.max_age,
            "life_spread": fitted.life_spread,
            "min_speed": fitted.min_speed,
            "domain_padding_voxels": fitted.domain_padding,
            "how": how,
            "observed": deaths,
        },
        "generator": settings.generator,
        "modifier": settings.modifier,
        "modifier_hidden": settings.modifier_hidden,
        "dataset": cfg,
    });
    Ok(Trained {
        model,
        generator: grep,
        modifier: mrep,
        validation,
        counts,
    })
}

/// Writes `generator.csv`, `modifier.csv` (per-epoch metrics, [`TrainReport::CSV_HEADER`]) and
/// `curves.png` (generator loss + balanced accuracy, modifier MSE vs MSE of Δv = 0) into `dir`
/// (created). Returns the paths written.
pub fn write_curves(dir: &Path, gen: &TrainReport, modi: &TrainReport) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| fireflakes_base::Error::io(dir, e))?;
    let mut out = Vec::new();
    for (name, r) in [("generator.csv", gen), ("modifier.csv", modi)] {
        let p = dir.join(name);
        r.write_csv(&p)?;
        out.push(p);
    }
    let pts = |r: &TrainReport, f: &dyn Fn(&EpochMetrics) -> Option<f64>| -> Vec<(f64, f64)> {
        r.epochs
            .iter()
            .filter_map(|m| f(m).map(|v| (m.epoch as f64, v)))
            .collect()
    };
    let gl = Chart::new("generator loss", "epoch", "cross-entropy")
        .with("train", pts(gen, &|m| Some(m.train_loss)))
        .with(&gen_set(gen), pts(gen, &|m| Some(m.eval_loss)));
    let ga = Chart::new("generator accuracy", "epoch", "accuracy")
        .with("balanced", pts(gen, &|m| m.balanced_accuracy))
        .with("plain", pts(gen, &|m| m.accuracy));
    let mut mm = Chart::new("modifier MSE", "epoch", "(voxels/frame)^2")
        .with("MSE", pts(modi, &|m| m.mse))
        .with("MSE of dv = 0", pts(modi, &|m| m.mse_zero));
    mm.log_y = true;
    let ml = Chart::new("modifier loss", "epoch", "normalised MSE")
        .with("train", pts(modi, &|m| Some(m.train_loss)))
        .with(&gen_set(modi), pts(modi, &|m| Some(m.eval_loss)));
    let img = figure(&[gl, ga, mm, ml], 2, 560, 380);
    let p = dir.join("curves.png");
    img.save_png(&p)?;
    out.push(p);
    Ok(out)
}

fn gen_set(r: &TrainReport) -> String {
    r.epochs
        .first()
        .map(|m| m.eval_set.clone())
        .unwrap_or_else(|| "validation".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_nn::TrainConfig;

    /// A synthetic dataset: born ⇔ temperature > 0.5; Δv = 0.3 · (fire_c − flake).
    fn synthetic(n: usize) -> Dataset {
        let mut c =
            fireflakes_base::rng::Counter::new(4, 0, 0, fireflakes_base::rng::Stream::Training);
        let mut gx = vec![0.0f32; GEN_DIM * n];
        let mut gy = vec![0u8; n];
        for s in 0..n {
            for f in 0..GEN_DIM {
                gx[f * n + s] = c.uniform();
            }
            gy[s] = u8::from(gx[3 * n + s] > 0.5);
        }
        let mut mx = vec![0.0f32; MOD_DIM * n];
        let mut my = vec![0.0f32; MOD_OUT * n];
        for s in 0..n {
            for f in 0..MOD_DIM {
                mx[f * n + s] = 2.0 * c.uniform() - 1.0;
            }
            for a in 0..3 {
                my[a * n + s] = 0.3 * (mx[a * n + s] - mx[(21 + a) * n + s]);
            }
        }
        Dataset {
            gen_x: gx,
            gen_y: gy,
            n_gen: n,
            mod_x: mx,
            mod_y: my,
            n_mod: n,
            mod_dim: MOD_DIM,
            n_ash: 0,
            scenes: vec![SceneCounts {
                name: "synthetic".into(),
                evaluated: 10,
                positives: 1,
                ..SceneCounts::default()
            }],
        }
    }

    #[test]
    fn train_fills_metadata_and_validation_matches_the_report() {
        let ds = synthetic(6000);
        let s = TrainSettings {
            generator: TrainConfig {
                epochs: 30,
                batch: 500,
                ..TrainConfig::generator_fast()
            },
            modifier: TrainConfig {
                epochs: 40,
                batch: 500,
                ..TrainConfig::modifier_fast()
            },
            ..TrainSettings::default()
        };
        let mut epochs = 0;
        let t = train(&ds, &DatasetConfig::default(), &s, |_| epochs += 1).unwrap();
        assert_eq!(epochs, 70);
        let v = t.validation;
        assert_eq!(v.generator_samples, 1200);
        assert_eq!(v.modifier_samples, 1200);
        assert!(v.balanced_accuracy > 0.9, "{v:?}");
        assert!(v.mse_ratio < 0.5, "{v:?}");
        // the independent evaluation agrees with the trainer's last-epoch metrics
        let g = t.generator.last().unwrap();
        assert!((g.balanced_accuracy.unwrap() - v.balanced_accuracy).abs() < 1e-9);
        let m = t.modifier.last().unwrap();
        assert!((m.mse.unwrap() - v.mse).abs() < 1e-6 * (1.0 + v.mse));
        assert!((m.mse_zero.unwrap() - v.mse_zero).abs() < 1e-6 * (1.0 + v.mse_zero));
        let meta = &t.model.meta;
        assert_eq!(meta.training_scenes, vec!["synthetic".to_string()]);
        assert_eq!(meta.birth_prior["birth_rate"].as_f64(), Some(0.1));
        assert_eq!(meta.training["substeps_per_frame"].as_u64(), Some(4));
        // the default dataset has per-substep targets (like the embedded model), and the model says so
        assert_eq!(meta.modifier_step, ModifierStep::Substep);
        assert_eq!(meta.modifier_output_units[0], "voxels/frame per substep");
        assert_eq!(
            meta.sample_counts["generator"]["validation"].as_u64(),
            Some(1200)
        );
        // round trip through the file format keeps it all
        let b = t.model.to_bytes().unwrap();
        let back = Model::from_bytes(&b, fireflakes_base::error::Subject::named("mem")).unwrap();
        assert_eq!(back.generator, t.model.generator);
        assert_eq!(back.modifier, t.model.modifier);
        assert_eq!(back.gen_norm, t.model.gen_norm);
        assert_eq!(back.mod_out_norm, t.model.mod_out_norm);
        assert_eq!(back.meta.training_scenes, t.model.meta.training_scenes);
        assert_eq!(back.meta.sample_counts, t.model.meta.sample_counts);
        assert_eq!(back.meta.modifier_step, ModifierStep::Substep);
        assert_eq!(
            back.meta.training["substeps_per_frame"],
            t.model.meta.training["substeps_per_frame"]
        );
        assert_eq!(
            evaluate_arrays(&back, &ds.gen_x, &ds.gen_y, 6000, &[], &[], 0).generator_samples,
            6000
        );

        let dir = tempfile::tempdir().unwrap();
        let files = write_curves(dir.path(), &t.generator, &t.modifier).unwrap();
        assert_eq!(files.len(), 3);
        let csv = std::fs::read_to_string(dir.path().join("generator.csv")).unwrap();
        assert_eq!(csv.lines().count(), 31);
        let png = std::fs::read(dir.path().join("curves.png")).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    }
}
