//! Format-aware mutators, one module per input format.

pub mod bjson;
pub mod checkpoint;
pub mod gz;
pub mod ply;
pub mod safetensors;
pub mod text;
pub mod vdb;
