//! Shared helpers for integration tests that run the `fireflakes` binary. Use with `mod common;`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Run `fireflakes ARGS` with `cwd` as the working directory (typically a tempdir).
pub fn fireflakes<I, S>(args: I, cwd: &Path) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(env!("CARGO_BIN_EXE_fireflakes"))
        .args(args)
        .current_dir(cwd)
        .env("NO_COLOR", "1")
        .output()
        .expect("failed to start the fireflakes binary")
}

/// Say `msg` where the person running `cargo test` sees it: straight to the process's stderr, past
/// libtest's capture (an `eprintln!` of a passing test is swallowed). For a check that did not run
/// (a tool or file missing) — such a test must never pass quietly.
pub fn loud(msg: &str) {
    fireflakes::base::loud(msg);
}

/// A path under the repository's fixtures/.
pub fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Exit code, panicking (with stderr) if the process was killed by a signal.
pub fn code(o: &Output) -> i32 {
    match o.status.code() {
        Some(c) => c,
        None => panic!(
            "fireflakes was killed by a signal: {:?}\nstderr: {}",
            o.status,
            stderr(o)
        ),
    }
}
