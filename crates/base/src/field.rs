//! The fire frame: every grid of one frame on one dense index space.
//!
//! Conventions (see ARCHITECTURE.md):
//! - Arrays are x-fastest: element `(i, j, k)` is at `i + nx * (j + ny * k)`.
//! - Dense element `(0,0,0)` is the voxel at index `bbox.min` of the source VDB grids.
//! - Voxel centres sit on integer index coordinates (OpenVDB's convention). A *local* coordinate `q`
//!   is a continuous index relative to `bbox.min`; the domain covers `q ∈ [-0.5, n - 0.5]` per axis.
//! - World position of local `q`: `transform.origin + (bbox.min + q) * transform.voxel_size`.
//! - Velocity is cell-centred, in world units per second, after the input unit flags were applied.
//! - Temperature is in the tool's dimensionless scale (ambient 0, flame core ~1–2).

use serde::{Deserialize, Serialize};

/// Axis-aligned index→world map: `world = origin + index * voxel_size` (no rotation or shear).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub voxel_size: [f64; 3],
    /// World position of the centre of voxel index (0,0,0).
    pub origin: [f64; 3],
}

impl Transform {
    pub fn uniform(voxel_size: f64) -> Self {
        Transform {
            voxel_size: [voxel_size; 3],
            origin: [0.0; 3],
        }
    }
    /// Index coordinate (continuous) of a world position.
    #[inline]
    pub fn world_to_index(&self, p: [f64; 3]) -> [f64; 3] {
        [
            (p[0] - self.origin[0]) / self.voxel_size[0],
            (p[1] - self.origin[1]) / self.voxel_size[1],
            (p[2] - self.origin[2]) / self.voxel_size[2],
        ]
    }
    #[inline]
    pub fn index_to_world(&self, q: [f64; 3]) -> [f64; 3] {
        [
            self.origin[0] + q[0] * self.voxel_size[0],
            self.origin[1] + q[1] * self.voxel_size[1],
            self.origin[2] + q[2] * self.voxel_size[2],
        ]
    }
}

/// An inclusive box of voxel indices.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct IndexBox {
    pub min: [i32; 3],
    pub max: [i32; 3],
}

impl IndexBox {
    pub fn new(min: [i32; 3], max: [i32; 3]) -> Self {
        IndexBox { min, max }
    }
    /// A box of `dims` voxels starting at index (0,0,0).
    pub fn from_dims(dims: [usize; 3]) -> Self {
        IndexBox {
            min: [0; 3],
            max: [dims[0] as i32 - 1, dims[1] as i32 - 1, dims[2] as i32 - 1],
        }
    }
    pub fn is_empty(&self) -> bool {
        (0..3).any(|a| self.max[a] < self.min[a])
    }
    pub fn dims(&self) -> [usize; 3] {
        if self.is_empty() {
            return [0; 3];
        }
        // in i64: an extent of a box near ±2^31 does not fit in i32
        [0, 1, 2].map(|a| (self.max[a] as i64 - self.min[a] as i64 + 1) as usize)
    }
    /// Voxels in the box (saturating at `u64::MAX`; [`IndexBox::checked_len`] to detect it).
    pub fn voxel_count(&self) -> u64 {
        self.checked_len().unwrap_or(u64::MAX)
    }
    /// Voxels in the box, `None` when the count does not fit in a `u64`.
    pub fn checked_len(&self) -> Option<u64> {
        let d = self.dims();
        (d[0] as u64)
            .checked_mul(d[1] as u64)?
            .checked_mul(d[2] as u64)
    }
    pub fn union(&self, o: &IndexBox) -> IndexBox {
        if self.is_empty() {
            return *o;
        }
        if o.is_empty() {
            return *self;
        }
        IndexBox {
            min: [0, 1, 2].map(|a| self.min[a].min(o.min[a])),
            max: [0, 1, 2].map(|a| self.max[a].max(o.max[a])),
        }
    }
    /// An empty box (the identity of `union`).
    pub fn empty() -> Self {
        IndexBox {
            min: [0; 3],
            max: [-1; 3],
        }
    }
}

/// Dense index helper for x-fastest arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    pub nx: usize,
    pub ny: usize,
    pub nz: usize,
}

impl Dims {
    pub fn new(d: [usize; 3]) -> Self {
        Dims {
            nx: d[0],
            ny: d[1],
            nz: d[2],
        }
    }
    #[inline(always)]
    pub fn len(&self) -> usize {
        self.nx * self.ny * self.nz
    }
    #[inline(always)]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    #[inline(always)]
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.nx * (j + self.ny * k)
    }
    #[inline(always)]
    pub fn ijk(&self, n: usize) -> [usize; 3] {
        let i = n % self.nx;
        let r = n / self.nx;
        [i, r % self.ny, r / self.ny]
    }
    pub fn as_array(&self) -> [usize; 3] {
        [self.nx, self.ny, self.nz]
    }
    /// A cursor giving [`Dims::ijk`] of rising indices from `n` on without two divisions per
    /// index (it steps row by row).
    pub fn cursor(&self, n: usize) -> IjkCursor {
        let [i, j, k] = self.ijk(n);
        IjkCursor {
            dims: *self,
            row: n - i,
            j,
            k,
        }
    }
}

/// [`Dims::cursor`]: the row (x run) of the last index asked for.
#[derive(Clone, Copy, Debug)]
pub struct IjkCursor {
    dims: Dims,
    /// The linear index of the row's first voxel, and the row's j and k.
    row: usize,
    j: usize,
    k: usize,
}

impl IjkCursor {
    /// [`Dims::ijk`]`(n)`: row steps from the last index's row when `n` is not before it (the
    /// divisions again when it is).
    #[inline]
    pub fn ijk(&mut self, n: usize) -> [usize; 3] {
        if n < self.row {
            *self = self.dims.cursor(n);
        }
        let nx = self.dims.nx;
        while n - self.row >= nx {
            self.row += nx;
            self.j += 1;
            if self.j == self.dims.ny {
                self.j = 0;
                self.k += 1;
            }
        }
        [n - self.row, self.j, self.k]
    }
}

/// All grids of one frame, dense on one index box.
#[derive(Clone, Debug, PartialEq)]
pub struct FireFrame {
    pub frame: i64,
    pub bbox: IndexBox,
    pub dims: Dims,
    pub transform: Transform,
    pub density: Vec<f32>,
    pub temperature: Vec<f32>,
    /// Cell-centred velocity components, world units per second.
    pub vel: [Vec<f32>; 3],
    pub flame: Option<Vec<f32>>,
    pub fuel: Option<Vec<f32>>,
}

impl FireFrame {
    /// [`FireFrame::zeroed`] with fallible allocation: a box whose voxel count does not fit, or
    /// whose five grids the allocator refuses, is an error instead of an abort.
    pub fn try_zeroed(
        frame: i64,
        bbox: IndexBox,
        transform: Transform,
    ) -> std::result::Result<Self, crate::bytes::ReadError> {
        let n = Self::checked_voxels(bbox)?;
        let z = |what| crate::bytes::try_zeroed::<f32>(n, what);
        Ok(FireFrame {
            frame,
            bbox,
            dims: Dims::new(bbox.dims()),
            transform,
            density: z("density grid")?,
            temperature: z("temperature grid")?,
            vel: [
                z("velocity grid")?,
                z("velocity grid")?,
                z("velocity grid")?,
            ],
            flame: None,
            fuel: None,
        })
    }

    /// [`FireFrame::try_zeroed`] in the arrays of `self`, a frame the caller is done with: each
    /// array keeps its allocation when it is large enough (cut or grown in place) and is
    /// allocated afresh (zeroed, fallibly) when not. The values are **not** cleared: for a
    /// reader that overwrites every voxel of the box. `flame` and `fuel` are kept as they are.
    pub fn try_reshape(
        self,
        frame: i64,
        bbox: IndexBox,
        transform: Transform,
    ) -> std::result::Result<Self, crate::bytes::ReadError> {
        let n = Self::checked_voxels(bbox)?;
        let FireFrame {
            density,
            temperature,
            vel: [vx, vy, vz],
            flame,
            fuel,
            ..
        } = self;
        Ok(FireFrame {
            frame,
            bbox,
            dims: Dims::new(bbox.dims()),
            transform,
            density: reshape(density, n, "density grid")?,
            temperature: reshape(temperature, n, "temperature grid")?,
            vel: [
                reshape(vx, n, "velocity grid")?,
                reshape(vy, n, "velocity grid")?,
                reshape(vz, n, "velocity grid")?,
            ],
            flame,
            fuel,
        })
    }

    /// The voxel count of `bbox` when its five f32 grids are addressable.
    fn checked_voxels(bbox: IndexBox) -> std::result::Result<usize, crate::bytes::ReadError> {
        bbox.checked_len()
            .and_then(|n| usize::try_from(n).ok())
            .filter(|n| n.checked_mul(4 * 5).is_some())
            .ok_or(crate::bytes::ReadError::TooLarge {
                what: "voxels of the box",
                count: bbox.voxel_count(),
                max: (usize::MAX / 20) as u64,
            })
    }

    /// A frame with every value zero.
    pub fn zeroed(frame: i64, bbox: IndexBox, transform: Transform) -> Self {
        let dims = Dims::new(bbox.dims());
        let n = dims.len();
        FireFrame {
            frame,
            bbox,
            dims,
            transform,
            density: vec![0.0; n],
            temperature: vec![0.0; n],
            vel: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
            flame: None,
            fuel: None,
        }
    }

    #[inline]
    pub fn len(&self) -> usize {
        self.dims.len()
    }
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.dims.is_empty()
    }

    /// Mean voxel edge length in world units (used for resolution-free units).
    pub fn voxel_size(&self) -> f64 {
        let v = self.transform.voxel_size;
        (v[0] * v[1] * v[2]).cbrt()
    }

    /// Local continuous coordinate of a world position.
    #[inline]
    pub fn world_to_local(&self, p: [f32; 3]) -> [f32; 3] {
        let t = &self.transform;
        [0, 1, 2].map(|a| {
            ((p[a] as f64 - t.origin[a]) / t.voxel_size[a] - self.bbox.min[a] as f64) as f32
        })
    }

    /// World position of a local continuous coordinate.
    #[inline]
    pub fn local_to_world(&self, q: [f32; 3]) -> [f32; 3] {
        let t = &self.transform;
        [0, 1, 2].map(|a| {
            (t.origin[a] + (q[a] as f64 + self.bbox.min[a] as f64) * t.voxel_size[a]) as f32
        })
    }

    /// World-space bounds of the domain (outer faces of the boundary voxels).
    pub fn world_bounds(&self) -> ([f32; 3], [f32; 3]) {
        let d = self.dims.as_array();
        let lo = self.local_to_world([-0.5; 3]);
        let hi = self.local_to_world([d[0] as f32 - 0.5, d[1] as f32 - 0.5, d[2] as f32 - 0.5]);
        (lo, hi)
    }

    /// Whether a local coordinate is inside the domain.
    #[inline]
    pub fn contains_local(&self, q: [f32; 3]) -> bool {
        let d = self.dims.as_array();
        (0..3).all(|a| q[a] >= -0.5 && q[a] <= d[a] as f32 - 0.5)
    }

    /// The voxel holding a local coordinate (clamped into the box).
    #[inline]
    pub fn voxel_of(&self, q: [f32; 3]) -> [usize; 3] {
        let d = self.dims.as_array();
        [0, 1, 2].map(|a| (q[a] + 0.5).floor().clamp(0.0, (d[a] - 1) as f32) as usize)
    }

    /// Trilinear weights and corner indices for a local coordinate, clamped to the voxel centres.
    #[inline]
    fn corners(&self, q: [f32; 3]) -> ([usize; 8], [f32; 8]) {
        let d = self.dims.as_array();
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let hi = (d[a] - 1) as f32;
            let x = q[a].clamp(0.0, hi);
            let fl = x.floor();
            i0[a] = fl as usize;
            i1[a] = (i0[a] + 1).min(d[a] - 1);
            f[a] = x - fl;
        }
        let dm = &self.dims;
        let idx = [
            dm.idx(i0[0], i0[1], i0[2]),
            dm.idx(i1[0], i0[1], i0[2]),
            dm.idx(i0[0], i1[1], i0[2]),
            dm.idx(i1[0], i1[1], i0[2]),
            dm.idx(i0[0], i0[1], i1[2]),
            dm.idx(i1[0], i0[1], i1[2]),
            dm.idx(i0[0], i1[1], i1[2]),
            dm.idx(i1[0], i1[1], i1[2]),
        ];
        (idx, trilinear_weights(f))
    }

    /// Trilinear sample of a scalar grid at a local coordinate (clamped at the boundary).
    #[inline]
    pub fn sample(&self, grid: &[f32], q: [f32; 3]) -> f32 {
        if self.is_empty() {
            return 0.0;
        }
        let (idx, w) = self.corners(q);
        let mut s = 0.0;
        for c in 0..8 {
            s += w[c] * grid[idx[c]];
        }
        s
    }

    /// Trilinear sample of the velocity at a local coordinate.
    #[inline]
    pub fn sample_vel(&self, q: [f32; 3]) -> [f32; 3] {
        if self.is_empty() {
            return [0.0; 3];
        }
        let (idx, w) = self.corners(q);
        let mut s = [0.0f32; 3];
        for c in 0..8 {
            s[0] += w[c] * self.vel[0][idx[c]];
            s[1] += w[c] * self.vel[1][idx[c]];
            s[2] += w[c] * self.vel[2][idx[c]];
        }
        s
    }

    /// Velocity at the voxel `v` and its six face neighbours (clamped at the box), in the order
    /// centre, -x, +x, -y, +y, -z, +z: the modifier's 7-point stencil.
    #[inline]
    pub fn vel_stencil(&self, v: [usize; 3]) -> [[f32; 3]; 7] {
        let d = self.dims.as_array();
        let dm = &self.dims;
        let at = |i: usize, j: usize, k: usize| {
            let n = dm.idx(i, j, k);
            [self.vel[0][n], self.vel[1][n], self.vel[2][n]]
        };
        let [i, j, k] = v;
        [
            at(i, j, k),
            at(i.saturating_sub(1), j, k),
            at((i + 1).min(d[0] - 1), j, k),
            at(i, j.saturating_sub(1), k),
            at(i, (j + 1).min(d[1] - 1), k),
            at(i, j, k.saturating_sub(1)),
            at(i, j, (k + 1).min(d[2] - 1)),
        ]
    }

    /// Curl of the velocity at a voxel (central differences, one-sided at the box), in 1/s.
    pub fn curl_at(&self, v: [usize; 3]) -> [f32; 3] {
        let d = self.dims.as_array();
        let h = self.transform.voxel_size;
        let dm = &self.dims;
        let [i, j, k] = v;
        let dd = |c: usize, axis: usize| -> f32 {
            let (lo, hi) = match axis {
                0 => (
                    dm.idx(i.saturating_sub(1), j, k),
                    dm.idx((i + 1).min(d[0] - 1), j, k),
                ),
                1 => (
                    dm.idx(i, j.saturating_sub(1), k),
                    dm.idx(i, (j + 1).min(d[1] - 1), k),
                ),
                _ => (
                    dm.idx(i, j, k.saturating_sub(1)),
                    dm.idx(i, j, (k + 1).min(d[2] - 1)),
                ),
            };
            let idx_i = [i, j, k][axis];
            let span = ((idx_i + 1).min(d[axis] - 1) - idx_i.saturating_sub(1)) as f32;
            if span == 0.0 {
                return 0.0;
            }
            (self.vel[c][hi] - self.vel[c][lo]) / (span * h[axis] as f32)
        };
        [
            dd(2, 1) - dd(1, 2),
            dd(0, 2) - dd(2, 0),
            dd(1, 0) - dd(0, 1),
        ]
    }

    /// Iterate over named scalar grids (for statistics and validation).
    pub fn scalar_grids(&self) -> Vec<(&'static str, &[f32])> {
        let mut v: Vec<(&'static str, &[f32])> = vec![
            ("density", &self.density),
            ("temperature", &self.temperature),
            ("vel.x", &self.vel[0]),
            ("vel.y", &self.vel[1]),
            ("vel.z", &self.vel[2]),
        ];
        if let Some(f) = &self.flame {
            v.push(("flame", f));
        }
        if let Some(f) = &self.fuel {
            v.push(("fuel", f));
        }
        v
    }
}

/// `v` with length `n`: as it is when it has that length, cut or grown in place when its
/// capacity allows (the grown part zeroed), else a fresh zeroed vector (cheaper than growing:
/// no copy of the old values). Allocation is fallible.
pub fn reshape(
    mut v: Vec<f32>,
    n: usize,
    what: &'static str,
) -> std::result::Result<Vec<f32>, crate::bytes::ReadError> {
    if v.len() != n {
        if v.capacity() < n {
            return crate::bytes::try_zeroed(n, what);
        }
        v.resize(n, 0.0);
    }
    Ok(v)
}

/// The 8 trilinear weights of the fractions `f` (per axis, the upper corner's weight), corner `m`
/// at bit 0 = upper x, bit 1 = upper y, bit 2 = upper z — the order of [`FireFrame::sample_vel`]'s
/// corners, the modifier's local gather and the fire solver's sampling.
#[inline(always)]
pub fn trilinear_weights(f: [f32; 3]) -> [f32; 8] {
    let (fx, fy, fz) = (f[0], f[1], f[2]);
    let (gx, gy, gz) = (1.0 - fx, 1.0 - fy, 1.0 - fz);
    [
        gx * gy * gz,
        fx * gy * gz,
        gx * fy * gz,
        fx * fy * gz,
        gx * gy * fz,
        fx * gy * fz,
        gx * fy * fz,
        fx * fy * fz,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cursor gives `ijk` for rising indices with gaps of every size (inside a row, to the
    /// next row, across whole slabs), repeats, and an index before the last one (a restart).
    #[test]
    fn ijk_cursor_is_ijk() {
        for d in [[1, 1, 1], [1, 5, 3], [7, 1, 4], [5, 3, 4], [65, 130, 13]] {
            let dims = Dims::new(d);
            let n = dims.len();
            let mut x = 0x2545_f491_4f6c_dd1du64;
            for start in [0, n / 3, n - 1] {
                let mut c = dims.cursor(start);
                let mut v = start;
                while v < n {
                    assert_eq!(c.ijk(v), dims.ijk(v), "{d:?} {v}");
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    v += match x % 5 {
                        0 => 0,
                        1 => 1,
                        2 => (x >> 8) as usize % (d[0] + 1),
                        3 => (x >> 8) as usize % (d[0] * d[1] + 1),
                        _ => d[0] * d[1] * 2 + 1,
                    };
                }
                let back = start / 2;
                assert_eq!(c.ijk(back), dims.ijk(back), "{d:?} back to {back}");
            }
        }
    }

    fn ramp_frame() -> FireFrame {
        let bbox = IndexBox::new([10, 20, 30], [13, 24, 35]);
        let mut f = FireFrame::zeroed(1, bbox, Transform::uniform(0.5));
        let d = f.dims;
        for k in 0..d.nz {
            for j in 0..d.ny {
                for i in 0..d.nx {
                    let n = d.idx(i, j, k);
                    f.density[n] = i as f32 + 10.0 * j as f32 + 100.0 * k as f32;
                    f.vel[0][n] = 2.0 * i as f32 * 0.5; // u = x (world), x = 0.5 i
                    f.vel[1][n] = 0.0;
                    f.vel[2][n] = 0.0;
                }
            }
        }
        f
    }

    #[test]
    fn index_layout_is_x_fastest() {
        let d = Dims::new([4, 5, 6]);
        assert_eq!(d.idx(1, 0, 0), 1);
        assert_eq!(d.idx(0, 1, 0), 4);
        assert_eq!(d.idx(0, 0, 1), 20);
        assert_eq!(d.ijk(d.idx(3, 2, 5)), [3, 2, 5]);
    }

    #[test]
    fn trilinear_is_exact_on_linear_fields() {
        let f = ramp_frame();
        let q = [1.25, 2.5, 3.75];
        let s = f.sample(&f.density, q);
        assert!((s - (1.25 + 25.0 + 375.0)).abs() < 1e-3, "{s}");
        // clamped outside
        let s = f.sample(&f.density, [-3.0, 0.0, 0.0]);
        assert_eq!(s, 0.0);
    }

    #[test]
    fn world_local_round_trip() {
        let f = ramp_frame();
        let p = f.local_to_world([0.0, 0.0, 0.0]);
        assert_eq!(p, [5.0, 10.0, 15.0]);
        let q = f.world_to_local([5.75, 10.25, 16.0]);
        assert!(
            (q[0] - 1.5).abs() < 1e-6 && (q[1] - 0.5).abs() < 1e-6 && (q[2] - 2.0).abs() < 1e-6
        );
        let (lo, hi) = f.world_bounds();
        assert_eq!(lo, [4.75, 9.75, 14.75]);
        assert_eq!(hi, [6.75, 12.25, 17.75]);
        assert!(f.contains_local([-0.5, 0.0, 5.5]));
        assert!(!f.contains_local([-0.51, 0.0, 0.0]));
    }

    #[test]
    fn curl_of_rigid_rotation_is_twice_the_angular_velocity() {
        // u = (-w y, w x, 0) has curl (0, 0, 2w)
        let bbox = IndexBox::from_dims([6, 6, 3]);
        let mut f = FireFrame::zeroed(0, bbox, Transform::uniform(0.1));
        let w = 3.0;
        for k in 0..3 {
            for j in 0..6 {
                for i in 0..6 {
                    let n = f.dims.idx(i, j, k);
                    f.vel[0][n] = -w * j as f32 * 0.1;
                    f.vel[1][n] = w * i as f32 * 0.1;
                }
            }
        }
        let c = f.curl_at([2, 3, 1]);
        assert!(c[0].abs() < 1e-4 && c[1].abs() < 1e-4);
        assert!((c[2] - 2.0 * w).abs() < 1e-3, "{c:?}");
        // one-sided at the boundary still exact for a linear field
        let c = f.curl_at([0, 0, 0]);
        assert!((c[2] - 2.0 * w).abs() < 1e-3, "{c:?}");
    }

    #[test]
    fn stencil_order_and_clamping() {
        let f = ramp_frame();
        let s = f.vel_stencil([0, 0, 0]);
        assert_eq!(s[0][0], 0.0);
        assert_eq!(s[1][0], 0.0); // clamped -x
        assert_eq!(s[2][0], 1.0); // +x: u = i
    }
}
