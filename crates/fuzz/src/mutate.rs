//! Format-blind mutation primitives over bytes and text. Every function takes the mutant's own
//! [`Rng`] and returns a short description of what it did (recorded with the mutant, so a
//! reproducer says how it was made).

use crate::rng::Rng;

/// Integers that break size arithmetic: 0, ±1, the ±2³¹ and 2³² edges, 2⁶³, u64::MAX.
pub const INTERESTING_U64: &[u64] = &[
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0x100,
    0x7fff,
    0xffff,
    0x1_0000,
    0x7fff_ffff,
    0x8000_0000,
    0x8000_0001,
    0xffff_fffe,
    0xffff_ffff,
    0x1_0000_0000,
    0x7fff_ffff_ffff_ffff,
    0x8000_0000_0000_0000,
    u64::MAX - 1,
    u64::MAX,
];

/// Number spellings that text readers must refuse or handle: non-finite, overflowing, huge
/// integers, ±2³¹ edges, odd syntax.
pub const SPECIAL_NUMBERS: &[&str] = &[
    "inf",
    "-inf",
    "Infinity",
    "nan",
    "NaN",
    "-nan",
    "1e309",
    "-1e309",
    "1e20",
    "-1e20",
    "3.5e38",
    "1e38",
    "1e-45",
    "1e-320",
    "-0",
    "0",
    "-1",
    "2147483647",
    "2147483648",
    "-2147483648",
    "-2147483649",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "9223372036854775808",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999999999",
    "0x10",
    "1.5.5",
    "1e",
    "--1",
    "",
];

/// A value near the edge of `width` bytes (little endian) for a field of that width.
pub fn interesting_bytes(rng: &mut Rng, width: usize, cur: u64) -> (Vec<u8>, String) {
    let choice = rng.below(10);
    let v: u64 = match choice {
        0 => cur.wrapping_add(1),
        1 => cur.wrapping_sub(1),
        2 => cur.wrapping_mul(2),
        3 => cur / 2,
        4 => cur.wrapping_add(1 + rng.below(4096)),
        _ => *rng.pick(INTERESTING_U64),
    };
    let w = width.min(8);
    let b = v.to_le_bytes();
    let shown = if w >= 8 {
        v
    } else {
        v & ((1u64 << (8 * w)) - 1)
    };
    (b[..w].to_vec(), format!("{shown:#x}"))
}

/// Cut the data at an offset chosen among small offsets, the given boundaries (± 1) and random
/// positions — many distinct truncation points over a run.
pub fn truncate(rng: &mut Rng, d: &mut Vec<u8>, boundaries: &[usize]) -> String {
    let n = d.len();
    if n == 0 {
        return "truncate: empty already".into();
    }
    let at = match rng.below(4) {
        0 => rng.below_usize(n.min(64)),
        1 if !boundaries.is_empty() => {
            let b = *rng.pick(boundaries) as i64 + rng.below(3) as i64 - 1;
            b.clamp(0, n as i64 - 1) as usize
        }
        2 => n - 1 - rng.below_usize(n.min(64)),
        _ => rng.below_usize(n),
    };
    d.truncate(at);
    format!("truncate at {at} of {n}")
}

pub fn flip_bits(rng: &mut Rng, d: &mut [u8], range: (usize, usize)) -> String {
    let (lo, hi) = clamp_range(range, d.len());
    if hi <= lo {
        return "flip: nothing to flip".into();
    }
    let k = rng.small_len(8);
    let mut at = Vec::new();
    for _ in 0..k {
        let p = lo + rng.below_usize(hi - lo);
        let bit = rng.below(8) as u8;
        d[p] ^= 1 << bit;
        at.push(p);
    }
    format!("flip {k} bit(s) at {at:?}")
}

pub fn set_byte(rng: &mut Rng, d: &mut [u8], range: (usize, usize)) -> String {
    let (lo, hi) = clamp_range(range, d.len());
    if hi <= lo {
        return "set byte: nothing".into();
    }
    let p = lo + rng.below_usize(hi - lo);
    let v = *rng.pick(&[
        0u8, 1, 0x7f, 0x80, 0xfe, 0xff, b'\n', b' ', b'"', b'[', b'{',
    ]);
    d[p] = v;
    format!("byte {p} = {v:#04x}")
}

/// Overwrite a little-endian integer of 4 or 8 bytes at a random (or boundary) position.
pub fn overwrite_int(
    rng: &mut Rng,
    d: &mut [u8],
    range: (usize, usize),
    boundaries: &[usize],
) -> String {
    let width = if rng.chance(2, 3) { 4 } else { 8 };
    let (lo, hi) = clamp_range(range, d.len());
    if hi < lo + width {
        return "overwrite int: too short".into();
    }
    let p = if !boundaries.is_empty() && rng.chance(1, 2) {
        (*rng.pick(boundaries)).clamp(lo, hi - width)
    } else {
        lo + rng.below_usize(hi - width - lo + 1)
    };
    let mut cur = [0u8; 8];
    cur[..width].copy_from_slice(&d[p..p + width]);
    let (b, v) = interesting_bytes(rng, width, u64::from_le_bytes(cur));
    d[p..p + width].copy_from_slice(&b);
    format!("u{} at {p} = {v}", width * 8)
}

pub fn delete_chunk(rng: &mut Rng, d: &mut Vec<u8>, range: (usize, usize)) -> String {
    let (lo, hi) = clamp_range(range, d.len());
    if hi <= lo {
        return "delete: nothing".into();
    }
    let at = lo + rng.below_usize(hi - lo);
    let len = rng.small_len((hi - at).min(1 << 16));
    d.drain(at..at + len);
    format!("delete {len} byte(s) at {at}")
}

pub fn duplicate_chunk(rng: &mut Rng, d: &mut Vec<u8>, range: (usize, usize)) -> String {
    let (lo, hi) = clamp_range(range, d.len());
    if hi <= lo {
        return "duplicate: nothing".into();
    }
    let at = lo + rng.below_usize(hi - lo);
    let len = rng.small_len((hi - at).min(1 << 16));
    let chunk = d[at..at + len].to_vec();
    let times = if rng.chance(1, 8) {
        rng.range(2, 64)
    } else {
        1
    };
    let mut ins = Vec::with_capacity(chunk.len() * times);
    for _ in 0..times {
        ins.extend_from_slice(&chunk);
    }
    d.splice(at + len..at + len, ins);
    format!("duplicate {len} byte(s) at {at} ×{times}")
}

pub fn insert_bytes(rng: &mut Rng, d: &mut Vec<u8>, range: (usize, usize)) -> String {
    let (lo, hi) = clamp_range(range, d.len());
    let at = if hi > lo {
        lo + rng.below_usize(hi - lo + 1)
    } else {
        lo.min(d.len())
    };
    let len = rng.small_len(4096);
    let what = rng.below(3);
    let ins: Vec<u8> = (0..len)
        .map(|_| match what {
            0 => 0,
            1 => 0xff,
            _ => rng.next_u64() as u8,
        })
        .collect();
    d.splice(at..at, ins);
    let w = ["zero", "0xff", "random"][what as usize];
    format!("insert {len} {w} byte(s) at {at}")
}

/// One format-blind byte operation inside `range` (the whole file when it is `(0, len)`).
pub fn byte_op(rng: &mut Rng, d: &mut Vec<u8>, range: (usize, usize), bounds: &[usize]) -> String {
    match rng.weighted(&[3, 3, 2, 3, 3, 2, 2]) {
        0 => truncate(rng, d, bounds),
        1 => flip_bits(rng, d, range),
        2 => set_byte(rng, d, range),
        3 => overwrite_int(rng, d, range, bounds),
        4 => delete_chunk(rng, d, range),
        5 => duplicate_chunk(rng, d, range),
        _ => insert_bytes(rng, d, range),
    }
}

fn clamp_range(r: (usize, usize), n: usize) -> (usize, usize) {
    (r.0.min(n), r.1.min(n))
}

/// A number token in a text: byte span.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Span {
    pub start: usize,
    pub end: usize,
}

/// Spans of decimal number tokens (`-12`, `3.5e-4`, `1e309`) and `inf`/`nan` words in `t`.
pub fn number_spans(t: &[u8]) -> Vec<Span> {
    let mut out = Vec::new();
    let mut i = 0;
    let word = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    while i < t.len() {
        let c = t[i];
        let prev_word = i > 0 && (word(t[i - 1]) || t[i - 1] == b'.');
        if !prev_word
            && (c.is_ascii_digit()
                || ((c == b'-' || c == b'+') && i + 1 < t.len() && t[i + 1].is_ascii_digit()))
        {
            let s = i;
            i += 1;
            while i < t.len() && t[i].is_ascii_digit() {
                i += 1;
            }
            if i < t.len() && t[i] == b'.' {
                i += 1;
                while i < t.len() && t[i].is_ascii_digit() {
                    i += 1;
                }
            }
            if i + 1 < t.len() && (t[i] == b'e' || t[i] == b'E') {
                let mut j = i + 1;
                if t[j] == b'-' || t[j] == b'+' {
                    j += 1;
                }
                if j < t.len() && t[j].is_ascii_digit() {
                    while j < t.len() && t[j].is_ascii_digit() {
                        j += 1;
                    }
                    i = j;
                }
            }
            if i < t.len() && word(t[i]) {
                // part of an identifier such as `point3f` or `float32`
                while i < t.len() && word(t[i]) {
                    i += 1;
                }
                continue;
            }
            out.push(Span { start: s, end: i });
            continue;
        }
        if !prev_word {
            for w in [&b"inf"[..], b"nan"] {
                if t[i..].starts_with(w) && !t.get(i + 3).is_some_and(|&b| word(b)) {
                    out.push(Span {
                        start: i,
                        end: i + 3,
                    });
                }
            }
        }
        i += 1;
    }
    out
}

/// Replace one (or a few) number tokens with special numbers.
pub fn special_numbers(rng: &mut Rng, t: &mut Vec<u8>, lo: usize) -> String {
    let spans: Vec<Span> = number_spans(t)
        .into_iter()
        .filter(|s| s.start >= lo)
        .collect();
    if spans.is_empty() {
        return "special number: no number token".into();
    }
    let k = if rng.chance(1, 4) { rng.range(2, 6) } else { 1 };
    let mut chosen: Vec<Span> = (0..k).map(|_| *rng.pick(&spans)).collect();
    chosen.sort_by_key(|s| std::cmp::Reverse(s.start));
    chosen.dedup();
    let mut desc = Vec::new();
    for s in chosen {
        let v = *rng.pick(SPECIAL_NUMBERS);
        let old = String::from_utf8_lossy(&t[s.start..s.end]).into_owned();
        t.splice(s.start..s.end, v.bytes());
        desc.push(format!("{old}→{v:?} at {}", s.start));
    }
    format!("number(s) {}", desc.join(", "))
}

/// Line-level text edits: delete, duplicate, swap with the next, or insert a junk line.
pub fn line_op(rng: &mut Rng, t: &mut Vec<u8>, lo: usize) -> String {
    let starts: Vec<usize> = std::iter::once(0)
        .chain(
            t.iter()
                .enumerate()
                .filter(|(_, &b)| b == b'\n')
                .map(|(i, _)| i + 1),
        )
        .filter(|&s| s >= lo && s < t.len())
        .collect();
    if starts.is_empty() {
        return "line op: no line".into();
    }
    let k = rng.below_usize(starts.len());
    let s = starts[k];
    let e = starts.get(k + 1).copied().unwrap_or(t.len());
    let line = t[s..e].to_vec();
    match rng.below(4) {
        0 => {
            t.drain(s..e);
            format!("delete line at {s}")
        }
        1 => {
            let times = if rng.chance(1, 6) {
                rng.range(2, 1000)
            } else {
                1
            };
            let mut ins = Vec::new();
            for _ in 0..times {
                ins.extend_from_slice(&line);
            }
            t.splice(e..e, ins);
            format!("duplicate line at {s} ×{times}")
        }
        2 if k + 1 < starts.len() => {
            let e2 = starts.get(k + 2).copied().unwrap_or(t.len());
            let next = t[e..e2].to_vec();
            let mut sw = next;
            sw.extend_from_slice(&line);
            t.splice(s..e2, sw);
            format!("swap lines at {s}")
        }
        _ => {
            let junk = *rng.pick(&[
                &b"garbage\n"[..],
                b"\n",
                b"\r\n",
                b"\0\0\0\n",
                b"[[[[[[[[\n",
                b"}}}}\n",
                b"\"unterminated\n",
                b"\xff\xfe\n",
            ]);
            t.splice(s..s, junk.iter().copied());
            format!("insert junk line at {s}")
        }
    }
}

/// Deep nesting: `n` copies of `open` inserted at a random position after `lo`.
pub fn deep_nesting(rng: &mut Rng, t: &mut Vec<u8>, lo: usize, open: u8) -> String {
    let at = if t.len() > lo {
        lo + rng.below_usize(t.len() - lo)
    } else {
        t.len()
    };
    let n = *rng.pick(&[200usize, 10_000, 100_000]);
    t.splice(at..at, std::iter::repeat_n(open, n));
    format!("insert {n} × {:?} at {at}", open as char)
}

/// Replace one occurrence of a word from `from` with a word from `to` (type swaps in text).
pub fn swap_word(rng: &mut Rng, t: &mut Vec<u8>, from: &[&str], to: &[&str]) -> Option<String> {
    let mut hits = Vec::new();
    for w in from {
        let wb = w.as_bytes();
        let mut i = 0;
        while let Some(p) = find(&t[i..], wb) {
            let at = i + p;
            let before_ok = at == 0 || !t[at - 1].is_ascii_alphanumeric();
            let after_ok = t
                .get(at + wb.len())
                .is_none_or(|b| !b.is_ascii_alphanumeric());
            if before_ok && after_ok {
                hits.push((at, wb.len(), *w));
            }
            i = at + 1;
        }
    }
    if hits.is_empty() {
        return None;
    }
    let (at, len, old) = *rng.pick(&hits);
    let new = *rng.pick(to);
    t.splice(at..at + len, new.bytes());
    Some(format!("{old:?}→{new:?} at {at}"))
}

pub fn find(h: &[u8], n: &[u8]) -> Option<usize> {
    if n.is_empty() || h.len() < n.len() {
        return None;
    }
    h.windows(n.len()).position(|w| w == n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn number_spans_find_numbers_not_identifiers() {
        let t = b"point3f[] points = [(1.5, -2e-3, 7)] float32 x 1e309 nan inf2";
        let got: Vec<String> = number_spans(t)
            .iter()
            .map(|s| String::from_utf8_lossy(&t[s.start..s.end]).into_owned())
            .collect();
        assert_eq!(got, ["1.5", "-2e-3", "7", "1e309", "nan"]);
    }

    #[test]
    fn byte_ops_are_deterministic() {
        let base: Vec<u8> = (0..=255u8).cycle().take(5000).collect();
        let run = |seed| {
            let mut r = Rng::new(seed);
            let mut d = base.clone();
            let mut log = Vec::new();
            for _ in 0..5 {
                let n = d.len();
                log.push(byte_op(&mut r, &mut d, (0, n), &[8, 100]));
            }
            (d, log)
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3).0, run(4).0);
    }

    #[test]
    fn truncation_cuts_and_specials_replace() {
        let mut r = Rng::new(9);
        for _ in 0..50 {
            let mut d = vec![1u8; 300];
            truncate(&mut r, &mut d, &[10, 20]);
            assert!(d.len() < 300);
        }
        let mut t = b"a 12 b 3.5".to_vec();
        let desc = special_numbers(&mut r, &mut t, 0);
        assert_ne!(t, b"a 12 b 3.5".to_vec(), "{desc}");
        let mut t = b"property float x\nproperty float y\n".to_vec();
        let d = swap_word(&mut r, &mut t, &["float"], &["double"]).unwrap();
        assert!(String::from_utf8_lossy(&t).contains("double"), "{d}");
    }
}
