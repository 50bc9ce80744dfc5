//! `fireflakes run --method neural` end to end: caches per frame, thread-count independence,
//! chunked/resumed runs byte for byte, SIGKILL recovery, input errors (exit 2).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_fireflakes"))
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A small fireball sequence (16×32×32, `frames` frames) in `dir`.
fn scene(dir: &Path, frames: usize) -> String {
    let pat = dir.join("fire.$F4.vdb").to_string_lossy().into_owned();
    let o = Command::new(bin())
        .args(["scene", "fireball", "--res", "16x32x32", "--frames"])
        .arg(frames.to_string())
        .args(["--out", &pat])
        .output()
        .unwrap();
    ok(&o);
    pat
}

fn run(input: &str, out: &Path, extra: &[&str]) -> Output {
    run_as(input, out, "0.1", "4", extra)
}

fn run_as(input: &str, out: &Path, amount: &str, seed: &str, extra: &[&str]) -> Output {
    Command::new(bin())
        .args(["run", "--input", input, "--output"])
        .arg(out.join("fl.$F4.ply"))
        .args(["--amount", amount, "--seed", seed])
        .args(extra)
        .output()
        .unwrap()
}

fn caches(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "ply"))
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

#[test]
fn neural_run_writes_every_frame_and_is_thread_independent() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 10);
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    let stats = d.path().join("s.json");
    let o = Command::new(bin())
        .args(["--threads", "1"])
        .args(["run", "--input", &input, "--output"])
        .arg(a.join("fl.$F4.ply"))
        .args(["--amount", "0.1", "--seed", "4", "--stats"])
        .arg(&stats)
        .output()
        .unwrap();
    ok(&o);
    let o = Command::new(bin())
        .args(["--threads", "2"])
        .args(["run", "--input", &input, "--output"])
        .arg(b.join("fl.$F4.ply"))
        .args(["--amount", "0.1", "--seed", "4"])
        .output()
        .unwrap();
    ok(&o);
    let (ca, cb) = (caches(&a), caches(&b));
    assert_eq!(ca.len(), 10);
    assert_eq!(ca, cb, "--threads 1 and 2 differ");
    // every cache holds the alive count of its frame, and the flakes move
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    assert_eq!(doc["method"], "neural");
    let frames = doc["frames"].as_array().unwrap();
    let mut total = 0;
    for (k, f) in frames.iter().enumerate() {
        let fl = fireflakes::cache::read(&a.join(format!("fl.{:04}.ply", k + 1))).unwrap();
        assert_eq!(fl.len() as u64, f["alive"].as_u64().unwrap());
        total += f["born"].as_u64().unwrap();
    }
    assert!(total > 50, "{total}");
    assert!(doc["input"][9]["max_temperature"].as_f64().unwrap() > 0.3);
    // a different seed gives different flakes
    let c = d.path().join("c");
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(c.join("fl.$F4.ply"))
        .args(["--amount", "0.1", "--seed", "5"])
        .output()
        .unwrap();
    ok(&o);
    assert_ne!(caches(&c), ca);
}

/// A `.vdb` output is built on the compute thread and handed to the writer as its grid (no copy
/// of the flakes kept for it), with `--checkpoint` too (the checkpoint written on the compute
/// thread, committed by the writer after the cache): the same bytes for 1 and 2 threads and for
/// a run in two chunks resumed from that checkpoint, plain and with the ember attributes; the
/// stats name the way (`pipeline.writer_input`); a `.bgeo` output gets the snapshot. (The
/// snapshot path's bytes for `.vdb`: the session unit test
/// `a_prepared_vdb_write_and_staged_checkpoint_are_the_snapshots_bytes`.)
#[test]
fn a_vdb_run_writes_the_same_bytes_from_its_prepared_grid_chunked_or_not() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 6);
    let writer_input = |stats: &Path| -> String {
        let doc: serde_json::Value =
            serde_json::from_slice(&std::fs::read(stats).unwrap()).unwrap();
        doc["pipeline"]["writer_input"]
            .as_str()
            .unwrap()
            .to_string()
    };
    let vdbs = |dir: &Path| -> Vec<(String, Vec<u8>)> {
        let mut v: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "vdb"))
            .map(|p| {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                (name, std::fs::read(&p).unwrap())
            })
            .collect();
        v.sort();
        v
    };
    for ember in [
        &[][..],
        &["--tumble", "on", "--ash", "keep", "--with-cd"][..],
    ] {
        let mut outputs = Vec::new();
        for (k, (threads, chunked)) in [("1", false), ("2", false), ("2", true)]
            .into_iter()
            .enumerate()
        {
            let out = d.path().join(format!("o{}-{k}", ember.len()));
            let stats = out.join("s.json");
            // chunked: frames 1-3 with a checkpoint, then 4-6 resumed from it
            let parts: &[(&str, bool)] = if chunked {
                &[("1-3", false), ("1-6", true)]
            } else {
                &[("1-6", false)]
            };
            for &(frames, resume) in parts {
                let mut c = Command::new(bin());
                c.args(["--threads", threads, "run", "--input", &input, "--output"])
                    .arg(out.join("fl.$F4.vdb"))
                    .args([
                        "--frames", frames, "--amount", "0.3", "--seed", "4", "--stats",
                    ])
                    .arg(&stats)
                    .args(ember);
                if chunked {
                    c.arg("--checkpoint").arg(out.join("ck"));
                }
                if resume {
                    c.arg("--resume");
                }
                ok(&c.output().unwrap());
                assert_eq!(
                    writer_input(&stats),
                    "prepared",
                    "threads {threads}, {ember:?}"
                );
            }
            let files = vdbs(&out);
            assert_eq!(files.len(), 6);
            outputs.push(files);
        }
        assert_eq!(
            outputs[0], outputs[1],
            "--threads 1 and 2 differ ({ember:?})"
        );
        assert_eq!(
            outputs[1], outputs[2],
            "the chunked run (its checkpoint staged, then resumed) differs ({ember:?})"
        );
        // the last frame holds flakes, with their attributes
        let last = d
            .path()
            .join(format!("o{}-0", ember.len()))
            .join("fl.0006.vdb");
        let fl = fireflakes::vdb::read_points(&last).unwrap();
        assert!(fl.len() > 20, "{}", fl.len());
        let names: Vec<String> = fireflakes::vdb::point_attributes(&last)
            .unwrap()
            .into_iter()
            .map(|a| a.0)
            .collect();
        for a in ["P", "v", "id", "age", "temperature"] {
            assert!(names.iter().any(|n| n == a), "{a} missing: {names:?}");
        }
        assert_eq!(
            names.iter().any(|n| n == "Cd"),
            !ember.is_empty(),
            "{names:?}"
        );
    }
    // a .bgeo output gets the snapshot
    let stats = d.path().join("b.json");
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(d.path().join("b/fl.$F4.bgeo"))
        .args(["--amount", "0.3", "--seed", "4", "--stats"])
        .arg(&stats)
        .output()
        .unwrap();
    ok(&o);
    assert_eq!(writer_input(&stats), "snapshot");
}

#[test]
fn chunked_resumed_run_equals_one_run_byte_for_byte_and_target_count_is_exact() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 12);
    let one = d.path().join("one");
    ok(&run(&input, &one, &["--frames", "1-12"]));
    let ch = d.path().join("chunked");
    let ck = d.path().join("ck");
    let ckf = ck.to_string_lossy().into_owned();
    ok(&run(
        &input,
        &ch,
        &["--frames", "1-5", "--checkpoint", &ckf],
    ));
    ok(&run(
        &input,
        &ch,
        &["--frames", "6-12", "--checkpoint", &ckf, "--resume"],
    ));
    assert_eq!(caches(&one).len(), 12);
    assert_eq!(caches(&one), caches(&ch));
    // resuming with other parameters is refused
    let o = run(
        &input,
        &ch,
        &[
            "--frames",
            "6-12",
            "--checkpoint",
            &ckf,
            "--resume",
            "--max-age",
            "1",
        ],
    );
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--max-age: the checkpoint in") && e.contains("params.spawn.max_age"),
        "{e}"
    );
    // --target-count: calibrate prints TH, and a run with it gives exactly N births
    let o = Command::new(bin())
        .args([
            "calibrate",
            "--input",
            &input,
            "--target-count",
            "321",
            "--json",
        ])
        .output()
        .unwrap();
    ok(&o);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["births"], 321);
    let stats = d.path().join("t.json");
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(d.path().join("t/fl.$F4.ply"))
        .args(["--target-count", "321", "--stats"])
        .arg(&stats)
        .output()
        .unwrap();
    ok(&o);
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    assert_eq!(doc["summary"]["total_born"], 321);
    assert_eq!(
        doc["run"]["amount"].as_f64().unwrap() as f32,
        j["amount"].as_f64().unwrap() as f32
    );
    // calibrate --output FILE, then run --amount-from FILE == the --target-count run
    let cal = d.path().join("cal/calibration.json");
    let o = Command::new(bin())
        .args([
            "calibrate",
            "--input",
            &input,
            "--target-count",
            "321",
            "--output",
        ])
        .arg(&cal)
        .output()
        .unwrap();
    ok(&o);
    let f: serde_json::Value = serde_json::from_slice(&std::fs::read(&cal).unwrap()).unwrap();
    assert_eq!(f["schema"], "fireflakes.calibration/1");
    assert_eq!(
        f["amount_bits"].as_u64().unwrap() as u32,
        (j["amount"].as_f64().unwrap() as f32).to_bits()
    );
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(d.path().join("af/fl.$F4.ply"))
        .arg("--amount-from")
        .arg(&cal)
        .output()
        .unwrap();
    ok(&o);
    assert_eq!(caches(&d.path().join("t")), caches(&d.path().join("af")));
    // not a calibration file, or amount_bits that disagree with amount: exit 2, named
    let bad = d.path().join("bad.json");
    for text in [
        "{\"schema\": \"fireflakes.stats/1\", \"amount\": 0.1}".to_string(),
        "{\"schema\": \"fireflakes.calibration/1\", \"amount\": 1.5}".to_string(),
        format!(
            "{{\"schema\": \"fireflakes.calibration/1\", \"amount\": 0.2, \"amount_bits\": {}}}",
            0.1f32.to_bits()
        ),
    ] {
        std::fs::write(&bad, &text).unwrap();
        let o = Command::new(bin())
            .args(["run", "--input", &input, "--output"])
            .arg(d.path().join("bad/fl.$F4.ply"))
            .arg("--amount-from")
            .arg(&bad)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{text}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains("--amount-from") && e.contains("bad.json"),
            "{text}: {e}"
        );
    }
}

fn err(o: &Output) -> String {
    assert_eq!(
        o.status.code(),
        Some(2),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn resume_refuses_to_guess_and_chunks_equal_one_run() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 12);
    let one = d.path().join("one");
    ok(&run(&input, &one, &["--frames", "1-12"]));
    let ck = d.path().join("ck");
    let ckf = ck.to_string_lossy().into_owned();
    let out = d.path().join("chunks");
    let chunk_as = |input: &str, amount: &str, seed: &str, k: &str, extra: &[&str]| {
        let mut a = vec!["--frames", "1-12", "--checkpoint", &ckf, "--chunk", k];
        a.extend_from_slice(extra);
        run_as(input, &out, amount, seed, &a)
    };
    let chunk = |k: &str, extra: &[&str]| chunk_as(&input, "0.1", "4", k, extra);
    // a later chunk on a machine without the checkpoint fails instead of restarting
    let e = err(&chunk("2/3", &["--resume"]));
    assert!(e.contains("no checkpoint for frame 5 in"), "{e}");
    assert!(e.contains("after frame 4"), "{e}");
    assert!(std::fs::read_dir(&out).is_err(), "nothing written");
    let e = err(&chunk("2/3", &[]));
    assert!(e.contains("--chunk") && e.contains("needs --resume"), "{e}");
    ok(&chunk("1/3", &[]));
    // chunk 3 right after chunk 1: frames 5..=8 were never run
    let e = err(&chunk("3/3", &["--resume"]));
    assert!(e.contains("frame(s) 5..=8 were never run"), "{e}");
    // a checkpoint from another seed, amount, grid list, model or input names the setting
    let e = err(&chunk_as(&input, "0.1", "5", "2/3", &["--resume"]));
    assert!(
        e.contains("--seed: the checkpoint in") && e.contains("= 4, this run has 5"),
        "{e}"
    );
    let e = err(&chunk_as(&input, "0.2", "4", "2/3", &["--resume"]));
    assert!(e.contains("--amount:"), "{e}");
    let e = err(&chunk("2/3", &["--resume", "--density-grid", "smoke"]));
    assert!(e.contains("--density-grid:"), "{e}");
    // the kernel path is part of the key (auto resolves to amx or f32, never scalar)
    let e = err(&chunk("2/3", &["--resume", "--kernel", "scalar"]));
    assert!(e.contains("--kernel:") && e.contains("\"scalar\""), "{e}");
    let model = d.path().join("m.safetensors");
    let mut m = fireflakes::nn::Model::embedded_default();
    m.meta.training_scenes.push("a copy".into());
    m.save(&model).unwrap();
    let e = err(&chunk(
        "2/3",
        &["--resume", "--model", &model.to_string_lossy()],
    ));
    assert!(
        e.contains("--model:"),
        "the file's bytes, not its path: {e}"
    );
    // other files (the same scene written again) are refused; the same files under another
    // path (a copy keeping the modification times, as a farm's path mapping sees them) resume
    let other = d.path().join("other");
    std::fs::create_dir(&other).unwrap();
    let other_input = scene(&other, 12);
    let e = err(&chunk_as(&other_input, "0.1", "4", "2/3", &["--resume"]));
    assert!(
        e.contains("fire.0001.vdb") && e.contains("is not the file the checkpoint"),
        "{e}"
    );
    let mapped = d.path().join("mapped");
    std::fs::create_dir(&mapped).unwrap();
    for k in 1..=12 {
        let name = format!("fire.{k:04}.vdb");
        let src = d.path().join(&name);
        std::fs::copy(&src, mapped.join(&name)).unwrap();
        let t = std::fs::metadata(&src).unwrap().modified().unwrap();
        std::fs::File::options()
            .write(true)
            .open(mapped.join(&name))
            .unwrap()
            .set_modified(t)
            .unwrap();
    }
    let mapped_input = mapped.join("fire.$F4.vdb").to_string_lossy().into_owned();
    ok(&chunk_as(&mapped_input, "0.1", "4", "2/3", &["--resume"]));
    ok(&chunk("3/3", &["--resume"]));
    assert_eq!(caches(&one), caches(&out), "three chunks == one run");
    // re-running an earlier chunk after a later one: the checkpoint is past it
    let e = err(&chunk("2/3", &["--resume"]));
    assert!(e.contains("past this run's last frame 8"), "{e}");
    // a retry of the last chunk continues after the last frame written (nothing left)
    ok(&chunk("3/3", &["--resume"]));
    // a model replaced at the same path is another model
    let ck2 = d.path().join("ck2");
    let ck2f = ck2.to_string_lossy().into_owned();
    let mf = model.to_string_lossy().into_owned();
    let with_model = |k: &str, extra: &[&str]| {
        let mut a = vec![
            "--frames",
            "1-12",
            "--checkpoint",
            &ck2f,
            "--chunk",
            k,
            "--model",
            &mf,
        ];
        a.extend_from_slice(extra);
        run(&input, &d.path().join("m"), &a)
    };
    ok(&with_model("1/2", &[]));
    m.meta.training_scenes.push("replaced".into());
    m.save(&model).unwrap();
    let e = err(&with_model("2/2", &["--resume"]));
    assert!(e.contains("--model: the checkpoint in"), "{e}");
    // --resume-or-start starts on an empty folder, and only there
    let ck3 = d.path().join("ck3").to_string_lossy().into_owned();
    ok(&run(
        &input,
        &d.path().join("r"),
        &["--frames", "1-4", "--checkpoint", &ck3, "--resume-or-start"],
    ));
    let e = err(&run_as(
        &input,
        &d.path().join("r"),
        "0.1",
        "9",
        &["--frames", "1-4", "--checkpoint", &ck3, "--resume-or-start"],
    ));
    assert!(e.contains("--seed:"), "{e}");
}

#[test]
fn a_resume_across_frames_not_on_disk_continues_and_across_frames_on_disk_is_refused() {
    // a sparse sequence on disk (frames 1, 4, 9 of a 12-frame scene), chunked by hand as
    // `--frames 1,4` and `--frames 9 --resume`: no input frame lies between the checkpoint (4)
    // and the next run (9), so it continues, byte for byte the one run of `--frames 1,4,9`
    let d = tempfile::tempdir().unwrap();
    let full = scene(d.path(), 12);
    // the scene's frames `ks` copied into the folder `name`, as an input pattern
    let copy = |name: &str, ks: &mut dyn Iterator<Item = i32>| {
        let dir = d.path().join(name);
        std::fs::create_dir(&dir).unwrap();
        for k in ks {
            let f = format!("fire.{k:04}.vdb");
            std::fs::copy(d.path().join(&f), dir.join(&f)).unwrap();
        }
        dir.join("fire.$F4.vdb").to_string_lossy().into_owned()
    };
    let sparse = copy("sparse", &mut [1, 4, 9].into_iter());
    let one = d.path().join("one");
    ok(&run(&sparse, &one, &["--frames", "1,4,9"]));
    let ck = d.path().join("ck").to_string_lossy().into_owned();
    let out = d.path().join("chunks");
    ok(&run(
        &sparse,
        &out,
        &["--frames", "1,4", "--checkpoint", &ck],
    ));
    ok(&run(
        &sparse,
        &out,
        &["--frames", "9", "--checkpoint", &ck, "--resume"],
    ));
    assert_eq!(
        caches(&one),
        caches(&out),
        "two hand-made chunks == one run"
    );
    // the same chunks over the whole sequence skip frames 5..=8, which are on disk: refused,
    // naming them (the step of the first chunk, 3, would have asked for frame 7 only)
    let ck2 = d.path().join("ck2").to_string_lossy().into_owned();
    let out2 = d.path().join("full");
    ok(&run(
        &full,
        &out2,
        &["--frames", "1,4", "--checkpoint", &ck2],
    ));
    let e = err(&run(
        &full,
        &out2,
        &["--frames", "9", "--checkpoint", &ck2, "--resume"],
    ));
    assert!(e.contains("frame(s) 5..=8 were never run"), "{e}");
    // a dense run continuing past frames absent on disk (deleted, or not written yet) is refused
    // by its step: only a run that was already sparse is continued across what the disk lacks
    let holed = copy("holed", &mut (1..=12).filter(|k| !(6..=7).contains(k)));
    let ck3 = d.path().join("ck3").to_string_lossy().into_owned();
    let out3 = d.path().join("holed-out");
    ok(&run(
        &holed,
        &out3,
        &["--frames", "1-5", "--checkpoint", &ck3],
    ));
    let e = err(&run(
        &holed,
        &out3,
        &["--frames", "8-12", "--checkpoint", &ck3, "--resume"],
    ));
    assert!(e.contains("frame(s) 6..=7 were never run"), "{e}");
    // a stepped list continues by its step although the frames between are on disk
    ok(&run(
        &full,
        &out2,
        &["--frames", "7", "--checkpoint", &ck2, "--resume"],
    ));
}

#[test]
fn a_killed_run_resumes_without_losing_or_duplicating_a_frame() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 12);
    // enough work per frame that the run is still going when we kill it
    let heavy = ["--amount", "1", "--substeps", "500", "--max-age", "inf"];
    let reference = d.path().join("ref");
    let ck = d.path().join("ck");
    let ckf = ck.to_string_lossy().into_owned();
    let killed = d.path().join("killed");
    let mut child = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(killed.join("fl.$F4.ply"))
        .args(["--seed", "4", "--checkpoint", &ckf])
        .args(heavy)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    let at = loop {
        if let Ok(Some(c)) = fireflakes::checkpoint::Checkpoint::load(&ck) {
            if c.frame >= 3 {
                break c.frame;
            }
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run finished before it could be killed"
        );
        assert!(t.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(5));
    };
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(at < 12, "killed at {at}");
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(killed.join("fl.$F4.ply"))
        .args(["--seed", "4", "--checkpoint", &ckf, "--resume"])
        .args(heavy)
        .output()
        .unwrap();
    ok(&o);
    let o = Command::new(bin())
        .args(["run", "--input", &input, "--output"])
        .arg(reference.join("fl.$F4.ply"))
        .args(["--seed", "4"])
        .args(heavy)
        .output()
        .unwrap();
    ok(&o);
    let (a, b) = (caches(&reference), caches(&killed));
    assert_eq!(a.len(), 12);
    assert_eq!(a, b);
    // no temporary files left next to the caches
    assert_eq!(std::fs::read_dir(&killed).unwrap().count(), 12);
}

#[test]
fn missing_frame_missing_grid_and_nan_are_errors_with_exit_2() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 4);
    std::fs::remove_file(d.path().join("fire.0003.vdb")).unwrap();
    let o = run(&input, &d.path().join("o"), &["--frames", "1-4"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("fire.0003.vdb") && e.contains("frame 3"), "{e}");
    // without --frames, a gap between the frames on disk is a missing frame too (the run would
    // otherwise step once from frame 2 to frame 4): an error, or held / skipped when asked
    let o = run(&input, &d.path().join("gap"), &[]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("frame 3: ") && e.contains("fire.0003.vdb does not exist"),
        "{e}"
    );
    assert!(e.contains("hint: --missing hold|skip"), "{e}");
    assert!(!d.path().join("gap").exists() || caches(&d.path().join("gap")).is_empty());
    let names = |dir: &str| -> Vec<String> {
        caches(&d.path().join(dir))
            .into_iter()
            .map(|(n, _)| n)
            .collect()
    };
    ok(&run(&input, &d.path().join("hold"), &["--missing", "hold"]));
    assert_eq!(
        names("hold"),
        ["fl.0001.ply", "fl.0002.ply", "fl.0003.ply", "fl.0004.ply"]
    );
    ok(&run(&input, &d.path().join("skip"), &["--missing", "skip"]));
    assert_eq!(names("skip"), ["fl.0001.ply", "fl.0002.ply", "fl.0004.ply"]);

    let fx =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/invalid/semantic_no_velocity.vdb");
    let o = run(&fx.to_string_lossy(), &d.path().join("o"), &[]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("semantic_no_velocity.vdb") && e.contains("vel"),
        "{e}"
    );

    // a frame with NaN temperature voxels
    let src = d.path().join("fire.0002.vdb");
    let mut f = fireflakes::vdb::read_frame(&src, &Default::default()).unwrap();
    let n = f.len() / 2;
    f.temperature[n] = f32::NAN;
    f.temperature[n + 1] = f32::INFINITY;
    let bad = d.path().join("nan.vdb");
    fireflakes::vdb::write_fire_frame(&bad, &f, &Default::default()).unwrap();
    // and a NaN velocity (the temperature is reported: the grids are checked density,
    // temperature, vel.x, vel.y, vel.z)
    f.vel[1][n + 7] = f32::NAN;
    let bad = d.path().join("nan.vdb");
    fireflakes::vdb::write_fire_frame(&bad, &f, &Default::default()).unwrap();
    let o = run(&bad.to_string_lossy(), &d.path().join("n"), &[]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    // the count and the first voxel (global index) of the grid as the file holds it
    let f = fireflakes::vdb::read_frame(&bad, &Default::default()).unwrap();
    let count = f.temperature.iter().filter(|v| !v.is_finite()).count();
    assert!(count >= 1 && f.vel[1].iter().any(|v| v.is_nan()));
    let at = f.temperature.iter().position(|v| !v.is_finite()).unwrap();
    let ijk = f.dims.ijk(at);
    let first: [i32; 3] = [0, 1, 2].map(|a| f.bbox.min[a] + ijk[a] as i32);
    assert!(
        e.contains("nan.vdb")
            && e.contains(&format!("grid temperature: {count} non-finite"))
            && e.contains(&format!("first at index {first:?}")),
        "{e}"
    );
    // zeroed: the input statistics are the maxima of the zeroed grids
    let st = d.path().join("n.json");
    let o = run(
        &bad.to_string_lossy(),
        &d.path().join("n"),
        &["--nan", "zero", "--stats", &st.to_string_lossy()],
    );
    ok(&o);
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&st).unwrap()).unwrap();
    let finite_max = |g: &[f32]| {
        g.iter()
            .filter(|v| v.is_finite())
            .fold(0f32, |a, &b| a.max(b))
    };
    let input = &doc["input"][0];
    assert_eq!(
        input["max_temperature"].as_f64().unwrap() as f32,
        finite_max(&f.temperature)
    );
    assert_eq!(
        input["max_density"].as_f64().unwrap() as f32,
        finite_max(&f.density)
    );
    assert!(input["max_speed_voxels_per_frame"].as_f64().unwrap() > 0.0);
}

/// A run at another frame step than the model was trained at (its fps, time scale and, per
/// substep, substeps) moves the flakes plausibly but wrong: a warning on stderr and in `--stats`,
/// exit 2 with `--strict` before anything is written; none at the model's own step or for physics.
#[test]
fn a_run_at_another_step_than_the_models_warns_and_strict_refuses() {
    let d = tempfile::tempdir().unwrap();
    let input = scene(d.path(), 2);
    let stats = |dir: &str| -> serde_json::Value {
        let p = d.path().join(format!("{dir}.json"));
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let go = |dir: &str, extra: &[&str]| {
        let st = d.path().join(format!("{dir}.json")).display().to_string();
        let mut a = vec!["--stats", st.as_str()];
        a.extend_from_slice(extra);
        run(&input, &d.path().join(dir), &a)
    };
    let o = go("same", &[]);
    ok(&o);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("warning:"));
    assert_eq!(stats("same")["warnings"], serde_json::json!([]));
    let o = go("thirty", &["--fps", "30"]);
    ok(&o);
    let e = String::from_utf8_lossy(&o.stderr);
    let want = "warning: the embedded default model was trained with frames of 1/24 s";
    assert!(
        e.contains(want)
            && e.contains("this run steps frames of 1/30 s")
            && e.contains("0.800× the training frame step")
            && e.contains("fps / time scale = 24 and --substeps 4"),
        "{e}"
    );
    let w = stats("thirty")["warnings"].clone();
    assert!(w[0].as_str().unwrap().contains("0.800×"), "{w}");
    // physics has no model to mismatch
    let o = go("phys", &["--fps", "30", "--method", "physics"]);
    ok(&o);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("warning:"));
    // strict: exit 2 naming the model, nothing written
    let o = go("strict", &["--substeps", "8", "--strict"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("the embedded default model: invalid: the run's step contradicts the model's (strict): it was trained")
            && e.contains("8 substeps per frame instead of 4"),
        "{e}"
    );
    assert!(!d.path().join("strict").exists() || caches(&d.path().join("strict")).is_empty());
}

#[test]
fn bench_prints_both_methods_and_writes_csv() {
    let d = tempfile::tempdir().unwrap();
    let csv = d.path().join("b.csv");
    let o = Command::new(bin())
        .args([
            "bench",
            "--res",
            "16x32x32",
            "--frames",
            "4",
            "--no-scaling",
            "--csv",
        ])
        .arg(&csv)
        .output()
        .unwrap();
    ok(&o);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("neural/physics compute time ratio"), "{out}");
    assert!(out.contains("GFLOP/s"), "{out}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<&str> = text.lines().collect();
    assert!(rows[0].starts_with("section,method,res"));
    // physics and neural rows with the same born count come from the calibrated amount
    assert!(rows
        .iter()
        .any(|r| r.starts_with("run,physics,16x32x32,4,")));
    assert!(rows.iter().any(|r| r.starts_with("run,neural,16x32x32,4,")));
    let peak: f64 = rows
        .iter()
        .find(|r| r.starts_with("kernels,fma_peak"))
        .unwrap()
        .split(',')
        .nth(5)
        .unwrap()
        .parse()
        .unwrap();
    assert!(peak > 1.0, "{peak}");
}
