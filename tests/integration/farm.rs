//! `fireflakes farm`: the generated jobs run by the real tools on the shared mantaflow plume.
//!
//! Open Job Description: PyPI `openjd-cli` checks the template (`openjd check --extensions ""`: no
//! extension needed) and runs it (`openjd run … --step Flakes --run-dependencies`), 16 frames in
//! 3 chunks, byte-identical to one run. OpenCue: no Cuebot here, so the spec is compared with
//! PyPI `opencue-pyoutline`'s own offline serializer plus Cuebot's post-DTD rules
//! (`scripts/farm/opencue_spec_check.py`), then executed layer by layer the way Cuebot/RQD would
//! (`scripts/farm/opencue_local_run.py`: token substitution, `/bin/sh`, LAYER_ON_LAYER order).
//!
//! Needs python3 (or `FIREFLAKES_PYTHON`) with `openjd-cli`, `opencue-pyoutline` and `packaging`
//! (.ci/install-deps installs them) and `../shared/fixtures/mantaflow-plume`. Without them the
//! tests fail, saying what is missing (never a quiet pass).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_fireflakes"))
}

fn python() -> String {
    std::env::var("FIREFLAKES_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The plume pattern; a missing prerequisite fails the test loudly (it is never skipped: CI
/// installs the tools, and a farm test that passes without them would prove nothing).
fn prerequisites(modules: &str) -> String {
    let plume = repo()
        .ancestors()
        .map(|a| a.join("shared/fixtures/mantaflow-plume"))
        .find(|p| p.join("fire_0016.vdb").is_file())
        .unwrap_or_else(|| panic!("farm test cannot run: no shared/fixtures/mantaflow-plume/fire_0016.vdb beside {} or an ancestor", repo().display()));
    let have_py = Command::new(python())
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have_py {
        panic!(
            "farm test cannot run: `{}` cannot import {modules} (.ci/install-deps installs them: pip install openjd-cli opencue-pyoutline packaging; or set FIREFLAKES_PYTHON)",
            python()
        );
    }
    plume.join("fire_####.vdb").to_string_lossy().into_owned()
}

/// The plume's units (README) and a fixed amount.
const PLUME: &[&str] = &[
    "--velocity-unit",
    "voxels-per-time-unit",
    "--time-units-per-frame",
    "1.2",
    "--temperature-scale",
    "1.4",
    "--domain-padding",
    "8",
];

fn ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: exit {:?}\nstdout: {}\nstderr: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn caches(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "bgeo"))
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    v.sort();
    v
}

/// One `fireflakes run` of frames 1-16 into `out`.
fn one_run(input: &str, out: &Path, births: &[&str]) {
    let o = Command::new(bin())
        .args(["run", "--input", input, "--output"])
        .arg(out.join("fl.$F4.bgeo"))
        .args(["--frames", "1-16"])
        .args(births)
        .args(PLUME)
        .output()
        .unwrap();
    ok(&o, "one run");
    assert_eq!(caches(out).len(), 16);
}

fn farm(kind: &str, extra: &[&str], run: &[&str], cwd: &Path) -> Output {
    Command::new(bin())
        .args(["farm", kind])
        .args(extra)
        .arg("--")
        .args(run)
        .current_dir(cwd)
        .output()
        .unwrap()
}

fn openjd(args: &[&str], cwd: &Path) -> Output {
    Command::new(python())
        .args(["-m", "openjd"])
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
}

#[test]
fn openjd_template_runs_in_three_chained_chunks_byte_identical_to_one_run() {
    let input = prerequisites("openjd.cli");
    let d = tempfile::tempdir().unwrap();
    one_run(&input, &d.path().join("one"), &["--amount", "0.05"]);
    // the run's own paths are only defaults for the descriptions: the farm passes its own
    let o = farm(
        "openjd",
        &["--chunk-size", "6", "--output", "job.yaml"],
        &[
            &[
                "run",
                "--input",
                "fire.$F4.vdb",
                "--output",
                "x/fl.$F4.bgeo",
            ][..],
            &["--checkpoint", "ck", "--frames", "1-16", "--amount", "0.05"],
            PLUME,
        ]
        .concat(),
        d.path(),
    );
    ok(&o, "farm openjd");
    let t = std::fs::read_to_string(d.path().join("job.yaml")).unwrap();
    assert!(t.contains("name: \"Flakes chunk 2/3\"") && t.contains("name: \"Flakes\""));
    ok(
        &openjd(&["check", "job.yaml", "--extensions", ""], d.path()),
        "openjd check",
    );
    // a folder with a space and a quote: the pattern's $F4 must reach fireflakes unexpanded
    let out = d.path().join("it's out");
    let ck = d.path().join("ck");
    let empty = d.path().join("empty ck");
    let params = |ckdir: &Path| {
        vec![
            "-p".to_string(),
            format!("Fireflakes={}", bin().display()),
            "-p".into(),
            format!("InputPattern={input}"),
            "-p".into(),
            format!("OutputPattern={}/fl.$F4.bgeo", out.display()),
            "-p".into(),
            format!("CheckpointDir={}", ckdir.display()),
        ]
    };
    // a chunk on a worker without the checkpoint fails instead of restarting
    let mut a: Vec<String> = vec!["run".into(), "job.yaml".into(), "--step".into()];
    a.push("Flakes chunk 2/3".into());
    a.extend(params(&empty));
    let o = openjd(&a.iter().map(String::as_str).collect::<Vec<_>>(), d.path());
    assert!(
        !o.status.success(),
        "chunk 2 without a checkpoint must fail"
    );
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(log.contains("no checkpoint for frame 7"), "{log}");
    assert!(!out.exists(), "nothing written by the refused chunk");
    // the whole chain
    let mut a: Vec<String> = ["run", "job.yaml", "--step", "Flakes", "--run-dependencies"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    a.extend(params(&ck));
    let o = openjd(&a.iter().map(String::as_str).collect::<Vec<_>>(), d.path());
    ok(&o, "openjd run --step Flakes --run-dependencies");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let order: Vec<usize> = [
        "Flakes chunk 1/3",
        "Flakes chunk 2/3",
        "resuming after frame 11",
    ]
    .iter()
    .map(|s| {
        log.find(s)
            .unwrap_or_else(|| panic!("{s} not in the log:\n{log}"))
    })
    .collect();
    assert!(order.windows(2).all(|w| w[0] < w[1]), "{order:?}\n{log}");
    assert_eq!(
        caches(&d.path().join("one")),
        caches(&out),
        "3 chunks on openjd == one run"
    );
    // Frames edited at submission: the same template over 1-9 (chunks of 3) gives the first nine
    // frames of the one run (the run is causal with a fixed --amount)
    let out9 = d.path().join("nine");
    let mut a: Vec<String> = ["run", "job.yaml", "--step", "Flakes", "--run-dependencies"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    a.extend(params(&d.path().join("ck9")));
    let i = a
        .iter()
        .position(|x| x.starts_with("OutputPattern="))
        .unwrap();
    a[i] = format!("OutputPattern={}/fl.$F4.bgeo", out9.display());
    a.extend(["-p".into(), "Frames=1-9".into()]);
    let o = openjd(&a.iter().map(String::as_str).collect::<Vec<_>>(), d.path());
    ok(&o, "openjd run -p Frames=1-9");
    let mut first9 = caches(&d.path().join("one"));
    first9.truncate(9);
    assert_eq!(first9, caches(&out9), "Frames=1-9 == the first nine frames");
}

#[test]
fn openjd_target_count_job_calibrates_once_and_equals_one_target_count_run() {
    let input = prerequisites("openjd.cli");
    let d = tempfile::tempdir().unwrap();
    let one = d.path().join("one");
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(one.join("fl.$F4.bgeo"))
        .args(["--frames", "1-16", "--target-count", "2000"])
        .args(PLUME)
        .output()
        .unwrap();
    ok(&o, "one --target-count run");
    let o = farm(
        "openjd",
        &["--chunks", "3", "--output", "job.yaml"],
        &[
            &[
                "run",
                "--input",
                "fire.$F4.vdb",
                "--output",
                "x/fl.$F4.bgeo",
            ][..],
            &[
                "--checkpoint",
                "ck",
                "--frames",
                "1-16",
                "--target-count",
                "2000",
            ],
            PLUME,
        ]
        .concat(),
        d.path(),
    );
    ok(&o, "farm openjd --target-count");
    ok(
        &openjd(&["check", "job.yaml", "--extensions", ""], d.path()),
        "openjd check (target count)",
    );
    let out = d.path().join("out");
    let o = openjd(
        &[
            "run",
            "job.yaml",
            "--step",
            "Flakes",
            "--run-dependencies",
            "-p",
            &format!("Fireflakes={}", bin().display()),
            "-p",
            &format!("InputPattern={input}"),
            "-p",
            &format!("OutputPattern={}/fl.$F4.bgeo", out.display()),
            "-p",
            &format!("CheckpointDir={}", d.path().join("ck").display()),
        ],
        d.path(),
    );
    ok(&o, "openjd run (target count)");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        log.matches("classified births over the frames").count(),
        1,
        "one calibration pass, in the Calibrate step:\n{log}"
    );
    assert!(!log.contains("--target-count 2000: --amount"), "{log}");
    let cal: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("ck/calibration.json")).unwrap())
            .unwrap();
    assert_eq!(cal["births"], 2000);
    assert_eq!(
        caches(&one),
        caches(&out),
        "Calibrate + 3 chunks == one --target-count run"
    );
}

#[test]
fn openjd_wedge_template_checks_and_runs_independent_chains() {
    let input = prerequisites("openjd.cli");
    let d = tempfile::tempdir().unwrap();
    let o = farm(
        "openjd",
        &[
            "--chunks",
            "2",
            "--wedge",
            "amount=0.05,0.1,0.2",
            "--output",
            "w.yaml",
        ],
        &[
            &[
                "run",
                "--input",
                "fire.$F4.vdb",
                "--output",
                "x/fl.$F4.bgeo",
            ][..],
            &["--checkpoint", "ck", "--frames", "1-4"],
            PLUME,
        ]
        .concat(),
        d.path(),
    );
    ok(&o, "farm openjd --wedge");
    ok(
        &openjd(&["check", "w.yaml", "--extensions", ""], d.path()),
        "openjd check (wedge)",
    );
    let out = d.path().join("wedges");
    let o = openjd(
        &[
            "run",
            "w.yaml",
            "--step",
            "Flakes",
            "--run-dependencies",
            "-p",
            &format!("Fireflakes={}", bin().display()),
            "-p",
            &format!("InputPattern={input}"),
            "-p",
            &format!("OutputDir={}", out.display()),
            "-p",
            &format!("CheckpointDir={}", d.path().join("ck").display()),
        ],
        d.path(),
    );
    ok(&o, "openjd run (wedge)");
    let mut births = Vec::new();
    for w in ["amount-0.05", "amount-0.1", "amount-0.2"] {
        let c = caches(&out.join(w));
        assert_eq!(c.len(), 4, "{w}");
        let f = fireflakes::cache::read(&out.join(w).join("fl.0004.bgeo")).unwrap();
        births.push(f.len());
    }
    assert!(
        births[0] < births[1] && births[1] < births[2],
        "more amount, more flakes: {births:?}"
    );
}

#[test]
fn opencue_spec_matches_pyoutline_and_runs_in_order_byte_identical_to_one_run() {
    let input = prerequisites("outline.cuerun, outline.modules.shell, packaging");
    let d = tempfile::tempdir().unwrap();
    // --target-count: a calibrate layer first, then the chunk layers read its amount
    one_run(&input, &d.path().join("one"), &["--target-count", "2000"]);
    let out = d.path().join("cue out");
    let o = farm(
        "opencue",
        &[
            "--chunk-size",
            "6",
            "--user",
            "ci",
            "--uid",
            "1000",
            "--executable",
            &bin().to_string_lossy(),
            "--output",
            "job.xml",
        ],
        &[
            &["run", "--input", &input, "--output"][..],
            &[&*format!("{}/fl.$F4.bgeo", out.display())],
            &["--checkpoint", &d.path().join("ck").to_string_lossy()],
            &["--frames", "1-16", "--target-count", "2000"],
            PLUME,
        ]
        .concat(),
        d.path(),
    );
    ok(&o, "farm opencue");
    let check = |spec: &str| {
        Command::new(python())
            .arg(repo().join("scripts/farm/opencue_spec_check.py"))
            .arg(spec)
            .env("HOME", d.path())
            .current_dir(d.path())
            .output()
            .unwrap()
    };
    ok(&check("job.xml"), "opencue_spec_check.py");
    // the check is not a rubber stamp: a layer without its service fails it
    let xml = std::fs::read_to_string(d.path().join("job.xml")).unwrap();
    let bad = xml.replacen("<services><service>shell</service></services>", "", 1);
    assert_ne!(bad, xml);
    std::fs::write(d.path().join("bad.xml"), bad).unwrap();
    let o = check("bad.xml");
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    // run it the way Cuebot/RQD would (each task's command through /bin/sh)
    let o = Command::new(python())
        .arg(repo().join("scripts/farm/opencue_local_run.py"))
        .arg("job.xml")
        .env("F4", "EXPANDED")
        .current_dir(d.path())
        .output()
        .unwrap();
    ok(&o, "opencue_local_run.py");
    let xml = std::fs::read_to_string(d.path().join("job.xml")).unwrap();
    assert!(xml.contains("<layers><layer name=\"calibrate\""), "{xml}");
    assert!(d.path().join("ck/calibration.json").is_file());
    assert_eq!(
        caches(&d.path().join("one")),
        caches(&out),
        "calibrate + 3 OpenCue layers == one --target-count run"
    );
}

#[test]
fn opencue_paths_are_written_absolute_and_root_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let run = [
        "run",
        "--input",
        "fire/f.$F4.vdb",
        "--output",
        "fl.$F4.bgeo",
        "--checkpoint",
        "ck",
        "--frames",
        "1-4",
    ];
    let o = farm(
        "opencue",
        &["--chunks", "2", "--user", "artist", "--uid", "1000"],
        &run,
        d.path(),
    );
    ok(&o, "farm opencue");
    let xml = String::from_utf8_lossy(&o.stdout);
    let root = std::fs::canonicalize(d.path()).unwrap();
    let abs = |p: &str| format!("{}/{p}", d.path().display());
    let abs2 = |p: &str| format!("{}/{p}", root.display());
    for p in ["fire/f.$F4.vdb", "fl.$F4.bgeo", "ck"] {
        assert!(
            xml.contains(&abs(p)) || xml.contains(&abs2(p)),
            "{p} not absolute in {xml}"
        );
    }
    let o = farm(
        "opencue",
        &["--chunks", "2", "--user", "root", "--uid", "1000"],
        &run,
        d.path(),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("root"));
}

#[test]
fn keyed_amount_reaches_every_chunk_and_the_chunks_equal_one_run() {
    let input = prerequisites("outline.cuerun, outline.modules.shell, packaging");
    let d = tempfile::tempdir().unwrap();
    // keys in absolute frames: nothing born on frames 1-3, a ramp, a hold after 12
    let keys = "1:0,3:0,8:0.2,12:0.05";
    one_run(&input, &d.path().join("one"), &["--amount", keys]);
    let out = d.path().join("cue");
    let run = |births: &[&str]| {
        farm(
            "opencue",
            &[
                "--chunk-size",
                "6",
                "--user",
                "ci",
                "--uid",
                "1000",
                "--executable",
                &bin().to_string_lossy(),
                "--output",
                "job.xml",
            ],
            &[
                &["run", "--input", &input, "--output"][..],
                &[&*format!("{}/fl.$F4.bgeo", out.display())],
                &["--checkpoint", &d.path().join("ck").to_string_lossy()],
                &["--frames", "1-16"],
                births,
                PLUME,
            ]
            .concat(),
            d.path(),
        )
    };
    ok(&run(&["--amount", keys]), "farm opencue --amount KEYS");
    let xml = std::fs::read_to_string(d.path().join("job.xml")).unwrap();
    assert_eq!(
        xml.matches(&format!("--amount {keys}")).count(),
        3,
        "every chunk layer passes the keys: {xml}"
    );
    let o = Command::new(python())
        .arg(repo().join("scripts/farm/opencue_local_run.py"))
        .arg("job.xml")
        .current_dir(d.path())
        .output()
        .unwrap();
    ok(&o, "opencue_local_run.py");
    let one = caches(&d.path().join("one"));
    assert_eq!(
        one,
        caches(&out),
        "3 OpenCue chunks with keys == one keyed run"
    );
    // the keys act: frames 1-3 hold no flake (amount 0), later frames do
    let counts: Vec<usize> = one.iter().map(|(_, b)| b.len()).collect();
    assert!(
        counts[..3].iter().all(|&n| n == counts[0]) && counts[15] > counts[0],
        "{counts:?}"
    );
    // keys with --target-count stay refused (the calibration file holds one amount in [0, 1])
    let o = run(&["--amount", keys, "--target-count", "500"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--amount") && e.contains("--target-count"),
        "{e}"
    );
}
