//! Run the fireflakes binary on one mutant in a child process with hard limits:
//! - `setrlimit(RLIMIT_AS)` to the memory cap (the address space, as exrs' allocation test does: an
//!   allocation past it fails instead of the machine swapping), `RLIMIT_CORE` 0 (no core files);
//! - its own process group (`setpgid(0, 0)`), killed as a whole (`killpg(SIGKILL)`) when the wall
//!   timeout passes, and after every run (grandchildren such as OpenVDB's validating fork go too);
//! - stdin from /dev/null (never waits for input), stdout/stderr to files in the work dir, capped
//!   when read back; `RUST_BACKTRACE=0`; `TMPDIR` inside the work dir.
//!
//! The child is reaped with `wait4`, which also gives its peak resident set.

use std::fs::File;
use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Address-space cap in bytes.
    pub mem_cap: u64,
    pub timeout: Duration,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Status {
    Exited(i32),
    Signaled(i32),
    /// Killed by the harness at the wall timeout.
    TimedOut,
}

#[derive(Clone, Debug)]
pub struct RunResult {
    pub status: Status,
    pub stdout: Vec<u8>,
    pub stderr: Vec<u8>,
    pub wall: Duration,
    /// Peak resident set of the child (bytes).
    pub max_rss: u64,
}

/// Bytes kept of each output stream.
pub const OUTPUT_CAP: u64 = 4 << 20;

fn read_capped(p: &Path) -> Vec<u8> {
    let mut v = Vec::new();
    if let Ok(f) = File::open(p) {
        let _ = f.take(OUTPUT_CAP).read_to_end(&mut v);
    }
    v
}

/// Run `binary args` in `cwd` under `limits`. `Err` only when the harness itself fails (the
/// binary cannot be started, the work dir is unusable).
pub fn run(
    binary: &Path,
    args: &[String],
    cwd: &Path,
    limits: Limits,
) -> std::io::Result<RunResult> {
    let out_p = cwd.join(".stdout");
    let err_p = cwd.join(".stderr");
    let out = File::create(&out_p)?;
    let err = File::create(&err_p)?;
    let tmp = cwd.join(".tmp");
    std::fs::create_dir_all(&tmp)?;
    let mut cmd = Command::new(binary);
    cmd.args(args)
        .current_dir(cwd)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .env("RUST_BACKTRACE", "0")
        .env("TMPDIR", &tmp);
    let cap = limits.mem_cap;
    // SAFETY: only async-signal-safe libc calls between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::setpgid(0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            let as_lim = libc::rlimit {
                rlim_cur: cap as libc::rlim_t,
                rlim_max: cap as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &as_lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            let core = libc::rlimit {
                rlim_cur: 0,
                rlim_max: 0,
            };
            libc::setrlimit(libc::RLIMIT_CORE, &core);
            Ok(())
        });
    }
    let start = Instant::now();
    let child = cmd.spawn()?;
    let pid = child.id() as libc::pid_t;
    // `child` is never waited through std (wait4 below reaps it); dropping it does not kill it.
    drop(child);
    let mut timed_out = false;
    let mut status: libc::c_int = 0;
    // SAFETY: plain-old-data out-parameter.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let mut nap = Duration::from_millis(2);
    loop {
        // SAFETY: pid is our own child; status/ru are valid out-pointers.
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut ru) };
        if r == pid {
            break;
        }
        if r < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e);
        }
        if !timed_out && start.elapsed() >= limits.timeout {
            timed_out = true;
            // SAFETY: signalling our own process group.
            unsafe { libc::killpg(pid, libc::SIGKILL) };
            // then block until it is gone
            loop {
                // SAFETY: as above.
                let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
                if r == pid
                    || (r < 0
                        && std::io::Error::last_os_error().kind()
                            != std::io::ErrorKind::Interrupted)
                {
                    break;
                }
            }
            break;
        }
        std::thread::sleep(nap);
        nap = (nap * 2).min(Duration::from_millis(25));
    }
    let wall = start.elapsed();
    // anything left in the group (a validating fork whose parent died) goes too
    // SAFETY: signalling our own (former) process group; ESRCH when it is empty.
    unsafe { libc::killpg(pid, libc::SIGKILL) };
    let st = if timed_out {
        Status::TimedOut
    } else if libc::WIFSIGNALED(status) {
        Status::Signaled(libc::WTERMSIG(status))
    } else {
        Status::Exited(libc::WEXITSTATUS(status))
    };
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(RunResult {
        status: st,
        stdout: read_capped(&out_p),
        stderr: read_capped(&err_p),
        wall,
        max_rss: ru.ru_maxrss.max(0) as u64 * 1024,
    })
}

/// A signal's name.
pub fn signal_name(sig: i32) -> String {
    match sig {
        libc::SIGABRT => "SIGABRT".into(),
        libc::SIGSEGV => "SIGSEGV".into(),
        libc::SIGBUS => "SIGBUS".into(),
        libc::SIGILL => "SIGILL".into(),
        libc::SIGFPE => "SIGFPE".into(),
        libc::SIGKILL => "SIGKILL".into(),
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGTRAP => "SIGTRAP".into(),
        libc::SIGPIPE => "SIGPIPE".into(),
        n => format!("signal {n}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(script: &str, limits: Limits) -> RunResult {
        let dir = std::env::temp_dir().join(format!(
            "ffuzz-runner-{}-{}",
            std::process::id(),
            crate::rng::hash_str(script)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let r = run(
            Path::new("/bin/sh"),
            &["-c".to_string(), script.to_string()],
            &dir,
            limits,
        )
        .unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        r
    }

    const L: Limits = Limits {
        mem_cap: 1 << 30,
        timeout: Duration::from_secs(5),
    };

    #[test]
    fn exit_codes_signals_and_output() {
        let r = sh("echo out; echo err >&2; exit 3", L);
        assert_eq!(r.status, Status::Exited(3));
        assert_eq!(r.stdout, b"out\n");
        assert_eq!(r.stderr, b"err\n");
        let r = sh("kill -SEGV $$", L);
        assert_eq!(r.status, Status::Signaled(libc::SIGSEGV));
        // stdin is /dev/null: `read` gets EOF at once instead of waiting
        let r = sh("read x || exit 9; echo got", L);
        assert_eq!(r.status, Status::Exited(9));
        assert!(r.stdout.is_empty());
    }

    #[test]
    fn the_timeout_kills_the_whole_group() {
        let lim = Limits {
            timeout: Duration::from_millis(300),
            ..L
        };
        let t = Instant::now();
        // a grandchild that would outlive its parent
        let r = sh("sleep 30 & sleep 30", lim);
        assert_eq!(r.status, Status::TimedOut);
        assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    }

    #[test]
    fn the_address_space_cap_applies() {
        // a child that needs a 64 MiB stack-free allocation of 512 MiB: fails under a 256 MiB cap
        let lim = Limits {
            mem_cap: 256 << 20,
            ..L
        };
        let r = sh("python3 -c 'b = bytearray(512 << 20)' 2>&1 || exit 7", lim);
        assert_eq!(
            r.status,
            Status::Exited(7),
            "{}",
            String::from_utf8_lossy(&r.stdout)
        );
        let r = sh(
            "python3 -c 'b = bytearray(16 << 20); print(len(b))'",
            Limits {
                mem_cap: 1 << 30,
                ..L
            },
        );
        assert_eq!(
            r.status,
            Status::Exited(0),
            "{}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
}
