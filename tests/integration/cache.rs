//! Cache round trips for every format, independent readers (the shared Houdini/PLY checkers and
//! Pixar's usd-core), Houdini's own reference files, and a corpus of corrupt caches.

use fireflakes::cache::{self, usd, CacheMeta, Format};
use fireflakes::flakes::{Flake, Flakes};
use fireflakes::Error;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Deterministic flakes with values that exercise the float formatters (tiny, huge, negative,
/// non-terminating decimals) and ids up to u32::MAX.
fn sample(n: usize) -> Flakes {
    let mut f = Flakes::with_capacity(n);
    for i in 0..n {
        let h = (i as u32).wrapping_mul(2_654_435_761);
        let u = h as f32 / u32::MAX as f32;
        let x = i as f32;
        f.push(Flake {
            p: [u * 10.0 - 5.0, x * 1e-3, (x * 0.37).sin() * 1e-7],
            v: [1.0 / (x + 3.0), -u * 3.3e4, 0.1 * (x * 0.01).cos()],
            temperature: u,
            age: x / 24.0,
            life: 1.0 + u * 2.0,
            pscale: 0.002 + u * 0.01,
            id: if i == 1 { u32::MAX } else { i as u32 * 3 },
        });
    }
    f
}

/// (extension, PLY ASCII?)
const CASES: [(&str, bool); 7] = [
    ("bgeo", false),
    ("bgeo.gz", false),
    ("geo", false),
    ("geo.gz", false),
    ("ply", false),
    ("ply", true),
    ("usda", false),
];

fn meta(ascii: bool, cd: bool) -> CacheMeta {
    CacheMeta {
        frame: 12,
        fps: 24.0,
        ply_ascii: ascii,
        with_cd: cd,
        voxel_size: 0.05,
    }
}

#[test]
fn round_trip_every_format_0_1_and_1000_points() {
    let dir = tempfile::tempdir().unwrap();
    for n in [0, 1, 1000] {
        let f = sample(n);
        for (ext, ascii) in CASES {
            for cd in [false, true] {
                let p = dir.path().join(format!("f{n}_{ascii}_{cd}.{ext}"));
                cache::write(&p, &f, &meta(ascii, cd)).unwrap();
                let g = cache::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                assert_eq!(g, f, "{} (n={n})", p.display());
            }
        }
    }
    // only the finished files are there: no temporary files left behind
    for e in std::fs::read_dir(dir.path()).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(!name.starts_with('.'), "temporary file {name} left behind");
    }
}

#[test]
fn round_trip_one_million_points() {
    let dir = tempfile::tempdir().unwrap();
    let f = sample(1_000_000);
    // geo.gz and ASCII PLY run the same encoders as geo (plus gzip) and the 1000-point case
    // covers them; at 1M they would add ~5 s to the suite.
    for (ext, ascii) in CASES.into_iter().filter(|c| c.0 != "geo.gz" && !c.1) {
        let p = dir.path().join(format!("m.{ext}"));
        let t0 = std::time::Instant::now();
        cache::write(&p, &f, &meta(ascii, false)).unwrap();
        let t1 = t0.elapsed();
        let g = cache::read(&p).unwrap();
        println!("{ext}: write {t1:?}, write+read {:?}", t0.elapsed());
        assert!(g == f, "{ext} (ascii {ascii}): 1M round trip differs");
    }
    // the binary sizes are exactly the payload plus a small header
    let ply = std::fs::metadata(dir.path().join("m.ply")).unwrap().len();
    assert!(ply > 44_000_000 && ply < 44_001_000, "{ply}");
    let bgeo = std::fs::metadata(dir.path().join("m.bgeo")).unwrap().len();
    assert!(bgeo > 44_000_000 && bgeo < 44_004_000, "{bgeo}");
}

#[test]
fn ascii_writers_refuse_non_finite_values_and_leave_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut f = sample(3);
    f.vy[2] = f32::NAN;
    for ext in ["geo", "geo.gz", "usda"] {
        let p = dir.path().join(format!("nan.{ext}"));
        let e = cache::write(&p, &f, &meta(false, false)).unwrap_err();
        assert!(matches!(e, Error::Invalid { .. }), "{e}");
        assert!(
            e.to_string().contains("vy") && e.to_string().contains("nan."),
            "{e}"
        );
        assert!(!p.exists());
    }
    let p = dir.path().join("nan.ply");
    assert!(cache::write(&p, &f, &meta(true, false)).is_err());
    // binary caches carry non-finite values as written (bit-exact; the golden gate fails on them,
    // `life` +inf is legal): they write and read back the NaN
    for ext in ["bgeo", "bgeo.gz", "ply"] {
        let p = dir.path().join(format!("nan.{ext}"));
        cache::write(&p, &f, &meta(false, false)).unwrap_or_else(|e| panic!("{ext}: {e}"));
        let back = cache::read(&p).unwrap_or_else(|e| panic!("{ext}: {e}"));
        assert!(back.vy[2].is_nan(), "{ext}: {:?}", back.vy);
        assert_eq!(back.vx, f.vx, "{ext}");
        std::fs::remove_file(&p).unwrap();
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn vdb_points_round_trip_and_vdb_print_lists_them() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("flakes.0012.vdb");
    assert_eq!(cache::format_for(&p).unwrap(), Format::Vdb);
    let f = sample(5000);
    cache::write(&p, &f, &meta(false, false)).unwrap();
    // OpenVDB stores points in leaf order; cache::read returns them sorted by id
    let want = cache::sort_by_id(&f);
    let got = cache::read(&p).unwrap();
    assert_eq!(got.len(), 5000);
    assert_eq!(got.id, want.id);
    for k in 0..got.len() {
        let (x, y) = (want.get(k), got.get(k));
        for c in 0..3 {
            // positions are stored voxel-relative in f32: error ~1 ulp of the world position
            assert!(
                (x.p[c] - y.p[c]).abs() < 2e-6 * (1.0 + x.p[c].abs()),
                "{x:?} {y:?}"
            );
        }
        assert_eq!(
            (x.v, x.temperature, x.age, x.life, x.pscale),
            (y.v, y.temperature, y.age, y.life, y.pscale)
        );
    }
    // the point attributes as OpenVDB stored them (its own descriptor): no Cd unless asked for
    let names =
        |p: &Path| -> Vec<(String, String)> { fireflakes::vdb::point_attributes(p).unwrap() };
    let plain = names(&p);
    for want in [
        ("P", "vec3s"),
        ("v", "vec3s"),
        ("id", "int32"),
        ("temperature", "float"),
    ] {
        assert!(
            plain.iter().any(|(n, t)| (n.as_str(), t.as_str()) == want),
            "{want:?} not in {plain:?}"
        );
    }
    assert!(!plain.iter().any(|(n, _)| n == "Cd"), "{plain:?}");
    let pc = dir.path().join("cd.0012.vdb");
    cache::write(&pc, &f, &meta(false, true)).unwrap();
    let with = names(&pc);
    assert!(
        with.iter().any(|(n, t)| n == "Cd" && t == "vec3s"),
        "--with-cd wrote no vec3s Cd: {with:?}"
    );
    assert_eq!(with.len(), plain.len() + 1, "{with:?}");
    // and `inspect` lists them (text and JSON)
    let bin = env!("CARGO_BIN_EXE_fireflakes");
    let o = Command::new(bin)
        .args(["inspect", "--json"])
        .arg(&pc)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let pa = &j["files"][0]["point_attributes"];
    assert!(
        pa.as_array()
            .is_some_and(|a| a.iter().any(|x| x["name"] == "Cd" && x["type"] == "vec3s")),
        "{j}"
    );
    let o = Command::new(bin).arg("inspect").arg(&pc).output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("point attributes: ") && text.contains("Cd (vec3s)"),
        "{text}"
    );
    // 0 points
    let e = dir.path().join("empty.vdb");
    cache::write(&e, &Flakes::new(), &meta(false, false)).unwrap();
    assert!(cache::read(&e).unwrap().is_empty());
    // a bad voxel size is a usage error naming the file
    let m = CacheMeta {
        voxel_size: 0.0,
        ..meta(false, false)
    };
    let err = cache::write(&dir.path().join("bad.vdb"), &f, &m).unwrap_err();
    assert!(
        matches!(err, Error::Invalid { .. }) && err.to_string().contains("bad.vdb"),
        "{err}"
    );
    // the independent OpenVDB tool lists the points grid
    match Command::new("vdb_print").arg("-l").arg(&p).output() {
        Ok(out) => {
            let text = String::from_utf8_lossy(&out.stdout).into_owned();
            assert!(out.status.success(), "vdb_print failed: {text}");
            assert!(
                text.contains("flakes") && text.contains("ptdataidx"),
                "{text}"
            );
        }
        Err(_) => crate::common::loud(
            "SKIPPED: vdb_print (libopenvdb-tools) absent: the points grid was not listed by OpenVDB's own tool",
        ),
    }
}

/// `../shared` (tools and reference files) from the crate root or any ancestor of it.
fn shared() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    root.ancestors()
        .map(|a| a.join("shared"))
        .find(|s| s.join("tools/geo_dump.py").is_file())
}

fn python() -> Option<&'static str> {
    let ok = Command::new("python3").arg("-c").arg("pass").status();
    match ok {
        Ok(s) if s.success() => Some("python3"),
        // a missing checker must fail, never pass quietly (.ci/install-deps installs it)
        _ => panic!(
            "python3 is absent: the independent-reader check cannot run (bash .ci/install-deps)"
        ),
    }
}

fn run_json(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = Command::new("python3").args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{:?} failed: {}{}",
        args,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn range(c: &[f32]) -> [f64; 2] {
    let lo = c.iter().copied().fold(f32::INFINITY, f32::min) as f64;
    let hi = c.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    [lo, hi]
}

fn close(a: f64, b: f64) -> bool {
    // ASCII text is parsed to f64 by Python; shortest f32 text is within 2^-24 relative
    (a - b).abs() <= 1e-7 * a.abs().max(b.abs()) + 1e-30
}

#[test]
fn geo_dump_agrees_on_counts_and_ranges() {
    let (Some(sh), Some(_)) = (shared(), python()) else {
        crate::common::loud(
            "SKIPPED: ../shared/tools or python3 absent: no independent decoder checked this cache",
        );
        return;
    };
    let tool = sh.join("tools/geo_dump.py");
    let dir = tempfile::tempdir().unwrap();
    let f = sample(5000);
    let cd: Vec<[f32; 3]> = f
        .temperature
        .iter()
        .map(|&t| cache::ember_color(t))
        .collect();
    let cdc: [Vec<f32>; 3] = [0, 1, 2].map(|c| cd.iter().map(|x| x[c]).collect());
    let idf: Vec<f32> = f.id.iter().map(|&i| i as i32 as f32).collect();
    let expect: Vec<(&str, usize, &str, Vec<&[f32]>)> = vec![
        ("P", 3, "fpreal32", vec![&f.px, &f.py, &f.pz]),
        ("v", 3, "fpreal32", vec![&f.vx, &f.vy, &f.vz]),
        ("id", 1, "int32", vec![&idf]),
        ("age", 1, "fpreal32", vec![&f.age]),
        ("life", 1, "fpreal32", vec![&f.life]),
        ("pscale", 1, "fpreal32", vec![&f.pscale]),
        ("temperature", 1, "fpreal32", vec![&f.temperature]),
        ("Cd", 3, "fpreal32", vec![&cdc[0], &cdc[1], &cdc[2]]),
    ];
    for ext in ["bgeo", "bgeo.gz", "geo", "geo.gz"] {
        let p = dir.path().join(format!("c.{ext}"));
        cache::write(&p, &f, &meta(false, true)).unwrap();
        let j = run_json(&[tool.as_os_str(), p.as_os_str(), "--json".as_ref()]);
        assert_eq!(j["pointcount"], 5000, "{ext}");
        assert_eq!(j["fileversion"], "19.5.569");
        let enc = if ext.starts_with("bgeo") {
            "binary"
        } else {
            "ascii"
        };
        assert_eq!(j["encoding"], enc);
        let attrs = j["attributes"].as_array().unwrap();
        assert_eq!(attrs.len(), expect.len(), "{ext}: {attrs:?}");
        for (a, (name, size, storage, cols)) in attrs.iter().zip(&expect) {
            assert_eq!(a["name"], *name, "{ext}");
            assert_eq!(a["size"], *size as u64, "{ext} {name}");
            assert_eq!(a["storage"], *storage, "{ext} {name}");
            for (c, col) in cols.iter().enumerate() {
                let want = range(col);
                let got = [
                    a["range"][c][0].as_f64().unwrap(),
                    a["range"][c][1].as_f64().unwrap(),
                ];
                assert!(
                    close(got[0], want[0]) && close(got[1], want[1]),
                    "{ext} {name}[{c}]: {got:?} vs {want:?}"
                );
                if enc == "binary" {
                    // binary carries the f32 bits; compare at f32 (JSON text went through f64)
                    let g32 = [got[0] as f32, got[1] as f32];
                    assert_eq!(g32, [want[0] as f32, want[1] as f32], "{ext} {name}[{c}]");
                }
            }
        }
    }
    // the empty cache is consistent too
    let p = dir.path().join("empty.bgeo");
    cache::write(&p, &Flakes::new(), &meta(false, false)).unwrap();
    let j = run_json(&[tool.as_os_str(), p.as_os_str(), "--json".as_ref()]);
    assert_eq!(j["pointcount"], 0);
}

#[test]
fn ply_dump_agrees_on_counts_and_ranges() {
    let (Some(sh), Some(_)) = (shared(), python()) else {
        crate::common::loud(
            "SKIPPED: ../shared/tools or python3 absent: no independent decoder checked this cache",
        );
        return;
    };
    let tool = sh.join("tools/ply_dump.py");
    let dir = tempfile::tempdir().unwrap();
    let f = sample(3000);
    let idf: Vec<f32> = f.id.iter().map(|&i| i as f32).collect();
    let cols: [(&str, &str, &[f32]); 11] = [
        ("x", "float", &f.px),
        ("y", "float", &f.py),
        ("z", "float", &f.pz),
        ("vx", "float", &f.vx),
        ("vy", "float", &f.vy),
        ("vz", "float", &f.vz),
        ("flake_id", "uint", &idf),
        ("age", "float", &f.age),
        ("life", "float", &f.life),
        ("temperature", "float", &f.temperature),
        ("pscale", "float", &f.pscale),
    ];
    for ascii in [false, true] {
        let p = dir.path().join(format!("c{ascii}.ply"));
        cache::write(&p, &f, &meta(ascii, true)).unwrap();
        let j = run_json(&[tool.as_os_str(), p.as_os_str(), "--json".as_ref()]);
        assert_eq!(j["vertexcount"], 3000);
        assert_eq!(
            j["format"],
            if ascii {
                "ascii"
            } else {
                "binary_little_endian"
            }
        );
        let props = j["properties"].as_array().unwrap();
        assert_eq!(props.len(), 14); // 11 + red green blue
        for (pr, (name, ty, col)) in props.iter().zip(cols) {
            assert_eq!(pr["name"], name);
            assert_eq!(pr["type"], ty);
            let want = range(col);
            let got = [
                pr["range"][0].as_f64().unwrap(),
                pr["range"][1].as_f64().unwrap(),
            ];
            if name == "flake_id" {
                assert_eq!(got, [0.0, u32::MAX as f64]);
            } else {
                assert!(
                    close(got[0], want[0]) && close(got[1], want[1]),
                    "{name}: {got:?} vs {want:?}"
                );
            }
        }
        assert_eq!(props[11]["name"], "red");
        assert_eq!(props[11]["type"], "uchar");
    }
}

const USD_CHECK: &str = r#"
import sys, json
from pxr import Usd, UsdGeom, Vt
st = Usd.Stage.Open(sys.argv[1])
prim = st.GetDefaultPrim()
pts = UsdGeom.Points(prim)
t = float(sys.argv[2]) if len(sys.argv) > 2 else Usd.TimeCode.Default()
P = pts.GetPointsAttr().Get(t)
V = pts.GetVelocitiesAttr().Get(t)
ids = pts.GetIdsAttr().Get(t)
w = pts.GetWidthsAttr().Get(t)
pv = UsdGeom.PrimvarsAPI(prim)
age = pv.GetPrimvar("age").Get(t)
out = {
  "type": prim.GetTypeName(), "count": len(P), "nv": len(V), "nids": len(ids), "nw": len(w),
  "p0": list(P[0]) if len(P) else None, "v_last": list(V[-1]) if len(V) else None,
  "id1": int(ids[1]) if len(ids) > 1 else None, "w0": w[0] if len(w) else None,
  "age_last": age[-1] if len(age) else None,
  "age_interp": pv.GetPrimvar("age").GetInterpolation(),
  "temp_n": len(pv.GetPrimvar("temperature").Get(t)), "life_n": len(pv.GetPrimvar("life").Get(t)),
  "start": st.GetStartTimeCode(), "end": st.GetEndTimeCode(), "tcps": st.GetTimeCodesPerSecond(),
  "samples": pts.GetPointsAttr().GetTimeSamples(),
  "extent": [list(e) for e in pts.GetExtentAttr().Get(t) or []],
}
print(json.dumps(out))
"#;

fn usd_core() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import pxr.Usd"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "Pixar usd-core is absent: the USD check cannot run (bash .ci/install-deps, or pip install usd-core)"
    );
    ok
}

#[test]
fn usd_core_opens_the_layers() {
    if !usd_core() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let f = sample(2000);
    let p = dir.path().join("frame.0012.usda");
    cache::write(&p, &f, &meta(false, true)).unwrap();
    // a per-frame file holds one time sample at its frame (so value clips stitch and animate)
    let j = run_json(&[
        "-c".as_ref(),
        USD_CHECK.as_ref(),
        p.as_os_str(),
        "12".as_ref(),
    ]);
    assert_eq!(j["samples"], serde_json::json!([12.0]));
    assert_eq!(j["type"], "Points");
    for k in ["count", "nv", "nids", "nw", "temp_n", "life_n"] {
        assert_eq!(j[k], 2000, "{k}");
    }
    let p0: Vec<f64> = serde_json::from_value(j["p0"].clone()).unwrap();
    assert_eq!(p0, [f.px[0] as f64, f.py[0] as f64, f.pz[0] as f64]);
    let vl: Vec<f64> = serde_json::from_value(j["v_last"].clone()).unwrap();
    assert_eq!(
        vl,
        [f.vx[1999] as f64, f.vy[1999] as f64, f.vz[1999] as f64]
    );
    assert_eq!(j["id1"], u32::MAX as u64);
    assert_eq!(j["w0"].as_f64().unwrap(), (2.0 * f.pscale[0]) as f64);
    assert_eq!(j["age_last"].as_f64().unwrap(), f.age[1999] as f64);
    assert_eq!(j["age_interp"], "vertex");
    assert_eq!(j["start"], 12.0);
    assert_eq!(j["tcps"], 24.0);
    assert_eq!(j["extent"].as_array().unwrap().len(), 2);

    // the animated layer: one file, time samples for every frame
    let a = dir.path().join("anim.usda");
    let mut w = usd::UsdAnimationWriter::create(&a, &meta(false, false)).unwrap();
    for fr in 10..15 {
        w.add_frame(fr, &sample(100 * (fr as usize - 9))).unwrap();
    }
    w.finish().unwrap();
    let j = run_json(&[
        "-c".as_ref(),
        USD_CHECK.as_ref(),
        a.as_os_str(),
        "13".as_ref(),
    ]);
    assert_eq!(j["count"], 400);
    assert_eq!(j["nids"], 400);
    assert_eq!(j["start"], 10.0);
    assert_eq!(j["end"], 14.0);
    assert_eq!(
        j["samples"],
        serde_json::json!([10.0, 11.0, 12.0, 13.0, 14.0])
    );
    assert_eq!(usd::read_frame(&a, Some(13.0)).unwrap(), sample(400));
}

#[test]
fn houdini_reference_files_decode() {
    let Some(sh) = shared() else {
        crate::common::loud(
            "SKIPPED: ../shared/reference absent: not compared with the Houdini-written files",
        );
        return;
    };
    let dir = sh.join("reference/houdini");
    // box.geo lists the tuples in text; the three files hold the same P
    let want: [[f32; 3]; 8] = [
        [0.5, -0.5, 0.5],
        [-0.5, -0.5, 0.5],
        [0.5, 0.5, 0.5],
        [-0.5, 0.5, 0.5],
        [-0.5, -0.5, -0.5],
        [0.5, -0.5, -0.5],
        [-0.5, 0.5, -0.5],
        [0.5, 0.5, -0.5],
    ];
    for name in ["box.geo", "box.bgeo", "boxattr.bgeo"] {
        let f = cache::read(&dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(f.len(), 8, "{name}");
        for (k, w) in want.iter().enumerate() {
            assert_eq!([f.px[k], f.py[k], f.pz[k]], *w, "{name} point {k}");
        }
        // attributes the file lacks get their defaults
        assert_eq!(f.id, (0..8).collect::<Vec<u32>>());
        assert_eq!(f.vx, [0.0; 8]);
        assert_eq!(f.pscale, [1.0; 8]);
    }
}

fn corpus() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/invalid/caches")
}

#[test]
fn corrupt_caches_give_errors_naming_the_file() {
    let mut n = 0;
    for e in std::fs::read_dir(corpus()).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md" || x == "py") {
            continue;
        }
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        match cache::read(&p) {
            Ok(f) => panic!("{name}: read {} flakes from a corrupt cache", f.len()),
            Err(e) => {
                let s = e.to_string();
                assert!(
                    matches!(e, Error::Invalid { .. } | Error::NotSupported { .. }),
                    "{name}: {s}"
                );
                assert!(
                    s.contains(&name),
                    "{name}: message does not name the file: {s}"
                );
                println!("{s}");
            }
        }
        n += 1;
    }
    assert!(n >= 15, "corpus has only {n} files");
}

#[test]
fn every_truncation_of_a_small_cache_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let f = sample(40);
    for (ext, ascii) in CASES {
        let full = dir.path().join(format!("full_{ascii}.{ext}"));
        cache::write(&full, &f, &meta(ascii, true)).unwrap();
        let bytes = std::fs::read(&full).unwrap();
        let cut = dir.path().join(format!("cut_{ascii}.{ext}"));
        // every cut inside the first 600 bytes, then every 97th
        let cuts = (0..bytes.len()).filter(|&k| k < 600 || k % 97 == 0);
        for k in cuts {
            std::fs::write(&cut, &bytes[..k]).unwrap();
            match cache::read(&cut) {
                Err(Error::Invalid { .. }) => {}
                Err(e) => panic!("{ext} cut at {k}: unexpected error kind {e}"),
                Ok(g) => {
                    // ASCII PLY/USDA cut within trailing whitespace can still be complete
                    assert_eq!(
                        g,
                        f,
                        "{ext} cut at {k} of {} read different data",
                        bytes.len()
                    );
                    assert!(
                        k + 2 >= bytes.len(),
                        "{ext} cut at {k} of {} accepted",
                        bytes.len()
                    );
                }
            }
        }
    }
}

/// `sample(n)` with every ember column: a unit orientation, a spin and state bits per flake.
fn ember_sample(n: usize) -> Flakes {
    use fireflakes::flakes::state;
    let mut f = sample(n);
    f.track_spin();
    f.track_state();
    let s = f.spin.as_mut().unwrap();
    for k in 0..n {
        let a = 0.01 * k as f32;
        (s.qx[k], s.qy[k], s.qz[k], s.qw[k]) = (0.0, a.sin(), 0.0, a.cos());
        (s.wx[k], s.wy[k], s.wz[k]) = (a, -2.0 * a, 0.5);
    }
    for (k, b) in f.state.as_mut().unwrap().iter_mut().enumerate() {
        *b = [0, state::ASH, state::STUCK][k % 3];
    }
    f
}

#[test]
fn ember_attributes_survive_vdb_points_and_usd_core_reads_them() {
    let dir = tempfile::tempdir().unwrap();
    let f = ember_sample(3000);
    let p = dir.path().join("ember.vdb");
    cache::write(&p, &f, &meta(false, false)).unwrap();
    let (want, got) = (cache::sort_by_id(&f), cache::read(&p).unwrap());
    assert_eq!(got.spin, want.spin, "orient and w through VDB points");
    assert_eq!(got.state, want.state, "ash and stuck through VDB points");
    if !usd_core() {
        return;
    }
    let u = dir.path().join("ember.usda");
    cache::write(&u, &f, &meta(false, true)).unwrap();
    let script = r#"
import sys, json
from pxr import Usd, UsdGeom
st = Usd.Stage.Open(sys.argv[1])  # the stage must outlive its prims
prim = st.GetDefaultPrim()
pv = UsdGeom.PrimvarsAPI(prim)
q = pv.GetPrimvar("orient")
t = float(sys.argv[2])  # a per-frame file holds one time sample at its frame
o = q.Get(t)
print(json.dumps({"type": str(q.GetTypeName()), "interp": q.GetInterpolation(), "n": len(o),
  "q7": [o[7].GetReal()] + list(o[7].GetImaginary()), "w7": list(pv.GetPrimvar("w").Get(t)[7]),
  "ash": list(pv.GetPrimvar("ash").Get(t)[:3]), "stuck": list(pv.GetPrimvar("stuck").Get(t)[:3])}))
"#;
    let j = run_json(&["-c".as_ref(), script.as_ref(), u.as_os_str(), "12".as_ref()]);
    assert_eq!(j["type"], "quatf[]");
    assert_eq!(j["interp"], "vertex");
    assert_eq!(j["n"], 3000);
    let s = f.spin.as_ref().unwrap();
    let q7: Vec<f32> = serde_json::from_value(j["q7"].clone()).unwrap();
    assert_eq!(
        q7,
        [s.qw[7], s.qx[7], s.qy[7], s.qz[7]],
        "Usd reads (real, imaginary)"
    );
    let w7: Vec<f32> = serde_json::from_value(j["w7"].clone()).unwrap();
    assert_eq!(w7, [s.wx[7], s.wy[7], s.wz[7]]);
    assert_eq!(j["ash"], serde_json::json!([0, 1, 0]));
    assert_eq!(j["stuck"], serde_json::json!([0, 0, 1]));
}

/// The VDB points writer fills every attribute in one parallel pass over the leaves; OpenVDB's
/// `populateAttribute` (one pass per attribute, the writer before) gives the same file, byte
/// for byte: with and without the ember columns and Cd, for 0, 1 and 20 000 points (many
/// leaves, points of one voxel in input order) and with constant columns (compacted to uniform
/// arrays), at two voxel sizes.
#[test]
fn the_fused_vdb_points_writer_writes_openvdbs_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let mut constant = ember_sample(2000);
    constant.pscale.iter_mut().for_each(|s| *s = 0.004);
    constant
        .state
        .as_mut()
        .unwrap()
        .iter_mut()
        .for_each(|b| *b = 0);
    let cases: [(&str, Flakes, bool, f64); 7] = [
        ("empty", sample(0), false, 0.1),
        ("one", sample(1), true, 0.1),
        ("plain", sample(20_000), false, 0.05),
        ("plain_cd", sample(20_000), true, 0.5),
        ("ember", ember_sample(20_000), false, 0.05),
        ("ember_cd", ember_sample(20_000), true, 0.013),
        ("constant", constant, true, 0.05),
    ];
    for (name, f, cd, voxel) in cases {
        let a = dir.path().join(format!("{name}.fused.vdb"));
        let b = dir.path().join(format!("{name}.reference.vdb"));
        let meta = [("frame".to_string(), fireflakes::vdb::MetaValue::Int(7))];
        fireflakes::vdb::write_points(&a, &f, voxel, &meta, cd).unwrap();
        fireflakes::vdb::write_points_with(&b, &f, voxel, &meta, cd, true).unwrap();
        let (x, y) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        assert_eq!(x.len(), y.len(), "{name}");
        assert!(
            x == y,
            "{name}: the files differ at byte {:?}",
            x.iter().zip(&y).position(|(p, q)| p != q)
        );
        if !f.is_empty() {
            let back = cache::read(&a).unwrap();
            assert_eq!(back.len(), f.len(), "{name}");
        }
    }
}
