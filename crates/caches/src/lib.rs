//! Flake caches for every DCC: Houdini `.bgeo`/`.geo` (optionally gzipped), PLY, USD (`.usda`) and
//! VDB points, chosen by the output file's extension. docs/caches.md describes each layout.
//!
//! Every writer is atomic (temporary file next to the target, then rename; see [`fireflakes_base::atomic`]),
//! every reader returns [`Error::Invalid`] naming the file for corrupt or truncated input.

pub mod houdini;
pub mod ply;
pub mod usd;

use fireflakes_base::error::{Error, Result};
use fireflakes_base::flakes::Flakes;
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
            "Blosc-compressed Houdini geometry (.bgeo.sc, the File Cache SOP's default) cannot be \
             read: write .bgeo.gz or .bgeo instead, or decompress each file with Houdini's `hsc -d`",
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
    let mut out = Flakes::with_capacity(f.len());
    for k in order {
        out.push(f.get(k));
    }
    out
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
    for (name, col) in float_columns(flakes) {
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
        })
    }
}

/// Open a file for reading (gzip-transparent when `gz`), whole into memory.
pub(crate) fn read_all(path: &Path, gz: bool) -> Result<Vec<u8>> {
    let raw = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if gz || raw.starts_with(&[0x1f, 0x8b]) {
        use std::io::Read;
        let mut out = Vec::with_capacity(raw.len() * 3);
        flate2::read::MultiGzDecoder::new(&raw[..])
            .read_to_end(&mut out)
            .map_err(|e| {
                Error::invalid(path, format!("gzip stream is corrupt or truncated: {e}"))
            })?;
        Ok(out)
    } else {
        Ok(raw)
    }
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

/// Append the interleaved little-endian tuples `(a[k], b[k], c[k])` to `out`.
#[inline]
pub(crate) fn put_f32x3(out: &mut Vec<u8>, a: &[f32], b: &[f32], c: &[f32]) {
    let n = a.len().min(b.len()).min(c.len());
    let start = out.len();
    out.resize(start + n * 12, 0);
    for (k, d) in out[start..].chunks_exact_mut(12).enumerate() {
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
