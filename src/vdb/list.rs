//! Listing grids, file metadata and per-grid statistics.

use super::*;

/// The grids of a file from its metadata (no voxel read).
pub fn list_grids(path: &Path) -> Result<Vec<GridInfo>> {
    Opened::open(path)?.grids()
}

/// File-level metadata as strings.
pub fn file_metadata(path: &Path) -> Result<Vec<(String, String)>> {
    let o = Opened::open(path)?;
    let _g = vdb_shared();
    Ok(ffi::file_metadata(&o.f)
        .into_iter()
        .map(|m| (m.key, m.value))
        .collect())
}

/// Every grid with its statistics (reads every grid's voxels, sparse, no densify). This is also the
/// full-read validation `inspect` uses: a corrupt voxel buffer fails here. With isolation on, the
/// isolated reader lists the grids and computes the statistics (this process never parses the
/// file).
pub fn file_stats(path: &Path) -> Result<Vec<(GridInfo, GridStats)>> {
    let stats_of = |s: ffi::StatsC| GridStats {
        value_count: s.value_count,
        nonfinite: s.nonfinite,
        min: s.min,
        max: s.max,
    };
    if isolation::isolated_validation() {
        return isolation::with_reader(path, |path, timeout| {
            let grids = isolation::reader_open(path, timeout)?;
            let stats = isolation::conv(path, ffi::sandbox_stats(path_str(path)?, timeout))?;
            if stats.len() != grids.len() {
                return Err(Error::invalid(
                    path,
                    "the isolated reader returned statistics for a different number of grids",
                )
                .into());
            }
            Ok(grids
                .into_iter()
                .zip(stats.into_iter().map(stats_of))
                .collect())
        });
    }
    let mut o = Opened::open(path)?;
    let grids = o.grids()?;
    let mut out = Vec::with_capacity(grids.len());
    for g in grids {
        let _g = vdb_shared();
        let s = ffi::grid_stats(o.f.pin_mut(), &g.name).map_err(|e| map_err(path, e))?;
        out.push((g, stats_of(s)));
    }
    Ok(out)
}

/// Reference read for the bench: open `path`, read float grids `density` and `temperature` and
/// vec3 grid `vel`, copy each into a `std::vector` over the union box, return the sum of all values.
#[doc(hidden)]
pub fn bench_bare_read(path: &Path) -> Result<f64> {
    let _g = vdb_shared();
    ffi::bench_bare_read(path_str(path)?, "density", "temperature", "vel")
        .map_err(|e| map_err(path, e))
}

/// Flush and drop `path`'s pages from the page cache (`posix_fadvise(DONTNEED)`), so the next read
/// comes from the disk (benches: cold reads; needs no privileges).
#[doc(hidden)]
pub fn drop_page_cache(path: &Path) -> Result<()> {
    ffi::drop_page_cache(path_str(path)?).map_err(|e| map_err(path, e))
}
