//! Seed files, made by the real binary at harness start (so they are what today's tool writes)
//! plus the repository's valid fixtures and the shared Houdini reference files:
//!
//! - fire: `scene fireball --res 17x33x33 --frames 3` (and `--half-vel`), the mantaflow fixtures,
//!   and, when `/usr/bin/python3` has pyopenvdb, two valid files whose active voxels sit at the
//!   ±2³¹ index edges;
//! - caches: `run` on that fire sequence to every cache format (`--ply-ascii`, `--with-cd`
//!   variants), VDB points included;
//! - checkpoint: `run --frames 1-2 --checkpoint DIR` (the resumed run is frames 1-3);
//! - models: the repository's `models/default.safetensors` (the embedded one) and a tiny model
//!   from `fireflakes train`.

use crate::formats::checkpoint;
use crate::kinds::Kind;
use crate::runner::{self, Limits, Status};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Clone, Debug)]
pub struct SeedFile {
    pub name: String,
    pub data: Vec<u8>,
}

#[derive(Clone, Debug, Default)]
pub struct Seeds {
    pub dir: PathBuf,
    pub by_kind: BTreeMap<Kind, Vec<SeedFile>>,
    /// The fire frames (file name, bytes) of `fire/`.
    pub fire_frames: Vec<(String, Vec<u8>)>,
    pub first_frame: i64,
    pub last_frame: i64,
    /// How each seed was made (command lines), for the report.
    pub made_by: Vec<String>,
    /// Things that could not be made (said in the report).
    pub notes: Vec<String>,
}

impl Seeds {
    pub fn files(&self, k: Kind) -> &[SeedFile] {
        self.by_kind.get(&k).map_or(&[], |v| v.as_slice())
    }

    pub fn fire_pattern(&self) -> String {
        self.dir
            .join("fire")
            .join("fire.$F4.vdb")
            .display()
            .to_string()
    }

    pub fn cache_pattern(&self, k: Kind) -> String {
        self.dir
            .join("caches")
            .join(k.name())
            .join(format!("flakes.$F4.{}", k.ext()))
            .display()
            .to_string()
    }

    pub fn cache_frame(&self, k: Kind, f: i64) -> String {
        self.dir
            .join("caches")
            .join(k.name())
            .join(format!("flakes.{f:04}.{}", k.ext()))
            .display()
            .to_string()
    }

    fn add(&mut self, k: Kind, name: impl Into<String>, path: &Path) -> Result<(), String> {
        let data = std::fs::read(path).map_err(|e| format!("seed {}: {e}", path.display()))?;
        self.by_kind.entry(k).or_default().push(SeedFile {
            name: name.into(),
            data,
        });
        Ok(())
    }
}

const SEED_LIMITS: Limits = Limits {
    mem_cap: 8 << 30,
    timeout: Duration::from_secs(900),
};

fn run_ok(
    binary: &Path,
    args: &[String],
    cwd: &Path,
    made_by: &mut Vec<String>,
) -> Result<(), String> {
    made_by.push(format!("fireflakes {}", args.join(" ")));
    let r = runner::run(binary, args, cwd, SEED_LIMITS)
        .map_err(|e| format!("cannot run {}: {e}", binary.display()))?;
    if r.status != Status::Exited(0) {
        return Err(format!(
            "seed command failed ({:?}): fireflakes {}\n{}",
            r.status,
            args.join(" "),
            String::from_utf8_lossy(&r.stderr)
        ));
    }
    Ok(())
}

fn a(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// A valid VDB whose density/temperature/vel voxels sit at index `lo` and `hi` on the x axis.
const EDGE_SCRIPT: &str = r#"
import sys
import pyopenvdb as vdb
lo, hi, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
grids = []
for name in ("density", "temperature"):
    g = vdb.FloatGrid()
    g.name = name
    a = g.getAccessor()
    a.setValueOn((lo, 0, 0), 1.0)
    a.setValueOn((hi, 0, 0), 1.0)
    g.transform = vdb.createLinearTransform(voxelSize=0.1)
    grids.append(g)
v = vdb.Vec3SGrid()
v.name = "vel"
a = v.getAccessor()
a.setValueOn((lo, 0, 0), (0.0, 1.0, 0.0))
a.setValueOn((hi, 0, 0), (0.0, 1.0, 0.0))
v.transform = vdb.createLinearTransform(voxelSize=0.1)
grids.append(v)
vdb.write(out, grids=grids)
"#;

/// Make every seed under `dir` (created; existing content is replaced).
pub fn make(
    binary: &Path,
    dir: &Path,
    repo: Option<&Path>,
    shared: Option<&Path>,
) -> Result<Seeds, String> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let dir = dir.canonicalize().map_err(|e| e.to_string())?;
    let mut s = Seeds {
        dir: dir.clone(),
        first_frame: 1,
        last_frame: 3,
        ..Default::default()
    };
    let mut made = Vec::new();
    let fire = s.fire_pattern();
    let d = |p: &str| dir.join(p).display().to_string();
    run_ok(
        binary,
        &a(&[
            "scene", "fireball", "--res", "17x33x33", "--frames", "3", "--out", &fire,
        ]),
        &dir,
        &mut made,
    )?;
    let half = d("fire_half/fire.$F4.vdb");
    run_ok(
        binary,
        &a(&[
            "scene",
            "fireball",
            "--res",
            "17x33x33",
            "--frames",
            "3",
            "--half-vel",
            "--seed",
            "1",
            "--out",
            &half,
        ]),
        &dir,
        &mut made,
    )?;
    for f in 1..=3 {
        let name = format!("fire.{f:04}.vdb");
        let p = dir.join("fire").join(&name);
        s.add(Kind::VdbVolume, format!("fire/{name}"), &p)?;
        s.fire_frames
            .push((name, std::fs::read(&p).map_err(|e| e.to_string())?));
    }
    s.add(
        Kind::VdbVolume,
        "fire_half/fire.0003.vdb",
        &dir.join("fire_half/fire.0003.vdb"),
    )?;
    if let Some(r) = repo {
        for f in ["fire_0001.vdb", "fire_0008.vdb"] {
            let p = r.join("fixtures/valid/mantaflow").join(f);
            if p.exists() {
                s.add(Kind::VdbVolume, format!("fixtures/valid/mantaflow/{f}"), &p)?;
            } else {
                s.notes.push(format!("{} missing: not a seed", p.display()));
            }
        }
    }
    // valid files at the ±2³¹ edges (pyopenvdb from Debian's python3-openvdb)
    let py = Path::new("/usr/bin/python3");
    let have_pyopenvdb = py.exists()
        && std::process::Command::new(py)
            .args(["-c", "import pyopenvdb"])
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|st| st.success());
    if have_pyopenvdb {
        std::fs::create_dir_all(dir.join("edge")).map_err(|e| e.to_string())?;
        for (name, lo, hi) in [
            (
                "edge/x_near_pm2p31.vdb",
                i32::MIN as i64 + 1,
                i32::MAX as i64 - 1,
            ),
            ("edge/x_full_i32.vdb", i32::MIN as i64, i32::MAX as i64),
        ] {
            let out = dir.join(name);
            made.push(format!(
                "/usr/bin/python3 (pyopenvdb) voxels at x={lo} and x={hi} → {name}"
            ));
            let st = std::process::Command::new(py)
                .args(["-c", EDGE_SCRIPT, &lo.to_string(), &hi.to_string()])
                .arg(&out)
                .status()
                .map_err(|e| e.to_string())?;
            if st.success() {
                s.add(Kind::VdbVolume, name, &out)?;
            } else {
                s.notes.push(format!("pyopenvdb could not write {name}"));
            }
        }
    } else {
        s.notes.push(
            "/usr/bin/python3 has no pyopenvdb (Debian python3-openvdb): no ±2^31-edge VDB seeds"
                .into(),
        );
    }
    // caches in every format
    let formats: &[(Kind, &str, &[&str])] = &[
        (Kind::Bgeo, "bgeo", &[]),
        (Kind::BgeoGz, "bgeo-gz", &[]),
        (Kind::Geo, "geo", &[]),
        (Kind::GeoGz, "geo-gz", &[]),
        (Kind::PlyBin, "ply-bin", &[]),
        (Kind::PlyAscii, "ply-ascii", &["--ply-ascii"]),
        (Kind::Usda, "usda", &[]),
        (Kind::VdbPoints, "vdb-points", &[]),
        (Kind::PlyBin, "ply-bin-cd", &["--with-cd"]),
        (Kind::Geo, "geo-cd", &["--with-cd"]),
        (Kind::Usda, "usda-cd", &["--with-cd"]),
        (Kind::Bgeo, "bgeo-cd", &["--with-cd"]),
    ];
    for (k, sub, extra) in formats {
        let out = dir
            .join("caches")
            .join(sub)
            .join(format!("flakes.$F4.{}", k.ext()))
            .display()
            .to_string();
        let mut args = a(&["run", "--input", &fire, "--output", &out]);
        args.extend(extra.iter().map(|x| x.to_string()));
        run_ok(binary, &args, &dir, &mut made)?;
        for f in [2, 3] {
            let name = format!("caches/{sub}/flakes.{f:04}.{}", k.ext());
            s.add(*k, name.clone(), &dir.join(&name))?;
        }
    }
    if let Some(sh) = shared {
        let h = sh.join("reference/houdini");
        for (f, k) in [
            ("box.bgeo", Kind::Bgeo),
            ("boxattr.bgeo", Kind::Bgeo),
            ("box.geo", Kind::Geo),
        ] {
            let p = h.join(f);
            if p.exists() {
                s.add(k, format!("shared/reference/houdini/{f}"), &p)?;
                let data = std::fs::read(&p).map_err(|e| e.to_string())?;
                let gzk = if k == Kind::Bgeo {
                    Kind::BgeoGz
                } else {
                    Kind::GeoGz
                };
                s.by_kind.entry(gzk).or_default().push(SeedFile {
                    name: format!("shared/reference/houdini/{f} (gzipped)"),
                    data: crate::formats::gz::gzip(&data),
                });
            }
        }
    } else {
        s.notes
            .push("no shared/ folder: the Houdini reference files are not seeds".into());
    }
    // checkpoint after frame 2 of 1-3; the output pattern is relative (run in ckout/), because a
    // resume must write the same pattern and each mutant resumes in its own work directory
    let ck = d("ck");
    let ckout_dir = dir.join("ckout");
    std::fs::create_dir_all(&ckout_dir).map_err(|e| format!("{}: {e}", ckout_dir.display()))?;
    let ckout = "o.$F4.bgeo".to_string();
    run_ok(
        binary,
        &a(&[
            "run",
            "--input",
            &fire,
            "--frames",
            "1-2",
            "--output",
            &ckout,
            "--checkpoint",
            &ck,
        ]),
        &ckout_dir,
        &mut made,
    )?;
    let ck_seed = dir.join("ck/checkpoint.ffck");
    s.add(
        Kind::Checkpoint,
        "ck/checkpoint.ffck (after frame 2)",
        &ck_seed,
    )?;
    // the format-aware edits (forged checkpoints) need the layout: a seed this crate cannot lay
    // out would leave only raw edits, quietly
    let ck_data = s.files(Kind::Checkpoint).last().map(|f| &f.data);
    if ck_data.and_then(|d| checkpoint::layout(d)).is_none() {
        return Err(format!(
            "seed {}: the binary's checkpoint is not laid out as crates/fuzz/src/formats/checkpoint.rs reads it (a new version or column type?): no forged checkpoint could be made; update its layout",
            ck_seed.display()
        ));
    }
    // models
    if let Some(r) = repo {
        let p = r.join("models/default.safetensors");
        if p.exists() {
            s.add(Kind::Model, "models/default.safetensors", &p)?;
        } else {
            s.notes.push(format!("{} missing", p.display()));
        }
    }
    let tiny = d("model/tiny.safetensors");
    std::fs::create_dir_all(dir.join("model")).map_err(|e| e.to_string())?;
    match run_ok(
        binary,
        &a(&[
            "train",
            "--scenes",
            "fireball",
            "--res",
            "9x17x17",
            "--frames",
            "4",
            "--epochs",
            "2",
            "--max-samples",
            "4000",
            "--batch",
            "1000",
            "--out",
            &tiny,
        ]),
        &dir,
        &mut made,
    ) {
        Ok(()) => s.add(
            Kind::Model,
            "model/tiny.safetensors (train)",
            Path::new(&tiny),
        )?,
        Err(e) => s.notes.push(format!(
            "no trained seed model: {}",
            e.lines().next().unwrap_or("")
        )),
    }
    if s.files(Kind::Model).is_empty() {
        return Err("no model seed (models/default.safetensors not found and train failed)".into());
    }
    s.made_by = made;
    Ok(s)
}
