//! `fireflakes inspect PATH_OR_PATTERN [--json] [--frames ...]`: a table per file and a sequence
//! summary. Every grid is read in full (sparse, in C++) for its min/max, which is also what
//! validates the file: a missing, empty, truncated or corrupt file is an error (exit 2).

use super::choice::choice;
use super::gridargs::GridArgs;
use super::value;
use fireflakes::sequence::{gaps, parse_frames, Missing, Sequence};
use fireflakes::source::{Given, Source, SourceRequest};
use fireflakes::vdb::{self, GridInfo, GridStats, Roles};
use std::path::Path;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// A .vdb file or a frame pattern (`fire_####.vdb`, `fire.$F4.vdb`, `fire.%04d.vdb`, `fire.@.vdb`).
    #[arg(value_name = "PATH_OR_PATTERN")]
    pub path: String,
    /// Print JSON instead of tables (docs/json.md, fireflakes.inspect/1).
    #[arg(long)]
    pub json: bool,
    /// Frames to inspect, default every frame on disk. Syntax: A-B (inclusive), A-BxS (every S-th
    /// frame from A), single frames and lists A,B,C-D, negative frames -5--1.
    #[arg(long, value_parser = value::frame_list, value_name = "LIST", allow_hyphen_values = true)]
    pub frames: Option<String>,
    /// What to do with requested frames that are not on disk.
    #[arg(long, value_parser = choice::<Missing>(), default_value = "error")]
    pub missing: Missing,
    /// Also densify each file as the pipeline would (`read_frame` with the grid flags) and report
    /// the fire-frame box; fails like the pipeline would (missing grids, voxel budget, transforms).
    #[arg(long)]
    pub read: bool,
    /// Which solver wrote the input (`auto`: recognise it and measure the units); the detected
    /// source and units are printed after the files.
    #[arg(long, value_parser = choice::<Source>(), default_value = "auto")]
    pub source: Source,
    #[command(flatten)]
    pub grids: GridArgs,
}

#[derive(serde::Serialize)]
struct FrameSummary {
    bbox: fireflakes::field::IndexBox,
    dims: [usize; 3],
    voxels: u64,
    voxel_size: [f64; 3],
    origin: [f64; 3],
    has_flame: bool,
    has_fuel: bool,
}

#[derive(serde::Serialize)]
struct GridRow {
    #[serde(flatten)]
    info: GridInfo,
    stats: GridStats,
}

#[derive(serde::Serialize)]
struct FileReport {
    frame: i64,
    path: String,
    bytes: u64,
    metadata: Vec<(String, String)>,
    grids: Vec<GridRow>,
    roles: Roles,
    #[serde(skip_serializing_if = "Option::is_none")]
    fire_frame: Option<FrameSummary>,
    /// The attributes of the points grid (name, OpenVDB value type) when the file holds one.
    #[serde(skip_serializing_if = "Option::is_none")]
    point_attributes: Option<Vec<PointAttribute>>,
}

#[derive(serde::Serialize)]
struct PointAttribute {
    name: String,
    #[serde(rename = "type")]
    value_type: String,
}

fn inspect_file(path: &Path, frame: i64, a: &InspectArgs) -> fireflakes::Result<FileReport> {
    let stats = vdb::file_stats(path)?;
    let metadata = vdb::file_metadata(path)?;
    let bytes = std::fs::metadata(path)
        .map_err(|e| fireflakes::Error::io(path, e))?
        .len();
    let infos: Vec<GridInfo> = stats.iter().map(|(g, _)| g.clone()).collect();
    let roles = vdb::roles(&infos, &a.grids.names());
    let fire_frame = if a.read {
        let f = vdb::read_frame(path, &a.grids.read_options(frame))?;
        Some(FrameSummary {
            bbox: f.bbox,
            dims: f.dims.as_array(),
            voxels: f.bbox.voxel_count(),
            voxel_size: f.transform.voxel_size,
            origin: f.transform.origin,
            has_flame: f.flame.is_some(),
            has_fuel: f.fuel.is_some(),
        })
    } else {
        None
    };
    let point_attributes = if infos.iter().any(|g| g.value_type == "points") {
        Some(
            vdb::point_attributes(path)?
                .into_iter()
                .map(|(name, value_type)| PointAttribute { name, value_type })
                .collect(),
        )
    } else {
        None
    };
    Ok(FileReport {
        point_attributes,
        fire_frame,
        frame,
        path: path.display().to_string(),
        bytes,
        metadata,
        grids: stats
            .into_iter()
            .map(|(info, stats)| GridRow { info, stats })
            .collect(),
        roles,
    })
}

fn fmt_num(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e-3 && v.abs() < 1e5 {
        format!("{v:.6}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    } else {
        format!("{v:.4e}")
    }
}

fn fmt_vals(v: &[f64]) -> String {
    match v.len() {
        0 => "-".into(),
        1 => fmt_num(v[0]),
        _ => format!(
            "({})",
            v.iter().map(|&x| fmt_num(x)).collect::<Vec<_>>().join(",")
        ),
    }
}

fn print_table(r: &FileReport) {
    println!("{}  (frame {}, {} bytes)", r.path, r.frame, r.bytes);
    let header = [
        "grid",
        "type",
        "class",
        "voxel size",
        "active",
        "bbox",
        "half",
        "min",
        "max",
    ];
    let mut rows: Vec<[String; 9]> = vec![header.map(String::from)];
    for g in &r.grids {
        let i = &g.info;
        let vs = if i.voxel_size[0] == i.voxel_size[1] && i.voxel_size[1] == i.voxel_size[2] {
            fmt_num(i.voxel_size[0])
        } else {
            fmt_vals(&i.voxel_size)
        };
        let active = match i.point_count {
            Some(p) => format!("{p} pts"),
            None => i.active_voxels.to_string(),
        };
        let bbox = match i.bbox {
            Some(b) => format!(
                "[{},{},{}]..[{},{},{}]",
                b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]
            ),
            None => "empty".into(),
        };
        let mut min = fmt_vals(&g.stats.min);
        if g.stats.nonfinite > 0 {
            min = format!("{min} ({} NaN/Inf)", g.stats.nonfinite);
        }
        rows.push([
            i.name.clone(),
            i.value_type.clone(),
            i.class.clone(),
            vs,
            active,
            bbox,
            if i.saved_as_half { "yes" } else { "no" }.into(),
            min,
            fmt_vals(&g.stats.max),
        ]);
    }
    let mut w = [0usize; 9];
    for row in &rows {
        for (c, cell) in row.iter().enumerate() {
            w[c] = w[c].max(cell.chars().count());
        }
    }
    for row in &rows {
        let line: Vec<String> = row
            .iter()
            .enumerate()
            .map(|(c, cell)| format!("{cell:<width$}", width = w[c]))
            .collect();
        println!("  {}", line.join("  ").trim_end());
    }
    let t = r.grids.first().map(|g| g.info.transform);
    if let Some(t) = t {
        let off: Vec<String> = (0..3).map(|a| fmt_num(t[a][3])).collect();
        println!("  origin (index 0 centre): ({})", off.join(", "));
    }
    let ro = &r.roles;
    let show = |o: &Option<String>| o.clone().unwrap_or_else(|| "-".into());
    println!(
        "  roles: density={} temperature={} vel={}{} flame={} fuel={}",
        show(&ro.density),
        show(&ro.temperature),
        show(&ro.vel),
        if ro.vel_staggered { " (staggered)" } else { "" },
        show(&ro.flame),
        show(&ro.fuel)
    );
    if let Some(f) = &r.fire_frame {
        let b = f.bbox;
        println!(
            "  fire frame: box [{},{},{}]..[{},{},{}] = {}x{}x{} = {} voxels{}{}",
            b.min[0],
            b.min[1],
            b.min[2],
            b.max[0],
            b.max[1],
            b.max[2],
            f.dims[0],
            f.dims[1],
            f.dims[2],
            f.voxels,
            if f.has_flame { ", flame" } else { "" },
            if f.has_fuel { ", fuel" } else { "" }
        );
    }
    if let Some(pa) = &r.point_attributes {
        let a: Vec<String> = pa
            .iter()
            .map(|a| format!("{} ({})", a.name, a.value_type))
            .collect();
        println!("  point attributes: {}", a.join(", "));
    }
    if !r.metadata.is_empty() {
        let m: Vec<String> = r.metadata.iter().map(|(k, v)| format!("{k}={v}")).collect();
        println!("  file metadata: {}", m.join(" "));
    }
}

/// A sorted frame list as ranges: `1-3,7,9-10`.
pub fn fmt_ranges(frames: &[i64]) -> String {
    let mut out = Vec::new();
    let mut i = 0;
    while i < frames.len() {
        let mut j = i;
        while j + 1 < frames.len() && frames[j + 1] == frames[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            frames[i].to_string()
        } else {
            format!("{}-{}", frames[i], frames[j])
        });
        i = j + 1;
    }
    out.join(",")
}

pub fn run(a: &InspectArgs) -> anyhow::Result<ExitCode> {
    // a flake cache is no VDB file ("magic number 0x88b1f"): say what reads it
    if let Ok(f) = fireflakes::cache::format_for(Path::new(&a.path)) {
        if f != fireflakes::cache::Format::Vdb {
            return Err(fireflakes::Error::not_supported(
                Path::new(&a.path),
                format!(
                    "inspect lists the grids of .vdb files; this is a .{} flake cache (`fireflakes compare FILE FILE --json` reads it and prints its counts, `render --flakes FILE` draws it)",
                    f.extension()
                ),
            )
            .into());
        }
    }
    let seq = Sequence::parse(&a.path)?;
    let wanted = a.frames.as_deref().map(parse_frames).transpose()?;
    let sources = seq.resolve(wanted.as_deref(), a.missing)?;
    if sources.is_empty() {
        anyhow::bail!("{}: no file matches this pattern", a.path);
    }
    let on_disk = if seq.is_single() {
        vec![]
    } else {
        seq.discover()?
    };
    let mut reports = Vec::new();
    let mut failures: Vec<String> = Vec::new();
    for s in &sources {
        match inspect_file(&s.path, s.frame, a) {
            Ok(r) => {
                if !a.json {
                    print_table(&r);
                    if let Some(h) = s.held_from {
                        println!("  (frame {} held from frame {h})", s.frame);
                    }
                    println!();
                }
                reports.push(r);
            }
            Err(e) => {
                let e = anyhow::Error::new(e);
                eprintln!("fireflakes: error: {}", super::describe(&e));
                if let Some(h) = super::hint(&e) {
                    eprintln!("fireflakes: hint: {h}");
                }
                failures.push(super::describe(&e));
            }
        }
    }
    let frames: Vec<i64> = sources.iter().map(|s| s.frame).collect();
    let gap_list = gaps(&on_disk);
    // the source and units a run would use (fire files only)
    let fire = !reports.is_empty()
        && reports
            .iter()
            .all(|r| r.roles.density.is_some() && r.roles.vel.is_some());
    let detection = if fire && failures.is_empty() {
        let mut input = fireflakes::input::FireInput::new(a.path.clone());
        input.frames = wanted.clone();
        input.missing = a.missing;
        input.names = a.grids.names();
        input.bbox = a.grids.bbox;
        input.max_voxels = a.grids.max_voxels;
        let req = SourceRequest {
            source: a.source,
            strict: false,
            given: Given {
                names: a.grids.user_names(),
                ..Given::default()
            },
        };
        let files: Vec<fireflakes::input::FrameFile> = sources
            .iter()
            .map(|s| fireflakes::input::FrameFile {
                frame: s.frame,
                path: s.path.clone(),
            })
            .collect();
        Some(fireflakes::source::detect(&input, &files, &req).map_err(|e| e.to_string()))
    } else {
        None
    };
    if a.json {
        let v = serde_json::json!({
            "schema": "fireflakes.inspect/1",
            "pattern": a.path,
            "single_file": seq.is_single(),
            "frames_on_disk": on_disk,
            "gaps": gap_list,
            "files": reports,
            "errors": failures,
            "source": match &detection {
                Some(Ok(d)) => serde_json::to_value(d)?,
                Some(Err(e)) => serde_json::json!({ "error": e }),
                None => serde_json::Value::Null,
            },
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        match &detection {
            Some(Ok(d)) => {
                println!("{}", d.line());
                for w in &d.warnings {
                    println!("warning: {w}");
                }
            }
            Some(Err(e)) => println!("source: not detected ({e})"),
            None => {}
        }
    }
    if !a.json && !seq.is_single() {
        println!(
            "sequence {}: {} frame(s) on disk ({}), inspected {} ({})",
            a.path,
            on_disk.len(),
            fmt_ranges(&on_disk),
            frames.len(),
            fmt_ranges(&frames)
        );
        if gap_list.is_empty() {
            println!("gaps: none");
        } else {
            let g: Vec<String> = gap_list
                .iter()
                .map(|(x, y)| {
                    if x == y {
                        x.to_string()
                    } else {
                        format!("{x}-{y}")
                    }
                })
                .collect();
            println!("gaps: {}", g.join(","));
        }
    }
    if !failures.is_empty() {
        anyhow::bail!(
            "{} of {} file(s) could not be read; first: {}",
            failures.len(),
            sources.len(),
            failures[0]
        );
    }
    Ok(ExitCode::SUCCESS)
}
