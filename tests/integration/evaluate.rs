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
