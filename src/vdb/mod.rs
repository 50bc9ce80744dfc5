//! OpenVDB I/O: the only door to the C++ shim in `cpp/` (the cxx bridge is the private `ffi`).
//!
//! Modules: `header` (the independent header pass), `isolation` (the process-wide OpenVDB lock,
//! the isolated reader process and the validation cache), `list` (grids, metadata, statistics), `read`
//! ([`read_frame`]: roles, boxes, staggered velocity), `write` (grids), `points` (VDB points).
//!
//! Conventions (ARCHITECTURE.md, "OpenVDB bridge"):
//! - **Transforms** are 4×4 index→world matrices, row-major, column-vector convention:
//!   `world = M · [i j k 1]ᵀ` (translation in the last column; OpenVDB stores the transpose).
//!   [`read_frame`] accepts only axis-aligned affine maps (diagonal scale + translation, i.e. what
//!   [`Transform`] can express) and requires every grid it uses to have the *same* map (relative
//!   tolerance 1e-9 of the voxel size). Anything else is refused with `NotSupported` naming the two
//!   grids: resampling would silently change the data, and no fire solver we target writes mixed
//!   transforms.
//! - **Staggered velocity** (grid class "staggered", a metadata flag only): MAC convention of
//!   mantaflow. The x component stored at voxel (i,j,k) is the face between cells i-1 and i, i.e. at
//!   index x = i − ½ (y, z likewise). Cell centre: `u(i) = ½ (U(i) + U(i+1))`, `v(j) = ½ (V(j) + V(j+1))`,
//!   `w(k) = ½ (W(k) + W(k+1))`. The reader fetches one extra layer on the + side of the box for this,
//!   and a staggered grid's active box [a, b] contributes cells [a−1, b] to the union box.
//! - **Split velocity**: three float grids `<alias>.x/.y/.z` or `<alias>_x/_y/_z` for every velocity
//!   alias (so `vel.x`, `vel_x`, `velocity.x`, `v.x`, …). A split grid of class "staggered" is averaged
//!   along its own axis.
//! - **Values** are read as stored (half floats are widened by OpenVDB); no unit conversion happens
//!   here: the velocity is whatever the file holds (mantaflow: cells per time unit). Callers apply
//!   unit flags.
//! - **Box**: `ReadOptions::bbox` if given, otherwise the union of the active boxes of the grids used.
//!   Voxels outside a grid's active set read as the grid's value there (background, usually 0).
//! - **Voxel budget**: a box of more than `max_voxels` voxels is refused with `VoxelBudget` before
//!   any allocation. Default [`DEFAULT_MAX_VOXELS`] = 200 M: a frame holds up to 7 f32 grids
//!   (28 B/voxel → 5.6 GB; OpenVDB writes straight into them, no staging buffer, staggered faces
//!   averaged during the copy) plus the decoded trees, and two frames are in flight, which keeps
//!   the peak well under the 24 GB machine.
//! - **Axis length**: a box longer than [`crate::limits::MAX_AXIS_VOXELS`] (2²⁴) voxels along
//!   any axis is refused (`NotSupported`, naming the file and the grid) before any allocation: a
//!   thin box passes the budget, but the vector kernels' f32 index arithmetic needs every axis's
//!   last centre exact in f32.
//! - **Untrusted input**: OpenVDB 10's reader is not memory-safe on corrupt files (a flipped size
//!   field in a blosc chunk makes `bloscFromStream` read past its buffer and abort in malloc; a
//!   truncated header made it loop on a bogus count). Two defences run before OpenVDB parses a
//!   file for [`read_frame`], [`read_points`] and [`file_stats`]: (1) [`check_header`], an
//!   independent Rust pass over the header and grid descriptors (magic, version 213..=224, every
//!   count and string against the bytes left, every grid's end offset ≤ file length, every tree
//!   and leaf buffer against the bytes present, every walked grid's statistics metadata (value,
//!   mask and points trees: the active box and count [`list_grids`] reports and the box is
//!   sized from) against its tree;
//!   with isolation on, for [`read_frame`] and [`file_stats`] it runs in the isolated reader,
//!   on that process's own read-only mapping of the file, with the same messages, so this
//!   process reads no byte of the file; [`read_points`] and the validation of [`list_grids`]
//!   still run it here); (2) with
//!   isolation on ([`set_isolated_validation`], the default) this process never parses the file:
//!   a long-lived **isolated reader process** (`cpp/isolated.cpp`, forked once at first use and
//!   reused for every file after) opens it, lists its grids (this process resolves the roles, the
//!   box and the budget from that list), decodes the grids a frame needs and fills the dense
//!   arrays straight into a shared memory file (memfd) this process created before the fork; this
//!   process copies each array into the frame (a `memcpy` from its own read-only mapping of the
//!   memfd, made once per growth of the memfd and kept across frames and readers; the memfd is
//!   sealed against shrinking (a seal that does not hold fails the start), so no reader can make
//!   that mapping fault with SIGBUS) while the reader decodes the next grid. So a frame
//!   costs one decompression, as with `--trust-input`, plus one memory copy. The reader decodes
//!   float and vec3s grids of the standard tree (not staggered) itself, from its mapping of the
//!   file, by the plan the header pass made of each grid (`cpp/read.cpp` `direct_fill`: OpenVDB's
//!   `readCompressedValues` step for step, no tree built, the same bits as OpenVDB's read and
//!   fill); every other grid, and one the decoder cannot decode, is read by OpenVDB. A reader that errors,
//!   dies by a signal or does not answer in time (60 s + 1 s per 20 MB) makes the file `Invalid`
//!   (naming it and the signal); it is killed and a fresh one forked for the next file.
//!   [`file_stats`] runs in the reader too. [`read_points`] and [`validate`] still parse in this
//!   process, after the reader read every grid; that success is cached per (device, inode, size,
//!   mtime, ctime) (taken before the request, kept only if unchanged after it, and not for a file
//!   changed in the last 2 s, whose timestamps could survive a second write), so validating an
//!   unchanged file again does not ask the reader ([`clear_validation_cache`]). Every call into
//!   OpenVDB holds a process-wide `RwLock` shared and the fork holds it exclusively, so no other
//!   thread is inside OpenVDB (holding a registry mutex) when the reader is forked.
//!   [`list_grids`] runs only the header pass (metadata reads were not seen to crash).
//! - **Writing**: voxels whose value is exactly the background (0, tolerance 0) are inactive; every
//!   other voxel is active. Blosc compression (zip if blosc is missing) + active mask. Writes go to a
//!   temporary file next to the target, then rename (src/atomic.rs).

mod ffi;
mod grid;
mod header;
mod isolation;
mod list;
mod points;
mod read;
mod write;

use crate::atomic;
use crate::error::{Error, Result};
use crate::field::{FireFrame, IndexBox, Transform};
use crate::flakes::Flakes;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

pub use grid::{read_world_grid, write_level_set, GridUse, MASK_SLACK};
pub use header::{check as check_header, Descriptor};
pub use isolation::{
    clear_validation_cache, isolated_reader_fault, isolated_reader_pid, isolated_reader_requests,
    isolated_validation, set_isolated_validation, stop_isolated_reader, validate, with_isolation,
};
use isolation::{vdb_shared, Opened};
pub use list::{
    bench_bare_read, blosc_chunk_decode, compress, direct_blosc_counts, drop_page_cache,
    file_metadata, file_stats, fill_avx2_available, list_grids, read_grid_dense_direct,
    read_grid_dense_kernel, write_decoder_cases, FillKernel,
};
pub use points::{
    build_points, point_attributes, read_points, read_points_with_attributes, write_points,
    write_points_with, PointsGrid,
};
use read::grid_list;
pub use read::{frame_box, read_frame, read_frame_reusing, roles, Roles};
use write::finish;
pub use write::{write_fire_frame, write_grids};

/// Default voxel budget (see the module docs for the arithmetic).
pub const DEFAULT_MAX_VOXELS: u64 = 200_000_000;

/// One grid of a file, from its metadata (no voxels read, except for point grids whose count needs
/// the tree, and for old files without the `file_*` statistics).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct GridInfo {
    pub name: String,
    /// OpenVDB's value type name ("float", "vec3s", "double", "int32", …) or "points".
    pub value_type: String,
    /// "fog volume", "level set", "staggered", "unknown".
    pub class: String,
    /// "invariant", "covariant", "contravariant relative", …
    pub vector_type: String,
    pub voxel_size: [f64; 3],
    /// index→world, row-major, column-vector convention (module docs). Identity for non-affine maps.
    pub transform: [[f64; 4]; 4],
    /// Whether the map is affine (OpenVDB `isLinear`).
    pub linear: bool,
    pub active_voxels: u64,
    /// Active voxel bounding box; `None` for an empty grid.
    pub bbox: Option<IndexBox>,
    pub saved_as_half: bool,
    /// Number of points for a PointDataGrid.
    pub point_count: Option<u64>,
    /// Grid metadata as strings (OpenVDB's `str()` of each value).
    pub metadata: Vec<(String, String)>,
}

impl GridInfo {
    fn is_scalar(&self) -> bool {
        self.value_type == "float" || self.value_type == "double"
    }
    fn is_vec3(&self) -> bool {
        self.value_type == "vec3s" || self.value_type == "vec3d"
    }
    fn is_staggered(&self) -> bool {
        self.class == "staggered"
    }
}

/// Active-value statistics of one grid (computed in C++ over the sparse tree, never densified).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct GridStats {
    /// Active values (voxels + tile voxels), or the point count for point grids.
    pub value_count: u64,
    /// Active values that are NaN or ±Inf (not included in min/max).
    pub nonfinite: u64,
    /// Per component (1 for scalars, 3 for vectors); empty when there is nothing finite or the type
    /// has no ordering we report (points, bool, …).
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

/// Grid name aliases per role; the first name found in the file wins.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GridNames {
    pub density: Vec<String>,
    pub temperature: Vec<String>,
    pub vel: Vec<String>,
    pub flame: Vec<String>,
    pub fuel: Vec<String>,
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

impl Default for GridNames {
    /// Houdini (density, temperature, vel, flame, heat), Blender (density, heat, velocity, flame,
    /// fuel, temperature), mantaflow (density, heat, vel, flame, fuel), EmberGen (density,
    /// temperature/heat, vel/velocity, flame).
    fn default() -> Self {
        GridNames {
            density: strings(&["density"]),
            temperature: strings(&["temperature", "heat", "temp"]),
            vel: strings(&["vel", "velocity", "v"]),
            flame: strings(&["flame", "flames", "fire"]),
            fuel: strings(&["fuel"]),
        }
    }
}

/// Options of [`read_frame`].
#[derive(Clone, Debug, PartialEq)]
pub struct ReadOptions {
    pub names: GridNames,
    /// Read exactly this box instead of the union of the active boxes.
    pub bbox: Option<IndexBox>,
    pub max_voxels: u64,
    /// Frame number stored in the returned [`FireFrame`].
    pub frame: i64,
    /// Also read the flame and fuel grids when the file has them (default). No flake method uses
    /// them, so `run` reads without (`FireInput::read`): the box and the transform check still
    /// cover them, so the frame is the same but for `flame` / `fuel` being `None`.
    pub flame_fuel: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            names: GridNames::default(),
            bbox: None,
            max_voxels: DEFAULT_MAX_VOXELS,
            frame: 0,
            flame_fuel: true,
        }
    }
}

pub use crate::meta::MetaValue;

/// Options of the grid writers.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WriteOptions {
    /// Store the velocity grid as half floats.
    pub half_vel: bool,
    /// File-level metadata.
    pub metadata: Vec<(String, MetaValue)>,
}

/// A dense float grid to write (x-fastest over `bbox`).
#[derive(Clone, Debug)]
pub struct FloatGridData<'a> {
    pub name: String,
    pub bbox: IndexBox,
    pub values: &'a [f32],
    /// "fog volume", "level set", "staggered", "unknown".
    pub class: String,
    pub half: bool,
    /// index→world (module convention).
    pub transform: [[f64; 4]; 4],
    pub metadata: Vec<(String, MetaValue)>,
}

/// A dense vec3 grid to write, one x-fastest array per component.
#[derive(Clone, Debug)]
pub struct Vec3GridData<'a> {
    pub name: String,
    pub bbox: IndexBox,
    pub values: [&'a [f32]; 3],
    pub class: String,
    /// "invariant", "covariant", "covariant normalize", "contravariant relative",
    /// "contravariant absolute"; empty = OpenVDB default.
    pub vector_type: String,
    pub half: bool,
    pub transform: [[f64; 4]; 4],
    pub metadata: Vec<(String, MetaValue)>,
}

/// A grid for [`write_grids`].
#[derive(Clone, Debug)]
pub enum GridData<'a> {
    Float(FloatGridData<'a>),
    Vec3(Vec3GridData<'a>),
}

/// The 4×4 matrix of an axis-aligned [`Transform`].
pub fn matrix_of(t: &Transform) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for a in 0..3 {
        m[a][a] = t.voxel_size[a];
        m[a][3] = t.origin[a];
    }
    m[3][3] = 1.0;
    m
}

/// A uniform-scale matrix (voxel size `h`, index 0 at the world origin).
pub fn uniform_matrix(h: f64) -> [[f64; 4]; 4] {
    matrix_of(&Transform::uniform(h))
}

// ---------------------------------------------------------------------------------------------
// error plumbing

fn path_str(path: &Path) -> Result<&str> {
    path.to_str()
        .ok_or_else(|| Error::not_supported(path, "path is not valid UTF-8"))
}

/// Map a tagged C++ message onto the crate's errors (see cpp/shim.h).
fn map_err(path: &Path, e: cxx::Exception) -> Error {
    let msg = e.what();
    let strip = |m: &str| -> String {
        let p = path.to_string_lossy();
        let m = m.strip_prefix(p.as_ref()).unwrap_or(m);
        m.trim_start_matches(": ").to_string()
    };
    if let Some(m) = msg.strip_prefix("io: ") {
        // "what [errno N]" from the bridge: the OS error itself, with its kind and text
        let errno = m
            .strip_suffix(']')
            .and_then(|r| r.rsplit_once(" [errno "))
            .and_then(|(what, n)| Some((what, n.parse::<i32>().ok()?)));
        match errno {
            Some((what, n)) => {
                let os = std::io::Error::from_raw_os_error(n);
                Error::io(
                    path,
                    std::io::Error::new(os.kind(), format!("{}: {os}", strip(what))),
                )
            }
            None => Error::io(path, std::io::Error::other(strip(m))),
        }
    } else if let Some(m) = msg.strip_prefix("notsupported: ") {
        Error::not_supported(path, strip(m))
    } else if let Some(m) = msg.strip_prefix("missinggrid: ") {
        Error::MissingGrid {
            path: path.into(),
            role: "grid".into(),
            wanted: strip(m),
            found: "other grids".into(),
        }
    } else {
        Error::invalid(path, strip(msg.strip_prefix("invalid: ").unwrap_or(msg)))
    }
}

fn box6(b: &IndexBox) -> [i32; 6] {
    [b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]]
}

fn convert_info(path: &Path, g: ffi::GridInfoC) -> Result<GridInfo> {
    if g.voxel_size.len() != 3 || g.transform.len() != 16 {
        return Err(Error::invalid(
            path,
            format!("grid {}: bad transform", g.name),
        ));
    }
    let mut t = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            t[r][c] = g.transform[r * 4 + c];
        }
    }
    let bbox = if g.bbox.len() == 6 {
        Some(IndexBox::new(
            [g.bbox[0], g.bbox[1], g.bbox[2]],
            [g.bbox[3], g.bbox[4], g.bbox[5]],
        ))
    } else {
        None
    };
    Ok(GridInfo {
        name: g.name,
        value_type: g.value_type,
        class: g.grid_class,
        vector_type: g.vector_type,
        voxel_size: [g.voxel_size[0], g.voxel_size[1], g.voxel_size[2]],
        transform: t,
        linear: g.linear,
        active_voxels: g.active_voxels,
        bbox,
        saved_as_half: g.saved_as_half,
        point_count: (g.point_count >= 0).then_some(g.point_count as u64),
        metadata: g.meta_keys.into_iter().zip(g.meta_vals).collect(),
    })
}
