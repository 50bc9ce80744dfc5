//! The process-wide OpenVDB lock; the isolated reader process (`cpp/isolated.cpp`: a long-lived
//! forked reader that parses untrusted files and fills frames into shared memory, so this process
//! never parses them) and the cache of files it validated; [`Opened`]: a file opened in this
//! process (trusted files, metadata, and points after the isolated validation).

use super::*;

static ISOLATED: AtomicBool = AtomicBool::new(true);

/// Every call into OpenVDB holds this lock shared; `fork()` for an isolated read holds it
/// exclusively, so no other thread is inside OpenVDB (holding one of its registry mutexes) when the
/// child is forked — a forked child inheriting a locked mutex would deadlock.
static VDB_LOCK: std::sync::RwLock<()> = std::sync::RwLock::new(());

pub(super) fn vdb_shared() -> std::sync::RwLockReadGuard<'static, ()> {
    VDB_LOCK.read().unwrap_or_else(|e| e.into_inner())
}

pub(super) fn vdb_exclusive() -> std::sync::RwLockWriteGuard<'static, ()> {
    VDB_LOCK.write().unwrap_or_else(|e| e.into_inner())
}

/// Turn isolated reading (module docs, "Untrusted input") on or off for the process. On by
/// default; turn it off only for files from a trusted writer (`--trust-input`).
pub fn set_isolated_validation(on: bool) {
    ISOLATED.store(on, Ordering::Relaxed);
}

thread_local! {
    /// A per-thread override of [`ISOLATED`] ([`with_isolation`]).
    static ISOLATED_HERE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Whether full reads go through the isolated reader process (on this thread).
pub fn isolated_validation() -> bool {
    ISOLATED_HERE
        .with(|c| c.get())
        .unwrap_or_else(|| ISOLATED.load(Ordering::Relaxed))
}

/// Run `f` with isolated reading on or off for the calling thread only (other threads keep the
/// process setting of [`set_isolated_validation`]): tests and benches compare both paths without
/// changing what concurrent readers do.
pub fn with_isolation<T>(on: bool, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<bool>);
    impl Drop for Restore {
        fn drop(&mut self) {
            ISOLATED_HERE.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(ISOLATED_HERE.with(|c| c.replace(Some(on))));
    f()
}

/// Validate a file: the header pass ([`check_header`]) and, if isolation is on, a full read of
/// every grid in the isolated reader (remembered, see [`clear_validation_cache`]).
pub fn validate(path: &Path) -> Result<()> {
    Opened::open_validated(path).map(|_| ())
}

/// Seconds the isolated reader may take for one request on `path`: 60 s + 1 s per 20 MB.
fn timeout_for(path: &Path) -> f64 {
    let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    60.0 + len as f64 / 20e6
}

/// Serializes the use of the isolated reader (one request at a time; it owns one shared buffer).
static READER: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Why a request to the isolated reader did not give a result.
pub(super) enum Fail {
    /// The reader had ended before the request reached it (not the file's fault): ask a new one.
    Retry(String),
    Err(Error),
}

impl From<Error> for Fail {
    fn from(e: Error) -> Self {
        Fail::Err(e)
    }
}

/// A bridge result as a [`Fail`] ("retry: " messages from cpp/isolated.cpp become `Retry`).
pub(super) fn conv<T>(
    path: &Path,
    r: std::result::Result<T, cxx::Exception>,
) -> std::result::Result<T, Fail> {
    r.map_err(|e| match e.what().strip_prefix("retry: ") {
        Some(m) => Fail::Retry(m.to_string()),
        None => Fail::Err(map_err(path, e)),
    })
}

/// Run `f(path, timeout)` against the isolated reader: the reader started (forked, with the
/// OpenVDB lock held exclusively) if it is not running, and `f` asked again once with a new reader
/// if the old one had ended before the request. The header pass ([`header::check`]) runs in the
/// reader, on its own mapping of the file, when `f` opens it ([`reader_open`]): its refusals are
/// the same errors as in this process, and this process reads no byte of the file.
pub(super) fn with_reader<T>(
    path: &Path,
    mut f: impl FnMut(&Path, f64) -> std::result::Result<T, Fail>,
) -> Result<T> {
    check_file(path)?;
    path_str(path)?;
    let timeout = timeout_for(path);
    REQUESTS_HERE.with(|c| c.set(c.get() + 1));
    let _r = READER.lock().unwrap_or_else(|e| e.into_inner());
    let mut why = String::new();
    for _ in 0..2 {
        if !ffi::sandbox_running() {
            let _x = vdb_exclusive();
            ffi::sandbox_start().map_err(start_error)?;
        }
        match f(path, timeout) {
            Ok(v) => return Ok(v),
            Err(Fail::Err(e)) => return Err(e),
            Err(Fail::Retry(m)) => why = m,
        }
    }
    Err(Error::io(path, std::io::Error::other(why)))
}

/// The grids of `path` as the isolated reader lists them (the file stays open in the reader for
/// the next request of the same [`with_reader`] call). The reader runs the header pass first
/// ([`header::check_mapped`]) and refuses the file with its error before OpenVDB opens it; a
/// refusal leaves the reader running (its OpenVDB state is untouched).
pub(super) fn reader_open(path: &Path, timeout: f64) -> std::result::Result<Vec<GridInfo>, Fail> {
    let raw = conv(path, ffi::sandbox_open(path_str(path)?, timeout))?;
    Ok(raw
        .into_iter()
        .map(|g| convert_info(path, g))
        .collect::<Result<Vec<_>>>()?)
}

thread_local! {
    static REQUESTS_HERE: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// How many files this thread has asked the isolated reader about (tests: a cached validation
/// does not ask).
#[doc(hidden)]
pub fn isolated_reader_requests() -> u64 {
    REQUESTS_HERE.with(|c| c.get())
}

/// Process id of the isolated reader, if one is running (tests: a crash replaces it).
#[doc(hidden)]
pub fn isolated_reader_pid() -> Option<u32> {
    let _r = READER.lock().unwrap_or_else(|e| e.into_inner());
    let p = ffi::sandbox_pid();
    (p > 0).then_some(p as u32)
}

/// Stop the isolated reader and reap it (the next isolated read starts a new one; benches measure
/// that start). The binary calls it before it exits, so no zombie is left for init.
#[doc(hidden)]
pub fn stop_isolated_reader() {
    let _r = READER.lock().unwrap_or_else(|e| e.into_inner());
    ffi::sandbox_stop();
}

/// The isolated reader could not be started: about the process, not the file it was to read
/// (a refused fork is the system's limit: `[errno N]` in the bridge's message becomes that OS
/// error, which the binary's hint recognises).
fn start_error(e: cxx::Exception) -> Error {
    let msg = e.what();
    let msg = msg.strip_prefix("io: ").unwrap_or(msg);
    let errno = msg
        .split_once("[errno ")
        .and_then(|(_, r)| r.strip_suffix(']'))
        .and_then(|n| n.parse::<i32>().ok());
    let what = msg.split(" [errno ").next().unwrap_or(msg);
    Error::Io {
        subject: crate::error::Subject::named(format!(
            "process ff-isolated (the isolated VDB reader: {what})"
        )),
        error: match errno {
            Some(n) => std::io::Error::from_raw_os_error(n),
            None => std::io::Error::other(what.to_string()),
        },
    }
}

/// Make the isolated reader crash (`kind` 1), hang (`kind` 2) or try to shrink and hole-punch the
/// shared frame buffer this process maps (`kind` 3: an error if the shrink was not refused) on
/// its next request, answered
/// within `timeout` seconds: the error the caller gets (tests of the crash and timeout handling).
#[doc(hidden)]
pub fn isolated_reader_fault(kind: u8, timeout: f64) -> Result<()> {
    let p = Path::new("(isolated reader test)");
    let _r = READER.lock().unwrap_or_else(|e| e.into_inner());
    if !ffi::sandbox_running() {
        let _x = vdb_exclusive();
        ffi::sandbox_start().map_err(start_error)?;
    }
    ffi::sandbox_test_fault(kind, timeout).map_err(|e| map_err(p, e))
}

/// Identity of a file's contents for the validation cache: device, inode, size, and the
/// modification and status-change times to the nanosecond. Any write to the file changes the
/// ctime, which user code cannot set back, so a cached "valid" never covers changed bytes.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(super) struct FileKey {
    dev: u64,
    ino: u64,
    size: u64,
    mtime: (i64, i64),
    ctime: (i64, i64),
}

impl FileKey {
    pub(super) fn of(path: &Path) -> Option<FileKey> {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(path).ok()?;
        Some(FileKey {
            dev: m.dev(),
            ino: m.ino(),
            size: m.size(),
            mtime: (m.mtime(), m.mtime_nsec()),
            ctime: (m.ctime(), m.ctime_nsec()),
        })
    }
}

/// Files whose isolated validation succeeded (bounded; cleared when full).
static VALIDATED: std::sync::Mutex<Option<std::collections::HashSet<FileKey>>> =
    std::sync::Mutex::new(None);
const VALIDATED_MAX: usize = 1 << 16;

pub(super) fn validated_before(k: &FileKey) -> bool {
    let g = VALIDATED.lock().unwrap_or_else(|e| e.into_inner());
    g.as_ref().is_some_and(|s| s.contains(k))
}

/// A file changed less than this long ago is not cached: file timestamps come from a coarse clock
/// (a few ms on Linux, 2 s on some file systems), so a second write right after the validated one
/// could leave (size, mtime, ctime) unchanged ("racy" entries, as in git's index).
const RACY_SECS: i64 = 2;

pub(super) fn remember_validated(k: FileKey) {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    if now - k.mtime.0.max(k.ctime.0) <= RACY_SECS {
        return;
    }
    let mut g = VALIDATED.lock().unwrap_or_else(|e| e.into_inner());
    let s = g.get_or_insert_with(Default::default);
    if s.len() >= VALIDATED_MAX {
        s.clear();
    }
    s.insert(k);
}

/// Forget every cached isolated validation, so the next read of any file forks the validating
/// child again (benches measure the cold cost with it; a process never needs it for safety).
pub fn clear_validation_cache() {
    let mut g = VALIDATED.lock().unwrap_or_else(|e| e.into_inner());
    *g = None;
}

pub(super) fn check_file(path: &Path) -> Result<()> {
    let md = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !md.is_file() {
        return Err(Error::invalid(path, "not a regular file"));
    }
    if md.len() == 0 {
        return Err(Error::invalid(path, "empty file (0 bytes)"));
    }
    Ok(())
}

pub(super) struct Opened {
    pub(super) path: PathBuf,
    pub(super) f: cxx::UniquePtr<ffi::VdbFile>,
}

impl Opened {
    /// Header pass + OpenVDB open (metadata only).
    pub(super) fn open(path: &Path) -> Result<Opened> {
        check_file(path)?;
        header::check(path)?;
        let _g = vdb_shared();
        let f = ffi::open_vdb(path_str(path)?).map_err(|e| map_err(path, e))?;
        Ok(Opened {
            path: path.to_path_buf(),
            f,
        })
    }
    /// [`Opened::open`] after the isolated reader read every grid (if isolation is on; a success
    /// is cached per file identity, see [`FileKey`]).
    pub(super) fn open_validated(path: &Path) -> Result<Opened> {
        check_file(path)?;
        header::check(path)?;
        if isolated_validation() {
            let before = FileKey::of(path);
            if !before.as_ref().is_some_and(validated_before) {
                with_reader(path, |path, timeout| {
                    reader_open(path, timeout)?;
                    conv(path, ffi::sandbox_validate(path_str(path)?, timeout))
                })?;
                // remember only if the file did not change while the reader read it
                if let Some(k) = before.filter(|k| FileKey::of(path).as_ref() == Some(k)) {
                    remember_validated(k);
                }
            }
        }
        Opened::open(path)
    }
    pub(super) fn grids(&mut self) -> Result<Vec<GridInfo>> {
        let _g = vdb_shared();
        let raw = ffi::file_grids(self.f.pin_mut()).map_err(|e| map_err(&self.path, e))?;
        raw.into_iter()
            .map(|g| convert_info(&self.path, g))
            .collect()
    }
    /// Dense fill of one grid (`ffi::read_grid_dense`); `out[1..]` are empty for scalar grids.
    pub(super) fn read_dense(
        &mut self,
        grid: &str,
        bbox: &IndexBox,
        vec3: bool,
        axis: i8,
        out: [&mut [f32]; 3],
    ) -> Result<()> {
        let [x, y, z] = out;
        let _g = vdb_shared();
        ffi::read_grid_dense(self.f.pin_mut(), grid, &box6(bbox), vec3, axis, x, y, z)
            .map_err(|e| map_err(&self.path, e))
    }
}
