//! Writing dense grids (fire frames, test fixtures).

use super::*;
use crate::base::hash::{block, fmix64, K};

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

pub(super) fn flat(m: &[[f64; 4]; 4]) -> [f64; 16] {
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

/// Where OpenVDB's header puts the file's UUID (36 ASCII characters after the 8-byte magic,
/// the u32 file version, the two u32 library version numbers and the grid-offsets flag; file
/// versions 222 and later, which is all OpenVDB 10 writes).
pub const UUID_AT: usize = 21;
const UUID_LEN: usize = 36;

/// A UUID for a .vdb file derived from its content (every byte but the UUID field): identical
/// grids and metadata give identical files, any difference gives a different UUID (OpenVDB
/// writes a random one per write, which made every output differ between identical runs).
/// Formatted like a version-8 ("custom") RFC 9562 UUID: 128 bits of a four-lane multiply–rotate
/// hash over the little-endian 8-byte words of `head` and of `tail` (each zero-padded to 32
/// bytes), with both lengths, through the MurmurHash3 finaliser; version nibble 8, variant bits
/// 10. Not cryptographic (it names a file, it does not authenticate one). The lanes are
/// independent, so it runs at several bytes per cycle: the byte-serial FNV-1a it replaced took
/// 16 % of a 1M-point VDB write (two passes over 34 MB at one byte per 4 cycles).
#[cfg(test)]
pub fn content_uuid(head: &[u8], tail: &[u8]) -> [u8; UUID_LEN] {
    let mut h = ContentHash::new(head);
    h.tail(tail);
    h.uuid()
}

/// [`content_uuid`] over a tail given in pieces (a file read back in chunks): every piece but
/// the last a whole number of 32-byte blocks.
pub struct ContentHash {
    s: [u64; 4],
    mid: [u64; 4],
    head: u64,
    tail: u64,
    /// A piece that was not whole blocks has been absorbed (zero-padded): it must be the last.
    ended: bool,
}

impl ContentHash {
    /// The hash with the bytes before the UUID field absorbed.
    pub fn new(head: &[u8]) -> ContentHash {
        let mut h = ContentHash {
            s: [
                0x243f_6a88_85a3_08d3u64,
                0x1319_8a2e_0370_7344,
                0xa409_3822_299f_31d0,
                0x082e_fa98_ec4e_6c89,
            ],
            mid: [0; 4],
            head: head.len() as u64,
            tail: 0,
            ended: false,
        };
        h.absorb(head);
        h.mid = h.s;
        h.ended = false;
        h
    }

    /// The next piece of the bytes after the UUID field.
    pub fn tail(&mut self, piece: &[u8]) {
        assert!(
            !self.ended,
            "ContentHash: a piece after one that was not whole 32-byte blocks"
        );
        self.tail += piece.len() as u64;
        self.absorb(piece);
    }

    fn absorb(&mut self, data: &[u8]) {
        let mut chunks = data.chunks_exact(32);
        for c in &mut chunks {
            block(&mut self.s, c.try_into().expect("32 bytes"));
        }
        let r = chunks.remainder();
        if !r.is_empty() {
            let mut b = [0u8; 32];
            b[..r.len()].copy_from_slice(r);
            block(&mut self.s, &b);
            self.ended = true;
        }
    }

    /// The UUID's 36 ASCII characters.
    pub fn uuid(&self) -> [u8; UUID_LEN] {
        let fmix = fmix64;
        let (s, mid, k) = (&self.s, &self.mid, &K);
        // the lengths (the zero padding of a partial block is not content) and where head ends
        let (lh, lt) = (self.head, self.tail);
        let x = fmix(s[0] ^ s[1].rotate_left(17) ^ lh.wrapping_mul(k[0]) ^ mid[2]);
        let y = fmix(s[2] ^ s[3].rotate_left(41) ^ lt.wrapping_mul(k[1]) ^ mid[3]);
        let hi = fmix(x ^ y.rotate_left(23) ^ s[3]);
        let lo = fmix(y ^ x.rotate_left(47) ^ s[1]);
        let mut bytes = [0u8; 16];
        bytes[..8].copy_from_slice(&hi.to_be_bytes());
        bytes[8..].copy_from_slice(&lo.to_be_bytes());
        bytes[6] = (bytes[6] & 0x0f) | 0x80;
        bytes[8] = (bytes[8] & 0x3f) | 0x80;
        let hex = b"0123456789abcdef";
        let mut out = [0u8; UUID_LEN];
        let mut k = 0;
        for (i, b) in bytes.iter().enumerate() {
            if matches!(i, 4 | 6 | 8 | 10) {
                out[k] = b'-';
                k += 1;
            }
            out[k] = hex[(b >> 4) as usize];
            out[k + 1] = hex[(b & 15) as usize];
            k += 2;
        }
        out
    }
}

/// The read-back of [`finish`]: the tail of the file in pieces of this many bytes (whole
/// 32-byte blocks) into [`ContentHash`].
const READ_BACK: usize = 1 << 20;

/// Give the encoded file of `len` bytes on `file` its content UUID: check OpenVDB's UUID field,
/// hash the rest read back in pieces (from the page cache: the file was just written), write
/// the UUID over the field.
fn stamp_content_uuid(path: &Path, file: &std::fs::File, len: u64) -> Result<()> {
    use std::os::unix::fs::FileExt;
    let io = |e| Error::io(path, e);
    let mut head = [0u8; UUID_AT + UUID_LEN];
    let whole = len >= head.len() as u64;
    if whole {
        file.read_exact_at(&mut head, 0).map_err(io)?;
    }
    if !whole || !head[UUID_AT..].iter().all(|c| c.is_ascii_graphic()) {
        return Err(Error::invalid(
            path,
            "OpenVDB wrote a header without a 36-character UUID (internal error)",
        ));
    }
    let mut h = ContentHash::new(&head[..UUID_AT]);
    let mut buf = vec![0u8; READ_BACK];
    let mut at = head.len() as u64;
    while at < len {
        let n = READ_BACK.min((len - at) as usize);
        file.read_exact_at(&mut buf[..n], at).map_err(io)?;
        h.tail(&buf[..n]);
        at += n as u64;
    }
    file.write_all_at(&h.uuid(), UUID_AT as u64).map_err(io)
}

/// Encode the assembled grids straight into the temporary file of an atomic write, give it its
/// content UUID and commit it (checked writes, length check, fsync, rename, directory fsync: a
/// full disk is an error and leaves nothing under `path`). The file is never held in memory
/// whole: beside the grids, the writer holds 1 MiB of output buffer and 1 MiB of read-back.
pub(super) fn finish(
    path: &Path,
    mut w: cxx::UniquePtr<ffi::VdbWriter>,
    meta: &[(String, MetaValue)],
) -> Result<()> {
    use std::os::fd::AsRawFd;
    atomic::write_file_with(path, |file| {
        let len = {
            let _g = vdb_shared();
            ffi::writer_encode_fd(
                w.pin_mut(),
                &path.to_string_lossy(),
                &meta_in(meta),
                file.as_raw_fd(),
            )
            .map_err(|e| map_err(path, e))?
        };
        // the grids are not needed for the read-back
        drop(w);
        stamp_content_uuid(path, file, len)?;
        Ok(len)
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    fn text(u: &[u8; UUID_LEN]) -> String {
        String::from_utf8(u.to_vec()).unwrap()
    }

    /// The same content gives the same UUID; one bit changed anywhere (in the whole blocks, the
    /// zero-padded last block, head or tail), a byte moved across the head/tail boundary, or a
    /// zero byte appended (what the padding would hide) gives another; every UUID has the
    /// RFC 9562 shape with version 8 and variant 10.
    #[test]
    fn content_uuids_follow_every_byte() {
        let mut r = 0x2545_f491_4f6c_dd1du64;
        let data: Vec<u8> = (0..301)
            .map(|_| {
                r ^= r << 13;
                r ^= r >> 7;
                r ^= r << 17;
                r as u8
            })
            .collect();
        let (head, tail) = data.split_at(UUID_AT);
        let base = content_uuid(head, tail);
        assert_eq!(base, content_uuid(head, tail));
        let t = text(&base);
        assert_eq!(t.len(), 36);
        for (i, c) in t.chars().enumerate() {
            if matches!(i, 8 | 13 | 18 | 23) {
                assert_eq!(c, '-', "{t}");
            } else {
                assert!(c.is_ascii_hexdigit() && !c.is_ascii_uppercase(), "{t}");
            }
        }
        assert_eq!(&t[14..15], "8", "{t}");
        assert!("89ab".contains(&t[19..20]), "{t}");
        let mut seen = std::collections::HashSet::new();
        seen.insert(base);
        for at in 0..data.len() {
            for bit in [0u8, 3, 7] {
                let mut d = data.clone();
                d[at] ^= 1 << bit;
                let (h, t) = d.split_at(UUID_AT);
                assert!(seen.insert(content_uuid(h, t)), "byte {at} bit {bit}");
            }
        }
        // the same bytes split elsewhere, and zeros appended to either part
        for cut in [0, 1, UUID_AT - 1, UUID_AT + 1, 32, 64, data.len()] {
            let (h, t) = data.split_at(cut);
            assert!(seen.insert(content_uuid(h, t)), "cut {cut}");
        }
        let mut h0 = head.to_vec();
        h0.push(0);
        assert!(seen.insert(content_uuid(&h0, tail)));
        let mut t0 = tail.to_vec();
        t0.push(0);
        assert!(seen.insert(content_uuid(head, &t0)));
        assert!(seen.insert(content_uuid(&[], &[])));
    }

    /// The read-back's hash: a tail given in whole-block pieces (the last one any length) gives
    /// the one-shot UUID, for every split; a piece after a partial one is refused (its zero
    /// padding would be hashed as content).
    #[test]
    fn content_hash_in_pieces_is_the_one_shot_uuid() {
        let data: Vec<u8> = (0..3000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        let (head, tail) = data.split_at(UUID_AT);
        let whole = content_uuid(head, tail);
        for piece in [32, 64, 96, 1024, 2944] {
            let mut h = ContentHash::new(head);
            for p in tail.chunks(piece) {
                h.tail(p);
            }
            assert_eq!(h.uuid(), whole, "pieces of {piece}");
        }
        let mut h = ContentHash::new(head);
        h.tail(&[]);
        h.tail(tail);
        assert_eq!(h.uuid(), whole, "an empty piece first");
        let partial = std::panic::catch_unwind(|| {
            let mut h = ContentHash::new(head);
            h.tail(&tail[..33]);
            h.tail(&tail[33..]);
        });
        assert!(partial.is_err(), "a piece after a partial one was taken");
    }
}
