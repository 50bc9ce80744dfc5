//! A fuzzing campaign: seeds, baselines, every mutant of every kind run on the worker pool,
//! failures saved with a reproducer, distinct failures minimised. The report's order is the
//! mutants' order (kind, index), whatever the scheduling.

use crate::classify::{self, Class, Ctx, Outcome};
use crate::kinds::{self, Kind, Mutant};
use crate::runner::{self, Limits};
use crate::seeds::{self, Seeds};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

#[derive(Clone, Debug)]
pub struct Options {
    pub binary: PathBuf,
    pub out: PathBuf,
    pub seed: u64,
    pub per_kind: usize,
    pub kinds: Vec<Kind>,
    pub limits: Limits,
    pub workers: usize,
    pub repo: Option<PathBuf>,
    pub shared: Option<PathBuf>,
    /// Attempts per distinct failure when minimising (0: no minimisation).
    pub minimize: usize,
    pub quiet: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct Record {
    pub id: String,
    pub kind: Kind,
    pub index: usize,
    pub seed: String,
    pub ops: Vec<String>,
    pub args: Vec<String>,
    pub outcome: Outcome,
}

impl Record {
    /// A baseline (an unmutated seed through one of its commands) came out right: a sane exit
    /// 0, or for the valid files at the ±2³¹ index edges (boxes of 2³² voxels) the clean
    /// refusal by the axis limit with the true extent (a wrapped number would not say
    /// "voxels along"). The harness's exit code, its notes and the CI gate use this one rule.
    pub fn baseline_ok(&self) -> bool {
        self.outcome.class == Class::Exit0
            || (self.seed.starts_with("edge/")
                && self.outcome.class == Class::Exit2
                && self.outcome.axis_limit)
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Group {
    pub kind: Kind,
    pub class: Class,
    pub signature: String,
    pub count: usize,
    /// Mutant ids (all of them, in order).
    pub ids: Vec<String>,
    pub example: Record,
    /// The minimised reproducer's directory and size, when minimised.
    pub minimized: Option<(String, usize, usize)>,
}

#[derive(Clone, Debug, Serialize)]
pub struct KindRow {
    pub kind: Kind,
    pub tried: usize,
    pub counts: Vec<(Class, usize)>,
    pub max_rss: u64,
    pub wall_ms: u64,
    pub seeds: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub seed: u64,
    pub per_kind: usize,
    pub mem_cap: u64,
    pub timeout_s: f64,
    pub workers: usize,
    pub binary: String,
    pub out: String,
    pub rows: Vec<KindRow>,
    pub baselines: Vec<Record>,
    pub groups: Vec<Group>,
    /// Every mutant's outcome, in order.
    pub records: Vec<Record>,
    pub seeds_made_by: Vec<String>,
    pub notes: Vec<String>,
    pub wall_s: f64,
}

/// Write the mutant's files, substitute `{W}`, run and classify.
pub fn execute(m: &Mutant, work: &Path, ctx: &Ctx) -> std::io::Result<Outcome> {
    let _ = std::fs::remove_dir_all(work);
    std::fs::create_dir_all(work)?;
    for (rel, data) in &m.files {
        let p = work.join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(&p, data)?;
    }
    let w = work.display().to_string();
    let args: Vec<String> = m.args.iter().map(|a| a.replace("{W}", &w)).collect();
    let r = runner::run(ctx.binary, &args, work, ctx.limits)?;
    Ok(classify::classify(m, &r, work, ctx))
}

fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// A shell word for an argument, `{W}` becoming `"$W"`.
fn shell_arg(a: &str) -> String {
    let parts: Vec<&str> = a.split("{W}").collect();
    let mut out = String::new();
    for (i, p) in parts.iter().enumerate() {
        if i > 0 {
            out.push_str("\"$W\"");
        }
        if !p.is_empty() {
            out.push_str(&quote(p));
        }
    }
    if out.is_empty() {
        out = "''".into();
    }
    out
}

/// Save a failing mutant: its files, `repro.sh`, `stderr.txt`, `mutant.json`.
pub fn save_failure(
    dir: &Path,
    m: &Mutant,
    o: &Outcome,
    stderr: &[u8],
    opts: &Options,
) -> std::io::Result<()> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir.join("files"))?;
    let mut setup = String::new();
    for (rel, data) in &m.files {
        let p = dir.join("files").join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(&p, data)?;
        if let Some(parent) = Path::new(rel)
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
        {
            setup.push_str(&format!(
                "mkdir -p \"$W\"/{}\n",
                quote(&parent.display().to_string())
            ));
        }
        setup.push_str(&format!(
            "cp \"$D/files/\"{} \"$W/\"{}\n",
            quote(rel),
            quote(rel)
        ));
    }
    let args: Vec<String> = m.args.iter().map(|a| shell_arg(a)).collect();
    let script = format!(
        "#!/bin/sh\n# fireflakes-fuzz reproducer {id} ({class}): {detail}\n# seed file: {seed}\n# edits: {ops}\n# run seed {rs}; limits: address space {cap} bytes, wall {t} s (as the harness ran it)\n# needs the seed dir {sd} when the command names it\nset -e\nBIN=\"${{FIREFLAKES:-{bin}}}\"\nD=\"$(cd \"$(dirname \"$0\")\" && pwd)\"\nW=\"$D/work\"\nrm -rf \"$W\"\nmkdir -p \"$W\"\n{setup}cd \"$W\"\nulimit -c 0\nulimit -v {capk}\nexec timeout -s KILL {t} \"$BIN\" {args}\n",
        id = m.id(),
        class = o.class.name(),
        detail = o.detail.replace('\n', " "),
        seed = m.seed,
        ops = m.ops.join("; ").replace('\n', " "),
        rs = opts.seed,
        cap = opts.limits.mem_cap,
        capk = opts.limits.mem_cap / 1024,
        t = opts.limits.timeout.as_secs().max(1),
        sd = opts.out.join("seeds").display(),
        bin = opts.binary.display(),
        args = args.join(" "),
    );
    let rp = dir.join("repro.sh");
    std::fs::write(&rp, script)?;
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&rp, std::fs::Permissions::from_mode(0o755))?;
    std::fs::write(dir.join("stderr.txt"), stderr)?;
    let meta = serde_json::json!({"mutant": m, "outcome": o});
    std::fs::write(
        dir.join("mutant.json"),
        serde_json::to_vec_pretty(&meta).unwrap_or_default(),
    )?;
    Ok(())
}

fn log(opts: &Options, s: &str) {
    if !opts.quiet {
        eprintln!("{s}");
    }
}

/// Run `jobs` on `workers` threads; results in job order.
fn pool<T: Sync, R: Send>(jobs: &[T], workers: usize, f: impl Fn(usize, &T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<R>>> = (0..jobs.len()).map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..workers.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= jobs.len() {
                    break;
                }
                let r = f(i, &jobs[i]);
                *slots[i].lock().unwrap() = Some(r);
            });
        }
    });
    slots
        .into_iter()
        .map(|m| m.into_inner().unwrap().expect("every job ran"))
        .collect()
}

pub fn run(opts: &Options) -> Result<Report, String> {
    let t0 = std::time::Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(|e| format!("{}: {e}", opts.out.display()))?;
    let out = opts.out.canonicalize().map_err(|e| e.to_string())?;
    let binary = opts
        .binary
        .canonicalize()
        .map_err(|e| format!("--binary {}: {e}", opts.binary.display()))?;
    let opts = &Options {
        out: out.clone(),
        binary: binary.clone(),
        ..opts.clone()
    };
    log(
        opts,
        &format!("fireflakes-fuzz: making seeds with {} …", binary.display()),
    );
    let seeds: Seeds = seeds::make(
        &binary,
        &out.join("seeds"),
        opts.repo.as_deref(),
        opts.shared.as_deref(),
    )?;
    let tools = opts
        .shared
        .as_ref()
        .map(|s| s.join("tools"))
        .filter(|t| t.join("ply_dump.py").exists());
    let mut notes = seeds.notes.clone();
    if tools.is_none() {
        notes.push("no shared/tools (ply_dump.py, geo_dump.py): accepted caches are NOT cross-checked by an independent decoder".into());
    }
    let ctx = Ctx {
        binary: &binary,
        limits: opts.limits,
        tools: tools.as_deref(),
    };
    let work_root = out.join("work");
    let fail_root = out.join("failures");
    let _ = std::fs::remove_dir_all(&fail_root);
    let _ = std::fs::remove_dir_all(&work_root);
    std::fs::create_dir_all(&work_root).map_err(|e| e.to_string())?;

    // baselines: every seed file unmutated, through the same commands
    let mut base: Vec<Mutant> = Vec::new();
    for &k in &opts.kinds {
        if k.has_files() {
            for i in 0..seeds.files(k).len() {
                base.extend(kinds::baselines(k, i, &seeds));
            }
        }
    }
    log(
        opts,
        &format!(
            "baselines: {} runs (every seed file through every command of its kind)",
            base.len()
        ),
    );
    let run_one = |m: &Mutant, tag: &str| -> Record {
        let id = format!("{tag}{}", m.id());
        let work = work_root.join(format!("work-{id}"));
        let o = match execute(m, &work, &ctx) {
            Ok(o) => o,
            Err(e) => Outcome {
                class: Class::Other,
                signature: format!("harness error: {e}"),
                detail: format!("harness error: {e}"),
                axis_limit: false,
                status: runner::Status::Exited(-1),
                wall_ms: 0,
                max_rss: 0,
            },
        };
        if o.class.is_failure() {
            let stderr = std::fs::read(work.join(".stderr")).unwrap_or_default();
            let _ = save_failure(&fail_root.join(&id), m, &o, &stderr, opts);
        }
        let _ = std::fs::remove_dir_all(&work);
        Record {
            id,
            kind: m.kind,
            index: m.index,
            seed: m.seed.clone(),
            ops: m.ops.clone(),
            args: m.args.clone(),
            outcome: o,
        }
    };
    let baselines = pool(&base, opts.workers, |_, m| run_one(m, "baseline-"));
    for b in &baselines {
        if !b.baseline_ok() {
            notes.push(format!(
                "baseline {} ({}) is {}: {} — the unmutated seed already fails",
                b.id,
                b.seed,
                b.outcome.class.name(),
                b.outcome.detail
            ));
        }
    }

    // the mutants
    let mutants: Vec<Mutant> = opts
        .kinds
        .iter()
        .filter(|k| !k.has_files() || !seeds.files(**k).is_empty())
        .flat_map(|&k| (0..opts.per_kind).map(move |i| (k, i)))
        .map(|(k, i)| kinds::mutant(k, i, opts.seed, &seeds))
        .collect();
    log(
        opts,
        &format!(
            "running {} mutants on {} workers …",
            mutants.len(),
            opts.workers
        ),
    );
    let done = AtomicUsize::new(0);
    let fails = AtomicUsize::new(0);
    let total = mutants.len();
    let records = pool(&mutants, opts.workers, |_, m| {
        let r = run_one(m, "");
        let n = done.fetch_add(1, Ordering::Relaxed) + 1;
        if r.outcome.class.is_failure() {
            fails.fetch_add(1, Ordering::Relaxed);
            log(
                opts,
                &format!(
                    "  {} {}: {}",
                    r.id,
                    r.outcome.class.name(),
                    r.outcome.detail
                ),
            );
        }
        if n.is_multiple_of(100) || n == total {
            log(
                opts,
                &format!(
                    "[{n}/{total}] {} failing, {:.0} s",
                    fails.load(Ordering::Relaxed),
                    t0.elapsed().as_secs_f64()
                ),
            );
        }
        r
    });

    // the table
    let mut rows = Vec::new();
    for &k in &opts.kinds {
        let rs: Vec<&Record> = records.iter().filter(|r| r.kind == k).collect();
        if rs.is_empty() {
            continue;
        }
        let counts = Class::ALL
            .iter()
            .map(|&c| (c, rs.iter().filter(|r| r.outcome.class == c).count()))
            .collect();
        rows.push(KindRow {
            kind: k,
            tried: rs.len(),
            counts,
            max_rss: rs.iter().map(|r| r.outcome.max_rss).max().unwrap_or(0),
            wall_ms: rs.iter().map(|r| r.outcome.wall_ms).sum(),
            seeds: seeds.files(k).len(),
        });
    }
    // distinct failures
    let mut groups: Vec<Group> = Vec::new();
    for r in records.iter().chain(baselines.iter()) {
        if !r.outcome.class.is_failure() {
            continue;
        }
        match groups
            .iter_mut()
            .find(|g| g.kind == r.kind && g.signature == r.outcome.signature)
        {
            Some(g) => {
                g.count += 1;
                g.ids.push(r.id.clone());
            }
            None => groups.push(Group {
                kind: r.kind,
                class: r.outcome.class,
                signature: r.outcome.signature.clone(),
                count: 1,
                ids: vec![r.id.clone()],
                example: r.clone(),
                minimized: None,
            }),
        }
    }
    if opts.minimize > 0 {
        // a baseline's id is "baseline-" + the id of a baseline mutant (whose index may equal a
        // mutant's): look it up among the baselines only
        let find = |id: &str| -> Option<&Mutant> {
            match id.strip_prefix("baseline-") {
                Some(b) => base.iter().find(|m| m.id() == b),
                None => mutants.iter().find(|m| m.id() == id),
            }
        };
        let todo: Vec<usize> = (0..groups.len())
            .filter(|&g| {
                matches!(
                    groups[g].class,
                    Class::Crash | Class::Panic | Class::OverMemory | Class::Other
                )
            })
            .filter(|&g| groups[g].example.kind.has_files())
            .collect();
        log(
            opts,
            &format!("minimising {} distinct failures …", todo.len()),
        );
        let found: Vec<Option<(String, usize, usize)>> = pool(&todo, opts.workers, |_, &g| {
            let ex = &groups[g].example;
            let m = find(&ex.id)?;
            let (mm, before, after) = crate::minimize::minimize(
                m,
                &groups[g].example.outcome,
                &work_root,
                &ctx,
                opts.minimize,
            )?;
            let dir = fail_root.join(format!("{}-min", ex.id));
            let o = groups[g].example.outcome.clone();
            save_failure(&dir, &mm, &o, b"", opts).ok()?;
            Some((dir.display().to_string(), before, after))
        });
        for (k, &g) in todo.iter().enumerate() {
            groups[g].minimized = found[k].clone();
        }
    }
    let _ = std::fs::remove_dir_all(&work_root);
    Ok(Report {
        seed: opts.seed,
        per_kind: opts.per_kind,
        mem_cap: opts.limits.mem_cap,
        timeout_s: opts.limits.timeout.as_secs_f64(),
        workers: opts.workers,
        binary: binary.display().to_string(),
        out: out.display().to_string(),
        rows,
        baselines,
        groups,
        records,
        seeds_made_by: seeds.made_by.clone(),
        notes,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shell_words() {
        assert_eq!(shell_arg("{W}/o.$F4.bgeo"), "\"$W\"'/o.$F4.bgeo'");
        assert_eq!(shell_arg("it's"), r"'it'\''s'");
        assert_eq!(shell_arg(""), "''");
    }

    /// The baseline rule: exit 0 always; exit 2 only for an edge seed refused by the axis limit
    /// (the true extent named), not for any other seed or message (a wrapped count). The
    /// outcomes come from `classify` on the child's stderr, with work paths as long as a deep
    /// CI checkout's: the rule once read the 200-character report line, and a path 2
    /// characters longer than ours cut "voxels along" off it (CI exit 101, ten "failed"
    /// baselines that were right).
    #[test]
    fn only_the_edge_seeds_refusal_by_the_axis_limit_is_a_right_baseline() {
        use crate::kinds::{Check, Mutant};
        use crate::runner::{Limits, RunResult, Status};
        let ctx = crate::classify::Ctx {
            binary: std::path::Path::new("/bin/false"),
            limits: Limits {
                mem_cap: 1 << 31,
                timeout: std::time::Duration::from_secs(1),
            },
            tools: None,
        };
        let rec = |seed: &str, code: i32, stderr: &str| {
            let m = Mutant {
                kind: Kind::VdbVolume,
                index: 0,
                seed: seed.into(),
                ops: vec![],
                files: vec![],
                keep: vec![],
                args: vec!["inspect".into(), "in.vdb".into()],
                check: Check::None,
                verdict_codes: vec![],
                refuse: None,
            };
            let r = RunResult {
                status: Status::Exited(code),
                stdout: vec![],
                stderr: stderr.as_bytes().to_vec(),
                wall: std::time::Duration::ZERO,
                max_rss: 0,
            };
            let outcome =
                crate::classify::classify(&m, &r, std::path::Path::new("/nonexistent"), &ctx);
            Record {
                id: "b".into(),
                kind: Kind::VdbVolume,
                index: 0,
                seed: seed.into(),
                ops: vec![],
                args: vec![],
                outcome,
            }
        };
        for depth in [0usize, 16, 200, 2000] {
            let dir = format!(
                "/{}/target/tmp/fuzz-ci/work/work-baseline-vdb-volume-0061",
                "d".repeat(depth.max(1))
            );
            let axis = format!("fireflakes: error: {dir}/in.vdb: not supported: the frame's box (from grid density to grid vel) 4294967294x1x1 is 4294967294 voxels along x, over the limit of 16777216 voxels per axis\n");
            let r = rec("edge/x_near_pm2p31.vdb", 2, &axis);
            assert!(
                r.baseline_ok(),
                "work path of {} characters: {:?}",
                dir.len(),
                r.outcome
            );
            assert!(!rec("fire/fire.0001.vdb", 2, &axis).baseline_ok());
            let other = format!(
                "fireflakes: error: {dir}/in.vdb: invalid: grid density: 0x0x1 = 0 voxels\n"
            );
            assert!(!rec("edge/x_full_i32.vdb", 2, &other).baseline_ok());
            // The same message with exit 1 (not a refusal) is no right baseline either.
            assert!(!rec("edge/x_full_i32.vdb", 1, &axis).baseline_ok());
        }
        assert!(rec("fire/fire.0001.vdb", 0, "").baseline_ok());
        assert!(rec("edge/x_full_i32.vdb", 0, "").baseline_ok());
    }

    #[test]
    fn pool_keeps_job_order() {
        let jobs: Vec<u64> = (0..50).collect();
        let r = pool(&jobs, 3, |_, &j| {
            std::thread::sleep(std::time::Duration::from_millis((50 - j) % 7));
            j * 2
        });
        assert_eq!(r, jobs.iter().map(|j| j * 2).collect::<Vec<_>>());
    }
}
