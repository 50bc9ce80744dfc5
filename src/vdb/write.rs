//! Writing dense grids (fire frames, test fixtures).

use super::*;

fn meta_in(m: &[(String, MetaValue)]) -> Vec<ffi::MetaIn> {
    m.iter()
        .map(|(k, v)| {
            let mut e = ffi::MetaIn {
                key: k.clone(),
                kind: 0,
                s: String::new(),
                f: 0.0,
                i: 0,
            };
            match v {
                MetaValue::Str(s) => e.s = s.clone(),
                MetaValue::Float(f) => {
                    e.kind = 1;
                    e.f = *f
                }
                MetaValue::Int(i) => {
                    e.kind = 2;
                    e.i = *i
                }
            }
            e
        })
        .collect()
}

pub(super) fn flat(m: &[[f64; 4]; 4]) -> [f64; 16] {
    let mut o = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            o[r * 4 + c] = m[r][c];
        }
    }
    o
}

fn check_len(path: &Path, name: &str, bbox: &IndexBox, len: usize) -> Result<()> {
    if bbox.voxel_count() != len as u64 {
        return Err(Error::invalid(
            path,
            format!(
                "grid {name}: {len} values for a box of {} voxels",
                bbox.voxel_count()
            ),
        ));
    }
    Ok(())
}

fn add_grid(path: &Path, w: &mut cxx::UniquePtr<ffi::VdbWriter>, g: &GridData) -> Result<()> {
    match g {
        GridData::Float(g) => {
            check_len(path, &g.name, &g.bbox, g.values.len())?;
            let _g = vdb_shared();
            ffi::writer_add_float(
                w.pin_mut(),
                &g.name,
                &box6(&g.bbox),
                g.values,
                &g.class,
                g.half,
                &flat(&g.transform),
                0.0,
                &meta_in(&g.metadata),
            )
        }
        GridData::Vec3(g) => {
            for c in g.values {
                check_len(path, &g.name, &g.bbox, c.len())?;
            }
            let _g = vdb_shared();
            ffi::writer_add_vec3(
                w.pin_mut(),
                &g.name,
                &box6(&g.bbox),
                g.values[0],
                g.values[1],
                g.values[2],
                &g.class,
                &g.vector_type,
                g.half,
                &flat(&g.transform),
                0.0,
                &meta_in(&g.metadata),
            )
        }
    }
    .map_err(|e| map_err(path, e))
}

/// Write the assembled grids to `path` atomically.
pub(super) fn finish(
    path: &Path,
    mut w: cxx::UniquePtr<ffi::VdbWriter>,
    meta: &[(String, MetaValue)],
) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() && !dir.is_dir() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
    }
    let tmp = atomic::temp_path_for(path);
    let _g = vdb_shared();
    let r = ffi::writer_write(
        w.pin_mut(),
        path_str(&tmp)?,
        &path.to_string_lossy(),
        &meta_in(meta),
    )
    .map_err(|e| Error::io(path, std::io::Error::other(e.what().to_string())));
    match r {
        Ok(()) => atomic::commit(&tmp, path),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Write arbitrary float / vec3 grids (tests, scene generator).
pub fn write_grids(path: &Path, grids: &[GridData], opts: &WriteOptions) -> Result<()> {
    path_str(path)?;
    let mut w = {
        let _g = vdb_shared();
        ffi::new_writer()
    };
    for g in grids {
        add_grid(path, &mut w, g)?;
    }
    finish(path, w, &opts.metadata)
}

/// Write a fire frame: `density`, `temperature` (fog volumes), `vel` (vec3s, cell-centred, class
/// unknown, half if `opts.half_vel`), `flame` and `fuel` if present. Exactly-zero voxels are inactive.
pub fn write_fire_frame(path: &Path, frame: &FireFrame, opts: &WriteOptions) -> Result<()> {
    let m = matrix_of(&frame.transform);
    let fl = |name: &str, v: &'static str, values| {
        GridData::Float(FloatGridData {
            name: name.into(),
            bbox: frame.bbox,
            values,
            class: v.into(),
            half: false,
            transform: m,
            metadata: vec![],
        })
    };
    let mut grids = vec![
        fl("density", "fog volume", &frame.density[..]),
        fl("temperature", "fog volume", &frame.temperature[..]),
        GridData::Vec3(Vec3GridData {
            name: "vel".into(),
            bbox: frame.bbox,
            values: [&frame.vel[0], &frame.vel[1], &frame.vel[2]],
            class: "unknown".into(),
            vector_type: "contravariant relative".into(),
            half: opts.half_vel,
            transform: m,
            metadata: vec![],
        }),
    ];
    if let Some(v) = &frame.flame {
        grids.push(fl("flame", "fog volume", v));
    }
    if let Some(v) = &frame.fuel {
        grids.push(fl("fuel", "fog volume", v));
    }
    if frame.bbox.is_empty() {
        // An empty frame: write empty grids (a zero-size box would be rejected by OpenVDB's Dense).
        let one = IndexBox::new([0; 3], [0; 3]);
        let z = [0f32; 1];
        for g in grids.iter_mut() {
            match g {
                GridData::Float(g) => {
                    g.bbox = one;
                    g.values = &z;
                }
                GridData::Vec3(g) => {
                    g.bbox = one;
                    g.values = [&z, &z, &z];
                }
            }
        }
        return write_grids(path, &grids, opts);
    }
    write_grids(path, &grids, opts)
}
