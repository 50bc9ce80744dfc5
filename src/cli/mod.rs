//! Command-line interface: clap definitions (each flag defined once), one file per subcommand.
//!
//! Exit codes: 0 success; 1 a check failed (golden regression, compare tolerance); 2 an error (bad
//! input, bad flag, I/O); clap's own usage errors also exit 2.

pub mod bench;
pub mod choice;
pub mod compare;
pub mod demo;
pub mod ember;
pub mod gridargs;
pub mod inspect;
pub mod progress;
pub mod render;
pub mod run;
pub mod scene;
pub mod train;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

pub use progress::{Progress, ProgressMode};

#[derive(Parser, Debug)]
#[command(name = "fireflakes", version, about = "Fire flakes (embers) for OpenVDB fire sequences", long_about = None)]
pub struct Cli {
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long, global = true)]
    pub threads: Option<usize>,
    /// Progress display for long work.
    #[arg(long, global = true, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
    /// Input .vdb files come from a trusted writer: skip the forked-child validation read that
    /// guards against OpenVDB crashing on corrupt files (the header check still runs). Saves one
    /// decompression per file; a corrupt file may then abort the process.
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
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Library fields whose flag is not `--` + the field in kebab case.
const FIELD_FLAGS: &[(&str, &str)] = &[
    ("c_temperature", "--birth-energy-temperature-weight"),
    ("threshold", "--birth-threshold"),
    ("prior", "--birth-prior"),
    ("turbulence_frequency", "--turbulence"),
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
            _ => None,
        })
}

/// Everything the process needs from the command line; returns the exit code.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    if let Some(n) = cli.threads {
        if n == 0 {
            anyhow::bail!("--threads: must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| anyhow::anyhow!("--threads: {e}"))?;
    }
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
    }
}

fn info(a: &InfoArgs) -> anyhow::Result<ExitCode> {
    #[cfg(target_arch = "x86_64")]
    let feats = [
        ("sse4.2", std::arch::is_x86_feature_detected!("sse4.2")),
        ("avx2", std::arch::is_x86_feature_detected!("avx2")),
        ("fma", std::arch::is_x86_feature_detected!("fma")),
        ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
    ];
    #[cfg(not(target_arch = "x86_64"))]
    let feats: [(&str, bool); 0] = [];
    let threads = rayon::current_num_threads();
    if a.json {
        let f: serde_json::Map<String, serde_json::Value> = feats
            .iter()
            .map(|(k, v)| (k.to_string(), (*v).into()))
            .collect();
        println!(
            "{}",
            serde_json::json!({"version": env!("CARGO_PKG_VERSION"), "threads": threads, "cpu": f})
        );
    } else {
        println!("fireflakes {}", env!("CARGO_PKG_VERSION"));
        println!("threads: {threads}");
        let on: Vec<&str> = feats.iter().filter(|f| f.1).map(|f| f.0).collect();
        println!("cpu features: {}", on.join(" "));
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
