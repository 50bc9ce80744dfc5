//! The cxx bridge to `cpp/` (private to `crate::vdb`). Kept in its own small file so that editing
//! the safe wrapper does not regenerate (and recompile) the C++ side.

// the bridge module is the whole file (cxx wants a `mod`), hence ffi::ffi
#[allow(clippy::module_inception)]
#[cxx::bridge(namespace = "ffvdb")]
pub(crate) mod ffi {
    /// Grid description read from the file's metadata (no voxels).
    struct GridInfoC {
        name: String,
        value_type: String,
        grid_class: String,
        vector_type: String,
        voxel_size: Vec<f64>,
        /// 16 numbers, row-major, column-vector convention: world = M * [i j k 1]^T.
        transform: Vec<f64>,
        /// The map is affine (OpenVDB `isLinear`); `transform` is meaningless otherwise.
        linear: bool,
        active_voxels: u64,
        /// min xyz, max xyz; empty when the grid has no active voxels.
        bbox: Vec<i32>,
        saved_as_half: bool,
        /// -1 unless the grid is a PointDataGrid.
        point_count: i64,
        meta_keys: Vec<String>,
        meta_vals: Vec<String>,
    }

    struct MetaC {
        key: String,
        value: String,
    }

    /// Metadata to write; `kind` 0 = string `s`, 1 = float `f`, 2 = int `i`.
    struct MetaIn {
        key: String,
        kind: u8,
        s: String,
        f: f64,
        i: i64,
    }

    /// Where one grid's tree lies in its file, for the direct decoder (cpp/read.cpp
    /// `direct_fill`): a grid the header pass walked to its end (file version ≥ 222, its own
    /// tree, standard leaves). Byte offsets in the file.
    struct GridPlanC {
        name: String,
        grid_type: String,
        /// The grid's compression flags (a u32) are here.
        grid_pos: u64,
        /// The root's tile count (its background value is just before).
        root_at: u64,
        /// The leaf buffers start here (the topology ends).
        block_pos: u64,
        end_pos: u64,
    }

    /// Active-value statistics (float: 1 component, vec3: 3).
    struct StatsC {
        value_count: u64,
        nonfinite: u64,
        min: Vec<f64>,
        max: Vec<f64>,
    }

    /// One grid of an isolated frame read: `dest` is the first of the seven frame arrays it fills
    /// (density, temperature, vel x, y, z, flame, fuel); a vec3 grid fills `dest..dest + 3`.
    struct ReadReqC {
        name: String,
        vec3: bool,
        /// As `read_grid_dense`.
        axis: i8,
        dest: u8,
    }

    /// Point attributes, world-space positions.
    struct PointsC {
        px: Vec<f32>,
        py: Vec<f32>,
        pz: Vec<f32>,
        vx: Vec<f32>,
        vy: Vec<f32>,
        vz: Vec<f32>,
        temperature: Vec<f32>,
        age: Vec<f32>,
        life: Vec<f32>,
        pscale: Vec<f32>,
        id: Vec<i32>,
        /// Ember columns, empty when the run does not track them: `orient` (x, y, z, w per
        /// point, quats in the file), `w` (x, y, z per point, rad/s), `ash` and `stuck` (0/1).
        orient: Vec<f32>,
        w: Vec<f32>,
        ash: Vec<i32>,
        stuck: Vec<i32>,
        /// `Cd` (linear r, g, b per point, vec3s in the file); empty: not written / not in the
        /// grid.
        cd: Vec<f32>,
        /// Reading: the attribute names of the grid (writing: ignored).
        attributes: Vec<String>,
        /// Reading: the OpenVDB value type of each of `attributes` (`vec3s`, `float`, `int32`…).
        attribute_types: Vec<String>,
    }

    /// The flakes a points grid is written from, borrowed (no copy of a column crosses the
    /// bridge): the columns of [`Flakes`](crate::flakes::Flakes) as they are. `id` is the u32 id,
    /// stored as its int32 bit pattern; `qx`…`wz` are empty when the run does not tumble;
    /// `state` is empty when it tracks no life cycle (`ash`/`stuck` are its bits `ash_bit` and
    /// `stuck_bit`); `cd` (r, g, b per point) is empty when no colour is written.
    struct PointsIn<'a> {
        px: &'a [f32],
        py: &'a [f32],
        pz: &'a [f32],
        vx: &'a [f32],
        vy: &'a [f32],
        vz: &'a [f32],
        temperature: &'a [f32],
        age: &'a [f32],
        life: &'a [f32],
        pscale: &'a [f32],
        id: &'a [u32],
        qx: &'a [f32],
        qy: &'a [f32],
        qz: &'a [f32],
        qw: &'a [f32],
        wx: &'a [f32],
        wy: &'a [f32],
        wz: &'a [f32],
        state: &'a [u8],
        ash_bit: u8,
        stuck_bit: u8,
        cd: &'a [f32],
    }

    unsafe extern "C++" {
        include!("fireflakes/cpp/shim.h");

        type VdbFile;
        type VdbWriter;

        fn open_vdb(path: &str) -> Result<UniquePtr<VdbFile>>;
        fn file_grids(f: Pin<&mut VdbFile>) -> Result<Vec<GridInfoC>>;
        fn file_metadata(f: &VdbFile) -> Vec<MetaC>;
        /// Dense fill of one grid over `bbox`: a float/double grid into `x` (`axis` −1, or the
        /// axis it is staggered along), or a vec3 grid into `x`, `y`, `z` (`axis` −1, or 3 when
        /// staggered: each component averaged along its own axis to the cell centres).
        #[allow(clippy::too_many_arguments)]
        fn read_grid_dense(
            f: Pin<&mut VdbFile>,
            grid: &str,
            bbox: &[i32],
            vec3: bool,
            axis: i8,
            x: &mut [f32],
            y: &mut [f32],
            z: &mut [f32],
        ) -> Result<()>;
        /// Tests: `read_grid_dense` with the fill kernel chosen (0 auto, 1 the scalar voxel loop,
        /// 2 the AVX2 block kernels: an error without AVX2).
        #[allow(clippy::too_many_arguments)]
        fn read_grid_dense_kernel(
            f: Pin<&mut VdbFile>,
            grid: &str,
            bbox: &[i32],
            vec3: bool,
            axis: i8,
            kernel: u8,
            x: &mut [f32],
            y: &mut [f32],
            z: &mut [f32],
        ) -> Result<()>;
        /// Tests: the direct decoder (the isolated reader's path for float and vec3s grids of
        /// the standard tree) on `path` in this process: the file mapped, the header pass's plan,
        /// then the grid decoded from the file's bytes into the box. `Ok(false)`: a grid it
        /// does not decode (OpenVDB reads it); an error: the decoder's, where the isolated reader
        /// would fall back to OpenVDB.
        #[allow(clippy::too_many_arguments)]
        fn read_grid_dense_direct(
            path: &str,
            grid: &str,
            bbox: &[i32],
            vec3: bool,
            axis: i8,
            kernel: u8,
            x: &mut [f32],
            y: &mut [f32],
            z: &mut [f32],
        ) -> Result<bool>;
        /// Tests: write `path` with one float grid ("s") and one vec3s grid ("v") whose trees
        /// hold every case the decoder handles (leaves with each inactive-value encoding, active
        /// and inactive tiles at both internal levels and the root, a negative background),
        /// with the compression flags `compression` (OpenVDB's io::COMPRESS_*) and half floats
        /// or not.
        fn write_decoder_cases(path: &str, compression: u32, half: bool) -> Result<()>;
        /// Whether this CPU runs the AVX2 fill kernels (a run-time CPU check).
        fn fill_avx2_available() -> bool;
        /// Tests: the blosc chunks the direct decoder decoded on this thread since the last
        /// call, [by its own blosc decoder, by libblosc], counted from zero again; from now on
        /// (`check`) every chunk its own decoder decodes is also decoded by libblosc and the
        /// bytes compared (a difference fails the read).
        fn direct_blosc_counts(check: bool) -> Vec<u64>;
        /// Tests: one blosc chunk (all of `chunk`) of `out.len()` uncompressed bytes decoded as
        /// the direct decoder decodes it: by its own decoder (`own`: 1 decoded, 0 declined or
        /// did not decode, when it hands the chunk to libblosc) or by libblosc (1 decoded, -1
        /// not); -2 when the header does not match the chunk (the decoder refuses it first).
        fn blosc_chunk_decode(chunk: &[u8], own: bool, out: &mut [u8]) -> i32;
        fn grid_stats(f: Pin<&mut VdbFile>, grid: &str) -> Result<StatsC>;
        fn bench_bare_read(path: &str, a: &str, b: &str, vel: &str) -> Result<f64>;
        fn drop_page_cache(path: &str) -> Result<()>;
        // the isolated reader process (cpp/isolated.cpp; src/vdb/isolation.rs)
        fn sandbox_running() -> bool;
        fn sandbox_pid() -> i32;
        fn sandbox_start() -> Result<()>;
        fn sandbox_stop();
        fn sandbox_open(path: &str, timeout_s: f64) -> Result<Vec<GridInfoC>>;
        #[allow(clippy::too_many_arguments)]
        fn sandbox_read(
            path: &str,
            reqs: &[ReadReqC],
            bbox: &[i32],
            threads: u32,
            timeout_s: f64,
            d0: &mut [f32],
            d1: &mut [f32],
            d2: &mut [f32],
            d3: &mut [f32],
            d4: &mut [f32],
            d5: &mut [f32],
            d6: &mut [f32],
        ) -> Result<()>;
        fn sandbox_stats(path: &str, timeout_s: f64) -> Result<Vec<StatsC>>;
        fn sandbox_validate(path: &str, timeout_s: f64) -> Result<()>;
        fn sandbox_test_fault(kind: u8, timeout_s: f64) -> Result<()>;

        fn new_writer() -> UniquePtr<VdbWriter>;
        #[allow(clippy::too_many_arguments)]
        fn writer_add_float(
            w: Pin<&mut VdbWriter>,
            name: &str,
            bbox: &[i32],
            values: &[f32],
            grid_class: &str,
            half: bool,
            transform: &[f64],
            tolerance: f32,
            meta: &[MetaIn],
        ) -> Result<()>;
        #[allow(clippy::too_many_arguments)]
        fn writer_add_vec3(
            w: Pin<&mut VdbWriter>,
            name: &str,
            bbox: &[i32],
            x: &[f32],
            y: &[f32],
            z: &[f32],
            grid_class: &str,
            vector_type: &str,
            half: bool,
            transform: &[f64],
            tolerance: f32,
            meta: &[MetaIn],
        ) -> Result<()>;
        /// A level set (narrow band `half_width` world units, values already clamped to it):
        /// voxels at ±width inactive, the interior flood-filled, class "level set".
        fn writer_add_level_set(
            w: Pin<&mut VdbWriter>,
            name: &str,
            bbox: &[i32],
            values: &[f32],
            half_width: f32,
            transform: &[f64],
        ) -> Result<()>;
        /// The whole file, encoded onto `fd` (the caller's temporary file, written from offset
        /// 0 with pwrite; the caller commits it): its length. A failed write is
        /// "io: … [errno N]".
        fn writer_encode_fd(
            w: Pin<&mut VdbWriter>,
            display_name: &str,
            file_meta: &[MetaIn],
            fd: i32,
        ) -> Result<u64>;
        fn writer_add_points(
            w: Pin<&mut VdbWriter>,
            name: &str,
            voxel_size: f64,
            pts: &PointsIn,
            reference: bool,
        ) -> Result<()>;
        fn read_points_grid(f: Pin<&mut VdbFile>, grid: &str) -> Result<PointsC>;
    }

    extern "Rust" {
        /// The header pass for the isolated reader process (cpp/isolated.cpp), before OpenVDB
        /// opens `path`: "" when the file passes, else the refusal tagged as the bridge's errors
        /// are ("invalid: ", "notsupported: ", "io: … [errno N]"), which this process turns back
        /// into the same error.
        fn isolated_header_check(path: &str) -> String;
        /// [`isolated_header_check`] over the reader's own mapping `file` of `path` (all its
        /// bytes), also giving the plans of the grids the direct decoder may read.
        fn isolated_header_plan(path: &str, file: &[u8], plans: &mut Vec<GridPlanC>) -> String;
    }
}

pub(crate) use ffi::*;

/// [`ffi::isolated_header_check`]: [`super::header::check_mapped`] (the reader maps the file; a
/// `SIGBUS` there ends the reader, never this process), its error as a tagged message.
fn isolated_header_check(path: &str) -> String {
    tagged(super::header::check_mapped(std::path::Path::new(path)).map(|_| ()))
}

/// [`ffi::isolated_header_plan`]: [`super::header::check_bytes`] on the reader's mapping.
fn isolated_header_plan(path: &str, file: &[u8], plans: &mut Vec<GridPlanC>) -> String {
    let r = super::header::check_bytes(std::path::Path::new(path), file).map(|(_, _, p)| {
        plans.extend(p.into_iter().map(|p| GridPlanC {
            name: p.name,
            grid_type: p.grid_type,
            grid_pos: p.grid_pos,
            root_at: p.root_at,
            block_pos: p.block_pos,
            end_pos: p.end_pos,
        }))
    });
    tagged(r)
}

/// A header-pass result as the isolated reader passes it: "" or the tagged error.
fn tagged(r: crate::error::Result<()>) -> String {
    use crate::error::Error;
    match r {
        Ok(()) => String::new(),
        Err(Error::Invalid { msg, .. }) => format!("invalid: {msg}"),
        Err(Error::NotSupported { msg, .. }) => format!("notsupported: {msg}"),
        Err(Error::Io { error, .. }) => match error.raw_os_error() {
            Some(n) => format!("io: reading the header [errno {n}]"),
            None => format!("io: {error}"),
        },
        Err(e) => format!("invalid: {e}"),
    }
}
