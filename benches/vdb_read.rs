//! Read density + temperature + vel of a 65×130×130 frame (smooth blob filling ~40 % of the box,
//! written once with `write_fire_frame`; or the file `FF_BENCH_VDB` names, which needs grids
//! `density`, `temperature` and vec3 `vel`), seven ways, samples interleaved in one run (the order
//! rotates every round) so that the load of a shared machine hits all of them alike:
//! - `bare_cpp`: a bare C++ loop (open, readGrid ×3, copyToDense into std::vector, sum);
//! - `trusted`: `vdb::read_frame` with isolation off (`--trust-input`: OpenVDB reads in this
//!   process);
//! - `default`: `vdb::read_frame` as the pipeline calls it: the isolated reader process (already
//!   running, as for every frame of a sequence after the first) parses the file and fills the
//!   shared buffer, this process copies the arrays out;
//! - `*_cold`: the same three with the file dropped from the page cache before every sample
//!   (`posix_fadvise(DONTNEED)`), so it is read from the disk;
//! - `default_first`: `default` with the reader stopped before every sample, so each sample forks
//!   and starts a new reader first (what a command reading one file pays).
//!
//! Prints the median and fastest wall time per read, the ratios of the medians to `bare_cpp` and
//! to `trusted` (cold rows: to the cold ones), the CPU time per read (this process + the reader process, from /proc), and the
//! load average before and after.
//!
//! Run: `cargo bench --bench vdb_read` (`FF_BENCH_SAMPLES=N`, default 31; `FF_BENCH_SEQ=DIR` for
//! whole sequences, see [`sequence`]; `FF_BENCH_READER=DIR` for the isolated reader's own CPU and
//! page faults per frame, see [`reader_cost`]).

use fireflakes::field::{FireFrame, IndexBox, Transform};
use fireflakes::vdb;
use std::path::Path;
use std::time::Instant;

fn write_fixture(path: &Path) {
    let bbox = IndexBox::from_dims([65, 130, 130]);
    let mut f = FireFrame::zeroed(1, bbox, Transform::uniform(1.0 / 128.0));
    let d = f.dims;
    // an ellipsoid inscribed in the box scaled so that it fills 40 % of it: π/6 · s³ = 0.4
    let s = (0.4f32 / (std::f32::consts::PI / 6.0)).cbrt();
    let r = [
        d.nx as f32 / 2.0 * s,
        d.ny as f32 / 2.0 * s,
        d.nz as f32 / 2.0 * s,
    ];
    let c = [d.nx as f32 / 2.0, d.ny as f32 / 2.0, d.nz as f32 / 2.0];
    let mut inside = 0usize;
    for k in 0..d.nz {
        for j in 0..d.ny {
            for i in 0..d.nx {
                let x = (i as f32 + 0.5 - c[0]) / r[0];
                let y = (j as f32 + 0.5 - c[1]) / r[1];
                let z = (k as f32 + 0.5 - c[2]) / r[2];
                let q = x * x + y * y + z * z;
                if q < 1.0 {
                    inside += 1;
                    let n = d.idx(i, j, k);
                    let w = (1.0 - q) * (1.0 - q);
                    f.density[n] = w;
                    f.temperature[n] = 1.5 * w + 0.1 * (3.0 * y).sin();
                    f.vel[0][n] = -z * 2.0;
                    f.vel[1][n] = 1.0 + w;
                    f.vel[2][n] = x * 2.0;
                }
            }
        }
    }
    let frac = inside as f64 / d.len() as f64;
    assert!((frac - 0.4).abs() < 0.02, "fill {frac}");
    vdb::write_fire_frame(path, &f, &vdb::WriteOptions::default()).unwrap();
}

/// The same checksum as the bare C++ read's (one loop over the voxels, five values each): a
/// `chain()` of the five arrays summed through an iterator cost ≈ 7× that loop and was ≈ 15 % of
/// a `trusted` pass, which made the Rust reads look slower than the C++ one.
fn sum(f: &FireFrame) -> f64 {
    let [x, y, z] = &f.vel;
    let mut s = 0.0f64;
    for i in 0..f.density.len() {
        s +=
            f.density[i] as f64 + f.temperature[i] as f64 + x[i] as f64 + y[i] as f64 + z[i] as f64;
    }
    s
}

/// utime + stime of a process in seconds (/proc/PID/stat, clock ticks of 1/100 s).
fn cpu_seconds(pid: &str) -> f64 {
    let Ok(s) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0.0;
    };
    // fields after the ")" that ends the command name: state is field 3, utime 14, stime 15
    let rest = &s[s.rfind(')').map_or(0, |i| i + 1)..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let t = |i: usize| {
        f.get(i - 3)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (t(14) + t(15)) / 100.0
}

/// utime, stime (clock ticks of 1/100 s) and minor faults of a process (/proc/PID/stat).
fn proc_counts(pid: &str) -> [u64; 3] {
    let Ok(s) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return [0; 3];
    };
    let rest = &s[s.rfind(')').map_or(0, |i| i + 1)..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // field 10 is minflt, 14 utime, 15 stime (field 3, the state, is the first after the ")")
    let t = |i: usize| f.get(i - 3).and_then(|v| v.parse().ok()).unwrap_or(0);
    [t(14), t(15), t(10)]
}

/// Every `.vdb` of `dir`, in name order (at least one).
fn vdb_files(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "vdb"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no .vdb in {}", dir.display());
    files
}

/// `FF_BENCH_READER=DIR`: every `.vdb` of DIR in name order read as `run`'s reader thread reads
/// them (the isolated reader, into the arrays of the frame before, no flame/fuel), `FF_BENCH_SAMPLES`
/// passes after a warm-up pass; prints per pass the isolated reader process's user and system CPU
/// and minor page faults per frame, from its /proc stat (what the reader costs the machine, apart
/// from this process's copy out of the shared buffer).
fn reader_cost(dir: &Path, passes: usize) {
    let files = vdb_files(dir);
    let opts = vdb::ReadOptions {
        flame_fuel: false,
        ..Default::default()
    };
    let mut old: Option<FireFrame> = None;
    let mut pass = || {
        for p in &files {
            let f = vdb::with_isolation(true, || {
                vdb::read_frame_reusing(p, &opts, old.take()).unwrap()
            });
            std::hint::black_box(sum(&f));
            old = Some(f);
        }
    };
    pass(); // warm-up: page cache, the reader process
    let pid = vdb::isolated_reader_pid()
        .expect("the isolated reader runs")
        .to_string();
    let n = files.len() as f64;
    println!(
        "vdb_read reader: {} frames of {}; load average {}",
        files.len(),
        dir.display(),
        loadavg()
    );
    println!("pass  user ms/frame  sys ms/frame  minor faults/frame");
    let (mut us, mut sy) = (0.0, 0.0);
    for i in 0..passes {
        let a = proc_counts(&pid);
        pass();
        let b = proc_counts(&pid);
        let [u, s, f] = [0, 1, 2].map(|k| (b[k] - a[k]) as f64);
        us += u;
        sy += s;
        println!(
            "{i:>4} {:>14.2} {:>13.2} {:>19.0}",
            u * 10.0 / n,
            s * 10.0 / n,
            f / n
        );
    }
    let all = passes as f64 * n;
    println!(
        "all  {:>14.2} {:>13.2}   (user+sys {:.2} ms/frame; load average {})",
        us * 10.0 / all,
        sy * 10.0 / all,
        (us + sy) * 10.0 / all,
        loadavg()
    );
}

/// CPU seconds of this process and of the isolated reader (if running).
fn cpu_now() -> f64 {
    let reader = vdb::isolated_reader_pid().map_or(0.0, |p| cpu_seconds(&p.to_string()));
    cpu_seconds("self") + reader
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// `FF_BENCH_SEQ=DIR`: every `.vdb` of DIR in name order read once per pass, six ways (passes
/// interleaved and rotated); prints the median pass time and ms per frame (the bare read of a
/// sequence that `run` is compared with in BENCHMARKS.md). Every way but `trusted_all` reads what
/// `run` reads and what `bare_cpp` reads: density, temperature and vel (flame and fuel are not
/// read, `ReadOptions::flame_fuel` false):
/// - `bare_cpp`, `trusted`, `default` as in the module docs;
/// - `default_reused`: `default` into the arrays of the frame read before (as `run`'s reader
///   thread does: no allocation or zeroing per frame);
/// - `trusted_all`: `trusted` with flame and fuel too (the default [`vdb::ReadOptions`]);
/// - `trusted_reused`: `trusted` into the arrays of the frame read before (`run --trust-input`'s
///   reader thread; the like-for-like peer of `default_reused`).
///
/// `FF_BENCH_WAYS=a,b,…` runs only those ways (names as above; an unknown or repeated name, or
/// none, exits 2 naming it before any read): glibc's allocator state after a process's first
/// frames sets the speed a process reads a whole sequence at (BENCHMARKS.md "Issue 14 wave 22"),
/// and ways that share a process share that state, so `scripts/run-vs-read.sh` reads each way in
/// processes of its own.
fn sequence(dir: &Path, passes: usize) {
    let files = vdb_files(dir);
    let all = vdb::ReadOptions::default();
    let opts = vdb::ReadOptions {
        flame_fuel: false,
        ..Default::default()
    };
    let names = [
        "bare_cpp",
        "trusted",
        "default",
        "default_reused",
        "trusted_all",
        "trusted_reused",
    ];
    let chosen = match std::env::var("FF_BENCH_WAYS") {
        Ok(list) => match choose_ways(&list, &names) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("FF_BENCH_WAYS={list}: {e}");
                std::process::exit(2);
            }
        },
        Err(_) => (0..names.len()).collect(),
    };
    let ways = names.len();
    let pass = |k: usize| -> f64 {
        let t = Instant::now();
        let mut old: Option<FireFrame> = None;
        for p in &files {
            let s = if k == 0 {
                vdb::bench_bare_read(p).unwrap()
            } else {
                // the reader ways: (isolated reader, options, into the frame read before)
                let (isolated, o, reuse) = match k {
                    1 => (false, &opts, false),
                    2 => (true, &opts, false),
                    3 => (true, &opts, true),
                    4 => (false, &all, false),
                    _ => (false, &opts, true),
                };
                let f = vdb::with_isolation(isolated, || match reuse {
                    true => vdb::read_frame_reusing(p, o, old.take()),
                    false => vdb::read_frame(p, o),
                })
                .unwrap();
                let s = sum(&f);
                if reuse {
                    old = Some(f);
                }
                s
            };
            std::hint::black_box(s);
        }
        t.elapsed().as_secs_f64() * 1e3
    };
    for &k in &chosen {
        pass(k); // warm-up: page cache, the reader process
    }
    let load0 = loadavg();
    let mut wall = vec![Vec::new(); ways];
    for i in 0..passes {
        for j in 0..chosen.len() {
            let k = chosen[(i + j) % chosen.len()];
            wall[k].push(pass(k));
        }
    }
    let load1 = loadavg();
    println!(
        "vdb_read sequence: {} frames of {}, {passes} interleaved passes each; load average {load0} -> {load1}",
        files.len(),
        dir.display()
    );
    println!(
        "{:<14} {:>14} {:>12} {:>10}",
        "read", "median pass ms", "ms/frame", "/ trusted"
    );
    // (a way not chosen has no passes: its entry is never read)
    let med: Vec<f64> = wall
        .iter_mut()
        .map(|v| if v.is_empty() { f64::NAN } else { median(v) })
        .collect();
    for &k in &chosen {
        // the ratio to `trusted` only when that way ran in this process
        let ratio = if chosen.contains(&1) {
            format!("{:>9.3}x", med[k] / med[1])
        } else {
            format!("{:>10}", "-")
        };
        println!(
            "{:<14} {:>14.1} {:>12.2} {ratio}",
            names[k],
            med[k],
            med[k] / files.len() as f64,
        );
    }
}

/// The ways `FF_BENCH_WAYS` names, in its order (indices into `names`).
fn choose_ways(list: &str, names: &[&str]) -> Result<Vec<usize>, String> {
    let mut out = Vec::new();
    for w in list.split(',') {
        let w = w.trim();
        let Some(k) = names.iter().position(|n| *n == w) else {
            return Err(format!(
                "no way named '{w}' (the ways: {})",
                names.join(", ")
            ));
        };
        if out.contains(&k) {
            return Err(format!("'{w}' named twice"));
        }
        out.push(k);
    }
    // (never empty: an empty list splits into one empty name, refused above)
    Ok(out)
}

fn main() {
    // `cargo bench` passes "--bench"; nothing to filter here
    let samples: usize = std::env::var("FF_BENCH_SAMPLES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(31);
    if let Some(d) = std::env::var_os("FF_BENCH_SEQ") {
        sequence(Path::new(&d), samples);
        return;
    }
    if let Some(d) = std::env::var_os("FF_BENCH_READER") {
        reader_cost(Path::new(&d), samples);
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = match std::env::var_os("FF_BENCH_VDB") {
        Some(p) => std::path::PathBuf::from(p),
        None => {
            let p = dir.path().join("blob.vdb");
            write_fixture(&p);
            p
        }
    };
    let p = path.as_path();
    let opts = vdb::ReadOptions::default();
    // (name, isolated (None = bare C++), cold page cache, fresh reader process)
    let cases: [(&str, Option<bool>, bool, bool); 7] = [
        ("bare_cpp", None, false, false),
        ("trusted", Some(false), false, false),
        ("default", Some(true), false, false),
        ("bare_cpp_cold", None, true, false),
        ("trusted_cold", Some(false), true, false),
        ("default_cold", Some(true), true, false),
        ("default_first", Some(true), false, true),
    ];
    let n = cases.len();
    let run = |k: usize| -> (f64, f64, f64) {
        let (_, iso, cold, first) = cases[k];
        if first {
            vdb::stop_isolated_reader();
        }
        if cold {
            vdb::drop_page_cache(p).unwrap();
        }
        let c0 = cpu_now();
        let t = Instant::now();
        let s = match iso {
            None => vdb::bench_bare_read(p).unwrap(),
            Some(on) => vdb::with_isolation(on, || sum(&vdb::read_frame(p, &opts).unwrap())),
        };
        let wall = t.elapsed().as_secs_f64() * 1e3;
        // the reader of `default_first` is still running here: its CPU counts
        let cpu = (cpu_now() - c0) * 1e3;
        (wall, cpu, s)
    };
    // warm-up: page cache, the reader process, allocator
    let sums: Vec<f64> = (0..n).map(|k| run(k).2).collect();
    for s in &sums {
        assert!(
            (s - sums[0]).abs() <= 1e-9 * sums[0].abs(),
            "sums differ: {sums:?}"
        );
    }
    let load0 = loadavg();
    let mut wall = vec![Vec::new(); n];
    let mut cpu = vec![0.0; n];
    for i in 0..samples {
        for j in 0..n {
            let k = (i + j) % n;
            let (w, c, _) = run(k);
            wall[k].push(w);
            cpu[k] += c;
        }
    }
    let load1 = loadavg();
    let med: Vec<f64> = wall.iter_mut().map(|v| median(v)).collect();
    let bytes = std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
    println!(
        "vdb_read: {} ({:.1} MB), {samples} interleaved samples each; load average {load0} -> {load1}",
        if std::env::var_os("FF_BENCH_VDB").is_some() { p.display().to_string() } else { "65x130x130 blob (density, temperature, vel)".into() },
        bytes as f64 / 1e6
    );
    println!(
        "{:<14} {:>10} {:>10} {:>8} {:>10} {:>12}",
        "read", "median ms", "min ms", "/ bare", "/ trusted", "CPU ms/read"
    );
    for k in 0..n {
        // cold rows against the cold bare / trusted rows
        let (b, t) = if cases[k].2 { (3, 4) } else { (0, 1) };
        println!(
            "{:<14} {:>10.2} {:>10.2} {:>7.3}x {:>9.3}x {:>12.1}",
            cases[k].0,
            med[k],
            wall[k][0],
            med[k] / med[b],
            med[k] / med[t],
            cpu[k] / samples as f64
        );
    }
}
