//! Cache writer throughput: 100k and 1M flakes in every format (file bytes / median time = MB/s).
//!
//! `cargo bench --bench cache`. Files go to a temporary directory (the atomic write includes the
//! fsync of `src/atomic.rs`); `*_encode` variants encode into memory to show the encoder alone.

use divan::counter::BytesCount;
use divan::Bencher;
use fireflakes::cache::{self, houdini, ply, CacheMeta};
use fireflakes::flakes::{Flake, Flakes};

fn main() {
    divan::main();
}

fn flakes(n: usize) -> Flakes {
    let mut f = Flakes::with_capacity(n);
    for i in 0..n {
        let x = i as f32 * 1e-3;
        f.push(Flake {
            p: [x.sin() * 3.0, x * 0.5, x.cos() * 3.0],
            v: [0.3 * x.cos(), 1.5 + 0.1 * x.sin(), -0.2],
            temperature: 0.5 + 0.5 * (x * 7.0).sin(),
            age: (i % 97) as f32 / 24.0,
            life: 2.0 + (i % 13) as f32 * 0.1,
            pscale: 0.005 + (i % 7) as f32 * 1e-3,
            id: i as u32,
        });
    }
    f
}

const SIZES: [usize; 2] = [100_000, 1_000_000];
const EXTS: [&str; 8] = [
    "bgeo",
    "bgeo.gz",
    "geo",
    "geo.gz",
    "ply",
    "ascii.ply",
    "usda",
    "vdb",
];

#[divan::bench(args = SIZES, consts = [0, 1, 2, 3, 4, 5, 6, 7], sample_count = 10, sample_size = 1)]
fn write<const FMT: usize>(b: Bencher, n: usize) {
    let f = flakes(n);
    let dir = tempfile::tempdir().unwrap();
    let ext = EXTS[FMT];
    let path = dir.path().join(format!("flakes.{ext}"));
    let meta = CacheMeta {
        ply_ascii: ext == "ascii.ply",
        ..CacheMeta::default()
    };
    cache::write(&path, &f, &meta).unwrap();
    let bytes = std::fs::metadata(&path).unwrap().len();
    b.counter(BytesCount::new(bytes))
        .bench(|| cache::write(&path, &f, &meta).unwrap());
}

#[divan::bench(args = SIZES, sample_count = 10, sample_size = 1)]
fn bgeo_encode(b: Bencher, n: usize) {
    let f = flakes(n);
    let mut buf = Vec::new();
    houdini::encode(
        &mut buf,
        &f,
        &CacheMeta::default(),
        houdini::Encoding::Binary,
    )
    .unwrap();
    let len = buf.len();
    b.counter(BytesCount::new(len)).bench_local(|| {
        buf.clear();
        houdini::encode(
            &mut buf,
            &f,
            &CacheMeta::default(),
            houdini::Encoding::Binary,
        )
        .unwrap();
    });
}

#[divan::bench(args = SIZES, sample_count = 10, sample_size = 1)]
fn ply_encode_direct(b: Bencher, n: usize) {
    let f = flakes(n);
    let mut buf = Vec::new();
    ply::encode(&mut buf, &f, &CacheMeta::default()).unwrap();
    let len = buf.len();
    b.counter(BytesCount::new(len)).bench_local(|| {
        buf.clear();
        ply::encode(&mut buf, &f, &CacheMeta::default()).unwrap();
    });
}

#[divan::bench(args = SIZES, sample_count = 5, sample_size = 1)]
fn ply_encode_ply_rs(b: Bencher, n: usize) {
    let f = flakes(n);
    let mut buf = Vec::new();
    ply::encode_with_ply_rs(&mut buf, &f, &CacheMeta::default()).unwrap();
    let len = buf.len();
    b.counter(BytesCount::new(len)).bench_local(|| {
        buf.clear();
        ply::encode_with_ply_rs(&mut buf, &f, &CacheMeta::default()).unwrap();
    });
}

/// A run checkpoint (`checkpoint.ffck`, written after every frame of a farm chunk) encoded into
/// nothing: the column pieces and the checksum, no disk (≈ 44 B per flake).
#[divan::bench(args = SIZES, sample_count = 10, sample_size = 1)]
fn checkpoint_encode(b: Bencher, n: usize) {
    let c = fireflakes::checkpoint::Checkpoint {
        key: serde_json::json!({"bench": 1}),
        frame: 84,
        next_id: n as u32,
        flakes: flakes(n),
        inputs: Vec::new(),
    };
    let bytes = c.to_bytes().len() as u64;
    b.counter(BytesCount::new(bytes))
        .bench(|| c.write_to(std::io::sink()).unwrap());
}

/// The checkpoint checksums over a 1M-flake checkpoint's bytes: version 2's byte-serial FNV-1a 64
/// against version 3's four-lane checksum.
#[divan::bench(consts = [2, 3], sample_count = 10, sample_size = 1)]
fn checkpoint_checksum<const VERSION: u32>(b: Bencher) {
    let data: Vec<u8> = (0..44_000_000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    b.counter(BytesCount::new(data.len()))
        .bench(|| fireflakes::checkpoint::checksum(VERSION, &data));
}
