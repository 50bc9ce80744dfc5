//! OpenVDB bridge: write → read round trips and the real mantaflow cache.

use fireflakes::field::{FireFrame, IndexBox, Transform};
use fireflakes::flakes::{Flake, Flakes};
use fireflakes::vdb::{self, *};
use fireflakes::Error;
use std::path::{Path, PathBuf};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}

/// A smooth blob with a sharp zero outside a sphere (so sparsity matters) and a swirl velocity.
fn blob_frame(bbox: IndexBox, h: f64) -> FireFrame {
    let mut f = FireFrame::zeroed(
        3,
        bbox,
        Transform {
            voxel_size: [h; 3],
            origin: [0.25, -1.0, 2.0],
        },
    );
    let d = f.dims;
    let c = [d.nx as f32 / 2.0, d.ny as f32 / 2.0, d.nz as f32 / 2.0];
    let r = d.nx.min(d.ny).min(d.nz) as f32 * 0.45;
    f.flame = Some(vec![0.0; d.len()]);
    for k in 0..d.nz {
        for j in 0..d.ny {
            for i in 0..d.nx {
                let n = d.idx(i, j, k);
                let (x, y, z) = (i as f32 - c[0], j as f32 - c[1], k as f32 - c[2]);
                let q = (x * x + y * y + z * z).sqrt() / r;
                if q < 1.0 {
                    f.density[n] = 1.0 - q * q;
                    f.temperature[n] = 2.0 * (1.0 - q);
                    f.vel[0][n] = -y * 0.1;
                    f.vel[1][n] = x * 0.1 + 1.0;
                    f.vel[2][n] = 0.05 * z;
                    f.flame.as_mut().unwrap()[n] = if q < 0.5 { 1.0 - 2.0 * q } else { 0.0 };
                }
            }
        }
    }
    f
}

/// Field-by-field equality (without dumping megabytes on failure); transform to 1e-15 relative.
fn assert_same(g: &FireFrame, f: &FireFrame) {
    assert_eq!((g.frame, g.bbox, g.dims), (f.frame, f.bbox, f.dims));
    for a in 0..3 {
        let (x, y) = (g.transform.voxel_size[a], f.transform.voxel_size[a]);
        assert!((x - y).abs() <= 1e-15 * y.abs(), "voxel size {x} vs {y}");
        assert_eq!(g.transform.origin[a], f.transform.origin[a]);
    }
    assert!(g.density == f.density, "density differs");
    assert!(g.temperature == f.temperature, "temperature differs");
    assert!(g.vel == f.vel, "velocity differs");
    assert!(g.flame == f.flame, "flame differs");
    assert!(g.fuel == f.fuel, "fuel differs");
}

#[test]
fn fire_frame_round_trip_exact_and_half() {
    let dir = tempfile::tempdir().unwrap();
    let bbox = IndexBox::new([-3, 4, 10], [16, 21, 27]);
    let f = blob_frame(bbox, 0.1);
    let p = dir.path().join("sub/frame.vdb");
    let meta = vec![
        (
            "fireflakes_version".to_string(),
            MetaValue::Str("test".into()),
        ),
        ("fps".to_string(), MetaValue::Float(24.0)),
        ("frame".to_string(), MetaValue::Int(3)),
    ];
    write_fire_frame(
        &p,
        &f,
        &WriteOptions {
            half_vel: false,
            metadata: meta,
        },
    )
    .unwrap();
    let g = read_frame(
        &p,
        &ReadOptions {
            bbox: Some(bbox),
            frame: 3,
            ..Default::default()
        },
    )
    .unwrap();
    assert_same(&g, &f);
    // the union of active boxes is the sphere's box, inside the written one
    let u = read_frame(&p, &ReadOptions::default()).unwrap();
    assert!(u.bbox.voxel_count() < bbox.voxel_count());
    let info = list_grids(&p).unwrap();
    // OpenVDB writes grids in name order
    let names: Vec<_> = info.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(names, ["density", "flame", "temperature", "vel"]);
    assert_eq!(info[0].class, "fog volume");
    let vel = info.iter().find(|g| g.name == "vel").unwrap();
    assert_eq!(vel.value_type, "vec3s");
    assert!(!vel.saved_as_half);
    let active = f.density.iter().filter(|&&v| v != 0.0).count() as u64;
    assert_eq!(
        info[0].active_voxels, active,
        "only nonzero voxels are active"
    );
    assert!(info[0].voxel_size.iter().all(|v| (v - 0.1).abs() < 1e-15));
    assert_eq!(info[0].transform[0][3], 0.25);
    assert_eq!(info[0].transform[1][3], -1.0);
    let fm = file_metadata(&p).unwrap();
    assert!(
        fm.contains(&("fps".to_string(), "24".to_string())),
        "{fm:?}"
    );
    assert!(fm.contains(&("fireflakes_version".to_string(), "test".to_string())));
    assert!(fm.contains(&("frame".to_string(), "3".to_string())));

    // half velocity: relative error ≤ 2^-11 (half has an 11-bit significand)
    let ph = dir.path().join("half.vdb");
    write_fire_frame(
        &ph,
        &f,
        &WriteOptions {
            half_vel: true,
            metadata: vec![],
        },
    )
    .unwrap();
    assert!(list_grids(&ph)
        .unwrap()
        .iter()
        .any(|g| g.name == "vel" && g.saved_as_half));
    let h = read_frame(
        &ph,
        &ReadOptions {
            bbox: Some(bbox),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(h.density, f.density);
    let mut changed = 0;
    for a in 0..3 {
        for (x, y) in f.vel[a].iter().zip(&h.vel[a]) {
            assert!((x - y).abs() <= x.abs() * 4.9e-4 + 1e-7, "{x} vs {y}");
            changed += (x != y) as usize;
        }
    }
    assert!(changed > 0, "half storage must round something");
    // no temp files left behind
    let names = |d: &Path| -> Vec<_> {
        std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect()
    };
    assert_eq!(names(dir.path()).len(), 2, "{:?}", names(dir.path()));
    assert_eq!(names(&dir.path().join("sub")).len(), 1);
}

fn fgrid<'a>(
    name: &str,
    bbox: IndexBox,
    v: &'a [f32],
    class: &str,
    m: [[f64; 4]; 4],
) -> GridData<'a> {
    GridData::Float(FloatGridData {
        name: name.into(),
        bbox,
        values: v,
        class: class.into(),
        half: false,
        transform: m,
        metadata: vec![],
    })
}

/// Staggered MAC velocity: u(i) = ½(U(i)+U(i+1)). With U linear in the face position, the centre
/// value is U at the centre exactly; the box grows by one cell on the − side.
#[test]
fn staggered_vec3_and_split_velocity_average_to_centres() {
    let dir = tempfile::tempdir().unwrap();
    let b = IndexBox::new([2, 3, 4], [9, 8, 11]);
    let n = b.voxel_count() as usize;
    let d = fireflakes::field::Dims::new(b.dims());
    let mut den = vec![0f32; n];
    let (mut ux, mut uy, mut uz) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
    for k in 0..d.nz {
        for j in 0..d.ny {
            for i in 0..d.nx {
                let m = d.idx(i, j, k);
                let (x, y, z) = (
                    (i as i32 + b.min[0]) as f32,
                    (j as i32 + b.min[1]) as f32,
                    (k as i32 + b.min[2]) as f32,
                );
                den[m] = 1.0;
                // face values at index x - 1/2 etc.
                ux[m] = 3.0 * (x - 0.5) + 1.0;
                uy[m] = -2.0 * (y - 0.5);
                uz[m] = 0.5 * (z - 0.5) + y;
            }
        }
    }
    let m = uniform_matrix(0.5);
    let vel = GridData::Vec3(Vec3GridData {
        name: "vel".into(),
        bbox: b,
        values: [&ux, &uy, &uz],
        class: "staggered".into(),
        vector_type: String::new(),
        half: false,
        transform: m,
        metadata: vec![],
    });
    let p = dir.path().join("stag.vdb");
    write_grids(
        &p,
        &[
            fgrid("density", b, &den, "fog volume", m),
            fgrid("heat", b, &den, "fog volume", m),
            vel,
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    assert_eq!(list_grids(&p).unwrap()[2].class, "staggered");
    let f = read_frame(&p, &ReadOptions::default()).unwrap();
    assert_eq!(
        f.bbox,
        IndexBox::new([1, 2, 3], [9, 8, 11]),
        "staggered faces reach one cell down"
    );
    let fd = f.dims;
    // interior cell centre (i, j, k) in index space: exact linear average
    for (i, j, k) in [(3, 4, 5), (5, 6, 9), (8, 7, 10)] {
        let q = fd.idx((i - 1) as usize, (j - 2) as usize, (k - 3) as usize);
        let (x, y, z) = (i as f32, j as f32, k as f32);
        assert!(
            (f.vel[0][q] - (3.0 * x + 1.0)).abs() < 1e-5,
            "u at {i},{j},{k}: {}",
            f.vel[0][q]
        );
        assert!((f.vel[1][q] - (-2.0 * y)).abs() < 1e-5);
        assert!((f.vel[2][q] - (0.5 * z + y)).abs() < 1e-5);
    }
    // top boundary cell: face i+1 is outside the written box → 0, so u = U(i)/2
    let q = fd.idx(8, 3, 3);
    assert!(
        (f.vel[0][q] - 0.5 * (3.0 * 8.5 + 1.0)).abs() < 1e-5,
        "{}",
        f.vel[0][q]
    );
    assert_eq!(f.density[fd.idx(0, 0, 0)], 0.0);
    assert_eq!(f.temperature[fd.idx(1, 1, 1)], 1.0);

    // split velocity in every naming form, plain (cell-centred) and staggered
    for (names, class) in [
        (["vel.x", "vel.y", "vel.z"], "unknown"),
        (["vel_x", "vel_y", "vel_z"], "unknown"),
        (["v.x", "v.y", "v.z"], "unknown"),
        (["velocity_x", "velocity_y", "velocity_z"], "staggered"),
    ] {
        let p = dir.path().join(format!("{}.vdb", names[0]));
        write_grids(
            &p,
            &[
                fgrid("density", b, &den, "fog volume", m),
                fgrid("temperature", b, &den, "fog volume", m),
                fgrid(names[0], b, &ux, class, m),
                fgrid(names[1], b, &uy, class, m),
                fgrid(names[2], b, &uz, class, m),
            ],
            &WriteOptions::default(),
        )
        .unwrap();
        let g = read_frame(
            &p,
            &ReadOptions {
                bbox: Some(b),
                ..Default::default()
            },
        )
        .unwrap();
        let gd = g.dims;
        let q = gd.idx(2, 3, 4);
        let (i, j, k) = (4.0f32, 6.0f32, 8.0f32);
        if class == "staggered" {
            assert!((g.vel[0][q] - (3.0 * i + 1.0)).abs() < 1e-5, "{names:?}");
            assert!((g.vel[1][q] - (-2.0 * j)).abs() < 1e-5);
            assert!((g.vel[2][q] - (0.5 * k + j)).abs() < 1e-5);
        } else {
            assert_eq!(g.vel[0], ux, "{names:?}");
            assert_eq!(g.vel[1], uy);
            assert_eq!(g.vel[2], uz);
        }
    }
}

#[test]
fn differing_boxes_union_and_transform_rules() {
    let dir = tempfile::tempdir().unwrap();
    let m = matrix_of(&Transform {
        voxel_size: [0.5, 0.25, 2.0],
        origin: [1.0, 2.0, 3.0],
    });
    let b1 = IndexBox::new([0, 0, 0], [3, 3, 3]);
    let b2 = IndexBox::new([10, -5, 2], [11, -4, 2]);
    let ones = |b: IndexBox| vec![1f32; b.voxel_count() as usize];
    let (v1, v2) = (ones(b1), ones(b2));
    let twos: Vec<f32> = v2.iter().map(|x| x * 2.0).collect();
    let zero = vec![0f32; b1.voxel_count() as usize];
    let p = dir.path().join("boxes.vdb");
    let vel = |mm| {
        GridData::Vec3(Vec3GridData {
            name: "velocity".into(),
            bbox: b1,
            values: [&v1, &zero, &zero],
            class: "unknown".into(),
            vector_type: String::new(),
            half: true,
            transform: mm,
            metadata: vec![],
        })
    };
    write_grids(
        &p,
        &[
            fgrid("density", b1, &v1, "fog volume", m),
            fgrid("temperature", b2, &twos, "fog volume", m),
            vel(m),
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    let f = read_frame(&p, &ReadOptions::default()).unwrap();
    assert_eq!(f.bbox, IndexBox::new([0, -5, 0], [11, 3, 3]));
    assert_eq!(
        f.transform,
        Transform {
            voxel_size: [0.5, 0.25, 2.0],
            origin: [1.0, 2.0, 3.0]
        }
    );
    let d = f.dims;
    assert_eq!(f.density[d.idx(0, 5, 0)], 1.0);
    assert_eq!(f.density[d.idx(10, 0, 2)], 0.0);
    assert_eq!(f.temperature[d.idx(10, 0, 2)], 2.0);
    assert_eq!(f.temperature[d.idx(0, 5, 0)], 0.0);
    assert_eq!(f.vel[0][d.idx(3, 8, 3)], 1.0);
    let info = list_grids(&p).unwrap();
    assert_eq!(info[1].bbox, Some(b2));
    assert_eq!(info[0].voxel_size, [0.5, 0.25, 2.0]);

    // voxel budget: refused with the typed error before allocating
    let e = read_frame(
        &p,
        &ReadOptions {
            max_voxels: 100,
            ..Default::default()
        },
    )
    .unwrap_err();
    match &e {
        Error::VoxelBudget {
            voxels,
            budget,
            dims,
            ..
        } => {
            assert_eq!((*voxels, *budget, *dims), (12 * 9 * 4, 100, [12, 9, 4]));
        }
        other => panic!("{other}"),
    }
    // the library names the budget; the CLI adds the flag (tests/integration/cli.rs)
    assert!(
        e.to_string().contains("over the budget of 100 voxels"),
        "{e}"
    );

    // an axis over 2^24 voxels under the budget (1 × 1 × 2^24 + 2: a one-voxel grid at the
    // origin, a two-voxel one 2^24 away): refused naming the file and the grids at the box's two
    // ends, before anything is allocated
    let far = IndexBox::new([0, 0, 1 << 24], [0, 0, (1 << 24) + 1]);
    let near = IndexBox::new([0; 3], [0; 3]);
    let p3 = dir.path().join("thin.vdb");
    let one = [1f32];
    let (two, zeros) = ([2f32; 2], [0f32]);
    write_grids(
        &p3,
        &[
            fgrid("density", near, &one, "fog volume", m),
            fgrid("temperature", far, &two, "fog volume", m),
            GridData::Vec3(Vec3GridData {
                name: "velocity".into(),
                bbox: near,
                values: [&one, &zeros, &zeros],
                class: "unknown".into(),
                vector_type: String::new(),
                half: true,
                transform: m,
                metadata: vec![],
            }),
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    let e = read_frame(&p3, &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, Error::NotSupported { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("thin.vdb")
            && msg.contains("from grid density to grid temperature")
            && msg.contains("1x1x16777218 is 16777218 voxels along z")
            && msg.contains("limit of 16777216 voxels per axis"),
        "{msg}"
    );
    // a box asked for (`--bbox`) that long is named as that, not as a grid; one voxel over
    // the limit is refused (exactly 2^24 reads: tests/integration/reliability.rs)
    let e = read_frame(
        &p,
        &ReadOptions {
            bbox: Some(IndexBox::new([0; 3], [1 << 24, 0, 0])),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("the box asked for 16777217x1x1 is 16777217 voxels along x"),
        "{e}"
    );
    let e = read_frame(
        &p,
        &ReadOptions {
            bbox: Some(IndexBox::new([0; 3], [(1 << 24) + 4, 0, 0])),
            ..Default::default()
        },
    )
    .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains(
            "boxes.vdb: not supported: the box asked for 16777221x1x1 is 16777221 voxels along x"
        ),
        "{msg}"
    );

    // differing transform → NotSupported naming both grids
    let mut m2 = m;
    m2[0][3] += 0.25;
    let p2 = dir.path().join("xf.vdb");
    write_grids(
        &p2,
        &[
            fgrid("density", b1, &v1, "fog volume", m),
            fgrid("temperature", b1, &v1, "fog volume", m),
            vel(m2),
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    let e = read_frame(&p2, &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, Error::NotSupported { .. }), "{e}");
    let s = e.to_string();
    assert!(
        s.contains("density") && s.contains("velocity") && s.contains("xf.vdb"),
        "{s}"
    );
    // rotated transform → NotSupported
    let mut rot = [[0.0; 4]; 4];
    rot[0][1] = -1.0;
    rot[1][0] = 1.0;
    rot[2][2] = 1.0;
    rot[3][3] = 1.0;
    let p3 = dir.path().join("rot.vdb");
    write_grids(
        &p3,
        &[
            fgrid("density", b1, &v1, "fog volume", rot),
            fgrid("temperature", b1, &v1, "fog volume", rot),
            vel(rot),
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    let info = list_grids(&p3).unwrap();
    assert_eq!(
        info[0].transform[0][1], -1.0,
        "full matrix reported, column-vector convention"
    );
    let e = read_frame(&p3, &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("rotated"), "{e}");

    // missing grid → MissingGrid listing what was wanted and found
    let p4 = dir.path().join("nodens.vdb");
    write_grids(
        &p4,
        &[fgrid("smoke", b1, &v1, "fog volume", m)],
        &WriteOptions::default(),
    )
    .unwrap();
    let e = read_frame(&p4, &ReadOptions::default()).unwrap_err();
    match &e {
        Error::MissingGrid { role, found, .. } => {
            assert_eq!(role, "density");
            assert!(found.contains("smoke (float)"), "{found}");
        }
        other => panic!("{other}"),
    }
    // aliases can be overridden
    let names = GridNames {
        density: vec!["smoke".into()],
        temperature: vec!["smoke".into()],
        ..GridNames::default()
    };
    let e = read_frame(
        &p4,
        &ReadOptions {
            names,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        matches!(&e, Error::MissingGrid { role, .. } if role == "velocity"),
        "{e}"
    );
}

#[test]
fn points_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let mut fl = Flakes::new();
    for n in 0..500u32 {
        let t = n as f32;
        fl.push(Flake {
            p: [
                (t * 0.37).sin() * 2.0,
                t * 0.01 - 1.0,
                (t * 0.11).cos() + 5.0,
            ],
            v: [t * 0.5, -1.0, 0.25],
            temperature: 1.0 + t * 1e-3,
            age: t * 0.04,
            life: 3.0,
            pscale: 0.01 + t * 1e-5,
            id: n * 7 + 4_000_000_000 % 7,
        });
    }
    fl.id[0] = u32::MAX; // bit-cast through int32 must survive
    let p = dir.path().join("pts.vdb");
    write_points(
        &p,
        &fl,
        0.05,
        &[("frame".into(), MetaValue::Int(12))],
        false,
    )
    .unwrap();
    let info = list_grids(&p).unwrap();
    assert_eq!(info.len(), 1);
    assert_eq!(info[0].name, "flakes");
    assert_eq!(info[0].value_type, "points");
    assert_eq!(info[0].point_count, Some(500));
    let back = read_points(&p).unwrap();
    assert_eq!(back.len(), 500);
    // the attributes the grid holds are reported (a trainer must tell an id from point indices)
    let (same, attrs) = fireflakes::vdb::read_points_with_attributes(&p).unwrap();
    assert_eq!(same, back);
    assert_eq!(attrs.id.as_deref(), Some("id"));
    assert!(attrs.velocity && attrs.age && attrs.life && attrs.temperature && attrs.pscale);
    // leaf order differs from insertion order: match by id
    let mut idx: Vec<usize> = (0..500).collect();
    idx.sort_by_key(|&i| back.id[i]);
    let mut orig: Vec<usize> = (0..500).collect();
    orig.sort_by_key(|&i| fl.id[i]);
    for (&a, &b) in orig.iter().zip(&idx) {
        let (x, y) = (fl.get(a), back.get(b));
        assert_eq!(x.id, y.id);
        for c in 0..3 {
            // positions are stored voxel-relative in f32: error ≤ ~1 ulp of the world position
            assert!(
                (x.p[c] - y.p[c]).abs() < 2e-6 * (1.0 + x.p[c].abs()),
                "{x:?} {y:?}"
            );
        }
        assert_eq!(
            (x.v, x.temperature, x.age, x.life, x.pscale),
            (y.v, y.temperature, y.age, y.life, y.pscale)
        );
    }
    // empty flakes write a valid, empty grid
    let pe = dir.path().join("empty.vdb");
    write_points(&pe, &Flakes::new(), 0.05, &[], false).unwrap();
    assert!(read_points(&pe).unwrap().is_empty());
    let (_, attrs) = fireflakes::vdb::read_points_with_attributes(&pe).unwrap();
    assert_eq!(attrs.id, None, "no points, no attributes");
    // a file without points
    let e = read_points(&fixture("valid/mantaflow/fire_0001.vdb")).unwrap_err();
    assert!(matches!(e, Error::MissingGrid { .. }), "{e}");
}

/// Expected values read with python3-openvdb (pyopenvdb 10.0.1), from the repo root:
/// ```text
/// /usr/bin/python3 -c "
/// import pyopenvdb as vdb
/// f='fixtures/valid/mantaflow/fire_0008.vdb'
/// d=vdb.read(f,'density').getConstAccessor(); h=vdb.read(f,'heat').getConstAccessor()
/// v=vdb.read(f,'vel').getConstAccessor(); fl=vdb.read(f,'flame').getConstAccessor()
/// for c in [(30,20,30),(31,15,32),(20,25,28)]:
///     i,j,k=c
///     print(c, repr(d.getValue(c)), repr(h.getValue(c)), repr(fl.getValue(c)), v.getValue(c),
///           v.getValue((i+1,j,k))[0], v.getValue((i,j+1,k))[1], v.getValue((i,j,k+1))[2])"
/// (30, 20, 30) 0.33780285716056824 0.44125911593437195 0.0 (-1.3818359375, 1.0625, -1.1865234375) -1.7060546875 1.841796875 -1.640625
/// (31, 15, 32) 0.42254459857940674 1.3610806465148926 0.2080317884683609 (0.662109375, 3.314453125, 0.232177734375) 0.2197265625 4.0703125 -0.080810546875
/// (20, 25, 28) 0.9903478622436523 1.391364336013794 0.0 (-1.9638671875, 1.248046875, -0.9296875) -2.359375 0.96533203125 -0.251220703125
/// ```
/// Cell-centred velocity = ½(face at i + face at i+1) per axis.
#[test]
fn mantaflow_cache_matches_pyopenvdb() {
    let p = fixture("valid/mantaflow/fire_0008.vdb");
    let info = list_grids(&p).unwrap();
    let names: Vec<_> = info.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(names, ["density", "flame", "fuel", "heat", "vel"]);
    let vel = &info[4];
    assert_eq!(
        (vel.value_type.as_str(), vel.class.as_str()),
        ("vec3s", "staggered")
    );
    assert!(vel.saved_as_half);
    assert!(!info[0].saved_as_half);
    for g in &info {
        for a in 0..3 {
            // mantaflow stores the voxel size as f32(1/96)
            assert_eq!(
                g.voxel_size[a],
                (1.0f32 / 96.0) as f64,
                "{:?}",
                g.voxel_size
            );
        }
    }
    assert_eq!(info[0].active_voxels, 13051);
    assert_eq!(
        info[0].bbox,
        Some(IndexBox::new([16, 11, 15], [47, 33, 49]))
    );
    assert_eq!(vel.bbox, Some(IndexBox::new([13, 8, 13], [49, 35, 51])));

    let f = read_frame(
        &p,
        &ReadOptions {
            frame: 8,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(f.frame, 8);
    // union: density/heat [16..47]x[11..33]x[15..49], staggered vel [13..49] → cells [12..49]
    assert_eq!(f.bbox, IndexBox::new([12, 7, 12], [49, 35, 51]));
    assert!(f.fuel.is_some() && f.flame.is_some());
    let at = |c: [i32; 3]| {
        f.dims.idx(
            (c[0] - f.bbox.min[0]) as usize,
            (c[1] - f.bbox.min[1]) as usize,
            (c[2] - f.bbox.min[2]) as usize,
        )
    };
    // voxel, density, heat, flame, vel at the cell centre, vel as stored (faces)
    type Expected = ([i32; 3], f32, f32, f32, [f32; 3], [f32; 3]);
    let expect: [Expected; 3] = [
        (
            [30, 20, 30],
            0.337_802_86,
            0.441_259_12,
            0.0,
            [-1.381_835_9, 1.0625, -1.186_523_4],
            [-1.706_054_7, 1.841_796_9, -1.640625],
        ),
        (
            [31, 15, 32],
            0.422_544_6,
            1.361_080_6,
            0.208_031_79,
            [0.662_109_4, 3.314_453_1, 0.232_177_73],
            [0.219_726_56, 4.0703125, -0.080_810_55],
        ),
        (
            [20, 25, 28],
            0.990_347_86,
            1.391_364_3,
            0.0,
            [-1.963_867_2, 1.248_046_9, -0.9296875],
            [-2.359375, 0.965_332_03, -0.251_220_7],
        ),
    ];
    for (c, dens, heat, flame, lo, hi) in expect {
        let n = at(c);
        assert_eq!(f.density[n], dens, "{c:?}");
        assert_eq!(f.temperature[n], heat, "{c:?}");
        assert_eq!(f.flame.as_ref().unwrap()[n], flame, "{c:?}");
        for a in 0..3 {
            assert_eq!(f.vel[a][n], 0.5 * (lo[a] + hi[a]), "{c:?} axis {a}");
        }
    }
    let st = file_stats(&p).unwrap();
    let (_, ds) = &st[0];
    assert_eq!(ds.value_count, 13051);
    // vdb_print -l: "Min value: 1.00051e-06, Max value: 1.11339"
    assert!((ds.min[0] - 1.00051e-06).abs() < 1e-10, "{:?}", ds.min);
    assert!((ds.max[0] - 1.11339).abs() < 1e-5, "{:?}", ds.max);
    assert_eq!(st[4].1.min.len(), 3);
}

#[test]
fn bridge_bare_read_sums_the_same_voxels() {
    let dir = tempfile::tempdir().unwrap();
    let f = blob_frame(IndexBox::new([0, 0, 0], [20, 25, 30]), 0.1);
    let p = dir.path().join("b.vdb");
    write_fire_frame(&p, &f, &WriteOptions::default()).unwrap();
    let g = read_frame(&p, &ReadOptions::default()).unwrap();
    let ours: f64 = g
        .density
        .iter()
        .chain(&g.temperature)
        .chain(&g.vel[0])
        .chain(&g.vel[1])
        .chain(&g.vel[2])
        .map(|&v| v as f64)
        .sum();
    let bare = vdb::bench_bare_read(&p).unwrap();
    assert!(
        (ours - bare).abs() < 1e-9 * ours.abs().max(1.0),
        "{ours} vs {bare}"
    );
    assert!(ours.abs() > 1.0);
}

/// Bit-for-bit equality of every array (NaN payloads and signed zeros included).
fn assert_bits_same(g: &FireFrame, f: &FireFrame) {
    assert_same(g, f);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let opt = |v: &Option<Vec<f32>>| v.as_deref().map(bits);
    assert!(bits(&g.density) == bits(&f.density), "density bits differ");
    assert!(
        bits(&g.temperature) == bits(&f.temperature),
        "temperature bits differ"
    );
    for a in 0..3 {
        assert!(bits(&g.vel[a]) == bits(&f.vel[a]), "vel[{a}] bits differ");
    }
    assert!(opt(&g.flame) == opt(&f.flame), "flame bits differ");
    assert!(opt(&g.fuel) == opt(&f.fuel), "fuel bits differ");
}

/// The isolated read (the reader process fills the shared buffer, this process copies) and the
/// in-process read give bit-identical frames and statistics, for a staggered vec3 (mantaflow, with
/// flame and fuel), split components (two staggered, one not) and plain grids with flame; and the
/// isolated fill gives the same bits with 1 and 3 fill threads.
#[test]
fn isolated_and_in_process_reads_agree() {
    let dir = tempfile::tempdir().unwrap();
    let f = blob_frame(IndexBox::new([-2, 0, 3], [14, 12, 19]), 0.2);
    let plain = dir.path().join("plain.vdb");
    write_fire_frame(&plain, &f, &WriteOptions::default()).unwrap();
    let b = IndexBox::new([0, 0, 0], [5, 6, 7]);
    let n = b.voxel_count() as usize;
    let vals: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
    let m = uniform_matrix(0.1);
    let split = dir.path().join("split.vdb");
    write_grids(
        &split,
        &[
            fgrid("density", b, &vals, "fog volume", m),
            fgrid("heat", b, &vals, "fog volume", m),
            fgrid("vel_x", b, &vals, "staggered", m),
            fgrid("vel_y", b, &vals, "unknown", m),
            fgrid("vel_z", b, &vals, "staggered", m),
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    // small, larger, largest, small again: the shared buffer grows (and is mapped again) on the
    // way, when this test is the first to read in the process
    for p in [
        split.clone(),
        plain.clone(),
        fixture("valid/mantaflow/fire_0016.vdb"),
        split.clone(),
    ] {
        let a = with_isolation(true, || read_frame(&p, &ReadOptions::default())).unwrap();
        let b = with_isolation(false, || read_frame(&p, &ReadOptions::default())).unwrap();
        assert_bits_same(&a, &b);
        assert!(a.density.iter().any(|&v| v != 0.0), "{}", p.display());
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let c = pool
                .install(|| with_isolation(true, || read_frame(&p, &ReadOptions::default())))
                .unwrap();
            assert_bits_same(&a, &c);
        }
        let sa = with_isolation(true, || file_stats(&p)).unwrap();
        let sb = with_isolation(false, || file_stats(&p)).unwrap();
        assert_eq!(sa, sb, "{}", p.display());
        assert!(sa.iter().all(|(_, s)| s.value_count > 0));
    }
    let m16 = with_isolation(true, || {
        read_frame(
            &fixture("valid/mantaflow/fire_0016.vdb"),
            &ReadOptions::default(),
        )
    })
    .unwrap();
    assert!(m16.flame.is_some() && m16.fuel.is_some());
    let g = read_frame(&plain, &ReadOptions::default()).unwrap();
    assert!(g.flame.is_some());
    // split: vel_x staggered along x, vel_y plain, vel_z staggered along z → box grows on −x, −z
    let s = read_frame(&split, &ReadOptions::default()).unwrap();
    assert_eq!(s.bbox, IndexBox::new([-1, 0, -1], [5, 6, 7]));
}

/// `flame_fuel: false` (what `run` reads) gives the same box and bits without flame and fuel;
/// reading into the arrays of an old frame (same size filled with NaN, larger, smaller, with or
/// without flame) gives the same bits as a fresh read: every voxel is overwritten. Both paths.
#[test]
fn lean_and_reused_reads_match_fresh_reads() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.vdb");
    let f = blob_frame(IndexBox::new([-2, 0, 3], [14, 12, 19]), 0.2);
    write_fire_frame(&plain, &f, &WriteOptions::default()).unwrap();
    let lean = ReadOptions {
        flame_fuel: false,
        ..Default::default()
    };
    for p in [fixture("valid/mantaflow/fire_0016.vdb"), plain] {
        for iso in [true, false] {
            let full = with_isolation(iso, || read_frame(&p, &ReadOptions::default())).unwrap();
            assert!(full.flame.is_some(), "{}", p.display());
            let l = with_isolation(iso, || read_frame(&p, &lean)).unwrap();
            assert!(l.flame.is_none() && l.fuel.is_none());
            let mut want = full.clone();
            want.flame = None;
            want.fuel = None;
            assert_bits_same(&want, &l);
            let mut nan = full.clone();
            for v in [&mut nan.density, &mut nan.temperature]
                .into_iter()
                .chain(nan.vel.iter_mut())
                .chain(nan.flame.iter_mut())
                .chain(nan.fuel.iter_mut())
            {
                v.fill(f32::NAN);
            }
            let big = blob_frame(IndexBox::new([0, 0, 0], [40, 40, 40]), 0.3);
            let small = blob_frame(IndexBox::new([0, 0, 0], [3, 3, 3]), 0.3);
            let mut bare = small.clone();
            bare.flame = None;
            for old in [nan, big, small, bare] {
                let r = with_isolation(iso, || {
                    read_frame_reusing(&p, &ReadOptions::default(), Some(old.clone()))
                })
                .unwrap();
                assert_bits_same(&full, &r);
                let r = with_isolation(iso, || read_frame_reusing(&p, &lean, Some(old))).unwrap();
                assert_bits_same(&want, &r);
            }
        }
    }
}

/// A crash or a hang of the isolated reader is an `Invalid` error for that request, never a
/// signal or a stall of this process; the next read starts a new reader and succeeds. Real
/// corrupt fixtures that crash OpenVDB (glibc aborts on the corrupted heap) take the same path.
#[test]
fn isolated_reader_crashes_and_hangs_are_errors() {
    let good = fixture("valid/mantaflow/fire_0008.vdb");
    let reference = with_isolation(false, || read_frame(&good, &ReadOptions::default())).unwrap();
    let read_good = || {
        let f = with_isolation(true, || read_frame(&good, &ReadOptions::default())).unwrap();
        assert_bits_same(&f, &reference);
    };
    read_good();
    let e = isolated_reader_fault(1, 30.0).unwrap_err();
    assert!(matches!(e, Error::Invalid { .. }), "{e}");
    assert!(
        e.to_string().contains("crashed") && e.to_string().contains("signal 11"),
        "{e}"
    );
    read_good();
    let t = std::time::Instant::now();
    let e = isolated_reader_fault(2, 1.0).unwrap_err();
    assert!(t.elapsed().as_secs_f64() < 10.0, "{:?}", t.elapsed());
    assert!(matches!(e, Error::Invalid { .. }), "{e}");
    assert!(e.to_string().contains("did not finish within 1 s"), "{e}");
    read_good();
    // a reader shrinking the buffer this process reads through its mapping would be a SIGBUS
    // here: the seal refuses it; punched pages only zero floats the next frame fills again
    isolated_reader_fault(3, 30.0).unwrap();
    read_good();
    let mut crashed = Vec::new();
    for entry in std::fs::read_dir(fixture("invalid")).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_none_or(|e| e != "vdb") {
            continue;
        }
        let e = with_isolation(true, || read_frame(&p, &ReadOptions::default())).unwrap_err();
        if e.to_string().contains("crashed on this file (signal") {
            assert!(matches!(e, Error::Invalid { .. }), "{e}");
            crashed.push(p.file_name().unwrap().to_string_lossy().into_owned());
            read_good();
        }
    }
    // The independent tree walk (src/vdb/header.rs) now refuses most of the fixtures that used to
    // crash OpenVDB before OpenVDB sees them; the crash path itself is covered by the injected
    // faults above. Whatever still reaches OpenVDB and crashes it was reported as a typed error.
    println!("fixtures that still crash OpenVDB inside the reader: {crashed:?}");
}

/// The validation cache (for [`vdb::validate`] and VDB points reads, which parse in this process
/// after the isolated reader read every grid) never covers changed bytes: a file validated (and
/// cached) and then overwritten in place (same path and inode) with bytes that pass the header
/// pass but fail the full read is refused again. Frame reads never use the cache (the isolated
/// reader parses every frame itself).
#[test]
fn validation_cache_does_not_hide_an_in_place_rewrite() {
    let good = std::fs::read(fixture("valid/mantaflow/fire_0016.vdb")).unwrap();
    // corrupt fixtures whose header is fine, so only the full read can catch them
    let bad: Vec<Vec<u8>> = std::fs::read_dir(fixture("invalid"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "vdb"))
        .filter(|p| vdb::check_header(p).is_ok())
        .filter(|p| with_isolation(true, || vdb::validate(p)).is_err())
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    assert!(!bad.is_empty(), "no corrupt fixture with a valid header");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.vdb");
    std::fs::write(&p, &good).unwrap();
    // older than the "racy" window (timestamps in whole seconds ≤ 2 s from now), so the
    // validation is cached
    std::thread::sleep(std::time::Duration::from_millis(3100));
    with_isolation(true, || {
        let n0 = isolated_reader_requests();
        vdb::validate(&p).unwrap();
        assert_eq!(isolated_reader_requests(), n0 + 1);
        vdb::validate(&p).unwrap();
        assert_eq!(
            isolated_reader_requests(),
            n0 + 1,
            "a cached validation asked the reader"
        );
        let a = read_frame(&p, &ReadOptions::default()).unwrap();
        let again = read_frame(&p, &ReadOptions::default()).unwrap();
        assert_eq!(
            isolated_reader_requests(),
            n0 + 3,
            "frame reads go to the reader every time"
        );
        assert_bits_same(&a, &again);
        let mut f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
        use std::io::Write;
        f.write_all(&bad[0]).unwrap();
        f.set_len(bad[0].len() as u64).unwrap();
        drop(f);
        assert!(vdb::validate(&p).is_err());
        assert!(read_frame(&p, &ReadOptions::default()).is_err());
    });
}

/// A frame of a sequence that crashes OpenVDB (a flipped byte in a blosc chunk: glibc aborts on
/// the corrupted heap inside the isolated reader) ends `fireflakes run` with exit 2 and an error
/// naming the file and the crash, never a signal; the frame before it is written, nothing of it or
/// after it is.
#[test]
fn run_over_a_file_that_crashes_openvdb_exits_2_naming_it() {
    let bin = env!("CARGO_BIN_EXE_fireflakes");
    let dir = tempfile::tempdir().unwrap();
    let pat = dir
        .path()
        .join("fire.$F4.vdb")
        .to_string_lossy()
        .into_owned();
    let o = std::process::Command::new(bin)
        .args([
            "scene", "fireball", "--res", "16x32x32", "--frames", "3", "--output", &pat,
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let crashing = fixture("invalid/flip_real_009156_1.vdb");
    std::fs::copy(&crashing, dir.path().join("fire.0002.vdb")).unwrap();
    let out = dir.path().join("out");
    let o = std::process::Command::new(bin)
        .args([
            "--progress",
            "none",
            "run",
            "--input",
            &pat,
            "--frames",
            "1-3",
            "--output",
        ])
        .arg(out.join("fl.$F4.ply"))
        .args(["--amount", "0.1"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    // refused either by the independent tree walk (corrupt) or, if it gets past it, by the
    // isolated reader's crash report: both name the file, neither is a signal
    assert!(
        e.contains("fire.0002.vdb")
            && (e.contains("crashed on this file") || e.contains("corrupt or truncated")),
        "{e}"
    );
    let mut written: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    written.sort();
    assert_eq!(written, ["fl.0001.ply"]);
}

/// The AVX2 block kernels of the dense fill (cpp/read.cpp: 8x8 transposes of float leaves, Vec3f
/// leaves de-interleaved into the three outputs, broadcast tiles) give exactly the bits of the
/// voxel-at-a-time loop, for float, half, vec3s and half vec3 grids and a level set (background
/// +width, pruned −width tiles), over boxes not aligned to leaves, larger than the tree, outside
/// it, one voxel / row / plane thin, and leaf blocks of random values with NaN payloads, −0,
/// denormals and infinities, constant blocks (tiles), empty blocks (background) and sparse ones.
#[test]
fn fill_kernels_agree_bit_for_bit() {
    if !vdb::fill_avx2_available() {
        crate::common::loud("SKIPPED fill_kernels_agree_bit_for_bit: this CPU has no AVX2");
        return;
    }
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let special = [
        f32::from_bits(0x7fc0_1234), // quiet NaN with a payload
        f32::from_bits(0xffc0_0077), // negative quiet NaN with a payload
        -0.0,
        f32::from_bits(1),           // smallest denormal
        f32::from_bits(0x8000_0303), // negative denormal
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::MAX,
    ];
    let b = IndexBox::new([-13, 5, -20], [29, 40, 17]);
    let [nx, ny, nz] = [43usize, 36, 38];
    assert_eq!(b.voxel_count() as usize, nx * ny * nz);
    // per leaf-aligned 8³ block: 0 empty, 1 constant, 2 random with specials, 3 sparse
    let mut fields: Vec<Vec<f32>> = Vec::new();
    for _ in 0..4 {
        let mut v = vec![0f32; nx * ny * nz];
        let mut mode = std::collections::HashMap::new();
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let c = [i as i32 - 13, j as i32 + 5, k as i32 - 20];
                    let key = (c[0] >> 3, c[1] >> 3, c[2] >> 3);
                    let m = *mode.entry(key).or_insert_with(|| (rnd() % 4, rnd()));
                    let r = rnd();
                    v[i + nx * (j + ny * k)] = match m.0 {
                        0 => 0.0,
                        1 => (m.1 % 1000) as f32 * 0.25 - 100.0,
                        2 if r % 7 == 0 => special[(r >> 8) as usize % special.len()],
                        2 => (r >> 40) as f32 * 1e-4 - 800.0,
                        _ if r % 9 == 0 => (r >> 40) as f32 * -3e-3,
                        _ => 0.0,
                    };
                }
            }
        }
        fields.push(v);
    }
    let dir = tempfile::tempdir().unwrap();
    let m = uniform_matrix(0.1);
    let vec3 = |name: &str, half: bool| {
        GridData::Vec3(Vec3GridData {
            name: name.into(),
            bbox: b,
            values: [&fields[1], &fields[2], &fields[3]],
            class: "unknown".into(),
            vector_type: String::new(),
            half,
            transform: m,
            metadata: vec![],
        })
    };
    let mut half = fgrid("h", b, &fields[0], "fog volume", m);
    if let GridData::Float(g) = &mut half {
        g.half = true;
    }
    let p = dir.path().join("k.vdb");
    write_grids(
        &p,
        &[
            fgrid("f", b, &fields[0], "fog volume", m),
            half,
            vec3("v", false),
            vec3("vh", true),
        ],
        &WriteOptions::default(),
    )
    .unwrap();
    // a level set: a sphere's distance, clamped to the band
    let ls = dir.path().join("ls.vdb");
    let mut sdf = vec![0f32; nx * ny * nz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let d = ((i as f32 - 20.0).powi(2)
                    + (j as f32 - 17.0).powi(2)
                    + (k as f32 - 19.0).powi(2))
                .sqrt()
                    - 14.0;
                sdf[i + nx * (j + ny * k)] = d.clamp(-3.0, 3.0);
            }
        }
    }
    write_level_set(&ls, "surface", b, &Transform::uniform(0.1), &sdf, 3.0, &[]).unwrap();

    // boxes: the grid's, larger, outside, thin, and random odd ones around it
    let mut boxes = vec![
        b,
        IndexBox::new([-40, -17, -33], [44, 61, 30]),
        IndexBox::new([100, 100, 100], [109, 103, 117]),
        IndexBox::new([3, 9, -4], [3, 9, -4]),
        IndexBox::new([-13, 12, 0], [29, 12, 0]),
        IndexBox::new([-8, 5, -20], [-8, 40, 17]),
        IndexBox::new([0, 8, -16], [15, 23, 7]),
    ];
    for _ in 0..40 {
        let mut lo = [0i32; 3];
        let mut hi = [0i32; 3];
        for a in 0..3 {
            let x0 = (rnd() % 70) as i32 - 30;
            let w = (rnd() % 30) as i32;
            lo[a] = x0;
            hi[a] = x0 + w;
        }
        boxes.push(IndexBox::new(lo, hi));
    }
    let bits = |v: &[Vec<f32>]| {
        v.iter()
            .map(|c| c.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    };
    let mut leaf_values = 0usize;
    for (file, grid, is_vec3) in [
        (&p, "f", false),
        (&p, "h", false),
        (&p, "v", true),
        (&p, "vh", true),
        (&ls, "surface", false),
    ] {
        for bx in &boxes {
            let read = |k| {
                dense_cols(bx.voxel_count() as usize, is_vec3, |o| {
                    read_grid_dense_kernel(file, grid, bx, is_vec3, -1, k, o).unwrap()
                })
            };
            let scalar = read(FillKernel::Scalar);
            let avx2 = read(FillKernel::Avx2);
            assert!(
                bits(&scalar) == bits(&avx2),
                "{grid} over {bx:?}: the AVX2 fill differs from the scalar one"
            );
            assert!(
                bits(&scalar) == bits(&read(FillKernel::Auto)),
                "{grid} {bx:?}"
            );
            leaf_values += scalar[0]
                .iter()
                .filter(|v| v.is_nan() || (**v != 0.0 && v.abs() != 3.0))
                .count();
        }
    }
    assert!(leaf_values > 100_000, "{leaf_values}");
}

/// The direct decoder (the isolated reader's path for float and vec3s grids) gives OpenVDB's
/// bits — `read_grid_dense_kernel`, i.e. OpenVDB's tree and the fill — for every grid of:
/// OpenVDB-written cases of each leaf encoding, tile level and compression (none, zip, blosc,
/// each with and without active-mask compression; full and half floats), every valid fixture,
/// the mantaflow cache (half floats; its staggered velocity read as plain here), over boxes that
/// hold the grid, exceed it, cut it, lie outside it and touch each tile, with the AVX2 kernels
/// and the scalar loop. It declines (Ok(false)) what it does not decode: staggered reads, other
/// types. A damaged chunk is an error from it (the reader then asks OpenVDB), and the isolated
/// read of such a file answers exactly as the in-process OpenVDB read does.
#[test]
fn direct_decoder_matches_openvdb() {
    use fireflakes::vdb::compress::*;
    let dir = tempfile::tempdir().unwrap();
    let mut files: Vec<PathBuf> = Vec::new();
    for c in [
        NONE,
        ZIP,
        ACTIVE_MASK,
        ZIP | ACTIVE_MASK,
        BLOSC,
        BLOSC | ACTIVE_MASK,
    ] {
        for half in [false, true] {
            let p = dir.path().join(format!("cases_{c}_{half}.vdb"));
            write_decoder_cases(&p, c, half).unwrap();
            files.push(p);
        }
    }
    let cases = files.len();
    // this tool's own writer: a fire frame (blosc + active mask, fog volumes), half floats, a
    // level set (negative background, inactive values of both signs)
    let plain = dir.path().join("plain.vdb");
    let f = blob_frame(IndexBox::new([-2, 0, 3], [14, 12, 19]), 0.2);
    write_fire_frame(&plain, &f, &WriteOptions::default()).unwrap();
    let halfp = dir.path().join("half.vdb");
    write_fire_frame(
        &halfp,
        &f,
        &WriteOptions {
            half_vel: true,
            ..WriteOptions::default()
        },
    )
    .unwrap();
    let ls = dir.path().join("ls.vdb");
    let lb = IndexBox::new([-13, 5, -20], [29, 40, 17]);
    let d = [43usize, 36, 38];
    let mut sdf = vec![0f32; d[0] * d[1] * d[2]];
    for k in 0..d[2] {
        for j in 0..d[1] {
            for i in 0..d[0] {
                let r = ((i as f32 - 20.0).powi(2)
                    + (j as f32 - 17.0).powi(2)
                    + (k as f32 - 19.0).powi(2))
                .sqrt();
                sdf[i + d[0] * (j + d[1] * k)] = (r - 14.0).clamp(-3.0, 3.0);
            }
        }
    }
    write_level_set(&ls, "surface", lb, &Transform::uniform(0.1), &sdf, 3.0, &[]).unwrap();
    files.extend([plain, halfp, ls]);
    let mut stack = vec![fixture("valid")];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "vdb") {
                files.push(p);
            }
        }
    }
    files.sort();
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/mantaflow-plume");
    for f in ["fire_0001.vdb", "fire_0016.vdb"] {
        if shared.join(f).exists() {
            files.push(shared.join(f));
        } else {
            eprintln!(
                "NOTE direct_decoder_matches_openvdb: {} is not here (the fixtures/valid copy of the cache is read instead)",
                shared.join(f).display()
            );
        }
    }
    assert!(files.len() > cases + 6, "{} files", files.len());
    let bits = |v: &[Vec<f32>]| {
        v.iter()
            .map(|c| c.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    };
    let (mut decoded, mut tiles_seen) = (0usize, std::collections::BTreeSet::new());
    // every blosc chunk the decoder's own blosc decoder decodes is decoded by libblosc too and
    // compared, byte for byte (a difference fails the read)
    direct_blosc_counts(true);
    for (fi, p) in files.iter().enumerate() {
        let grids = list_grids(p).unwrap();
        for g in &grids {
            let vec3 = match g.value_type.as_str() {
                "float" => false,
                "vec3s" => true,
                _ => continue,
            };
            let Some(b) = g.bbox else { continue };
            let (lo, hi) = (b.min, b.max);
            // 64-bit box corners clamped to int32 (the edge fixtures reach ±2^31)
            let at = |v: i32, d: i64| (v as i64 + d).clamp(i32::MIN as i64, i32::MAX as i64) as i32;
            let bx = |a: [i32; 3], da: [i64; 3], z: [i32; 3], dz: [i64; 3]| {
                IndexBox::new(
                    [at(a[0], da[0]), at(a[1], da[1]), at(a[2], da[2])],
                    [at(z[0], dz[0]), at(z[1], dz[1]), at(z[2], dz[2])],
                )
            };
            let mut boxes = if b.voxel_count() > 1 << 22 {
                // a grid too large to read densely: boxes at both ends of each axis
                vec![
                    bx(lo, [-3, -3, -3], lo, [20, 9, 9]),
                    bx(hi, [-20, -9, -9], hi, [3, 3, 3]),
                    bx(lo, [0, 0, 0], lo, [0, 0, 0]),
                    bx(hi, [-7, 0, 0], hi, [0, 0, 0]),
                ]
            } else {
                vec![
                    b,
                    bx(lo, [-9, -5, -17], hi, [11, 8, 3]),
                    bx(lo, [0, 0, 0], [lo[0], hi[1], lo[2]], [0, 0, 0]),
                    bx(
                        [hi[0], lo[1], lo[2]],
                        [40, 0, 0],
                        [hi[0], lo[1], lo[2]],
                        [47, 3, 9],
                    ),
                    IndexBox::new(
                        [lo[0] + (hi[0] - lo[0]) / 2, lo[1], lo[2]],
                        [hi[0], lo[1] + (hi[1] - lo[1]) / 2, hi[2]],
                    ),
                ]
            };
            if fi < cases {
                // the written cases' tiles: lower (80.., 88.., 0/8/0), upper (256.., 0/128/0),
                // root (4096.., 0/-4096/0), and across the lower node's edge
                boxes.extend([
                    IndexBox::new([-20, -20, -20], [100, 20, 20]),
                    IndexBox::new([250, -3, -3], [262, 4, 4]),
                    IndexBox::new([-2, 125, -2], [3, 131, 3]),
                    IndexBox::new([4090, -2, -2], [4101, 3, 3]),
                    IndexBox::new([-3, -4101, -3], [3, -4090, 3]),
                    IndexBox::new([120, -1, -1], [136, 9, 9]),
                    IndexBox::new([-2, -2, 125], [3, 3, 145]),
                ]);
            }
            for bx in &boxes {
                let n = bx.voxel_count() as usize;
                let read = |direct: bool, k: FillKernel| {
                    dense_cols(n, vec3, |o| {
                        if direct {
                            let used = read_grid_dense_direct(p, &g.name, bx, vec3, -1, k, o)
                                .unwrap_or_else(|e| panic!("{}: {}: {e}", p.display(), g.name));
                            assert!(
                                used,
                                "{} grid {}: not decoded directly",
                                p.display(),
                                g.name
                            );
                        } else {
                            read_grid_dense_kernel(p, &g.name, bx, vec3, -1, k, o).unwrap();
                        }
                    })
                };
                let want = read(false, FillKernel::Scalar);
                let ks: &[FillKernel] = if vdb::fill_avx2_available() {
                    &[FillKernel::Auto, FillKernel::Scalar]
                } else {
                    &[FillKernel::Scalar]
                };
                for &k in ks {
                    let got = read(true, k);
                    assert!(
                        bits(&got) == bits(&want),
                        "{} grid {} over {bx:?} ({k:?}): the direct decoder differs from OpenVDB",
                        p.display(),
                        g.name
                    );
                }
                decoded += 1;
                if fi < cases {
                    for v in &want[0] {
                        if [
                            3.25f32, -7.5, 8.5, 15.5, 11.0, 12.0, 13.0, 14.0, 7.0, 9.0, 5.0, 6.0,
                            2.5,
                        ]
                        .contains(v)
                        {
                            tiles_seen.insert(v.to_bits());
                        }
                    }
                }
            }
            // staggered reads are OpenVDB's (fill_box_staggered)
            let b = boxes[0];
            let mut out = vec![vec![0f32; b.voxel_count() as usize]; 3];
            let [x, y, z] = &mut out[..] else {
                unreachable!()
            };
            let (axis, y, z) = if vec3 {
                (3, &mut y[..], &mut z[..])
            } else {
                (0, &mut [][..], &mut [][..])
            };
            assert!(!read_grid_dense_direct(
                p,
                &g.name,
                &b,
                vec3,
                axis,
                FillKernel::Auto,
                [x, y, z]
            )
            .unwrap());
        }
    }
    assert!(decoded > 200, "{decoded} grid reads compared");
    let [own, blosc] = direct_blosc_counts(false);
    assert!(
        own > 10_000,
        "{own} blosc chunks decoded by the decoder's own blosc decoder ({blosc} by libblosc)"
    );
    // every tile and inactive value of the written cases showed up in some box (half floats
    // keep these values exactly)
    assert_eq!(tiles_seen.len(), 13, "{tiles_seen:?}");

    // a blosc chunk damaged inside its compressed bytes (its size and header intact, so the
    // header pass lets it through): the decoder errs or gives OpenVDB's bits, and the isolated
    // read answers as the in-process read does
    let src = dir
        .path()
        .join(format!("cases_{}_false.vdb", BLOSC | ACTIVE_MASK));
    let mut bytes = std::fs::read(&src).unwrap();
    let len = bytes.len();
    for i in (len / 3..len / 3 + 64).step_by(3) {
        bytes[i] ^= 0x5a;
    }
    let bad = dir.path().join("damaged.vdb");
    std::fs::write(&bad, &bytes).unwrap();
    if check_header(&bad).is_ok() {
        let o = ReadOptions {
            names: GridNames {
                density: vec!["s".into()],
                temperature: vec!["s".into()],
                vel: vec!["v".into()],
                ..GridNames::default()
            },
            ..ReadOptions::default()
        };
        let a = with_isolation(true, || read_frame(&bad, &o));
        let b = with_isolation(false, || read_frame(&bad, &o));
        match (&a, &b) {
            (Ok(a), Ok(b)) => assert_bits_same(a, b),
            (Err(x), Err(y)) => assert!(
                std::mem::discriminant(x) == std::mem::discriminant(y),
                "{x} / {y}"
            ),
            _ => panic!("isolated {a:?} vs in-process {b:?}"),
        }
    } else {
        eprintln!("NOTE direct_decoder_matches_openvdb: the damage hit a header the pass checks");
    }
}

/// The direct decoder's own blosc decoder against libblosc on single chunks: every blosc chunk
/// of OpenVDB-written files (the decoder cases with blosc, ± active mask, full and half floats,
/// and this tool's fire frames) decodes to libblosc's bytes, all of OpenVDB's kind by the own
/// decoder; then each chunk damaged (every header and split-size byte and a spread of the
/// compressed bytes flipped several ways, the chunk cut short with its header's size made to
/// match, sizes set to extremes): whenever the own decoder decodes a chunk, libblosc decodes it
/// to the same bytes; when it does not, the decoder hands the chunk to libblosc (whose verdict is
/// then the decoder's). Nothing crashes.
#[test]
fn own_blosc_decoder_gives_libblosc_bytes() {
    use fireflakes::vdb::compress::*;
    let dir = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for c in [BLOSC, BLOSC | ACTIVE_MASK] {
        for half in [false, true] {
            let p = dir.path().join(format!("cases_{c}_{half}.vdb"));
            write_decoder_cases(&p, c, half).unwrap();
            files.push(p);
        }
    }
    let f = blob_frame(IndexBox::new([-2, 0, 3], [30, 28, 19]), 0.2);
    for half_vel in [false, true] {
        let p = dir.path().join(format!("frame_{half_vel}.vdb"));
        let o = WriteOptions {
            half_vel,
            ..WriteOptions::default()
        };
        write_fire_frame(&p, &f, &o).unwrap();
        files.push(p);
    }
    // the chunks: an i64 size n, then a blosc 1 header (version 2) whose compressed size is n
    let mut chunks: Vec<(Vec<u8>, usize)> = Vec::new();
    for p in &files {
        let b = std::fs::read(p).unwrap();
        let mut i = 0;
        while i + 24 <= b.len() {
            let n = i64::from_le_bytes(b[i..i + 8].try_into().unwrap());
            let h = &b[i + 8..i + 24];
            let u = |o: usize| u32::from_le_bytes(h[o..o + 4].try_into().unwrap()) as usize;
            if h[0] == 2 && n >= 16 && u(12) as i64 == n && i + 8 + n as usize <= b.len() {
                let n = n as usize;
                chunks.push((b[i + 8..i + 8 + n].to_vec(), u(4)));
                i += 8 + n;
            } else {
                i += 1;
            }
        }
    }
    assert!(chunks.len() > 100, "{} blosc chunks found", chunks.len());
    let decode = |c: &[u8], bytes: usize, own: bool| {
        let mut out = vec![0u8; bytes];
        let r = blosc_chunk_decode(c, own, &mut out);
        (r, out)
    };
    let (mut own_ok, mut split4, mut stored) = (0, 0, 0);
    for (c, bytes) in &chunks {
        let (r, want) = decode(c, *bytes, false);
        assert_eq!(r, 1, "libblosc refuses a chunk OpenVDB wrote");
        let (o, got) = decode(c, *bytes, true);
        // OpenVDB's kind: stored as it is (flag 0x2), or LZ4 (flags >> 5 == 1), shuffled,
        // type size 4, a multiple of 4 bytes; no bytes at all is libblosc's
        if *bytes > 0 && (c[2] & 2 != 0 || (c[2] >> 5 == 1 && c[3] == 4 && bytes % 4 == 0)) {
            assert_eq!(
                o, 1,
                "the own decoder declines an OpenVDB chunk of {bytes} bytes"
            );
        }
        if o == 1 {
            assert!(
                got == want,
                "a chunk of {bytes} bytes decoded otherwise than by libblosc"
            );
            own_ok += 1;
            split4 += usize::from(bytes / 4 >= 128 && c[2] & 0x12 == 0);
            stored += usize::from(c[2] & 2 != 0);
        }
    }
    assert!(
        own_ok > 100 && split4 > 10 && stored > 10,
        "{own_ok} own decodes, {split4} of 4 splits, {stored} stored"
    );
    // damaged chunks: agreement whenever the own decoder answers "decoded"
    let mut damaged = 0usize;
    let mut check = |c: &[u8], bytes: usize| {
        let (o, got) = decode(c, bytes, true);
        if o == 1 {
            let (r, want) = decode(c, bytes, false);
            assert!(
                r == 1 && got == want,
                "the own decoder decodes a damaged chunk libblosc gives {r} for"
            );
        }
        damaged += 1;
    };
    let mut picked: Vec<&(Vec<u8>, usize)> = chunks.iter().step_by(chunks.len() / 40 + 1).collect();
    picked.extend(
        chunks
            .iter()
            .filter(|(c, b)| b / 4 >= 128 && c[2] & 0x12 == 0)
            .take(8),
    );
    picked.extend(chunks.iter().filter(|(c, _)| c[2] & 2 != 0).take(4));
    for (c, bytes) in picked {
        let n = c.len();
        // the header (12..16 is the compressed size: a change is refused first) and the
        // bstarts / first split size bytes, every byte; the rest on a stride
        let positions: Vec<usize> = (0..n.min(40)).chain((40..n).step_by(7)).collect();
        for &i in &positions {
            for x in [0x01u8, 0x80, 0xff, 0x5a, 0x10, 0x20] {
                let mut d = c.clone();
                d[i] ^= x;
                check(&d, *bytes);
            }
        }
        for v in [0u32, 1, 3, 4, 0x7fff_ffff, 0x8000_0000, u32::MAX, n as u32] {
            for at in [8usize, 16, 20].into_iter().filter(|&a| a + 4 <= n) {
                let mut d = c.clone();
                d[at..at + 4].copy_from_slice(&v.to_le_bytes());
                check(&d, *bytes);
            }
        }
        // cut short, the header's compressed size made to match
        for cut in [n - 1, n - 5, n / 2, 24, 20, 17, 16] {
            if cut >= 16 && cut < n {
                let mut d = c[..cut].to_vec();
                d[12..16].copy_from_slice(&(cut as u32).to_le_bytes());
                check(&d, *bytes);
            }
        }
    }
    assert!(damaged > 1000, "{damaged} damaged chunks");
}

/// `n` NaN-filled values per column (three for a vec3 grid, one otherwise) filled by `read`
/// (which gets empty y and z slices for a scalar grid).
fn dense_cols(n: usize, vec3: bool, read: impl FnOnce([&mut [f32]; 3])) -> Vec<Vec<f32>> {
    let mut out = vec![vec![f32::NAN; n]; if vec3 { 3 } else { 1 }];
    match &mut out[..] {
        [x, y, z] => read([x, y, z]),
        [x] => read([x, &mut [], &mut []]),
        _ => unreachable!(),
    }
    out
}
