//! Command-line interface: clap definitions (each flag defined once), one file per subcommand.
//!
//! Exit codes: 0 success; 1 a check failed (golden regression, compare tolerance); 2 an error (bad
//! input, bad flag, I/O); clap's own usage errors also exit 2.

pub mod bench;
pub mod choice;
pub mod compare;
pub mod demo;
pub mod ember;
pub mod farm;
pub mod gridargs;
pub mod inspect;
pub mod progress;
pub mod render;
pub mod run;
pub mod scene;
pub mod train;
pub mod train_caches;
pub mod value;

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

pub use progress::{Progress, ProgressMode};

#[derive(Parser, Debug)]
#[command(name = "fireflakes", version, about = "Fire flakes (embers) for OpenVDB fire sequences", long_about = None)]
pub struct Cli {
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long, value_parser = value::usize_in(fireflakes::limits::THREADS), global = true)]
    pub threads: Option<usize>,
    /// Progress display for long work.
    #[arg(long, global = true, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
    /// Input .vdb files come from a trusted writer: OpenVDB parses them in this process instead of
    /// the isolated reader process that guards against OpenVDB crashing on corrupt files (the
    /// header check still runs); a corrupt file may then abort the process. Not faster: the
    /// isolated reader decodes float and vec3s grids itself (the same bits) in less time than
    /// OpenVDB's tree takes here.
    #[arg(long, global = true)]
    pub trust_input: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the build, the CPU features the kernels dispatch on, and the thread count.
    Info(InfoArgs),
    /// List the grids of a .vdb file or sequence (types, class, voxel size, boxes, min/max, gaps).
    Inspect(inspect::InspectArgs),
    /// Spawn and move fire flakes over a fire sequence, writing a cache per frame.
    Run(Box<run::RunArgs>),
    /// Print the --amount that gives --target-count births over a run's frames (neural).
    Calibrate(Box<run::CalibrateArgs>),
    /// Time physics and neural on a built-in scene in memory (per-stage medians, GFLOP/s, scaling).
    Bench(bench::BenchArgs),
    /// Run a built-in fire scene (the embedded demo input) and write it as a sequence.
    Scene(scene::SceneArgs),
    /// Compare two flake cache sequences (curves, distributions), or gate on golden caches.
    Compare(compare::CompareArgs),
    /// Render preview frames of a flake cache (and the fire) to EXR / PNG.
    Render(Box<render::RenderArgs>),
    /// The main job on the built-in demo scene: fire → physics and neural flakes → previews → plot.
    Demo(demo::DemoArgs),
    /// Build datasets from the physics method and train the generator and velocity modifier.
    Train(Box<train::TrainArgs>),
    /// Write a render-farm job (Open Job Description or OpenCue) that runs a `run` in chained chunks.
    Farm(farm::FarmArgs),
    /// Print a shell completion script (bash, zsh or fish) to standard output.
    Completions(CompletionsArgs),
    /// Print the man page (roff) to standard output, or write one page per subcommand to a folder.
    Man(ManArgs),
}

#[derive(clap::Args, Debug)]
pub struct CompletionsArgs {
    /// The shell: `fireflakes completions bash > /etc/bash_completion.d/fireflakes`,
    /// `fireflakes completions zsh > ~/.zfunc/_fireflakes`, `fireflakes completions fish >
    /// ~/.config/fish/completions/fireflakes.fish`.
    #[arg(value_parser = ["bash", "zsh", "fish"])]
    pub shell: String,
}

#[derive(clap::Args, Debug)]
pub struct ManArgs {
    /// Write fireflakes.1 and fireflakes-SUBCOMMAND.1 into DIR instead of printing fireflakes.1.
    #[arg(long, value_name = "DIR", alias = "out")]
    pub output: Option<std::path::PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Print JSON instead of text (docs/json.md, fireflakes.info/1).
    #[arg(long)]
    pub json: bool,
}

/// Library fields whose flag is not `--` + the field in kebab case.
const FIELD_FLAGS: &[(&str, &str)] = &[
    ("c_temperature", "--birth-energy-temperature-weight"),
    ("threshold", "--birth-threshold"),
    ("prior", "--birth-prior"),
    ("turbulence_frequency", "--turbulence"),
    ("start_if_no_checkpoint", "--resume-or-start"),
    // the ember parameters as a whole (`params.ember` of the run key) are the preset's
    ("ember", "--preset"),
];

/// The flag that sets library field `field`, if this binary has one (the library names fields;
/// the parser names flags — ripgrep's rule).
pub fn flag_for(field: &str) -> Option<String> {
    use clap::CommandFactory;
    static LONGS: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
    let longs = LONGS.get_or_init(|| {
        fn walk(c: &clap::Command, out: &mut Vec<String>) {
            out.extend(
                c.get_arguments()
                    .filter_map(|a| a.get_long().map(|l| format!("--{l}"))),
            );
            for s in c.get_subcommands() {
                walk(s, out);
            }
        }
        let mut v = Vec::new();
        walk(&Cli::command(), &mut v);
        v
    });
    let flag = FIELD_FLAGS
        .iter()
        .find(|(f, _)| *f == field)
        .map(|(_, flag)| flag.to_string())
        .unwrap_or_else(|| format!("--{}", field.replace(['_', '.'], "-")));
    longs.contains(&flag).then_some(flag)
}

/// An error as the user reads it: the context chain, with the library's field names replaced by
/// this binary's flags.
pub fn describe(e: &anyhow::Error) -> String {
    e.chain()
        .map(|c| match c.downcast_ref::<fireflakes::Error>() {
            Some(fireflakes::Error::Param { field, msg }) => match flag_for(field) {
                Some(flag) => format!("{flag}: {msg}"),
                None => c.to_string(),
            },
            _ => c.to_string(),
        })
        .collect::<Vec<_>>()
        .join(": ")
}

/// The hint for a thread or process the operating system refused.
const REFUSED_THREAD: &str = "the system refused a new thread or process: raise the per-user process limit (`ulimit -u`, which counts threads) or run fewer jobs on this machine";

/// What to change when the error has a flag that changes the outcome.
pub fn hint(e: &anyhow::Error) -> Option<&'static str> {
    e.chain()
        .find_map(|c| c.downcast_ref::<fireflakes::Error>())
        .and_then(|e| match e {
            fireflakes::Error::MissingFrame { .. } => {
                Some("--missing hold|skip allows gaps in a sequence")
            }
            fireflakes::Error::VoxelBudget { .. } => Some("raise --max-voxels or crop with --bbox"),
            fireflakes::Error::NonFinite { .. } => {
                Some("--nan zero replaces non-finite voxels with 0")
            }
            fireflakes::Error::Param { field, .. } if field == "strict" => {
                Some("--strict measures the source's units before the run writes anything")
            }
            e if fireflakes::base::thread::is_refused_thread(e) => Some(REFUSED_THREAD),
            fireflakes::Error::Param { field, .. } if field == "ember" => Some(
                "the default --preset is ember; a checkpoint written with the paper's settings (--preset paper, the default of earlier versions) resumes with --preset paper",
            ),
            _ => None,
        })
}

/// Everything the process needs from the command line; returns the exit code.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    // built here even without --threads (0 = rayon's default): rayon builds its global pool on
    // first use and panics if the system refuses the threads; here that is an error (exit 2)
    rayon::ThreadPoolBuilder::new()
        .num_threads(cli.threads.unwrap_or(0))
        .build_global()
        .map_err(|e| {
            let what = match cli.threads {
                Some(n) => format!("thread pool (--threads {n})"),
                None => "thread pool".to_string(),
            };
            // the system's refusal as the library's own error (so it gets the same hint)
            match std::error::Error::source(&e).and_then(|s| s.downcast_ref::<std::io::Error>()) {
                Some(io) => anyhow::Error::new(fireflakes::Error::Io {
                    subject: fireflakes::error::Subject::named(what),
                    error: match io.raw_os_error() {
                        Some(code) => std::io::Error::from_raw_os_error(code),
                        None => std::io::Error::new(io.kind(), io.to_string()),
                    },
                }),
                None => anyhow::anyhow!("{what}: {e}"),
            }
        })?;
    if cli.trust_input {
        fireflakes::vdb::set_isolated_validation(false);
    }
    dispatch(cli.command, cli.progress)
}

/// Run one subcommand (the thread pool is already set up).
pub fn dispatch(command: Command, progress: ProgressMode) -> anyhow::Result<ExitCode> {
    match command {
        Command::Info(a) => info(&a),
        Command::Inspect(a) => inspect::run(&a),
        Command::Run(a) => run::run(&a, progress),
        Command::Calibrate(a) => run::calibrate_cmd(&a),
        Command::Bench(a) => bench::run(&a),
        Command::Scene(a) => scene::run(&a, progress),
        Command::Compare(a) => compare::run(&a, progress),
        Command::Render(a) => render::run(&a, progress),
        Command::Demo(a) => demo::run(&a, progress),
        Command::Train(a) => train::run(&a, progress),
        Command::Farm(a) => farm::run(&a),
        Command::Completions(a) => completions(&a),
        Command::Man(a) => man(&a),
    }
}

fn completions(a: &CompletionsArgs) -> anyhow::Result<ExitCode> {
    use clap::CommandFactory;
    use clap_complete::Shell;
    let shell = match a.shell.as_str() {
        "bash" => Shell::Bash,
        "zsh" => Shell::Zsh,
        _ => Shell::Fish,
    };
    let mut cmd = Cli::command();
    clap_complete::generate(shell, &mut cmd, "fireflakes", &mut std::io::stdout());
    Ok(ExitCode::SUCCESS)
}

/// The man page of `cmd` as roff.
fn man_page(cmd: clap::Command) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    clap_mangen::Man::new(cmd).render(&mut out)?;
    Ok(out)
}

fn man(a: &ManArgs) -> anyhow::Result<ExitCode> {
    use clap::CommandFactory;
    use std::io::Write;
    let cmd = Cli::command();
    match &a.output {
        None => {
            std::io::stdout().write_all(&man_page(cmd)?)?;
        }
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .map_err(|e| fireflakes::Error::io(dir, e))
                .context("--output")?;
            let mut pages = vec![("fireflakes.1".to_string(), cmd.clone())];
            for sub in cmd.get_subcommands() {
                let name = format!("fireflakes-{}", sub.get_name());
                pages.push((format!("{name}.1"), sub.clone().name(name)));
            }
            for (file, c) in &pages {
                fireflakes::atomic::write_bytes(&dir.join(file), &man_page(c.clone())?)?;
            }
            eprintln!("wrote {} man pages to {}", pages.len(), dir.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn info(a: &InfoArgs) -> anyhow::Result<ExitCode> {
    #[cfg(target_arch = "x86_64")]
    let amx = fireflakes::nn::kernels::amx::Support::detect();
    #[cfg(target_arch = "x86_64")]
    let feats = [
        ("sse4.2", std::arch::is_x86_feature_detected!("sse4.2")),
        ("avx2", std::arch::is_x86_feature_detected!("avx2")),
        ("fma", std::arch::is_x86_feature_detected!("fma")),
        ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
        ("avx512bf16", amx.avx512_bf16),
        ("amx-tile", amx.amx_tile),
        ("amx-bf16", amx.amx_bf16),
    ];
    #[cfg(not(target_arch = "x86_64"))]
    let feats: [(&str, bool); 0] = [];
    // the AMX state: the OS's tile state and Linux's permission
    #[cfg(target_arch = "x86_64")]
    let (amx_os, amx_perm) = (amx.os_enabled, amx.permission);
    #[cfg(not(target_arch = "x86_64"))]
    let (amx_os, amx_perm) = (false, false);
    let auto = fireflakes::nn::Kernel::Auto
        .resolve()
        .map(fireflakes::nn::Kernel::recorded)
        .unwrap_or("f32");
    let threads = rayon::current_num_threads();
    if a.json {
        let f: serde_json::Map<String, serde_json::Value> = feats
            .iter()
            .map(|(k, v)| (k.to_string(), (*v).into()))
            .collect();
        println!(
            "{}",
            serde_json::json!({"schema": "fireflakes.info/1", "version": env!("CARGO_PKG_VERSION"),
                "threads": threads, "cpu": f,
                "amx": {"os_enabled": amx_os, "permission": amx_perm},
                "kernel_auto": auto})
        );
    } else {
        println!("fireflakes {}", env!("CARGO_PKG_VERSION"));
        println!("threads: {threads}");
        let on: Vec<&str> = feats.iter().filter(|f| f.1).map(|f| f.0).collect();
        println!("cpu features: {}", on.join(" "));
        let yn = |b: bool| if b { "yes" } else { "no" };
        println!(
            "amx: tile state enabled by the OS: {}, tile-data permission granted: {}",
            yn(amx_os),
            yn(amx_perm)
        );
        println!("--kernel auto runs: {auto}");
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_fields_map_to_existing_flags() {
        for (field, flag) in FIELD_FLAGS {
            assert_eq!(flag_for(field).as_deref(), Some(*flag), "{field}");
        }
        assert_eq!(flag_for("substeps").as_deref(), Some("--substeps"));
        assert_eq!(flag_for("max_age").as_deref(), Some("--max-age"));
        assert_eq!(
            flag_for("time_units_per_frame").as_deref(),
            Some("--time-units-per-frame")
        );
        // a field without a flag stays a field
        assert_eq!(flag_for("pattern"), None);
    }

    fn sub(name: &str) -> clap::Command {
        use clap::CommandFactory;
        Cli::command()
            .find_subcommand(name)
            .unwrap_or_else(|| panic!("no subcommand {name}"))
            .clone()
    }

    fn longs(c: &clap::Command) -> Vec<String> {
        c.get_arguments()
            .filter_map(|a| a.get_long().map(|l| format!("--{l}")))
            .collect()
    }

    #[test]
    fn calibrate_help_lists_only_its_flags() {
        let cal = sub("calibrate");
        let l = longs(&cal);
        for want in [
            "--input",
            "--frames",
            "--missing",
            "--target-count",
            "--model",
            "--seed",
            "--density-grid",
            "--velocity-unit",
            // its own: the calibration JSON file (run --amount-from reads it)
            "--output",
        ] {
            assert!(l.contains(&want.to_string()), "calibrate lacks {want}");
        }
        for run_only in [
            "--amount-from",
            "--chunk",
            "--checkpoint",
            "--resume",
            "--stats",
            "--c-drag",
            "--birth-chance",
            "--method",
            "--ply-ascii",
            "--domain",
        ] {
            assert!(
                !l.contains(&run_only.to_string()),
                "calibrate lists {run_only}"
            );
        }
        let help = cal.clone().render_help().to_string();
        assert!(!help.contains("--c-drag") && help.contains("--target-count"));
        // run lists them all, in headed groups
        let run = sub("run");
        let l = longs(&run);
        for want in [
            "--output",
            "--checkpoint",
            "--c-drag",
            "--target-count",
            "--method",
        ] {
            assert!(l.contains(&want.to_string()), "run lacks {want}");
        }
        let help = run.clone().render_help().to_string();
        for heading in [
            "Input:",
            "Neural method:",
            "Physics method:",
            "Flakes:",
            "Output:",
        ] {
            assert!(help.contains(heading), "run --help lacks {heading}\n{help}");
        }
    }

    #[test]
    fn flags_are_named_once_documented_and_frames_show_their_syntax() {
        use clap::CommandFactory;
        let cli = Cli::command();
        for c in cli.get_subcommands() {
            let name = c.get_name();
            for a in c.get_arguments() {
                let long = a.get_long().unwrap_or(a.get_id().as_str());
                let help = a.get_help().map(|h| h.to_string()).unwrap_or_default();
                if long == "help" || long == "version" {
                    continue;
                }
                assert!(!help.trim().is_empty(), "{name} --{long} has no help");
                // one name per concept: the output is --output (--out is a hidden alias)
                assert_ne!(long, "out", "{name} has --out");
                if long == "frames" {
                    let list = a.get_value_names().is_some_and(|v| v[0] == "LIST");
                    if list {
                        assert!(
                            help.contains("A-BxS") && help.contains("A,B,C-D"),
                            "{name} --frames: {help}"
                        );
                        assert!(
                            c.get_arguments().any(|x| x.get_long() == Some("missing")),
                            "{name} reads a frame list but has no --missing"
                        );
                    } else {
                        assert!(help.contains("count"), "{name} --frames: {help}");
                    }
                }
            }
        }
        // the old spelling still parses
        let c =
            Cli::try_parse_from(["fireflakes", "scene", "fireball", "--out", "x.$F4.vdb"]).unwrap();
        assert!(matches!(c.command, Command::Scene(s) if s.output.as_deref() == Some("x.$F4.vdb")));
        let c = Cli::try_parse_from([
            "fireflakes",
            "run",
            "--input",
            "a.vdb",
            "--out",
            "b.$F4.ply",
        ])
        .unwrap();
        assert!(
            matches!(c.command, Command::Run(r) if r.output.output.as_deref() == Some("b.$F4.ply"))
        );
        // and is not shown
        assert!(!sub("render").render_help().to_string().contains("--out "));
    }

    #[test]
    fn completions_and_man_pages_come_from_the_same_definitions() {
        use clap::CommandFactory;
        for shell in [
            clap_complete::Shell::Bash,
            clap_complete::Shell::Zsh,
            clap_complete::Shell::Fish,
        ] {
            let mut out = Vec::new();
            clap_complete::generate(shell, &mut Cli::command(), "fireflakes", &mut out);
            let text = String::from_utf8(out).unwrap();
            for want in ["calibrate", "target-count", "golden", "completions"] {
                assert!(text.contains(want), "{shell:?} completion lacks {want}");
            }
        }
        let page = String::from_utf8(man_page(Cli::command()).unwrap()).unwrap();
        assert!(
            page.starts_with(".ie") || page.contains(".TH fireflakes"),
            "{page:.200}"
        );
        assert!(page.contains("calibrate"));
        let page = String::from_utf8(man_page(sub("compare").name("fireflakes-compare")).unwrap())
            .unwrap();
        assert!(page.contains(".TH fireflakes-compare") && page.contains("golden"));
    }

    #[test]
    fn errors_read_with_flags_and_hints() {
        let e = anyhow::Error::new(fireflakes::Error::param("substeps", "must be in 1..=1000"));
        assert_eq!(describe(&e), "--substeps: must be in 1..=1000");
        let e = anyhow::Error::new(fireflakes::Error::MissingFrame {
            path: "fire.0002.vdb".into(),
            frame: 2,
        })
        .context("--input");
        assert_eq!(
            describe(&e),
            "--input: frame 2: fire.0002.vdb does not exist"
        );
        assert!(hint(&e).unwrap().contains("--missing"));
        let io = fireflakes::Error::io(
            std::path::Path::new("/no/such"),
            std::io::Error::from(std::io::ErrorKind::NotFound),
        );
        let e = anyhow::Error::new(io).context("--model /no/such");
        // the OS reason appears once
        assert_eq!(
            describe(&e).matches("not found").count(),
            1,
            "{}",
            describe(&e)
        );
    }
}
