//! The `fireflakes` binary: parse, run, print the error chain. All logic lives in the library.

use clap::Parser;
use std::process::ExitCode;

mod cli;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("fireflakes: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
