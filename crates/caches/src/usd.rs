//! USD ASCII layers (`.usda`) with one `UsdGeomPoints` prim `/flakes`.
//!
//! Attributes: `point3f[] points`, `vector3f[] velocities` (units per second), `int64[] ids`,
//! `float[] widths` (= 2 * pscale, vertex interpolation), `float[] primvars:age`,
//! `primvars:temperature`, `primvars:life` (vertex interpolation), `float3[] extent`, and with
//! `with_cd` `color3f[] primvars:displayColor`, `int[] primvars:id` (vertex; the id Blender
//! imports as its stable `id`); when the run tracks them the ember primvars
//! `quatf[] primvars:orient` (Houdini's `orient`; USDA writes quaternions real part first,
//! `(w, x, y, z)`), `vector3f[] primvars:w` (angular velocity, rad/s) and `int[] primvars:ash`,
//! `int[] primvars:stuck` (0/1), vertex interpolation. Layer metadata: `startTimeCode`, `endTimeCode`,
//! `timeCodesPerSecond` / `framesPerSecond` (= fps), `upAxis` (`Y` or `Z`, the axis the points
//! are in), `metersPerUnit = 1`.
//!
//! [`write()`] writes one frame as one time sample at its frame (so value clips stitch); [`UsdAnimationWriter`] writes one
//! file with `timeSamples` for a whole range, streaming each attribute's samples to its own
//! temporary file and concatenating them at [`UsdAnimationWriter::finish`]. Both stream each
//! array value chunk by chunk as `par_text` formats it (a few MB of buffers whatever the
//! flake count; nothing n-sized is built). [`read`] / [`read_frame`] parse what these writers
//! produce (and hand-edited files of the same shape).

use super::{flake_color, CacheMeta, EmberColumns, UpAxis};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::flakes::state;
use fireflakes_base::flakes::Flakes;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// Path of the points prim.
pub const PRIM: &str = "flakes";

/// One attribute of the prim: USD type, name, vertex-interpolated primvar?
struct AttrSpec {
    ty: &'static str,
    name: &'static str,
    vertex: bool,
}

const ATTRS: [AttrSpec; 14] = [
    AttrSpec {
        ty: "float3[]",
        name: "extent",
        vertex: false,
    },
    AttrSpec {
        ty: "int64[]",
        name: "ids",
        vertex: false,
    },
    AttrSpec {
        ty: "point3f[]",
        name: "points",
        vertex: false,
    },
    AttrSpec {
        ty: "float[]",
        name: "primvars:age",
        vertex: true,
    },
    AttrSpec {
        ty: "int[]",
        name: "primvars:ash",
        vertex: true,
    },
    AttrSpec {
        ty: "color3f[]",
        name: "primvars:displayColor",
        vertex: true,
    },
    AttrSpec {
        ty: "int[]",
        name: "primvars:id",
        vertex: true,
    },
    AttrSpec {
        ty: "float[]",
        name: "primvars:life",
        vertex: true,
    },
    AttrSpec {
        ty: "quatf[]",
        name: "primvars:orient",
        vertex: true,
    },
    AttrSpec {
        ty: "int[]",
        name: "primvars:stuck",
        vertex: true,
    },
    AttrSpec {
        ty: "float[]",
        name: "primvars:temperature",
        vertex: true,
    },
    AttrSpec {
        ty: "vector3f[]",
        name: "primvars:w",
        vertex: true,
    },
    AttrSpec {
        ty: "vector3f[]",
        name: "velocities",
        vertex: false,
    },
    AttrSpec {
        ty: "float[]",
        name: "widths",
        vertex: true,
    },
];

#[inline]
fn num(out: &mut Vec<u8>, b: &mut ryu::Buffer, v: f32) {
    if v == 0.0 && v.is_sign_positive() {
        out.push(b'0');
    } else if v.is_finite() {
        let s = b.format_finite(v);
        out.extend_from_slice(s.strip_suffix(".0").unwrap_or(s).as_bytes());
    } else if v.is_nan() {
        out.extend_from_slice(b"nan");
    } else if v > 0.0 {
        out.extend_from_slice(b"inf");
    } else {
        out.extend_from_slice(b"-inf");
    }
}

/// A sink for encoded text: each call hands on the next bytes, in order.
type Emit<'a> = dyn FnMut(&[u8]) -> io::Result<()> + 'a;

/// Emit the USDA array `[e0, e1, …]` of `n` elements, `elem(k, out, ryu)` appending element `k`:
/// formatted in parallel in ordered chunks of [`super::par_text`] and emitted chunk by chunk, so
/// the memory is a few chunk buffers whatever `n` is.
fn array<F>(n: usize, emit: &mut Emit<'_>, elem: F) -> io::Result<()>
where
    F: Fn(usize, &mut Vec<u8>, &mut ryu::Buffer) + Sync,
{
    emit(b"[")?;
    super::par_text(
        n,
        |s, e, out| {
            let mut b = ryu::Buffer::new();
            for k in s..e {
                if k > 0 {
                    out.extend_from_slice(b", ");
                }
                elem(k, out, &mut b);
            }
        },
        emit,
    )?;
    emit(b"]")
}

/// Append the tuple `(v0, v1, …)`.
#[inline]
fn tuple(out: &mut Vec<u8>, b: &mut ryu::Buffer, v: &[f32]) {
    out.push(b'(');
    for (c, &x) in v.iter().enumerate() {
        if c > 0 {
            out.extend_from_slice(b", ");
        }
        num(out, b, x);
    }
    out.push(b')');
}

/// Emit the array of 3-tuples `(x[k], y[k], z[k])`.
fn vec3(emit: &mut Emit<'_>, x: &[f32], y: &[f32], z: &[f32]) -> io::Result<()> {
    let n = x.len().min(y.len()).min(z.len());
    array(n, emit, |k, out, b| tuple(out, b, &[x[k], y[k], z[k]]))
}

/// Emit the array of `x[k] * scale`.
fn scalars(emit: &mut Emit<'_>, x: &[f32], scale: f32) -> io::Result<()> {
    array(x.len(), emit, |k, out, b| num(out, b, x[k] * scale))
}

/// Emit the USDA array value of attribute `a` (index into [`ATTRS`]) for `f` to `emit`, in
/// pieces of at most one [`super::par_text`] chunk (nothing n-sized is built); the first error
/// of `emit` is returned.
fn value(emit: &mut Emit<'_>, a: usize, f: &Flakes) -> io::Result<()> {
    let n = f.len();
    match ATTRS[a].name {
        "extent" => {
            let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            for k in 0..n {
                let p = [f.px[k], f.py[k], f.pz[k]];
                for c in 0..3 {
                    // widths extend the bound by the radius
                    if p[c].is_finite() {
                        lo[c] = lo[c].min(p[c] - f.pscale[k].abs());
                        hi[c] = hi[c].max(p[c] + f.pscale[k].abs());
                    }
                }
            }
            if n == 0 || !lo[0].is_finite() {
                emit(b"[]")
            } else {
                vec3(emit, &[lo[0], hi[0]], &[lo[1], hi[1]], &[lo[2], hi[2]])
            }
        }
        "ids" => array(n, emit, |k, out, _| {
            let _ = write!(out, "{}", f.id[k]);
        }),
        // Blender imports only int primvars as its stable `id` (int64 `ids` are dropped); the
        // u32 ids are written as their int32 bit pattern (exact below 2^31)
        "primvars:id" => array(n, emit, |k, out, _| {
            let _ = write!(out, "{}", f.id[k] as i32);
        }),
        "points" => vec3(emit, &f.px, &f.py, &f.pz),
        "velocities" => vec3(emit, &f.vx, &f.vy, &f.vz),
        "primvars:displayColor" => array(n, emit, |k, out, b| tuple(out, b, &flake_color(f, k))),
        "primvars:age" => scalars(emit, &f.age, 1.0),
        "primvars:life" => scalars(emit, &f.life, 1.0),
        "primvars:temperature" => scalars(emit, &f.temperature, 1.0),
        "widths" => scalars(emit, &f.pscale, 2.0),
        // USDA quaternion literals are (real, i, j, k); untracked: the identity
        "primvars:orient" => match &f.spin {
            Some(sp) => array(n, emit, |k, out, b| {
                tuple(out, b, &[sp.qw[k], sp.qx[k], sp.qy[k], sp.qz[k]])
            }),
            None => array(n, emit, |_, out, b| tuple(out, b, &[1.0, 0.0, 0.0, 0.0])),
        },
        "primvars:w" => match &f.spin {
            Some(sp) => vec3(emit, &sp.wx, &sp.wy, &sp.wz),
            None => array(n, emit, |_, out, b| tuple(out, b, &[0.0; 3])),
        },
        "primvars:ash" | "primvars:stuck" => {
            let bit = if ATTRS[a].name == "primvars:ash" {
                state::ASH
            } else {
                state::STUCK
            };
            array(n, emit, |k, out, _| {
                out.push(if f.state_of(k) & bit != 0 { b'1' } else { b'0' })
            })
        }
        other => unreachable!("attribute {other}"),
    }
}

fn layer_header(out: &mut Vec<u8>, start: f64, end: f64, fps: f64, up: UpAxis, doc: &str) {
    let up = match up {
        UpAxis::Y => "Y",
        UpAxis::Z => "Z",
    };
    let mut b = ryu::Buffer::new();
    let mut t = |v: f64| -> String {
        let s = b.format(v);
        s.strip_suffix(".0").unwrap_or(s).to_string()
    };
    let (start, end, fps) = (t(start), t(end), t(fps));
    out.extend_from_slice(
        format!(
            "#usda 1.0\n(\n    defaultPrim = \"{PRIM}\"\n    doc = \"{doc}\"\n    endTimeCode = {end}\n    framesPerSecond = {fps}\n    metersPerUnit = 1\n    startTimeCode = {start}\n    timeCodesPerSecond = {fps}\n    upAxis = \"{up}\"\n)\n\ndef Points \"{PRIM}\"\n{{\n"
        )
        .as_bytes(),
    );
}

/// Whether attribute `a` is written: colour with `with_cd`, the ember primvars when the flakes
/// track their columns.
fn wanted(a: usize, with_cd: bool, cols: EmberColumns) -> bool {
    match ATTRS[a].name {
        "primvars:displayColor" => with_cd,
        "primvars:orient" | "primvars:w" => cols.spin,
        "primvars:ash" | "primvars:stuck" => cols.state,
        _ => true,
    }
}

/// Encode one frame, Y up, to any writer (see [`encode_with_up`]).
pub fn encode<W: Write>(w: &mut W, f: &Flakes, meta: &CacheMeta) -> io::Result<()> {
    encode_with_up(w, f, meta, UpAxis::Y)
}

/// Encode one frame to any writer: every attribute as one time sample at `meta.frame` (not a
/// default value), so that value clips over per-frame files animate; the layer declares `up`.
/// Streams: the values reach `w` in pieces of at most one `par_text` chunk (≈ 0.6 MB),
/// the declarations between them in small writes (hand it a buffered writer); the first error of
/// `w` is returned.
pub fn encode_with_up<W: Write>(
    w: &mut W,
    f: &Flakes,
    meta: &CacheMeta,
    up: UpAxis,
) -> io::Result<()> {
    // the header and the declarations are small writes (a buffered writer gathers them: the
    // files of `write` go through the 128 KiB `BufWriter` of `atomic::write_with`); the values
    // stream in chunks of at most one `par_text` chunk each
    let mut head = Vec::with_capacity(512);
    let frame = meta.frame as f64;
    layer_header(
        &mut head,
        frame,
        frame,
        meta.fps,
        up,
        &format!(
            "fireflakes {} flakes, frame {}",
            env!("CARGO_PKG_VERSION"),
            meta.frame
        ),
    );
    w.write_all(&head)?;
    let cols = EmberColumns::of(f);
    for (a, spec) in ATTRS.iter().enumerate() {
        if !wanted(a, meta.with_cd, cols) {
            continue;
        }
        if spec.vertex {
            write!(
                w,
                "    {} {} (\n        interpolation = \"vertex\"\n    )\n",
                spec.ty, spec.name
            )?;
        }
        write!(
            w,
            "    {} {}.timeSamples = {{\n        {}: ",
            spec.ty, spec.name, meta.frame
        )?;
        value(&mut |t| w.write_all(t), a, f)?;
        w.write_all(b",\n    }\n")?;
    }
    w.write_all(b"}\n")
}

/// Write one frame to a `.usda` file atomically, Y up.
pub fn write(path: &Path, f: &Flakes, meta: &CacheMeta) -> Result<()> {
    write_with_up(path, f, meta, UpAxis::Y)
}

/// Write one frame to a `.usda` file atomically, declaring `up` as the layer's up axis.
pub fn write_with_up(path: &Path, f: &Flakes, meta: &CacheMeta, up: UpAxis) -> Result<()> {
    super::check_finite(path, f)?;
    fireflakes_base::atomic::write_with(path, |w| {
        encode_with_up(w, f, meta, up).map_err(|e| Error::io(path, e))
    })
}

/// Writes one `.usda` with `timeSamples` for a range of frames. Frames are streamed to one
/// temporary file per attribute (next to the target); [`finish`](Self::finish) writes the layer
/// atomically and removes them. Dropping the writer without `finish` removes them too.
pub struct UsdAnimationWriter {
    target: PathBuf,
    meta: CacheMeta,
    up: UpAxis,
    /// One temporary file per written attribute, by index into [`ATTRS`] (the ember primvars are
    /// added at the first frame, when the flakes show which columns the run tracks).
    parts: Vec<Option<(PathBuf, BufWriter<File>)>>,
    /// The ember columns of the first frame (every frame must have the same).
    cols: Option<EmberColumns>,
    first: Option<i64>,
    last: Option<i64>,
    frames: usize,
}

impl UsdAnimationWriter {
    /// Start a layer at `path`, Y up; `meta.fps` and `meta.with_cd` apply to every frame.
    pub fn create(path: &Path, meta: &CacheMeta) -> Result<Self> {
        Self::create_with_up(path, meta, UpAxis::Y)
    }

    /// Start a layer at `path` that declares `up` as its up axis.
    pub fn create_with_up(path: &Path, meta: &CacheMeta, up: UpAxis) -> Result<Self> {
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() && !dir.is_dir() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
        }
        let mut w = UsdAnimationWriter {
            target: path.to_path_buf(),
            meta: meta.clone(),
            up,
            parts: (0..ATTRS.len()).map(|_| None).collect(),
            cols: None,
            first: None,
            last: None,
            frames: 0,
        };
        w.open_parts(EmberColumns {
            spin: false,
            state: false,
        })?;
        Ok(w)
    }

    /// Open the temporary file of every attribute written with `cols` that has none yet.
    fn open_parts(&mut self, cols: EmberColumns) -> Result<()> {
        for a in 0..ATTRS.len() {
            if !wanted(a, self.meta.with_cd, cols) || self.parts[a].is_some() {
                continue;
            }
            let tmp = fireflakes_base::atomic::temp_path_for(&self.target);
            let file = File::create(&tmp).map_err(|e| Error::io(&self.target, e))?;
            self.parts[a] = Some((tmp, BufWriter::with_capacity(1 << 18, file)));
        }
        Ok(())
    }

    /// Append frame `frame` (frames must increase).
    pub fn add_frame(&mut self, frame: i64, f: &Flakes) -> Result<()> {
        super::check_columns(&self.target, f)?;
        super::check_finite(&self.target, f)?;
        if let Some(l) = self.last {
            if frame <= l {
                return Err(Error::invalid(
                    &self.target,
                    format!("frame {frame} after frame {l}: frames must increase"),
                ));
            }
        }
        let cols = EmberColumns::of(f);
        match self.cols {
            None => {
                self.open_parts(cols)?;
                self.cols = Some(cols);
            }
            Some(c) if c != cols => {
                return Err(Error::invalid(
                    &self.target,
                    format!("frame {frame}: the ember columns differ from the first frame's (internal error)"),
                ));
            }
            Some(_) => {}
        }
        for a in 0..ATTRS.len() {
            let Some((_, w)) = &mut self.parts[a] else {
                continue;
            };
            // named by the layer the user asked for (the part is only a temporary file)
            write!(w, "        {frame}: ")
                .and_then(|()| value(&mut |t| w.write_all(t), a, f))
                .and_then(|()| w.write_all(b",\n"))
                .map_err(|e| Error::io(&self.target, e))?;
        }
        self.first.get_or_insert(frame);
        self.last = Some(frame);
        self.frames += 1;
        Ok(())
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Write the layer (atomically) and remove the temporary files.
    pub fn finish(mut self) -> Result<()> {
        let parts = std::mem::take(&mut self.parts);
        let mut paths = Vec::new();
        let mut flush_err = None;
        for part in parts {
            let Some((tmp, mut w)) = part else {
                paths.push(None);
                continue;
            };
            if let Err(e) = w.flush() {
                flush_err.get_or_insert(Error::io(&self.target, e));
            }
            paths.push(Some(tmp));
        }
        let result = match flush_err {
            Some(e) => Err(e),
            None => self.assemble(&paths),
        };
        for p in paths.iter().flatten() {
            let _ = std::fs::remove_file(p);
        }
        result
    }

    fn assemble(&self, paths: &[Option<PathBuf>]) -> Result<()> {
        let target = &self.target;
        let (start, end) = match (self.first, self.last) {
            (Some(a), Some(b)) => (a as f64, b as f64),
            _ => (self.meta.frame as f64, self.meta.frame as f64),
        };
        fireflakes_base::atomic::write_with(target, |w| {
            let io = |e: io::Error| Error::io(target, e);
            let mut out = Vec::new();
            layer_header(
                &mut out,
                start,
                end,
                self.meta.fps,
                self.up,
                &format!(
                    "fireflakes {} flakes, frames {start}-{end}",
                    env!("CARGO_PKG_VERSION")
                ),
            );
            w.write_all(&out).map_err(io)?;
            for (spec, path) in ATTRS.iter().zip(paths) {
                let Some(path) = path else { continue };
                if spec.vertex {
                    write!(
                        w,
                        "    {} {} (\n        interpolation = \"vertex\"\n    )\n",
                        spec.ty, spec.name
                    )
                    .map_err(io)?;
                }
                writeln!(w, "    {} {}.timeSamples = {{", spec.ty, spec.name).map_err(io)?;
                let mut part = File::open(path).map_err(|e| Error::io(path, e))?;
                io::copy(&mut part, w).map_err(io)?;
                w.write_all(b"    }\n").map_err(io)?;
            }
            w.write_all(b"}\n").map_err(io)
        })
    }
}

impl Drop for UsdAnimationWriter {
    fn drop(&mut self) {
        for (p, _) in self.parts.drain(..).flatten() {
            let _ = std::fs::remove_file(p);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------------------------

/// An attribute value: the numeric tokens of an array value, in order.
#[derive(Debug, Default, Clone)]
struct Raw<'a> {
    nums: Vec<&'a str>,
}

/// What the prim holds per attribute: its default value and its time samples.
#[derive(Debug, Default)]
struct Attr<'a> {
    default: Option<Raw<'a>>,
    samples: Vec<(f64, Raw<'a>)>,
}

struct Lex<'a> {
    s: &'a str,
    i: usize,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Lex<'a> {
    fn bytes(&self) -> &'a [u8] {
        self.s.as_bytes()
    }
    fn ws(&mut self) {
        let b = self.bytes();
        loop {
            while self.i < b.len() && b[self.i].is_ascii_whitespace() {
                self.i += 1;
            }
            if self.i < b.len() && b[self.i] == b'#' {
                while self.i < b.len() && b[self.i] != b'\n' {
                    self.i += 1;
                }
            } else {
                return;
            }
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.bytes().get(self.i).copied()
    }
    fn line(&self) -> usize {
        self.s[..self.i.min(self.s.len())].matches('\n').count() + 1
    }
    fn err(&self, m: &str) -> String {
        format!("line {}: {m}", self.line())
    }
    fn word(&mut self) -> &'a str {
        self.ws();
        let b = self.bytes();
        let s = self.i;
        while self.i < b.len()
            && !b[self.i].is_ascii_whitespace()
            && !matches!(
                b[self.i],
                b'=' | b'(' | b')' | b'{' | b'}' | b'[' | b']' | b','
            )
        {
            self.i += 1;
        }
        &self.s[s..self.i]
    }
    fn expect(&mut self, c: u8) -> R<()> {
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            Err(self.err(&format!("expected '{}'", c as char)))
        }
    }
    /// Skip a balanced `( .. )`, `[ .. ]` or `{ .. }` group (strings respected).
    fn skip_group(&mut self) -> R<()> {
        let b = self.bytes();
        let mut depth = 0usize;
        let start = self.line();
        while self.i < b.len() {
            let c = b[self.i];
            self.i += 1;
            match c {
                b'(' | b'[' | b'{' => depth += 1,
                b')' | b']' | b'}' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        return Ok(());
                    }
                }
                b'"' => {
                    while self.i < b.len() && b[self.i] != b'"' {
                        if b[self.i] == b'\\' {
                            self.i += 1;
                        }
                        self.i += 1;
                    }
                    self.i += 1;
                }
                _ => {}
            }
        }
        Err(format!("line {start}: unterminated group"))
    }
    /// An array value `[ ... ]` of numbers and parenthesised tuples: its numeric tokens.
    fn array(&mut self) -> R<Raw<'a>> {
        self.expect(b'[')?;
        let b = self.bytes();
        let mut nums = Vec::new();
        let mut paren = 0usize;
        loop {
            while self.i < b.len() && (b[self.i].is_ascii_whitespace() || b[self.i] == b',') {
                self.i += 1;
            }
            let Some(&c) = b.get(self.i) else {
                return Err(self.err("unterminated array"));
            };
            match c {
                b']' if paren == 0 => {
                    self.i += 1;
                    return Ok(Raw { nums });
                }
                b'(' => {
                    paren += 1;
                    self.i += 1;
                }
                b')' if paren > 0 => {
                    paren -= 1;
                    self.i += 1;
                }
                b'-' | b'+' | b'.' | b'0'..=b'9' | b'n' | b'i' => {
                    let s = self.i;
                    while self.i < b.len()
                        && (b[self.i].is_ascii_alphanumeric()
                            || matches!(b[self.i], b'-' | b'+' | b'.'))
                    {
                        self.i += 1;
                    }
                    nums.push(&self.s[s..self.i]);
                }
                _ => return Err(self.err(&format!("unexpected '{}' in an array", c as char))),
            }
        }
    }
}

/// Parse the `def Points` prim of a layer into its attributes.
fn parse(text: &str) -> R<Vec<(String, Attr<'_>)>> {
    if !text.starts_with("#usda ") {
        return Err("no '#usda' header line".into());
    }
    let at = text.find("def Points").ok_or("no 'def Points' prim")?;
    let mut lx = Lex {
        s: text,
        i: at + "def Points".len(),
    };
    let name = lx.word();
    if !name.starts_with('"') {
        return Err(lx.err("prim name is not a string"));
    }
    if lx.peek() == Some(b'(') {
        lx.skip_group()?;
    }
    lx.expect(b'{')?;
    let mut attrs: Vec<(String, Attr)> = Vec::new();
    loop {
        match lx.peek() {
            None => return Err(lx.err("prim body is not closed")),
            Some(b'}') => break,
            _ => {}
        }
        let mut ty = lx.word();
        while matches!(ty, "uniform" | "custom") {
            ty = lx.word();
        }
        if lx.s[lx.i..].starts_with("[]") {
            lx.i += 2; // array type, e.g. float3[]
        }
        if ty.is_empty() {
            return Err(lx.err("expected an attribute declaration"));
        }
        if ty == "def" || ty == "over" || ty == "rel" {
            return Err(lx.err(&format!("'{ty}' inside the points prim is not supported")));
        }
        let full = lx.word();
        if full.is_empty() {
            return Err(lx.err("attribute without a name"));
        }
        let (name, sampled) = match full.strip_suffix(".timeSamples") {
            Some(n) => (n, true),
            None => (full, false),
        };
        let idx = match attrs.iter().position(|a| a.0 == name) {
            Some(i) => i,
            None => {
                attrs.push((name.to_string(), Attr::default()));
                attrs.len() - 1
            }
        };
        if lx.peek() == Some(b'=') {
            lx.i += 1;
            if sampled {
                lx.expect(b'{')?;
                loop {
                    match lx.peek() {
                        Some(b'}') => {
                            lx.i += 1;
                            break;
                        }
                        None => return Err(lx.err("unterminated timeSamples")),
                        _ => {}
                    }
                    let t = lx.word().trim_end_matches(':');
                    let time: f64 = t
                        .parse()
                        .map_err(|_| lx.err(&format!("bad time code {t:?}")))?;
                    if lx.peek() == Some(b':') {
                        lx.i += 1;
                    }
                    let v = lx.array()?;
                    attrs[idx].1.samples.push((time, v));
                    if lx.peek() == Some(b',') {
                        lx.i += 1;
                    }
                }
            } else if lx.peek() == Some(b'[') {
                attrs[idx].1.default = Some(lx.array()?);
            } else {
                // a scalar or other value we do not need
                let w = lx.word();
                if w.is_empty() {
                    lx.skip_group()?;
                }
            }
        }
        if lx.peek() == Some(b'(') {
            lx.skip_group()?;
        }
    }
    Ok(attrs)
}

/// Time codes of the samples in a layer (the frames of a [`UsdAnimationWriter`] layer, the one frame of a per-frame file).
pub fn time_codes(path: &Path) -> Result<Vec<f64>> {
    let text = read_text(path)?;
    let attrs = parse(&text).map_err(|m| Error::invalid(path, m))?;
    Ok(attrs
        .iter()
        .find(|a| a.0 == "points")
        .map(|a| a.1.samples.iter().map(|s| s.0).collect())
        .unwrap_or_default())
}

fn read_text(path: &Path) -> Result<String> {
    text_of(crate::read_file(path)?, path)
}

fn text_of(bytes: Vec<u8>, path: &Path) -> Result<String> {
    if bytes.starts_with(b"PXR-USDC") {
        return Err(Error::not_supported(
            path,
            "binary USD crate file (usdc); fireflakes reads the .usda it writes",
        ));
    }
    String::from_utf8(bytes).map_err(|_| Error::invalid(path, "not UTF-8 text (is it a .usdc?)"))
}

/// Read a per-frame layer, or the first time sample of an animated one.
pub fn read(path: &Path) -> Result<Flakes> {
    read_frame(path, None)
}

/// [`read`], and which optional attributes the layer held.
pub fn read_with_attributes(path: &Path) -> Result<(Flakes, crate::Attributes)> {
    read_frame_with_attributes(path, None)
}

/// Read the flakes at time code `frame` (`None`: the default value, else the first sample).
/// Attributes with samples but none at `frame` are an error naming the frame.
pub fn read_frame(path: &Path, frame: Option<f64>) -> Result<Flakes> {
    read_frame_with_attributes(path, frame).map(|(f, _)| f)
}

/// [`read`] of a file's bytes (`path` names the errors).
pub fn read_bytes(data: &[u8], path: &Path) -> Result<Flakes> {
    let (f, _) = frame_of_text(&text_of(data.to_vec(), path)?, path, None)?;
    crate::check_text_finite(path, &f)?;
    Ok(f)
}

/// [`read_frame`], and which optional attributes the layer held.
pub fn read_frame_with_attributes(
    path: &Path,
    frame: Option<f64>,
) -> Result<(Flakes, crate::Attributes)> {
    let (f, a) = frame_of_text(&read_text(path)?, path, frame)?;
    crate::check_text_finite(path, &f)?;
    Ok((f, a))
}

/// Every time sample of an animated layer (a [`UsdAnimationWriter`] stage), parsed once: the
/// flakes at each time code of `points`, in file order. Empty when the layer holds no samples
/// (a layer of defaults: read it with [`read`]).
pub fn read_samples(path: &Path) -> Result<Vec<(f64, Flakes)>> {
    let text = read_text(path)?;
    let attrs = parse(&text).map_err(|m| Error::invalid(path, m))?;
    let times: Vec<f64> = attrs
        .iter()
        .find(|a| a.0 == "points")
        .map(|a| a.1.samples.iter().map(|s| s.0).collect())
        .unwrap_or_default();
    times
        .into_iter()
        .map(|t| {
            let (f, _) = frame_of_attrs(&attrs, path, Some(t))?;
            crate::check_text_finite(path, &f)?;
            Ok((t, f))
        })
        .collect()
}

fn frame_of_text(
    text: &str,
    path: &Path,
    frame: Option<f64>,
) -> Result<(Flakes, crate::Attributes)> {
    let attrs = parse(text).map_err(|m| Error::invalid(path, m))?;
    frame_of_attrs(&attrs, path, frame)
}

fn frame_of_attrs(
    attrs: &[(String, Attr<'_>)],
    path: &Path,
    frame: Option<f64>,
) -> Result<(Flakes, crate::Attributes)> {
    let bad = |m: String| Error::invalid(path, m);
    let pick = |name: &str| -> Result<Option<&Raw>> {
        let Some((_, a)) = attrs.iter().find(|a| a.0 == name) else {
            return Ok(None);
        };
        if a.samples.is_empty() {
            return Ok(a.default.as_ref());
        }
        match frame {
            None => Ok(a.samples.first().map(|s| &s.1)),
            Some(t) => a
                .samples
                .iter()
                .find(|s| s.0 == t)
                .map(|s| Some(&s.1))
                .ok_or_else(|| bad(format!("attribute {name} has no time sample at {t}"))),
        }
    };
    let floats = |name: &str| -> Result<Option<Vec<f32>>> {
        match pick(name)? {
            None => Ok(None),
            Some(r) => r
                .nums
                .iter()
                .map(|t| {
                    t.parse::<f32>()
                        .map_err(|_| bad(format!("attribute {name}: bad number {t:?}")))
                })
                .collect::<Result<Vec<f32>>>()
                .map(Some),
        }
    };
    let split3 = |name: &str, v: Vec<f32>| -> Result<[Vec<f32>; 3]> {
        if !v.len().is_multiple_of(3) {
            return Err(bad(format!(
                "attribute {name}: {} numbers is not a list of 3-vectors",
                v.len()
            )));
        }
        Ok([0, 1, 2].map(|c| v.iter().skip(c).step_by(3).copied().collect()))
    };
    let points = floats("points")?.ok_or_else(|| bad("the prim has no points".into()))?;
    let p = split3("points", points)?;
    let n = p[0].len();
    let mut c = super::Columns {
        p: Some(p),
        ..Default::default()
    };
    if let Some(v) = floats("velocities")? {
        c.v = Some(split3("velocities", v)?);
    }
    if let Some(r) = pick("ids")? {
        let mut ids = Vec::with_capacity(r.nums.len());
        for t in &r.nums {
            let x: i64 = t
                .parse()
                .map_err(|_| bad(format!("attribute ids: bad integer {t:?}")))?;
            ids.push(
                u32::try_from(x).map_err(|_| bad(format!("attribute ids: {x} is not a u32")))?,
            );
        }
        c.id = Some(ids);
        c.id_name = Some("ids");
    }
    c.age = floats("primvars:age")?;
    c.life = floats("primvars:life")?;
    c.temperature = floats("primvars:temperature")?;
    c.pscale = floats("widths")?.map(|w| w.into_iter().map(|x| x * 0.5).collect());
    if let Some(q) = floats("primvars:orient")? {
        if !q.len().is_multiple_of(4) {
            return Err(bad(format!(
                "attribute primvars:orient: {} numbers is not a list of quaternions",
                q.len()
            )));
        }
        // (w, x, y, z) in the file
        let [w, x, y, z] = [0, 1, 2, 3].map(|c| q.iter().skip(c).step_by(4).copied().collect());
        c.orient = Some([x, y, z, w]);
    }
    if let Some(w) = floats("primvars:w")? {
        c.w = Some(split3("primvars:w", w)?);
    }
    c.ash = floats("primvars:ash")?;
    c.stuck = floats("primvars:stuck")?;
    c.into_flakes_with(path, n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::flakes::Flake;

    fn sample(n: u32, shift: f32) -> Flakes {
        let mut f = Flakes::new();
        for i in 0..n {
            f.push(Flake {
                p: [i as f32 + shift, 1e-7, -3.5e6],
                v: [0.1, -0.2, 0.3],
                temperature: 0.25,
                age: 1.0 / 3.0,
                life: 2.0,
                pscale: 0.015,
                id: i + 10,
            });
        }
        f
    }

    #[test]
    fn per_frame_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.usda");
        let f = sample(5, 0.5);
        let meta = CacheMeta {
            frame: 7,
            with_cd: true,
            ..Default::default()
        };
        write(&p, &f, &meta).unwrap();
        assert_eq!(read(&p).unwrap(), f);
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains("startTimeCode = 7\n") && text.contains("timeCodesPerSecond = 24\n"));
        // one time sample at the file's frame (value clips stitch these), not a default
        assert!(text.contains("float[] widths.timeSamples = {\n        7: [0.03, 0.03"));
        assert!(!text.contains("widths = ["));
        assert_eq!(time_codes(&p).unwrap(), [7.0]);
        assert_eq!(read_frame(&p, Some(7.0)).unwrap(), f);
        // the id Blender imports, and the declared up axis
        assert!(text.contains("int[] primvars:id (\n        interpolation = \"vertex\"\n    )\n"));
        assert!(
            text.contains("int[] primvars:id.timeSamples = {\n        7: [10, 11, 12, 13, 14],")
        );
        assert!(text.contains("upAxis = \"Y\"\n"));
        write_with_up(&p, &f, &meta, UpAxis::Z).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains("upAxis = \"Z\"\n"));
        assert_eq!(read(&p).unwrap(), f);
    }

    #[test]
    fn animation_streams_samples_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("anim.usda");
        let mut w = UsdAnimationWriter::create(&p, &CacheMeta::default()).unwrap();
        for fr in 3..6 {
            w.add_frame(fr, &sample(fr as u32, fr as f32)).unwrap();
        }
        assert!(w.add_frame(5, &sample(1, 0.0)).is_err());
        w.finish().unwrap();
        assert_eq!(time_codes(&p).unwrap(), [3.0, 4.0, 5.0]);
        assert_eq!(read_frame(&p, Some(4.0)).unwrap(), sample(4, 4.0));
        assert_eq!(read(&p).unwrap(), sample(3, 3.0));
        assert!(read_frame(&p, Some(9.0))
            .unwrap_err()
            .to_string()
            .contains("no time sample at 9"));
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "temporary part files left behind");
        // dropped without finish: nothing stays
        let q = dir.path().join("never.usda");
        let mut w = UsdAnimationWriter::create(&q, &CacheMeta::default()).unwrap();
        w.add_frame(1, &sample(2, 0.0)).unwrap();
        drop(w);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn animation_carries_the_ember_primvars_of_its_frames() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ember.usda");
        let ember = |n: u32, shift: f32| {
            let mut f = sample(n, shift);
            f.track_spin();
            f.track_state();
            let sp = f.spin.as_mut().unwrap();
            for k in 0..n as usize {
                // 90° about z: (x, y, z, w) = (0, 0, √½, √½)
                sp.qz[k] = std::f32::consts::FRAC_1_SQRT_2;
                sp.qw[k] = std::f32::consts::FRAC_1_SQRT_2;
                sp.wy[k] = k as f32;
            }
            f.state.as_mut().unwrap()[0] = state::ASH;
            f
        };
        let mut w = UsdAnimationWriter::create(&p, &CacheMeta::default()).unwrap();
        w.add_frame(1, &ember(2, 0.0)).unwrap();
        w.add_frame(2, &ember(3, 1.0)).unwrap();
        // a frame without the columns after frames with them is refused
        assert!(w.add_frame(3, &sample(1, 0.0)).is_err());
        w.finish().unwrap();
        assert_eq!(read_frame(&p, Some(2.0)).unwrap(), ember(3, 1.0));
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(
            text.contains("quatf[] primvars:orient.timeSamples"),
            "{text}"
        );
        // real part first in the file
        assert!(text.contains("(0.70710677, 0, 0, 0.70710677)"), "{text}");
        assert!(text.contains("int[] primvars:ash.timeSamples"));
    }

    /// 50 000 flakes with every optional column (spin, state, colour): every attribute's value
    /// is well over 1 MB of text for `points`.
    fn ember_frame(n: u32) -> Flakes {
        let mut f = sample(n, 0.5);
        f.track_spin();
        f.track_state();
        let sp = f.spin.as_mut().unwrap();
        for k in 0..n as usize {
            let a = k as f32 * 0.001;
            let (s, c) = (a * 0.5).sin_cos();
            sp.qx[k] = s * 0.6;
            sp.qy[k] = -s * 0.8;
            sp.qz[k] = 0.0;
            sp.qw[k] = c;
            sp.wx[k] = a;
            sp.wy[k] = -a * 3.0;
            sp.wz[k] = 1.0 / (a + 1.0);
        }
        let st = f.state.as_mut().unwrap();
        for (k, s) in st.iter_mut().enumerate() {
            *s = match k % 5 {
                0 => state::ASH,
                1 => state::STUCK,
                2 => state::ASH | state::STUCK,
                _ => 0,
            };
        }
        for (k, t) in f.temperature.iter_mut().enumerate() {
            *t = (k as f32 * 0.37).fract() * 1.5;
        }
        f
    }

    /// Records every write: the bytes, the largest single write and how many there were.
    #[derive(Default)]
    struct Recorder {
        bytes: Vec<u8>,
        largest: usize,
        writes: usize,
    }

    impl Write for Recorder {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.largest = self.largest.max(buf.len());
            self.writes += 1;
            self.bytes.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn encode_streams_in_bounded_pieces() {
        let n = 50_000;
        let f = ember_frame(n);
        let meta = CacheMeta {
            frame: 12,
            with_cd: true,
            ..Default::default()
        };
        let mut rec = Recorder::default();
        encode(&mut rec, &f, &meta).unwrap();
        let mut whole = Vec::new();
        encode(&mut whole, &f, &meta).unwrap();
        assert_eq!(rec.bytes, whole);
        let text = String::from_utf8(rec.bytes).unwrap();
        // one attribute alone is bigger than the bound, so a writer handed whole values fails it
        let points = text.find("point3f[] points").unwrap();
        let after = points + text[points..].find("    }\n").unwrap();
        assert!(
            after - points > 1 << 20,
            "points is {} bytes",
            after - points
        );
        assert!(rec.largest <= 1 << 20, "a write of {} bytes", rec.largest);
        assert!(rec.writes > 14 * 6, "{} writes", rec.writes);
        // the changed attributes against a plain serial formatting of their columns
        let serial = |elem: &dyn Fn(usize, &mut Vec<u8>, &mut ryu::Buffer)| {
            let mut out = b"[".to_vec();
            let mut b = ryu::Buffer::new();
            for k in 0..n as usize {
                if k > 0 {
                    out.extend_from_slice(b", ");
                }
                elem(k, &mut out, &mut b);
            }
            out.push(b']');
            String::from_utf8(out).unwrap()
        };
        let sp = f.spin.as_ref().unwrap();
        let nums = |out: &mut Vec<u8>, b: &mut ryu::Buffer, v: &[f32]| {
            let s: Vec<String> = v
                .iter()
                .map(|&x| {
                    let mut o = Vec::new();
                    num(&mut o, b, x);
                    String::from_utf8(o).unwrap()
                })
                .collect();
            out.extend_from_slice(format!("({})", s.join(", ")).as_bytes());
        };
        let want = [
            (
                "quatf[] primvars:orient",
                serial(&|k, o, b| nums(o, b, &[sp.qw[k], sp.qx[k], sp.qy[k], sp.qz[k]])),
            ),
            (
                "vector3f[] primvars:w",
                serial(&|k, o, b| nums(o, b, &[sp.wx[k], sp.wy[k], sp.wz[k]])),
            ),
            (
                "color3f[] primvars:displayColor",
                serial(&|k, o, b| nums(o, b, &flake_color(&f, k))),
            ),
            (
                "int[] primvars:ash",
                serial(&|k, o, _| o.push(b'0' + (k % 5 == 0 || k % 5 == 2) as u8)),
            ),
            (
                "int[] primvars:stuck",
                serial(&|k, o, _| o.push(b'0' + (k % 5 == 1 || k % 5 == 2) as u8)),
            ),
        ];
        for (decl, v) in want {
            let sampled = format!("{decl}.timeSamples = {{\n        12: {v},\n    }}\n");
            assert!(text.contains(&sampled), "{decl} differs");
        }
        assert!(text.contains("primvars:orient.timeSamples = {\n        12: [(1, 0, -0, 0), ("));
        assert!(text.ends_with("    }\n}\n"));
        // and it reads back
        assert_eq!(read_bytes(text.as_bytes(), Path::new("x.usda")).unwrap(), f);
    }

    #[test]
    fn untracked_spin_values_are_the_identity_and_zero() {
        let f = sample(3, 0.0);
        let idx = |name: &str| ATTRS.iter().position(|a| a.name == name).unwrap();
        let text = |a: usize| {
            let mut out = Vec::new();
            value(
                &mut |t| {
                    out.extend_from_slice(t);
                    Ok(())
                },
                a,
                &f,
            )
            .unwrap();
            String::from_utf8(out).unwrap()
        };
        assert_eq!(
            text(idx("primvars:orient")),
            "[(1, 0, 0, 0), (1, 0, 0, 0), (1, 0, 0, 0)]"
        );
        assert_eq!(text(idx("primvars:w")), "[(0, 0, 0), (0, 0, 0), (0, 0, 0)]");
        assert_eq!(text(idx("primvars:ash")), "[0, 0, 0]");
    }

    /// Accepts `left` bytes, then fails every write and counts the calls after the first failure.
    struct FailAfter {
        left: usize,
        failed: bool,
        calls_after: usize,
    }

    impl Write for FailAfter {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.failed {
                self.calls_after += 1;
                return Err(io::Error::other("disk full (again)"));
            }
            if buf.len() > self.left {
                self.failed = true;
                return Err(io::Error::new(io::ErrorKind::StorageFull, "disk full"));
            }
            self.left -= buf.len();
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_failing_sink_fails_the_encode() {
        let f = ember_frame(50_000);
        let meta = CacheMeta {
            with_cd: true,
            ..Default::default()
        };
        let mut whole = Vec::new();
        encode(&mut whole, &f, &meta).unwrap();
        // inside the header, inside `points` (the second chunk), inside the last attribute, at
        // the closing brace
        for k in [10, 1 << 20, whole.len() - 300_000, whole.len() - 1] {
            let mut w = FailAfter {
                left: k,
                failed: false,
                calls_after: 0,
            };
            let e = encode(&mut w, &f, &meta).unwrap_err();
            assert_eq!(e.kind(), io::ErrorKind::StorageFull, "after {k} bytes");
            assert_eq!(e.to_string(), "disk full");
            assert!(w.failed);
            assert_eq!(w.calls_after, 0, "writes after the error (after {k} bytes)");
        }
        // `value` alone, as the animation writer hands it its part files: the error, at once
        let mut w = FailAfter {
            left: 1 << 20,
            failed: false,
            calls_after: 0,
        };
        let pts = ATTRS.iter().position(|a| a.name == "points").unwrap();
        let e = value(&mut |t| w.write_all(t), pts, &f).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::StorageFull);
        assert_eq!(w.calls_after, 0);
    }
}
