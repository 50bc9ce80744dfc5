//! Typed errors of the library (the binary wraps them in `anyhow` and prints the chain).
//!
//! Every error names what it is about: a file ([`Subject::File`]) or, where no file is involved, a
//! named thing ([`Subject::Named`]: "the embedded model", "generator training data"), and the frame
//! or grid where one applies. The variants follow exrs' split: `Invalid` (the data is wrong),
//! `NotSupported` (valid, but something we do not handle), `Io` (the operating system said no), plus
//! the few cases a pipeline user needs to tell apart.
//!
//! The library never names a command-line flag (ripgrep's rule): a bad parameter is
//! [`Error::Param`] naming the *field* (`substeps`, `spawn.max_age`), and the binary maps fields to
//! its flags and adds the hints (`--missing hold|skip`, `--max-voxels`, `--nan zero`) for the
//! variants that have a flag to change.

use std::fmt;
use std::path::{Path, PathBuf};

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What an error is about.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Subject {
    /// A file on disk (input, output, checkpoint, model…).
    File(PathBuf),
    /// Something that is not a file: "the embedded model", "generator training data", "frame 12".
    Named(String),
}

impl Subject {
    /// A subject that is not a file.
    pub fn named(s: impl Into<String>) -> Self {
        Subject::Named(s.into())
    }
    /// The file, if the subject is one.
    pub fn path(&self) -> Option<&Path> {
        match self {
            Subject::File(p) => Some(p),
            Subject::Named(_) => None,
        }
    }
}

impl fmt::Display for Subject {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Subject::File(p) => write!(f, "{}", p.display()),
            Subject::Named(s) => f.write_str(s),
        }
    }
}

impl From<&Path> for Subject {
    fn from(p: &Path) -> Self {
        Subject::File(p.to_path_buf())
    }
}
impl From<PathBuf> for Subject {
    fn from(p: PathBuf) -> Self {
        Subject::File(p)
    }
}
impl From<&Subject> for Subject {
    fn from(s: &Subject) -> Self {
        s.clone()
    }
}
impl From<&PathBuf> for Subject {
    fn from(p: &PathBuf) -> Self {
        Subject::File(p.clone())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a read or a write. (The I/O error is part of the message and
    /// deliberately not a `source`, so printing the chain does not repeat it.)
    #[error("{subject}: {error}")]
    Io {
        subject: Subject,
        error: std::io::Error,
    },
    /// The file (or value) is malformed: truncated, corrupt, inconsistent.
    #[error("{subject}: invalid: {msg}")]
    Invalid { subject: Subject, msg: String },
    /// Well-formed input that this tool does not handle (and says so instead of guessing).
    #[error("{subject}: not supported: {msg}")]
    NotSupported { subject: Subject, msg: String },
    /// A grid the job needs is not in the file.
    #[error("{}: no grid for {role} (looked for {wanted}; the file has {found})", path.display())]
    MissingGrid {
        path: PathBuf,
        role: String,
        wanted: String,
        found: String,
    },
    /// A frame of a sequence is not on disk.
    #[error("frame {frame}: {} does not exist", path.display())]
    MissingFrame { path: PathBuf, frame: i64 },
    /// Densifying would need more memory than the voxel budget allows.
    #[error("{}: grid {grid}: active box {dims:?} is {voxels} voxels, over the budget of {budget} voxels", path.display())]
    VoxelBudget {
        path: PathBuf,
        grid: String,
        dims: [u64; 3],
        voxels: u64,
        budget: u64,
    },
    /// Non-finite voxel values (NaN or Inf) in an input grid.
    #[error("{}: grid {grid}: {count} non-finite voxel value(s) (NaN/Inf), first at index {first:?}", path.display())]
    NonFinite {
        path: PathBuf,
        grid: String,
        count: usize,
        first: [i32; 3],
    },
    /// A bad parameter value, named by its field (`substeps`, `spawn.max_age`, `amount`). The
    /// binary maps the field to its flag.
    #[error("{field}: {msg}")]
    Param { field: String, msg: String },
    /// The built-in fire solver failed on a scene (e.g. it produced non-finite values).
    #[error("scene {scene}: frame {frame}: {msg}")]
    Solver {
        scene: String,
        frame: i64,
        msg: String,
    },
    /// The caller asked the work to stop (a session's observer returned `Control::Stop`).
    #[error("cancelled after frame {frame}")]
    Cancelled { frame: i64 },
}

impl Error {
    pub fn io(subject: impl Into<Subject>, error: std::io::Error) -> Self {
        Error::Io {
            subject: subject.into(),
            error,
        }
    }
    /// A failed capped read ([`crate::bytes::ReadError`]) of `subject`: an I/O failure stays
    /// [`Error::Io`], anything else (too large, truncated, no memory) is [`Error::Invalid`].
    pub fn read(subject: impl Into<Subject>, e: crate::bytes::ReadError) -> Self {
        match e {
            crate::bytes::ReadError::Io { msg, .. } => {
                Error::io(subject, std::io::Error::other(msg))
            }
            e => Error::invalid(subject, e.to_string()),
        }
    }
    pub fn invalid(subject: impl Into<Subject>, msg: impl Into<String>) -> Self {
        Error::Invalid {
            subject: subject.into(),
            msg: msg.into(),
        }
    }
    pub fn not_supported(subject: impl Into<Subject>, msg: impl Into<String>) -> Self {
        Error::NotSupported {
            subject: subject.into(),
            msg: msg.into(),
        }
    }
    /// A bad parameter, named by its field.
    pub fn param(field: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Param {
            field: field.into(),
            msg: msg.into(),
        }
    }
    /// The file this error is about, if any.
    pub fn path(&self) -> Option<&Path> {
        match self {
            Error::Io { subject, .. }
            | Error::Invalid { subject, .. }
            | Error::NotSupported { subject, .. } => subject.path(),
            Error::MissingGrid { path, .. }
            | Error::MissingFrame { path, .. }
            | Error::VoxelBudget { path, .. }
            | Error::NonFinite { path, .. } => Some(path),
            Error::Param { .. } | Error::Solver { .. } | Error::Cancelled { .. } => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn io_errors_print_the_os_reason_once_and_have_no_source() {
        let e = Error::io(
            Path::new("/x/y.vdb"),
            std::io::Error::new(std::io::ErrorKind::NotFound, "No such file"),
        );
        assert_eq!(e.to_string(), "/x/y.vdb: No such file");
        assert!(std::error::Error::source(&e).is_none());
        assert_eq!(e.path(), Some(Path::new("/x/y.vdb")));
    }

    #[test]
    fn named_subjects_are_not_paths() {
        let e = Error::invalid(Subject::named("the embedded model"), "bad");
        assert_eq!(e.to_string(), "the embedded model: invalid: bad");
        assert_eq!(e.path(), None);
        assert_eq!(
            Error::param("substeps", "must be ≥ 1").to_string(),
            "substeps: must be ≥ 1"
        );
    }
}
