//! The ember terms end to end (docs/physics.md, "Embers"): a sphere SDF in the path of the
//! mantaflow plume keeps every flake out on every frame, the ember flags are deterministic across
//! thread counts, and the default (`--preset paper`) caches carry no ember attributes.

use crate::common::fixture;
use fireflakes::field::IndexBox;
use fireflakes::vdb::{read_world_grid, write_level_set, GridUse};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fireflakes"))
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "exit {:?}\nstderr: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The mantaflow plume: the shared 16-frame cache when present, else the repository's frames
/// 1, 8, 16 (said loudly).
fn plume() -> (PathBuf, &'static str) {
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/mantaflow-plume");
    if shared.join("fire_0016.vdb").is_file() {
        (shared.join("fire_$F4.vdb"), "1-16")
    } else {
        println!("note: ../shared/fixtures/mantaflow-plume absent; using frames 1,8,16 of fixtures/valid/mantaflow");
        (fixture("valid/mantaflow/fire_$F4.vdb"), "1,8,16")
    }
}

/// Write a sphere level set (centre `c`, radius `r`, world units) on the fire's transform over the
/// index box `lo..=hi`.
fn sphere(fire: &Path, out: &Path, c: [f64; 3], r: f64, lo: [i32; 3], hi: [i32; 3]) -> f64 {
    let t = read_world_grid(fire, Some("density"), GridUse::Collision, 1 << 26)
        .unwrap()
        .transform;
    let mut sdf = Vec::new();
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            for i in lo[0]..=hi[0] {
                let w = [i, j, k];
                let w = [0, 1, 2].map(|a| t.origin[a] + w[a] as f64 * t.voxel_size[a]);
                let d =
                    ((w[0] - c[0]).powi(2) + (w[1] - c[1]).powi(2) + (w[2] - c[2]).powi(2)).sqrt();
                sdf.push((d - r) as f32);
            }
        }
    }
    write_level_set(out, "surface", IndexBox::new(lo, hi), &t, &sdf, 3.0, &[]).unwrap();
    t.voxel_size[0]
}

fn run(input: &Path, frames: &str, out: &Path, threads: &str, extra: &[&str]) -> Output {
    bin()
        .args([
            "--progress",
            "none",
            "--threads",
            threads,
            "run",
            "--method",
            "physics",
        ])
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(out.join("fl.$F4.ply"))
        .args(["--frames", frames, "--seed", "3", "--birth-chance", "1"])
        .args([
            "--velocity-unit",
            "voxels-per-time-unit",
            "--time-units-per-frame",
            "1.2",
        ])
        .args(extra)
        .output()
        .unwrap()
}

fn frames_of(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect();
    v.sort();
    v
}

#[test]
fn no_flake_ends_a_frame_inside_a_sphere_in_the_plume_and_ember_runs_are_thread_independent() {
    let d = tempfile::tempdir().unwrap();
    let (input, frames) = plume();
    let first = PathBuf::from(input.to_string_lossy().replace("$F4", "0001"));
    // the plume (64×96×64 voxels, source around x, z ≈ 31.5, y ≈ 11..17) rises through a sphere
    // of 7 voxels centred at y = 36, on its own 33³ level set
    let t = read_world_grid(&first, Some("density"), GridUse::Collision, 1 << 26)
        .unwrap()
        .transform;
    let world = |a: usize, i: f64| t.origin[a] + i * t.voxel_size[a];
    let c = [world(0, 31.5), world(1, 36.0), world(2, 31.5)];
    let r = 7.0 * t.voxel_size[0];
    let sdf = d.path().join("sphere.vdb");
    let h = sphere(&first, &sdf, c, r, [15, 20, 15], [48, 52, 48]);
    let sdf_s = sdf.to_string_lossy().into_owned();
    let inside = |dir: &Path| -> (usize, usize) {
        let mut n = 0;
        let mut total = 0;
        for (p, _) in frames_of(dir) {
            let f = fireflakes::cache::read(&p).unwrap();
            total += f.len();
            for k in 0..f.len() {
                let q = [f.px[k], f.py[k], f.pz[k]].map(|x| x as f64);
                let dist =
                    ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2)).sqrt();
                // trilinear sampling of the level set: within 0.1 voxel of the true sphere
                if dist < r - 0.1 * h {
                    n += 1;
                }
            }
        }
        (n, total)
    };
    // without the obstacle the sphere's volume sees flakes: the test is not vacuous
    let free = d.path().join("free");
    ok(&run(&input, frames, &free, "2", &[]));
    let (n_free, total_free) = inside(&free);
    assert!(
        n_free > 20,
        "{n_free} of {total_free} flakes inside without collision"
    );
    // with it none, on any frame, also bouncing ash with the ember preset, wind and turbulence
    let ember: &[&str] = &[
        "--collision",
        &sdf_s,
        "--preset",
        "ember",
        "--wind",
        "0.05,0,0",
        "--turbulence",
        "0.05,8",
        "--bounce",
        "0.5",
        "--with-cd",
    ];
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    ok(&run(&input, frames, &a, "1", ember));
    ok(&run(&input, frames, &b, "2", ember));
    let (n, total) = inside(&a);
    assert_eq!(n, 0, "{n} of {total} flakes inside the sphere");
    assert!(total > 100, "{total}");
    let same = |x: &Path, y: &Path| {
        let n = |v: Vec<(PathBuf, Vec<u8>)>| -> Vec<(std::ffi::OsString, Vec<u8>)> {
            v.into_iter()
                .map(|(p, b)| (p.file_name().unwrap().to_owned(), b))
                .collect()
        };
        n(frames_of(x)) == n(frames_of(y))
    };
    assert!(same(&a, &b), "--threads 1 and 2 differ");
    // a chunked, resumed run with the same flags equals the one run byte for byte
    let (c1, c2) = if frames == "1-16" {
        ("1-8", "9-16")
    } else {
        ("1,8", "16")
    };
    let ch = d.path().join("chunked");
    let ck = d.path().join("ck").to_string_lossy().into_owned();
    let e1: Vec<&str> = ember.iter().copied().chain(["--checkpoint", &ck]).collect();
    let e2: Vec<&str> = e1.iter().copied().chain(["--resume"]).collect();
    ok(&run(&input, c1, &ch, "2", &e1));
    ok(&run(&input, c2, &ch, "1", &e2));
    assert!(same(&ch, &a), "chunked+resumed differs from one run");
    // the ember preset's caches carry orient/w/ash; the paper's (the default) none
    let last = frames_of(&a).pop().unwrap().0;
    let f = fireflakes::cache::read(&last).unwrap();
    let sp = f.spin.as_ref().expect("orient and w in the ember cache");
    for k in 0..f.len() {
        let q = sp.orient(k);
        let len = (q.iter().map(|x| x * x).sum::<f32>()).sqrt();
        assert!((len - 1.0).abs() < 1e-4, "|orient| = {len}");
    }
    assert!(f.state.is_some());
    let plain = frames_of(&free).pop().unwrap().0;
    let g = fireflakes::cache::read(&plain).unwrap();
    assert!(g.spin.is_none() && g.state.is_none());
}

#[test]
fn scene_solids_as_a_moving_collision_pattern_keep_every_flake_out_on_every_frame() {
    // `scene --solids` writes the moving bodies of the scene as level sets per frame; `run
    // --collision` with that pattern must leave no flake inside the frame's solid
    let d = tempfile::tempdir().unwrap();
    let fire = d.path().join("fire.$F4.vdb");
    let solid = d.path().join("solid.$F4.vdb");
    let o = bin()
        .args(["--progress", "none", "scene", "rotating-fireball"])
        .args(["--res", "16x32x32", "--frames", "12", "--output"])
        .arg(&fire)
        .arg("--solids")
        .arg(&solid)
        .output()
        .unwrap();
    ok(&o);
    let run = |out: &Path, extra: &[&str]| {
        bin()
            .args(["--progress", "none", "run", "--method", "physics"])
            .arg("--input")
            .arg(&fire)
            .arg("--output")
            .arg(out.join("fl.$F4.ply"))
            .args(["--seed", "5", "--birth-chance", "1"])
            .args(extra)
            .output()
            .unwrap()
    };
    // φ of the frame's solid at every flake of that frame's cache: (flakes inside, flakes)
    let inside = |dir: &Path| -> (usize, usize, usize) {
        let (mut n, mut total, mut frames_with) = (0, 0, 0);
        for f in 1..=12 {
            let s = PathBuf::from(solid.to_string_lossy().replace("$F4", &format!("{f:04}")));
            let g = read_world_grid(&s, None, GridUse::Collision, 1 << 26).unwrap();
            let h = g.voxel_size();
            let c = fireflakes::cache::read(&dir.join(format!("fl.{f:04}.ply"))).unwrap();
            total += c.len();
            let k = (0..c.len())
                .filter(|&k| g.sample([c.px[k], c.py[k], c.pz[k]]) < -1e-4 * h)
                .count();
            n += k;
            frames_with += usize::from(k > 0);
        }
        (n, total, frames_with)
    };
    let free = d.path().join("free");
    ok(&run(&free, &[]));
    let (n_free, total_free, frames_free) = inside(&free);
    // not vacuous: without the collision the moving solid holds flakes on several frames
    assert!(
        n_free > 10 && frames_free >= 3,
        "{n_free} of {total_free} flakes inside on {frames_free} frames without collision"
    );
    let col = d.path().join("col");
    let pat = solid.to_string_lossy().into_owned();
    ok(&run(&col, &["--collision", &pat, "--bounce", "0.3"]));
    let (n, total, _) = inside(&col);
    assert_eq!(n, 0, "{n} of {total} flakes inside the moving solid");
    assert!(total > total_free / 4, "{total} vs {total_free}");
}
