//! The flake simulation shared by both methods: birth ([`emit`], [`neural`]), advection
//! ([`advect`], [`neural`]), a frame's input pass ([`input_pass`]: NaN policy, scales, units,
//! maxima), the per-frame [`pipeline`], datasets and training from the physics
//! method ([`train`]), and evaluation ([`evaluate`]: compare, render; [`plot`]: charts). The
//! ember terms beyond the paper (life cycle, tumbling, collisions, wind, turbulence, emission
//! control) are in [`ember`], shared by both methods.
//!
//! Nothing here reads or writes OpenVDB or parses a command line: the root `fireflakes` crate owns
//! the files and the session, this crate owns what happens to the flakes in between.

pub mod advect;
pub mod ember;
pub mod emit;
pub mod evaluate;
pub mod input_pass;
pub mod neural;
pub mod pipeline;
pub mod plot;
mod survive;
pub mod train;
mod vfield;
