//! Tumbling: unit quaternions `(x, y, z, w)` and the spin law (docs/physics.md, "Tumbling").
//!
//! A flake's angular velocity `Ω` relaxes towards half the local fire vorticity (the rotation rate
//! of the fluid around it: a small sphere in a viscous flow spins at `½ ∇×u`, Stokes' rotational
//! drag `T = 8πμa³(½ω − Ω)`), at the damping rate `k_s`, plus the flutter torque of a falling ash
//! plate:
//!
//! ```text
//! dΩ/dτ = k_s (½ω − Ω) + C_f² (n·v_r)(n × v_r)        n = q ẑ q⁻¹, v_r = v − u_air (ash only)
//! dq/dτ = ½ Ω ⊗ q
//! ```
//!
//! Over a frame the target is frozen, so `Ω` is integrated exactly (exponential) and `q` is
//! rotated by the mean angular velocity of the interval, then renormalised.

use fireflakes_base::math::{cross, dot, norm};

/// The identity orientation.
pub const IDENTITY: [f32; 4] = [0.0, 0.0, 0.0, 1.0];

/// Hamilton product `a ⊗ b` (apply `b`, then `a`).
#[inline]
pub fn mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    let (av, aw) = ([a[0], a[1], a[2]], a[3]);
    let (bv, bw) = ([b[0], b[1], b[2]], b[3]);
    let c = cross(av, bv);
    [
        aw * bv[0] + bw * av[0] + c[0],
        aw * bv[1] + bw * av[1] + c[1],
        aw * bv[2] + bw * av[2] + c[2],
        aw * bw - dot(av, bv),
    ]
}

/// `q v q⁻¹` for a unit quaternion.
#[inline]
pub fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let u = [q[0], q[1], q[2]];
    let t = cross(u, v);
    let t = [2.0 * t[0], 2.0 * t[1], 2.0 * t[2]];
    let c = cross(u, t);
    [
        v[0] + q[3] * t[0] + c[0],
        v[1] + q[3] * t[1] + c[1],
        v[2] + q[3] * t[2] + c[2],
    ]
}

/// `q / |q|` (the identity for a zero or non-finite quaternion).
#[inline]
pub fn normalize(q: [f32; 4]) -> [f32; 4] {
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if n2 > 0.0 && n2.is_finite() {
        let s = 1.0 / n2.sqrt();
        [q[0] * s, q[1] * s, q[2] * s, q[3] * s]
    } else {
        IDENTITY
    }
}

/// The rotation by angle `|θ|` about `θ/|θ|` (θ = Ω·Δτ, radians).
#[inline]
pub fn exp_map(theta: [f32; 3]) -> [f32; 4] {
    let a = norm(theta);
    if a < 1e-8 {
        // sin(a/2)/a → ½
        return normalize([0.5 * theta[0], 0.5 * theta[1], 0.5 * theta[2], 1.0]);
    }
    let (s, c) = (0.5 * a).sin_cos();
    let k = s / a;
    [k * theta[0], k * theta[1], k * theta[2], c]
}

/// A uniformly distributed random rotation from three uniforms in [0, 1) (Shoemake, "Uniform
/// random rotations", Graphics Gems III, 1992).
#[inline]
pub fn uniform_rotation(u1: f32, u2: f32, u3: f32) -> [f32; 4] {
    let tau = std::f32::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (s2, c2) = (tau * u2).sin_cos();
    let (s3, c3) = (tau * u3).sin_cos();
    normalize([a * s2, a * c2, b * s3, b * c3])
}

/// The flake's card normal (local +z) in world space.
#[inline]
pub fn normal(q: [f32; 4]) -> [f32; 3] {
    // rotate(q, ẑ) written out
    [
        2.0 * (q[0] * q[2] + q[3] * q[1]),
        2.0 * (q[1] * q[2] - q[3] * q[0]),
        1.0 - 2.0 * (q[0] * q[0] + q[1] * q[1]),
    ]
}

/// One interval `dt` of the spin law: `Ω` relaxes towards `target` at rate `k` with a constant
/// extra angular acceleration `torque`, exactly; `q` turns by the interval's mean `Ω`.
#[inline]
pub fn spin_step(
    q: &mut [f32; 4],
    w: &mut [f32; 3],
    target: [f32; 3],
    torque: [f32; 3],
    k: f32,
    dt: f32,
) {
    let kh = k * dt;
    let (e, phi) = if kh > 1e-4 {
        let e = (-kh).exp();
        (e, (1.0 - e) / k)
    } else {
        (1.0 - kh, dt * (1.0 - 0.5 * kh))
    };
    let mut theta = [0f32; 3];
    for a in 0..3 {
        // Ω(τ) = Ω∞ + (Ω₀ − Ω∞) e^{−kτ}, Ω∞ = target + torque/k; with k → 0: Ω₀ + torque·τ
        let (w_end, turned) = if kh > 1e-4 {
            let inf = target[a] + torque[a] / k;
            (inf + (w[a] - inf) * e, inf * dt + (w[a] - inf) * phi)
        } else {
            let acc = k * (target[a] - w[a]) + torque[a];
            (w[a] + acc * dt, w[a] * dt + 0.5 * acc * dt * dt)
        };
        w[a] = w_end;
        theta[a] = turned;
    }
    *q = normalize(mul(exp_map(theta), *q));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3], tol: f32) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
    }

    #[test]
    fn rotation_helpers_agree() {
        let q = exp_map([0.0, 0.0, std::f32::consts::FRAC_PI_2]);
        // 90° about z: x → y
        assert!(close(rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], 1e-6));
        let r = uniform_rotation(0.3, 0.7, 0.1);
        assert!(close(normal(r), rotate(r, [0.0, 0.0, 1.0]), 1e-6));
        // composition: rotate(a⊗b, v) = rotate(a, rotate(b, v))
        let a = uniform_rotation(0.9, 0.2, 0.4);
        let v = [0.3, -1.0, 2.0];
        assert!(close(rotate(mul(a, r), v), rotate(a, rotate(r, v)), 1e-5));
        assert_eq!(normalize([0.0; 4]), IDENTITY);
        assert_eq!(normalize([f32::NAN, 0.0, 0.0, 1.0]), IDENTITY);
    }

    #[test]
    fn uniform_rotations_cover_the_sphere_evenly() {
        // the mean of the rotated z axis of uniform rotations is 0, its components' variance ⅓
        let n = 20_000;
        let mut m = [0f64; 3];
        let mut v2 = [0f64; 3];
        let mut c =
            fireflakes_base::rng::Counter::new(1, 0, 0, fireflakes_base::rng::Stream::Orient);
        for _ in 0..n {
            let q = uniform_rotation(c.uniform(), c.uniform(), c.uniform());
            let z = normal(q);
            for a in 0..3 {
                m[a] += z[a] as f64;
                v2[a] += (z[a] as f64).powi(2);
            }
        }
        for a in 0..3 {
            assert!((m[a] / n as f64).abs() < 0.02, "{m:?}");
            assert!((v2[a] / n as f64 - 1.0 / 3.0).abs() < 0.02, "{v2:?}");
        }
    }

    #[test]
    fn spin_relaxes_to_the_target_and_turns_at_its_rate() {
        // Ω(τ) = Ωt + (Ω₀ − Ωt) e^{−kτ}
        let (mut q, mut w) = (IDENTITY, [0.0, 0.0, 0.0]);
        let target = [0.0, 0.0, 2.0];
        let k = 1.5;
        for _ in 0..24 {
            spin_step(&mut q, &mut w, target, [0.0; 3], k, 1.0 / 24.0);
        }
        let want = 2.0 * (1.0 - (-k).exp());
        assert!((w[2] - want).abs() < 1e-5, "{w:?} {want}");
        // angle turned = ∫Ω = 2(τ − (1 − e^{−kτ})/k)
        let ang = 2.0 * (1.0 - (1.0 - (-k).exp()) / k);
        let x = rotate(q, [1.0, 0.0, 0.0]);
        assert!((x[1].atan2(x[0]) - ang).abs() < 1e-4, "{x:?} {ang}");
        // a constant torque without damping: Ω = α τ, angle ½ α τ²
        let (mut q, mut w) = (IDENTITY, [0.0; 3]);
        for _ in 0..10 {
            spin_step(&mut q, &mut w, [0.0; 3], [0.0, 0.8, 0.0], 0.0, 0.1);
        }
        assert!((w[1] - 0.8).abs() < 1e-5);
        let z = rotate(q, [0.0, 0.0, 1.0]);
        assert!((z[0].atan2(z[2]) - 0.4).abs() < 1e-4, "{z:?}");
    }
}
