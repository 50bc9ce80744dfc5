//! The fuzzing harness's bounded CI run (crates/fuzz, docs/reliability.md): seeds made by the
//! binary under test, every seed through every command of its kind (baselines), then
//! `FIREFLAKES_FUZZ_PER_KIND` (default [`PER_KIND`]) mutants of each of the 13 input kinds, each in a
//! child capped at 2 GiB of address space and 20 s of wall time. The run passes only if every
//! baseline is a sane exit 0 and no mutant crashed (a signal), panicked, stalled past 20 s, ran
//! over the memory cap, exited 0 with an insane result, or exited with any other code. The
//! table is printed and kept in `$CARGO_TARGET_TMPDIR/fuzz-ci-report.txt`.

use fireflakes_fuzz::campaign::{self, Options};
use fireflakes_fuzz::kinds::Kind;
use fireflakes_fuzz::report;
use fireflakes_fuzz::runner::Limits;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Mutants per kind in CI (docs/reliability.md has the timing this was chosen by).
const PER_KIND: usize = 20;
/// The run seed of the CI table.
const SEED: u64 = 1;
/// Address-space cap per child.
const MEM_CAP: u64 = 2 << 30;
/// Wall time per child before it counts as a stall.
const STALL_S: u64 = 20;

#[test]
fn bounded_fuzz_run_finds_no_crash_stall_or_overuse() {
    let per_kind = match std::env::var("FIREFLAKES_FUZZ_PER_KIND") {
        Ok(v) => v
            .parse()
            .expect("FIREFLAKES_FUZZ_PER_KIND must be a whole number"),
        Err(_) => PER_KIND,
    };
    if per_kind == 0 {
        crate::common::loud("FIREFLAKES_FUZZ_PER_KIND=0: the CI fuzz run was SKIPPED on request");
        return;
    }
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let shared = repo
        .ancestors()
        .map(|a| a.join("shared"))
        .find(|s| s.join("tools/ply_dump.py").exists());
    if shared.is_none() {
        crate::common::loud(
            "note: no ../shared/tools (ply_dump.py, geo_dump.py): accepted PLY/.geo/.bgeo \
             mutants are NOT cross-checked by the independent decoders in this run",
        );
    }
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-ci");
    let o = Options {
        binary: PathBuf::from(env!("CARGO_BIN_EXE_fireflakes")),
        out: out.clone(),
        seed: SEED,
        per_kind,
        kinds: Kind::ALL.to_vec(),
        limits: Limits {
            mem_cap: MEM_CAP,
            timeout: Duration::from_secs(STALL_S),
        },
        workers: 2,
        repo: Some(repo),
        shared,
        minimize: 0,
        quiet: true,
    };
    let r = campaign::run(&o).expect("the harness itself failed");
    let txt = report::text(&r);
    let _ = std::fs::write(
        Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-ci-report.txt"),
        &txt,
    );
    println!("{txt}");
    eprintln!("{}", report::table(&r));
    let failing: Vec<String> = r
        .records
        .iter()
        .filter(|rec| rec.outcome.class.is_failure())
        .map(|rec| {
            format!(
                "{} {}: {}",
                rec.id,
                rec.outcome.class.name(),
                rec.outcome.detail
            )
        })
        .chain(
            r.baselines
                .iter()
                // the ±2^31-edge files' refusal by the axis limit is their right outcome
                .filter(|b| !b.baseline_ok())
                .map(|b| {
                    format!(
                        "baseline {} is {}: {}",
                        b.id,
                        b.outcome.class.name(),
                        b.outcome.detail
                    )
                }),
        )
        .collect();
    assert!(
        failing.is_empty(),
        "the fuzz run found failures (reproducers in {}):\n{}\n\n{txt}",
        out.join("failures").display(),
        failing.join("\n")
    );
    assert_eq!(r.rows.len(), Kind::ALL.len(), "every kind ran: {txt}");
}
