//! fireflakes: a file-in/file-out fire-flake (ember) pass for OpenVDB fire sequences.
//!
//! The layers are crates (ARCHITECTURE.md has the picture):
//! [`fireflakes_base`] (errors, RNG, atomic writes, fields, flakes, bytes) →
//! [`fireflakes_nn`] (networks, kernels, model file) · [`fireflakes_caches`] (.bgeo/.geo, PLY, USD) ·
//! [`fireflakes_firesim`] (the built-in fire solver) → [`fireflakes_flakes`] (birth, advection,
//! pipeline, training, compare, render) → this crate: the OpenVDB bridge ([`vdb`]), frame
//! sequences ([`sequence`]), every cache format by extension ([`cache`]), checkpoints
//! ([`checkpoint`]), the [`session`] that runs a whole sequence — what the CLI, the farm jobs
//! and any other front end drive — and the render-farm job writers ([`farm`]).
//!
//! Data flow: VDB sequence → [`field::FireFrame`] → birth (neural | physics) → advection
//! (neural | physics) → cache writer.

pub use fireflakes_base as base;
pub use fireflakes_base::{atomic, bytes, error, field, flakes, image, limits, math, meta, rng};
pub use fireflakes_base::{Error, Result};
pub use fireflakes_firesim as firesim;
pub use fireflakes_firesim::plume;
pub use fireflakes_flakes::{
    advect, ember, emit, evaluate, input_pass, neural, pipeline, plot, train,
};
pub use fireflakes_nn as nn;

pub mod cache;
pub mod checkpoint;
pub mod farm;
pub mod grids;
pub mod input;
pub mod learn;
pub mod sequence;
pub mod session;
pub mod source;
pub mod vdb;
