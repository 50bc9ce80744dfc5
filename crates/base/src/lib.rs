//! The foundation every fireflakes crate stands on: the error type, counter-based random numbers,
//! atomic file writes, the dense fire frame, the flake state, small maths, fast content hashes and
//! a capped little-endian byte reader. No I/O format and no CLI lives here.

pub mod atomic;
pub mod bytes;
pub mod choice;
pub mod error;
pub mod field;
pub mod flakes;
pub mod hash;
pub mod image;
pub mod limits;
pub mod math;
pub mod meta;
pub mod rng;
pub mod thread;

pub use error::{Error, Result};

/// Say `msg` where the person running `cargo test` sees it: on the process's own stderr, as
/// `*** msg ***` on a line of its own (libtest captures `eprintln!` of a passing test, so a note
/// written that way passes quietly).
#[doc(hidden)]
pub fn loud(msg: &str) {
    use std::io::Write;
    // one write: lines of other tests' output do not land inside it
    let line = format!("\n*** {msg} ***\n");
    let _ = std::io::stderr().lock().write_all(line.as_bytes());
}

/// Tell whoever runs the tests that `test` did not check what it is for here (`why`: the CPU
/// lacks the path, a tool is absent), [`loud`]ly. Every test that returns early for the
/// machine's sake calls this; CI lists these lines after the tests (`.ci/run`).
#[doc(hidden)]
pub fn skipped(test: &str, why: &str) {
    loud(&format!("SKIPPED {test}: {why}"));
}
