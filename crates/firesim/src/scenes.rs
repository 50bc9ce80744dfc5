//! The six built-in scenes (named after the scenes of Choi et al. 2021) and the frame loop.
//!
//! Domain: `nx×ny×nz` cells of edge `h = 2/ny` world units (the domain is 2 units tall), x and z
//! centred on 0, floor at y = 0. Emitter paths are written in fractions of the domain extents so a
//! preset looks the same at any resolution. See docs/firesim.md.

use std::time::Instant;

use super::solver::{Emitter, Shape, Solver, SolverParams};
use fireflakes_base::error::{Error, Result};
use fireflakes_base::field::FireFrame;
use fireflakes_base::meta::MetaValue;
use fireflakes_base::rng::{Counter, Stream};

/// Names of the presets, in documentation order.
pub const PRESETS: [&str; 6] = [
    "attack",
    "down",
    "fireball",
    "hellfire",
    "rotating-fireball",
    "running",
];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Attack,
    Down,
    Fireball,
    Hellfire,
    RotatingFireball,
    Running,
}

/// A preset: what moves and burns, plus the solver constants it runs with.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneSpec {
    pub name: &'static str,
    pub description: &'static str,
    /// Frames the preset is meant to run (the CLI default for `--frames`).
    pub default_frames: usize,
    pub solver: SolverParams,
    kind: Kind,
}

/// The run parameters of one scene (from the command line).
#[derive(Clone, Debug, PartialEq)]
pub struct SceneParams {
    pub name: String,
    /// Cells `[nx, ny, nz]`, y up.
    pub res: [usize; 3],
    pub frames: usize,
    pub fps: f32,
    pub seed: u64,
}

impl SceneParams {
    /// The paper's resolution (65×130×130), 24 fps, seed 0 and the preset's default frame count.
    pub fn new(spec: &SceneSpec) -> Self {
        SceneParams {
            name: spec.name.to_string(),
            res: [65, 130, 130],
            frames: spec.default_frames,
            fps: 24.0,
            seed: 0,
        }
    }

    /// Reject sizes and rates the solver cannot run.
    pub fn validate(&self) -> Result<()> {
        if self.res.iter().any(|&n| n < 4) {
            return Err(Error::param(
                "res",
                format!(
                    "{}x{}x{}: every axis needs at least 4 cells",
                    self.res[0], self.res[1], self.res[2]
                ),
            ));
        }
        let axis = fireflakes_base::limits::MAX_AXIS_VOXELS;
        if self.res.iter().any(|&n| n as u64 > axis) {
            return Err(Error::param(
                "res",
                format!(
                    "{}x{}x{}: an axis is longer than the {axis} cells the flake kernels take",
                    self.res[0], self.res[1], self.res[2]
                ),
            ));
        }
        let cells = self.res.iter().map(|&n| n as u64).product::<u64>();
        if cells > 400_000_000 {
            return Err(Error::param(
                "res",
                format!("{cells} cells is more than the 4e8 this solver allows"),
            ));
        }
        fireflakes_base::limits::SCENE_FRAMES
            .check(self.frames as u64)
            .map_err(|m| Error::param("frames", m))?;
        fireflakes_base::limits::FPS
            .check(self.fps)
            .map_err(|m| Error::param("fps", m))?;
        Ok(())
    }
}

/// The scene's parameters as typed file metadata (`fireflakes_scene`, …; docs/firesim.md).
pub fn scene_metadata(spec: &SceneSpec, p: &SceneParams) -> Vec<(String, MetaValue)> {
    let (h, origin) = domain(p.res);
    let sp = &spec.solver;
    let key = |k: &str| format!("fireflakes_{k}");
    let st = |k: &str, v: String| (key(k), MetaValue::Str(v));
    vec![
        st("scene", spec.name.to_string()),
        st("scene_description", spec.description.to_string()),
        st("res", format!("{}x{}x{}", p.res[0], p.res[1], p.res[2])),
        (key("frames"), MetaValue::Int(p.frames as i64)),
        (key("fps"), MetaValue::Float(p.fps as f64)),
        (key("seed"), MetaValue::Int(p.seed as i64)),
        (key("voxel_size"), MetaValue::Float(h as f64)),
        st("origin", format!("{} {} {}", origin[0], origin[1], origin[2])),
        st("velocity_units", "world units per second".to_string()),
        st("temperature_units", "dimensionless, ambient 0".to_string()),
        st(
            "solver",
            format!(
                "MAC grid, MacCormack {}, MGPCG tol {:e}, cfl {}, ignition {}, burn_rate {}, heat_release {}, smoke_yield {}, buoyancy {}, density_weight {}, cooling_radiative {}, cooling_linear {}, smoke_decay {}, vorticity {}",
                sp.maccormack,
                sp.tolerance,
                sp.cfl,
                sp.ignition,
                sp.burn_rate,
                sp.heat_release,
                sp.smoke_yield,
                sp.buoyancy,
                sp.density_weight,
                sp.cooling_radiative,
                sp.cooling_linear,
                sp.smoke_decay,
                sp.vorticity
            ),
        ),
    ]
}

/// Parse `65x130x130` (also `×` or `,` as separators).
pub fn parse_res(s: &str) -> Result<[usize; 3]> {
    let parts: Vec<&str> = s.split(['x', 'X', '×', ',']).collect();
    let bad = || {
        Error::param(
            "res",
            format!("{s:?}: expected NXxNYxNZ, e.g. 65x130x130 (y up)"),
        )
    };
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut r = [0usize; 3];
    for (i, p) in parts.iter().enumerate() {
        r[i] = p.trim().parse().map_err(|_| bad())?;
    }
    Ok(r)
}

/// Look up a preset by name.
pub fn preset(name: &str) -> Result<SceneSpec> {
    let base = SolverParams::default();
    let (kind, description, frames, solver) = match name {
        "attack" => (
            Kind::Attack,
            "a burning ball swung fast back and forth like a weapon strike",
            120,
            base,
        ),
        "down" => (
            Kind::Down,
            "a burning block that hangs, falls, hits the floor and bounces",
            100,
            base,
        ),
        "fireball" => (
            Kind::Fireball,
            "explosive fuel bursts that balloon out and roll upwards",
            120,
            SolverParams {
                heat_release: 1.6,
                vorticity: 0.8,
                ..base
            },
        ),
        "hellfire" => (
            Kind::Hellfire,
            "a wide, tall, steady blaze from a flickering floor source",
            150,
            SolverParams {
                buoyancy: 2.5,
                ..base
            },
        ),
        "rotating-fireball" => (
            Kind::RotatingFireball,
            "a burning ball orbiting a vertical axis",
            120,
            base,
        ),
        "running" => (
            Kind::Running,
            "a burning upright capsule running across the domain and turning back",
            120,
            base,
        ),
        _ => {
            return Err(Error::param(
                "scene",
                format!("unknown scene {name:?}; valid: {}", PRESETS.join(", ")),
            ))
        }
    };
    let name = PRESETS.iter().find(|p| **p == name).copied().unwrap_or("");
    Ok(SceneSpec {
        name,
        description,
        default_frames: frames,
        solver,
        kind,
    })
}

/// Voxel size and world position of cell (0,0,0) for a resolution (see module docs).
pub fn domain(res: [usize; 3]) -> (f32, [f64; 3]) {
    let h = 2.0 / res[1] as f64;
    let origin = [
        -0.5 * res[0] as f64 * h + 0.5 * h,
        0.5 * h,
        -0.5 * res[2] as f64 * h + 0.5 * h,
    ];
    (h as f32, origin)
}

/// Domain extents and seeded variations used by the emitter paths.
#[derive(Clone, Copy, Debug)]
struct Ctx {
    x: f32,
    y: f32,
    z: f32,
    m: f32,
    phase: f32,
    amp: f32,
    seed: u64,
}

fn smoothstep(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl SceneSpec {
    fn ctx(&self, res: [usize; 3], seed: u64) -> Ctx {
        let (h, _) = domain(res);
        let mut c = Counter::new(seed, 0, self.kind as u64, Stream::Scene);
        let x = res[0] as f32 * h;
        let z = res[2] as f32 * h;
        Ctx {
            x,
            y: res[1] as f32 * h,
            z,
            m: x.min(z),
            phase: c.uniform(),
            amp: 0.9 + 0.2 * c.uniform(),
            seed,
        }
    }

    /// Shapes (without velocities) and their emission settings at time `t`.
    fn shapes_at(&self, c: &Ctx, t: f32, out: &mut Vec<Emitter>) {
        out.clear();
        match self.kind {
            Kind::Attack => {
                // strike (35% of the period, smoothstep) then slow return
                let period = 1.2;
                let ph = (t / period + c.phase).fract();
                let s = if ph < 0.35 {
                    smoothstep(ph / 0.35)
                } else {
                    1.0 - smoothstep((ph - 0.35) / 0.65)
                };
                let a = 0.25 * c.z * c.amp;
                let zz = -a + 2.0 * a * s;
                let yy = 0.3 * c.y + 0.08 * c.y * (std::f32::consts::PI * s).sin();
                let mut e = Emitter::new(Shape::Sphere {
                    centre: [0.0, yy, zz],
                    radius: 0.1 * c.m,
                });
                e.fuel = 1.2;
                out.push(e);
            }
            Kind::Down => {
                let t0 = 0.3 + 0.2 * c.phase;
                let g = 3.0;
                let half = [0.12 * c.m, 0.05 * c.y, 0.12 * c.m];
                let y0 = 0.7 * c.y;
                let floor = half[1] + 0.02 * c.y;
                let fall = y0 - floor;
                let t_hit = (2.0 * fall / g).sqrt();
                let v_hit = g * t_hit;
                let restitution = 0.3;
                let tt = (t - t0).max(0.0);
                let y = if tt < t_hit {
                    y0 - 0.5 * g * tt * tt
                } else {
                    // one bounce, then resting on the floor
                    let vb = restitution * v_hit;
                    let tb = tt - t_hit;
                    let t_air = 2.0 * vb / g;
                    if tb < t_air {
                        floor + vb * tb - 0.5 * g * tb * tb
                    } else {
                        floor
                    }
                };
                let mut e = Emitter::new(Shape::Box {
                    centre: [0.0, y, 0.0],
                    half,
                });
                e.fuel = 1.1;
                out.push(e);
            }
            Kind::Fireball => {
                // a burst every 2.5 s: four seeded fuel lumps that expand, collide and roll up
                let period = 2.5;
                let tt = t + 0.1 * c.phase * period;
                let burst_ix = (tt / period).floor();
                let ph = tt - burst_ix * period;
                if ph < 0.4 {
                    let burst = ph < 0.25;
                    let grow = 1.0 + 1.5 * smoothstep(ph / 0.4);
                    for lump in 0..4u64 {
                        let mut rc =
                            Counter::new(c.seed, burst_ix as i64, 100 + lump, Stream::Scene);
                        let off = [0, 1, 2].map(|_| (2.0 * rc.uniform() - 1.0) * 0.09 * c.m);
                        let r = (0.05 + 0.03 * rc.uniform()) * c.m * grow;
                        let mut e = Emitter::new(Shape::Sphere {
                            centre: [off[0], 0.22 * c.y + off[1], off[2]],
                            radius: r,
                        });
                        e.solid = false;
                        e.fuel = 2.5 * c.amp;
                        e.temperature = 1.5;
                        e.smoke = 2.0;
                        e.expansion = if burst { 8.0 } else { 0.0 };
                        e.flicker = 0.6;
                        e.shell = 2.0;
                        out.push(e);
                    }
                }
            }
            Kind::Hellfire => {
                let mut e = Emitter::new(Shape::Box {
                    centre: [0.0, 0.03 * c.y, 0.0],
                    half: [0.4 * c.x, 0.03 * c.y, 0.4 * c.z],
                });
                e.solid = false;
                e.fuel = 1.3 * c.amp;
                e.temperature = 1.0;
                e.flicker = 0.7;
                e.shell = 1.0;
                out.push(e);
                // a slowly wandering hot core keeps the blaze tall and uneven
                let a = 0.15 * c.z;
                let zc = a * (1.7 * t + 6.0 * c.phase).sin();
                let xc = 0.15 * c.x * (1.1 * t + 3.0 * c.phase).cos();
                let mut core = Emitter::new(Shape::Sphere {
                    centre: [xc, 0.08 * c.y, zc],
                    radius: 0.1 * c.m,
                });
                core.solid = false;
                core.fuel = 2.0;
                core.temperature = 1.2;
                core.flicker = 0.4;
                out.push(core);
            }
            Kind::RotatingFireball => {
                let w = std::f32::consts::TAU / 1.6 * c.amp;
                let ang = w * t + std::f32::consts::TAU * c.phase;
                let r = 0.28 * c.m;
                let mut e = Emitter::new(Shape::Sphere {
                    centre: [r * ang.cos(), 0.3 * c.y, r * ang.sin()],
                    radius: 0.09 * c.m,
                });
                e.fuel = 1.4;
                e.temperature = 1.2;
                out.push(e);
            }
            Kind::Running => {
                // across in 2 s, abrupt turn, back; bobbing with the stride
                let leg = 2.0 / c.amp;
                let ph = (t / leg + 0.25 * c.phase) % 2.0;
                let s = if ph < 1.0 { ph } else { 2.0 - ph };
                let zz = -0.38 * c.z + 0.76 * c.z * s;
                let bob = 0.015 * c.y * (std::f32::consts::TAU * 3.0 * t).sin().abs();
                let r = 0.06 * c.m;
                let base = 0.02 * c.y + r + bob;
                let mut e = Emitter::new(Shape::Capsule {
                    a: [0.0, base, zz],
                    b: [0.0, base + 0.2 * c.y, zz],
                    radius: r,
                });
                e.fuel = 1.2;
                out.push(e);
            }
        }
    }

    /// Emitters at time `t` with velocities from central differences of their paths.
    pub fn emitters_at(&self, res: [usize; 3], seed: u64, t: f32) -> Vec<Emitter> {
        let c = self.ctx(res, seed);
        let mut now = Vec::new();
        let mut before = Vec::new();
        let mut after = Vec::new();
        let eps = 1e-3;
        self.shapes_at(&c, t, &mut now);
        self.shapes_at(&c, t - eps, &mut before);
        self.shapes_at(&c, t + eps, &mut after);
        if before.len() == now.len() && after.len() == now.len() {
            for i in 0..now.len() {
                let a = before[i].shape.centre();
                let b = after[i].shape.centre();
                now[i].velocity = [0, 1, 2].map(|k| (b[k] - a[k]) / (2.0 * eps));
            }
        }
        now
    }
}

impl SceneSpec {
    /// Whether the scene has solid (obstacle) bodies: `attack`, `down`, `rotating-fireball`,
    /// `running`.
    pub fn has_solids(&self, res: [usize; 3], seed: u64) -> bool {
        // the solid bodies exist at every time of these presets; probe a few instants
        (0..8).any(|k| {
            self.emitters_at(res, seed, 0.3 * k as f32)
                .iter()
                .any(|e| e.solid)
        })
    }

    /// The signed distance (world units, negative inside) to the union of the solid bodies at the
    /// end of frame `frame` (time `frame / fps`, when `simulate` hands the frame out), sampled at
    /// the cell centres of the scene's grid (x fastest). `None` when no solid body exists then.
    pub fn solid_sdf(&self, params: &SceneParams, frame: i64) -> Option<Vec<f32>> {
        let t = frame as f32 / params.fps;
        let solids: Vec<Emitter> = self
            .emitters_at(params.res, params.seed, t)
            .into_iter()
            .filter(|e| e.solid)
            .collect();
        if solids.is_empty() {
            return None;
        }
        let (h, origin) = domain(params.res);
        let [nx, ny, nz] = params.res;
        let mut out = Vec::with_capacity(nx * ny * nz);
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let p = [
                        (origin[0] + i as f64 * h as f64) as f32,
                        (origin[1] + j as f64 * h as f64) as f32,
                        (origin[2] + k as f64 * h as f64) as f32,
                    ];
                    let d = solids
                        .iter()
                        .map(|e| e.shape.sdf(p))
                        .fold(f32::INFINITY, f32::min);
                    out.push(d);
                }
            }
        }
        Some(out)
    }
}

/// What a run did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SceneStats {
    pub frames: usize,
    pub substeps: usize,
    /// Largest face speed at the end of each frame (world units/s).
    pub max_speed: Vec<f32>,
    /// Largest temperature at the end of each frame.
    pub max_temperature: Vec<f32>,
    /// Worst `max|∇·u − s|·dt` after any projection.
    pub max_divergence: f32,
    pub pcg_max_iterations: usize,
    pub pcg_mean_iterations: f32,
    /// Projections that hit the iteration cap before the tolerance.
    pub unconverged: usize,
    pub seconds: f64,
    /// Seconds in advection, sources+forces, projection (see `Solver::timings`).
    pub phase_seconds: [f64; 3],
}

fn first_non_finite(f: &FireFrame) -> Option<&'static str> {
    f.scalar_grids()
        .into_iter()
        .find(|(_, g)| g.iter().any(|v| !v.is_finite()))
        .map(|(n, _)| n)
}

/// Run a scene, handing each frame (numbered from 1) to `on_frame` as it is finished.
pub fn simulate(
    spec: &SceneSpec,
    params: &SceneParams,
    mut on_frame: impl FnMut(FireFrame) -> Result<()>,
) -> Result<SceneStats> {
    params.validate()?;
    let start = Instant::now();
    let (h, origin) = domain(params.res);
    let mut solver = Solver::new(params.res, h, origin, spec.solver.clone(), params.seed);
    let frame_dt = 1.0 / params.fps;
    let mut stats = SceneStats::default();
    let mut iters_total = 0usize;
    for frame in 1..=params.frames as i64 {
        let mut remaining = frame_dt;
        let mut t = (frame - 1) as f32 * frame_dt;
        while remaining > 1e-7 {
            let probe = spec.emitters_at(params.res, params.seed, t);
            let es = probe.iter().map(|e| e.max_speed()).fold(0.0f32, f32::max);
            let dt = solver.substep_dt(remaining, frame_dt, es);
            let emitters = spec.emitters_at(params.res, params.seed, t + dt);
            let st = solver.step(dt, &emitters);
            stats.substeps += 1;
            iters_total += st.solve.iterations;
            stats.pcg_max_iterations = stats.pcg_max_iterations.max(st.solve.iterations);
            if !st.solve.converged {
                stats.unconverged += 1;
            }
            stats.max_divergence = stats.max_divergence.max(st.divergence);
            remaining -= dt;
            t += dt;
        }
        let f = solver.to_frame(frame);
        if let Some(g) = first_non_finite(&f) {
            return Err(Error::Solver {
                scene: spec.name.to_string(),
                frame,
                msg: format!("grid {g} became non-finite (solver blew up)"),
            });
        }
        stats.max_speed.push(solver.max_speed());
        stats
            .max_temperature
            .push(f.temperature.iter().fold(0.0f32, |m, v| m.max(*v)));
        stats.frames += 1;
        on_frame(f)?;
    }
    stats.pcg_mean_iterations = iters_total as f32 / stats.substeps.max(1) as f32;
    stats.seconds = start.elapsed().as_secs_f64();
    stats.phase_seconds = solver.timings;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_preset_lists_the_valid_names() {
        let e = preset("campfire").unwrap_err();
        let s = e.to_string();
        for p in PRESETS {
            assert!(s.contains(p), "{s}");
        }
        assert!(matches!(e, Error::Param { .. }));
        for p in PRESETS {
            assert_eq!(preset(p).unwrap().name, p);
        }
    }

    #[test]
    fn res_parsing_and_validation() {
        assert_eq!(parse_res("65x130x130").unwrap(), [65, 130, 130]);
        assert_eq!(parse_res("16×32×16").unwrap(), [16, 32, 16]);
        assert!(parse_res("16x32").is_err());
        assert!(parse_res("axbxc").is_err());
        let spec = preset("down").unwrap();
        let mut p = SceneParams::new(&spec);
        p.res = [3, 32, 16];
        let field = |e: Error| match e {
            Error::Param { field, .. } => field,
            e => panic!("{e}"),
        };
        assert_eq!(field(p.validate().unwrap_err()), "res");
        // under the cell cap (4 × 4 × (2^24 + 1) ≈ 2.7e8) but an axis over the kernels' limit
        p.res = [4, 4, (1 << 24) + 1];
        let e = p.validate().unwrap_err();
        assert!(
            e.to_string().contains("longer than the 16777216 cells"),
            "{e}"
        );
        assert_eq!(field(e), "res");
        p.res = [4, 4, 1 << 24];
        assert!(p.validate().is_ok());
        p.res = [16, 32, 16];
        p.fps = 0.0;
        assert_eq!(field(p.validate().unwrap_err()), "fps");
    }

    #[test]
    fn domain_is_two_units_tall_and_centred() {
        let (h, o) = domain([65, 130, 130]);
        assert!((h as f64 - 2.0 / 130.0).abs() < 1e-9);
        // outer faces: x in [-0.5, 0.5], y in [0, 2], z in [-1, 1]
        assert!((o[0] - 0.5 * h as f64 + 0.5).abs() < 1e-6);
        assert!((o[1] - 0.5 * h as f64).abs() < 1e-9);
        assert!((o[2] - 0.5 * h as f64 + 1.0).abs() < 1e-6);
    }

    #[test]
    fn solid_sdfs_follow_the_moving_bodies() {
        let spec = preset("rotating-fireball").unwrap();
        let mut p = SceneParams::new(&spec);
        p.res = [16, 32, 16];
        assert!(spec.has_solids(p.res, 0));
        let a = spec.solid_sdf(&p, 3).unwrap();
        let b = spec.solid_sdf(&p, 12).unwrap();
        assert_eq!(a.len(), 16 * 32 * 16);
        assert!(
            a.iter().any(|&d| d < 0.0),
            "the sphere is inside the domain"
        );
        assert_ne!(a, b, "the body moves");
        // the minimum is about minus the radius (0.09 · min extent; h = 1/16)
        let (h, _) = domain(p.res);
        let r = 0.09 * 16.0 * h;
        let min = a.iter().fold(f32::INFINITY, |m, &d| m.min(d));
        assert!(min <= -r + h && min >= -r - 1e-4, "{min} vs {}", -r);
        // fireball and hellfire have no solid bodies
        for name in ["fireball", "hellfire"] {
            let s = preset(name).unwrap();
            assert!(!s.has_solids(p.res, 0));
            assert!(s
                .solid_sdf(
                    &SceneParams {
                        res: p.res,
                        ..SceneParams::new(&s)
                    },
                    3
                )
                .is_none());
        }
    }

    #[test]
    fn emitter_velocity_is_the_path_derivative() {
        let spec = preset("rotating-fireball").unwrap();
        let res = [16, 32, 16];
        let e = spec.emitters_at(res, 3, 0.5);
        assert_eq!(e.len(), 1);
        let c = e[0].shape.centre();
        // orbit: velocity is horizontal and perpendicular to the radius
        let v = e[0].velocity;
        assert!(v[1].abs() < 1e-2);
        let radial = c[0] * v[0] + c[2] * v[2];
        assert!(radial.abs() < 1e-2 * (v[0].hypot(v[2])), "{radial}");
        let speed = v[0].hypot(v[2]);
        let r = c[0].hypot(c[2]);
        let ctx = spec.ctx(res, 3);
        let w = std::f32::consts::TAU / 1.6 * ctx.amp;
        assert!((speed - w * r).abs() < 1e-2 * speed, "{speed} {}", w * r);
        // deterministic per seed, different across seeds
        assert_eq!(spec.emitters_at(res, 3, 0.5), e);
        assert_ne!(spec.emitters_at(res, 4, 0.5), e);
    }
}
