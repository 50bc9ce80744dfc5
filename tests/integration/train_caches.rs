//! `fireflakes train --fire … --flakes …` (learning from existing caches): bad caches are refused
//! with exit 2 naming the file and the frame; the round trips (physics caches, the foreign
//! simulator) live in `train_roundtrip`.

use crate::common;

use common::{code, fireflakes, stderr};
use std::path::Path;

/// A tiny fire sequence `fire.$F4.vdb`, frames 1..=n.
fn fire(dir: &Path, n: usize) {
    let out = fireflakes(
        [
            "--progress",
            "none",
            "scene",
            "attack",
            "--res",
            "8x16x8",
            "--frames",
            &n.to_string(),
            "--output",
            "fire.$F4.vdb",
        ],
        dir,
    );
    assert_eq!(code(&out), 0, "{}", stderr(&out));
}

/// One flake, written by hand (not the tool's writer): position, velocity, id.
struct P {
    p: [f32; 3],
    v: [f32; 3],
    id: i32,
}

/// A binary little-endian PLY with `x y z vx vy vz` and, when `with_id`, an `int id`.
fn ply(path: &Path, pts: &[P], with_id: bool) {
    let mut h = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float \
         y\nproperty float z\nproperty float vx\nproperty float vy\nproperty float vz\n",
        pts.len()
    );
    if with_id {
        h.push_str("property int id\n");
    }
    h.push_str("end_header\n");
    let mut b = h.into_bytes();
    for q in pts {
        for x in q.p.iter().chain(&q.v) {
            b.extend_from_slice(&x.to_le_bytes());
        }
        if with_id {
            b.extend_from_slice(&q.id.to_le_bytes());
        }
    }
    std::fs::write(path, b).unwrap();
}

/// Flakes 0..n of frame f, rising slowly through the middle of the box.
fn flakes(f: i64, n: i32) -> Vec<P> {
    (0..n)
        .map(|i| P {
            p: [0.1 * i as f32, 0.05 * f as f32, 0.0],
            v: [0.0, 1.2, 0.0],
            id: i,
        })
        .collect()
}

/// Frames `frames` of `fl.$F4.ply`, frame `bad` written by `make_bad` instead.
fn caches(dir: &Path, frames: &[i64], bad: i64, make_bad: impl Fn(&Path)) {
    for &f in frames {
        let p = dir.join(format!("fl.{f:04}.ply"));
        if f == bad {
            make_bad(&p);
        } else {
            ply(&p, &flakes(f, 2 + f as i32), true);
        }
    }
}

fn train(dir: &Path) -> std::process::Output {
    train_with(dir, &[])
}

/// `train --fire fire.$F4.vdb --flakes fl.$F4.ply --epochs 1 --output m.safetensors` + `extra`.
fn train_with(dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut a = vec![
        "--progress",
        "none",
        "train",
        "--fire",
        "fire.$F4.vdb",
        "--flakes",
        "fl.$F4.ply",
        "--epochs",
        "1",
        "--output",
        "m.safetensors",
    ];
    a.extend_from_slice(extra);
    fireflakes(a, dir)
}

/// Exit 2, the message names every one of `parts`, and no model was written.
fn refused(dir: &Path, out: &std::process::Output, parts: &[&str]) {
    let e = stderr(out);
    assert_eq!(code(out), 2, "{e}");
    for p in parts {
        assert!(e.contains(p), "{p:?} not in: {e}");
    }
    assert!(!e.contains("panicked"), "{e}");
    assert!(!dir.join("m.safetensors").exists());
}

#[test]
fn train_caches_without_ids_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fire(d, 4);
    caches(d, &[1, 2, 3, 4], 3, |p| ply(p, &flakes(3, 5), false));
    let out = train(d);
    refused(
        d,
        &out,
        &["fl.0003.ply", "frame 3", "no id attribute", "flake_id"],
    );
}

#[test]
fn train_caches_with_repeated_ids_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fire(d, 4);
    caches(d, &[1, 2, 3, 4], 2, |p| {
        let mut f = flakes(2, 4);
        f[3].id = 1;
        ply(p, &f, true)
    });
    let out = train(d);
    refused(
        d,
        &out,
        &[
            "fl.0002.ply",
            "frame 2",
            "id 1 appears twice",
            "points 1 and 3",
        ],
    );
}

#[test]
fn train_caches_with_nan_positions_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fire(d, 4);
    caches(d, &[1, 2, 3, 4], 4, |p| {
        let mut f = flakes(4, 6);
        f[5].p[1] = f32::NAN;
        ply(p, &f, true)
    });
    let out = train(d);
    refused(
        d,
        &out,
        &[
            "fl.0004.ply",
            "frame 4",
            "flake 5 (id 5)",
            "non-finite position",
        ],
    );
}

#[test]
fn train_caches_with_a_frame_missing_on_one_side_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fire(d, 5);
    // flake frame 3 missing
    caches(d, &[1, 2, 4, 5], 0, |_| {});
    let out = train(d);
    refused(d, &out, &["frame 3", "fl.0003.ply", "does not exist"]);
    // fire frame 2 missing (flakes complete)
    std::fs::remove_file(d.join("fire.0002.vdb")).unwrap();
    caches(d, &[3], 0, |_| {});
    let out = train(d);
    refused(d, &out, &["frame 2", "fire.0002.vdb", "does not exist"]);
}

#[test]
fn train_caches_with_mismatched_frame_ranges_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fire(d, 4);
    // fire 1-4, flakes 3-6
    caches(d, &[3, 4, 5, 6], 0, |_| {});
    let out = train(d);
    refused(
        d,
        &out,
        &[
            "frames 1-4",
            "frames 3-6",
            "frame 1",
            "fl.0001.ply",
            "does not exist",
        ],
    );
    // an explicit frame list must exist on both sides
    let out = train_with(d, &["--cache-frames", "3-6"]);
    refused(d, &out, &["frame 5", "fire.0005.vdb"]);
}

#[test]
fn train_caches_refuse_the_extended_modifier_a_rollout_and_perturbation() {
    for (flag, needle) in [
        (["--modifier-arch", "extended"], "paper's inputs only"),
        (["--modifier-rollout", "m0.safetensors"], "not from caches"),
        (["--modifier-perturb", "0.1"], "not from caches"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let out = train_with(d, &flag);
        refused(d, &out, &[flag[0], needle]);
    }
}

#[test]
fn train_caches_take_the_modifier_hidden_sizes() {
    let d = tempfile::tempdir().unwrap();
    let ok = |a: &[&str]| {
        let o = fireflakes(a, d.path());
        assert_eq!(code(&o), 0, "{a:?}: {}", stderr(&o));
    };
    ok(&[
        "scene",
        "hellfire",
        "--res",
        "12x24x12",
        "--frames",
        "8",
        "--out",
        "fire.$F4.vdb",
    ]);
    ok(&[
        "--progress",
        "none",
        "run",
        "--method",
        "physics",
        "--input",
        "fire.$F4.vdb",
        "--frames",
        "1-8",
        "--output",
        "fl.$F4.ply",
    ]);
    let o = train_with(d.path(), &["--modifier-hidden", "16,8"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let m = fireflakes::nn::Model::load(&d.path().join("m.safetensors")).unwrap();
    assert_eq!(m.meta.modifier_arch, "24-16-8-3");
    assert_eq!(m.modifier.dims(), vec![24, 16, 8, 3]);
    assert_eq!(
        m.meta.training["modifier_hidden"],
        serde_json::json!([16, 8])
    );
}
