//! Learning back a known simulation from its caches (`train --fire … --flakes …`, docs/training.md):
//!
//! - the tool's physics method: caches written by `run --method physics` (.bgeo and PLY give the
//!   same model), learned back, run on a held-out scene: within the fidelity goals and within a few
//!   percent of the model trained from the internal physics recording (`train --input`);
//! - the foreign simulator `tests/foreign_sim/ember_sim.py` (a different birth rule and motion
//!   law) over the shared mantaflow plume: on frames it was not trained on, within the goals and
//!   clearly better than the built-in model.
//!
//! Lean sizes (seconds each); the full-size figures and their commands are in docs/training.md.

use crate::common;

use common::{code, fireflakes, stderr, stdout};
use fireflakes::nn::Model;
use std::path::{Path, PathBuf};
use std::process::Command;

fn ok(out: &std::process::Output) -> String {
    assert_eq!(code(out), 0, "{}", stderr(out));
    stdout(out)
}

fn run(dir: &Path, args: &[&str]) -> String {
    let mut a = vec!["--progress", "none"];
    a.extend_from_slice(args);
    ok(&fireflakes(a, dir))
}

fn f(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64()
        .unwrap_or_else(|| panic!("{k} missing in {v}"))
}

/// The `compare --json` summary of two cache patterns.
fn compare(dir: &Path, a: &str, b: &str) -> serde_json::Value {
    let s = run(dir, &["compare", a, b, "--json"]);
    serde_json::from_str::<serde_json::Value>(&s).unwrap()["summary"].clone()
}

/// Median per-frame born/alive/mean-speed errors ≤ 10 %, occupancy overlap ≥ 0.8.
fn within_goals(label: &str, s: &serde_json::Value) {
    for k in [
        "born_median_rel_error",
        "alive_median_rel_error",
        "mean_speed_median_rel_error",
    ] {
        assert!(f(s, k) <= 0.10, "{label}: {k} {} > 0.10: {s}", f(s, k));
    }
    let o = f(s, "occupancy_overlap_median");
    assert!(o >= 0.8, "{label}: occupancy overlap {o} < 0.8: {s}");
}

#[test]
fn physics_caches_learned_back_match_the_physics_run_and_the_internal_recording() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = |name: &str, out: &str| {
        run(
            d,
            &[
                "scene", name, "--res", "16x32x32", "--frames", "24", "--output", out,
            ],
        )
    };
    scene("hellfire", "tr/fire.$F4.vdb");
    scene("fireball", "ho/fire.$F4.vdb");
    // the teacher: the paper's physics (`--preset paper`, as the internal recording) with birth
    // chance 1 (as the recording labels births), so the per-frame counts of the small held-out
    // scene are not dominated by Poisson noise
    let physics = |input: &str, out: &str| {
        run(
            d,
            &[
                "run",
                "--method",
                "physics",
                "--preset",
                "paper",
                "--birth-chance",
                "1",
                "--input",
                input,
                "--output",
                out,
            ],
        )
    };
    physics("tr/fire.$F4.vdb", "tr/ph.$F4.bgeo");
    physics("tr/fire.$F4.vdb", "tr/ph.$F4.ply");
    physics("ho/fire.$F4.vdb", "ho/ph.$F4.bgeo");

    // .bgeo and PLY caches hold the same flakes: the same datasets, the same model bytes
    let quick = |flakes: &str, out: &str| {
        run(
            d,
            &[
                "train",
                "--fire",
                "tr/fire.$F4.vdb",
                "--flakes",
                flakes,
                "--epochs",
                "1",
                "--batch",
                "4000",
                "--output",
                out,
            ],
        );
        Model::load(&d.join(out)).unwrap()
    };
    let (a, b) = (
        quick("tr/ph.$F4.bgeo", "qa.safetensors"),
        quick("tr/ph.$F4.ply", "qb.safetensors"),
    );
    assert_eq!(a.generator, b.generator);
    assert_eq!(a.modifier, b.modifier);
    for k in ["generator", "modifier"] {
        assert_eq!(a.meta.sample_counts[k], b.meta.sample_counts[k]);
    }
    let bins = |m: &Model| m.meta.sample_counts["scenes"][0]["records_per_bin"].clone();
    assert_eq!(bins(&a), bins(&b));
    assert!(a.meta.sample_counts["generator"]["born"].as_u64().unwrap() > 1000);

    // learned from the caches, evaluated on the held-out scene
    let s = run(
        d,
        &[
            "train",
            "--fire",
            "tr/fire.$F4.vdb",
            "--flakes",
            "tr/ph.$F4.bgeo",
            "--batch",
            "4000",
            "--eval-fire",
            "ho/fire.$F4.vdb",
            "--eval-flakes",
            "ho/ph.$F4.bgeo",
            "--output",
            "cache.safetensors",
            "--json",
        ],
    );
    let j: serde_json::Value = serde_json::from_str(s.trim()).unwrap();
    assert_eq!(j["schema"], "fireflakes.train-caches/1");
    let m = Model::load(&d.join("cache.safetensors")).unwrap();
    assert_eq!(m.meta.modifier_step, fireflakes::nn::ModifierStep::Frame);
    // the physics run's own death rules come back from the caches (max age 3 s, spread 0.5,
    // min speed 0.05 world units/s)
    let deaths = &m.meta.training["deaths"];
    assert!((f(deaths, "max_age") - 3.0).abs() < 0.01, "{deaths}");
    assert!((f(deaths, "life_spread") - 0.5).abs() < 0.02, "{deaths}");
    assert!((f(deaths, "min_speed") - 0.05).abs() < 0.005, "{deaths}");
    let trained = &j["eval"][0]["trained"];
    let births = trained["reference_births"].as_u64().unwrap();
    assert!(births > 5000, "{trained}");
    within_goals("model from physics caches", trained);

    // the model trained from the internal recording of the same scene, same settings
    run(
        d,
        &[
            "train",
            "--input",
            "tr/fire.$F4.vdb",
            "--batch",
            "4000",
            "--output",
            "internal.safetensors",
        ],
    );
    run(
        d,
        &[
            "run",
            "--preset",
            "paper",
            "--model",
            "internal.safetensors",
            "--input",
            "ho/fire.$F4.vdb",
            "--target-count",
            &births.to_string(),
            "--output",
            "ho/int.$F4.bgeo",
        ],
    );
    let internal = compare(d, "ho/ph.$F4.bgeo", "ho/int.$F4.bgeo");
    println!("held-out fireball, model from caches: {trained}\ninternal recording: {internal}");
    within_goals("model from the internal recording", &internal);
    // "a few percent": every median error within 3 points of the internal model's, the overlap
    // within 0.03
    for k in [
        "born_median_rel_error",
        "alive_median_rel_error",
        "mean_speed_median_rel_error",
        "occupancy_overlap_median",
    ] {
        let (c, i) = (f(trained, k), f(&internal, k));
        assert!(
            (c - i).abs() <= 0.03,
            "{k}: caches {c} vs internal {i}\n{trained}\n{internal}"
        );
    }
}

/// `../shared/fixtures/mantaflow-plume` from the crate root or an ancestor.
fn mantaflow() -> Option<PathBuf> {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/fixtures/mantaflow-plume"))
        .find(|p| p.join("fire_0016.vdb").is_file())
}

#[test]
fn foreign_simulator_is_learned_and_beats_the_default_model_on_unseen_frames() {
    // the shared material is part of CI: its absence must fail, never pass quietly
    let manta = mantaflow().expect(
        "../shared/fixtures/mantaflow-plume is absent: the foreign-simulator round trip cannot run",
    );
    // the simulator needs numpy and pyopenvdb (.ci/install-deps installs python3-openvdb)
    let py = "/usr/bin/python3";
    let has = Command::new(py)
        .args(["-c", "import numpy, pyopenvdb"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        has,
        "{py} lacks numpy/pyopenvdb: apt-get install python3-openvdb python3-numpy"
    );
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let fire = manta.join("fire_####.vdb");
    let fire = fire.to_str().unwrap();
    let sim = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/foreign_sim/ember_sim.py");
    let out = Command::new(py)
        .arg(&sim)
        .args([
            "--input",
            fire,
            "--units",
            "mantaflow",
            "--time-units-per-frame",
            "1.2",
            "--output",
            "em.$F4.ply",
            "--quiet",
        ])
        .current_dir(d)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // train on frames 1-12, run the model over 1-16, judge frames 13-16
    let s = run(
        d,
        &[
            "train",
            "--fire",
            fire,
            "--flakes",
            "em.$F4.ply",
            "--cache-frames",
            "1-12",
            "--holdout-frames",
            "0",
            "--batch",
            "4000",
            "--velocity-unit",
            "voxels-per-time-unit",
            "--time-units-per-frame",
            "1.2",
            "--temperature-scale",
            "1.4",
            "--eval-fire",
            fire,
            "--eval-flakes",
            "em.$F4.ply",
            "--output",
            "foreign.safetensors",
            "--json",
        ],
    );
    let j: serde_json::Value = serde_json::from_str(s.trim()).unwrap();
    let m = Model::load(&d.join("foreign.safetensors")).unwrap();
    // the simulator's life rule: life = 1 s · (1 − 0.4 U)
    let deaths = &m.meta.training["deaths"];
    assert!((f(deaths, "max_age") - 1.0).abs() < 0.01, "{deaths}");
    assert!((f(deaths, "life_spread") - 0.4).abs() < 0.01, "{deaths}");
    let frames = j["eval"][0]["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 16);
    let unseen: Vec<&serde_json::Value> = frames
        .iter()
        .filter(|x| x["frame"].as_i64().unwrap() >= 13)
        .collect();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        (v[(n - 1) / 2] + v[n / 2]) / 2.0
    };
    let rel = |who: &str, k: &str| {
        median(
            unseen
                .iter()
                .map(|x| {
                    let r = f(&x["reference"], k);
                    (f(&x[who], k) - r).abs() / r
                })
                .collect(),
        )
    };
    let overlap = |who: &str| {
        median(
            unseen
                .iter()
                .map(|x| f(&x[who], "occupancy_overlap"))
                .collect(),
        )
    };
    let (tb, ta, ts, to) = (
        rel("trained", "born"),
        rel("trained", "alive"),
        rel("trained", "mean_speed"),
        overlap("trained"),
    );
    let (db, da, ds, dov) = (
        rel("default_model", "born"),
        rel("default_model", "alive"),
        rel("default_model", "mean_speed"),
        overlap("default_model"),
    );
    let fig = format!(
        "frames 13-16, trained: born {tb:.3} alive {ta:.3} speed {ts:.3} overlap {to:.3}; \
         default: born {db:.3} alive {da:.3} speed {ds:.3} overlap {dov:.3}"
    );
    println!("{fig}");
    // the goals (10 %, 0.8); measured 0.064 / 0.018 / 0.013 / 0.804 with seed 0 (docs/training.md)
    assert!(tb <= 0.10 && ta <= 0.10 && ts <= 0.10, "{fig}");
    assert!(to >= 0.8, "{fig}");
    // clearly better than the built-in model: measured born 0.46, alive 0.09, speed 0.08, overlap
    // 0.67
    assert!(tb * 3.0 <= db, "{fig}");
    assert!(ta < da && ts < ds, "{fig}");
    assert!(to >= dov + 0.05, "{fig}");
}
