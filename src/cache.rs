//! Every flake cache format by extension: the pure-Rust ones from [`fireflakes_caches`]
//! (.bgeo/.bgeo.gz/.geo/.geo.gz, PLY, .usda) and VDB points through the OpenVDB bridge.

pub use fireflakes_caches::*;

use crate::error::{Error, Result};
use crate::flakes::Flakes;
use crate::meta::MetaValue;
use std::path::Path;

/// Write `flakes` to `path` in the format its extension names. Atomic: on error the target is left
/// as it was and no temporary file stays behind.
pub fn write(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<()> {
    match format_for(path)? {
        Format::Vdb => write_vdb(path, flakes, meta),
        _ => fireflakes_caches::write(path, flakes, meta),
    }
}

/// Read a cache written by this tool (or by Houdini / any PLY writer / any OpenVDB points writer
/// for the point attributes). VDB points come back sorted by id.
pub fn read(path: &Path) -> Result<Flakes> {
    match format_for(path)? {
        Format::Vdb => Ok(sort_by_id(&crate::vdb::read_points(path)?)),
        _ => fireflakes_caches::read(path),
    }
}

/// [`read`], and which attributes the file held (for a `.vdb` the points' attribute names; a
/// reader fills absent ones with defaults, so a trainer must know).
pub fn read_with_attributes(path: &Path) -> Result<(Flakes, Attributes)> {
    match format_for(path)? {
        Format::Vdb => {
            let (f, a) = crate::vdb::read_points_with_attributes(path)?;
            Ok((sort_by_id(&f), a))
        }
        _ => fireflakes_caches::read_with_attributes(path),
    }
}

/// VDB points through the OpenVDB bridge (atomic there): a PointDataGrid "flakes" with voxel size
/// `meta.voxel_size`, file metadata `fireflakes_frame`, `fireflakes_fps`, `creator`.
fn write_vdb(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<()> {
    if !(meta.voxel_size.is_finite() && meta.voxel_size > 0.0) {
        return Err(Error::invalid(
            path,
            format!(
                "VDB points need a positive voxel size, got {}",
                meta.voxel_size
            ),
        ));
    }
    if !flakes.check() {
        return Err(Error::invalid(
            path,
            "flake columns have different lengths (internal error)",
        ));
    }
    let md = vec![
        ("fireflakes_frame".to_string(), MetaValue::Int(meta.frame)),
        ("fireflakes_fps".to_string(), MetaValue::Float(meta.fps)),
        (
            "creator".to_string(),
            MetaValue::Str(concat!("fireflakes ", env!("CARGO_PKG_VERSION")).to_string()),
        ),
    ];
    crate::vdb::write_points(path, flakes, meta.voxel_size, &md, meta.with_cd)
}
