//! `compare` (curves, golden gate) and `render` through the binary.

use crate::common;
use common::{code, fireflakes, stderr, stdout};
use fireflakes::cache::{self, CacheMeta};
use fireflakes::flakes::{Flake, Flakes};
use fireflakes::rng::{Counter, Stream};
use std::path::Path;

fn frame(k: u32) -> Flakes {
    let mut f = Flakes::new();
    let mut c = Counter::new(9, k as i64, 0, Stream::Training);
    // ids k*20 .. k*20+200: 20 new flakes per frame, 20 gone
    for i in 0..200u32 {
        f.push(Flake {
            p: [c.uniform(), c.uniform() * 2.0, c.uniform()],
            v: [c.normal() * 0.1, 1.0 + c.uniform(), 0.0],
            temperature: c.uniform() * 1.5,
            age: 0.1,
            life: 2.0,
            pscale: 0.01,
            id: k * 20 + i,
        });
    }
    f
}

fn write_seq(dir: &Path, name: &str, frames: &[Flakes]) {
    for (i, f) in frames.iter().enumerate() {
        let fr = i as i64 + 1;
        let meta = CacheMeta {
            frame: fr,
            ..Default::default()
        };
        cache::write(&dir.join(format!("{name}.{fr:04}.bgeo")), f, &meta).unwrap();
    }
}

#[test]
fn compare_of_a_cache_with_itself_is_zero_error_and_exit_0() {
    let d = tempfile::tempdir().unwrap();
    let frames: Vec<Flakes> = (0..4).map(frame).collect();
    write_seq(d.path(), "a", &frames);
    let o = fireflakes(
        [
            "compare",
            "a.$F4.bgeo",
            "a.$F4.bgeo",
            "--json",
            "--plot",
            "c.png",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let s = &j["summary"];
    assert_eq!(s["frames"], 4);
    assert_eq!(s["born_median_rel_error"], 0.0);
    assert_eq!(s["alive_median_rel_error"], 0.0);
    assert_eq!(s["mean_speed_median_rel_error"], 0.0);
    assert_eq!(s["occupancy_overlap_median"], 1.0);
    assert_eq!(j["frames"][1]["a"]["born"], 20);
    assert_eq!(j["frames"][0]["a"]["born"], 200);
    let png = std::fs::read(d.path().join("c.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn golden_check_passes_on_identical_and_names_the_drifting_frame() {
    let d = tempfile::tempdir().unwrap();
    let frames: Vec<Flakes> = (0..4).map(frame).collect();
    std::fs::create_dir(d.path().join("golden")).unwrap();
    write_seq(&d.path().join("golden"), "fl", &frames);
    write_seq(d.path(), "fl", &frames);
    let o = fireflakes(["compare", "--golden", "golden", "fl.$F4.bgeo"], d.path());
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(stderr(&o).contains("golden check passed"), "{}", stderr(&o));

    let mut bad = frames.clone();
    bad[2].vy.iter_mut().for_each(|v| *v *= 1.05); // frame 3 drifts by 5% in speed
    write_seq(d.path(), "fl", &bad);
    let o = fireflakes(["compare", "--golden", "golden", "fl.$F4.bgeo"], d.path());
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    let out = stdout(&o);
    let drifts: Vec<&str> = out.lines().filter(|l| l.starts_with("DRIFT")).collect();
    assert!(!drifts.is_empty(), "{out}");
    assert!(
        drifts.iter().all(|l| l.starts_with("DRIFT frame 3:")),
        "{out}"
    );
    assert!(drifts.iter().any(|l| l.contains("mean_speed")), "{out}");
    // within a loose tolerance it passes
    let o = fireflakes(
        [
            "compare",
            "--golden",
            "golden",
            "fl.$F4.bgeo",
            "--tolerance",
            "0.1",
            "--max-w1",
            "0.1",
            "--min-overlap",
            "0.9",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 0, "{}{}", stdout(&o), stderr(&o));
    // a golden frame missing under --frames fails the gate (exit 1) naming the frame
    std::fs::remove_file(d.path().join("golden/fl.0002.bgeo")).unwrap();
    write_seq(d.path(), "fl", &frames);
    let o = fireflakes(
        [
            "compare",
            "--golden",
            "golden",
            "fl.$F4.bgeo",
            "--frames",
            "1-4",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert!(
        stdout(&o).contains("MISSING in the golden set: frame(s) 2 (1)"),
        "{}",
        stdout(&o)
    );
    // --frames restricts both sides: the frames it names are all there
    let o = fireflakes(
        [
            "compare",
            "--golden",
            "golden",
            "fl.$F4.bgeo",
            "--frames",
            "3,4",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    // --missing cannot soften the gate
    let o = fireflakes(
        [
            "compare",
            "--golden",
            "golden",
            "fl.$F4.bgeo",
            "--missing",
            "skip",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--missing"), "{}", stderr(&o));
}

#[test]
fn golden_gate_fails_on_frames_missing_either_side_and_on_non_finite_values() {
    let d = tempfile::tempdir().unwrap();
    let frames: Vec<Flakes> = (0..12).map(frame).collect();
    std::fs::create_dir_all(d.path().join("golden")).unwrap();
    std::fs::create_dir_all(d.path().join("cand")).unwrap();
    // one golden file, twelve candidate frames: the old gate "compared 1 frames" and passed
    write_seq(&d.path().join("golden"), "fl", &frames[..1]);
    write_seq(&d.path().join("cand"), "fl", &frames);
    let o = fireflakes(
        [
            "compare",
            "--golden",
            "golden",
            "cand/fl.$F4.bgeo",
            "--json",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(j["schema"], "fireflakes.compare/1");
    let g = &j["golden"];
    assert_eq!(g["passed"], false);
    assert_eq!(
        g["frame_sets"]["missing_in_golden"],
        serde_json::json!((2..=12).collect::<Vec<i64>>())
    );
    let v = g["verdicts"].as_array().unwrap();
    assert_eq!(v.len(), 12);
    assert_eq!(v[0]["passed"], true);
    assert_eq!(v[5]["missing"], "golden");
    assert_eq!(v[5]["passed"], false);
    // every metric is reported with its tolerance
    let metrics: Vec<&str> = g["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["metric"].as_str().unwrap())
        .collect();
    assert_eq!(metrics.len(), 9, "{metrics:?}");
    assert!(metrics.contains(&"w1_speed") && metrics.contains(&"born"));
    assert!(stderr(&o).contains("golden check FAILED: 11 frame(s) missing"));

    // the other way round: a frame the candidate lacks
    write_seq(&d.path().join("golden"), "fl", &frames);
    std::fs::remove_file(d.path().join("cand/fl.0007.bgeo")).unwrap();
    let o = fireflakes(
        ["compare", "--golden", "golden", "cand/fl.$F4.bgeo"],
        d.path(),
    );
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("MISSING in the candidate: frame(s) 7 (1)"),
        "{out}"
    );
    // the table names every metric and its tolerance
    for want in [
        "alive",
        "relative error ≤ 0",
        "occupancy_overlap",
        "≥ 0.999",
        "w1_position_x",
    ] {
        assert!(out.contains(want), "{want} missing from\n{out}");
    }

    // identical sets pass
    write_seq(&d.path().join("cand"), "fl", &frames);
    let o = fireflakes(
        ["compare", "--golden", "golden", "cand/fl.$F4.bgeo"],
        d.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));

    // a non-finite value in either set fails, naming frame, side and attribute
    for (side, dir) in [("golden", "golden"), ("candidate", "cand")] {
        let mut bad = frames.clone();
        bad[4].temperature[3] = f32::INFINITY;
        write_seq(&d.path().join(dir), "fl", &bad);
        let o = fireflakes(
            ["compare", "--golden", "golden", "cand/fl.$F4.bgeo"],
            d.path(),
        );
        assert_eq!(code(&o), 1, "{side}: {}", stderr(&o));
        let out = stdout(&o);
        assert!(
            out.contains(&format!(
                "NON-FINITE frame 5: the {side} cache has 1 non-finite value(s), first temperature = inf"
            )),
            "{out}"
        );
        write_seq(&d.path().join(dir), "fl", &frames);
    }

    // cross-format: a PLY golden pattern for a .bgeo candidate
    for (i, f) in frames.iter().enumerate() {
        let fr = i as i64 + 1;
        let meta = CacheMeta {
            frame: fr,
            ..Default::default()
        };
        cache::write(&d.path().join(format!("golden/fl.{fr:04}.ply")), f, &meta).unwrap();
    }
    let o = fireflakes(
        [
            "compare",
            "--golden",
            "golden/fl.$F4.ply",
            "cand/fl.$F4.bgeo",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 0, "{}{}", stdout(&o), stderr(&o));
    assert!(stderr(&o).contains("compared 12 frames"), "{}", stderr(&o));
}

#[test]
fn render_writes_exr_with_named_channels_and_a_png_with_the_flake_on_its_pixel() {
    let d = tempfile::tempdir().unwrap();
    let mut f = Flakes::new();
    f.push(Flake {
        p: [0.3, 0.6, 0.5],
        temperature: 1.0,
        pscale: 0.02,
        ..Default::default()
    });
    cache::write(&d.path().join("one.0001.ply"), &f, &CacheMeta::default()).unwrap();
    let o = fireflakes(
        [
            "render",
            "--flakes",
            "one.$F4.ply",
            "--out",
            "r.$F4.exr",
            "--png",
            "--width",
            "200",
            "--bounds",
            "0,0,0,1,1,1",
            "--shutter",
            "0",
        ],
        d.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    use exr::prelude::*;
    let img = read_all_flat_layers_from_file(d.path().join("r.0001.exr")).unwrap();
    let layer = &img.layer_data[0];
    assert_eq!(layer.size, Vec2(200, 200));
    let names: Vec<String> = layer
        .channel_data
        .list
        .iter()
        .map(|c| c.name.to_string())
        .collect();
    for want in [
        "flakes.R", "flakes.G", "flakes.B", "fire.R", "fire.G", "fire.B", "A",
    ] {
        assert!(names.iter().any(|n| n == want), "{names:?}");
    }
    // x = 0.3 → column 60, y = 0.6 → row 80 (top-down); radius 0.02 → 4 px
    let png = std::fs::read(d.path().join("r.0001.png")).unwrap();
    let dec = png::Decoder::new(std::io::Cursor::new(png));
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    reader.next_frame(&mut buf).unwrap();
    let px = |x: usize, y: usize| &buf[(y * 200 + x) * 3..(y * 200 + x) * 3 + 3];
    let c = px(60, 80);
    assert!(
        c[0] > 150 && c[0] >= c[1] && c[1] > c[2],
        "ember orange expected, got {c:?}"
    );
    assert_eq!(px(150, 150), &[0, 0, 0]);
    assert_eq!(px(60, 90), &[0, 0, 0], "disc radius is 4 px");
    // a bad output extension is a clear error
    let o = fireflakes(
        ["render", "--flakes", "one.$F4.ply", "--out", "r.$F4.tif"],
        d.path(),
    );
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--out"), "{}", stderr(&o));
}

/// `run --output x.usda` (one animated stage) against the per-frame `.bgeo` caches of the same
/// run: `compare` and `render` read every time sample of the stage as a frame (not only the
/// first), so the curves are identical frame by frame and a frame renders to the same image.
/// usd-core (Pixar's reader) counts the points of every sample independently.
#[test]
fn compare_and_render_read_every_time_sample_of_an_animated_usda() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let ok = |o: &std::process::Output| assert_eq!(code(o), 0, "{}", stderr(o));
    ok(&fireflakes(
        [
            "scene",
            "fireball",
            "--res",
            "17x33x33",
            "--frames",
            "4",
            "--out",
            "f.$F4.vdb",
        ],
        w,
    ));
    for out in ["stage.usda", "per.$F4.bgeo"] {
        ok(&fireflakes(
            [
                "run",
                "--input",
                "f.$F4.vdb",
                "--output",
                out,
                "--method",
                "physics",
                "--seed",
                "3",
            ],
            w,
        ));
    }
    assert!(!w.join("stage.0001.usda").exists());
    let counts: Vec<usize> = (1..=4)
        .map(|f| {
            cache::read(&w.join(format!("per.{f:04}.bgeo")))
                .unwrap()
                .len()
        })
        .collect();
    assert!(
        counts[1] > 0 && counts.windows(2).any(|c| c[0] != c[1]),
        "{counts:?}"
    );
    // compare: four frames, identical per-frame curves
    let o = fireflakes(["compare", "stage.usda", "per.$F4.bgeo", "--json"], w);
    ok(&o);
    let j: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let frames = j["frames"].as_array().unwrap();
    let nums: Vec<i64> = frames
        .iter()
        .map(|f| f["frame"].as_i64().unwrap())
        .collect();
    assert_eq!(nums, [1, 2, 3, 4], "{}", stdout(&o));
    for (f, &n) in frames.iter().zip(&counts) {
        assert_eq!(f["a"]["alive"], n, "{f}");
        for k in ["alive", "born", "died", "mean_speed", "mean_temperature"] {
            assert_eq!(f["a"][k], f["b"][k], "{k}: {f}");
        }
        assert_eq!(f["occupancy_overlap"], 1.0, "{f}");
    }
    assert_eq!(j["summary"]["mean_speed_median_rel_error"], 0.0);
    // the other way round, and a frame missing from the stage is an error naming it
    let o = fireflakes(
        ["compare", "per.$F4.bgeo", "stage.usda", "--frames", "2-3"],
        w,
    );
    ok(&o);
    assert!(stderr(&o).contains("compared 2 frames"), "{}", stderr(&o));
    let o = fireflakes(["compare", "stage.usda", "stage.usda", "--frames", "9"], w);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(
        stderr(&o).contains("stage.usda") && stderr(&o).contains("frame 9"),
        "{}",
        stderr(&o)
    );
    // render: one image per time sample; frame 3 of the stage is frame 3 of the caches
    for (flakes, out) in [("stage.usda", "s.$F4.png"), ("per.$F4.bgeo", "p.$F4.png")] {
        ok(&fireflakes(
            [
                "render", "--flakes", flakes, "--output", out, "--width", "64",
            ],
            w,
        ));
    }
    for f in 1..=4 {
        let (s, p) = (format!("s.{f:04}.png"), format!("p.{f:04}.png"));
        let (a, b) = (
            std::fs::read(w.join(&s)).unwrap(),
            std::fs::read(w.join(&p)).unwrap(),
        );
        assert!(a == b, "{s} and {p} differ");
    }
    assert_ne!(
        std::fs::read(w.join("s.0001.png")).unwrap(),
        std::fs::read(w.join("s.0004.png")).unwrap()
    );
    // usd-core sees the same point count at every time code
    let py = r#"
import sys, json
from pxr import Usd, UsdGeom
st = Usd.Stage.Open(sys.argv[1])
pts = UsdGeom.Points(st.GetPrimAtPath(st.GetDefaultPrim().GetPath()))
a = pts.GetPointsAttr()
print(json.dumps([[t, len(a.Get(t))] for t in a.GetTimeSamples()] + [[st.GetStartTimeCode(), st.GetEndTimeCode()]]))
"#;
    let o = std::process::Command::new("python3")
        .args(["-c", py])
        .arg(w.join("stage.usda"))
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "usd-core (bash .ci/install-deps) could not read the stage: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let j: Vec<(f64, f64)> = serde_json::from_slice(&o.stdout).unwrap();
    let want: Vec<(f64, f64)> = counts
        .iter()
        .enumerate()
        .map(|(i, &n)| ((i + 1) as f64, n as f64))
        .chain([(1.0, 4.0)])
        .collect();
    assert_eq!(j, want);
}
