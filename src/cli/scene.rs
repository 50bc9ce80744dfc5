//! `fireflakes scene NAME`: run a built-in fire scene, write its frames and/or a PNG contact sheet.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use fireflakes::firesim::raw::write_raw;
use fireflakes::firesim::{parse_res, preset, scene_metadata, simulate, PreviewSheet, SceneParams};
use fireflakes::sequence::Sequence;
use fireflakes::vdb::{write_fire_frame, MetaValue, WriteOptions};

use super::{Progress, ProgressMode};

#[derive(clap::Args, Debug)]
pub struct SceneArgs {
    /// Preset: attack, down, fireball, hellfire, rotating-fireball, running.
    pub name: String,
    /// Output frame pattern (`fire.$F4.vdb`, `fire.####.vdb`, …): OpenVDB files with grids
    /// density, temperature, vel, flame, fuel and the scene parameters as file metadata
    /// (`.ffraw` instead writes raw dumps, see docs/firesim.md).
    #[arg(long, value_name = "PATTERN", alias = "out")]
    pub output: Option<String>,
    /// Store the velocity grid as half floats.
    #[arg(long)]
    pub half_vel: bool,
    /// Resolution NXxNYxNZ in voxels, y up (the domain is 2 world units tall, voxel size 2/NY).
    #[arg(long, value_name = "NXxNYxNZ", default_value = "65x130x130")]
    pub res: String,
    /// Number of frames to simulate, a count N (frames 1..=N; default: the preset's length).
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Frames per second of the output sequence (frames/s).
    #[arg(long, value_name = "FPS", default_value_t = 24.0)]
    pub fps: f32,
    /// Seed of the scene's random variations and flicker.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write a PNG contact sheet (max-projections of temperature and smoke, front and side).
    #[arg(long, value_name = "PNG")]
    pub preview: Option<PathBuf>,
    /// Number of frames shown on the contact sheet.
    #[arg(long, value_name = "N", default_value_t = 6)]
    pub preview_frames: usize,
}

pub fn run(a: &SceneArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let spec = preset(&a.name)?;
    let mut p = SceneParams::new(&spec);
    p.res = parse_res(&a.res)?;
    if let Some(f) = a.frames {
        p.frames = f;
    }
    p.fps = a.fps;
    p.seed = a.seed;
    p.validate()?;
    let out = match a.output.as_deref() {
        Some(pat) => {
            let seq = Sequence::parse(pat).context("--output")?;
            if seq.is_single() && p.frames > 1 {
                anyhow::bail!(
                    "--output: {pat:?} needs a frame token such as $F4 or #### for {} frames",
                    p.frames
                );
            }
            let raw = pat.ends_with(".ffraw");
            if !raw && !pat.ends_with(".vdb") {
                anyhow::bail!("--output: {pat:?}: the file name must end in .vdb (or .ffraw)");
            }
            Some((seq, raw))
        }
        None => None,
    };
    let meta = scene_metadata(&spec, &p);
    let vdb_opts = WriteOptions {
        half_vel: a.half_vel,
        metadata: meta.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
    };
    let raw_meta: Vec<(String, String)> = meta
        .iter()
        .map(|(k, v)| {
            let s = match v {
                MetaValue::Str(s) => s.clone(),
                MetaValue::Float(x) => x.to_string(),
                MetaValue::Int(i) => i.to_string(),
            };
            (k.clone(), s)
        })
        .collect();
    let mut sheet = a
        .preview
        .as_ref()
        .map(|_| PreviewSheet::new(p.frames, a.preview_frames.max(1)));
    let mut bar = Progress::new(progress, p.frames as u64, spec.name);
    let stats = simulate(&spec, &p, |f| {
        if let Some(s) = sheet.as_mut() {
            s.add(&f);
        }
        if let Some((seq, raw)) = &out {
            let path = seq.path_for(f.frame);
            if *raw {
                write_raw(&path, &f, &raw_meta)?;
            } else {
                write_fire_frame(&path, &f, &vdb_opts)?;
            }
        }
        bar.inc(&format!("frame {}", f.frame));
        Ok(())
    })?;
    bar.finish();
    if let (Some(s), Some(path)) = (&sheet, &a.preview) {
        s.write(path)?;
        eprintln!("wrote {} (frames {:?})", path.display(), s.frames());
    }
    let vmax = stats.max_speed.iter().fold(0.0f32, |m, v| m.max(*v));
    eprintln!(
        "scene {}: {} frames at {}x{}x{} in {:.2} s ({:.3} s/frame), {} substeps, PCG iterations mean {:.1} max {} ({} above tolerance), max |div u|*dt {:.2e}, max speed {:.2} units/s; advection {:.1} s, sources+forces {:.1} s, projection {:.1} s",
        spec.name,
        stats.frames,
        p.res[0],
        p.res[1],
        p.res[2],
        stats.seconds,
        stats.seconds / stats.frames.max(1) as f64,
        stats.substeps,
        stats.pcg_mean_iterations,
        stats.pcg_max_iterations,
        stats.unconverged,
        stats.max_divergence,
        vmax,
        stats.phase_seconds[0],
        stats.phase_seconds[1],
        stats.phase_seconds[2]
    );
    Ok(ExitCode::SUCCESS)
}
