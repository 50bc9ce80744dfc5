//! Format-aware edits of the text caches: Houdini ASCII JSON geometry (`.geo`) and USD ASCII
//! (`.usda`) — numbers, counts, type names, strings, brackets, nesting, lines.

use crate::mutate::{self, find};
use crate::rng::Rng;

const GEO_STRINGS: &[&str] = &[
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
    "int32",
    "int64",
    "string",
    "numeric",
    "pointcount",
    "vertexcount",
    "size",
    "tuplesize",
    "storage",
    "values",
    "tuples",
    "arrays",
    "rawpagedata",
    "",
    "\\u0000",
    "P\\\"",
];

/// Spans of JSON strings (inside the quotes).
fn json_strings(t: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < t.len() {
        if t[i] == b'"' {
            let s = i + 1;
            let mut j = s;
            while j < t.len() && t[j] != b'"' {
                if t[j] == b'\\' {
                    j += 1;
                }
                j += 1;
            }
            if j >= t.len() {
                break;
            }
            out.push((s, j));
            i = j + 1;
        } else {
            i += 1;
        }
    }
    out
}

/// The number right after the first occurrence of `"key"` (its span).
fn number_after(t: &[u8], key: &[u8]) -> Option<mutate::Span> {
    let p = find(t, key)?;
    mutate::number_spans(&t[p..]).first().map(|s| mutate::Span {
        start: s.start + p,
        end: s.end + p,
    })
}

fn bracket_op(rng: &mut Rng, t: &mut Vec<u8>, set: &[u8]) -> Option<String> {
    let pos: Vec<usize> = t
        .iter()
        .enumerate()
        .filter(|(_, b)| set.contains(b))
        .map(|(i, _)| i)
        .collect();
    let at = *rng.pick_opt(&pos)?;
    let b = t[at];
    if rng.chance(1, 2) {
        t.remove(at);
        Some(format!("remove {:?} at {at}", b as char))
    } else {
        t.insert(at, b);
        Some(format!("double {:?} at {at}", b as char))
    }
}

pub fn geo_mutate(rng: &mut Rng, t: &mut Vec<u8>) -> Option<String> {
    match rng.weighted(&[8, 4, 3, 3, 2, 2]) {
        0 => Some(format!("geo {}", mutate::special_numbers(rng, t, 0))),
        1 => {
            let keys: [&[u8]; 5] = [
                b"\"pointcount\"",
                b"\"size\"",
                b"\"vertexcount\"",
                b"\"tuplesize\"",
                b"\"pagesize\"",
            ];
            let key = *rng.pick(&keys);
            let s = number_after(t, key)?;
            let v = *rng.pick(&[
                "0",
                "-1",
                "1",
                "2147483648",
                "4294967296",
                "18446744073709551615",
                "99999999999999",
                "1e3",
                "2.5",
                "1e309",
            ]);
            let old = String::from_utf8_lossy(&t[s.start..s.end]).into_owned();
            t.splice(s.start..s.end, v.bytes());
            Some(format!("geo {} {old} → {v}", String::from_utf8_lossy(key)))
        }
        2 => {
            let ss = json_strings(t);
            let (s, e) = *rng.pick_opt(&ss)?;
            let old = String::from_utf8_lossy(&t[s..e]).into_owned();
            let new = *rng.pick(GEO_STRINGS);
            t.splice(s..e, new.bytes());
            Some(format!("geo string {old:?} → {new:?}"))
        }
        3 => Some(format!("geo {}", bracket_op(rng, t, b"[]{},:")?)),
        4 => Some(format!("geo {}", mutate::deep_nesting(rng, t, 0, b'['))),
        _ => Some(format!("geo {}", mutate::line_op(rng, t, 0))),
    }
}

const USD_TYPES: &[&str] = &[
    "point3f[]",
    "float3[]",
    "double3[]",
    "vector3f[]",
    "color3f[]",
    "int[]",
    "int64[]",
    "float[]",
    "double[]",
    "uint[]",
    "point3f",
    "texCoord2f[]",
    "string[]",
    "half3[]",
];

pub fn usda_mutate(rng: &mut Rng, t: &mut Vec<u8>) -> Option<String> {
    match rng.weighted(&[8, 4, 2, 3, 3, 2, 2]) {
        0 => Some(format!("usda {}", mutate::special_numbers(rng, t, 0))),
        1 => Some(format!(
            "usda type {}",
            mutate::swap_word(rng, t, USD_TYPES, USD_TYPES)?
        )),
        2 => {
            let p = find(t, b"#usda")?;
            let new = *rng.pick(&[
                &b"#usda 2.0"[..],
                b"#usdc 1.0",
                b"PXR-USDC",
                b"#usda",
                b"#sdf 1.0",
            ]);
            let end = t[p..]
                .iter()
                .position(|&b| b == b'\n')
                .map_or(t.len(), |q| p + q);
            t.splice(p..end, new.iter().copied());
            Some(format!("usda header → {:?}", String::from_utf8_lossy(new)))
        }
        3 => Some(format!("usda {}", bracket_op(rng, t, b"()[]{},=")?)),
        4 => {
            // one tuple duplicated (counts no longer agree), or a tuple loses a component
            let starts: Vec<usize> = t
                .iter()
                .enumerate()
                .filter(|(_, &b)| b == b'(')
                .map(|(i, _)| i)
                .collect();
            let s = *rng.pick_opt(&starts)?;
            let e = s + t[s..].iter().position(|&b| b == b')')? + 1;
            if rng.chance(1, 2) {
                let mut tup = t[s..e].to_vec();
                tup.extend_from_slice(b", ");
                t.splice(s..s, tup);
                Some(format!("usda duplicate tuple at {s}"))
            } else {
                let inner = &t[s..e];
                let c = inner.iter().rposition(|&b| b == b',')?;
                t.drain(s + c..e - 1);
                Some(format!("usda tuple at {s} loses a component"))
            }
        }
        5 => Some(format!("usda {}", mutate::deep_nesting(rng, t, 0, b'('))),
        _ => Some(format!("usda {}", mutate::line_op(rng, t, 0))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geo_count_and_strings() {
        let t = br#"["pointcount",12,"attributes",["P","fpreal32"]]"#;
        assert_eq!(json_strings(t).len(), 4);
        let s = number_after(t, b"\"pointcount\"").unwrap();
        assert_eq!(&t[s.start..s.end], b"12");
        for seed in 0..40 {
            let mut r = Rng::new(seed);
            let mut m = t.to_vec();
            if let Some(desc) = geo_mutate(&mut r, &mut m) {
                assert!(!desc.is_empty());
            }
        }
    }

    #[test]
    fn usda_type_swap() {
        let t = b"#usda 1.0\ndef Points \"f\" {\n point3f[] points = [(1, 2, 3), (4, 5, 6)]\n}\n";
        let mut hit = false;
        for seed in 0..60 {
            let mut r = Rng::new(seed);
            let mut m = t.to_vec();
            if let Some(d) = usda_mutate(&mut r, &mut m) {
                hit |= d.starts_with("usda type \"point3f[]\"");
            }
        }
        assert!(hit);
    }
}
