//! Progress reporting: an indicatif bar on a terminal, `PROGRESS n/N` lines for farm managers.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;

/// How long work reports progress (`--progress`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Default)]
pub enum ProgressMode {
    /// A bar when stderr is a terminal, nothing otherwise.
    #[default]
    Auto,
    /// Always a bar (on stderr).
    Bar,
    /// `PROGRESS n/N <what>` lines on stderr, one per step, for farm managers.
    Plain,
    /// Nothing.
    None,
}

/// A progress reporter over `total` steps.
pub struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    total: u64,
    done: u64,
    what: String,
}

impl Progress {
    pub fn new(mode: ProgressMode, total: u64, what: &str) -> Self {
        let want_bar = match mode {
            ProgressMode::Auto => std::io::stderr().is_terminal(),
            ProgressMode::Bar => true,
            _ => false,
        };
        let bar = want_bar.then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            b.set_style(
                ProgressStyle::with_template(
                    "{msg:>10} [{elapsed_precise}] {wide_bar} {pos}/{len} ({eta} left)",
                )
                .expect("static template"),
            );
            b.set_message(what.to_string());
            b
        });
        Progress {
            bar,
            plain: mode == ProgressMode::Plain,
            total,
            done: 0,
            what: what.to_string(),
        }
    }

    /// One step done; `detail` goes after the count (e.g. the frame number).
    pub fn inc(&mut self, detail: &str) {
        self.done += 1;
        if let Some(b) = &self.bar {
            b.inc(1);
        }
        if self.plain {
            eprintln!(
                "PROGRESS {}/{} {} {}",
                self.done, self.total, self.what, detail
            );
        }
    }

    pub fn finish(self) {
        if let Some(b) = self.bar {
            b.finish_and_clear();
        }
    }
}
