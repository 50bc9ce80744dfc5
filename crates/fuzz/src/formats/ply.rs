//! Format-aware edits of PLY point clouds: the header's vertex count, property types and names,
//! the format line, extra elements; the body (binary bytes or ASCII numbers).

use crate::mutate;
use crate::rng::Rng;

/// Byte offset just past `end_header\n` (or the file length when there is none).
pub fn body_start(d: &[u8]) -> usize {
    match mutate::find(d, b"end_header") {
        Some(p) => d[p..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(d.len(), |q| p + q + 1),
        None => d.len(),
    }
}

const TYPES: &[&str] = &[
    "float",
    "double",
    "uchar",
    "char",
    "short",
    "ushort",
    "int",
    "uint",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "list uchar float",
    "list int int",
    "bogus",
    "",
];

const NAMES: &[&str] = &[
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "id",
    "age",
    "life",
    "pscale",
    "temperature",
    "red",
    "nx",
    "",
];

/// Header lines as (start, end) byte spans (without the newline).
fn header_lines(d: &[u8], end: usize) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut s = 0;
    for (i, &b) in d[..end].iter().enumerate() {
        if b == b'\n' {
            out.push((s, i));
            s = i + 1;
        }
    }
    out
}

pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>, ascii: bool) -> Option<String> {
    let body = body_start(d);
    let lines = header_lines(d, body);
    let text = |d: &[u8], l: (usize, usize)| String::from_utf8_lossy(&d[l.0..l.1]).into_owned();
    let count_line = lines
        .iter()
        .copied()
        .find(|&l| text(d, l).starts_with("element vertex"));
    let props: Vec<(usize, usize)> = lines
        .iter()
        .copied()
        .filter(|&l| text(d, l).starts_with("property"))
        .collect();
    match rng.weighted(&[6, 4, 1, 2, 2, 2, 1, 6]) {
        0 => {
            // the vertex count lies
            let l = count_line?;
            let cur: i128 = text(d, l).split_whitespace().nth(2)?.parse().ok()?;
            let v: String = match rng.below(12) {
                0 => (cur - 1).to_string(),
                1 => (cur + 1).to_string(),
                2 => (cur / 2).to_string(),
                3 => (cur * 2).to_string(),
                4 => "0".into(),
                5 => "-1".into(),
                6 => "2147483648".into(),
                7 => "4294967296".into(),
                8 => "18446744073709551615".into(),
                9 => "99999999999999999999999".into(),
                10 => "1e3".into(),
                _ => (cur + 1 + rng.below(100) as i128).to_string(),
            };
            let new = format!("element vertex {v}");
            d.splice(l.0..l.1, new.bytes());
            Some(format!("ply vertex count {cur} → {v}"))
        }
        1 => {
            // a property changes type (the id's type, a float to double, a list…)
            let l = *rng.pick_opt(&props)?;
            let t = text(d, l);
            let name = t.split_whitespace().last().unwrap_or("").to_string();
            let cur = t.split_whitespace().nth(1).unwrap_or("");
            let others: Vec<&str> = TYPES.iter().copied().filter(|x| *x != cur).collect();
            let ty = *rng.pick(&others);
            let new = format!("property {ty} {name}");
            d.splice(l.0..l.1, new.bytes());
            Some(format!("ply property {t:?} → {new:?}"))
        }
        2 => {
            let l = *rng.pick_opt(&props)?;
            let t = text(d, l);
            let ty: Vec<&str> = t.split_whitespace().collect();
            let cur = ty.last().copied().unwrap_or("");
            let others: Vec<&str> = NAMES.iter().copied().filter(|x| *x != cur).collect();
            let name = *rng.pick(&others);
            let new = format!(
                "property {} {name}",
                ty[1..ty.len().saturating_sub(1)].join(" ")
            );
            d.splice(l.0..l.1, new.bytes());
            Some(format!("ply property {t:?} renamed → {new:?}"))
        }
        3 => {
            // delete, duplicate or swap property lines
            let k = rng.below_usize(props.len().max(1));
            let l = *props.get(k)?;
            let line = d[l.0..=l.1].to_vec();
            match rng.below(3) {
                0 => {
                    d.drain(l.0..=l.1);
                    Some(format!(
                        "ply delete {:?}",
                        String::from_utf8_lossy(&line).trim()
                    ))
                }
                1 => {
                    d.splice(l.1 + 1..l.1 + 1, line.iter().copied());
                    Some(format!(
                        "ply duplicate {:?}",
                        String::from_utf8_lossy(&line).trim()
                    ))
                }
                _ => {
                    let m = *props.get(k + 1)?;
                    let next = d[m.0..=m.1].to_vec();
                    let mut sw = next;
                    sw.extend_from_slice(&line);
                    d.splice(l.0..=m.1, sw);
                    Some("ply swap two property lines".into())
                }
            }
        }
        4 => {
            let l = lines
                .iter()
                .copied()
                .find(|&l| text(d, l).starts_with("format"))?;
            let old = text(d, l);
            let forms: Vec<&str> = [
                "format binary_big_endian 1.0",
                "format ascii 1.0",
                "format binary_little_endian 1.0",
                "format binary_little_endian 2.0",
                "format binary_little_endian",
                "format utf8 1.0",
            ]
            .into_iter()
            .filter(|f| *f != old)
            .collect();
            let new = *rng.pick(&forms);
            d.splice(l.0..l.1, new.bytes());
            Some(format!("ply {old:?} → {new:?}"))
        }
        5 => {
            // another element before or after the vertices; or no end_header
            match rng.below(3) {
                0 => {
                    let l = count_line?;
                    let ins = b"element face 3\nproperty list uchar int vertex_indices\n";
                    d.splice(l.0..l.0, ins.iter().copied());
                    Some("ply face element before the vertices".into())
                }
                1 => {
                    let at = props.last()?.1 + 1;
                    let ins = b"element extra 2\nproperty float w\n";
                    d.splice(at..at, ins.iter().copied());
                    Some("ply extra element after the vertices (body not extended)".into())
                }
                _ => {
                    let p = mutate::find(d, b"end_header")?;
                    d.splice(p..p + 10, b"end_headr".iter().copied());
                    Some("ply end_header misspelt".into())
                }
            }
        }
        6 => {
            // CRLF header, or a huge comment
            if rng.chance(1, 2) {
                let mut h: Vec<u8> = Vec::new();
                for &b in &d[..body] {
                    if b == b'\n' {
                        h.push(b'\r');
                    }
                    h.push(b);
                }
                d.splice(..body, h);
                Some("ply CRLF header".into())
            } else {
                let mut c = b"comment ".to_vec();
                c.extend(std::iter::repeat_n(b'x', 100_000));
                c.push(b'\n');
                let at = lines.get(1)?.0;
                d.splice(at..at, c);
                Some("ply 100 kB comment line".into())
            }
        }
        _ => {
            // the body: ASCII numbers, or binary bytes (with non-finite float bit patterns)
            if ascii {
                if rng.chance(1, 3) {
                    Some(format!("ply body: {}", mutate::line_op(rng, d, body)))
                } else {
                    Some(format!(
                        "ply body: {}",
                        mutate::special_numbers(rng, d, body)
                    ))
                }
            } else if rng.chance(1, 3) && d.len() >= body + 4 {
                let n = (d.len() - body) / 4;
                let k = rng.below_usize(n);
                let bits = *rng.pick(&[
                    0x7fc0_0000u32,
                    0x7f80_0000,
                    0xff80_0000,
                    0x7f7f_ffff,
                    0x6120_0000,
                ]);
                let o = body + 4 * k;
                d[o..o + 4].copy_from_slice(&bits.to_le_bytes());
                Some(format!("ply body float {k} = {bits:#x}"))
            } else {
                let n = d.len();
                Some(format!(
                    "ply body: {}",
                    mutate::byte_op(rng, d, (body, n), &[body])
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PLY: &[u8] = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uint id\nend_header\n0123456789abcdef0123456789abcdef";

    #[test]
    fn body_starts_after_end_header() {
        assert_eq!(body_start(PLY), PLY.len() - 32);
        assert_eq!(body_start(b"ply\nno header end"), 17);
    }

    #[test]
    fn edits_touch_the_header_fields() {
        let mut seen_count = false;
        let mut seen_type = false;
        let mut changed = 0;
        for s in 0..200 {
            let mut r = Rng::new(s);
            let mut d = PLY.to_vec();
            if let Some(desc) = mutate(&mut r, &mut d, false) {
                seen_count |= desc.starts_with("ply vertex count 2 →");
                seen_type |= desc.starts_with("ply property");
                changed += (d != PLY) as usize;
            }
        }
        assert!(seen_count && seen_type);
        // no-op edits are rare (the caller retries them)
        assert!(changed > 180, "{changed}");
    }
}
