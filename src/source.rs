//! Where a fire cache comes from, and what its numbers mean.
//!
//! A [`Source`] is a solver's conventions: grid names, the velocity unit, the temperature range and
//! the up axis. `auto` recognises the source from the file metadata (`creator` strings, the
//! `fireflakes_*` keys of the built-in scenes) and the grids (Blender's `color_r`/`react`/staggered
//! `velocity`, mantaflow's staggered `vel` with `heat`), and whatever the conventions leave open it
//! **measures from the data**:
//!
//! - **velocity scale**: the factor `s` (voxels moved per frame per stored velocity unit) of the
//!   transport equation `∂q/∂t = −s·u·∇q − k·q + c` for density and heat over centred triples of
//!   seven consecutive frames around two thirds of the run (`∂q/∂t` by centred differences in time,
//!   the advection term over the displacement `±s·u` of one frame at the middle frame, iterated to
//!   its fixed point; a decay rate `k` and source `c` per field; Tukey-weighted least squares so
//!   sources and boundaries do not bias it), on a grid of at most 64 voxels per axis coarsened until
//!   the fire moves at most about one voxel per frame (see `measure_velocity`);
//! - **temperature scale**: the 95th percentile of the temperature over burning voxels, mapped onto
//!   the built-in solver's value ([`REFERENCE_TEMPERATURE`]).
//!
//! Explicit flags always win; when they contradict the measurement by more than 3× the detection
//! carries a warning (an error with `strict`). [`resolve_spec`] applies a detection to a
//! [`RunSpec`]; [`detect`] alone is what `inspect` prints.

use crate::error::{Error, Result, Subject};
use crate::field::{FireFrame, IndexBox, Transform};
use crate::input::{FireInput, FrameFile, Units};
use crate::pipeline::{velocity_factor, VelocityUnit};
use crate::session::RunSpec;
use crate::vdb::{self, GridInfo, GridNames};
use fireflakes_base::choice::Choice;
use rayon::prelude::*;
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
    /// The frames used (consecutive centred triples of them).
    pub frames: Vec<i64>,
    /// The factor (1, 2, 4 or 8) by which the starting grid (at most 64 voxels per axis) was
    /// coarsened so the fire moves at most about a voxel per frame.
    pub coarsened: u32,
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

impl Measurement {
    /// The head's measurement completed by the frames' samples (none: nothing measured).
    fn measured(mut self, samples: Option<&Samples>) -> Measurement {
        self.voxel_size = samples.map_or(1.0, |s| s.voxel_size);
        self.velocity = samples.and_then(measure_velocity);
        self.temperature = samples.and_then(measure_temperature);
        self
    }
}

/// Read the first frame's metadata and grids, recognise the source (or take `req.source`) and
/// measure the velocity and temperature scales on a few frames (see the module docs).
pub fn measure(
    input: &FireInput,
    frames: &[FrameFile],
    req: &SourceRequest,
) -> Result<Measurement> {
    let (m, probe) = measure_head(input, frames, req)?;
    let samples = read_samples(&probe, frames)?;
    Ok(m.measured(samples.as_ref()))
}

/// [`measure`] up to the frames: the source, its grid names, the fps; and the input to read the
/// measured frames with.
fn measure_head(
    input: &FireInput,
    frames: &[FrameFile],
    req: &SourceRequest,
) -> Result<(Measurement, FireInput)> {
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
    let m = Measurement {
        pattern: input.pattern.clone(),
        source,
        evidence,
        names,
        meta_fps,
        voxel_size: 1.0,
        velocity: None,
        temperature: None,
    };
    Ok((m, probe))
}

/// Whether [`decide`] uses the measured values for the units of `req` with `source` (else they
/// only feed the warnings): the magnitude of a source that leaves it open and no velocity flag,
/// or a temperature scale neither a flag nor the source gives.
fn units_need_measurement(source: Option<Source>, req: &SourceRequest) -> bool {
    let g = &req.given;
    let temperature = given_temperature_scale(source, g).is_some();
    !(source_fixes_magnitude(source) || any_velocity_flag(g)) || !temperature
}

/// The temperature scale the flag or the source gives (the measurement gives it otherwise); one
/// rule for [`decide`] and [`units_need_measurement`].
fn given_temperature_scale(source: Option<Source>, g: &Given) -> Option<(f32, Origin)> {
    match (g.temperature_scale, preset(source).temperature_scale) {
        (Some(t), _) => Some((t, Origin::Flag)),
        (None, Some(t)) => Some((t, Origin::Source)),
        (None, None) => None,
    }
}

/// The sources whose velocities are world units per second as stored (no magnitude to measure);
/// one rule for [`decide`] and [`units_need_measurement`].
fn source_fixes_magnitude(source: Option<Source>) -> bool {
    matches!(
        source,
        Some(Source::Houdini) | Some(Source::Fireflakes) | Some(Source::Embergen)
    )
}

/// A velocity flag was given (the flags are then the user's word on the magnitude); one rule for
/// [`decide`] and [`units_need_measurement`].
fn any_velocity_flag(g: &Given) -> bool {
    g.velocity_unit.is_some() || g.time_units_per_frame.is_some() || g.velocity_scale.is_some()
}

/// What a run takes from a detection (the input's units, temperature scale, fps, up axis and grid
/// names): a deferred measurement must end with the values the run used.
fn run_units(d: &Detection) -> (Units, f32, f32, UpAxis, GridNames) {
    (
        d.units(),
        d.temperature_scale,
        d.fps,
        d.up_axis,
        d.names.clone(),
    )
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
    let source_fixes_magnitude = source_fixes_magnitude(source);
    let any_velocity_flag = any_velocity_flag(g);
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
    let (temperature_scale, t_origin) = match given_temperature_scale(source, g) {
        Some(given) => given,
        None => match &measured_temperature {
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
///
/// The measurement reads the whole sequence on disk, not only `frames` (the frames this run or
/// chunk asked for): every chunk of a job and a resumed run then measure the same units, and a
/// checkpoint written by one chunk matches the next.
pub fn resolve_spec(spec: &mut RunSpec, frames: &[FrameFile]) -> Result<()> {
    resolve(spec, frames, false).map(|_| ())
}

/// [`resolve_spec`], leaving the measurement to the run when the units do not depend on it (see
/// [`Deferred`]): `spec` then holds the detection without the measured values and warnings, which
/// [`Deferred::finish`] gives after the run.
pub fn resolve_spec_deferring(
    spec: &mut RunSpec,
    frames: &[FrameFile],
) -> Result<Option<Deferred>> {
    resolve(spec, frames, true)
}

fn resolve(spec: &mut RunSpec, frames: &[FrameFile], defer: bool) -> Result<Option<Deferred>> {
    let Some(req) = spec.input.source.clone() else {
        return Ok(None);
    };
    let whole = FireInput {
        frames: None,
        ..spec.input.clone()
    }
    .resolve()
    .unwrap_or_else(|_| frames.to_vec());
    let (mut m, probe) = measure_head(&spec.input, &whole, &req)?;
    let mut deferred = None;
    let d = if defer && !req.strict && !units_need_measurement(m.source, &req) {
        // the detection without the measurement: the same units (decide uses the measured values
        // only for what units_need_measurement names)
        let window = measure_window(&probe, &whole);
        let plan = window.as_ref().and_then(|w| StreamPlan::new(&probe, w));
        // the voxel size the measurement will report (the first measured frame's)
        if let Some(p) = &plan {
            let v = p.heads[0].1.voxel_size;
            m.voxel_size = (v[0] * v[1] * v[2]).cbrt();
        }
        let d = decide(&m, &req)?;
        deferred = Some(Deferred {
            req: req.clone(),
            used: run_units(&d),
            m,
            probe,
            window,
            plan,
            iso: vdb::isolated_validation(),
            measured: None,
        });
        d
    } else {
        let samples = read_samples(&probe, &whole)?;
        decide(&m.measured(samples.as_ref()), &req)?
    };
    spec.input.names = d.names.clone();
    spec.input.units = d.units();
    spec.input.policy.temperature_scale = d.temperature_scale;
    spec.input.fps = d.fps;
    spec.params.fps = d.fps;
    if !req.given.up_direction {
        spec.motion.up = d.up_axis.vector();
    }
    spec.input.detection = Some(d);
    Ok(deferred)
}

// ---------------------------------------------------------------------------------------------
// measurement

/// Consecutive frames read for the measurement (five centred triples).
const MEASURE_FRAMES: usize = 7;

/// Largest coarse grid (voxels per axis) the measurement starts from.
const MEASURE_GRID: usize = 64;

/// Raw frames (stored units, no scales) on a common coarse grid.
#[cfg_attr(test, derive(Debug, PartialEq))]
struct Samples {
    /// Consecutive frames (coarse, frame number), equally spaced.
    frames: Vec<(Coarse, i64)>,
    /// Flame / temperature of the frames read, for the temperature statistic.
    burning: Vec<f32>,
    voxel_size: f64,
}

/// One frame averaged onto blocks of voxels over a fixed box.
#[derive(Clone)]
#[cfg_attr(test, derive(Debug, PartialEq))]
struct Coarse {
    dims: [usize; 3],
    density: Vec<f32>,
    temperature: Vec<f32>,
    /// Velocity in coarse voxels per stored unit.
    vel: [Vec<f32>; 3],
}

impl Coarse {
    /// A zeroed grid of `dims` coarse voxels.
    fn zeros(dims: [usize; 3]) -> Coarse {
        let n = dims[0] * dims[1] * dims[2];
        Coarse {
            dims,
            density: vec![0.0; n],
            temperature: vec![0.0; n],
            vel: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
        }
    }

    fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// Average blocks of `m` coarse voxels (the velocity stays in the new voxels' units), as
    /// [`coarse`] does: density and temperature over the whole block (what lies beyond the grid
    /// counts as empty), the velocity over the voxels the block holds, so a block cut by the
    /// grid's edge does not slow the fire down.
    fn coarsen(&self, m: usize) -> Coarse {
        let d = self.dims;
        let mut c = Coarse::zeros(d.map(|x| x.div_ceil(m)));
        let n = c.density.len();
        let mut cnt = vec![0u32; n];
        for k in 0..d[2] {
            for j in 0..d[1] {
                for i in 0..d[0] {
                    let s = self.idx(i, j, k);
                    let t = c.idx(i / m, j / m, k / m);
                    c.density[t] += self.density[s];
                    c.temperature[t] += self.temperature[s];
                    for a in 0..3 {
                        c.vel[a][t] += self.vel[a][s];
                    }
                    cnt[t] += 1;
                }
            }
        }
        let mm = (m * m * m) as f32;
        for t in 0..n {
            c.density[t] /= mm;
            c.temperature[t] /= mm;
            if cnt[t] > 0 {
                for a in 0..3 {
                    c.vel[a][t] /= cnt[t] as f32 * m as f32;
                }
            }
        }
        c
    }
}

fn coarse(f: &FireFrame, bx: &IndexBox, k: usize) -> Coarse {
    let d = bx.dims();
    let mut c = Coarse::zeros(d.map(|x| x.div_ceil(k)));
    let n = c.density.len();
    let mut cnt = vec![0u32; n];
    let fd = f.dims.as_array();
    let clean = |v: f32| if v.is_finite() { v } else { 0.0 };
    // the offset of the frame's box in `bx` per axis; rows outside `bx` are skipped, and along x
    // only the voxels inside it are summed (the same sums in the same order as voxel by voxel)
    let off = [0, 1, 2].map(|a| f.bbox.min[a] as i64 - bx.min[a] as i64);
    let inside = |a: usize, v: usize| {
        let l = off[a] + v as i64;
        (0..d[a] as i64).contains(&l).then_some(l as usize)
    };
    // the x voxels inside `bx` as runs of one coarse x index (no division per voxel): a run's
    // voxels are summed into its coarse voxel in registers, in the same order (and so with the
    // same bits) as one voxel after the other into the grid
    let mut runs: Vec<(usize, usize, usize)> = Vec::new();
    for i in 0..fd[0] {
        let Some(l) = inside(0, i) else { continue };
        match runs.last_mut() {
            Some((_, end, cx)) if *cx == l / k && *end == i => *end = i + 1,
            _ => runs.push((i, i + 1, l / k)),
        }
    }
    let cd = c.dims;
    let [vx, vy, vz] = &mut c.vel;
    for kz in 0..fd[2] {
        let Some(lz) = inside(2, kz) else { continue };
        for j in 0..fd[1] {
            let Some(ly) = inside(1, j) else { continue };
            let row = cd[0] * (ly / k + cd[1] * (lz / k));
            let fr = f.dims.idx(0, j, kz);
            for &(i0, i1, cx) in &runs {
                let ci = row + cx;
                let r = fr + i0..fr + i1;
                let (sd, st) = (&f.density[r.clone()], &f.temperature[r.clone()]);
                let (su, sv, sw) = (&f.vel[0][r.clone()], &f.vel[1][r.clone()], &f.vel[2][r]);
                let (mut d, mut t) = (c.density[ci], c.temperature[ci]);
                let (mut u, mut v, mut w) = (vx[ci], vy[ci], vz[ci]);
                for m in 0..sd.len() {
                    d += clean(sd[m]);
                    t += clean(st[m]);
                    u += clean(su[m]);
                    v += clean(sv[m]);
                    w += clean(sw[m]);
                }
                (c.density[ci], c.temperature[ci]) = (d, t);
                (vx[ci], vy[ci], vz[ci]) = (u, v, w);
                cnt[ci] += (i1 - i0) as u32;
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

/// The frames to measure on: up to seven consecutive frames around two thirds of the run (or the
/// frames after a short run, when they are on disk), averaged onto one box of at most
/// [`MEASURE_GRID`] voxels per axis.
fn read_samples(input: &FireInput, frames: &[FrameFile]) -> Result<Option<Samples>> {
    let Some(list) = measure_window(input, frames) else {
        return Ok(None);
    };
    let iso = vdb::isolated_validation();
    // each frame coarsened as it arrives, on the box the grid lists give before any voxel is
    // read (two frames' arrays in memory, not seven); the path below when that cannot be
    // decided up front (a header or a read fails, a box differs from its header's)
    match samples_streamed(input, &list, iso) {
        Some(s) => Ok(s),
        None => samples_holding(input, &list, iso),
    }
}

/// The frames [`read_samples`] measures on (`None`: fewer than three).
fn measure_window(input: &FireInput, frames: &[FrameFile]) -> Option<Vec<FrameFile>> {
    let mut list: Vec<FrameFile> = frames.to_vec();
    list.dedup_by(|a, b| a.path == b.path);
    if list.len() < 3 {
        if let Ok(seq) = input.sequence() {
            if !seq.is_single() {
                while list.len() < 3 {
                    let f = list[list.len() - 1].frame + 1;
                    let p = seq.path_for(f);
                    if !p.is_file() {
                        break;
                    }
                    list.push(FrameFile { frame: f, path: p });
                }
            }
        }
    }
    if list.len() < 3 {
        return None;
    }
    // up to MEASURE_FRAMES consecutive frames around two thirds of the run (the fire is
    // developed there, and the sequence usually goes on)
    let want = MEASURE_FRAMES.min(list.len());
    let centre = (list.len() * 2) / 3;
    let start = centre.saturating_sub(want / 2).min(list.len() - want);
    Some(list[start..start + want].to_vec())
}

/// [`read_samples`] with every frame read and held first, then coarsened (the frames' own boxes
/// decide the run and the measured box; a read that fails ends the sample).
fn samples_holding(input: &FireInput, list: &[FrameFile], iso: bool) -> Result<Option<Samples>> {
    // the frames are read on a second thread while this one collects the burning temperatures
    // of the frame before (the same values in the same order as one frame after the other)
    let mut raw: Vec<FireFrame> = Vec::new();
    let mut burning = Vec::new();
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<FireFrame>(0);
        crate::base::thread::spawn_scoped(s, "ff-sampler", move || {
            for f in list {
                // a frame that cannot be read ends the sample: the run reports it when it gets
                // there (after writing the frames before it), so the measurement must not fail
                // first
                let read = vdb::with_isolation(iso, || {
                    vdb::read_frame(&f.path, &input.read_options(f.frame))
                });
                let Ok(mut fire) = read else {
                    break;
                };
                fire.frame = f.frame;
                if tx.send(fire).is_err() {
                    break;
                }
            }
        })?;
        for fire in rx {
            burning_temperatures(&fire, &mut burning);
            raw.push(fire);
        }
        Ok::<_, crate::Error>(())
    })?;
    if raw.len() < 3 {
        return Ok(None);
    }
    let voxel_size = raw[0].voxel_size();
    // the longest run of equally spaced, increasing frames with one transform
    let runs: Vec<(i64, Transform)> = raw.iter().map(|f| (f.frame, f.transform)).collect();
    let best = longest_run(&runs);
    let raw = &raw[best.0..best.1];
    if raw.len() < 3 {
        return Ok(None);
    }
    let Some((bx, k)) = measure_box(raw.iter().map(|f| f.bbox)) else {
        return Ok(None);
    };
    // one frame per task (each frame's sums in the same order as serially)
    let frames = raw
        .par_iter()
        .map(|f| (coarse(f, &bx, k), f.frame))
        .collect();
    Ok(Some(Samples {
        frames,
        burning,
        voxel_size,
    }))
}

/// The longest run of equally spaced, increasing frames with one transform among `frames`
/// (frame number, transform), as `start..end`.
fn longest_run(frames: &[(i64, Transform)]) -> (usize, usize) {
    let mut best = (0, 1);
    let mut run = 0;
    for i in 1..frames.len() {
        let gap = frames[i].0 - frames[i - 1].0;
        let continues = gap > 0
            && frames[i].1 == frames[run].1
            && (i - run < 2 || gap == frames[run + 1].0 - frames[run].0);
        if !continues {
            run = if gap > 0 && frames[i].1 == frames[i - 1].1 {
                i - 1
            } else {
                i
            };
        }
        if i + 1 - run > best.1 - best.0 {
            best = (run, i + 1);
        }
    }
    best
}

/// The common coarse box of `boxes` and its block size (at most [`MEASURE_GRID`] blocks per axis).
fn measure_box(boxes: impl Iterator<Item = IndexBox>) -> Option<(IndexBox, usize)> {
    let bx = boxes.reduce(|a, b| a.union(&b))?;
    let k = bx
        .dims()
        .iter()
        .copied()
        .max()
        .unwrap_or(1)
        .div_ceil(MEASURE_GRID)
        .max(1);
    Some((bx, k))
}

/// [`read_samples`] with each frame coarsened as it arrives: the frames' boxes and transforms come
/// from their grid lists first (no voxels), so the measured box and the longest run are known
/// before the reads, which then go into two reused frames. The same samples as reading all the
/// frames and then coarsening them; `None` when that cannot be promised up front (a header or a
/// read fails, or a frame's box or transform differs from its header's: the caller then reads
/// the frames the other way, which also decides what a failed read means).
fn samples_streamed(input: &FireInput, list: &[FrameFile], iso: bool) -> Option<Option<Samples>> {
    let mut plan = StreamPlan::new(input, list)?;
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<FireFrame>>(0);
        let (btx, brx) = std::sync::mpsc::channel::<FireFrame>();
        // a thread the system refuses: None, and the caller reads the frames the other way (which
        // reports the refusal)
        let spawned = crate::base::thread::spawn_scoped(s, "ff-sampler", move || {
            for f in list {
                let read = vdb::with_isolation(iso, || {
                    vdb::read_frame_reusing(
                        &f.path,
                        &input.read_options(f.frame),
                        brx.try_iter().last(),
                    )
                });
                let stop = read.is_err();
                if tx.send(read).is_err() || stop {
                    break;
                }
            }
        });
        if spawned.is_err() {
            plan.failed = true;
            return;
        }
        for (i, read) in rx.into_iter().enumerate() {
            match read {
                Ok(fire) => {
                    plan.sample(i, &fire);
                    let _ = btx.send(fire);
                }
                Err(_) => plan.failed = true,
            }
            if plan.failed {
                break;
            }
        }
    });
    plan.samples().map(Some)
}

/// One measured frame: its burning temperatures, its coarse grid (frames in the longest run), its
/// voxel size.
type Sampled = (Vec<f32>, Option<Coarse>, f64);

/// The samples of a window of frames, filled one frame at a time in any order: the frames' boxes
/// and transforms from their grid lists (no voxels), so the longest run and the measured box are
/// known before any frame is read.
struct StreamPlan {
    heads: Vec<(IndexBox, Transform)>,
    frames: Vec<i64>,
    best: (usize, usize),
    bx: IndexBox,
    k: usize,
    /// Per frame of the window: its burning temperatures, its coarse grid (frames in the run),
    /// its voxel size.
    got: Vec<Option<Sampled>>,
    /// A frame's box or transform differed from its header's (or a read failed).
    failed: bool,
}

impl StreamPlan {
    /// `None` when a header cannot be read or the longest run is shorter than three frames.
    fn new(input: &FireInput, list: &[FrameFile]) -> Option<StreamPlan> {
        let heads: Vec<(IndexBox, Transform)> = list
            .iter()
            .map(|f| vdb::frame_box(&f.path, &input.read_options(f.frame)))
            .collect::<Result<_>>()
            .ok()?;
        let runs: Vec<(i64, Transform)> = list
            .iter()
            .zip(&heads)
            .map(|(f, h)| (f.frame, h.1))
            .collect();
        let best = longest_run(&runs);
        if best.1 - best.0 < 3 {
            return None;
        }
        let (bx, k) = measure_box(heads[best.0..best.1].iter().map(|h| h.0))?;
        Some(StreamPlan {
            frames: list.iter().map(|f| f.frame).collect(),
            got: vec![None; heads.len()],
            heads,
            best,
            bx,
            k,
            failed: false,
        })
    }

    /// Sample frame `i` of the window (raw: stored units, flame included).
    fn sample(&mut self, i: usize, fire: &FireFrame) {
        if (fire.bbox, fire.transform) != self.heads[i] {
            self.failed = true;
            return;
        }
        let mut burning = Vec::new();
        burning_temperatures(fire, &mut burning);
        let c = (self.best.0..self.best.1)
            .contains(&i)
            .then(|| coarse(fire, &self.bx, self.k));
        self.got[i] = Some((burning, c, fire.voxel_size()));
    }

    /// The samples, once every frame is in (`None`: a frame is missing or failed).
    fn samples(self) -> Option<Samples> {
        if self.failed {
            return None;
        }
        let mut burning = Vec::new();
        let mut frames = Vec::new();
        let mut voxel_size = None;
        for (i, g) in self.got.into_iter().enumerate() {
            let (b, c, h) = g?;
            voxel_size.get_or_insert(h);
            burning.extend(b);
            if let Some(c) = c {
                frames.push((c, self.frames[i]));
            }
        }
        Some(Samples {
            frames,
            burning,
            voxel_size: voxel_size?,
        })
    }
}

/// A measurement left to the run ([`resolve_spec_deferring`]): the run's units do not depend on it
/// (the source or the flags fix the velocity magnitude and the temperature scale, and the request
/// is not strict), so the run samples the measured frames as it reads them
/// ([`Deferred::wants`], [`Deferred::sample`]), fits as soon as it has them all
/// ([`Deferred::measure_when_sampled`], on the run's reader thread) and [`Deferred::finish`]
/// reads only the ones it did not (a chunk, a resumed run, frames past a short run). The
/// detection is the one measuring first gives, value for value; only its warnings come after the
/// run.
pub struct Deferred {
    req: SourceRequest,
    /// What the run took from the detection made without the measurement ([`run_units`]).
    used: (Units, f32, f32, UpAxis, GridNames),
    m: Measurement,
    probe: FireInput,
    window: Option<Vec<FrameFile>>,
    plan: Option<StreamPlan>,
    iso: bool,
    /// The measurement completed by the run's samples ([`Deferred::measure_when_sampled`]):
    /// what [`Deferred::finish`] would compute from them.
    measured: Option<Measurement>,
}

impl std::fmt::Debug for Deferred {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Deferred")
            .field("window", &self.window)
            .finish()
    }
}

impl Deferred {
    /// The window index of `f` when the measurement reads it and has not sampled it yet.
    fn index(&self, f: &FrameFile) -> Option<usize> {
        let p = self.plan.as_ref()?;
        if p.failed {
            return None;
        }
        let w = self.window.as_ref()?;
        w.iter()
            .position(|x| x.frame == f.frame && x.path == f.path)
            .filter(|&i| p.got[i].is_none())
    }
    /// The measurement reads `f` (and has not sampled it yet).
    pub fn wants(&self, f: &FrameFile) -> bool {
        self.index(f).is_some()
    }
    /// Sample the raw frame of `f` (stored units, before the policy and the scales, flame read:
    /// [`FireInput::read_reusing_sampled`]).
    pub fn sample(&mut self, f: &FrameFile, raw: &FireFrame) {
        if let Some(i) = self.index(f) {
            if let Some(p) = self.plan.as_mut() {
                p.sample(i, raw);
            }
        }
    }
    /// Once the run has sampled every frame of the window, measure on them now (the velocity
    /// fit is the measurement's costly part: on the reader thread, while the run computes,
    /// instead of serially after the last frame). The same measurement [`Deferred::finish`]
    /// makes from the same samples; does nothing until every frame is sampled, or after a
    /// sample failed (`finish` then goes the other way).
    pub fn measure_when_sampled(&mut self) {
        let complete = self
            .plan
            .as_ref()
            .is_some_and(|p| !p.failed && p.got.iter().all(Option::is_some));
        if !complete || self.measured.is_some() {
            return;
        }
        let samples = self.plan.take().and_then(StreamPlan::samples);
        debug_assert!(samples.is_some(), "a complete plan gives its samples");
        self.measured = Some(self.m.clone().measured(samples.as_ref()));
    }

    /// Read the frames the run did not sample, measure and decide: the detection measuring first
    /// gives. Its units must be the ones the run used (the rule of `units_need_measurement`);
    /// if they are not, an error names the input and both (the run's output is not what
    /// measuring first gives: rerun with `--strict`, which measures first).
    pub fn finish(self) -> Result<Detection> {
        let Deferred {
            req,
            used,
            m,
            probe,
            window,
            plan,
            iso,
            measured,
        } = self;
        let measured = match measured {
            Some(done) => done,
            None => m.measured(Self::samples(window, plan, &probe, iso)?.as_ref()),
        };
        let pattern = measured.pattern.clone();
        let d = decide(&measured, &req)?;
        let got = run_units(&d);
        if got != used {
            // the library names the field, the CLI its flag (`--strict`) and the hint
            return Err(Error::param(
                "strict",
                format!(
                    "input {pattern}: the source measurement after the run gave other units than the run used ({}); the caches this run wrote have the run's units: rerun measuring the source first",
                    units_difference(&used, &got)
                ),
            ));
        }
        Ok(d)
    }

    /// The window's samples: the run's, completed by reading the frames it did not sample (or
    /// every frame held, when the streamed plan failed).
    fn samples(
        window: Option<Vec<FrameFile>>,
        plan: Option<StreamPlan>,
        probe: &FireInput,
        iso: bool,
    ) -> Result<Option<Samples>> {
        Ok(match window {
            None => None,
            Some(w) => {
                let streamed = plan.and_then(|mut p| {
                    for (i, f) in w.iter().enumerate() {
                        if p.failed {
                            break;
                        }
                        if p.got[i].is_none() {
                            let read = vdb::with_isolation(iso, || {
                                vdb::read_frame(&f.path, &probe.read_options(f.frame))
                            });
                            match read {
                                Ok(fire) => p.sample(i, &fire),
                                Err(_) => p.failed = true,
                            }
                        }
                    }
                    p.samples()
                });
                match streamed {
                    Some(s) => Some(s),
                    None => samples_holding(probe, &w, iso)?,
                }
            }
        })
    }
}

/// What differs between two [`run_units`], readably: "temperature × 2 (the run: × 1)" and so on.
fn units_difference(
    run: &(Units, f32, f32, UpAxis, GridNames),
    measured: &(Units, f32, f32, UpAxis, GridNames),
) -> String {
    let (ru, rt, rf, ra, rn) = run;
    let (mu, mt, mf, ma, mn) = measured;
    let vel = |u: &Units| {
        format!(
            "{} × {} time units/frame × {}",
            u.velocity_unit.name(),
            u.time_units_per_frame,
            u.velocity_scale
        )
    };
    let mut out = Vec::new();
    if ru != mu {
        out.push(format!("velocity {} (the run: {})", vel(mu), vel(ru)));
    }
    if rt != mt {
        out.push(format!("temperature × {mt} (the run: × {rt})"));
    }
    if rf != mf {
        out.push(format!("fps {mf} (the run: {rf})"));
    }
    if ra != ma {
        out.push(format!("up {} (the run: {})", ma.name(), ra.name()));
    }
    if rn != mn {
        let names = |n: &GridNames| {
            format!(
                "density {} temperature {} vel {} flame {} fuel {}",
                n.density.join("|"),
                n.temperature.join("|"),
                n.vel.join("|"),
                n.flame.join("|"),
                n.fuel.join("|")
            )
        };
        out.push(format!("grid names {} (the run: {})", names(mn), names(rn)));
    }
    out.join(", ")
}

/// Temperatures of the burning voxels of `f`: flame ≥ 10 % of its maximum when there is a flame
/// grid, else temperature ≥ 25 % of its maximum.
fn burning_temperatures(f: &FireFrame, out: &mut Vec<f32>) {
    let max = finite_max;
    let flame_max = f.flame.as_deref().map(max);
    match (&f.flame, flame_max) {
        (Some(fl), Some(m)) if m > 0.0 => {
            let t = 0.1 * m;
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

/// The largest finite value of `g`, or 0 when none is positive: `fold(0, f32::max)` over the
/// finite values (the same value; a zero's sign may differ, which the thresholds `0.1·max` and
/// `0.25·max` compared with `>=` and `> 0` do not see), in eight lanes the compiler vectorises
/// (a maximum does not depend on the order).
fn finite_max(g: &[f32]) -> f32 {
    const L: usize = 8;
    let up = |m: f32, v: f32| if v.is_finite() && v > m { v } else { m };
    let mut lanes = [0f32; L];
    let chunks = g.chunks_exact(L);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..L {
            lanes[l] = up(lanes[l], c[l]);
        }
    }
    lanes.into_iter().chain(rest.iter().copied()).fold(0.0, up)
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

/// Normal equations of a small weighted least-squares problem.
struct Normal<const N: usize> {
    a: [[f64; N]; N],
    b: [f64; N],
}

impl<const N: usize> Normal<N> {
    fn new() -> Self {
        Normal {
            a: [[0.0; N]; N],
            b: [0.0; N],
        }
    }
    fn add(&mut self, x: &[f64; N], y: f64, w: f64) {
        for r in 0..N {
            self.b[r] += w * x[r] * y;
            for c in 0..N {
                self.a[r][c] += w * x[r] * x[c];
            }
        }
    }
}

/// The normal equations of the transport fit's rows ([`continuity_fit`]): per observation `o`
/// of weight `w`, `x` = (−adv (0 without `motion`), −q at `1 + 2·field`, 1 at `2 + 2·field`,
/// zeros elsewhere) and `y` = dq, with the bits of [`Normal::add`] of each row in turn: only the
/// products of a row's non-zero entries (9 of 30), each cell's sum in the rows' order, one
/// field's run of rows at a time in registers.
///
/// With finite rows and weights the products left out are ±0, and adding ±0 changes no sum: a
/// non-zero sum stays, and a zero sum is +0 (each starts at +0, and a round-to-nearest sum is −0
/// only when both terms are), where +0 + ±0 = +0. Rows with a non-finite value (where 0·∞ is
/// NaN) are added plainly.
fn transport_normal(obs: &[Obs], w: &[f64], motion: bool) -> Normal<5> {
    let mut n = Normal::<5>::new();
    let x0 = |o: &Obs| if motion { -o.adv } else { 0.0 };
    let finite = obs
        .iter()
        .zip(w)
        .all(|(o, wt)| x0(o).is_finite() && o.q.is_finite() && o.dq.is_finite() && wt.is_finite());
    if !finite {
        for (o, &wt) in obs.iter().zip(w) {
            let mut x = [0.0; 5];
            x[0] = x0(o);
            x[1 + 2 * o.field] = -o.q;
            x[2 + 2 * o.field] = 1.0;
            n.add(&x, o.dq, wt);
        }
        return n;
    }
    let (mut a00, mut b0) = (n.a[0][0], n.b[0]);
    let mut at = 0;
    for run in obs.chunk_by(|u, v| u.field == v.field) {
        let ws = &w[at..at + run.len()];
        at += run.len();
        let (i, j) = (1 + 2 * run[0].field, 2 + 2 * run[0].field);
        // a[j][0] = a[0][j] and a[j][i] = a[i][j] term by term: w·1·x0 = w·x0·1, w·1·xq = w·xq·1
        let (mut a0i, mut a0j, mut ai0) = (n.a[0][i], n.a[0][j], n.a[i][0]);
        let (mut aii, mut aij, mut ajj) = (n.a[i][i], n.a[i][j], n.a[j][j]);
        let (mut bi, mut bj) = (n.b[i], n.b[j]);
        for (o, &wt) in run.iter().zip(ws) {
            let (x0, xq, y) = (x0(o), -o.q, o.dq);
            // w·x[r] of the plain add (w·1 = w), times x[c] (·1 exact)
            let (w0, wq) = (wt * x0, wt * xq);
            b0 += w0 * y;
            bi += wq * y;
            bj += wt * y;
            a00 += w0 * x0;
            a0i += w0 * xq;
            a0j += w0;
            ai0 += wq * x0;
            aii += wq * xq;
            aij += wq;
            ajj += wt;
        }
        (n.a[0][i], n.a[0][j], n.a[j][0], n.a[i][0]) = (a0i, a0j, a0j, ai0);
        (n.a[i][i], n.a[i][j], n.a[j][i], n.a[j][j]) = (aii, aij, aij, ajj);
        (n.b[i], n.b[j]) = (bi, bj);
    }
    (n.a[0][0], n.b[0]) = (a00, b0);
    n
}

impl<const N: usize> Normal<N> {
    /// Gaussian elimination with partial pivoting; `None` when singular.
    fn solve(mut self) -> Option<[f64; N]> {
        for c in 0..N {
            let p = (c..N).max_by(|&i, &j| self.a[i][c].abs().total_cmp(&self.a[j][c].abs()))?;
            if self.a[p][c].abs() < 1e-300 {
                return None;
            }
            self.a.swap(c, p);
            self.b.swap(c, p);
            for r in 0..N {
                if r != c {
                    let f = self.a[r][c] / self.a[c][c];
                    for k in c..N {
                        self.a[r][k] -= f * self.a[c][k];
                    }
                    self.b[r] -= f * self.b[c];
                }
            }
        }
        let x: [f64; N] = std::array::from_fn(|i| self.b[i] / self.a[i][i]);
        x.iter().all(|v| v.is_finite()).then_some(x)
    }
}

/// One observation of the transport equation of one field at one voxel of the middle frame of a
/// centred triple (frames t−g, t, t+g): `dq` = (q(t+g) − q(t−g)) / 2g (per frame), `adv` the
/// advection term per stored velocity unit at that voxel (see [`observations`]), `q` = q(t).
struct Obs {
    field: usize,
    dq: f64,
    adv: f64,
    q: f64,
}

/// Trilinear sample of a coarse grid at a continuous index (`None` outside the box).
///
/// The corners in the order x, then y, then z fastest-first, each weight `(wx·wy)·wz` and each
/// corner of zero weight left out of the sum (0·∞ would be NaN), as the generic form of one
/// loop over the eight corners and the three axes computes them (`sample_plain` in the tests:
/// the same bits); the floor of a coordinate inside the box (≥ 0) is its truncation.
#[inline]
fn sample(g: &[f32], d: [usize; 3], q: [f64; 3]) -> Option<f64> {
    let mut i0 = [0usize; 3];
    let mut w = [0f64; 3];
    for a in 0..3 {
        if !(q[a] >= 0.0 && q[a] <= (d[a] - 1) as f64) {
            return None;
        }
        let f = (q[a] as usize).min(d[a] - 2);
        i0[a] = f;
        w[a] = q[a] - f as f64;
    }
    let [wx, wy, wz] = w;
    let (vx, vy, vz) = (1.0 - wx, 1.0 - wy, 1.0 - wz);
    let xy = [vx * vy, wx * vy, vx * wy, wx * wy];
    let (sy, sz) = (d[0], d[0] * d[1]);
    let base = i0[0] + sy * i0[1] + sz * i0[2];
    let corners = &g[base..base + sz + sy + 2];
    let at = [0, 1, sy, sy + 1];
    // the sum starts at +0 and is never −0 (only −0 + −0 is), so adding +0 for a corner of zero
    // weight is leaving it out
    let mut s = 0.0;
    for (wzc, oz) in [(vz, 0), (wz, sz)] {
        for c in 0..4 {
            let wt = xy[c] * wzc;
            let v = corners[oz + at[c]] as f64;
            s += if wt != 0.0 { wt * v } else { 0.0 };
        }
    }
    Some(s)
}

/// An interior voxel of the middle frame of a centred triple where a field carries signal (see
/// [`signal_voxels`]).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Voxel {
    /// The triple `frames[triple..triple + 3]`.
    triple: u16,
    field: u16,
    p: [u32; 3],
}

/// The field of a coarse grid an observation is of: density (0) or temperature (1).
fn field_of(f: &Coarse, field: usize) -> &[f32] {
    if field == 0 {
        &f.density
    } else {
        &f.temperature
    }
}

/// The voxels [`observations`] observes at every scale, in its order (triple, field, z, y, x):
/// the interior voxels of each centred triple's middle frame where a field reaches 1 % of its
/// peak in the triple (below it they carry no signal, only noise around zero, and would
/// collapse the robust scale). What does not depend on the scale, found once for the fit's
/// rounds.
fn signal_voxels(frames: &[(Coarse, i64)]) -> Vec<Voxel> {
    let mut out = Vec::new();
    for (t, w) in frames.windows(3).enumerate() {
        let (a, b, c) = (&w[0].0, &w[1].0, &w[2].0);
        let d = b.dims;
        if d.iter().any(|&n| n < 3) {
            continue;
        }
        for field in 0..2 {
            let (ga, gb, gc) = (field_of(a, field), field_of(b, field), field_of(c, field));
            let peak = [ga, gb, gc]
                .iter()
                .flat_map(|v| v.iter())
                .fold(0f32, |m, &v| if v.is_finite() { m.max(v.abs()) } else { m });
            let floor = 0.01 * peak;
            for z in 1..d[2] - 1 {
                for y in 1..d[1] - 1 {
                    for x in 1..d[0] - 1 {
                        let i = b.idx(x, y, z);
                        if ga[i].abs().max(gb[i].abs()).max(gc[i].abs()) < floor {
                            continue;
                        }
                        out.push(Voxel {
                            triple: t as u16,
                            field: field as u16,
                            p: [x as u32, y as u32, z as u32],
                        });
                    }
                }
            }
        }
    }
    out
}

/// The observations of every centred triple of `frames` at the voxels of [`signal_voxels`]
/// (`voxels`: of these frames) where the field or its change is non-zero, each field divided by
/// its RMS change so density and heat weigh alike.
///
/// The advection term at scale `s` (voxels per frame per stored unit) is the centred difference of
/// the middle frame along the velocity over the displacement of one frame step,
/// `(q(x + s·g·u) − q(x − s·g·u)) / 2sg`, so that for a field carried by `s·u` the model
/// `dq = −s·adv` holds exactly whatever the displacement: `q(t±g)(x) = q(t)(x ∓ s·g·u)`. Without
/// `s` (the first guess) it is `u·∇q` by centred differences of one voxel.
fn observations(frames: &[(Coarse, i64)], voxels: &[Voxel], s: Option<f64>) -> Vec<Obs> {
    let mut out = Vec::with_capacity(voxels.len());
    let mut scale = [0f64; 2];
    let mut count = [0usize; 2];
    // one run per triple and field
    for run in voxels.chunk_by(|u, v| (u.triple, u.field) == (v.triple, v.field)) {
        let (t, field) = (run[0].triple as usize, run[0].field as usize);
        let w = &frames[t..t + 3];
        let (a, b, c) = (&w[0].0, &w[1].0, &w[2].0);
        let step = (w[2].1 - w[0].1) as f64 / 2.0;
        let d = b.dims;
        let (ga, gb, gc) = (field_of(a, field), field_of(b, field), field_of(c, field));
        for v in run {
            let [x, y, z] = v.p.map(|n| n as usize);
            let i = b.idx(x, y, z);
            let dq = (gc[i] - ga[i]) as f64 / (2.0 * step);
            let q = gb[i] as f64;
            let u = [0, 1, 2].map(|k| b.vel[k][i] as f64);
            let adv = match s {
                Some(s) if s > 0.0 => {
                    let h = s * step;
                    let p = [x as f64, y as f64, z as f64];
                    let fwd = sample(gb, d, [0, 1, 2].map(|k| p[k] + h * u[k]));
                    let back = sample(gb, d, [0, 1, 2].map(|k| p[k] - h * u[k]));
                    match (fwd, back) {
                        (Some(f), Some(bk)) => (f - bk) / (2.0 * h),
                        _ => continue,
                    }
                }
                _ => {
                    let grad = [
                        (gb[b.idx(x + 1, y, z)] - gb[b.idx(x - 1, y, z)]) as f64,
                        (gb[b.idx(x, y + 1, z)] - gb[b.idx(x, y - 1, z)]) as f64,
                        (gb[b.idx(x, y, z + 1)] - gb[b.idx(x, y, z - 1)]) as f64,
                    ];
                    (0..3).map(|k| u[k] * grad[k] / 2.0).sum()
                }
            };
            if (dq == 0.0 && adv == 0.0) || !(dq.is_finite() && adv.is_finite()) {
                continue;
            }
            scale[field] += dq * dq;
            count[field] += 1;
            out.push(Obs { field, dq, adv, q });
        }
    }
    let rms = [0, 1].map(|f| (scale[f] / count[f].max(1) as f64).sqrt());
    out.retain(|o| rms[o.field] > 0.0);
    for o in &mut out {
        let r = rms[o.field];
        o.dq /= r;
        o.adv /= r;
        o.q /= r;
    }
    out
}

/// The robust (Tukey biweight, iteratively reweighted) least-squares fit of
/// `dq = −s·adv − k_f·q + c_f` (a shared scale `s`, a decay rate and a source term per field), and
/// its weighted residual over the same fit without motion. `None` when it is singular.
fn continuity_fit(obs: &[Obs]) -> Option<(f64, f64)> {
    if obs.len() < 16 {
        return None;
    }
    // a row: −adv (0 without motion) at 0, −q at 1 + 2·field, 1 at 2 + 2·field, zeros elsewhere
    let solve = |w: &[f64], motion: bool| -> Option<[f64; 5]> {
        let mut n = transport_normal(obs, w, motion);
        for i in 0..5 {
            if n.a[i][i] == 0.0 {
                n.a[i][i] = 1.0;
            }
        }
        n.solve()
    };
    // dq − x·p over the row's non-zero entries in their order: the plain five-term sum's value
    // but for the sign of a zero (its ±0 terms change no non-zero sum), which neither |r| nor r²
    // sees
    let resid = |p: &[f64; 5], o: &Obs, motion: bool| -> f64 {
        let (i, j) = (1 + 2 * o.field, 2 + 2 * o.field);
        let xq = -o.q * p[i];
        if motion {
            o.dq - ((-o.adv * p[0] + xq) + p[j])
        } else {
            o.dq - (xq + p[j])
        }
    };
    let mut w = vec![1.0; obs.len()];
    let mut p = solve(&w, true)?;
    // the residuals, and their magnitudes (reordered by the median's selection): two buffers
    // for the eight rounds
    let mut res = vec![0.0; obs.len()];
    let mut r = vec![0.0; obs.len()];
    for _ in 0..8 {
        for ((e, m), o) in res.iter_mut().zip(r.iter_mut()).zip(obs) {
            *e = resid(&p, o, true);
            *m = e.abs();
        }
        let mid = r.len() / 2;
        let mad = *r.select_nth_unstable_by(mid, f64::total_cmp).1;
        // Tukey's cut at 4.685 robust standard deviations (never below a tenth of the RMS
        // residual, so a majority of near-perfect voxels cannot zero every other weight)
        let rms = (r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64).sqrt();
        let cut = (4.685 * 1.4826 * mad).max(0.1 * rms).max(1e-12);
        for (wt, e) in w.iter_mut().zip(&res) {
            let u = e / cut;
            *wt = if u.abs() < 1.0 {
                (1.0 - u * u).powi(2)
            } else {
                0.0
            };
        }
        p = solve(&w, true)?;
    }
    let sse = |p: &[f64; 5], motion: bool| -> f64 {
        obs.iter()
            .zip(&w)
            .map(|(o, wt)| wt * resid(p, o, motion).powi(2))
            .sum()
    };
    let p0 = solve(&w, false)?;
    let (s1, s0) = (sse(&p, true), sse(&p0, false));
    let fit = if s0 > 0.0 {
        (s1 / s0).clamp(0.0, 1.0)
    } else {
        1.0
    };
    Some((p[0], fit))
}

/// 90th percentile of the speed (coarse voxels per stored unit) where the fields are non-zero.
fn speed_p90(frames: &[(Coarse, i64)]) -> f64 {
    let mut sp: Vec<f32> = Vec::new();
    for (c, _) in frames {
        for i in 0..c.density.len() {
            if c.density[i] != 0.0 || c.temperature[i] != 0.0 {
                let v = (c.vel[0][i].powi(2) + c.vel[1][i].powi(2) + c.vel[2][i].powi(2)).sqrt();
                if v.is_finite() {
                    sp.push(v);
                }
            }
        }
    }
    if sp.is_empty() {
        return 0.0;
    }
    let k = ((sp.len() - 1) as f64 * 0.9).round() as usize;
    *sp.select_nth_unstable_by(k, f32::total_cmp).1 as f64
}

/// The velocity scale from the transport equation over centred frame triples: `∂q/∂t` by centred
/// differences in time regressed on the advection term (see [`observations`], [`continuity_fit`]).
/// The first guess uses one-voxel gradients (the linearisation); then the advection term is taken
/// over the displacement of the current estimate and the fit repeated to its fixed point (the
/// centred forward + backward advection residual, exact for a translated field). Both hold only
/// while the fire moves at most about a voxel per frame (features wider than a few displacements;
/// beyond that the time difference aliases and the estimate collapses towards zero — measured on
/// the mantaflow plume: 0.21, 0.56, 0.99 at grids of 48, 24, 12 voxels where it moves ~7, 3, 1
/// voxels per frame), so the grid is halved (at most three times, never below 12 voxels per axis)
/// until the estimate is self-consistent: the fast voxels (90th percentile) move at most one
/// coarse voxel per frame at the measured scale.
fn measure_velocity(s: &Samples) -> Option<MeasuredVelocity> {
    // the samples' grids as they are until the first halving (no copy of them)
    let mut frames = std::borrow::Cow::Borrowed(&s.frames[..]);
    let mut factor = 1usize;
    let solve = |frames: &[(Coarse, i64)]| -> Option<(f64, f64)> {
        let voxels = signal_voxels(frames);
        let mut est = continuity_fit(&observations(frames, &voxels, None))?;
        for _ in 0..12 {
            if !(est.0.is_finite() && est.0 > 0.0) {
                return None;
            }
            let next = continuity_fit(&observations(frames, &voxels, Some(est.0)))?;
            let done = (next.0 / est.0 - 1.0).abs() < 1e-3;
            est = next;
            if done {
                break;
            }
        }
        Some(est)
    };
    let mut est = solve(&frames)?;
    for _ in 0..3 {
        let disp = est.0.abs() * speed_p90(&frames);
        if disp <= 1.0 || frames[0].0.dims.iter().any(|&n| n < 24) {
            break;
        }
        frames = std::borrow::Cow::Owned(frames.iter().map(|(c, f)| (c.coarsen(2), *f)).collect());
        factor *= 2;
        est = solve(&frames)?;
    }
    let (scale, fit) = est;
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    // the coarse velocity is in coarse voxels per unit, so the scale is in fine voxels per frame
    // per unit at every level
    Some(MeasuredVelocity {
        voxels_per_frame_per_unit: scale,
        fit,
        frames: s.frames.iter().map(|f| f.1).collect(),
        coarsened: factor as u32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shared mantaflow plume (../shared/fixtures/mantaflow-plume).
    fn plume_dir() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .map(|a| a.join("shared/fixtures/mantaflow-plume"))
            .find(|p| p.join("fire_0001.vdb").is_file())
            .expect("../shared/fixtures/mantaflow-plume is missing (see ../shared/README.md)")
    }

    /// A sampled read into the flame and fuel arrays another sampled read left (its stale values,
    /// another box) shows the sample the flame and fuel a fresh read shows and gives the frame a
    /// fresh read gives (what the run's reader does, keeping the arrays between sampled reads);
    /// the arrays are reused when they hold the box (no allocation), and the sample may take them
    /// from the frame.
    #[test]
    fn a_sampled_read_into_kept_flame_and_fuel_arrays_is_a_fresh_one() {
        let dir = plume_dir();
        let input = FireInput::new(dir.join("fire_$F4.vdb").to_string_lossy());
        let files = input.resolve().unwrap();
        type Kept = (Option<Vec<f32>>, Option<Vec<f32>>);
        let read = |f: &FrameFile, reuse: Option<FireFrame>| -> (FireFrame, FireFrame, Kept) {
            let mut seen = None;
            let mut kept = (None, None);
            let fire = input
                .read_reusing_sampled(f.frame, &f.path, reuse, &mut |raw| {
                    seen = Some(raw.clone());
                    kept = (raw.flame.take(), raw.fuel.take());
                })
                .unwrap();
            assert!(fire.flame.is_none() && fire.fuel.is_none());
            (fire, seen.unwrap(), kept)
        };
        let (a, b) = (&files[0], files.last().unwrap());
        let (fire_a, raw_a, kept_a) = read(a, None);
        let (fire_b, raw_b, kept_b) = read(b, None);
        assert!(raw_a.flame.is_some() && raw_a.fuel.is_some());
        assert_ne!(raw_a.bbox, raw_b.bbox, "the fixture's boxes differ");
        let lend = |mut f: FireFrame, k: Kept| {
            (f.flame, f.fuel) = k;
            f
        };
        // each frame read into the other's arrays (frame and flame / fuel): one grows, one fits
        let roomy = if raw_a.len() >= raw_b.len() { 0 } else { 1 };
        for (k, (f, fresh, fresh_raw, reuse)) in [
            (b, &fire_b, &raw_b, lend(fire_a.clone(), kept_a)),
            (a, &fire_a, &raw_a, lend(fire_b.clone(), kept_b)),
        ]
        .into_iter()
        .enumerate()
        {
            let ptr = reuse.flame.as_ref().unwrap().as_ptr();
            let (fire, raw, kept) = read(f, Some(reuse));
            assert_eq!(&fire, fresh, "frame {}", f.frame);
            assert_eq!(&raw, fresh_raw, "frame {}: the sample's raw frame", f.frame);
            assert_eq!(kept.0.as_deref(), fresh_raw.flame.as_deref());
            if k == roomy {
                assert_eq!(
                    kept.0.as_ref().unwrap().as_ptr(),
                    ptr,
                    "flame array not reused"
                );
            }
        }
    }

    /// A measurement left to the run gives the detection of measuring first, value for value,
    /// whichever frames the run sampled (all, some, none: the rest are read at the end); the
    /// measured values (and the warning of contradicting flags) only come then, the units before.
    /// A request whose units need the measurement is not deferred.
    #[test]
    fn a_deferred_measurement_gives_the_detection_of_measuring_first() {
        let dir = plume_dir();
        let input = FireInput::new(dir.join("fire_$F4.vdb").to_string_lossy());
        let spec = |req: SourceRequest| {
            let mut s = RunSpec::new(input.clone());
            s.input.source = Some(req);
            s
        };
        // flags fix the units (world units per second contradicts this file: a warning)
        let given = SourceRequest {
            given: Given {
                velocity_unit: Some(VelocityUnit::WorldPerSecond),
                temperature_scale: Some(1.4),
                ..Given::default()
            },
            ..SourceRequest::default()
        };
        let mut first = spec(given.clone());
        let files = first.input.resolve().unwrap();
        resolve_spec(&mut first, &files).unwrap();
        let want = first.input.detection.clone().unwrap();
        assert_eq!(want.warnings.len(), 1, "{:?}", want.warnings);
        assert!(want.measured_velocity.is_some() && want.measured_temperature.is_some());
        // `early`: the run's reader measures once the window is sampled
        // (Deferred::measure_when_sampled after each frame, as the run's reader thread does)
        for (sampled, early_fit) in [(16usize, true), (16, false), (11, true), (0, false)] {
            let mut s = spec(given.clone());
            let d = resolve_spec_deferring(&mut s, &files).unwrap().unwrap();
            let early = s.input.detection.clone().unwrap();
            assert!(early.warnings.is_empty() && early.measured_velocity.is_none());
            assert_eq!(
                (
                    early.velocity_unit,
                    early.time_units_per_frame,
                    early.velocity_scale
                ),
                (
                    want.velocity_unit,
                    want.time_units_per_frame,
                    want.velocity_scale
                )
            );
            assert_eq!(early.temperature_scale, want.temperature_scale);
            assert_eq!(
                early.implied_voxels_per_frame_per_unit,
                want.implied_voxels_per_frame_per_unit
            );
            assert_eq!(s.input.names, first.input.names);
            // the run's reads: the first `sampled` frames, each read as the run reads it
            let mut d = d;
            let mut n = 0;
            for f in files.iter().take(sampled) {
                let wanted = d.wants(f);
                let fire = s
                    .input
                    .read_reusing_sampled(f.frame, &f.path, None, &mut |raw| d.sample(f, raw))
                    .unwrap();
                // the run's frame is the lean read's
                assert!(fire.flame.is_none() && fire.fuel.is_none());
                assert_eq!(
                    fire.density,
                    s.input.read(f.frame, &f.path).unwrap().density
                );
                n += usize::from(wanted && !d.wants(f));
                if early_fit {
                    d.measure_when_sampled();
                }
            }
            // measured early exactly when the whole window was sampled
            assert_eq!(d.measured.is_some(), early_fit && sampled >= 14);
            // the window is frames 8-14 (seven around two thirds of 16)
            assert_eq!(n, sampled.clamp(7, 14) - 7, "{sampled}");
            assert_eq!(
                d.finish().unwrap(),
                want,
                "{sampled} frames sampled by the run (measured early: {early_fit})"
            );
        }
        // a run that used other units than the measurement ends with (the rules of
        // units_need_measurement and decide apart): an error naming the input and both
        let mut s = spec(given.clone());
        let mut d = resolve_spec_deferring(&mut s, &files).unwrap().unwrap();
        d.used.1 *= 2.0;
        let e = d.finish().unwrap_err();
        assert!(
            matches!(&e, Error::Param { field, .. } if field == "strict"),
            "{e:?}"
        );
        let e = e.to_string();
        let t = s.input.policy.temperature_scale;
        assert!(
            e.contains("input ")
                && e.contains("other units than the run used")
                && e.contains(&format!("temperature × {t} (the run: × {})", t * 2.0))
                && !e.contains("velocity")
                && !e.contains("--"),
            "{e}"
        );
        // the source leaves the magnitude open and no flag gives it: measured first
        let mut s = spec(SourceRequest::default());
        assert!(resolve_spec_deferring(&mut s, &files).unwrap().is_none());
        assert!(s.input.detection.unwrap().measured_velocity.is_some());
        // strict: measured first (a contradiction must stop the run before it writes)
        let mut s = spec(SourceRequest {
            strict: true,
            ..given.clone()
        });
        assert!(resolve_spec_deferring(&mut s, &files).is_err());
    }

    /// The frames coarsened as they arrive (boxes from the grid lists) give the samples of
    /// reading every frame first, bit for bit: the mantaflow plume, whose box grows every frame
    /// (so the measured box is the union) and which has a flame grid (the burning statistic);
    /// and a window with a frame that cannot be read goes the other way (the streamed reader
    /// declines it).
    #[test]
    fn frames_coarsened_on_arrival_give_the_samples_of_holding_them() {
        let dir = plume_dir();
        let mut input = FireInput::new(dir.join("fire_$F4.vdb").to_string_lossy());
        input.names = names_for(&preset(Some(Source::Mantaflow)), &GridNames::default());
        let files = input.resolve().unwrap();
        for window in [&files[9..16], &files[0..3], &files[4..11]] {
            let held = samples_holding(&input, window, true).unwrap().unwrap();
            assert_eq!(held.frames.len(), window.len());
            assert!(!held.burning.is_empty());
            let streamed = samples_streamed(&input, window, true).unwrap().unwrap();
            assert!(streamed == held, "{:?}", window[0].frame);
            // the in-process reader too
            let streamed = samples_streamed(&input, window, false).unwrap().unwrap();
            assert!(streamed == held, "{:?}", window[0].frame);
        }
        // a window whose middle file is not a VDB: not streamed; held, the sample ends there
        let tmp = tempfile::tempdir().unwrap();
        let mut bad = files[9..14].to_vec();
        for f in bad.iter_mut() {
            let to = tmp.path().join(f.path.file_name().unwrap());
            std::fs::copy(&f.path, &to).unwrap();
            f.path = to;
        }
        std::fs::write(&bad[3].path, b"not a vdb").unwrap();
        assert!(samples_streamed(&input, &bad, true).is_none());
        let held = samples_holding(&input, &bad, true).unwrap().unwrap();
        assert_eq!(held.frames.len(), 3);
    }

    /// The coarse grid of a frame is the voxel-by-voxel sums of the version before the x index
    /// table (main c07b0a4), bit for bit: frame boxes inside, across and past the measured box,
    /// block sizes 1 to 4 (the edge blocks cut), NaN and ±inf voxels (counted as 0).
    #[test]
    fn coarse_is_the_voxel_by_voxel_sums() {
        fn reference(f: &FireFrame, bx: &IndexBox, k: usize) -> Coarse {
            let d = bx.dims();
            let mut c = Coarse::zeros(d.map(|x| x.div_ceil(k)));
            let n = c.density.len();
            let mut cnt = vec![0u32; n];
            let fd = f.dims.as_array();
            let clean = |v: f32| if v.is_finite() { v } else { 0.0 };
            let off = [0, 1, 2].map(|a| f.bbox.min[a] as i64 - bx.min[a] as i64);
            let inside = |a: usize, v: usize| {
                let l = off[a] + v as i64;
                (0..d[a] as i64).contains(&l).then_some(l as usize)
            };
            let xs: Vec<usize> = (0..fd[0]).filter(|&i| inside(0, i).is_some()).collect();
            let cd = c.dims;
            for kz in 0..fd[2] {
                let Some(lz) = inside(2, kz) else { continue };
                for j in 0..fd[1] {
                    let Some(ly) = inside(1, j) else { continue };
                    let row = cd[0] * (ly / k + cd[1] * (lz / k));
                    let fr = f.dims.idx(0, j, kz);
                    for &i in &xs {
                        let ci = row + (off[0] + i as i64) as usize / k;
                        let fi = fr + i;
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
        let bits = |c: &Coarse| -> Vec<u32> {
            [&c.density, &c.temperature, &c.vel[0], &c.vel[1], &c.vel[2]]
                .into_iter()
                .flat_map(|g| g.iter().map(|v| v.to_bits()))
                .collect()
        };
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let bx = IndexBox::new([-2, 0, 3], [10, 8, 12]);
        for (min, max) in [
            ([-2, 0, 3], [10, 8, 12]),
            ([-6, -3, 0], [4, 5, 20]),
            ([1, 2, 4], [7, 6, 9]),
            ([8, 6, 10], [15, 13, 18]),
            ([20, 0, 3], [24, 8, 12]),
        ] {
            let mut f = FireFrame::zeroed(1, IndexBox::new(min, max), Transform::uniform(0.1));
            let n = f.len();
            let mut grids: Vec<&mut Vec<f32>> = vec![&mut f.density, &mut f.temperature];
            grids.extend(f.vel.iter_mut());
            for g in grids {
                for v in g.iter_mut() {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    *v = match x % 29 {
                        0 => f32::NAN,
                        1 => f32::INFINITY,
                        2 => -0.0,
                        _ => (x % 4001) as f32 / 400.0 - 5.0,
                    };
                }
            }
            assert!(n > 0);
            for k in 1..=4 {
                let (a, b) = (coarse(&f, &bx, k), reference(&f, &bx, k));
                assert_eq!(a.dims, b.dims);
                assert!(bits(&a) == bits(&b), "box {min:?}..{max:?}, k {k}");
            }
        }
    }

    /// A uniform flow keeps its speed (in the new voxels' units) in every block, edge blocks
    /// included, on a grid whose size no block count divides; density averages over the block.
    #[test]
    fn coarsening_keeps_a_uniform_velocity_at_the_grid_edges() {
        let mut c = Coarse::zeros([5, 7, 3]);
        c.density.fill(1.0);
        c.vel[0].fill(4.0);
        c.vel[1].fill(-2.0);
        let h = c.coarsen(2);
        assert_eq!(h.dims, [3, 4, 2]);
        for t in 0..h.density.len() {
            assert_eq!(
                (h.vel[0][t], h.vel[1][t], h.vel[2][t]),
                (2.0, -1.0, 0.0),
                "block {t}"
            );
        }
        // the corner block holds 1 of 8 voxels: density 1/8, the interior ones 1
        assert_eq!(h.density[h.idx(2, 3, 1)], 0.125);
        assert_eq!(h.density[h.idx(0, 0, 0)], 1.0);
    }

    /// xorshift64 for the bit-for-bit tests.
    struct Rng(u64);

    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        /// Uniform in [0, 1).
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Mostly ordinary values of mixed magnitude and sign, and the edges: ±0, 1, a
        /// subnormal, tiny and huge values.
        fn value(&mut self) -> f64 {
            match self.next() % 16 {
                0 => 0.0,
                1 => -0.0,
                2 => 1.0,
                3 => f64::MIN_POSITIVE / 8.0,
                4 => -1e-300,
                5 => 1e300,
                _ => (self.unit() - 0.5) * 10f64.powi((self.next() % 9) as i32 - 4),
            }
        }
    }

    fn obs_bits(o: &[Obs]) -> Vec<(usize, u64, u64, u64)> {
        o.iter()
            .map(|o| (o.field, o.dq.to_bits(), o.adv.to_bits(), o.q.to_bits()))
            .collect()
    }

    /// The transport fit's normal equations from the non-zero products only are the plain
    /// `Normal::add` of each full row, bit for bit: random rows of both fields in runs of any
    /// length, with ±0, subnormal, tiny and huge entries and weights of 0 and −0; with and
    /// without the motion term; and rows with ±∞ and NaN (added plainly).
    #[test]
    fn the_transport_normal_equations_are_the_plain_ones() {
        let mut r = Rng(0x9e37_79b9_7f4a_7c15);
        let bits = |n: &Normal<5>| -> Vec<u64> {
            n.a.iter()
                .flatten()
                .chain(&n.b)
                .map(|v| v.to_bits())
                .collect()
        };
        for case in 0..400 {
            let len = 1 + (r.next() % 40) as usize;
            let mut field = (r.next() % 2) as usize;
            let mut obs = Vec::new();
            let mut w = Vec::new();
            while obs.len() < len {
                for _ in 0..1 + r.next() % 6 {
                    let mut o = Obs {
                        field,
                        dq: r.value(),
                        adv: r.value(),
                        q: r.value(),
                    };
                    // rows with non-finite values in a quarter of the cases
                    if case % 4 == 3 && r.next().is_multiple_of(5) {
                        let bad =
                            [f64::INFINITY, f64::NEG_INFINITY, f64::NAN][r.next() as usize % 3];
                        match r.next() % 3 {
                            0 => o.dq = bad,
                            1 => o.adv = bad,
                            _ => o.q = bad,
                        }
                    }
                    obs.push(o);
                    w.push(match r.next() % 6 {
                        0 => 0.0,
                        1 => -0.0,
                        2 => 1.0,
                        _ => r.unit(),
                    });
                }
                field = 1 - field;
            }
            for motion in [true, false] {
                let mut plain = Normal::<5>::new();
                for (o, &wt) in obs.iter().zip(&w) {
                    let mut x = [0.0; 5];
                    x[0] = if motion { -o.adv } else { 0.0 };
                    x[1 + 2 * o.field] = -o.q;
                    x[2 + 2 * o.field] = 1.0;
                    plain.add(&x, o.dq, wt);
                }
                let fast = transport_normal(&obs, &w, motion);
                assert!(
                    bits(&fast) == bits(&plain),
                    "case {case}, motion {motion}: {:?} against {:?}",
                    (fast.a, fast.b),
                    (plain.a, plain.b)
                );
            }
        }
    }

    /// The trilinear sample is the generic one bit for bit: random grids with zeros, negative and
    /// infinite voxels (a corner of zero weight must not make 0·∞), at random, integer, edge,
    /// outside and NaN coordinates.
    #[test]
    fn the_trilinear_sample_is_the_plain_one() {
        let mut r = Rng(0x2545_f491_4f6c_dd1d);
        for _ in 0..200 {
            let d = [0; 3].map(|_| 2 + (r.next() % 6) as usize);
            let g: Vec<f32> = (0..d[0] * d[1] * d[2])
                .map(|_| match r.next() % 12 {
                    0 => 0.0,
                    1 => f32::INFINITY,
                    2 => -3.5,
                    _ => r.value() as f32,
                })
                .collect();
            for _ in 0..200 {
                let q = [0, 1, 2].map(|a| {
                    let n = (d[a] - 1) as f64;
                    match r.next() % 10 {
                        0 => (r.next() % d[a] as u64) as f64,
                        1 => n,
                        2 => n + 1e-9,
                        3 => -1e-12,
                        4 => -0.0,
                        5 => f64::NAN,
                        _ => r.unit() * n,
                    }
                });
                let (fast, plain) = (sample(&g, d, q), plain::sample(&g, d, q));
                assert_eq!(
                    fast.map(f64::to_bits),
                    plain.map(f64::to_bits),
                    "{d:?} at {q:?}"
                );
            }
        }
    }

    /// The lane maximum is the fold of `f32::max` over the finite values: random arrays of any
    /// length with NaN, ±∞, ±0 and negative values, all negative, all non-finite, empty.
    #[test]
    fn the_finite_maximum_is_the_folded_one() {
        let mut r = Rng(0x0bad_cafe_f00d_1234);
        let fold = |g: &[f32]| {
            g.iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0f32, f32::max)
        };
        for case in 0..300 {
            let n = (r.next() % 70) as usize;
            let g: Vec<f32> = (0..n)
                .map(|_| match r.next() % 10 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    2 => f32::NEG_INFINITY,
                    3 => -0.0,
                    4 => 0.0,
                    _ if case % 3 == 0 => -(r.unit() as f32),
                    _ => r.value() as f32,
                })
                .collect();
            let (a, b) = (finite_max(&g), fold(&g));
            assert!(a == b && (a > 0.0) == (b > 0.0), "{g:?}: {a} against {b}");
        }
    }

    /// Random coarse frames: a few blobs of density and heat moved along a velocity field between
    /// frames, with empty and negative voxels.
    fn random_frames(r: &mut Rng, dims: [usize; 3], n: usize) -> Vec<(Coarse, i64)> {
        let mut out = Vec::new();
        let centre = [0, 1, 2].map(|a| dims[a] as f64 * (0.3 + 0.4 * r.unit()));
        let vel = [0, 1, 2].map(|_| r.unit() - 0.5);
        for t in 0..n {
            let mut c = Coarse::zeros(dims);
            for z in 0..dims[2] {
                for y in 0..dims[1] {
                    for x in 0..dims[0] {
                        let i = c.idx(x, y, z);
                        let p = [x as f64, y as f64, z as f64];
                        let d2: f64 = (0..3)
                            .map(|a| (p[a] - centre[a] - 0.7 * vel[a] * t as f64).powi(2))
                            .sum();
                        let blob = (-d2 / 6.0).exp();
                        c.density[i] = if blob > 0.05 { blob as f32 } else { 0.0 };
                        c.temperature[i] = (blob * 2.0 + 0.01 * (r.unit() - 0.5)) as f32;
                        for a in 0..3 {
                            c.vel[a][i] = (vel[a] + 0.1 * (r.unit() - 0.5)) as f32;
                        }
                    }
                }
            }
            out.push((c, 3 + 2 * t as i64));
        }
        out
    }

    /// The observations from the voxels found once, the fit from the sparse normal equations and
    /// the single-pass residuals, and so the measured velocity are main 202c3ae's bit for bit:
    /// random moving blobs at several scales (none, 0, small, large: samples falling outside the
    /// box), random observations with zero, tiny, huge and non-finite values, and the mantaflow
    /// plume's samples (whose fit halves the grid twice) over three windows.
    #[test]
    fn the_velocity_fit_is_the_plain_one_bit_for_bit() {
        let mut r = Rng(0x1234_5678_9abc_def1);
        for dims in [[9, 11, 7], [16, 12, 20], [3, 5, 4], [2, 8, 8]] {
            let frames = random_frames(&mut r, dims, 7);
            let voxels = signal_voxels(&frames);
            for s in [None, Some(0.0), Some(0.37), Some(1.0), Some(6.5)] {
                let fast = observations(&frames, &voxels, s);
                let plain = plain::observations(&frames, s);
                assert!(obs_bits(&fast) == obs_bits(&plain), "{dims:?} at {s:?}");
                let (a, b) = (continuity_fit(&fast), plain::continuity_fit(&plain));
                assert_eq!(
                    a.map(|(s, f)| (s.to_bits(), f.to_bits())),
                    b.map(|(s, f)| (s.to_bits(), f.to_bits())),
                    "{dims:?} at {s:?}"
                );
            }
        }
        for case in 0..60 {
            let n = 16 + (r.next() % 300) as usize;
            let obs: Vec<Obs> = (0..n)
                .map(|k| {
                    let mut o = Obs {
                        field: usize::from(k * 3 > n * (1 + case % 2)),
                        dq: r.value(),
                        adv: r.value(),
                        q: r.value(),
                    };
                    if case % 5 == 4 && r.next().is_multiple_of(40) {
                        o.q = [f64::INFINITY, f64::NAN][r.next() as usize % 2];
                    }
                    o
                })
                .collect();
            let (a, b) = (continuity_fit(&obs), plain::continuity_fit(&obs));
            assert_eq!(
                a.map(|(s, f)| (s.to_bits(), f.to_bits())),
                b.map(|(s, f)| (s.to_bits(), f.to_bits())),
                "random observations, case {case}"
            );
        }
        let dir = plume_dir();
        let mut input = FireInput::new(dir.join("fire_$F4.vdb").to_string_lossy());
        input.names = names_for(&preset(Some(Source::Mantaflow)), &GridNames::default());
        let files = input.resolve().unwrap();
        let mut halved = 0;
        for window in [&files[7..14], &files[0..7], &files[9..16]] {
            let samples = samples_holding(&input, window, true).unwrap().unwrap();
            let (fast, plain) = (
                measure_velocity(&samples).unwrap(),
                plain::measure_velocity(&samples).unwrap(),
            );
            let key = |m: &MeasuredVelocity| {
                (
                    m.voxels_per_frame_per_unit.to_bits(),
                    m.fit.to_bits(),
                    m.coarsened,
                    m.frames.clone(),
                )
            };
            assert_eq!(key(&fast), key(&plain), "window from {}", window[0].frame);
            halved = halved.max(fast.coarsened);
        }
        assert!(halved >= 4, "the plume's fit halves the grid ({halved})");
    }

    /// The measurement's velocity fit as main 202c3ae had it (generic trilinear sample, full
    /// 5x5 outer products, residuals from the rebuilt rows, every voxel scanned per round): the
    /// reference the faster forms must equal bit for bit.
    mod plain {
        use super::super::{speed_p90, Coarse, MeasuredVelocity, Normal, Obs, Samples};

        pub(super) fn sample(g: &[f32], d: [usize; 3], q: [f64; 3]) -> Option<f64> {
            let mut i0 = [0usize; 3];
            let mut w = [0f64; 3];
            for a in 0..3 {
                if !(q[a] >= 0.0 && q[a] <= (d[a] - 1) as f64) {
                    return None;
                }
                let f = q[a].floor().min((d[a] - 2) as f64);
                i0[a] = f as usize;
                w[a] = q[a] - f;
            }
            let mut s = 0.0;
            for c in 0..8 {
                let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
                let mut wt = 1.0;
                for a in 0..3 {
                    wt *= if o[a] == 1 { w[a] } else { 1.0 - w[a] };
                }
                if wt != 0.0 {
                    let i = [0, 1, 2].map(|a| i0[a] + o[a]);
                    s += wt * g[i[0] + d[0] * (i[1] + d[1] * i[2])] as f64;
                }
            }
            Some(s)
        }

        pub(super) fn observations(frames: &[(Coarse, i64)], s: Option<f64>) -> Vec<Obs> {
            let mut out = Vec::new();
            let mut scale = [0f64; 2];
            let mut count = [0usize; 2];
            for w in frames.windows(3) {
                let (a, b, c) = (&w[0].0, &w[1].0, &w[2].0);
                let step = (w[2].1 - w[0].1) as f64 / 2.0;
                let d = b.dims;
                if d.iter().any(|&n| n < 3) {
                    continue;
                }
                for field in 0..2 {
                    fn g(f: &Coarse, field: usize) -> &[f32] {
                        if field == 0 {
                            &f.density
                        } else {
                            &f.temperature
                        }
                    }
                    let (ga, gb, gc) = (g(a, field), g(b, field), g(c, field));
                    // voxels where the field is below 1 % of its peak in the triple carry no signal,
                    // only noise around zero (and would collapse the robust scale)
                    let peak = [ga, gb, gc]
                        .iter()
                        .flat_map(|v| v.iter())
                        .fold(0f32, |m, &v| if v.is_finite() { m.max(v.abs()) } else { m });
                    let floor = 0.01 * peak;
                    for z in 1..d[2] - 1 {
                        for y in 1..d[1] - 1 {
                            for x in 1..d[0] - 1 {
                                let i = b.idx(x, y, z);
                                if ga[i].abs().max(gb[i].abs()).max(gc[i].abs()) < floor {
                                    continue;
                                }
                                let dq = (gc[i] - ga[i]) as f64 / (2.0 * step);
                                let q = gb[i] as f64;
                                let u = [0, 1, 2].map(|k| b.vel[k][i] as f64);
                                let adv = match s {
                                    Some(s) if s > 0.0 => {
                                        let h = s * step;
                                        let p = [x as f64, y as f64, z as f64];
                                        let fwd = sample(gb, d, [0, 1, 2].map(|k| p[k] + h * u[k]));
                                        let back =
                                            sample(gb, d, [0, 1, 2].map(|k| p[k] - h * u[k]));
                                        match (fwd, back) {
                                            (Some(f), Some(bk)) => (f - bk) / (2.0 * h),
                                            _ => continue,
                                        }
                                    }
                                    _ => {
                                        let grad = [
                                            (gb[b.idx(x + 1, y, z)] - gb[b.idx(x - 1, y, z)])
                                                as f64,
                                            (gb[b.idx(x, y + 1, z)] - gb[b.idx(x, y - 1, z)])
                                                as f64,
                                            (gb[b.idx(x, y, z + 1)] - gb[b.idx(x, y, z - 1)])
                                                as f64,
                                        ];
                                        (0..3).map(|k| u[k] * grad[k] / 2.0).sum()
                                    }
                                };
                                if (dq == 0.0 && adv == 0.0) || !(dq.is_finite() && adv.is_finite())
                                {
                                    continue;
                                }
                                scale[field] += dq * dq;
                                count[field] += 1;
                                out.push(Obs { field, dq, adv, q });
                            }
                        }
                    }
                }
            }
            let rms = [0, 1].map(|f| (scale[f] / count[f].max(1) as f64).sqrt());
            out.retain(|o| rms[o.field] > 0.0);
            for o in &mut out {
                let r = rms[o.field];
                o.dq /= r;
                o.adv /= r;
                o.q /= r;
            }
            out
        }

        pub(super) fn continuity_fit(obs: &[Obs]) -> Option<(f64, f64)> {
            if obs.len() < 16 {
                return None;
            }
            let row = |o: &Obs, motion: bool| -> [f64; 5] {
                let mut x = [0.0; 5];
                x[0] = if motion { -o.adv } else { 0.0 };
                x[1 + 2 * o.field] = -o.q;
                x[2 + 2 * o.field] = 1.0;
                x
            };
            let solve = |w: &[f64], motion: bool| -> Option<[f64; 5]> {
                let mut n = Normal::<5>::new();
                for (o, &wt) in obs.iter().zip(w) {
                    n.add(&row(o, motion), o.dq, wt);
                }
                for i in 0..5 {
                    if n.a[i][i] == 0.0 {
                        n.a[i][i] = 1.0;
                    }
                }
                n.solve()
            };
            let resid = |p: &[f64; 5], o: &Obs, motion: bool| -> f64 {
                let x = row(o, motion);
                o.dq - (0..5).map(|i| x[i] * p[i]).sum::<f64>()
            };
            let mut w = vec![1.0; obs.len()];
            let mut p = solve(&w, true)?;
            for _ in 0..8 {
                let mut r: Vec<f64> = obs.iter().map(|o| resid(&p, o, true).abs()).collect();
                let mid = r.len() / 2;
                let mad = *r.select_nth_unstable_by(mid, f64::total_cmp).1;
                // Tukey's cut at 4.685 robust standard deviations (never below a tenth of the RMS
                // residual, so a majority of near-perfect voxels cannot zero every other weight)
                let rms = (r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64).sqrt();
                let cut = (4.685 * 1.4826 * mad).max(0.1 * rms).max(1e-12);
                for (wt, o) in w.iter_mut().zip(obs) {
                    let u = resid(&p, o, true) / cut;
                    *wt = if u.abs() < 1.0 {
                        (1.0 - u * u).powi(2)
                    } else {
                        0.0
                    };
                }
                p = solve(&w, true)?;
            }
            let sse = |p: &[f64; 5], motion: bool| -> f64 {
                obs.iter()
                    .zip(&w)
                    .map(|(o, wt)| wt * resid(p, o, motion).powi(2))
                    .sum()
            };
            let p0 = solve(&w, false)?;
            let (s1, s0) = (sse(&p, true), sse(&p0, false));
            let fit = if s0 > 0.0 {
                (s1 / s0).clamp(0.0, 1.0)
            } else {
                1.0
            };
            Some((p[0], fit))
        }

        pub(super) fn measure_velocity(s: &Samples) -> Option<MeasuredVelocity> {
            // the samples' grids as they are until the first halving (no copy of them)
            let mut frames = std::borrow::Cow::Borrowed(&s.frames[..]);
            let mut factor = 1usize;
            let solve = |frames: &[(Coarse, i64)]| -> Option<(f64, f64)> {
                let mut est = continuity_fit(&observations(frames, None))?;
                for _ in 0..12 {
                    if !(est.0.is_finite() && est.0 > 0.0) {
                        return None;
                    }
                    let next = continuity_fit(&observations(frames, Some(est.0)))?;
                    let done = (next.0 / est.0 - 1.0).abs() < 1e-3;
                    est = next;
                    if done {
                        break;
                    }
                }
                Some(est)
            };
            let mut est = solve(&frames)?;
            for _ in 0..3 {
                let disp = est.0.abs() * speed_p90(&frames);
                if disp <= 1.0 || frames[0].0.dims.iter().any(|&n| n < 24) {
                    break;
                }
                frames = std::borrow::Cow::Owned(
                    frames.iter().map(|(c, f)| (c.coarsen(2), *f)).collect(),
                );
                factor *= 2;
                est = solve(&frames)?;
            }
            let (scale, fit) = est;
            if !(scale.is_finite() && scale > 0.0) {
                return None;
            }
            // the coarse velocity is in coarse voxels per unit, so the scale is in fine voxels per frame
            // per unit at every level
            Some(MeasuredVelocity {
                voxels_per_frame_per_unit: scale,
                fit,
                frames: s.frames.iter().map(|f| f.1).collect(),
                coarsened: factor as u32,
            })
        }
    }
}
