//! Inference: one entry point, [`Model::infer`]. What is computed is the [`Head`] (p(born), the birth
//! logit margin, or Δv); where the features come from is a [`Features`] source (a feature-major
//! array, or a closure that writes each tile's raw features straight into the kernel's buffer, so
//! no feature array is ever built); how it runs is the [`Exec`] context (kernel path, calling
//! thread with its scratch or the rayon pool).
//!
//! Results depend only on the path, never on the tiling, the threads or the source: a sample's
//! features are normalised with the same `(x − mean) · (1/std)` and go through the same arithmetic
//! wherever it sits.

use super::{Model, Normalizer};
use crate::kernels::{self, Exec};
use crate::mlp::Mlp;

/// What [`Model::infer`] computes; output rows are feature-major (`out[k * n + s]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// p(born) = `softmax(logits)[1]` = 1 / (1 + exp(l0 − l1)) of the generator (features: vx, vy,
    /// vz in voxels/frame, temperature, density); 1 row.
    BirthProbability,
    /// The generator's logit margin `l1 − l0` (p(born) > t ⇔ margin > ln(t / (1 − t)); no `exp`);
    /// 1 row.
    BirthLogit,
    /// The modifier's Δv in voxels/frame (features: the fire velocity at the stencil points centre,
    /// −x, +x, −y, +y, −z, +z, then the flake velocity; voxels/frame); 3 rows.
    DeltaV,
}

impl Head {
    /// Output rows.
    pub fn rows(self) -> usize {
        match self {
            Head::BirthProbability | Head::BirthLogit => 1,
            Head::DeltaV => 3,
        }
    }

    fn net(self, m: &Model) -> (&Mlp, &Normalizer) {
        match self {
            Head::BirthProbability | Head::BirthLogit => (&m.generator, &m.gen_norm),
            Head::DeltaV => (&m.modifier, &m.mod_in_norm),
        }
    }
}

/// A source of raw (un-normalised) features, written tile by tile.
pub trait Features: Sync {
    /// Writes the raw features of samples `t0..t0+c`: feature `f` of sample `t0 + j` at
    /// `buf[f * stride + j]`; `buf` holds exactly `dim × stride` values (`dim` = the network's
    /// inputs). May be called from several threads at once (for different tiles).
    fn fill(&self, t0: usize, c: usize, buf: &mut [f32], stride: usize);

    /// [`Features::fill`], then `norm` applied (sources may fuse the two).
    fn fill_normalized(
        &self,
        norm: &Normalizer,
        t0: usize,
        c: usize,
        buf: &mut [f32],
        stride: usize,
    ) {
        self.fill(t0, c, buf, stride);
        norm.normalize_tile(buf, stride, c);
    }

    /// Panics unless the source holds `n` samples of `dim` features (when it can tell).
    fn check(&self, dim: usize, n: usize) {
        let _ = (dim, n);
    }
}

impl<F> Features for F
where
    F: Fn(usize, usize, &mut [f32], usize) + Sync,
{
    fn fill(&self, t0: usize, c: usize, buf: &mut [f32], stride: usize) {
        self(t0, c, buf, stride)
    }
}

/// Feature-major samples `x[f * n + s]`.
#[derive(Clone, Copy, Debug)]
pub struct Soa<'a> {
    pub x: &'a [f32],
    pub n: usize,
}

impl<'a> Soa<'a> {
    pub fn new(x: &'a [f32], n: usize) -> Self {
        Soa { x, n }
    }
}

impl Features for Soa<'_> {
    fn fill(&self, t0: usize, c: usize, buf: &mut [f32], stride: usize) {
        for f in 0..buf.len() / stride {
            let src = &self.x[f * self.n + t0..f * self.n + t0 + c];
            buf[f * stride..f * stride + c].copy_from_slice(src);
        }
    }

    fn fill_normalized(
        &self,
        norm: &Normalizer,
        t0: usize,
        c: usize,
        buf: &mut [f32],
        stride: usize,
    ) {
        kernels::prefetch_ahead(self.x, self.n, norm.dim(), t0, stride);
        norm.normalize_cols(self.x, self.n, t0, c, buf, stride);
    }

    fn check(&self, dim: usize, n: usize) {
        assert_eq!(self.n, n, "features hold {} samples, asked for {n}", self.n);
        assert!(
            self.x.len() >= dim * n,
            "features have {} values, need {dim}×{n}",
            self.x.len()
        );
    }
}

impl Model {
    /// Runs `head` on `n` samples from `x` into `out` (`head.rows() × n`, feature-major) with the
    /// path and threads of `exec`. Panics if `out` is too short, `x` cannot hold `n` samples or the
    /// path is not available on this CPU.
    pub fn infer(&self, head: Head, n: usize, x: &impl Features, out: &mut [f32], exec: &mut Exec) {
        let (mlp, norm) = head.net(self);
        let dim = mlp.in_dim();
        x.check(dim, n);
        let isa = exec.isa;
        assert!(
            isa.is_available(),
            "{} is not available on this CPU",
            isa.name()
        );
        let on = &self.mod_out_norm;
        // the AMX form of the network, packed (or found in this thread's cache) once per call
        let net = kernels::packed_for(isa, mlp);
        exec.drive(
            n,
            mlp.max_width(),
            head.rows(),
            out,
            false,
            |sc, t0, c, _| {
                let t = sc.tile();
                x.fill_normalized(norm, t0, c, &mut sc.input()[..dim * t], t);
                sc.run_with(isa, mlp, net.as_deref(), None, None, c);
            },
            |k, o, t, dst| {
                let c = dst.len();
                match head {
                    Head::BirthProbability | Head::BirthLogit => {
                        let (l0, l1) = (&o[..c], &o[t..t + c]);
                        for ((d, &a), &b) in dst.iter_mut().zip(l0).zip(l1) {
                            let z = b - a;
                            *d = if head == Head::BirthLogit {
                                z
                            } else {
                                1.0 / (1.0 + (-z).exp())
                            };
                        }
                    }
                    Head::DeltaV => {
                        let (m, s) = (on.mean[k], on.std[k]);
                        for (d, &y) in dst.iter_mut().zip(&o[k * t..k * t + c]) {
                            *d = y * s + m;
                        }
                    }
                }
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing::{features, trained_looking};
    use super::*;
    use crate::kernels::{Isa, Scratch};

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn every_execution_and_source_gives_the_same_bits() {
        let m = trained_looking(5);
        let n = 777;
        let (xg, xm) = (features(5, n, 1), features(24, n, 2));
        for isa in Isa::available() {
            for (head, x, dim) in [
                (Head::BirthProbability, &xg, 5),
                (Head::BirthLogit, &xg, 5),
                (Head::DeltaV, &xm, 24),
            ] {
                let rows = head.rows();
                let mut want = vec![0.0; rows * n];
                let mut sc = m.scratch();
                m.infer(
                    head,
                    n,
                    &Soa::new(x, n),
                    &mut want,
                    &mut Exec::caller(&mut sc).with_isa(isa),
                );
                let fill = |t0: usize, c: usize, buf: &mut [f32], t: usize| {
                    for f in 0..dim {
                        buf[f * t..f * t + c].copy_from_slice(&x[f * n + t0..f * n + t0 + c]);
                    }
                };
                for pool in [false, true] {
                    for tile in [16, 128, 512] {
                        let mut sc = Scratch::new(30, tile);
                        let mut exec = if pool {
                            Exec::pool().with_isa(isa)
                        } else {
                            Exec::caller(&mut sc).with_isa(isa)
                        };
                        let mut a = vec![f32::NAN; rows * n];
                        m.infer(head, n, &Soa::new(x, n), &mut a, &mut exec);
                        assert_eq!(bits(&a), bits(&want), "{isa:?} {head:?} pool {pool}");
                        let mut b = vec![f32::NAN; rows * n];
                        m.infer(head, n, &fill, &mut b, &mut exec);
                        assert_eq!(bits(&b), bits(&want), "{isa:?} {head:?} fill pool {pool}");
                    }
                }
            }
        }
    }

    #[test]
    fn heads_equal_a_per_sample_reference() {
        let m = trained_looking(6);
        let n = 131;
        let (xg, xm) = (features(5, n, 3), features(24, n, 4));
        let mut sc = m.scratch();
        let mut p = vec![0.0; n];
        let mut lg = vec![0.0; n];
        let mut dv = vec![0.0; 3 * n];
        let mut scalar = Exec::caller(&mut sc).with_isa(Isa::Scalar);
        m.infer(
            Head::BirthProbability,
            n,
            &Soa::new(&xg, n),
            &mut p,
            &mut scalar,
        );
        m.infer(Head::DeltaV, n, &Soa::new(&xm, n), &mut dv, &mut scalar);
        m.infer(
            Head::BirthLogit,
            n,
            &Soa::new(&xg, n),
            &mut lg,
            &mut Exec::pool(),
        );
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
        for head in [Head::BirthProbability, Head::DeltaV] {
            m.infer(
                head,
                0,
                &Soa::new(&[], 0),
                &mut none,
                &mut Exec::caller(&mut sc),
            );
            m.infer(head, 0, &Soa::new(&[], 0), &mut none, &mut Exec::pool());
        }
        let xg = features(5, 1, 11);
        let mut p = [f32::NAN];
        m.infer(
            Head::BirthProbability,
            1,
            &Soa::new(&xg, 1),
            &mut p,
            &mut Exec::caller(&mut sc),
        );
        let f: Vec<f32> = (0..5)
            .map(|k| (xg[k] - m.gen_norm.mean[k]) * (1.0 / m.gen_norm.std[k]))
            .collect();
        let l = m.generator.forward_one(&f);
        let want = 1.0 / (1.0 + ((l[0] - l[1]) as f64).exp());
        assert!((p[0] as f64 - want).abs() < 1e-6, "{} vs {want}", p[0]);
    }

    #[test]
    #[should_panic(expected = "features have 10 values, need 5×3")]
    fn a_short_feature_array_is_refused() {
        let m = trained_looking(1);
        let mut out = vec![0.0; 3];
        m.infer(
            Head::BirthProbability,
            3,
            &Soa::new(&[0.0; 10], 3),
            &mut out,
            &mut Exec::pool(),
        );
    }
}
