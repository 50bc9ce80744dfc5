//! Training of the two networks in plain Rust: hand-written backprop, softmax cross-entropy (generator)
//! and mean squared error (modifier), AdamW, deterministic data-parallel gradients.
//!
//! Layout: training data is **feature-major** like inference (`x[f * n + s]`), so the forward pass of
//! training reuses the SIMD layer kernels and the backward pass works on contiguous rows.
//!
//! Determinism: a minibatch is cut into chunks of [`TrainConfig::chunk`] samples at fixed offsets; each
//! chunk's gradient is computed sequentially (rayon runs chunks in parallel) and the chunk gradients
//! are summed in chunk order in f64. Shuffles and the hold-out split come from the counter RNG
//! (`Stream::Training`) keyed by the seed and the epoch. So a seed gives the same network for any
//! thread count (on one machine: the kernels' ISA path is part of the arithmetic).

use super::kernels::{self, Isa};
use super::mlp::{Dense, Mlp, GENERATOR_DIMS};
use super::model::{ModifierArch, Normalizer};
use fireflakes_base::error::{Error, Result, Subject};
use fireflakes_base::rng::{Counter, Stream};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::time::Instant;

/// Which network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Net {
    Generator,
    Modifier,
}

impl Net {
    pub fn name(self) -> &'static str {
        match self {
            Net::Generator => "generator",
            Net::Modifier => "modifier",
        }
    }
}

/// Optimiser and schedule. AdamW (decoupled weight decay, PyTorch semantics, applied to weights and
/// biases), constant learning rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub lr: f32,
    pub weight_decay: f32,
    /// Samples per minibatch (the last batch of an epoch may be smaller).
    pub batch: usize,
    pub epochs: usize,
    pub seed: u64,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Samples per gradient chunk (the unit of parallel work and of the fixed-order reduction).
    pub chunk: usize,
}

impl TrainConfig {
    /// Paper defaults for the generator (lr 1e-5, batch 50,000, weight decay 1e-4); 200 epochs, about
    /// a minute per million samples on 2 cores (see BENCHMARKS.md).
    pub fn generator() -> Self {
        TrainConfig {
            lr: 1e-5,
            weight_decay: 1e-4,
            batch: 50_000,
            epochs: 200,
            seed: 1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            chunk: 1024,
        }
    }

    /// Paper defaults for the modifier (lr 1e-4, batch 50,000, weight decay 1e-4); 60 epochs, about a
    /// minute per million samples on 2 cores.
    pub fn modifier() -> Self {
        TrainConfig {
            lr: 1e-4,
            epochs: 60,
            ..Self::generator()
        }
    }

    /// [`TrainConfig::generator`] with lr 1e-3: with batches of 50,000 the paper's lr 1e-5 moves the
    /// weights too little in a minutes-long run (measured on a 200k-sample toy task, 800 steps:
    /// balanced accuracy 0.52 at lr 1e-5, 0.68 at 1e-4, 0.99 at 1e-3; docs/networks.md).
    pub fn generator_fast() -> Self {
        TrainConfig {
            lr: 1e-3,
            ..Self::generator()
        }
    }

    /// [`TrainConfig::modifier`] with lr 1e-3 (same toy measurement: validation MSE 0.96× of
    /// predicting zero at lr 1e-4 after 240 steps, 0.083× at 1e-3).
    pub fn modifier_fast() -> Self {
        TrainConfig {
            lr: 1e-3,
            ..Self::modifier()
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |k: &str, m: &str| Err(Error::param(k, m));
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", "must be a positive number");
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad("weight_decay", "must be ≥ 0");
        }
        if self.batch == 0 {
            return bad("batch", "must be at least 1");
        }
        if self.chunk == 0 {
            return bad("chunk", "must be at least 1");
        }
        if !(0.0..1.0).contains(&self.beta1) || !(0.0..1.0).contains(&self.beta2) {
            return bad("beta1/beta2", "must be in [0, 1)");
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return bad("eps", "must be positive");
        }
        Ok(())
    }
}

/// Metrics after one epoch. `eval_*` fields are measured on the validation set if one was given,
/// otherwise on the training set (`eval_set` says which).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub net: Net,
    /// 1-based.
    pub epoch: usize,
    pub epochs: usize,
    /// Optimiser steps so far.
    pub steps: usize,
    /// Mean minibatch loss over the epoch (cross-entropy, or MSE in normalised output units).
    pub train_loss: f64,
    pub eval_set: String,
    pub eval_loss: f64,
    /// Generator: fraction classified correctly (born ⇔ p > 0.5).
    pub accuracy: Option<f64>,
    /// Generator: mean of the per-class recalls (classes that occur).
    pub balanced_accuracy: Option<f64>,
    /// Modifier: mean squared Δv error in output units ((voxels/frame)²), averaged over components.
    pub mse: Option<f64>,
    /// Modifier: the MSE of predicting Δv = 0 on the same samples.
    pub mse_zero: Option<f64>,
    /// Seconds since training started.
    pub seconds: f64,
}

/// Everything a training run measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub net: Net,
    pub n_train: usize,
    pub n_val: usize,
    pub config: TrainConfig,
    pub epochs: Vec<EpochMetrics>,
    /// Wall time of the optimisation (evaluation excluded).
    pub train_seconds: f64,
    /// Forward + backward samples per second during optimisation.
    pub samples_per_second: f64,
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.8}")).unwrap_or_default()
}

impl TrainReport {
    pub const CSV_HEADER: &'static str = "net,epoch,steps,train_loss,eval_set,eval_loss,accuracy,balanced_accuracy,mse,mse_zero,seconds";

    /// One header line and one line per epoch (empty cells for metrics of the other network).
    pub fn to_csv(&self) -> String {
        let mut s = String::from(Self::CSV_HEADER);
        s.push('\n');
        for m in &self.epochs {
            let _ = writeln!(
                s,
                "{},{},{},{:.8},{},{:.8},{},{},{},{},{:.3}",
                m.net.name(),
                m.epoch,
                m.steps,
                m.train_loss,
                m.eval_set,
                m.eval_loss,
                opt(m.accuracy),
                opt(m.balanced_accuracy),
                opt(m.mse),
                opt(m.mse_zero),
                m.seconds
            );
        }
        s
    }

    /// Writes [`TrainReport::to_csv`] atomically.
    pub fn write_csv(&self, path: &std::path::Path) -> Result<()> {
        fireflakes_base::atomic::write_bytes(path, self.to_csv().as_bytes())
    }

    /// The last epoch's metrics.
    pub fn last(&self) -> Option<&EpochMetrics> {
        self.epochs.last()
    }
}

/// A deterministic split of `0..n` into (training, hold-out) index lists, both ascending; the hold-out
/// has `round(frac · n)` samples chosen by a seeded shuffle.
pub fn split_holdout(n: usize, frac: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let perm = permutation(n, seed, -1);
    let k = ((frac.clamp(0.0, 1.0) * n as f64).round() as usize).min(n);
    let mut val = perm[..k].to_vec();
    let mut tr = perm[k..].to_vec();
    val.sort_unstable();
    tr.sort_unstable();
    (tr, val)
}

/// Gathers samples `idx` of a feature-major `dim × n` array into a new feature-major `dim × idx.len()`.
pub fn gather_soa<T: Copy>(x: &[T], dim: usize, n: usize, idx: &[usize]) -> Vec<T> {
    let m = idx.len();
    let mut out = Vec::with_capacity(dim * m);
    for f in 0..dim {
        let row = &x[f * n..(f + 1) * n];
        out.extend(idx.iter().map(|&i| row[i]));
    }
    out
}

/// Fisher–Yates permutation of `0..n` from `Counter(seed, epoch, "shuffle", Training)`.
fn permutation(n: usize, seed: u64, epoch: i64) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    let mut c = Counter::new(seed, epoch, 0x5348_5546, Stream::Training);
    for i in (1..n).rev() {
        let j = (c.next_u64() % (i as u64 + 1)) as usize;
        p.swap(i, j);
    }
    p
}

/// Targets of a loss.
#[derive(Clone, Copy)]
enum Target<'a> {
    /// Labels 0/1 → softmax cross-entropy on 2 logits.
    Labels(&'a [u8]),
    /// Sample-major `n × outputs` normalised targets (and the output count) → MSE.
    Values(&'a [f32], usize),
}

/// Per-thread buffers of one gradient chunk.
struct Work {
    /// Row stride, ≥ the chunk size and padded so rows are not 4 KiB apart (4K aliasing made the
    /// gather's strided stores ~10× slower).
    cap: usize,
    ones: Vec<f32>,
    x: Vec<f32>,
    acts: Vec<Vec<f32>>,
    d1: Vec<f32>,
    d2: Vec<f32>,
}

impl Work {
    fn new(mlp: &Mlp, chunk: usize) -> Self {
        let w = mlp.max_width();
        let cap = chunk.div_ceil(16) * 16 + 16;
        Work {
            cap,
            ones: vec![1.0; cap],
            x: vec![0.0; mlp.in_dim() * cap],
            acts: mlp
                .layers
                .iter()
                .map(|l| vec![0.0; l.out_dim * cap])
                .collect(),
            d1: vec![0.0; w * cap],
            d2: vec![0.0; w * cap],
        }
    }

    /// Forward of the `c` samples in `self.x`, keeping every layer's (post-ReLU) activations.
    fn forward(&mut self, isa: Isa, mlp: &Mlp, c: usize) {
        let cap = self.cap;
        let nl = mlp.layers.len();
        for (l, d) in mlp.layers.iter().enumerate() {
            let (prev, rest) = self.acts.split_at_mut(l);
            let src: &[f32] = if l == 0 { &self.x } else { &prev[l - 1] };
            kernels::layer(isa, d, src, cap, &mut rest[0], cap, c, l + 1 < nl);
        }
    }
}

/// Loss (sum over the chunk, f64) and gradient (sum over the chunk, flat: per layer W then b) of the
/// samples `idx` of the normalised data `xs` (**sample-major** `n × dim`: a gather reads one or two
/// cache lines per sample instead of one per feature).
#[allow(clippy::too_many_arguments)]
fn chunk_grad(
    isa: Isa,
    mlp: &Mlp,
    wt: &[Dense],
    xs: &[f32],
    target: Target<'_>,
    idx: &[usize],
    w: &mut Work,
    grad: &mut [f32],
) -> f64 {
    let c = idx.len();
    let cap = w.cap;
    let fin = mlp.in_dim();
    for (j, &i) in idx.iter().enumerate() {
        for (f, &v) in xs[i * fin..(i + 1) * fin].iter().enumerate() {
            w.x[f * cap + j] = v;
        }
    }
    w.forward(isa, mlp, c);
    let nl = mlp.layers.len();
    let out = &w.acts[nl - 1];
    let mut loss = 0.0f64;
    // dL/dz of the output layer into d1
    match target {
        Target::Labels(lab) => {
            for (j, &i) in idx.iter().enumerate() {
                let (z0, z1) = (out[j], out[cap + j]);
                let t = (z1 - z0) as f64;
                let y = lab[i] as f64;
                // −log p(label) with p1 = σ(t): softplus(−t) if y=1, softplus(t) if y=0
                let u = if y > 0.5 { -t } else { t };
                loss += u.max(0.0) + (-u.abs()).exp().ln_1p();
                let p1 = 1.0 / (1.0 + (-t).exp());
                let g = (p1 - y) as f32;
                w.d1[cap + j] = g;
                w.d1[j] = -g;
            }
        }
        Target::Values(y, no) => {
            debug_assert_eq!(no, mlp.out_dim());
            let s = 2.0 / no as f32;
            for k in 0..no {
                for (j, &i) in idx.iter().enumerate() {
                    let e = out[k * cap + j] - y[i * no + k];
                    loss += (e as f64) * (e as f64) / no as f64;
                    w.d1[k * cap + j] = s * e;
                }
            }
        }
    }
    // offsets of each layer in the flat gradient
    let mut offs = Vec::with_capacity(nl);
    let mut o = 0;
    for d in &mlp.layers {
        offs.push(o);
        o += d.w.len() + d.b.len();
    }
    for l in (0..nl).rev() {
        let d = &mlp.layers[l];
        let xrow = |i: usize| -> &[f32] {
            if l == 0 {
                &w.x[i * cap..i * cap + c]
            } else {
                &w.acts[l - 1][i * cap..i * cap + c]
            }
        };
        let g = &mut grad[offs[l]..offs[l] + d.w.len() + d.b.len()];
        for oo in 0..d.out_dim {
            let dy = &w.d1[oo * cap..oo * cap + c];
            for i in 0..d.in_dim {
                g[oo * d.in_dim + i] += kernels::dot(isa, dy, xrow(i));
            }
            g[d.w.len() + oo] += kernels::dot(isa, dy, &w.ones[..c]);
        }
        if l > 0 {
            // dX = Wᵀ·dZ, then through the ReLU of layer l−1
            kernels::layer(isa, &wt[l], &w.d1, cap, &mut w.d2, cap, c, false);
            let a = &w.acts[l - 1];
            for i in 0..d.in_dim {
                for (dx, &av) in w.d2[i * cap..i * cap + c]
                    .iter_mut()
                    .zip(&a[i * cap..i * cap + c])
                {
                    *dx = if av > 0.0 { *dx } else { 0.0 };
                }
            }
            std::mem::swap(&mut w.d1, &mut w.d2);
        }
    }
    loss
}

/// Transposed weights (no bias) of every layer, for the backward pass.
fn transposes(mlp: &Mlp) -> Vec<Dense> {
    mlp.layers
        .iter()
        .map(|d| {
            let mut t = Dense::zeros(d.out_dim, d.in_dim);
            for o in 0..d.out_dim {
                for i in 0..d.in_dim {
                    t.w[i * d.out_dim + o] = d.w[o * d.in_dim + i];
                }
            }
            t
        })
        .collect()
}

/// Mean loss and mean gradient (flat, f64) over the samples `idx`, chunked at fixed offsets and
/// reduced in chunk order.
#[allow(clippy::too_many_arguments)]
fn batch_grad(
    isa: Isa,
    mlp: &Mlp,
    xs: &[f32],
    target: Target<'_>,
    idx: &[usize],
    chunk: usize,
    total: &mut [f64],
) -> f64 {
    let wt = transposes(mlp);
    let np = mlp.n_params();
    let parts: Vec<(f64, Vec<f32>)> = idx
        .par_chunks(chunk)
        .map_init(
            || Work::new(mlp, chunk),
            |w, ch| {
                let mut g = vec![0.0f32; np];
                let l = chunk_grad(isa, mlp, &wt, xs, target, ch, w, &mut g);
                (l, g)
            },
        )
        .collect();
    total.iter_mut().for_each(|t| *t = 0.0);
    let mut loss = 0.0;
    for (l, g) in &parts {
        loss += l;
        for (t, &v) in total.iter_mut().zip(g) {
            *t += v as f64;
        }
    }
    let inv = 1.0 / idx.len().max(1) as f64;
    total.iter_mut().for_each(|t| *t *= inv);
    loss * inv
}

/// Feature-major `dim × n` → sample-major `n × dim`.
fn sample_major(x: &[f32], dim: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; dim * n];
    for f in 0..dim {
        for (s, &v) in x[f * n..(f + 1) * n].iter().enumerate() {
            out[s * dim + f] = v;
        }
    }
    out
}

/// AdamW state.
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl Adam {
    fn new(np: usize) -> Self {
        Adam {
            m: vec![0.0; np],
            v: vec![0.0; np],
            t: 0,
        }
    }

    fn step(&mut self, mlp: &mut Mlp, g: &[f64], cfg: &TrainConfig) {
        self.t += 1;
        let bc1 = 1.0 - (cfg.beta1 as f64).powi(self.t);
        let bc2 = 1.0 - (cfg.beta2 as f64).powi(self.t);
        let (b1, b2) = (cfg.beta1, cfg.beta2);
        let decay = 1.0 - cfg.lr * cfg.weight_decay;
        let step = (cfg.lr as f64 / bc1) as f32;
        let rbc2 = (1.0 / bc2.sqrt()) as f32;
        let mut k = 0;
        for d in &mut mlp.layers {
            for p in d.w.iter_mut().chain(d.b.iter_mut()) {
                let gk = g[k] as f32;
                let m = b1 * self.m[k] + (1.0 - b1) * gk;
                let v = b2 * self.v[k] + (1.0 - b2) * gk * gk;
                self.m[k] = m;
                self.v[k] = v;
                *p = *p * decay - step * m / (v.sqrt() * rbc2 + cfg.eps);
                k += 1;
            }
        }
    }
}

fn check_finite(x: &[f32], what: &str) -> Result<()> {
    if let Some(k) = x.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            Subject::named(what),
            format!("non-finite value at index {k}"),
        ));
    }
    Ok(())
}

fn check_len(len: usize, want: usize, what: &str) -> Result<()> {
    if len < want {
        return Err(Error::invalid(
            Subject::named(what),
            format!("has {len} values, expected at least {want}"),
        ));
    }
    Ok(())
}

/// The optimisation loop shared by both networks. `eval` computes the epoch metrics of a network.
/// `xn` and the targets of `Target::Values` arrive feature-major and are converted to sample-major
/// once here for the minibatch gathers.
#[allow(clippy::too_many_arguments)]
fn fit<P, E>(
    net: Net,
    mut mlp: Mlp,
    xn: &[f32],
    n: usize,
    target: Target<'_>,
    cfg: &TrainConfig,
    n_val: usize,
    mut eval: E,
    mut progress: P,
) -> (Mlp, TrainReport)
where
    P: FnMut(&EpochMetrics),
    E: FnMut(&Mlp) -> (String, f64, [Option<f64>; 4]),
{
    let isa = Isa::detect();
    let xs = sample_major(xn, mlp.in_dim(), n);
    let ys;
    let target = match target {
        Target::Values(y, no) => {
            ys = sample_major(y, no, n);
            Target::Values(&ys, no)
        }
        t => t,
    };
    let xs = &xs[..];
    let np = mlp.n_params();
    let mut adam = Adam::new(np);
    let mut g = vec![0.0f64; np];
    let start = Instant::now();
    let mut train_time = 0.0f64;
    let mut steps = 0;
    let mut epochs = Vec::with_capacity(cfg.epochs);
    for e in 0..cfg.epochs {
        let t0 = Instant::now();
        let perm = permutation(n, cfg.seed, e as i64);
        let mut lsum = 0.0;
        for b in perm.chunks(cfg.batch) {
            let l = batch_grad(isa, &mlp, xs, target, b, cfg.chunk, &mut g);
            adam.step(&mut mlp, &g, cfg);
            lsum += l * b.len() as f64;
            steps += 1;
        }
        train_time += t0.elapsed().as_secs_f64();
        let (set, eval_loss, m) = eval(&mlp);
        let em = EpochMetrics {
            net,
            epoch: e + 1,
            epochs: cfg.epochs,
            steps,
            train_loss: lsum / n.max(1) as f64,
            eval_set: set,
            eval_loss,
            accuracy: m[0],
            balanced_accuracy: m[1],
            mse: m[2],
            mse_zero: m[3],
            seconds: start.elapsed().as_secs_f64(),
        };
        progress(&em);
        epochs.push(em);
    }
    let report = TrainReport {
        net,
        n_train: n,
        n_val,
        config: cfg.clone(),
        epochs,
        train_seconds: train_time,
        samples_per_second: if train_time > 0.0 {
            (n * cfg.epochs) as f64 / train_time
        } else {
            0.0
        },
    };
    (mlp, report)
}

/// Generator metrics on normalised features: (loss, accuracy, balanced accuracy).
fn gen_eval(mlp: &Mlp, xn: &[f32], labels: &[u8], n: usize) -> (f64, f64, f64) {
    let mut z = vec![0.0f32; 2 * n];
    kernels::forward(mlp, xn, n, &mut z, &mut kernels::Exec::pool());
    let (mut loss, mut cm) = (0.0f64, [[0usize; 2]; 2]);
    for s in 0..n {
        let t = (z[n + s] - z[s]) as f64;
        let y = labels[s] as usize;
        let u = if y == 1 { -t } else { t };
        loss += u.max(0.0) + (-u.abs()).exp().ln_1p();
        cm[y][(t > 0.0) as usize] += 1;
    }
    let nf = n.max(1) as f64;
    let acc = (cm[0][0] + cm[1][1]) as f64 / nf;
    let recalls: Vec<f64> = (0..2)
        .filter(|&y| cm[y][0] + cm[y][1] > 0)
        .map(|y| cm[y][y] as f64 / (cm[y][0] + cm[y][1]) as f64)
        .collect();
    let bal = recalls.iter().sum::<f64>() / recalls.len().max(1) as f64;
    (loss / nf, acc, bal)
}

/// Trains the generator (5→15→5→2, softmax cross-entropy) on feature-major `5 × n` features and 0/1
/// labels. Returns the network, its input normaliser (fitted on the training data) and the report.
pub fn train_generator<P: FnMut(&EpochMetrics)>(
    x_soa: &[f32],
    labels: &[u8],
    n: usize,
    cfg: &TrainConfig,
    val: Option<(&[f32], &[u8], usize)>,
    progress: P,
) -> Result<(Mlp, Normalizer, TrainReport)> {
    cfg.validate()?;
    let dim = GENERATOR_DIMS[0];
    if n == 0 {
        return Err(Error::invalid(
            Subject::named("generator training data"),
            "no samples",
        ));
    }
    check_len(x_soa.len(), dim * n, "generator training features")?;
    check_len(labels.len(), n, "generator training labels")?;
    check_finite(&x_soa[..dim * n], "generator training features")?;
    if let Some(k) = labels[..n].iter().position(|&l| l > 1) {
        return Err(Error::invalid(
            Subject::named("generator training labels"),
            format!("label {} at sample {k} is not 0 or 1", labels[k]),
        ));
    }
    let norm = Normalizer::fit(x_soa, dim, n);
    let mut xn = x_soa[..dim * n].to_vec();
    norm.normalize_in_place(&mut xn, n);
    let valn = match val {
        Some((vx, vl, vn)) => {
            check_len(vx.len(), dim * vn, "generator validation features")?;
            check_len(vl.len(), vn, "generator validation labels")?;
            check_finite(&vx[..dim * vn], "generator validation features")?;
            let mut v = vx[..dim * vn].to_vec();
            norm.normalize_in_place(&mut v, vn);
            Some((v, &vl[..vn], vn))
        }
        None => None,
    };
    let mlp0 = Mlp::he_init(&GENERATOR_DIMS, cfg.seed);
    let labels = &labels[..n];
    let eval = |m: &Mlp| {
        let (set, (l, a, b)) = match &valn {
            Some((v, vl, vn)) => ("validation", gen_eval(m, v, vl, *vn)),
            None => ("training", gen_eval(m, &xn, labels, n)),
        };
        (set.to_string(), l, [Some(a), Some(b), None, None])
    };
    let n_val = valn.as_ref().map_or(0, |v| v.2);
    let (mlp, report) = fit(
        Net::Generator,
        mlp0,
        &xn,
        n,
        Target::Labels(labels),
        cfg,
        n_val,
        eval,
        progress,
    );
    Ok((mlp, norm, report))
}

/// Modifier metrics: (loss in normalised units, mse, mse of predicting zero) in output units.
fn mod_eval(mlp: &Mlp, xn: &[f32], y: &[f32], n: usize, on: &Normalizer) -> (f64, f64, f64) {
    let no = mlp.out_dim();
    let mut z = vec![0.0f32; no * n];
    kernels::forward(mlp, xn, n, &mut z, &mut kernels::Exec::pool());
    let (mut loss, mut mse, mut mz) = (0.0f64, 0.0f64, 0.0f64);
    for k in 0..no {
        let r = 1.0 / on.std[k];
        for s in 0..n {
            let t = y[k * n + s];
            let p = on.denormalize(k, z[k * n + s]);
            let tn = (t - on.mean[k]) * r;
            loss += ((z[k * n + s] - tn) as f64).powi(2);
            mse += ((p - t) as f64).powi(2);
            mz += (t as f64).powi(2);
        }
    }
    let d = (no * n.max(1)) as f64;
    (loss / d, mse / d, mz / d)
}

/// Trains the velocity modifier (24→30→24→12→3, mean squared error in normalised output units) on
/// feature-major `24 × n` features and `3 × n` Δv targets. Returns the network, the input normaliser,
/// the output (de)normaliser (both fitted on the training data) and the report.
pub fn train_modifier<P: FnMut(&EpochMetrics)>(
    x_soa: &[f32],
    y_soa: &[f32],
    n: usize,
    cfg: &TrainConfig,
    val: Option<(&[f32], &[f32], usize)>,
    progress: P,
) -> Result<(Mlp, Normalizer, Normalizer, TrainReport)> {
    let hidden = crate::mlp::paper_hidden();
    train_modifier_arch(
        x_soa,
        y_soa,
        n,
        ModifierArch::Paper,
        &hidden,
        cfg,
        val,
        progress,
    )
}

/// [`train_modifier`] for the given modifier inputs and hidden sizes: `arch.inputs() × n`
/// features, layer sizes [`ModifierArch::dims_with`] `hidden` (the paper's: 30, 24, 12).
#[allow(clippy::too_many_arguments)]
pub fn train_modifier_arch<P: FnMut(&EpochMetrics)>(
    x_soa: &[f32],
    y_soa: &[f32],
    n: usize,
    arch: ModifierArch,
    hidden: &[usize],
    cfg: &TrainConfig,
    val: Option<(&[f32], &[f32], usize)>,
    progress: P,
) -> Result<(Mlp, Normalizer, Normalizer, TrainReport)> {
    cfg.validate()?;
    if hidden.is_empty() || hidden.contains(&0) {
        return Err(Error::param(
            "modifier_hidden",
            format!("hidden sizes {hidden:?}: at least one layer, each at least 1 unit wide"),
        ));
    }
    let dims = arch.dims_with(hidden);
    let (din, dout) = (dims[0], dims[dims.len() - 1]);
    if n == 0 {
        return Err(Error::invalid(
            Subject::named("modifier training data"),
            "no samples",
        ));
    }
    check_len(x_soa.len(), din * n, "modifier training features")?;
    check_len(y_soa.len(), dout * n, "modifier training targets")?;
    check_finite(&x_soa[..din * n], "modifier training features")?;
    check_finite(&y_soa[..dout * n], "modifier training targets")?;
    let nin = Normalizer::fit(x_soa, din, n);
    let nout = Normalizer::fit(y_soa, dout, n);
    let mut xn = x_soa[..din * n].to_vec();
    nin.normalize_in_place(&mut xn, n);
    let mut yn = y_soa[..dout * n].to_vec();
    nout.normalize_in_place(&mut yn, n);
    let valn = match val {
        Some((vx, vy, vn)) => {
            check_len(vx.len(), din * vn, "modifier validation features")?;
            check_len(vy.len(), dout * vn, "modifier validation targets")?;
            check_finite(&vx[..din * vn], "modifier validation features")?;
            check_finite(&vy[..dout * vn], "modifier validation targets")?;
            let mut v = vx[..din * vn].to_vec();
            nin.normalize_in_place(&mut v, vn);
            Some((v, &vy[..dout * vn], vn))
        }
        None => None,
    };
    let mlp0 = Mlp::he_init(&dims, cfg.seed);
    let y_raw = &y_soa[..dout * n];
    let eval = |m: &Mlp| {
        let (set, (l, mse, mz)) = match &valn {
            Some((v, vy, vn)) => ("validation", mod_eval(m, v, vy, *vn, &nout)),
            None => ("training", mod_eval(m, &xn, y_raw, n, &nout)),
        };
        (set.to_string(), l, [None, None, Some(mse), Some(mz)])
    };
    let n_val = valn.as_ref().map_or(0, |v| v.2);
    let (mlp, report) = fit(
        Net::Modifier,
        mlp0,
        &xn,
        n,
        Target::Values(&yn, dout),
        cfg,
        n_val,
        eval,
        progress,
    );
    Ok((mlp, nin, nout, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn uniform(dim: usize, n: usize, seed: u64) -> Vec<f32> {
        let mut c = Counter::new(seed, 0, 0, Stream::Training);
        (0..dim * n).map(|_| c.uniform()).collect()
    }

    fn flat(m: &Mlp) -> Vec<f32> {
        m.layers
            .iter()
            .flat_map(|d| d.w.iter().chain(&d.b).copied())
            .collect()
    }

    fn set_flat(m: &mut Mlp, k: usize, v: f32) {
        let mut o = 0;
        for d in &mut m.layers {
            let len = d.w.len() + d.b.len();
            if k < o + len {
                let j = k - o;
                if j < d.w.len() {
                    d.w[j] = v
                } else {
                    d.b[j - d.w.len()] = v
                }
                return;
            }
            o += len;
        }
    }

    /// Samples whose hidden pre-activations are all at least `margin` away from the ReLU kink, so
    /// that a parameter perturbation of ±eps cannot switch a unit on or off (finite differences across
    /// a kink measure the kink, not the gradient).
    fn away_from_kinks(mlp: &Mlp, x: &[f32], n: usize, margin: f32) -> Vec<usize> {
        (0..n)
            .filter(|&s| {
                let mut a: Vec<f32> = (0..mlp.in_dim()).map(|f| x[f * n + s]).collect();
                for d in &mlp.layers[..mlp.layers.len() - 1] {
                    let z: Vec<f32> = (0..d.out_dim)
                        .map(|o| d.b[o] + (0..d.in_dim).map(|i| d.weight(o, i) * a[i]).sum::<f32>())
                        .collect();
                    if z.iter().any(|v| v.abs() < margin) {
                        return false;
                    }
                    a = z.iter().map(|v| v.max(0.0)).collect();
                }
                true
            })
            .collect()
    }

    /// Central finite differences of the batch loss vs the analytic gradient (through the chunked,
    /// reduced training path). Data and parameters are f32, so the check accepts
    /// |fd − g| ≤ 2e-4 + 2e-2·|g| (f32 round-off in a loss of order 1 is ~1e-7, i.e. ≤ 1e-4 after
    /// dividing by 2·eps with eps ≥ 1e-3; truncation error is O(eps²)).
    fn grad_check(mlp: &Mlp, xn: &[f32], n: usize, target: Target<'_>, eps: f32) {
        let idx = away_from_kinks(mlp, xn, n, 0.03);
        let xs = sample_major(xn, mlp.in_dim(), n);
        let ys;
        let target = match target {
            Target::Values(y, no) => {
                ys = sample_major(y, no, n);
                Target::Values(&ys, no)
            }
            t => t,
        };
        assert!(idx.len() >= 10, "only {} usable samples", idx.len());
        let np = mlp.n_params();
        let mut g = vec![0.0; np];
        // chunk 7: several chunks, one partial: the reduction path is exercised
        let _ = batch_grad(Isa::Scalar, mlp, &xs, target, &idx, 7, &mut g);
        let p0 = flat(mlp);
        let mut scratch = vec![0.0; np];
        for k in 0..np {
            let mut m = mlp.clone();
            set_flat(&mut m, k, p0[k] + eps);
            let lp = batch_grad(Isa::Scalar, &m, &xs, target, &idx, 7, &mut scratch);
            set_flat(&mut m, k, p0[k] - eps);
            let lm = batch_grad(Isa::Scalar, &m, &xs, target, &idx, 7, &mut scratch);
            let fd = (lp - lm) / (2.0 * eps as f64);
            let err = (fd - g[k]).abs();
            assert!(
                err <= 2e-4 + 2e-2 * g[k].abs(),
                "param {k}: finite difference {fd} vs backprop {}",
                g[k]
            );
        }
        assert!(g.iter().any(|v| v.abs() > 1e-3), "gradient is all ~zero");
    }

    #[test]
    fn generator_gradient_matches_finite_differences() {
        let n = 60;
        let x: Vec<f32> = uniform(5, n, 3).iter().map(|v| v * 4.0 - 2.0).collect();
        let labels: Vec<u8> = (0..n).map(|s| (x[3 * n + s] > 0.0) as u8).collect();
        let mut m = Mlp::generator(5);
        m.layers[0].b.iter_mut().for_each(|b| *b = 0.1);
        grad_check(&m, &x, n, Target::Labels(&labels), 1e-3);
    }

    #[test]
    fn modifier_gradient_matches_finite_differences() {
        let n = 80;
        let x: Vec<f32> = uniform(24, n, 4).iter().map(|v| v * 2.0 - 1.0).collect();
        let y: Vec<f32> = uniform(3, n, 5).iter().map(|v| v * 2.0 - 1.0).collect();
        let mut m = Mlp::modifier(6);
        m.layers[1].b.iter_mut().for_each(|b| *b = 0.05);
        grad_check(&m, &x, n, Target::Values(&y, 3), 2e-3);
    }

    #[test]
    fn generator_learns_a_temperature_threshold() {
        // label = temperature > 0.5, 30% positives (unbalanced on purpose: balanced accuracy matters)
        let n = 6000;
        let mut x = uniform(5, n, 11);
        for s in 0..n {
            x[3 * n + s] = x[3 * n + s] * 0.5 / 0.7; // temperature in [0, 0.714): P(>0.5) = 0.3
            x[4 * n + s] *= 3.0;
        }
        let labels: Vec<u8> = (0..n).map(|s| (x[3 * n + s] > 0.5) as u8).collect();
        let (tr, va) = split_holdout(n, 0.2, 7);
        assert_eq!(va.len(), 1200);
        let xt = gather_soa(&x, 5, n, &tr);
        let lt = gather_soa(&labels, 1, n, &tr);
        let xv = gather_soa(&x, 5, n, &va);
        let lv = gather_soa(&labels, 1, n, &va);
        let cfg = TrainConfig {
            lr: 1e-2,
            batch: 256,
            epochs: 25,
            seed: 3,
            ..TrainConfig::generator()
        };
        let mut seen = 0;
        let (mlp, norm, rep) =
            train_generator(&xt, &lt, tr.len(), &cfg, Some((&xv, &lv, va.len())), |m| {
                seen += 1;
                assert_eq!(m.epoch, seen);
            })
            .unwrap();
        assert_eq!(seen, 25);
        let last = rep.last().unwrap();
        assert_eq!(last.eval_set, "validation");
        let bal = last.balanced_accuracy.unwrap();
        assert!(bal > 0.95, "balanced accuracy {bal}");
        assert!(last.eval_loss < rep.epochs[0].eval_loss);
        assert!(rep.samples_per_second > 0.0);
        assert_eq!(rep.to_csv().lines().count(), 26);
        // the returned normaliser + network reproduce the reported validation accuracy
        let mut xvn = xv.clone();
        norm.normalize_in_place(&mut xvn, va.len());
        let (_, acc, b2) = gen_eval(&mlp, &xvn, &lv, va.len());
        assert_eq!(Some(acc), last.accuracy);
        assert_eq!(b2, bal);
    }

    #[test]
    fn modifier_learns_a_linear_map() {
        let n = 6000;
        let x: Vec<f32> = uniform(24, n, 21).iter().map(|v| v * 2.0 - 1.0).collect();
        let a: Vec<f32> = uniform(3, 24, 22).iter().map(|v| (v - 0.5) * 0.4).collect();
        let mut y = vec![0.0f32; 3 * n];
        for k in 0..3 {
            for s in 0..n {
                y[k * n + s] = (0..24).map(|f| a[k * 24 + f] * x[f * n + s]).sum::<f32>() + 0.1;
            }
        }
        let (tr, va) = split_holdout(n, 0.2, 8);
        let cfg = TrainConfig {
            lr: 3e-3,
            batch: 128,
            epochs: 20,
            seed: 4,
            ..TrainConfig::modifier()
        };
        let (xt, yt) = (gather_soa(&x, 24, n, &tr), gather_soa(&y, 3, n, &tr));
        let (xv, yv) = (gather_soa(&x, 24, n, &va), gather_soa(&y, 3, n, &va));
        let (_, _, _, rep) =
            train_modifier(&xt, &yt, tr.len(), &cfg, Some((&xv, &yv, va.len())), |_| {}).unwrap();
        let last = rep.last().unwrap();
        let (mse, mz) = (last.mse.unwrap(), last.mse_zero.unwrap());
        assert!(mse < 0.02 * mz, "mse {mse} vs predicting zero {mz}");
        // other hidden sizes: the network has them and learns the same map
        let sized = |hidden: &[usize], val| {
            train_modifier_arch(
                &xt,
                &yt,
                tr.len(),
                ModifierArch::Paper,
                hidden,
                &cfg,
                val,
                |_| {},
            )
        };
        for hidden in [&[12][..], &[16, 8]] {
            let (m, _, _, rep) = sized(hidden, Some((&xv, &yv, va.len()))).unwrap();
            let want: Vec<usize> = [&[24][..], hidden, &[3]].concat();
            assert_eq!(m.dims(), want);
            let last = rep.last().unwrap();
            let (mse, mz) = (last.mse.unwrap(), last.mse_zero.unwrap());
            assert!(
                mse < 0.02 * mz,
                "{hidden:?}: mse {mse} vs predicting zero {mz}"
            );
        }
        // no hidden layer, or one of no units: named
        for hidden in [&[][..], &[12, 0]] {
            let e = sized(hidden, None).unwrap_err().to_string();
            assert!(
                e.contains("modifier_hidden") && e.contains("at least"),
                "{e}"
            );
        }
    }

    #[test]
    fn training_is_independent_of_the_thread_count() {
        let n = 3000;
        let x = uniform(5, n, 31);
        let labels: Vec<u8> = (0..n).map(|s| (x[3 * n + s] > 0.5) as u8).collect();
        let cfg = TrainConfig {
            lr: 1e-2,
            batch: 1000,
            epochs: 3,
            chunk: 64,
            ..TrainConfig::generator()
        };
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| train_generator(&x, &labels, n, &cfg, None, |_| {}).unwrap())
        };
        let (a, na, ra) = run(1);
        let (b, nb, rb) = run(3);
        assert_eq!(a, b);
        assert_eq!(na, nb);
        assert_eq!(
            ra.epochs.last().unwrap().eval_loss,
            rb.epochs.last().unwrap().eval_loss
        );
    }

    #[test]
    fn bad_training_input_is_a_typed_error() {
        let x = vec![0.0f32; 50];
        let e = train_generator(
            &x,
            &[0, 1, 2, 0, 0, 0, 0, 0, 0, 0],
            10,
            &TrainConfig::generator(),
            None,
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("label 2 at sample 2"), "{e}");
        let e = train_generator(&x, &[0; 10], 11, &TrainConfig::generator(), None, |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("generator training features: invalid: has 50 values"),
            "{e}"
        );
        let cfg = TrainConfig {
            batch: 0,
            ..TrainConfig::modifier()
        };
        let e = train_modifier(&[0.0; 24], &[0.0; 3], 1, &cfg, None, |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("batch"), "{e}");
        let mut xm = vec![0.0f32; 24];
        xm[5] = f32::NAN;
        let e = train_modifier(&xm, &[0.0; 3], 1, &TrainConfig::modifier(), None, |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("non-finite value at index 5"), "{e}");
    }

    #[test]
    fn holdout_split_is_a_partition() {
        let (tr, va) = split_holdout(1001, 0.2, 5);
        assert_eq!(va.len(), 200);
        let mut all: Vec<usize> = tr.iter().chain(&va).copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..1001).collect::<Vec<_>>());
        assert_eq!(split_holdout(1001, 0.2, 5).1, va);
        assert_ne!(split_holdout(1001, 0.2, 6).1, va);
    }
}
