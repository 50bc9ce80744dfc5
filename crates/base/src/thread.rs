//! Named threads whose spawn failure is an error, not a panic.
//!
//! `std::thread::scope`'s `spawn` panics when the operating system refuses a thread (`EAGAIN`:
//! a per-user process limit, `ulimit -u`, which counts threads, on a farm node running many
//! jobs). Every thread the library starts goes through [`spawn_scoped`], so that refusal is an
//! [`Error::Io`] naming the thread, and the binary exits 2 with a hint instead of panicking.

use crate::error::{Error, Result, Subject};
use std::thread::{Scope, ScopedJoinHandle};

/// Start `f` on a thread called `name` (shown by `ps -L`, `top -H`, `perf --sort comm`) inside
/// the scope `s`; the operating system's refusal is [`Error::Io`] about "thread `name`".
pub fn spawn_scoped<'scope, 'env, T, F>(
    s: &'scope Scope<'scope, 'env>,
    name: &str,
    f: F,
) -> Result<ScopedJoinHandle<'scope, T>>
where
    F: FnOnce() -> T + Send + 'scope,
    T: Send + 'scope,
{
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn_scoped(s, f)
        .map_err(|error| Error::Io {
            subject: Subject::named(format!("thread {name}")),
            error,
        })
}

/// Whether `e` is the operating system refusing a thread or a process (what a per-user process
/// limit gives: `EAGAIN` about a subject named "thread …" or "process …"), for the binary's hint.
pub fn is_refused_thread(e: &Error) -> bool {
    match e {
        Error::Io {
            subject: Subject::Named(n),
            error,
        } => {
            (n.starts_with("thread ") || n.starts_with("process "))
                && error.kind() == std::io::ErrorKind::WouldBlock
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spawned_thread_runs_under_its_name_and_the_refusal_is_recognised() {
        let got = std::thread::scope(|s| {
            spawn_scoped(s, "ff-test", || {
                std::thread::current().name().map(str::to_string)
            })
            .unwrap()
            .join()
            .unwrap()
        });
        assert_eq!(got.as_deref(), Some("ff-test"));
        let refused = Error::Io {
            subject: Subject::named("thread ff-reader"),
            error: std::io::Error::from_raw_os_error(11),
        };
        assert!(is_refused_thread(&refused));
        assert_eq!(
            refused.to_string(),
            "thread ff-reader: Resource temporarily unavailable (os error 11)"
        );
        let other = Error::Io {
            subject: Subject::named("thread ff-reader"),
            error: std::io::Error::from_raw_os_error(2),
        };
        assert!(!is_refused_thread(&other));
    }
}
