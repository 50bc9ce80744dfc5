//! What a run's outcome means: a clean result (exit 0 that passes its sanity check, or exit 2
//! with a message) or a failure (signal, panic, stall, memory, exit 0 with an insane result,
//! anything else). Failures get a signature so a report lists each distinct one once.

use crate::kinds::{Check, Kind, Mutant, Tool};
use crate::runner::{self, Limits, RunResult, Status};
use serde::Serialize;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Class {
    /// Exit 0 and the result is sane.
    Exit0,
    /// A clean non-error verdict (a golden drift, exit 1).
    Verdict,
    /// Exit 2 with a message.
    Exit2,
    /// Killed by a signal other than the harness's (SIGABRT, SIGSEGV, …), not a memory failure.
    Crash,
    /// A Rust panic (exit 101 or "panicked at").
    Panic,
    /// Killed at the wall timeout.
    Stall,
    /// Allocation failure under the address-space cap, or killed by the kernel's OOM killer.
    OverMemory,
    /// Exit 0 but the result fails its sanity check, or an input that must be refused was accepted.
    Insane,
    /// Any other exit (exit 2 without a message, exit 1 outside a verdict, …).
    Other,
}

impl Class {
    pub const ALL: [Class; 9] = [
        Class::Exit0,
        Class::Verdict,
        Class::Exit2,
        Class::Crash,
        Class::Panic,
        Class::Stall,
        Class::OverMemory,
        Class::Insane,
        Class::Other,
    ];

    pub fn is_failure(self) -> bool {
        !matches!(self, Class::Exit0 | Class::Verdict | Class::Exit2)
    }

    pub fn name(self) -> &'static str {
        match self {
            Class::Exit0 => "exit0",
            Class::Verdict => "exit1",
            Class::Exit2 => "exit2",
            Class::Crash => "crash",
            Class::Panic => "panic",
            Class::Stall => "stall",
            Class::OverMemory => "over-mem",
            Class::Insane => "insane",
            Class::Other => "other",
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    pub class: Class,
    /// Short, number-free key of the failure (for de-duplication); empty for clean outcomes.
    pub signature: String,
    /// One line for the report (shortened: never a rule's input, see `axis_limit`).
    pub detail: String,
    /// Exit 2 whose whole message is the axis-limit refusal naming the true extent
    /// ("… is N voxels along x, over the limit of M voxels per axis"). Decided on the full
    /// stderr line: `detail` is cut to 200 characters, and a long work path (a CI checkout
    /// deeper than ours) pushed "voxels along" past the cut.
    pub axis_limit: bool,
    pub status: Status,
    pub wall_ms: u64,
    pub max_rss: u64,
}

/// What the checks need besides the run itself.
pub struct Ctx<'a> {
    pub binary: &'a Path,
    pub limits: Limits,
    /// `../shared/tools` with ply_dump.py and geo_dump.py (None: no independent cross-check).
    pub tools: Option<&'a Path>,
}

/// Replace digit runs with `N` and cut to `max` characters (signatures must not depend on
/// offsets, sizes or temp paths).
pub fn normalize(s: &str, max: usize) -> String {
    let mut out = String::new();
    let mut in_num = false;
    for c in s.chars() {
        if c.is_ascii_digit() {
            if !in_num {
                out.push('N');
            }
            in_num = true;
        } else {
            in_num = false;
            out.push(c);
        }
        if out.chars().count() >= max {
            break;
        }
    }
    // temp work dirs
    let mut o = out;
    while let Some(p) = o.find("/work-") {
        let end = o[p..]
            .find(['/', ' ', '\'', '"', ':'])
            .map_or(o.len(), |e| p + e + 1);
        let end = o[end..]
            .find(['/', ' ', '\'', '"', ':'])
            .map_or(o.len(), |e| end + e);
        o.replace_range(p..end, "<W>");
    }
    o
}

/// First line of `stderr` that says something (the `fireflakes: error:` line, a panic, a glibc
/// abort message).
fn key_line(stderr: &str) -> String {
    for pat in [
        "panicked at",
        "memory allocation of",
        "free(): ",
        "malloc(): ",
        "double free",
        "corrupted",
        "terminate called",
        "fireflakes: error:",
        "error:",
    ] {
        if let Some(l) = stderr.lines().find(|l| l.contains(pat)) {
            return l.trim().to_string();
        }
    }
    stderr
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("")
        .trim()
        .to_string()
}

/// The panic location line and message (`panicked at src/x.rs:1:2:` + the next line).
fn panic_site(stderr: &str) -> Option<String> {
    let lines: Vec<&str> = stderr.lines().collect();
    let i = lines.iter().position(|l| l.contains("panicked at"))?;
    let at = lines[i]
        .split("panicked at")
        .nth(1)
        .unwrap_or("")
        .trim()
        .trim_end_matches(':');
    let msg = lines.get(i + 1).copied().unwrap_or("").trim();
    Some(format!("{at}: {msg}"))
}

/// A number ≥ 2⁶³ in an error message that neither the command line nor the input files contain
/// (as text, or as 8 little-endian bytes): the mark of an extent or count computed with wrapping
/// arithmetic (e.g. `[18446744073709551614, 1, 1]`), not a value echoed from the input.
/// `u64::MAX` itself is left out: saturating arithmetic and C's `(size_t)-1` error returns print
/// it legitimately.
pub fn wrapped_number(err: &str, args: &[String], files: &[(String, Vec<u8>)]) -> Option<String> {
    let mut i = 0;
    let b = err.as_bytes();
    while i < b.len() {
        if b[i].is_ascii_digit() {
            let s = i;
            while i < b.len() && b[i].is_ascii_digit() {
                i += 1;
            }
            let num = &err[s..i];
            if num.len() >= 19 && num.len() <= 20 {
                if let Ok(v) = num.parse::<u128>() {
                    let negative = s > 0 && b[s - 1] == b'-';
                    let le = (v as u64).to_le_bytes();
                    let has = |d: &[u8]| {
                        d.windows(8).any(|w| w == le)
                            || crate::mutate::find(d, num.as_bytes()).is_some()
                    };
                    let in_files = files.iter().any(|(_, d)| {
                        has(d)
                            || (d.starts_with(&[0x1f, 0x8b])
                                && gunzip_capped(d).is_some_and(|x| has(&x)))
                    });
                    if v >= 1 << 63
                        && v < u64::MAX as u128
                        && !negative
                        && !in_files
                        && !args.iter().any(|a| a.contains(num))
                    {
                        return Some(num.to_string());
                    }
                }
            }
        } else {
            i += 1;
        }
    }
    None
}

/// A message about index boxes and voxel counts (where a wrapped extent shows); byte counts such
/// as "wanted N bytes" are products of file counts and are left to the reader's own checks.
fn about_boxes(line: &str) -> bool {
    ["box", "voxel", "dims", "extent"]
        .iter()
        .any(|w| line.contains(w))
}

/// The decompressed bytes of a gzip payload (as far as it decodes), at most 256 MiB.
fn gunzip_capped(d: &[u8]) -> Option<Vec<u8>> {
    use std::io::Read;
    let mut out = Vec::new();
    let mut r = flate2::read::MultiGzDecoder::new(d).take(256 << 20);
    let mut buf = vec![0u8; 1 << 16];
    while let Ok(n) = r.read(&mut buf) {
        if n == 0 {
            break;
        }
        out.extend_from_slice(&buf[..n]);
    }
    (!out.is_empty()).then_some(out)
}

fn over_memory_text(e: &str) -> bool {
    e.contains("memory allocation of")
        || e.contains("std::bad_alloc")
        || e.contains("Cannot allocate memory")
        || e.contains("out of memory")
        || e.contains("Out of memory")
}

pub fn classify(m: &Mutant, r: &RunResult, work: &Path, ctx: &Ctx) -> Outcome {
    let err = String::from_utf8_lossy(&r.stderr).into_owned();
    let sub = m
        .args
        .iter()
        .find(|a| !a.starts_with("--"))
        .cloned()
        .unwrap_or_default();
    let line = key_line(&err);
    let axis_limit = r.status == Status::Exited(2) && refused_by_axis_limit(&line);
    let mk = |class: Class, signature: String, detail: String| Outcome {
        class,
        signature,
        detail,
        axis_limit,
        status: r.status,
        wall_ms: r.wall.as_millis() as u64,
        max_rss: r.max_rss,
    };
    match r.status {
        Status::TimedOut => mk(
            Class::Stall,
            format!("stall in {sub}"),
            format!(
                "killed after {:.1} s; last stderr: {}",
                r.wall.as_secs_f64(),
                short(&line)
            ),
        ),
        Status::Signaled(sig) => {
            if over_memory_text(&err) || sig == libc::SIGKILL {
                mk(
                    Class::OverMemory,
                    format!(
                        "{} in {sub}: {}",
                        runner::signal_name(sig),
                        normalize(&line, 80)
                    ),
                    format!("{}; {}", runner::signal_name(sig), short(&line)),
                )
            } else if let Some(p) = panic_site(&err) {
                mk(
                    Class::Panic,
                    format!("panic {}", normalize(&p, 120)),
                    format!("{}: {}", runner::signal_name(sig), short(&p)),
                )
            } else {
                mk(
                    Class::Crash,
                    format!(
                        "{} in {sub}: {}",
                        runner::signal_name(sig),
                        normalize(&line, 80)
                    ),
                    format!("{}; {}", runner::signal_name(sig), short(&line)),
                )
            }
        }
        Status::Exited(code) => {
            if over_memory_text(&err) && code != 0 && code != 2 {
                return mk(
                    Class::OverMemory,
                    format!("exit {code} in {sub}: {}", normalize(&line, 80)),
                    short(&line),
                );
            }
            if code == 101 || err.contains("panicked at") {
                let p = panic_site(&err).unwrap_or_else(|| line.clone());
                return mk(
                    Class::Panic,
                    format!("panic {}", normalize(&p, 120)),
                    short(&p),
                );
            }
            match code {
                0 => {
                    if let Some(why) = &m.refuse {
                        return mk(
                            Class::Insane,
                            format!("accepted: {}", normalize(why, 100)),
                            format!("exit 0 but must refuse: {why}"),
                        );
                    }
                    match sanity(m, r, work, ctx) {
                        Ok(()) => mk(Class::Exit0, String::new(), String::new()),
                        Err(why) => mk(
                            Class::Insane,
                            format!("insane {sub}: {}", normalize(&why, 100)),
                            why,
                        ),
                    }
                }
                2 => {
                    if line.is_empty() {
                        mk(
                            Class::Other,
                            format!("exit 2 without a message in {sub}"),
                            "exit 2, empty stderr".into(),
                        )
                    } else if let Some(n) =
                        wrapped_number(&line, &m.args, &m.files).filter(|_| about_boxes(&line))
                    {
                        mk(
                            Class::Insane,
                            format!(
                                "exit 2 with a wrapped integer in {sub}: {}",
                                normalize(&line, 80)
                            ),
                            format!(
                                "the message shows {n} (wrapped arithmetic): {}",
                                short(&line)
                            ),
                        )
                    } else {
                        mk(Class::Exit2, String::new(), short(&line))
                    }
                }
                c if m.verdict_codes.contains(&c) => {
                    mk(Class::Verdict, String::new(), short(&line))
                }
                c => mk(
                    Class::Other,
                    format!("exit {c} in {sub}: {}", normalize(&line, 80)),
                    format!("exit {c}: {}", short(&line)),
                ),
            }
        }
    }
}

/// The axis-limit refusal (src/vdb/read.rs): the extent and the limit both named.
pub fn refused_by_axis_limit(line: &str) -> bool {
    line.contains(" voxels along ") && line.contains("voxels per axis")
}

fn short(s: &str) -> String {
    let s = s.trim();
    if s.chars().count() > 200 {
        format!("{}…", s.chars().take(200).collect::<String>())
    } else {
        s.to_string()
    }
}

fn json_of(r: &RunResult) -> Result<Value, String> {
    serde_json::from_slice(&r.stdout).map_err(|e| format!("stdout is not JSON ({e})"))
}

/// Inputs the mutant said must not change.
fn kept_intact(m: &Mutant, work: &Path) -> Result<(), String> {
    for k in &m.keep {
        let want = m.files.iter().find(|(n, _)| n == k).map(|(_, d)| d);
        let got = std::fs::read(work.join(k)).ok();
        if want.is_some() && got.as_ref() != want {
            return Err(format!("input {k} was overwritten or removed"));
        }
    }
    Ok(())
}

fn sanity(m: &Mutant, r: &RunResult, work: &Path, ctx: &Ctx) -> Result<(), String> {
    kept_intact(m, work)?;
    match &m.check {
        Check::None => Ok(()),
        Check::InspectJson => inspect_sane(&json_of(r)?),
        Check::CacheJson { tool } => {
            let v = json_of(r)?;
            // binary caches carry NaN/inf bits as written (the tool's policy: the golden gate
            // fails on them, a plain compare shows their statistics as null); text caches cannot
            // hold them, so a null statistic read from one is a reader that let 1e309 through
            let nan_bits = matches!(
                m.kind,
                Kind::Bgeo | Kind::BgeoGz | Kind::PlyBin | Kind::VdbPoints
            );
            let alive = if nan_bits {
                v["frames"][0]["a"]["alive"]
                    .as_u64()
                    .ok_or("no point count")?
            } else {
                compare_sane(&v, false)?
            };
            if let (Some(t), Some(dir)) = (tool, ctx.tools) {
                let file = m
                    .files
                    .first()
                    .map(|(n, _)| work.join(n))
                    .ok_or("no input file")?;
                match independent_count(*t, dir, &file) {
                    Ok(n) if n == alive => Ok(()),
                    Ok(n) => Err(format!(
                        "read {alive} points; the independent decoder counts {n}"
                    )),
                    // geo_dump.py prints the decoded document as strict JSON, which has no
                    // NaN/inf: its "invalid number" on a binary cache is its own limit, not
                    // evidence against the file
                    Err(why) if nan_bits && why.contains("invalid number") => Ok(()),
                    Err(why) => Err(format!(
                        "read {alive} points from a file the independent decoder rejects: {why}"
                    )),
                }
            } else {
                Ok(())
            }
        }
        Check::Golden => {
            let v = json_of(r)?;
            compare_sane(&v, true).map(|_| ())
        }
        Check::Render { width, prefix } => {
            let pngs = files_with_prefix(work, prefix, ".png");
            if pngs.is_empty() {
                return Err("render exited 0 but wrote no PNG".into());
            }
            for p in pngs {
                let (w, h) = png_size(&p)?;
                if w as usize != *width {
                    return Err(format!("{}: {w}×{h}, asked for width {width}", name(&p)));
                }
                if h == 0 || h > 16384 {
                    return Err(format!(
                        "{}: rendered {w}×{h} (height past 16384)",
                        name(&p)
                    ));
                }
            }
            Ok(())
        }
        Check::Run { prefix, min } => {
            let outs: Vec<PathBuf> = files_with_prefix(work, prefix, "")
                .into_iter()
                .filter(|p| !name(p).contains(".tmp"))
                .collect();
            if outs.len() < *min {
                return Err(format!(
                    "exit 0 but {} output file(s), expected at least {min}",
                    outs.len()
                ));
            }
            if let Some(last) = outs.last() {
                read_back(last, work, ctx)?;
            }
            Ok(())
        }
        Check::Calibrate => {
            let v = json_of(r)?;
            match v["amount"].as_f64() {
                Some(a) if (0.0..=1.0).contains(&a) => Ok(()),
                _ => Err(format!("calibrate amount is {}", v["amount"])),
            }
        }
        Check::Scene { prefix } => {
            if files_with_prefix(work, prefix, ".vdb").is_empty() {
                Err("scene exited 0 but wrote no frame".into())
            } else {
                Ok(())
            }
        }
    }
}

fn name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn files_with_prefix(dir: &Path, prefix: &str, suffix: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| {
                    let n = name(p);
                    n.starts_with(prefix) && n.ends_with(suffix) && p.is_file()
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Width and height from a PNG's IHDR.
pub fn png_size(p: &Path) -> Result<(u32, u32), String> {
    let mut b = [0u8; 24];
    let mut f = std::fs::File::open(p).map_err(|e| format!("{}: {e}", name(p)))?;
    use std::io::Read;
    f.read_exact(&mut b)
        .map_err(|_| format!("{}: shorter than a PNG header", name(p)))?;
    if &b[..8] != b"\x89PNG\r\n\x1a\n" || &b[12..16] != b"IHDR" {
        return Err(format!("{}: not a PNG", name(p)));
    }
    Ok((
        u32::from_be_bytes(b[16..20].try_into().unwrap()),
        u32::from_be_bytes(b[20..24].try_into().unwrap()),
    ))
}

/// `compare F F --json` on an output of the run, under the same limits.
fn read_back(file: &Path, work: &Path, ctx: &Ctx) -> Result<(), String> {
    let dir = work.join(".readback");
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let f = file.display().to_string();
    let args = vec!["compare".to_string(), f.clone(), f, "--json".to_string()];
    let r =
        runner::run(ctx.binary, &args, &dir, ctx.limits).map_err(|e| format!("read-back: {e}"))?;
    let _ = std::fs::remove_dir_all(&dir);
    match r.status {
        Status::Exited(0) => {
            let v: Value =
                serde_json::from_slice(&r.stdout).map_err(|e| format!("read-back JSON: {e}"))?;
            compare_sane(&v, false)
                .map(|_| ())
                .map_err(|e| format!("output {}: {e}", name(file)))
        }
        s => Err(format!(
            "output {} does not read back ({s:?}): {}",
            name(file),
            short(&key_line(&String::from_utf8_lossy(&r.stderr)))
        )),
    }
}

/// A `compare --json` document: every statistic a number (serde writes NaN/∞ as null). Returns
/// the first frame's point count of side A.
pub fn compare_sane(v: &Value, golden: bool) -> Result<u64, String> {
    let frames = v["frames"].as_array().ok_or("no frames")?;
    let f0 = frames.first().ok_or("no frame compared")?;
    for f in frames {
        for side in ["a", "b"] {
            for k in ["alive", "born", "died", "mean_speed", "mean_temperature"] {
                if !f[side][k].is_number() {
                    return Err(format!(
                        "frame {} {side}.{k} is {} (non-finite values were read){}",
                        f["frame"],
                        f[side][k],
                        if golden {
                            " and the golden gate passed"
                        } else {
                            ""
                        }
                    ));
                }
            }
        }
        for k in ["occupancy_overlap", "w1_speed"] {
            if !f[k].is_number() {
                return Err(format!(
                    "frame {} {k} is {}{}",
                    f["frame"],
                    f[k],
                    if golden {
                        " and the golden gate passed"
                    } else {
                        ""
                    }
                ));
            }
        }
        if let Some(w) = f["w1_position"].as_array() {
            if w.iter().any(|x| !x.is_number()) {
                return Err(format!(
                    "frame {} w1_position {:?} (non-finite positions){}",
                    f["frame"],
                    w,
                    if golden {
                        " and the golden gate passed"
                    } else {
                        ""
                    }
                ));
            }
        }
    }
    f0["a"]["alive"]
        .as_u64()
        .ok_or_else(|| "no point count".into())
}

fn i128_of(v: &Value) -> Option<i128> {
    v.as_i64()
        .map(|x| x as i128)
        .or_else(|| v.as_u64().map(|x| x as i128))
}

/// `inspect --json`: boxes ordered, active counts within the box volume, fire-frame dims equal to
/// the box extent and voxels to their product, every extent positive.
pub fn inspect_sane(v: &Value) -> Result<(), String> {
    let files = v["files"].as_array().ok_or("no files")?;
    for f in files {
        for g in f["grids"].as_array().ok_or("no grids")? {
            let gname = g["name"].as_str().unwrap_or("?");
            if g["bbox"].is_null() {
                continue;
            }
            let mn = g["bbox"]["min"].as_array().ok_or("bbox.min")?;
            let mx = g["bbox"]["max"].as_array().ok_or("bbox.max")?;
            let mut vol: i128 = 1;
            for a in 0..3 {
                let (lo, hi) = (
                    i128_of(&mn[a]).ok_or("bbox")?,
                    i128_of(&mx[a]).ok_or("bbox")?,
                );
                if hi < lo {
                    return Err(format!(
                        "grid {gname}: bbox max {hi} below min {lo} on axis {a}"
                    ));
                }
                vol = vol.saturating_mul(hi - lo + 1);
            }
            if g["point_count"].is_null() {
                let active = i128_of(&g["active_voxels"]).unwrap_or(0);
                if active > vol {
                    return Err(format!(
                        "grid {gname}: {active} active voxels in a box of {vol}"
                    ));
                }
            }
        }
        let ff = &f["fire_frame"];
        if !ff.is_null() {
            let mn = ff["bbox"]["min"].as_array().ok_or("fire_frame.bbox")?;
            let mx = ff["bbox"]["max"].as_array().ok_or("fire_frame.bbox")?;
            let dims = ff["dims"].as_array().ok_or("fire_frame.dims")?;
            let mut prod: i128 = 1;
            for a in 0..3 {
                let ext = i128_of(&mx[a]).ok_or("bbox")? - i128_of(&mn[a]).ok_or("bbox")? + 1;
                let d = i128_of(&dims[a]).ok_or("dims")?;
                if d != ext || ext <= 0 {
                    return Err(format!(
                        "fire frame: dims[{a}] = {d} but the box extent is {ext}"
                    ));
                }
                prod = prod.saturating_mul(d);
            }
            let vox = i128_of(&ff["voxels"]).ok_or("voxels")?;
            if vox != prod || vox == 0 {
                return Err(format!("fire frame: {vox} voxels for dims {dims:?}"));
            }
        }
    }
    Ok(())
}

/// Python's `json.dumps` output as strict JSON: its bare `NaN`, `Infinity` and `-Infinity`
/// (the decoders print the values they decoded, and a binary cache, or a text cache's value the
/// tool does not read, may hold them) become `null`; strings are left as they are.
fn python_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    let mut in_string = false;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            rest = &rest[c.len_utf8()..];
            if c == '\\' {
                if let Some(e) = rest.chars().next() {
                    out.push(e);
                    rest = &rest[e.len_utf8()..];
                }
            } else if c == '"' {
                in_string = false;
            }
            continue;
        }
        if let Some(tok) = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t))
        {
            out.push_str("null");
            rest = &rest[tok.len()..];
            continue;
        }
        in_string = c == '"';
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// Point count by the independent decoder (`python3 TOOL FILE --json`), or its reason to reject.
pub fn independent_count(t: Tool, dir: &Path, file: &Path) -> Result<u64, String> {
    let script = dir.join(match t {
        Tool::PlyDump => "ply_dump.py",
        Tool::GeoDump => "geo_dump.py",
    });
    let out = Command::new("python3")
        .arg(&script)
        .arg(file)
        .arg("--json")
        .stdin(std::process::Stdio::null())
        .output()
        .map_err(|e| format!("cannot run {}: {e}", script.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let why = text.lines().next().unwrap_or("").to_string();
        let why = why
            .split("INVALID:")
            .nth(1)
            .unwrap_or(&why)
            .trim()
            .to_string();
        return Err(why);
    }
    let v: Value = serde_json::from_str(&python_json(text.trim()))
        .map_err(|e| format!("decoder output: {e}"))?;
    let n = match t {
        Tool::PlyDump => v["vertexcount"].as_u64(),
        Tool::GeoDump => v["pointcount"].as_u64(),
    };
    n.ok_or_else(|| format!("decoder output has no count: {}", short(&text)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn python_json_tokens_become_null_outside_strings() {
        let t = r#"{"a": [NaN, -Infinity, Infinity, 1.5], "s": "NaN \" Infinity", "n": 3}"#;
        let v: Value = serde_json::from_str(&python_json(t)).unwrap();
        assert_eq!(v["a"], json!([null, null, null, 1.5]));
        assert_eq!(v["s"], json!("NaN \" Infinity"));
        assert_eq!(v["n"], json!(3));
        assert!(serde_json::from_str::<Value>(t).is_err());
    }

    #[test]
    fn signatures_drop_numbers_and_work_dirs() {
        assert_eq!(normalize("at byte 1234 of 99", 80), "at byte N of N");
        assert_eq!(
            normalize("/tmp/x/work-3/in.vdb: bad", 80),
            "/tmp/x<W>/in.vdb: bad"
        );
        let e = "thread 'main' panicked at src/sequence.rs:88:17:\nFormatting argument out of range\nnote: run with";
        assert_eq!(
            panic_site(e).unwrap(),
            "src/sequence.rs:88:17: Formatting argument out of range"
        );
    }

    #[test]
    fn wrapped_numbers_in_messages() {
        let e = "error: grid vel: active box [18446744073709551614, 1, 1] is 18446744073709551614 voxels";
        assert_eq!(
            wrapped_number(e, &[], &[]).as_deref(),
            Some("18446744073709551614")
        );
        let args = vec!["--max-voxels=18446744073709551615".to_string()];
        assert_eq!(
            wrapped_number("budget 18446744073709551615 exceeded", &args, &[]),
            None
        );
        assert_eq!(
            wrapped_number("got 18446744073709551615 bytes", &[], &[]),
            None
        );
        assert_eq!(
            wrapped_number("file is 9223372036854775807 bytes", &[], &[]),
            None
        );
        assert_eq!(
            wrapped_number("offsets -9223372036854775808, 1", &[], &[]),
            None
        );
        // a count field of the file echoed back is not wrapped arithmetic
        let f = vec![(
            "in.vdb".to_string(),
            [&b"xx"[..], &u64::MAX.to_le_bytes()].concat(),
        )];
        assert_eq!(
            wrapped_number("count 18446744073709551615 too large", &[], &f),
            None
        );
    }

    #[test]
    fn inspect_sanity_catches_wrapped_boxes() {
        let good = json!({"files": [{"grids": [{"name": "d", "bbox": {"min": [0,0,0], "max": [1,1,1]}, "active_voxels": 8, "point_count": null}],
            "fire_frame": {"bbox": {"min": [0,0,0], "max": [1,1,1]}, "dims": [2,2,2], "voxels": 8}}]});
        inspect_sane(&good).unwrap();
        let wrapped = json!({"files": [{"grids": [],
            "fire_frame": {"bbox": {"min": [-2147483647,0,0], "max": [2147483646,0,0]}, "dims": [18446744073709551614u64,1,1], "voxels": 0}}]});
        let e = inspect_sane(&wrapped).unwrap_err();
        assert!(e.contains("dims[0]"), "{e}");
        let too_many = json!({"files": [{"grids": [{"name": "d", "bbox": {"min": [0,0,0], "max": [0,0,0]}, "active_voxels": 2, "point_count": null}]}]});
        assert!(inspect_sane(&too_many).is_err());
    }

    #[test]
    fn compare_sanity_catches_non_finite_statistics() {
        let fr = |speed: Value| {
            json!({"frames": [{"frame": 1, "a": {"alive": 3, "born": 3, "died": 0, "mean_speed": speed, "mean_temperature": 0.5},
            "b": {"alive": 3, "born": 3, "died": 0, "mean_speed": 1.0, "mean_temperature": 0.5}, "occupancy_overlap": 1.0, "w1_position": [0.0, 0.0, 0.0], "w1_speed": 0.0}]})
        };
        assert_eq!(compare_sane(&fr(json!(1.0)), false).unwrap(), 3);
        let e = compare_sane(&fr(Value::Null), true).unwrap_err();
        assert!(e.contains("golden gate passed"), "{e}");
    }
}
