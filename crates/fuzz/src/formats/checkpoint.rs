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
    /// Column names in file order.
    pub columns: Vec<String>,
    pub n: usize,
    /// Start of the first column.
    pub arrays: usize,
}

impl Layout {
    /// Byte offset of value `i` of column `name`.
    pub fn at(&self, name: &str, i: usize) -> Option<usize> {
        let c = self.columns.iter().position(|x| x == name)?;
        Some(self.arrays + 4 * (c * self.n + i))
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
    let columns: Vec<String> = header["columns"]
        .as_array()?
        .iter()
        .map(|c| c["name"].as_str().map(str::to_string))
        .collect::<Option<_>>()?;
    let arrays = header_at.1;
    if arrays
        .checked_add(n.checked_mul(4 * columns.len())?)?
        .checked_add(8)?
        != d.len()
    {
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

pub struct Edit {
    pub desc: String,
    pub refuse: Option<String>,
}

/// `last_frame`: the last frame of the resumed run (a checkpoint frame past it is nonsense).
pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>, last_frame: i64) -> Option<Edit> {
    let l = layout(d)?;
    let forged = |desc: String, refuse: Option<String>, d: &mut Vec<u8>| {
        reseal(d);
        Some(Edit {
            desc: format!("{desc} (checksum recomputed)"),
            refuse,
        })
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
            Some(Edit {
                desc: format!("checkpoint raw: {what}"),
                refuse: None,
            })
        }
        1 => {
            let v: i64 = *rng.pick(&[i64::MIN, -1, 0, 1, 2, 3, 4, 100, 1 << 40, i64::MAX]);
            let mut h = l.header.clone();
            h["frame"] = v.into();
            set_header(d, &l, &h);
            let refuse = (v > last_frame)
                .then(|| format!("checkpoint frame {v} is past the run's last frame {last_frame}"));
            forged(format!("checkpoint frame = {v}"), refuse, d)
        }
        2 => {
            let max = ids.iter().copied().max();
            let v: u64 = *rng.pick(&[0, 1, max.unwrap_or(0) as u64, u32::MAX as u64]);
            let mut h = l.header.clone();
            h["next_id"] = v.into();
            set_header(d, &l, &h);
            let refuse = max
                .filter(|&m| m as u64 >= v)
                .map(|m| format!("checkpoint next_id {v} is not above the largest id {m}"));
            forged(format!("checkpoint next_id = {v}"), refuse, d)
        }
        3 if l.n >= 2 && !ids.is_empty() => {
            // duplicate ids, or an id at/after next_id
            if rng.chance(1, 2) {
                let a = l.at("id", 0)?;
                let b = l.at("id", 1 + rng.below_usize(l.n - 1))?;
                let v: [u8; 4] = d[a..a + 4].try_into().unwrap();
                d[b..b + 4].copy_from_slice(&v);
                forged(
                    "checkpoint duplicate flake id".into(),
                    Some("checkpoint has duplicate flake ids".into()),
                    d,
                )
            } else {
                let k = rng.below_usize(l.n);
                let v = (next as u32).saturating_add(rng.below(3) as u32);
                let o = l.at("id", k)?;
                d[o..o + 4].copy_from_slice(&v.to_le_bytes());
                forged(
                    format!("checkpoint id[{k}] = {v} (next_id {next})"),
                    Some(format!("checkpoint id {v} is not below next_id {next}")),
                    d,
                )
            }
        }
        4 if l.n >= 1 => {
            // non-finite or nonsense state in a float column
            let floats: Vec<&String> = l.columns.iter().filter(|c| *c != "id").collect();
            let name = rng.pick(&floats).to_string();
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
            // non-finite state must be refused (`life` may be +inf: a flake that never dies);
            // a finite 1e30 position or a −1 age/life/pscale is left to the run (the flake
            // leaves the domain or dies at once), the checkpoint's validation does not judge it
            let nonsense = bits & 0x7f80_0000 == 0x7f80_0000 && !(name == "life" && what == "+inf");
            let refuse = nonsense.then(|| format!("checkpoint {name}[{k}] = {what}"));
            forged(format!("checkpoint {name}[{k}] = {what}"), refuse, d)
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
            forged(format!("checkpoint count = {v}"), None, d)
        }
        6 => {
            // the header itself: its length, or special numbers inside it
            if rng.chance(1, 2) {
                let (b, v) =
                    mutate::interesting_bytes(rng, 4, (l.header_at.1 - l.header_at.0) as u64);
                d[12..16].copy_from_slice(&b);
                forged(format!("checkpoint header length = {v}"), None, d)
            } else {
                let mut hb = d[l.header_at.0..l.header_at.1].to_vec();
                let what = mutate::special_numbers(rng, &mut hb, 0);
                let hl = hb.len() as u32;
                d.splice(l.header_at.0..l.header_at.1, hb);
                d[12..16].copy_from_slice(&hl.to_le_bytes());
                forged(format!("checkpoint header {what}"), None, d)
            }
        }
        _ => {
            // 2: a valid older file (its checksum recomputed for it); the others are refused
            let v: u32 = *rng.pick(&[0, 1, 2, 4, u32::MAX]);
            d[8..12].copy_from_slice(&v.to_le_bytes());
            forged(format!("checkpoint version = {v}"), None, d)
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
            let e = mutate(&mut r, &mut m, 3).unwrap();
            if e.desc.ends_with("(checksum recomputed)") {
                let n = m.len() - 8;
                let v = u32::from_le_bytes(m[8..12].try_into().unwrap());
                assert_eq!(checksum(v, &m[..n]).to_le_bytes(), m[n..], "{}", e.desc);
            }
            refused += e.refuse.is_some() as usize;
        }
        assert!(refused > 20, "{refused}");
    }
}
