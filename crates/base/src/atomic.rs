//! Atomic file writes: write to a temporary file next to the target, then rename over it.
//!
//! A reader (or a render farm picking up frames as they appear) never sees a half-written cache:
//! the bytes go to `.NAME.tmp-HOST-PID-N` in the target's directory; every write is checked (a
//! full disk is an error, not a short file), the file's length is compared with the bytes
//! written, the data is fsynced, and only then is the file renamed onto the target and the
//! directory fsynced (so the rename itself survives a power cut). A failed write removes its
//! temporary file and leaves the target as it was.
//!
//! A killed run cannot remove its temporary files; the next write into the same directory does
//! ([`remove_stale_temps`]): a temporary file of this host whose process is no longer alive is
//! deleted. Files of live processes, of other hosts (a shared farm folder) and anything not named
//! like a temporary file are never touched.
//!
//! [`refuse_overwrite`] keeps an output from replacing one of the run's inputs (same device and
//! inode: the same path, a hard link, or a symlink to it).

use crate::error::{Error, Result};
use std::collections::HashSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// This host's name as it appears in temporary file names (characters other than ASCII letters,
/// digits, `.` and `_` become `_`, so the name parses back unambiguously).
pub fn host_tag() -> &'static str {
    static HOST: OnceLock<String> = OnceLock::new();
    HOST.get_or_init(|| {
        let mut buf = [0u8; 256];
        // SAFETY: gethostname writes at most `buf.len()` bytes into `buf`.
        let r = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
        let raw = if r == 0 {
            let n = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
            String::from_utf8_lossy(&buf[..n]).into_owned()
        } else {
            String::new()
        };
        let t: String = raw
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '.' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        if t.is_empty() {
            "localhost".into()
        } else {
            t
        }
    })
}

/// A unique temporary path in the same directory as `target` (same filesystem, so rename is
/// atomic): `.NAME.tmp-HOST-PID-N`.
pub fn temp_path_for(target: &Path) -> PathBuf {
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = target
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let tmp = format!(".{name}.tmp-{}-{}-{n}", host_tag(), std::process::id());
    match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.join(tmp),
        _ => PathBuf::from(tmp),
    }
}

/// The (host, pid) of a temporary file name made by [`temp_path_for`], if it is one.
pub fn parse_temp_name(name: &str) -> Option<(&str, u32)> {
    let rest = name.strip_prefix('.')?;
    let at = rest.rfind(".tmp-")?;
    if at == 0 {
        return None;
    }
    let tail = &rest[at + 5..];
    let mut parts = tail.rsplitn(3, '-');
    let n = parts.next()?;
    let pid = parts.next()?;
    let host = parts.next()?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(n) || !digits(pid) || host.is_empty() {
        return None;
    }
    Some((host, pid.parse().ok()?))
}

/// Whether process `pid` exists on this host (`kill(pid, 0)`: EPERM means it exists but belongs
/// to someone else).
pub fn process_alive(pid: u32) -> bool {
    let Ok(p) = libc::pid_t::try_from(pid) else {
        return true;
    };
    if p <= 0 {
        return true;
    }
    // SAFETY: signal 0 only checks for the process; nothing is sent.
    let r = unsafe { libc::kill(p, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// Remove the temporary files that dead runs of this host left in `dir` (see the module docs);
/// returns the paths removed. Errors reading the directory are ignored (a later write reports
/// what matters).
pub fn remove_stale_temps(dir: &Path) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return removed;
    };
    let me = std::process::id();
    for e in rd.flatten() {
        let name = e.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some((host, pid)) = parse_temp_name(name) else {
            continue;
        };
        if host != host_tag() || pid == me || process_alive(pid) {
            continue;
        }
        if e.file_type().map(|t| t.is_file()).unwrap_or(false) {
            let p = e.path();
            if std::fs::remove_file(&p).is_ok() {
                removed.push(p);
            }
        }
    }
    removed
}

/// [`remove_stale_temps`] once per directory per process (the first write into it).
fn clean_once(dir: &Path) {
    static SEEN: Mutex<Option<HashSet<PathBuf>>> = Mutex::new(None);
    let key = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let first = {
        let mut g = SEEN.lock().unwrap_or_else(|p| p.into_inner());
        g.get_or_insert_with(HashSet::new).insert(key)
    };
    if first {
        remove_stale_temps(dir);
    }
}

fn dir_of(target: &Path) -> &Path {
    match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// fsync a directory, so a rename inside it is durable.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

/// Move a finished (fsynced) temporary file onto `target` and fsync the directory, or remove
/// the temporary file on error.
pub fn commit(tmp: &Path, target: &Path) -> Result<()> {
    std::fs::rename(tmp, target).map_err(|e| {
        let _ = std::fs::remove_file(tmp);
        Error::io(target, e)
    })?;
    sync_dir(dir_of(target)).map_err(|e| Error::io(dir_of(target), e))
}

/// Counts what passes through, so the file's final length can be checked against it.
struct Counting<W> {
    inner: W,
    n: u64,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let k = self.inner.write(b)?;
        self.n += k as u64;
        Ok(k)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// The buffer of [`write_with`]'s writer.
pub const WRITE_BUFFER: usize = 128 << 10;

/// The skeleton of every atomic write: `target`'s directory made, stale temporary files of dead
/// processes there removed (once), a new temporary file beside `target` opened for reading and
/// writing, `fill` run on it (it must leave it complete and fsynced: [`finish_file`]), then the
/// rename onto `target`; on any error the temporary file is removed and `target` is left as it
/// was.
fn through_temp<F>(target: &Path, fill: F) -> Result<()>
where
    F: FnOnce(File) -> Result<()>,
{
    let (tmp, file) = open_temp(target)?;
    match fill(file) {
        Ok(()) => commit(&tmp, target),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// `target`'s directory made, stale temporary files of dead processes there removed (once), and
/// a new temporary file beside `target` opened for reading and writing: its name and the file.
fn open_temp(target: &Path) -> Result<(PathBuf, File)> {
    let dir = dir_of(target);
    if !dir.is_dir() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    clean_once(dir);
    let tmp = temp_path_for(target);
    let file = File::options()
        .read(true)
        .write(true)
        .create_new(true)
        .open(&tmp)
        .map_err(|e| Error::io(&tmp, e))?;
    Ok((tmp, file))
}

/// Write `target` atomically through a buffered writer. On any error (including a full disk,
/// found by the write, the flush, the fsync or the length check) the temporary file is removed
/// and `target` is left as it was.
pub fn write_with<F>(target: &Path, f: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    stage_with(target, f)?.commit()
}

/// A file written under its temporary name and not yet moved onto its target
/// ([`stage_with`]). [`Staged::commit`] fsyncs it, checks its length and renames it onto the
/// target; dropped without a commit (or a failed one), the temporary file is removed and the
/// target stays as it was. A run writes its checkpoint this way on one thread and commits it on
/// another, once the frame's cache is written (a checkpoint never names a frame whose cache is
/// not there).
#[derive(Debug)]
pub struct Staged {
    target: PathBuf,
    /// Empty once committed (or removed).
    tmp: PathBuf,
    file: Option<File>,
}

/// [`write_with`] up to the commit: the bytes `f` writes are in the temporary file beside
/// `target` (written and checked, not yet fsynced).
pub fn stage_with<F>(target: &Path, f: F) -> Result<Staged>
where
    F: FnOnce(&mut BufWriter<File>) -> Result<()>,
{
    let (tmp, file) = open_temp(target)?;
    // from here on an error drops `staged`, which removes the temporary file
    let mut staged = Staged {
        target: target.to_path_buf(),
        tmp,
        file: None,
    };
    // 128 KiB: a cache writer's column chunks (192 KiB and more) pass straight to the file from
    // where they are (a write at least the buffer's size is not copied into it); the small
    // writes between them are gathered
    let mut w = BufWriter::with_capacity(WRITE_BUFFER, file);
    f(&mut w)?;
    let file = w
        .into_inner()
        .map_err(|e| Error::io(target, e.into_error()))?;
    staged.file = Some(file);
    Ok(staged)
}

impl Staged {
    /// The file this will become.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// fsync, length check, rename onto the target, fsync of the directory (as [`write_with`]
    /// ends); on an error the temporary file is removed.
    pub fn commit(mut self) -> Result<()> {
        let file = self
            .file
            .take()
            .expect("a staged file has its file until the commit");
        finish_file(&self.target, file, None)?;
        let tmp = std::mem::take(&mut self.tmp);
        commit(&tmp, &self.target)
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Write `target` atomically through the temporary file itself: `f` writes it from offset 0
/// however it likes (positioned writes, another library on its descriptor) and returns the
/// file's length, which is checked after the fsync. On any error the temporary file is
/// removed and `target` is left as it was.
pub fn write_file_with<F>(target: &Path, f: F) -> Result<()>
where
    F: FnOnce(&File) -> Result<u64>,
{
    through_temp(target, |file| {
        let len = f(&file)?;
        finish_file(target, file, Some(len))
    })
}

/// fsync `file` and check its length (`expect`, or its own position when `None`).
fn finish_file(target: &Path, mut file: File, expect: Option<u64>) -> Result<()> {
    use std::io::Seek;
    file.flush().map_err(|e| Error::io(target, e))?;
    file.sync_all().map_err(|e| Error::io(target, e))?;
    let len = file.metadata().map_err(|e| Error::io(target, e))?.len();
    let want = match expect {
        Some(n) => n,
        None => file.stream_position().map_err(|e| Error::io(target, e))?,
    };
    if len != want {
        return Err(Error::io(
            target,
            std::io::Error::other(format!(
                "wrote {want} bytes but the file has {len} (the disk is full or failing)"
            )),
        ));
    }
    Ok(())
}

/// Write byte pieces atomically (one file, the pieces in order; no copy into one buffer).
pub fn write_pieces(target: &Path, pieces: &[&[u8]]) -> Result<()> {
    let total: u64 = pieces.iter().map(|p| p.len() as u64).sum();
    through_temp(target, |file| {
        let mut w = Counting { inner: file, n: 0 };
        for p in pieces {
            w.write_all(p).map_err(|e| Error::io(target, e))?;
        }
        let n = w.n;
        finish_file(target, w.inner, Some(total)).and_then(|()| {
            if n == total {
                Ok(())
            } else {
                Err(Error::io(
                    target,
                    std::io::Error::other(format!("wrote {n} of {total} bytes")),
                ))
            }
        })
    })
}

/// Write a whole byte buffer atomically.
pub fn write_bytes(target: &Path, bytes: &[u8]) -> Result<()> {
    write_pieces(target, &[bytes])
}

/// A file's identity (device, inode), if it exists.
pub fn file_id(p: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(p).ok().map(|m| (m.dev(), m.ino()))
}

/// The identities of a run's inputs, to check outputs against.
#[derive(Clone, Debug, Default)]
pub struct Inputs {
    ids: std::collections::HashMap<(u64, u64), PathBuf>,
}

impl Inputs {
    pub fn new() -> Inputs {
        Inputs::default()
    }
    /// Remember `p` (nothing when it does not exist).
    pub fn add(&mut self, p: &Path) {
        if let Some(id) = file_id(p) {
            self.ids.entry(id).or_insert_with(|| p.to_path_buf());
        }
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    /// The input that `output` would overwrite, if any (same device and inode).
    pub fn overwritten_by(&self, output: &Path) -> Option<&Path> {
        file_id(output).and_then(|id| self.ids.get(&id).map(|p| p.as_path()))
    }
}

/// Refuse to write `output` (the value of field `field`) over one of `inputs`: an error naming
/// the field, both paths and what would be lost.
pub fn refuse_overwrite(inputs: &Inputs, field: &str, output: &Path) -> Result<()> {
    match inputs.overwritten_by(output) {
        Some(i) if i == output => Err(Error::param(
            field,
            format!(
                "{} is an input of this run; writing it would destroy the input",
                output.display()
            ),
        )),
        Some(i) => Err(Error::param(
            field,
            format!(
                "{} is the same file as the input {}; writing it would destroy the input",
                output.display(),
                i.display()
            ),
        )),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_nothing_and_keeps_the_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        write_bytes(&p, b"old").unwrap();
        let r = write_with(&p, |w| {
            w.write_all(b"partial").unwrap();
            Err(Error::invalid(&p, "simulated failure"))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "temp file left behind");
        write_bytes(&dir.path().join("sub/dir/b.bin"), b"x").unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("sub/dir/b.bin")).unwrap(),
            b"x"
        );
        write_pieces(&p, &[b"ne", b"", b"w"]).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
    }

    /// A staged file is written beside its target and is not the target until committed:
    /// dropped uncommitted it goes and the old file stays; committed it replaces it; a failed
    /// fill leaves nothing.
    #[test]
    fn a_staged_file_becomes_the_target_only_when_committed() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck.bin");
        write_bytes(&p, b"frame 3").unwrap();
        let listing = || -> Vec<String> {
            let mut v: Vec<String> = std::fs::read_dir(dir.path())
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        let st = stage_with(&p, |w| {
            w.write_all(b"frame 4").map_err(|e| Error::io(&p, e))
        })
        .unwrap();
        assert_eq!(st.target(), p);
        assert_eq!(std::fs::read(&p).unwrap(), b"frame 3");
        let names = listing();
        assert_eq!(names.len(), 2, "{names:?}");
        assert!(
            names.iter().any(|n| parse_temp_name(n).is_some()),
            "{names:?}"
        );
        drop(st);
        assert_eq!(listing(), ["ck.bin"]);
        assert_eq!(std::fs::read(&p).unwrap(), b"frame 3");
        let st = stage_with(&p, |w| {
            w.write_all(b"frame 5").map_err(|e| Error::io(&p, e))
        })
        .unwrap();
        st.commit().unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"frame 5");
        assert_eq!(listing(), ["ck.bin"]);
        let r = stage_with(&p, |w| {
            w.write_all(b"half").unwrap();
            Err(Error::io(
                &p,
                std::io::Error::from_raw_os_error(libc::ENOSPC),
            ))
        });
        assert!(r
            .unwrap_err()
            .to_string()
            .contains("No space left on device"));
        assert_eq!(listing(), ["ck.bin"]);
        assert_eq!(std::fs::read(&p).unwrap(), b"frame 5");
    }

    #[test]
    fn a_full_disk_is_an_error_and_leaves_the_target_alone() {
        // a writer that fails like a full disk after some bytes (ENOSPC from write(2))
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.bin");
        write_bytes(&p, b"before").unwrap();
        let r = write_with(&p, |w| {
            w.write_all(&[1u8; 100]).map_err(|e| Error::io(&p, e))?;
            Err(Error::io(
                &p,
                std::io::Error::from_raw_os_error(libc::ENOSPC),
            ))
        });
        let e = r.unwrap_err().to_string();
        assert!(e.contains("No space left on device"), "{e}");
        assert_eq!(std::fs::read(&p).unwrap(), b"before");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn temp_names_parse_back_and_stale_ones_are_removed() {
        let t = temp_path_for(Path::new("d/fl.0001.bgeo"));
        let name = t.file_name().unwrap().to_str().unwrap();
        assert_eq!(
            parse_temp_name(name),
            Some((host_tag(), std::process::id()))
        );
        assert_eq!(t.parent(), Some(Path::new("d")));
        for not in [
            "fl.0001.bgeo",
            ".fl.tmp-",
            ".fl.tmp-host-12-x",
            ".fl.tmp-12-3",
            "..tmp-h-1-2",
            ".x.tmp--1-2",
        ] {
            assert_eq!(parse_temp_name(not), None, "{not}");
        }
        let dir = tempfile::tempdir().unwrap();
        // a dead process: a child that has exited and been reaped
        let mut c = std::process::Command::new("true").spawn().unwrap();
        let dead = c.id();
        c.wait().unwrap();
        assert!(!process_alive(dead));
        assert!(process_alive(std::process::id()));
        let host = host_tag();
        let stale = dir.path().join(format!(".a.bgeo.tmp-{host}-{dead}-0"));
        let mine = dir
            .path()
            .join(format!(".a.bgeo.tmp-{host}-{}-7", std::process::id()));
        let other_host = dir.path().join(format!(".a.bgeo.tmp-elsewhere-{dead}-0"));
        let live = dir.path().join(format!(".a.bgeo.tmp-{host}-1-0")); // init is alive
        let keep = dir.path().join("a.bgeo");
        for p in [&stale, &mine, &other_host, &live, &keep] {
            std::fs::write(p, b"x").unwrap();
        }
        assert_eq!(remove_stale_temps(dir.path()), vec![stale.clone()]);
        for p in [&mine, &other_host, &live, &keep] {
            assert!(p.exists(), "{}", p.display());
        }
        assert!(!stale.exists());
    }

    #[test]
    fn outputs_over_inputs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("in.vdb");
        std::fs::write(&a, b"input").unwrap();
        let link = dir.path().join("link.vdb");
        std::fs::hard_link(&a, &link).unwrap();
        let mut ins = Inputs::new();
        ins.add(&a);
        ins.add(&dir.path().join("missing.vdb"));
        let e = refuse_overwrite(&ins, "output", &a)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("output: ") && e.contains("is an input"),
            "{e}"
        );
        let e = refuse_overwrite(&ins, "stats", &link)
            .unwrap_err()
            .to_string();
        assert!(e.contains("same file as the input"), "{e}");
        refuse_overwrite(&ins, "output", &dir.path().join("new.bgeo")).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"input");
    }
}
