//! `fireflakes compare`: per-frame curves and distribution distances between two cache sequences,
//! and the golden-regression gate (`--golden DIR`).

use anyhow::{bail, Context};
use fireflakes::cache::{self, CacheFrame};
use fireflakes::evaluate::compare::{
    self, Drift, FrameComparison, FrameSets, NonFiniteValue, Tolerance, Tracker,
};
use fireflakes::flakes::Flakes;
use fireflakes::plot::{figure, Chart};
use fireflakes::sequence::{self, Missing, Sequence};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::choice::choice;
use super::inspect::fmt_ranges;
use super::value;
use super::{Progress, ProgressMode};
use fireflakes::limits;

#[derive(clap::Args, Debug)]
pub struct CompareArgs {
    /// Reference cache pattern (e.g. 'physics/flakes.$F4.bgeo', or one animated .usda: its time
    /// samples are the frames); with --golden, the candidate.
    #[arg(value_name = "A_PATTERN")]
    pub a: String,
    /// Cache pattern to compare against A.
    #[arg(value_name = "B_PATTERN")]
    pub b: Option<String>,
    /// Golden reference: a directory holding caches named like the candidate's files, or a cache
    /// pattern with a frame token (another format works: 'gold/fl.$F4.ply'). The frame sets must
    /// match exactly (unless --frames names the frames to check on both sides); exit 1 when a
    /// frame is missing on either side, holds a non-finite value, or drifts beyond a tolerance.
    #[arg(long, value_name = "DIR_OR_PATTERN")]
    pub golden: Option<String>,
    /// Frames to compare, default every frame of A on disk (with --golden: every frame of both).
    /// Syntax: A-B (inclusive), A-BxS (every S-th frame from A), single frames and lists A,B,C-D,
    /// negative frames -5--1.
    #[arg(long, value_parser = value::frame_list, value_name = "LIST", allow_hyphen_values = true)]
    pub frames: Option<String>,
    /// Without --golden: what to do with frames missing on either side (error, hold the closest
    /// earlier frame, skip the frame). The golden gate accepts only error.
    #[arg(long, value_parser = choice::<Missing>(), default_value = "error")]
    pub missing: Missing,
    /// Relative error allowed per frame on born/alive counts and on mean speed/temperature
    /// (golden check; dimensionless, |b − a| / |a|); overrides --count-tolerance and
    /// --value-tolerance.
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), value_name = "REL")]
    pub tolerance: Option<f64>,
    /// Relative error allowed on born/alive counts (golden check; dimensionless, |b − a| / max(a, 1)).
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), value_name = "REL", default_value_t = Tolerance::default().count)]
    pub count_tolerance: f64,
    /// Relative error allowed on mean speed and mean temperature (golden check; dimensionless).
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), value_name = "REL", default_value_t = Tolerance::default().value)]
    pub value_tolerance: f64,
    /// Minimum occupancy-histogram overlap per frame (golden check; 0..1, 1 = identical).
    #[arg(long, value_parser = value::f64_in(limits::UNIT), value_name = "FRACTION", default_value_t = Tolerance::default().overlap)]
    pub min_overlap: f64,
    /// Largest Wasserstein-1 distance of positions (per axis, divided by the axis extent) and
    /// speeds (divided by A's mean speed) per frame (golden check; dimensionless).
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), value_name = "W1", default_value_t = Tolerance::default().w1)]
    pub max_w1: f64,
    /// Occupancy histogram bins per axis, 0..=256 (0 = automatic from the point count, ~32 points
    /// per bin).
    #[arg(long, value_parser = value::usize_in(limits::BINS), value_name = "N", default_value_t = 0)]
    pub bins: usize,
    /// Names of A and B in the report and the plot.
    #[arg(long, value_delimiter = ',', default_values_t = ["A".to_string(), "B".to_string()])]
    pub labels: Vec<String>,
    /// Write the curves (born, alive, mean speed, occupancy overlap) as a PNG.
    #[arg(long, value_name = "PNG")]
    pub plot: Option<PathBuf>,
    /// Print the per-frame numbers, the summary and the golden verdict per frame as JSON
    /// (docs/json.md, fireflakes.compare/1).
    #[arg(long)]
    pub json: bool,
}

/// What the comparison reads: the file pairs, and (golden) the two frame sets.
struct Plan {
    ref_pattern: String,
    cand_pattern: String,
    files: Vec<(i64, CacheFrame, CacheFrame)>,
    sets: Option<FrameSets>,
}

/// The golden side's pattern: `--golden` itself when it has a frame token (or names a file),
/// else the directory joined with the candidate's file name.
fn golden_pattern(golden: &str, candidate: &str) -> anyhow::Result<String> {
    let seq = Sequence::parse(golden).context("--golden")?;
    let p = Path::new(golden);
    if !seq.is_single() || p.is_file() {
        return Ok(golden.to_string());
    }
    if !p.is_dir() {
        bail!("--golden {golden}: not a directory, a file or a pattern with a frame token");
    }
    let name = Path::new(candidate)
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .context("the candidate pattern has no file name")?;
    Ok(p.join(name).to_string_lossy().into_owned())
}

/// The frames of a sequence on disk (a single file is frame 0, an animated .usda its time
/// samples).
fn on_disk(pattern: &str) -> anyhow::Result<Vec<CacheFrame>> {
    let seq = Sequence::parse(pattern)?;
    if seq.is_single() && !Path::new(pattern).exists() {
        return Ok(vec![]);
    }
    Ok(cache::cache_frames(pattern, None, Missing::Error)?)
}

fn plan(args: &CompareArgs) -> anyhow::Result<Plan> {
    let wanted = args
        .frames
        .as_deref()
        .map(sequence::parse_frames)
        .transpose()
        .context("--frames")?;
    match (&args.golden, &args.b) {
        (Some(golden), None) => {
            if args.missing != Missing::Error {
                bail!(
                    "--missing: the golden gate needs every frame on both sides (a missing frame fails it); restrict the frames with --frames instead"
                );
            }
            let ref_pattern = golden_pattern(golden, &args.a)?;
            let g = on_disk(&ref_pattern).with_context(|| format!("--golden {ref_pattern}"))?;
            let c = on_disk(&args.a).with_context(|| args.a.clone())?;
            let gf: Vec<i64> = g.iter().map(|x| x.frame).collect();
            let cf: Vec<i64> = c.iter().map(|x| x.frame).collect();
            let sets = compare::frame_sets(&gf, &cf, wanted.as_deref());
            let path = |v: &[CacheFrame], f: i64| {
                v.iter()
                    .find(|x| x.frame == f)
                    .cloned()
                    .expect("a common frame")
            };
            let files = sets
                .common
                .iter()
                .map(|&f| (f, path(&g, f), path(&c, f)))
                .collect();
            Ok(Plan {
                ref_pattern,
                cand_pattern: args.a.clone(),
                files,
                sets: Some(sets),
            })
        }
        (None, Some(b)) => {
            let sa = cache::cache_frames(&args.a, wanted.as_deref(), args.missing)
                .with_context(|| format!("reading {}", args.a))?;
            if sa.is_empty() {
                bail!("{}: no cache files found", args.a);
            }
            let frames: Vec<i64> = sa.iter().map(|s| s.frame).collect();
            let sb = cache::cache_frames(b, Some(&frames), args.missing)
                .with_context(|| format!("reading {b}"))?;
            // with --missing skip, a frame missing on either side is left out
            let files = sa
                .into_iter()
                .filter_map(|x| {
                    sb.iter()
                        .find(|y| y.frame == x.frame)
                        .map(|y| (x.frame, x.clone(), y.clone()))
                })
                .collect();
            Ok(Plan {
                ref_pattern: args.a.clone(),
                cand_pattern: b.clone(),
                files,
                sets: None,
            })
        }
        (Some(_), Some(_)) => bail!("--golden takes one candidate pattern, not two"),
        (None, None) => bail!("give two cache patterns, or --golden DIR and one candidate"),
    }
}

fn read(f: &CacheFrame) -> anyhow::Result<Flakes> {
    Ok(f.read()?)
}

/// The golden verdict of one frame.
#[derive(serde::Serialize)]
struct Verdict {
    frame: i64,
    passed: bool,
    /// "golden" or "candidate" when the frame's file is missing on that side.
    missing: Option<&'static str>,
    non_finite: Vec<NonFiniteValue>,
    drifts: Vec<Drift>,
}

pub fn run(args: &CompareArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let golden = args.golden.is_some();
    let plan = plan(args)?;
    let files = &plan.files;
    if let Some(p) = &args.plot {
        // the plot must not replace one of the caches it compares
        let mut inputs = fireflakes::atomic::Inputs::new();
        for (_, a, b) in files {
            inputs.add(&a.path);
            inputs.add(&b.path);
        }
        fireflakes::atomic::refuse_overwrite(&inputs, "plot", p)?;
    }
    let mut bar = Progress::new(progress, files.len() as u64, "compare");
    let (mut ta, mut tb) = (Tracker::default(), Tracker::default());
    let mut frames: Vec<FrameComparison> = Vec::with_capacity(files.len());
    let mut bad_values: Vec<NonFiniteValue> = Vec::new();
    for (frame, pa, pb) in files {
        let (fa, fb) = rayon::join(|| read(pa), || read(pb));
        let (fa, fb) = (fa?, fb?);
        if golden {
            bad_values.extend(compare::non_finite(*frame, "golden", &fa));
            bad_values.extend(compare::non_finite(*frame, "candidate", &fb));
        }
        frames.push(compare::compare_frame(
            *frame, &fa, &fb, &mut ta, &mut tb, args.bins,
        ));
        bar.inc(&format!("frame {frame}"));
    }
    bar.finish();
    let summary = compare::summarize(&frames);
    let tol = Tolerance {
        count: args.tolerance.unwrap_or(args.count_tolerance),
        value: args.tolerance.unwrap_or(args.value_tolerance),
        overlap: args.min_overlap,
        w1: args.max_w1,
    };
    let drifts = if golden {
        compare::golden_drifts(&frames, &tol)
    } else {
        Vec::new()
    };
    let metrics = compare::metric_summaries(&frames, &tol);
    let sets = plan.sets.clone().unwrap_or_default();
    let passed = sets.matched() && bad_values.is_empty() && drifts.is_empty();
    let la = args.labels.first().map(String::as_str).unwrap_or("A");
    let lb = args.labels.get(1).map(String::as_str).unwrap_or("B");
    if let Some(p) = &args.plot {
        plot(&frames, la, lb).save_png(p)?;
    }
    if args.json {
        let golden_doc = golden.then(|| {
            let mut all: Vec<i64> = sets.common.clone();
            all.extend(&sets.missing_in_golden);
            all.extend(&sets.missing_in_candidate);
            all.sort_unstable();
            all.dedup();
            let verdicts: Vec<Verdict> = all
                .iter()
                .map(|&f| {
                    let missing = if sets.missing_in_golden.contains(&f) {
                        Some("golden")
                    } else if sets.missing_in_candidate.contains(&f) {
                        Some("candidate")
                    } else {
                        None
                    };
                    let non_finite: Vec<NonFiniteValue> = bad_values
                        .iter()
                        .filter(|b| b.frame == f)
                        .cloned()
                        .collect();
                    let drifts: Vec<Drift> =
                        drifts.iter().filter(|d| d.frame == f).cloned().collect();
                    Verdict {
                        frame: f,
                        passed: missing.is_none() && non_finite.is_empty() && drifts.is_empty(),
                        missing,
                        non_finite,
                        drifts,
                    }
                })
                .collect();
            serde_json::json!({
                "golden": plan.ref_pattern,
                "candidate": plan.cand_pattern,
                "passed": passed,
                "tolerance": tol,
                "metrics": metrics,
                "frame_sets": sets,
                "non_finite": bad_values,
                "drifts": drifts,
                "verdicts": verdicts,
            })
        });
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "schema": "fireflakes.compare/1",
                "labels": [la, lb],
                "frames": frames,
                "summary": summary,
                "golden": golden_doc,
            }))?
        );
    } else {
        println!(
            "{:>7} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9} {:>8} {:>8}",
            "frame",
            format!("born {la}"),
            format!("born {lb}"),
            format!("alive {la}"),
            format!("alive {lb}"),
            format!("speed {la}"),
            format!("speed {lb}"),
            "overlap",
            "W1 pos"
        );
        for f in &frames {
            println!(
                "{:>7} {:>8} {:>8} {:>8} {:>8} {:>9.4} {:>9.4} {:>8.3} {:>8.4}",
                f.frame,
                f.a.born,
                f.b.born,
                f.a.alive,
                f.b.alive,
                f.a.mean_speed,
                f.b.mean_speed,
                f.occupancy_overlap,
                f.w1_position.iter().sum::<f64>() / 3.0
            );
        }
        if golden {
            println!(
                "\ngolden check of {} against {}:",
                plan.cand_pattern, plan.ref_pattern
            );
            println!(
                "  {:<18} {:<28} {:>12} {:>8} {:>7}",
                "metric", "tolerance", "worst", "frame", "failed"
            );
            for m in &metrics {
                println!(
                    "  {:<18} {:<28} {:>12.6} {:>8} {:>7}",
                    m.metric,
                    m.limit,
                    m.worst,
                    m.worst_frame.map_or("-".into(), |f| f.to_string()),
                    m.failed_frames
                );
            }
            if !sets.missing_in_golden.is_empty() {
                println!(
                    "MISSING in the golden set: frame(s) {} ({})",
                    fmt_ranges(&sets.missing_in_golden),
                    sets.missing_in_golden.len()
                );
            }
            if !sets.missing_in_candidate.is_empty() {
                println!(
                    "MISSING in the candidate: frame(s) {} ({})",
                    fmt_ranges(&sets.missing_in_candidate),
                    sets.missing_in_candidate.len()
                );
            }
            for b in &bad_values {
                println!("NON-FINITE {b}");
            }
        }
        for d in &drifts {
            println!("DRIFT {d}");
        }
    }
    let verdict = if !golden {
        String::new()
    } else if passed {
        " — golden check passed".into()
    } else {
        let mut why = Vec::new();
        let missing = sets.missing_in_golden.len() + sets.missing_in_candidate.len();
        if missing > 0 {
            why.push(format!("{missing} frame(s) missing"));
        }
        if !bad_values.is_empty() {
            why.push(format!(
                "{} frame(s) with non-finite values",
                bad_values.len()
            ));
        }
        if !drifts.is_empty() {
            why.push(format!("{} drift(s)", drifts.len()));
        }
        format!(" — golden check FAILED: {}", why.join(", "))
    };
    eprintln!(
        "compared {} frames: median relative error born {:.3}, alive {:.3}, mean speed {:.3}; occupancy overlap {:.3}; total born {la} {} / {lb} {}{verdict}",
        summary.frames,
        summary.born_median_rel_error,
        summary.alive_median_rel_error,
        summary.mean_speed_median_rel_error,
        summary.occupancy_overlap_median,
        summary.total_born_a,
        summary.total_born_b,
    );
    Ok(if passed {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// Born, alive, mean speed (the paper's Figs. 6–8) and the occupancy overlap, one chart each.
pub fn plot(frames: &[FrameComparison], la: &str, lb: &str) -> fireflakes::plot::Image {
    let curve = |f: &dyn Fn(&FrameComparison) -> f64| -> Vec<(f64, f64)> {
        frames.iter().map(|c| (c.frame as f64, f(c))).collect()
    };
    let charts = [
        Chart::new("Born per frame", "frame", "flakes")
            .with(la, curve(&|c| c.a.born as f64))
            .with(lb, curve(&|c| c.b.born as f64)),
        Chart::new("Alive", "frame", "flakes")
            .with(la, curve(&|c| c.a.alive as f64))
            .with(lb, curve(&|c| c.b.alive as f64)),
        Chart::new("Mean speed", "frame", "world units / s")
            .with(la, curve(&|c| c.a.mean_speed))
            .with(lb, curve(&|c| c.b.mean_speed)),
        Chart::new("Occupancy overlap", "frame", "histogram intersection")
            .with(&format!("{la} vs {lb}"), curve(&|c| c.occupancy_overlap)),
    ];
    figure(&charts, 2, 520, 320)
}
