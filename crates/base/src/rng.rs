//! Counter-based random numbers.
//!
//! Every random decision is a pure function of `(seed, frame, entity id, stream)`, so results do not
//! depend on thread count, scheduling or on where a run was split into chunks. There is no mutable
//! generator shared between voxels or flakes: each one derives its own [`Counter`].

/// The SplitMix64 finaliser: a bijective 64-bit mixer with good avalanche.
#[inline(always)]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Streams keep independent decisions about the same entity apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Physics birth: the birth-chance test per voxel.
    Birth = 1,
    /// Jitter of a born flake's position inside its voxel.
    Jitter = 2,
    /// The artist's `th_random` thinning test.
    Amount = 3,
    /// Per-flake attributes drawn at birth (size, lifetime).
    Attributes = 4,
    /// Scene generators (fire solver sources).
    Scene = 5,
    /// Dataset sampling and training shuffles.
    Training = 6,
    /// A born flake's initial orientation (tumbling).
    Orient = 7,
    /// The lattice values of the curl-noise turbulence.
    Turbulence = 8,
}

/// A counter-based generator for one `(seed, frame, id, stream)` key.
#[derive(Clone, Debug)]
pub struct Counter {
    key: u64,
    ctr: u64,
}

impl Counter {
    #[inline]
    pub fn new(seed: u64, frame: i64, id: u64, stream: Stream) -> Self {
        let k = mix64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let k = mix64(k ^ (frame as u64).wrapping_mul(0xd1b5_4a32_d192_ed03));
        let k = mix64(k ^ id.wrapping_mul(0xaef1_7502_108e_f2d9));
        let k = mix64(k ^ (stream as u64).wrapping_mul(0x2545_f491_4f6c_dd1d));
        Counter { key: k, ctr: 0 }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.ctr = self.ctr.wrapping_add(1);
        mix64(self.key ^ mix64(self.ctr.wrapping_mul(0x9e37_79b9_7f4a_7c15)))
    }

    /// Uniform in `[0, 1)` with 24 bits of precision (every value exactly representable as f32).
    #[inline]
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform in `[0, 1)` with 53 bits.
    #[inline]
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A standard normal deviate (Box–Muller).
    #[inline]
    pub fn normal(&mut self) -> f32 {
        let u1 = 1.0 - self.uniform_f64();
        let u2 = self.uniform_f64();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_key_same_numbers_different_key_different_numbers() {
        let a: Vec<u64> = (0..4)
            .map({
                let mut c = Counter::new(7, 3, 11, Stream::Birth);
                move |_| c.next_u64()
            })
            .collect();
        let mut c = Counter::new(7, 3, 11, Stream::Birth);
        let b: Vec<u64> = (0..4).map(|_| c.next_u64()).collect();
        assert_eq!(a, b);
        let mut d = Counter::new(7, 3, 12, Stream::Birth);
        assert_ne!(a[0], d.next_u64());
        let mut e = Counter::new(7, 3, 11, Stream::Jitter);
        assert_ne!(a[0], e.next_u64());
        let mut f = Counter::new(7, -3, 11, Stream::Birth);
        assert_ne!(a[0], f.next_u64());
    }

    #[test]
    fn uniform_is_in_range_and_has_the_right_mean() {
        let mut c = Counter::new(1, 0, 0, Stream::Birth);
        let n = 200_000;
        let mut sum = 0.0f64;
        for _ in 0..n {
            let u = c.uniform();
            assert!((0.0..1.0).contains(&u));
            sum += u as f64;
        }
        let mean = sum / n as f64;
        // standard error of the mean is 1/sqrt(12 n) ~ 0.00065
        assert!((mean - 0.5).abs() < 0.004, "mean {mean}");
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut c = Counter::new(2, 0, 0, Stream::Jitter);
        let n = 100_000;
        let xs: Vec<f64> = (0..n).map(|_| c.normal() as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((var - 1.0).abs() < 0.03, "var {var}");
    }
}
