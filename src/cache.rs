//! Every flake cache format by extension: the pure-Rust ones from [`fireflakes_caches`]
//! (.bgeo/.bgeo.gz/.geo/.geo.gz, PLY, .usda) and VDB points through the OpenVDB bridge.

pub use fireflakes_caches::*;

use crate::error::{Error, Result};
use crate::flakes::Flakes;
use crate::meta::MetaValue;
use std::path::Path;

/// Write `flakes` to `path` in the format its extension names. Atomic: on error the target is left
/// as it was and no temporary file stays behind.
pub fn write(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<()> {
    match format_for(path)? {
        Format::Vdb => write_vdb(path, flakes, meta),
        _ => fireflakes_caches::write(path, flakes, meta),
    }
}

/// Read a cache written by this tool (or by Houdini / any PLY writer / any OpenVDB points writer
/// for the point attributes). VDB points come back sorted by id.
pub fn read(path: &Path) -> Result<Flakes> {
    match format_for(path)? {
        Format::Vdb => Ok(sort_by_id(&crate::vdb::read_points(path)?)),
        _ => fireflakes_caches::read(path),
    }
}

/// [`read`], and which attributes the file held (for a `.vdb` the points' attribute names; a
/// reader fills absent ones with defaults, so a trainer must know).
pub fn read_with_attributes(path: &Path) -> Result<(Flakes, Attributes)> {
    match format_for(path)? {
        Format::Vdb => {
            let (f, a) = crate::vdb::read_points_with_attributes(path)?;
            Ok((sort_by_id(&f), a))
        }
        _ => fireflakes_caches::read_with_attributes(path),
    }
}

/// VDB points through the OpenVDB bridge (atomic there): a PointDataGrid "flakes" with voxel size
/// `meta.voxel_size`, file metadata `fireflakes_frame`, `fireflakes_fps`, `creator`.
fn write_vdb(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<()> {
    prepare_vdb(path, flakes, meta)?.write()
}

/// A cache whose encoding no longer needs the flakes: built from them on one thread, written
/// (encoded, atomically) on another. Only VDB points have one ([`prepare`]): their grid holds a
/// copy of every attribute, so a run hands the grid to its writer instead of a copy of the
/// flakes, and the frame's flakes are held once instead of twice.
#[derive(Debug)]
pub struct Prepared {
    path: std::path::PathBuf,
    grid: crate::vdb::PointsGrid,
    metadata: Vec<(String, MetaValue)>,
}

impl Prepared {
    /// Write the cache to the path it was prepared for (the same bytes as [`write()`]).
    pub fn write(self) -> Result<()> {
        self.grid.write(&self.path, &self.metadata)
    }
}

/// Whether caches of `format` are [`prepare`]d (known before a run starts).
pub fn prepares(format: Format) -> bool {
    format == Format::Vdb
}

/// The cache [`write()`] would write to `path`, built now and written by [`Prepared::write`]
/// (later, on any thread); `None` for the formats that encode straight from the flakes
/// ([`prepares`] is false).
pub fn prepare(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<Option<Prepared>> {
    match format_for(path)? {
        Format::Vdb => prepare_vdb(path, flakes, meta).map(Some),
        _ => Ok(None),
    }
}

fn prepare_vdb(path: &Path, flakes: &Flakes, meta: &CacheMeta) -> Result<Prepared> {
    if !(meta.voxel_size.is_finite() && meta.voxel_size > 0.0) {
        return Err(Error::invalid(
            path,
            format!(
                "VDB points need a positive voxel size, got {}",
                meta.voxel_size
            ),
        ));
    }
    if !flakes.check() {
        return Err(Error::invalid(
            path,
            "flake columns have different lengths (internal error)",
        ));
    }
    let metadata = vec![
        ("fireflakes_frame".to_string(), MetaValue::Int(meta.frame)),
        ("fireflakes_fps".to_string(), MetaValue::Float(meta.fps)),
        (
            "creator".to_string(),
            MetaValue::Str(concat!("fireflakes ", env!("CARGO_PKG_VERSION")).to_string()),
        ),
    ];
    let grid = crate::vdb::build_points(path, flakes, meta.voxel_size, meta.with_cd)?;
    Ok(Prepared {
        path: path.to_path_buf(),
        grid,
        metadata,
    })
}

/// The frames of one animated `.usda` (a stage written by `run --output flakes.usda`): every time
/// sample, read once.
#[derive(Debug)]
pub struct AnimatedStage {
    pub path: std::path::PathBuf,
    /// (frame, flakes) in frame order.
    frames: Vec<(i64, Flakes)>,
}

impl AnimatedStage {
    /// The stage at `path` when it is one: a `.usda` whose points have time samples (at whole
    /// frames; a fractional time code is an error naming the file). `None` for any other file.
    pub fn open(path: &Path) -> Result<Option<AnimatedStage>> {
        if format_for(path).ok() != Some(Format::Usda) || !path.is_file() {
            return Ok(None);
        }
        let samples = fireflakes_caches::usd::read_samples(path)?;
        if samples.is_empty() {
            return Ok(None);
        }
        let mut frames = Vec::with_capacity(samples.len());
        for (t, f) in samples {
            if t.fract() != 0.0 || !t.is_finite() || t.abs() > 1e15 {
                return Err(Error::invalid(
                    path,
                    format!("time code {t} is not a whole frame"),
                ));
            }
            frames.push((t as i64, f));
        }
        frames.sort_by_key(|f| f.0);
        Ok(Some(AnimatedStage {
            path: path.to_path_buf(),
            frames,
        }))
    }

    /// The frames it holds, in order.
    pub fn frames(&self) -> Vec<i64> {
        self.frames.iter().map(|f| f.0).collect()
    }

    /// The flakes at `frame`, if the stage has a sample there.
    pub fn get(&self, frame: i64) -> Option<&Flakes> {
        self.frames
            .binary_search_by_key(&frame, |f| f.0)
            .ok()
            .map(|i| &self.frames[i].1)
    }
}

/// One frame of a flake-cache sequence: its own file, or a time sample of an animated stage.
#[derive(Clone, Debug)]
pub struct CacheFrame {
    pub frame: i64,
    /// The file (the stage's for a time sample).
    pub path: std::path::PathBuf,
    /// The frame whose data this is (differs from `frame` for `Missing::Hold`).
    pub source_frame: i64,
    stage: Option<std::sync::Arc<AnimatedStage>>,
}

impl CacheFrame {
    /// The flakes of the frame.
    pub fn read(&self) -> Result<Flakes> {
        match &self.stage {
            None => read(&self.path),
            Some(s) => s.get(self.source_frame).cloned().ok_or_else(|| {
                Error::invalid(
                    &self.path,
                    format!("has no time sample at frame {}", self.source_frame),
                )
            }),
        }
    }
}

/// The frames of a flake-cache pattern: the files of a pattern with a frame token, or — a `.usda`
/// with no frame token holding time samples — the stage's time samples (startTimeCode ..
/// endTimeCode); any other single file is frame 0 (or every requested frame). `frames`: the frames
/// wanted (default: all there are), `missing`: what to do with a wanted frame that is not there.
pub fn cache_frames(
    pattern: &str,
    frames: Option<&[i64]>,
    missing: crate::sequence::Missing,
) -> Result<Vec<CacheFrame>> {
    use crate::sequence::{Missing, Sequence};
    let seq = Sequence::parse(pattern)?;
    let stage = if seq.is_single() {
        AnimatedStage::open(Path::new(pattern))?
    } else {
        None
    };
    let Some(stage) = stage else {
        return Ok(seq
            .resolve(frames, missing)?
            .into_iter()
            .map(|s| CacheFrame {
                frame: s.frame,
                source_frame: s.held_from.unwrap_or(s.frame),
                path: s.path,
                stage: None,
            })
            .collect());
    };
    let on = stage.frames();
    let stage = std::sync::Arc::new(stage);
    let wanted = frames.map_or_else(|| on.clone(), <[i64]>::to_vec);
    let mut out = Vec::with_capacity(wanted.len());
    for f in wanted {
        let src = if on.binary_search(&f).is_ok() {
            f
        } else {
            match missing {
                Missing::Skip => continue,
                Missing::Hold => {
                    let i = on.partition_point(|&x| x < f);
                    on[i.saturating_sub(1)]
                }
                Missing::Error => {
                    return Err(Error::invalid(
                        &stage.path,
                        format!(
                            "has no time sample at frame {f} (its frames: {}..{})",
                            on[0],
                            on[on.len() - 1]
                        ),
                    ))
                }
            }
        };
        out.push(CacheFrame {
            frame: f,
            path: stage.path.clone(),
            source_frame: src,
            stage: Some(stage.clone()),
        });
    }
    Ok(out)
}
