//! Integration tests running the `fireflakes` binary.

use crate::common;

use common::{code, fireflakes, fixture, stderr, stdout};
use fireflakes::vdb;
use fireflakes::Error;

fn manta_pattern() -> String {
    fixture("valid/mantaflow/fire_####.vdb")
        .to_string_lossy()
        .into_owned()
}

#[test]
fn inspect_mantaflow_sequence_table() {
    let dir = tempfile::tempdir().unwrap();
    let o = fireflakes(["inspect", &manta_pattern()], dir.path());
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    for want in [
        "fire_0001.vdb  (frame 1, 103286 bytes)",
        "fire_0016.vdb  (frame 16,",
        "roles: density=density temperature=heat vel=vel (staggered) flame=flame fuel=fuel",
        "3 frame(s) on disk (1,8,16), inspected 3 (1,8,16)",
        "gaps: 2-7,9-15",
    ] {
        assert!(out.contains(want), "missing {want:?} in\n{out}");
    }
    // the density row of frame 8: values from vdb_print -l / pyopenvdb
    let row = out
        .lines()
        .skip_while(|l| !l.contains("fire_0008.vdb"))
        .find(|l| l.trim_start().starts_with("density"))
        .unwrap();
    let cells: Vec<&str> = row.split_whitespace().collect();
    assert_eq!(
        cells,
        [
            "density",
            "float",
            "fog",
            "volume",
            "0.010417",
            "13051",
            "[16,11,15]..[47,33,49]",
            "no",
            "1.0005e-6",
            "1.11339"
        ]
    );
    let vel = out
        .lines()
        .skip_while(|l| !l.contains("fire_0008.vdb"))
        .find(|l| l.trim_start().starts_with("vel"))
        .unwrap();
    assert!(
        vel.contains("vec3s") && vel.contains("staggered") && vel.contains("yes"),
        "{vel}"
    );
}

#[test]
fn inspect_json_frames_and_missing_policies() {
    let dir = tempfile::tempdir().unwrap();
    let pat = manta_pattern();
    let o = fireflakes(["inspect", &pat, "--json", "--read"], dir.path());
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["frames_on_disk"], serde_json::json!([1, 8, 16]));
    assert_eq!(v["gaps"], serde_json::json!([[2, 7], [9, 15]]));
    let f8 = &v["files"][1];
    assert_eq!(f8["frame"], 8);
    let vel = f8["grids"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["name"] == "vel")
        .unwrap();
    assert_eq!(vel["class"], "staggered");
    assert_eq!(vel["saved_as_half"], true);
    assert_eq!(vel["value_type"], "vec3s");
    assert_eq!(vel["stats"]["min"].as_array().unwrap().len(), 3);
    let d = &f8["grids"][0];
    assert_eq!(d["name"], "density");
    assert_eq!(d["active_voxels"], 13051);
    assert!((d["stats"]["max"][0].as_f64().unwrap() - 1.11339).abs() < 1e-5);
    assert_eq!(
        f8["fire_frame"]["bbox"],
        serde_json::json!({"min": [12, 7, 12], "max": [49, 35, 51]})
    );

    // a requested frame that is not on disk
    let o = fireflakes(["inspect", &pat, "--frames", "1-2"], dir.path());
    assert_eq!(code(&o), 2);
    let e = stderr(&o);
    assert!(
        e.contains("frame 2") && e.contains("fire_0002.vdb") && e.contains("--missing"),
        "{e}"
    );
    let o = fireflakes(
        ["inspect", &pat, "--frames", "1-2", "--missing", "skip"],
        dir.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(stdout(&o).contains("inspected 1 (1)"));
    let o = fireflakes(
        ["inspect", &pat, "--frames", "0-2", "--missing", "hold"],
        dir.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("(frame 0 held from frame 1)") && out.contains("(frame 2 held from frame 1)"),
        "{out}"
    );
    let o = fireflakes(["inspect", &pat, "--frames", "3-1"], dir.path());
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--frames"), "{}", stderr(&o));

    // the voxel budget is enforced with --read
    let one = fixture("valid/mantaflow/fire_0008.vdb");
    let o = fireflakes(
        [
            "inspect",
            one.to_str().unwrap(),
            "--read",
            "--max-voxels",
            "1000",
        ],
        dir.path(),
    );
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--max-voxels"), "{}", stderr(&o));
    // name overrides reach read_frame
    let o = fireflakes(
        [
            "inspect",
            one.to_str().unwrap(),
            "--read",
            "--temperature-grid",
            "flame",
        ],
        dir.path(),
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(stdout(&o).contains("temperature=flame"));
}

#[test]
fn inspect_missing_file_and_empty_pattern() {
    let dir = tempfile::tempdir().unwrap();
    let o = fireflakes(["inspect", "nope.vdb"], dir.path());
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("nope.vdb"), "{}", stderr(&o));
    let o = fireflakes(["inspect", "none_####.vdb"], dir.path());
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("no file matches"), "{}", stderr(&o));
}

/// Every file in fixtures/invalid (made by fixtures/make_invalid.py) fails through the library
/// reader and through `fireflakes inspect` (exit 2, not a signal). `semantic_*` files are valid
/// VDBs without fire grids: inspect lists them (exit 0), read_frame says MissingGrid.
#[test]
fn invalid_corpus_errors_never_crash() {
    let dir = tempfile::tempdir().unwrap();
    let mut files: Vec<_> = std::fs::read_dir(fixture("invalid"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "vdb"))
        .collect();
    files.sort();
    assert!(files.len() >= 30, "only {} bad files", files.len());
    for p in &files {
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let semantic = name.starts_with("semantic_");
        let r = vdb::read_frame(p, &vdb::ReadOptions::default());
        match r {
            Ok(_) => panic!("{name}: read_frame accepted a bad file"),
            Err(e) => {
                let msg = e.to_string();
                assert!(
                    msg.contains(&name),
                    "{name}: error does not name the file: {msg}"
                );
                if semantic {
                    assert!(matches!(e, Error::MissingGrid { .. }), "{name}: {msg}");
                } else {
                    assert!(
                        matches!(e, Error::Invalid { .. } | Error::NotSupported { .. }),
                        "{name}: {msg}"
                    );
                }
            }
        }
        let o = fireflakes(["inspect", p.to_str().unwrap()], dir.path());
        let c = code(&o);
        if semantic {
            assert_eq!(c, 0, "{name}: {}", stderr(&o));
        } else {
            assert_eq!(c, 2, "{name}: {}", stdout(&o));
            let e = stderr(&o);
            assert!(
                e.starts_with("fireflakes: error: ") && e.contains(&name),
                "{name}: {e}"
            );
        }
    }
}

/// `--trust-input` skips only the forked-child validation: valid files read the same, and files
/// that fail the header check still fail cleanly.
#[test]
fn trust_input_reads_the_same_and_still_rejects_bad_headers() {
    let dir = tempfile::tempdir().unwrap();
    let f8 = fixture("valid/mantaflow/fire_0008.vdb");
    let f8 = f8.to_string_lossy();
    let a = fireflakes(["inspect", &*f8, "--read", "--json"], dir.path());
    let b = fireflakes(
        ["--trust-input", "inspect", &*f8, "--read", "--json"],
        dir.path(),
    );
    assert_eq!(code(&a), 0, "{}", stderr(&a));
    assert_eq!(code(&b), 0, "{}", stderr(&b));
    assert_eq!(stdout(&a), stdout(&b));
    for bad in ["empty.vdb", "truncated_small_000008.vdb", "text.vdb"] {
        let p = fixture(&format!("invalid/{bad}"));
        let o = fireflakes(
            ["--trust-input", "inspect", &*p.to_string_lossy(), "--read"],
            dir.path(),
        );
        assert_eq!(code(&o), 2, "{bad}: {}", stderr(&o));
        assert!(stderr(&o).contains(bad), "{bad}: {}", stderr(&o));
    }
}
