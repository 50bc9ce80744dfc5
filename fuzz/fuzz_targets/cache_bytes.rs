//! Every pure-Rust cache reader (.bgeo/.geo gzipped or not, PLY in its three encodings, .usda) on
//! arbitrary bytes: the first byte picks the format. A reader may refuse the bytes; it must not
//! panic, loop or allocate past libFuzzer's limits, and what a text reader accepts must be finite.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Some((&k, rest)) = data.split_first() else { return };
    let name = ["f.bgeo", "f.bgeo.gz", "f.geo", "f.geo.gz", "f.ply", "f.usda"][k as usize % 6];
    let text = matches!(name, "f.geo" | "f.geo.gz" | "f.usda");
    if let Ok(f) = fireflakes_caches::read_bytes(rest, Path::new(name)) {
        assert!(f.check());
        // text caches cannot hold NaN/inf (binary ones carry them as written)
        if text {
            assert!(f.px.iter().chain(&f.vx).chain(&f.temperature).all(|v| v.is_finite()));
        }
    }
});
