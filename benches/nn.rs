//! Neural kernels and training throughput.
//!
//! `cargo bench --bench nn` first prints a GFLOP/s table (single-thread forward per ISA path and
//! batch size, the rayon pool, and the single-core FMA peak), then runs the divan benchmarks
//! (samples/s). With a filter argument (`cargo bench --bench nn -- train`) the table is skipped.

use divan::counter::ItemsCount;
use divan::Bencher;
use fireflakes::nn::kernels::{self, forward, Exec, Isa, Scratch};
use fireflakes::nn::optim::{self, TrainConfig};
use fireflakes::nn::Mlp;
use fireflakes::rng::{Counter, Stream};

#[derive(Clone, Copy, Debug)]
#[allow(dead_code)]
struct Case {
    isa: Isa,
    n: usize,
}

fn cases() -> Vec<Case> {
    let mut v = Vec::new();
    for isa in Isa::available() {
        for n in [10_000, 100_000, 1_000_000] {
            v.push(Case { isa, n });
        }
    }
    v
}

fn inputs(dim: usize, n: usize) -> Vec<f32> {
    let mut c = Counter::new(0, 0, 0, Stream::Training);
    (0..dim * n).map(|_| c.normal()).collect()
}

fn bench_forward(b: Bencher, mlp: &Mlp, case: Case) {
    let x = inputs(mlp.in_dim(), case.n);
    let mut out = vec![0.0f32; mlp.out_dim() * case.n];
    let mut sc = Scratch::for_mlp(mlp);
    b.counter(ItemsCount::new(case.n)).bench_local(|| {
        forward(
            mlp,
            &x,
            case.n,
            &mut out,
            &mut Exec::caller(&mut sc).with_isa(case.isa),
        )
    });
}

#[divan::bench(args = cases(), sample_count = 10, sample_size = 1)]
fn generator_forward(b: Bencher, case: Case) {
    bench_forward(b, &Mlp::generator(1), case)
}

#[divan::bench(args = cases(), sample_count = 10, sample_size = 1)]
fn modifier_forward(b: Bencher, case: Case) {
    bench_forward(b, &Mlp::modifier(1), case)
}

#[divan::bench(args = [100_000, 1_000_000], sample_count = 10, sample_size = 1)]
fn modifier_forward_par(b: Bencher, n: usize) {
    let m = Mlp::modifier(1);
    let x = inputs(24, n);
    let mut out = vec![0.0f32; 3 * n];
    b.counter(ItemsCount::new(n))
        .bench_local(|| forward(&m, &x, n, &mut out, &mut Exec::pool()));
}

/// One epoch over 200k samples in batches of 50,000 (4 AdamW steps + evaluation).
#[divan::bench(sample_count = 5, sample_size = 1)]
fn generator_train_epoch(b: Bencher) {
    let n = 200_000;
    let x = inputs(5, n);
    let labels: Vec<u8> = (0..n).map(|s| (x[3 * n + s] > 0.0) as u8).collect();
    let cfg = TrainConfig {
        epochs: 1,
        ..TrainConfig::generator()
    };
    b.counter(ItemsCount::new(n))
        .bench_local(|| optim::train_generator(&x, &labels, n, &cfg, None, |_| {}).unwrap());
}

#[divan::bench(sample_count = 5, sample_size = 1)]
fn modifier_train_epoch(b: Bencher) {
    let n = 200_000;
    let x = inputs(24, n);
    let y: Vec<f32> = x[..3 * n].iter().map(|v| v * 0.1).collect();
    let cfg = TrainConfig {
        epochs: 1,
        ..TrainConfig::modifier()
    };
    b.counter(ItemsCount::new(n))
        .bench_local(|| optim::train_modifier(&x, &y, n, &cfg, None, |_| {}).unwrap());
}

/// GFLOP/s and ns per sample of `m` on one full tile already in the scratch (calls of
/// [`Scratch::run`], best of batches over ≥ `secs`).
fn tile_gflops(isa: Isa, m: &Mlp, secs: f64) -> (f64, f64) {
    let mut sc = Scratch::new(m.max_width(), kernels::DEFAULT_TILE);
    let t = sc.tile();
    let x = inputs(m.in_dim(), t);
    for f in 0..m.in_dim() {
        sc.input()[f * t..(f + 1) * t].copy_from_slice(&x[f * t..(f + 1) * t]);
    }
    let calls = 200;
    sc.run(isa, m, None, t);
    let start = std::time::Instant::now();
    let mut best = f64::INFINITY;
    while start.elapsed().as_secs_f64() < secs {
        let s = std::time::Instant::now();
        for _ in 0..calls {
            sc.run(isa, m, None, t);
        }
        best = best.min(s.elapsed().as_secs_f64());
        std::hint::black_box(sc.output());
    }
    let samples = (calls * t) as f64;
    (
        2.0 * m.macs() as f64 * samples / best / 1e9,
        best * 1e9 / samples,
    )
}

fn gflops_table() {
    println!("FMA peak (single core, GFLOP/s):");
    let mut peak = 0.0f64;
    for isa in Isa::available() {
        let p = kernels::fma_peak_gflops_isa(isa);
        if isa == Isa::detect() {
            peak = p;
        }
        println!("  {:<9} {:8.1}", isa.name(), p);
    }
    // the machine is shared with other jobs: the best of several measurements is the peak
    peak = (0..5)
        .map(|_| kernels::fma_peak_gflops())
        .fold(peak, f64::max);
    println!(
        "  peak used for %peak ({}, best of 6 measurements): {peak:.1}",
        Isa::detect().name()
    );
    println!("forward, single thread (GFLOP/s = 2·Σ(in·out)·N / t, best of runs ≥ 0.3 s):");
    println!("  net        isa          N   GFLOP/s  %peak  Msamples/s");
    for (name, m) in [
        ("generator", Mlp::generator(1)),
        ("modifier", Mlp::modifier(1)),
    ] {
        for isa in Isa::available() {
            for n in [10_000, 100_000, 1_000_000] {
                let g = kernels::measure_forward_gflops(isa, &m, n, 0.3);
                println!(
                    "  {name:<10} {:<9} {n:>8} {g:9.2} {:5.0}% {:10.1}",
                    isa.name(),
                    100.0 * g / peak,
                    g * 1e9 / (2.0 * m.macs() as f64) / 1e6
                );
            }
        }
    }
    // the flakes' path: the gather writes a tile of inputs into the scratch and the layers run on
    // it (L1/L2-resident), unlike `forward` above, which streams every input row from memory
    println!(
        "tile-resident (input in the scratch, one call = one tile of {} samples, single thread, best of runs ≥ 0.3 s):",
        kernels::DEFAULT_TILE
    );
    println!("  net          layer      isa        GFLOP/s  %peak  ns/sample");
    let isa = Isa::detect();
    for (name, dims) in [
        ("L2 modifier", &[32usize, 30, 24, 12, 3][..]),
        ("e1 modifier", &fireflakes::nn::mlp::MODIFIER_DIMS[..]),
        ("generator", &fireflakes::nn::mlp::GENERATOR_DIMS[..]),
    ] {
        let whole = Mlp::he_init(dims, 1);
        let mut rows = vec![("all".to_string(), whole)];
        if dims.len() > 2 {
            for w in dims.windows(2) {
                rows.push((format!("{}->{}", w[0], w[1]), Mlp::he_init(w, 1)));
            }
        }
        for (layer, m) in rows {
            let (g, ns) = tile_gflops(isa, &m, 0.3);
            println!(
                "  {name:<12} {layer:<10} {:<9} {g:8.2} {:5.0}% {ns:10.2}",
                isa.name(),
                100.0 * g / peak
            );
        }
    }
    println!(
        "forward on the pool ({} threads):",
        rayon::current_num_threads()
    );
    for (name, m) in [
        ("generator", Mlp::generator(1)),
        ("modifier", Mlp::modifier(1)),
    ] {
        let n = 1_000_000;
        let x = inputs(m.in_dim(), n);
        let mut out = vec![0.0f32; m.out_dim() * n];
        forward(&m, &x, n, &mut out, &mut Exec::pool());
        let mut best = f64::INFINITY;
        for _ in 0..10 {
            let t = std::time::Instant::now();
            forward(&m, &x, n, &mut out, &mut Exec::pool());
            best = best.min(t.elapsed().as_secs_f64());
        }
        let g = 2.0 * m.macs() as f64 * n as f64 / best / 1e9;
        println!(
            "  {name:<10} N={n}: {g:.2} GFLOP/s, {:.1} Msamples/s",
            n as f64 / best / 1e6
        );
    }
}

fn main() {
    // `cargo bench --bench nn -- FILTER` runs only the matching divan benches;
    // FIREFLAKES_NN_TABLE_ONLY=1 prints only the table (for interleaved before/after runs)
    if !std::env::args().skip(1).any(|a| !a.starts_with('-')) {
        gflops_table();
        if std::env::var_os("FIREFLAKES_NN_TABLE_ONLY").is_some() {
            return;
        }
    }
    divan::main();
}
