//! The ember flags of `run` / `calibrate` (one group, flattened into [`super::run::RunArgs`]):
//! `--preset`, the life cycle, tumbling, wind and turbulence, collisions and the emission mask
//! (docs/physics.md, "Embers"). Every flag left out takes the preset's value.

use super::choice::choice;
use fireflakes::ember::collide::CollisionParams;
use fireflakes::ember::{AshMode, EmberParams};
use fireflakes::grids::GridSource;
use fireflakes::math::parse_floats;

/// A named set of ember defaults (`--preset`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// Flakes go out and fall as fluttering ash, shrink while burning, tumble.
    Ember,
    /// The paper's behaviour: no life cycle, no tumbling (caches carry no orient/w/ash).
    Paper,
}

fireflakes::base::choices!(Preset { Ember = "ember": "flakes go out below the extinguish temperature (0.2, or run's --extinguish-temperature) and fall as fluttering ash, shrink while burning, tumble", Paper = "paper": "Choi et al. / Kim et al. as published: no life cycle, no tumbling, no ember attributes" });

impl Preset {
    pub fn params(self) -> EmberParams {
        match self {
            Preset::Ember => EmberParams::ember(),
            Preset::Paper => EmberParams::paper(),
        }
    }
}

fn parse_on_off(s: &str) -> Result<bool, String> {
    match s {
        "on" | "true" | "yes" | "1" => Ok(true),
        "off" | "false" | "no" | "0" => Ok(false),
        _ => Err(format!("{s:?}: expected on or off")),
    }
}

fn parse_vec3(s: &str) -> Result<[f32; 3], String> {
    parse_floats::<3>(s, "x,y,z")
}

/// `AMP[,FREQ]`.
fn parse_turbulence(s: &str) -> Result<(f32, Option<f32>), String> {
    let parts: Vec<&str> = s.split(',').collect();
    let num = |t: &str| {
        t.trim()
            .parse::<f32>()
            .map_err(|_| format!("{t:?} is not a number (expected AMP[,FREQ])"))
    };
    match parts.as_slice() {
        [a] => Ok((num(a)?, None)),
        [a, f] => Ok((num(a)?, Some(num(f)?))),
        _ => Err(format!("{s:?}: expected AMP[,FREQ]")),
    }
}

pub(super) fn parse_source(s: &str) -> Result<GridSource, String> {
    if s.trim().is_empty() {
        return Err("expected FILE.vdb[:GRID]".into());
    }
    Ok(GridSource::parse(s))
}

#[derive(clap::Args, Debug, Clone)]
#[command(next_help_heading = "Embers (beyond the paper; docs/physics.md)")]
pub struct EmberArgs {
    /// Defaults for every ember flag below: ember (the default: life cycle, ash, shrink,
    /// tumbling) or paper (the published methods, every ember term off: the caches and the run key
    /// of the earlier default).
    #[arg(long, value_parser = choice::<Preset>(), default_value = "ember")]
    pub preset: Preset,
    /// A burning flake whose temperature falls below this goes out and becomes ash (tool scale:
    /// ambient 0, flame ~1; '-inf': never). Preset ember: 0.2.
    #[arg(long, value_name = "T", allow_hyphen_values = true)]
    pub extinguish_temperature: Option<f32>,
    /// What happens to a flake that goes out.
    #[arg(long, value_parser = choice::<AshMode>())]
    pub ash: Option<AshMode>,
    /// Burning flakes shrink: pscale·e^(−rate·t), 1/s. Preset ember: 0.15.
    #[arg(long, value_name = "RATE")]
    pub burn_rate: Option<f32>,
    /// Gravity on ash along −up, world units/s² (9.81: Earth's, world units as metres).
    #[arg(long, value_name = "G", allow_hyphen_values = true)]
    pub gravity: Option<f32>,
    /// Flutter of ash cards, 1/world units (normal drag and the torque turning them broadside;
    /// needs tumbling). Preset ember: 2.
    #[arg(long, value_name = "C")]
    pub flutter: Option<f32>,
    /// Track orient (quaternion) and w (angular velocity, rad/s) and tumble flakes with the
    /// fire's vorticity: on or off. Preset ember: on.
    #[arg(long, value_name = "on|off", value_parser = parse_on_off)]
    pub tumble: Option<bool>,
    /// Rate at which a flake's spin relaxes to half the local vorticity, 1/s.
    #[arg(long, value_name = "RATE")]
    pub spin_damping: Option<f32>,
    /// Wind x,y,z in world units/s, added to the air the flakes' drag pulls them towards.
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    pub wind: Option<[f32; 3]>,
    /// Curl-noise turbulence: RMS speed AMP (world units/s) and spatial frequency FREQ
    /// (1/world units, default 2); divergence-free, from the seed.
    #[arg(long, value_name = "AMP[,FREQ]", value_parser = parse_turbulence)]
    pub turbulence: Option<(f32, Option<f32>)>,
    /// Collision SDF / level set (negative inside): one .vdb (static) or a frame pattern
    /// (moving), optionally :GRID (default: the first level set, surface, sdf, collision).
    #[arg(long, value_name = "FILE.vdb[:GRID]", value_parser = parse_source)]
    pub collision: Option<GridSource>,
    /// Restitution of the normal velocity at collisions, 0..1.
    #[arg(long, value_name = "E")]
    pub bounce: Option<f32>,
    /// Coulomb friction coefficient at collisions.
    #[arg(long, value_name = "MU")]
    pub friction: Option<f32>,
    /// Flakes that touch a collision surface stick to it.
    #[arg(long)]
    pub stick: bool,
    /// Emission mask in [0, 1] multiplying the birth chance (physics) or kept fraction (neural):
    /// one .vdb or a frame pattern, optionally :GRID (default: mask, emit, density or the only
    /// float grid); 0 outside its box.
    #[arg(long, value_name = "FILE.vdb[:GRID]", value_parser = parse_source)]
    pub emit_mask: Option<GridSource>,
}

impl EmberArgs {
    /// The preset's parameters with every given flag applied.
    pub fn params(&self) -> EmberParams {
        let mut e = self.preset.params();
        let set = |dst: &mut f32, v: Option<f32>| {
            if let Some(v) = v {
                *dst = v;
            }
        };
        set(&mut e.extinguish_temperature, self.extinguish_temperature);
        set(&mut e.burn_rate, self.burn_rate);
        set(&mut e.gravity, self.gravity);
        set(&mut e.flutter, self.flutter);
        set(&mut e.spin_damping, self.spin_damping);
        if let Some(a) = self.ash {
            e.ash = a;
        }
        if let Some(t) = self.tumble {
            e.tumble = t;
        }
        if let Some(w) = self.wind {
            e.wind = w;
        }
        if let Some((a, f)) = self.turbulence {
            e.turbulence = a;
            if let Some(f) = f {
                e.turbulence_frequency = f;
            }
        }
        let c = CollisionParams::default();
        e.collision = CollisionParams {
            bounce: self.bounce.unwrap_or(c.bounce),
            friction: self.friction.unwrap_or(c.friction),
            stick: self.stick,
        };
        e
    }
}
