//! Every preset at a reduced resolution: fields change over time, stay finite, don't explode, and
//! runs are deterministic for a seed.

use fireflakes::firesim::{preset, simulate, PreviewSheet, SceneParams, PRESETS};

fn checksum(g: &[f32]) -> f64 {
    g.iter()
        .enumerate()
        .map(|(i, v)| *v as f64 * (1.0 + (i % 7) as f64))
        .sum()
}

#[test]
fn every_preset_changes_over_time_stays_finite_and_bounded() {
    for name in PRESETS {
        let spec = preset(name).unwrap();
        let mut p = SceneParams::new(&spec);
        p.res = [12, 24, 12];
        p.frames = 10;
        p.seed = 7;
        let mut sums = Vec::new();
        let mut sheet = PreviewSheet::new(p.frames, 3);
        let mut numbers = Vec::new();
        let stats = simulate(&spec, &p, |f| {
            assert_eq!(f.dims.as_array(), [12, 24, 12]);
            assert!(f.flame.is_some() && f.fuel.is_some());
            numbers.push(f.frame);
            sums.push((
                checksum(&f.temperature),
                checksum(&f.density),
                checksum(&f.vel[1]),
            ));
            sheet.add(&f);
            Ok(())
        })
        .unwrap();
        assert_eq!(numbers, (1..=10).collect::<Vec<i64>>(), "{name}");
        assert_eq!(stats.frames, 10);
        eprintln!(
            "{name}: max speed per frame {:?}, max T {:?}, substeps {}, pcg mean {:.1} max {}, div {:.2e}",
            stats
                .max_speed
                .iter()
                .map(|v| (v * 100.0).round() / 100.0)
                .collect::<Vec<_>>(),
            stats
                .max_temperature
                .iter()
                .map(|v| (v * 100.0).round() / 100.0)
                .collect::<Vec<_>>(),
            stats.substeps,
            stats.pcg_mean_iterations,
            stats.pcg_max_iterations,
            stats.max_divergence
        );
        // changes over time
        for w in sums.windows(2) {
            assert_ne!(w[0], w[1], "{name}: consecutive frames identical");
        }
        // something burns
        assert!(stats.max_temperature.iter().any(|t| *t > 0.5), "{name}");
        // not exploding: the domain is 2 units tall; flames move at a few units/s
        assert!(
            stats.max_speed.iter().all(|v| v.is_finite() && *v < 20.0),
            "{name}: {:?}",
            stats.max_speed
        );
        assert!(
            stats.max_speed.iter().any(|v| *v > 0.05),
            "{name}: nothing moves"
        );
        assert_eq!(stats.unconverged, 0, "{name}");
        assert!(
            stats.max_divergence <= spec.solver.tolerance * 1.05,
            "{name}"
        );
        let png = sheet.encode_png().unwrap();
        assert!(png.starts_with(b"\x89PNG"));
    }
}

#[test]
fn deterministic_for_a_seed_and_thread_count() {
    let spec = preset("attack").unwrap();
    let mut p = SceneParams::new(&spec);
    p.res = [10, 20, 10];
    p.frames = 4;
    let run = |threads: usize, seed: u64| {
        let mut p = p.clone();
        p.seed = seed;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut last = None;
            simulate(&spec, &p, |f| {
                last = Some(f);
                Ok(())
            })
            .unwrap();
            last.unwrap()
        })
    };
    let a = run(1, 5);
    let b = run(3, 5);
    assert_eq!(a, b);
    let c = run(2, 6);
    assert_ne!(a.temperature, c.temperature);
}

fn bin() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_fireflakes"))
}

#[test]
fn cli_scene_writes_a_preview_and_rejects_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let png_path = dir.path().join("sheet.png");
    let out = bin()
        .args(["--progress", "none", "scene", "down", "--res", "8x16x8"])
        .args(["--frames", "3", "--preview-frames", "3", "--preview"])
        .arg(&png_path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png_path).unwrap();
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let r = dec.read_info().unwrap();
    let info = r.info();
    // 3 panels of max(nx, nz) = 8 px scaled by 8, gaps of 2 px; two rows of 16 px scaled by 8
    assert_eq!(info.width, 3 * (8 * 8 + 2) + 2);
    assert_eq!(info.height, 2 * (16 * 8 + 2) + 2);

    let out = bin().args(["scene", "campfire"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("rotating-fireball") && err.contains("campfire"),
        "{err}"
    );

    let out = bin()
        .args(["scene", "down", "--res", "8x16"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--res"));
}

#[test]
fn cli_scene_writes_raw_frames_with_metadata() {
    use fireflakes::firesim::raw::read_raw;
    let dir = tempfile::tempdir().unwrap();
    let pat = dir.path().join("fire.$F4.ffraw");
    let out = bin()
        .args(["--progress", "none", "scene", "running", "--res", "8x16x8"])
        .args(["--frames", "3", "--seed", "4", "--out"])
        .arg(&pat)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // the same frames straight from the library
    let spec = preset("running").unwrap();
    let mut p = SceneParams::new(&spec);
    p.res = [8, 16, 8];
    p.frames = 3;
    p.seed = 4;
    let mut lib = Vec::new();
    simulate(&spec, &p, |f| {
        lib.push(f);
        Ok(())
    })
    .unwrap();
    for f in 1..=3 {
        let (g, meta) = read_raw(&dir.path().join(format!("fire.{f:04}.ffraw"))).unwrap();
        assert_eq!(g, lib[f - 1]);
        let get = |k: &str| meta.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        assert_eq!(get("fireflakes_scene").as_deref(), Some("running"));
        assert_eq!(get("fireflakes_seed").as_deref(), Some("4"));
        assert_eq!(get("fireflakes_res").as_deref(), Some("8x16x8"));
        assert!((g.transform.voxel_size[1] - 2.0 / 16.0).abs() < 1e-12);
    }
    let out = bin()
        .args([
            "scene", "running", "--res", "8x16x8", "--frames", "2", "--out",
        ])
        .arg(dir.path().join("fixed.ffraw"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--out"));
}

#[test]
fn cli_scene_writes_vdb_frames_that_reopen_with_grids_and_metadata() {
    use fireflakes::field::IndexBox;
    use fireflakes::vdb::{file_metadata, list_grids, read_frame, ReadOptions};
    let dir = tempfile::tempdir().unwrap();
    let pat = dir.path().join("fire.$F4.vdb");
    let out = bin()
        .args(["--progress", "none", "scene", "attack", "--res", "8x16x10"])
        .args(["--frames", "3", "--seed", "9", "--out"])
        .arg(&pat)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let spec = preset("attack").unwrap();
    let mut p = SceneParams::new(&spec);
    p.res = [8, 16, 10];
    p.frames = 3;
    p.seed = 9;
    let mut lib = Vec::new();
    simulate(&spec, &p, |f| {
        lib.push(f);
        Ok(())
    })
    .unwrap();
    for f in 1..=3i64 {
        let path = dir.path().join(format!("fire.{f:04}.vdb"));
        let mut names: Vec<String> = list_grids(&path)
            .unwrap()
            .into_iter()
            .map(|g| g.name)
            .collect();
        names.sort();
        assert_eq!(names, ["density", "flame", "fuel", "temperature", "vel"]);
        let meta = file_metadata(&path).unwrap();
        let get = |k: &str| meta.iter().find(|(a, _)| a == k).map(|(_, v)| v.clone());
        assert_eq!(get("fireflakes_scene").as_deref(), Some("attack"));
        assert_eq!(get("fireflakes_seed").as_deref(), Some("9"));
        assert_eq!(get("fireflakes_res").as_deref(), Some("8x16x10"));
        assert!(get("fireflakes_solver").unwrap().contains("MGPCG"));
        let want = &lib[f as usize - 1];
        let g = read_frame(
            &path,
            &ReadOptions {
                bbox: Some(IndexBox::from_dims([8, 16, 10])),
                frame: f,
                ..ReadOptions::default()
            },
        )
        .unwrap();
        assert_eq!(g.frame, f);
        for a in 0..3 {
            assert!((g.transform.voxel_size[a] - 2.0 / 16.0).abs() < 1e-9);
            assert!((g.transform.origin[a] - want.transform.origin[a]).abs() < 1e-9);
        }
        assert_eq!(g.density, want.density);
        assert_eq!(g.temperature, want.temperature);
        assert_eq!(g.vel, want.vel);
        assert_eq!(g.flame, want.flame);
        assert_eq!(g.fuel, want.fuel);
    }
}
