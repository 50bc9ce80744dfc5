//! The one integration-test target: every area is a module, sharing `common` (the helper that runs
//! the `fireflakes` binary in a temp dir). One target means one link of the OpenVDB-backed crate.

mod common;

mod cache;
mod cli;
mod ember;
mod evaluate;
mod farm;
mod firesim;
mod fuzz;
mod nn;
mod physics;
mod reliability;
mod run;
mod source;
mod train;
mod train_caches;
mod train_roundtrip;
mod vdb;
