//! Reliability regressions (issue 16, docs/reliability.md): every crash, stall, runaway
//! allocation and silent wrong success the fuzzing harness found, as a fixture
//! (fixtures/invalid/fuzz/, fixtures/valid/edge/, fixtures/valid/plot/) or a command line, run
//! under the harness's limits (2 GiB of address space, 20 s wall, its own process group), with
//! the outcome it must have now. Plus the cases the harness cannot see: lying PLY bodies, a
//! relabelled vec3 tree, outputs over inputs, stale temporary files, a full disk, and
//! byte-identical outputs across identical runs.

use crate::common::{fireflakes, fixture, stderr};
use fireflakes_fuzz::runner::{self, Limits, Status};
use std::path::{Path, PathBuf};
use std::time::Duration;

const LIMITS: Limits = Limits {
    mem_cap: 2 << 30,
    timeout: Duration::from_secs(20),
};

struct Run {
    status: Status,
    err: String,
    wall: Duration,
}

/// `fireflakes ARGS` in `cwd` under the harness limits.
fn capped(args: &[&str], cwd: &Path) -> Run {
    let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let r = runner::run(
        Path::new(env!("CARGO_BIN_EXE_fireflakes")),
        &args,
        cwd,
        LIMITS,
    )
    .expect("start fireflakes");
    Run {
        status: r.status,
        err: String::from_utf8_lossy(&r.stderr).into_owned(),
        wall: r.wall,
    }
}

/// Exit 2 with a message containing every `want`, quickly, under the caps.
fn refused(args: &[&str], cwd: &Path, want: &[&str]) -> String {
    let r = capped(args, cwd);
    assert_eq!(
        r.status,
        Status::Exited(2),
        "{args:?}: {:?}\n{}",
        r.status,
        r.err
    );
    for w in want {
        assert!(r.err.contains(w), "{args:?}: no {w:?} in\n{}", r.err);
    }
    assert!(!r.err.contains("panicked"), "{}", r.err);
    r.err
}

/// `render --flakes FLAKES` into a small PNG in `cwd` refused with `want`, and no PNG written.
fn render_refused(flakes: &str, cwd: &Path, want: &[&str]) {
    let png = cwd.join("r.png");
    refused(
        &[
            "render",
            "--flakes",
            flakes,
            "--out",
            png.to_str().unwrap(),
            "--width",
            "64",
        ],
        cwd,
        want,
    );
    assert!(!png.exists(), "{} was written", png.display());
}

fn accepted(args: &[&str], cwd: &Path) -> String {
    let r = capped(args, cwd);
    assert_eq!(
        r.status,
        Status::Exited(0),
        "{args:?}: {:?}\n{}",
        r.status,
        r.err
    );
    r.err
}

fn fx(rel: &str) -> String {
    fixture(rel).display().to_string()
}

fn png_size(p: &Path) -> (u32, u32) {
    let b = std::fs::read(p).unwrap();
    assert_eq!(&b[1..4], b"PNG");
    let be = |o: usize| u32::from_be_bytes(b[o..o + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn frame_tokens_and_frame_lists_are_bounded() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let hashes = format!("x.{}.vdb", "#".repeat(65_536));
    for p in ["x.%65536d.vdb", "x.$F65536.vdb", hashes.as_str()] {
        refused(&["inspect", p], w, &["over the limit of 32"]);
        refused(
            &[
                "scene", "fireball", "--res", "9x17x17", "--frames", "1", "--out", p,
            ],
            w,
            &["over the limit of 32"],
        );
    }
    // the frame-list loop wrapped at i64::MAX and pushed until memory ran out
    refused(
        &["inspect", "x.$F4.vdb", "--frames", "0-9223372036854775807"],
        w,
        &["--frames", "more than 10000000 frames"],
    );
    let r = refused(
        &["inspect", "x.$F4.vdb", "--frames", "9223372036854775807"],
        w,
        &["does not exist"],
    );
    assert!(r.contains("9223372036854775807"), "{r}");
}

#[test]
fn flag_ranges_are_checked_by_the_parser() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let ply = w.join("a.0001.ply");
    std::fs::write(&ply, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n").unwrap();
    let ply = ply.display().to_string();
    for (args, flag) in [
        (
            vec!["--threads", "18446744073709551615", "info"],
            "--threads",
        ),
        (vec!["--threads", "100000", "info"], "--threads"),
        (vec!["--threads", "0", "info"], "--threads"),
        (
            vec![
                "scene",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "4294967296",
                "--out",
                "f.$F4.vdb",
            ],
            "--frames",
        ),
        (
            vec![
                "scene",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "18446744073709551615",
                "--out",
                "f.$F4.vdb",
            ],
            "--frames",
        ),
        (
            vec![
                "train",
                "--scenes",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "3",
                "--epochs",
                "18446744073709551615",
                "--out",
                "m.safetensors",
            ],
            "--epochs",
        ),
        (
            vec![
                "train",
                "--scenes",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "3",
                "--speed-bins",
                "18446744073709551615",
                "--out",
                "m.safetensors",
            ],
            "--speed-bins",
        ),
        (
            vec![
                "render",
                "--flakes",
                &ply,
                "--out",
                "r.png",
                "--exposure",
                "nan",
            ],
            "--exposure",
        ),
        (
            vec!["render", "--flakes", &ply, "--out", "r.png", "--fps", "0"],
            "--fps",
        ),
        (
            vec!["render", "--flakes", &ply, "--out", "r.png", "--shutter=-1"],
            "--shutter",
        ),
        (
            vec![
                "render", "--flakes", &ply, "--out", "r.png", "--width", "16385",
            ],
            "--width",
        ),
        (
            vec![
                "run", "--input", "x.vdb", "--output", "o.bgeo", "--fps", "1e-45",
            ],
            "--fps",
        ),
        (
            vec![
                "run",
                "--input",
                "x.vdb",
                "--output",
                "o.bgeo",
                "--max-voxels",
                "18446744073709551615",
            ],
            "--max-voxels",
        ),
        (
            vec![
                "run",
                "--input",
                "x.vdb",
                "--output",
                "o.bgeo",
                "--time-scale",
                "inf",
            ],
            "--time-scale",
        ),
        (
            vec![
                "run",
                "--input",
                "x.vdb",
                "--output",
                "o.bgeo",
                "--birth-prior",
                "1",
            ],
            "--birth-prior",
        ),
        (
            vec![
                "run", "--input", "x.vdb", "--output", "o.bgeo", "--amount", "1e309",
            ],
            "--amount",
        ),
        (vec!["compare", &ply, &ply, "--tolerance=-1"], "--tolerance"),
        (
            vec!["compare", &ply, &ply, "--min-overlap", "nan"],
            "--min-overlap",
        ),
    ] {
        let e = refused(&args, w, &[flag]);
        assert!(
            e.contains("must be") || e.contains("not a"),
            "{args:?}: {e}"
        );
    }
}

#[test]
fn render_sizes_are_capped_and_huge_positions_render() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    // positions of 1e20 made the renderer panic with "capacity overflow"
    accepted(
        &[
            "render",
            "--flakes",
            &fx("invalid/fuzz/huge_position.ply"),
            "--out",
            "r.png",
            "--width",
            "64",
        ],
        w,
    );
    let (pw, ph) = png_size(&w.join("r.png"));
    assert_eq!(pw, 64);
    assert!(ph <= 16_384, "{ph}");
    // a tall framing would draw a 480 x 480,000,000 image: refused with the size
    let flakes = fx("invalid/fuzz/huge_position.ply");
    refused(
        &[
            "render",
            "--flakes",
            &flakes,
            "--out",
            "t.png",
            "--bounds",
            "0,0,0,1,1000000,1",
        ],
        w,
        &["--bounds", "over 16384"],
    );
    // a fire frame at the ±2^31 edges asked for a 4.9e15-byte image: refused when it is read
    // (its x axis is over the 2^24 limit, checked before the budget)
    refused(
        &[
            "render",
            "--flakes",
            &flakes,
            "--fire",
            &fx("valid/edge/edge_x_full_i32.vdb"),
            "--out",
            "e.png",
            "--width",
            "64",
        ],
        w,
        &[
            "4294967296x1x1 is 4294967296 voxels along x",
            "over the limit of 16777216 voxels per axis",
        ],
    );
}

#[test]
fn identical_sequences_plot_without_an_endless_tick_loop() {
    let d = tempfile::tempdir().unwrap();
    let pat = fx("valid/plot/plot_a.$F4.bgeo");
    accepted(&["compare", &pat, &pat, "--plot", "p.png"], d.path());
    let (w, h) = png_size(&d.path().join("p.png"));
    assert!(w > 100 && h > 100, "{w}x{h}");
}

#[test]
fn boxes_at_the_index_edges_never_wrap() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let near = fx("valid/edge/edge_x_near_pm2p31.vdb");
    let full = fx("valid/edge/edge_x_full_i32.vdb");
    // the real extents (2^32 - 2 and 2^32 voxels), never 18446744073709551614 or "0 voxels";
    // refused by the axis limit (2^24) before the budget, which raising would not help
    refused(
        &["inspect", &near, "--read"],
        w,
        &["4294967294x1x1 is 4294967294 voxels along x"],
    );
    refused(
        &["inspect", &full, "--read"],
        w,
        &["4294967296x1x1 is 4294967296 voxels along x"],
    );
    refused(
        &["run", "--input", &full, "--output", "o.bgeo"],
        w,
        &[
            "4294967296x1x1",
            "over the limit of 16777216 voxels per axis",
        ],
    );
    // with the largest budget the parser takes, too
    refused(
        &["inspect", &near, "--read", "--max-voxels", "1099511627776"],
        w,
        &[
            "4294967294x1x1",
            "over the limit of 16777216 voxels per axis",
        ],
    );
    // and a box within the axis limit at that budget (2^24 × 2^16 × 1 = 2^40 voxels): the
    // allocation itself fails cleanly under the cap
    let e = refused(
        &[
            "inspect",
            &near,
            "--read",
            "--max-voxels",
            "1099511627776",
            "--bbox=0,0,0,16777215,65535,0",
        ],
        w,
        &["16777216x65536x1"],
    );
    assert!(e.contains("cannot allocate"), "{e}");
    // --bbox at the int32 extremes: the true (huge) box, refused by the budget
    refused(
        &[
            "inspect",
            &near,
            "--read",
            "--bbox=-2147483648,-2147483648,-2147483648,2147483647,2147483647,2147483647",
        ],
        w,
        &[
            "the box asked for 4294967296x4294967296x4294967296",
            "over the limit of 16777216 voxels per axis",
        ],
    );
    // listing them is fine and shows the true boxes
    let out = fireflakes(["inspect", &near, "--json"], w);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let g = &v["files"][0]["grids"][0];
    assert_eq!(g["bbox"]["min"][0], -2147483647);
    assert_eq!(g["bbox"]["max"][0], 2147483646);
}

#[test]
fn lying_vdb_headers_are_refused_at_once() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    // a root tile count of 0xffffffff: the OpenVDB child read it for its 60 s timeout
    for cmd in [vec!["inspect"], vec!["inspect", "--read"]] {
        let mut args = cmd.clone();
        let f = fx("invalid/fuzz/root_tiles_ffffffff.vdb");
        args.insert(1, &f);
        let r = capped(&args, w);
        assert_eq!(r.status, Status::Exited(2), "{}", r.err);
        assert!(r.err.contains("root claims 4294967295 tiles"), "{}", r.err);
        assert!(r.wall < Duration::from_secs(5), "{:?}", r.wall);
    }
}

/// The mantaflow frame with its velocity tree relabelled from vec3s to vec3d (same length, the
/// offsets stay right): OpenVDB reads the bytes as an empty vec3d tree, so every velocity was 0
/// and no flake survived, exit 0.
#[test]
fn a_vec3s_tree_labelled_vec3d_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let mut b = std::fs::read(fixture("valid/mantaflow/fire_0001.vdb")).unwrap();
    let pat = b"Tree_vec3s_5_4_3_HalfFloat";
    let at = b.windows(pat.len()).position(|x| x == pat).unwrap();
    b[at + 9] = b'd';
    let p = d.path().join("relabel.vdb");
    std::fs::write(&p, &b).unwrap();
    let p = p.display().to_string();
    for args in [
        vec!["inspect", p.as_str()],
        vec!["inspect", p.as_str(), "--read"],
        vec![
            "run",
            "--input",
            p.as_str(),
            "--output",
            "o.bgeo",
            "--method",
            "physics",
        ],
    ] {
        refused(
            &args,
            d.path(),
            &[
                "grid vel",
                "does not match its type Tree_vec3d_5_4_3_HalfFloat",
            ],
        );
    }
    assert!(!d.path().join("o.bgeo").exists());
}

/// A VDB points cache with one byte changed (fuzz seed 17, vdb-points-0643: a leaf's `life`
/// array of 10 values where its voxels index 118 points): OpenVDB reads the tree, then the
/// points' extraction read past the array and OpenVDB's header assertion aborted `compare`
/// (SIGABRT). Now the leaf is refused, naming it and the attribute, in every command that reads
/// points.
#[test]
fn a_points_attribute_shorter_than_its_points_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let f = fx("invalid/fuzz/points_attribute_short.vdb");
    let want = [
        "grid 'flakes'",
        "indexes 118 points but its attribute life holds 10 (corrupt)",
    ];
    refused(&["compare", &f, &f, "--json"], d.path(), &want);
    refused(&["inspect", &f], d.path(), &want);
}

/// A VDB points cache with one byte changed in its attribute descriptor (fuzz seed 21,
/// vdb-points-0218: the name map puts `ash` at position 32 of 11 attributes): OpenVDB reads
/// the map as stored, and the points' extraction asked the descriptor for that position's type,
/// an assertion abort in OpenVDB (SIGABRT in `render`; the isolated validation had only read the
/// tree, which does not look). Now the isolated reader runs the parent's points extraction
/// first, which refuses the descriptor naming the attribute and the position, and the same
/// check refuses it in this process when the input is trusted.
#[test]
fn a_points_descriptor_position_past_its_attributes_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let f = fx("invalid/fuzz/points_descriptor_position.vdb");
    let want = [
        "grid 'flakes'",
        "its attribute descriptor puts 'ash' at position 32 of 11 attributes (corrupt)",
    ];
    render_refused(&f, d.path(), &want);
    refused(&["compare", &f, &f, "--json"], d.path(), &want);
    refused(&["--trust-input", "compare", &f, &f], d.path(), &want);
}

/// A `.geo.gz` cache whose `orient` values are named `rawpagedata` but hold the tuples (fuzz
/// seed 26, geo-gz-0027: "tuples" renamed): this reader flattened them and read the file (exit
/// 0), while the independent decoder (../shared/tools/geo_dump.py) refuses it. `rawpagedata` is
/// one flat list of numbers; nested, it is refused naming the attribute, in every command.
#[test]
fn a_geo_cache_with_tuples_under_rawpagedata_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let f = fx("invalid/fuzz/geo_nested_rawpagedata.geo.gz");
    let want = [
        "geo_nested_rawpagedata.geo.gz",
        "attribute orient: rawpagedata is not a flat list of numbers",
    ];
    refused(&["compare", &f, &f, "--json"], d.path(), &want);
    // inspect reads .vdb files only, and says what reads a cache
    refused(
        &["inspect", &f],
        d.path(),
        &[
            "inspect lists the grids of .vdb files; this is a .geo.gz flake cache",
            "compare",
        ],
    );
    render_refused(&f, d.path(), &want);
}

/// The mantaflow frame with the `file_bbox_min` of its heat grid set past its maximum, and with
/// the `file_bbox_max` of its density grid one voxel short (a plausible box): the grid listing
/// takes the box from this metadata without reading the tree, so the first was printed by
/// `inspect` as a box with its minimum above its maximum (exit 0; fuzz seed 16, vdb-volume-0597)
/// and the second would have cropped the fire's box in `run`. Both are refused by the header
/// pass, which compares them with the tree it walks.
#[test]
fn statistics_metadata_that_is_not_the_tree_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let b = std::fs::read(fixture("valid/mantaflow/fire_0001.vdb")).unwrap();
    // the value of the `nth` metadata entry `key` (after its type's length and name and its size)
    let value = |key: &[u8], ty: &str, nth: usize| {
        let at = b
            .windows(key.len())
            .enumerate()
            .filter(|(_, w)| *w == key)
            .nth(nth)
            .map(|(i, _)| i)
            .unwrap();
        at + key.len() + 4 + ty.len() + 4
    };
    let grid_of = |at: usize| {
        // the grid whose name is written last before `at`
        ["density", "flame", "fuel", "heat", "vel"]
            .into_iter()
            .max_by_key(|g| {
                b[..at]
                    .windows(g.len())
                    .rposition(|w| w == g.as_bytes())
                    .unwrap_or(0)
            })
            .unwrap()
    };
    let mut edits = Vec::new();
    for nth in 0..5 {
        let o = value(b"file_bbox_min", "vec3i", nth);
        if grid_of(o) == "heat" {
            edits.push(("inverted", o, i32::MAX, "heat"));
        }
        let o = value(b"file_bbox_max", "vec3i", nth);
        if grid_of(o) == "density" {
            let x = i32::from_le_bytes(b[o..o + 4].try_into().unwrap());
            edits.push(("one short", o, x - 1, "density"));
        }
    }
    assert_eq!(edits.len(), 2, "{edits:?}");
    for (what, o, v, grid) in edits {
        let mut e = b.clone();
        e[o..o + 4].copy_from_slice(&v.to_le_bytes());
        let p = d.path().join(format!("{}.vdb", what.replace(' ', "_")));
        std::fs::write(&p, &e).unwrap();
        let p = p.display().to_string();
        let g = format!("grid {grid}: its statistics metadata");
        for args in [
            vec!["inspect", p.as_str()],
            vec!["inspect", p.as_str(), "--read"],
            vec!["run", "--input", p.as_str(), "--output", "o.bgeo"],
        ] {
            refused(&args, d.path(), &[g.as_str(), "do not match its tree"]);
        }
        assert!(!d.path().join("o.bgeo").exists());
    }
}

/// The ±2³¹ edge file with its velocity tree relabelled as a mask tree (which the header pass
/// does not walk) and that grid's `file_bbox_max` below its minimum (fuzz seed 18,
/// vdb-volume-0254): `inspect` printed the inverted box, exit 0. The listing refuses a box
/// whose minimum is above its maximum for a grid with active voxels, whatever its tree type.
#[test]
fn an_inverted_statistics_box_is_refused_for_any_tree_type() {
    let d = tempfile::tempdir().unwrap();
    let f = fx("invalid/fuzz/mask_tree_inverted_box.vdb");
    refused(
        &["inspect", &f, "--json"],
        d.path(),
        &[
            "grid 'vel'",
            "file_bbox_min 0 is above its file_bbox_max -2147483648 on axis y",
        ],
    );
}

#[test]
fn text_caches_refuse_non_finite_numbers() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let f = fx("invalid/fuzz/text_1e309.ply");
    refused(
        &["compare", &f, &f, "--json"],
        w,
        &["attribute py of point 1", "inf"],
    );
    // a hand-made .geo and .usda: accepted with a finite number, refused with 1e309
    let geo = |v: &str| {
        format!(
            r#"["fileversion","19.5","pointcount",1,"attributes",["pointattributes",[[["scope","public","type","numeric","name","P","options",{{}}],["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32","tuples",[[0,{v},0]]]]]]]]"#
        )
    };
    let usda = |v: &str| {
        format!("#usda 1.0\ndef Points \"flakes\" {{\n    point3f[] points = [(0, 0, {v})]\n}}\n")
    };
    for (name, text, bad, want) in [
        (
            "p.geo",
            &geo as &dyn Fn(&str) -> String,
            "-1e309",
            "attribute py of point 0",
        ),
        ("p.usda", &usda, "1e309", "attribute pz of point 0"),
    ] {
        let p = w.join(name);
        std::fs::write(&p, text("0.5")).unwrap();
        let ps = p.display().to_string();
        let out = fireflakes(["compare", &ps, &ps, "--json"], w);
        assert!(out.status.success(), "{name}: {}", stderr(&out));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["frames"][0]["a"]["alive"], 1, "{name}");
        std::fs::write(&p, text(bad)).unwrap();
        refused(&["compare", &ps, &ps, "--json"], w, &[want, "inf"]);
    }
}

/// A binary PLY of `n` vertices x y z (float) and `tail` extra body bytes.
fn binary_ply(count_in_header: usize, n: usize, tail: &[u8], types: [&str; 3]) -> Vec<u8> {
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {count_in_header}\nproperty {} x\nproperty {} y\nproperty {} z\nend_header\n",
        types[0], types[1], types[2]
    )
    .into_bytes();
    for i in 0..n {
        for c in 0..3 {
            b.extend_from_slice(&((i * 3 + c) as f32).to_le_bytes());
        }
    }
    b.extend_from_slice(tail);
    b
}

#[test]
fn ply_files_that_lie_about_their_body_are_refused() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let put = |name: &str, b: &[u8]| {
        let p = w.join(name);
        std::fs::write(&p, b).unwrap();
        p.display().to_string()
    };
    let good = put("good.ply", &binary_ply(4, 4, &[], ["float"; 3]));
    let out = fireflakes(["compare", &good, &good, "--json"], w);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"][0]["a"]["alive"], 4);
    for (name, bytes, want) in [
        (
            "fewer.ply",
            binary_ply(3, 4, &[], ["float"; 3]),
            "12 bytes after the declared elements",
        ),
        (
            "zero.ply",
            binary_ply(0, 4, &[], ["float"; 3]),
            "48 bytes after the declared elements",
        ),
        (
            "inserted.ply",
            binary_ply(4, 4, b"\x00\x01\x02", ["float"; 3]),
            "3 bytes after the declared elements",
        ),
        (
            "retyped.ply",
            binary_ply(4, 4, &[], ["float", "ushort", "float"]),
            "8 bytes after the declared elements",
        ),
        (
            "short.ply",
            binary_ply(5, 4, &[], ["float"; 3]),
            "truncated",
        ),
        (
            "twice.ply",
            {
                let mut b = binary_ply(4, 4, &[], ["float"; 3]);
                let at = b
                    .windows(16)
                    .position(|x| x == b"property float z")
                    .unwrap();
                b.splice(at..at, b"property float z\n".iter().copied());
                b
            },
            "declared twice",
        ),
    ] {
        let p = put(name, &bytes);
        refused(&["compare", &p, &p, "--json"], w, &[name, want]);
    }
    for (name, want) in [
        (
            "invalid/fuzz/ascii_extra_vertex.ply",
            "more lines than the header declares",
        ),
        (
            "invalid/fuzz/bin_count0_body12.ply",
            "12 bytes after the declared elements",
        ),
    ] {
        let p = fx(name);
        refused(&["compare", &p, &p, "--json"], w, &[want]);
    }
    let ascii = put("missing_value.ply", b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1\n");
    refused(
        &["compare", &ascii, &ascii, "--json"],
        w,
        &["has no value for z"],
    );
}

#[test]
fn models_are_read_capped_and_their_priors_checked() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "9x17x17", "--frames", "2", "--out", &fire,
        ],
        w,
    );
    // --model /dev/zero read until memory ran out
    let r = refused(
        &[
            "run",
            "--input",
            &fire,
            "--output",
            "o.$F4.bgeo",
            "--model",
            "/dev/zero",
        ],
        w,
        &["/dev/zero", "268435456"],
    );
    assert!(!r.contains("out of memory"), "{r}");
    // a model whose birth_prior is out of range became a silent 0.5
    let b = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.safetensors"))
        .unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let mut h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    h["__metadata__"]["birth_prior"] = serde_json::json!("-0.5");
    let mut hj = serde_json::to_vec(&h).unwrap();
    while !(8 + hj.len()).is_multiple_of(8) {
        hj.push(b' ');
    }
    let mut m = (hj.len() as u64).to_le_bytes().to_vec();
    m.extend_from_slice(&hj);
    m.extend_from_slice(&b[8 + n..]);
    let model = w.join("bad_prior.safetensors");
    std::fs::write(&model, &m).unwrap();
    let model = model.display().to_string();
    let e = refused(
        &[
            "run",
            "--input",
            &fire,
            "--output",
            "p.$F4.bgeo",
            "--model",
            &model,
            "--birth-mode",
            "prior",
        ],
        w,
        &[
            "bad_prior.safetensors",
            "birth_prior",
            "-0.5",
            "not a probability",
        ],
    );
    assert!(
        !e.contains("--birth-prior"),
        "names a flag that was never given: {e}"
    );
    // the classifier mode does not use the prior: the model runs
    accepted(
        &[
            "run",
            "--input",
            &fire,
            "--output",
            "q.$F4.bgeo",
            "--model",
            &model,
        ],
        w,
    );
    // an explicit --birth-prior replaces the model's
    accepted(
        &[
            "run",
            "--input",
            &fire,
            "--output",
            "s.$F4.bgeo",
            "--model",
            &model,
            "--birth-mode",
            "prior",
            "--birth-prior",
            "0.1",
        ],
        w,
    );
}

/// An output format fireflakes cannot write is refused before anything is read or written,
/// named by the pattern given (not its frame-0 name), with what to write instead.
#[test]
fn an_unknown_output_format_is_refused_by_its_pattern() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "9x17x17", "--frames", "2", "--out", &fire,
        ],
        w,
    );
    for (out, want) in [
        ("o.$F4.usdc", ".usdc is not supported, write .usda"),
        ("o.$F4.abc", "unknown cache format (supported: .bgeo"),
        ("o.$F4.bgeo.sc", "use .bgeo.gz or .bgeo instead"),
        ("o.####", "unknown cache format"),
    ] {
        let err = refused(
            &[
                "run", "--input", &fire, "--output", out, "--method", "physics",
            ],
            w,
            &["--output", &format!("{out}: not supported"), want],
        );
        assert!(!err.contains("0000"), "named by a frame-0 name: {err}");
    }
    let left: Vec<_> = std::fs::read_dir(w)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        // the fire frames and the harness's own .stdout / .stderr captures
        .filter(|n| !n.starts_with("fire.") && !n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "written: {left:?}");
}

#[test]
fn outputs_never_overwrite_inputs() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "9x17x17", "--frames", "2", "--out", &fire,
        ],
        w,
    );
    let before = std::fs::read(w.join("fire.0001.vdb")).unwrap();
    std::fs::hard_link(w.join("fire.0002.vdb"), w.join("link.vdb")).unwrap();
    // a render whose frame 1 image is a symlink to a cache it reads
    std::os::unix::fs::symlink(w.join("c.0001.bgeo"), w.join("r.0001.png")).unwrap();
    accepted(
        &[
            "run",
            "--input",
            &fire,
            "--output",
            "c.$F4.bgeo",
            "--method",
            "physics",
        ],
        w,
    );
    let cache = w.join("c.$F4.bgeo").display().to_string();
    for (args, flag) in [
        (vec!["run", "--input", &fire, "--output", &fire], "--output"),
        (
            vec![
                "run",
                "--input",
                &fire,
                "--output",
                "o.$F4.bgeo",
                "--stats",
                "fire.0001.vdb",
            ],
            "--stats",
        ),
        (
            vec![
                "run",
                "--input",
                &fire,
                "--output",
                "o.$F4.bgeo",
                "--stats",
                "link.vdb",
            ],
            "--stats",
        ),
        (
            vec!["compare", &cache, &cache, "--plot", "c.0001.bgeo"],
            "--plot",
        ),
        (
            vec!["render", "--flakes", &cache, "--out", "r.$F4.png"],
            "--out",
        ),
    ] {
        let e = refused(&args, w, &[flag, "destroy the input"]);
        assert!(
            e.contains("fire.0001.vdb") || e.contains("c.0001.bgeo") || e.contains("link.vdb"),
            "{e}"
        );
    }
    assert_eq!(std::fs::read(w.join("fire.0001.vdb")).unwrap(), before);
    assert!(!w.join("o.0001.bgeo").exists());
}

#[test]
fn a_run_removes_the_temp_files_of_dead_runs_only() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "9x17x17", "--frames", "2", "--out", &fire,
        ],
        w,
    );
    let out = w.join("out");
    std::fs::create_dir(&out).unwrap();
    // a finished (reaped) child's pid is dead; pid 1 and this test's own are alive
    let mut c = std::process::Command::new("true").spawn().unwrap();
    let dead = c.id();
    c.wait().unwrap();
    let host = fireflakes::atomic::host_tag();
    let stale = out.join(format!(".fl.0001.bgeo.tmp-{host}-{dead}-0"));
    let alive = out.join(format!(".fl.0001.bgeo.tmp-{host}-{}-0", std::process::id()));
    let remote = out.join(format!(".fl.0001.bgeo.tmp-otherhost.example-{dead}-0"));
    let unrelated = out.join(".notes.txt");
    for p in [&stale, &alive, &remote, &unrelated] {
        std::fs::write(p, b"partial").unwrap();
    }
    accepted(
        &[
            "run",
            "--input",
            &fire,
            "--output",
            "out/fl.$F4.bgeo",
            "--method",
            "physics",
        ],
        w,
    );
    assert!(!stale.exists(), "the dead run's temp file stayed");
    for p in [&alive, &remote, &unrelated] {
        assert!(p.exists(), "{} was removed", p.display());
    }
    let mut left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| {
            n.contains(".tmp-")
                && !n.contains(&std::process::id().to_string())
                && !n.contains("otherhost")
        })
        .collect();
    left.sort();
    assert!(left.is_empty(), "temp files left by the run: {left:?}");
}

/// Every output format, twice from identical inputs: the same bytes.
#[test]
fn identical_runs_write_identical_bytes_in_every_format() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let mut files: Vec<PathBuf> = Vec::new();
    for pass in ["a", "b"] {
        let p = w.join(pass);
        std::fs::create_dir(&p).unwrap();
        let fire = p.join("fire.$F4.vdb").display().to_string();
        accepted(
            &[
                "scene",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "2",
                "--out",
                &fire,
                "--preview",
                &p.join("sheet.png").display().to_string(),
            ],
            w,
        );
        for ext in ["bgeo", "bgeo.gz", "geo", "geo.gz", "ply", "usda", "vdb"] {
            let out = p.join(format!("fl.$F4.{ext}")).display().to_string();
            accepted(
                &[
                    "--threads",
                    if pass == "a" { "1" } else { "2" },
                    "run",
                    "--input",
                    &fire,
                    "--output",
                    &out,
                ],
                w,
            );
        }
        let ply_ascii = p.join("fa.$F4.ply").display().to_string();
        accepted(
            &[
                "run",
                "--input",
                &fire,
                "--output",
                &ply_ascii,
                "--ply-ascii",
                "--with-cd",
            ],
            w,
        );
        let exr = p.join("r.$F4.exr").display().to_string();
        let cache = p.join("fl.$F4.bgeo").display().to_string();
        accepted(
            &[
                "render", "--flakes", &cache, "--fire", &fire, "--out", &exr, "--png", "--width",
                "96",
            ],
            w,
        );
        accepted(
            &[
                "compare",
                &cache,
                &p.join("fl.$F4.ply").display().to_string(),
                "--plot",
                &p.join("cmp.png").display().to_string(),
            ],
            w,
        );
        accepted(
            &[
                "run",
                "--input",
                &fire,
                "--output",
                &p.join("st.$F4.geo").display().to_string(),
                "--stats",
                &p.join("stats.json").display().to_string(),
            ],
            w,
        );
        if pass == "a" {
            let mut names: Vec<PathBuf> = std::fs::read_dir(&p)
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            names.sort();
            files = names;
        }
    }
    let exts: std::collections::BTreeSet<String> = files
        .iter()
        .map(|f| {
            let n = f.file_name().unwrap().to_string_lossy().into_owned();
            n.split_once('.')
                .map(|(_, e)| {
                    e.trim_start_matches(|c: char| c.is_ascii_digit() || c == '.')
                        .to_string()
                })
                .unwrap_or(n)
        })
        .collect();
    for want in [
        "bgeo", "bgeo.gz", "geo", "geo.gz", "ply", "usda", "vdb", "exr", "png", "json",
    ] {
        assert!(
            exts.iter().any(|e| e.ends_with(want)),
            "no {want} output: {exts:?}"
        );
    }
    assert!(files.len() >= 25, "{files:?}");
    for a in &files {
        let b = w.join("b").join(a.file_name().unwrap());
        let (x, y) = (std::fs::read(a).unwrap(), std::fs::read(&b).unwrap());
        if a.file_name().unwrap() == "stats.json" {
            // wall-clock timings differ by nature, and the run key names the output pattern
            // (in a/ or b/); everything else must not
            let (da, db) = (
                w.join("a").display().to_string(),
                w.join("b").display().to_string(),
            );
            let strip = |v: &[u8]| {
                let text = String::from_utf8_lossy(v).replace(&da, &db);
                let mut j: serde_json::Value = serde_json::from_str(&text).unwrap();
                strip_times(&mut j);
                j
            };
            assert_eq!(strip(&x), strip(&y), "stats.json differs beyond timings");
            continue;
        }
        assert!(
            x == y,
            "{} differs between identical runs ({} vs {} bytes)",
            a.display(),
            x.len(),
            y.len()
        );
    }
}

/// Remove the wall-clock fields (`times`, `median*`, `*_ms`, `wall*`) from a stats document.
fn strip_times(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|k, _| {
                !(k == "times"
                    || k.ends_with("_ms")
                    || k.starts_with("median")
                    || k.starts_with("wall"))
            });
            for x in m.values_mut() {
                strip_times(x);
            }
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip_times),
        _ => {}
    }
}

/// A full disk: a 1 MiB tmpfs (mounted in a private mount namespace with `unshare`, so nothing
/// outside this test sees it). Every writer — caches in every format, VDB volumes (`scene`) and
/// VDB points — must exit 2 naming the failure and leave no file under a final name that does
/// not read back, and no temporary file.
#[test]
fn a_full_disk_fails_every_writer_with_exit_2_and_loses_nothing() {
    let unshare = ["/usr/bin/unshare", "/bin/unshare"]
        .into_iter()
        .find(|p| Path::new(p).exists());
    let probe = unshare.map(|u| {
        std::process::Command::new(u)
            .args(["-rm", "sh", "-c", "d=$(mktemp -d) && mount -t tmpfs -o size=64k tmpfs \"$d\" && umount \"$d\"; rmdir \"$d\""])
            .status()
            .map(|s| s.success())
            .unwrap_or(false)
    });
    if probe != Some(true) {
        // say so loudly: this is not a pass
        crate::common::loud(
            "SKIPPED a_full_disk_fails_every_writer_with_exit_2_and_loses_nothing: cannot mount \
             a tmpfs in a user namespace here (unshare -rm); the mocked full-disk unit test in \
             crates/base (atomic.rs) still ran",
        );
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "17x33x33", "--frames", "3", "--out", &fire,
        ],
        w,
    );
    let bin = env!("CARGO_BIN_EXE_fireflakes");
    let full = w.join("full");
    std::fs::create_dir(&full).unwrap();
    // each command in a fresh tmpfs sized so that the first frame fits and a later one does not
    // (tmpfs counts 4 KiB pages: caches here are 1-12 kB a frame, VDB points ~40 kB, the fire
    // frames ~250 kB)
    let script = format!(
        r#"set -u
F="{full}"
BIN="{bin}"
IN="{fire}"
one() {{
  size="$1"; shift
  mount -t tmpfs -o size=$size tmpfs "$F" || exit 97
  "$BIN" "$@" >/dev/null 2>"$F.err"; rc=$?
  echo "=== $*"; echo "rc $rc"; head -n 3 "$F.err"; echo "last: $(tail -n 1 "$F.err")"
  for f in "$F"/* "$F"/.[!.]*; do [ -e "$f" ] || continue
    case "$f" in
      *.tmp-*) echo "TEMP $f" ;;
      *.ffck) echo "CKPT $f" ;;
      *.vdb) if "$BIN" inspect "$f" >/dev/null 2>&1; then echo "OK $f"; else echo "UNREADABLE $f"; fi ;;
      *) if "$BIN" compare "$f" "$f" >/dev/null 2>&1; then echo "OK $f"; else echo "UNREADABLE $f"; fi ;;
    esac
  done
  umount "$F"
}}
one 8k run --input "$IN" --output "$F/o.\$F4.bgeo" --method physics
one 8k run --input "$IN" --output "$F/o.\$F4.geo" --method physics
one 8k run --input "$IN" --output "$F/o.\$F4.ply" --method physics --ply-ascii
one 8k run --input "$IN" --output "$F/o.\$F4.usda" --method physics
one 64k run --input "$IN" --output "$F/o.\$F4.vdb" --method physics
# the checkpoint of a .vdb run is written on the compute thread and committed by the writer
one 64k run --input "$IN" --output "$F/o.\$F4.vdb" --method physics --checkpoint "$F"
one 300k scene fireball --res 17x33x33 --frames 3 --out "$F/s.\$F4.vdb"
# the single animated stage (no frame token): on 8k its per-attribute parts do not fit; then a
# disk where the parts fit and the assembled layer does not (sized from the layer written on a
# roomy disk: parts ≤ layer + 1 page each)
one 8k run --input "$IN" --output "$F/anim.usda" --method physics --birth-chance 4
mount -t tmpfs -o size=4m tmpfs "$F" || exit 97
"$BIN" run --input "$IN" --output "$F/anim.usda" --method physics --birth-chance 4 >/dev/null 2>&1 || exit 96
kb=$(( ($(stat -c %s "$F/anim.usda") + 1023) / 1024 ))
umount "$F"
echo "layer ${{kb}}k"
one $(( kb + 64 ))k run --input "$IN" --output "$F/anim.usda" --method physics --birth-chance 4
"#,
        full = full.display(),
        fire = fire.replace('$', "\\$"),
        bin = bin
    );
    let o = std::process::Command::new(unshare.unwrap())
        .args(["-rm", "sh", "-c", &script])
        .current_dir(w)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let blocks: Vec<&str> = out.split("=== ").filter(|b| !b.is_empty()).collect();
    assert_eq!(blocks.len(), 9, "{out}");
    // the layer must be larger than the 64k of slack of the last case (or it would fit)
    let kb: u64 = out
        .split("layer ")
        .nth(1)
        .and_then(|r| r.split('k').next())
        .and_then(|n| n.parse().ok())
        .expect("the layer size");
    assert!(kb > 100, "the animated layer is only {kb} kB:\n{out}");
    for b in blocks {
        assert!(
            b.contains("rc 2\n"),
            "a writer did not exit 2 on a full disk:\n{b}"
        );
        if b.contains("anim.usda") {
            // one stage for the whole run: all or nothing, and the error names it
            let err = b.lines().find(|l| l.starts_with("last: ")).unwrap_or("");
            assert!(
                err.contains("anim.usda")
                    && !err.contains(".tmp-")
                    && err.contains("No space left on device"),
                "the error does not name the layer:\n{b}"
            );
            assert!(!b.contains("OK "), "a layer under the final name:\n{b}");
        } else {
            assert!(
                b.contains("OK "),
                "the frame that fitted is not there:\n{b}"
            );
        }
        assert!(
            b.contains("No space left on device"),
            "no ENOSPC message:\n{b}"
        );
        assert!(
            !b.contains("UNREADABLE"),
            "a cut file under a final name:\n{b}"
        );
        assert!(!b.contains("TEMP "), "a temporary file left behind:\n{b}");
        if b.contains("--checkpoint") {
            // the frame that fitted has its checkpoint in place (committed after its cache)
            assert!(
                b.contains("CKPT "),
                "no checkpoint of the written frame:\n{b}"
            );
        }
    }
}

/// The same guarantee without a mount namespace (runs everywhere): the child's file-size limit
/// (`RLIMIT_FSIZE`, SIGXFSZ ignored, so a write past it fails with EFBIG like a full disk fails
/// with ENOSPC). Every writer must exit 2 naming the failure, leave no temporary file, and every
/// file under a final name must read back.
#[test]
fn a_file_size_limit_fails_every_writer_with_exit_2_and_loses_nothing() {
    let d = tempfile::tempdir().unwrap();
    let w = d.path();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "17x33x33", "--frames", "6", "--out", &fire,
        ],
        w,
    );
    let bin = env!("CARGO_BIN_EXE_fireflakes");
    // the binary under a file-size limit of `blocks` 512-byte blocks, SIGXFSZ ignored
    let limited = |blocks: &str, args: &[&str], dir: &std::path::Path| {
        std::process::Command::new("sh")
            .arg("-c")
            .arg(format!(
                "trap '' XFSZ; ulimit -f {blocks}; exec \"$0\" \"$@\""
            ))
            .arg(bin)
            .args(args)
            .current_dir(dir)
            .output()
            .unwrap()
    };
    // The limit applies to every file the process writes, the shared buffer the fire reader grows
    // for each frame (about 0.5 MB here) included, so a limit below that stops a run at its first
    // read and never reaches a writer. Each run case is therefore sized from the same run without
    // a limit: the limit is 85 % of its largest cache file, which must be above the reader's
    // buffer, and the error must name a cache, not a fire frame.
    let mut cases: Vec<(u64, Vec<&str>)> = Vec::new();
    for (i, out) in ["o.$F4.bgeo", "o.$F4.usda", "o.$F4.vdb"]
        .into_iter()
        .enumerate()
    {
        let args = vec![
            "run",
            "--input",
            &fire,
            "--output",
            out,
            "--method",
            "physics",
            "--birth-chance",
            "8",
        ];
        let free = w.join(format!("free{i}"));
        std::fs::create_dir(&free).unwrap();
        let o = fireflakes(&args, &free);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        let largest = std::fs::read_dir(&free)
            .unwrap()
            .map(|e| e.unwrap().metadata().unwrap().len())
            .max()
            .unwrap();
        let limit = largest * 85 / 100;
        assert!(
            limit > 600_000,
            "{out}: the largest cache is {largest} bytes, too small for a limit above the \
             reader's buffer: make the input bigger"
        );
        cases.push((limit / 512, args));
    }
    // the scene's VDB frames are about 250–300 kB, and `scene` reads no fire
    cases.push((
        200,
        vec![
            "scene",
            "fireball",
            "--res",
            "17x33x33",
            "--frames",
            "3",
            "--out",
            "s.$F4.vdb",
        ],
    ));
    for (blocks, args) in cases {
        let sub = w.join(format!("lim{blocks}"));
        std::fs::create_dir(&sub).unwrap();
        let o = limited(&blocks.to_string(), &args, &sub);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(
            o.status.code(),
            Some(2),
            "{args:?} under {blocks} blocks: {err}"
        );
        let last = err.lines().last().unwrap_or("");
        assert!(last.contains("File too large"), "{args:?}: {err}");
        let named = if args[0] == "scene" { "s.0" } else { "o.0" };
        assert!(
            last.contains(named) && !last.contains("fire.0"),
            "{args:?}: the error does not name the file being written: {err}"
        );
        let mut kept = 0;
        for e in std::fs::read_dir(&sub).unwrap() {
            let p = e.unwrap().path();
            let n = p.file_name().unwrap().to_string_lossy().into_owned();
            assert!(!n.contains(".tmp-"), "{args:?}: temporary file {n} left");
            let ps = p.display().to_string();
            // scene frames are fire volumes; run outputs (VDB points included) are caches
            let back = if n.starts_with("s.") {
                fireflakes(["inspect", &ps, "--read"], w)
            } else {
                fireflakes(["compare", &ps, &ps], w)
            };
            assert!(
                back.status.success(),
                "{args:?}: {n} under a final name does not read back: {}",
                stderr(&back)
            );
            kept += 1;
        }
        // a run's first frames are below the limit: written before the one that failed
        assert!(
            args[0] == "scene" || kept > 0,
            "{args:?}: no frame was written before the limit"
        );
    }
    // the single animated stage (no frame token): a limit above each per-attribute part and below
    // the assembled layer (half the layer's size without a limit; the largest part, points, is
    // about a quarter) fails at the assembly — nothing under the final name, no part left
    let free = w.join("free");
    std::fs::create_dir(&free).unwrap();
    // (birth chance 8: a layer of ~1.7 MB, so that half of it is above the ~0.5 MB shared buffer
    // the fire reader grows, which the limit applies to as well)
    let run = [
        "run",
        "--input",
        &fire,
        "--output",
        "anim.usda",
        "--method",
        "physics",
        "--birth-chance",
        "8",
    ];
    let o = fireflakes(run, &free);
    assert!(o.status.success(), "{}", stderr(&o));
    let size = std::fs::metadata(free.join("anim.usda")).unwrap().len();
    assert!(size > 1_200_000, "the layer is only {size} bytes");
    let blocks = (size / 2 / 512).to_string();
    let sub = w.join("anim");
    std::fs::create_dir(&sub).unwrap();
    let o = limited(&blocks, &run, &sub);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(2),
        "anim.usda under {blocks} blocks: {err}"
    );
    let last = err.lines().last().unwrap_or("");
    assert!(
        last.contains("anim.usda") && last.contains("File too large") && !last.contains(".tmp-"),
        "the error does not name the layer: {err}"
    );
    let left: Vec<_> = std::fs::read_dir(&sub)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert!(left.is_empty(), "files left after a failed stage: {left:?}");
}

/// Tasks (threads) the user `uid` has running now, from /proc.
fn tasks_of(uid: u32) -> u64 {
    let mut n = 0;
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(s) = std::fs::read_to_string(e.path().join("status")) else {
            continue;
        };
        let field = |k: &str| {
            s.lines()
                .find_map(|l| l.strip_prefix(k))
                .and_then(|v| v.split_whitespace().next().map(str::to_string))
        };
        if field("Uid:").and_then(|u| u.parse::<u32>().ok()) == Some(uid) {
            n += field("Threads:").and_then(|t| t.parse().ok()).unwrap_or(1);
        }
    }
    n
}

/// A per-user process limit (`ulimit -u`, which counts threads, as on a farm node running many
/// jobs as one user) that refuses one of the run's threads is an error naming the thread, with a
/// hint, exit 2, and nothing written: never a panic. 20 limits from the user's current task
/// count up are tried, so the thread pool and one of the run's own spawns (the reader, the
/// isolated reader process, the writer: which one at a limit is a race) are refused at some. The limit does not bind
/// root, so the runs are made as `nobody` (from a directory it can read and write).
#[test]
fn a_refused_thread_is_an_error_naming_it_not_a_panic() {
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    let d = tempfile::tempdir_in(std::env::temp_dir()).unwrap();
    let w = d.path();
    std::fs::set_permissions(w, std::fs::Permissions::from_mode(0o777)).unwrap();
    let fire = w.join("fire.$F4.vdb").display().to_string();
    accepted(
        &[
            "scene", "fireball", "--res", "17x33x33", "--frames", "3", "--out", &fire,
        ],
        w,
    );
    // SAFETY: getuid has no preconditions.
    if unsafe { libc::getuid() } != 0 {
        // the limit would count this test process's own threads and every process the other
        // tests start meanwhile, so which spawn it refuses would be a race
        crate::common::loud(
            "SKIPPED a_refused_thread_is_an_error_naming_it_not_a_panic: needs root (to run the \
             binary as `nobody`, whose task count nothing else changes)",
        );
        return;
    }
    let uid = 65534;
    // the binary where `nobody` can reach it (the build tree may sit under a private home)
    let bin = w.join("fireflakes");
    let src = Path::new(env!("CARGO_BIN_EXE_fireflakes"));
    if std::fs::hard_link(src, &bin).is_err() {
        std::fs::copy(src, &bin).unwrap();
    }
    let limited = |limit: u64, args: &[&str], dir: &Path| {
        let mut c = std::process::Command::new(&bin);
        c.args(args).current_dir(dir);
        // SAFETY: only async-signal-safe calls (setrlimit, setgroups, setgid, setuid) between
        // fork and exec.
        unsafe {
            c.pre_exec(move || {
                let r = libc::rlimit {
                    rlim_cur: limit,
                    rlim_max: limit,
                };
                if libc::setrlimit(libc::RLIMIT_NPROC, &r) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::setgroups(0, std::ptr::null()) != 0
                    || libc::setgid(65534) != 0
                    || libc::setuid(65534) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        c.output()
    };
    let base = tasks_of(uid);
    let (mut refused, mut succeeded, mut pre_main) = (Vec::new(), 0, 0);
    for limit in base..base + 20 {
        let sub = w.join(format!("lim{limit}"));
        std::fs::create_dir(&sub).unwrap();
        std::fs::set_permissions(&sub, std::fs::Permissions::from_mode(0o777)).unwrap();
        let args = [
            "--threads",
            "2",
            "--progress",
            "none",
            "run",
            "--input",
            &fire,
            "--output",
            "o.$F4.bgeo",
        ];
        let o = match limited(limit, &args, &sub) {
            Ok(o) => o,
            // under the limit already at exec (EAGAIN), or `nobody` cannot reach the binary
            Err(e) if e.raw_os_error() == Some(libc::EAGAIN) => continue,
            Err(e) => {
                crate::common::loud(&format!(
                    "SKIPPED a_refused_thread_is_an_error_naming_it_not_a_panic: cannot run {} \
                     under a process limit here: {e}",
                    bin.display()
                ));
                return;
            }
        };
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        let written: Vec<String> = std::fs::read_dir(&sub)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        match o.status.code() {
            Some(0) => {
                assert_eq!(written.len(), 3, "limit {limit}: {written:?}");
                succeeded += 1;
            }
            Some(2) => {
                let line = err
                    .lines()
                    .find(|l| {
                        l.starts_with("fireflakes: error: thread ")
                            || l.starts_with("fireflakes: error: process ")
                    })
                    .unwrap_or_else(|| panic!("limit {limit}: not a refused thread: {err}"));
                assert!(
                    line.contains("Resource temporarily unavailable")
                        && err.contains("fireflakes: hint: the system refused a new thread"),
                    "limit {limit}: {err}"
                );
                assert!(
                    written.is_empty(),
                    "limit {limit}: {written:?} written: {err}"
                );
                refused.push(line.to_string());
            }
            other => {
                // the one failure outside the program: OpenVDB's logging library (log4cplus)
                // starts threads while the program loads, and aborts if it cannot, before main;
                // `--version` (which starts nothing of ours) aborts at the same limit then
                let v = limited(limit, &["--version"], &sub);
                let early = matches!(&v, Ok(v) if v.status.code().is_none());
                assert!(
                    early && other.is_none() && !err.contains("panicked"),
                    "limit {limit}: exit {other:?} (not 0 or 2): {err}"
                );
                pre_main += 1;
            }
        }
    }
    assert!(
        succeeded > 0,
        "no run succeeded up to {} tasks (refused: {refused:?})",
        base + 19
    );
    // the pool comes first; the reader, the isolated reader's fork and the writer start at about
    // the same time (which is refused at one limit is a race), so one of them is enough
    assert!(
        refused.iter().any(|l| l.contains("thread pool")),
        "the thread pool was never refused ({pre_main} aborted before main): {refused:?}"
    );
    assert!(
        refused.iter().any(|l| {
            [
                "thread ff-reader",
                "process ff-isolated",
                "thread ff-writer",
            ]
            .iter()
            .any(|w| l.contains(w))
        }),
        "none of the run's own threads was refused ({pre_main} aborted before main): {refused:?}"
    );
}
