//! Flags shared by every subcommand that reads fire volumes: grid-name aliases, the voxel budget,
//! a crop box. Flatten [`GridArgs`] into a subcommand's args and call [`GridArgs::read_options`].

use fireflakes::field::IndexBox;
use fireflakes::vdb::{GridNames, ReadOptions, DEFAULT_MAX_VOXELS};

#[derive(clap::Args, Debug, Clone)]
pub struct GridArgs {
    /// Density grid names to try, comma-separated, before the defaults (density).
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub density_grid: Vec<String>,
    /// Temperature grid names to try before the defaults (temperature, heat, temp).
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub temperature_grid: Vec<String>,
    /// Velocity grid names (vec3, or the base of split NAME.x/NAME_x grids) before the defaults
    /// (vel, velocity, v).
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub vel_grid: Vec<String>,
    /// Flame grid names before the defaults (flame, flames, fire).
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub flame_grid: Vec<String>,
    /// Fuel grid names before the defaults (fuel).
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub fuel_grid: Vec<String>,
    /// Refuse to densify a box of more voxels than this (memory guard; voxels, each about 28 bytes).
    #[arg(long, value_parser = super::value::u64_in(fireflakes::limits::MAX_VOXELS), value_name = "N", default_value_t = DEFAULT_MAX_VOXELS)]
    pub max_voxels: u64,
    /// Read only this box of voxel indices: "x0,y0,z0,x1,y1,z1" (inclusive, index space).
    #[arg(long, value_name = "BOX", value_parser = parse_bbox, allow_hyphen_values = true)]
    pub bbox: Option<IndexBox>,
}

fn parse_bbox(s: &str) -> Result<IndexBox, String> {
    let v: Vec<i32> = s
        .split(',')
        .map(|x| x.trim().parse::<i32>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{s:?}: {e} (expected x0,y0,z0,x1,y1,z1)"))?;
    if v.len() != 6 {
        return Err(format!("{s:?}: expected 6 integers x0,y0,z0,x1,y1,z1"));
    }
    let b = IndexBox::new([v[0], v[1], v[2]], [v[3], v[4], v[5]]);
    if b.is_empty() {
        return Err(format!("{s:?}: max is below min"));
    }
    Ok(b)
}

fn merged(user: &[String], defaults: Vec<String>) -> Vec<String> {
    let mut v: Vec<String> = user.iter().filter(|s| !s.is_empty()).cloned().collect();
    for d in defaults {
        if !v.contains(&d) {
            v.push(d);
        }
    }
    v
}

impl GridArgs {
    pub fn names(&self) -> GridNames {
        let d = GridNames::default();
        GridNames {
            density: merged(&self.density_grid, d.density),
            temperature: merged(&self.temperature_grid, d.temperature),
            vel: merged(&self.vel_grid, d.vel),
            flame: merged(&self.flame_grid, d.flame),
            fuel: merged(&self.fuel_grid, d.fuel),
        }
    }
    /// Only the names the user gave (the source detection puts its own between them and the
    /// defaults).
    pub fn user_names(&self) -> GridNames {
        GridNames {
            density: self.density_grid.clone(),
            temperature: self.temperature_grid.clone(),
            vel: self.vel_grid.clone(),
            flame: self.flame_grid.clone(),
            fuel: self.fuel_grid.clone(),
        }
    }
    pub fn read_options(&self, frame: i64) -> ReadOptions {
        ReadOptions {
            names: self.names(),
            bbox: self.bbox,
            max_voxels: self.max_voxels,
            frame,
            flame_fuel: true,
        }
    }
}
