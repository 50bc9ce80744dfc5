//! The trained pair of networks with their normalisation statistics and metadata.
//!
//! - this module: the types ([`Model`], [`Normalizer`], [`ModelMeta`]) and their consistency check;
//! - [`file`](mod@file): the safetensors file format (loadable from PyTorch / numpy; tensor names follow
//!   `nn.Sequential` with Linear layers at even indices and ReLU in between);
//! - [`infer`]: inference, one entry point [`Model::infer`] with an explicit execution context.

pub mod file;
pub mod infer;

pub use infer::{Features, Head, Soa};

use super::kernels::{self, Scratch};
use super::mlp::{arch_to_dims, Mlp, GENERATOR_DIMS, MODIFIER_DIMS};
use fireflakes_base::error::{Error, Result, Subject};
use serde::{Deserialize, Serialize};

/// Format marker stored under the `format` metadata key.
pub const FORMAT: &str = "fireflakes-model";
/// Largest model file [`Model::load`] reads (the shipped model is 16 kB).
pub const MAX_MODEL_BYTES: u64 = 256 << 20;
/// Newest model-file version this build reads. Version 2 added [`ModelMeta::modifier_step`] (a
/// version-1 file has none: its Δv is per substep). A per-substep model is still written as version
/// 1 without the key (older builds read it as before); a per-frame model is written as version 2,
/// which older builds refuse, so it is never applied per substep by a build that does not know the
/// difference. Version 3 added [`ModelMeta::modifier_inputs`] (an extended modifier, whose inputs a
/// version-2 build would not gather); paper-input models never carry the key and keep versions 1/2.
pub const VERSION: u32 = 3;

/// The file version a model with this modifier step and these modifier inputs is written as: the
/// lowest version that can describe it, so older builds read every model they can apply and
/// refuse the others.
pub fn version_for(step: ModifierStep, inputs: ModifierArch) -> u32 {
    match (inputs, step) {
        (ModifierArch::Extended | ModifierArch::Local | ModifierArch::LocalExtended, _) => 3,
        (ModifierArch::Paper, ModifierStep::Substep) => 1,
        (ModifierArch::Paper, ModifierStep::Frame) => 2,
    }
}

/// What the velocity modifier sees (`modifier_inputs` metadata; `train --modifier-arch`). All have
/// the paper's hidden sizes 30-24-12 and 3 outputs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModifierArch {
    /// The paper's 24 inputs: the fire velocity at the 7-point stencil (centre, −x, +x, −y, +y,
    /// −z, +z) and the flake velocity, voxels/frame.
    #[default]
    Paper,
    /// The paper's 24, then the flake's own temperature and the fire temperature at its voxel
    /// (grid units): the physics' buoyancy and lift scale with the flake temperature, which
    /// relaxes towards the fire's during the step.
    Extended,
    /// The paper's 24, then the flake's offset from its voxel's centre (voxels, each in
    /// −0.5..0.5) and the fire velocity trilinearly interpolated at the flake's position
    /// (voxels/frame): what the physics' drag sees, which the voxel-centre stencil only brackets.
    Local,
    /// The extended inputs (the paper's 24 + the two temperatures), then [`ModifierArch::Local`]'s
    /// offset and interpolated velocity: 32 inputs.
    #[serde(rename = "local-extended")]
    LocalExtended,
}

fireflakes_base::choices!(ModifierArch { Paper = "paper": "the paper's 24 inputs (fire velocity stencil + flake velocity)", Extended = "extended": "the paper's 24 inputs + flake temperature + fire temperature at the flake's voxel", Local = "local": "the paper's 24 inputs + the flake's offset in its voxel + the fire velocity interpolated at the flake", LocalExtended = "local-extended": "the extended inputs + the flake's offset in its voxel + the fire velocity interpolated at the flake" });

impl ModifierArch {
    /// Input features.
    pub fn inputs(self) -> usize {
        match self {
            ModifierArch::Paper => 24,
            ModifierArch::Extended => 26,
            ModifierArch::Local => 30,
            ModifierArch::LocalExtended => 32,
        }
    }

    /// Whether the inputs include the flake's and the fire's temperature (inputs 24, 25).
    pub fn has_temperatures(self) -> bool {
        matches!(self, ModifierArch::Extended | ModifierArch::LocalExtended)
    }

    /// Whether the inputs end with the flake's offset in its voxel and the interpolated fire
    /// velocity (the last 6 inputs).
    pub fn has_local(self) -> bool {
        matches!(self, ModifierArch::Local | ModifierArch::LocalExtended)
    }

    /// Every architecture, in the order of the `--modifier-arch` choices.
    pub const ALL: [ModifierArch; 4] = [
        ModifierArch::Paper,
        ModifierArch::Extended,
        ModifierArch::Local,
        ModifierArch::LocalExtended,
    ];

    /// Layer sizes: the inputs, the paper's hidden sizes, 3 outputs.
    pub fn dims(self) -> [usize; 5] {
        let mut d = MODIFIER_DIMS;
        d[0] = self.inputs();
        d
    }

    /// Layer sizes with the given hidden sizes: the inputs, `hidden`, 3 outputs.
    pub fn dims_with(self, hidden: &[usize]) -> Vec<usize> {
        let mut d = vec![self.inputs()];
        d.extend_from_slice(hidden);
        d.push(MODIFIER_DIMS[4]);
        d
    }

    /// Feature names in input order (what `modifier_features` must list for an extended model).
    pub fn feature_names(self) -> Vec<String> {
        let mut v = modifier_feature_names();
        if self.has_temperatures() {
            v.push("flake.temperature".into());
            v.push("fire_c.temperature".into());
        }
        if self.has_local() {
            for k in ["x", "y", "z"] {
                v.push(format!("flake.offset_{k}"));
            }
            for k in ["vx", "vy", "vz"] {
                v.push(format!("fire_p.{k}"));
            }
        }
        v
    }

    /// Units of [`ModifierArch::feature_names`].
    pub fn units(self) -> Vec<String> {
        let mut v = vec!["voxels/frame".to_string(); 24];
        if self.has_temperatures() {
            v.resize(26, "grid units".into());
        }
        if self.has_local() {
            let n = v.len();
            v.resize(n + 3, "voxels".into());
            v.resize(n + 6, "voxels/frame".into());
        }
        v
    }

    /// `true` for the paper's inputs (the metadata key is then not written).
    pub fn is_paper(&self) -> bool {
        *self == ModifierArch::Paper
    }
}

/// When the modifier's Δv applies (`modifier_step` metadata).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModifierStep {
    /// Once per advection substep: Δv = v(after one substep) − v(before), the substep count being
    /// the training run's `training.substeps_per_frame` (version-1 models; the default when the
    /// key is missing).
    #[default]
    Substep,
    /// Once per frame, the paper's definition: Δv = v(next frame) − v(this frame), with the stencil
    /// sampled at the flake's voxel at the start of the frame.
    Frame,
}

fireflakes_base::choices!(ModifierStep { Frame = "frame": "Δv once per frame (the paper's definition)", Substep = "substep": "Δv once per advection substep" });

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

    /// Normalises the first `c` columns of the `dim × stride` tile `buf` in place.
    pub fn normalize_tile(&self, buf: &mut [f32], stride: usize, c: usize) {
        for f in 0..self.dim() {
            let (m, r) = (self.mean[f], 1.0 / self.std[f]);
            for v in &mut buf[f * stride..f * stride + c] {
                *v = (*v - m) * r;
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
    /// File-format version ([`version_for`] the modifier step and inputs when written; at most
    /// [`VERSION`]).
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
    /// Whether Δv is per substep or per frame (missing in version-1 files: per substep).
    #[serde(default)]
    pub modifier_step: ModifierStep,
    /// The modifier's inputs (missing before version 3: the paper's 24). An unknown value is
    /// refused when the file is read.
    #[serde(default)]
    pub modifier_inputs: ModifierArch,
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
            version: version_for(ModifierStep::Substep, ModifierArch::Paper),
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
            modifier_step: ModifierStep::Substep,
            modifier_inputs: ModifierArch::Paper,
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

impl ModelMeta {
    /// Sets the modifier inputs and everything that follows from them (`modifier_arch`,
    /// `modifier_features`, `modifier_units`).
    pub fn set_modifier_inputs(&mut self, arch: ModifierArch) {
        self.modifier_inputs = arch;
        self.modifier_arch = super::mlp::dims_to_arch(&arch.dims());
        self.modifier_features = arch.feature_names();
        self.modifier_units = arch.units();
    }
}

impl Model {
    /// An untrained model (He initialisation, identity normalisation): for tests and as a training
    /// starting point.
    pub fn untrained(seed: u64) -> Self {
        Self::untrained_with(seed, ModifierArch::Paper)
    }

    /// [`Model::untrained`] with the given modifier inputs.
    pub fn untrained_with(seed: u64, arch: ModifierArch) -> Self {
        let mut meta = ModelMeta::default();
        meta.set_modifier_inputs(arch);
        Model {
            generator: Mlp::generator(seed),
            gen_norm: Normalizer::identity(GENERATOR_DIMS[0]),
            modifier: Mlp::he_init(&arch.dims(), seed ^ 0x6d6f_6469),
            mod_in_norm: Normalizer::identity(arch.inputs()),
            mod_out_norm: Normalizer::identity(*MODIFIER_DIMS.last().unwrap()),
            meta,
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
                m.modifier_inputs.inputs(),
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
        // an extended modifier's inputs are gathered by name order: the file must list exactly them
        if !m.modifier_inputs.is_paper() && m.modifier_features != m.modifier_inputs.feature_names()
        {
            return Err(Error::invalid(
                name,
                format!(
                    "metadata modifier_features {:?} are not the {:?} inputs {:?}",
                    m.modifier_features,
                    m.modifier_inputs,
                    m.modifier_inputs.feature_names()
                ),
            ));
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

    /// A scratch sized for both networks.
    pub fn scratch(&self) -> Scratch {
        Scratch::new(
            self.generator.max_width().max(self.modifier.max_width()),
            kernels::DEFAULT_TILE,
        )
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

/// Models and features for the tests of this module and its children.
#[cfg(test)]
pub(crate) mod testing {
    use super::*;
    use fireflakes_base::rng::{Counter, Stream};

    pub(crate) fn trained_looking(seed: u64) -> Model {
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

    pub(crate) fn features(dim: usize, n: usize, seed: u64) -> Vec<f32> {
        let mut c = Counter::new(seed, 0, 0, Stream::Training);
        (0..dim * n).map(|_| c.normal()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
