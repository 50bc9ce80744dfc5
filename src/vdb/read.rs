//! `read_frame`: grid roles, the union or crop box, staggered velocity, the dense fill.

use super::*;
use crate::limits;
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
/// See the module docs for the box, staggering, transform and budget rules. With isolation on
/// (the default) the isolated reader process parses the file and fills the arrays into shared
/// memory, and this process copies them into the frame; otherwise OpenVDB reads the file here.
pub fn read_frame(path: &Path, opts: &ReadOptions) -> Result<FireFrame> {
    read_frame_reusing(path, opts, None)
}

/// [`read_frame`] into the arrays of `reuse` (a frame the caller is done with): no allocation,
/// page faults or zeroing when the box has the same size (every voxel of the box is written, so
/// the old values never show). A sequence reader hands each frame back when it is done with it.
pub fn read_frame_reusing(
    path: &Path,
    opts: &ReadOptions,
    reuse: Option<FireFrame>,
) -> Result<FireFrame> {
    if isolation::isolated_validation() {
        return read_isolated(path, opts, reuse);
    }
    let mut o = Opened::open(path)?;
    let grids = o.grids()?;
    let plan = plan(path, &grids, opts)?;
    let mut f = plan.frame(path, opts.frame, reuse)?;
    if f.is_empty() {
        return Ok(f);
    }
    // Every request writes straight into the frame's arrays (C++ fills the Rust slices); a
    // staggered grid is averaged to cell centres in the same pass (no padded staging copy).
    for r in &plan.reqs {
        let (vec3, axis) = r.kind();
        if vec3 {
            let [x, y, z] = &mut f.vel;
            o.read_dense(&r.name, &plan.bbox, true, axis, [x, y, z])?;
        } else {
            let dst = dest_mut(&mut f, &r.dest);
            o.read_dense(&r.name, &plan.bbox, false, axis, [dst, &mut [], &mut []])?;
        }
    }
    Ok(f)
}

/// The index box and transform [`read_frame`] gives `path` with `opts`, from the grid list alone
/// (no voxel is read): a reader that must know a frame's box before its voxels arrive (the source
/// measurement) takes it from here.
pub fn frame_box(path: &Path, opts: &ReadOptions) -> Result<(IndexBox, Transform)> {
    let grids = super::list_grids(path)?;
    let p = plan(path, &grids, opts)?;
    Ok((p.bbox, p.transform))
}

/// [`read_frame`] through the isolated reader: it lists the grids (this process resolves the
/// roles, the box and the budget from that list), then decodes the grids and fills them into the
/// shared buffer, grid by grid; each grid is copied into the frame while the next one decodes.
fn read_isolated(path: &Path, opts: &ReadOptions, reuse: Option<FireFrame>) -> Result<FireFrame> {
    let threads = rayon::current_num_threads().clamp(1, 64) as u32;
    let mut reuse = reuse;
    isolation::with_reader(path, |path, timeout| {
        let grids = isolation::reader_open(path, timeout)?;
        let plan = plan(path, &grids, opts)?;
        let mut f = plan.frame(path, opts.frame, reuse.take())?;
        if f.is_empty() {
            return Ok(f);
        }
        let reqs: Vec<ffi::ReadReqC> = plan
            .reqs
            .iter()
            .map(|r| {
                let (vec3, axis) = r.kind();
                ffi::ReadReqC {
                    name: r.name.clone(),
                    vec3,
                    axis,
                    dest: r.dest.index(),
                }
            })
            .collect();
        let FireFrame {
            density,
            temperature,
            vel: [vx, vy, vz],
            flame,
            fuel,
            ..
        } = &mut f;
        let flame = flame.as_deref_mut().unwrap_or(&mut []);
        let fuel = fuel.as_deref_mut().unwrap_or(&mut []);
        isolation::conv(
            path,
            ffi::sandbox_read(
                path_str(path)?,
                &reqs,
                &box6(&plan.bbox),
                threads,
                timeout,
                density,
                temperature,
                vx,
                vy,
                vz,
                flame,
                fuel,
            ),
        )?;
        Ok(f)
    })
}

/// What [`read_frame`] reads: from the grid list alone (no voxels).
struct Plan {
    transform: Transform,
    bbox: IndexBox,
    reqs: Vec<Req>,
    flame: bool,
    fuel: bool,
}

impl Plan {
    /// The frame the requests fill (empty when the box is): zeroed, or `reuse`'s arrays resized
    /// to the box (their old values are overwritten by the fill). Allocated fallibly: a box too
    /// big for memory is an error naming it, not an abort.
    fn frame(&self, path: &Path, frame: i64, reuse: Option<FireFrame>) -> Result<FireFrame> {
        let alloc = |e: crate::bytes::ReadError| {
            let d = self.bbox.dims();
            Error::invalid(
                path,
                format!(
                    "box {}x{}x{} ({} voxels): {e}",
                    d[0],
                    d[1],
                    d[2],
                    self.bbox.voxel_count()
                ),
            )
        };
        let mut f = match reuse {
            Some(r) if !self.bbox.is_empty() => r.try_reshape(frame, self.bbox, self.transform),
            _ => FireFrame::try_zeroed(frame, self.bbox, self.transform),
        }
        .map_err(alloc)?;
        if !self.bbox.is_empty() {
            // an old frame's flame / fuel arrays when it had them, else fresh zeroed ones
            let n = f.len();
            let fit = |v: Option<Vec<f32>>, on: bool, what| match on {
                true => crate::field::reshape(v.unwrap_or_default(), n, what).map(Some),
                false => Ok(None),
            };
            f.flame = fit(f.flame.take(), self.flame, "flame grid").map_err(alloc)?;
            f.fuel = fit(f.fuel.take(), self.fuel, "fuel grid").map_err(alloc)?;
        }
        Ok(f)
    }
}

/// Resolve roles, the common transform, the box and the voxel budget.
fn plan(path: &Path, grids: &[GridInfo], opts: &ReadOptions) -> Result<Plan> {
    let n = &opts.names;
    let density = find_role(grids, &n.density, GridInfo::is_scalar)
        .ok_or_else(|| missing(path, "density", &n.density, grids))?
        .clone();
    let temperature = find_role(grids, &n.temperature, GridInfo::is_scalar)
        .ok_or_else(|| missing(path, "temperature", &n.temperature, grids))?
        .clone();
    let vel = find_vel(grids, &n.vel).ok_or_else(|| {
        let mut w = n.vel.clone();
        w.extend(n.vel.iter().map(|a| format!("{a}.x/.y/.z, {a}_x/_y/_z")));
        missing(path, "velocity", &w, grids)
    })?;
    let flame = find_role(grids, &n.flame, GridInfo::is_scalar).cloned();
    let fuel = find_role(grids, &n.fuel, GridInfo::is_scalar).cloned();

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
    // every axis within the kernels' limit (a thin box passes the budget: 1 × 1 × 2^24 + 2),
    // checked first: raising the voxel budget would not help such a box
    let d = bbox.dims();
    if let Some(a) = (0..3).find(|&a| d[a] as u64 > limits::MAX_AXIS_VOXELS) {
        // a box asked for is named as such; else the grids at its two ends along that axis (the
        // box is the union of theirs)
        let what = match opts.bbox {
            Some(_) => "the box asked for".to_string(),
            None => {
                let boxed = || used.iter().filter_map(|g| g.bbox.map(|b| (g, b)));
                let low = boxed().min_by_key(|(_, b)| b.min[a]).map(|(g, _)| &g.name);
                let high = boxed().max_by_key(|(_, b)| b.max[a]).map(|(g, _)| &g.name);
                match (low, high) {
                    (Some(l), Some(h)) if l != h => {
                        format!("the frame's box (from grid {l} to grid {h})")
                    }
                    (Some(g), _) => format!("grid {g}: the frame's box"),
                    _ => "the frame's box".to_string(),
                }
            }
        };
        return Err(Error::not_supported(
            path,
            format!(
                "{what} {}x{}x{} is {} voxels along {}, over the limit of {} voxels per axis",
                d[0],
                d[1],
                d[2],
                d[a],
                ["x", "y", "z"][a],
                limits::MAX_AXIS_VOXELS
            ),
        ));
    }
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
    // 7 arrays of 4-byte values must also have a size in bytes (the budget is the user's to raise)
    if voxels
        .checked_mul(28)
        .is_none_or(|b| usize::try_from(b).is_err())
    {
        return Err(Error::not_supported(
            path,
            format!("a box of {voxels} voxels is too large to allocate"),
        ));
    }

    // one request per grid to read: name, vec3?, staggered axes, destination. The velocity
    // first: it is the biggest, so the isolated read copies it out while the scalars decode.
    let mut reqs: Vec<Req> = Vec::new();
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
    reqs.push(Req::scalar(&density.name, Dest::Density));
    reqs.push(Req::scalar(&temperature.name, Dest::Temperature));
    // flame and fuel: in the box and the transform check above either way, read only if asked
    let (flame, fuel) = match opts.flame_fuel {
        true => (flame, fuel),
        false => (None, None),
    };
    if let Some(g) = &flame {
        reqs.push(Req::scalar(&g.name, Dest::Flame));
    }
    if let Some(g) = &fuel {
        reqs.push(Req::scalar(&g.name, Dest::Fuel));
    }
    Ok(Plan {
        transform,
        bbox,
        reqs,
        flame: flame.is_some(),
        fuel: fuel.is_some(),
    })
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

impl Dest {
    /// Index of the (first) frame array: density, temperature, vel x, y, z, flame, fuel.
    fn index(&self) -> u8 {
        match self {
            Dest::Density => 0,
            Dest::Temperature => 1,
            Dest::Vel(a) => 2 + *a as u8,
            Dest::VelAll => 2,
            Dest::Flame => 5,
            Dest::Fuel => 6,
        }
    }
}

impl Req {
    /// (vec3, axis) as `ffi::read_grid_dense` takes them.
    fn kind(&self) -> (bool, i8) {
        let axis = self.stagger.iter().position(|&s| s);
        match (self.vec3, axis) {
            (true, None) => (true, -1),
            (true, Some(_)) => (true, 3),
            (false, None) => (false, -1),
            (false, Some(a)) => (false, a as i8),
        }
    }
    fn scalar(name: &str, dest: Dest) -> Req {
        Req {
            name: name.into(),
            vec3: false,
            stagger: [false; 3],
            dest,
        }
    }
}

fn dest_mut<'a>(f: &'a mut FireFrame, d: &Dest) -> &'a mut [f32] {
    match d {
        Dest::Density => &mut f.density,
        Dest::Temperature => &mut f.temperature,
        Dest::Vel(a) => &mut f.vel[*a],
        Dest::VelAll => &mut f.vel[0],
        Dest::Flame => f.flame.as_mut().expect("flame allocated"),
        Dest::Fuel => f.fuel.as_mut().expect("fuel allocated"),
    }
}
