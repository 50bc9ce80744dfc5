//! The trained pair of networks with their normalisation statistics and metadata, stored as
//! safetensors (loadable from PyTorch / numpy; tensor names follow `nn.Sequential` with Linear layers
//! at even indices and ReLU in between).

use super::kernels::{self, Isa, Scratch, SendPtr};
use super::mlp::{arch_to_dims, Dense, Mlp, GENERATOR_DIMS, MODIFIER_DIMS};
use fireflakes_base::error::{Error, Result, Subject};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// Largest model file [`Model::load`] reads (the shipped model is 16 kB).
pub const MAX_MODEL_BYTES: u64 = 256 << 20;

/// Format marker stored under the `format` metadata key.
pub const FORMAT: &str = "fireflakes-model";
/// Newest model-file version this build reads and the one it writes.
pub const VERSION: u32 = 1;

/// Per-feature affine normalisation `x̂ = (x − mean) · (1 / std)` (the reciprocal is computed in f32,
/// in training and inference alike).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// Standard deviations below this are replaced by 1 (a constant feature is only centred).
pub const MIN_STD: f64 = 1e-6;

impl Normalizer {
    /// `mean = 0, std = 1`.
    pub fn identity(dim: usize) -> Self {
        Normalizer {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Mean and population standard deviation of every feature row of `x` (feature-major, `dim × n`),
    /// accumulated in f64 in sample order. A std below [`MIN_STD`] becomes 1.
    pub fn fit(x: &[f32], dim: usize, n: usize) -> Self {
        let mut mean = Vec::with_capacity(dim);
        let mut std = Vec::with_capacity(dim);
        for f in 0..dim {
            let row = &x[f * n..(f + 1) * n];
            let m = if n == 0 {
                0.0
            } else {
                row.iter().map(|&v| v as f64).sum::<f64>() / n as f64
            };
            let var = if n == 0 {
                0.0
            } else {
                row.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n as f64
            };
            let s = var.sqrt();
            mean.push(m as f32);
            std.push(if s < MIN_STD { 1.0 } else { s as f32 });
        }
        Normalizer { mean, std }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Normalises columns `t0..t0+c` of the feature-major `x` (row stride `n`) into `dst` (row stride
    /// `ds`).
    pub fn normalize_cols(
        &self,
        x: &[f32],
        n: usize,
        t0: usize,
        c: usize,
        dst: &mut [f32],
        ds: usize,
    ) {
        for f in 0..self.dim() {
            let m = self.mean[f];
            let r = 1.0 / self.std[f];
            let src = &x[f * n + t0..f * n + t0 + c];
            for (d, &s) in dst[f * ds..f * ds + c].iter_mut().zip(src) {
                *d = (s - m) * r;
            }
        }
    }

    /// Normalises a whole feature-major array in place.
    pub fn normalize_in_place(&self, x: &mut [f32], n: usize) {
        for f in 0..self.dim() {
            let m = self.mean[f];
            let r = 1.0 / self.std[f];
            for v in &mut x[f * n..(f + 1) * n] {
                *v = (*v - m) * r;
            }
        }
    }

    /// The inverse map of one value: `x = x̂ · std + mean`.
    #[inline]
    pub fn denormalize(&self, f: usize, v: f32) -> f32 {
        v * self.std[f] + self.mean[f]
    }

    fn validate(&self, file: &Subject, what: &str, dim: usize) -> Result<()> {
        if self.mean.len() != dim || self.std.len() != dim {
            return Err(Error::invalid(
                file,
                format!(
                    "{what}: mean has {} and std {} values, expected {dim}",
                    self.mean.len(),
                    self.std.len()
                ),
            ));
        }
        if self.mean.iter().any(|v| !v.is_finite())
            || self.std.iter().any(|v| !v.is_finite() || *v <= 0.0)
        {
            return Err(Error::invalid(
                file,
                format!("{what}: mean must be finite and std finite and > 0"),
            ));
        }
        Ok(())
    }
}

/// Everything about a model that is not a tensor. Stored in the safetensors `__metadata__` map, one
/// key per field, every value JSON-encoded (decode with `json.loads`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// File-format version ([`VERSION`]).
    pub version: u32,
    /// Generator layer sizes, e.g. `"5-15-5-2"`.
    pub generator_arch: String,
    /// Modifier layer sizes, e.g. `"24-30-24-12-3"`.
    pub modifier_arch: String,
    /// Generator input features in order.
    pub generator_features: Vec<String>,
    /// Units of the generator features.
    pub generator_units: Vec<String>,
    /// Generator outputs (logits) in order.
    pub generator_outputs: Vec<String>,
    /// Modifier input features in order.
    pub modifier_features: Vec<String>,
    /// Units of the modifier features.
    pub modifier_units: Vec<String>,
    /// Modifier outputs in order.
    pub modifier_outputs: Vec<String>,
    /// Units of the modifier outputs.
    pub modifier_output_units: Vec<String>,
    /// How the normalisation tensors are applied.
    pub normalization: String,
    /// Scenes the training data came from.
    pub training_scenes: Vec<String>,
    /// Sample counts (free-form JSON, e.g. `{"generator": {"born": .., "not_born": ..}}`).
    pub sample_counts: serde_json::Value,
    /// Validation metrics (free-form JSON).
    pub validation: serde_json::Value,
    /// Birth decision threshold on p(born) (0.5 = the paper's "classified as born").
    pub birth_threshold: f32,
    /// Prior information for correcting the 1:1 balanced training (free-form JSON, e.g. the physics
    /// birth rate of the training scenes).
    pub birth_prior: serde_json::Value,
    /// Training configuration and anything else worth keeping (free-form JSON).
    pub training: serde_json::Value,
    /// The fireflakes version that wrote the file.
    pub producer: String,
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// Modifier input feature names: the 7-point stencil (centre, −x, +x, −y, +y, −z, +z) × (vx, vy, vz),
/// then the flake velocity.
pub fn modifier_feature_names() -> Vec<String> {
    let mut v = Vec::with_capacity(24);
    for p in ["c", "xm", "xp", "ym", "yp", "zm", "zp"] {
        for k in ["vx", "vy", "vz"] {
            v.push(format!("fire_{p}.{k}"));
        }
    }
    for k in ["vx", "vy", "vz"] {
        v.push(format!("flake.{k}"));
    }
    v
}

impl Default for ModelMeta {
    fn default() -> Self {
        ModelMeta {
            format: FORMAT.into(),
            version: VERSION,
            generator_arch: super::mlp::dims_to_arch(&GENERATOR_DIMS),
            modifier_arch: super::mlp::dims_to_arch(&MODIFIER_DIMS),
            generator_features: strings(&["vx", "vy", "vz", "temperature", "density"]),
            generator_units: strings(&[
                "voxels/frame",
                "voxels/frame",
                "voxels/frame",
                "grid units",
                "grid units",
            ]),
            generator_outputs: strings(&["logit_not_born", "logit_born"]),
            modifier_features: modifier_feature_names(),
            modifier_units: vec!["voxels/frame".into(); 24],
            modifier_outputs: strings(&["dvx", "dvy", "dvz"]),
            modifier_output_units: vec!["voxels/frame".into(); 3],
            normalization: "x_hat = (x - mean) * (1/std) per feature before the network; \
                            modifier output dv = y * norm_out.std + norm_out.mean"
                .into(),
            training_scenes: Vec::new(),
            sample_counts: serde_json::Value::Null,
            validation: serde_json::Value::Null,
            birth_threshold: 0.5,
            birth_prior: serde_json::Value::Null,
            training: serde_json::Value::Null,
            producer: format!("fireflakes {}", env!("CARGO_PKG_VERSION")),
        }
    }
}

/// The generator and velocity modifier with their normalisation and metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct Model {
    pub generator: Mlp,
    pub gen_norm: Normalizer,
    pub modifier: Mlp,
    pub mod_in_norm: Normalizer,
    /// De-normalisation of the modifier output (Δv in voxels/frame).
    pub mod_out_norm: Normalizer,
    pub meta: ModelMeta,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl Model {
    /// An untrained model (He initialisation, identity normalisation): for tests and as a training
    /// starting point.
    pub fn untrained(seed: u64) -> Self {
        Model {
            generator: Mlp::generator(seed),
            gen_norm: Normalizer::identity(GENERATOR_DIMS[0]),
            modifier: Mlp::modifier(seed ^ 0x6d6f_6469),
            mod_in_norm: Normalizer::identity(MODIFIER_DIMS[0]),
            mod_out_norm: Normalizer::identity(*MODIFIER_DIMS.last().unwrap()),
            meta: ModelMeta::default(),
        }
    }

    /// Checks that networks, normalisers and metadata agree. `name` labels errors.
    pub fn validate(&self, name: &Subject) -> Result<()> {
        let m = &self.meta;
        if m.format != FORMAT {
            return Err(Error::invalid(
                name,
                format!("metadata format is {:?}, expected {FORMAT:?}", m.format),
            ));
        }
        if m.version == 0 || m.version > VERSION {
            return Err(Error::not_supported(
                name,
                format!(
                    "model file version {} (this build reads versions 1..={VERSION})",
                    m.version
                ),
            ));
        }
        for (net, mlp, arch, fin, fout, feats, outs) in [
            (
                "generator",
                &self.generator,
                &m.generator_arch,
                GENERATOR_DIMS[0],
                GENERATOR_DIMS[3],
                &m.generator_features,
                &m.generator_outputs,
            ),
            (
                "modifier",
                &self.modifier,
                &m.modifier_arch,
                MODIFIER_DIMS[0],
                MODIFIER_DIMS[4],
                &m.modifier_features,
                &m.modifier_outputs,
            ),
        ] {
            let dims = check_arch(name, net, arch, fin, fout)?;
            if mlp.dims() != dims {
                return Err(Error::invalid(
                    name,
                    format!("{net}: network is {} but metadata says {arch}", mlp.arch()),
                ));
            }
            mlp.validate()
                .map_err(|e| Error::invalid(name, format!("{net}: {e}")))?;
            if feats.len() != fin || outs.len() != fout {
                return Err(Error::invalid(
                    name,
                    format!(
                        "{net}: metadata lists {} features and {} outputs, expected {fin} and {fout}",
                        feats.len(),
                        outs.len()
                    ),
                ));
            }
        }
        if m.generator_units.len() != m.generator_features.len()
            || m.modifier_units.len() != m.modifier_features.len()
            || m.modifier_output_units.len() != m.modifier_outputs.len()
        {
            return Err(Error::invalid(
                name,
                "metadata: units and features differ in length",
            ));
        }
        if !(m.birth_threshold.is_finite() && m.birth_threshold > 0.0 && m.birth_threshold < 1.0) {
            return Err(Error::invalid(
                name,
                format!(
                    "metadata: birth_threshold {} is not in (0, 1)",
                    m.birth_threshold
                ),
            ));
        }
        self.gen_norm
            .validate(name, "generator.norm", self.generator.in_dim())?;
        self.mod_in_norm
            .validate(name, "modifier.norm_in", self.modifier.in_dim())?;
        self.mod_out_norm
            .validate(name, "modifier.norm_out", self.modifier.out_dim())?;
        Ok(())
    }

    /// The tensors in file order: `(name, shape, values)`.
    fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let mut t = Vec::new();
        for (net, mlp) in [("generator", &self.generator), ("modifier", &self.modifier)] {
            for (k, d) in mlp.layers.iter().enumerate() {
                t.push((
                    format!("{net}.{}.weight", 2 * k),
                    vec![d.out_dim, d.in_dim],
                    &d.w[..],
                ));
                t.push((format!("{net}.{}.bias", 2 * k), vec![d.out_dim], &d.b[..]));
            }
        }
        for (key, nm) in [
            ("generator.norm", &self.gen_norm),
            ("modifier.norm_in", &self.mod_in_norm),
            ("modifier.norm_out", &self.mod_out_norm),
        ] {
            t.push((format!("{key}.mean"), vec![nm.dim()], &nm.mean[..]));
            t.push((format!("{key}.std"), vec![nm.dim()], &nm.std[..]));
        }
        t
    }

    /// The safetensors bytes of the model.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate(&Subject::named("model"))?;
        let tensors = self.tensors();
        let bytes: Vec<Vec<u8>> = tensors.iter().map(|t| f32_bytes(t.2)).collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
            .iter()
            .zip(&bytes)
            .map(|(t, b)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.1.clone(), b)
                    .map(|v| (t.0.clone(), v))
                    .map_err(|e| {
                        Error::invalid(Subject::named("model"), format!("tensor {}: {e}", t.0))
                    })
            })
            .collect::<Result<_>>()?;
        let meta = serde_json::to_value(&self.meta)
            .map_err(|e| Error::invalid(Subject::named("model"), format!("metadata: {e}")))?;
        let map: HashMap<String, String> = meta
            .as_object()
            .expect("ModelMeta serialises to an object")
            .iter()
            .map(|(k, v)| (k.clone(), v.to_string()))
            .collect();
        safetensors::serialize(views, Some(map))
            .map_err(|e| Error::invalid(Subject::named("model"), format!("safetensors: {e}")))
    }

    /// Writes the model atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes().map_err(|e| match e {
            Error::Invalid { msg, .. } => Error::invalid(path, msg),
            e => e,
        })?;
        fireflakes_base::atomic::write_bytes(path, &bytes)
    }

    /// Reads a model file (at most [`MAX_MODEL_BYTES`]).
    pub fn load(path: &Path) -> Result<Self> {
        // a model is a few kB to a few MB; `--model /dev/zero` must not read until memory runs out
        let bytes = fireflakes_base::bytes::read_file(path, MAX_MODEL_BYTES, "model file")
            .map_err(|e| Error::read(path, e))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses safetensors bytes; `name` (a file name, or e.g. `"embedded default model"`) labels
    /// every error. Checks the metadata, every tensor's presence, dtype and shape, that no unexpected
    /// tensor is present and that every value is finite.
    pub fn from_bytes(bytes: &[u8], name: impl Into<Subject>) -> Result<Self> {
        let name = &name.into();
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| {
            Error::invalid(
                name,
                format!(
                    "not a readable safetensors file ({} bytes): {e}",
                    bytes.len()
                ),
            )
        })?;
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::invalid(name, format!("safetensors header: {e}")))?;
        let raw = header.metadata().as_ref().ok_or_else(|| {
            Error::invalid(name, "no __metadata__ map: not a fireflakes model file")
        })?;
        match raw.get("format").map(|s| serde_json::from_str::<String>(s)) {
            Some(Ok(f)) if f == FORMAT => {}
            Some(Ok(f)) => {
                return Err(Error::invalid(
                    name,
                    format!("metadata format is {f:?}, expected {FORMAT:?}"),
                ))
            }
            _ => {
                return Err(Error::invalid(
                    name,
                    format!("metadata has no format {FORMAT:?}: not a fireflakes model file"),
                ))
            }
        }
        let mut obj = serde_json::Map::new();
        for (k, v) in raw {
            let val: serde_json::Value = serde_json::from_str(v).map_err(|e| {
                Error::invalid(name, format!("metadata key {k:?} is not JSON: {e}"))
            })?;
            obj.insert(k.clone(), val);
        }
        if let Some(v) = obj.get("version").and_then(|v| v.as_u64()) {
            if v == 0 || v > VERSION as u64 {
                return Err(Error::not_supported(
                    name,
                    format!("model file version {v} (this build reads versions 1..={VERSION})"),
                ));
            }
        }
        let meta: ModelMeta = serde_json::from_value(serde_json::Value::Object(obj))
            .map_err(|e| Error::invalid(name, format!("metadata: {e}")))?;
        let gen_dims = check_arch(name, "generator", &meta.generator_arch, 5, 2)?;
        let mod_dims = check_arch(name, "modifier", &meta.modifier_arch, 24, 3)?;

        let mut expected: Vec<String> = Vec::new();
        let mut get = |tname: String, shape: &[usize]| -> Result<Vec<f32>> {
            let t = st.tensor(&tname).map_err(|_| {
                Error::invalid(name, format!("missing tensor {tname} (shape {shape:?})"))
            })?;
            if t.dtype() != safetensors::Dtype::F32 {
                return Err(Error::invalid(
                    name,
                    format!("tensor {tname} is {:?}, expected F32", t.dtype()),
                ));
            }
            if t.shape() != shape {
                return Err(Error::invalid(
                    name,
                    format!(
                        "tensor {tname} has shape {:?}, expected {shape:?}",
                        t.shape()
                    ),
                ));
            }
            let v: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(k) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::invalid(
                    name,
                    format!("tensor {tname} has a non-finite value at index {k}"),
                ));
            }
            expected.push(tname);
            Ok(v)
        };
        let mut read_mlp = |net: &str, dims: &[usize]| -> Result<Mlp> {
            let layers = dims
                .windows(2)
                .enumerate()
                .map(|(k, d)| {
                    Ok(Dense {
                        in_dim: d[0],
                        out_dim: d[1],
                        w: get(format!("{net}.{}.weight", 2 * k), &[d[1], d[0]])?,
                        b: get(format!("{net}.{}.bias", 2 * k), &[d[1]])?,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            Ok(Mlp { layers })
        };
        let generator = read_mlp("generator", &gen_dims)?;
        let modifier = read_mlp("modifier", &mod_dims)?;
        let mut read_norm = |key: &str, dim: usize| -> Result<Normalizer> {
            Ok(Normalizer {
                mean: get(format!("{key}.mean"), &[dim])?,
                std: get(format!("{key}.std"), &[dim])?,
            })
        };
        let gen_norm = read_norm("generator.norm", 5)?;
        let mod_in_norm = read_norm("modifier.norm_in", 24)?;
        let mod_out_norm = read_norm("modifier.norm_out", 3)?;
        let mut extra: Vec<&str> = st
            .names()
            .into_iter()
            .filter(|n| !expected.iter().any(|e| e == n))
            .collect();
        if !extra.is_empty() {
            extra.sort();
            return Err(Error::invalid(
                name,
                format!(
                    "unexpected tensor(s) {} for architectures {} / {}",
                    extra.join(", "),
                    meta.generator_arch,
                    meta.modifier_arch
                ),
            ));
        }
        let model = Model {
            generator,
            gen_norm,
            modifier,
            mod_in_norm,
            mod_out_norm,
            meta,
        };
        model.validate(name)?;
        Ok(model)
    }

    /// A scratch sized for both networks.
    pub fn scratch(&self) -> Scratch {
        Scratch::new(
            self.generator.max_width().max(self.modifier.max_width()),
            kernels::DEFAULT_TILE,
        )
    }

    fn check_soa(&self, mlp: &Mlp, x: &[f32], n: usize, out: &[f32], out_rows: usize) {
        assert!(
            x.len() >= mlp.in_dim() * n,
            "features have {} values, need {}×{n}",
            x.len(),
            mlp.in_dim()
        );
        assert!(
            out.len() >= out_rows * n,
            "output has {} values, need {out_rows}×{n}",
            out.len()
        );
    }

    /// Runs tiles of `mlp`: `load(t0, c, buf, tile)` writes the normalised features of samples
    /// `t0..t0+c` into `buf` (row stride `tile`), and each finished tile (`o` rows with stride `tile`)
    /// goes to `post(t0, c, o, tile)`; sequential with `scratch` or rayon-parallel with per-thread
    /// scratches.
    #[allow(clippy::too_many_arguments)]
    fn drive<L, P>(isa: Isa, mlp: &Mlp, n: usize, scratch: Option<&mut Scratch>, load: L, post: P)
    where
        L: Fn(usize, usize, &mut [f32], usize) + Sync,
        P: Fn(usize, usize, &[f32], usize) + Sync,
    {
        let tile_fn = |sc: &mut Scratch, t0: usize, c: usize| {
            let t = sc.tile();
            load(t0, c, &mut sc.x, t);
            sc.run_prepared(isa, mlp, c);
            post(t0, c, &sc.o, t);
        };
        match scratch {
            Some(sc) => {
                sc.ensure(mlp.max_width());
                let t = sc.tile();
                let mut t0 = 0;
                while t0 < n {
                    let c = t.min(n - t0);
                    tile_fn(sc, t0, c);
                    t0 += c;
                }
            }
            None => {
                use rayon::prelude::*;
                let t = kernels::DEFAULT_TILE;
                (0..n.div_ceil(t)).into_par_iter().for_each(|k| {
                    kernels::with_thread_scratch(mlp.max_width(), |sc| {
                        let t0 = k * t;
                        tile_fn(sc, t0, t.min(n - t0));
                    })
                });
            }
        }
    }

    fn birth_impl(
        &self,
        isa: Isa,
        x: &[f32],
        n: usize,
        out: &mut [f32],
        scratch: Option<&mut Scratch>,
        logit: bool,
    ) {
        self.check_soa(&self.generator, x, n, out, 1);
        let load = array_loader(&self.gen_norm, x, n);
        self.birth_core(isa, n, out, scratch, load, logit)
    }

    fn birth_core<L>(
        &self,
        isa: Isa,
        n: usize,
        out: &mut [f32],
        scratch: Option<&mut Scratch>,
        load: L,
        logit: bool,
    ) where
        L: Fn(usize, usize, &mut [f32], usize) + Sync,
    {
        assert!(out.len() >= n, "output has {} values, need {n}", out.len());
        let op = SendPtr(out.as_mut_ptr());
        Self::drive(isa, &self.generator, n, scratch, load, |t0, c, o, t| {
            #[allow(clippy::redundant_locals)]
            let op = op;
            // SAFETY: out has ≥ n values (checked) and tiles write disjoint ranges t0..t0+c.
            let dst = unsafe { std::slice::from_raw_parts_mut(op.0.add(t0), c) };
            let (l0, l1) = (&o[..c], &o[t..t + c]);
            for ((d, &a), &b) in dst.iter_mut().zip(l0).zip(l1) {
                let z = b - a;
                *d = if logit { z } else { 1.0 / (1.0 + (-z).exp()) };
            }
        });
    }

    /// p(born) = `softmax(logits)[1]` = 1 / (1 + exp(l0 − l1)) for `n` samples of generator features
    /// (feature-major `5 × n`: vx, vy, vz in voxels/frame, temperature, density); `out[s]`.
    pub fn birth_probability(&self, x: &[f32], n: usize, out: &mut [f32], scratch: &mut Scratch) {
        self.birth_impl(Isa::detect(), x, n, out, Some(scratch), false)
    }

    /// [`Model::birth_probability`] over rayon tiles (bit-identical to the sequential call).
    pub fn birth_probability_par(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.birth_impl(Isa::detect(), x, n, out, None, false)
    }

    /// The birth logit margin `l1 − l0` (p(born) > t ⇔ margin > ln(t / (1 − t)); no `exp` needed).
    pub fn birth_logit(&self, x: &[f32], n: usize, out: &mut [f32], scratch: &mut Scratch) {
        self.birth_impl(Isa::detect(), x, n, out, Some(scratch), true)
    }

    /// [`Model::birth_probability`] with an explicit kernel path (tests, benches).
    pub fn birth_probability_isa(
        &self,
        isa: Isa,
        x: &[f32],
        n: usize,
        out: &mut [f32],
        scratch: &mut Scratch,
    ) {
        self.birth_impl(isa, x, n, out, Some(scratch), false)
    }

    fn delta_v_impl(
        &self,
        isa: Isa,
        x: &[f32],
        n: usize,
        out: &mut [f32],
        scratch: Option<&mut Scratch>,
    ) {
        self.check_soa(&self.modifier, x, n, out, 3);
        let load = array_loader(&self.mod_in_norm, x, n);
        self.delta_v_core(isa, n, out, scratch, load)
    }

    fn delta_v_core<L>(
        &self,
        isa: Isa,
        n: usize,
        out: &mut [f32],
        scratch: Option<&mut Scratch>,
        load: L,
    ) where
        L: Fn(usize, usize, &mut [f32], usize) + Sync,
    {
        assert!(
            out.len() >= 3 * n,
            "output has {} values, need 3×{n}",
            out.len()
        );
        let op = SendPtr(out.as_mut_ptr());
        let on = &self.mod_out_norm;
        Self::drive(isa, &self.modifier, n, scratch, load, |t0, c, o, t| {
            #[allow(clippy::redundant_locals)]
            let op = op;
            for k in 0..3 {
                // SAFETY: out has ≥ 3n values (checked); tiles write disjoint columns of each row.
                let dst = unsafe { std::slice::from_raw_parts_mut(op.0.add(k * n + t0), c) };
                let (m, s) = (on.mean[k], on.std[k]);
                for (d, &y) in dst.iter_mut().zip(&o[k * t..k * t + c]) {
                    *d = y * s + m;
                }
            }
        });
    }

    /// Δv (voxels/frame, feature-major `3 × n`) for `n` samples of modifier features (feature-major
    /// `24 × n`: fire velocity at centre, −x, +x, −y, +y, −z, +z, then the flake velocity; all
    /// voxels/frame).
    pub fn delta_v(&self, x: &[f32], n: usize, out: &mut [f32], scratch: &mut Scratch) {
        self.delta_v_impl(Isa::detect(), x, n, out, Some(scratch))
    }

    /// [`Model::delta_v`] over rayon tiles (bit-identical to the sequential call).
    pub fn delta_v_par(&self, x: &[f32], n: usize, out: &mut [f32]) {
        self.delta_v_impl(Isa::detect(), x, n, out, None)
    }

    /// [`Model::delta_v`] with an explicit kernel path.
    pub fn delta_v_isa(
        &self,
        isa: Isa,
        x: &[f32],
        n: usize,
        out: &mut [f32],
        scratch: &mut Scratch,
    ) {
        self.delta_v_impl(isa, x, n, out, Some(scratch))
    }

    /// [`Model::delta_v`] without a `24 × n` feature array: `fill(t0, c, buf, stride)` writes the raw
    /// (un-normalised) features of samples `t0..t0+c` straight into the tile buffer, feature `f` of
    /// sample `t0 + j` at `buf[f * stride + j]` (e.g. gathering the velocity stencil of each flake).
    /// The features of a tile stay in L1. `scratch: None` runs tiles in parallel (then `fill` is
    /// called from several threads; results are identical either way).
    pub fn delta_v_fill<F>(&self, n: usize, fill: F, out: &mut [f32], scratch: Option<&mut Scratch>)
    where
        F: Fn(usize, usize, &mut [f32], usize) + Sync,
    {
        let load = fill_loader(&self.mod_in_norm, fill);
        self.delta_v_core(Isa::detect(), n, out, scratch, load)
    }

    /// [`Model::birth_probability`] with features written per tile by `fill` (see
    /// [`Model::delta_v_fill`]; 5 rows: vx, vy, vz, temperature, density).
    pub fn birth_probability_fill<F>(
        &self,
        n: usize,
        fill: F,
        out: &mut [f32],
        scratch: Option<&mut Scratch>,
    ) where
        F: Fn(usize, usize, &mut [f32], usize) + Sync,
    {
        let load = fill_loader(&self.gen_norm, fill);
        self.birth_core(Isa::detect(), n, out, scratch, load, false)
    }
}

/// Loader that normalises columns of a feature-major array (prefetching ahead).
fn array_loader<'a>(
    norm: &'a Normalizer,
    x: &'a [f32],
    n: usize,
) -> impl Fn(usize, usize, &mut [f32], usize) + Sync + 'a {
    move |t0, c, buf, t| {
        kernels::prefetch_ahead(x, n, norm.dim(), t0, t);
        norm.normalize_cols(x, n, t0, c, buf, t);
    }
}

/// Loader that lets the caller write raw features, then normalises them in place.
fn fill_loader<'a, F>(
    norm: &'a Normalizer,
    fill: F,
) -> impl Fn(usize, usize, &mut [f32], usize) + Sync + 'a
where
    F: Fn(usize, usize, &mut [f32], usize) + Sync + 'a,
{
    move |t0, c, buf, t| {
        fill(t0, c, buf, t);
        for f in 0..norm.dim() {
            let (m, r) = (norm.mean[f], 1.0 / norm.std[f]);
            for v in &mut buf[f * t..f * t + c] {
                *v = (*v - m) * r;
            }
        }
    }
}

fn check_arch(
    name: &Subject,
    net: &str,
    arch: &str,
    fin: usize,
    fout: usize,
) -> Result<Vec<usize>> {
    let dims = arch_to_dims(arch).ok_or_else(|| {
        Error::invalid(
            name,
            format!("metadata {net}_arch {arch:?} is not like \"{fin}-…-{fout}\""),
        )
    })?;
    if dims[0] != fin || *dims.last().unwrap() != fout {
        return Err(Error::invalid(
            name,
            format!("metadata {net}_arch {arch} must take {fin} inputs and give {fout} outputs"),
        ));
    }
    Ok(dims)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::rng::{Counter, Stream};

    fn trained_looking(seed: u64) -> Model {
        let mut m = Model::untrained(seed);
        let mut c = Counter::new(seed, 9, 9, Stream::Training);
        for l in m.generator.layers.iter_mut().chain(&mut m.modifier.layers) {
            for b in &mut l.b {
                *b = c.normal() * 0.1;
            }
        }
        m.gen_norm = Normalizer {
            mean: vec![0.1, -0.2, 0.3, 1.5, 0.4],
            std: vec![0.5, 0.6, 0.7, 0.8, 0.2],
        };
        m.mod_in_norm = Normalizer {
            mean: (0..24).map(|k| k as f32 * 0.01).collect(),
            std: (0..24).map(|k| 0.5 + k as f32 * 0.02).collect(),
        };
        m.mod_out_norm = Normalizer {
            mean: vec![0.01, 0.02, -0.03],
            std: vec![0.2, 0.3, 0.1],
        };
        m.meta.training_scenes = vec!["attack".into(), "down".into()];
        m.meta.validation = serde_json::json!({"generator": {"balanced_accuracy": 0.9}});
        m
    }

    fn features(dim: usize, n: usize, seed: u64) -> Vec<f32> {
        let mut c = Counter::new(seed, 0, 0, Stream::Training);
        (0..dim * n).map(|_| c.normal()).collect()
    }

    #[test]
    fn save_load_round_trip_is_bit_identical() {
        let m = trained_looking(5);
        let bytes = m.to_bytes().unwrap();
        let back = Model::from_bytes(&bytes, Subject::named("rt.safetensors")).unwrap();
        assert_eq!(back, m);
        let n = 777;
        let (xg, xm) = (features(5, n, 1), features(24, n, 2));
        let mut sc = m.scratch();
        let (mut p1, mut p2) = (vec![0.0; n], vec![0.0; n]);
        m.birth_probability(&xg, n, &mut p1, &mut sc);
        back.birth_probability(&xg, n, &mut p2, &mut sc);
        assert_eq!(
            p1.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            p2.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let (mut d1, mut d2) = (vec![0.0; 3 * n], vec![0.0; 3 * n]);
        m.delta_v(&xm, n, &mut d1, &mut sc);
        back.delta_v(&xm, n, &mut d2, &mut sc);
        assert_eq!(d1, d2);
        // the parallel entry points give the same bits
        let mut p3 = vec![0.0; n];
        back.birth_probability_par(&xg, n, &mut p3);
        assert_eq!(p1, p3);
        let mut d3 = vec![0.0; 3 * n];
        back.delta_v_par(&xm, n, &mut d3);
        assert_eq!(d1, d3);
        // the fill-based APIs (sequential and parallel) give the same bits as the array APIs
        fn fill(
            x: &[f32],
            n: usize,
            rows: usize,
        ) -> impl Fn(usize, usize, &mut [f32], usize) + Sync + '_ {
            move |t0, c, buf, t| {
                for f in 0..rows {
                    buf[f * t..f * t + c].copy_from_slice(&x[f * n + t0..f * n + t0 + c]);
                }
            }
        }
        for par in [false, true] {
            let mut d4 = vec![0.0; 3 * n];
            let mut sc2 = back.scratch();
            back.delta_v_fill(n, fill(&xm, n, 24), &mut d4, (!par).then_some(&mut sc2));
            assert_eq!(d1, d4, "delta_v_fill par={par}");
            let mut p4 = vec![0.0; n];
            back.birth_probability_fill(n, fill(&xg, n, 5), &mut p4, (!par).then_some(&mut sc2));
            assert_eq!(p1, p4, "birth_probability_fill par={par}");
        }
    }

    #[test]
    fn batched_apis_equal_a_per_sample_reference() {
        let m = trained_looking(6);
        let n = 131;
        let (xg, xm) = (features(5, n, 3), features(24, n, 4));
        let mut sc = m.scratch();
        let mut p = vec![0.0; n];
        let mut lg = vec![0.0; n];
        let mut dv = vec![0.0; 3 * n];
        m.birth_probability_isa(Isa::Scalar, &xg, n, &mut p, &mut sc);
        m.birth_logit(&xg, n, &mut lg, &mut sc);
        m.delta_v_isa(Isa::Scalar, &xm, n, &mut dv, &mut sc);
        for s in 0..n {
            let f: Vec<f32> = (0..5)
                .map(|k| (xg[k * n + s] - m.gen_norm.mean[k]) * (1.0 / m.gen_norm.std[k]))
                .collect();
            let l = m.generator.forward_one(&f);
            let e = [(l[0] as f64).exp(), (l[1] as f64).exp()];
            let want = e[1] / (e[0] + e[1]);
            assert!((p[s] as f64 - want).abs() < 1e-6, "{s}: {} vs {want}", p[s]);
            assert!(((lg[s] - (l[1] - l[0])) as f64).abs() < 1e-5 * (1.0 + lg[s].abs() as f64));
            let f: Vec<f32> = (0..24)
                .map(|k| (xm[k * n + s] - m.mod_in_norm.mean[k]) * (1.0 / m.mod_in_norm.std[k]))
                .collect();
            let y = m.modifier.forward_one(&f);
            for k in 0..3 {
                assert_eq!(dv[k * n + s], m.mod_out_norm.denormalize(k, y[k]));
            }
        }
    }

    #[test]
    fn empty_and_single_sample_batches() {
        let m = trained_looking(9);
        let mut sc = m.scratch();
        let mut none: [f32; 0] = [];
        m.birth_probability(&[], 0, &mut none, &mut sc);
        m.delta_v(&[], 0, &mut none, &mut sc);
        m.delta_v_par(&[], 0, &mut none);
        let xg = features(5, 1, 11);
        let mut p = [f32::NAN];
        m.birth_probability(&xg, 1, &mut p, &mut sc);
        let f: Vec<f32> = (0..5)
            .map(|k| (xg[k] - m.gen_norm.mean[k]) * (1.0 / m.gen_norm.std[k]))
            .collect();
        let l = m.generator.forward_one(&f);
        let want = 1.0 / (1.0 + ((l[0] - l[1]) as f64).exp());
        assert!((p[0] as f64 - want).abs() < 1e-6, "{} vs {want}", p[0]);
    }

    #[test]
    fn truncated_or_garbage_files_fail_with_the_file_name() {
        let bytes = trained_looking(7).to_bytes().unwrap();
        for cut in [0, 5, 8, 100, bytes.len() / 2, bytes.len() - 1] {
            let e = Model::from_bytes(&bytes[..cut], std::path::Path::new("cut.safetensors"))
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("cut.safetensors: invalid:"), "{cut}: {e}");
        }
        let e = Model::from_bytes(
            b"hello world, not a model",
            std::path::Path::new("junk.bin"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("junk.bin") && e.contains("safetensors"), "{e}");
    }

    /// Re-serialises the model's tensors with one of them replaced (or removed/added).
    fn rewrite(
        m: &Model,
        edit: impl Fn(&mut Vec<(String, Vec<usize>, Vec<f32>)>),
        meta_edit: impl Fn(&mut HashMap<String, String>),
    ) -> Vec<u8> {
        let mut ts: Vec<(String, Vec<usize>, Vec<f32>)> = m
            .tensors()
            .into_iter()
            .map(|(n, s, v)| (n, s, v.to_vec()))
            .collect();
        edit(&mut ts);
        let bytes: Vec<Vec<u8>> = ts.iter().map(|t| f32_bytes(&t.2)).collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = ts
            .iter()
            .zip(&bytes)
            .map(|(t, b)| {
                (
                    t.0.clone(),
                    safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.1.clone(), b)
                        .unwrap(),
                )
            })
            .collect();
        let meta = serde_json::to_value(&m.meta).unwrap();
        let mut map: HashMap<String, String> = meta
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.to_string()))
            .collect();
        meta_edit(&mut map);
        safetensors::serialize(views, Some(map)).unwrap()
    }

    #[test]
    fn wrong_shapes_missing_tensors_and_bad_metadata_are_named() {
        let m = trained_looking(8);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (
                rewrite(
                    &m,
                    |ts| {
                        let t = ts.iter_mut().find(|t| t.0 == "modifier.2.weight").unwrap();
                        t.1 = vec![30, 24];
                    },
                    |_| {},
                ),
                "tensor modifier.2.weight has shape [30, 24], expected [24, 30]",
            ),
            (
                rewrite(&m, |ts| ts.retain(|t| t.0 != "generator.4.bias"), |_| {}),
                "missing tensor generator.4.bias",
            ),
            (
                rewrite(
                    &m,
                    |ts| ts.push(("generator.6.weight".into(), vec![1], vec![0.0])),
                    |_| {},
                ),
                "unexpected tensor(s) generator.6.weight",
            ),
            (
                rewrite(
                    &m,
                    |ts| {
                        let t = ts.iter_mut().find(|t| t.0 == "generator.norm.std").unwrap();
                        t.2[2] = 0.0;
                    },
                    |_| {},
                ),
                "generator.norm: mean must be finite and std finite and > 0",
            ),
            (
                rewrite(
                    &m,
                    |ts| {
                        let t = ts.iter_mut().find(|t| t.0 == "modifier.0.bias").unwrap();
                        t.2[3] = f32::NAN;
                    },
                    |_| {},
                ),
                "tensor modifier.0.bias has a non-finite value at index 3",
            ),
            (
                rewrite(
                    &m,
                    |_| {},
                    |mm| {
                        mm.insert("generator_arch".into(), "\"5-16-5-2\"".into());
                    },
                ),
                "tensor generator.0.weight has shape [15, 5], expected [16, 5]",
            ),
            (
                rewrite(
                    &m,
                    |_| {},
                    |mm| {
                        mm.insert("modifier_arch".into(), "\"24-30-2\"".into());
                    },
                ),
                "metadata modifier_arch 24-30-2 must take 24 inputs and give 3 outputs",
            ),
            (
                rewrite(
                    &m,
                    |_| {},
                    |mm| {
                        mm.insert("format".into(), "\"pytorch\"".into());
                    },
                ),
                "metadata format is \"pytorch\"",
            ),
            (
                rewrite(
                    &m,
                    |_| {},
                    |mm| {
                        mm.insert("version".into(), "99".into());
                    },
                ),
                "model file version 99",
            ),
            (
                rewrite(
                    &m,
                    |_| {},
                    |mm| {
                        mm.remove("generator_features");
                    },
                ),
                "metadata: missing field `generator_features`",
            ),
        ];
        for (k, (bytes, want)) in cases.iter().enumerate() {
            let e = Model::from_bytes(bytes, std::path::Path::new("bad.safetensors"))
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("bad.safetensors: "), "case {k}: {e}");
            assert!(e.contains(want), "case {k}: {e}\n  wanted {want}");
        }
    }

    #[test]
    fn normalizer_fit_gives_zero_mean_unit_std() {
        let n = 1000;
        let mut x: Vec<f32> = (0..n)
            .map(|s| 3.0 + (s as f32 * 0.37).sin() * 2.0)
            .collect();
        x.extend(std::iter::repeat_n(7.0f32, n)); // a constant feature
        let nm = Normalizer::fit(&x, 2, n);
        assert_eq!(nm.std[1], 1.0);
        assert_eq!(nm.mean[1], 7.0);
        let mut y = x.clone();
        nm.normalize_in_place(&mut y, n);
        let m: f64 = y[..n].iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let v: f64 = y[..n].iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n as f64;
        assert!(m.abs() < 1e-5 && (v - 1.0).abs() < 1e-4, "{m} {v}");
        assert!(y[n..].iter().all(|&v| v == 0.0));
    }
}
