//! Format-aware edits of run checkpoints (`checkpoint.ffck`, layout in the main crate's
//! `src/checkpoint.rs` docs): `magic[8] version:u32 key_len:u32 key frame:i64 next_id:u32
//! count:u64 px py pz vx vy vz temperature age life pscale:[f32; count] id:[u32; count]
//! checksum:u64` (FNV-1a 64 of everything before it).
//!
//! Raw edits leave the checksum as it is (they must be caught by it); forged edits recompute it so
//! they reach the field validation — the ones that make nonsense state (duplicate ids, ids at or
//! past `next_id`, non-finite values, a frame past the run's end) carry the reason a resume that
//! accepts them is wrong.

use crate::mutate;
use crate::rng::Rng;

pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub key: (usize, usize),
    pub frame: usize,
    pub next_id: usize,
    pub count: usize,
    pub n: usize,
    /// Start of the first array (px).
    pub arrays: usize,
}

pub fn layout(d: &[u8]) -> Option<Layout> {
    if d.len() < 44 || &d[..8] != b"FFCKPT\0\x01" {
        return None;
    }
    let kl = u32::from_le_bytes(d[12..16].try_into().ok()?) as usize;
    let key = (16, 16 + kl);
    let frame = key.1;
    let next_id = frame + 8;
    let count = next_id + 4;
    let n = u64::from_le_bytes(d.get(count..count + 8)?.try_into().ok()?) as usize;
    let arrays = count + 8;
    if arrays.checked_add(n.checked_mul(44)?)?.checked_add(8)? != d.len() {
        return None;
    }
    Some(Layout {
        key,
        frame,
        next_id,
        count,
        n,
        arrays,
    })
}

/// Recompute the trailing checksum.
pub fn reseal(d: &mut [u8]) {
    if d.len() >= 8 {
        let n = d.len() - 8;
        let h = fnv1a64(&d[..n]);
        d[n..].copy_from_slice(&h.to_le_bytes());
    }
}

pub struct Edit {
    pub desc: String,
    pub refuse: Option<String>,
}

/// Array index of each column in the file.
const COLUMNS: [&str; 11] = [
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

/// `last_frame`: the last frame of the resumed run (a checkpoint frame past it is nonsense).
pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>, last_frame: i64) -> Option<Edit> {
    let l = layout(d)?;
    let col = |c: usize, i: usize| l.arrays + 4 * (c * l.n + i);
    let forged = |desc: String, refuse: Option<String>, d: &mut Vec<u8>| {
        reseal(d);
        Some(Edit {
            desc: format!("{desc} (checksum recomputed)"),
            refuse,
        })
    };
    match rng.weighted(&[3, 3, 3, 3, 4, 3, 2, 2]) {
        0 => {
            // raw byte edits: the checksum must catch them
            let n = d.len();
            let bounds = [8, 12, 16, l.frame, l.next_id, l.count, l.arrays, n - 8];
            let what = mutate::byte_op(rng, d, (0, n), &bounds);
            Some(Edit {
                desc: format!("checkpoint raw: {what}"),
                refuse: None,
            })
        }
        1 => {
            let v: i64 = *rng.pick(&[i64::MIN, -1, 0, 1, 2, 3, 4, 100, 1 << 40, i64::MAX]);
            d[l.frame..l.frame + 8].copy_from_slice(&v.to_le_bytes());
            let refuse = (v > last_frame)
                .then(|| format!("checkpoint frame {v} is past the run's last frame {last_frame}"));
            forged(format!("checkpoint frame = {v}"), refuse, d)
        }
        2 => {
            let ids: Vec<u32> = (0..l.n)
                .map(|i| u32::from_le_bytes(d[col(10, i)..col(10, i) + 4].try_into().unwrap()))
                .collect();
            let max = ids.iter().copied().max();
            let v: u32 = *rng.pick(&[0, 1, max.unwrap_or(0), u32::MAX]);
            d[l.next_id..l.next_id + 4].copy_from_slice(&v.to_le_bytes());
            let refuse = max
                .filter(|&m| m >= v)
                .map(|m| format!("checkpoint next_id {v} is not above the largest id {m}"));
            forged(format!("checkpoint next_id = {v}"), refuse, d)
        }
        3 if l.n >= 2 => {
            // duplicate ids, or an id at/after next_id
            let next = u32::from_le_bytes(d[l.next_id..l.next_id + 4].try_into().unwrap());
            if rng.chance(1, 2) {
                let a = col(10, 0);
                let b = col(10, 1 + rng.below_usize(l.n - 1));
                let v: [u8; 4] = d[a..a + 4].try_into().unwrap();
                d[b..b + 4].copy_from_slice(&v);
                forged(
                    "checkpoint duplicate flake id".into(),
                    Some("checkpoint has duplicate flake ids".into()),
                    d,
                )
            } else {
                let k = rng.below_usize(l.n);
                let v = next.saturating_add(rng.below(3) as u32);
                d[col(10, k)..col(10, k) + 4].copy_from_slice(&v.to_le_bytes());
                forged(
                    format!("checkpoint id[{k}] = {v} (next_id {next})"),
                    Some(format!("checkpoint id {v} is not below next_id {next}")),
                    d,
                )
            }
        }
        4 if l.n >= 1 => {
            // non-finite or nonsense state
            let c = rng.below_usize(10);
            let k = rng.below_usize(l.n);
            let (bits, name) = *rng.pick(&[
                (0x7fc0_0000u32, "NaN"),
                (0x7f80_0000, "+inf"),
                (0xff80_0000, "-inf"),
                (0x7149_f2ca, "1e30"),
                (0xbf80_0000, "-1"),
            ]);
            let o = col(c, k);
            d[o..o + 4].copy_from_slice(&bits.to_le_bytes());
            let nonsense = bits & 0x7f80_0000 == 0x7f80_0000
                || (name == "-1" && matches!(COLUMNS[c], "life" | "pscale" | "age"))
                || (name == "1e30" && c < 3);
            let refuse = nonsense.then(|| format!("checkpoint {}[{k}] = {name}", COLUMNS[c]));
            forged(
                format!("checkpoint {}[{k}] = {name}", COLUMNS[c]),
                refuse,
                d,
            )
        }
        5 => {
            // the flake count: with or without matching bytes
            let v: u64 = *rng.pick(&[
                0,
                1,
                l.n as u64 + 1,
                u32::MAX as u64,
                u64::MAX / 44 + 1,
                u64::MAX,
            ]);
            d[l.count..l.count + 8].copy_from_slice(&v.to_le_bytes());
            if v == 0 {
                d.drain(l.arrays..d.len() - 8);
            }
            forged(format!("checkpoint count = {v}"), None, d)
        }
        6 => {
            // the key (run parameters) or its length
            if rng.chance(1, 2) {
                let (b, v) = mutate::interesting_bytes(rng, 4, (l.key.1 - l.key.0) as u64);
                d[12..16].copy_from_slice(&b);
                forged(format!("checkpoint key length = {v}"), None, d)
            } else {
                let mut key = d[l.key.0..l.key.1].to_vec();
                let what = mutate::special_numbers(rng, &mut key, 0);
                let kl = key.len() as u32;
                d.splice(l.key.0..l.key.1, key);
                d[12..16].copy_from_slice(&kl.to_le_bytes());
                forged(format!("checkpoint key {what}"), None, d)
            }
        }
        _ => {
            let v: u32 = *rng.pick(&[0, 2, u32::MAX]);
            d[8..12].copy_from_slice(&v.to_le_bytes());
            forged(format!("checkpoint version = {v}"), None, d)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(n: usize) -> Vec<u8> {
        let key = b"{\"k\":1}";
        let mut d = b"FFCKPT\0\x01".to_vec();
        d.extend_from_slice(&1u32.to_le_bytes());
        d.extend_from_slice(&(key.len() as u32).to_le_bytes());
        d.extend_from_slice(key);
        d.extend_from_slice(&2i64.to_le_bytes());
        d.extend_from_slice(&(n as u32).to_le_bytes());
        d.extend_from_slice(&(n as u64).to_le_bytes());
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

    #[test]
    fn layout_and_forgery() {
        let d = tiny(3);
        let l = layout(&d).unwrap();
        assert_eq!(l.n, 3);
        assert_eq!(l.frame, 23);
        let mut refused = 0;
        for s in 0..200 {
            let mut r = Rng::new(s);
            let mut m = d.clone();
            let e = mutate(&mut r, &mut m, 3).unwrap();
            if e.desc.ends_with("(checksum recomputed)") {
                let n = m.len() - 8;
                assert_eq!(fnv1a64(&m[..n]).to_le_bytes(), m[n..], "{}", e.desc);
            }
            refused += e.refuse.is_some() as usize;
        }
        assert!(refused > 20, "{refused}");
    }
}
