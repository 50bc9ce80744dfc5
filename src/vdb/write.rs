//! Writing dense grids (fire frames, test fixtures).

use super::*;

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
/// Formatted like a version-8 ("custom") RFC 9562 UUID: two FNV-1a 64 hashes with different
/// offsets, version nibble 8, variant bits 10.
pub fn content_uuid(head: &[u8], tail: &[u8]) -> [u8; UUID_LEN] {
    let fnv = |seed: u64| {
        let mut h = seed;
        for &b in head.iter().chain(tail) {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    };
    let mut bytes = [0u8; 16];
    bytes[..8].copy_from_slice(&fnv(0xcbf2_9ce4_8422_2325).to_be_bytes());
    bytes[8..].copy_from_slice(&fnv(0x6c62_272e_07bb_0142).to_be_bytes());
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

/// Encode the assembled grids in memory, give the file its content UUID and write it
/// atomically (checked writes, length check, fsync, rename, directory fsync: a full disk is an
/// error and leaves nothing under `path`).
pub(super) fn finish(
    path: &Path,
    mut w: cxx::UniquePtr<ffi::VdbWriter>,
    meta: &[(String, MetaValue)],
) -> Result<()> {
    let bytes = {
        let _g = vdb_shared();
        ffi::writer_encode(w.pin_mut(), &path.to_string_lossy(), &meta_in(meta))
            .map_err(|e| map_err(path, e))?
    };
    let b = bytes.as_bytes();
    if b.len() < UUID_AT + UUID_LEN
        || !b[UUID_AT..UUID_AT + UUID_LEN]
            .iter()
            .all(|c| c.is_ascii_graphic())
    {
        return Err(Error::invalid(
            path,
            "OpenVDB wrote a header without a 36-character UUID (internal error)",
        ));
    }
    let (head, rest) = b.split_at(UUID_AT);
    let tail = &rest[UUID_LEN..];
    let uuid = content_uuid(head, tail);
    atomic::write_pieces(path, &[head, &uuid, tail])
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
