//! fireflakes-fuzz: a seeded, allocation-capped mutation fuzzing harness over every reader of the
//! fireflakes binary (VDB volumes and points, Houdini .bgeo/.geo (gzipped or not), PLY binary and
//! ASCII, USD ASCII, safetensors models, run checkpoints, frame patterns, flag values).
//!
//! - [`seeds`]: seed files made by the real binary at start, plus the repository fixtures;
//! - [`mutate`] and [`formats`]: deterministic mutators ([`rng`]: same seed → same mutants);
//! - [`kinds`]: per input kind, which seed, which edits, which command reads it, what an exit 0
//!   must satisfy;
//! - [`runner`]: a child per mutant under `RLIMIT_AS`, a wall timeout killing the process group,
//!   stdin from /dev/null, a fresh work dir;
//! - [`classify`]: exit 0 (sane) / exit 2 (with a message) / crash / panic / stall / over-memory /
//!   insane / other, with a signature per distinct failure;
//! - [`campaign`], [`minimize`], [`report`]: the run, shrinking, the table.

pub mod campaign;
pub mod classify;
pub mod formats;
pub mod kinds;
pub mod minimize;
pub mod mutate;
pub mod report;
pub mod rng;
pub mod runner;
pub mod seeds;
