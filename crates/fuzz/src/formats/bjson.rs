//! Format-aware edits of Houdini binary JSON (`.bgeo`): a token scan (written from the format's
//! description: `0x7f NSJb` magic, typed scalars, length markers `<0xf1 | 0xf2 u16 | 0xf4 u32 |
//! 0xf8 u64`, token definitions `0x2b id string`, uniform arrays `0x40 type length data`) records
//! where integers, reals, strings and array headers are; edits then change counts, element types,
//! string tokens (attribute names, storage types), reals (NaN, ∞, 1e20) and nesting.

use crate::rng::Rng;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tok {
    /// An integer scalar: offset of the type byte, payload width.
    Int { at: usize, width: usize },
    /// A real scalar.
    Real { at: usize, width: usize },
    /// A string (token definition or inline): offset of its length marker, payload span.
    Str {
        marker: usize,
        start: usize,
        end: usize,
    },
    /// A uniform array: offset of the element type byte, of the length marker, data span.
    Uniform {
        et: usize,
        marker: usize,
        start: usize,
        end: usize,
        elem: u8,
    },
    /// A container begin byte.
    Begin { at: usize },
    /// A container end byte.
    End { at: usize },
}

fn length(d: &[u8], i: &mut usize) -> Option<u64> {
    let b = *d.get(*i)?;
    *i += 1;
    let mut rd = |n: usize| -> Option<u64> {
        let s = d.get(*i..*i + n)?;
        *i += n;
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(s);
        Some(u64::from_le_bytes(a))
    };
    match b {
        0..=0xf0 => Some(b as u64),
        0xf2 => rd(2),
        0xf4 => rd(4),
        0xf8 => rd(8),
        _ => None,
    }
}

fn width_of(et: u8) -> Option<usize> {
    Some(match et {
        0x11 | 0x21 => 1,
        0x12 | 0x22 | 0x18 => 2,
        0x13 | 0x19 => 4,
        0x14 | 0x1a => 8,
        _ => return None,
    })
}

/// Scan tokens until the data ends or stops making sense.
pub fn scan(d: &[u8]) -> Vec<Tok> {
    let mut out = Vec::new();
    let mut i = if d.starts_with(b"\x7fNSJb") { 5 } else { 0 };
    while i < d.len() && out.len() < 1_000_000 {
        let t = d[i];
        let at = i;
        i += 1;
        match t {
            0x2b => {
                // token definition: id, string
                if length(d, &mut i).is_none() {
                    break;
                }
                let marker = i;
                let Some(n) = length(d, &mut i) else { break };
                let end = i.saturating_add(n as usize);
                if end > d.len() {
                    break;
                }
                out.push(Tok::Str {
                    marker,
                    start: i,
                    end,
                });
                i = end;
            }
            0x2d | 0x26 => {
                if length(d, &mut i).is_none() {
                    break;
                }
            }
            0x27 => {
                let marker = i;
                let Some(n) = length(d, &mut i) else { break };
                let end = i.saturating_add(n as usize);
                if end > d.len() {
                    break;
                }
                out.push(Tok::Str {
                    marker,
                    start: i,
                    end,
                });
                i = end;
            }
            0x11..=0x14 | 0x21 | 0x22 => {
                let w = width_of(t).unwrap();
                out.push(Tok::Int { at, width: w });
                i += w;
            }
            0x18..=0x1a => {
                let w = width_of(t).unwrap();
                out.push(Tok::Real { at, width: w });
                i += w;
            }
            0x10 => i += 1,
            0x40 => {
                let et_at = i;
                let Some(&et) = d.get(i) else { break };
                i += 1;
                let marker = i;
                let Some(n) = length(d, &mut i) else { break };
                let bytes = if et == 0x10 {
                    (n as usize).div_ceil(32).saturating_mul(4)
                } else {
                    let Some(w) = width_of(et) else { break };
                    (n as usize).saturating_mul(w)
                };
                let end = i.saturating_add(bytes);
                if end > d.len() {
                    break;
                }
                out.push(Tok::Uniform {
                    et: et_at,
                    marker,
                    start: i,
                    end,
                    elem: et,
                });
                i = end;
            }
            0x5b | 0x7b => out.push(Tok::Begin { at }),
            0x5d | 0x7d => out.push(Tok::End { at }),
            0x00 | 0x30 | 0x31 | 0x3a | 0x2c => {}
            _ => break,
        }
    }
    out
}

const NAMES: &[&str] = &[
    "P",
    "v",
    "id",
    "pscale",
    "age",
    "life",
    "temperature",
    "Cd",
    "fpreal32",
    "fpreal64",
    "fpreal16",
    "int32",
    "int64",
    "int8",
    "string",
    "numeric",
    "pointcount",
    "vertexcount",
    "primitivecount",
    "size",
    "tuplesize",
    "storage",
    "values",
    "rawpagedata",
    "pagesize",
    "packing",
    "arrays",
    "constantpageflags",
    "attributes",
    "pointattributes",
    "topology",
    "info",
    "fileversion",
    "",
    "Ṕ",
    "P\0",
];

/// Encode a length marker (the shortest form unless `wide`).
fn marker(n: u64, wide: bool) -> Vec<u8> {
    if wide || n > u32::MAX as u64 {
        let mut v = vec![0xf8];
        v.extend_from_slice(&n.to_le_bytes());
        v
    } else if n < 0xf1 {
        vec![n as u8]
    } else if n <= u16::MAX as u64 {
        let mut v = vec![0xf2];
        v.extend_from_slice(&(n as u16).to_le_bytes());
        v
    } else {
        let mut v = vec![0xf4];
        v.extend_from_slice(&(n as u32).to_le_bytes());
        v
    }
}

fn marker_len(d: &[u8], at: usize) -> usize {
    match d.get(at) {
        Some(0xf2) => 3,
        Some(0xf4) => 5,
        Some(0xf8) => 9,
        _ => 1,
    }
}

pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>) -> Option<String> {
    let toks = scan(d);
    let ints: Vec<Tok> = toks
        .iter()
        .copied()
        .filter(|t| matches!(t, Tok::Int { .. }))
        .collect();
    let reals: Vec<Tok> = toks
        .iter()
        .copied()
        .filter(|t| matches!(t, Tok::Real { .. }))
        .collect();
    let strs: Vec<Tok> = toks
        .iter()
        .copied()
        .filter(|t| matches!(t, Tok::Str { .. }))
        .collect();
    let unis: Vec<Tok> = toks
        .iter()
        .copied()
        .filter(|t| matches!(t, Tok::Uniform { .. }))
        .collect();
    let ends: Vec<Tok> = toks
        .iter()
        .copied()
        .filter(|t| matches!(t, Tok::End { .. } | Tok::Begin { .. }))
        .collect();
    match rng.weighted(&[5, 2, 4, 3, 3, 4, 2]) {
        0 => {
            // an integer (pointcount, tuple size, page size…) becomes an edge value, widened to
            // int64 when it needs more bytes
            let Tok::Int { at, width } = *rng.pick_opt(&ints)? else {
                unreachable!()
            };
            let v: i64 = *rng.pick(&[
                0,
                -1,
                1,
                2,
                3,
                4,
                1023,
                1025,
                i32::MAX as i64,
                i32::MIN as i64,
                1 << 32,
                i64::MAX,
                i64::MIN,
                1 << 40,
            ]);
            let mut new = vec![0x14u8];
            new.extend_from_slice(&v.to_le_bytes());
            d.splice(at..at + 1 + width, new);
            Some(format!("bgeo int at {at} = {v}"))
        }
        1 => {
            let Tok::Real { at, width } = *rng.pick_opt(&reals)? else {
                unreachable!()
            };
            let v: f64 = *rng.pick(&[
                f64::NAN,
                f64::INFINITY,
                -f64::INFINITY,
                1e20,
                -1e20,
                1e300,
                0.0,
                -0.0,
                5e-324,
            ]);
            let mut new = vec![0x1au8];
            new.extend_from_slice(&v.to_le_bytes());
            d.splice(at..at + 1 + width, new);
            Some(format!("bgeo real at {at} = {v}"))
        }
        2 => {
            // a string token: an attribute name or a storage type swapped
            let Tok::Str {
                marker: m,
                start,
                end,
            } = *rng.pick_opt(&strs)?
            else {
                unreachable!()
            };
            let old = String::from_utf8_lossy(&d[start..end]).into_owned();
            let new = *rng.pick(NAMES);
            let mut rep = marker(new.len() as u64, false);
            rep.extend_from_slice(new.as_bytes());
            d.splice(m..end, rep);
            Some(format!("bgeo string {old:?} → {new:?}"))
        }
        3 => {
            // a uniform array's element type changes (fpreal32 data read as int8, fpreal64…)
            let Tok::Uniform { et, elem, .. } = *rng.pick_opt(&unis)? else {
                unreachable!()
            };
            let new = *rng.pick(&[
                0x10u8, 0x11, 0x12, 0x13, 0x14, 0x18, 0x19, 0x1a, 0x21, 0x22, 0x27, 0x40, 0x00,
            ]);
            d[et] = new;
            Some(format!("bgeo uniform array type {elem:#04x} → {new:#04x}"))
        }
        4 => {
            // a uniform array's length lies
            let Tok::Uniform {
                marker: m,
                start,
                end,
                elem,
                ..
            } = *rng.pick_opt(&unis)?
            else {
                unreachable!()
            };
            let w = width_of(elem).unwrap_or(4) as u64;
            let n = (end - start) as u64 / w.max(1);
            let v = *rng.pick(&[
                0u64,
                n.saturating_sub(1),
                n + 1,
                n * 2,
                u32::MAX as u64,
                1 << 40,
                u64::MAX / w.max(1),
                u64::MAX,
            ]);
            let ml = marker_len(d, m);
            d.splice(m..m + ml, marker(v, rng.chance(1, 3)));
            Some(format!("bgeo uniform array length {n} → {v}"))
        }
        5 => {
            // values inside a float array: NaN, ∞, 1e20 (positions, velocities, temperatures)
            let fl: Vec<Tok> = unis
                .iter()
                .copied()
                .filter(|t| matches!(t, Tok::Uniform { elem: 0x19, .. }))
                .collect();
            let Tok::Uniform { start, end, .. } = *rng.pick_opt(&fl)? else {
                unreachable!()
            };
            let n = (end - start) / 4;
            if n == 0 {
                return None;
            }
            let k = rng.range(1, 4.min(n));
            let bits = *rng.pick(&[
                0x7fc0_0000u32,
                0x7f80_0000,
                0xff80_0000,
                0x60ad_78ec,
                0x7f7f_ffff,
            ]);
            let mut at = Vec::new();
            for _ in 0..k {
                let e = rng.below_usize(n);
                d[start + 4 * e..start + 4 * e + 4].copy_from_slice(&bits.to_le_bytes());
                at.push(e);
            }
            Some(format!("bgeo float array values {at:?} = {bits:#x}"))
        }
        _ => {
            // nesting: a removed or doubled container byte, or deep nesting
            match rng.below(3) {
                0 => {
                    let t = *rng.pick_opt(&ends)?;
                    let (Tok::End { at } | Tok::Begin { at }) = t else {
                        unreachable!()
                    };
                    d.remove(at);
                    Some(format!("bgeo remove container byte at {at}"))
                }
                1 => {
                    let t = *rng.pick_opt(&ends)?;
                    let (Tok::End { at } | Tok::Begin { at }) = t else {
                        unreachable!()
                    };
                    let b = d[at];
                    d.insert(at, b);
                    Some(format!("bgeo double container byte at {at}"))
                }
                _ => {
                    let at = 5.min(d.len()) + rng.below_usize(d.len().saturating_sub(5));
                    let n = *rng.pick(&[200usize, 100_000]);
                    d.splice(at..at, std::iter::repeat_n(0x5b, n));
                    Some(format!("bgeo {n} array opens at {at}"))
                }
            }
        }
    }
}

/// Token boundaries (truncation points).
pub fn boundaries(d: &[u8]) -> Vec<usize> {
    scan(d)
        .iter()
        .map(|t| match *t {
            Tok::Int { at, .. } | Tok::Real { at, .. } | Tok::Begin { at } | Tok::End { at } => at,
            Tok::Str { marker, .. } => marker,
            Tok::Uniform { start, .. } => start,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_a_small_document() {
        // {"pointcount": 3, "P": <uniform fpreal32 × 3>}
        let mut d = b"\x7fNSJb".to_vec();
        d.push(0x7b);
        d.extend_from_slice(&[0x2b, 0, 10]);
        d.extend_from_slice(b"pointcount");
        d.extend_from_slice(&[0x26, 0, 0x11, 3]);
        d.extend_from_slice(&[0x27, 1, b'P']);
        d.extend_from_slice(&[0x40, 0x19, 3]);
        d.extend_from_slice(&[0u8; 12]);
        d.push(0x7d);
        let t = scan(&d);
        assert_eq!(t.len(), 6, "{t:?}");
        assert_eq!(t[2], Tok::Int { at: 21, width: 1 });
        assert!(matches!(
            t[4],
            Tok::Uniform {
                elem: 0x19,
                start: 29,
                end: 41,
                ..
            }
        ));
        assert_eq!(marker(300, false), vec![0xf2, 0x2c, 0x01]);
    }
}
