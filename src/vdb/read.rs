//! `read_frame`: grid roles, the union or crop box, staggered velocity, the dense fill.

use super::*;
use crate::math::above;

/// Where a velocity comes from.
#[allow(clippy::large_enum_variant)] // a few per read, never stored
enum VelSource {
    Vec3(GridInfo),
    Split([GridInfo; 3]),
}

fn find_role<'a>(
    grids: &'a [GridInfo],
    aliases: &[String],
    ok: impl Fn(&GridInfo) -> bool,
) -> Option<&'a GridInfo> {
    aliases
        .iter()
        .find_map(|a| grids.iter().find(|g| &g.name == a && ok(g)))
}

pub(super) fn grid_list(grids: &[GridInfo]) -> String {
    if grids.is_empty() {
        return "no grids".into();
    }
    grids
        .iter()
        .map(|g| format!("{} ({})", g.name, g.value_type))
        .collect::<Vec<_>>()
        .join(", ")
}

fn find_vel(grids: &[GridInfo], aliases: &[String]) -> Option<VelSource> {
    if let Some(g) = find_role(grids, aliases, GridInfo::is_vec3) {
        return Some(VelSource::Vec3(g.clone()));
    }
    for a in aliases {
        for sep in [".", "_"] {
            let comp = ["x", "y", "z"].map(|c| {
                let n = format!("{a}{sep}{c}");
                grids.iter().find(|g| g.name == n && g.is_scalar()).cloned()
            });
            if let [Some(x), Some(y), Some(z)] = comp {
                return Some(VelSource::Split([x, y, z]));
            }
        }
    }
    None
}

fn missing(path: &Path, role: &str, aliases: &[String], grids: &[GridInfo]) -> Error {
    Error::MissingGrid {
        path: path.into(),
        role: role.into(),
        wanted: aliases.join(", "),
        found: grid_list(grids),
    }
}

/// Check that every used grid has the same axis-aligned affine map; return it.
pub(super) fn common_transform(path: &Path, used: &[&GridInfo]) -> Result<Transform> {
    let first = used[0];
    for g in used {
        if !g.linear {
            return Err(Error::not_supported(
                path,
                format!("grid {}: non-affine (frustum/nonlinear) transform", g.name),
            ));
        }
        let m = &g.transform;
        for r in 0..3 {
            for c in 0..3 {
                if r != c && m[r][c].abs() > 1e-12 * m[r][r].abs().max(m[c][c].abs()) {
                    return Err(Error::not_supported(
                        path,
                        format!(
                            "grid {}: rotated or sheared transform (only axis-aligned maps are supported)",
                            g.name
                        ),
                    ));
                }
            }
            if !above(m[r][r], 0.0) {
                return Err(Error::not_supported(
                    path,
                    format!(
                        "grid {}: non-positive scale {} on axis {r} (mirrored maps are not supported)",
                        g.name, m[r][r]
                    ),
                ));
            }
        }
        let h = first.transform[0][0]
            .abs()
            .max(first.transform[1][1].abs())
            .max(first.transform[2][2].abs());
        let rows = m.iter().zip(&first.transform).take(3);
        for (mr, fr) in rows {
            for (a, b) in mr.iter().zip(fr) {
                if (a - b).abs() > 1e-9 * h {
                    return Err(Error::not_supported(
                        path,
                        format!(
                            "grids {} and {} have different transforms ({:?} vs {:?}); resample them onto one grid first",
                            first.name, g.name, first.transform, g.transform
                        ),
                    ));
                }
            }
        }
    }
    let m = &first.transform;
    Ok(Transform {
        // OpenVDB's voxelSize() (the map's own scale) is exact where the recomposed matrix may be
        // off by an ulp.
        voxel_size: first.voxel_size,
        origin: [m[0][3], m[1][3], m[2][3]],
    })
}

/// Cells a grid's active box covers (a staggered grid's faces [a, b] touch cells [a−1, b]).
fn cell_box(g: &GridInfo, axes: [bool; 3]) -> IndexBox {
    match g.bbox {
        None => IndexBox::empty(),
        Some(mut b) => {
            for (lo, staggered) in b.min.iter_mut().zip(axes) {
                if staggered {
                    *lo -= 1;
                }
            }
            b
        }
    }
}

/// Which grids of a file [`read_frame`] would use for each role (no voxels read).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Roles {
    pub density: Option<String>,
    pub temperature: Option<String>,
    /// One vec3 grid name, or three split component names joined by ','.
    pub vel: Option<String>,
    pub vel_staggered: bool,
    pub flame: Option<String>,
    pub fuel: Option<String>,
}

/// Resolve the grid roles of a file's grids with the given aliases.
pub fn roles(grids: &[GridInfo], names: &GridNames) -> Roles {
    let name = |g: Option<&GridInfo>| g.map(|g| g.name.clone());
    let (vel, vel_staggered) = match find_vel(grids, &names.vel) {
        Some(VelSource::Vec3(g)) => (Some(g.name.clone()), g.is_staggered()),
        Some(VelSource::Split(c)) => (
            Some(
                c.iter()
                    .map(|g| g.name.as_str())
                    .collect::<Vec<_>>()
                    .join(","),
            ),
            c.iter().any(GridInfo::is_staggered),
        ),
        None => (None, false),
    };
    Roles {
        density: name(find_role(grids, &names.density, GridInfo::is_scalar)),
        temperature: name(find_role(grids, &names.temperature, GridInfo::is_scalar)),
        vel,
        vel_staggered,
        flame: name(find_role(grids, &names.flame, GridInfo::is_scalar)),
        fuel: name(find_role(grids, &names.fuel, GridInfo::is_scalar)),
    }
}

/// Read one frame: density, temperature, velocity (+ flame, fuel if present) onto one dense box.
/// See the module docs for the box, staggering, transform and budget rules.
pub fn read_frame(path: &Path, opts: &ReadOptions) -> Result<FireFrame> {
    let mut o = Opened::open_validated(path)?;
    let grids = o.grids()?;
    let n = &opts.names;
    let density = find_role(&grids, &n.density, GridInfo::is_scalar)
        .ok_or_else(|| missing(path, "density", &n.density, &grids))?
        .clone();
    let temperature = find_role(&grids, &n.temperature, GridInfo::is_scalar)
        .ok_or_else(|| missing(path, "temperature", &n.temperature, &grids))?
        .clone();
    let vel = find_vel(&grids, &n.vel).ok_or_else(|| {
        let mut w = n.vel.clone();
        w.extend(n.vel.iter().map(|a| format!("{a}.x/.y/.z, {a}_x/_y/_z")));
        missing(path, "velocity", &w, &grids)
    })?;
    let flame = find_role(&grids, &n.flame, GridInfo::is_scalar).cloned();
    let fuel = find_role(&grids, &n.fuel, GridInfo::is_scalar).cloned();

    let mut used: Vec<&GridInfo> = vec![&density, &temperature];
    match &vel {
        VelSource::Vec3(g) => used.push(g),
        VelSource::Split(c) => used.extend(c.iter()),
    }
    used.extend(flame.iter());
    used.extend(fuel.iter());
    let transform = common_transform(path, &used)?;

    let bbox = match opts.bbox {
        Some(b) => b,
        None => {
            let mut b = IndexBox::empty();
            for g in &used {
                let axes = match &vel {
                    VelSource::Vec3(v) if v.name == g.name && v.is_staggered() => [true; 3],
                    VelSource::Split(c) => {
                        let mut ax = [false; 3];
                        for a in 0..3 {
                            ax[a] = c[a].name == g.name && g.is_staggered();
                        }
                        ax
                    }
                    _ => [false; 3],
                };
                b = b.union(&cell_box(g, axes));
            }
            b
        }
    };
    let voxels = bbox.voxel_count();
    if voxels > opts.max_voxels {
        let biggest = used
            .iter()
            .max_by_key(|g| g.bbox.map(|b| b.voxel_count()).unwrap_or(0))
            .map(|g| g.name.clone())
            .unwrap_or_default();
        let d = bbox.dims();
        return Err(Error::VoxelBudget {
            path: path.into(),
            grid: biggest,
            dims: [d[0] as u64, d[1] as u64, d[2] as u64],
            voxels,
            budget: opts.max_voxels,
        });
    }

    let mut f = FireFrame::zeroed(opts.frame, bbox, transform);
    if bbox.is_empty() {
        return Ok(f);
    }
    if flame.is_some() {
        f.flame = Some(vec![0f32; f.len()]);
    }
    if fuel.is_some() {
        f.fuel = Some(vec![0f32; f.len()]);
    }
    // one request per grid to read: name, vec3?, box to read, staggered axes, destination
    let mut reqs: Vec<Req> = vec![
        Req::scalar(&density.name, Dest::Density),
        Req::scalar(&temperature.name, Dest::Temperature),
    ];
    match &vel {
        VelSource::Vec3(g) => {
            let st = [g.is_staggered(); 3];
            reqs.push(Req {
                name: g.name.clone(),
                vec3: true,
                stagger: st,
                dest: Dest::VelAll,
            });
        }
        VelSource::Split(c) => {
            for a in 0..3 {
                let mut st = [false; 3];
                st[a] = c[a].is_staggered();
                reqs.push(Req {
                    name: c[a].name.clone(),
                    vec3: false,
                    stagger: st,
                    dest: Dest::Vel(a),
                });
            }
        }
    }
    if let Some(g) = &flame {
        reqs.push(Req::scalar(&g.name, Dest::Flame));
    }
    if let Some(g) = &fuel {
        reqs.push(Req::scalar(&g.name, Dest::Fuel));
    }

    // (the file was validated in a forked child by `open_validated` when isolation is on)
    // Every request writes straight into the frame's arrays (C++ fills the Rust slices); a
    // staggered grid is averaged to cell centres in the same pass (no padded staging copy).
    for r in &reqs {
        match (r.vec3, r.stagger.iter().position(|&s| s)) {
            (false, None) => {
                let dst = dest_mut(&mut f, &r.dest, 0);
                o.read_float(&r.name, &bbox, dst)?;
            }
            (false, Some(axis)) => {
                let dst = dest_mut(&mut f, &r.dest, 0);
                o.read_float_staggered(&r.name, &bbox, axis, dst)?;
            }
            (true, None) => {
                let [x, y, z] = &mut f.vel;
                o.read_vec3(&r.name, &bbox, [x, y, z])?;
            }
            (true, Some(_)) => {
                let [x, y, z] = &mut f.vel;
                o.read_vec3_staggered(&r.name, &bbox, [x, y, z])?;
            }
        }
    }
    Ok(f)
}

/// Where a read grid goes in the frame.
enum Dest {
    Density,
    Temperature,
    /// One velocity component (split grids).
    Vel(usize),
    /// All three components (vec3 grid).
    VelAll,
    Flame,
    Fuel,
}

struct Req {
    name: String,
    vec3: bool,
    stagger: [bool; 3],
    dest: Dest,
}

impl Req {
    fn scalar(name: &str, dest: Dest) -> Req {
        Req {
            name: name.into(),
            vec3: false,
            stagger: [false; 3],
            dest,
        }
    }
}

fn dest_mut<'a>(f: &'a mut FireFrame, d: &Dest, comp: usize) -> &'a mut [f32] {
    match d {
        Dest::Density => &mut f.density,
        Dest::Temperature => &mut f.temperature,
        Dest::Vel(a) => &mut f.vel[*a],
        Dest::VelAll => &mut f.vel[comp],
        Dest::Flame => f.flame.as_mut().expect("flame allocated"),
        Dest::Fuel => f.fuel.as_mut().expect("fuel allocated"),
    }
}
