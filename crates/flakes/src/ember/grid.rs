//! A scalar grid placed in world space: a collision SDF or an emission mask read from a VDB file
//! (any resolution and placement, independent of the fire's grid), sampled trilinearly at world
//! positions.

use fireflakes_base::error::{Error, Result, Subject};
use fireflakes_base::field::{IndexBox, Transform};

/// What a sample outside the grid's box returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Outside {
    /// A fixed value (an emission mask: 0, OpenVDB's background).
    Value(f32),
    /// The value at the nearest point of the box plus the distance to it (a signed distance field:
    /// far from the box is far outside the obstacle).
    Distance,
}

/// Dense values on an inclusive index box with an axis-aligned transform (x fastest, like
/// [`fireflakes_base::field::FireFrame`]).
#[derive(Clone, Debug, PartialEq)]
pub struct WorldGrid {
    /// For messages: the file and grid it came from.
    pub name: String,
    pub bbox: IndexBox,
    pub transform: Transform,
    pub data: Vec<f32>,
    pub outside: Outside,
    dims: [usize; 3],
    /// local = world · inv_h − offset (local 0 is the centre of voxel `bbox.min`)
    inv_h: [f32; 3],
    offset: [f32; 3],
    h: [f32; 3],
}

impl WorldGrid {
    /// A grid from dense values; checks the sizes and that the values are finite.
    pub fn new(
        name: impl Into<String>,
        bbox: IndexBox,
        transform: Transform,
        data: Vec<f32>,
        outside: Outside,
    ) -> Result<WorldGrid> {
        let name = name.into();
        let dims = bbox.dims();
        let subject = || Subject::named(name.clone());
        if bbox.is_empty() || data.is_empty() {
            return Err(Error::invalid(subject(), "the grid has no voxels"));
        }
        if bbox.checked_len() != Some(data.len() as u64) {
            return Err(Error::invalid(
                subject(),
                format!(
                    "{} values for a {}x{}x{} box",
                    data.len(),
                    dims[0],
                    dims[1],
                    dims[2]
                ),
            ));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(
                subject(),
                format!("value {} at dense index {i} is not finite", data[i]),
            ));
        }
        if transform
            .voxel_size
            .iter()
            .any(|&h| !(h > 0.0 && h.is_finite()))
        {
            return Err(Error::invalid(subject(), "voxel size must be > 0"));
        }
        let mut inv_h = [0f32; 3];
        let mut offset = [0f32; 3];
        let mut h = [0f32; 3];
        for a in 0..3 {
            h[a] = transform.voxel_size[a] as f32;
            inv_h[a] = (1.0 / transform.voxel_size[a]) as f32;
            offset[a] = (transform.origin[a] / transform.voxel_size[a] + bbox.min[a] as f64) as f32;
        }
        Ok(WorldGrid {
            name,
            bbox,
            transform,
            data,
            outside,
            dims,
            inv_h,
            offset,
            h,
        })
    }

    /// A grid on `dims` voxels of edge `h` whose voxel (0,0,0) is centred at `origin`, filled by
    /// `f(world position)` (tests and the built-in scenes' obstacles).
    pub fn from_fn(
        name: &str,
        dims: [usize; 3],
        h: f64,
        origin: [f64; 3],
        outside: Outside,
        f: impl Fn([f32; 3]) -> f32,
    ) -> Result<WorldGrid> {
        let bbox = IndexBox::from_dims(dims);
        let t = Transform {
            voxel_size: [h; 3],
            origin,
        };
        let mut data = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let w = t.index_to_world([i as f64, j as f64, k as f64]);
                    data.push(f([w[0] as f32, w[1] as f32, w[2] as f32]));
                }
            }
        }
        WorldGrid::new(name, bbox, t, data, outside)
    }

    /// Smallest voxel edge (world units).
    pub fn voxel_size(&self) -> f32 {
        self.h[0].min(self.h[1]).min(self.h[2])
    }

    /// Smallest and largest value.
    pub fn range(&self) -> (f32, f32) {
        self.data
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            })
    }

    /// Trilinear value at a world position.
    #[inline]
    pub fn sample(&self, p: [f32; 3]) -> f32 {
        self.sample_grad(p).0
    }

    /// Trilinear value and its gradient (world units⁻¹ · value) at a world position. Outside the
    /// box: [`Outside`]. NaN positions give the outside value (a mask: nothing; an SDF: NaN, which
    /// no test passes).
    #[inline]
    pub fn sample_grad(&self, p: [f32; 3]) -> (f32, [f32; 3]) {
        let mut q = [0f32; 3];
        let mut clamped = [0f32; 3];
        let mut out2 = 0f32;
        for a in 0..3 {
            q[a] = p[a] * self.inv_h[a] - self.offset[a];
            let hi = (self.dims[a] - 1) as f32;
            let c = q[a].clamp(0.0, hi);
            if c != q[a] {
                match self.outside {
                    Outside::Value(v) => return (v, [0.0; 3]),
                    Outside::Distance => {
                        let d = (q[a] - c) * self.h[a];
                        out2 += d * d;
                    }
                }
            }
            if q[a].is_nan() {
                return match self.outside {
                    Outside::Value(v) => (v, [0.0; 3]),
                    Outside::Distance => (f32::NAN, [0.0; 3]),
                };
            }
            clamped[a] = c;
        }
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let c = clamped[a];
            let fl = (c.floor() as usize).min(self.dims[a].saturating_sub(2));
            i0[a] = fl;
            i1[a] = (fl + 1).min(self.dims[a] - 1);
            f[a] = c - fl as f32;
        }
        let (nx, nxy) = (self.dims[0], self.dims[0] * self.dims[1]);
        let at = |i: usize, j: usize, k: usize| self.data[i + nx * j + nxy * k];
        let c000 = at(i0[0], i0[1], i0[2]);
        let c100 = at(i1[0], i0[1], i0[2]);
        let c010 = at(i0[0], i1[1], i0[2]);
        let c110 = at(i1[0], i1[1], i0[2]);
        let c001 = at(i0[0], i0[1], i1[2]);
        let c101 = at(i1[0], i0[1], i1[2]);
        let c011 = at(i0[0], i1[1], i1[2]);
        let c111 = at(i1[0], i1[1], i1[2]);
        let [fx, fy, fz] = f;
        let lx = |a: f32, b: f32| a + (b - a) * fx;
        let x00 = lx(c000, c100);
        let x10 = lx(c010, c110);
        let x01 = lx(c001, c101);
        let x11 = lx(c011, c111);
        let y0 = x00 + (x10 - x00) * fy;
        let y1 = x01 + (x11 - x01) * fy;
        let v = y0 + (y1 - y0) * fz;
        // analytic derivatives of the trilinear interpolant (per local unit), then per world unit
        let dx0 = (c100 - c000) + ((c110 - c010) - (c100 - c000)) * fy;
        let dx1 = (c101 - c001) + ((c111 - c011) - (c101 - c001)) * fy;
        let dx = dx0 + (dx1 - dx0) * fz;
        let dy = (x10 - x00) + ((x11 - x01) - (x10 - x00)) * fz;
        let dz = y1 - y0;
        let g = [dx * self.inv_h[0], dy * self.inv_h[1], dz * self.inv_h[2]];
        if out2 > 0.0 {
            // outside the box (distance fields only): add the distance to the box
            (v + out2.sqrt(), g)
        } else {
            (v, g)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_fields_are_exact_with_their_gradient() {
        let g = WorldGrid::from_fn(
            "lin",
            [6, 5, 7],
            0.25,
            [-1.0, 0.5, 2.0],
            Outside::Value(0.0),
            |p| 2.0 * p[0] - 0.5 * p[1] + 3.0 * p[2] + 1.0,
        )
        .unwrap();
        for p in [[-0.6, 0.9, 2.3], [0.0, 1.4, 3.1], [-1.0, 0.5, 2.0]] {
            let (v, d) = g.sample_grad(p);
            let want = 2.0 * p[0] - 0.5 * p[1] + 3.0 * p[2] + 1.0;
            assert!((v - want).abs() < 1e-5, "{p:?} {v} {want}");
            for (a, w) in [2.0, -0.5, 3.0].iter().enumerate() {
                assert!((d[a] - w).abs() < 1e-4, "{d:?}");
            }
        }
        // a mask is its background outside
        assert_eq!(g.sample([-5.0, 0.9, 2.3]), 0.0);
        assert_eq!(g.sample([f32::NAN, 0.9, 2.3]), 0.0);
    }

    #[test]
    fn distance_fields_grow_outside_the_box() {
        let g = WorldGrid::from_fn("d", [4, 4, 4], 1.0, [0.0; 3], Outside::Distance, |p| {
            p[0] - 1.5
        })
        .unwrap();
        // inside the box: exact; 2 units past the +x face: edge value (1.5) + 2
        assert!((g.sample([1.0, 1.0, 1.0]) + 0.5).abs() < 1e-6);
        assert!((g.sample([5.0, 1.0, 1.0]) - 3.5).abs() < 1e-5);
        assert!(g.sample([f32::NAN, 0.0, 0.0]).is_nan());
    }

    #[test]
    fn bad_grids_are_refused_with_their_name() {
        let b = IndexBox::from_dims([2, 2, 2]);
        let t = Transform::uniform(1.0);
        let e = WorldGrid::new("m.vdb:mask", b, t, vec![0.0; 7], Outside::Value(0.0)).unwrap_err();
        assert!(e.to_string().contains("m.vdb:mask"), "{e}");
        let mut d = vec![0.0; 8];
        d[3] = f32::NAN;
        let e = WorldGrid::new("m.vdb:mask", b, t, d, Outside::Value(0.0)).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }
}
