//! Multilayer perceptrons: a stack of [`Dense`] layers with ReLU between them (none after the last).

use fireflakes_base::rng::{Counter, Stream};

/// Generator architecture: (vx, vy, vz, temperature, density) → 2 logits (not born, born).
pub const GENERATOR_DIMS: [usize; 4] = [5, 15, 5, 2];
/// Velocity modifier architecture: 7×3 stencil velocities + 3 flake velocity → Δv.
pub const MODIFIER_DIMS: [usize; 5] = [24, 30, 24, 12, 3];

/// The paper's hidden sizes of the velocity modifier (30, 24, 12): what `train` uses unless told
/// otherwise (`--modifier-hidden`).
pub fn paper_hidden() -> Vec<usize> {
    MODIFIER_DIMS[1..MODIFIER_DIMS.len() - 1].to_vec()
}

/// One fully connected layer, `y = W·x + b`, in PyTorch `nn.Linear` layout: `w` is `out_dim × in_dim`
/// row-major (`w[o * in_dim + i]`).
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub in_dim: usize,
    pub out_dim: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl Dense {
    /// A zero layer.
    pub fn zeros(in_dim: usize, out_dim: usize) -> Self {
        Dense {
            in_dim,
            out_dim,
            w: vec![0.0; in_dim * out_dim],
            b: vec![0.0; out_dim],
        }
    }

    /// Weight of output `o` from input `i`.
    #[inline]
    pub fn weight(&self, o: usize, i: usize) -> f32 {
        self.w[o * self.in_dim + i]
    }

    /// Number of multiply-adds per sample.
    pub fn macs(&self) -> usize {
        self.in_dim * self.out_dim
    }
}

/// A multilayer perceptron: `layers[0]` first; ReLU after every layer but the last.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

impl Mlp {
    /// He/Kaiming-normal initialisation (`w ~ N(0, 2/in_dim)`, `b = 0`), a pure function of `seed`
    /// and the architecture. Each layer `l` draws from `Counter::new(seed, l, tag, Stream::Training)`
    /// where `tag` identifies the architecture, so generator and modifier never share numbers.
    pub fn he_init(dims: &[usize], seed: u64) -> Self {
        assert!(
            dims.len() >= 2,
            "an MLP needs at least an input and an output size"
        );
        let tag = dims.iter().fold(0x4d4c_5000u64, |h, &d| {
            fireflakes_base::rng::mix64(h ^ d as u64)
        });
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(l, d)| {
                let (i, o) = (d[0], d[1]);
                let mut c = Counter::new(seed, l as i64, tag, Stream::Training);
                let sd = (2.0 / i as f64).sqrt() as f32;
                Dense {
                    in_dim: i,
                    out_dim: o,
                    w: (0..i * o).map(|_| c.normal() * sd).collect(),
                    b: vec![0.0; o],
                }
            })
            .collect();
        Mlp { layers }
    }

    /// The generator with He initialisation.
    pub fn generator(seed: u64) -> Self {
        Self::he_init(&GENERATOR_DIMS, seed)
    }

    /// The velocity modifier with He initialisation.
    pub fn modifier(seed: u64) -> Self {
        Self::he_init(&MODIFIER_DIMS, seed)
    }

    /// Layer sizes, input first: `[in, h1, …, out]`.
    pub fn dims(&self) -> Vec<usize> {
        let mut d = Vec::with_capacity(self.layers.len() + 1);
        if let Some(f) = self.layers.first() {
            d.push(f.in_dim);
        }
        d.extend(self.layers.iter().map(|l| l.out_dim));
        d
    }

    /// The architecture string `"5-15-5-2"`.
    pub fn arch(&self) -> String {
        dims_to_arch(&self.dims())
    }

    pub fn in_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.in_dim)
    }

    pub fn out_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out_dim)
    }

    /// The widest layer (input included): the activation buffers are sized by it.
    pub fn max_width(&self) -> usize {
        self.dims().into_iter().max().unwrap_or(0)
    }

    /// Multiply-adds per sample (FLOPs per sample = 2 × this).
    pub fn macs(&self) -> usize {
        self.layers.iter().map(Dense::macs).sum()
    }

    /// Number of trainable parameters.
    pub fn n_params(&self) -> usize {
        self.layers.iter().map(|l| l.w.len() + l.b.len()).sum()
    }

    /// Checks that consecutive layers connect and that buffers have the right lengths and values are
    /// finite; the message says what is wrong (the caller names the network and the file).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.layers.is_empty() {
            return Err("network has no layers".into());
        }
        for (l, d) in self.layers.iter().enumerate() {
            if d.in_dim == 0 || d.out_dim == 0 {
                return Err(format!("layer {l} has a zero dimension"));
            }
            if d.w.len() != d.in_dim * d.out_dim || d.b.len() != d.out_dim {
                return Err(format!(
                    "layer {l}: weight has {} values and bias {} for {}→{}",
                    d.w.len(),
                    d.b.len(),
                    d.in_dim,
                    d.out_dim
                ));
            }
            if l > 0 && self.layers[l - 1].out_dim != d.in_dim {
                return Err(format!(
                    "layer {l} takes {} inputs but layer {} gives {}",
                    d.in_dim,
                    l - 1,
                    self.layers[l - 1].out_dim
                ));
            }
            if d.w.iter().chain(&d.b).any(|v| !v.is_finite()) {
                return Err(format!("layer {l} has non-finite parameters"));
            }
        }
        Ok(())
    }

    /// Forward pass of one sample (sample-major, scalar). A readable reference for tests; the batched
    /// kernels in [`crate::kernels`] compute the same sums in the same order.
    pub fn forward_one(&self, x: &[f32]) -> Vec<f32> {
        let mut a = x.to_vec();
        let last = self.layers.len().saturating_sub(1);
        for (l, d) in self.layers.iter().enumerate() {
            let mut y = vec![0.0f32; d.out_dim];
            for (o, yo) in y.iter_mut().enumerate() {
                let mut acc = d.b[o];
                for (i, &ai) in a.iter().enumerate() {
                    acc += d.weight(o, i) * ai;
                }
                *yo = if l < last { acc.max(0.0) } else { acc };
            }
            a = y;
        }
        a
    }
}

/// `[5, 15, 5, 2]` → `"5-15-5-2"`.
pub fn dims_to_arch(d: &[usize]) -> String {
    d.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join("-")
}

/// `"5-15-5-2"` → `[5, 15, 5, 2]`.
pub fn arch_to_dims(s: &str) -> Option<Vec<usize>> {
    let d: Option<Vec<usize>> = s.split('-').map(|p| p.trim().parse().ok()).collect();
    d.filter(|d| d.len() >= 2 && d.iter().all(|&x| x > 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn he_init_is_deterministic_and_has_the_right_scale() {
        let a = Mlp::modifier(3);
        assert_eq!(a, Mlp::modifier(3));
        assert_ne!(a, Mlp::modifier(4));
        assert_eq!(a.dims(), MODIFIER_DIMS.to_vec());
        assert_eq!(a.arch(), "24-30-24-12-3");
        assert_eq!(a.macs(), 24 * 30 + 30 * 24 + 24 * 12 + 12 * 3);
        // layer 0: 720 weights with variance 2/24
        let w = &a.layers[0].w;
        let var = w.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / w.len() as f64;
        assert!((var - 2.0 / 24.0).abs() < 0.015, "var {var}");
        a.validate().unwrap();
        let g = Mlp::generator(3);
        assert_eq!(g.dims(), GENERATOR_DIMS.to_vec());
        assert_ne!(g.layers[0].w[..5], a.layers[0].w[..5]);
    }

    #[test]
    fn forward_one_matches_a_hand_computed_network() {
        // 2→2→1: h = relu([1 -1; 2 0.5]·x + [0, -1]); y = [3, -2]·h + 0.5
        let m = Mlp {
            layers: vec![
                Dense {
                    in_dim: 2,
                    out_dim: 2,
                    w: vec![1.0, -1.0, 2.0, 0.5],
                    b: vec![0.0, -1.0],
                },
                Dense {
                    in_dim: 2,
                    out_dim: 1,
                    w: vec![3.0, -2.0],
                    b: vec![0.5],
                },
            ],
        };
        // x = (1, 2): h = relu(-1, 2+1-1=2) = (0, 2); y = -4 + 0.5
        assert_eq!(m.forward_one(&[1.0, 2.0]), vec![-3.5]);
        // x = (3, 0): h = (3, 5); y = 9 - 10 + 0.5
        assert_eq!(m.forward_one(&[3.0, 0.0]), vec![-0.5]);
    }

    #[test]
    fn validate_rejects_disconnected_layers() {
        let mut m = Mlp::generator(1);
        m.layers[1] = Dense::zeros(14, 5);
        let e = m.validate().unwrap_err();
        assert!(e.contains("layer 1 takes 14 inputs"), "{e}");
        assert_eq!(arch_to_dims("5-15-5-2"), Some(vec![5, 15, 5, 2]));
        assert_eq!(arch_to_dims("5-x-2"), None);
        assert_eq!(arch_to_dims("5"), None);
    }
}
