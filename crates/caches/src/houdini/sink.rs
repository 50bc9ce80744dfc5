//! Streaming JSON token sinks: binary (`.bgeo`, defined tokens, uniform arrays) and ASCII (`.geo`).

use super::*;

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
    /// The interleaved chunk of [`Sink::f32_values`] (kept at its size: not zeroed per chunk).
    tuples: Vec<u8>,
}

impl<W: Write> BinarySink<W> {
    pub fn new(mut w: W) -> io::Result<Self> {
        w.write_all(MAGIC)?;
        Ok(BinarySink {
            w,
            tokens: HashMap::new(),
            buf: Vec::with_capacity(1 << 16),
            tuples: Vec::new(),
        })
    }
    pub fn into_inner(self) -> W {
        self.w
    }
    pub(super) fn length(&mut self, n: u64) -> io::Result<()> {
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

/// Tuples per chunk when interleaving columns into bytes: 192 KiB of xyz tuples (they stay in
/// the core's L2 between the interleave and the write), more than the atomic writer's 128 KiB
/// `BufWriter`, which passes a write at least its size straight to the file (no second copy
/// through its buffer).
const CHUNK: usize = 16 * 1024;

/// The bytes of `v` as stored in a little-endian file: on a little-endian machine, `v`'s own
/// memory (a column is then written from where it is, with no copy in this process).
fn le_f32_bytes(v: &[f32]) -> Option<&[u8]> {
    // SAFETY: an f32 slice is `4 × len` initialised bytes with no padding, u8 needs no alignment,
    // and the borrow keeps `v` alive and unchanged.
    cfg!(target_endian = "little")
        .then(|| unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), v.len() * 4) })
}

/// [`le_f32_bytes`] for u32 (int32 storage keeps the bits).
fn le_u32_bytes(v: &[u32]) -> Option<&[u8]> {
    // SAFETY: as in `le_f32_bytes`.
    cfg!(target_endian = "little")
        .then(|| unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), v.len() * 4) })
}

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
        // the payload is simply the interleaved tuples; one column is its own bytes
        if let [a] = cols {
            if let Some(b) = le_f32_bytes(a) {
                return self.w.write_all(b);
            }
        }
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK).min(n);
            if let [a, b, c] = cols {
                let len = (end - start) * 12;
                if self.tuples.len() < len {
                    self.tuples.resize(len, 0);
                }
                let t = &mut self.tuples[..len];
                put_f32x3_into(t, &a[start..end], &b[start..end], &c[start..end]);
                self.w.write_all(t)?;
                start = end;
                continue;
            }
            self.buf.clear();
            match cols {
                [a] => put_f32s(&mut self.buf, &a[start..end]),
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
        if let Some(b) = le_u32_bytes(col) {
            return self.w.write_all(b);
        }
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
    pub(super) w: W,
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
        t.after_key = is_string && t.count.is_multiple_of(2) && !top.after_key;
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
        crate::par_text(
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
        crate::par_text(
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
