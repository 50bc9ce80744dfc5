//! fireflakes: a file-in/file-out fire-flake (ember) pass for OpenVDB fire sequences.
//!
//! Data flow (ARCHITECTURE.md has the picture):
//! VDB sequence → [`field::FireFrame`] → birth (neural | physics) → advection (neural | physics)
//! → cache writer.

pub mod atomic;
pub mod error;
pub mod evaluate;
pub mod field;
pub mod firesim;
pub mod flakes;
pub mod nn;
pub mod plot;
pub mod rng;
pub mod sequence;
pub mod vdb;

pub use error::{Error, Result};
