//! Learning a studio's own ember look from existing fire + flake caches (docs/training.md): pair
//! the frames of a fire sequence with those of its flake cache, stream them into a
//! [`CacheCollector`], and evaluate a model's run against a reference cache (`compare` metrics).
//!
//! Every fire frame is read through [`FireInput`] (grid names, units, NaN policy, scales), every
//! flake frame through [`cache::read_with_attributes`] (any format the tool reads).

use crate::cache;
use crate::error::{Error, Result};
use crate::evaluate::compare::{self, FrameComparison, Summary, Tracker};
use crate::flakes::Flakes;
use crate::input::{FireInput, FrameFile};
use crate::sequence::{Missing, Sequence};
use crate::session::{FrameSink, Observer, RunReport, RunSpec, Session};
use crate::train::caches::{CacheCollector, CacheFrameCounts, FlakeFrame};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// One frame of a fire + flake pair.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PairedFrame {
    pub frame: i64,
    pub fire: PathBuf,
    pub flakes: PathBuf,
}

fn span(f: &[i64]) -> String {
    match (f.first(), f.last()) {
        (Some(a), Some(b)) if a == b => format!("frame {a}"),
        (Some(a), Some(b)) => format!("frames {a}-{b} ({} on disk)", f.len()),
        _ => "no frames".into(),
    }
}

/// The frames of a fire input and a flake cache pattern, paired. With `frames`, every one must
/// exist on both sides; otherwise the frames on disk must be the same contiguous range on both
/// sides: a frame missing on either side is an error of `field` (the flake pattern's) naming both
/// ranges and the file it looked for; with a list, [`Error::MissingFrame`].
pub fn pair_frames(
    fire: &FireInput,
    flakes: &str,
    frames: Option<&[i64]>,
    field: &str,
) -> Result<Vec<PairedFrame>> {
    let fseq = fire.sequence()?;
    let lseq = Sequence::parse(flakes)?;
    let (ff, lf) = match frames {
        Some(list) => (
            fseq.resolve(Some(list), Missing::Error)?,
            lseq.resolve(Some(list), Missing::Error)?,
        ),
        None => {
            let ff = fseq.resolve(None, Missing::Error)?;
            let lf = lseq.resolve(None, Missing::Error)?;
            if ff.is_empty() {
                return Err(Error::invalid(
                    crate::error::Subject::named(format!("fire {}", fire.pattern)),
                    "no frames found on disk",
                ));
            }
            if lf.is_empty() {
                return Err(Error::invalid(
                    crate::error::Subject::named(format!("flakes {flakes}")),
                    "no frames found on disk",
                ));
            }
            let a: Vec<i64> = ff.iter().map(|s| s.frame).collect();
            let b: Vec<i64> = lf.iter().map(|s| s.frame).collect();
            let lo = a[0].min(b[0]);
            let hi = a[a.len() - 1].max(b[b.len() - 1]);
            for f in lo..=hi {
                let (in_a, in_b) = (a.binary_search(&f).is_ok(), b.binary_search(&f).is_ok());
                if in_a && in_b {
                    continue;
                }
                let path = if in_b {
                    fseq.path_for(f)
                } else {
                    lseq.path_for(f)
                };
                return Err(Error::Param {
                    field: field.into(),
                    msg: format!(
                        "the fire ({}) has {} and the flakes ({flakes}) {}: frame {f}: {} does \
                         not exist",
                        fire.pattern,
                        span(&a),
                        span(&b),
                        path.display()
                    ),
                });
            }
            (ff, lf)
        }
    };
    Ok(ff
        .into_iter()
        .zip(lf)
        .map(|(a, b)| PairedFrame {
            frame: a.frame,
            fire: a.path,
            flakes: b.path,
        })
        .collect())
}

/// Reads one flake frame (any cache format) with its attribute presence.
pub fn read_flake_frame(frame: i64, path: &Path) -> Result<FlakeFrame> {
    let (flakes, attrs) = cache::read_with_attributes(path)?;
    Ok(FlakeFrame {
        frame,
        path: path.to_path_buf(),
        flakes,
        attrs,
    })
}

/// Streams the paired frames into `col` (the fire and flake file of a frame are read in parallel),
/// calling `on_frame` with the counts of every finished frame.
pub fn collect(
    fire: &FireInput,
    frames: &[PairedFrame],
    col: &mut CacheCollector,
    mut on_frame: impl FnMut(&CacheFrameCounts),
) -> Result<()> {
    for p in frames {
        let (fr, fl) = rayon::join(
            || fire.read(p.frame, &p.fire),
            || read_flake_frame(p.frame, &p.flakes),
        );
        if let Some(c) = col.push(fr?, fl?)? {
            on_frame(&c);
        }
    }
    Ok(())
}

/// The total births a cache shows (ids new since the previous frame; every flake of the first),
/// as `compare` counts them.
pub fn reference_births(frames: &[PairedFrame]) -> Result<u64> {
    let mut t = Tracker::default();
    let mut total = 0u64;
    for p in frames {
        let f = cache::read(&p.flakes)?;
        total += t.summarize(p.frame, &f).born as u64;
    }
    Ok(total)
}

/// A sink comparing every frame of a run with the reference cache of the same frame.
type CompareState = Arc<Mutex<(Tracker, Tracker, Vec<FrameComparison>)>>;

struct CompareSink {
    reference: Vec<PairedFrame>,
    state: CompareState,
}

impl FrameSink for CompareSink {
    fn write(&self, frame: i64, flakes: &Flakes, _voxel_size: f64) -> Result<()> {
        let p = self
            .reference
            .iter()
            .find(|p| p.frame == frame)
            .ok_or_else(|| Error::param("eval_flakes", format!("no reference frame {frame}")))?;
        let r = cache::read(&p.flakes)?;
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let (ta, tb, out) = &mut *st;
        out.push(compare::compare_frame(frame, &r, flakes, ta, tb, 0));
        Ok(())
    }
}

/// A model's run over a fire sequence compared with a reference cache.
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    /// Total births of the reference (the run is calibrated to it).
    pub reference_births: u64,
    pub summary: Summary,
    /// The median born error over the frames where the reference has births (the plain median
    /// is dominated by 0-birth frames, where any birth is an error of 100 % or more).
    pub born_median_rel_error_birth_frames: f64,
    pub frames: Vec<FrameComparison>,
    /// The calibrated amount.
    pub amount: Option<f32>,
}

/// Runs `spec` (a neural run, its output ignored) over `frames`' fire files with `--target-count`
/// = the reference's births and compares every frame with the reference cache.
pub fn evaluate_run(
    mut spec: RunSpec,
    frames: &[PairedFrame],
    obs: &dyn Observer,
) -> Result<(Evaluation, RunReport)> {
    let births = reference_births(frames)?;
    spec.output = None;
    spec.checkpoint = None;
    spec.resume = false;
    spec.stats = None;
    spec.neural.target_count = Some(births);
    let files: Vec<FrameFile> = frames
        .iter()
        .map(|p| FrameFile {
            frame: p.frame,
            path: p.fire.clone(),
        })
        .collect();
    spec.input.fps = spec.params.fps;
    let source = Box::new(spec.input.clone());
    let state: CompareState = Arc::default();
    let sink = Box::new(CompareSink {
        reference: frames.to_vec(),
        state: state.clone(),
    });
    let mut session = Session::with_io(spec, files, source, Some(sink))?;
    let report = session.run(obs)?;
    drop(session);
    let cmp = std::mem::take(&mut state.lock().unwrap_or_else(|e| e.into_inner()).2);
    let summary = compare::summarize(&cmp);
    let born_birth_frames = compare::median(
        cmp.iter()
            .filter(|f| f.a.born > 0)
            .map(|f| compare::rel_count(f.a.born, f.b.born))
            .collect(),
    );
    Ok((
        Evaluation {
            reference_births: births,
            summary,
            born_median_rel_error_birth_frames: born_birth_frames,
            frames: cmp,
            amount: report.calibration.map(|c| c.amount),
        },
        report,
    ))
}
