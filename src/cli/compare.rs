//! `fireflakes compare`: per-frame curves and distribution distances between two cache sequences,
//! and the golden-regression gate (`--golden DIR`).

use anyhow::{bail, Context};
use fireflakes::cache;
use fireflakes::evaluate::compare::{self, FrameComparison, Tolerance, Tracker};
use fireflakes::flakes::Flakes;
use fireflakes::plot::{figure, Chart};
use fireflakes::sequence::{self, Missing, Sequence};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::value;
use super::{Progress, ProgressMode};
use fireflakes::limits;

#[derive(clap::Args, Debug)]
pub struct CompareArgs {
    /// Reference cache pattern (e.g. 'physics/flakes.$F4.bgeo'); with --golden, the candidate.
    #[arg(value_name = "A_PATTERN")]
    pub a: String,
    /// Cache pattern to compare against A.
    #[arg(value_name = "B_PATTERN")]
    pub b: Option<String>,
    /// Golden directory: the reference caches, named like the candidate's files. Exit 1 when any
    /// frame drifts beyond the tolerances, with a report of frame, metric, expected and got.
    #[arg(long, value_name = "DIR")]
    pub golden: Option<PathBuf>,
    /// Frames to compare (default: every frame of A on disk).
    #[arg(long, value_parser = value::frame_list)]
    pub frames: Option<String>,
    /// Relative error allowed per frame on born/alive counts and on mean speed/temperature
    /// (golden check); overrides --count-tolerance and --value-tolerance.
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE))]
    pub tolerance: Option<f64>,
    /// Relative error allowed on born/alive counts (golden check).
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), default_value_t = Tolerance::default().count)]
    pub count_tolerance: f64,
    /// Relative error allowed on mean speed and mean temperature (golden check).
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), default_value_t = Tolerance::default().value)]
    pub value_tolerance: f64,
    /// Minimum occupancy-histogram overlap per frame (golden check).
    #[arg(long, value_parser = value::f64_in(limits::UNIT), default_value_t = Tolerance::default().overlap)]
    pub min_overlap: f64,
    /// Largest normalised Wasserstein-1 distance of positions and speeds (golden check).
    #[arg(long, value_parser = value::f64_in(limits::NON_NEGATIVE), default_value_t = Tolerance::default().w1)]
    pub max_w1: f64,
    /// Occupancy histogram bins per axis (0 = automatic from the point count, ~32 points per bin).
    #[arg(long, value_parser = value::usize_in(limits::BINS), default_value_t = 0)]
    pub bins: usize,
    /// Names of A and B in the report and the plot.
    #[arg(long, value_delimiter = ',', default_values_t = ["A".to_string(), "B".to_string()])]
    pub labels: Vec<String>,
    /// Write the curves (born, alive, mean speed, occupancy overlap) as a PNG.
    #[arg(long, value_name = "PNG")]
    pub plot: Option<PathBuf>,
    /// Print the per-frame numbers, the summary and any drifts as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Files of both sides, frame by frame.
fn pairs(args: &CompareArgs) -> anyhow::Result<Vec<(i64, PathBuf, PathBuf)>> {
    let wanted = args
        .frames
        .as_deref()
        .map(sequence::parse_frames)
        .transpose()
        .context("--frames")?;
    let (ref_pattern, cand_pattern) = match (&args.golden, &args.b) {
        (Some(dir), None) => {
            let name = Path::new(&args.a)
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .context("candidate pattern has no file name")?;
            (
                dir.join(name).to_string_lossy().into_owned(),
                args.a.clone(),
            )
        }
        (None, Some(b)) => (args.a.clone(), b.clone()),
        (Some(_), Some(_)) => {
            bail!("--golden DIR takes one candidate pattern, not two")
        }
        (None, None) => bail!("give two cache patterns, or --golden DIR and one candidate"),
    };
    let a = Sequence::parse(&ref_pattern)?;
    let b = Sequence::parse(&cand_pattern)?;
    let sa = a
        .resolve(wanted.as_deref(), Missing::Error)
        .with_context(|| format!("reading {ref_pattern}"))?;
    if sa.is_empty() {
        bail!("{ref_pattern}: no cache files found");
    }
    let frames: Vec<i64> = sa.iter().map(|s| s.frame).collect();
    let sb = b
        .resolve(Some(&frames), Missing::Error)
        .with_context(|| format!("reading {cand_pattern}"))?;
    Ok(sa
        .into_iter()
        .zip(sb)
        .map(|(x, y)| (x.frame, x.path, y.path))
        .collect())
}

fn read(path: &Path) -> anyhow::Result<Flakes> {
    Ok(cache::read(path)?)
}

pub fn run(args: &CompareArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let files = pairs(args)?;
    if let Some(p) = &args.plot {
        // the plot must not replace one of the caches it compares
        let mut inputs = fireflakes::atomic::Inputs::new();
        for (_, a, b) in &files {
            inputs.add(a);
            inputs.add(b);
        }
        fireflakes::atomic::refuse_overwrite(&inputs, "plot", p)?;
    }
    let mut bar = Progress::new(progress, files.len() as u64, "compare");
    let (mut ta, mut tb) = (Tracker::default(), Tracker::default());
    let mut frames: Vec<FrameComparison> = Vec::with_capacity(files.len());
    for (frame, pa, pb) in &files {
        let (fa, fb) = rayon::join(|| read(pa), || read(pb));
        let (fa, fb) = (fa?, fb?);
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
    let drifts = if args.golden.is_some() {
        compare::golden_drifts(&frames, &tol)
    } else {
        Vec::new()
    };
    let la = args.labels.first().map(String::as_str).unwrap_or("A");
    let lb = args.labels.get(1).map(String::as_str).unwrap_or("B");
    if let Some(p) = &args.plot {
        plot(&frames, la, lb).save_png(p)?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "labels": [la, lb],
                "frames": frames,
                "summary": summary,
                "golden": args.golden.as_ref().map(|_| serde_json::json!({
                    "tolerance": tol, "passed": drifts.is_empty(), "drifts": drifts })),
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
        for d in &drifts {
            println!("DRIFT {d}");
        }
    }
    let verdict = if args.golden.is_none() {
        String::new()
    } else if drifts.is_empty() {
        " — golden check passed".into()
    } else {
        format!(" — golden check FAILED: {} drift(s)", drifts.len())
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
    Ok(if drifts.is_empty() {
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
