//! Flake caches for every DCC: Houdini `.bgeo`/`.geo` (optionally gzipped), PLY, USD (`.usda`) and
//! VDB points, chosen by the output file's extension. docs/caches.md describes each layout.
//!
//! Every writer is atomic (temporary file next to the target, then rename; see [`fireflakes_base::atomic`]),
//! every reader returns [`Error::Invalid`] naming the file for corrupt or truncated input.

pub mod houdini;
pub mod ply;
pub mod usd;

use fireflakes_base::error::{Error, Result};
use fireflakes_base::flakes::{state, Flakes, Spin};
use std::path::Path;

/// The up axis a cache declares (USD `upAxis`) and its points are in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum UpAxis {
    /// +Y is up (Houdini, Maya, USD's default).
    #[default]
    Y,
    /// +Z is up (Blender).
    Z,
}

fireflakes_base::choices!(UpAxis {
    Y = "y": "+Y is up (Houdini, Maya, USD default)",
    Z = "z": "+Z is up (Blender)",
});

impl UpAxis {
    /// The unit up vector.
    pub fn vector(self) -> [f32; 3] {
        match self {
            UpAxis::Y => [0.0, 1.0, 0.0],
            UpAxis::Z => [0.0, 0.0, 1.0],
        }
    }
}

/// A cache file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Format {
    /// Houdini binary JSON geometry (`.bgeo`).
    Bgeo,
    /// Gzipped binary JSON geometry (`.bgeo.gz`).
    BgeoGz,
    /// Houdini ASCII JSON geometry (`.geo`).
    Geo,
    /// Gzipped ASCII JSON geometry (`.geo.gz`).
    GeoGz,
    /// Stanford PLY point cloud (`.ply`), binary little endian or ASCII.
    Ply,
    /// USD ASCII layer with one `UsdGeomPoints` prim (`.usda`).
    Usda,
    /// OpenVDB points (`.vdb`).
    Vdb,
}

/// The extensions [`format_for`] recognises, for messages.
pub const SUPPORTED: &str = ".bgeo, .bgeo.gz, .geo, .geo.gz, .ply, .usda, .vdb";

impl Format {
    /// The canonical extension (without the leading dot).
    pub fn extension(self) -> &'static str {
        match self {
            Format::Bgeo => "bgeo",
            Format::BgeoGz => "bgeo.gz",
            Format::Geo => "geo",
            Format::GeoGz => "geo.gz",
            Format::Ply => "ply",
            Format::Usda => "usda",
            Format::Vdb => "vdb",
        }
    }
}

/// What a writer needs besides the flakes.
#[derive(Clone, Debug, PartialEq)]
pub struct CacheMeta {
    /// The frame number this cache holds (USD time code, Houdini `info.time = (frame-1)/fps`).
    pub frame: i64,
    /// Frames per second of the sequence.
    pub fps: f64,
    /// PLY only: write `format ascii 1.0` instead of `binary_little_endian`.
    pub ply_ascii: bool,
    /// Also write a colour per flake (`Cd` / `red green blue` / `primvars:displayColor`) derived from
    /// the temperature by [`ember_color`].
    pub with_cd: bool,
    /// VDB points only: voxel size of the point-index grid (world units).
    pub voxel_size: f64,
}

impl Default for CacheMeta {
    fn default() -> Self {
        CacheMeta {
            frame: 1,
            fps: 24.0,
            ply_ascii: false,
            with_cd: false,
            voxel_size: 0.1,
        }
    }
}

/// The format of `path`, from its extension (case-insensitive).
pub fn format_for(path: &Path) -> Result<Format> {
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let f = if name.ends_with(".bgeo.gz") {
        Format::BgeoGz
    } else if name.ends_with(".geo.gz") {
        Format::GeoGz
    } else if name.ends_with(".bgeo") {
        Format::Bgeo
    } else if name.ends_with(".geo") {
        Format::Geo
    } else if name.ends_with(".ply") {
        Format::Ply
    } else if name.ends_with(".usda") {
        Format::Usda
    } else if name.ends_with(".vdb") {
        Format::Vdb
    } else if name.ends_with(".sc") {
        return Err(Error::not_supported(
            path,
            "Blosc-compressed Houdini geometry (.bgeo.sc, the File Cache SOP's default) is neither \
             read nor written: use .bgeo.gz or .bgeo instead (decompress existing files with \
             Houdini's `hsc -d`)",
        ));
    } else {
        return Err(Error::not_supported(
            path,
            format!("unknown cache format (supported: {SUPPORTED}; .usdc is not supported, write .usda)"),
        ));
    };
    Ok(f)
}

/// Write `flakes` to `path` in the format its extension names (every format but `.vdb`). Atomic: on error the target is left
/// as it was and no temporary file stays behind.
pub fn write(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<()> {
    check_columns(path, flakes)?;
    match format_for(path)? {
        Format::Bgeo => houdini::write(path, flakes, meta, houdini::Encoding::Binary, false),
        Format::BgeoGz => houdini::write(path, flakes, meta, houdini::Encoding::Binary, true),
        Format::Geo => houdini::write(path, flakes, meta, houdini::Encoding::Ascii, false),
        Format::GeoGz => houdini::write(path, flakes, meta, houdini::Encoding::Ascii, true),
        Format::Ply => ply::write(path, flakes, meta),
        Format::Usda => usd::write(path, flakes, meta),
        Format::Vdb => Err(Error::not_supported(
            path,
            "VDB points are written through the OpenVDB bridge (fireflakes::cache::write)",
        )),
    }
}

/// Sort flakes by id (stable): VDB points come back in OpenVDB's leaf order.
pub fn sort_by_id(f: &Flakes) -> Flakes {
    let mut order: Vec<usize> = (0..f.len()).collect();
    order.sort_by_key(|&k| f.id[k]);
    f.select(&order)
}

/// Read a cache written by this tool (or by Houdini / any PLY writer for the point attributes);
/// every format but `.vdb`.
pub fn read(path: &Path) -> Result<Flakes> {
    read_with_attributes(path).map(|(f, _)| f)
}

/// The names a flake id is read from, in order of preference: Houdini's `id`, `flake_id` (kept by
/// importers that drop `id`, e.g. Blender's PLY importer), USD's `ids`.
pub const ID_NAMES: [&str; 3] = ["id", "flake_id", "ids"];

/// Which optional attributes a cache file really held (the reader fills the others with defaults:
/// velocity 0, id = point index, age/life/temperature 0, pscale 1).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Attributes {
    /// The attribute the ids came from (one of [`ID_NAMES`]); `None`: the ids are point indices.
    pub id: Option<String>,
    pub velocity: bool,
    pub age: bool,
    pub life: bool,
    pub temperature: bool,
    pub pscale: bool,
}

/// [`read`], and which attributes the file held.
pub fn read_with_attributes(path: &Path) -> Result<(Flakes, Attributes)> {
    let (f, a) = match format_for(path)? {
        Format::Bgeo | Format::BgeoGz | Format::Geo | Format::GeoGz => {
            houdini::read_with_attributes(path)?
        }
        Format::Ply => ply::read_with_attributes(path)?,
        Format::Usda => usd::read_with_attributes(path)?,
        Format::Vdb => {
            return Err(Error::not_supported(
                path,
                "VDB points are read through the OpenVDB bridge (fireflakes::cache::read)",
            ))
        }
    };
    debug_assert!(f.check());
    Ok((f, a))
}

/// [`read`] of bytes already in memory (fuzz targets, tests); `path` picks the format by its
/// extension and names the errors.
pub fn read_bytes(data: &[u8], path: &Path) -> Result<Flakes> {
    let f = match format_for(path)? {
        Format::Bgeo | Format::BgeoGz | Format::Geo | Format::GeoGz => {
            houdini::read_bytes(data, path)?
        }
        Format::Ply => ply::read_bytes(data, path)?,
        Format::Usda => usd::read_bytes(data, path)?,
        Format::Vdb => {
            return Err(Error::not_supported(
                path,
                "VDB points are read through the OpenVDB bridge (fireflakes::cache::read)",
            ))
        }
    };
    Ok(f)
}

/// Every column of `flakes` must have the same length.
pub(crate) fn check_columns(path: &Path, flakes: &Flakes) -> Result<()> {
    if flakes.check() {
        Ok(())
    } else {
        Err(Error::invalid(
            path,
            "flake columns have different lengths (internal error)",
        ))
    }
}

/// For text formats: every value must be finite (JSON and USDA have no portable NaN/Inf).
pub(crate) fn check_finite(path: &Path, flakes: &Flakes) -> Result<()> {
    let spin: Vec<(&'static str, &[f32])> = match &flakes.spin {
        Some(s) => vec![
            ("orient", &s.qx),
            ("orient", &s.qy),
            ("orient", &s.qz),
            ("orient", &s.qw),
            ("w", &s.wx),
            ("w", &s.wy),
            ("w", &s.wz),
        ],
        None => vec![],
    };
    for (name, col) in float_columns(flakes).into_iter().chain(spin) {
        if let Some(i) = col.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(
                path,
                format!(
                    "attribute {name} of flake {i} (id {}) is {} and a text cache cannot hold it",
                    flakes.id[i], col[i]
                ),
            ));
        }
    }
    Ok(())
}

/// For the text readers (.geo, .usda, ASCII PLY): the writers never put a non-finite number in a
/// text cache (JSON and USDA have no portable NaN/Inf, see [`check_finite`]), so one read back —
/// `1e309` overflowing to inf, a `nan` or `inf` token — is a corrupt file, refused naming the
/// attribute, the point and its id. Binary caches carry NaN/Inf bits as written (a `life` of +inf
/// is a flake that never dies); the golden gate and the renderer deal with them.
pub(crate) fn check_text_finite(path: &Path, flakes: &Flakes) -> Result<()> {
    for (name, col) in float_columns(flakes) {
        if let Some(i) = col.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(
                path,
                format!(
                    "attribute {name} of point {i} (id {}) is {}: a text cache holds finite \
                     numbers only (a number like 1e309 overflows)",
                    flakes.id[i], col[i]
                ),
            ));
        }
    }
    Ok(())
}

/// The f32 columns with their attribute names.
pub(crate) fn float_columns(f: &Flakes) -> [(&'static str, &[f32]); 10] {
    [
        ("px", &f.px),
        ("py", &f.py),
        ("pz", &f.pz),
        ("vx", &f.vx),
        ("vy", &f.vy),
        ("vz", &f.vz),
        ("temperature", &f.temperature),
        ("age", &f.age),
        ("life", &f.life),
        ("pscale", &f.pscale),
    ]
}

/// The display colour of a flake at `temperature` (the tool's dimensionless scale, 0 cold .. 1 hot):
/// a black-red-orange-yellow-white ember ramp, `t = clamp(T, 0, 1)`,
/// `r = clamp(3t)`, `g = clamp(3t - 1)`, `b = clamp(3t - 2)` (each clamped to [0, 1]).
#[inline]
pub fn ember_color(temperature: f32) -> [f32; 3] {
    let t = if temperature.is_nan() {
        0.0
    } else {
        temperature.clamp(0.0, 1.0)
    };
    let c = |x: f32| x.clamp(0.0, 1.0);
    [c(3.0 * t), c(3.0 * t - 1.0), c(3.0 * t - 2.0)]
}

/// The colour of ash (a flake that has gone out, `state::ASH`): a warm mid-dark grey, linear RGB.
pub const ASH_COLOR: [f32; 3] = [0.18, 0.17, 0.16];

/// The display colour of flake `n`: [`ember_color`] of its temperature while it burns,
/// [`ASH_COLOR`] once it has gone out (docs/physics.md, "Embers").
#[inline]
pub fn flake_color(f: &Flakes, n: usize) -> [f32; 3] {
    if f.is_ash(n) {
        ASH_COLOR
    } else {
        ember_color(f.temperature[n])
    }
}

/// The optional ember columns of a cache (docs/caches.md, "Ember attributes"): written when the
/// flakes track them, read back when the file has them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct EmberColumns {
    /// `orient` (unit quaternion x, y, z, w) and `w` (angular velocity, rad/s).
    pub spin: bool,
    /// `ash` and `stuck` (0 or 1 each, from the state bits).
    pub state: bool,
}

impl EmberColumns {
    pub fn of(f: &Flakes) -> Self {
        EmberColumns {
            spin: f.spin.is_some(),
            state: f.state.is_some(),
        }
    }
}

/// The 0/1 values of state bit `bit` (`state::ASH`, `state::STUCK`) per flake.
pub(crate) fn state_flag(f: &Flakes, bit: u8) -> Vec<u32> {
    (0..f.len())
        .map(|n| u32::from(f.state_of(n) & bit != 0))
        .collect()
}

/// Assemble flakes from decoded columns; missing optional columns get defaults (velocity 0, id =
/// point index, age/life/temperature 0, pscale 1 — Houdini's default point scale).
#[derive(Default)]
pub(crate) struct Columns {
    pub p: Option<[Vec<f32>; 3]>,
    pub v: Option<[Vec<f32>; 3]>,
    pub id: Option<Vec<u32>>,
    /// The attribute `id` came from (one of [`ID_NAMES`]).
    pub id_name: Option<&'static str>,
    pub age: Option<Vec<f32>>,
    pub life: Option<Vec<f32>>,
    pub pscale: Option<Vec<f32>>,
    pub temperature: Option<Vec<f32>>,
    /// `orient` x, y, z, w.
    pub orient: Option<[Vec<f32>; 4]>,
    /// `w`, rad/s.
    pub w: Option<[Vec<f32>; 3]>,
    /// 0/1 per flake.
    pub ash: Option<Vec<f32>>,
    pub stuck: Option<Vec<f32>>,
}

impl Columns {
    /// The flakes, and which optional attributes were present.
    pub fn into_flakes_with(self, path: &Path, n: usize) -> Result<(Flakes, Attributes)> {
        let attrs = Attributes {
            id: self
                .id
                .as_ref()
                .map(|_| self.id_name.unwrap_or("id").to_string()),
            velocity: self.v.is_some(),
            age: self.age.is_some(),
            life: self.life.is_some(),
            temperature: self.temperature.is_some(),
            pscale: self.pscale.is_some(),
        };
        Ok((self.into_flakes(path, n)?, attrs))
    }

    pub fn into_flakes(self, path: &Path, n: usize) -> Result<Flakes> {
        let bad = |what: &str, got: usize| {
            Error::invalid(
                path,
                format!("attribute {what} has {got} values for {n} points"),
            )
        };
        let [px, py, pz] = match self.p {
            Some(p) => p,
            None if n == 0 => [vec![], vec![], vec![]],
            None => return Err(Error::invalid(path, "points but no position attribute")),
        };
        if px.len() != n || py.len() != n || pz.len() != n {
            return Err(bad("P", px.len().min(py.len()).min(pz.len())));
        }
        let [vx, vy, vz] = self
            .v
            .unwrap_or_else(|| [vec![0.0; n], vec![0.0; n], vec![0.0; n]]);
        if vx.len() != n || vy.len() != n || vz.len() != n {
            return Err(bad("v", vx.len().min(vy.len()).min(vz.len())));
        }
        let scalar = |c: Option<Vec<f32>>, name: &str, d: f32| -> Result<Vec<f32>> {
            let c = c.unwrap_or_else(|| vec![d; n]);
            if c.len() != n {
                return Err(bad(name, c.len()));
            }
            Ok(c)
        };
        let id = self.id.unwrap_or_else(|| (0..n as u32).collect());
        if id.len() != n {
            return Err(bad("id", id.len()));
        }
        // ember columns: orient or w alone make both (identity / no spin for the other)
        let spin = if self.orient.is_some() || self.w.is_some() {
            let [qx, qy, qz, qw] = self
                .orient
                .unwrap_or_else(|| [vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![1.0; n]]);
            let [wx, wy, wz] = self
                .w
                .unwrap_or_else(|| [vec![0.0; n], vec![0.0; n], vec![0.0; n]]);
            for (name, c) in [
                ("orient", &qx),
                ("orient", &qy),
                ("orient", &qz),
                ("orient", &qw),
            ]
            .into_iter()
            .chain([("w", &wx), ("w", &wy), ("w", &wz)])
            {
                if c.len() != n {
                    return Err(bad(name, c.len()));
                }
            }
            Some(Spin {
                qx,
                qy,
                qz,
                qw,
                wx,
                wy,
                wz,
            })
        } else {
            None
        };
        let st = if self.ash.is_some() || self.stuck.is_some() {
            let mut s = vec![0u8; n];
            for (name, col, bit) in [
                ("ash", &self.ash, state::ASH),
                ("stuck", &self.stuck, state::STUCK),
            ] {
                if let Some(c) = col {
                    if c.len() != n {
                        return Err(bad(name, c.len()));
                    }
                    for (k, &v) in c.iter().enumerate() {
                        if v != 0.0 {
                            s[k] |= bit;
                        }
                    }
                }
            }
            Some(s)
        } else {
            None
        };
        Ok(Flakes {
            px,
            py,
            pz,
            vx,
            vy,
            vz,
            temperature: scalar(self.temperature, "temperature", 0.0)?,
            age: scalar(self.age, "age", 0.0)?,
            life: scalar(self.life, "life", 0.0)?,
            pscale: scalar(self.pscale, "pscale", 1.0)?,
            id,
            spin,
            state: st,
        })
    }
}

/// Open a file for reading (gzip-transparent when `gz`), whole into memory.
pub(crate) fn read_all(path: &Path, gz: bool) -> Result<Vec<u8>> {
    gunzip_if(read_file(path)?, path, gz)
}

/// The bytes, gunzipped (capped) when `gz` or when they start with the gzip magic.
pub(crate) fn gunzip_if(raw: Vec<u8>, path: &Path, gz: bool) -> Result<Vec<u8>> {
    if gz || raw.starts_with(&[0x1f, 0x8b]) {
        // a gzip bomb (a small file inflating to terabytes) stops at the same cap
        fireflakes_base::bytes::read_capped(
            flate2::read::MultiGzDecoder::new(&raw[..]),
            MAX_CACHE_BYTES,
            raw.len() as u64 * 3,
            "decompressed gzip stream",
        )
        .map_err(|e| match e {
            fireflakes_base::bytes::ReadError::Io { msg, .. } => {
                Error::invalid(path, format!("gzip stream is corrupt or truncated: {msg}"))
            }
            e => Error::invalid(path, e.to_string()),
        })
    } else {
        Ok(raw)
    }
}

/// Largest cache file (or decompressed gzip stream) a reader takes into memory: 16 GiB, past
/// 300 million flakes in any format.
pub const MAX_CACHE_BYTES: u64 = 16 << 30;

/// A whole cache file, at most [`MAX_CACHE_BYTES`].
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    fireflakes_base::bytes::read_file(path, MAX_CACHE_BYTES, "cache file")
        .map_err(|e| Error::read(path, e))
}

/// Format `n` items as text in parallel and emit the pieces in order: `f(start, end, buf)` appends
/// items `start..end` to `buf` (it writes any separator before item `k > 0` itself). Chunks have a
/// fixed size, so the output does not depend on the thread count.
pub(crate) fn par_text<F>(
    n: usize,
    f: F,
    emit: &mut dyn FnMut(&[u8]) -> std::io::Result<()>,
) -> std::io::Result<()>
where
    F: Fn(usize, usize, &mut Vec<u8>) + Sync,
{
    use rayon::prelude::*;
    const CHUNK: usize = 8192;
    let chunks = n.div_ceil(CHUNK);
    if chunks <= 1 {
        let mut b = Vec::new();
        f(0, n, &mut b);
        return emit(&b);
    }
    let batch = rayon::current_num_threads().max(1) * 4;
    let mut bufs: Vec<Vec<u8>> = vec![Vec::new(); batch.min(chunks)];
    let mut c0 = 0;
    while c0 < chunks {
        let c1 = (c0 + batch).min(chunks);
        bufs[..c1 - c0]
            .par_iter_mut()
            .enumerate()
            .for_each(|(j, b)| {
                b.clear();
                let s = (c0 + j) * CHUNK;
                f(s, (s + CHUNK).min(n), b);
            });
        for b in &bufs[..c1 - c0] {
            emit(b)?;
        }
        c0 = c1;
    }
    Ok(())
}

/// Append the little-endian bytes of `vals` to `out` (one resize, then fixed-size stores the
/// compiler vectorises).
#[inline]
pub(crate) fn put_f32s(out: &mut Vec<u8>, vals: &[f32]) {
    let start = out.len();
    out.resize(start + vals.len() * 4, 0);
    for (d, v) in out[start..].chunks_exact_mut(4).zip(vals) {
        d.copy_from_slice(&v.to_le_bytes());
    }
}

/// The interleaved little-endian tuples `(a[k], b[k], c[k])` into the first `12 × n` bytes of
/// `out` (`n` the shortest column): a buffer reused from chunk to chunk is not zeroed again.
#[inline]
pub(crate) fn put_f32x3_into(out: &mut [u8], a: &[f32], b: &[f32], c: &[f32]) {
    for (k, d) in out
        .chunks_exact_mut(12)
        .take(a.len().min(b.len()).min(c.len()))
        .enumerate()
    {
        d[0..4].copy_from_slice(&a[k].to_le_bytes());
        d[4..8].copy_from_slice(&b[k].to_le_bytes());
        d[8..12].copy_from_slice(&c[k].to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_by_extension() {
        let f = |s: &str| format_for(Path::new(s));
        assert_eq!(f("a/b.0001.bgeo").unwrap(), Format::Bgeo);
        assert_eq!(f("a/b.0001.BGEO.GZ").unwrap(), Format::BgeoGz);
        assert_eq!(f("x.geo").unwrap(), Format::Geo);
        assert_eq!(f("x.geo.gz").unwrap(), Format::GeoGz);
        assert_eq!(f("x.ply").unwrap(), Format::Ply);
        assert_eq!(f("x.usda").unwrap(), Format::Usda);
        assert_eq!(f("x.vdb").unwrap(), Format::Vdb);
        let e = f("cache/em.0001.bgeo.sc").unwrap_err().to_string();
        assert!(
            e.contains("em.0001.bgeo.sc") && e.contains("Blosc") && e.contains("hsc -d"),
            "{e}"
        );
        let e = f("out/x.usdc").unwrap_err().to_string();
        assert!(e.contains("out/x.usdc") && e.contains(".bgeo.gz"), "{e}");
        assert!(f("x").is_err());
    }

    #[test]
    fn par_text_is_ordered_and_complete() {
        let n = 100_003;
        let mut out = Vec::new();
        par_text(
            n,
            |s, e, b| {
                for k in s..e {
                    if k > 0 {
                        b.push(b',');
                    }
                    b.extend_from_slice(k.to_string().as_bytes());
                }
            },
            &mut |x| {
                out.extend_from_slice(x);
                Ok(())
            },
        )
        .unwrap();
        let want: Vec<String> = (0..n).map(|k| k.to_string()).collect();
        assert_eq!(String::from_utf8(out).unwrap(), want.join(","));
    }

    #[test]
    fn text_output_does_not_depend_on_the_thread_count() {
        use fireflakes_base::flakes::Flake;
        let mut f = Flakes::new();
        for i in 0..30_000u32 {
            let x = i as f32;
            f.push(Flake {
                p: [x * 0.37, -x, 1.0 / (x + 1.0)],
                v: [x.sin(), 0.5, x.cos()],
                temperature: (x * 0.01).fract(),
                age: x / 24.0,
                life: 3.0,
                pscale: 0.01,
                id: i * 2,
            });
        }
        let meta = CacheMeta {
            ply_ascii: true,
            with_cd: true,
            ..CacheMeta::default()
        };
        let encode_all = || {
            let mut a = Vec::new();
            houdini::encode(&mut a, &f, &meta, houdini::Encoding::Ascii).unwrap();
            let mut b = Vec::new();
            ply::encode(&mut b, &f, &meta).unwrap();
            let mut c = Vec::new();
            usd::encode(&mut c, &f, &meta).unwrap();
            (a, b, c)
        };
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(encode_all);
        let four = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap()
            .install(encode_all);
        assert!(one == four);
        assert_eq!(one.1.iter().filter(|&&c| c == b'\n').count(), 30_000 + 19);
    }

    /// Flakes with every ember column, values that are exact in f32 text (the text formats print
    /// the shortest round-trip form).
    fn ember_flakes() -> Flakes {
        use fireflakes_base::flakes::{Ember, Flake};
        let mut f = Flakes::new();
        f.track_spin();
        f.track_state();
        for i in 0..5u32 {
            let x = i as f32;
            // a unit quaternion: rotation by 0.3·i about a tilted axis
            let (s, c) = (0.15 * x).sin_cos();
            let ax = [0.6, 0.0, 0.8];
            f.push_ember(
                Flake {
                    p: [x, 2.0 * x, -x],
                    v: [0.5, -0.25, 0.125],
                    temperature: 0.1 * x,
                    age: 0.5,
                    life: 3.0,
                    pscale: 0.01,
                    id: 10 + i,
                },
                Ember {
                    orient: [ax[0] * s, ax[1] * s, ax[2] * s, c],
                    w: [x, -x, 0.5],
                    state: [0, state::ASH, state::STUCK, state::ASH | state::STUCK, 0][i as usize],
                },
            );
        }
        f
    }

    #[test]
    fn ember_columns_round_trip_through_every_format_and_colour_ash_grey() {
        let dir = tempfile::tempdir().unwrap();
        let f = ember_flakes();
        for (ext, ascii) in [
            ("bgeo", false),
            ("bgeo.gz", false),
            ("geo", false),
            ("geo.gz", false),
            ("ply", false),
            ("ply", true),
            ("usda", false),
        ] {
            let p = dir.path().join(format!("e{}.{ext}", ascii as u8));
            let meta = CacheMeta {
                ply_ascii: ascii,
                with_cd: true,
                ..CacheMeta::default()
            };
            write(&p, &f, &meta).unwrap();
            let g = read(&p).unwrap();
            assert_eq!(g, f, "{ext} ascii={ascii}");
        }
        // the paper's flakes carry none of the columns and read back without them
        let mut plain = f.clone();
        plain.spin = None;
        plain.state = None;
        let p = dir.path().join("plain.bgeo");
        write(&p, &plain, &CacheMeta::default()).unwrap();
        let g = read(&p).unwrap();
        assert!(g.spin.is_none() && g.state.is_none());
        // Cd: ember ramp while burning, ash grey once out
        assert_eq!(flake_color(&f, 0), ember_color(0.0));
        assert_eq!(flake_color(&f, 2), ember_color(0.2));
        assert_eq!(flake_color(&f, 1), ASH_COLOR);
        assert_eq!(flake_color(&f, 3), ASH_COLOR);
    }

    #[test]
    fn ember_ramp() {
        assert_eq!(ember_color(0.0), [0.0, 0.0, 0.0]);
        assert_eq!(ember_color(1.0), [1.0, 1.0, 1.0]);
        assert_eq!(ember_color(0.5), [1.0, 0.5, 0.0]);
        assert_eq!(ember_color(5.0), [1.0, 1.0, 1.0]);
        assert_eq!(ember_color(f32::NAN), [0.0, 0.0, 0.0]);
    }
}

#[cfg(test)]
mod attribute_tests {
    use super::*;
    use fireflakes_base::flakes::Flake;

    fn sample() -> Flakes {
        let mut f = Flakes::new();
        for i in 0..4u32 {
            f.push(Flake {
                p: [i as f32, 0.5, -1.0],
                v: [0.25 * i as f32, 1.0, 0.0],
                temperature: 0.5,
                age: 0.125,
                life: 1.0,
                pscale: 0.01,
                id: 100 + 3 * i,
            });
        }
        f
    }

    #[test]
    fn ids_come_from_id_or_flake_id_and_presence_is_reported() {
        let dir = tempfile::tempdir().unwrap();
        let f = sample();
        let meta = CacheMeta::default();
        // every format: our own files carry every attribute
        for ext in ["bgeo", "geo.gz", "ply", "usda"] {
            let p = dir.path().join(format!("a.{ext}"));
            write(&p, &f, &meta).unwrap();
            let (g, a) = read_with_attributes(&p).unwrap();
            assert_eq!(g, f, "{ext}");
            // PLY writes flake_id (Blender's importer drops `id`)
            let want = match ext {
                "usda" => "ids",
                "ply" => "flake_id",
                _ => "id",
            };
            assert_eq!(a.id.as_deref(), Some(want), "{ext}");
            assert!(
                a.velocity && a.age && a.life && a.temperature && a.pscale,
                "{ext}"
            );
        }
        // .geo with the id renamed flake_id, and with it removed
        let p = dir.path().join("a.geo");
        write(&p, &f, &meta).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text.matches("\"id\"").count(), 1, "{text}");
        let q = dir.path().join("b.geo");
        std::fs::write(&q, text.replace("\"id\"", "\"flake_id\"")).unwrap();
        let (g, a) = read_with_attributes(&q).unwrap();
        assert_eq!(g.id, f.id);
        assert_eq!(a.id.as_deref(), Some("flake_id"));
        let r = dir.path().join("c.geo");
        std::fs::write(&r, text.replace("\"id\"", "\"serial\"")).unwrap();
        let (g, a) = read_with_attributes(&r).unwrap();
        assert_eq!(a.id, None);
        assert_eq!(g.id, vec![0, 1, 2, 3], "point indices when there is no id");
        // PLY as Blender writes custom attributes: float flake_id, velocity_x/_y/_z
        let ply = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                   property float z\nproperty float velocity_x\nproperty float velocity_y\n\
                   property float velocity_z\nproperty float flake_id\nend_header\n\
                   0 0 0 1 2 3 7\n1 1 1 -1 -2 -3 9\n";
        let p = dir.path().join("blender.ply");
        std::fs::write(&p, ply).unwrap();
        let (g, a) = read_with_attributes(&p).unwrap();
        assert_eq!(g.id, vec![7, 9]);
        assert_eq!(
            (g.vx.clone(), g.vz.clone()),
            (vec![1.0, -1.0], vec![3.0, -3.0])
        );
        assert_eq!(a.id.as_deref(), Some("flake_id"));
        assert!(a.velocity && !a.age && !a.life);
        // a fractional float id is refused, naming the property
        std::fs::write(&p, ply.replace(" 9\n", " 9.5\n")).unwrap();
        let e = read_with_attributes(&p).unwrap_err().to_string();
        assert!(
            e.contains("flake_id 9.5") && e.contains("blender.ply"),
            "{e}"
        );
    }
}
