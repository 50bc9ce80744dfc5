//! `fireflakes train` end to end on tiny scenes, and the embedded default model.

use crate::common;

use common::{code, fireflakes, stderr, stdout};
use fireflakes::nn::Model;
use std::path::Path;

/// `fireflakes [--threads T] train` with a per-frame modifier on hellfire at 12×24×12 (`frames`
/// frames, 1 epoch) plus `extra`, writing `out` in `dir`: the model and the stderr.
fn train_hellfire(
    dir: &Path,
    threads: Option<&str>,
    frames: &str,
    extra: &[&str],
    out: &str,
) -> (Model, String) {
    let mut a = vec!["--progress", "none"];
    if let Some(t) = threads {
        a.extend(["--threads", t]);
    }
    a.extend([
        "train",
        "--scenes",
        "hellfire",
        "--res",
        "12x24x12",
        "--frames",
        frames,
        "--epochs",
        "1",
        "--batch",
        "2000",
        "--modifier-step",
        "frame",
        "--out",
        out,
    ]);
    a.extend(extra);
    let o = fireflakes(&a, dir);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    (Model::load(&dir.join(out)).unwrap(), stderr(&o))
}

#[test]
fn train_on_a_tiny_scene_writes_a_loadable_model_csv_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let out = fireflakes(
        [
            "--progress",
            "none",
            "train",
            "--scenes",
            "hellfire",
            "--res",
            "12x24x12",
            "--frames",
            "8",
            "--epochs",
            "2",
            "--batch",
            "2000",
            "--seed",
            "3",
            "--out",
            "m.safetensors",
            "--curves",
            "curves",
            "--json",
        ],
        dir.path(),
    );
    assert_eq!(code(&out), 0, "{}", stderr(&out));
    let summary: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    let m = Model::load(&dir.path().join("m.safetensors")).unwrap();
    let meta = &m.meta;
    assert_eq!(meta.training_scenes, vec!["hellfire".to_string()]);
    assert_eq!(meta.generator_arch, "5-15-5-2");
    assert_eq!(meta.modifier_arch, "24-30-24-12-3");
    assert_eq!(meta.generator_units[0], "voxels/frame");
    assert_eq!(meta.modifier_output_units[0], "voxels/frame per substep");
    assert_eq!(meta.training["substeps_per_frame"].as_u64(), Some(4));
    assert_eq!(meta.training["resolution"], serde_json::json!([12, 24, 12]));
    assert_eq!(meta.training["frames_per_scene"].as_u64(), Some(8));
    assert_eq!(meta.training["seed"].as_u64(), Some(3));
    assert!(meta.training["command"]
        .as_str()
        .unwrap()
        .contains("--frames 8"));
    let g = &meta.sample_counts["generator"];
    let (born, not_born) = (g["born"].as_u64().unwrap(), g["not_born"].as_u64().unwrap());
    assert!(born > 0 && born == not_born, "{g}");
    assert_eq!(
        g["train"].as_u64().unwrap() + g["validation"].as_u64().unwrap(),
        born + not_born
    );
    let rate = meta.birth_prior["birth_rate"].as_f64().unwrap();
    assert!(rate > 0.0 && rate < 1.0, "{rate}");
    let v = &meta.validation["holdout"];
    let bal = v["balanced_accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&bal));
    assert!(v["mse_zero"].as_f64().unwrap() > 0.0);
    assert_eq!(summary["validation"], meta.validation);
    // curves
    let csv = std::fs::read_to_string(dir.path().join("curves/generator.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.starts_with("net,epoch,"));
    let csv = std::fs::read_to_string(dir.path().join("curves/modifier.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    let png = std::fs::read(dir.path().join("curves/curves.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // same command, same seed: the same model bytes (deterministic)
    let out2 = fireflakes(
        [
            "--progress",
            "none",
            "--threads",
            "1",
            "train",
            "--scenes",
            "hellfire",
            "--res",
            "12x24x12",
            "--frames",
            "8",
            "--epochs",
            "2",
            "--batch",
            "2000",
            "--seed",
            "3",
            "--out",
            "m2.safetensors",
        ],
        dir.path(),
    );
    assert_eq!(code(&out2), 0, "{}", stderr(&out2));
    assert!(stdout(&out2).starts_with("trained m2.safetensors: generator balanced accuracy"));
    let m2 = Model::load(&dir.path().join("m2.safetensors")).unwrap();
    assert_eq!(m2.generator, m.generator);
    assert_eq!(m2.modifier, m.modifier);
    assert_eq!(m2.meta.sample_counts, m.meta.sample_counts);
}

#[test]
fn train_from_vdb_input_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let made = fireflakes(
        [
            "--progress",
            "none",
            "scene",
            "attack",
            "--res",
            "10x20x10",
            "--frames",
            "6",
            "--out",
            "fire.$F4.vdb",
        ],
        dir.path(),
    );
    assert_eq!(code(&made), 0, "{}", stderr(&made));
    let out = fireflakes(
        [
            "--progress",
            "none",
            "train",
            "--input",
            "fire.$F4.vdb",
            "--epochs",
            "1",
            "--batch",
            "1000",
            "--out",
            "m.safetensors",
            "--json",
        ],
        dir.path(),
    );
    assert_eq!(code(&out), 0, "{}", stderr(&out));
    let m = Model::load(&dir.path().join("m.safetensors")).unwrap();
    assert_eq!(m.meta.training_scenes, vec!["fire.$F4.vdb".to_string()]);
    assert_eq!(m.meta.training["scenes"], serde_json::json!([]));
    let s = &m.meta.sample_counts["scenes"][0];
    assert_eq!(s["frames"].as_u64(), Some(6));
}

#[test]
fn train_with_a_rollout_adds_the_models_states_and_records_where_they_came_from() {
    let dir = tempfile::tempdir().unwrap();
    let rollout = concat!(env!("CARGO_MANIFEST_DIR"), "/models/per-frame.safetensors");
    let train = |threads: Option<&str>, extra: &[&str], out: &str| {
        train_hellfire(dir.path(), threads, "8", extra, out)
    };
    let (plain, _) = train(None, &[], "plain.safetensors");
    let (m, err) = train(Some("2"), &["--modifier-rollout", rollout], "r.safetensors");
    assert!(err.contains("rollout hellfire: "), "{err}");
    let t = &m.meta.training;
    assert_eq!(t["modifier_rollout"]["file"].as_str(), Some(rollout));
    assert_eq!(
        t["modifier_rollout"]["modifier_step"].as_str(),
        Some("frame")
    );
    assert_eq!(t["dataset"]["modifier_rollout"].as_str(), Some(rollout));
    assert!(plain.meta.training.get("modifier_rollout").is_none());
    assert!(plain.meta.training["dataset"]
        .get("modifier_rollout")
        .is_none());
    let (s, p) = (
        &m.meta.sample_counts["scenes"][0],
        &plain.meta.sample_counts["scenes"][0],
    );
    let frames = s["rollout"].as_array().unwrap();
    assert_eq!(frames.len(), 8);
    assert_eq!(frames[7]["frame"].as_i64(), Some(8));
    let records = s["rollout_records"].as_u64().unwrap();
    assert!(records > 0 && p.get("rollout").is_none(), "{s}");
    // the physics run beside the rollout is the same; the rollout's samples come on top (the
    // caps are not reached at this size)
    assert_eq!(s["records"], p["records"]);
    let n = |m: &Model| m.meta.sample_counts["modifier"]["total"].as_u64().unwrap();
    assert_eq!(n(&m), n(&plain) + records / 4);
    // one thread: the same samples and the same model
    let (m1, _) = train(
        Some("1"),
        &["--modifier-rollout", rollout],
        "r1.safetensors",
    );
    assert_eq!(m1.meta.sample_counts, m.meta.sample_counts);
    assert_eq!(m1.modifier, m.modifier);
}

/// `--modifier-perturb`: the physics run is the same, each of its flakes gets a second sample from
/// a scaled velocity, the spread and the counts are in the metadata, and 1 and 2 threads give the
/// same model.
#[test]
fn train_modifier_perturb_adds_a_scaled_copy_of_every_flake_and_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let train = |threads: Option<&str>, extra: &[&str], out: &str| {
        train_hellfire(dir.path(), threads, "8", extra, out)
    };
    let (plain, _) = train(None, &[], "plain.safetensors");
    let (m, _) = train(Some("2"), &["--modifier-perturb", "0.1"], "p.safetensors");
    let t = &m.meta.training;
    assert_eq!(
        t["dataset"]["modifier_perturb"].as_f64(),
        Some(0.1f32 as f64)
    );
    assert!(plain.meta.training["dataset"]
        .get("modifier_perturb")
        .is_none());
    let (s, p) = (
        &m.meta.sample_counts["scenes"][0],
        &plain.meta.sample_counts["scenes"][0],
    );
    assert_eq!(s["records"], p["records"], "the physics run is the same");
    assert_eq!(s["born"], p["born"]);
    assert_eq!(s["perturb_records"], s["records"]);
    assert!(p.get("perturb_records").is_none(), "{p}");
    // the caps are not reached at this size: twice the samples of the plain run
    let n = |m: &Model| m.meta.sample_counts["modifier"]["total"].as_u64().unwrap();
    assert_eq!(n(&m), 2 * n(&plain));
    assert_ne!(m.modifier, plain.modifier);
    let (m1, _) = train(Some("1"), &["--modifier-perturb", "0.1"], "p1.safetensors");
    assert_eq!(m1.meta.sample_counts, m.meta.sample_counts);
    assert_eq!(m1.modifier, m.modifier);
    assert_eq!(m1.generator, m.generator);
}

/// `--modifier-hidden`: the modifier gets the layer sizes asked for (the generator and the samples
/// are those of the paper's sizes, the same seed), the file records them, and `run` advects with
/// the model the same bytes on 1 and 2 threads.
#[test]
fn train_modifier_hidden_sets_the_modifiers_layers_and_run_advects_with_them() {
    let dir = tempfile::tempdir().unwrap();
    let (paper, _) = train_hellfire(dir.path(), None, "6", &[], "paper.safetensors");
    let (narrow, _) = train_hellfire(
        dir.path(),
        None,
        "6",
        &["--modifier-hidden", "12", "--modifier-arch", "extended"],
        "narrow.safetensors",
    );
    let (two, _) = train_hellfire(
        dir.path(),
        None,
        "6",
        &["--modifier-hidden", "16,8"],
        "two.safetensors",
    );
    assert_eq!(paper.meta.modifier_arch, "24-30-24-12-3");
    assert_eq!(narrow.meta.modifier_arch, "26-12-3");
    assert_eq!(narrow.modifier.dims(), vec![26, 12, 3]);
    assert_eq!(two.meta.modifier_arch, "24-16-8-3");
    assert_eq!(two.modifier.dims(), vec![24, 16, 8, 3]);
    assert_eq!(
        narrow.meta.training["modifier_hidden"],
        serde_json::json!([12])
    );
    assert_eq!(
        paper.meta.training["modifier_hidden"],
        serde_json::json!([30, 24, 12])
    );
    assert_eq!(two.generator, paper.generator);
    assert_eq!(two.meta.sample_counts, paper.meta.sample_counts);
    assert_ne!(two.modifier, paper.modifier);
    // a run with the narrow model: the same caches on 1 and 2 threads, and flakes that moved
    let fire = dir.path().join("f.$F4.vdb").display().to_string();
    let o = fireflakes(
        [
            "scene", "hellfire", "--res", "12x24x12", "--frames", "6", "--out", &fire,
        ],
        dir.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let run = |threads: &str, out: &str| {
        let o = fireflakes(
            [
                "--progress",
                "none",
                "--threads",
                threads,
                "run",
                "--input",
                &fire,
                "--frames",
                "1-6",
                "--model",
                "narrow.safetensors",
                "--output",
                out,
            ],
            dir.path(),
        );
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        std::fs::read(dir.path().join(out.replace("$F4", "0006"))).unwrap()
    };
    let (a, b) = (run("1", "a.$F4.ply"), run("2", "b.$F4.ply"));
    assert_eq!(a, b, "1 vs 2 threads");
    assert!(a.len() > 400, "{}", a.len());
}

#[test]
fn train_preset_ember_labels_a_run_with_the_life_cycle_and_paper_stays_the_default() {
    let dir = tempfile::tempdir().unwrap();
    let train = |extra: &[&str], out: &str| train_hellfire(dir.path(), None, "12", extra, out).0;
    let plain = train(&[], "plain.safetensors");
    let paper = train(&["--preset", "paper"], "paper.safetensors");
    let ember = train(&["--preset", "ember"], "ember.safetensors");
    // paper is the default: the same datasets and weights, and no ember parameters in the
    // metadata (the metadata of earlier versions)
    assert_eq!(paper.generator, plain.generator);
    assert_eq!(paper.modifier, plain.modifier);
    assert_eq!(paper.meta.sample_counts, plain.meta.sample_counts);
    let params = |m: &Model| m.meta.training["dataset"]["params"].clone();
    assert_eq!(params(&paper), params(&plain));
    assert!(params(&plain).get("ember").is_none(), "{}", params(&plain));
    let delta = |m: &Model| m.meta.training["delta_v"].as_str().unwrap().to_string();
    assert!(delta(&plain).starts_with("v(end of the frame)"));
    // ember: the life cycle is recorded (preset flag, parameters, label definition) and the
    // flakes that go out change the modifier's samples
    let t = &ember.meta.training;
    assert!(t["command"].as_str().unwrap().contains("--preset ember"));
    let e = &params(&ember)["ember"];
    assert_eq!(
        e["extinguish_temperature"].as_f64(),
        Some(0.2f32 as f64),
        "{e}"
    );
    assert!(
        delta(&ember).contains("integrator's own Δv"),
        "{}",
        delta(&ember)
    );
    assert_ne!(ember.modifier, plain.modifier);
    // the births do not depend on the life cycle
    assert_eq!(
        ember.meta.sample_counts["generator"],
        plain.meta.sample_counts["generator"]
    );
}

#[test]
fn train_ash_samples_adds_the_ember_runs_ash_and_leaves_the_paper_samples_as_they_were() {
    let dir = tempfile::tempdir().unwrap();
    let train = |threads, extra: &[&str], out: &str| {
        train_hellfire(dir.path(), threads, "20", extra, out).0
    };
    let plain = train(None, &[], "plain.safetensors");
    let ash = train(None, &["--ash-samples", "40"], "ash.safetensors");
    let counts = |m: &Model| m.meta.sample_counts.clone();
    let (p, a) = (counts(&plain), counts(&ash));
    // the births and the generator do not see the second recording
    assert_eq!(a["generator"], p["generator"]);
    assert_eq!(ash.generator, plain.generator);
    // the paper recording's samples are the same; the ash come on top, with their own per-bin
    // cap (ceil(2·40 / 16) = 5 for one scene) and overall cut (40)
    let (ps, s) = (&p["scenes"][0], &a["scenes"][0]);
    for k in ["records", "records_per_bin", "modifier_per_bin", "born"] {
        assert_eq!(s[k], ps[k], "{k}");
    }
    assert!(ps.get("ash_records").is_none() && p["modifier"].get("ash").is_none());
    let per_bin: Vec<u64> = serde_json::from_value(s["ash_per_bin"].clone()).unwrap();
    let cand: Vec<u64> = serde_json::from_value(s["ash_records_per_bin"].clone()).unwrap();
    assert_eq!(per_bin.len(), 16);
    for (k, c) in per_bin.iter().zip(&cand) {
        assert_eq!(*k, (*c).min(5), "{per_bin:?} of {cand:?}");
    }
    let n_ash = a["modifier"]["ash"].as_u64().unwrap();
    assert_eq!(n_ash, per_bin.iter().sum::<u64>().min(40));
    assert!(n_ash >= 10, "only {n_ash} ash samples");
    let total = |c: &serde_json::Value| c["modifier"]["total"].as_u64().unwrap();
    assert_eq!(total(&a), total(&p) + n_ash);
    assert_ne!(ash.modifier, plain.modifier);
    // recorded: the flag, the ember parameters of the second run, the label definition
    let t = &ash.meta.training;
    assert!(t["command"].as_str().unwrap().contains("--ash-samples 40"));
    assert_eq!(t["dataset"]["ash"]["max_samples"].as_u64(), Some(40));
    assert_eq!(
        t["dataset"]["ash"]["ember"]["extinguish_temperature"].as_f64(),
        Some(0.2f32 as f64)
    );
    assert!(t["delta_v"].as_str().unwrap().contains("ash recording"));
    assert!(plain.meta.training["dataset"].get("ash").is_none());
    // one thread: the same samples and weights
    let one = train(Some("1"), &["--ash-samples", "40"], "ash1.safetensors");
    assert_eq!(counts(&one), a);
    assert_eq!(one.modifier, ash.modifier);
}

#[test]
fn train_rejects_bad_flags_by_name() {
    let dir = tempfile::tempdir().unwrap();
    for (args, needle) in [
        (vec!["--scenes", "campfire"], "campfire"),
        (vec!["--res", "12x24"], "--res"),
        (vec!["--epochs", "0"], "--epochs"),
        (vec!["--birth-chance", "0"], "--birth-chance"),
        (vec!["--preset", "campfire"], "--preset"),
        (vec!["--ash-samples", "0"], "--ash-samples"),
        (vec!["--modifier-hidden", "0"], "--modifier-hidden"),
        (vec!["--modifier-hidden", "12,257"], "--modifier-hidden"),
        (vec!["--modifier-hidden", "12,"], "--modifier-hidden"),
        (vec!["--modifier-perturb", "0"], "--modifier-perturb"),
        (vec!["--modifier-perturb", "1.5"], "--modifier-perturb"),
        (vec!["--modifier-perturb", "nan"], "--modifier-perturb"),
        (
            vec!["--modifier-hidden", "1,2,3,4,5,6,7,8,9"],
            "--modifier-hidden: the number of hidden layers must be in 1..=8, got 9",
        ),
        // the ash recording sits beside a paper recording
        (
            vec!["--ash-samples", "9", "--preset", "ember"],
            "--ash-samples",
        ),
        (
            vec![
                "--ash-samples",
                "9",
                "--fire",
                "f.$F4.vdb",
                "--flakes",
                "e.$F4.bgeo",
            ],
            "--ash-samples",
        ),
        (vec!["--out", "no/such/dir/m.safetensors"], "--out"),
        (vec!["--input", "missing.$F4.vdb"], "missing"),
        (
            vec!["--modifier-rollout", "no-such-model.safetensors"],
            "no-such-model.safetensors",
        ),
        // the embedded default is per substep, trained with 4 per frame
        (
            vec![
                "--substeps",
                "2",
                "--modifier-rollout",
                concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors"),
            ],
            "trained with 4 substeps per frame; give --substeps 4",
        ),
        // ... and at 24 fps: a rollout at 30 is not the motion `run` would give it
        (
            vec![
                "--fps",
                "30",
                "--modifier-rollout",
                concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors"),
            ],
            "default.safetensors was trained with frames of 1/24 s (fps 24, time scale 1, 4 substeps per frame), this run steps frames of 1/30 s",
        ),
    ] {
        let mut a = vec!["--progress", "none", "train", "--frames", "2"];
        if !args.contains(&"--out") {
            a.extend(["--out", "m.safetensors"]);
        }
        a.extend(args.iter().copied());
        let out = fireflakes(&a, dir.path());
        assert_eq!(code(&out), 2, "{a:?}: {}", stderr(&out));
        let e = stderr(&out);
        assert!(
            // range errors come from the flag parser (clap: "error: invalid value … for
            // '--epochs <EPOCHS>'"), the others from the run
            (e.contains("fireflakes: error:") || e.contains("error: invalid value"))
                && e.contains(needle),
            "{a:?}: {e}"
        );
        assert!(!dir.path().join("m.safetensors").exists());
    }
    // a gap in an --input sequence (the recording would step once across it)
    let fire = dir.path().join("g.$F4.vdb").display().to_string();
    let o = fireflakes(
        [
            "scene", "fireball", "--res", "12x24x12", "--frames", "3", "--out", &fire,
        ],
        dir.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    std::fs::remove_file(dir.path().join("g.0002.vdb")).unwrap();
    let o = fireflakes(
        [
            "--progress",
            "none",
            "train",
            "--input",
            &fire,
            "--frames",
            "2",
            "--out",
            "m.safetensors",
        ],
        dir.path(),
    );
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("frame 2: ")
            && e.contains("g.0002.vdb does not exist (a gap between frames 1 and 3"),
        "{e}"
    );
    assert!(!dir.path().join("m.safetensors").exists());
}

#[test]
fn embedded_default_model_loads_with_its_metadata() {
    let m = Model::embedded_default();
    let meta = &m.meta;
    assert_eq!(
        meta.training_scenes,
        ["attack", "down", "hellfire", "rotating-fireball"].map(String::from)
    );
    assert_eq!(meta.training["resolution"], serde_json::json!([33, 65, 65]));
    assert_eq!(meta.training["frames_per_scene"].as_u64(), Some(60));
    assert_eq!(meta.training["substeps_per_frame"].as_u64(), Some(4));
    assert_eq!(meta.modifier_output_units[0], "voxels/frame per substep");
    let v = &meta.validation;
    let bal = v["holdout"]["balanced_accuracy"].as_f64().unwrap();
    assert!(bal > 0.6, "held-out balanced accuracy {bal}");
    let ratio = v["holdout"]["mse_ratio"].as_f64().unwrap();
    assert!(ratio < 1.0, "modifier MSE ratio {ratio}");
    for s in ["fireball", "running"] {
        assert!(
            v["held_out_scenes"][s]["balanced_accuracy"]
                .as_f64()
                .is_some(),
            "{s}"
        );
    }
    let g = &meta.sample_counts["generator"];
    assert_eq!(g["born"], g["not_born"]);
    assert!(meta.birth_prior["birth_rate"].as_f64().unwrap() > 0.0);
    // the committed file is the embedded one
    let file = Model::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.safetensors"),
    )
    .unwrap();
    assert_eq!(file, m);
}
