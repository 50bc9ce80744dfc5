//! Little-endian binary reading with every length checked against the bytes present.
//!
//! Files lie: a count in a header can claim a billion items in a 100-byte file. Every reader of a
//! binary format in the tool (checkpoints, the VDB header pass, Houdini binary JSON, raw field
//! dumps) goes through this module, which
//!
//! - never reads past the end (the error says at which byte, what was wanted and what was left);
//! - sizes a vector from a count only after checking `count × item size` against the bytes that
//!   are actually left ([`Le::f32s`], [`Le::u32s`]), so a lying count cannot allocate;
//! - reserves capacity for counts that cannot be checked that way (text formats, where an item's
//!   size is unknown) at most `soft_max` up front and refuses counts over `hard_max`
//!   ([`announced_capacity`], after exrs' `read_vec(soft_max, hard_max)`);
//! - allocates fallibly ([`try_zeroed`]), so an allocation the machine cannot satisfy is an error,
//!   not an abort.

use std::fmt;
use std::io::{Read, Seek, SeekFrom};

/// Why a read failed. Callers turn it into [`crate::Error::Invalid`] naming their file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ReadError {
    /// Fewer bytes left than the read needs.
    Truncated {
        what: &'static str,
        at: u64,
        want: u64,
        left: u64,
    },
    /// A count or length over what the format allows.
    TooLarge {
        what: &'static str,
        count: u64,
        max: u64,
    },
    /// The allocator refused `bytes`.
    Alloc { what: &'static str, bytes: u64 },
    /// Bytes that should be text are not UTF-8.
    NotUtf8 { what: &'static str, at: u64 },
    /// The operating system failed a read or seek (stream readers only).
    Io { what: &'static str, msg: String },
}

impl fmt::Display for ReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReadError::Truncated {
                what,
                at,
                want,
                left,
            } => write!(
                f,
                "{what}: {want} bytes needed at byte {at} but only {left} left (truncated or corrupt)"
            ),
            ReadError::TooLarge { what, count, max } => {
                write!(f, "{what}: {count} is over the limit of {max}")
            }
            ReadError::Alloc { what, bytes } => {
                write!(f, "{what}: cannot allocate {bytes} bytes")
            }
            ReadError::NotUtf8 { what, at } => write!(f, "{what} at byte {at} is not UTF-8"),
            ReadError::Io { what, msg } => write!(f, "{what}: {msg}"),
        }
    }
}

impl std::error::Error for ReadError {}

impl From<ReadError> for String {
    fn from(e: ReadError) -> String {
        e.to_string()
    }
}

/// A zero-filled vector of `len` items, or [`ReadError::Alloc`] if the allocator refuses.
pub fn try_zeroed<T: Copy + Default>(len: usize, what: &'static str) -> Result<Vec<T>, ReadError> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| ReadError::Alloc {
        what,
        bytes: (len as u64).saturating_mul(std::mem::size_of::<T>() as u64),
    })?;
    v.resize(len, T::default());
    Ok(v)
}

/// Read everything `r` yields, refusing more than `max` bytes: a file that never ends
/// (`/dev/zero`), a runaway pipe or a gzip bomb is an error after `max` bytes instead of a read
/// until memory runs out. The buffer grows fallibly ([`ReadError::Alloc`]). `size_hint` (e.g. the
/// file's length) reserves up front when it is within `max`.
pub fn read_capped<R: Read>(
    mut r: R,
    max: u64,
    size_hint: u64,
    what: &'static str,
) -> Result<Vec<u8>, ReadError> {
    let mut v: Vec<u8> = Vec::new();
    let first = size_hint.min(max).min(1 << 30) as usize;
    v.try_reserve_exact(first).map_err(|_| ReadError::Alloc {
        what,
        bytes: first as u64,
    })?;
    let mut chunk = [0u8; 1 << 16];
    loop {
        let n = match r.read(&mut chunk) {
            Ok(0) => return Ok(v),
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => {
                return Err(ReadError::Io {
                    what,
                    msg: e.to_string(),
                })
            }
        };
        if v.len() as u64 + n as u64 > max {
            return Err(ReadError::TooLarge {
                what,
                count: v.len() as u64 + n as u64,
                max,
            });
        }
        v.try_reserve(n).map_err(|_| ReadError::Alloc {
            what,
            bytes: (v.len() + n) as u64,
        })?;
        v.extend_from_slice(&chunk[..n]);
    }
}

/// [`read_capped`] of a file: errors name the reason ("over the limit of N bytes"), the caller
/// names the file. The file's length (from its metadata) only sizes the first reservation: a
/// device or a pipe reports 0 and is still read, up to `max`.
pub fn read_file(
    path: &std::path::Path,
    max: u64,
    what: &'static str,
) -> Result<Vec<u8>, ReadError> {
    let io = |e: std::io::Error| ReadError::Io {
        what,
        msg: e.to_string(),
    };
    let f = std::fs::File::open(path).map_err(io)?;
    let hint = f.metadata().map(|m| m.len()).unwrap_or(0);
    if hint > max {
        return Err(ReadError::TooLarge {
            what,
            count: hint,
            max,
        });
    }
    read_capped(f, max, hint, what)
}

/// The capacity to reserve for `count` items announced by a file whose items cannot be checked
/// against the bytes left (text): `count` itself up to `soft_max`, so a lying count reserves at most
/// `soft_max` and the vector grows only as items really arrive. Counts over `hard_max` are refused.
pub fn announced_capacity(
    count: u64,
    soft_max: usize,
    hard_max: u64,
    what: &'static str,
) -> Result<usize, ReadError> {
    if count > hard_max {
        return Err(ReadError::TooLarge {
            what,
            count,
            max: hard_max,
        });
    }
    Ok(usize::try_from(count).unwrap_or(usize::MAX).min(soft_max))
}

/// The primitive reads every little-endian source provides.
pub trait ReadLe {
    /// Byte offset of the next read.
    fn position(&self) -> u64;
    /// Bytes left.
    fn remaining(&self) -> u64;
    /// Fill `buf` from the source, or fail without consuming anything useful.
    fn fill(&mut self, buf: &mut [u8], what: &'static str) -> Result<(), ReadError>;

    /// Fail unless `n` bytes are left.
    fn need(&self, n: u64, what: &'static str) -> Result<(), ReadError> {
        if n > self.remaining() {
            Err(ReadError::Truncated {
                what,
                at: self.position(),
                want: n,
                left: self.remaining(),
            })
        } else {
            Ok(())
        }
    }
    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], ReadError> {
        let mut b = [0u8; N];
        self.fill(&mut b, what)?;
        Ok(b)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, ReadError> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u16(&mut self, what: &'static str) -> Result<u16, ReadError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, ReadError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &'static str) -> Result<u64, ReadError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    fn i16(&mut self, what: &'static str) -> Result<i16, ReadError> {
        Ok(i16::from_le_bytes(self.array(what)?))
    }
    fn i32(&mut self, what: &'static str) -> Result<i32, ReadError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    fn i64(&mut self, what: &'static str) -> Result<i64, ReadError> {
        Ok(i64::from_le_bytes(self.array(what)?))
    }
    fn f32(&mut self, what: &'static str) -> Result<f32, ReadError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &'static str) -> Result<f64, ReadError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }
    /// `n` bytes as UTF-8 text; `n` is checked against `max` and against the bytes left first.
    fn string(&mut self, n: u64, max: u64, what: &'static str) -> Result<String, ReadError> {
        if n > max {
            return Err(ReadError::TooLarge {
                what,
                count: n,
                max,
            });
        }
        self.need(n, what)?;
        let at = self.position();
        let mut b = try_zeroed::<u8>(n as usize, what)?;
        self.fill(&mut b, what)?;
        String::from_utf8(b).map_err(|_| ReadError::NotUtf8 { what, at })
    }
}

/// A little-endian reader over a byte slice; reads borrow from the slice.
#[derive(Clone, Debug)]
pub struct Le<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Le<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Le { data, pos: 0 }
    }
    /// Everything not read yet.
    pub fn rest(&self) -> &'a [u8] {
        &self.data[self.pos..]
    }
    pub fn is_empty(&self) -> bool {
        self.pos == self.data.len()
    }
    /// The next `n` bytes, borrowed.
    pub fn take(&mut self, n: u64, what: &'static str) -> Result<&'a [u8], ReadError> {
        self.need(n, what)?;
        let s = &self.data[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }
    pub fn skip(&mut self, n: u64, what: &'static str) -> Result<(), ReadError> {
        self.take(n, what).map(|_| ())
    }
    /// `count` little-endian f32 values; `count × 4` is checked against the bytes left before any
    /// allocation.
    pub fn f32s(&mut self, count: u64, what: &'static str) -> Result<Vec<f32>, ReadError> {
        self.items(count, what, f32::from_le_bytes)
    }
    /// `count` little-endian u32 values (checked like [`Le::f32s`]).
    pub fn u32s(&mut self, count: u64, what: &'static str) -> Result<Vec<u32>, ReadError> {
        self.items(count, what, u32::from_le_bytes)
    }
    fn items<T>(
        &mut self,
        count: u64,
        what: &'static str,
        decode: fn([u8; 4]) -> T,
    ) -> Result<Vec<T>, ReadError> {
        let bytes = count.checked_mul(4).ok_or(ReadError::TooLarge {
            what,
            count,
            max: u64::MAX / 4,
        })?;
        let raw = self.take(bytes, what)?;
        let mut v = Vec::new();
        v.try_reserve_exact(count as usize)
            .map_err(|_| ReadError::Alloc { what, bytes })?;
        v.extend(
            raw.chunks_exact(4)
                .map(|c| decode(c.try_into().expect("4 bytes"))),
        );
        Ok(v)
    }
}

impl ReadLe for Le<'_> {
    fn position(&self) -> u64 {
        self.pos as u64
    }
    fn remaining(&self) -> u64 {
        (self.data.len() - self.pos) as u64
    }
    fn fill(&mut self, buf: &mut [u8], what: &'static str) -> Result<(), ReadError> {
        let s = self.take(buf.len() as u64, what)?;
        buf.copy_from_slice(s);
        Ok(())
    }
}

/// A little-endian reader over a seekable stream of known length (a file read piecewise, such as
/// the VDB header pass that visits every grid descriptor without reading the grids).
#[derive(Debug)]
pub struct LeStream<R> {
    inner: R,
    pos: u64,
    len: u64,
}

impl<R: Read + Seek> LeStream<R> {
    /// `len` is the stream's length (e.g. the file's metadata length).
    pub fn new(inner: R, len: u64) -> Self {
        LeStream { inner, pos: 0, len }
    }
    pub fn len(&self) -> u64 {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Move to absolute offset `to` (at most the length).
    pub fn seek_to(&mut self, to: u64, what: &'static str) -> Result<(), ReadError> {
        if to > self.len {
            return Err(ReadError::Truncated {
                what,
                at: to,
                want: 0,
                left: 0,
            });
        }
        self.inner
            .seek(SeekFrom::Start(to))
            .map_err(|e| ReadError::Io {
                what,
                msg: e.to_string(),
            })?;
        self.pos = to;
        Ok(())
    }
    pub fn skip(&mut self, n: u64, what: &'static str) -> Result<(), ReadError> {
        self.need(n, what)?;
        self.seek_to(self.pos + n, what)
    }
}

impl<R: Read + Seek> ReadLe for LeStream<R> {
    fn position(&self) -> u64 {
        self.pos
    }
    fn remaining(&self) -> u64 {
        self.len.saturating_sub(self.pos)
    }
    fn fill(&mut self, buf: &mut [u8], what: &'static str) -> Result<(), ReadError> {
        self.need(buf.len() as u64, what)?;
        self.inner.read_exact(buf).map_err(|e| ReadError::Io {
            what,
            msg: e.to_string(),
        })?;
        self.pos += buf.len() as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slice_reads_decode_and_stop_at_the_end() {
        let mut b = Vec::new();
        b.extend_from_slice(&7u32.to_le_bytes());
        b.extend_from_slice(&(-3i64).to_le_bytes());
        b.extend_from_slice(&1.5f32.to_le_bytes());
        b.extend_from_slice(b"hey");
        let mut r = Le::new(&b);
        assert_eq!(r.u32("a").unwrap(), 7);
        assert_eq!(r.i64("b").unwrap(), -3);
        assert_eq!(r.f32("c").unwrap(), 1.5);
        assert_eq!(r.string(3, 16, "d").unwrap(), "hey");
        assert!(r.is_empty());
        let e = r.u8("e").unwrap_err();
        assert_eq!(
            e,
            ReadError::Truncated {
                what: "e",
                at: 19,
                want: 1,
                left: 0
            }
        );
        assert!(e.to_string().contains("byte 19"), "{e}");
    }

    #[test]
    fn lying_counts_never_allocate() {
        let b = [0u8; 16];
        let mut r = Le::new(&b);
        // a billion floats claimed by a 16-byte buffer: refused before any allocation
        assert!(matches!(
            r.f32s(1 << 30, "x"),
            Err(ReadError::Truncated { .. })
        ));
        assert!(matches!(
            r.u32s(u64::MAX, "x"),
            Err(ReadError::TooLarge { .. })
        ));
        assert_eq!(r.f32s(4, "x").unwrap(), vec![0.0; 4]);
        assert!(matches!(
            r.string(1 << 40, 1 << 20, "s"),
            Err(ReadError::TooLarge { .. })
        ));
        assert_eq!(
            announced_capacity(1 << 40, 1024, u64::MAX, "n").unwrap(),
            1024
        );
        assert_eq!(announced_capacity(10, 1024, 100, "n").unwrap(), 10);
        assert!(announced_capacity(101, 1024, 100, "n").is_err());
        assert!(matches!(
            try_zeroed::<u64>(usize::MAX / 4, "huge"),
            Err(ReadError::Alloc { .. })
        ));
    }

    #[test]
    fn capped_reads_stop_at_the_cap() {
        let data = vec![7u8; 300_000];
        assert_eq!(read_capped(&data[..], 300_000, 0, "d").unwrap(), data);
        let e = read_capped(&data[..], 299_999, 0, "d").unwrap_err();
        assert!(matches!(e, ReadError::TooLarge { max: 299_999, .. }), "{e}");
        // a source that never ends: /dev/zero
        let e = read_file(std::path::Path::new("/dev/zero"), 1 << 20, "zero").unwrap_err();
        assert!(e.to_string().contains("over the limit of 1048576"), "{e}");
        let e = read_file(std::path::Path::new("/nonexistent/x"), 10, "x").unwrap_err();
        assert!(matches!(e, ReadError::Io { .. }));
    }

    #[test]
    fn stream_reads_seek_and_check_the_length() {
        let b: Vec<u8> = (0u8..32).collect();
        let mut r = LeStream::new(std::io::Cursor::new(&b), b.len() as u64);
        r.seek_to(4, "s").unwrap();
        assert_eq!(r.u32("v").unwrap(), u32::from_le_bytes([4, 5, 6, 7]));
        r.skip(20, "k").unwrap();
        assert_eq!(r.remaining(), 4);
        assert!(r.u64("w").is_err());
        assert!(r.seek_to(33, "s").is_err());
    }
}
