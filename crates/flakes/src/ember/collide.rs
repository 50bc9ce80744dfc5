//! Collisions with a signed distance field (docs/physics.md, "Collisions").
//!
//! The obstacle is a level set / SDF grid (negative inside; Houdini's collision SDF, an OpenVDB
//! level set), static or one grid per frame. After every substep of either method a flake that
//! ended inside, or whose substep segment crossed the surface, is put back outside and its velocity
//! relative to the surface is reflected:
//!
//! ```text
//! n = ∇φ/|∇φ|,  V_n = −∂φ/∂τ (the surface's normal speed, from the previous frame's grid)
//! v_r = v − V_n n,  v_n = v_r·n < 0 (approaching),  v_t = v_r − v_n n
//! v' = V_n n − e v_n n + v_t · max(0, 1 − μ (1 + e) |v_n| / |v_t|)     (Coulomb impulse friction)
//! --stick:  v' = V_n n and the flake stays stuck (moves with the surface's normal speed)
//! ```
//!
//! Crossing test: if `φ(p₁) ≥ |p₁ − p₀|` the whole segment lies in the empty ball around `p₁`;
//! otherwise the segment is sphere-traced from `p₀`. A flake is never left inside: up to four
//! Newton projections `p ← p + (m − φ) n` (margin `m` = 10⁻³ SDF voxels), then the substep's start
//! point if that is outside, else the flake is marked dead.

use super::grid::WorldGrid;
use fireflakes_base::flakes::state;
use fireflakes_base::math::{above, at_least, dot, norm, sub};
use serde::{Deserialize, Serialize};

/// The collision response (`--bounce`, `--friction`, `--stick`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CollisionParams {
    /// Restitution `e` in [0, 1] of the normal velocity.
    pub bounce: f32,
    /// Coulomb friction coefficient `μ ≥ 0` of the tangential velocity.
    pub friction: f32,
    /// Flakes that touch the surface stay on it.
    pub stick: bool,
}

impl Default for CollisionParams {
    fn default() -> Self {
        CollisionParams {
            bounce: 0.3,
            friction: 0.2,
            stick: false,
        }
    }
}

/// The obstacle of one frame.
#[derive(Clone, Copy, Debug)]
pub struct Collider<'a> {
    pub sdf: &'a WorldGrid,
    /// The previous frame's grid of a moving obstacle (its normal speed); `None`: static.
    pub prev: Option<&'a WorldGrid>,
    /// Seconds between `prev` and `sdf`.
    pub dt: f32,
    pub params: CollisionParams,
    margin: f32,
}

impl<'a> Collider<'a> {
    pub fn new(
        sdf: &'a WorldGrid,
        prev: Option<&'a WorldGrid>,
        dt: f32,
        params: CollisionParams,
    ) -> Self {
        Collider {
            sdf,
            prev,
            dt,
            params,
            margin: 1e-3 * sdf.voxel_size(),
        }
    }

    /// Whether `p` is inside (φ < 0).
    #[inline]
    pub fn inside(&self, p: [f32; 3]) -> bool {
        !at_least(self.sdf.sample(p), 0.0)
    }

    /// The surface's normal speed at `p` (world units/s along the outward normal).
    #[inline]
    fn normal_speed(&self, p: [f32; 3], phi: f32) -> f32 {
        match self.prev {
            Some(g) if self.dt > 0.0 => {
                let v = -(phi - g.sample(p)) / self.dt;
                if v.is_finite() {
                    v
                } else {
                    0.0
                }
            }
            _ => 0.0,
        }
    }

    /// Push `p` out along the gradient until φ ≥ margin (≤ 4 steps); whether it is outside.
    #[inline]
    fn project_out(&self, p: &mut [f32; 3]) -> bool {
        for _ in 0..4 {
            let (phi, g) = self.sdf.sample_grad(*p);
            if phi >= self.margin {
                return true;
            }
            let gn = norm(g);
            if !(gn > 1e-12 && phi.is_finite()) {
                break;
            }
            // for |∇φ| ≠ 1 (not an exact distance) a Newton step on φ along ∇φ
            let s = (2.0 * self.margin - phi) / (gn * gn);
            for a in 0..3 {
                p[a] += s * g[a];
            }
        }
        self.sdf.sample(*p) >= 0.0
    }

    /// The first point of the segment `p0 → p1` within the margin of the surface (sphere tracing,
    /// at most 32 steps), or `None` if the segment stays outside.
    #[inline]
    fn trace(&self, p0: [f32; 3], p1: [f32; 3]) -> Option<[f32; 3]> {
        let d = sub(p1, p0);
        let len = norm(d);
        if !above(len, 0.0) {
            return None;
        }
        let dir = [d[0] / len, d[1] / len, d[2] / len];
        let step_min = 0.05 * self.sdf.voxel_size();
        let mut t = 0.0f32;
        for _ in 0..32 {
            let x = [p0[0] + t * dir[0], p0[1] + t * dir[1], p0[2] + t * dir[2]];
            let phi = self.sdf.sample(x);
            if !at_least(phi, self.margin) {
                return Some(x);
            }
            if t >= len {
                return None;
            }
            t = (t + phi.max(step_min)).min(len);
        }
        // not resolved in 32 steps: check the end point only
        let phi = self.sdf.sample(p1);
        (!at_least(phi, self.margin)).then_some(p1)
    }

    /// Resolve one flake after a substep of length `h` that moved it from `p0` to `p` with
    /// velocity `v`; `st` holds its [`state`] bits (STUCK is set by `--stick`, DEAD when it cannot
    /// be placed outside). Returns whether the flake touched the surface.
    #[inline]
    pub fn resolve(
        &self,
        h: f32,
        p0: [f32; 3],
        p: &mut [f32; 3],
        v: &mut [f32; 3],
        st: &mut u8,
    ) -> bool {
        if *st & state::STUCK != 0 {
            // a stuck flake moves with the surface's normal speed only
            let (phi0, g0) = self.sdf.sample_grad(p0);
            let n = unit(g0);
            let vn = self.normal_speed(p0, phi0);
            *v = [vn * n[0], vn * n[1], vn * n[2]];
            *p = [p0[0] + h * v[0], p0[1] + h * v[1], p0[2] + h * v[2]];
            if !self.project_out(p) {
                *p = p0;
                if !self.project_out(p) {
                    *st |= state::DEAD;
                }
            }
            return true;
        }
        let phi1 = self.sdf.sample(*p);
        let moved = norm(sub(*p, p0));
        if phi1 >= self.margin && phi1 >= moved {
            return false;
        }
        let mut c = if phi1 >= self.margin {
            // p is outside but the segment may cross a thin part of the obstacle
            match self.trace(p0, *p) {
                Some(x) => x,
                None => return false,
            }
        } else {
            *p
        };
        if !self.project_out(&mut c) {
            c = p0;
            if !self.project_out(&mut c) {
                *st |= state::DEAD;
                return true;
            }
        }
        *p = c;
        let (phi, g) = self.sdf.sample_grad(c);
        let n = unit(g);
        let vs = self.normal_speed(c, phi);
        let cp = &self.params;
        if cp.stick {
            *v = [vs * n[0], vs * n[1], vs * n[2]];
            *st |= state::STUCK;
            return true;
        }
        let vr = [v[0] - vs * n[0], v[1] - vs * n[1], v[2] - vs * n[2]];
        let vn = dot(vr, n);
        if vn < 0.0 {
            let vt = [vr[0] - vn * n[0], vr[1] - vn * n[1], vr[2] - vn * n[2]];
            let vtn = norm(vt);
            let keep = if vtn > 0.0 {
                (1.0 - cp.friction * (1.0 + cp.bounce) * (-vn) / vtn).max(0.0)
            } else {
                0.0
            };
            let out = vs - cp.bounce * vn;
            *v = [0, 1, 2].map(|a| out * n[a] + keep * vt[a]);
        }
        true
    }
}

/// The `state` column split like the flake columns (`chunk` flakes per item; `None` items when the
/// column is not tracked), for zipping with `par_chunks_mut` in the advectors' loops.
pub fn state_chunks(state: Option<&mut [u8]>, n: usize, chunk: usize) -> Vec<Option<&mut [u8]>> {
    match state {
        Some(s) => s.chunks_mut(chunk).map(Some).collect(),
        None => (0..n.div_ceil(chunk)).map(|_| None).collect(),
    }
}

#[inline]
fn unit(g: [f32; 3]) -> [f32; 3] {
    let n = norm(g);
    if n > 1e-12 && n.is_finite() {
        [g[0] / n, g[1] / n, g[2] / n]
    } else {
        [0.0, 1.0, 0.0]
    }
}

#[cfg(test)]
mod tests {
    use super::super::grid::Outside;
    use super::*;

    fn plane(y0: f32) -> WorldGrid {
        // φ = y − y0 on [-1, 1]³, h = 0.1
        WorldGrid::from_fn(
            "plane",
            [21, 21, 21],
            0.1,
            [-1.0; 3],
            Outside::Distance,
            |p| p[1] - y0,
        )
        .unwrap()
    }

    #[test]
    fn a_flake_hitting_a_plane_bounces_with_the_restitution_and_never_ends_inside() {
        let g = plane(0.0);
        for (e, mu) in [(0.5, 0.0), (0.0, 0.0), (1.0, 0.0), (0.4, 0.3)] {
            let c = Collider::new(
                &g,
                None,
                1.0 / 24.0,
                CollisionParams {
                    bounce: e,
                    friction: mu,
                    stick: false,
                },
            );
            // ballistic flake falling at (1, −2, 0.5) from y = 0.3, 1/96 s steps
            let (mut p, mut v, mut st) = ([0.1f32, 0.3, -0.2], [1.0f32, -2.0, 0.5], 0u8);
            let h = 1.0 / 96.0;
            let mut hits = 0;
            for _ in 0..40 {
                let p0 = p;
                for a in 0..3 {
                    p[a] += v[a] * h;
                }
                let before = v;
                if c.resolve(h, p0, &mut p, &mut v, &mut st) && before[1] < 0.0 {
                    hits += 1;
                    // normal velocity reflected with restitution e
                    assert!((v[1] - e * 2.0).abs() < 1e-5, "e {e}: {v:?}");
                    // tangential: reduced by μ(1+e)|v_n| (Coulomb), direction kept
                    let vt0 = (1.0f32 + 0.25).sqrt();
                    let keep = (1.0 - mu * (1.0 + e) * 2.0 / vt0).max(0.0);
                    assert!((v[0] - keep).abs() < 1e-5 && (v[2] - 0.5 * keep).abs() < 1e-5);
                }
                assert!(g.sample(p) >= 0.0, "inside at {p:?}");
                assert_eq!(st, 0);
            }
            assert_eq!(hits, 1, "e {e}");
        }
    }

    #[test]
    fn fast_flakes_do_not_tunnel_through_a_thin_wall() {
        // a slab |y| < 0.05 (one voxel thick at h = 0.1)
        let g = WorldGrid::from_fn(
            "slab",
            [21, 21, 21],
            0.1,
            [-1.0; 3],
            Outside::Distance,
            |p| p[1].abs() - 0.05,
        )
        .unwrap();
        let c = Collider::new(&g, None, 0.1, CollisionParams::default());
        let (p0, mut p, mut v, mut st) = (
            [0.0f32, 0.5, 0.0],
            [0.0f32, -0.5, 0.0],
            [0.0, -10.0, 0.0],
            0,
        );
        assert!(g.sample(p) >= 0.0, "the end point alone is outside");
        assert!(c.resolve(0.1, p0, &mut p, &mut v, &mut st));
        assert!(p[1] > 0.0 && g.sample(p) >= 0.0, "{p:?}");
        assert!(v[1] > 0.0, "bounced: {v:?}");
    }

    #[test]
    fn sticky_surfaces_hold_flakes_and_moving_ones_push_them() {
        let g = plane(0.0);
        let c = Collider::new(
            &g,
            None,
            0.1,
            CollisionParams {
                stick: true,
                ..CollisionParams::default()
            },
        );
        let (mut p, mut v, mut st) = ([0.0f32, -0.01, 0.0], [1.0f32, -1.0, 0.0], 0u8);
        assert!(c.resolve(0.01, [0.0, 0.005, 0.0], &mut p, &mut v, &mut st));
        assert_eq!(st, state::STUCK);
        assert_eq!(v, [0.0; 3]);
        let held = p;
        let p0 = p;
        p = [p[0] + 0.3, p[1] + 0.2, p[2]];
        c.resolve(0.01, p0, &mut p, &mut v, &mut st);
        assert_eq!(p, held, "a stuck flake stays put on a static surface");
        // the plane rising at 0.5 units/s (previous frame's plane 0.05 lower): a flake resting on it
        // bounces off it at V_n + e·V_n = 0.5·1.3
        let prev = plane(-0.05);
        let c = Collider::new(&g, Some(&prev), 0.1, CollisionParams::default());
        let (mut p, mut v, mut st) = ([0.0f32, -0.002, 0.0], [0.0f32, 0.0, 0.0], 0u8);
        assert!(c.resolve(0.01, [0.0, 0.001, 0.0], &mut p, &mut v, &mut st));
        assert!((v[1] - 0.65).abs() < 1e-3, "{v:?}");
        assert!(g.sample(p) >= 0.0);
    }
}
