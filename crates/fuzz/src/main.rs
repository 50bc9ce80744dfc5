//! `fireflakes-fuzz`: run a seeded fuzzing campaign against a fireflakes binary.

use fireflakes_fuzz::campaign::{self, Options};
use fireflakes_fuzz::kinds::Kind;
use fireflakes_fuzz::report;
use fireflakes_fuzz::runner::Limits;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

const USAGE: &str = "usage: fireflakes-fuzz [options]

Runs every input kind's mutants through the fireflakes binary, each in a child under an
address-space cap and a wall timeout, and prints a table per kind (exit 0 only when no mutant
crashed, panicked, stalled, ran over memory, gave an insane exit 0 or another exit code).

  --binary PATH     fireflakes binary (default: $FIREFLAKES, else target/release/fireflakes of --repo)
  --seed N          run seed (default 1): same seed, same mutants
  --per-kind N      mutants per kind (default 200)
  --kinds A,B,..    kinds to run (default: all): vdb-volume vdb-points bgeo bgeo-gz geo geo-gz
                    ply-bin ply-ascii usda model checkpoint pattern flags
  --timeout SEC     wall timeout per child (default 20)
  --mem-cap SIZE    address-space cap per child, e.g. 2G, 1536M (default 2G)
  --workers N       parallel children (default 2)
  --out DIR         output: seeds/, failures/<id>/{repro.sh,files/,stderr.txt}, report.txt,
                    report.json (default fuzz-out)
  --repo DIR        repository root, for fixtures/valid and models/ (default: the one this
                    crate is in)
  --shared DIR      shared folder with tools/ and reference/ (default: REPO/../shared if present)
  --minimize N      runs spent shrinking each distinct failure (default 40; 0: off)
  --json            print the report as JSON instead of the table
  --quiet           no progress on stderr
";

fn parse_size(s: &str) -> Option<u64> {
    let s = s.trim();
    let (num, mul) = match s.chars().last()? {
        'G' | 'g' => (&s[..s.len() - 1], 1u64 << 30),
        'M' | 'm' => (&s[..s.len() - 1], 1 << 20),
        'K' | 'k' => (&s[..s.len() - 1], 1 << 10),
        _ => (s, 1),
    };
    let v: f64 = num.parse().ok()?;
    (v.is_finite() && v > 0.0).then_some((v * mul as f64) as u64)
}

fn main() -> ExitCode {
    match real_main() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("fireflakes-fuzz: error: {e}");
            ExitCode::from(2)
        }
    }
}

fn real_main() -> Result<ExitCode, String> {
    let mut args = std::env::args().skip(1);
    let default_repo = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."));
    let mut o = Options {
        binary: PathBuf::new(),
        out: PathBuf::from("fuzz-out"),
        seed: 1,
        per_kind: 200,
        kinds: Kind::ALL.to_vec(),
        limits: Limits {
            mem_cap: 2 << 30,
            timeout: Duration::from_secs(20),
        },
        workers: 2,
        repo: None,
        shared: None,
        minimize: 40,
        quiet: false,
    };
    let mut binary: Option<PathBuf> = std::env::var_os("FIREFLAKES").map(PathBuf::from);
    let mut repo = default_repo;
    let mut shared: Option<PathBuf> = None;
    let mut json = false;
    while let Some(a) = args.next() {
        let (flag, inline) = match a.split_once('=') {
            Some((f, v)) if f.starts_with("--") => (f.to_string(), Some(v.to_string())),
            _ => (a.clone(), None),
        };
        let mut val = |name: &str| -> Result<String, String> {
            inline
                .clone()
                .or_else(|| args.next())
                .ok_or_else(|| format!("{name}: needs a value"))
        };
        match flag.as_str() {
            "-h" | "--help" => {
                print!("{USAGE}");
                return Ok(ExitCode::SUCCESS);
            }
            "--binary" => binary = Some(PathBuf::from(val("--binary")?)),
            "--seed" => o.seed = val("--seed")?.parse().map_err(|e| format!("--seed: {e}"))?,
            "--per-kind" => {
                o.per_kind = val("--per-kind")?
                    .parse()
                    .map_err(|e| format!("--per-kind: {e}"))?
            }
            "--kinds" => {
                o.kinds = val("--kinds")?
                    .split(',')
                    .filter(|s| !s.is_empty())
                    .map(|k| {
                        Kind::from_name(k.trim())
                            .ok_or_else(|| format!("--kinds: unknown kind {k:?}"))
                    })
                    .collect::<Result<_, _>>()?;
            }
            "--timeout" => {
                let t: f64 = val("--timeout")?
                    .parse()
                    .map_err(|e| format!("--timeout: {e}"))?;
                if !(t > 0.0 && t < 86400.0) {
                    return Err("--timeout: must be in (0, 86400) seconds".into());
                }
                o.limits.timeout = Duration::from_secs_f64(t);
            }
            "--mem-cap" => {
                let v = val("--mem-cap")?;
                o.limits.mem_cap = parse_size(&v).filter(|&b| b >= 64 << 20).ok_or_else(|| {
                    format!("--mem-cap {v:?}: expected a size of at least 64M, e.g. 2G")
                })?;
            }
            "--workers" => {
                o.workers = val("--workers")?
                    .parse()
                    .map_err(|e| format!("--workers: {e}"))?;
                if o.workers == 0 || o.workers > 64 {
                    return Err("--workers: 1..=64".into());
                }
            }
            "--out" => o.out = PathBuf::from(val("--out")?),
            "--repo" => repo = PathBuf::from(val("--repo")?),
            "--shared" => shared = Some(PathBuf::from(val("--shared")?)),
            "--minimize" => {
                o.minimize = val("--minimize")?
                    .parse()
                    .map_err(|e| format!("--minimize: {e}"))?
            }
            "--json" => json = true,
            "--quiet" => o.quiet = true,
            _ => return Err(format!("unknown argument {a:?}\n\n{USAGE}")),
        }
    }
    let repo = repo
        .canonicalize()
        .ok()
        .filter(|r| r.join("fixtures").is_dir());
    o.binary = match binary {
        Some(b) => b,
        None => repo
            .as_ref()
            .map(|r| r.join("target/release/fireflakes"))
            .ok_or("--binary: not given, $FIREFLAKES unset and no repository found")?,
    };
    if !o.binary.is_file() {
        return Err(format!(
            "--binary {}: not a file (build it: cargo build --release)",
            o.binary.display()
        ));
    }
    o.shared = shared.or_else(|| {
        repo.as_ref()
            .map(|r| r.join("../shared"))
            .filter(|s| s.is_dir())
    });
    o.repo = repo;
    let r = campaign::run(&o)?;
    let txt = report::text(&r);
    let _ = std::fs::write(o.out.join("report.txt"), &txt);
    let js = serde_json::to_string_pretty(&r).map_err(|e| e.to_string())?;
    let _ = std::fs::write(o.out.join("report.json"), &js);
    if json {
        println!("{js}");
    } else {
        print!("{txt}");
    }
    let failed = r
        .rows
        .iter()
        .any(|row| row.counts.iter().any(|(c, n)| c.is_failure() && *n > 0))
        || r.baselines.iter().any(|b| !b.baseline_ok());
    Ok(if failed {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}
