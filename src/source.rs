//! Where a fire cache comes from, and what its numbers mean.
//!
//! A [`Source`] is a solver's conventions: grid names, the velocity unit, the temperature range and
//! the up axis. `auto` recognises the source from the file metadata (`creator` strings, the
//! `fireflakes_*` keys of the built-in scenes) and the grids (Blender's `color_r`/`react`/staggered
//! `velocity`, mantaflow's staggered `vel` with `heat`), and whatever the conventions leave open it
//! **measures from the data**:
//!
//! - **velocity scale**: the factor `s` (voxels moved per frame per stored velocity unit) for which
//!   semi-Lagrangian advection of density and heat of frame `t` by `s·u` best predicts frame `t+1`
//!   (least squares with a free gain and offset per field, so decay and sources do not bias it; a
//!   1-D search over `log s` on four frame pairs around two thirds of the run, on a grid of at
//!   most 48 voxels per axis; the backtrace follows the velocity interpolated in time in substeps
//!   of at most one voxel; the 10 % worst-fitting active voxels are trimmed);
//! - **temperature scale**: the 95th percentile of the temperature over burning voxels, mapped onto
//!   the built-in solver's value ([`REFERENCE_TEMPERATURE`]).
//!
//! Explicit flags always win; when they contradict the measurement by more than 3× the detection
//! carries a warning (an error with `strict`). [`resolve_spec`] applies a detection to a
//! [`RunSpec`]; [`detect`] alone is what `inspect` prints.

use crate::error::{Error, Result, Subject};
use crate::field::{FireFrame, IndexBox};
use crate::input::{FireInput, FrameFile, Units};
use crate::pipeline::{velocity_factor, VelocityUnit};
use crate::session::RunSpec;
use crate::vdb::{self, GridInfo, GridNames};
use fireflakes_base::choice::Choice;
use serde::{Deserialize, Serialize};

/// The solver that wrote a fire cache.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Source {
    /// Recognise the source from metadata and grids; measure what stays open.
    #[default]
    Auto,
    Houdini,
    Blender,
    Mantaflow,
    Embergen,
    /// `fireflakes scene` sequences (and anything in the tool's own units).
    Fireflakes,
}

fireflakes_base::choices!(Source {
    Auto = "auto": "recognise the source from file metadata and grids; measure the velocity and temperature scales from the data",
    Houdini = "houdini": "Houdini Pyro: density, temperature, vel in world units per second, Y up",
    Blender = "blender": "Blender (mantaflow inside): density, temperature/heat, staggered velocity in cells per time unit (scale measured), Z up",
    Mantaflow = "mantaflow": "mantaflow: density, heat, staggered vel in cells per time unit (time units per frame measured), Y up",
    Embergen = "embergen": "EmberGen: density, temperature, vel in world units per second, Y up",
    Fireflakes = "fireflakes": "the tool's own scenes: world units per second, temperature as is, Y up",
});

pub use crate::cache::UpAxis;

/// The built-in solver's temperature at the statistic [`detect`] measures (95th percentile over
/// burning voxels): the median over the six `fireflakes scene` presets (measured 1.78..2.12,
/// median 1.82, at 32×64×32, 12 frames, frames 6-10; docs/caches.md "Sources"). The neural model
/// was trained on these scenes, so a source's burning range is mapped onto this value.
pub const REFERENCE_TEMPERATURE: f32 = 1.82;

/// What the user fixed explicitly (everything else comes from the source or the data).
#[derive(Clone, Debug, PartialEq)]
pub struct Given {
    pub velocity_unit: Option<VelocityUnit>,
    pub time_units_per_frame: Option<f32>,
    pub velocity_scale: Option<f32>,
    pub temperature_scale: Option<f32>,
    pub fps: Option<f32>,
    /// The physics method's up direction was given (`--up`).
    pub up_direction: bool,
    /// Grid names the user put first (before the source's and the defaults).
    pub names: GridNames,
}

impl Default for Given {
    /// Nothing given (no grid names either).
    fn default() -> Self {
        Given {
            velocity_unit: None,
            time_units_per_frame: None,
            velocity_scale: None,
            temperature_scale: None,
            fps: None,
            up_direction: false,
            names: GridNames {
                density: vec![],
                temperature: vec![],
                vel: vec![],
                flame: vec![],
                fuel: vec![],
            },
        }
    }
}

/// A request to detect the source before a run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SourceRequest {
    pub source: Source,
    pub given: Given,
    /// A contradiction between flags and data is an error instead of a warning.
    pub strict: bool,
}

/// The velocity scale measured from the data.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MeasuredVelocity {
    /// Voxels moved per frame per stored velocity unit.
    pub voxels_per_frame_per_unit: f64,
    /// Residual of the best fit over the residual without motion (0: perfect, 1: motion explains
    /// nothing).
    pub fit: f64,
    /// The frame pairs used.
    pub pairs: Vec<[i64; 2]>,
}

/// The temperature statistic measured from the data.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MeasuredTemperature {
    /// 95th percentile of the stored temperature over burning voxels.
    pub p95_burning: f32,
    pub reference: f32,
    /// Burning voxels counted.
    pub voxels: usize,
}

/// Where one resolved value came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Origin {
    Flag,
    Metadata,
    Source,
    Measured,
    Default,
}

/// The detected source and the units a run uses.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Detection {
    /// What was asked for (`auto` or a preset).
    #[serde(serialize_with = "ser_name")]
    pub requested: Source,
    /// The recognised source (`None`: not recognised).
    #[serde(serialize_with = "ser_opt_name")]
    pub source: Option<Source>,
    /// Why: the metadata or grids that identified it.
    pub evidence: String,
    #[serde(serialize_with = "ser_name")]
    pub velocity_unit: VelocityUnit,
    pub time_units_per_frame: f32,
    pub velocity_scale: f32,
    pub temperature_scale: f32,
    pub fps: f32,
    #[serde(serialize_with = "ser_name")]
    pub up_axis: UpAxis,
    /// Origin of velocity (unit and factors), temperature scale, fps and up axis.
    pub origin: Origins,
    pub measured_velocity: Option<MeasuredVelocity>,
    pub measured_temperature: Option<MeasuredTemperature>,
    /// Voxels per frame per stored unit implied by the resolved units.
    pub implied_voxels_per_frame_per_unit: f64,
    pub warnings: Vec<String>,
    /// Grid names in the order they are tried.
    #[serde(skip)]
    pub names: GridNames,
}

/// Where each resolved value came from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Origins {
    pub velocity: Origin,
    pub temperature_scale: Origin,
    pub fps: Origin,
    pub up_axis: Origin,
}

fn ser_name<S: serde::Serializer, T: Choice>(v: &T, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(v.name())
}

fn ser_opt_name<S: serde::Serializer>(
    v: &Option<Source>,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    match v {
        Some(v) => s.serialize_str(v.name()),
        None => s.serialize_str("unrecognised"),
    }
}

/// A source's fixed conventions.
struct Preset {
    unit: VelocityUnit,
    /// `Some`: the source's temperature is used as is with this factor; `None`: measured.
    temperature_scale: Option<f32>,
    up: UpAxis,
    density: &'static [&'static str],
    temperature: &'static [&'static str],
    vel: &'static [&'static str],
}

fn preset(s: Option<Source>) -> Preset {
    let p = |unit, temperature_scale, up, density, temperature, vel| Preset {
        unit,
        temperature_scale,
        up,
        density,
        temperature,
        vel,
    };
    use VelocityUnit::*;
    match s {
        Some(Source::Houdini) => p(
            WorldPerSecond,
            Some(1.0),
            UpAxis::Y,
            &["density"],
            &["temperature"],
            &["vel"],
        ),
        Some(Source::Blender) => p(
            VoxelsPerTimeUnit,
            None,
            UpAxis::Z,
            &["density"],
            &["temperature", "heat"],
            &["velocity", "vel"],
        ),
        Some(Source::Mantaflow) => p(
            VoxelsPerTimeUnit,
            None,
            UpAxis::Y,
            &["density"],
            &["heat"],
            &["vel"],
        ),
        Some(Source::Embergen) => p(
            WorldPerSecond,
            None,
            UpAxis::Y,
            &["density"],
            &["temperature", "heat"],
            &["vel", "velocity"],
        ),
        Some(Source::Fireflakes) => p(
            WorldPerSecond,
            Some(1.0),
            UpAxis::Y,
            &["density"],
            &["temperature"],
            &["vel"],
        ),
        Some(Source::Auto) | None => p(WorldPerSecond, None, UpAxis::Y, &[], &[], &[]),
    }
}

/// Recognise the source of a file from its metadata and grids.
pub fn recognise(meta: &[(String, String)], grids: &[GridInfo]) -> (Option<Source>, String) {
    let get = |k: &str| meta.iter().find(|(n, _)| n == k).map(|(_, v)| v.as_str());
    let creator = get("creator").unwrap_or("");
    let lc = creator.to_ascii_lowercase();
    if meta.iter().any(|(n, _)| n.starts_with("fireflakes_")) || lc.starts_with("fireflakes") {
        return (
            Some(Source::Fireflakes),
            "fireflakes_* file metadata".into(),
        );
    }
    for (needle, s) in [
        ("houdini", Source::Houdini),
        ("blender", Source::Blender),
        ("embergen", Source::Embergen),
        ("jangafx", Source::Embergen),
        ("mantaflow", Source::Mantaflow),
    ] {
        if lc.contains(needle) {
            return (Some(s), format!("creator {creator:?}"));
        }
    }
    let has = |n: &str| grids.iter().any(|g| g.name == n);
    let staggered = |n: &str| grids.iter().any(|g| g.name == n && g.class == "staggered");
    if has("color_r") || has("react") || staggered("velocity") {
        let which: Vec<&str> = ["color_r", "react", "velocity"]
            .into_iter()
            .filter(|n| has(n))
            .collect();
        return (
            Some(Source::Blender),
            format!("Blender grid names ({})", which.join(", ")),
        );
    }
    if staggered("vel") && has("heat") && !has("temperature") {
        return (
            Some(Source::Mantaflow),
            "staggered vel and heat grids, no creator metadata".into(),
        );
    }
    if !creator.is_empty() {
        return (None, format!("creator {creator:?} (unknown)"));
    }
    (None, "no metadata that names a solver".into())
}

fn merged(lists: &[&[String]]) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for l in lists {
        for s in l.iter() {
            if !s.is_empty() && !v.contains(s) {
                v.push(s.clone());
            }
        }
    }
    v
}

fn names_for(p: &Preset, user: &GridNames) -> GridNames {
    let d = GridNames::default();
    let own = |l: &[&str]| l.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    GridNames {
        density: merged(&[&user.density, &own(p.density), &d.density]),
        temperature: merged(&[&user.temperature, &own(p.temperature), &d.temperature]),
        vel: merged(&[&user.vel, &own(p.vel), &d.vel]),
        flame: merged(&[&user.flame, &d.flame]),
        fuel: merged(&[&user.fuel, &d.fuel]),
    }
}

/// What [`measure`] learns from the files: the recognised source, its grid names, the fps and
/// the measured velocity and temperature. [`decide`] turns it into a [`Detection`] for the flags of
/// a request; the measurement depends only on the request's `source` and grid names.
#[derive(Clone, Debug)]
pub struct Measurement {
    pattern: String,
    source: Option<Source>,
    evidence: String,
    names: GridNames,
    meta_fps: Option<f32>,
    voxel_size: f64,
    pub velocity: Option<MeasuredVelocity>,
    pub temperature: Option<MeasuredTemperature>,
}

/// Detect the source of `input` (its frames `frames`) and resolve the units (see the module docs):
/// [`measure`], then [`decide`].
pub fn detect(input: &FireInput, frames: &[FrameFile], req: &SourceRequest) -> Result<Detection> {
    decide(&measure(input, frames, req)?, req)
}

/// Read the first frame's metadata and grids, recognise the source (or take `req.source`) and
/// measure the velocity and temperature scales on a few frames (see the module docs).
pub fn measure(
    input: &FireInput,
    frames: &[FrameFile],
    req: &SourceRequest,
) -> Result<Measurement> {
    let Some(first) = frames.first() else {
        return Err(Error::invalid(
            Subject::named(format!("input {}", input.pattern)),
            "no frames to detect the source from",
        ));
    };
    let meta = vdb::file_metadata(&first.path)?;
    let grids = vdb::list_grids(&first.path)?;
    let (source, evidence) = match req.source {
        Source::Auto => recognise(&meta, &grids),
        s => (Some(s), "--source".to_string()),
    };
    let p = preset(source);
    let g = &req.given;
    let names = names_for(&p, &g.names);
    // fps: flag, then the input's fireflakes_fps, then 24
    let meta_fps = meta
        .iter()
        .find(|(k, _)| k == "fireflakes_fps")
        .and_then(|(_, v)| v.trim().parse::<f32>().ok())
        .filter(|v| v.is_finite() && *v > 0.0);
    let fps = g.fps.or(meta_fps).unwrap_or(24.0);
    let mut probe = input.clone();
    probe.names = names.clone();
    probe.fps = fps;
    let samples = read_samples(&probe, frames)?;
    Ok(Measurement {
        pattern: input.pattern.clone(),
        source,
        evidence,
        names,
        meta_fps,
        voxel_size: samples.as_ref().map_or(1.0, |s| s.voxel_size),
        velocity: samples.as_ref().and_then(measure_velocity),
        temperature: samples.as_ref().and_then(measure_temperature),
    })
}

/// Resolve the units of a run from a [`measure`]ment and the flags of `req` (`req.source` and its
/// grid names must be those the measurement was made with).
pub fn decide(m: &Measurement, req: &SourceRequest) -> Result<Detection> {
    let source = m.source;
    let evidence = m.evidence.clone();
    let names = m.names.clone();
    let p = preset(source);
    let g = &req.given;
    let (fps, fps_origin) = match (g.fps, m.meta_fps) {
        (Some(f), _) => (f, Origin::Flag),
        (None, Some(f)) => (f, Origin::Metadata),
        (None, None) => (24.0, Origin::Default),
    };
    let measured_velocity = m.velocity.clone();
    let measured_temperature = m.temperature.clone();
    let h = m.voxel_size;

    // velocity: flags, then the source's unit with the measured magnitude
    let unit = g.velocity_unit.unwrap_or(p.unit);
    let s_meas = measured_velocity
        .as_ref()
        .filter(|m| m.fit < 0.9)
        .map(|m| m.voxels_per_frame_per_unit);
    let source_fixes_magnitude = matches!(
        source,
        Some(Source::Houdini) | Some(Source::Fireflakes) | Some(Source::Embergen)
    );
    let any_velocity_flag =
        g.velocity_unit.is_some() || g.time_units_per_frame.is_some() || g.velocity_scale.is_some();
    let mut tupf = g.time_units_per_frame.unwrap_or(1.0);
    let mut vscale = g.velocity_scale.unwrap_or(1.0);
    let mut velocity_origin = if any_velocity_flag {
        Origin::Flag
    } else if source.is_some() {
        Origin::Source
    } else {
        Origin::Default
    };
    // the magnitude the source leaves open is measured, unless a velocity flag was given (then
    // the flags are the user's word, and a contradiction is only warned about)
    if let (Some(s), false, false) = (s_meas, source_fixes_magnitude, any_velocity_flag) {
        let base = velocity_factor(unit, h, fps, 1.0, 1.0) as f64 / (h * fps as f64);
        let v = round3(s / base);
        match unit {
            VelocityUnit::VoxelsPerTimeUnit => tupf = v,
            _ => vscale = v,
        }
        velocity_origin = Origin::Measured;
    }
    let implied = velocity_factor(unit, h, fps, tupf, vscale) as f64 / (h * fps as f64);

    // temperature
    let (temperature_scale, t_origin) = match (g.temperature_scale, p.temperature_scale) {
        (Some(t), _) => (t, Origin::Flag),
        (None, Some(t)) => (t, Origin::Source),
        (None, None) => match &measured_temperature {
            Some(m) => (
                round3(m.reference as f64 / m.p95_burning as f64),
                Origin::Measured,
            ),
            None => (1.0, Origin::Default),
        },
    };
    let up_axis = p.up;
    let up_origin = if source.is_some() {
        Origin::Source
    } else {
        Origin::Default
    };

    let mut warnings = Vec::new();
    if let Some(s) = s_meas {
        let r = s / implied;
        if !(1.0 / 3.0..=3.0).contains(&r) {
            warnings.push(format!(
                "the fire moves {} voxels per frame per stored velocity unit, but the velocity units give {} ({:.2}× off): check --velocity-unit/--time-units-per-frame/--velocity-scale (or --source)",
                fmt3(s),
                fmt3(implied),
                r
            ));
        }
    }
    if let Some(m) = &measured_temperature {
        let t = m.p95_burning * temperature_scale;
        let r = t / m.reference;
        if !(1.0 / 3.0..=3.0).contains(&r) {
            warnings.push(format!(
                "burning voxels reach temperature {} after --temperature-scale {} where the tool expects about {} ({:.2}× off): check --temperature-scale (or --source)",
                fmt3(t as f64),
                fmt3(temperature_scale as f64),
                m.reference,
                r
            ));
        }
    }
    let d = Detection {
        requested: req.source,
        source,
        evidence,
        velocity_unit: unit,
        time_units_per_frame: tupf,
        velocity_scale: vscale,
        temperature_scale,
        fps,
        up_axis,
        origin: Origins {
            velocity: velocity_origin,
            temperature_scale: t_origin,
            fps: fps_origin,
            up_axis: up_origin,
        },
        measured_velocity,
        measured_temperature,
        implied_voxels_per_frame_per_unit: implied,
        warnings,
        names,
    };
    if req.strict && !d.warnings.is_empty() {
        return Err(Error::invalid(
            Subject::named(format!("input {}", m.pattern)),
            format!(
                "the data contradicts the units (strict): {}",
                d.warnings.join("; ")
            ),
        ));
    }
    Ok(d)
}

fn round3(v: f64) -> f32 {
    if v == 0.0 || !v.is_finite() {
        return v as f32;
    }
    let e = v.abs().log10().floor() as i32 - 2;
    let q = 10f64.powi(e);
    ((v / q).round() * q) as f32
}

fn fmt3(v: f64) -> String {
    format!("{}", round3(v))
}

impl Detection {
    /// The units a reader applies.
    pub fn units(&self) -> Units {
        Units {
            velocity_unit: self.velocity_unit,
            time_units_per_frame: self.time_units_per_frame,
            velocity_scale: self.velocity_scale,
        }
    }

    /// One line for the terminal: source, why, units and their origins.
    pub fn line(&self) -> String {
        let o = |o: Origin| match o {
            Origin::Flag => "flag",
            Origin::Metadata => "metadata",
            Origin::Source => "source",
            Origin::Measured => "measured",
            Origin::Default => "default",
        };
        let src = self.source.map_or("unrecognised", |s| s.name());
        let vel = match self.velocity_unit {
            VelocityUnit::VoxelsPerTimeUnit => format!(
                "voxels-per-time-unit × {} time units/frame{}",
                self.time_units_per_frame,
                if self.velocity_scale != 1.0 {
                    format!(" × {}", self.velocity_scale)
                } else {
                    String::new()
                }
            ),
            u => {
                if self.velocity_scale != 1.0 {
                    format!("{} × {}", u.name(), self.velocity_scale)
                } else {
                    u.name().to_string()
                }
            }
        };
        let mv = match &self.measured_velocity {
            Some(m) => format!(
                ", moves {} voxels/frame per unit (fit {:.2})",
                fmt3(m.voxels_per_frame_per_unit),
                m.fit
            ),
            None => String::new(),
        };
        format!(
            "source {src} ({}): velocity {vel} ({}{mv}), temperature × {} ({}), fps {} ({}), up {} ({})",
            self.evidence,
            o(self.origin.velocity),
            self.temperature_scale,
            o(self.origin.temperature_scale),
            self.fps,
            o(self.origin.fps),
            self.up_axis.name(),
            o(self.origin.up_axis),
        )
    }
}

/// Detect the source for a run and apply it: grid names, units, temperature scale, fps (the run's
/// too), and the physics up direction when not given. Does nothing without a request.
pub fn resolve_spec(spec: &mut RunSpec, frames: &[FrameFile]) -> Result<()> {
    let Some(req) = spec.input.source.clone() else {
        return Ok(());
    };
    let d = detect(&spec.input, frames, &req)?;
    spec.input.names = d.names.clone();
    spec.input.units = d.units();
    spec.input.policy.temperature_scale = d.temperature_scale;
    spec.input.fps = d.fps;
    spec.params.fps = d.fps;
    if !req.given.up_direction {
        spec.motion.up = d.up_axis.vector();
    }
    spec.input.detection = Some(d);
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// measurement

/// Consecutive frames read for the measurement (four pairs).
const MEASURE_FRAMES: usize = 5;

/// Raw frames (stored units, no scales) on a common coarse grid.
struct Samples {
    /// Consecutive pairs: (a, b, frame step).
    pairs: Vec<(Coarse, Coarse, i64, [i64; 2])>,
    /// Flame / temperature of the frames read, for the temperature statistic.
    burning: Vec<f32>,
    voxel_size: f64,
    /// Largest coarse speed per unit (substep count of the backtrace).
    max_speed: f64,
}

/// One frame averaged onto blocks of `k` voxels over a fixed box.
#[derive(Clone)]
struct Coarse {
    dims: [usize; 3],
    density: Vec<f32>,
    temperature: Vec<f32>,
    /// Velocity in coarse voxels per stored unit.
    vel: [Vec<f32>; 3],
}

fn coarse(f: &FireFrame, bx: &IndexBox, k: usize) -> Coarse {
    let d = bx.dims();
    let cd = [d[0].div_ceil(k), d[1].div_ceil(k), d[2].div_ceil(k)];
    let n = cd[0] * cd[1] * cd[2];
    let mut c = Coarse {
        dims: cd,
        density: vec![0.0; n],
        temperature: vec![0.0; n],
        vel: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
    };
    let mut cnt = vec![0u32; n];
    let fd = f.dims.as_array();
    let clean = |v: f32| if v.is_finite() { v } else { 0.0 };
    for kz in 0..fd[2] {
        for j in 0..fd[1] {
            for i in 0..fd[0] {
                let g = [
                    f.bbox.min[0] as i64 + i as i64,
                    f.bbox.min[1] as i64 + j as i64,
                    f.bbox.min[2] as i64 + kz as i64,
                ];
                let l = [0, 1, 2].map(|a| g[a] - bx.min[a] as i64);
                if (0..3).any(|a| l[a] < 0 || l[a] >= d[a] as i64) {
                    continue;
                }
                let ci = [0, 1, 2].map(|a| l[a] as usize / k);
                let ci = ci[0] + cd[0] * (ci[1] + cd[1] * ci[2]);
                let fi = f.dims.idx(i, j, kz);
                c.density[ci] += clean(f.density[fi]);
                c.temperature[ci] += clean(f.temperature[fi]);
                for a in 0..3 {
                    c.vel[a][ci] += clean(f.vel[a][fi]);
                }
                cnt[ci] += 1;
            }
        }
    }
    let kk = (k * k * k) as f32;
    for ci in 0..n {
        c.density[ci] /= kk;
        c.temperature[ci] /= kk;
        if cnt[ci] > 0 {
            for a in 0..3 {
                c.vel[a][ci] /= cnt[ci] as f32 * k as f32;
            }
        }
    }
    c
}

/// The frames to measure on: up to five consecutive frames around two thirds of the run (or the
/// frame after a one-frame run, when it is on disk).
fn read_samples(input: &FireInput, frames: &[FrameFile]) -> Result<Option<Samples>> {
    let mut list: Vec<FrameFile> = frames.to_vec();
    list.dedup_by(|a, b| a.path == b.path);
    if list.len() == 1 {
        if let Ok(seq) = input.sequence() {
            if !seq.is_single() {
                let f = list[0].frame + 1;
                let p = seq.path_for(f);
                if p.is_file() {
                    list.push(FrameFile { frame: f, path: p });
                }
            }
        }
    }
    if list.len() < 2 {
        return Ok(None);
    }
    // up to MEASURE_FRAMES consecutive frames around two thirds of the run (the fire is
    // developed there, and the sequence usually goes on)
    let want = MEASURE_FRAMES.min(list.len());
    let centre = (list.len() * 2) / 3;
    let start = centre.saturating_sub(want / 2).min(list.len() - want);
    let chosen: Vec<&FrameFile> = list[start..start + want].iter().collect();
    let mut raw = Vec::new();
    for f in &chosen {
        // a frame that cannot be read ends the sample: the run reports it when it gets there
        // (after writing the frames before it), so the measurement must not fail first
        let Ok(mut fire) = vdb::read_frame(&f.path, &input.read_options(f.frame)) else {
            break;
        };
        fire.frame = f.frame;
        raw.push(fire);
    }
    if raw.len() < 2 {
        return Ok(None);
    }
    let voxel_size = raw[0].voxel_size();
    let mut burning = Vec::new();
    for f in &raw {
        burning_temperatures(f, &mut burning);
    }
    let mut pairs = Vec::new();
    for w in raw.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let step = b.frame - a.frame;
        if step <= 0 || a.transform != b.transform {
            continue;
        }
        let bx = a.bbox.union(&b.bbox);
        let d = bx.dims();
        let k = d.iter().copied().max().unwrap_or(1).div_ceil(48).max(1);
        let (ca, cb) = (coarse(a, &bx, k), coarse(b, &bx, k));
        pairs.push((ca, cb, step, [a.frame, b.frame]));
    }
    if pairs.is_empty() {
        return Ok(None);
    }
    let mut max_speed = 0f64;
    for (a, b, _, _) in &pairs {
        for c in [a, b] {
            for i in 0..c.density.len() {
                let v = (c.vel[0][i].powi(2) + c.vel[1][i].powi(2) + c.vel[2][i].powi(2)).sqrt();
                if v.is_finite() {
                    max_speed = max_speed.max(v as f64);
                }
            }
        }
    }
    Ok(Some(Samples {
        pairs,
        burning,
        voxel_size,
        max_speed,
    }))
}

/// Temperatures of the burning voxels of `f`: flame ≥ 10 % of its maximum when there is a flame
/// grid, else temperature ≥ 25 % of its maximum.
fn burning_temperatures(f: &FireFrame, out: &mut Vec<f32>) {
    let max = |g: &[f32]| {
        g.iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0f32, f32::max)
    };
    match &f.flame {
        Some(fl) if max(fl) > 0.0 => {
            let t = 0.1 * max(fl);
            out.extend(
                fl.iter()
                    .zip(&f.temperature)
                    .filter(|(q, tt)| **q >= t && tt.is_finite())
                    .map(|(_, tt)| *tt),
            );
        }
        _ => {
            let t = 0.25 * max(&f.temperature);
            if t > 0.0 {
                out.extend(f.temperature.iter().copied().filter(|v| *v >= t));
            }
        }
    }
}

fn measure_temperature(s: &Samples) -> Option<MeasuredTemperature> {
    let mut v = s.burning.clone();
    if v.len() < 8 {
        return None;
    }
    v.sort_by(f32::total_cmp);
    let p = v[((v.len() - 1) as f64 * 0.95).round() as usize];
    if !(p.is_finite() && p > 0.0) {
        return None;
    }
    Some(MeasuredTemperature {
        p95_burning: p,
        reference: REFERENCE_TEMPERATURE,
        voxels: v.len(),
    })
}

/// Trilinear sample of a coarse grid at a continuous index (0 outside).
fn sample(g: &[f32], d: [usize; 3], q: [f32; 3]) -> f32 {
    let mut i0 = [0i64; 3];
    let mut w = [0f32; 3];
    for a in 0..3 {
        let f = q[a].floor();
        i0[a] = f as i64;
        w[a] = q[a] - f;
    }
    let mut s = 0.0;
    for c in 0..8 {
        let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
        let mut wt = 1.0;
        let mut idx = [0usize; 3];
        let mut inside = true;
        for a in 0..3 {
            let ii = i0[a] + o[a] as i64;
            if ii < 0 || ii >= d[a] as i64 {
                inside = false;
                break;
            }
            idx[a] = ii as usize;
            wt *= if o[a] == 1 { w[a] } else { 1.0 - w[a] };
        }
        if inside {
            s += wt * g[idx[0] + d[0] * (idx[1] + d[1] * idx[2])];
        }
    }
    s
}

/// Least-squares affine fit `y ≈ α·p + β` over `idx`: (α, β).
fn affine(p: &[f32], y: &[f32], idx: &[usize]) -> Option<(f64, f64)> {
    let n = idx.len() as f64;
    let (mut sp, mut sy, mut spp, mut spy) = (0.0, 0.0, 0.0, 0.0);
    for &i in idx {
        let (p, y) = (p[i] as f64, y[i] as f64);
        sp += p;
        sy += y;
        spp += p * p;
        spy += p * y;
    }
    let var = spp - sp * sp / n;
    if n < 2.0 || var <= 0.0 {
        return None;
    }
    let alpha = (spy - sp * sy / n) / var;
    Some((alpha, (sy - alpha * sp) / n))
}

/// Residual of the best affine fit `b ≈ α·pred + β`, trimmed: the 10 % worst-fitting voxels of
/// the active ones (where `a` or `b` is non-zero) are left out and the fit repeated, so local
/// sources (inflow, burning) that no advection predicts do not pull the scale towards zero. The
/// sum is divided by `b`'s total variance (1: nothing explained).
fn fit_residual(pred: &[f32], b: &[f32], active: &[usize]) -> f64 {
    let all: Vec<usize> = (0..b.len()).collect();
    let mean = b.iter().map(|&v| v as f64).sum::<f64>() / b.len().max(1) as f64;
    let sst: f64 = b.iter().map(|&v| (v as f64 - mean).powi(2)).sum();
    if sst <= 0.0 {
        return 1.0;
    }
    let Some((al, be)) = affine(pred, b, &all) else {
        return 1.0;
    };
    let r = |i: usize, al: f64, be: f64| (b[i] as f64 - al * pred[i] as f64 - be).powi(2);
    let drop = active.len() / 10;
    let mut worst: Vec<(f64, usize)> = active.iter().map(|&i| (r(i, al, be), i)).collect();
    let mut keep = vec![true; b.len()];
    if drop > 0 {
        let k = worst.len() - drop;
        worst.select_nth_unstable_by(k, |x, y| x.0.total_cmp(&y.0));
        for &(_, i) in &worst[k..] {
            keep[i] = false;
        }
    }
    let kept: Vec<usize> = (0..b.len()).filter(|&i| keep[i]).collect();
    let Some((al, be)) = affine(pred, b, &kept) else {
        return 1.0;
    };
    let sse: f64 = kept.iter().map(|&i| r(i, al, be)).sum();
    (sse / sst).clamp(0.0, 1.0)
}

/// Sum over pairs and fields of the fit residual after advecting frame a by `scale` voxels per
/// frame per unit. The backtrace from each voxel of frame b runs in substeps of at most one voxel
/// through the velocity interpolated in time between both frames (b's at the start, a's at the
/// end), so accelerating and curved flow is followed rather than extrapolated from one point.
fn objective(s: &Samples, scale: f64) -> f64 {
    let mut total = 0.0;
    let mut pred = Vec::new();
    for (a, b, step, _) in &s.pairs {
        let d = a.dims;
        let disp = (scale * *step as f64) as f32;
        let n = ((disp as f64 * s.max_speed).ceil() as usize).clamp(1, 16);
        let h = disp / n as f32;
        pred.clear();
        pred.resize(2 * a.density.len(), 0.0);
        for z in 0..d[2] {
            for y in 0..d[1] {
                for x in 0..d[0] {
                    let i = x + d[0] * (y + d[1] * z);
                    let mut q = [x as f32, y as f32, z as f32];
                    for k in 0..n {
                        // time from b (τ = 1) back to a (τ = 0), velocity at the substep's middle
                        let tau = 1.0 - (k as f32 + 0.5) / n as f32;
                        for ax in 0..3 {
                            let ua = sample(&a.vel[ax], d, q);
                            let ub = sample(&b.vel[ax], d, q);
                            q[ax] -= h * ((1.0 - tau) * ua + tau * ub);
                        }
                    }
                    pred[i] = sample(&a.density, d, q);
                    pred[a.density.len() + i] = sample(&a.temperature, d, q);
                }
            }
        }
        let m = a.density.len();
        let act = |x: &[f32], y: &[f32]| -> Vec<usize> {
            (0..m).filter(|&i| x[i] != 0.0 || y[i] != 0.0).collect()
        };
        total += fit_residual(&pred[..m], &b.density, &act(&a.density, &b.density));
        total += fit_residual(
            &pred[m..],
            &b.temperature,
            &act(&a.temperature, &b.temperature),
        );
    }
    total
}

fn measure_velocity(s: &Samples) -> Option<MeasuredVelocity> {
    // speeds (coarse voxels per unit) where something is
    let mut sp: Vec<f32> = Vec::new();
    for (a, _, _, _) in &s.pairs {
        for i in 0..a.density.len() {
            if a.density[i] > 0.0 || a.temperature[i] > 0.0 {
                let v = (a.vel[0][i].powi(2) + a.vel[1][i].powi(2) + a.vel[2][i].powi(2)).sqrt();
                if v.is_finite() {
                    sp.push(v);
                }
            }
        }
    }
    if sp.len() < 8 {
        return None;
    }
    sp.sort_by(f32::total_cmp);
    let u99 = sp[((sp.len() - 1) as f64 * 0.99).round() as usize] as f64;
    if !(u99 > 0.0 && u99.is_finite()) {
        return None;
    }
    // coarse displacement of the fast voxels from 0.01 to 12 coarse voxels per frame
    let (lo, hi) = ((0.01 / u99).ln(), (12.0 / u99).ln());
    let n = 48;
    let xs: Vec<f64> = (0..=n)
        .map(|i| lo + (hi - lo) * i as f64 / n as f64)
        .collect();
    let ys: Vec<f64> = xs.iter().map(|&x| objective(s, x.exp())).collect();
    let best = (0..ys.len())
        .min_by(|&i, &j| ys[i].total_cmp(&ys[j]))
        .expect("non-empty");
    // golden section between the neighbours
    let (mut a, mut b) = (xs[best.saturating_sub(1)], xs[(best + 1).min(n)]);
    let g = 0.618_033_988_75;
    let mut c = b - g * (b - a);
    let mut dd = a + g * (b - a);
    let (mut fc, mut fd) = (objective(s, c.exp()), objective(s, dd.exp()));
    for _ in 0..20 {
        if fc < fd {
            b = dd;
            dd = c;
            fd = fc;
            c = b - g * (b - a);
            fc = objective(s, c.exp());
        } else {
            a = c;
            c = dd;
            fc = fd;
            dd = a + g * (b - a);
            fd = objective(s, dd.exp());
        }
    }
    let x = 0.5 * (a + b);
    let fbest = objective(s, x.exp());
    let f0 = objective(s, 0.0);
    let fit = if f0 > 0.0 { fbest / f0 } else { 1.0 };
    // the coarse grid's voxels are k fine voxels; the velocity was divided by k, so the scale is
    // already in fine voxels per frame per unit
    Some(MeasuredVelocity {
        voxels_per_frame_per_unit: x.exp(),
        fit,
        pairs: s.pairs.iter().map(|p| p.3).collect(),
    })
}
