//! Divergence-free curl-noise turbulence from the counter RNG (docs/physics.md, "Wind and
//! turbulence").
//!
//! A vector potential `Ψ` is value noise on the integer lattice of `x = p·F` (`F` the frequency in
//! 1/world units): three random values in [−1, 1] per lattice point, from one SplitMix64 hash of
//! `(seed key, i, j, k, time slice)`, blended with Perlin's quintic fade `6t⁵ − 15t⁴ + 10t³` (C²).
//! The air velocity perturbation is its curl (Bridson, Hourihan & Nordenstam, "Curl-noise for
//! procedural fluid flow", SIGGRAPH 2007), computed from the interpolant's exact derivatives, so
//! `∇·u = 0` holds to rounding:
//!
//! ```text
//! u_T(p, τ) = A/N · ∇ₓ × Ψ(p·F, s),   s = τ·A·F   (one eddy turnover per lattice time step)
//! ```
//!
//! `N` normalises the RMS of one component to `A/√3` (so the RMS speed is `A`); the time axis blends
//! two lattice slices with the same fade (a blend of divergence-free fields is divergence-free).

use fireflakes_base::rng::{mix64, Counter, Stream};

/// RMS of `|∇ₓ × Ψ|` for this noise (measured over 10⁶ samples; checked by a test).
const CURL_RMS: f32 = 1.6745;

/// The turbulence of a run: amplitude (world units/s), frequency (1/world units), lattice key.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Turbulence {
    pub amplitude: f32,
    pub frequency: f32,
    key: u64,
}

#[inline(always)]
fn fade(t: f32) -> (f32, f32) {
    let t2 = t * t;
    (
        t * t2 * (t * (6.0 * t - 15.0) + 10.0),
        30.0 * t2 * (t * (t - 2.0) + 1.0),
    )
}

#[inline(always)]
fn lattice(key: u64, i: i32, j: i32, k: i32, s: i64) -> [f32; 3] {
    let h = mix64(
        key ^ (i as u32 as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ (j as u32 as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f)
            ^ (k as u32 as u64).wrapping_mul(0x1656_67b1_9e37_79f9)
            ^ (s as u64).wrapping_mul(0xd6e8_feb8_6659_fd93),
    );
    let m = (1u64 << 21) - 1;
    let u = |b: u32| ((h >> b) & m) as f32 * (2.0 / m as f32) - 1.0;
    [u(0), u(21), u(42)]
}

impl Turbulence {
    /// Turbulence of amplitude `amplitude` (world/s) and frequency `frequency` (1/world units), its
    /// lattice keyed by `seed` (`Counter(seed, 0, 0, Stream::Turbulence)`).
    pub fn new(seed: u64, amplitude: f32, frequency: f32) -> Turbulence {
        Turbulence {
            amplitude,
            frequency,
            key: Counter::new(seed, 0, 0, Stream::Turbulence).next_u64(),
        }
    }

    /// `∇ × Ψ` in lattice units at lattice position `x` on time slice `s`.
    #[inline]
    fn curl_slice(&self, x: [f32; 3], s: i64) -> [f32; 3] {
        let mut c = [0i32; 3];
        let mut w = [[0f32; 2]; 3];
        let mut dw = [[0f32; 2]; 3];
        for a in 0..3 {
            let fl = x[a].floor();
            c[a] = fl as i32;
            let (f, df) = fade(x[a] - fl);
            w[a] = [1.0 - f, f];
            dw[a] = [-df, df];
        }
        // ∂Ψ_b/∂x_a for the three components b
        let mut d = [[0f32; 3]; 3];
        for dk in 0..2 {
            for dj in 0..2 {
                for di in 0..2 {
                    let v = lattice(
                        self.key,
                        c[0].wrapping_add(di as i32),
                        c[1].wrapping_add(dj as i32),
                        c[2].wrapping_add(dk as i32),
                        s,
                    );
                    let gx = dw[0][di] * w[1][dj] * w[2][dk];
                    let gy = w[0][di] * dw[1][dj] * w[2][dk];
                    let gz = w[0][di] * w[1][dj] * dw[2][dk];
                    for b in 0..3 {
                        d[b][0] += v[b] * gx;
                        d[b][1] += v[b] * gy;
                        d[b][2] += v[b] * gz;
                    }
                }
            }
        }
        [
            d[2][1] - d[1][2], // ∂Ψz/∂y − ∂Ψy/∂z
            d[0][2] - d[2][0], // ∂Ψx/∂z − ∂Ψz/∂x
            d[1][0] - d[0][1], // ∂Ψy/∂x − ∂Ψx/∂y
        ]
    }

    /// The air velocity perturbation (world units/s) at world position `p` and time `t` (seconds).
    #[inline]
    pub fn velocity(&self, p: [f32; 3], t: f32) -> [f32; 3] {
        let f = self.frequency;
        let x = [p[0] * f, p[1] * f, p[2] * f];
        let tau = (t as f64 * (self.amplitude * f) as f64).max(-1e15);
        let s0 = tau.floor();
        let (b, _) = fade((tau - s0) as f32);
        let s0 = s0 as i64;
        let c0 = self.curl_slice(x, s0);
        let c1 = self.curl_slice(x, s0.wrapping_add(1));
        let g = self.amplitude / CURL_RMS;
        [0, 1, 2].map(|a| g * (c0[a] + (c1[a] - c0[a]) * b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn points(n: usize, seed: u64, span: f32) -> Vec<[f32; 3]> {
        let mut c = Counter::new(seed, 0, 0, Stream::Jitter);
        (0..n)
            .map(|_| [0, 1, 2].map(|_| (c.uniform() - 0.5) * span))
            .collect()
    }

    #[test]
    fn rms_speed_is_the_amplitude() {
        let t = Turbulence::new(3, 1.7, 2.0);
        let pts = points(200_000, 1, 40.0);
        let ms: f64 = pts
            .iter()
            .map(|&p| {
                let u = t.velocity(p, 0.37);
                (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) as f64
            })
            .sum::<f64>()
            / pts.len() as f64;
        let rms = ms.sqrt();
        assert!((rms / 1.7 - 1.0).abs() < 0.03, "rms {rms}");
    }

    #[test]
    fn the_field_is_divergence_free_and_not_trivially_so() {
        // central differences (over the exact f32 spacing) with Richardson extrapolation (δ, δ/2):
        // the O(δ²) error of the quintic fade's third derivatives cancels
        let t = Turbulence::new(11, 1.0, 1.0);
        let diff = |p: [f32; 3], a: usize, d: f32| -> f64 {
            let (mut lo, mut hi) = (p, p);
            lo[a] -= d;
            hi[a] += d;
            (t.velocity(hi, 0.2)[a] as f64 - t.velocity(lo, 0.2)[a] as f64)
                / (hi[a] as f64 - lo[a] as f64)
        };
        let mut worst = 0.0f64;
        let mut grad = 0.0f64;
        // points at least 2δ from the lattice faces: Ψ is C² (quintic fade), so differences of
        // u = ∇×Ψ straddling a face carry an O(δ) error from the jump of Ψ's third derivative
        let pts: Vec<[f32; 3]> = points(4000, 2, 20.0)
            .into_iter()
            .filter(|p| p.iter().all(|x| (0.05..0.95).contains(&(x - x.floor()))))
            .collect();
        assert!(pts.len() > 2000, "{}", pts.len());
        for p in &pts {
            let mut div = 0.0f64;
            for a in 0..3 {
                let g = (4.0 * diff(*p, a, 1e-2) - diff(*p, a, 2e-2)) / 3.0;
                div += g;
                grad += g.abs();
            }
            worst = worst.max(div.abs());
        }
        let mean_grad = grad / (3 * pts.len()) as f64;
        // |∂u_a/∂x_a| is of order A·F (≈ 1 here); their sum cancels to the differencing error
        assert!(mean_grad > 0.3, "{mean_grad}");
        assert!(
            worst < 1e-3 * mean_grad,
            "max |div| {worst} vs mean |∂u_a/∂x_a| {mean_grad}"
        );
        // the check can fail: the same differences of a field with divergence do not cancel
        let mut d = 0.0f64;
        for p in &pts[..50] {
            let f = |x: [f32; 3]| t.velocity(x, 0.2)[0] + 0.3 * x[0];
            let (mut lo, mut hi) = (*p, *p);
            lo[0] -= 2e-3;
            hi[0] += 2e-3;
            let g = (f(hi) as f64 - f(lo) as f64) / (hi[0] as f64 - lo[0] as f64);
            d += g - diff(*p, 0, 2e-3);
        }
        assert!((d / 50.0 - 0.3).abs() < 1e-3, "{}", d / 50.0);
    }

    #[test]
    fn the_field_is_a_pure_function_of_seed_position_and_time() {
        let a = Turbulence::new(5, 1.0, 3.0);
        let b = Turbulence::new(5, 1.0, 3.0);
        let c = Turbulence::new(6, 1.0, 3.0);
        let p = [0.3, -1.2, 4.4];
        assert_eq!(a.velocity(p, 1.0), b.velocity(p, 1.0));
        assert_ne!(a.velocity(p, 1.0), c.velocity(p, 1.0));
        assert_ne!(a.velocity(p, 1.0), a.velocity(p, 1.5));
        // continuous in time across a lattice slice (τ = t·A·F = 1 at t = 1/3)
        let u0 = a.velocity(p, 1.0 / 3.0 - 1e-4);
        let u1 = a.velocity(p, 1.0 / 3.0 + 1e-4);
        assert!(
            (0..3).all(|k| (u0[k] - u1[k]).abs() < 1e-2),
            "{u0:?} {u1:?}"
        );
    }
}
