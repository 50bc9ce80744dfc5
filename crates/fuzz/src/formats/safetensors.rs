//! Format-aware edits of safetensors model files: the 8-byte header length, the JSON header
//! (dtypes, shapes, data offsets, tensor names, `__metadata__` values such as `birth_prior`,
//! `birth_threshold`, the architecture strings), the tensor data (NaN/∞ weights), trailing bytes.
//! Header edits are written back with a consistent length (so they reach the model's own
//! validation) unless the edit is about the length itself.

use crate::mutate;
use crate::rng::Rng;
use serde_json::{json, Map, Value};

/// What an edit made, and why a run that accepts it would be wrong (if it would).
pub struct Edit {
    pub desc: String,
    pub refuse: Option<String>,
}

fn split(d: &[u8]) -> Option<(u64, Map<String, Value>)> {
    let n = u64::from_le_bytes(d.get(..8)?.try_into().ok()?);
    let end = 8usize.checked_add(usize::try_from(n).ok()?)?;
    let h: Value = serde_json::from_slice(d.get(8..end)?).ok()?;
    match h {
        Value::Object(m) => Some((n, m)),
        _ => None,
    }
}

fn rebuild(d: &[u8], old_len: u64, h: &Map<String, Value>) -> Vec<u8> {
    let body = serde_json::to_vec(h).expect("json");
    let mut out = (body.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&body);
    out.extend_from_slice(&d[(8 + old_len as usize).min(d.len())..]);
    out
}

const DTYPES: &[&str] = &[
    "F16", "BF16", "F64", "I32", "I64", "U8", "I8", "BOOL", "F8_E4M3", "U64", "X", "",
];

pub fn mutate(rng: &mut Rng, d: &mut Vec<u8>) -> Option<Edit> {
    let (n, mut h) = split(d)?;
    let tensors: Vec<String> = h.keys().filter(|k| *k != "__metadata__").cloned().collect();
    let data_len = d.len().saturating_sub(8 + n as usize) as u64;
    let plain = |desc: String| Some(Edit { desc, refuse: None });
    match rng.weighted(&[3, 3, 3, 4, 2, 6, 3, 2]) {
        0 => {
            let (b, v) = mutate::interesting_bytes(rng, 8, n);
            let v = if rng.chance(1, 4) {
                format!("{}", d.len())
            } else {
                v
            };
            let bytes = if let Ok(x) = v.parse::<u64>() {
                x.to_le_bytes().to_vec()
            } else {
                b
            };
            d[..8].copy_from_slice(&bytes);
            plain(format!("safetensors header length {n} → {v}"))
        }
        1 => {
            let t = rng.pick_opt(&tensors)?.clone();
            let dt = *rng.pick(DTYPES);
            h[&t]["dtype"] = json!(dt);
            *d = rebuild(d, n, &h);
            plain(format!("safetensors {t} dtype → {dt}"))
        }
        2 => {
            let t = rng.pick_opt(&tensors)?.clone();
            let shape = h[&t]["shape"].as_array()?.clone();
            let mut s = shape.clone();
            match rng.below(5) {
                0 if !s.is_empty() => {
                    let k = rng.below_usize(s.len());
                    s[k] = json!(*rng.pick(&[0u64, 1, 2, 1 << 32, u64::MAX, 1 << 62]));
                }
                1 => s.push(json!(1)),
                2 if !s.is_empty() => {
                    s.pop();
                }
                3 if s.len() >= 2 => s.swap(0, 1),
                _ => s = vec![json!(-1)],
            }
            h[&t]["shape"] = Value::Array(s.clone());
            *d = rebuild(d, n, &h);
            plain(format!("safetensors {t} shape {shape:?} → {s:?}"))
        }
        3 => {
            let t = rng.pick_opt(&tensors)?.clone();
            let off = h[&t]["data_offsets"].as_array()?.clone();
            let (a, b) = (off.first()?.as_u64()?, off.get(1)?.as_u64()?);
            let new: Value = match rng.below(7) {
                0 => json!([b, a]),
                1 => json!([a, data_len + 4]),
                2 => json!([a, u64::MAX]),
                3 => json!([0, b - a]),
                4 => json!([a, a]),
                5 => json!([a + 4, b + 4]),
                _ => json!([a]),
            };
            h[&t]["data_offsets"] = new.clone();
            *d = rebuild(d, n, &h);
            plain(format!("safetensors {t} data_offsets [{a},{b}] → {new}"))
        }
        4 => {
            // a tensor removed, renamed, or duplicated under another name
            let t = rng.pick_opt(&tensors)?.clone();
            let v = h.remove(&t)?;
            let what = match rng.below(3) {
                0 => "removed".to_string(),
                1 => {
                    h.insert(format!("{t}.x"), v);
                    "renamed".to_string()
                }
                _ => {
                    h.insert(t.clone(), v.clone());
                    h.insert("generator.9.weight".into(), v);
                    "duplicated as generator.9.weight".to_string()
                }
            };
            *d = rebuild(d, n, &h);
            plain(format!("safetensors {t} {what}"))
        }
        5 => {
            // a metadata value: birth prior / threshold / arch / version / counts
            let meta = h.get_mut("__metadata__")?.as_object_mut()?;
            let keys: Vec<String> = meta.keys().cloned().collect();
            let k = rng.pick_opt(&keys)?.clone();
            let old = meta[&k].as_str().unwrap_or("").to_string();
            let mut refuse = None;
            let new: String = if k == "birth_prior" && rng.chance(2, 3) {
                // the prior the --birth-mode prior uses: 0, 1, −0.5, NaN are not priors
                let bad = *rng.pick(&["0", "1", "-0.5", "1.5", "\"nan\"", "null", "1e309"]);
                refuse = Some(format!(
                    "model birth_prior.birth_rate = {bad} (not a probability in (0,1))"
                ));
                let key = "\"birth_rate\":";
                match old.find(key) {
                    Some(p) => {
                        let q = p + key.len();
                        let len = mutate::number_spans(&old.as_bytes()[q..])
                            .first()
                            .filter(|s| s.start == 0)
                            .map_or(0, |s| s.end);
                        format!("{}{bad}{}", &old[..q], &old[q + len..])
                    }
                    None => format!("{{\"birth_rate\":{bad}}}"),
                }
            } else {
                match rng.below(4) {
                    0 => {
                        let mut t = old.clone().into_bytes();
                        mutate::special_numbers(rng, &mut t, 0);
                        String::from_utf8_lossy(&t).into_owned()
                    }
                    1 => (*rng.pick(&[
                        "0",
                        "1",
                        "-0.5",
                        "null",
                        "[]",
                        "{}",
                        "\"\"",
                        "1e309",
                        "NaN",
                        "99999999999999999999",
                    ]))
                    .to_string(),
                    2 => old.chars().take(old.len() / 2).collect(),
                    _ => format!("{old}{old}"),
                }
            };
            if k == "birth_threshold" {
                if let Ok(x) = new.parse::<f64>() {
                    if !(x > 0.0 && x < 1.0) {
                        refuse = Some(format!("model birth_threshold = {new}"));
                    }
                }
            }
            meta.insert(k.clone(), json!(new.clone()));
            *d = rebuild(d, n, &h);
            let short: String = new.chars().take(60).collect();
            Some(Edit {
                desc: format!("safetensors metadata {k} → {short:?}"),
                refuse,
            })
        }
        6 => {
            // weights: NaN / ∞ / huge inside a tensor's data
            let t = rng.pick_opt(&tensors)?.clone();
            let off = h[&t]["data_offsets"].as_array()?.clone();
            let (a, b) = (
                off.first()?.as_u64()? as usize,
                off.get(1)?.as_u64()? as usize,
            );
            let base = 8 + n as usize;
            if b <= a || base + b > d.len() {
                return None;
            }
            let k = rng.below_usize((b - a) / 4);
            let bits = *rng.pick(&[0x7fc0_0000u32, 0x7f80_0000, 0xff80_0000, 0x7f7f_ffff, 0]);
            let o = base + a + 4 * k;
            d[o..o + 4].copy_from_slice(&bits.to_le_bytes());
            let refuse = (t.contains("norm") && t.ends_with("std") && bits == 0)
                .then(|| format!("model {t}[{k}] = 0 (division by a zero std)"));
            Some(Edit {
                desc: format!("safetensors {t}[{k}] bits = {bits:#x}"),
                refuse,
            })
        }
        _ => {
            // trailing or missing data bytes
            if rng.chance(1, 2) {
                let extra = rng.small_len(1 << 20);
                d.extend(std::iter::repeat_n(0u8, extra));
                plain(format!("safetensors {extra} trailing zero bytes"))
            } else {
                let cut = rng.range(1, (data_len as usize).max(1));
                d.truncate(d.len() - cut.min(d.len()));
                plain(format!("safetensors data shorter by {cut}"))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Vec<u8> {
        let h = json!({
            "__metadata__": {"birth_prior": "{\"birth_rate\":0.15}", "birth_threshold": "0.5"},
            "a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
        });
        let b = serde_json::to_vec(&h).unwrap();
        let mut d = (b.len() as u64).to_le_bytes().to_vec();
        d.extend_from_slice(&b);
        d.extend_from_slice(&[0u8; 8]);
        d
    }

    #[test]
    fn edits_keep_a_parseable_header_unless_about_the_length() {
        let mut kinds = std::collections::BTreeSet::new();
        for s in 0..300 {
            let mut r = Rng::new(s);
            let mut d = tiny();
            if let Some(e) = mutate(&mut r, &mut d) {
                let first = e.desc.split_whitespace().nth(1).unwrap_or("").to_string();
                kinds.insert(first);
                if !e.desc.contains("header length") {
                    assert!(split(&d).is_some(), "{}", e.desc);
                }
                if e.desc.contains("birth_prior") && e.refuse.is_some() {
                    let (_, h) = split(&d).unwrap();
                    let bp = h["__metadata__"]["birth_prior"].as_str().unwrap();
                    assert!(bp.contains("birth_rate"), "{bp}");
                }
            }
        }
        assert!(kinds.len() >= 5, "{kinds:?}");
    }
}
