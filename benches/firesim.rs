//! Seconds per frame of the built-in fire solver (`cargo bench --bench firesim`).
//!
//! Each sample advances an already burning `hellfire` scene by one 24 fps frame (all CFL substeps,
//! combustion, forces, MGPCG projection), so it measures steady-state cost, not a quiescent start.

use fireflakes::firesim::{domain, preset, Solver};

fn main() {
    divan::main();
}

fn warmed(res: [usize; 3], warm_frames: usize) -> (Solver, fireflakes::firesim::SceneSpec) {
    let spec = preset("hellfire").unwrap();
    let (h, origin) = domain(res);
    let mut s = Solver::new(res, h, origin, spec.solver.clone(), 0);
    for f in 0..warm_frames {
        advance(&mut s, &spec, res, f);
    }
    (s, spec)
}

fn advance(s: &mut Solver, spec: &fireflakes::firesim::SceneSpec, res: [usize; 3], frame: usize) {
    let frame_dt = 1.0 / 24.0;
    let mut remaining = frame_dt;
    let mut t = frame as f32 * frame_dt;
    while remaining > 1e-7 {
        let es = spec
            .emitters_at(res, 0, t)
            .iter()
            .map(|e| e.max_speed())
            .fold(0.0f32, f32::max);
        let dt = s.substep_dt(remaining, frame_dt, es);
        let em = spec.emitters_at(res, 0, t + dt);
        s.step(dt, &em);
        remaining -= dt;
        t += dt;
    }
}

fn bench_res(bencher: divan::Bencher, res: [usize; 3]) {
    let (mut s, spec) = warmed(res, 8);
    let mut frame = 8;
    bencher.bench_local(|| {
        advance(&mut s, &spec, res, frame);
        frame += 1;
    });
}

/// The paper's resolution.
#[divan::bench(sample_count = 5, sample_size = 1)]
fn frame_65x130x130(bencher: divan::Bencher) {
    bench_res(bencher, [65, 130, 130]);
}

/// Half resolution, for the growth rate.
#[divan::bench(sample_count = 5, sample_size = 1)]
fn frame_33x65x65(bencher: divan::Bencher) {
    bench_res(bencher, [33, 65, 65]);
}
