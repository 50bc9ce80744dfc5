//! Houdini JSON geometry: `.bgeo` (binary JSON, magic `\x7fNSJb`) and `.geo` (ASCII JSON), both
//! optionally gzipped. Points only.
//!
//! One layout routine ([`emit`]) drives a token sink ([`Sink`]) with two encodings, so the two files
//! always hold the same document. The layout follows Houdini 19.5's own files: top-level keys
//! `fileversion, hasindex, pointcount, vertexcount, primitivecount, info, topology, attributes,
//! primitives`; every string in the binary encoding is a defined token (`0x2b id len bytes`,
//! referenced as `0x26 id`); binary attribute values are `pagesize 1024` + `rawpagedata` (uniform
//! array of the interleaved tuples), ASCII values are `tuples` (size > 1) or `arrays` (size 1), as
//! Houdini writes them.
//!
//! The reader decodes either encoding into a small JSON value model ([`Value`]) and takes the point
//! attributes out of it; topology, primitives and anything else are skipped, so Houdini's own files
//! (with polygons) read fine.

use super::{ember_color, put_f32s, put_f32x3, CacheMeta, Columns};
use crate::error::{Error, Result};
use crate::flakes::Flakes;
use std::collections::HashMap;
use std::io::{self, Write};
use std::path::Path;

/// Which JSON encoding to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoding {
    /// Binary JSON (`.bgeo`).
    Binary,
    /// ASCII JSON (`.geo`).
    Ascii,
}

/// The Houdini version written as `fileversion` (the layout matches 19.5's files).
pub const FILEVERSION: &str = "19.5.569";
/// Page size of `rawpagedata` (Houdini's `GA_PAGE_SIZE`).
pub const PAGESIZE: usize = 1024;
/// Magic prefix of the binary encoding.
pub const MAGIC: &[u8; 5] = b"\x7fNSJb";

// Binary JSON token ids (Houdini's UT_JID_*).
const JID_NULL: u8 = 0x00;
const JID_MAP_BEGIN: u8 = 0x7b;
const JID_MAP_END: u8 = 0x7d;
const JID_ARRAY_BEGIN: u8 = 0x5b;
const JID_ARRAY_END: u8 = 0x5d;
const JID_BOOL: u8 = 0x10;
const JID_INT8: u8 = 0x11;
const JID_INT16: u8 = 0x12;
const JID_INT32: u8 = 0x13;
const JID_INT64: u8 = 0x14;
const JID_REAL16: u8 = 0x18;
const JID_REAL32: u8 = 0x19;
const JID_REAL64: u8 = 0x1a;
const JID_UINT8: u8 = 0x21;
const JID_UINT16: u8 = 0x22;
const JID_STRING: u8 = 0x27;
const JID_FALSE: u8 = 0x30;
const JID_TRUE: u8 = 0x31;
const JID_TOKENDEF: u8 = 0x2b;
const JID_TOKENREF: u8 = 0x26;
const JID_TOKENUNDEF: u8 = 0x2d;
const JID_UNIFORM_ARRAY: u8 = 0x40;
const JID_KEY_SEPARATOR: u8 = 0x3a;
const JID_VALUE_SEPARATOR: u8 = 0x2c;

// ---------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------

/// A streaming JSON token sink; [`emit`] drives it, [`BinarySink`] and [`AsciiSink`] encode.
pub trait Sink {
    fn begin_array(&mut self) -> io::Result<()>;
    fn end_array(&mut self) -> io::Result<()>;
    fn begin_map(&mut self) -> io::Result<()>;
    fn end_map(&mut self) -> io::Result<()>;
    /// A map key (the value follows).
    fn key(&mut self, k: &str) -> io::Result<()>;
    fn string(&mut self, s: &str) -> io::Result<()>;
    fn int(&mut self, v: i64) -> io::Result<()>;
    fn boolean(&mut self, b: bool) -> io::Result<()>;
    fn real(&mut self, v: f64) -> io::Result<()>;
    /// A short array of fpreal32 (uniform in binary).
    fn f32_array(&mut self, v: &[f32]) -> io::Result<()>;
    /// A short array of int32 (uniform in binary).
    fn i32_array(&mut self, v: &[i32]) -> io::Result<()>;
    /// A short array of fpreal64 (uniform in binary, as Houdini writes attribute defaults).
    fn f64_array(&mut self, v: &[f64]) -> io::Result<()>;
    /// The data keys of an fpreal32 attribute's `values` list: the tuple `k` is
    /// `(cols[0][k], cols[1][k], ..)`.
    fn f32_values(&mut self, cols: &[&[f32]]) -> io::Result<()>;
    /// The data keys of an int32 attribute's `values` list.
    fn u32_values(&mut self, col: &[u32]) -> io::Result<()>;
}

/// Binary JSON encoder with Houdini's string tokens.
pub struct BinarySink<W: Write> {
    w: W,
    tokens: HashMap<String, u64>,
    buf: Vec<u8>,
}

impl<W: Write> BinarySink<W> {
    pub fn new(mut w: W) -> io::Result<Self> {
        w.write_all(MAGIC)?;
        Ok(BinarySink {
            w,
            tokens: HashMap::new(),
            buf: Vec::with_capacity(1 << 16),
        })
    }
    pub fn into_inner(self) -> W {
        self.w
    }
    fn length(&mut self, n: u64) -> io::Result<()> {
        if n < 0xf1 {
            self.w.write_all(&[n as u8])
        } else if n <= u16::MAX as u64 {
            self.w.write_all(&[0xf2])?;
            self.w.write_all(&(n as u16).to_le_bytes())
        } else if n <= u32::MAX as u64 {
            self.w.write_all(&[0xf4])?;
            self.w.write_all(&(n as u32).to_le_bytes())
        } else {
            self.w.write_all(&[0xf8])?;
            self.w.write_all(&n.to_le_bytes())
        }
    }
    fn token(&mut self, s: &str) -> io::Result<()> {
        let id = match self.tokens.get(s) {
            Some(&id) => id,
            None => {
                let id = self.tokens.len() as u64;
                self.tokens.insert(s.to_owned(), id);
                self.w.write_all(&[JID_TOKENDEF])?;
                self.length(id)?;
                self.length(s.len() as u64)?;
                self.w.write_all(s.as_bytes())?;
                id
            }
        };
        self.w.write_all(&[JID_TOKENREF])?;
        self.length(id)
    }
    fn uniform_header(&mut self, jid: u8, n: usize) -> io::Result<()> {
        self.w.write_all(&[JID_UNIFORM_ARRAY, jid])?;
        self.length(n as u64)
    }
}

/// Tuples per chunk when interleaving columns into bytes.
const CHUNK: usize = 16 * 1024;

impl<W: Write> Sink for BinarySink<W> {
    fn begin_array(&mut self) -> io::Result<()> {
        self.w.write_all(&[JID_ARRAY_BEGIN])
    }
    fn end_array(&mut self) -> io::Result<()> {
        self.w.write_all(&[JID_ARRAY_END])
    }
    fn begin_map(&mut self) -> io::Result<()> {
        self.w.write_all(&[JID_MAP_BEGIN])
    }
    fn end_map(&mut self) -> io::Result<()> {
        self.w.write_all(&[JID_MAP_END])
    }
    fn key(&mut self, k: &str) -> io::Result<()> {
        self.token(k)
    }
    fn string(&mut self, s: &str) -> io::Result<()> {
        if s.len() <= 64 && !s.contains('\n') {
            self.token(s)
        } else {
            self.w.write_all(&[JID_STRING])?;
            self.length(s.len() as u64)?;
            self.w.write_all(s.as_bytes())
        }
    }
    fn int(&mut self, v: i64) -> io::Result<()> {
        if let Ok(x) = i8::try_from(v) {
            self.w.write_all(&[JID_INT8, x as u8])
        } else if let Ok(x) = i16::try_from(v) {
            self.w.write_all(&[JID_INT16])?;
            self.w.write_all(&x.to_le_bytes())
        } else if let Ok(x) = i32::try_from(v) {
            self.w.write_all(&[JID_INT32])?;
            self.w.write_all(&x.to_le_bytes())
        } else {
            self.w.write_all(&[JID_INT64])?;
            self.w.write_all(&v.to_le_bytes())
        }
    }
    fn boolean(&mut self, b: bool) -> io::Result<()> {
        self.w.write_all(&[if b { JID_TRUE } else { JID_FALSE }])
    }
    fn real(&mut self, v: f64) -> io::Result<()> {
        self.w.write_all(&[JID_REAL64])?;
        self.w.write_all(&v.to_le_bytes())
    }
    fn f32_array(&mut self, v: &[f32]) -> io::Result<()> {
        self.uniform_header(JID_REAL32, v.len())?;
        self.buf.clear();
        put_f32s(&mut self.buf, v);
        self.w.write_all(&self.buf)
    }
    fn i32_array(&mut self, v: &[i32]) -> io::Result<()> {
        self.uniform_header(JID_INT32, v.len())?;
        for x in v {
            self.w.write_all(&x.to_le_bytes())?;
        }
        Ok(())
    }
    fn f64_array(&mut self, v: &[f64]) -> io::Result<()> {
        self.uniform_header(JID_REAL64, v.len())?;
        for x in v {
            self.w.write_all(&x.to_le_bytes())?;
        }
        Ok(())
    }
    fn f32_values(&mut self, cols: &[&[f32]]) -> io::Result<()> {
        let size = cols.len();
        let n = cols.first().map_or(0, |c| c.len());
        self.key("pagesize")?;
        self.int(PAGESIZE as i64)?;
        self.key("rawpagedata")?;
        self.uniform_header(JID_REAL32, n * size)?;
        // Packing [size], no constant pages: the pages of interleaved tuples are contiguous, so
        // the payload is simply the interleaved tuples.
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            self.buf.clear();
            match cols {
                [a] => put_f32s(&mut self.buf, &a[start..end]),
                [a, b, c] => put_f32x3(
                    &mut self.buf,
                    &a[start..end],
                    &b[start..end],
                    &c[start..end],
                ),
                _ => {
                    self.buf.reserve((end - start) * size * 4);
                    for k in start..end {
                        for c in cols {
                            self.buf.extend_from_slice(&c[k].to_le_bytes());
                        }
                    }
                }
            }
            self.w.write_all(&self.buf)?;
            start = end;
        }
        Ok(())
    }
    fn u32_values(&mut self, col: &[u32]) -> io::Result<()> {
        self.key("pagesize")?;
        self.int(PAGESIZE as i64)?;
        self.key("rawpagedata")?;
        self.uniform_header(JID_INT32, col.len())?;
        for chunk in col.chunks(CHUNK) {
            self.buf.clear();
            self.buf.resize(chunk.len() * 4, 0);
            // int32 storage, as Houdini's id; ids above i32::MAX keep their bits.
            for (d, x) in self.buf.chunks_exact_mut(4).zip(chunk) {
                d.copy_from_slice(&x.to_le_bytes());
            }
            self.w.write_all(&self.buf)?;
        }
        Ok(())
    }
}

#[derive(Clone, Copy)]
struct Level {
    map: bool,
    count: usize,
    /// Array element just written was a string at an even index (a key of a key/value list).
    after_key: bool,
}

/// ASCII JSON encoder in Houdini's layout (tabs, key/value pairs of lists on one line, numeric
/// arrays inline, floats as shortest round-trip text via `ryu`).
pub struct AsciiSink<W: Write> {
    w: W,
    stack: Vec<Level>,
    line: Vec<u8>,
}

impl<W: Write> AsciiSink<W> {
    pub fn new(w: W) -> Self {
        AsciiSink {
            w,
            stack: Vec::new(),
            line: Vec::with_capacity(1 << 16),
        }
    }
    pub fn into_inner(self) -> W {
        self.w
    }
    /// Open an array (`[`) or a map (`{`) at the current position.
    fn open(&mut self, bracket: &[u8], map: bool) -> io::Result<()> {
        self.pre(false)?;
        self.w.write_all(bracket)?;
        self.stack.push(Level {
            map,
            count: 0,
            after_key: false,
        });
        Ok(())
    }
    /// Close the innermost array or map, on its own line when it had entries.
    fn close(&mut self, bracket: &[u8]) -> io::Result<()> {
        if self.stack.pop().is_some_and(|l| l.count > 0) {
            self.indent()?;
        }
        self.w.write_all(bracket)
    }
    fn indent(&mut self) -> io::Result<()> {
        self.w.write_all(b"\n")?;
        for _ in 0..self.stack.len() {
            self.w.write_all(b"\t")?;
        }
        Ok(())
    }
    /// Separator and line break before a value; `is_string` marks a possible key.
    fn pre(&mut self, is_string: bool) -> io::Result<()> {
        let Some(top) = self.stack.last().copied() else {
            return Ok(());
        };
        if top.map {
            // the key wrote the separator; the value follows the colon
            if let Some(t) = self.stack.last_mut() {
                t.after_key = false;
            }
            return Ok(());
        }
        if top.count > 0 {
            self.w.write_all(b",")?;
        }
        if !top.after_key {
            self.indent()?;
        }
        let t = self.stack.last_mut().expect("non-empty");
        t.after_key = is_string && t.count % 2 == 0 && !top.after_key;
        t.count += 1;
        Ok(())
    }
    fn quoted(&mut self, s: &str) -> io::Result<()> {
        let mut out = Vec::with_capacity(s.len() + 2);
        out.push(b'"');
        for ch in s.chars() {
            match ch {
                '"' => out.extend_from_slice(b"\\\""),
                '\\' => out.extend_from_slice(b"\\\\"),
                '\n' => out.extend_from_slice(b"\\n"),
                '\t' => out.extend_from_slice(b"\\t"),
                '\r' => out.extend_from_slice(b"\\r"),
                c if (c as u32) < 0x20 => {
                    out.extend_from_slice(format!("\\u{:04x}", c as u32).as_bytes())
                }
                c => {
                    let mut b = [0u8; 4];
                    out.extend_from_slice(c.encode_utf8(&mut b).as_bytes());
                }
            }
        }
        out.push(b'"');
        self.w.write_all(&out)
    }
    fn flush_line(&mut self) -> io::Result<()> {
        self.w.write_all(&self.line)?;
        self.line.clear();
        Ok(())
    }
}

#[inline]
fn push_f32(line: &mut Vec<u8>, buf: &mut ryu::Buffer, v: f32) {
    if v == 0.0 && v.is_sign_positive() {
        line.push(b'0');
    } else if v.is_finite() {
        let s = buf.format_finite(v);
        line.extend_from_slice(s.strip_suffix(".0").unwrap_or(s).as_bytes());
    } else {
        // unreachable through cache::write (check_finite); keep the file valid JSON regardless
        line.push(b'0');
    }
}

impl<W: Write> Sink for AsciiSink<W> {
    fn begin_array(&mut self) -> io::Result<()> {
        self.open(b"[", false)
    }
    fn end_array(&mut self) -> io::Result<()> {
        self.close(b"]")
    }
    fn begin_map(&mut self) -> io::Result<()> {
        self.open(b"{", true)
    }
    fn end_map(&mut self) -> io::Result<()> {
        self.close(b"}")
    }
    fn key(&mut self, k: &str) -> io::Result<()> {
        let top = self.stack.last().copied();
        match top {
            Some(t) if t.map => {
                if t.count > 0 {
                    self.w.write_all(b",")?;
                }
                self.indent()?;
                self.quoted(k)?;
                self.w.write_all(b":")?;
                let t = self.stack.last_mut().expect("non-empty");
                t.count += 1;
                t.after_key = true;
                Ok(())
            }
            _ => self.string(k),
        }
    }
    fn string(&mut self, s: &str) -> io::Result<()> {
        self.pre(true)?;
        self.quoted(s)
    }
    fn int(&mut self, v: i64) -> io::Result<()> {
        self.pre(false)?;
        write!(self.w, "{v}")
    }
    fn boolean(&mut self, b: bool) -> io::Result<()> {
        self.pre(false)?;
        self.w.write_all(if b { b"true" } else { b"false" })
    }
    fn real(&mut self, v: f64) -> io::Result<()> {
        self.pre(false)?;
        if v.is_finite() {
            let mut b = ryu::Buffer::new();
            let s = b.format_finite(v);
            self.w
                .write_all(s.strip_suffix(".0").unwrap_or(s).as_bytes())
        } else {
            self.w.write_all(b"0")
        }
    }
    fn f32_array(&mut self, v: &[f32]) -> io::Result<()> {
        self.pre(false)?;
        let mut b = ryu::Buffer::new();
        self.line.push(b'[');
        for (k, &x) in v.iter().enumerate() {
            if k > 0 {
                self.line.push(b',');
            }
            push_f32(&mut self.line, &mut b, x);
        }
        self.line.push(b']');
        self.flush_line()
    }
    fn i32_array(&mut self, v: &[i32]) -> io::Result<()> {
        self.pre(false)?;
        self.line.push(b'[');
        for (k, &x) in v.iter().enumerate() {
            if k > 0 {
                self.line.push(b',');
            }
            self.line.extend_from_slice(x.to_string().as_bytes());
        }
        self.line.push(b']');
        self.flush_line()
    }
    fn f64_array(&mut self, v: &[f64]) -> io::Result<()> {
        self.pre(false)?;
        let mut b = ryu::Buffer::new();
        self.line.push(b'[');
        for (k, &x) in v.iter().enumerate() {
            if k > 0 {
                self.line.push(b',');
            }
            if x.is_finite() {
                let t = b.format_finite(x);
                self.line
                    .extend_from_slice(t.strip_suffix(".0").unwrap_or(t).as_bytes());
            } else {
                self.line.push(b'0');
            }
        }
        self.line.push(b']');
        self.flush_line()
    }
    fn f32_values(&mut self, cols: &[&[f32]]) -> io::Result<()> {
        let size = cols.len();
        let n = cols.first().map_or(0, |c| c.len());
        self.string(if size == 1 { "arrays" } else { "tuples" })?;
        self.pre(false)?;
        self.w.write_all(if size == 1 { b"[[" } else { b"[" })?;
        let w = &mut self.w;
        super::par_text(
            n,
            |s, e, line| {
                let mut b = ryu::Buffer::new();
                for k in s..e {
                    if k > 0 {
                        line.push(b',');
                    }
                    if size > 1 {
                        line.push(b'[');
                        for (c, col) in cols.iter().enumerate() {
                            if c > 0 {
                                line.push(b',');
                            }
                            push_f32(line, &mut b, col[k]);
                        }
                        line.push(b']');
                    } else {
                        push_f32(line, &mut b, cols[0][k]);
                    }
                }
            },
            &mut |x| w.write_all(x),
        )?;
        self.w.write_all(if size == 1 { b"]]" } else { b"]" })
    }
    fn u32_values(&mut self, col: &[u32]) -> io::Result<()> {
        self.string("arrays")?;
        self.pre(false)?;
        self.w.write_all(b"[[")?;
        let w = &mut self.w;
        super::par_text(
            col.len(),
            |s, e, line| {
                for (k, &x) in col.iter().enumerate().take(e).skip(s) {
                    if k > 0 {
                        line.push(b',');
                    }
                    // int32 storage: ids above i32::MAX are written as their int32 bit pattern
                    let _ = write!(line, "{}", x as i32);
                }
            },
            &mut |x| w.write_all(x),
        )?;
        self.w.write_all(b"]]")
    }
}

/// One point attribute to write.
enum Data<'a> {
    F32(Vec<&'a [f32]>),
    U32(&'a [u32]),
}

struct Attr<'a> {
    name: &'static str,
    /// Houdini type-info (`options.type`): "point", "vector", "color" or none.
    typeinfo: Option<&'static str>,
    default: f64,
    data: Data<'a>,
}

/// Write the whole document for `flakes` to `s`.
pub fn emit<S: Sink>(s: &mut S, flakes: &Flakes, meta: &CacheMeta) -> io::Result<()> {
    let n = flakes.len();
    let cd: Option<[Vec<f32>; 3]> = meta.with_cd.then(|| {
        let mut r = Vec::with_capacity(n);
        let mut g = Vec::with_capacity(n);
        let mut b = Vec::with_capacity(n);
        for &t in &flakes.temperature {
            let c = ember_color(t);
            r.push(c[0]);
            g.push(c[1]);
            b.push(c[2]);
        }
        [r, g, b]
    });
    let mut attrs = vec![
        Attr {
            name: "P",
            typeinfo: Some("point"),
            default: 0.0,
            data: Data::F32(vec![&flakes.px, &flakes.py, &flakes.pz]),
        },
        Attr {
            name: "v",
            typeinfo: Some("vector"),
            default: 0.0,
            data: Data::F32(vec![&flakes.vx, &flakes.vy, &flakes.vz]),
        },
        Attr {
            name: "id",
            typeinfo: None,
            default: 0.0,
            data: Data::U32(&flakes.id),
        },
        Attr {
            name: "age",
            typeinfo: None,
            default: 0.0,
            data: Data::F32(vec![&flakes.age]),
        },
        Attr {
            name: "life",
            typeinfo: None,
            default: 0.0,
            data: Data::F32(vec![&flakes.life]),
        },
        Attr {
            name: "pscale",
            typeinfo: None,
            default: 1.0,
            data: Data::F32(vec![&flakes.pscale]),
        },
        Attr {
            name: "temperature",
            typeinfo: None,
            default: 0.0,
            data: Data::F32(vec![&flakes.temperature]),
        },
    ];
    if let Some([r, g, b]) = &cd {
        attrs.push(Attr {
            name: "Cd",
            typeinfo: Some("color"),
            default: 1.0,
            data: Data::F32(vec![r, g, b]),
        });
    }

    s.begin_array()?;
    s.string("fileversion")?;
    s.string(FILEVERSION)?;
    s.string("hasindex")?;
    s.boolean(false)?;
    s.string("pointcount")?;
    s.int(n as i64)?;
    s.string("vertexcount")?;
    s.int(0)?;
    s.string("primitivecount")?;
    s.int(0)?;

    s.string("info")?;
    s.begin_map()?;
    s.key("software")?;
    s.string(concat!("fireflakes ", env!("CARGO_PKG_VERSION")))?;
    s.key("artist")?;
    s.string("fireflakes")?;
    s.key("time")?;
    s.real((meta.frame as f64 - 1.0) / meta.fps)?;
    if n > 0 {
        let b = bounds(flakes);
        s.key("bounds")?;
        s.f32_array(&b)?;
    }
    s.key("primcount_summary")?;
    s.string("")?;
    let names: Vec<&str> = attrs.iter().map(|a| a.name).collect();
    s.key("attribute_summary")?;
    s.string(&format!(
        "     {} point attributes:\t{}\n",
        attrs.len(),
        names.join(", ")
    ))?;
    s.end_map()?;

    s.string("topology")?;
    s.begin_array()?;
    s.string("pointref")?;
    s.begin_array()?;
    s.string("indices")?;
    s.i32_array(&[])?;
    s.end_array()?;
    s.end_array()?;

    s.string("attributes")?;
    s.begin_array()?;
    s.string("pointattributes")?;
    s.begin_array()?;
    for a in &attrs {
        let (size, storage) = match &a.data {
            Data::F32(c) => (c.len(), "fpreal32"),
            Data::U32(_) => (1, "int32"),
        };
        s.begin_array()?;
        // header
        s.begin_array()?;
        s.string("scope")?;
        s.string("public")?;
        s.string("type")?;
        s.string("numeric")?;
        s.string("name")?;
        s.string(a.name)?;
        s.string("options")?;
        s.begin_map()?;
        if let Some(t) = a.typeinfo {
            s.key("type")?;
            s.begin_map()?;
            s.key("type")?;
            s.string("string")?;
            s.key("value")?;
            s.string(t)?;
            s.end_map()?;
        }
        s.end_map()?;
        s.end_array()?;
        // body
        s.begin_array()?;
        s.string("size")?;
        s.int(size as i64)?;
        s.string("storage")?;
        s.string(storage)?;
        s.string("defaults")?;
        s.begin_array()?;
        s.string("size")?;
        s.int(1)?;
        match &a.data {
            Data::F32(_) => {
                s.string("storage")?;
                s.string("fpreal64")?;
                s.string("values")?;
                s.f64_array(&[a.default])?;
            }
            Data::U32(_) => {
                s.string("storage")?;
                s.string("int32")?;
                s.string("values")?;
                s.i32_array(&[a.default as i32])?;
            }
        }
        s.end_array()?;
        s.string("values")?;
        s.begin_array()?;
        s.string("size")?;
        s.int(size as i64)?;
        s.string("storage")?;
        s.string(storage)?;
        match &a.data {
            Data::F32(c) => s.f32_values(c)?,
            Data::U32(c) => s.u32_values(c)?,
        }
        s.end_array()?;
        s.end_array()?;
        s.end_array()?;
    }
    s.end_array()?;
    s.end_array()?;

    s.string("primitives")?;
    s.begin_array()?;
    s.end_array()?;
    s.end_array()
}

/// `[xmin, xmax, ymin, ymax, zmin, zmax]` over finite positions (Houdini's `info.bounds` order).
fn bounds(f: &Flakes) -> [f32; 6] {
    let mut b = [
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
    ];
    for (k, col) in [&f.px, &f.py, &f.pz].into_iter().enumerate() {
        for &v in col.iter() {
            if v.is_finite() {
                b[2 * k] = b[2 * k].min(v);
                b[2 * k + 1] = b[2 * k + 1].max(v);
            }
        }
    }
    if !b[0].is_finite() {
        return [0.0; 6];
    }
    b
}

/// Write a Houdini geometry file atomically.
pub fn write(
    path: &Path,
    flakes: &Flakes,
    meta: &CacheMeta,
    enc: Encoding,
    gz: bool,
) -> Result<()> {
    if enc == Encoding::Ascii {
        super::check_finite(path, flakes)?;
    }
    let io = |e: io::Error| Error::io(path, e);
    crate::atomic::write_with(path, |w| {
        if gz {
            let mut g = flate2::write::GzEncoder::new(w, flate2::Compression::fast());
            encode(&mut g, flakes, meta, enc).map_err(io)?;
            g.finish().map_err(io)?;
        } else {
            encode(w, flakes, meta, enc).map_err(io)?;
        }
        Ok(())
    })
}

/// Encode the document to any writer.
pub fn encode<W: Write>(w: W, flakes: &Flakes, meta: &CacheMeta, enc: Encoding) -> io::Result<()> {
    match enc {
        Encoding::Binary => {
            let mut s = BinarySink::new(w)?;
            emit(&mut s, flakes, meta)
        }
        Encoding::Ascii => {
            let mut s = AsciiSink::new(w);
            emit(&mut s, flakes, meta)?;
            s.w.write_all(b"\n")
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------------------------

/// Homogeneous numeric arrays (binary uniform arrays, ASCII arrays of numbers).
#[derive(Clone, Debug, PartialEq)]
pub enum Nums {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
    /// ASCII numbers: each parsed as f64 and directly as f32 (no double rounding for f32 data).
    Dec(Vec<f64>, Vec<f32>),
}

impl Nums {
    pub fn len(&self) -> usize {
        match self {
            Nums::F32(v) => v.len(),
            Nums::F64(v) => v.len(),
            Nums::I64(v) => v.len(),
            Nums::Bool(v) => v.len(),
            Nums::Dec(v, _) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A decoded JSON value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Null,
    Bool(bool),
    Int(i64),
    /// A real number; for ASCII also its direct f32 parse.
    Real(f64, f32),
    Str(String),
    Array(Vec<Value>),
    Map(Vec<(String, Value)>),
    Nums(Nums),
}

/// Maximum container nesting the readers accept (Houdini files nest about 8 deep).
const MAX_DEPTH: usize = 128;

struct Bin<'a> {
    d: &'a [u8],
    i: usize,
    tokens: HashMap<u64, String>,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Bin<'a> {
    fn byte(&mut self) -> R<u8> {
        let b = *self
            .d
            .get(self.i)
            .ok_or_else(|| format!("unexpected end of file at byte {}", self.i))?;
        self.i += 1;
        Ok(b)
    }
    fn take(&mut self, n: u64) -> R<&'a [u8]> {
        let rem = (self.d.len() - self.i) as u64;
        if n > rem {
            return Err(format!(
                "unexpected end of file at byte {} (wanted {n} bytes, {rem} left)",
                self.i
            ));
        }
        let s = &self.d[self.i..self.i + n as usize];
        self.i += n as usize;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self) -> R<[u8; N]> {
        Ok(self.take(N as u64)?.try_into().expect("length checked"))
    }
    fn length(&mut self) -> R<u64> {
        let b = self.byte()?;
        Ok(match b {
            0..=0xf0 => b as u64,
            0xf2 => u16::from_le_bytes(self.arr()?) as u64,
            0xf4 => u32::from_le_bytes(self.arr()?) as u64,
            0xf8 => u64::from_le_bytes(self.arr()?),
            _ => {
                return Err(format!(
                    "bad length marker 0x{b:02x} at byte {}",
                    self.i - 1
                ))
            }
        })
    }
    fn string(&mut self) -> R<String> {
        let n = self.length()?;
        let at = self.i;
        let s = self.take(n)?;
        String::from_utf8(s.to_vec()).map_err(|_| format!("string at byte {at} is not UTF-8"))
    }
    /// Skip token definitions/undefinitions and separators; return the next real token id.
    fn next_token(&mut self) -> R<u8> {
        loop {
            let t = self.byte()?;
            match t {
                JID_TOKENDEF => {
                    let id = self.length()?;
                    let s = self.string()?;
                    self.tokens.insert(id, s);
                }
                JID_TOKENUNDEF => {
                    let id = self.length()?;
                    self.tokens.remove(&id);
                }
                JID_KEY_SEPARATOR | JID_VALUE_SEPARATOR => {}
                _ => return Ok(t),
            }
        }
    }
    fn value(&mut self, depth: usize) -> R<Value> {
        let t = self.next_token()?;
        self.value_of(t, depth)
    }
    fn scalar(&mut self, t: u8) -> R<Option<Value>> {
        Ok(Some(match t {
            JID_INT8 => Value::Int(self.byte()? as i8 as i64),
            JID_INT16 => Value::Int(i16::from_le_bytes(self.arr()?) as i64),
            JID_INT32 => Value::Int(i32::from_le_bytes(self.arr()?) as i64),
            JID_INT64 => Value::Int(i64::from_le_bytes(self.arr()?)),
            JID_UINT8 => Value::Int(self.byte()? as i64),
            JID_UINT16 => Value::Int(u16::from_le_bytes(self.arr()?) as i64),
            JID_REAL16 => {
                let v = f16_to_f32(u16::from_le_bytes(self.arr()?));
                Value::Real(v as f64, v)
            }
            JID_REAL32 => {
                let v = f32::from_le_bytes(self.arr()?);
                Value::Real(v as f64, v)
            }
            JID_REAL64 => {
                let v = f64::from_le_bytes(self.arr()?);
                Value::Real(v, v as f32)
            }
            _ => return Ok(None),
        }))
    }
    fn value_of(&mut self, t: u8, depth: usize) -> R<Value> {
        if depth > MAX_DEPTH {
            return Err(format!("containers nested deeper than {MAX_DEPTH}"));
        }
        if let Some(v) = self.scalar(t)? {
            return Ok(v);
        }
        Ok(match t {
            JID_NULL => Value::Null,
            JID_BOOL => Value::Bool(self.byte()? != 0),
            JID_FALSE => Value::Bool(false),
            JID_TRUE => Value::Bool(true),
            JID_TOKENREF => {
                let id = self.length()?;
                match self.tokens.get(&id) {
                    Some(s) => Value::Str(s.clone()),
                    None => {
                        return Err(format!(
                            "reference to undefined string token {id} at byte {}",
                            self.i
                        ))
                    }
                }
            }
            JID_STRING => Value::Str(self.string()?),
            JID_ARRAY_BEGIN => {
                let mut out = Vec::new();
                loop {
                    let t = self.next_token()?;
                    if t == JID_ARRAY_END {
                        break;
                    }
                    out.push(self.value_of(t, depth + 1)?);
                }
                Value::Array(out)
            }
            JID_MAP_BEGIN => {
                let mut out = Vec::new();
                loop {
                    let t = self.next_token()?;
                    if t == JID_MAP_END {
                        break;
                    }
                    let k = match self.value_of(t, depth + 1)? {
                        Value::Str(s) => s,
                        _ => return Err(format!("map key is not a string at byte {}", self.i)),
                    };
                    let v = self.value(depth + 1)?;
                    out.push((k, v));
                }
                Value::Map(out)
            }
            JID_UNIFORM_ARRAY => {
                let et = self.byte()?;
                let n = self.length()?;
                let width: u64 = match et {
                    JID_INT8 | JID_UINT8 => 1,
                    JID_INT16 | JID_UINT16 | JID_REAL16 => 2,
                    JID_INT32 | JID_REAL32 => 4,
                    JID_INT64 | JID_REAL64 => 8,
                    JID_BOOL => {
                        let words = n.div_ceil(32);
                        let b = self.take(words.saturating_mul(4))?;
                        let v = (0..n as usize)
                            .map(|k| {
                                let w = u32::from_le_bytes(
                                    b[4 * (k / 32)..4 * (k / 32) + 4].try_into().expect("4"),
                                );
                                (w >> (k % 32)) & 1 == 1
                            })
                            .collect();
                        return Ok(Value::Nums(Nums::Bool(v)));
                    }
                    _ => {
                        return Err(format!(
                            "uniform array of unsupported type 0x{et:02x} at byte {}",
                            self.i
                        ))
                    }
                };
                let b = self.take(n.saturating_mul(width))?;
                Value::Nums(match et {
                    JID_REAL32 => Nums::F32(
                        b.chunks_exact(4)
                            .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
                            .collect(),
                    ),
                    JID_REAL16 => Nums::F32(
                        b.chunks_exact(2)
                            .map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]])))
                            .collect(),
                    ),
                    JID_REAL64 => Nums::F64(
                        b.chunks_exact(8)
                            .map(|c| f64::from_le_bytes(c.try_into().expect("8")))
                            .collect(),
                    ),
                    JID_INT8 => Nums::I64(b.iter().map(|&x| x as i8 as i64).collect()),
                    JID_UINT8 => Nums::I64(b.iter().map(|&x| x as i64).collect()),
                    JID_INT16 => Nums::I64(
                        b.chunks_exact(2)
                            .map(|c| i16::from_le_bytes([c[0], c[1]]) as i64)
                            .collect(),
                    ),
                    JID_UINT16 => Nums::I64(
                        b.chunks_exact(2)
                            .map(|c| u16::from_le_bytes([c[0], c[1]]) as i64)
                            .collect(),
                    ),
                    JID_INT32 => Nums::I64(
                        b.chunks_exact(4)
                            .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as i64)
                            .collect(),
                    ),
                    _ => Nums::I64(
                        b.chunks_exact(8)
                            .map(|c| i64::from_le_bytes(c.try_into().expect("8")))
                            .collect(),
                    ),
                })
            }
            JID_ARRAY_END | JID_MAP_END => {
                return Err(format!("unexpected container end at byte {}", self.i - 1))
            }
            _ => return Err(format!("unknown token 0x{t:02x} at byte {}", self.i - 1)),
        })
    }
}

/// IEEE half to single.
fn f16_to_f32(h: u16) -> f32 {
    let s = ((h >> 15) as u32) << 31;
    let e = ((h >> 10) & 0x1f) as i32;
    let m = (h & 0x3ff) as u32;
    let bits = if e == 0 {
        if m == 0 {
            s
        } else {
            // subnormal
            let v = m as f32 / 1024.0 * 2f32.powi(-14);
            return if s != 0 { -v } else { v };
        }
    } else if e == 31 {
        s | 0x7f80_0000 | (m << 13)
    } else {
        s | (((e - 15 + 127) as u32) << 23) | (m << 13)
    };
    f32::from_bits(bits)
}

/// Decode binary JSON (after gunzip). Trailing bytes after the top value are an error.
pub fn decode_binary(d: &[u8]) -> R<Value> {
    if !d.starts_with(MAGIC) {
        return Err("no binary JSON magic (\\x7fNSJb)".into());
    }
    let mut b = Bin {
        d,
        i: MAGIC.len(),
        tokens: HashMap::new(),
    };
    let v = b.value(0)?;
    Ok(v)
}

struct Asc<'a> {
    d: &'a [u8],
    i: usize,
}

impl<'a> Asc<'a> {
    fn ws(&mut self) {
        while self.i < self.d.len() && matches!(self.d[self.i], b' ' | b'\t' | b'\n' | b'\r') {
            self.i += 1;
        }
    }
    fn peek(&mut self) -> R<u8> {
        self.ws();
        self.d
            .get(self.i)
            .copied()
            .ok_or_else(|| format!("unexpected end of file at byte {}", self.i))
    }
    fn expect(&mut self, c: u8) -> R<()> {
        let p = self.peek()?;
        if p != c {
            return Err(format!(
                "expected '{}' at byte {}, found '{}'",
                c as char, self.i, p as char
            ));
        }
        self.i += 1;
        Ok(())
    }
    fn number_text(&mut self) -> R<&'a str> {
        let s = self.i;
        while self.i < self.d.len()
            && matches!(
                self.d[self.i],
                b'-' | b'+' | b'.' | b'e' | b'E' | b'0'..=b'9'
            )
        {
            self.i += 1;
        }
        std::str::from_utf8(&self.d[s..self.i]).map_err(|_| format!("bad number at byte {s}"))
    }
    fn number(&mut self) -> R<Value> {
        let at = self.i;
        let t = self.number_text()?;
        if !t.contains(['.', 'e', 'E']) {
            if let Ok(v) = t.parse::<i64>() {
                return Ok(Value::Int(v));
            }
        }
        match (t.parse::<f64>(), t.parse::<f32>()) {
            (Ok(d), Ok(s)) => Ok(Value::Real(d, s)),
            _ => Err(format!("bad number {t:?} at byte {at}")),
        }
    }
    fn string(&mut self) -> R<String> {
        self.expect(b'"')?;
        let start = self.i;
        let mut out = String::new();
        let mut run = start;
        loop {
            let c = *self
                .d
                .get(self.i)
                .ok_or_else(|| format!("unterminated string starting at byte {start}"))?;
            match c {
                b'"' => {
                    out.push_str(
                        std::str::from_utf8(&self.d[run..self.i])
                            .map_err(|_| format!("string at byte {start} is not UTF-8"))?,
                    );
                    self.i += 1;
                    return Ok(out);
                }
                b'\\' => {
                    out.push_str(
                        std::str::from_utf8(&self.d[run..self.i])
                            .map_err(|_| format!("string at byte {start} is not UTF-8"))?,
                    );
                    let e = *self
                        .d
                        .get(self.i + 1)
                        .ok_or_else(|| format!("unterminated string starting at byte {start}"))?;
                    self.i += 2;
                    match e {
                        b'n' => out.push('\n'),
                        b't' => out.push('\t'),
                        b'r' => out.push('\r'),
                        b'b' => out.push('\u{8}'),
                        b'f' => out.push('\u{c}'),
                        b'/' => out.push('/'),
                        b'\\' => out.push('\\'),
                        b'"' => out.push('"'),
                        b'u' => {
                            let h = self
                                .d
                                .get(self.i..self.i + 4)
                                .and_then(|h| std::str::from_utf8(h).ok())
                                .and_then(|h| u32::from_str_radix(h, 16).ok())
                                .ok_or_else(|| format!("bad \\u escape at byte {}", self.i))?;
                            self.i += 4;
                            out.push(char::from_u32(h).unwrap_or('\u{fffd}'));
                        }
                        _ => return Err(format!("bad escape at byte {}", self.i - 1)),
                    }
                    run = self.i;
                }
                _ => self.i += 1,
            }
        }
    }
    fn word(&mut self, w: &[u8], v: Value) -> R<Value> {
        if self.d[self.i..].starts_with(w) {
            self.i += w.len();
            Ok(v)
        } else {
            Err(format!("unexpected character at byte {}", self.i))
        }
    }
    fn value(&mut self, depth: usize) -> R<Value> {
        if depth > MAX_DEPTH {
            return Err(format!("containers nested deeper than {MAX_DEPTH}"));
        }
        match self.peek()? {
            b'"' => Ok(Value::Str(self.string()?)),
            b'-' | b'0'..=b'9' => self.number(),
            b't' => self.word(b"true", Value::Bool(true)),
            b'f' => self.word(b"false", Value::Bool(false)),
            b'n' => self.word(b"null", Value::Null),
            b'{' => {
                self.i += 1;
                let mut out = Vec::new();
                if self.peek()? == b'}' {
                    self.i += 1;
                    return Ok(Value::Map(out));
                }
                loop {
                    let k = self.string()?;
                    self.expect(b':')?;
                    let v = self.value(depth + 1)?;
                    out.push((k, v));
                    match self.peek()? {
                        b',' => self.i += 1,
                        b'}' => {
                            self.i += 1;
                            return Ok(Value::Map(out));
                        }
                        c => {
                            return Err(format!(
                                "expected ',' or '}}' at byte {}, found '{}'",
                                self.i, c as char
                            ))
                        }
                    }
                }
            }
            b'[' => {
                self.i += 1;
                if self.peek()? == b']' {
                    self.i += 1;
                    return Ok(Value::Array(vec![]));
                }
                // numeric fast path: an array of numbers becomes `Nums::Dec`
                let mut d = Vec::new();
                let mut s = Vec::new();
                let mut vals: Vec<Value> = Vec::new();
                let mut numeric = true;
                loop {
                    let c = self.peek()?;
                    if numeric && matches!(c, b'-' | b'0'..=b'9') {
                        let at = self.i;
                        let t = self.number_text()?;
                        match (t.parse::<f64>(), t.parse::<f32>()) {
                            (Ok(x), Ok(y)) => {
                                d.push(x);
                                s.push(y);
                            }
                            _ => return Err(format!("bad number {t:?} at byte {at}")),
                        }
                    } else {
                        if numeric {
                            numeric = false;
                            vals = d
                                .iter()
                                .zip(&s)
                                .map(|(&x, &y)| {
                                    if x.fract() == 0.0 && x.abs() < 9.0e15 {
                                        Value::Int(x as i64)
                                    } else {
                                        Value::Real(x, y)
                                    }
                                })
                                .collect();
                        }
                        vals.push(self.value(depth + 1)?);
                    }
                    match self.peek()? {
                        b',' => self.i += 1,
                        b']' => {
                            self.i += 1;
                            return Ok(if numeric {
                                Value::Nums(Nums::Dec(d, s))
                            } else {
                                Value::Array(vals)
                            });
                        }
                        c => {
                            return Err(format!(
                                "expected ',' or ']' at byte {}, found '{}'",
                                self.i, c as char
                            ))
                        }
                    }
                }
            }
            c => Err(format!(
                "unexpected character '{}' at byte {}",
                c as char, self.i
            )),
        }
    }
}

/// Decode ASCII JSON.
pub fn decode_ascii(d: &[u8]) -> R<Value> {
    let mut a = Asc { d, i: 0 };
    let v = a.value(0)?;
    a.ws();
    if a.i != d.len() {
        return Err(format!("{} bytes after the document", d.len() - a.i));
    }
    Ok(v)
}

/// Decode a whole file's bytes (either encoding, already gunzipped).
pub fn decode(d: &[u8]) -> R<Value> {
    if d.starts_with(MAGIC) {
        decode_binary(d)
    } else {
        let start = d
            .iter()
            .position(|c| !c.is_ascii_whitespace())
            .unwrap_or(d.len());
        if d.get(start) != Some(&b'[') && d.get(start) != Some(&b'{') {
            return Err("neither binary JSON (\\x7fNSJb) nor ASCII JSON geometry".into());
        }
        decode_ascii(d)
    }
}

/// A key/value list (`["k", v, ...]`) or a map, as pairs.
fn kv<'v>(v: &'v Value, what: &str) -> R<Vec<(&'v str, &'v Value)>> {
    match v {
        Value::Array(a) => {
            if a.len() % 2 != 0 {
                return Err(format!("{what} is not a key/value list (odd length)"));
            }
            a.chunks(2)
                .map(|p| match &p[0] {
                    Value::Str(k) => Ok((k.as_str(), &p[1])),
                    _ => Err(format!("{what}: a key is not a string")),
                })
                .collect()
        }
        Value::Map(m) => Ok(m.iter().map(|(k, v)| (k.as_str(), v)).collect()),
        Value::Nums(n) if n.is_empty() => Ok(vec![]),
        _ => Err(format!("{what} is not a key/value list")),
    }
}

fn get<'v>(pairs: &[(&str, &'v Value)], k: &str) -> Option<&'v Value> {
    pairs.iter().find(|p| p.0 == k).map(|p| p.1)
}

fn as_int(v: &Value) -> Option<i64> {
    match v {
        Value::Int(i) => Some(*i),
        Value::Real(d, _) if d.fract() == 0.0 => Some(*d as i64),
        _ => None,
    }
}

/// Element types an attribute decodes to.
trait Elem: Copy + Default + 'static {
    fn from_nums(n: &Nums, i: usize) -> Self;
    fn from_value(v: &Value) -> Option<Self>;
}

impl Elem for f32 {
    #[inline]
    fn from_nums(n: &Nums, i: usize) -> f32 {
        match n {
            Nums::F32(v) => v[i],
            Nums::F64(v) => v[i] as f32,
            Nums::I64(v) => v[i] as f32,
            Nums::Bool(v) => v[i] as u8 as f32,
            Nums::Dec(_, s) => s[i],
        }
    }
    fn from_value(v: &Value) -> Option<f32> {
        match v {
            Value::Int(i) => Some(*i as f32),
            Value::Real(_, s) => Some(*s),
            Value::Bool(b) => Some(*b as u8 as f32),
            _ => None,
        }
    }
}

impl Elem for i64 {
    #[inline]
    fn from_nums(n: &Nums, i: usize) -> i64 {
        match n {
            Nums::F32(v) => v[i] as i64,
            Nums::F64(v) => v[i] as i64,
            Nums::I64(v) => v[i],
            Nums::Bool(v) => v[i] as i64,
            Nums::Dec(d, _) => d[i] as i64,
        }
    }
    fn from_value(v: &Value) -> Option<i64> {
        match v {
            Value::Int(i) => Some(*i),
            Value::Real(d, _) => Some(*d as i64),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }
}

/// Flatten nested arrays of numbers in order.
fn flatten<T: Elem>(v: &Value, out: &mut Vec<T>, what: &str) -> R<()> {
    match v {
        Value::Nums(n) => {
            if let (Some(o), Nums::F32(src)) = (
                (out as &mut dyn std::any::Any).downcast_mut::<Vec<f32>>(),
                n,
            ) {
                o.extend_from_slice(src);
            } else {
                out.reserve(n.len());
                for i in 0..n.len() {
                    out.push(T::from_nums(n, i));
                }
            }
            Ok(())
        }
        Value::Array(a) => {
            for x in a {
                flatten(x, out, what)?;
            }
            Ok(())
        }
        other => match T::from_value(other) {
            Some(x) => {
                out.push(x);
                Ok(())
            }
            None => Err(format!("{what}: a value is not a number")),
        },
    }
}

fn bools(v: &Value) -> Vec<bool> {
    match v {
        Value::Nums(n) => (0..n.len()).map(|i| i64::from_nums(n, i) != 0).collect(),
        Value::Array(a) => a
            .iter()
            .map(|x| matches!(x, Value::Bool(true)) || as_int(x).is_some_and(|i| i != 0))
            .collect(),
        _ => vec![],
    }
}

/// Decode one attribute's `values` list into `count * size` interleaved components.
fn attr_values<T: Elem + 'static>(
    values: &Value,
    count: usize,
    size: usize,
    name: &str,
) -> R<Vec<T>> {
    let v = kv(values, &format!("attribute {name} values"))?;
    let want = count
        .checked_mul(size)
        .ok_or_else(|| format!("attribute {name}: size overflow"))?;
    if let Some(t) = get(&v, "tuples") {
        let mut out = Vec::with_capacity(want.min(1 << 28));
        flatten(t, &mut out, name)?;
        if out.len() != want {
            return Err(format!(
                "attribute {name}: tuples hold {} values, expected {count} x {size}",
                out.len()
            ));
        }
        return Ok(out);
    }
    if let Some(a) = get(&v, "arrays") {
        let comps: Vec<&Value> = match a {
            Value::Array(x) => x.iter().collect(),
            Value::Nums(n) if n.is_empty() => vec![],
            _ => return Err(format!("attribute {name}: arrays is not a list of arrays")),
        };
        if comps.len() != size && !(count == 0 && comps.is_empty()) {
            return Err(format!(
                "attribute {name}: {} component arrays for tuple size {size}",
                comps.len()
            ));
        }
        let mut cols = Vec::with_capacity(size);
        for c in comps {
            let mut col: Vec<T> = Vec::new();
            flatten(c, &mut col, name)?;
            if col.len() != count {
                return Err(format!(
                    "attribute {name}: a component array has {} values for {count} points",
                    col.len()
                ));
            }
            cols.push(col);
        }
        if size == 1 {
            return Ok(cols.pop().unwrap_or_default());
        }
        let mut out = Vec::with_capacity(want);
        for k in 0..count {
            for c in &cols {
                out.push(c[k]);
            }
        }
        return Ok(out);
    }
    if let Some(raw) = get(&v, "rawpagedata") {
        let mut data: Vec<T> = Vec::new();
        flatten(raw, &mut data, name)?;
        let pagesize = match get(&v, "pagesize") {
            Some(p) => as_int(p)
                .filter(|&p| p > 0)
                .ok_or_else(|| format!("attribute {name}: bad pagesize"))?
                as usize,
            None => PAGESIZE,
        };
        let packing: Vec<usize> = match get(&v, "packing") {
            Some(p) => {
                let mut x: Vec<i64> = Vec::new();
                flatten(p, &mut x, name)?;
                if x.iter().any(|&w| w <= 0) {
                    return Err(format!("attribute {name}: bad packing"));
                }
                x.into_iter().map(|w| w as usize).collect()
            }
            None => vec![size],
        };
        if packing.iter().sum::<usize>() != size {
            return Err(format!(
                "attribute {name}: packing {packing:?} does not add up to tuple size {size}"
            ));
        }
        let flags: Vec<Vec<bool>> = match get(&v, "constantpageflags") {
            Some(Value::Array(groups)) => groups.iter().map(bools).collect(),
            Some(other) => vec![bools(other)],
            None => vec![],
        };
        if packing.len() == 1 && flags.iter().all(|f| f.iter().all(|b| !b)) {
            if data.len() != want {
                return Err(format!(
                    "attribute {name}: rawpagedata has {} values, expected {count} x {size}",
                    data.len()
                ));
            }
            return Ok(data);
        }
        let mut out = vec![T::default(); want];
        let mut pos = 0usize;
        let pages = count.div_ceil(pagesize);
        for page in 0..pages {
            let n = pagesize.min(count - page * pagesize);
            let mut comp0 = 0;
            for (g, &width) in packing.iter().enumerate() {
                let constant = flags
                    .get(g)
                    .and_then(|f| f.get(page))
                    .copied()
                    .unwrap_or(false);
                let rows = if constant { 1 } else { n };
                if pos + rows * width > data.len() {
                    return Err(format!("attribute {name}: rawpagedata is too short"));
                }
                for r in 0..rows {
                    for c in 0..width {
                        let val = data[pos];
                        pos += 1;
                        if constant {
                            for rr in 0..n {
                                out[(page * pagesize + rr) * size + comp0 + c] = val;
                            }
                        } else {
                            out[(page * pagesize + r) * size + comp0 + c] = val;
                        }
                    }
                }
                comp0 += width;
            }
        }
        if pos != data.len() {
            return Err(format!(
                "attribute {name}: rawpagedata has {} values, the pages use {pos}",
                data.len()
            ));
        }
        return Ok(out);
    }
    Err(format!(
        "attribute {name}: values have none of tuples/arrays/rawpagedata"
    ))
}

fn component(flat: &[f32], size: usize, c: usize) -> Vec<f32> {
    flat.iter().skip(c).step_by(size).copied().collect()
}

/// Take the point attributes out of a decoded document.
pub fn flakes_from(doc: &Value) -> R<Flakes> {
    let top = kv(doc, "top level")?;
    let n = get(&top, "pointcount")
        .and_then(as_int)
        .filter(|&n| n >= 0)
        .ok_or("missing or bad pointcount")? as usize;
    let mut cols = Columns::default();
    let attrs = match get(&top, "attributes") {
        Some(a) => kv(a, "attributes")?,
        None => vec![],
    };
    let list: &[Value] = match get(&attrs, "pointattributes") {
        Some(Value::Array(l)) => l,
        Some(Value::Nums(x)) if x.is_empty() => &[],
        Some(_) => return Err("pointattributes is not a list".into()),
        None => &[],
    };
    let mut seen = std::collections::HashSet::new();
    for a in list {
        let pair = match a {
            Value::Array(p) if p.len() == 2 => p,
            _ => return Err("a point attribute is not a [header, body] pair".into()),
        };
        let header = kv(&pair[0], "attribute header")?;
        let name = match get(&header, "name") {
            Some(Value::Str(s)) => s.as_str(),
            _ => return Err("a point attribute has no name".into()),
        };
        if !seen.insert(name.to_owned()) {
            return Err(format!("attribute {name} appears twice"));
        }
        let ty = match get(&header, "type") {
            Some(Value::Str(s)) => s.as_str(),
            _ => "numeric",
        };
        let wanted = matches!(
            name,
            "P" | "v" | "id" | "age" | "life" | "pscale" | "temperature"
        );
        if ty != "numeric" || !wanted {
            continue; // strings, arrays, and attributes we do not carry
        }
        let body = kv(&pair[1], &format!("attribute {name} body"))?;
        let size = match get(&body, "size") {
            Some(s) => as_int(s)
                .filter(|&s| (1..=64).contains(&s))
                .ok_or_else(|| format!("attribute {name}: bad size"))?
                as usize,
            None => 1,
        };
        let values = get(&body, "values").ok_or_else(|| format!("attribute {name}: no values"))?;
        let need = |k: usize| -> R<()> {
            if size < k {
                Err(format!(
                    "attribute {name} has tuple size {size}, expected {k}"
                ))
            } else {
                Ok(())
            }
        };
        match name {
            "id" => {
                let flat: Vec<i64> = attr_values(values, n, size, name)?;
                let mut id = Vec::with_capacity(n);
                for k in 0..n {
                    let x = flat[k * size];
                    // int32 storage carries u32 ids above i32::MAX as negative bit patterns
                    let u = if (i32::MIN as i64..0).contains(&x) {
                        x as i32 as u32
                    } else {
                        u32::try_from(x)
                            .map_err(|_| format!("id {x} of point {k} is out of range"))?
                    };
                    id.push(u);
                }
                cols.id = Some(id);
            }
            _ => {
                let flat: Vec<f32> = attr_values(values, n, size, name)?;
                match name {
                    "P" => {
                        need(3)?;
                        cols.p = Some([0, 1, 2].map(|c| component(&flat, size, c)));
                    }
                    "v" => {
                        need(3)?;
                        cols.v = Some([0, 1, 2].map(|c| component(&flat, size, c)));
                    }
                    _ => {
                        let col = if size == 1 {
                            flat
                        } else {
                            component(&flat, size, 0)
                        };
                        match name {
                            "age" => cols.age = Some(col),
                            "life" => cols.life = Some(col),
                            "pscale" => cols.pscale = Some(col),
                            _ => cols.temperature = Some(col),
                        }
                    }
                }
            }
        }
    }
    if n > 0 && cols.p.is_none() {
        return Err("points but no P attribute".into());
    }
    cols.into_flakes(Path::new(""), n).map_err(|e| match e {
        Error::Invalid { msg, .. } => msg,
        e => e.to_string(),
    })
}

/// Read `.bgeo`, `.geo` (and gzipped) point attributes.
pub fn read(path: &Path) -> Result<Flakes> {
    let data = super::read_all(path, false)?;
    let doc = decode(&data).map_err(|m| Error::invalid(path, m))?;
    flakes_from(&doc).map_err(|m| Error::invalid(path, m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flakes::Flake;

    fn sample(n: u32) -> Flakes {
        let mut f = Flakes::new();
        for i in 0..n {
            let x = i as f32;
            f.push(Flake {
                p: [x * 0.1, -x, 1.0 / (x + 3.0)],
                v: [1.5, x.sin(), -2.0],
                temperature: 0.7 + x * 1e-3,
                age: x * 0.04,
                life: 2.5,
                pscale: 0.01,
                id: i * 7 + 1,
            });
        }
        f
    }

    #[test]
    fn binary_and_ascii_round_trip_in_memory() {
        let f = sample(2100); // three pages
        for enc in [Encoding::Binary, Encoding::Ascii] {
            let mut buf = Vec::new();
            encode(&mut buf, &f, &CacheMeta::default(), enc).unwrap();
            let doc = decode(&buf).unwrap();
            assert_eq!(flakes_from(&doc).unwrap(), f, "{enc:?}");
        }
    }

    #[test]
    fn binary_layout_matches_houdini_token_style() {
        let f = sample(3);
        let mut buf = Vec::new();
        encode(&mut buf, &f, &CacheMeta::default(), Encoding::Binary).unwrap();
        // magic, array begin, token 0 defined as "fileversion" and referenced
        assert!(buf.starts_with(b"\x7fNSJb[+\x00\x0bfileversion&\x00"));
        // the key order of the top level
        let doc = decode(&buf).unwrap();
        let keys: Vec<&str> = kv(&doc, "top").unwrap().iter().map(|p| p.0).collect();
        assert_eq!(
            keys,
            [
                "fileversion",
                "hasindex",
                "pointcount",
                "vertexcount",
                "primitivecount",
                "info",
                "topology",
                "attributes",
                "primitives"
            ]
        );
        // P values: pagesize 1024 then a uniform fpreal32 array of 9 values
        let needle = b"&\x00";
        assert!(buf.windows(2).any(|w| w == needle));
        let pos = buf.windows(11).position(|w| w == b"rawpagedata").unwrap();
        assert_eq!(
            &buf[pos + 11..pos + 16],
            &[0x26, buf[pos - 2], 0x40, 0x19, 9]
        );
        assert_eq!(&buf[pos + 16..pos + 20], &f.px[0].to_le_bytes());
    }

    #[test]
    fn length_encodings_and_half_floats() {
        let mut s = BinarySink::new(Vec::new()).unwrap();
        s.length(0xf0).unwrap();
        s.length(0xf1).unwrap();
        s.length(70000).unwrap();
        let b = s.into_inner();
        assert_eq!(
            &b[5..],
            &[0xf0, 0xf2, 0xf1, 0x00, 0xf4, 0x70, 0x11, 0x01, 0x00]
        );
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
    }

    #[test]
    fn paged_layout_with_packing_and_constant_pages() {
        // 3 points, pagesize 2, packing [1,2]; group 0 page 1 constant
        let doc = decode_ascii(
            br#"["pointcount",3,"attributes",["pointattributes",[[["name","P","type","numeric"],
            ["size",3,"storage","fpreal32","values",["size",3,"storage","fpreal32","pagesize",2,
            "packing",[1,2],"constantpageflags",[[false,true],[false,false]],
            "rawpagedata",[1,2, 10,11,20,21, 3, 30,31]]]]]]]"#,
        )
        .unwrap();
        let f = flakes_from(&doc).unwrap();
        assert_eq!(f.px, [1.0, 2.0, 3.0]);
        assert_eq!(f.py, [10.0, 20.0, 30.0]);
        assert_eq!(f.pz, [11.0, 21.0, 31.0]);
        assert_eq!(f.pscale, [1.0; 3]);
        assert_eq!(f.id, [0, 1, 2]);
    }
}
