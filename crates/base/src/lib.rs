//! The foundation every fireflakes crate stands on: the error type, counter-based random numbers,
//! atomic file writes, the dense fire frame, the flake state, small maths and a capped little-endian
//! byte reader. No I/O format and no CLI lives here.

pub mod atomic;
pub mod bytes;
pub mod choice;
pub mod error;
pub mod field;
pub mod flakes;
pub mod image;
pub mod limits;
pub mod math;
pub mod meta;
pub mod rng;
pub mod thread;

pub use error::{Error, Result};
