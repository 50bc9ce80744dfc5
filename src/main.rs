//! The `fireflakes` binary: parse, run, print the error chain. All logic lives in the library.

use clap::Parser;
use std::process::ExitCode;

mod cli;

fn main() -> ExitCode {
    // One malloc arena for every thread (glibc): the per-thread arenas of the rayon workers kept
    // ≈ 19 MB of freed flake-sized buffers at 1.15M live flakes (peak RSS of a 96-frame `run`
    // 312 → 293 MB, wall unchanged; BENCHMARKS.md "Issue 14 wave 5"). Before any thread starts.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc's malloc.h: `int mallopt(int param, int value)`, M_ARENA_MAX = -8
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        // SAFETY: mallopt only changes the allocator's tuning; called before other threads exist.
        unsafe { mallopt(-8, 1) };
    }
    let args = cli::Cli::parse();
    let code = match cli::run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("fireflakes: error: {}", cli::describe(&e));
            if let Some(h) = cli::hint(&e) {
                eprintln!("fireflakes: hint: {h}");
            }
            ExitCode::from(2)
        }
    };
    // the isolated reader process is this one's child: end and reap it here rather than leave a
    // zombie for init to collect (it would count against a per-user process limit until then)
    fireflakes::vdb::stop_isolated_reader();
    code
}
