//! One float grid placed in world space with its own transform: a collision SDF / level set or an
//! emission mask ([`read_world_grid`]), and writing level sets ([`write_level_set`]: the built-in
//! scenes' moving solids).

use super::*;
use crate::ember::grid::{Outside, WorldGrid};
use crate::meta::MetaValue;

/// What a world grid is for: it picks the default grid name, the value outside the grid's box
/// and the value check.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GridUse {
    /// A signed distance field, negative inside (Houdini's collision SDF, an OpenVDB level set).
    /// Default grid: the first level set, else `surface`, `sdf`, `collision`, `distance`. Outside
    /// the box: further outside ([`Outside::Distance`]).
    Collision,
    /// An emission mask in [0, 1]. Default grid: `mask`, `emit`, `density`, else the only float
    /// grid. Outside the box: 0.
    Mask,
}

/// Values this far outside [0, 1] are refused in a mask (filtering round-off is tolerated and
/// clamped).
pub const MASK_SLACK: f32 = 1e-3;

fn pick<'a>(
    path: &Path,
    grids: &'a [GridInfo],
    name: Option<&str>,
    usage: GridUse,
) -> Result<&'a GridInfo> {
    let float = |g: &&GridInfo| g.is_scalar();
    if let Some(n) = name {
        return match grids.iter().find(|g| g.name == n) {
            Some(g) if g.is_scalar() => Ok(g),
            Some(g) => Err(Error::not_supported(
                path,
                format!(
                    "grid {n} has value type {}, expected float or double",
                    g.value_type
                ),
            )),
            None => Err(Error::MissingGrid {
                path: path.into(),
                role: match usage {
                    GridUse::Collision => "collision".into(),
                    GridUse::Mask => "emission mask".into(),
                },
                wanted: n.into(),
                found: read::grid_list(grids),
            }),
        };
    }
    let named = |names: &[&str]| {
        names
            .iter()
            .find_map(|n| grids.iter().filter(float).find(|g| g.name == *n))
    };
    let found = match usage {
        GridUse::Collision => grids
            .iter()
            .filter(float)
            .find(|g| g.class == "level set")
            .or_else(|| named(&["surface", "sdf", "collision", "distance"])),
        GridUse::Mask => named(&["mask", "emit", "density"]).or_else(|| {
            let mut it = grids.iter().filter(float);
            match (it.next(), it.next()) {
                (Some(g), None) => Some(g),
                _ => None,
            }
        }),
    };
    found.ok_or_else(|| Error::MissingGrid {
        path: path.into(),
        role: match usage {
            GridUse::Collision => "collision".into(),
            GridUse::Mask => "emission mask".into(),
        },
        wanted: match usage {
            GridUse::Collision => {
                "a level set, surface, sdf, collision, distance (or FILE.vdb:GRID)".into()
            }
            GridUse::Mask => "mask, emit, density or a single float grid (or FILE.vdb:GRID)".into(),
        },
        found: read::grid_list(grids),
    })
}

/// Read grid `name` (or the default for `usage`) of `path` over its active box, with its
/// transform (axis-aligned affine only). Refuses boxes over `max_voxels`, non-finite values and,
/// for masks, values outside [0, 1] (± [`MASK_SLACK`], clamped).
pub fn read_world_grid(
    path: &Path,
    name: Option<&str>,
    usage: GridUse,
    max_voxels: u64,
) -> Result<WorldGrid> {
    let mut o = Opened::open_validated(path)?;
    let grids = o.grids()?;
    let g = pick(path, &grids, name, usage)?.clone();
    let transform = read::common_transform(path, &[&g])?;
    let Some(bbox) = g.bbox else {
        return match usage {
            // an empty level set: no obstacle this frame (everything far outside)
            GridUse::Collision => WorldGrid::new(
                format!("{}:{}", path.display(), g.name),
                IndexBox::new([0; 3], [1; 3]),
                transform,
                vec![1e30; 8],
                Outside::Distance,
            ),
            GridUse::Mask => Err(Error::invalid(
                path,
                format!("grid {} has no active voxels", g.name),
            )),
        };
    };
    let voxels = bbox.voxel_count();
    if voxels > max_voxels {
        let d = bbox.dims();
        return Err(Error::VoxelBudget {
            path: path.into(),
            grid: g.name.clone(),
            dims: [d[0] as u64, d[1] as u64, d[2] as u64],
            voxels,
            budget: max_voxels,
        });
    }
    let mut data = Vec::new();
    data.try_reserve_exact(voxels as usize).map_err(|_| {
        Error::invalid(
            path,
            format!("grid {}: cannot allocate {voxels} voxels", g.name),
        )
    })?;
    data.resize(voxels as usize, 0f32);
    o.read_dense(&g.name, &bbox, false, -1, [&mut data, &mut [], &mut []])?;
    let label = format!("{}:{}", path.display(), g.name);
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            path,
            format!(
                "grid {}: non-finite value {} at dense index {i}",
                g.name, data[i]
            ),
        ));
    }
    let outside = match usage {
        GridUse::Collision => Outside::Distance,
        GridUse::Mask => {
            if let Some(v) = data
                .iter()
                .find(|v| !(**v >= -MASK_SLACK && **v <= 1.0 + MASK_SLACK))
            {
                return Err(Error::invalid(
                    path,
                    format!("grid {}: mask value {v} is outside [0, 1]", g.name),
                ));
            }
            data.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
            Outside::Value(0.0)
        }
    };
    WorldGrid::new(label, bbox, transform, data, outside)
}

/// Write `sdf` (dense signed distances, negative inside, x fastest over `bbox`) as an OpenVDB
/// level set named `name` with a narrow band of `half_width` voxels (values clamped to it; voxels
/// outside the band inactive, the interior flood-filled with −width), atomically.
pub fn write_level_set(
    path: &Path,
    name: &str,
    bbox: IndexBox,
    transform: &Transform,
    sdf: &[f32],
    half_width: f32,
    file_meta: &[(String, MetaValue)],
) -> Result<()> {
    path_str(path)?;
    if bbox.voxel_count() != sdf.len() as u64 || sdf.is_empty() {
        return Err(Error::invalid(
            path,
            format!(
                "grid {name}: {} values for a box of {} voxels",
                sdf.len(),
                bbox.voxel_count()
            ),
        ));
    }
    let h = transform
        .voxel_size
        .iter()
        .fold(f64::INFINITY, |a, &b| a.min(b)) as f32;
    let w = half_width * h;
    if !(w > 0.0 && w.is_finite()) {
        return Err(Error::param("half_width", "must be > 0"));
    }
    let clamped: Vec<f32> = sdf.iter().map(|v| v.clamp(-w, w)).collect();
    let mut wr = {
        let _g = vdb_shared();
        ffi::new_writer()
    };
    {
        let _g = vdb_shared();
        ffi::writer_add_level_set(
            wr.pin_mut(),
            name,
            &box6(&bbox),
            &clamped,
            w,
            &write::flat(&matrix_of(transform)),
        )
        .map_err(|e| map_err(path, e))?;
    }
    finish(path, wr, file_meta)
}
