//! The ember terms end to end (docs/physics.md, "Embers"): a sphere SDF in the path of the
//! mantaflow plume keeps every flake out on every frame, the ember flags are deterministic across
//! thread counts, a default run (`--preset ember`) is an ember shower, and `--preset paper` is the
//! earlier default byte for byte (golden caches) and carries no ember attributes.

use crate::common::fixture;
use fireflakes::field::{FireFrame, IndexBox};
use fireflakes::flakes::state::ASH;
use fireflakes::flakes::Flakes;
use fireflakes::vdb::{read_world_grid, write_level_set, GridUse};
use std::collections::HashMap;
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
        crate::common::loud("../shared/fixtures/mantaflow-plume absent: using frames 1,8,16 of fixtures/valid/mantaflow");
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
    ok(&run(&input, frames, &free, "2", &["--preset", "paper"]));
    let (n_free, total_free) = inside(&free);
    assert!(
        n_free > 20,
        "{n_free} of {total_free} flakes inside without collision"
    );
    // with it none, on any frame, also bouncing ash with the (default) ember preset, wind and
    // turbulence
    let ember: &[&str] = &[
        "--collision",
        &sdf_s,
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
    // the ember preset's (the default) caches carry orient/w/ash; the paper's none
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

/// `scene fireball` at 16×32×32 for `frames` frames in `dir`; the pattern.
fn fireball(dir: &Path, frames: usize) -> PathBuf {
    let fire = dir.join("fire.$F4.vdb");
    let o = bin()
        .args([
            "--progress",
            "none",
            "scene",
            "fireball",
            "--res",
            "16x32x32",
        ])
        .arg("--frames")
        .arg(frames.to_string())
        .arg("--output")
        .arg(&fire)
        .output()
        .unwrap();
    ok(&o);
    fire
}

fn cache(dir: &Path, f: i64) -> Flakes {
    fireflakes::cache::read(&dir.join(format!("fl.{f:04}.ply")))
        .unwrap_or_else(|e| panic!("{}: frame {f}: {e}", dir.display()))
}

fn is_ash(fl: &Flakes, k: usize) -> bool {
    fl.state.as_ref().expect("the ash column")[k] & ASH != 0
}

fn stats(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn a_default_run_on_a_built_in_scene_is_an_ember_shower() {
    // issue 15 item 1: with no ember flag at all, flakes burn and shrink, go out, and the ash falls
    let d = tempfile::tempdir().unwrap();
    const N: i64 = 30;
    let fire = fireball(d.path(), N as usize);
    let run_with = |threads: &str, out: &Path, extra: &[&str]| {
        bin()
            .args(["--progress", "none", "--threads", threads, "run", "--input"])
            .arg(&fire)
            .arg("--output")
            .arg(out.join("fl.$F4.ply"))
            .args(["--seed", "2"])
            .args(extra)
            .output()
            .unwrap()
    };
    let run = |out: &Path, extra: &[&str]| run_with("2", out, extra);
    // the default run: neural, `--preset ember`
    let neural = d.path().join("neural");
    ok(&run(&neural, &[]));
    // deterministic with the default: one thread, and two chunks resumed from the checkpoint
    // (taken at frame 15, when ash already exists: see the counts below)
    let one = d.path().join("one-thread");
    ok(&run_with("1", &one, &[]));
    assert!(
        frames_of_ext(&one, "ply") == frames_of_ext(&neural, "ply"),
        "--threads 1 and 2 differ"
    );
    let chunked = d.path().join("chunked");
    let ck = d.path().join("ck").to_string_lossy().into_owned();
    let c = ["--frames", "1-30", "--checkpoint", &ck, "--chunk"];
    ok(&run(&chunked, &[&c[..], &["1/2"]].concat()));
    assert!(cache(&chunked, 15)
        .state
        .as_ref()
        .unwrap()
        .iter()
        .any(|s| s & ASH != 0));
    // the default moves ash with the network and records nothing of it (older checkpoints
    // resume as before); a resume that asks for the physics' ash motion is refused, naming it
    let k = fireflakes::checkpoint::Checkpoint::load(Path::new(&ck))
        .unwrap()
        .expect("chunk 1's checkpoint");
    assert!(k.key.get("ash_motion").is_none(), "{}", k.key);
    let o = run(
        &d.path().join("from-network"),
        &[
            "--frames",
            "1-30",
            "--checkpoint",
            &ck,
            "--chunk",
            "2/2",
            "--resume",
            "--ash-motion",
            "physics",
        ],
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.code() == Some(2)
            && e.contains("--ash-motion")
            && e.contains("network, the default"),
        "{e}"
    );
    ok(&run_with(
        "1",
        &chunked,
        &[&c[..], &["2/2", "--resume"]].concat(),
    ));
    assert!(
        frames_of_ext(&chunked, "ply") == frames_of_ext(&neural, "ply"),
        "chunked + resumed differs from the one run"
    );
    // the same with a per-frame local model and `--ash-motion physics` (its ash moved by the
    // physics integrator after the network's pass): thread counts and chunks resumed from a
    // checkpoint with ash give the bytes of one run, and the ash moves otherwise than the
    // network moves it
    let l2 = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/per-frame-local.safetensors"
    );
    let m = ["--model", l2, "--ash-motion", "physics"];
    let l2_one = d.path().join("l2");
    ok(&run(&l2_one, &m));
    let l2_t1 = d.path().join("l2-one-thread");
    ok(&run_with("1", &l2_t1, &m));
    assert!(
        frames_of_ext(&l2_t1, "ply") == frames_of_ext(&l2_one, "ply"),
        "L2: --threads 1 and 2 differ"
    );
    let l2_ch = d.path().join("l2-chunked");
    let ck2 = d.path().join("ck-l2").to_string_lossy().into_owned();
    let c2 = ["--frames", "1-30", "--checkpoint", &ck2, "--chunk"];
    ok(&run(&l2_ch, &[&c2[..], &["1/2"], &m].concat()));
    ok(&run_with(
        "1",
        &l2_ch,
        &[&c2[..], &["2/2", "--resume"], &m].concat(),
    ));
    assert!(
        frames_of_ext(&l2_ch, "ply") == frames_of_ext(&l2_one, "ply"),
        "L2: chunked + resumed differs from the one run"
    );
    assert!(cache(&l2_one, N)
        .state
        .as_ref()
        .unwrap()
        .iter()
        .any(|s| s & ASH != 0));
    let l2_net = d.path().join("l2-network");
    ok(&run(&l2_net, &["--model", l2]));
    assert!(
        cache(&l2_net, N) != cache(&l2_one, N),
        "--ash-motion physics changes nothing"
    );
    // --burn-rate 0.15/s of the preset, over one frame at 24 fps
    let shrink = (-0.15f64 / 24.0).exp();
    let mut prev: Option<Flakes> = None;
    let (mut shrunk, mut ash_kept, mut ash_last) = (0, 0, 0);
    let (mut vy_ash, mut n_ash, mut vy_burn, mut n_burn) = (0.0f64, 0usize, 0.0f64, 0usize);
    for f in 1..=N {
        let fl = cache(&neural, f);
        assert!(
            fl.spin.is_some(),
            "frame {f}: no orient/w in a default cache"
        );
        let ash: Vec<bool> = (0..fl.len()).map(|k| is_ash(&fl, k)).collect();
        ash_last = ash.iter().filter(|a| **a).count();
        if f == 1 {
            assert_eq!(ash_last, 0, "flakes are born burning");
        }
        if f > N - 10 {
            for (k, &a) in ash.iter().enumerate() {
                if a {
                    vy_ash += fl.vy[k] as f64;
                    n_ash += 1;
                } else {
                    vy_burn += fl.vy[k] as f64;
                    n_burn += 1;
                }
            }
        }
        if let Some(p) = &prev {
            let at: HashMap<u32, usize> = p.id.iter().enumerate().map(|(k, &i)| (i, k)).collect();
            for k in 0..fl.len() {
                let Some(&j) = at.get(&fl.id[k]) else {
                    continue;
                };
                let r = fl.pscale[k] as f64 / p.pscale[j] as f64;
                if !is_ash(p, j) && !ash[k] {
                    // burning flakes shrink by exactly e^(−k_b Δτ) per frame
                    assert!(
                        (r - shrink).abs() < 2e-6,
                        "frame {f}, id {}: pscale × {r}, want {shrink}",
                        fl.id[k]
                    );
                    shrunk += 1;
                } else if is_ash(p, j) {
                    assert!(ash[k], "frame {f}, id {}: ash relit", fl.id[k]);
                    assert_eq!(r, 1.0, "frame {f}, id {}: ash shrinks", fl.id[k]);
                    ash_kept += 1;
                }
            }
        }
        prev = Some(fl);
    }
    assert!(shrunk > 10_000, "{shrunk} burning flake-frames");
    // flakes go out: ash on the last frame, kept over frames (--ash keep)
    assert!(ash_last >= 50, "{ash_last} ash flakes on frame {N}");
    assert!(ash_kept >= 200, "{ash_kept} ash flake-frames");
    // over the last 10 frames the burning flakes rise, the ash falls
    let (vy_ash, vy_burn) = (vy_ash / n_ash as f64, vy_burn / n_burn as f64);
    assert!(
        vy_burn > 0.2 && vy_ash < -0.2,
        "mean vy: burning {vy_burn}, ash {vy_ash}"
    );

    // physics, every candidate born (more ash): the ash's vertical velocity relative to the air
    // at it trends towards the terminal velocity of gravity and drag (docs/physics.md) —
    // dv/dτ = −g − c_flow v − c_drag|v| v: v_t = (−c_flow + √(c_flow² + 4 c_drag g)) / (2 c_drag)
    let (c_flow, c_drag, g) = (2.0f64, 0.5f64, 9.81f64);
    let v_t = (-c_flow + (c_flow * c_flow + 4.0 * c_drag * g).sqrt()) / (2.0 * c_drag);
    let input = fireflakes::input::FireInput::new(fire.to_string_lossy());
    let frames: Vec<FireFrame> = (1..=N)
        .map(|f| {
            let p = PathBuf::from(fire.to_string_lossy().replace("$F4", &format!("{f:04}")));
            input.read(f, &p).unwrap()
        })
        .collect();
    // relative vertical velocities of flakes that have been ash for ≥ 6 frames (≈ 1.2 time
    // constants 1/(c_flow + 2 c_drag v_t) of the approach)
    let relative = |dir: &Path| -> Vec<f64> {
        let mut since: HashMap<u32, i64> = HashMap::new();
        let mut rel = Vec::new();
        for f in 1..=N {
            let fl = cache(dir, f);
            let fr = &frames[f as usize - 1];
            for k in 0..fl.len() {
                if !is_ash(&fl, k) {
                    continue;
                }
                let first = *since.entry(fl.id[k]).or_insert(f);
                if f - first >= 6 {
                    let u = fr.sample_vel(fr.world_to_local([fl.px[k], fl.py[k], fl.pz[k]]));
                    rel.push(fl.vy[k] as f64 - u[1] as f64);
                }
            }
        }
        rel.sort_by(f64::total_cmp);
        rel
    };
    let physics = d.path().join("physics");
    ok(&run(
        &physics,
        &["--method", "physics", "--birth-chance", "1"],
    ));
    let rel = relative(&physics);
    assert!(rel.len() >= 100, "{} old-ash samples", rel.len());
    let median = rel[rel.len() / 2];
    // falling relative to the air, at most at the terminal speed (the flutter's normal drag of
    // the preset slows the fall below v_t; an overshoot would mean missing drag)
    assert!(
        median < -0.4 * v_t && rel[0] > -1.15 * v_t,
        "relative vy of old ash: median {median}, fastest {}, v_t {v_t}",
        rel[0]
    );
    // without gravity the same ash only drifts with the air: gravity makes it fall
    let weightless = d.path().join("weightless");
    ok(&run(
        &weightless,
        &[
            "--method",
            "physics",
            "--birth-chance",
            "1",
            "--gravity",
            "0",
        ],
    ));
    let rel0 = relative(&weightless);
    let median0 = rel0[rel0.len() / 2];
    assert!(
        median0.abs() < 0.2 * v_t,
        "relative vy of old ash without gravity: median {median0}"
    );
}

/// Physics on the repository's mantaflow frames 1, 8, 16 (the plume's units by hand).
fn paper_run(out: &Path, extra: &[&str]) -> Output {
    bin()
        .args(["--progress", "none", "run", "--method", "physics"])
        .arg("--input")
        .arg(fixture("valid/mantaflow/fire_$F4.vdb"))
        .arg("--output")
        .arg(out.join("fl.$F4.ply"))
        .args(["--frames", "1,8,16", "--seed", "3", "--with-cd"])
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

#[test]
fn the_paper_preset_is_the_earlier_default_byte_for_byte() {
    // golden caches written by the binary whose default was the paper's behaviour (main at
    // 9888f53, the command of `paper_run` without --preset; fixtures/valid/paper-default/README.md)
    let d = tempfile::tempdir().unwrap();
    let paper = d.path().join("paper");
    ok(&paper_run(&paper, &["--preset", "paper"]));
    let golden = fixture("valid/paper-default");
    for f in ["0001", "0008", "0016"] {
        let name = format!("fl.{f}.ply");
        let (a, b) = (
            std::fs::read(paper.join(&name)).unwrap(),
            std::fs::read(golden.join(&name)).unwrap(),
        );
        assert!(
            a == b,
            "frame {f}: --preset paper differs from the earlier default ({} vs {} bytes)",
            a.len(),
            b.len()
        );
    }
    // the default differs from it (not vacuous): ember attributes, ash
    let default = d.path().join("default");
    ok(&paper_run(&default, &[]));
    let g = cache(&default, 16);
    assert!(g.spin.is_some() && g.state.is_some());
    assert!(cache(&paper, 16).spin.is_none());

    // neural (whose kernel bits depend on the CPU, so no golden): `--preset paper` equals the
    // ember preset with every one of its terms explicitly off, and differs from the default
    let fire = fireball(d.path(), 12);
    let run = |out: &Path, extra: &[&str]| {
        let s = out.join("stats.json");
        let o = bin()
            .args(["--progress", "none", "run", "--input"])
            .arg(&fire)
            .arg("--output")
            .arg(out.join("fl.$F4.ply"))
            .args(["--seed", "7", "--stats"])
            .arg(&s)
            .args(extra)
            .output()
            .unwrap();
        ok(&o);
        (frames_of_ext(out, "ply"), stats(&s))
    };
    let (p, ps) = run(&d.path().join("np"), &["--preset", "paper"]);
    let off = [
        "--preset",
        "ember",
        "--extinguish-temperature",
        "-inf",
        "--burn-rate",
        "0",
        "--flutter",
        "0",
        "--tumble",
        "off",
    ];
    let (o, _) = run(&d.path().join("off"), &off);
    let (e, es) = run(&d.path().join("ne"), &[]);
    assert_eq!(p.len(), 12);
    assert!(
        p == o,
        "--preset paper differs from the ember terms switched off"
    );
    assert!(p != e, "--preset paper equals the default");
    // the stats record the resolved ember parameters, the paper's not at all (its run key is
    // that of earlier versions)
    assert!(ps["params"].get("ember").is_none(), "{}", ps["params"]);
    assert_eq!(
        es["params"]["ember"]["extinguish_temperature"],
        0.2f32 as f64
    );
    assert_eq!(es["params"]["ember"]["tumble"], true);
}

fn frames_of_ext(dir: &Path, ext: &str) -> Vec<(std::ffi::OsString, Vec<u8>)> {
    frames_of(dir)
        .into_iter()
        .filter(|(p, _)| p.extension().is_some_and(|e| e == ext))
        .map(|(p, b)| (p.file_name().unwrap().to_owned(), b))
        .collect()
}

#[test]
fn a_checkpoint_of_the_other_preset_is_refused_naming_preset() {
    // a checkpoint written under the earlier default (the paper's settings) must not resume
    // under the new default's parameters, nor the other way round (chunks 1/2 = frames 1, 8 and
    // 2/2 = frame 16 of `paper_run`)
    let d = tempfile::tempdir().unwrap();
    let chunk = |ck: &str, out: &Path, k: &str, extra: &[&str]| {
        let mut a = vec!["--checkpoint", ck, "--chunk", k];
        if k != "1/2" {
            a.push("--resume");
        }
        a.extend_from_slice(extra);
        paper_run(out, &a)
    };
    let refused = |o: Output| -> String {
        let e = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(o.status.code(), Some(2), "{e}");
        e
    };
    let ck = d.path().join("ck").to_string_lossy().into_owned();
    let out = d.path().join("out");
    ok(&chunk(&ck, &out, "1/2", &["--preset", "paper"]));
    let e = refused(chunk(&ck, &out, "2/2", &[]));
    assert!(
        e.contains("--preset: the checkpoint in")
            && e.contains("params.ember = (not recorded: the paper's")
            && e.contains("resumes with --preset paper"),
        "{e}"
    );
    assert!(!out.join("fl.0016.ply").exists(), "nothing written");
    // with the checkpoint's preset it resumes, and equals the one run
    ok(&chunk(&ck, &out, "2/2", &["--preset", "paper"]));
    let one = d.path().join("one");
    ok(&paper_run(&one, &["--preset", "paper"]));
    assert_eq!(frames_of_ext(&one, "ply"), frames_of_ext(&out, "ply"));
    // a default (ember) checkpoint resumed with --preset paper: refused the same way
    let ck2 = d.path().join("ck2").to_string_lossy().into_owned();
    let out2 = d.path().join("out2");
    ok(&chunk(&ck2, &out2, "1/2", &[]));
    let e = refused(chunk(&ck2, &out2, "2/2", &["--preset", "paper"]));
    assert!(
        e.contains("--preset: the checkpoint in") && e.contains("\"tumble\":true"),
        "{e}"
    );
    // one changed ember flag is named by its own flag
    let e = refused(chunk(&ck2, &out2, "2/2", &["--burn-rate", "0.3"]));
    assert!(e.contains("--burn-rate: the checkpoint in"), "{e}");
    // and the default chunks resume into the default one run (ember columns in the checkpoint)
    ok(&chunk(&ck2, &out2, "2/2", &[]));
    let one2 = d.path().join("one2");
    ok(&paper_run(&one2, &[]));
    assert_eq!(frames_of_ext(&one2, "ply"), frames_of_ext(&out2, "ply"));
}
