//! `fireflakes run --method physics` end to end: VDB sequence in, a cache per frame out, stats.

use fireflakes::plume::{plume_frame, PlumeParams};
use fireflakes::vdb::{self, WriteOptions};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fireflakes"))
}

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}

/// Frames `frames` of the small analytic plume as `dir/fire.NNNN.vdb`.
fn write_plume(dir: &Path, frames: std::ops::RangeInclusive<i64>) {
    let p = PlumeParams::small();
    for f in frames {
        let fire = plume_frame(&p, f);
        vdb::write_fire_frame(
            &dir.join(format!("fire.{f:04}.vdb")),
            &fire,
            &WriteOptions::default(),
        )
        .unwrap();
    }
}

fn run(dir: &Path, out: &str, extra: &[&str]) -> Output {
    let input = dir.join("fire.$F4.vdb");
    let output = dir.join(out);
    bin()
        .args([
            "--progress",
            "none",
            "run",
            "--method",
            "physics",
            "--input",
        ])
        .arg(&input)
        .arg("--output")
        .arg(&output)
        .args(extra)
        .output()
        .unwrap()
}

/// Vertex count and id column of a binary PLY written by `run` (x..pscale float, id uint).
fn read_ply(path: &Path) -> (usize, Vec<u32>) {
    let f = fireflakes::cache::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (f.len(), f.id.clone())
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn writes_a_cache_every_frame_with_stats() {
    let dir = tempfile::tempdir().unwrap();
    write_plume(dir.path(), 1..=6);
    let stats = dir.path().join("stats.json");
    let o = run(
        dir.path(),
        "out/flakes.$F4.ply",
        &[
            "--frames",
            "1-6",
            "--seed",
            "3",
            "--birth-chance",
            "0.5",
            "--stats",
            stats.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let table = stderr(&o);
    assert!(
        table.contains("birth") && table.contains("advect"),
        "{table}"
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    let frames = doc["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 6);
    let mut alive_prev = 0u64;
    for (i, fr) in frames.iter().enumerate() {
        let f = i as i64 + 1;
        assert_eq!(fr["frame"].as_i64(), Some(f));
        let born = fr["born"].as_u64().unwrap();
        let died = fr["died"].as_u64().unwrap();
        let alive = fr["alive"].as_u64().unwrap();
        assert_eq!(alive, alive_prev + born - died);
        alive_prev = alive;
        assert!(alive > 0, "frame {f}: no flakes");
        assert!(fr["mean_speed"].as_f64().unwrap() > 0.1);
        let cache = dir.path().join(format!("out/flakes.{f:04}.ply"));
        let (n, ids) = read_ply(&cache);
        assert_eq!(n as u64, alive, "frame {f}");
        // flakes are in slab order (pipeline::slab_order), every id once
        let mut sorted = ids.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), ids.len(), "frame {f}: repeated ids");
    }
    assert_eq!(doc["birth"]["birth_chance"].as_f64(), Some(0.5));
}

#[test]
fn one_and_two_threads_give_identical_caches() {
    let dir = tempfile::tempdir().unwrap();
    write_plume(dir.path(), 1..=5);
    let mut outs = Vec::new();
    for t in ["1", "2"] {
        let o = run(
            dir.path(),
            &format!("t{t}/flakes.$F4.ply"),
            &["--threads", t, "--seed", "9", "--birth-chance", "0.4"],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        outs.push(
            (1..=5)
                .map(|f| std::fs::read(dir.path().join(format!("t{t}/flakes.{f:04}.ply"))).unwrap())
                .collect::<Vec<_>>(),
        );
    }
    assert_eq!(outs[0], outs[1]);
    assert!(outs[0][4].len() > 1000);
}

#[test]
fn a_missing_frame_and_bad_flags_are_named_errors() {
    let dir = tempfile::tempdir().unwrap();
    write_plume(dir.path(), 1..=2);
    let o = run(dir.path(), "flakes.$F4.ply", &["--frames", "1-3"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("fire.0003.vdb"), "{}", stderr(&o));
    let o = run(dir.path(), "flakes.$F4.ply", &["--birth-chance=-1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--birth-chance"), "{}", stderr(&o));
    let o = run(dir.path(), "flakes.$F4.ply", &["--fps", "0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--fps"), "{}", stderr(&o));
    let o = run(dir.path(), "flakes.$F4.xyz", &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--output"), "{}", stderr(&o));
}

#[test]
fn the_mantaflow_plume_gives_flakes_every_frame() {
    // frames 1, 8, 16 of the real mantaflow cache: heat 0–1.75, velocity in cells per time unit,
    // 1.2 time units per frame
    let dir = tempfile::tempdir().unwrap();
    let stats = dir.path().join("stats.json");
    let o = bin()
        .args([
            "--progress",
            "none",
            "run",
            "--method",
            "physics",
            "--input",
        ])
        .arg(fixture("valid/mantaflow/fire_$F4.vdb"))
        .arg("--output")
        .arg(dir.path().join("flakes.$F4.ply"))
        .args([
            "--frames",
            "1,8,16",
            "--velocity-unit",
            "voxels-per-time-unit",
            "--time-units-per-frame",
            "1.2",
            "--stats",
        ])
        .arg(&stats)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    for fr in doc["frames"].as_array().unwrap() {
        let f = fr["frame"].as_i64().unwrap();
        assert!(fr["alive"].as_u64().unwrap() > 0, "frame {f}: {fr}");
        let (n, _) = read_ply(&dir.path().join(format!("flakes.{f:04}.ply")));
        assert_eq!(n as u64, fr["alive"].as_u64().unwrap());
    }
}
