//! `--source`: each preset recognises a file written in that source's naming (written with the
//! bridge), `auto` measures the mantaflow plume's units, contradicting flags warn (or fail).

use fireflakes::input::{FireInput, FrameFile};
use fireflakes::meta::MetaValue;
use fireflakes::pipeline::VelocityUnit;
use fireflakes::plume::{plume_frame, PlumeParams};
use fireflakes::source::{
    decide, detect, measure, recognise, Given, Source, SourceRequest, UpAxis,
};
use fireflakes::vdb::{self, uniform_matrix, FloatGridData, GridData, Vec3GridData, WriteOptions};
use std::path::{Path, PathBuf};

/// The shared mantaflow plume; its absence is a failure, never a skip.
fn plume_dir() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    root.ancestors()
        .map(|a| a.join("shared/fixtures/mantaflow-plume"))
        .find(|p| p.join("fire_0001.vdb").is_file())
        .expect("../shared/fixtures/mantaflow-plume is missing: the source tests need it (see ../shared/README.md)")
}

fn fl<'a>(name: &str, v: &'a [f32], f: &fireflakes::field::FireFrame) -> GridData<'a> {
    GridData::Float(FloatGridData {
        name: name.into(),
        bbox: f.bbox,
        values: v,
        class: "fog volume".into(),
        half: false,
        transform: uniform_matrix(f.voxel_size()),
        metadata: vec![],
    })
}

fn frames(pattern: &str) -> (FireInput, Vec<FrameFile>) {
    let input = FireInput::new(pattern);
    let f = input.resolve().unwrap();
    (input, f)
}

/// Write two plume frames with the grid names, class and metadata of a source.
fn write_source(
    dir: &Path,
    temp: &str,
    vel: &str,
    staggered: bool,
    extra: &[&str],
    creator: Option<&str>,
) -> String {
    let p = PlumeParams::small();
    for fr in 1..=2 {
        let f = plume_frame(&p, fr);
        let m = uniform_matrix(f.voxel_size());
        let mut grids = vec![fl("density", &f.density, &f), fl(temp, &f.temperature, &f)];
        for e in extra {
            grids.push(fl(e, &f.density, &f));
        }
        grids.push(GridData::Vec3(Vec3GridData {
            name: vel.into(),
            bbox: f.bbox,
            values: [&f.vel[0], &f.vel[1], &f.vel[2]],
            class: if staggered { "staggered" } else { "unknown" }.into(),
            vector_type: String::new(),
            half: false,
            transform: m,
            metadata: vec![],
        }));
        let opts = WriteOptions {
            half_vel: false,
            metadata: creator
                .map(|c| vec![("creator".to_string(), MetaValue::Str(c.to_string()))])
                .unwrap_or_default(),
        };
        vdb::write_grids(&dir.join(format!("f.{fr:04}.vdb")), &grids, &opts).unwrap();
    }
    dir.join("f.$F4.vdb").to_string_lossy().into_owned()
}

/// temperature and velocity names, staggered, extra grids, creator, expected source, up, unit.
type Case = (
    &'static str,
    &'static str,
    bool,
    &'static [&'static str],
    Option<&'static str>,
    Option<Source>,
    UpAxis,
    VelocityUnit,
);

#[test]
fn each_source_is_recognised_from_its_naming_and_metadata() {
    let cases: [Case; 5] = [
        (
            "temperature",
            "vel",
            false,
            &[],
            Some("Houdini 20.0.590 GEO_VDBTranslator"),
            Some(Source::Houdini),
            UpAxis::Y,
            VelocityUnit::WorldPerSecond,
        ),
        (
            "temperature",
            "velocity",
            true,
            &["color_r", "react"],
            None,
            Some(Source::Blender),
            UpAxis::Z,
            VelocityUnit::VoxelsPerTimeUnit,
        ),
        (
            "heat",
            "vel",
            true,
            &["flame", "fuel"],
            None,
            Some(Source::Mantaflow),
            UpAxis::Y,
            VelocityUnit::VoxelsPerTimeUnit,
        ),
        (
            "temperature",
            "vel",
            false,
            &[],
            Some("EmberGen 1.2"),
            Some(Source::Embergen),
            UpAxis::Y,
            VelocityUnit::WorldPerSecond,
        ),
        (
            "temperature",
            "vel",
            false,
            &[],
            None,
            None,
            UpAxis::Y,
            VelocityUnit::WorldPerSecond,
        ),
    ];
    for (temp, vel, stag, extra, creator, want, up, unit) in cases {
        let dir = tempfile::tempdir().unwrap();
        let pat = write_source(dir.path(), temp, vel, stag, extra, creator);
        let (input, files) = frames(&pat);
        let meta = vdb::file_metadata(&files[0].path).unwrap();
        let grids = vdb::list_grids(&files[0].path).unwrap();
        assert_eq!(recognise(&meta, &grids).0, want, "{temp} {vel} {creator:?}");
        let d = detect(&input, &files, &SourceRequest::default()).unwrap();
        assert_eq!(d.source, want);
        assert_eq!(d.up_axis, up, "{want:?}");
        assert_eq!(d.velocity_unit, unit, "{want:?}");
        // the source's own names come first, so the grids of its naming are read
        assert_eq!(d.names.temperature[0], temp, "{want:?}");
        assert_eq!(d.names.vel[0], vel, "{want:?}");
        // an explicit source wins over the recognised one, with its conventions
        let req = SourceRequest {
            source: Source::Blender,
            ..SourceRequest::default()
        };
        let d = detect(&input, &files, &req).unwrap();
        assert_eq!((d.source, d.up_axis), (Some(Source::Blender), UpAxis::Z));
    }
}

/// Truth: the plume was written by mantaflow in grid cells per time unit with 1.2 time units per
/// frame (../shared/README.md), i.e. 1.2 voxels per frame per stored unit; its heat reaches 1.75
/// where the built-in scenes' temperature reaches about 2.1 (the hand-set --temperature-scale 1.4).
#[test]
fn auto_measures_the_mantaflow_plume_and_warns_on_contradicting_flags() {
    let pat = plume_dir()
        .join("fire_####.vdb")
        .to_string_lossy()
        .into_owned();
    let (input, files) = frames(&pat);
    // one measurement (the expensive part: reading and fitting the frames), decided per request
    let meas = measure(&input, &files, &SourceRequest::default()).unwrap();
    let d = decide(&meas, &SourceRequest::default()).unwrap();
    assert_eq!(d.source, Some(Source::Mantaflow));
    assert_eq!(d.velocity_unit, VelocityUnit::VoxelsPerTimeUnit);
    let m = d.measured_velocity.clone().unwrap();
    let rel = (m.voxels_per_frame_per_unit / 1.2 - 1.0).abs();
    // measured 0.928 (−23 %): the estimator reads slow on this plume (docs/caches.md "Sources")
    assert!(
        rel < 0.25,
        "measured {} vs 1.2",
        m.voxels_per_frame_per_unit
    );
    assert!(m.fit < 0.5, "fit {}", m.fit);
    assert!((d.time_units_per_frame as f64 - m.voxels_per_frame_per_unit).abs() < 0.01);
    assert!(
        (0.9..=1.6).contains(&d.temperature_scale),
        "{}",
        d.temperature_scale
    );
    assert!(d.warnings.is_empty(), "{:?}", d.warnings);
    // flags override; world units per second on this file is 4× off the measurement → warning
    let req = SourceRequest {
        given: Given {
            velocity_unit: Some(VelocityUnit::WorldPerSecond),
            ..Given::default()
        },
        ..SourceRequest::default()
    };
    let d = decide(&meas, &req).unwrap();
    assert_eq!(
        (d.velocity_unit, d.time_units_per_frame),
        (VelocityUnit::WorldPerSecond, 1.0)
    );
    assert_eq!(d.warnings.len(), 1, "{:?}", d.warnings);
    assert!(
        d.warnings[0].contains("--velocity-unit"),
        "{}",
        d.warnings[0]
    );
    // strict turns the contradiction into an error naming the input
    let req = SourceRequest {
        strict: true,
        given: Given {
            velocity_unit: Some(VelocityUnit::WorldPerSecond),
            ..Given::default()
        },
        ..SourceRequest::default()
    };
    let e = decide(&meas, &req).unwrap_err().to_string();
    assert!(e.contains("fire_####.vdb") && e.contains("strict"), "{e}");
}
