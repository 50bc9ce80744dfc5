//! Run checkpoints for farm chunks and crash recovery (README "Render farm", docs/neural.md).
//!
//! Layout of `DIR/checkpoint.ffck` (little-endian), rewritten atomically after every frame's
//! cache (streamed into the temporary file, [`Checkpoint::write_to`]; a `.vdb` run writes it on
//! its compute thread, [`stage`], and its writer renames it into place after the cache):
//!
//! ```text
//! magic       8 bytes  "FFCKPT\0\x01"
//! version     u32      3
//! header_len  u32      length of the header
//! header      header_len bytes of UTF-8 JSON (below)
//! columns     for each entry of header.columns, in order: count values of its type
//! checksum    u64      base::hash::Lanes of every byte above
//! ```
//!
//! Version 2 (until wave 19) is the same layout with an FNV-1a 64 checksum; it is still read, so
//! a farm job checkpointed by the previous build resumes. FNV-1a is byte-serial (one multiply's
//! latency per byte): at 1M flakes its 44 MB took ≈ 60 ms of the writer thread after every frame;
//! the four-lane checksum takes a few ms.
//!
//! The header is `{"key": {…}, "frame", "next_id", "count", "columns": [{"name", "type"}],
//! "inputs": [{"frame", "path", "size", "mtime_ns"}]}`:
//!
//! - `key`: every setting that changes the output (the run key, [`crate::session`]); a resume with
//!   a different key is refused, naming the first setting that differs;
//! - `frame`: the last frame whose cache is written; `next_id`: the next flake id;
//! - `columns`: the per-flake columns stored, by name and type (`f32`, `u32`). They are the float
//!   columns of [`Flakes::float_columns`] plus `id`: a new per-flake attribute is one more named
//!   column, so adding one does not change the layout of the others. A reader refuses a checkpoint
//!   that lacks a column it needs or holds one it does not know (dropping state would change the
//!   result);
//! - the ember columns (docs/physics.md, "Embers"), only when the run tracks them: `qx qy qz qw
//!   wx wy wz` (f32: orientation and angular velocity) and `state` (u8: the state bits);
//! - `inputs`: the fingerprint (size, modification time in ns) of every input file the run has read
//!   up to `frame`: a resume re-checks them, so a changed or different input is refused.
//!
//! The previous fire frame is not stored: on resume it is re-read from the input sequence (it is
//! the input of frame `frame`), which keeps checkpoints small.
//!
//! [`Checkpoint::validate`] checks what a checksum cannot: ids unique and below `next_id`, every
//! value finite (`life` may be +∞), the column lengths.

use crate::base::hash::Lanes;
use crate::bytes::{Le, ReadError, ReadLe};
use crate::error::{Error, Result};
use crate::flakes::{Flakes, Spin};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"FFCKPT\0\x01";
/// 1: fixed columns and a text key (until issue 13); 2: JSON header with a column table and input
/// fingerprints, FNV-1a 64 checksum; 3: the same with the four-lane checksum
/// ([`crate::base::hash::Lanes`]). Written: 3; read: 2 and 3.
pub const VERSION: u32 = 3;
/// The oldest version read.
pub const OLDEST_READ: u32 = 2;
/// The file name inside the checkpoint directory.
pub const FILE_NAME: &str = "checkpoint.ffck";
/// The largest checkpoint read (1 GiB: ~20 M flakes).
pub const MAX_BYTES: u64 = 1 << 30;
/// The largest header.
const MAX_HEADER: u64 = 64 << 20;

/// The size and modification time of an input file when it was read.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputFingerprint {
    pub frame: i64,
    /// The file read for the frame (informational: resumes compare size and time, so a path
    /// mapped differently on another machine still matches).
    pub path: PathBuf,
    pub size: u64,
    /// Modification time in nanoseconds since the Unix epoch.
    pub mtime_ns: i128,
}

impl InputFingerprint {
    /// The fingerprint of `path` now (`None` when it cannot be read: in-memory test sources).
    pub fn of(frame: i64, path: &Path) -> Option<Self> {
        let m = std::fs::metadata(path).ok()?;
        let t = m.modified().ok()?;
        let mtime_ns = match t.duration_since(std::time::UNIX_EPOCH) {
            Ok(d) => d.as_nanos() as i128,
            Err(e) => -(e.duration().as_nanos() as i128),
        };
        Some(InputFingerprint {
            frame,
            path: path.to_path_buf(),
            size: m.len(),
            mtime_ns,
        })
    }
}

/// What a checkpoint holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The settings of the run (resuming with different ones is refused).
    pub key: serde_json::Value,
    pub frame: i64,
    pub next_id: u32,
    pub flakes: Flakes,
    /// Every input file read up to `frame`, in frame order.
    pub inputs: Vec<InputFingerprint>,
}

#[derive(Serialize, Deserialize)]
struct Column {
    name: String,
    #[serde(rename = "type")]
    ty: String,
}

#[derive(Serialize, Deserialize)]
struct Header {
    key: serde_json::Value,
    frame: i64,
    next_id: u32,
    count: u64,
    columns: Vec<Column>,
    inputs: Vec<InputFingerprint>,
}

/// The spin columns of `f` by name, empty when it does not track them.
fn ember_spin_columns(f: &Flakes) -> Vec<(&'static str, &Vec<f32>)> {
    f.spin
        .as_ref()
        .map_or_else(Vec::new, |s| s.named_columns().to_vec())
}

/// FNV-1a, 64 bit (the checksum of version-2 checkpoints; the run key's model hash).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The checksum a checkpoint of `version` carries over `body` (every byte before it).
pub fn checksum(version: u32, body: &[u8]) -> u64 {
    if version == 2 {
        fnv1a64(body)
    } else {
        Lanes::of(body)
    }
}

/// A writer that hashes every byte it passes on (the version-3 checksum).
struct Hashing<W> {
    inner: W,
    h: Lanes,
}

impl<W: std::io::Write> std::io::Write for Hashing<W> {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(b)?;
        self.h.update(&b[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Values per piece of a column on its way to the file (64 KiB of f32).
const PIECE: usize = 16 * 1024;

/// The little-endian bytes of `vals` to `w`, [`PIECE`] values at a time through `piece`.
fn put_le<T: Copy, const K: usize>(
    w: &mut impl std::io::Write,
    piece: &mut Vec<u8>,
    vals: &[T],
    le: fn(T) -> [u8; K],
) -> std::io::Result<()> {
    for chunk in vals.chunks(PIECE) {
        piece.clear();
        for &v in chunk {
            piece.extend_from_slice(&le(v));
        }
        w.write_all(piece)?;
    }
    Ok(())
}

pub fn path_in(dir: &Path) -> PathBuf {
    dir.join(FILE_NAME)
}

impl Checkpoint {
    /// The file's bytes ([`Checkpoint::write_to`] into memory; tests and tools).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        self.write_to(&mut b).expect("a Vec takes every write");
        b
    }

    /// Write the file's bytes to `w` in pieces of 16 Ki values (no copy of the flakes: a
    /// checkpoint of 1M flakes is ≈ 44 MB, written after every frame), the checksum hashed on
    /// the way.
    pub fn write_to<W: std::io::Write>(&self, w: W) -> std::io::Result<()> {
        write_parts(
            w,
            &self.key,
            self.frame,
            self.next_id,
            &self.flakes,
            &self.inputs,
        )
    }

    pub fn from_bytes(b: &[u8], path: &Path) -> Result<Self> {
        let bad = |m: &str| Error::invalid(path, format!("checkpoint: {m}"));
        if b.len() < 8 + 4 + 4 + 8 {
            return Err(bad("truncated"));
        }
        if &b[..8] != MAGIC {
            return Err(bad("not a fireflakes checkpoint (bad magic)"));
        }
        let version = u32::from_le_bytes(b[8..12].try_into().expect("4 bytes"));
        if !(OLDEST_READ..=VERSION).contains(&version) {
            return Err(Error::not_supported(
                path,
                format!(
                    "checkpoint version {version} (this build reads versions {OLDEST_READ}..={VERSION}); start the run again without --resume"
                ),
            ));
        }
        let (body, tail) = b.split_at(b.len() - 8);
        let want = u64::from_le_bytes(tail.try_into().expect("8 bytes"));
        if checksum(version, body) != want {
            return Err(bad("checksum mismatch (corrupt or truncated)"));
        }
        let mut r = Le::new(body);
        let bad_read = |e: ReadError| bad(&e.to_string());
        r.skip(12, "magic and version").map_err(bad_read)?;
        let hl = r.u32("header length").map_err(bad_read)?;
        let text = r
            .string(hl as u64, MAX_HEADER, "header")
            .map_err(bad_read)?;
        let h: Header = serde_json::from_str(&text).map_err(|e| bad(&format!("header: {e}")))?;
        let n = h.count;
        let width = |ty: &str| match ty {
            "f32" | "u32" => Some(4u64),
            "u8" => Some(1u64),
            _ => None,
        };
        let mut total = 0u64;
        for c in &h.columns {
            let w = width(&c.ty).ok_or_else(|| {
                bad(&format!(
                    "column {:?} has type {:?} (this build reads f32, u32 and u8)",
                    c.name, c.ty
                ))
            })?;
            total = n
                .checked_mul(w)
                .and_then(|x| x.checked_add(total))
                .ok_or_else(|| bad("flake count overflows"))?;
        }
        if total != r.remaining() {
            return Err(bad(&format!(
                "{n} flakes × {} columns do not match the {} bytes of columns present",
                h.columns.len(),
                r.remaining()
            )));
        }
        let mut f = Flakes::default();
        let mut seen: Vec<&str> = Vec::new();
        let mut id = None;
        for c in &h.columns {
            if seen.contains(&c.name.as_str()) {
                return Err(bad(&format!("column {:?} appears twice", c.name)));
            }
            seen.push(&c.name);
            if c.name == "id" {
                if c.ty != "u32" {
                    return Err(bad("column \"id\" must be u32"));
                }
                id = Some(r.u32s(n, "id").map_err(bad_read)?);
                continue;
            }
            if c.name == "state" {
                if c.ty != "u8" {
                    return Err(bad("column \"state\" must be u8"));
                }
                f.state = Some(r.take(n, "state").map_err(bad_read)?.to_vec());
                continue;
            }
            if let Some(k) = Spin::NAMES.iter().position(|s| *s == c.name) {
                if c.ty != "f32" {
                    return Err(bad(&format!("column {:?} must be f32", c.name)));
                }
                let v = r.f32s(n, "column").map_err(bad_read)?;
                let sp = f.spin.get_or_insert_with(Spin::default);
                *[
                    &mut sp.qx, &mut sp.qy, &mut sp.qz, &mut sp.qw, &mut sp.wx, &mut sp.wy,
                    &mut sp.wz,
                ][k] = v;
                continue;
            }
            let mut cols = f.float_columns_mut();
            let Some((_, dst)) = cols.iter_mut().find(|(name, _)| *name == c.name) else {
                return Err(Error::not_supported(
                    path,
                    format!(
                        "checkpoint column {:?} is not known to this build (written by a newer fireflakes?)",
                        c.name
                    ),
                ));
            };
            if c.ty != "f32" {
                return Err(bad(&format!("column {:?} must be f32", c.name)));
            }
            **dst = r.f32s(n, "column").map_err(bad_read)?;
        }
        for (name, _) in f.float_columns() {
            if !seen.contains(&name) {
                return Err(bad(&format!("column {name:?} is missing")));
            }
        }
        f.id = id.ok_or_else(|| bad("column \"id\" is missing"))?;
        if f.spin.is_some() {
            if let Some(c) = Spin::NAMES.iter().find(|c| !seen.contains(c)) {
                return Err(bad(&format!(
                    "column {c:?} is missing (the spin columns go together)"
                )));
            }
        }
        let c = Checkpoint {
            key: h.key,
            frame: h.frame,
            next_id: h.next_id,
            flakes: f,
            inputs: h.inputs,
        };
        c.validate(path)?;
        Ok(c)
    }

    /// What a checksum cannot guarantee: ids unique and below `next_id`, finite values, consistent
    /// columns, inputs in frame order up to `frame`.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Error::invalid(path, format!("checkpoint: {m}"));
        let f = &self.flakes;
        if !f.check() {
            return Err(bad("the columns have different lengths".into()));
        }
        let mut ids = f.id.clone();
        ids.sort_unstable();
        if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
            return Err(bad(format!("flake id {} appears twice", w[0])));
        }
        if let Some(&max) = ids.last() {
            if max >= self.next_id {
                return Err(bad(format!(
                    "flake id {max} is not below the next id {}",
                    self.next_id
                )));
            }
        }
        if let Some((col, n, v, count)) = f.non_finite() {
            return Err(bad(format!(
                "{count} non-finite value(s), first {col} = {v} of flake id {}",
                f.id[n]
            )));
        }
        if let Some(w) = self.inputs.windows(2).find(|w| w[1].frame <= w[0].frame) {
            return Err(bad(format!(
                "input frames out of order ({} after {})",
                w[1].frame, w[0].frame
            )));
        }
        if let Some(last) = self.inputs.last() {
            if last.frame != self.frame {
                return Err(bad(format!(
                    "the last input read is frame {} but the checkpoint is at frame {}",
                    last.frame, self.frame
                )));
            }
        }
        Ok(())
    }

    /// Write `DIR/checkpoint.ffck` atomically (creating DIR): [`stage`] and commit.
    pub fn save(&self, dir: &Path) -> Result<()> {
        stage(
            dir,
            &self.key,
            self.frame,
            self.next_id,
            &self.flakes,
            &self.inputs,
        )?
        .commit()
    }

    /// Load `DIR/checkpoint.ffck`; `Ok(None)` when there is none. Reads at most [`MAX_BYTES`].
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        use std::io::Read;
        let p = path_in(dir);
        let file = match std::fs::File::open(&p) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Error::io(p, e)),
        };
        let mut b = Vec::new();
        file.take(MAX_BYTES + 1)
            .read_to_end(&mut b)
            .map_err(|e| Error::io(&p, e))?;
        if b.len() as u64 > MAX_BYTES {
            return Err(Error::invalid(
                &p,
                format!("checkpoint: larger than {MAX_BYTES} bytes"),
            ));
        }
        Self::from_bytes(&b, &p).map(Some)
    }
}

/// The first difference between two run keys, as (dotted path, checkpoint value, this run's
/// value); `None` when they are equal.
pub fn key_difference(
    checkpoint: &serde_json::Value,
    run: &serde_json::Value,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    fn walk(a: &Value, b: &Value, at: &str) -> Option<(String, String, String)> {
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                keys.into_iter().find_map(|k| {
                    let path = if at.is_empty() {
                        k.clone()
                    } else {
                        format!("{at}.{k}")
                    };
                    match (x.get(k), y.get(k)) {
                        (Some(p), Some(q)) => walk(p, q, &path),
                        (p, q) => Some((path, show(p), show(q))),
                    }
                })
            }
            _ if a == b => None,
            _ => Some((at.to_string(), a.to_string(), b.to_string())),
        }
    }
    fn show(v: Option<&Value>) -> String {
        v.map_or("(not recorded)".into(), |v| v.to_string())
    }
    walk(checkpoint, run, "")
}

/// [`Checkpoint::write_to`] from borrowed parts (a run stages its checkpoint from its live
/// flakes, [`stage`]).
fn write_parts<W: std::io::Write>(
    w: W,
    key: &serde_json::Value,
    frame: i64,
    next_id: u32,
    f: &Flakes,
    inputs: &[InputFingerprint],
) -> std::io::Result<()> {
    use std::io::Write;

    let n = f.len();
    let cols = f.float_columns();
    let mut columns: Vec<Column> = cols
        .iter()
        .map(|(name, _)| Column {
            name: name.to_string(),
            ty: "f32".into(),
        })
        .collect();
    columns.push(Column {
        name: "id".into(),
        ty: "u32".into(),
    });
    // the ember columns, when the run tracks them (docs/physics.md, "Embers"): a paper run's
    // checkpoint has none
    let spin = ember_spin_columns(f);
    for (name, _) in &spin {
        columns.push(Column {
            name: name.to_string(),
            ty: "f32".into(),
        });
    }
    if f.state.is_some() {
        columns.push(Column {
            name: "state".into(),
            ty: "u8".into(),
        });
    }
    let header = serde_json::to_vec(&Header {
        key: key.clone(),
        frame,
        next_id,
        count: n as u64,
        columns,
        inputs: inputs.to_vec(),
    })
    .expect("the header serialises");
    let mut w = Hashing {
        inner: w,
        h: Lanes::new(),
    };
    w.write_all(MAGIC)?;
    w.write_all(&VERSION.to_le_bytes())?;
    w.write_all(&(header.len() as u32).to_le_bytes())?;
    w.write_all(&header)?;
    let mut piece = Vec::with_capacity(4 * PIECE.min(n));
    for (_, c) in &cols {
        put_le(&mut w, &mut piece, c, f32::to_le_bytes)?;
    }
    put_le(&mut w, &mut piece, &f.id, u32::to_le_bytes)?;
    for (_, c) in &spin {
        put_le(&mut w, &mut piece, c, f32::to_le_bytes)?;
    }
    if let Some(st) = &f.state {
        w.write_all(st)?;
    }
    let h = w.h.finish();
    w.inner.write_all(&h.to_le_bytes())
}

/// The checkpoint of frame `frame` in `DIR/checkpoint.ffck`, written now under its temporary
/// name from the run's live flakes; [`crate::atomic::Staged::commit`] puts it in place (the run
/// commits it once the frame's cache is written). The same bytes as [`Checkpoint::save`].
pub fn stage(
    dir: &Path,
    key: &serde_json::Value,
    frame: i64,
    next_id: u32,
    flakes: &Flakes,
    inputs: &[InputFingerprint],
) -> Result<crate::atomic::Staged> {
    let path = path_in(dir);
    crate::atomic::stage_with(&path, |w| {
        write_parts(w, key, frame, next_id, flakes, inputs).map_err(|e| Error::io(&path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flakes::Flake;

    #[test]
    fn ember_columns_round_trip_and_a_paper_checkpoint_has_none() {
        let plain = sample();
        let text = String::from_utf8_lossy(&plain.to_bytes()).into_owned();
        assert!(!text.contains("\"qx\"") && !text.contains("\"state\""));
        for (spin, state) in [(true, false), (false, true), (true, true)] {
            let mut c = sample();
            if spin {
                c.flakes.track_spin();
                let s = c.flakes.spin.as_mut().unwrap();
                s.qx[1] = 0.6;
                s.qw[1] = 0.8;
                s.wz[2] = -3.0;
            }
            if state {
                c.flakes.track_state();
                c.flakes.state.as_mut().unwrap()[2] = crate::flakes::state::ASH;
            }
            let b = c.to_bytes();
            assert_eq!(Checkpoint::from_bytes(&b, Path::new("ck")).unwrap(), c);
        }
        // a spin column left out is refused, not read as "no spin"
        let mut c = sample();
        c.flakes.track_spin();
        let n = c.flakes.len();
        let b = c.to_bytes();
        let hl = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
        let mut h: serde_json::Value = serde_json::from_slice(&b[16..16 + hl]).unwrap();
        let cols = h["columns"].as_array_mut().unwrap();
        assert_eq!(cols.last().unwrap()["name"], "wz");
        cols.pop();
        let text = serde_json::to_vec(&h).unwrap();
        let mut out = b[..12].to_vec();
        out.extend_from_slice(&(text.len() as u32).to_le_bytes());
        out.extend_from_slice(&text);
        out.extend_from_slice(&b[16 + hl..b.len() - 8 - 4 * n]);
        let sum = checksum(VERSION, &out);
        out.extend_from_slice(&sum.to_le_bytes());
        let e = Checkpoint::from_bytes(&out, Path::new("ck"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("wz"), "{e}");
    }

    /// The file is written in pieces (no copy of the flakes in memory): for a checkpoint of
    /// several pieces per column, with the ember columns, the bytes are the documented layout
    /// built here by hand (the columns in order, the checksum of everything before it), also
    /// through a writer that takes at most 7 bytes per call, and in the file `save` writes.
    #[test]
    fn the_streamed_file_is_the_layout_built_by_hand() {
        let mut c = sample();
        let n = 2 * PIECE + 5;
        for i in 5..n as u32 {
            c.flakes.push(Flake {
                p: [i as f32 * 0.5, -(i as f32), 1.0 / i as f32],
                v: [0.25, i as f32, -3.0],
                temperature: 0.5 + (i % 7) as f32,
                age: i as f32 * 1e-3,
                life: 9.0,
                pscale: 0.02,
                id: 100 + i,
            });
        }
        c.next_id = 100 + n as u32;
        c.flakes.track_spin();
        c.flakes.track_state();
        {
            let s = c.flakes.spin.as_mut().unwrap();
            s.qx[PIECE + 1] = 0.6;
            s.qw[PIECE + 1] = 0.8;
            s.wy[n - 1] = 2.5;
        }
        c.flakes.state.as_mut().unwrap()[PIECE] = crate::flakes::state::STUCK;
        let b = c.to_bytes();
        let hl = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(&b[16..16 + hl]).unwrap();
        assert_eq!(header["count"], n as u64);
        let mut want = Vec::new();
        want.extend_from_slice(MAGIC);
        want.extend_from_slice(&3u32.to_le_bytes());
        want.extend_from_slice(&(hl as u32).to_le_bytes());
        want.extend_from_slice(&b[16..16 + hl]);
        let f = &c.flakes;
        let sp = f.spin.as_ref().unwrap();
        for col in header["columns"].as_array().unwrap() {
            let name = col["name"].as_str().unwrap();
            let floats: Option<&Vec<f32>> = match name {
                "px" => Some(&f.px),
                "py" => Some(&f.py),
                "pz" => Some(&f.pz),
                "vx" => Some(&f.vx),
                "vy" => Some(&f.vy),
                "vz" => Some(&f.vz),
                "temperature" => Some(&f.temperature),
                "age" => Some(&f.age),
                "life" => Some(&f.life),
                "pscale" => Some(&f.pscale),
                "qx" => Some(&sp.qx),
                "qy" => Some(&sp.qy),
                "qz" => Some(&sp.qz),
                "qw" => Some(&sp.qw),
                "wx" => Some(&sp.wx),
                "wy" => Some(&sp.wy),
                "wz" => Some(&sp.wz),
                _ => None,
            };
            match (name, floats) {
                (_, Some(v)) => v
                    .iter()
                    .for_each(|x| want.extend_from_slice(&x.to_le_bytes())),
                ("id", None) => {
                    f.id.iter()
                        .for_each(|x| want.extend_from_slice(&x.to_le_bytes()))
                }
                ("state", None) => want.extend_from_slice(f.state.as_ref().unwrap()),
                (other, None) => panic!("a column this test does not know: {other}"),
            }
        }
        let sum = Lanes::of(&want);
        want.extend_from_slice(&sum.to_le_bytes());
        assert_eq!(b.len(), want.len());
        assert!(b == want, "the streamed bytes differ from the layout");
        struct Short(Vec<u8>);
        impl std::io::Write for Short {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                let k = b.len().min(7);
                self.0.extend_from_slice(&b[..k]);
                Ok(k)
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let mut short = Short(Vec::new());
        c.write_to(&mut short).unwrap();
        assert!(short.0 == want, "short writes changed the bytes");
        let dir = tempfile::tempdir().unwrap();
        c.save(dir.path()).unwrap();
        assert!(std::fs::read(path_in(dir.path())).unwrap() == want);
        assert_eq!(Checkpoint::load(dir.path()).unwrap().unwrap(), c);
    }

    /// A farm job checkpointed by the previous build (version 2: the same layout, an FNV-1a 64
    /// checksum) resumes with this one; a version-2 file with a version-3 checksum, or the other
    /// way round, is corrupt; a newer version is refused by number.
    #[test]
    fn version_2_files_are_read_and_versions_are_not_mixed() {
        let mut c = sample();
        c.flakes.track_spin();
        let v3 = c.to_bytes();
        assert_eq!(&v3[8..12], &3u32.to_le_bytes());
        let n = v3.len() - 8;
        assert_eq!(v3[n..], Lanes::of(&v3[..n]).to_le_bytes());
        let mut v2 = v3[..n].to_vec();
        v2[8..12].copy_from_slice(&2u32.to_le_bytes());
        let sum = fnv1a64(&v2);
        v2.extend_from_slice(&sum.to_le_bytes());
        assert_eq!(Checkpoint::from_bytes(&v2, Path::new("ck")).unwrap(), c);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(path_in(dir.path()), &v2).unwrap();
        assert_eq!(Checkpoint::load(dir.path()).unwrap().unwrap(), c);
        // the checksums are not interchangeable
        let mut mixed = v3.clone();
        mixed[8..12].copy_from_slice(&2u32.to_le_bytes());
        let e = Checkpoint::from_bytes(&mixed, Path::new("ck")).unwrap_err();
        assert!(e.to_string().contains("checksum mismatch"), "{e}");
        let mut mixed = v2.clone();
        mixed[8..12].copy_from_slice(&3u32.to_le_bytes());
        let e = Checkpoint::from_bytes(&mixed, Path::new("ck")).unwrap_err();
        assert!(e.to_string().contains("checksum mismatch"), "{e}");
        for v in [0u32, 1, 4, u32::MAX] {
            let mut b = v3.clone();
            b[8..12].copy_from_slice(&v.to_le_bytes());
            let e = Checkpoint::from_bytes(&b, Path::new("ck"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(&format!(
                    "checkpoint version {v} (this build reads versions 2..=3)"
                )) && e.contains("without --resume"),
                "{e}"
            );
        }
    }

    fn sample() -> Checkpoint {
        let mut f = Flakes::default();
        for i in 0..5u32 {
            f.push(Flake {
                p: [i as f32, -0.5, f32::MIN_POSITIVE],
                v: [1.0, 2.0, 3.0 + i as f32],
                temperature: 0.7,
                age: 0.1,
                life: if i == 0 { f32::INFINITY } else { f32::MAX },
                pscale: 0.01,
                id: 70 + i,
            });
        }
        Checkpoint {
            key: serde_json::json!({"params": {"seed": 1}}),
            frame: -3,
            next_id: 77,
            flakes: f,
            inputs: vec![
                InputFingerprint {
                    frame: -4,
                    path: "a".into(),
                    size: 10,
                    mtime_ns: 5,
                },
                InputFingerprint {
                    frame: -3,
                    path: "b".into(),
                    size: 11,
                    mtime_ns: -6,
                },
            ],
        }
    }

    /// `c` as bytes with a correct checksum (what a forger with this source can write).
    fn forged(c: &Checkpoint) -> Vec<u8> {
        c.to_bytes()
    }

    #[test]
    fn round_trip_and_corruption() {
        let c = sample();
        let dir = tempfile::tempdir().unwrap();
        c.save(dir.path()).unwrap();
        assert_eq!(Checkpoint::load(dir.path()).unwrap().unwrap(), c);
        let b = c.to_bytes();
        let p = Path::new("ck");
        for cut in [0, 10, 30, b.len() - 1] {
            assert!(Checkpoint::from_bytes(&b[..cut], p).is_err());
        }
        let mut x = b.clone();
        x[50] ^= 1;
        let e = Checkpoint::from_bytes(&x, p).unwrap_err().to_string();
        assert!(e.contains("checksum"), "{e}");
        assert!(Checkpoint::load(&dir.path().join("none"))
            .unwrap()
            .is_none());
        // an old version is named, with what to do
        let mut old = b.clone();
        old[8..12].copy_from_slice(&1u32.to_le_bytes());
        let n = old.len() - 8;
        let h = checksum(VERSION, &old[..n]);
        old[n..].copy_from_slice(&h.to_le_bytes());
        let e = Checkpoint::from_bytes(&old, p).unwrap_err().to_string();
        assert!(
            e.contains("version 1") && e.contains("without --resume"),
            "{e}"
        );
    }

    #[test]
    fn forged_checkpoints_with_a_valid_checksum_are_refused() {
        let p = Path::new("ck");
        let check = |c: Checkpoint, want: &str| {
            let e = Checkpoint::from_bytes(&forged(&c), p)
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{want}: {e}");
        };
        let mut c = sample();
        c.flakes.id[3] = c.flakes.id[1];
        check(c, "appears twice");
        let mut c = sample();
        c.next_id = 0;
        check(c, "not below the next id 0");
        let mut c = sample();
        c.flakes.px[2] = f32::NAN;
        check(c, "non-finite");
        let mut c = sample();
        c.flakes.temperature[0] = f32::NEG_INFINITY;
        check(c, "temperature");
        let mut c = sample();
        c.flakes.life[1] = f32::NAN;
        check(c, "life");
        // the ember columns too (fuzz seed 30: a NaN orientation or an infinite angular
        // velocity resumed, and the caches carried them)
        for (k, v) in [(3, f32::NAN), (5, f32::NEG_INFINITY), (0, f32::INFINITY)] {
            let mut c = sample();
            c.flakes.track_spin();
            let s = c.flakes.spin.as_mut().unwrap();
            let col = [
                &mut s.qx, &mut s.qy, &mut s.qz, &mut s.qw, &mut s.wx, &mut s.wy, &mut s.wz,
            ];
            let name = Spin::NAMES[k];
            col.into_iter().nth(k).unwrap()[2] = v;
            check(c, &format!("first {name} = {v} of flake id"));
        }
        let mut c = sample();
        c.inputs.swap(0, 1);
        check(c, "out of order");
        let mut c = sample();
        c.frame = 9;
        check(c, "last input read is frame -3");
        // a column count that lies about the bytes
        let c = sample();
        let mut b = c.to_bytes();
        let text = String::from_utf8_lossy(&b[16..16 + 300]).into_owned();
        assert!(text.contains("\"count\":5"), "{text}");
        let at = 16 + text.find("\"count\":5").unwrap() + 8;
        b[at] = b'6';
        let n = b.len() - 8;
        let h = checksum(VERSION, &b[..n]);
        b[n..].copy_from_slice(&h.to_le_bytes());
        let e = Checkpoint::from_bytes(&b, p).unwrap_err().to_string();
        assert!(e.contains("do not match"), "{e}");
    }

    #[test]
    fn columns_are_named_and_unknown_or_missing_ones_are_refused() {
        let p = Path::new("ck");
        let c = sample();
        let b = c.to_bytes();
        let hl = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
        let header: serde_json::Value = serde_json::from_slice(&b[16..16 + hl]).unwrap();
        let names: Vec<&str> = header["columns"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap())
            .collect();
        assert_eq!(
            names,
            [
                "px",
                "py",
                "pz",
                "vx",
                "vy",
                "vz",
                "temperature",
                "age",
                "life",
                "pscale",
                "id"
            ]
        );
        // rewrite the header with a renamed column (same length): an unknown column
        let rebuild = |header: &serde_json::Value| {
            let text = serde_json::to_vec(header).unwrap();
            let mut out = b[..12].to_vec();
            out.extend_from_slice(&(text.len() as u32).to_le_bytes());
            out.extend_from_slice(&text);
            out.extend_from_slice(&b[16 + hl..b.len() - 8]);
            let h = checksum(VERSION, &out);
            out.extend_from_slice(&h.to_le_bytes());
            out
        };
        assert_eq!(Checkpoint::from_bytes(&rebuild(&header), p).unwrap(), c);
        let mut h2 = header.clone();
        h2["columns"][7]["name"] = "ash".into();
        let e = Checkpoint::from_bytes(&rebuild(&h2), p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"ash\" is not known"), "{e}");
        let mut h3 = header.clone();
        h3["columns"][7]["name"] = "pscale".into();
        let e = Checkpoint::from_bytes(&rebuild(&h3), p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice"), "{e}");
    }

    #[test]
    fn key_differences_name_the_setting() {
        let a = serde_json::json!({"params": {"seed": 1, "fps": 24.0}, "amount": 0.1});
        assert_eq!(key_difference(&a, &a), None);
        let mut b = a.clone();
        b["params"]["seed"] = 2.into();
        assert_eq!(
            key_difference(&a, &b),
            Some(("params.seed".into(), "1".into(), "2".into()))
        );
        let mut c = a.clone();
        c["kernel"] = "avx2".into();
        assert_eq!(
            key_difference(&a, &c).unwrap().0,
            "kernel",
            "a setting only one side records"
        );
    }
}
