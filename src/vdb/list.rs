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

/// Which copy of leaf blocks the dense fill uses for float and vec3s grids (not staggered):
/// `Auto` (what every read uses) = the AVX2 block kernels on a CPU with AVX2, else the
/// voxel-at-a-time loop; `Scalar` = always that loop; `Avx2` = the kernels, or a `NotSupported`
/// error without AVX2. All give the same bits: tests compare them ([`read_grid_dense_kernel`]).
#[doc(hidden)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FillKernel {
    Auto = 0,
    Scalar = 1,
    Avx2 = 2,
}

/// Tests and benches: the in-process dense fill of grid `grid` of `path` over `bbox` (as
/// `read_frame` with `--trust-input` does it, with `vec3` / `axis` as the frame read passes them:
/// `axis` −1, the staggered axis of a scalar grid, or 3 for a staggered vec3) through the fill
/// kernel chosen, into x-fastest arrays of `bbox.voxel_count()` floats (`out[0]` for a scalar
/// grid, all three for a vec3 grid; the others may be empty).
#[doc(hidden)]
pub fn read_grid_dense_kernel(
    path: &Path,
    grid: &str,
    bbox: &IndexBox,
    vec3: bool,
    axis: i8,
    kernel: FillKernel,
    out: [&mut [f32]; 3],
) -> Result<()> {
    let mut o = Opened::open(path)?;
    let [x, y, z] = out;
    let _g = vdb_shared();
    ffi::read_grid_dense_kernel(
        o.f.pin_mut(),
        grid,
        &box6(bbox),
        vec3,
        axis,
        kernel as u8,
        x,
        y,
        z,
    )
    .map_err(|e| map_err(path, e))
}

/// Tests: the direct decoder (what the isolated reader uses for float and vec3s grids of the
/// standard 5-4-3 tree, not staggered) run in this process on `path`'s grid `grid` over `bbox`,
/// into arrays as [`read_grid_dense_kernel`] fills them. `Ok(false)`: not a grid it decodes
/// (the reader uses OpenVDB for it); `Err`: the file refused by the header pass, or a grid that
/// does not decode (the reader then falls back to OpenVDB).
#[doc(hidden)]
pub fn read_grid_dense_direct(
    path: &Path,
    grid: &str,
    bbox: &IndexBox,
    vec3: bool,
    axis: i8,
    kernel: FillKernel,
    out: [&mut [f32]; 3],
) -> Result<bool> {
    let [x, y, z] = out;
    ffi::read_grid_dense_direct(
        path_str(path)?,
        grid,
        &box6(bbox),
        vec3,
        axis,
        kernel as u8,
        x,
        y,
        z,
    )
    .map_err(|e| map_err(path, e))
}

/// OpenVDB's `io::COMPRESS_*` flags, for [`write_decoder_cases`].
#[doc(hidden)]
pub mod compress {
    pub const NONE: u32 = 0;
    pub const ZIP: u32 = 0x1;
    pub const ACTIVE_MASK: u32 = 0x2;
    pub const BLOSC: u32 = 0x4;
}

/// Tests: write `path` with a float grid "s" and a vec3s grid "v" holding every case the direct
/// decoder handles (each inactive-value encoding of a leaf, an all-active and an all-inactive
/// leaf, special floats, tiles of both internal levels and the root, active and inactive, a
/// second upper node at negative coordinates, background −2.5), written by OpenVDB with the
/// compression flags `compression` ([`compress`]) and as half floats or not.
#[doc(hidden)]
pub fn write_decoder_cases(path: &Path, compression: u32, half: bool) -> Result<()> {
    let _g = vdb_shared();
    ffi::write_decoder_cases(path_str(path)?, compression, half).map_err(|e| map_err(path, e))
}

/// Whether this CPU runs the AVX2 fill kernels ([`FillKernel::Avx2`]).
#[doc(hidden)]
pub fn fill_avx2_available() -> bool {
    ffi::fill_avx2_available()
}

/// Tests: the blosc chunks [`read_grid_dense_direct`] decoded on this thread since the last
/// call, `[by the decoder's own blosc decoder, by libblosc]`; with `check`, from now on every
/// chunk its own decoder decodes is decoded by libblosc too and a difference fails the read.
#[doc(hidden)]
pub fn direct_blosc_counts(check: bool) -> [u64; 2] {
    let v = ffi::direct_blosc_counts(check);
    [v[0], v[1]]
}

/// Tests: one blosc chunk (all of `chunk`, `out.len()` bytes uncompressed) decoded as the direct
/// decoder decodes it, by its own decoder (`own`: `1` decoded, `0` handed to libblosc: not a
/// chunk of OpenVDB's kind, or it does not decode) or by libblosc (`1` decoded, `-1` not); `-2`
/// when the header's sizes do not match the chunk (refused before either sees it).
#[doc(hidden)]
pub fn blosc_chunk_decode(chunk: &[u8], own: bool, out: &mut [u8]) -> i32 {
    ffi::blosc_chunk_decode(chunk, own, out)
}
