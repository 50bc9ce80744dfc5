//! VDB points: flakes as a PointDataGrid.

use super::*;

/// Write flakes as a PointDataGrid "flakes" (Houdini reads it as points): `P` (world, voxel-local
/// offsets as OpenVDB stores them), `v` (vec3s), `id` (int32, the u32 id bit-cast), `age`, `life`,
/// `pscale`, `temperature` (float). `voxel_size` is the point grid's voxel size (≈ the fire's).
pub fn write_points(
    path: &Path,
    flakes: &Flakes,
    voxel_size: f64,
    metadata: &[(String, MetaValue)],
) -> Result<()> {
    path_str(path)?;
    if !flakes.check() {
        return Err(Error::invalid(
            path,
            "flake attribute arrays differ in length",
        ));
    }
    let pts = ffi::PointsC {
        px: flakes.px.clone(),
        py: flakes.py.clone(),
        pz: flakes.pz.clone(),
        vx: flakes.vx.clone(),
        vy: flakes.vy.clone(),
        vz: flakes.vz.clone(),
        temperature: flakes.temperature.clone(),
        age: flakes.age.clone(),
        life: flakes.life.clone(),
        pscale: flakes.pscale.clone(),
        id: flakes.id.iter().map(|&i| i as i32).collect(),
        attributes: Vec::new(),
    };
    let mut w = {
        let _g = vdb_shared();
        ffi::new_writer()
    };
    {
        // scoped: `finish` takes the lock again (std's RwLock is not reentrant: a nested read
        // behind a waiting writer deadlocks)
        let _g = vdb_shared();
        ffi::writer_add_points(w.pin_mut(), "flakes", voxel_size, &pts)
            .map_err(|e| map_err(path, e))?;
    }
    finish(path, w, metadata)
}

/// Read the points of a file: the grid "flakes" if present, else the first PointDataGrid. Missing
/// attributes read as 0. Order is OpenVDB's leaf order (not the written order): match by `id`.
pub fn read_points(path: &Path) -> Result<Flakes> {
    read_points_with_attributes(path).map(|(f, _)| f)
}

/// [`read_points`], and which attributes the grid held (the id from `id`, else `flake_id`).
pub fn read_points_with_attributes(path: &Path) -> Result<(Flakes, crate::cache::Attributes)> {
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
    };
    Ok((f, attrs))
}
