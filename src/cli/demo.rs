//! `fireflakes demo`: the README's main job on the built-in demo scene. It runs the same
//! subcommands a user would (and prints them): build a fire scene, run the physics and the neural
//! pass on it (the neural pass calibrated to the physics flake count), render previews, plot the
//! neural-vs-physics comparison.

use anyhow::Context;
use clap::Parser;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use super::value;
use super::{dispatch, Cli, ProgressMode};
use fireflakes::base::choice::Choice;
use fireflakes::limits;

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Directory for everything the demo writes.
    #[arg(
        long,
        value_name = "DIR",
        alias = "out",
        default_value = "fireflakes-demo"
    )]
    pub output: PathBuf,
    /// Fire scene preset (fireball and running were held out of the default model's training).
    #[arg(long, default_value = "fireball")]
    pub scene: String,
    /// Grid resolution NXxNYxNZ in voxels (the paper's is 65x130x130).
    #[arg(long, value_name = "NXxNYxNZ", default_value = "40x80x80")]
    pub res: String,
    /// Number of frames of the scene, a count N (frames 1..=N).
    #[arg(long, value_parser = value::usize_in(limits::SCENE_FRAMES), value_name = "N", default_value_t = 48)]
    pub frames: usize,
    /// Seed of the scene and both runs.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Cache format of the flake sequences (extension).
    #[arg(long, default_value = "bgeo")]
    pub format: String,
    /// Ember preset of both runs (`run --preset`): ember (run's default: flakes go out, fall as
    /// grey ash and tumble; the preview shows glowing embers and ash) or paper (the published
    /// methods).
    #[arg(long, value_parser = super::choice::choice::<super::ember::Preset>(), default_value = "ember")]
    pub preset: super::ember::Preset,
}

fn q(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// Run one subcommand given as words, printing it first.
fn step(words: &[String], progress: ProgressMode) -> anyhow::Result<()> {
    eprintln!("\n$ fireflakes {}", shell_words(words));
    let mut argv = vec!["fireflakes".to_string()];
    argv.extend(words.iter().cloned());
    let cli = Cli::try_parse_from(&argv).context("demo built a bad command line")?;
    let code = dispatch(cli.command, progress)?;
    if code != ExitCode::SUCCESS {
        anyhow::bail!("step failed: fireflakes {}", shell_words(words));
    }
    Ok(())
}

fn shell_words(w: &[String]) -> String {
    w.iter()
        .map(|s| {
            if s.contains(['$', ' ', '#', '*']) {
                format!("'{s}'")
            } else {
                s.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn total_born(stats: &Path) -> anyhow::Result<u64> {
    let text = std::fs::read_to_string(stats).with_context(|| format!("{}", stats.display()))?;
    let j: serde_json::Value = serde_json::from_str(&text)?;
    let frames = j["frames"]
        .as_array()
        .with_context(|| format!("{}: no frames", stats.display()))?;
    Ok(frames.iter().filter_map(|f| f["born"].as_u64()).sum())
}

pub fn run(a: &DemoArgs, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    let t0 = Instant::now();
    let d = &a.output;
    std::fs::create_dir_all(d).with_context(|| format!("--output {}", d.display()))?;
    let s = |x: &str| x.to_string();
    let fire = d.join("fire/fire.$F4.vdb");
    let phys = d.join(format!("physics/flakes.$F4.{}", a.format));
    let neur = d.join(format!("neural/flakes.$F4.{}", a.format));
    let phys_stats = d.join("physics/stats.json");
    let neur_stats = d.join("neural/stats.json");
    let sheet = d.join("fire/contact-sheet.png");
    let preview = d.join("preview/neural.$F4.exr");
    let plot = d.join("compare.png");
    let seed = a.seed.to_string();
    // the runs print as the user would type them: `--preset` only when not run's default
    let preset: Vec<String> = match a.preset {
        super::ember::Preset::Ember => Vec::new(),
        p => vec![s("--preset"), p.name().to_string()],
    };
    step(
        &[
            s("scene"),
            a.scene.clone(),
            s("--res"),
            a.res.clone(),
            s("--frames"),
            a.frames.to_string(),
            s("--seed"),
            seed.clone(),
            s("--output"),
            q(&fire),
            s("--preview"),
            q(&sheet),
        ],
        progress,
    )?;
    step(
        &[
            s("run"),
            s("--method"),
            s("physics"),
            s("--input"),
            q(&fire),
            s("--output"),
            q(&phys),
            s("--seed"),
            seed.clone(),
            s("--stats"),
            q(&phys_stats),
            s("--with-cd"),
        ]
        .into_iter()
        .chain(preset.iter().cloned())
        .collect::<Vec<_>>(),
        progress,
    )?;
    let target = total_born(&phys_stats)?.max(1);
    step(
        &[
            s("run"),
            s("--method"),
            s("neural"),
            s("--input"),
            q(&fire),
            s("--output"),
            q(&neur),
            s("--seed"),
            seed.clone(),
            s("--target-count"),
            target.to_string(),
            s("--stats"),
            q(&neur_stats),
            s("--with-cd"),
        ]
        .into_iter()
        .chain(preset.iter().cloned())
        .collect::<Vec<_>>(),
        progress,
    )?;
    step(
        &[
            s("render"),
            s("--flakes"),
            q(&neur),
            s("--fire"),
            q(&fire),
            s("--output"),
            q(&preview),
            s("--png"),
            s("--width"),
            s("320"),
        ],
        progress,
    )?;
    step(
        &[
            s("compare"),
            q(&phys),
            q(&neur),
            s("--labels"),
            s("physics,neural"),
            s("--plot"),
            q(&plot),
        ],
        progress,
    )?;
    let last = a.frames as i64;
    eprintln!(
        "\ndemo done in {:.0} s. Fire: {}  flakes: {} (physics) and {} (neural)  previews: {} (e.g. {})  comparison plot: {}",
        t0.elapsed().as_secs_f64(),
        d.join("fire").display(),
        d.join("physics").display(),
        d.join("neural").display(),
        d.join("preview").display(),
        d.join(format!("preview/neural.{last:04}.png")).display(),
        plot.display()
    );
    Ok(ExitCode::SUCCESS)
}
