//! Blender 4.5 (PyPI `bpy==4.5.15`, in the venv `.ci/install-deps` creates) reads what the tool
//! writes: the PLY keeps an id, the animated `.usda` animates with velocity/temperature/age/id, and
//! the add-on's `fireflakes.generate` operator finishes in background mode on the shared mantaflow
//! plume and leaves an animated point cloud. The checkers are `integrations/blender/tests/*.py`.
//!
//! A missing bpy is a failure naming the install command (the project's policy for python3 and
//! usd-core), never a quiet pass.

use crate::common::{code, fireflakes, stderr, stdout};
use fireflakes::cache;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The Python that imports bpy: `FIREFLAKES_BLENDER_PYTHON`, else `bin/python` of
/// `FIREFLAKES_BLENDER_VENV`, else of `~/.cache/fireflakes/blender-venv` (install-deps' default).
fn blender_python() -> PathBuf {
    let py = match std::env::var_os("FIREFLAKES_BLENDER_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => {
            let venv = std::env::var_os("FIREFLAKES_BLENDER_VENV")
                .map(PathBuf::from)
                .unwrap_or_else(|| {
                    PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                        .join(".cache/fireflakes/blender-venv")
                });
            venv.join("bin/python")
        }
    };
    let ok = Command::new(&py)
        .args(["-c", "import bpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "\n{bar}\nthe bpy module (PyPI bpy==4.5.15) is not importable with {}: the Blender tests cannot \
         run. Install it with `bash .ci/install-deps` (creates ~/.cache/fireflakes/blender-venv), or \
         point FIREFLAKES_BLENDER_PYTHON at a python that has it\n{bar}",
        py.display(),
        bar = "!".repeat(78)
    );
    py
}

fn plume() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    root.ancestors()
        .map(|a| a.join("shared/fixtures/mantaflow-plume"))
        .find(|p| p.join("fire_0001.vdb").is_file())
        .expect("../shared/fixtures/mantaflow-plume is missing: the Blender tests need it")
}

fn checker(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("integrations/blender/tests")
        .join(name)
}

/// The plume's units, set by hand (../shared/README.md), so the runs here do not depend on the
/// measurement.
const PLUME_UNITS: [&str; 6] = [
    "--velocity-unit",
    "voxels-per-time-unit",
    "--time-units-per-frame",
    "1.2",
    "--temperature-scale",
    "1.4",
];

/// Run a checker with the bpy python; its JSON (last stdout line).
fn check_json(py: &Path, script: &str, args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let o = Command::new(py)
        .arg(checker(script))
        .args(args)
        .output()
        .expect("start the bpy python");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{script} failed ({:?}):\n{out}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(out.lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{e}: {out}"))
}

fn run_plume(dir: &Path, output: &str, frames: &str) {
    let input = plume().join("fire_####.vdb");
    let mut args: Vec<std::ffi::OsString> = vec![
        "run".into(),
        "--input".into(),
        input.into(),
        "--frames".into(),
        frames.into(),
        "--output".into(),
        output.into(),
        "--with-cd".into(),
        "--seed".into(),
        "7".into(),
    ];
    args.extend(PLUME_UNITS.iter().map(|s| s.into()));
    let o = fireflakes(&args, dir);
    assert_eq!(code(&o), 0, "{}\n{}", stdout(&o), stderr(&o));
}

#[test]
fn blender_keeps_the_ply_id_and_animates_the_usda() {
    let py = blender_python();
    let dir = tempfile::tempdir().unwrap();
    run_plume(dir.path(), "ply/fl.$F4.ply", "3-4");
    run_plume(dir.path(), "anim/flakes.usda", "1-4");

    // PLY: a vertex-only mesh that keeps `flake_id` (Blender drops a property named `id`)
    let ply = dir.path().join("ply/fl.0004.ply");
    let ours = cache::read(&ply).unwrap();
    assert!(ours.len() > 100, "{} flakes", ours.len());
    let j = check_json(
        &py,
        "check_ply_import.py",
        &[ply.as_os_str(), "--values".as_ref(), "5".as_ref()],
    );
    assert_eq!(j["object_type"], "MESH");
    assert_eq!(j["vertices"], ours.len());
    let a = &j["attributes"];
    assert_eq!(a["flake_id"]["data_type"], "FLOAT", "{a}");
    assert_eq!(a["flake_id"]["domain"], "POINT");
    let ids: Vec<f64> = serde_json::from_value(a["flake_id"]["values"].clone()).unwrap();
    let want: Vec<f64> = ours.id[..5].iter().map(|&i| i as f64).collect();
    assert_eq!(ids, want);
    for k in ["vx", "vy", "vz", "age", "life", "temperature", "pscale"] {
        assert_eq!(a[k]["data_type"], "FLOAT", "{k}: {a}");
    }
    assert_eq!(a["Col"]["data_type"], "FLOAT_COLOR", "{a}");
    assert!(a.get("id").is_none(), "{a}");

    // the animated stage: a POINTCLOUD with a MeshSequenceCache, counts per frame as written,
    // velocity/temperature/age/id kept, rising along Blender's +Z
    let usd = dir.path().join("anim/flakes.usda");
    let (n2, n4) = (
        cache::usd::read_frame(&usd, Some(2.0)).unwrap().len(),
        cache::usd::read_frame(&usd, Some(4.0)).unwrap().len(),
    );
    assert_ne!(n2, n4);
    let j = check_json(
        &py,
        "check_usd_import.py",
        &[
            usd.as_os_str(),
            "--frames".as_ref(),
            "2,4".as_ref(),
            "--expect-animated".as_ref(),
            "--expect-attrs".as_ref(),
            "velocity,temperature,age,id".as_ref(),
            "--expect-rising".as_ref(),
        ],
    );
    let clouds: Vec<&serde_json::Value> = j["objects"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["type"] == "POINTCLOUD")
        .collect();
    assert_eq!(clouds.len(), 1, "{j}");
    let fr = &clouds[0]["frames"];
    assert_eq!(fr["2"]["count"], n2, "{fr}");
    assert_eq!(fr["4"]["count"], n4, "{fr}");
    let at = &fr["4"]["attributes"];
    assert_eq!(at["id"]["data_type"], "INT", "{at}");
    assert_eq!(at["velocity"]["data_type"], "FLOAT_VECTOR", "{at}");
    for k in ["temperature", "age"] {
        assert_eq!(at[k]["data_type"], "FLOAT", "{k}: {at}");
    }
}

#[test]
fn blender_addon_generates_an_animated_point_cloud() {
    let py = blender_python();
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(&py)
        .arg(checker("test_addon.py"))
        .arg("--binary")
        .arg(env!("CARGO_BIN_EXE_fireflakes"))
        .arg("--fixture")
        .arg(plume().join("fire_0001.vdb"))
        .arg("--out")
        .arg(dir.path())
        .args(["--frames", "1-4", "--extra-args"])
        .arg(PLUME_UNITS.join(" "))
        .output()
        .expect("start the bpy python");
    let out = String::from_utf8_lossy(&o.stdout);
    let last = out.lines().last().unwrap_or("");
    assert!(
        o.status.success() && last.ends_with(" passed, 0 failed"),
        "test_addon.py ({:?}):\n{out}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    // the checks that matter ran (not only the error paths)
    for needle in [
        "ok   operator returns FINISHED",
        "ok   one POINTCLOUD object imported",
        "ok   point count differs between frames",
        "ok   attribute velocity",
    ] {
        assert!(out.contains(needle), "{needle}:\n{out}");
    }
}
