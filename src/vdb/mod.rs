//! OpenVDB I/O: the only door to the C++ shim in `cpp/` (the cxx bridge is the private `ffi`).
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
//! - **Untrusted input**: OpenVDB 10's reader is not memory-safe on corrupt files (a flipped size
//!   field in a blosc chunk makes `bloscFromStream` read past its buffer and abort in malloc; a
//!   truncated header made it loop on a bogus count). Two defences run before OpenVDB parses a
//!   file for [`read_frame`], [`read_points`] and [`file_stats`]: (1) [`check_header`], an
//!   independent Rust pass over the header and grid descriptors (magic, version 213..=224, every
//!   count and string against the bytes left, every grid's end offset ≤ file length); (2) a full
//!   read of every grid in a forked child process ([`set_isolated_validation`], on by default;
//!   used by [`read_frame`], [`file_stats`], [`read_points`]); the parent then reads the file
//!   itself (C++ fills the frame's slices directly, leaf blocks in parallel). If the child errors, dies by a signal or times out
//!   (60 s + 1 s per 20 MB) the file is `Invalid`, and the parent never parses it. A success is
//!   cached per (device, inode, size, mtime, ctime) (taken before the fork, kept only if unchanged
//!   after it, and not for a file changed in the last 2 s, whose timestamps could survive a second
//!   write), so re-reading an unchanged file does not fork again ([`clear_validation_cache`]).
//!   Every call into
//!   OpenVDB holds a process-wide `RwLock` shared and the fork holds it exclusively, so no other
//!   thread is inside OpenVDB (holding a registry mutex) when the child is forked.
//!   [`list_grids`] runs only the header pass (metadata reads were not seen to crash).
//! - **Writing**: voxels whose value is exactly the background (0, tolerance 0) are inactive; every
//!   other voxel is active. Blosc compression (zip if blosc is missing) + active mask. Writes go to a
//!   temporary file next to the target, then rename (src/atomic.rs).

mod ffi;
mod header;

use crate::atomic;
use crate::error::{Error, Result};
use crate::field::{FireFrame, IndexBox, Transform};
use crate::flakes::Flakes;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

pub use header::{check as check_header, Descriptor};

static ISOLATED: AtomicBool = AtomicBool::new(true);

/// Every call into OpenVDB holds this lock shared; `fork()` for an isolated read holds it
/// exclusively, so no other thread is inside OpenVDB (holding one of its registry mutexes) when the
/// child is forked — a forked child inheriting a locked mutex would deadlock.
static VDB_LOCK: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn vdb_shared() -> std::sync::RwLockReadGuard<'static, ()> {
    VDB_LOCK.read().unwrap_or_else(|e| e.into_inner())
}

fn vdb_exclusive() -> std::sync::RwLockWriteGuard<'static, ()> {
    VDB_LOCK.write().unwrap_or_else(|e| e.into_inner())
}

/// Turn the isolated validation (module docs, "Untrusted input") on or off for the process.
/// On by default; turn it off only for files this process wrote itself.
pub fn set_isolated_validation(on: bool) {
    ISOLATED.store(on, Ordering::Relaxed);
}

/// Whether full reads first validate the file in a forked child.
pub fn isolated_validation() -> bool {
    ISOLATED.load(Ordering::Relaxed)
}

/// Validate a file the way [`read_frame`] does before reading it: the header pass
/// ([`check_header`]) and, if enabled, a full read of every grid in a forked child.
pub fn validate(path: &Path) -> Result<()> {
    Opened::open_validated(path).map(|_| ())
}

/// Identity of a file's contents for the validation cache: device, inode, size, and the
/// modification and status-change times to the nanosecond. Any write to the file changes the
/// ctime, which user code cannot set back, so a cached "valid" never covers changed bytes.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct FileKey {
    dev: u64,
    ino: u64,
    size: u64,
    mtime: (i64, i64),
    ctime: (i64, i64),
}

impl FileKey {
    fn of(path: &Path) -> Option<FileKey> {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(path).ok()?;
        Some(FileKey {
            dev: m.dev(),
            ino: m.ino(),
            size: m.size(),
            mtime: (m.mtime(), m.mtime_nsec()),
            ctime: (m.ctime(), m.ctime_nsec()),
        })
    }
}

/// Files whose isolated validation succeeded (bounded; cleared when full).
static VALIDATED: std::sync::Mutex<Option<std::collections::HashSet<FileKey>>> =
    std::sync::Mutex::new(None);
const VALIDATED_MAX: usize = 1 << 16;

fn validated_before(k: &FileKey) -> bool {
    let g = VALIDATED.lock().unwrap_or_else(|e| e.into_inner());
    g.as_ref().is_some_and(|s| s.contains(k))
}

/// A file changed less than this long ago is not cached: file timestamps come from a coarse clock
/// (a few ms on Linux, 2 s on some file systems), so a second write right after the validated one
/// could leave (size, mtime, ctime) unchanged ("racy" entries, as in git's index).
const RACY_SECS: i64 = 2;

fn remember_validated(k: FileKey) {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    if now - k.mtime.0.max(k.ctime.0) <= RACY_SECS {
        return;
    }
    let mut g = VALIDATED.lock().unwrap_or_else(|e| e.into_inner());
    let s = g.get_or_insert_with(Default::default);
    if s.len() >= VALIDATED_MAX {
        s.clear();
    }
    s.insert(k);
}

/// Forget every cached isolated validation, so the next read of any file forks the validating
/// child again (benches measure the cold cost with it; a process never needs it for safety).
pub fn clear_validation_cache() {
    let mut g = VALIDATED.lock().unwrap_or_else(|e| e.into_inner());
    *g = None;
}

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
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            names: GridNames::default(),
            bbox: None,
            max_voxels: DEFAULT_MAX_VOXELS,
            frame: 0,
        }
    }
}

/// A metadata value to write.
#[derive(Clone, Debug, PartialEq)]
pub enum MetaValue {
    Str(String),
    Float(f64),
    Int(i64),
}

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
    if let Some(m) = msg.strip_prefix("notsupported: ") {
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

fn check_file(path: &Path) -> Result<()> {
    let md = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !md.is_file() {
        return Err(Error::invalid(path, "not a regular file"));
    }
    if md.len() == 0 {
        return Err(Error::invalid(path, "empty file (0 bytes)"));
    }
    Ok(())
}

struct Opened {
    path: PathBuf,
    f: cxx::UniquePtr<ffi::VdbFile>,
}

impl Opened {
    /// Header pass + OpenVDB open (metadata only).
    fn open(path: &Path) -> Result<Opened> {
        check_file(path)?;
        header::check(path)?;
        let _g = vdb_shared();
        let f = ffi::open_vdb(path_str(path)?).map_err(|e| map_err(path, e))?;
        Ok(Opened {
            path: path.to_path_buf(),
            f,
        })
    }
    /// [`Opened::open`] after the isolated full read (if enabled).
    fn open_validated(path: &Path) -> Result<Opened> {
        check_file(path)?;
        header::check(path)?;
        if isolated_validation() {
            let before = FileKey::of(path);
            if !before.as_ref().is_some_and(validated_before) {
                let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
                let timeout = 60.0 + len as f64 / 20e6;
                let _g = vdb_exclusive();
                let why = ffi::validate_isolated(path_str(path)?, timeout)
                    .map_err(|e| map_err(path, e))?;
                if !why.is_empty() {
                    return Err(Error::invalid(path, why));
                }
                // remember only if the file did not change while the child read it
                if let Some(k) = before.filter(|k| FileKey::of(path).as_ref() == Some(k)) {
                    remember_validated(k);
                }
            }
        }
        Opened::open(path)
    }
    fn grids(&mut self) -> Result<Vec<GridInfo>> {
        let _g = vdb_shared();
        let raw = ffi::file_grids(self.f.pin_mut()).map_err(|e| map_err(&self.path, e))?;
        raw.into_iter()
            .map(|g| convert_info(&self.path, g))
            .collect()
    }
    fn read_float(&mut self, grid: &str, bbox: &IndexBox, out: &mut [f32]) -> Result<()> {
        let _g = vdb_shared();
        ffi::read_float_dense(self.f.pin_mut(), grid, &box6(bbox), out)
            .map_err(|e| map_err(&self.path, e))
    }
    fn read_float_staggered(
        &mut self,
        grid: &str,
        bbox: &IndexBox,
        axis: usize,
        out: &mut [f32],
    ) -> Result<()> {
        let _g = vdb_shared();
        ffi::read_float_staggered(self.f.pin_mut(), grid, &box6(bbox), axis as u8, out)
            .map_err(|e| map_err(&self.path, e))
    }
    fn read_vec3_staggered(
        &mut self,
        grid: &str,
        bbox: &IndexBox,
        out: [&mut [f32]; 3],
    ) -> Result<()> {
        let [x, y, z] = out;
        let _g = vdb_shared();
        ffi::read_vec3_staggered(self.f.pin_mut(), grid, &box6(bbox), x, y, z)
            .map_err(|e| map_err(&self.path, e))
    }
    fn read_vec3(&mut self, grid: &str, bbox: &IndexBox, out: [&mut [f32]; 3]) -> Result<()> {
        let [x, y, z] = out;
        let _g = vdb_shared();
        ffi::read_vec3_dense(self.f.pin_mut(), grid, &box6(bbox), x, y, z)
            .map_err(|e| map_err(&self.path, e))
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

// ---------------------------------------------------------------------------------------------
// listing and statistics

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
/// full-read validation `inspect` uses: a corrupt voxel buffer fails here.
pub fn file_stats(path: &Path) -> Result<Vec<(GridInfo, GridStats)>> {
    let mut o = Opened::open_validated(path)?;
    let grids = o.grids()?;
    let mut out = Vec::with_capacity(grids.len());
    for g in grids {
        let _g = vdb_shared();
        let s = ffi::grid_stats(o.f.pin_mut(), &g.name).map_err(|e| map_err(path, e))?;
        out.push((
            g,
            GridStats {
                value_count: s.value_count,
                nonfinite: s.nonfinite,
                min: s.min,
                max: s.max,
            },
        ));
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

// ---------------------------------------------------------------------------------------------
// read_frame

/// Where a velocity comes from.
enum VelSource {
    Vec3(GridInfo),
    Split([GridInfo; 3]),
}

fn find_role<'a>(
    grids: &'a [GridInfo],
    aliases: &[String],
    ok: impl Fn(&GridInfo) -> bool,
) -> Option<&'a GridInfo> {
    aliases
        .iter()
        .find_map(|a| grids.iter().find(|g| &g.name == a && ok(g)))
}

fn grid_list(grids: &[GridInfo]) -> String {
    if grids.is_empty() {
        return "no grids".into();
    }
    grids
        .iter()
        .map(|g| format!("{} ({})", g.name, g.value_type))
        .collect::<Vec<_>>()
        .join(", ")
}

fn find_vel(grids: &[GridInfo], aliases: &[String]) -> Option<VelSource> {
    if let Some(g) = find_role(grids, aliases, GridInfo::is_vec3) {
        return Some(VelSource::Vec3(g.clone()));
    }
    for a in aliases {
        for sep in [".", "_"] {
            let comp = ["x", "y", "z"].map(|c| {
                let n = format!("{a}{sep}{c}");
                grids.iter().find(|g| g.name == n && g.is_scalar()).cloned()
            });
            if let [Some(x), Some(y), Some(z)] = comp {
                return Some(VelSource::Split([x, y, z]));
            }
        }
    }
    None
}

fn missing(path: &Path, role: &str, aliases: &[String], grids: &[GridInfo]) -> Error {
    Error::MissingGrid {
        path: path.into(),
        role: role.into(),
        wanted: aliases.join(", "),
        found: grid_list(grids),
    }
}

/// Check that every used grid has the same axis-aligned affine map; return it.
fn common_transform(path: &Path, used: &[&GridInfo]) -> Result<Transform> {
    let first = used[0];
    for g in used {
        if !g.linear {
            return Err(Error::not_supported(
                path,
                format!("grid {}: non-affine (frustum/nonlinear) transform", g.name),
            ));
        }
        let m = &g.transform;
        for r in 0..3 {
            for c in 0..3 {
                if r != c && m[r][c].abs() > 1e-12 * m[r][r].abs().max(m[c][c].abs()) {
                    return Err(Error::not_supported(
                        path,
                        format!(
                            "grid {}: rotated or sheared transform (only axis-aligned maps are supported)",
                            g.name
                        ),
                    ));
                }
            }
            if !(m[r][r] > 0.0) {
                return Err(Error::not_supported(
                    path,
                    format!(
                        "grid {}: non-positive scale {} on axis {r} (mirrored maps are not supported)",
                        g.name, m[r][r]
                    ),
                ));
            }
        }
        let h = first.transform[0][0]
            .abs()
            .max(first.transform[1][1].abs())
            .max(first.transform[2][2].abs());
        for r in 0..3 {
            for c in 0..4 {
                if (m[r][c] - first.transform[r][c]).abs() > 1e-9 * h {
                    return Err(Error::not_supported(
                        path,
                        format!(
                            "grids {} and {} have different transforms ({:?} vs {:?}); resample them onto one grid first",
                            first.name, g.name, first.transform, g.transform
                        ),
                    ));
                }
            }
        }
    }
    let m = &first.transform;
    Ok(Transform {
        // OpenVDB's voxelSize() (the map's own scale) is exact where the recomposed matrix may be
        // off by an ulp.
        voxel_size: first.voxel_size,
        origin: [m[0][3], m[1][3], m[2][3]],
    })
}

/// Cells a grid's active box covers (a staggered grid's faces [a, b] touch cells [a−1, b]).
fn cell_box(g: &GridInfo, axes: [bool; 3]) -> IndexBox {
    match g.bbox {
        None => IndexBox::empty(),
        Some(mut b) => {
            for a in 0..3 {
                if axes[a] {
                    b.min[a] -= 1;
                }
            }
            b
        }
    }
}

/// Which grids of a file [`read_frame`] would use for each role (no voxels read).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Roles {
    pub density: Option<String>,
    pub temperature: Option<String>,
    /// One vec3 grid name, or three split component names joined by ','.
    pub vel: Option<String>,
    pub vel_staggered: bool,
    pub flame: Option<String>,
    pub fuel: Option<String>,
}

/// Resolve the grid roles of a file's grids with the given aliases.
pub fn roles(grids: &[GridInfo], names: &GridNames) -> Roles {
    let name = |g: Option<&GridInfo>| g.map(|g| g.name.clone());
    let (vel, vel_staggered) = match find_vel(grids, &names.vel) {
        Some(VelSource::Vec3(g)) => (Some(g.name.clone()), g.is_staggered()),
        Some(VelSource::Split(c)) => (
            Some(
                c.iter()
                    .map(|g| g.name.as_str())
                    .collect::<Vec<_>>()
                    .join(","),
            ),
            c.iter().any(GridInfo::is_staggered),
        ),
        None => (None, false),
    };
    Roles {
        density: name(find_role(grids, &names.density, GridInfo::is_scalar)),
        temperature: name(find_role(grids, &names.temperature, GridInfo::is_scalar)),
        vel,
        vel_staggered,
        flame: name(find_role(grids, &names.flame, GridInfo::is_scalar)),
        fuel: name(find_role(grids, &names.fuel, GridInfo::is_scalar)),
    }
}

/// Read one frame: density, temperature, velocity (+ flame, fuel if present) onto one dense box.
/// See the module docs for the box, staggering, transform and budget rules.
pub fn read_frame(path: &Path, opts: &ReadOptions) -> Result<FireFrame> {
    let mut o = Opened::open_validated(path)?;
    let grids = o.grids()?;
    let n = &opts.names;
    let density = find_role(&grids, &n.density, GridInfo::is_scalar)
        .ok_or_else(|| missing(path, "density", &n.density, &grids))?
        .clone();
    let temperature = find_role(&grids, &n.temperature, GridInfo::is_scalar)
        .ok_or_else(|| missing(path, "temperature", &n.temperature, &grids))?
        .clone();
    let vel = find_vel(&grids, &n.vel).ok_or_else(|| {
        let mut w = n.vel.clone();
        w.extend(n.vel.iter().map(|a| format!("{a}.x/.y/.z, {a}_x/_y/_z")));
        missing(path, "velocity", &w, &grids)
    })?;
    let flame = find_role(&grids, &n.flame, GridInfo::is_scalar).cloned();
    let fuel = find_role(&grids, &n.fuel, GridInfo::is_scalar).cloned();

    let mut used: Vec<&GridInfo> = vec![&density, &temperature];
    match &vel {
        VelSource::Vec3(g) => used.push(g),
        VelSource::Split(c) => used.extend(c.iter()),
    }
    used.extend(flame.iter());
    used.extend(fuel.iter());
    let transform = common_transform(path, &used)?;

    let bbox = match opts.bbox {
        Some(b) => b,
        None => {
            let mut b = IndexBox::empty();
            for g in &used {
                let axes = match &vel {
                    VelSource::Vec3(v) if v.name == g.name && v.is_staggered() => [true; 3],
                    VelSource::Split(c) => {
                        let mut ax = [false; 3];
                        for a in 0..3 {
                            ax[a] = c[a].name == g.name && g.is_staggered();
                        }
                        ax
                    }
                    _ => [false; 3],
                };
                b = b.union(&cell_box(g, axes));
            }
            b
        }
    };
    let voxels = bbox.voxel_count();
    if voxels > opts.max_voxels {
        let biggest = used
            .iter()
            .max_by_key(|g| g.bbox.map(|b| b.voxel_count()).unwrap_or(0))
            .map(|g| g.name.clone())
            .unwrap_or_default();
        let d = bbox.dims();
        return Err(Error::VoxelBudget {
            path: path.into(),
            grid: biggest,
            dims: [d[0] as u64, d[1] as u64, d[2] as u64],
            voxels,
            budget: opts.max_voxels,
        });
    }

    let mut f = FireFrame::zeroed(opts.frame, bbox, transform);
    if bbox.is_empty() {
        return Ok(f);
    }
    if flame.is_some() {
        f.flame = Some(vec![0f32; f.len()]);
    }
    if fuel.is_some() {
        f.fuel = Some(vec![0f32; f.len()]);
    }
    // one request per grid to read: name, vec3?, box to read, staggered axes, destination
    let mut reqs: Vec<Req> = vec![
        Req::scalar(&density.name, Dest::Density),
        Req::scalar(&temperature.name, Dest::Temperature),
    ];
    match &vel {
        VelSource::Vec3(g) => {
            let st = [g.is_staggered(); 3];
            reqs.push(Req {
                name: g.name.clone(),
                vec3: true,
                stagger: st,
                dest: Dest::VelAll,
            });
        }
        VelSource::Split(c) => {
            for a in 0..3 {
                let mut st = [false; 3];
                st[a] = c[a].is_staggered();
                reqs.push(Req {
                    name: c[a].name.clone(),
                    vec3: false,
                    stagger: st,
                    dest: Dest::Vel(a),
                });
            }
        }
    }
    if let Some(g) = &flame {
        reqs.push(Req::scalar(&g.name, Dest::Flame));
    }
    if let Some(g) = &fuel {
        reqs.push(Req::scalar(&g.name, Dest::Fuel));
    }

    // (the file was validated in a forked child by `open_validated` when isolation is on)
    // Every request writes straight into the frame's arrays (C++ fills the Rust slices); a
    // staggered grid is averaged to cell centres in the same pass (no padded staging copy).
    for r in &reqs {
        match (r.vec3, r.stagger.iter().position(|&s| s)) {
            (false, None) => {
                let dst = dest_mut(&mut f, &r.dest, 0);
                o.read_float(&r.name, &bbox, dst)?;
            }
            (false, Some(axis)) => {
                let dst = dest_mut(&mut f, &r.dest, 0);
                o.read_float_staggered(&r.name, &bbox, axis, dst)?;
            }
            (true, None) => {
                let [x, y, z] = &mut f.vel;
                o.read_vec3(&r.name, &bbox, [x, y, z])?;
            }
            (true, Some(_)) => {
                let [x, y, z] = &mut f.vel;
                o.read_vec3_staggered(&r.name, &bbox, [x, y, z])?;
            }
        }
    }
    Ok(f)
}

/// Where a read grid goes in the frame.
enum Dest {
    Density,
    Temperature,
    /// One velocity component (split grids).
    Vel(usize),
    /// All three components (vec3 grid).
    VelAll,
    Flame,
    Fuel,
}

struct Req {
    name: String,
    vec3: bool,
    stagger: [bool; 3],
    dest: Dest,
}

impl Req {
    fn scalar(name: &str, dest: Dest) -> Req {
        Req {
            name: name.into(),
            vec3: false,
            stagger: [false; 3],
            dest,
        }
    }
}

fn dest_mut<'a>(f: &'a mut FireFrame, d: &Dest, comp: usize) -> &'a mut [f32] {
    match d {
        Dest::Density => &mut f.density,
        Dest::Temperature => &mut f.temperature,
        Dest::Vel(a) => &mut f.vel[*a],
        Dest::VelAll => &mut f.vel[comp],
        Dest::Flame => f.flame.as_mut().expect("flame allocated"),
        Dest::Fuel => f.fuel.as_mut().expect("fuel allocated"),
    }
}

// ---------------------------------------------------------------------------------------------
// writing

fn meta_in(m: &[(String, MetaValue)]) -> Vec<ffi::MetaIn> {
    m.iter()
        .map(|(k, v)| {
            let mut e = ffi::MetaIn {
                key: k.clone(),
                kind: 0,
                s: String::new(),
                f: 0.0,
                i: 0,
            };
            match v {
                MetaValue::Str(s) => e.s = s.clone(),
                MetaValue::Float(f) => {
                    e.kind = 1;
                    e.f = *f
                }
                MetaValue::Int(i) => {
                    e.kind = 2;
                    e.i = *i
                }
            }
            e
        })
        .collect()
}

fn flat(m: &[[f64; 4]; 4]) -> [f64; 16] {
    let mut o = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            o[r * 4 + c] = m[r][c];
        }
    }
    o
}

fn check_len(path: &Path, name: &str, bbox: &IndexBox, len: usize) -> Result<()> {
    if bbox.voxel_count() != len as u64 {
        return Err(Error::invalid(
            path,
            format!(
                "grid {name}: {len} values for a box of {} voxels",
                bbox.voxel_count()
            ),
        ));
    }
    Ok(())
}

fn add_grid(path: &Path, w: &mut cxx::UniquePtr<ffi::VdbWriter>, g: &GridData) -> Result<()> {
    match g {
        GridData::Float(g) => {
            check_len(path, &g.name, &g.bbox, g.values.len())?;
            let _g = vdb_shared();
            ffi::writer_add_float(
                w.pin_mut(),
                &g.name,
                &box6(&g.bbox),
                g.values,
                &g.class,
                g.half,
                &flat(&g.transform),
                0.0,
                &meta_in(&g.metadata),
            )
        }
        GridData::Vec3(g) => {
            for c in g.values {
                check_len(path, &g.name, &g.bbox, c.len())?;
            }
            let _g = vdb_shared();
            ffi::writer_add_vec3(
                w.pin_mut(),
                &g.name,
                &box6(&g.bbox),
                g.values[0],
                g.values[1],
                g.values[2],
                &g.class,
                &g.vector_type,
                g.half,
                &flat(&g.transform),
                0.0,
                &meta_in(&g.metadata),
            )
        }
    }
    .map_err(|e| map_err(path, e))
}

/// Write the assembled grids to `path` atomically.
fn finish(
    path: &Path,
    mut w: cxx::UniquePtr<ffi::VdbWriter>,
    meta: &[(String, MetaValue)],
) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() && !dir.is_dir() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
    }
    let tmp = atomic::temp_path_for(path);
    let _g = vdb_shared();
    let r = ffi::writer_write(
        w.pin_mut(),
        path_str(&tmp)?,
        &path.to_string_lossy(),
        &meta_in(meta),
    )
    .map_err(|e| Error::io(path, std::io::Error::other(e.what().to_string())));
    match r {
        Ok(()) => atomic::commit(&tmp, path),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Write arbitrary float / vec3 grids (tests, scene generator).
pub fn write_grids(path: &Path, grids: &[GridData], opts: &WriteOptions) -> Result<()> {
    path_str(path)?;
    let mut w = {
        let _g = vdb_shared();
        ffi::new_writer()
    };
    for g in grids {
        add_grid(path, &mut w, g)?;
    }
    finish(path, w, &opts.metadata)
}

/// Write a fire frame: `density`, `temperature` (fog volumes), `vel` (vec3s, cell-centred, class
/// unknown, half if `opts.half_vel`), `flame` and `fuel` if present. Exactly-zero voxels are inactive.
pub fn write_fire_frame(path: &Path, frame: &FireFrame, opts: &WriteOptions) -> Result<()> {
    let m = matrix_of(&frame.transform);
    let fl = |name: &str, v: &'static str, values| {
        GridData::Float(FloatGridData {
            name: name.into(),
            bbox: frame.bbox,
            values,
            class: v.into(),
            half: false,
            transform: m,
            metadata: vec![],
        })
    };
    let mut grids = vec![
        fl("density", "fog volume", &frame.density[..]),
        fl("temperature", "fog volume", &frame.temperature[..]),
        GridData::Vec3(Vec3GridData {
            name: "vel".into(),
            bbox: frame.bbox,
            values: [&frame.vel[0], &frame.vel[1], &frame.vel[2]],
            class: "unknown".into(),
            vector_type: "contravariant relative".into(),
            half: opts.half_vel,
            transform: m,
            metadata: vec![],
        }),
    ];
    if let Some(v) = &frame.flame {
        grids.push(fl("flame", "fog volume", v));
    }
    if let Some(v) = &frame.fuel {
        grids.push(fl("fuel", "fog volume", v));
    }
    if frame.bbox.is_empty() {
        // An empty frame: write empty grids (a zero-size box would be rejected by OpenVDB's Dense).
        let one = IndexBox::new([0; 3], [0; 3]);
        let z = [0f32; 1];
        for g in grids.iter_mut() {
            match g {
                GridData::Float(g) => {
                    g.bbox = one;
                    g.values = &z;
                }
                GridData::Vec3(g) => {
                    g.bbox = one;
                    g.values = [&z, &z, &z];
                }
            }
        }
        return write_grids(path, &grids, opts);
    }
    write_grids(path, &grids, opts)
}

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
    Ok(Flakes {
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
    })
}
