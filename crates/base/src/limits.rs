//! The ranges a parameter must lie in, named once: the library's `validate` methods check fields
//! against them and the binary's flag parsers check flags against the same constants, so a
//! value is refused with the same words whether it came from a flag or from library code.
//!
//! Ranges are wide — they exist to refuse values that make no sense or that cannot run (an fps of
//! 1e-45 makes a frame last 10⁴⁵ s; 4 billion threads or frames run out of memory or never end),
//! not to second-guess artists.

use std::fmt;

/// A closed or half-open interval of `f64` (NaN is never inside).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
    /// `lo` itself is outside (`(lo, hi]`).
    pub lo_open: bool,
    /// `hi` itself is outside (`[lo, hi)`).
    pub hi_open: bool,
}

impl Interval {
    /// `[lo, hi]`.
    pub const fn closed(lo: f64, hi: f64) -> Interval {
        Interval {
            lo,
            hi,
            lo_open: false,
            hi_open: false,
        }
    }
    /// `(lo, hi]`.
    pub const fn above(lo: f64, hi: f64) -> Interval {
        Interval {
            lo,
            hi,
            lo_open: true,
            hi_open: false,
        }
    }
    /// `(lo, hi)`.
    pub const fn open(lo: f64, hi: f64) -> Interval {
        Interval {
            lo,
            hi,
            lo_open: true,
            hi_open: true,
        }
    }
    pub fn contains(&self, v: f64) -> bool {
        let lo_ok = if self.lo_open {
            v > self.lo
        } else {
            v >= self.lo
        };
        let hi_ok = if self.hi_open {
            v < self.hi
        } else {
            v <= self.hi
        };
        lo_ok && hi_ok
    }
    /// `Ok(v)` inside, else the sentence a user reads: "must be in (0, 1], got nan".
    pub fn check<T: Into<f64> + Copy + fmt::Display>(&self, v: T) -> Result<T, String> {
        if self.contains(v.into()) {
            Ok(v)
        } else {
            Err(format!("must be {self}, got {v}"))
        }
    }
}

fn num(v: f64) -> String {
    if v == f64::INFINITY {
        "inf".into()
    } else if v == f64::NEG_INFINITY {
        "-inf".into()
    } else if v == f64::MAX {
        "any finite".into()
    } else {
        format!("{v}")
    }
}

impl fmt::Display for Interval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.lo == -f64::MAX && self.hi == f64::MAX {
            return write!(f, "a finite number");
        }
        if self.lo == f64::NEG_INFINITY && self.hi == f64::INFINITY {
            return write!(f, "a number");
        }
        if self.hi == f64::INFINITY && !self.lo_open {
            return write!(f, "≥ {} (inf allowed)", num(self.lo));
        }
        if self.hi == f64::INFINITY {
            return write!(f, "> {} (inf allowed)", num(self.lo));
        }
        if self.hi == f64::MAX {
            let op = if self.lo_open { ">" } else { "≥" };
            return write!(f, "finite and {op} {}", num(self.lo));
        }
        let open = if self.lo_open { '(' } else { '[' };
        let close = if self.hi_open { ')' } else { ']' };
        write!(f, "in {open}{}, {}{close}", num(self.lo), num(self.hi))
    }
}

/// An inclusive range of integers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Count {
    pub lo: u64,
    pub hi: u64,
}

impl Count {
    pub const fn new(lo: u64, hi: u64) -> Count {
        Count { lo, hi }
    }
    pub fn contains(&self, v: u64) -> bool {
        (self.lo..=self.hi).contains(&v)
    }
    pub fn check(&self, v: u64) -> Result<u64, String> {
        if self.contains(v) {
            Ok(v)
        } else {
            Err(format!("must be in {}..={}, got {v}", self.lo, self.hi))
        }
    }
}

/// Any number but NaN (±inf allowed: thresholds that disable a test).
pub const NOT_NAN: Interval = Interval::closed(f64::NEG_INFINITY, f64::INFINITY);
/// Any finite number.
pub const FINITE: Interval = Interval::closed(-f64::MAX, f64::MAX);
/// A finite number ≥ 0.
pub const FINITE_NON_NEGATIVE: Interval = Interval::closed(0.0, f64::MAX);
/// A fraction, `[0, 1]`.
pub const UNIT: Interval = Interval::closed(0.0, 1.0);
/// A probability strictly inside (0, 1) (a prior, a classifier threshold).
pub const OPEN_UNIT: Interval = Interval::open(0.0, 1.0);

/// Frames per second of a sequence.
pub const FPS: Interval = Interval::closed(0.01, 10_000.0);
/// Simulated seconds per real second.
pub const TIME_SCALE: Interval = Interval::above(0.0, 1e6);
/// Solver time units per frame.
pub const TIME_UNITS_PER_FRAME: Interval = Interval::above(0.0, 1e6);
/// A positive length or factor with a generous ceiling (pscale, radius scale, padding…).
pub const POSITIVE_SCALE: Interval = Interval::above(0.0, 1e6);
/// A non-negative factor with a generous ceiling (density scale, domain padding, birth chance…).
pub const SCALE: Interval = Interval::closed(0.0, 1e6);
/// Linear exposure multiplier of a render.
pub const EXPOSURE: Interval = Interval::closed(0.0, 1e6);
/// Motion-blur shutter, a fraction of a frame.
pub const SHUTTER: Interval = Interval::closed(0.0, 1.0);
/// Smallest disc radius of a render, pixels.
pub const MIN_RADIUS_PX: Interval = Interval::closed(0.0, 1024.0);
/// Flake life: `(0, inf]` seconds.
pub const MAX_AGE: Interval = Interval::above(0.0, f64::INFINITY);
/// Speeds and rates that may be `inf` but not negative or NaN.
pub const NON_NEGATIVE: Interval = Interval::closed(0.0, f64::INFINITY);
/// Learning rates.
pub const LEARNING_RATE: Interval = Interval::above(0.0, 10.0);

/// Worker threads.
pub const THREADS: Count = Count::new(1, 1024);
/// Frames a built-in scene simulates.
pub const SCENE_FRAMES: Count = Count::new(1, 10_000);
/// Voxel budget of a densified frame (2⁴⁰ ≈ 10¹² voxels is past any machine's memory; the
/// allocation itself is fallible below that).
pub const MAX_VOXELS: Count = Count::new(1, 1 << 40);
/// Voxels along one axis of a densified frame: 2²⁴ (every voxel index below it is an integer f32
/// holds exactly, which the vector kernels' f32 index arithmetic needs — the AVX-512 local gather
/// also falls back to its scalar loop past it; the limit is conservative by a voxel or two). A thin
/// box can be under the voxel budget and still over this; the built-in solver's `--res` has the
/// same limit.
pub const MAX_AXIS_VOXELS: u64 = 1 << 24;
/// Advection substeps per frame.
pub const SUBSTEPS: Count = Count::new(1, 1000);
/// Image width of a render, pixels (also the height limit).
pub const IMAGE_SIZE: Count = Count::new(1, 16_384);
/// Training epochs.
pub const EPOCHS: Count = Count::new(1, 1_000_000);
/// Minibatch size.
pub const BATCH: Count = Count::new(1, 1 << 24);
/// Samples of a training set.
pub const SAMPLES: Count = Count::new(1, 1 << 28);
/// Speed bins of the modifier balance.
pub const SPEED_BINS: Count = Count::new(1, 4096);
/// Frames on a contact sheet.
pub const PREVIEW_FRAMES: Count = Count::new(0, 1000);
/// Occupancy histogram bins per axis (0 = automatic).
pub const BINS: Count = Count::new(0, 256);
/// Units of one hidden layer of a trained modifier (the AMX path packs layers up to 32 wide and
/// runs wider ones on the f32 paths).
pub const HIDDEN_WIDTH: Count = Count::new(1, 256);
/// Hidden layers of a trained modifier.
pub const HIDDEN_LAYERS: Count = Count::new(1, 8);
/// Spread of the perturbed-state labels' velocity factor (`train --modifier-perturb`): `(0, 1]`.
pub const PERTURB_SPREAD: Interval = Interval::above(0.0, 1.0);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervals_refuse_nan_and_say_why() {
        assert_eq!(FPS.check(24.0f32), Ok(24.0));
        assert_eq!(
            FPS.check(1e-45f32).unwrap_err(),
            "must be in [0.01, 10000], got 0.000000000000000000000000000000000000000000001"
        );
        assert_eq!(
            FPS.check(f32::NAN).unwrap_err(),
            "must be in [0.01, 10000], got NaN"
        );
        assert!(TIME_SCALE
            .check(0.0f32)
            .unwrap_err()
            .starts_with("must be in (0, 1000000]"));
        assert_eq!(MAX_AGE.check(f32::INFINITY), Ok(f32::INFINITY));
        assert_eq!(
            MAX_AGE.check(0.0f32).unwrap_err(),
            "must be > 0 (inf allowed), got 0"
        );
        assert_eq!(
            FINITE.check(f32::INFINITY).unwrap_err(),
            "must be a finite number, got inf"
        );
        assert_eq!(NOT_NAN.check(f32::NEG_INFINITY), Ok(f32::NEG_INFINITY));
        assert!(NOT_NAN.check(f32::NAN).is_err());
        assert_eq!(
            FINITE_NON_NEGATIVE.check(-1.0f32).unwrap_err(),
            "must be finite and ≥ 0, got -1"
        );
        assert_eq!(
            OPEN_UNIT.check(1.0f32).unwrap_err(),
            "must be in (0, 1), got 1"
        );
        assert_eq!(THREADS.check(0).unwrap_err(), "must be in 1..=1024, got 0");
        assert_eq!(THREADS.check(1024), Ok(1024));
    }
}
