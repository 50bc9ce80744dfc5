//! The two small neural networks of Choi et al. (IEEE Access 2021): the flake *generator*
//! (5→15→5→2, softmax → birth probability) and the flake *velocity modifier* (24→30→24→12→3 → Δv).
//!
//! - [`mlp`]: the network type ([`Dense`] layers in PyTorch `nn.Linear` layout, ReLU in between) and
//!   He/Kaiming initialisation from the counter RNG.
//! - [`kernels`]: batched feature-major forward passes with runtime SIMD dispatch (AVX-512F and
//!   AVX2+FMA from one lane-generic kernel, portable scalar), the execution context [`Exec`]
//!   (path, calling thread with a reusable [`Scratch`] or the rayon pool).
//! - [`model`]: the pair of networks plus their normalisation statistics and metadata
//!   ([`model::file`]: the safetensors format; [`model::infer`]: the one inference entry point
//!   [`Model::infer`]).
//! - [`optim`]: hand-written backprop, softmax cross-entropy / MSE, AdamW, deterministic parallel
//!   gradient reduction, per-epoch metrics.
//!
//! docs/networks.md describes the formulas, units, file format and kernel design.

mod embedded;
pub mod kernels;
pub mod mlp;
pub mod model;
pub mod optim;

pub use embedded::DEFAULT_MODEL_BYTES;
pub use kernels::{
    fma_peak_gflops, forward, measure_forward_gflops, measure_tiles_gflops, Exec, Isa, Kernel,
    Scratch, Threads, DEFAULT_TILE,
};
pub use mlp::{paper_hidden, Dense, Mlp};
pub use model::{
    Features, Head, Model, ModelMeta, ModifierArch, ModifierStep, Normalizer, Soa, MAX_MODEL_BYTES,
};
pub use optim::{
    gather_soa, split_holdout, train_generator, train_modifier, train_modifier_arch, EpochMetrics,
    Net, TrainConfig, TrainReport,
};
