//! fireflakes: a file-in/file-out fire-flake (ember) pass for OpenVDB fire sequences.
//!
//! Data flow (ARCHITECTURE.md has the picture):
//! VDB sequence → [`field::FireFrame`] → birth (neural | physics) → advection (neural | physics)
//! → cache writer.

pub mod advect;
pub mod atomic;
pub mod cache;
pub mod checkpoint;
pub mod emit;
pub mod error;
pub mod evaluate;
pub mod field;
pub mod firesim;
pub mod flakes;
pub mod neural;
pub mod nn;
pub mod pipeline;
pub mod plot;
pub mod plume;
pub mod rng;
pub mod sequence;
pub mod train;
pub mod vdb;

pub use error::{Error, Result};
