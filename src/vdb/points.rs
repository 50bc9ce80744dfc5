//! VDB points: flakes as a PointDataGrid.

use super::*;
use crate::flakes::{state, Spin};

/// Write flakes as a PointDataGrid "flakes" (Houdini reads it as points): `P` (world, voxel-local
/// offsets as OpenVDB stores them), `v` (vec3s), `id` (int32, the u32 id bit-cast), `age`, `life`,
/// `pscale`, `temperature` (float) and, when the run tracks them, the ember attributes `orient`
/// (quats, x y z w), `w` (vec3s, rad/s), `ash`, `stuck` (int32 0/1); with `with_cd`, `Cd` (vec3s,
/// linear RGB: the flake colour of the other caches, [`fireflakes_caches::flake_color`]).
/// `voxel_size` is the point grid's voxel size (≈ the fire's).
pub fn write_points(
    path: &Path,
    flakes: &Flakes,
    voxel_size: f64,
    metadata: &[(String, MetaValue)],
    with_cd: bool,
) -> Result<()> {
    write_points_with(path, flakes, voxel_size, metadata, with_cd, false)
}

/// [`write_points`], or with `reference` through OpenVDB's `populateAttribute`, one pass per
/// attribute (what the writer did before its fused pass): tests compare the two files byte for
/// byte.
#[doc(hidden)]
pub fn write_points_with(
    path: &Path,
    flakes: &Flakes,
    voxel_size: f64,
    metadata: &[(String, MetaValue)],
    with_cd: bool,
    reference: bool,
) -> Result<()> {
    build_points_with(path, flakes, voxel_size, with_cd, reference)?.write(path, metadata)
}

/// The PointDataGrid of a points file, built and holding its own copy of every attribute: the
/// flakes it came from are no longer needed. [`PointsGrid::write`] encodes it into the file.
/// A run builds it on its compute thread and hands it to its writer thread instead of a copy
/// of the flakes (the grid is the only copy then).
pub struct PointsGrid {
    w: cxx::UniquePtr<ffi::VdbWriter>,
}

// SAFETY: the writer owns its grids (OpenVDB shared pointers nobody else holds) and nothing in
// them is tied to the thread that built them; it is only used by value or through `&mut`.
unsafe impl Send for PointsGrid {}

impl std::fmt::Debug for PointsGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("PointsGrid")
    }
}

impl PointsGrid {
    /// Write the grid to `path` (atomically) with the file metadata `metadata`.
    pub fn write(self, path: &Path, metadata: &[(String, MetaValue)]) -> Result<()> {
        finish(path, self.w, metadata)
    }
}

/// The grid [`write_points`] writes to `path` (named in errors), built now.
pub fn build_points(
    path: &Path,
    flakes: &Flakes,
    voxel_size: f64,
    with_cd: bool,
) -> Result<PointsGrid> {
    build_points_with(path, flakes, voxel_size, with_cd, false)
}

fn build_points_with(
    path: &Path,
    flakes: &Flakes,
    voxel_size: f64,
    with_cd: bool,
    reference: bool,
) -> Result<PointsGrid> {
    path_str(path)?;
    if !flakes.check() {
        return Err(Error::invalid(
            path,
            "flake attribute arrays differ in length",
        ));
    }
    let cd: Vec<f32> = if with_cd {
        (0..flakes.len())
            .flat_map(|k| fireflakes_caches::flake_color(flakes, k))
            .collect()
    } else {
        Vec::new()
    };
    let sp = flakes.spin.as_ref();
    fn col(c: Option<&Vec<f32>>) -> &[f32] {
        c.map_or(&[], |v| v)
    }
    let pts = ffi::PointsIn {
        px: &flakes.px,
        py: &flakes.py,
        pz: &flakes.pz,
        vx: &flakes.vx,
        vy: &flakes.vy,
        vz: &flakes.vz,
        temperature: &flakes.temperature,
        age: &flakes.age,
        life: &flakes.life,
        pscale: &flakes.pscale,
        id: &flakes.id,
        qx: col(sp.map(|s| &s.qx)),
        qy: col(sp.map(|s| &s.qy)),
        qz: col(sp.map(|s| &s.qz)),
        qw: col(sp.map(|s| &s.qw)),
        wx: col(sp.map(|s| &s.wx)),
        wy: col(sp.map(|s| &s.wy)),
        wz: col(sp.map(|s| &s.wz)),
        state: flakes.state.as_deref().unwrap_or(&[]),
        ash_bit: state::ASH,
        stuck_bit: state::STUCK,
        cd: &cd,
    };
    let mut w = {
        let _g = vdb_shared();
        ffi::new_writer()
    };
    {
        // scoped: `finish` takes the lock again (std's RwLock is not reentrant: a nested read
        // behind a waiting writer deadlocks)
        let _g = vdb_shared();
        ffi::writer_add_points(w.pin_mut(), "flakes", voxel_size, &pts, reference)
            .map_err(|e| map_err(path, e))?;
    }
    Ok(PointsGrid { w })
}

/// Read the points of a file: the grid "flakes" if present, else the first PointDataGrid. Missing
/// attributes read as 0. Order is OpenVDB's leaf order (not the written order): match by `id`.
pub fn read_points(path: &Path) -> Result<Flakes> {
    read_points_with_attributes(path).map(|(f, _)| f)
}

/// The attributes of the points grid of `path` (the one [`read_points`] reads) with their OpenVDB
/// value types (`vec3s`, `float`, `int32`, `quats`…), in the file's order — for `inspect`.
pub fn point_attributes(path: &Path) -> Result<Vec<(String, String)>> {
    let p = points_grid(path)?;
    Ok(p.attributes.into_iter().zip(p.attribute_types).collect())
}

/// [`read_points`], and which attributes the grid held (the id from `id`, else `flake_id`).
pub fn read_points_with_attributes(path: &Path) -> Result<(Flakes, crate::cache::Attributes)> {
    let p = points_grid(path)?;
    let n = p.px.len();
    let has = |n: &str| p.attributes.iter().any(|a| a == n);
    let attrs = crate::cache::Attributes {
        id: ["id", "flake_id"]
            .into_iter()
            .find(|n| has(n))
            .map(String::from),
        velocity: has("v"),
        age: has("age"),
        life: has("life"),
        temperature: has("temperature"),
        pscale: has("pscale"),
    };
    let f = Flakes {
        px: p.px,
        py: p.py,
        pz: p.pz,
        vx: p.vx,
        vy: p.vy,
        vz: p.vz,
        temperature: p.temperature,
        age: p.age,
        life: p.life,
        pscale: p.pscale,
        id: p.id.into_iter().map(|i| i as u32).collect(),
        spin: (!p.orient.is_empty() || !p.w.is_empty()).then(|| {
            let mut s = Spin::identity(n);
            for k in 0..n {
                if let Some(q) = p.orient.get(4 * k..4 * k + 4) {
                    (s.qx[k], s.qy[k], s.qz[k], s.qw[k]) = (q[0], q[1], q[2], q[3]);
                }
                if let Some(w) = p.w.get(3 * k..3 * k + 3) {
                    (s.wx[k], s.wy[k], s.wz[k]) = (w[0], w[1], w[2]);
                }
            }
            s
        }),
        state: (!p.ash.is_empty() || !p.stuck.is_empty()).then(|| {
            (0..n)
                .map(|k| {
                    let a = p.ash.get(k).is_some_and(|&v| v != 0);
                    let s = p.stuck.get(k).is_some_and(|&v| v != 0);
                    (if a { state::ASH } else { 0 }) | (if s { state::STUCK } else { 0 })
                })
                .collect()
        }),
    };
    Ok((f, attrs))
}

/// The points grid of `path` (`flakes`, else the first PointDataGrid), read through the bridge.
fn points_grid(path: &Path) -> Result<ffi::PointsC> {
    let mut o = Opened::open_validated(path)?;
    let grids = o.grids()?;
    let g = grids
        .iter()
        .find(|g| g.name == "flakes" && g.value_type == "points")
        .or_else(|| grids.iter().find(|g| g.value_type == "points"))
        .ok_or_else(|| Error::MissingGrid {
            path: path.into(),
            role: "points".into(),
            wanted: "a PointDataGrid (flakes)".into(),
            found: grid_list(&grids),
        })?;
    let _g = vdb_shared();
    let p = ffi::read_points_grid(o.f.pin_mut(), &g.name).map_err(|e| map_err(path, e))?;
    Ok(p)
}
