//! Stanford PLY point clouds: one `vertex` element with `x y z vx vy vz` (float), `flake_id`
//! (uint; Blender's importer drops a property named `id`, the reader accepts both), `age life
//! temperature pscale` (float), when the run tracks them the ember properties `qx qy qz qw`
//! (orientation quaternion), `wx wy wz` (angular velocity, rad/s) (float) and `ash stuck` (uchar 0/1),
//! and with `CacheMeta::with_cd` `red green blue` (uchar, the flake colour sRGB-encoded, as importers
//! decode it).
//!
//! Writing is a direct writer (header text + one bulk pass of 52-byte little-endian records, or
//! ryu-formatted ASCII lines); `ply-rs-bw`'s generic writer goes through a per-vertex property map
//! and was several times slower (BENCHMARKS.md, "Caches"). Reading uses `ply-rs-bw` with a typed
//! element, after a header check of our own so that a truncated or inconsistent body is reported
//! with the byte counts.

use super::{ember_color, flake_color, CacheMeta, Columns};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::flakes::state;
use fireflakes_base::flakes::Flakes;
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{Property, PropertyAccess, PropertyAccessResult};
use std::io::Write;
use std::path::Path;

/// Vertex properties in file order (without colour).
pub const PROPERTIES: [&str; 11] = [
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "flake_id",
    "age",
    "life",
    "temperature",
    "pscale",
];

fn header(flakes: &Flakes, meta: &CacheMeta) -> String {
    let mut h = String::with_capacity(400);
    h.push_str("ply\n");
    h.push_str(if meta.ply_ascii {
        "format ascii 1.0\n"
    } else {
        "format binary_little_endian 1.0\n"
    });
    h.push_str(&format!(
        "comment fireflakes {} frame {} fps {}\n",
        env!("CARGO_PKG_VERSION"),
        meta.frame,
        meta.fps
    ));
    h.push_str(&format!("element vertex {}\n", flakes.len()));
    for p in PROPERTIES {
        let ty = if p == "flake_id" { "uint" } else { "float" };
        h.push_str(&format!("property {ty} {p}\n"));
    }
    if flakes.spin.is_some() {
        for p in SPIN_PROPERTIES {
            h.push_str(&format!("property float {p}\n"));
        }
    }
    if flakes.state.is_some() {
        h.push_str("property uchar ash\nproperty uchar stuck\n");
    }
    if meta.with_cd {
        h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    h.push_str("end_header\n");
    h
}

/// The ember properties of the spin columns, in file order (after [`PROPERTIES`]).
pub const SPIN_PROPERTIES: [&str; 7] = ["qx", "qy", "qz", "qw", "wx", "wy", "wz"];

/// The colour of flake `k` ([`flake_color`]: the ember ramp, or ash grey) as 8-bit sRGB.
#[inline]
fn flake_rgb8(f: &Flakes, k: usize) -> [u8; 3] {
    flake_color(f, k).map(|c| (srgb_encode(c) * 255.0 + 0.5) as u8)
}

/// The spin values of flake `k` (empty when not tracked).
#[inline]
fn spin_of(f: &Flakes, k: usize) -> Option<[f32; 7]> {
    f.spin.as_ref().map(|s| {
        let q = s.orient(k);
        let w = s.w(k);
        [q[0], q[1], q[2], q[3], w[0], w[1], w[2]]
    })
}

/// `ash`, `stuck` of flake `k` (None when not tracked).
#[inline]
fn flags_of(f: &Flakes, k: usize) -> Option<[u8; 2]> {
    f.state.as_ref().map(|s| {
        [
            u8::from(s[k] & state::ASH != 0),
            u8::from(s[k] & state::STUCK != 0),
        ]
    })
}

/// The ember colour as 8-bit sRGB: Blender's PLY importer (and most viewers) decode `uchar` colours
/// as sRGB, so encoding the linear [`ember_color`] here makes the decoded value match USD's linear
/// `displayColor` and Houdini's `Cd` (within 1/255 in sRGB).
#[inline]
pub fn rgb8(t: f32) -> [u8; 3] {
    ember_color(t).map(|c| (srgb_encode(c) * 255.0 + 0.5) as u8)
}

/// Linear → sRGB transfer function (IEC 61966-2-1), for values in [0, 1].
pub fn srgb_encode(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// Encode the PLY file to any writer.
pub fn encode<W: Write>(w: &mut W, flakes: &Flakes, meta: &CacheMeta) -> std::io::Result<()> {
    w.write_all(header(flakes, meta).as_bytes())?;
    let n = flakes.len();
    let f = flakes;
    const CHUNK: usize = 16 * 1024;
    let mut buf: Vec<u8> = Vec::with_capacity(CHUNK * 56);
    let mut start = 0;
    if meta.ply_ascii {
        return super::par_text(
            n,
            |s, e, buf| {
                let mut ryu = ryu::Buffer::new();
                for k in s..e {
                    let vals = [f.px[k], f.py[k], f.pz[k], f.vx[k], f.vy[k], f.vz[k]];
                    for v in vals {
                        push_ascii(buf, &mut ryu, v);
                        buf.push(b' ');
                    }
                    let _ = write!(buf, "{}", f.id[k]);
                    for v in [f.age[k], f.life[k], f.temperature[k], f.pscale[k]] {
                        buf.push(b' ');
                        push_ascii(buf, &mut ryu, v);
                    }
                    if let Some(sp) = spin_of(f, k) {
                        for v in sp {
                            buf.push(b' ');
                            push_ascii(buf, &mut ryu, v);
                        }
                    }
                    if let Some([a, s]) = flags_of(f, k) {
                        let _ = write!(buf, " {a} {s}");
                    }
                    if meta.with_cd {
                        let [r, g, b] = flake_rgb8(f, k);
                        let _ = write!(buf, " {r} {g} {b}");
                    }
                    buf.push(b'\n');
                }
            },
            &mut |x| w.write_all(x),
        );
    }
    while start < n {
        let end = (start + CHUNK).min(n);
        buf.clear();
        {
            for k in start..end {
                let rec = [
                    f.px[k].to_le_bytes(),
                    f.py[k].to_le_bytes(),
                    f.pz[k].to_le_bytes(),
                    f.vx[k].to_le_bytes(),
                    f.vy[k].to_le_bytes(),
                    f.vz[k].to_le_bytes(),
                    f.id[k].to_le_bytes(),
                    f.age[k].to_le_bytes(),
                    f.life[k].to_le_bytes(),
                    f.temperature[k].to_le_bytes(),
                    f.pscale[k].to_le_bytes(),
                ];
                buf.extend_from_slice(rec.as_flattened());
                if let Some(sp) = spin_of(f, k) {
                    for v in sp {
                        buf.extend_from_slice(&v.to_le_bytes());
                    }
                }
                if let Some(fl) = flags_of(f, k) {
                    buf.extend_from_slice(&fl);
                }
                if meta.with_cd {
                    buf.extend_from_slice(&flake_rgb8(f, k));
                }
            }
        }
        w.write_all(&buf)?;
        start = end;
    }
    Ok(())
}

#[inline]
fn push_ascii(buf: &mut Vec<u8>, ryu: &mut ryu::Buffer, v: f32) {
    if v == 0.0 && v.is_sign_positive() {
        buf.push(b'0');
    } else {
        let s = ryu.format_finite(v);
        buf.extend_from_slice(s.strip_suffix(".0").unwrap_or(s).as_bytes());
    }
}

/// Write a PLY file atomically.
pub fn write(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<()> {
    if meta.ply_ascii {
        super::check_finite(path, flakes)?;
    }
    fireflakes_base::atomic::write_with(path, |w| {
        encode(w, flakes, meta).map_err(|e| Error::io(path, e))
    })
}

/// The same file through `ply-rs-bw`'s generic writer (kept for the benchmark comparison).
pub fn encode_with_ply_rs<W: Write>(
    w: &mut W,
    flakes: &Flakes,
    meta: &CacheMeta,
) -> std::io::Result<usize> {
    use ply_rs_bw::ply::{
        Addable, DefaultElement, ElementDef, Encoding, Ply, PropertyDef, PropertyType, ScalarType,
    };
    let mut ply = Ply::<DefaultElement>::new();
    ply.header.encoding = if meta.ply_ascii {
        Encoding::Ascii
    } else {
        Encoding::BinaryLittleEndian
    };
    let mut el = ElementDef::new("vertex".to_string());
    for p in PROPERTIES {
        let t = if p == "flake_id" {
            ScalarType::UInt
        } else {
            ScalarType::Float
        };
        el.properties
            .add(PropertyDef::new(p.to_string(), PropertyType::Scalar(t)));
    }
    ply.header.elements.add(el);
    let f = flakes;
    let mut verts = Vec::with_capacity(f.len());
    for k in 0..f.len() {
        let mut e = DefaultElement::new();
        let vals = [
            f.px[k],
            f.py[k],
            f.pz[k],
            f.vx[k],
            f.vy[k],
            f.vz[k],
            0.0,
            f.age[k],
            f.life[k],
            f.temperature[k],
            f.pscale[k],
        ];
        for (p, v) in PROPERTIES.iter().zip(vals) {
            if *p == "flake_id" {
                e.insert(p.to_string(), Property::UInt(f.id[k]));
            } else {
                e.insert(p.to_string(), Property::Float(v));
            }
        }
        verts.push(e);
    }
    ply.payload.insert("vertex".to_string(), verts);
    ply_rs_bw::writer::Writer::new().write_ply(w, &mut ply)
}

/// Other names the reader accepts, read into the slots after [`PROPERTIES`]: `id` (Houdini and
/// other writers, older fireflakes; this writer's `flake_id` wins when both are present) and Blender's exported float3
/// attribute `velocity` as `velocity_x velocity_y velocity_z` (used when `vx vy vz` are absent).
pub const ALIASES: [&str; 4] = ["id", "velocity_x", "velocity_y", "velocity_z"];

/// The ember properties the reader maps, in the slots after [`ALIASES`].
const EMBER_PROPERTIES: [&str; 9] = ["qx", "qy", "qz", "qw", "wx", "wy", "wz", "ash", "stuck"];

/// A vertex as read; property slots as in [`PROPERTIES`], then [`ALIASES`], then
/// [`EMBER_PROPERTIES`].
#[derive(Default)]
struct Vertex([f64; 24]);

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex::default()
    }
    fn set_property(&mut self, name: &str, p: Property) -> PropertyAccessResult {
        let Some(slot) = PROPERTIES
            .iter()
            .chain(&ALIASES)
            .chain(&EMBER_PROPERTIES)
            .position(|&q| q == name)
        else {
            return PropertyAccessResult::Ignored;
        };
        let v = match p {
            Property::Char(x) => x as f64,
            Property::UChar(x) => x as f64,
            Property::Short(x) => x as f64,
            Property::UShort(x) => x as f64,
            Property::Int(x) => x as f64,
            Property::UInt(x) => x as f64,
            Property::Float(x) => x as f64,
            Property::Double(x) => x,
            _ => return PropertyAccessResult::Ignored,
        };
        self.0[slot] = v;
        PropertyAccessResult::Set
    }
}

/// A header's element: name, count, properties (name, byte size; `None` for a list).
type Element = (String, u64, Vec<(String, Option<usize>)>);

/// An ASCII body must be exactly the declared elements: per element `count` lines, each with one
/// value per scalar property (lists: a count, then that many values), and nothing after them.
fn check_ascii_body(body: &[u8], elements: &[Element]) -> std::result::Result<(), String> {
    let text = std::str::from_utf8(body).map_err(|_| "the ASCII body is not text".to_string())?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    for (name, count, props) in elements {
        for k in 0..*count {
            let Some((ln, line)) = lines.next() else {
                return Err(format!(
                    "truncated: element {name} has {k} of its {count} lines"
                ));
            };
            let mut w = line.split_whitespace();
            for (pname, size) in props {
                let n = match size {
                    Some(_) => 1,
                    None => {
                        let c = w.next().ok_or_else(|| {
                            format!("body line {}: no count for list {pname}", ln + 1)
                        })?;
                        c.parse::<usize>().map_err(|_| {
                            format!("body line {}: list count {c:?} of {pname}", ln + 1)
                        })?
                    }
                };
                for _ in 0..n {
                    w.next().ok_or_else(|| {
                        format!(
                            "body line {}: element {name} {k} has no value for {pname}",
                            ln + 1
                        )
                    })?;
                }
            }
            if let Some(x) = w.next() {
                return Err(format!(
                    "body line {}: element {name} {k} has an extra value {x:?} (the header \
                     declares {} properties)",
                    ln + 1,
                    props.len()
                ));
            }
        }
    }
    if let Some((ln, _)) = lines.next() {
        return Err(format!(
            "body line {}: more lines than the header declares ({} elements)",
            ln + 1,
            elements.iter().map(|e| e.1).sum::<u64>()
        ));
    }
    Ok(())
}

/// Size in bytes of a PLY scalar type name.
fn type_size(t: &str) -> Option<usize> {
    Some(match t {
        "char" | "int8" | "uchar" | "uint8" => 1,
        "short" | "int16" | "ushort" | "uint16" => 2,
        "int" | "int32" | "uint" | "uint32" | "float" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

/// Read a PLY point cloud (any of the three encodings) into flakes. Properties other than ours are
/// ignored; missing optional ones get defaults; `x y z` are required.
pub fn read(path: &Path) -> Result<Flakes> {
    read_with_attributes(path).map(|(f, _)| f)
}

/// [`read`] of a file's bytes (`path` names the errors).
pub fn read_bytes(data: &[u8], path: &Path) -> Result<Flakes> {
    bytes_with_attributes(data, path).map(|(f, _)| f)
}

/// [`read`], and which optional properties the file held.
pub fn read_with_attributes(path: &Path) -> Result<(Flakes, crate::Attributes)> {
    let data = crate::read_file(path)?;
    bytes_with_attributes(&data, path)
}

fn bytes_with_attributes(data: &[u8], path: &Path) -> Result<(Flakes, crate::Attributes)> {
    let bad = |m: String| Error::invalid(path, m);
    // Our own header pass: it names what is wrong and checks the body size before ply-rs-bw
    // allocates anything.
    if !data.starts_with(b"ply\n") && !data.starts_with(b"ply\r\n") {
        return Err(bad("no 'ply' magic line".into()));
    }
    let end = data
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or_else(|| bad("no end_header line".into()))?;
    let body = data[end..]
        .iter()
        .position(|&c| c == b'\n')
        .map(|p| end + p + 1)
        .ok_or_else(|| bad("header does not end with a newline".into()))?;
    let text = std::str::from_utf8(&data[..end]).map_err(|_| bad("header is not text".into()))?;
    let mut format = None;
    // (name, count, properties as (name, byte size; None for lists))
    type Element = (String, u64, Vec<(String, Option<usize>)>);
    let mut elements: Vec<Element> = Vec::new();
    for line in text.lines().skip(1) {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _] => format = Some(f.to_string()),
            ["element", name, count] => {
                let c = count
                    .parse::<u64>()
                    .map_err(|_| bad(format!("bad element count {count:?}")))?;
                elements.push((name.to_string(), c, vec![]));
            }
            ["property", "list", _, _, name] => match elements.last_mut() {
                Some(e) if e.2.iter().any(|p| p.0 == *name) => {
                    return Err(bad(format!(
                        "property {name} of element {} is declared twice",
                        e.0
                    )))
                }
                Some(e) => e.2.push((name.to_string(), None)),
                None => return Err(bad("property before any element".into())),
            },
            ["property", ty, name] => {
                let s =
                    type_size(ty).ok_or_else(|| bad(format!("unknown property type {ty:?}")))?;
                match elements.last_mut() {
                    Some(e) if e.2.iter().any(|p| p.0 == *name) => {
                        return Err(bad(format!(
                            "property {name} of element {} is declared twice",
                            e.0
                        )))
                    }
                    Some(e) => e.2.push((name.to_string(), Some(s))),
                    None => return Err(bad("property before any element".into())),
                }
            }
            _ => return Err(bad(format!("bad header line {line:?}"))),
        }
    }
    let format = format.ok_or_else(|| bad("no format line".into()))?;
    if !matches!(
        format.as_str(),
        "ascii" | "binary_little_endian" | "binary_big_endian"
    ) {
        return Err(bad(format!("unknown format {format:?}")));
    }
    let vertex = elements
        .iter()
        .find(|e| e.0 == "vertex")
        .ok_or_else(|| bad("no vertex element".into()))?;
    for axis in ["x", "y", "z"] {
        if vertex.1 > 0 && !vertex.2.iter().any(|p| p.0 == axis) {
            return Err(bad(format!("vertex element has no {axis} property")));
        }
    }
    if format != "ascii" {
        let mut need: u64 = 0;
        for (name, count, props) in &elements {
            if props.iter().any(|p| p.1.is_none()) {
                return Err(Error::not_supported(
                    path,
                    format!("list properties in binary element {name}"),
                ));
            }
            let rec: u64 = props.iter().map(|p| p.1.unwrap_or(0) as u64).sum();
            need = need.saturating_add(rec.saturating_mul(*count));
        }
        // exactly: a count lower than the body, inserted bytes or a property whose type changed
        // size all leave the body a different length than the header says
        let have = (data.len() - body) as u64;
        if have < need {
            return Err(bad(format!(
                "truncated: the header declares {need} body bytes, the file has {have}"
            )));
        }
        if have > need {
            return Err(bad(format!(
                "{} bytes after the declared elements (the header declares {need} body bytes, the \
                 file has {have}): the element counts or property types do not match the body",
                have - need
            )));
        }
    } else {
        check_ascii_body(&data[body..], &elements).map_err(bad)?;
    }
    let has = |p: &str| vertex.2.iter().any(|q| q.0 == p);
    let parser = Parser::<Vertex>::new();
    let ply = parser
        .read_ply(&mut &data[..])
        .map_err(|e| bad(format!("{e}")))?;
    let verts = ply
        .payload
        .get("vertex")
        .ok_or_else(|| bad("no vertex element".into()))?;
    let n = verts.len();
    let col = |slot: usize| -> Vec<f32> { verts.iter().map(|v| v.0[slot] as f32).collect() };
    let mut c = Columns::default();
    if n > 0 || has("x") {
        c.p = Some([col(0), col(1), col(2)]);
    }
    if has("vx") && has("vy") && has("vz") {
        c.v = Some([col(3), col(4), col(5)]);
    } else if has("velocity_x") && has("velocity_y") && has("velocity_z") {
        c.v = Some([col(12), col(13), col(14)]);
    }
    // `flake_id` (this writer) or `id` (other writers, older fireflakes)
    let id_slot = if has("flake_id") {
        Some(("flake_id", 6))
    } else if has("id") {
        Some(("id", 11))
    } else {
        None
    };
    if let Some((name, slot)) = id_slot {
        let mut id = Vec::with_capacity(n);
        for (k, v) in verts.iter().enumerate() {
            let x = v.0[slot];
            if !(0.0..=u32::MAX as f64).contains(&x) || x.fract() != 0.0 {
                return Err(bad(format!("{name} {x} of vertex {k} is not a u32")));
            }
            id.push(x as u32);
        }
        c.id = Some(id);
        c.id_name = Some(name);
    }
    if has("age") {
        c.age = Some(col(7));
    }
    if has("life") {
        c.life = Some(col(8));
    }
    if has("temperature") {
        c.temperature = Some(col(9));
    }
    if has("pscale") {
        c.pscale = Some(col(10));
    }
    if ["qx", "qy", "qz", "qw"].iter().all(|p| has(p)) {
        c.orient = Some([col(15), col(16), col(17), col(18)]);
    }
    if ["wx", "wy", "wz"].iter().all(|p| has(p)) {
        c.w = Some([col(19), col(20), col(21)]);
    }
    if has("ash") {
        c.ash = Some(col(22));
    }
    if has("stuck") {
        c.stuck = Some(col(23));
    }
    let (f, a) = c.into_flakes_with(path, n)?;
    if format == "ascii" {
        crate::check_text_finite(path, &f)?;
    }
    Ok((f, a))
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::flakes::Flake;

    #[test]
    fn direct_writer_matches_ply_rs_writer_byte_for_byte() {
        let mut f = Flakes::new();
        for i in 0..50u32 {
            f.push(Flake {
                p: [i as f32, 0.5, -1.25],
                v: [0.1 * i as f32, 2.0, 3.0],
                temperature: 0.9,
                age: 0.25,
                life: 1.5,
                pscale: 0.02,
                id: 4_000_000_000 - i,
            });
        }
        let meta = CacheMeta::default();
        let mut a = Vec::new();
        encode(&mut a, &f, &meta).unwrap();
        let mut b = Vec::new();
        encode_with_ply_rs(&mut b, &f, &meta).unwrap();
        // same body; headers differ only in the comment line
        let body = |x: &[u8]| {
            let p = x.windows(11).position(|w| w == b"end_header\n").unwrap();
            x[p + 11..].to_vec()
        };
        assert_eq!(body(&a), body(&b));
        assert_eq!(body(&a).len(), 50 * 44);
    }

    #[test]
    fn colours_are_srgb_encoded_and_ids_are_flake_id() {
        // the values Blender 4.5 decodes back (notes: 0.25 → 137, 0.5 → 188, 0.75 → 225)
        assert_eq!((srgb_encode(0.25) * 255.0 + 0.5) as u8, 137);
        assert_eq!((srgb_encode(0.5) * 255.0 + 0.5) as u8, 188);
        assert_eq!((srgb_encode(0.75) * 255.0 + 0.5) as u8, 225);
        assert_eq!(rgb8(0.0), [0, 0, 0]);
        assert_eq!(rgb8(1.0), [255, 255, 255]);
        // ember_color(0.5) = (1, 0.5, 0)
        assert_eq!(rgb8(0.5), [255, 188, 0]);
        let mut f = Flakes::new();
        f.push(Flake {
            p: [1.0, 2.0, 3.0],
            v: [0.0; 3],
            temperature: 0.5,
            age: 0.0,
            life: 1.0,
            pscale: 0.1,
            id: 77,
        });
        let meta = CacheMeta {
            ply_ascii: true,
            with_cd: true,
            ..CacheMeta::default()
        };
        let mut a = Vec::new();
        encode(&mut a, &f, &meta).unwrap();
        let text = String::from_utf8(a).unwrap();
        assert!(text.contains("property uint flake_id\n"), "{text}");
        assert!(!text.contains(" id\n"), "{text}");
        assert!(
            text.trim_end().ends_with(" 77 0 1 0.5 0.1 255 188 0"),
            "{text}"
        );
        // an older file with `id` still reads
        let old = text.replace("flake_id", "id");
        let dir = std::env::temp_dir().join(format!("ff-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("old.ply");
        std::fs::write(&p, old).unwrap();
        assert_eq!(read(&p).unwrap().id, vec![77]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
