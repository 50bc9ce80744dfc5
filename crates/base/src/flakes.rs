//! The flake state as structure-of-arrays (one `Vec` per attribute, indexed by flake slot).
//!
//! Positions are world units, velocities world units per second, `age` and `life` seconds,
//! `temperature` in the tool's dimensionless scale, `pscale` world units (radius). `id` is stable for
//! the life of a flake and never reused within a run (it is what Houdini's `id` attribute carries).

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Flakes {
    pub px: Vec<f32>,
    pub py: Vec<f32>,
    pub pz: Vec<f32>,
    pub vx: Vec<f32>,
    pub vy: Vec<f32>,
    pub vz: Vec<f32>,
    pub temperature: Vec<f32>,
    pub age: Vec<f32>,
    pub life: Vec<f32>,
    pub pscale: Vec<f32>,
    pub id: Vec<u32>,
}

/// One flake, for pushing and for tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Flake {
    pub p: [f32; 3],
    pub v: [f32; 3],
    pub temperature: f32,
    pub age: f32,
    pub life: f32,
    pub pscale: f32,
    pub id: u32,
}

impl Flakes {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn with_capacity(n: usize) -> Self {
        Flakes {
            px: Vec::with_capacity(n),
            py: Vec::with_capacity(n),
            pz: Vec::with_capacity(n),
            vx: Vec::with_capacity(n),
            vy: Vec::with_capacity(n),
            vz: Vec::with_capacity(n),
            temperature: Vec::with_capacity(n),
            age: Vec::with_capacity(n),
            life: Vec::with_capacity(n),
            pscale: Vec::with_capacity(n),
            id: Vec::with_capacity(n),
        }
    }
    #[inline]
    pub fn len(&self) -> usize {
        self.id.len()
    }
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.id.is_empty()
    }
    pub fn clear(&mut self) {
        self.for_each_column(|c| c.clear());
        self.id.clear();
    }
    pub fn push(&mut self, f: Flake) {
        self.px.push(f.p[0]);
        self.py.push(f.p[1]);
        self.pz.push(f.p[2]);
        self.vx.push(f.v[0]);
        self.vy.push(f.v[1]);
        self.vz.push(f.v[2]);
        self.temperature.push(f.temperature);
        self.age.push(f.age);
        self.life.push(f.life);
        self.pscale.push(f.pscale);
        self.id.push(f.id);
    }
    pub fn get(&self, n: usize) -> Flake {
        Flake {
            p: [self.px[n], self.py[n], self.pz[n]],
            v: [self.vx[n], self.vy[n], self.vz[n]],
            temperature: self.temperature[n],
            age: self.age[n],
            life: self.life[n],
            pscale: self.pscale[n],
            id: self.id[n],
        }
    }
    /// Append all flakes of `other` (keeps order).
    pub fn extend_from(&mut self, other: &Flakes) {
        self.px.extend_from_slice(&other.px);
        self.py.extend_from_slice(&other.py);
        self.pz.extend_from_slice(&other.pz);
        self.vx.extend_from_slice(&other.vx);
        self.vy.extend_from_slice(&other.vy);
        self.vz.extend_from_slice(&other.vz);
        self.temperature.extend_from_slice(&other.temperature);
        self.age.extend_from_slice(&other.age);
        self.life.extend_from_slice(&other.life);
        self.pscale.extend_from_slice(&other.pscale);
        self.id.extend_from_slice(&other.id);
    }
    /// Keep the flakes for which `keep[n]` is true, preserving order (stable compaction).
    pub fn retain_mask(&mut self, keep: &[bool]) {
        assert_eq!(keep.len(), self.len());
        fn compact<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut w = 0;
            for r in 0..v.len() {
                if keep[r] {
                    v[w] = v[r];
                    w += 1;
                }
            }
            v.truncate(w);
        }
        self.for_each_column(|c| compact(c, keep));
        compact(&mut self.id, keep);
    }
    /// The f32 columns by name, in a fixed order. This table is the one list of per-flake float
    /// attributes: checkpoints store every column it names (by name, so a new attribute is added
    /// here once and old checkpoints stay readable) and the golden gate checks every one for
    /// non-finite values. A vector attribute is one column per component (`px`, `py`, `pz`).
    pub fn float_columns(&self) -> Vec<(&'static str, &Vec<f32>)> {
        vec![
            ("px", &self.px),
            ("py", &self.py),
            ("pz", &self.pz),
            ("vx", &self.vx),
            ("vy", &self.vy),
            ("vz", &self.vz),
            ("temperature", &self.temperature),
            ("age", &self.age),
            ("life", &self.life),
            ("pscale", &self.pscale),
        ]
    }
    /// [`Flakes::float_columns`], mutable.
    pub fn float_columns_mut(&mut self) -> Vec<(&'static str, &mut Vec<f32>)> {
        vec![
            ("px", &mut self.px),
            ("py", &mut self.py),
            ("pz", &mut self.pz),
            ("vx", &mut self.vx),
            ("vy", &mut self.vy),
            ("vz", &mut self.vz),
            ("temperature", &mut self.temperature),
            ("age", &mut self.age),
            ("life", &mut self.life),
            ("pscale", &mut self.pscale),
        ]
    }
    /// The first non-finite value of a column where only finite values are meaningful (`life`
    /// may be +∞: no age limit), as (column, flake slot, value), and how many there are.
    pub fn non_finite(&self) -> Option<(&'static str, usize, f32, usize)> {
        let mut first = None;
        let mut count = 0;
        for (name, col) in self.float_columns() {
            for (n, &v) in col.iter().enumerate() {
                let ok = if name == "life" {
                    !v.is_nan() && v != f32::NEG_INFINITY
                } else {
                    v.is_finite()
                };
                if !ok {
                    count += 1;
                    first.get_or_insert((name, n, v));
                }
            }
        }
        first.map(|(c, n, v)| (c, n, v, count))
    }
    /// Apply `f` to every f32 column.
    fn for_each_column(&mut self, mut f: impl FnMut(&mut Vec<f32>)) {
        for c in [
            &mut self.px,
            &mut self.py,
            &mut self.pz,
            &mut self.vx,
            &mut self.vy,
            &mut self.vz,
            &mut self.temperature,
            &mut self.age,
            &mut self.life,
            &mut self.pscale,
        ] {
            f(c);
        }
    }
    /// Consistency check: every column has the same length.
    pub fn check(&self) -> bool {
        let n = self.len();
        [
            &self.px,
            &self.py,
            &self.pz,
            &self.vx,
            &self.vy,
            &self.vz,
            &self.temperature,
            &self.age,
            &self.life,
            &self.pscale,
        ]
        .iter()
        .all(|c| c.len() == n)
    }
    /// Mean speed (world units per second); 0 for no flakes.
    pub fn mean_speed(&self) -> f64 {
        if self.is_empty() {
            return 0.0;
        }
        let s: f64 = (0..self.len())
            .map(|n| {
                let (a, b, c) = (self.vx[n] as f64, self.vy[n] as f64, self.vz[n] as f64);
                (a * a + b * b + c * c).sqrt()
            })
            .sum();
        s / self.len() as f64
    }
    /// Mean temperature; 0 for no flakes.
    pub fn mean_temperature(&self) -> f64 {
        if self.is_empty() {
            return 0.0;
        }
        self.temperature.iter().map(|&t| t as f64).sum::<f64>() / self.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flake(id: u32) -> Flake {
        Flake {
            p: [id as f32, 0.0, 0.0],
            v: [3.0, 4.0, 0.0],
            temperature: 1.0,
            age: 0.5,
            life: 2.0,
            pscale: 0.01,
            id,
        }
    }

    #[test]
    fn push_get_retain() {
        let mut f = Flakes::new();
        for i in 0..5 {
            f.push(flake(i));
        }
        assert_eq!(f.get(3), flake(3));
        f.retain_mask(&[true, false, true, false, true]);
        assert_eq!(f.len(), 3);
        assert!(f.check());
        assert_eq!(f.id, vec![0, 2, 4]);
        assert_eq!(f.px, vec![0.0, 2.0, 4.0]);
        assert!((f.mean_speed() - 5.0).abs() < 1e-9);
        let mut g = Flakes::new();
        g.extend_from(&f);
        assert_eq!(g, f);
    }
}
