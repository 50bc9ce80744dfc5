//! `fireflakes render`: orthographic preview frames of a flake cache sequence (and the fire behind
//! it) as linear EXR (`flakes.R/G/B`, `fire.R/G/B`, `A`) and/or tone-mapped PNG.

use super::choice::choice;
use super::value;
use anyhow::{bail, Context};
use fireflakes::cache;
use fireflakes::evaluate::render::{self, FireMode, RenderParams, View};
use fireflakes::field::FireFrame;
use fireflakes::limits;
use fireflakes::sequence::{self, Missing, Sequence};
use fireflakes::vdb;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::gridargs::GridArgs;
use super::{Progress, ProgressMode};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Flake cache pattern (any format the tool writes), e.g. 'flakes.$F4.bgeo', or one animated
    /// .usda (its time samples are the frames).
    #[arg(long, value_name = "PATTERN")]
    pub flakes: String,
    /// Fire sequence to show behind the flakes (and to frame the camera), e.g. 'fire.$F4.vdb'.
    #[arg(long, value_name = "PATTERN")]
    pub fire: Option<String>,
    /// Output pattern: .exr (linear HDR) or .png (tone-mapped), e.g. 'preview.$F4.exr'.
    #[arg(long, value_name = "PATTERN", alias = "out")]
    pub output: String,
    /// With an .exr output, also write a tone-mapped .png beside each frame.
    #[arg(long)]
    pub png: bool,
    /// Frames to render, default every frame of the flake cache on disk. Syntax: A-B (inclusive),
    /// A-BxS (every S-th frame from A), single frames and lists A,B,C-D, negative frames -5--1.
    #[arg(long, value_parser = value::frame_list, value_name = "LIST", allow_hyphen_values = true)]
    pub frames: Option<String>,
    /// What to do with requested frames missing on disk (flake cache or fire): error, hold the
    /// closest earlier frame, or skip the frame.
    #[arg(long, value_parser = choice::<Missing>(), default_value = "error")]
    pub missing: Missing,
    /// Image width in pixels (height follows the aspect of the framed bounds).
    #[arg(long, value_parser = value::usize_in(limits::IMAGE_SIZE), value_name = "PIXELS", default_value_t = 480)]
    pub width: usize,
    /// Orthographic camera direction.
    #[arg(long, value_parser = choice::<View>(), default_value = "front")]
    pub view: View,
    /// How the fire is drawn (when --fire is given).
    #[arg(long, value_parser = choice::<FireMode>(), default_value = "emission")]
    pub fire_mode: FireMode,
    /// Linear exposure multiplier (dimensionless).
    #[arg(long, value_parser = value::f32_in(limits::EXPOSURE), value_name = "FACTOR", default_value_t = 1.0)]
    pub exposure: f32,
    /// Motion-blur shutter as a fraction of a frame (0 = off, 0.5 = 180°).
    #[arg(long, value_parser = value::f32_in(limits::SHUTTER), value_name = "FRACTION", default_value_t = 0.5)]
    pub shutter: f32,
    /// Frames per second of the sequence, frames/s (for the shutter length).
    #[arg(long, value_parser = value::f32_in(limits::FPS), value_name = "FPS", default_value_t = 24.0)]
    pub fps: f32,
    /// Disc radius = pscale × this (dimensionless factor on the world-unit pscale), at least
    /// --min-radius pixels.
    #[arg(long, value_parser = value::f32_in(limits::POSITIVE_SCALE), value_name = "FACTOR", default_value_t = 1.0)]
    pub radius_scale: f32,
    /// Smallest disc radius, pixels.
    #[arg(long, value_parser = value::f32_in(limits::MIN_RADIUS_PX), value_name = "PIXELS", default_value_t = 0.8)]
    pub min_radius: f32,
    /// World bounds to frame "x0,y0,z0,x1,y1,z1", world units (default: the fire's domain, else
    /// the flakes').
    #[arg(long, value_name = "BOX", allow_hyphen_values = true)]
    pub bounds: Option<String>,
    #[command(flatten)]
    pub grids: GridArgs,
}

fn parse_bounds(s: &str) -> anyhow::Result<([f32; 3], [f32; 3])> {
    fireflakes::math::parse_box(s).map_err(|e| anyhow::anyhow!("--bounds: {e}"))
}

fn is_png(p: &Path) -> bool {
    p.extension()
        .map(|e| e.eq_ignore_ascii_case("png"))
        .unwrap_or(false)
}

pub fn run(args: &RenderArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let out = Sequence::parse(&args.output).context("--output")?;
    let probe = out.path_for(0);
    let ext_ok = probe
        .extension()
        .map(|e| e.eq_ignore_ascii_case("exr") || e.eq_ignore_ascii_case("png"))
        .unwrap_or(false);
    if !ext_ok {
        bail!(
            "--output {}: the extension must be .exr or .png",
            args.output
        );
    }
    let wanted = args
        .frames
        .as_deref()
        .map(sequence::parse_frames)
        .transpose()
        .context("--frames")?;
    // a pattern, or one animated .usda whose time samples are the frames
    let mut sources =
        cache::cache_frames(&args.flakes, wanted.as_deref(), args.missing).context("--flakes")?;
    if sources.is_empty() {
        bail!("--flakes {}: no cache files found", args.flakes);
    }
    if out.is_single() && sources.len() > 1 {
        bail!(
            "--output {}: no frame token but {} frames to render",
            args.output,
            sources.len()
        );
    }
    let fire_seq = args
        .fire
        .as_deref()
        .map(Sequence::parse)
        .transpose()
        .context("--fire")?;
    // the fire file of every frame, with the same missing-frame policy (skip: a frame missing on
    // either side is left out)
    let fire_files: std::collections::HashMap<i64, PathBuf> = match &fire_seq {
        None => Default::default(),
        Some(s) => {
            let frames: Vec<i64> = sources.iter().map(|x| x.frame).collect();
            s.resolve(Some(&frames), args.missing)
                .context("--fire")?
                .into_iter()
                .map(|x| (x.frame, x.path))
                .collect()
        }
    };
    if fire_seq.is_some() {
        sources.retain(|s| fire_files.contains_key(&s.frame));
        if sources.is_empty() {
            bail!("--fire: none of the frames to render has a fire file");
        }
    }
    let read_fire = |frame: i64| -> anyhow::Result<Option<FireFrame>> {
        match fire_files.get(&frame) {
            None => Ok(None),
            Some(p) => Ok(Some(vdb::read_frame(p, &args.grids.read_options(frame))?)),
        }
    };
    // a fixed camera for the whole sequence; the first fire frame, read for the bounds, is kept
    // for rendering the first frame
    let mut first_fire = None;
    let bounds = match (&args.bounds, &fire_seq) {
        (Some(b), _) => parse_bounds(b)?,
        (None, Some(_)) => {
            let f = read_fire(sources[0].frame)?.expect("fire sequence given");
            let b = f.world_bounds();
            first_fire = Some(f);
            b
        }
        (None, None) => flake_bounds(&sources)?,
    };
    let params = RenderParams {
        width: args.width,
        view: args.view,
        exposure: args.exposure,
        shutter: args.shutter,
        fps: args.fps,
        radius_scale: args.radius_scale,
        min_radius_px: args.min_radius,
        fire: args.fire_mode,
        ..Default::default()
    };
    // no image may replace a cache or a fire frame it is made from
    let mut inputs = fireflakes::atomic::Inputs::new();
    for s in &sources {
        inputs.add(&s.path);
        if let Some(f) = &fire_seq {
            inputs.add(&f.path_for(s.frame));
        }
    }
    for s in &sources {
        let p = out.path_for(s.frame);
        fireflakes::atomic::refuse_overwrite(&inputs, "output", &p)?;
        if args.png {
            fireflakes::atomic::refuse_overwrite(&inputs, "output", &p.with_extension("png"))?;
        }
    }
    // the image size, checked once for the whole sequence (a fixed camera)
    let height = render::image_height(params.width, bounds.0, bounds.1, params.view)?;
    let mut bar = Progress::new(progress, sources.len() as u64, "render");
    let mut written = 0usize;
    let mut last = PathBuf::new();
    for s in &sources {
        let flakes = s.read()?;
        let fire = match first_fire.take() {
            Some(f) => Some(f),
            None => read_fire(s.frame)?,
        };
        let r = render::render(&flakes, fire.as_ref(), bounds.0, bounds.1, &params)?;
        let path = out.path_for(s.frame);
        if is_png(&path) {
            render::tonemap(&r).save_png(&path)?;
        } else {
            render::write_exr(&path, &r)?;
            if args.png {
                render::tonemap(&r).save_png(&path.with_extension("png"))?;
            }
        }
        written += 1;
        last = path;
        bar.inc(&format!("frame {}", s.frame));
    }
    bar.finish();
    eprintln!(
        "rendered {written} frame(s) at {}x{} ({:?} view), last: {}",
        params.width,
        height,
        params.view,
        last.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Union of the flakes' positions over all frames, padded by 5% of the largest extent on every
/// axis (a sheet of flakes with no extent along one axis still frames as a sensible image, not
/// a 16×8800 sliver).
fn flake_bounds(frames: &[cache::CacheFrame]) -> anyhow::Result<([f32; 3], [f32; 3])> {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in frames {
        let f = p.read()?;
        for (a, col) in [&f.px, &f.py, &f.pz].into_iter().enumerate() {
            for &v in col.iter() {
                lo[a] = lo[a].min(v);
                hi[a] = hi[a].max(v);
            }
        }
    }
    if !lo[0].is_finite() {
        return Ok(([0.0; 3], [1.0; 3]));
    }
    let largest = (0..3)
        .map(|a| hi[a] as f64 - lo[a] as f64)
        .fold(0.0f64, f64::max);
    let pad = (largest * 0.05).max(1e-3);
    for a in 0..3 {
        lo[a] = (lo[a] as f64 - pad) as f32;
        hi[a] = (hi[a] as f64 + pad) as f32;
    }
    Ok((lo, hi))
}
