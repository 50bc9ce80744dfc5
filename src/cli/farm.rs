//! `fireflakes farm openjd|opencue … -- run ARGS…`: a render-farm job for a chunked run. The run's
//! arguments are parsed and validated by the same definitions as `fireflakes run` (a bad run flag
//! fails here, at generation time); the job itself is written by the library (`fireflakes::farm`).

use super::run::RunArgs;
use super::{Cli, Command};
use anyhow::{bail, Context};
use clap::Parser;
use fireflakes::farm::{self, Births, CueOptions, FarmJob, FarmRun, Wedge};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct FarmArgs {
    #[command(subcommand)]
    pub kind: FarmKind,
}

#[derive(clap::Subcommand, Debug)]
pub enum FarmKind {
    /// An Open Job Description (2023-09) job template (AWS Deadline Cloud, `openjd run`): one
    /// step per chunk, chained, the last named Flakes.
    Openjd(FarmCommon),
    /// An OpenCue job spec (cjsl 1.15 XML): one layer per chunk, each LAYER_ON_LAYER on the one
    /// before, the last named flakes. The run's --input, --output and --checkpoint are written as
    /// absolute paths (relative ones against the current folder).
    Opencue(CueArgs),
}

#[derive(clap::Args, Debug)]
pub struct FarmCommon {
    /// The most frames per chunk (a count): ⌈frames/N⌉ chunks, contiguous, sizes differing by at
    /// most one (16 frames with --chunk-size 6: 6, 5, 5).
    #[arg(
        long,
        value_name = "N",
        conflicts_with = "chunks",
        required_unless_present = "chunks"
    )]
    pub chunk_size: Option<usize>,
    /// Number of chunks (a count, at most 500).
    #[arg(long, value_name = "N")]
    pub chunks: Option<u32>,
    /// Independent runs, one per value, each into its own folder (OUTPUT_DIR/amount-0.05/…):
    /// amount=A,B,… (each in [0, 1]) or seed=A,B,….
    #[arg(long, value_name = "SETTING=A,B,…")]
    pub wedge: Option<String>,
    /// The job's name.
    #[arg(long, default_value = "fireflakes flakes")]
    pub name: String,
    /// Write the job here (written atomically); default: standard output.
    #[arg(long, value_name = "FILE", alias = "out")]
    pub output: Option<PathBuf>,
    /// The run to chunk: `run` and its flags (with --output and --checkpoint DIR, a folder every
    /// worker sees), e.g. `-- run --input 'fire.$F4.vdb' --output 'fl/fl.$F4.bgeo' --checkpoint
    /// ck --frames 1-100 --amount 0.1`. Flags for the chunks' processes (--threads,
    /// --trust-input) go here too, after `run`: before `farm` they only apply to this command.
    #[arg(last = true, required = true, value_name = "run ARGS")]
    pub run: Vec<String>,
}

#[derive(clap::Args, Debug)]
pub struct CueArgs {
    #[command(flatten)]
    pub common: FarmCommon,
    /// The fireflakes executable on the render nodes (a name on PATH or an absolute path).
    #[arg(long, value_name = "PATH", default_value = "fireflakes")]
    pub executable: String,
    /// OpenCue facility.
    #[arg(long, default_value = "local")]
    pub facility: String,
    /// OpenCue show (at least 3 word characters).
    #[arg(long, default_value = "testing")]
    pub show: String,
    /// OpenCue shot (at least 3 word characters).
    #[arg(long, default_value = "shot010")]
    pub shot: String,
    /// The user the job runs as (default: $USER; not root, which Cuebot refuses).
    #[arg(long)]
    pub user: Option<String>,
    /// The user's numeric id (default: this process's; not 0).
    #[arg(long)]
    pub uid: Option<u32>,
}

/// Flags the generator sets itself (value-taking flags, with their aliases).
const EXTRACTED: &[&str] = &[
    "--input",
    "--output",
    "--out",
    "--checkpoint",
    "--frames",
    "--amount",
    "--target-count",
    "--seed",
];

/// The run's arguments without the flags the generator sets (`--flag value` and `--flag=value`).
fn rest(args: &[String]) -> Vec<String> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < args.len() {
        let a = &args[i];
        if EXTRACTED.contains(&a.as_str()) {
            i += 2;
            continue;
        }
        if EXTRACTED.iter().any(|f| a.starts_with(&format!("{f}="))) {
            i += 1;
            continue;
        }
        out.push(a.clone());
        i += 1;
    }
    out
}

/// The arguments of `rest` (the run's, without the generator's) that `fireflakes calibrate` takes
/// too, found through the two subcommands' own flag definitions.
fn calibrate_rest(rest: &[String]) -> Vec<String> {
    use clap::CommandFactory;
    let mut cmd = Cli::command();
    cmd.build();
    let find = |name: &str| {
        cmd.find_subcommand(name)
            .expect("the subcommand exists")
            .clone()
    };
    let (run, cal) = (find("run"), find("calibrate"));
    let arg_of = |c: &clap::Command, long: &str| {
        c.get_arguments()
            .find(|a| {
                a.get_long() == Some(long) || a.get_all_aliases().is_some_and(|v| v.contains(&long))
            })
            .map(|a| (a.get_id().clone(), a.get_action().takes_values()))
    };
    let mut out = Vec::new();
    let mut i = 0;
    while i < rest.len() {
        let a = &rest[i];
        let Some(flag) = a.strip_prefix("--") else {
            i += 1;
            continue;
        };
        let (long, inline) = match flag.split_once('=') {
            Some((l, _)) => (l, true),
            None => (flag, false),
        };
        let takes = arg_of(&run, long).is_some_and(|(_, t)| t);
        let n = if takes && !inline { 2 } else { 1 };
        if arg_of(&cal, long).is_some() {
            out.extend(rest[i..(i + n).min(rest.len())].iter().cloned());
        }
        i += n;
    }
    out
}

/// Parse and check the run after `--`, and describe the job.
fn job(c: &FarmCommon) -> anyhow::Result<FarmJob> {
    if c.run.first().map(String::as_str) != Some("run") {
        bail!("farm: the arguments after -- must start with `run` (e.g. -- run --input …)");
    }
    let mut argv = vec!["fireflakes".to_string()];
    argv.extend(c.run.iter().cloned());
    let cli = Cli::try_parse_from(&argv).map_err(|e| {
        anyhow::anyhow!(
            "farm: the run after --: {}",
            e.render().to_string().trim_end()
        )
    })?;
    let Command::Run(a) = cli.command else {
        bail!("farm: the arguments after -- must be a `run`");
    };
    let a: RunArgs = *a;
    if c.run
        .iter()
        .any(|x| x == "--progress" || x.starts_with("--progress="))
    {
        bail!("--progress: the farm job sets --progress plain (PROGRESS lines for farm logs); leave it out of the run");
    }
    for (given, flag) in [
        (a.output.resume, "--resume"),
        (a.output.resume_or_start, "--resume-or-start"),
        (a.output.chunk.is_some(), "--chunk"),
    ] {
        if given {
            bail!("{flag}: the farm job sets it per chunk; leave it out of the run");
        }
    }
    // the run's values are checked like `fireflakes run` checks them
    a.spec().context("farm: the run after --")?;
    let output = a
        .output
        .output
        .clone()
        .context("--output: the run needs an output pattern")?;
    let checkpoint = a
        .output
        .checkpoint
        .clone()
        .context("--checkpoint: a chunked run needs a checkpoint folder every worker sees")?;
    let (frames_text, frames) = match &a.input.frames {
        Some(t) => (t.clone(), fireflakes::sequence::parse_frames(t)?),
        None => {
            let f: Vec<i64> = a
                .input
                .fire_input()?
                .resolve()
                .context("--frames: not given, and the input's frames cannot be listed here")?
                .iter()
                .map(|f| f.frame)
                .collect();
            (farm::frame_ranges(&f), f)
        }
    };
    let chunks = match (c.chunks, c.chunk_size) {
        (Some(n), _) => n,
        (None, Some(0)) => bail!("--chunk-size: must be at least 1"),
        (None, Some(s)) => u32::try_from(frames.len().div_ceil(s)).unwrap_or(u32::MAX),
        (None, None) => bail!("--chunk-size or --chunks: required"),
    };
    let wedge = c.wedge.as_deref().map(Wedge::parse).transpose()?;
    Ok(FarmJob {
        name: c.name.clone(),
        run: FarmRun {
            input: a.input.input.clone(),
            output,
            checkpoint: checkpoint.to_string_lossy().into_owned(),
            frames_text,
            frames,
            births: match a.neural.target_count {
                Some(_) if !a.neural.amount.is_constant() => anyhow::bail!(
                    "--amount: keyframes ({}) with --target-count are not supported by the farm job writers: the Calibrate step's file holds one amount in [0, 1] for `run --amount-from`, which replaces --amount, while a keyed run calibrates a scale on the keys (it can exceed 1); give the keys without --target-count, or a constant --amount",
                    a.neural.amount
                ),
                Some(n) => Births::TargetCount(n),
                None if a.neural.amount.is_constant() => Births::Amount(a.neural.amount.at(0)),
                None => Births::Keyed(a.neural.amount.to_string()),
            },
            seed: a.flakes.seed,
            rest: rest(&c.run[1..]),
            calibrate_rest: calibrate_rest(&rest(&c.run[1..])),
        },
        chunks,
        wedge,
    })
}

fn write(out: Option<&PathBuf>, text: &str) -> anyhow::Result<()> {
    match out {
        Some(p) => fireflakes::atomic::write_bytes(p, text.as_bytes())
            .with_context(|| format!("--output {}", p.display())),
        None => {
            print!("{text}");
            Ok(())
        }
    }
}

pub fn run(a: &FarmArgs) -> anyhow::Result<ExitCode> {
    match &a.kind {
        FarmKind::Openjd(c) => {
            let job = job(c)?;
            let t = farm::openjd_template(&job)?;
            write(c.output.as_ref(), &t)?;
            let q = farm::shell_quote;
            let out = if job.wedge.is_some() {
                let (dir, _) = job
                    .run
                    .output
                    .rsplit_once('/')
                    .unwrap_or((".", &job.run.output));
                format!("-p OutputDir={}", q(dir))
            } else {
                format!("-p OutputPattern={}", q(&job.run.output))
            };
            eprintln!(
                "{}: {} chunk step(s){} over {} frame(s); run it with\n  openjd run {} --step Flakes --run-dependencies -p InputPattern={} {out} -p CheckpointDir={}",
                c.output
                    .as_ref()
                    .map_or("job template".into(), |p| p.display().to_string()),
                job.chunks,
                job.wedge
                    .as_ref()
                    .map_or(String::new(), |w| format!(" × {} wedge chain(s)", w.values.len())),
                job.run.frames.len(),
                c.output
                    .as_ref()
                    .map_or("JOB.yaml".into(), |p| q(&p.to_string_lossy())),
                q(&job.run.input),
                q(&job.run.checkpoint)
            );
        }
        FarmKind::Opencue(cue) => {
            let mut job = job(&cue.common)?;
            // an OpenCue spec has no submission-time parameters and RQD runs the command in a
            // folder of its own: relative paths are made absolute here (against this folder)
            for p in [
                &mut job.run.input,
                &mut job.run.output,
                &mut job.run.checkpoint,
            ] {
                let abs = std::path::absolute(&*p).with_context(|| p.to_string())?;
                *p = abs.to_string_lossy().into_owned();
            }
            let user = match &cue.user {
                Some(u) => u.clone(),
                None => std::env::var("USER").unwrap_or_else(|_| "artist".into()),
            };
            let uid = match cue.uid {
                Some(u) => u,
                None => {
                    use std::os::unix::fs::MetadataExt;
                    std::fs::metadata("/proc/self").map_or(0, |m| m.uid())
                }
            };
            let spec = farm::opencue_spec(
                &job,
                &CueOptions {
                    executable: cue.executable.clone(),
                    facility: cue.facility.clone(),
                    show: cue.show.clone(),
                    shot: cue.shot.clone(),
                    user,
                    uid,
                },
            )?;
            write(cue.common.output.as_ref(), &spec)?;
            eprintln!(
                "{}: {} chunk layer(s){} over {} frame(s); submit it with cuesubmit or pycuerun",
                cue.common
                    .output
                    .as_ref()
                    .map_or("job spec".into(), |p| p.display().to_string()),
                job.chunks,
                job.wedge.as_ref().map_or(String::new(), |w| format!(
                    " × {} wedge chain(s)",
                    w.values.len()
                )),
                job.run.frames.len()
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn common(run: &[&str]) -> FarmCommon {
        FarmCommon {
            chunk_size: Some(6),
            chunks: None,
            wedge: None,
            name: "fireflakes flakes".into(),
            output: None,
            run: run.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn the_run_is_parsed_by_run_s_own_flags() {
        let c = common(&[
            "run",
            "--input",
            "fire.$F4.vdb",
            "--out=fl.$F4.bgeo",
            "--checkpoint",
            "ck",
            "--frames",
            "1-16",
            "--seed",
            "7",
            "--c-drag",
            "0.5",
            "--velocity-unit",
            "voxels-per-time-unit",
        ]);
        let j = job(&c).unwrap();
        assert_eq!(j.chunks, 3);
        assert_eq!(j.run.output, "fl.$F4.bgeo");
        assert_eq!(j.run.seed, 7);
        assert_eq!(j.run.frames.len(), 16);
        assert_eq!(
            j.run.rest,
            ["--c-drag", "0.5", "--velocity-unit", "voxels-per-time-unit"]
        );
        // calibrate takes the input's units but not the physics drag
        assert_eq!(
            j.run.calibrate_rest,
            ["--velocity-unit", "voxels-per-time-unit"]
        );
        assert_eq!(
            calibrate_rest(&[
                "--time-scale=2".into(),
                "--max-age".into(),
                "3".into(),
                "--model".into(),
                "m.safetensors".into(),
                "--ply-ascii".into(),
                "--nan".into(),
                "zero".into(),
            ]),
            [
                "--time-scale=2",
                "--model",
                "m.safetensors",
                "--nan",
                "zero"
            ]
        );
        // a bad run flag fails at generation time, named
        let mut bad = c.run.clone();
        bad.push("--c-drag=-1".into());
        let e = job(&FarmCommon {
            run: bad,
            ..common(&[])
        })
        .unwrap_err();
        assert!(super::super::describe(&e).contains("--c-drag"), "{e:#}");
        let mut unknown = c.run.clone();
        unknown.push("--no-such-flag".into());
        let e = job(&FarmCommon {
            run: unknown,
            ..common(&[])
        })
        .unwrap_err();
        assert!(e.to_string().contains("--no-such-flag"), "{e}");
        // the generator sets --resume / --chunk itself; --checkpoint is required
        let e = job(&common(&[
            "run", "--input", "a.vdb", "--output", "b.bgeo", "--frames", "1-3",
        ]))
        .unwrap_err();
        assert!(e.to_string().contains("--checkpoint"), "{e}");
        let mut r = c.run.clone();
        r.push("--progress=bar".into());
        let e = job(&FarmCommon {
            run: r,
            ..common(&[])
        })
        .unwrap_err();
        assert!(e.to_string().contains("--progress plain"), "{e}");
        let mut r = c.run.clone();
        r.push("--resume".into());
        let e = job(&FarmCommon {
            run: r,
            ..common(&[])
        })
        .unwrap_err();
        assert!(e.to_string().contains("--resume"), "{e}");
    }
}
