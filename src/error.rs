//! Typed errors of the library (the binary wraps them in `anyhow` and prints the chain).
//!
//! Every error names what it is about: the file, the frame, the grid or the flag. The variants follow
//! exrs' split: `Invalid` (the data is wrong), `NotSupported` (valid, but something we do not handle),
//! `Io` (the operating system said no), plus the few cases a pipeline user needs to tell apart.

use std::path::PathBuf;

/// Result with the library's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a read or a write.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file (or value) is malformed: truncated, corrupt, inconsistent.
    #[error("{}: invalid: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
    /// Well-formed input that this tool does not handle (and says so instead of guessing).
    #[error("{}: not supported: {msg}", path.display())]
    NotSupported { path: PathBuf, msg: String },
    /// A grid the job needs is not in the file.
    #[error("{}: no grid for {role} (looked for {wanted}; the file has {found})", path.display())]
    MissingGrid {
        path: PathBuf,
        role: String,
        wanted: String,
        found: String,
    },
    /// A frame of a sequence is not on disk.
    #[error("frame {frame}: {} does not exist (use --missing hold|skip to allow gaps)", path.display())]
    MissingFrame { path: PathBuf, frame: i64 },
    /// Densifying would need more memory than the voxel budget allows.
    #[error("{}: grid {grid}: active box {dims:?} is {voxels} voxels, over the budget of {budget} (raise --max-voxels or crop with --bbox)", path.display())]
    VoxelBudget {
        path: PathBuf,
        grid: String,
        dims: [u64; 3],
        voxels: u64,
        budget: u64,
    },
    /// Non-finite voxel values (NaN or Inf) in an input grid.
    #[error("{}: grid {grid}: {count} non-finite voxel value(s) (NaN/Inf), first at index {first:?} (use --nan zero to replace them with 0)", path.display())]
    NonFinite {
        path: PathBuf,
        grid: String,
        count: usize,
        first: [i32; 3],
    },
    /// A bad argument or flag value, named.
    #[error("{flag}: {msg}")]
    Usage { flag: String, msg: String },
    /// The built-in fire solver failed on a scene (e.g. it produced non-finite values).
    #[error("scene {scene}: frame {frame}: {msg}")]
    Solver {
        scene: String,
        frame: i64,
        msg: String,
    },
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub fn invalid(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Invalid {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub fn not_supported(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::NotSupported {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub fn usage(flag: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Usage {
            flag: flag.into(),
            msg: msg.into(),
        }
    }
}
