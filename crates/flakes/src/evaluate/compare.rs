//! Comparing two flake sequences: per-frame curves (born, alive, mean speed — the paper's Figs. 6–8),
//! the overlap of 3-D occupancy histograms, and 1-D Wasserstein distances of the position and speed
//! distributions; plus the golden-regression check built on them.
//!
//! Definitions (docs/fidelity.md repeats them):
//! - born(f): flakes whose id is not in frame f−1 (all flakes in the first compared frame);
//! - relative error of a curve value: |b − a| / max(|a|, 1) for counts, |b − a| / max(|a|, ε) for speeds;
//! - occupancy overlap: Σ_bins min(p_a, p_b) with p the normalised counts in a `bins³` grid over the
//!   common bounds (1 = same distribution, 0 = disjoint; two empty frames overlap 1, one empty 0);
//!   by default `bins` follows the point count ([`auto_bins`]) so sampling noise does not dominate;
//! - W1(position axis) / extent of that axis, W1(speed) / mean speed of A: the 1-D earth mover's
//!   distance between the two empirical distributions, evaluated on 512 quantiles.

use fireflakes_base::flakes::Flakes;
use fireflakes_base::math::{at_least, at_most};
use serde::Serialize;
use std::collections::HashSet;

/// Per-frame numbers of one sequence.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameSummary {
    pub frame: i64,
    pub alive: usize,
    pub born: usize,
    pub died: usize,
    pub mean_speed: f64,
    pub mean_temperature: f64,
}

/// Tracks ids across frames to derive born/died counts.
#[derive(Default)]
pub struct Tracker {
    prev: Option<HashSet<u32>>,
}

impl Tracker {
    pub fn summarize(&mut self, frame: i64, f: &Flakes) -> FrameSummary {
        let ids: HashSet<u32> = f.id.iter().copied().collect();
        let (born, died) = match &self.prev {
            None => (f.len(), 0),
            Some(p) => (
                ids.iter().filter(|i| !p.contains(i)).count(),
                p.iter().filter(|i| !ids.contains(i)).count(),
            ),
        };
        self.prev = Some(ids);
        FrameSummary {
            frame,
            alive: f.len(),
            born,
            died,
            mean_speed: f.mean_speed(),
            mean_temperature: f.mean_temperature(),
        }
    }
}

/// Histogram intersection of the 3-D occupancy of two point sets over `lo..hi` in `bins³` cells.
pub fn occupancy_overlap(a: &Flakes, b: &Flakes, lo: [f32; 3], hi: [f32; 3], bins: usize) -> f64 {
    match (a.is_empty(), b.is_empty()) {
        (true, true) => return 1.0,
        (true, false) | (false, true) => return 0.0,
        _ => {}
    }
    let hist = |f: &Flakes| {
        let mut h = vec![0u32; bins * bins * bins];
        for n in 0..f.len() {
            let p = [f.px[n], f.py[n], f.pz[n]];
            let c = [0, 1, 2].map(|a| {
                let t = (p[a] - lo[a]) / (hi[a] - lo[a]).max(1e-12);
                ((t * bins as f32).floor() as i64).clamp(0, bins as i64 - 1) as usize
            });
            h[c[0] + bins * (c[1] + bins * c[2])] += 1;
        }
        h
    };
    let (ha, hb) = (hist(a), hist(b));
    let (na, nb) = (a.len() as f64, b.len() as f64);
    ha.iter()
        .zip(&hb)
        .map(|(&x, &y)| (x as f64 / na).min(y as f64 / nb))
        .sum()
}

/// 1-D Wasserstein-1 distance between two samples, on `q` quantiles (sorts copies).
pub fn wasserstein1(a: &[f32], b: &[f32], q: usize) -> f64 {
    if a.is_empty() || b.is_empty() {
        return if a.is_empty() && b.is_empty() {
            0.0
        } else {
            f64::INFINITY
        };
    }
    let mut sa = a.to_vec();
    let mut sb = b.to_vec();
    sa.sort_by(f32::total_cmp);
    sb.sort_by(f32::total_cmp);
    let at = |s: &[f32], u: f64| s[((u * s.len() as f64) as usize).min(s.len() - 1)] as f64;
    (0..q)
        .map(|i| {
            let u = (i as f64 + 0.5) / q as f64;
            (at(&sa, u) - at(&sb, u)).abs()
        })
        .sum::<f64>()
        / q as f64
}

fn speeds(f: &Flakes) -> Vec<f32> {
    (0..f.len())
        .map(|n| (f.vx[n].powi(2) + f.vy[n].powi(2) + f.vz[n].powi(2)).sqrt())
        .collect()
}

/// Bounds of both point sets together (slightly padded), for the occupancy grid.
pub fn joint_bounds(a: &Flakes, b: &Flakes) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for f in [a, b] {
        for (ax, col) in [&f.px, &f.py, &f.pz].into_iter().enumerate() {
            for &v in col.iter() {
                lo[ax] = lo[ax].min(v);
                hi[ax] = hi[ax].max(v);
            }
        }
    }
    for ax in 0..3 {
        if !lo[ax].is_finite() {
            lo[ax] = 0.0;
            hi[ax] = 1.0;
        }
        let pad = ((hi[ax] - lo[ax]) * 1e-3).max(1e-6);
        lo[ax] -= pad;
        hi[ax] += pad;
    }
    (lo, hi)
}

/// Everything compared for one frame.
#[derive(Clone, Debug, Serialize)]
pub struct FrameComparison {
    pub frame: i64,
    pub a: FrameSummary,
    pub b: FrameSummary,
    pub occupancy_overlap: f64,
    /// W1 of x, y, z positions, each divided by the extent of that axis.
    pub w1_position: [f64; 3],
    /// W1 of speeds divided by A's mean speed.
    pub w1_speed: f64,
}

/// Occupancy bins per axis for `n` points when the user asks for automatic binning: about 32 points
/// per bin if they filled the box, `round(cbrt(n / 32))`, clamped to 2..=16 — enough samples per bin
/// that two draws from the same distribution overlap well above 0.8.
pub fn auto_bins(n: usize) -> usize {
    ((n as f64 / 32.0).cbrt().round() as usize).clamp(2, 16)
}

/// Compare one frame (the trackers carry the born/died state of each sequence). `bins` = 0 picks
/// [`auto_bins`] from the smaller point count.
pub fn compare_frame(
    frame: i64,
    a: &Flakes,
    b: &Flakes,
    ta: &mut Tracker,
    tb: &mut Tracker,
    bins: usize,
) -> FrameComparison {
    let (lo, hi) = joint_bounds(a, b);
    let bins = if bins == 0 {
        auto_bins(a.len().min(b.len()))
    } else {
        bins
    };
    let w1p = [(&a.px, &b.px, 0usize), (&a.py, &b.py, 1), (&a.pz, &b.pz, 2)].map(|(x, y, ax)| {
        let d = wasserstein1(x, y, 512);
        if d.is_finite() {
            d / (hi[ax] - lo[ax]) as f64
        } else {
            d
        }
    });
    let sa = speeds(a);
    let sb = speeds(b);
    let ms = a.mean_speed().max(1e-9);
    FrameComparison {
        frame,
        a: ta.summarize(frame, a),
        b: tb.summarize(frame, b),
        occupancy_overlap: occupancy_overlap(a, b, lo, hi, bins),
        w1_position: w1p,
        w1_speed: wasserstein1(&sa, &sb, 512) / ms,
    }
}

/// Relative error of a count: |b − a| / max(|a|, 1).
pub fn rel_count(a: usize, b: usize) -> f64 {
    (b as f64 - a as f64).abs() / (a as f64).max(1.0)
}

/// Relative error of a real value: |b − a| / max(|a|, 1e-9).
pub fn rel_value(a: f64, b: f64) -> f64 {
    (b - a).abs() / a.abs().max(1e-9)
}

/// Median of finite values (NaN when there are none).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return f64::NAN;
    }
    fireflakes_base::math::median(v)
}

/// Whole-sequence summary: the median per curve over frames.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub frames: usize,
    pub born_median_rel_error: f64,
    pub alive_median_rel_error: f64,
    pub mean_speed_median_rel_error: f64,
    pub occupancy_overlap_median: f64,
    pub w1_position_median: f64,
    pub w1_speed_median: f64,
    pub total_born_a: usize,
    pub total_born_b: usize,
}

pub fn summarize(frames: &[FrameComparison]) -> Summary {
    Summary {
        frames: frames.len(),
        born_median_rel_error: median(
            frames
                .iter()
                .map(|f| rel_count(f.a.born, f.b.born))
                .collect(),
        ),
        alive_median_rel_error: median(
            frames
                .iter()
                .map(|f| rel_count(f.a.alive, f.b.alive))
                .collect(),
        ),
        mean_speed_median_rel_error: median(
            frames
                .iter()
                .filter(|f| f.a.alive > 0 && f.b.alive > 0)
                .map(|f| rel_value(f.a.mean_speed, f.b.mean_speed))
                .collect(),
        ),
        occupancy_overlap_median: median(frames.iter().map(|f| f.occupancy_overlap).collect()),
        w1_position_median: median(
            frames
                .iter()
                .map(|f| f.w1_position.iter().sum::<f64>() / 3.0)
                .collect(),
        ),
        w1_speed_median: median(frames.iter().map(|f| f.w1_speed).collect()),
        total_born_a: frames.iter().map(|f| f.a.born).sum(),
        total_born_b: frames.iter().map(|f| f.b.born).sum(),
    }
}

/// Limits of the golden check (per frame).
#[derive(Clone, Debug, Serialize)]
pub struct Tolerance {
    /// Relative error allowed on alive and born counts.
    pub count: f64,
    /// Relative error allowed on mean speed and mean temperature.
    pub value: f64,
    /// Minimum occupancy overlap.
    pub overlap: f64,
    /// Largest allowed normalised W1 (position axes and speed).
    pub w1: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Tolerance {
            count: 0.0,
            value: 1e-5,
            overlap: 0.999,
            w1: 1e-4,
        }
    }
}

/// One metric of one frame outside its tolerance.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Drift {
    pub frame: i64,
    pub metric: String,
    pub expected: f64,
    pub got: f64,
    pub limit: String,
}

impl std::fmt::Display for Drift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "frame {}: {} expected {} got {} (limit {})",
            self.frame, self.metric, self.expected, self.got, self.limit
        )
    }
}

/// How one metric of one frame is judged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Bound {
    /// The value must be at most the limit.
    AtMost,
    /// The value must be at least the limit.
    AtLeast,
}

/// One metric of one frame: the value the tolerance applies to, and what the two sides had.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metric {
    pub metric: &'static str,
    /// What is compared with the limit (a relative error, an overlap, a normalised W1).
    pub value: f64,
    pub bound: Bound,
    pub limit: f64,
    /// The golden side's value (for W1 and overlap: the ideal, 0 or 1).
    pub expected: f64,
    /// The candidate's value.
    pub got: f64,
}

impl Metric {
    /// Within the tolerance (NaN never is).
    pub fn passed(&self) -> bool {
        match self.bound {
            Bound::AtMost => at_most(self.value, self.limit),
            Bound::AtLeast => at_least(self.value, self.limit),
        }
    }

    /// The limit as text: "relative error ≤ 0", "≥ 0.999".
    pub fn limit_text(&self) -> String {
        let op = match self.bound {
            Bound::AtMost => "≤",
            Bound::AtLeast => "≥",
        };
        match self.metric {
            "alive" | "born" | "mean_speed" | "mean_temperature" => {
                format!("relative error {op} {}", self.limit)
            }
            _ => format!("{op} {}", self.limit),
        }
    }
}

/// Every metric of one frame of the golden check, in a fixed order.
pub fn frame_metrics(f: &FrameComparison, tol: &Tolerance) -> Vec<Metric> {
    let mut out = Vec::with_capacity(10);
    for (metric, a, b) in [
        ("alive", f.a.alive, f.b.alive),
        ("born", f.a.born, f.b.born),
    ] {
        out.push(Metric {
            metric,
            value: rel_count(a, b),
            bound: Bound::AtMost,
            limit: tol.count,
            expected: a as f64,
            got: b as f64,
        });
    }
    for (metric, a, b) in [
        ("mean_speed", f.a.mean_speed, f.b.mean_speed),
        (
            "mean_temperature",
            f.a.mean_temperature,
            f.b.mean_temperature,
        ),
    ] {
        let value = if a.abs() < 1e-12 && b.abs() < 1e-12 {
            0.0
        } else {
            rel_value(a, b)
        };
        out.push(Metric {
            metric,
            value,
            bound: Bound::AtMost,
            limit: tol.value,
            expected: a,
            got: b,
        });
    }
    out.push(Metric {
        metric: "occupancy_overlap",
        value: f.occupancy_overlap,
        bound: Bound::AtLeast,
        limit: tol.overlap,
        expected: 1.0,
        got: f.occupancy_overlap,
    });
    for (metric, v) in [
        ("w1_position_x", f.w1_position[0]),
        ("w1_position_y", f.w1_position[1]),
        ("w1_position_z", f.w1_position[2]),
        ("w1_speed", f.w1_speed),
    ] {
        out.push(Metric {
            metric,
            value: v,
            bound: Bound::AtMost,
            limit: tol.w1,
            expected: 0.0,
            got: v,
        });
    }
    out
}

/// The golden check: `a` is the golden sequence, `b` the candidate.
pub fn golden_drifts(frames: &[FrameComparison], tol: &Tolerance) -> Vec<Drift> {
    frames
        .iter()
        .flat_map(|f| {
            frame_metrics(f, tol)
                .into_iter()
                .filter(|m| !m.passed())
                .map(move |m| Drift {
                    frame: f.frame,
                    metric: m.metric.into(),
                    expected: m.expected,
                    got: m.got,
                    limit: m.limit_text(),
                })
        })
        .collect()
}

/// One metric over the whole sequence: its tolerance, its worst frame and how many frames fail.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MetricSummary {
    pub metric: &'static str,
    pub limit: String,
    /// The worst value over the frames (largest for ≤ limits, smallest for ≥; NaN counts worst).
    pub worst: f64,
    pub worst_frame: Option<i64>,
    pub failed_frames: usize,
}

/// Per metric: the worst frame and the number of failing frames (the golden report's table).
pub fn metric_summaries(frames: &[FrameComparison], tol: &Tolerance) -> Vec<MetricSummary> {
    let mut out: Vec<MetricSummary> = Vec::new();
    for f in frames {
        for (k, m) in frame_metrics(f, tol).into_iter().enumerate() {
            if out.len() <= k {
                out.push(MetricSummary {
                    metric: m.metric,
                    limit: m.limit_text(),
                    worst: m.value,
                    worst_frame: Some(f.frame),
                    failed_frames: 0,
                });
            }
            let s = &mut out[k];
            let worse = m.value.is_nan()
                || match m.bound {
                    Bound::AtMost => m.value > s.worst,
                    Bound::AtLeast => m.value < s.worst,
                };
            if worse && !s.worst.is_nan() {
                s.worst = m.value;
                s.worst_frame = Some(f.frame);
            }
            if !m.passed() {
                s.failed_frames += 1;
            }
        }
    }
    out
}

/// The frame sets of a golden check.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct FrameSets {
    /// Frames on both sides (and asked for): the ones compared.
    pub common: Vec<i64>,
    /// Frames the candidate has (or that were asked for) without a golden file.
    pub missing_in_golden: Vec<i64>,
    /// Golden frames (or frames asked for) the candidate lacks.
    pub missing_in_candidate: Vec<i64>,
}

impl FrameSets {
    /// Both sides hold exactly the frames checked.
    pub fn matched(&self) -> bool {
        self.missing_in_golden.is_empty() && self.missing_in_candidate.is_empty()
    }
}

/// Compare the frames on disk of both sides: without `wanted` they must be equal; with `wanted`
/// both sides must hold every frame of it (other frames are not looked at).
pub fn frame_sets(golden: &[i64], candidate: &[i64], wanted: Option<&[i64]>) -> FrameSets {
    use std::collections::BTreeSet;
    let g: BTreeSet<i64> = golden.iter().copied().collect();
    let c: BTreeSet<i64> = candidate.iter().copied().collect();
    let all: BTreeSet<i64> = match wanted {
        Some(w) => w.iter().copied().collect(),
        None => g.union(&c).copied().collect(),
    };
    FrameSets {
        common: all
            .iter()
            .copied()
            .filter(|f| g.contains(f) && c.contains(f))
            .collect(),
        missing_in_golden: all.iter().copied().filter(|f| !g.contains(f)).collect(),
        missing_in_candidate: all.iter().copied().filter(|f| !c.contains(f)).collect(),
    }
}

/// A non-finite value found in a cache of the golden check.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NonFiniteValue {
    pub frame: i64,
    /// "golden" or "candidate".
    pub side: &'static str,
    /// How many values are non-finite in that frame.
    pub count: usize,
    /// The first one: attribute, flake id and value.
    pub attribute: &'static str,
    pub id: u32,
    pub value: String,
}

impl std::fmt::Display for NonFiniteValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "frame {}: the {} cache has {} non-finite value(s), first {} = {} (flake id {})",
            self.frame, self.side, self.count, self.attribute, self.value, self.id
        )
    }
}

/// The non-finite values of one frame's cache (`None`: all finite; `life` may be +∞).
pub fn non_finite(frame: i64, side: &'static str, f: &Flakes) -> Option<NonFiniteValue> {
    f.non_finite()
        .map(|(attribute, n, v, count)| NonFiniteValue {
            frame,
            side,
            count,
            attribute,
            id: f.id.get(n).copied().unwrap_or(0),
            value: v.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use fireflakes_base::flakes::Flake;
    use fireflakes_base::rng::{Counter, Stream};

    fn cloud(n: usize, seed: u64, shift: f32, first_id: u32) -> Flakes {
        let mut f = Flakes::new();
        let mut c = Counter::new(seed, 0, 0, Stream::Training);
        for i in 0..n {
            f.push(Flake {
                p: [c.uniform() + shift, c.uniform(), c.uniform()],
                v: [0.0, 1.0 + c.uniform(), 0.0],
                temperature: c.uniform(),
                id: first_id + i as u32,
                ..Default::default()
            });
        }
        f
    }

    #[test]
    fn a_sequence_compared_with_itself_has_zero_error() {
        let frames: Vec<Flakes> = (0..4)
            .map(|k| cloud(500 + 100 * k, k as u64, 0.0, 50 * k as u32))
            .collect();
        let (mut ta, mut tb) = (Tracker::default(), Tracker::default());
        let cmp: Vec<_> = frames
            .iter()
            .enumerate()
            .map(|(i, f)| compare_frame(i as i64 + 1, f, f, &mut ta, &mut tb, 16))
            .collect();
        let s = summarize(&cmp);
        assert_eq!(s.born_median_rel_error, 0.0);
        assert_eq!(s.alive_median_rel_error, 0.0);
        assert_eq!(s.mean_speed_median_rel_error, 0.0);
        assert!((s.occupancy_overlap_median - 1.0).abs() < 1e-12);
        assert_eq!(s.w1_speed_median, 0.0);
        assert!(golden_drifts(&cmp, &Tolerance::default()).is_empty());
        // born: ids 0..500 first frame; frame 2 has ids 50..650 → 150 new (500..650), 50 died
        assert_eq!(cmp[1].a.born, 150);
        assert_eq!(cmp[1].a.died, 50);
    }

    #[test]
    fn shifted_cloud_has_known_w1_and_reduced_overlap() {
        let a = cloud(20000, 1, 0.0, 0);
        let b = cloud(20000, 2, 0.25, 0);
        let d = wasserstein1(&a.px, &b.px, 512);
        assert!((d - 0.25).abs() < 0.01, "{d}");
        let (lo, hi) = joint_bounds(&a, &b);
        let o = occupancy_overlap(&a, &b, lo, hi, 5);
        // uniform on [0,1] vs [0.25,1.25]: overlap of the densities is 0.75
        assert!((o - 0.75).abs() < 0.04, "{o}");
    }

    #[test]
    fn golden_check_names_the_drifting_frame() {
        let frames: Vec<Flakes> = (0..3).map(|k| cloud(300, k, 0.0, 0)).collect();
        let mut bad = frames.clone();
        bad[2].vx.iter_mut().for_each(|v| *v += 0.5);
        let (mut ta, mut tb) = (Tracker::default(), Tracker::default());
        let cmp: Vec<_> = (0..3)
            .map(|i| compare_frame(i as i64 + 10, &frames[i], &bad[i], &mut ta, &mut tb, 16))
            .collect();
        let d = golden_drifts(&cmp, &Tolerance::default());
        assert!(!d.is_empty());
        assert!(d.iter().all(|x| x.frame == 12), "{d:?}");
        assert!(d.iter().any(|x| x.metric == "mean_speed"));
    }

    #[test]
    fn two_draws_of_one_distribution_overlap_well_with_auto_bins() {
        for n in [300, 3000, 30000] {
            let a = cloud(n, 11, 0.0, 0);
            let b = cloud(n, 12, 0.0, 0);
            let (mut ta, mut tb) = (Tracker::default(), Tracker::default());
            let c = compare_frame(1, &a, &b, &mut ta, &mut tb, 0);
            assert!(c.occupancy_overlap > 0.8, "n={n}: {}", c.occupancy_overlap);
        }
        assert_eq!(auto_bins(10), 2);
        assert_eq!(auto_bins(50_000), 12);
        assert_eq!(auto_bins(10_000_000), 16);
    }

    #[test]
    fn frame_sets_must_match_unless_a_list_restricts_both() {
        let s = frame_sets(&[1, 2, 3], &[1, 2, 3], None);
        assert!(s.matched());
        assert_eq!(s.common, vec![1, 2, 3]);
        // one golden file, three candidate frames: two missing in the golden set
        let s = frame_sets(&[1], &[1, 2, 3], None);
        assert!(!s.matched());
        assert_eq!(s.missing_in_golden, vec![2, 3]);
        assert_eq!(s.common, vec![1]);
        let s = frame_sets(&[1, 2, 4], &[1, 2], None);
        assert_eq!(s.missing_in_candidate, vec![4]);
        // a list restricts both sides; every listed frame must be on both
        assert!(frame_sets(&[1], &[1, 2, 3], Some(&[1])).matched());
        let s = frame_sets(&[1, 2], &[1, 3], Some(&[1, 2, 3]));
        assert_eq!(s.missing_in_golden, vec![3]);
        assert_eq!(s.missing_in_candidate, vec![2]);
        assert_eq!(s.common, vec![1]);
    }

    #[test]
    fn non_finite_values_are_found_and_summaries_name_the_worst_frame() {
        let mut f = cloud(10, 3, 0.0, 100);
        assert!(non_finite(1, "golden", &f).is_none());
        f.life[2] = f32::INFINITY; // no age limit: allowed
        assert!(non_finite(1, "golden", &f).is_none());
        f.temperature[4] = f32::INFINITY;
        f.py[7] = f32::NAN;
        let n = non_finite(5, "candidate", &f).unwrap();
        assert_eq!((n.count, n.attribute, n.id), (2, "py", 107));
        assert!(n.to_string().contains("frame 5"), "{n}");
        f.life[3] = f32::NAN;
        assert_eq!(non_finite(5, "candidate", &f).unwrap().count, 3);

        let frames: Vec<Flakes> = (0..3).map(|k| cloud(300, k, 0.0, 0)).collect();
        let mut bad = frames.clone();
        bad[1].vx.iter_mut().for_each(|v| *v += 0.5);
        let (mut ta, mut tb) = (Tracker::default(), Tracker::default());
        let cmp: Vec<_> = (0..3)
            .map(|i| compare_frame(i as i64 + 1, &frames[i], &bad[i], &mut ta, &mut tb, 16))
            .collect();
        let tol = Tolerance::default();
        let s = metric_summaries(&cmp, &tol);
        assert_eq!(s.len(), 9);
        let speed = s.iter().find(|m| m.metric == "mean_speed").unwrap();
        assert_eq!((speed.worst_frame, speed.failed_frames), (Some(2), 1));
        assert!(speed.worst > 0.01, "{speed:?}");
        let alive = s.iter().find(|m| m.metric == "alive").unwrap();
        assert_eq!((alive.worst, alive.failed_frames), (0.0, 0));
        assert_eq!(alive.limit, "relative error ≤ 0");
        // a NaN metric fails and is the worst
        let mut c = cmp[0].clone();
        c.w1_speed = f64::NAN;
        let m = frame_metrics(&c, &tol);
        assert!(!m.iter().find(|m| m.metric == "w1_speed").unwrap().passed());
    }

    #[test]
    fn median_and_relative_errors() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(vec![]).is_nan());
        assert_eq!(rel_count(0, 3), 3.0);
        assert_eq!(rel_count(100, 90), 0.1);
    }
}
