//! Format-aware edits of run checkpoints (`checkpoint.ffck`, formats 2 and 3, layout in the main
//! crate's `src/checkpoint.rs` docs): `magic[8] version:u32 header_len:u32 header(JSON: key,
//! frame, next_id, count, columns [{name, type}], inputs) columns(count values each, f32/u32, in
//! the header's order) checksum:u64` of everything before it: FNV-1a 64 in version 2, the
//! four-lane checksum in version 3 (written here again from its definition, [`lanes64`], so a
//! change to the main crate's is caught, not followed).
//!
//! Raw edits leave the checksum as it is (they must be caught by it); forged edits recompute it so
//! they reach the field validation — the ones that make nonsense state (duplicate ids, ids at or
//! past `next_id`, non-finite values, a frame past the run's end) carry the reason a resume that
//! accepts them is wrong.

use crate::mutate;
use crate::rng::Rng;
use serde_json::Value;

pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The version-3 checksum (`fireflakes_base::hash::Lanes`), one piece: the bytes zero-padded to
/// 32-byte blocks, lane `i` takes little-endian word `i` of each block (xor, multiply, rotate 29),
/// then the lanes and the length through MurmurHash3's finaliser.
pub fn lanes64(bytes: &[u8]) -> u64 {
    const K: [u64; 4] = [
        0x9e37_79b9_7f4a_7c15,
        0xc2b2_ae3d_27d4_eb4f,
        0x1656_67b1_9e37_79f9,
        0xd6e8_feb8_6659_fd93,
    ];
    let mut s: [u64; 4] = [
        0x4528_21e6_38d0_1377,
        0xbe54_66cf_34e9_0c6c,
        0xc0ac_29b7_c97c_50dd,
        0x3f84_d5b5_b547_0917,
    ];
    let mut padded = bytes.to_vec();
    padded.resize(bytes.len().div_ceil(32) * 32, 0);
    for blk in padded.chunks(32) {
        for (i, lane) in s.iter_mut().enumerate() {
            let mut w = [0u8; 8];
            w.copy_from_slice(&blk[8 * i..8 * i + 8]);
            *lane = (*lane ^ u64::from_le_bytes(w))
                .wrapping_mul(K[i])
                .rotate_left(29);
        }
    }
    let fmix = |mut k: u64| {
        k ^= k >> 33;
        k = k.wrapping_mul(0xff51_afd7_ed55_8ccd);
        k ^= k >> 33;
        k = k.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
        k ^ (k >> 33)
    };
    let len = bytes.len() as u64;
    let x = fmix(s[0] ^ s[1].rotate_left(17) ^ len.wrapping_mul(K[0]));
    let y = fmix(s[2] ^ s[3].rotate_left(41) ^ len.wrapping_mul(K[1]));
    fmix(x ^ y.rotate_left(23))
}

/// The checksum a checkpoint whose version field says `version` carries.
pub fn checksum(version: u32, body: &[u8]) -> u64 {
    if version == 2 {
        fnv1a64(body)
    } else {
        lanes64(body)
    }
}

const MAGIC: &[u8; 8] = b"FFCKPT\0\x01";

#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    pub header: Value,
    /// Byte range of the header JSON.
    pub header_at: (usize, usize),
    /// Columns in file order: name, type (`f32`, `u32`, `u8`) and byte offset of the first value.
    pub columns: Vec<(String, String, usize)>,
    pub n: usize,
    /// Start of the first column.
    pub arrays: usize,
}

impl Layout {
    /// Byte offset of value `i` of column `name`.
    pub fn at(&self, name: &str, i: usize) -> Option<usize> {
        let (_, ty, at) = self.columns.iter().find(|c| c.0 == name)?;
        Some(at + width(ty)? * i)
    }

    /// The names of the `f32` columns.
    pub fn floats(&self) -> Vec<&str> {
        self.columns
            .iter()
            .filter(|c| c.1 == "f32")
            .map(|c| c.0.as_str())
            .collect()
    }
}

/// Bytes per value of a column type.
fn width(ty: &str) -> Option<usize> {
    match ty {
        "f32" | "u32" => Some(4),
        "u8" => Some(1),
        _ => None,
    }
}

pub fn layout(d: &[u8]) -> Option<Layout> {
    if d.len() < 24
        || &d[..8] != MAGIC
        || !matches!(u32::from_le_bytes(d[8..12].try_into().ok()?), 2 | 3)
    {
        return None;
    }
    let hl = u32::from_le_bytes(d[12..16].try_into().ok()?) as usize;
    let header_at = (16, 16usize.checked_add(hl)?);
    let header: Value = serde_json::from_slice(d.get(header_at.0..header_at.1)?).ok()?;
    let n = header["count"].as_u64()? as usize;
    let arrays = header_at.1;
    let mut at = arrays;
    let mut columns = Vec::new();
    for c in header["columns"].as_array()? {
        let (name, ty) = (c["name"].as_str()?, c["type"].as_str()?);
        columns.push((name.to_string(), ty.to_string(), at));
        at = at.checked_add(n.checked_mul(width(ty)?)?)?;
    }
    if at.checked_add(8)? != d.len() {
        return None;
    }
    Some(Layout {
        header,
        header_at,
        columns,
        n,
        arrays,
    })
}

/// Replace the header JSON (fixing `header_len`).
fn set_header(d: &mut Vec<u8>, l: &Layout, h: &Value) {
    let b = serde_json::to_vec(h).unwrap_or_default();
    let hl = b.len() as u32;
    d.splice(l.header_at.0..l.header_at.1, b);
    d[12..16].copy_from_slice(&hl.to_le_bytes());
}

/// Recompute the trailing checksum (the one of the version the file now says).
pub fn reseal(d: &mut [u8]) {
    if d.len() >= 12 {
        let n = d.len() - 8;
        let v = u32::from_le_bytes(d[8..12].try_into().expect("4 bytes"));
        let h = checksum(v, &d[..n]);
        d[n..].copy_from_slice(&h.to_le_bytes());
    }
}

/// Why resuming from the checkpoint `d` must be refused, judged on the file as it finally is
/// (after every edit of a mutant: a later edit can undo an earlier one's reason, as a count of 0
/// drops the duplicated ids), or `None` when this crate cannot tell (exit 0 and exit 2 are both
/// right then). `last_frame`: the last frame of the resumed run. The rules are the binary's
/// (`Checkpoint::from_bytes` and `validate`, the session's frame check), written apart.
pub fn must_refuse(d: &[u8], last_frame: i64) -> Option<String> {
    if d.len() < 24 || &d[..8] != MAGIC {
        return Some("not a checkpoint (shorter than its fixed fields, or no magic)".into());
    }
    let version = u32::from_le_bytes(d[8..12].try_into().ok()?);
    if !matches!(version, 2 | 3) {
        return Some(format!("checkpoint version {version}"));
    }
    let n = d.len() - 8;
    if checksum(version, &d[..n]).to_le_bytes() != d[n..] {
        return Some("checkpoint checksum mismatch".into());
    }
    let l = layout(d)?;
    if let Some(f) = l.header["frame"].as_i64() {
        if f > last_frame {
            return Some(format!(
                "checkpoint frame {f} is past the run's last frame {last_frame}"
            ));
        }
    }
    let u32_at = |o: usize| u32::from_le_bytes(d[o..o + 4].try_into().expect("4 bytes"));
    let mut ids: Vec<u32> = (0..l.n).filter_map(|i| l.at("id", i)).map(u32_at).collect();
    ids.sort_unstable();
    if ids.windows(2).any(|w| w[0] == w[1]) {
        return Some("checkpoint has duplicate flake ids".into());
    }
    if let (Some(&max), Some(next)) = (ids.last(), l.header["next_id"].as_u64()) {
        if max as u64 >= next {
            return Some(format!("checkpoint id {max} is not below next_id {next}"));
        }
    }
    // only finite state means anything; `life` may be +inf (a flake that never dies)
    for name in l.floats() {
        for i in 0..l.n {
            let v = f32::from_bits(u32_at(l.at(name, i)?));
            let life_forever = name == "life" && v == f32::INFINITY;
            if !(v.is_finite() || life_forever) {
                return Some(format!("checkpoint {name}[{i}] = {v}"));
            }
        }
    }
    None
}

/// One edit of the checkpoint `d`, described; `None` when its layout is not understood.
/// Forged edits recompute the checksum; [`must_refuse`] says afterwards what must be refused.
pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>) -> Option<String> {
    let l = layout(d)?;
    let forged = |desc: String, d: &mut Vec<u8>| {
        reseal(d);
        Some(format!("{desc} (checksum recomputed)"))
    };
    let ids: Vec<u32> = (0..l.n)
        .filter_map(|i| l.at("id", i))
        .map(|o| u32::from_le_bytes(d[o..o + 4].try_into().unwrap()))
        .collect();
    let next = l.header["next_id"].as_u64().unwrap_or(0);
    match rng.weighted(&[3, 3, 3, 3, 4, 3, 2, 2]) {
        0 => {
            // raw byte edits: the checksum must catch them
            let n = d.len();
            let bounds = [8, 12, 16, l.header_at.1, l.arrays, n - 8];
            let what = mutate::byte_op(rng, d, (0, n), &bounds);
            Some(format!("checkpoint raw: {what}"))
        }
        1 => {
            let v: i64 = *rng.pick(&[i64::MIN, -1, 0, 1, 2, 3, 4, 100, 1 << 40, i64::MAX]);
            let mut h = l.header.clone();
            h["frame"] = v.into();
            set_header(d, &l, &h);
            forged(format!("checkpoint frame = {v}"), d)
        }
        2 => {
            let max = ids.iter().copied().max();
            let v: u64 = *rng.pick(&[0, 1, max.unwrap_or(0) as u64, u32::MAX as u64]);
            let mut h = l.header.clone();
            h["next_id"] = v.into();
            set_header(d, &l, &h);
            forged(format!("checkpoint next_id = {v}"), d)
        }
        3 if l.n >= 2 && !ids.is_empty() => {
            // duplicate ids, or an id at/after next_id
            if rng.chance(1, 2) {
                let a = l.at("id", 0)?;
                let b = l.at("id", 1 + rng.below_usize(l.n - 1))?;
                let v: [u8; 4] = d[a..a + 4].try_into().unwrap();
                d[b..b + 4].copy_from_slice(&v);
                forged("checkpoint duplicate flake id".into(), d)
            } else {
                let k = rng.below_usize(l.n);
                let v = (next as u32).saturating_add(rng.below(3) as u32);
                let o = l.at("id", k)?;
                d[o..o + 4].copy_from_slice(&v.to_le_bytes());
                forged(format!("checkpoint id[{k}] = {v} (next_id {next})"), d)
            }
        }
        4 if l.n >= 1 && !l.floats().is_empty() => {
            // non-finite or nonsense state in a float column
            let name = rng.pick(&l.floats()).to_string();
            let k = rng.below_usize(l.n);
            let (bits, what) = *rng.pick(&[
                (0x7fc0_0000u32, "NaN"),
                (0x7f80_0000, "+inf"),
                (0xff80_0000, "-inf"),
                (0x7149_f2ca, "1e30"),
                (0xbf80_0000, "-1"),
            ]);
            let o = l.at(&name, k)?;
            d[o..o + 4].copy_from_slice(&bits.to_le_bytes());
            // a finite 1e30 position or a −1 age/life/pscale is left to the run (the flake
            // leaves the domain or dies at once): `must_refuse` judges only non-finite state
            forged(format!("checkpoint {name}[{k}] = {what}"), d)
        }
        5 => {
            // the flake count: with or without matching bytes
            let v: u64 = *rng.pick(&[0, 1, l.n as u64 + 1, u32::MAX as u64, u64::MAX]);
            let mut h = l.header.clone();
            h["count"] = v.into();
            if v == 0 {
                d.drain(l.arrays..d.len() - 8);
            }
            set_header(d, &l, &h);
            forged(format!("checkpoint count = {v}"), d)
        }
        6 => {
            // the header itself: its length, or special numbers inside it
            if rng.chance(1, 2) {
                let (b, v) =
                    mutate::interesting_bytes(rng, 4, (l.header_at.1 - l.header_at.0) as u64);
                d[12..16].copy_from_slice(&b);
                forged(format!("checkpoint header length = {v}"), d)
            } else {
                let mut hb = d[l.header_at.0..l.header_at.1].to_vec();
                let what = mutate::special_numbers(rng, &mut hb, 0);
                let hl = hb.len() as u32;
                d.splice(l.header_at.0..l.header_at.1, hb);
                d[12..16].copy_from_slice(&hl.to_le_bytes());
                forged(format!("checkpoint header {what}"), d)
            }
        }
        _ => {
            // 2: a valid older file (its checksum recomputed for it); the others are refused
            let v: u32 = *rng.pick(&[0, 1, 2, 4, u32::MAX]);
            d[8..12].copy_from_slice(&v.to_le_bytes());
            forged(format!("checkpoint version = {v}"), d)
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn tiny(n: usize) -> Vec<u8> {
        let cols = [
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
            "id",
        ];
        let header = serde_json::json!({
            "key": {"k": 1}, "frame": 2, "next_id": n, "count": n,
            "columns": cols.iter().map(|c| serde_json::json!({"name": c, "type": if *c == "id" { "u32" } else { "f32" }})).collect::<Vec<_>>(),
            "inputs": [],
        });
        let hb = serde_json::to_vec(&header).unwrap();
        let mut d = MAGIC.to_vec();
        d.extend_from_slice(&3u32.to_le_bytes());
        d.extend_from_slice(&(hb.len() as u32).to_le_bytes());
        d.extend_from_slice(&hb);
        for c in 0..10 {
            for i in 0..n {
                d.extend_from_slice(&((c * 10 + i) as f32).to_le_bytes());
            }
        }
        for i in 0..n {
            d.extend_from_slice(&(i as u32).to_le_bytes());
        }
        d.extend_from_slice(&[0; 8]);
        reseal(&mut d);
        d
    }

    /// This crate's own version-3 checksum gives the values `fireflakes_base::hash`'s
    /// `known_answers` pins (the two are written apart; a forged checkpoint must carry the
    /// binary's checksum to reach its field checks).
    #[test]
    fn the_version_3_checksum_is_the_main_crates() {
        let bytes: Vec<u8> = (0..1000usize).map(|i| (i * 131 + 7) as u8).collect();
        let got = [
            lanes64(b""),
            lanes64(b"a"),
            lanes64(b"fireflakes checkpoint"),
            lanes64(&bytes),
        ];
        let want: [u64; 4] = [
            0xca8e_7bfc_3239_bf5d,
            0x94d3_c55d_2d14_f68a,
            0xd15a_f49d_943c_d7b9,
            0xd037_27fd_f197_3ae0,
        ];
        assert_eq!(got, want, "{got:#018x?}");
    }

    /// A run's default (ember) checkpoint: the spin columns after `id` and the one-byte `state`
    /// column last. Its layout was not understood (every column taken as 4 bytes), so every
    /// format-aware edit fell back to raw bytes and no forged checkpoint was tried.
    pub(crate) fn tiny_ember(n: usize) -> Vec<u8> {
        let d = tiny(n);
        let hl = u32::from_le_bytes(d[12..16].try_into().unwrap()) as usize;
        let mut h: Value = serde_json::from_slice(&d[16..16 + hl]).unwrap();
        let cols = h["columns"].as_array_mut().unwrap();
        for c in ["qx", "qy", "qz", "qw", "wx", "wy", "wz"] {
            cols.push(serde_json::json!({"name": c, "type": "f32"}));
        }
        cols.push(serde_json::json!({"name": "state", "type": "u8"}));
        let hb = serde_json::to_vec(&h).unwrap();
        let mut e = d[..12].to_vec();
        e.extend_from_slice(&(hb.len() as u32).to_le_bytes());
        e.extend_from_slice(&hb);
        e.extend_from_slice(&d[16 + hl..d.len() - 8]);
        // unit orientations (qw = 1), no spin
        for c in 0..7 {
            let v: f32 = if c == 3 { 1.0 } else { 0.0 };
            for _ in 0..n {
                e.extend_from_slice(&v.to_le_bytes());
            }
        }
        e.extend((0..n).map(|i| (i % 3) as u8));
        e.extend_from_slice(&[0; 8]);
        reseal(&mut e);
        e
    }

    #[test]
    fn an_ember_checkpoint_is_laid_out_by_column_type() {
        let n = 3;
        let d = tiny_ember(n);
        let l = layout(&d).expect("the ember checkpoint's layout");
        let arrays = l.arrays;
        assert_eq!(l.at("px", 2), Some(arrays + 8));
        assert_eq!(l.at("id", 1), Some(arrays + 4 * (10 * n + 1)));
        assert_eq!(l.at("qx", 0), Some(arrays + 4 * 11 * n));
        assert_eq!(l.at("state", 2), Some(arrays + 4 * 18 * n + 2));
        assert_eq!(d[l.at("state", 2).unwrap()], 2);
        assert_eq!(l.at("state", 2).unwrap() + 1 + 8, d.len());
        let floats = l.floats();
        assert_eq!(floats.len(), 17);
        assert!(!floats.contains(&"id") && !floats.contains(&"state"));
        // the format-aware edits run on it: forged files among them
        let forged = (0..200)
            .filter(|&s| {
                let mut m = d.clone();
                mutate(&mut Rng::new(s), &mut m)
                    .unwrap()
                    .ends_with("(checksum recomputed)")
            })
            .count();
        assert!(forged > 100, "{forged}");
    }

    #[test]
    fn layout_and_forgery() {
        let d = tiny(3);
        let l = layout(&d).unwrap();
        assert_eq!(l.n, 3);
        assert_eq!(l.header["frame"], 2);
        assert_eq!(l.at("id", 1), Some(l.arrays + 4 * (10 * 3 + 1)));
        let mut refused = 0;
        for s in 0..200 {
            let mut r = Rng::new(s);
            let mut m = d.clone();
            let desc = mutate(&mut r, &mut m).unwrap();
            if desc.ends_with("(checksum recomputed)") {
                let n = m.len() - 8;
                let v = u32::from_le_bytes(m[8..12].try_into().unwrap());
                assert_eq!(checksum(v, &m[..n]).to_le_bytes(), m[n..], "{desc}");
            }
            refused += must_refuse(&m, 3).is_some() as usize;
        }
        assert!(refused > 20, "{refused}");
    }

    /// What must be refused is judged on the final file: each rule, and a later edit that
    /// takes an earlier one's reason away (fuzz seed 30: duplicated ids, then a count of 0 that
    /// drops every flake, was expected refused and rightly resumed).
    #[test]
    fn must_refuse_judges_the_final_file() {
        let d = tiny_ember(3);
        let l = layout(&d).unwrap();
        assert_eq!(must_refuse(&d, 3), None);
        assert_eq!(
            must_refuse(&d, 1).as_deref(),
            Some("checkpoint frame 2 is past the run's last frame 1")
        );
        let set = |name: &str, i: usize, bits: u32| {
            let mut m = d.clone();
            let o = l.at(name, i).unwrap();
            m[o..o + 4].copy_from_slice(&bits.to_le_bytes());
            reseal(&mut m);
            m
        };
        let nan = f32::NAN.to_bits();
        assert_eq!(
            must_refuse(&set("qw", 1, nan), 3).as_deref(),
            Some("checkpoint qw[1] = NaN")
        );
        assert_eq!(
            must_refuse(&set("wy", 2, f32::NEG_INFINITY.to_bits()), 3).as_deref(),
            Some("checkpoint wy[2] = -inf")
        );
        assert_eq!(
            must_refuse(&set("life", 0, f32::INFINITY.to_bits()), 3),
            None
        );
        assert!(must_refuse(&set("life", 0, nan), 3).is_some());
        let dup = set("id", 2, 0);
        assert_eq!(
            must_refuse(&dup, 3).as_deref(),
            Some("checkpoint has duplicate flake ids")
        );
        assert_eq!(
            must_refuse(&set("id", 1, 3), 3).as_deref(),
            Some("checkpoint id 3 is not below next_id 3")
        );
        // the raw bytes changed under a valid checksum's feet; an unknown version
        let mut raw = d.clone();
        raw[l.at("px", 0).unwrap()] ^= 1;
        assert_eq!(
            must_refuse(&raw, 3).as_deref(),
            Some("checkpoint checksum mismatch")
        );
        let mut v4 = d.clone();
        v4[8..12].copy_from_slice(&4u32.to_le_bytes());
        reseal(&mut v4);
        assert_eq!(must_refuse(&v4, 3).as_deref(), Some("checkpoint version 4"));
        let mut v2 = d.clone();
        v2[8..12].copy_from_slice(&2u32.to_le_bytes());
        reseal(&mut v2);
        assert_eq!(must_refuse(&v2, 3), None);
        assert!(must_refuse(&d[..20], 3).is_some());
        // duplicated ids, then every flake dropped: nothing left to refuse
        let l2 = layout(&dup).unwrap();
        let mut none = dup[..l2.arrays].to_vec();
        none.extend_from_slice(&[0; 8]);
        let hl = u32::from_le_bytes(none[12..16].try_into().unwrap()) as usize;
        let mut h: Value = serde_json::from_slice(&none[16..16 + hl]).unwrap();
        h["count"] = 0.into();
        set_header(&mut none, &l2, &h);
        reseal(&mut none);
        assert_eq!(layout(&none).unwrap().n, 0);
        assert_eq!(must_refuse(&none, 3), None);
    }
}
