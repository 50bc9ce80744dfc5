//! Emission control: the keyframed `--amount` and the emission mask (docs/physics.md, "Emission
//! control").
//!
//! - **Amount keys** `'1:0.05,48:0.3'`: linear between keys, held before the first and after the
//!   last; a plain number is a constant. The amount of frame `f`, `a(f)`, multiplies the birth
//!   chance (physics) or the kept fraction `TH` (neural: a classified birth is kept if
//!   `r ≤ TH·a(f)·m`).
//! - **Mask** `m ∈ [0, 1]`: a float grid sampled trilinearly at the centre of the fire voxel (0
//!   outside its box, OpenVDB's background), multiplying the same quantity.
//!
//! With `--target-count` the neural run is calibrated to the count by a scale `s` on the key shape:
//! every classified birth has the ratio `x = r / (a(f)·m)` and is kept iff `x ≤ s`, so the target-th
//! smallest `x` is the exact `s` and the keys keep their shape (`neural::calibrate_amount`).

use fireflakes_base::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// A keyframed value: `(frame, value)` pairs sorted by frame (one pair: a constant).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keys(Vec<(i64, f32)>);

impl Keys {
    /// A constant.
    pub fn constant(v: f32) -> Keys {
        Keys(vec![(0, v)])
    }

    /// Parse `V` (a constant) or `F:V,F:V,…` (frames in any order, each once). Values must be
    /// finite and ≥ 0; `field` names the parameter in errors.
    pub fn parse(s: &str, field: &str) -> Result<Keys> {
        let bad = |m: String| Error::param(field, m);
        let s = s.trim();
        if s.is_empty() {
            return Err(bad("empty".into()));
        }
        let value = |t: &str| -> Result<f32> {
            let v: f32 = t
                .trim()
                .parse()
                .map_err(|_| bad(format!("{t:?} is not a number")))?;
            if !(v >= 0.0 && v.is_finite()) {
                return Err(bad(format!("{v} must be finite and ≥ 0")));
            }
            Ok(v)
        };
        if !s.contains(':') {
            return Ok(Keys::constant(value(s)?));
        }
        let mut keys = Vec::new();
        for part in s.split(',') {
            let (f, v) = part.split_once(':').ok_or_else(|| {
                bad(format!(
                    "{part:?}: keys are FRAME:VALUE, e.g. '1:0.05,48:0.3'"
                ))
            })?;
            let f: i64 = f
                .trim()
                .parse()
                .map_err(|_| bad(format!("{f:?} is not a frame number")))?;
            keys.push((f, value(v)?));
        }
        keys.sort_by_key(|k| k.0);
        if let Some(w) = keys.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(bad(format!("frame {} has two keys", w[0].0)));
        }
        Ok(Keys(keys))
    }

    /// Whether this is a single constant.
    pub fn is_constant(&self) -> bool {
        self.0.len() == 1
    }

    /// The keys.
    pub fn keys(&self) -> &[(i64, f32)] {
        &self.0
    }

    /// Largest value.
    pub fn max(&self) -> f32 {
        self.0.iter().map(|k| k.1).fold(0.0, f32::max)
    }

    /// The value at `frame`: linear between keys, held outside.
    pub fn at(&self, frame: i64) -> f32 {
        let k = &self.0;
        if frame <= k[0].0 {
            return k[0].1;
        }
        let last = k[k.len() - 1];
        if frame >= last.0 {
            return last.1;
        }
        let i = k.partition_point(|x| x.0 <= frame);
        let (a, b) = (k[i - 1], k[i]);
        let t = (frame - a.0) as f64 / (b.0 - a.0) as f64;
        (a.1 as f64 + (b.1 as f64 - a.1 as f64) * t) as f32
    }
}

impl std::fmt::Display for Keys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_constant() {
            return write!(f, "{}", self.0[0].1);
        }
        let parts: Vec<String> = self.0.iter().map(|(k, v)| format!("{k}:{v}")).collect();
        write!(f, "{}", parts.join(","))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_interpolate_linearly_and_hold_outside() {
        let k = Keys::parse("48:0.3, 1:0.05", "amount").unwrap();
        assert_eq!(k.keys(), &[(1, 0.05), (48, 0.3)]);
        assert_eq!(k.at(-10), 0.05);
        assert_eq!(k.at(1), 0.05);
        assert!((k.at(24) - (0.05 + 0.25 * 23.0 / 47.0)).abs() < 1e-7);
        assert_eq!(k.at(48), 0.3);
        assert_eq!(k.at(1000), 0.3);
        assert_eq!(k.to_string(), "1:0.05,48:0.3");
        let c = Keys::parse("0.25", "amount").unwrap();
        assert!(c.is_constant() && c.at(7) == 0.25 && c.to_string() == "0.25");
        let z = Keys::parse("1:1,10:0,20:0,30:1", "amount").unwrap();
        assert_eq!((z.at(5), z.at(15), z.at(25)), (1.0 - 4.0 / 9.0, 0.0, 0.5));
    }

    #[test]
    fn bad_keys_name_the_field() {
        for s in [
            "",
            "x",
            "1:",
            "1:0.1,1:0.2",
            "a:0.1",
            "1:-0.5",
            "1:nan",
            "0.1,0.2",
        ] {
            let e = Keys::parse(s, "amount").unwrap_err();
            assert!(
                matches!(&e, Error::Param { field, .. } if field == "amount"),
                "{s:?}: {e}"
            );
        }
    }
}
