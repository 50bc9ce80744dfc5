//! Input kinds, and for each the mutants: which seed, which edits, which command reads the result
//! and what an exit 0 must satisfy. Everything here is a pure function of (run seed, kind, index,
//! seed files), so a run is reproducible mutant by mutant.

use crate::formats::{bjson, checkpoint, gz, ply, safetensors, text, vdb};
use crate::mutate;
use crate::rng::Rng;
use crate::seeds::Seeds;
use serde::Serialize;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Kind {
    VdbVolume,
    VdbPoints,
    Bgeo,
    BgeoGz,
    Geo,
    GeoGz,
    PlyBin,
    PlyAscii,
    Usda,
    Model,
    Checkpoint,
    Pattern,
    Flags,
}

impl Kind {
    pub const ALL: [Kind; 13] = [
        Kind::VdbVolume,
        Kind::VdbPoints,
        Kind::Bgeo,
        Kind::BgeoGz,
        Kind::Geo,
        Kind::GeoGz,
        Kind::PlyBin,
        Kind::PlyAscii,
        Kind::Usda,
        Kind::Model,
        Kind::Checkpoint,
        Kind::Pattern,
        Kind::Flags,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Kind::VdbVolume => "vdb-volume",
            Kind::VdbPoints => "vdb-points",
            Kind::Bgeo => "bgeo",
            Kind::BgeoGz => "bgeo-gz",
            Kind::Geo => "geo",
            Kind::GeoGz => "geo-gz",
            Kind::PlyBin => "ply-bin",
            Kind::PlyAscii => "ply-ascii",
            Kind::Usda => "usda",
            Kind::Model => "model",
            Kind::Checkpoint => "checkpoint",
            Kind::Pattern => "pattern",
            Kind::Flags => "flags",
        }
    }

    pub fn from_name(s: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.name() == s)
    }

    /// File extension of a mutant of this kind (cache kinds: the one that picks the reader).
    pub fn ext(self) -> &'static str {
        match self {
            Kind::VdbVolume | Kind::VdbPoints => "vdb",
            Kind::Bgeo => "bgeo",
            Kind::BgeoGz => "bgeo.gz",
            Kind::Geo => "geo",
            Kind::GeoGz => "geo.gz",
            Kind::PlyBin | Kind::PlyAscii => "ply",
            Kind::Usda => "usda",
            Kind::Model => "safetensors",
            Kind::Checkpoint => "ffck",
            Kind::Pattern | Kind::Flags => "",
        }
    }

    /// A flake cache read by `compare` / `render`.
    pub fn is_cache(self) -> bool {
        matches!(
            self,
            Kind::VdbPoints
                | Kind::Bgeo
                | Kind::BgeoGz
                | Kind::Geo
                | Kind::GeoGz
                | Kind::PlyBin
                | Kind::PlyAscii
                | Kind::Usda
        )
    }

    /// Mutants whose payload is a file made from seed files.
    pub fn has_files(self) -> bool {
        !matches!(self, Kind::Pattern | Kind::Flags)
    }
}

/// Independent decoder to cross-check an accepted cache (`../shared/tools`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Tool {
    PlyDump,
    GeoDump,
}

/// What an exit 0 must satisfy.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum Check {
    /// Nothing beyond the exit code.
    None,
    /// `inspect --json`: boxes ordered, counts within boxes, fire-frame dims = extent = voxels.
    InspectJson,
    /// `compare M M --json`: finite statistics; the independent decoder (if any) agrees on the count.
    CacheJson { tool: Option<Tool> },
    /// `compare --golden` passed: no non-finite statistics on either side.
    Golden,
    /// PNG(s) named `prefix*` in the work dir: width as asked, height ≤ 16384.
    Render { width: usize, prefix: String },
    /// Cache files named `prefix*` exist (at least `min`) and read back (`compare F F`).
    Run { prefix: String, min: usize },
    /// `calibrate --json`: the amount is a number in [0, 1].
    Calibrate,
    /// `scene`: at least one frame file named `prefix*` was written.
    Scene { prefix: String },
}

#[derive(Clone, Debug, Serialize)]
pub struct Mutant {
    pub kind: Kind,
    pub index: usize,
    /// The seed file (or template) it was made from.
    pub seed: String,
    /// The edits, in order.
    pub ops: Vec<String>,
    /// Files to write in the work dir before the run: (relative path, bytes).
    #[serde(skip)]
    pub files: Vec<(String, Vec<u8>)>,
    /// Files whose bytes must not change (inputs the command might overwrite).
    pub keep: Vec<String>,
    /// Command line after the binary; `{W}` = work dir, `{S}` = seed dir.
    pub args: Vec<String>,
    pub check: Check,
    /// Exit codes other than 0 and 2 that are a clean verdict (1 for a golden drift).
    pub verdict_codes: Vec<i32>,
    /// Why exiting 0 would be wrong (an invalid value that must be refused).
    pub refuse: Option<String>,
}

impl Mutant {
    pub fn id(&self) -> String {
        format!("{}-{:04}", self.kind.name(), self.index)
    }
}

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// The number of stacked edits: mostly one.
fn n_ops(rng: &mut Rng) -> usize {
    match rng.weighted(&[60, 25, 10, 5]) {
        0 => 1,
        1 => 2,
        2 => 3,
        _ => 4,
    }
}

/// Edit a file of `kind` once (format-aware when that applies, else a byte edit).
fn edit_once(rng: &mut Rng, kind: Kind, d: &mut Vec<u8>, refuse: &mut Option<String>) -> String {
    let aware = rng.chance(3, 5);
    let n = d.len();
    let fallback = |rng: &mut Rng, d: &mut Vec<u8>, bounds: &[usize]| {
        let n = d.len();
        mutate::byte_op(rng, d, (0, n), bounds)
    };
    match kind {
        Kind::VdbVolume | Kind::VdbPoints => {
            let l = vdb::layout(d);
            let b = l.boundaries();
            if aware {
                if let Some(x) = vdb::mutate(rng, d, &l) {
                    return x;
                }
            }
            fallback(rng, d, &b)
        }
        Kind::Bgeo => {
            if aware {
                if let Some(x) = bjson::mutate(rng, d) {
                    return x;
                }
            }
            let b = bjson::boundaries(d);
            fallback(rng, d, &b)
        }
        Kind::Geo => {
            if aware {
                if let Some(x) = text::geo_mutate(rng, d) {
                    return x;
                }
            }
            fallback(rng, d, &[])
        }
        Kind::PlyBin | Kind::PlyAscii => {
            if aware || rng.chance(1, 2) {
                if let Some(x) = ply::mutate(rng, d, kind == Kind::PlyAscii) {
                    return x;
                }
            }
            let b = [ply::body_start(d)];
            fallback(rng, d, &b)
        }
        Kind::Usda => {
            if aware {
                if let Some(x) = text::usda_mutate(rng, d) {
                    return x;
                }
            }
            fallback(rng, d, &[])
        }
        Kind::BgeoGz | Kind::GeoGz => {
            // 3 in 4: edit the document and recompress
            if rng.chance(3, 4) {
                if let Some(mut inner) = gz::gunzip(d) {
                    let ik = if kind == Kind::BgeoGz {
                        Kind::Bgeo
                    } else {
                        Kind::Geo
                    };
                    let what = edit_once(rng, ik, &mut inner, refuse);
                    *d = gz::gzip(&inner);
                    return format!("inside gzip: {what}");
                }
            }
            gz::stream_op(rng, d)
        }
        Kind::Model => {
            if aware || rng.chance(1, 2) {
                if let Some(e) = safetensors::mutate(rng, d) {
                    if e.refuse.is_some() {
                        *refuse = e.refuse;
                    }
                    return e.desc;
                }
            }
            let b = [
                8,
                8 + u64::from_le_bytes(d.get(..8).and_then(|x| x.try_into().ok()).unwrap_or([0; 8]))
                    .min(n as u64) as usize,
            ];
            fallback(rng, d, &b)
        }
        Kind::Checkpoint => {
            // what must be refused is judged on the final file (`file_mutant`)
            if let Some(desc) = checkpoint::mutate(rng, d) {
                return desc;
            }
            fallback(rng, d, &[])
        }
        Kind::Pattern | Kind::Flags => unreachable!("no files"),
    }
}

/// The mutant `index` of `kind` under run seed `seed`.
pub fn mutant(kind: Kind, index: usize, seed: u64, seeds: &Seeds) -> Mutant {
    let mut rng = Rng::for_mutant(seed, kind.name(), index as u64);
    match kind {
        Kind::Pattern => pattern_mutant(&mut rng, index, seeds),
        Kind::Flags => flags_mutant(&mut rng, index, seeds),
        _ => file_mutant(&mut rng, kind, index, seeds),
    }
}

/// Command weights per kind (the variant index picks the command in `command_for`).
pub fn variant_weights(kind: Kind) -> &'static [u32] {
    match kind {
        Kind::VdbVolume => &[3, 4, 2, 2, 1, 1],
        Kind::VdbPoints => &[3, 2, 0, 1],
        k if k.is_cache() => &[4, 2, 1, 0],
        Kind::Model => &[3, 1, 1],
        Kind::Checkpoint => &[1],
        _ => &[],
    }
}

/// The unmutated seed `k` of `kind` through every command that reads that kind (the harness's
/// baseline: each must be a clean exit 0).
pub fn baselines(kind: Kind, k: usize, seeds: &Seeds) -> Vec<Mutant> {
    let files = seeds.files(kind);
    let Some(sf) = files.get(k) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for (v, &w) in variant_weights(kind).iter().enumerate() {
        if w == 0 {
            continue;
        }
        let mut m = command_for(v, kind, k, seeds, sf.data.clone(), &sf.data, None);
        m.seed = sf.name.clone();
        m.ops = vec![format!("none (baseline, command {v})")];
        m.index = k * 10 + v;
        out.push(m);
    }
    out
}

fn file_mutant(rng: &mut Rng, kind: Kind, index: usize, seeds: &Seeds) -> Mutant {
    let files = seeds.files(kind);
    let sf = &files[index % files.len()];
    let mut d = sf.data.clone();
    let mut ops = Vec::new();
    let mut refuse = None;
    let last = seeds.last_frame;
    if index % 8 == 7 && !matches!(kind, Kind::BgeoGz | Kind::GeoGz) {
        // a truncation sweep: boundaries of the format first, then evenly spaced offsets
        let mut b = match kind {
            Kind::VdbVolume | Kind::VdbPoints => vdb::layout(&d).boundaries(),
            Kind::Bgeo => bjson::boundaries(&d),
            Kind::PlyBin | Kind::PlyAscii => vec![ply::body_start(&d)],
            _ => Vec::new(),
        };
        let n = d.len();
        b.extend((1..16).map(|k| k * n / 16));
        b.retain(|&x| x < n);
        b.sort_unstable();
        b.dedup();
        let k = index / 8;
        let at = if b.is_empty() { 0 } else { b[k % b.len()] };
        d.truncate(at);
        ops.push(format!("truncate at {at} of {n} (sweep)"));
    } else {
        for _ in 0..n_ops(rng) {
            // an edit that changed nothing is tried again (a type swapped for itself, …)
            for attempt in 0..4 {
                let before = d.clone();
                let what = edit_once(rng, kind, &mut d, &mut refuse);
                if d != before || attempt == 3 {
                    ops.push(what);
                    break;
                }
            }
        }
    }
    if kind == Kind::Checkpoint {
        refuse = checkpoint::must_refuse(&d, last);
    }
    let forced_prior = refuse.as_deref().is_some_and(|r| r.contains("birth_prior"));
    let v = if kind == Kind::Model && forced_prior {
        1
    } else {
        rng.weighted(variant_weights(kind))
    };
    let mut m = command_for(v, kind, index, seeds, d, &sf.data, refuse);
    m.seed = sf.name.clone();
    m.ops = ops;
    m
}

/// Command `v` of those that read a file of `kind` ([`variant_weights`]); `clean` is the
/// unmutated seed (the candidate of a golden comparison).
fn command_for(
    v: usize,
    kind: Kind,
    index: usize,
    seeds: &Seeds,
    data: Vec<u8>,
    clean: &[u8],
    refuse: Option<String>,
) -> Mutant {
    let fire = seeds.fire_pattern();
    let bgeo1 = seeds.cache_frame(Kind::Bgeo, 1);
    let mut m = Mutant {
        kind,
        index,
        seed: String::new(),
        ops: Vec::new(),
        files: Vec::new(),
        keep: Vec::new(),
        args: Vec::new(),
        check: Check::None,
        verdict_codes: Vec::new(),
        refuse,
    };
    let input = format!("in.{}", kind.ext());
    let mpath = format!("{{W}}/{input}");
    match kind {
        Kind::VdbVolume => {
            m.files.push((input, data));
            match v {
                0 => {
                    m.args = s(&["inspect", &mpath, "--json"]);
                    m.check = Check::InspectJson;
                }
                1 => {
                    m.args = s(&["inspect", &mpath, "--json", "--read"]);
                    m.check = Check::InspectJson;
                }
                2 => {
                    m.args = s(&[
                        "run",
                        "--input",
                        &mpath,
                        "--output",
                        "{W}/o.bgeo",
                        "--method",
                        "physics",
                    ]);
                    m.check = Check::Run {
                        prefix: "o.".into(),
                        min: 1,
                    };
                }
                3 => {
                    m.args = s(&["run", "--input", &mpath, "--output", "{W}/o.ply"]);
                    m.check = Check::Run {
                        prefix: "o.".into(),
                        min: 1,
                    };
                }
                4 => {
                    m.args = s(&[
                        "render",
                        "--flakes",
                        &bgeo1,
                        "--fire",
                        &mpath,
                        "--out",
                        "{W}/r.png",
                        "--width",
                        "64",
                    ]);
                    m.check = Check::Render {
                        width: 64,
                        prefix: "r.".into(),
                    };
                }
                _ => {
                    // the largest voxel budget the parser takes (2^40): the densifying read itself
                    // must cope with any box (a clean allocation error under the memory cap)
                    m.args = s(&[
                        "inspect",
                        &mpath,
                        "--json",
                        "--read",
                        "--max-voxels",
                        "1099511627776",
                    ]);
                    m.check = Check::InspectJson;
                }
            }
        }
        k if k.is_cache() => {
            let tool = match k {
                Kind::PlyBin | Kind::PlyAscii => Some(Tool::PlyDump),
                Kind::Bgeo | Kind::BgeoGz | Kind::Geo | Kind::GeoGz => Some(Tool::GeoDump),
                _ => None,
            };
            match v {
                0 => {
                    m.files.push((input, data));
                    m.args = s(&["compare", &mpath, &mpath, "--json"]);
                    m.check = Check::CacheJson { tool };
                }
                1 => {
                    m.files.push((input, data));
                    m.args = s(&[
                        "render",
                        "--flakes",
                        &mpath,
                        "--out",
                        "{W}/r.png",
                        "--width",
                        "64",
                    ]);
                    m.check = Check::Render {
                        width: 64,
                        prefix: "r.".into(),
                    };
                }
                2 => {
                    // the mutant is the golden reference of the clean seed
                    let name = format!("flakes.0001.{}", k.ext());
                    m.files.push((format!("gold/{name}"), data));
                    m.files.push((format!("cand/{name}"), clean.to_vec()));
                    let cand = format!("{{W}}/cand/{name}");
                    m.args = s(&["compare", &cand, "--golden", "{W}/gold", "--json"]);
                    m.check = Check::Golden;
                    m.verdict_codes = vec![1];
                }
                _ => {
                    m.files.push((input, data));
                    m.args = s(&["inspect", &mpath, "--json"]);
                    m.check = Check::InspectJson;
                }
            }
        }
        Kind::Model => {
            m.files.push((input, data));
            if v == 1 {
                m.args = s(&[
                    "run",
                    "--input",
                    &fire,
                    "--frames",
                    "1-2",
                    "--output",
                    "{W}/o.$F4.bgeo",
                    "--model",
                    &mpath,
                    "--birth-mode",
                    "prior",
                ]);
                m.check = Check::Run {
                    prefix: "o.".into(),
                    min: 2,
                };
            } else if v == 2 {
                m.args = s(&[
                    "calibrate",
                    "--input",
                    &fire,
                    "--frames",
                    "1-2",
                    "--target-count",
                    "20",
                    "--model",
                    &mpath,
                    "--json",
                ]);
                m.check = Check::Calibrate;
            } else {
                m.args = s(&[
                    "run",
                    "--input",
                    &fire,
                    "--frames",
                    "1-2",
                    "--output",
                    "{W}/o.$F4.bgeo",
                    "--model",
                    &mpath,
                ]);
                m.check = Check::Run {
                    prefix: "o.".into(),
                    min: 2,
                };
            }
        }
        Kind::Checkpoint => {
            m.files.push(("ck/checkpoint.ffck".into(), data));
            let frames = format!("{}-{}", seeds.first_frame, seeds.last_frame);
            m.args = s(&[
                "run",
                "--input",
                &fire,
                "--frames",
                &frames,
                // relative, as the checkpoint was written (the child runs in {W})
                "--output",
                "o.$F4.bgeo",
                "--checkpoint",
                "{W}/ck",
                "--resume",
            ]);
            m.check = Check::Run {
                prefix: "o.".into(),
                min: 0,
            };
        }
        _ => unreachable!(),
    }
    m
}

/// Widths for frame-token padding: the edges of usize/u32/i32 and of what `format!` accepts.
const WIDTHS: &[&str] = &[
    "0",
    "1",
    "2",
    "4",
    "9",
    "10",
    "19",
    "20",
    "21",
    "64",
    "100",
    "255",
    "256",
    "1000",
    "4096",
    "65535",
    "65536",
    "100000",
    "2147483648",
    "4294967296",
    "18446744073709551615",
    "99999999999999999999",
];

fn token(rng: &mut Rng) -> String {
    let w = *rng.pick(WIDTHS);
    let wn: usize = w.parse().unwrap_or(usize::MAX);
    let rep = |c: char, n: usize| std::iter::repeat_n(c, n.min(100_000)).collect::<String>();
    match rng.below(14) {
        0 => format!("$F{w}"),
        1 => format!("%0{w}d"),
        2 => format!("%{w}d"),
        3 => rep('#', wn.max(1)),
        4 => rep('@', wn.max(1)),
        5 => format!("$F{w}$F{w}"),
        6 => format!("#{}", rep('#', wn.min(65536))),
        _ => (*rng.pick(&[
            "$F",
            "%d",
            "####",
            "$F4$F4",
            "%04d#",
            "$F-1",
            "$F+4",
            "%-4d",
            "%+04d",
            "%ld",
            "%x",
            "%s",
            "%n",
            "%%",
            "%",
            "$",
            "$FF4",
            "${F}",
            "$F04",
            "%04",
            "%4$d",
            "%*d",
            "é$F4",
            "$F4/x",
            "",
            "%0-4d",
            "$F0",
            "%00d",
            "\u{202e}$F4",
            "$F4.$F4",
            "%0004d",
        ]))
        .to_string(),
    }
}

fn pattern_mutant(rng: &mut Rng, index: usize, seeds: &Seeds) -> Mutant {
    let tok = token(rng);
    let fire_dir = seeds.dir.join("fire").display().to_string();
    let fire = seeds.fire_pattern();
    let bgeo = seeds.cache_pattern(Kind::Bgeo);
    let bgeo_dir = seeds.dir.join("caches").join("bgeo").display().to_string();
    let mut m = Mutant {
        kind: Kind::Pattern,
        index,
        seed: "fire.$F4.vdb".into(),
        ops: vec![format!("frame token {:?}", short(&tok))],
        files: Vec::new(),
        keep: Vec::new(),
        args: Vec::new(),
        check: Check::None,
        verdict_codes: Vec::new(),
        refuse: None,
    };
    match rng.weighted(&[3, 1, 1, 2, 1, 1, 1]) {
        0 => {
            m.args = vec![
                "inspect".into(),
                format!("{fire_dir}/fire.{tok}.vdb"),
                "--json".into(),
            ]
        }
        1 => {
            let f = *rng.pick(&[
                "9223372036854775807",
                "-9223372036854775808",
                "1-3",
                "0-4294967296x1000000000",
                "1-3x9223372036854775807",
                "-9223372036854775808--9223372036854775807",
            ]);
            m.ops.push(format!("--frames {f}"));
            m.args = vec![
                "inspect".into(),
                format!("{fire_dir}/fire.{tok}.vdb"),
                "--json".into(),
                "--missing".into(),
                "skip".into(),
                "--frames".into(),
                f.into(),
            ];
        }
        2 => {
            m.args = vec![
                "run".into(),
                "--input".into(),
                format!("{fire_dir}/fire.{tok}.vdb"),
                "--frames".into(),
                "1-1".into(),
                "--output".into(),
                "{W}/o.$F4.bgeo".into(),
            ]
        }
        3 => {
            m.args = vec![
                "run".into(),
                "--input".into(),
                fire,
                "--frames".into(),
                "1-1".into(),
                "--output".into(),
                format!("{{W}}/o.{tok}.bgeo"),
            ]
        }
        4 => {
            m.args = vec![
                "render".into(),
                "--flakes".into(),
                bgeo,
                "--frames".into(),
                "1".into(),
                "--out".into(),
                format!("{{W}}/r.{tok}.png"),
                "--width".into(),
                "32".into(),
            ]
        }
        5 => {
            m.args = vec![
                "scene".into(),
                "fireball".into(),
                "--res".into(),
                "9x17x17".into(),
                "--frames".into(),
                "1".into(),
                "--out".into(),
                format!("{{W}}/f.{tok}.vdb"),
            ]
        }
        _ => {
            m.args = vec![
                "compare".into(),
                format!("{bgeo_dir}/flakes.{tok}.bgeo"),
                bgeo,
                "--json".into(),
            ]
        }
    }
    m
}

fn short(s: &str) -> String {
    if s.chars().count() > 40 {
        let c: String = s.chars().take(12).collect();
        format!("{c}… ({} chars)", s.chars().count())
    } else {
        s.to_string()
    }
}

/// A flag, the values to try, and the values that must be refused (exit 0 with one is wrong).
struct FlagSpec {
    flag: &'static str,
    values: &'static [&'static str],
    refuse: &'static [&'static str],
}

const fn f(
    flag: &'static str,
    values: &'static [&'static str],
    refuse: &'static [&'static str],
) -> FlagSpec {
    FlagSpec {
        flag,
        values,
        refuse,
    }
}

const GLOBAL: &[FlagSpec] = &[f(
    "--threads",
    &[
        "0",
        "1",
        "3",
        "64",
        "100000",
        "4294967296",
        "18446744073709551615",
        "-1",
        "x",
    ],
    &["0", "100000", "4294967296", "18446744073709551615"],
)];

const FRAMES: &[&str] = &[
    "1-4294967296",
    "0-0",
    "-9223372036854775808-9223372036854775807",
    "1-3x0",
    "1-3x-1",
    "3-1",
    "1-100000000",
    "9223372036854775807",
    "1,1,1,1",
    "1-2x9223372036854775807",
    "1--1",
    "1-2,2-3",
];

const BBOX: &[&str] = &[
    "-2147483648,-2147483648,-2147483648,2147483647,2147483647,2147483647",
    "2147483647,0,0,2147483647,0,0",
    "-2147483648,0,0,2147483647,0,0",
    "0,0,0,2147483647,2147483647,2147483647",
    "-2147483648,-2147483648,-2147483648,-2147483648,-2147483648,-2147483648",
    "0,0,0,0,0,0",
    "-2147483648,0,0,-1,0,0",
    "0,0,0,2147483646,0,0",
];

const RUN: &[FlagSpec] = &[
    f(
        "--fps",
        &["0", "-1", "1e-45", "nan", "inf", "1e38", "-0", "0.001"],
        &["0", "-1", "1e-45", "nan", "inf", "1e38", "-0", "0.001"],
    ),
    f(
        "--time-scale",
        &["0", "-1", "nan", "inf", "1e30", "1e-30"],
        &["0", "-1", "nan", "inf", "1e30"],
    ),
    f("--frames", FRAMES, &[]),
    f(
        "--max-voxels",
        &[
            "0",
            "1",
            "100",
            "1099511627776",
            "18446744073709551615",
            "18446744073709551616",
            "-1",
        ],
        &["0", "18446744073709551615"],
    ),
    f("--bbox", BBOX, &[]),
    f(
        "--domain-padding",
        &["1e30", "nan", "inf", "-1", "1e6", "-1e30", "3e38"],
        &["nan", "inf"],
    ),
    f(
        "--domain",
        &[
            "-1e38,-1e38,-1e38,1e38,1e38,1e38",
            "0,0,0,0,0,0",
            "1,1,1,0,0,0",
            "-3e38,0,0,3e38,1,1",
        ],
        &["1,1,1,0,0,0"],
    ),
    f(
        "--substeps",
        &["0", "4294967295", "100000", "1"],
        &["0", "4294967295", "100000"],
    ),
    f(
        "--amount",
        &["nan", "-1", "2", "inf", "0"],
        &["nan", "-1", "2", "inf"],
    ),
    f(
        "--birth-threshold",
        &["0", "1", "-1", "nan", "2"],
        &["-1", "nan", "2"],
    ),
    f(
        "--max-age",
        &["0", "-1", "nan", "inf", "1e-30"],
        &["-1", "nan"],
    ),
    f(
        "--pscale",
        &["0", "-1", "nan", "1e30", "inf"],
        &["-1", "nan", "inf"],
    ),
    f(
        "--life-spread",
        &["-1", "2", "nan", "inf"],
        &["-1", "2", "nan", "inf"],
    ),
    f(
        "--seed",
        &["18446744073709551615", "18446744073709551616", "-1"],
        &[],
    ),
    f(
        "--target-count",
        &["0", "18446744073709551615", "1", "4294967296"],
        &[],
    ),
    f(
        "--time-units-per-frame",
        &["0", "-1", "1e-45", "nan", "3e38"],
        &["0", "-1", "nan"],
    ),
    f(
        "--velocity-scale",
        &["1e38", "inf", "nan", "-1e38"],
        &["inf", "nan"],
    ),
    f(
        "--temperature-scale",
        &["1e38", "-1", "nan", "inf"],
        &["nan", "inf"],
    ),
    f("--min-speed", &["nan", "-1", "inf", "1e30"], &["nan"]),
    f(
        "--up",
        &["0,0,0", "1e38,1e38,1e38", "nan,1,0", "3e38,3e38,3e38"],
        &["0,0,0"],
    ),
    f(
        "--model",
        &[
            "/dev/zero",
            "/dev/null",
            "/",
            "/proc/self/mem",
            "{W}",
            "/nonexistent",
        ],
        &[
            "/dev/zero",
            "/dev/null",
            "/",
            "/proc/self/mem",
            "{W}",
            "/nonexistent",
        ],
    ),
    f(
        "--c-drag",
        &["nan", "-1", "1e38", "inf"],
        &["nan", "-1", "inf"],
    ),
    f(
        "--heat-rate",
        &["nan", "-1", "1e38", "inf"],
        &["nan", "-1", "inf"],
    ),
];

const RENDER: &[FlagSpec] = &[
    f(
        "--width",
        &["0", "1", "16384", "16385", "100000", "4294967296", "-1"],
        &["0", "16385", "100000", "4294967296"],
    ),
    f(
        "--exposure",
        &["nan", "inf", "-1", "0", "1e38"],
        &["nan", "inf", "-1", "1e38"],
    ),
    f(
        "--fps",
        &["0", "nan", "1e-45", "-1", "inf"],
        &["0", "nan", "1e-45", "-1", "inf"],
    ),
    f(
        "--shutter",
        &["nan", "-1", "1e30", "2", "inf"],
        &["nan", "-1", "1e30", "2", "inf"],
    ),
    f(
        "--radius-scale",
        &["1e30", "nan", "-1", "inf"],
        &["1e30", "nan", "-1", "inf"],
    ),
    f(
        "--min-radius",
        &["1e30", "nan", "-1", "inf"],
        &["1e30", "nan", "-1", "inf"],
    ),
    f(
        "--bounds",
        &[
            "0,0,0,1e-30,1e30,1e-30",
            "-1e38,-1e38,-1e38,1e38,1e38,1e38",
            "0,0,0,1,1000000,1",
            "0,0,0,1e-30,1e-30,1e-30",
            "nan,0,0,1,1,1",
            "0,0,0,1000000,1,1",
        ],
        &[],
    ),
    f("--frames", FRAMES, &[]),
];

const SCENE: &[FlagSpec] = &[
    f(
        "--res",
        &[
            "0x0x0",
            "1x1x1",
            "2x2x2",
            "100000x100000x100000",
            "4294967296x1x1",
            "17x33x33x4",
            "-1x5x5",
            "9x17",
            "2000x2000x2000",
        ],
        &["0x0x0", "-1x5x5", "9x17", "17x33x33x4"],
    ),
    f(
        "--frames",
        &["0", "4294967296", "100000", "18446744073709551615"],
        &["0", "4294967296", "100000", "18446744073709551615"],
    ),
    f(
        "--fps",
        &["0", "nan", "-1", "inf"],
        &["0", "nan", "-1", "inf"],
    ),
    f(
        "--preview-frames",
        &["0", "1000000", "18446744073709551615"],
        &["1000000", "18446744073709551615"],
    ),
    f("--seed", &["18446744073709551615"], &[]),
];

const INSPECT: &[FlagSpec] = &[
    f("--frames", FRAMES, &[]),
    f(
        "--max-voxels",
        &["0", "1", "18446744073709551615"],
        &["0", "18446744073709551615"],
    ),
    f("--bbox", BBOX, &[]),
];

const COMPARE: &[FlagSpec] = &[
    f(
        "--bins",
        &["0", "1", "256", "257", "18446744073709551615"],
        &["257", "18446744073709551615"],
    ),
    f("--tolerance", &["nan", "-1", "inf"], &["nan", "-1"]),
    f("--min-overlap", &["nan", "2", "-1"], &["nan", "2", "-1"]),
    f("--max-w1", &["nan", "-1"], &["nan", "-1"]),
    f("--frames", FRAMES, &[]),
];

const TRAIN: &[FlagSpec] = &[
    f(
        "--epochs",
        &["0", "18446744073709551615"],
        &["0", "18446744073709551615"],
    ),
    f(
        "--batch",
        &["0", "1", "18446744073709551615"],
        &["0", "18446744073709551615"],
    ),
    f(
        "--max-samples",
        &["0", "18446744073709551615"],
        &["0", "18446744073709551615"],
    ),
    f(
        "--res",
        &["0x0x0", "1x1x1", "100000x100000x100000"],
        &["0x0x0"],
    ),
    f(
        "--lr-generator",
        &["nan", "-1", "inf", "1e38"],
        &["nan", "-1", "inf"],
    ),
    f(
        "--speed-bins",
        &["0", "18446744073709551615"],
        &["0", "18446744073709551615"],
    ),
    f(
        "--speed-bin-width",
        &["0", "nan", "-1"],
        &["0", "nan", "-1"],
    ),
];

fn flags_mutant(rng: &mut Rng, index: usize, seeds: &Seeds) -> Mutant {
    let fire = seeds.fire_pattern();
    let bgeo = seeds.cache_pattern(Kind::Bgeo);
    let ply = seeds.cache_pattern(Kind::PlyBin);
    let mut m = Mutant {
        kind: Kind::Flags,
        index,
        seed: String::new(),
        ops: Vec::new(),
        files: Vec::new(),
        keep: Vec::new(),
        args: Vec::new(),
        check: Check::None,
        verdict_codes: Vec::new(),
        refuse: None,
    };
    let t = rng.weighted(&[6, 2, 4, 2, 2, 2, 1, 2]);
    let (name, base, specs): (&str, Vec<String>, &[FlagSpec]) = match t {
        0 => (
            "run",
            s(&[
                "run",
                "--input",
                &fire,
                "--frames",
                "1-2",
                "--output",
                "{W}/o.$F4.bgeo",
            ]),
            RUN,
        ),
        1 => (
            "run physics",
            s(&[
                "run",
                "--input",
                &fire,
                "--frames",
                "1-2",
                "--output",
                "{W}/o.$F4.bgeo",
                "--method",
                "physics",
            ]),
            RUN,
        ),
        2 => (
            "render",
            s(&[
                "render",
                "--flakes",
                &bgeo,
                "--frames",
                "1-2",
                "--out",
                "{W}/r.$F4.png",
                "--width",
                "64",
            ]),
            RENDER,
        ),
        3 => (
            "scene",
            s(&[
                "scene",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "2",
                "--out",
                "{W}/f.$F4.vdb",
            ]),
            SCENE,
        ),
        4 => (
            "inspect",
            s(&["inspect", &fire, "--json", "--read"]),
            INSPECT,
        ),
        5 => ("compare", s(&["compare", &bgeo, &ply, "--json"]), COMPARE),
        6 => (
            "train",
            s(&[
                "train",
                "--scenes",
                "fireball",
                "--res",
                "9x17x17",
                "--frames",
                "3",
                "--epochs",
                "1",
                "--max-samples",
                "2000",
                "--batch",
                "500",
                "--out",
                "{W}/m.safetensors",
            ]),
            TRAIN,
        ),
        _ => {
            // outputs aimed at inputs: a local copy of the fire frames and of a cache
            for (k, (name, data)) in seeds.fire_frames.iter().enumerate().take(2) {
                let _ = k;
                m.files.push((format!("in/{name}"), data.clone()));
                m.keep.push(format!("in/{name}"));
            }
            let local = "{W}/in/fire.$F4.vdb";
            let which = rng.below(4);
            let (desc, args): (&str, Vec<String>) = match which {
                0 => (
                    "run --output = --input",
                    s(&[
                        "run",
                        "--input",
                        local,
                        "--frames",
                        "1-2",
                        "--output",
                        "{W}/in/fire.$F4.vdb",
                    ]),
                ),
                1 => (
                    "run --stats = an input frame",
                    s(&[
                        "run",
                        "--input",
                        local,
                        "--frames",
                        "1-2",
                        "--output",
                        "{W}/o.$F4.bgeo",
                        "--stats",
                        "{W}/in/fire.0001.vdb",
                    ]),
                ),
                2 => (
                    "scene --out = an existing input",
                    s(&[
                        "scene",
                        "fireball",
                        "--res",
                        "9x17x17",
                        "--frames",
                        "2",
                        "--out",
                        "{W}/in/fire.$F4.vdb",
                    ]),
                ),
                _ => {
                    // the plot aimed at one of the two caches compared (local copies)
                    for f in seeds.first_frame..=seeds.last_frame {
                        let name = format!("in/c.{f:04}.bgeo");
                        if let Ok(d) = std::fs::read(seeds.cache_frame(Kind::Bgeo, f)) {
                            m.files.push((name.clone(), d));
                            m.keep.push(name);
                        }
                    }
                    (
                        "compare --plot = an input",
                        s(&[
                            "compare",
                            "{W}/in/c.$F4.bgeo",
                            &bgeo,
                            "--plot",
                            &format!("{{W}}/in/c.{:04}.bgeo", seeds.first_frame),
                        ]),
                    )
                }
            };
            m.seed = "output over input".into();
            m.ops.push(desc.into());
            m.args = args;
            if which == 2 {
                // a scene rewriting frames of the same name is its job (nothing read them)
                m.keep.clear();
            } else {
                m.refuse = Some(format!("{desc}: would overwrite an input"));
            }
            return m;
        }
    };
    m.seed = name.to_string();
    m.args = base;
    m.check = match t {
        0 | 1 => Check::Run {
            prefix: "o.".into(),
            min: 1,
        },
        2 => Check::Render {
            width: 64,
            prefix: "r.".into(),
        },
        3 => Check::Scene {
            prefix: "f.".into(),
        },
        4 => Check::InspectJson,
        5 => Check::CacheJson { tool: None },
        _ => Check::None,
    };
    let k = if rng.chance(1, 4) { 2 } else { 1 };
    // the reason to refuse, per flag: a flag set twice keeps its last value
    let mut reasons: Vec<(&str, Option<String>)> = Vec::new();
    for _ in 0..k {
        let spec = if rng.chance(1, 8) {
            &GLOBAL[0]
        } else {
            rng.pick(specs)
        };
        let v = rng.pick(spec.values).to_string();
        set_flag(&mut m.args, spec.flag, &v);
        if spec.flag == "--width" {
            if let Ok(w) = v.parse::<usize>() {
                m.check = Check::Render {
                    width: w,
                    prefix: "r.".into(),
                };
            }
        }
        if spec.flag == "--frames" && matches!(m.check, Check::Run { .. }) {
            m.check = Check::Run {
                prefix: "o.".into(),
                min: 0,
            };
        }
        if matches!(spec.flag, "--birth-threshold" | "--amount" | "--model") {
            // neural only: a physics run ignores them
            if t == 1 {
                m.ops
                    .push(format!("{} {v} (ignored by physics)", spec.flag));
                continue;
            }
        }
        reasons.retain(|(f, _)| *f != spec.flag);
        reasons.push((
            spec.flag,
            spec.refuse
                .contains(&v.as_str())
                .then(|| format!("{} {v} accepted", spec.flag)),
        ));
        m.ops.push(format!("{} {}", spec.flag, short(&v)));
    }
    m.refuse = reasons.into_iter().find_map(|(_, r)| r);
    if rng.chance(1, 6) && (t == 0) {
        // the birth prior flag with the prior mode
        let v = *rng.pick(&["0", "1", "-0.5", "nan", "2"]);
        set_flag(&mut m.args, "--birth-mode", "prior");
        set_flag(&mut m.args, "--birth-prior", v);
        m.ops.push(format!("--birth-mode prior --birth-prior {v}"));
        m.refuse = Some(format!("--birth-prior {v} accepted"));
    }
    m
}

/// Set `flag` to `v` (replace its value or append it); `--flag=v` form for values starting with
/// '-' so the parser takes them as values.
fn set_flag(args: &mut Vec<String>, flag: &str, v: &str) {
    let joined = format!("{flag}={v}");
    if let Some(p) = args.iter().position(|a| a == flag) {
        args.remove(p + 1);
        args[p] = joined;
    } else if let Some(p) = args.iter().position(|a| a.starts_with(&format!("{flag}="))) {
        args[p] = joined;
    } else if flag == "--threads" {
        args.insert(0, joined);
    } else {
        args.push(joined);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_are_replaced_in_place() {
        let mut a = s(&["run", "--frames", "1-2", "--output", "x"]);
        set_flag(&mut a, "--frames", "-5");
        set_flag(&mut a, "--fps", "0");
        set_flag(&mut a, "--threads", "0");
        assert_eq!(
            a,
            s(&[
                "--threads=0",
                "run",
                "--frames=-5",
                "--output",
                "x",
                "--fps=0"
            ])
        );
    }

    #[test]
    fn kind_names_round_trip() {
        for k in Kind::ALL {
            assert_eq!(Kind::from_name(k.name()), Some(k));
        }
        assert_eq!(Kind::from_name("nope"), None);
    }
}

#[cfg(test)]
mod determinism {
    use super::*;
    use crate::seeds::SeedFile;

    fn fake_seeds() -> Seeds {
        let mut s = Seeds {
            dir: "/nonexistent/seeds".into(),
            first_frame: 1,
            last_frame: 3,
            ..Default::default()
        };
        let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n012345678901234567890123".to_vec();
        let geo =
            br#"["fileversion","19.5","pointcount",2,"attributes",[["P",[1,2,3,4,5,6]]]]"#.to_vec();
        let usda =
            b"#usda 1.0\ndef Points \"f\" {\n point3f[] points = [(1, 2, 3), (4, 5, 6)]\n}\n"
                .to_vec();
        let ck = crate::formats::checkpoint::tests::tiny(1);
        let vdb: Vec<u8> = [
            &0x5644_4220i64.to_le_bytes()[..],
            &224u32.to_le_bytes(),
            &[0u8; 64],
        ]
        .concat();
        for (k, d) in [
            (Kind::VdbVolume, vdb.clone()),
            (Kind::VdbPoints, vdb),
            (Kind::Bgeo, b"\x7fNSJb[\x11\x03]".to_vec()),
            (
                Kind::BgeoGz,
                crate::formats::gz::gzip(b"\x7fNSJb[\x11\x03]"),
            ),
            (Kind::Geo, geo.clone()),
            (Kind::GeoGz, crate::formats::gz::gzip(&geo)),
            (Kind::PlyBin, ply.clone()),
            (Kind::PlyAscii, ply),
            (Kind::Usda, usda),
            (Kind::Model, b"\x02\0\0\0\0\0\0\0{}".to_vec()),
            (Kind::Checkpoint, ck),
        ] {
            s.by_kind.insert(
                k,
                vec![SeedFile {
                    name: format!("fake {}", k.name()),
                    data: d,
                }],
            );
        }
        s.fire_frames = vec![
            ("fire.0001.vdb".into(), vec![1, 2, 3]),
            ("fire.0002.vdb".into(), vec![4, 5]),
        ];
        s
    }

    #[test]
    fn same_seed_same_mutants_other_seed_others() {
        let s = fake_seeds();
        for k in Kind::ALL {
            let mut differ = 0;
            for i in 0..40 {
                let a = mutant(k, i, 7, &s);
                let b = mutant(k, i, 7, &s);
                assert_eq!(
                    (&a.files, &a.args, &a.ops),
                    (&b.files, &b.args, &b.ops),
                    "{} {i}",
                    k.name()
                );
                let c = mutant(k, i, 8, &s);
                differ += (a.files != c.files || a.args != c.args) as usize;
                if k.has_files() {
                    assert!(!a.files.is_empty(), "{} {i}", k.name());
                }
                assert!(!a.args.is_empty());
            }
            assert!(
                differ > 10,
                "{}: seeds 7 and 8 give the same mutants ({differ}/40 differ)",
                k.name()
            );
        }
    }
}
