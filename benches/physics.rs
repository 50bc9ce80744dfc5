//! Physics method stages on the paper-size analytic plume (65×130×130).
//!
//! `cargo bench --bench physics`

use fireflakes::advect::{AdvectContext, Advector, MotionParams, PackedField, PhysicsAdvector};
use fireflakes::emit::{Births, EmitContext, Emitter, PhysicsBirth, SpawnParams};
use fireflakes::field::FireFrame;
use fireflakes::flakes::{Flake, Flakes};
use fireflakes::plume::{plume_frame, PlumeParams};
use fireflakes::rng::{Counter, Stream};
use std::sync::OnceLock;

fn main() {
    divan::main();
}

fn frames() -> &'static (FireFrame, FireFrame) {
    static F: OnceLock<(FireFrame, FireFrame)> = OnceLock::new();
    F.get_or_init(|| {
        let p = PlumeParams::paper();
        (plume_frame(&p, 40), plume_frame(&p, 41))
    })
}

/// `n` flakes at random positions inside the plume column.
fn flakes(f: &FireFrame, n: usize) -> Flakes {
    let mut fl = Flakes::with_capacity(n);
    let d = f.dims.as_array();
    let mut c = Counter::new(1, 0, 0, Stream::Training);
    for i in 0..n {
        let q = [
            d[0] as f32 * (0.3 + 0.4 * c.uniform()),
            d[1] as f32 * 0.9 * c.uniform(),
            d[2] as f32 * (0.3 + 0.4 * c.uniform()),
        ];
        fl.push(Flake {
            p: f.local_to_world(q),
            v: f.sample_vel(q),
            temperature: 1.0,
            age: 0.0,
            life: 1e9,
            pscale: 0.01,
            id: i as u32,
        });
    }
    fl
}

/// The advection context every bench here uses: frame 41 of the plume, seed 7, 24 fps, the
/// paper's 4 substeps.
fn ctx<'a>(
    fire: &'a FireFrame,
    collider: Option<&'a fireflakes::ember::collide::Collider>,
    forces: Option<&'a fireflakes::ember::Forces>,
) -> AdvectContext<'a> {
    AdvectContext {
        frame: 41,
        seed: 7,
        dt: 1.0 / 24.0,
        substeps: 4,
        fire,
        collider,
        forces,
    }
}

/// The neural advector with `models/per-frame-local.safetensors` (L2).
fn l2_advector() -> fireflakes::neural::NeuralAdvector {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/per-frame-local.safetensors"
    );
    let model = fireflakes::nn::Model::load(std::path::Path::new(path)).expect("the L2 model file");
    fireflakes::neural::NeuralAdvector::new(std::sync::Arc::new(model))
}

/// The birth of frame 41 of the plume (seed 7, 24 fps, default spawn) by `e`.
fn bench_birth(b: divan::Bencher, e: &dyn Emitter) {
    let (prev, cur) = frames();
    let sp = SpawnParams::default();
    let ctx = EmitContext {
        frame: 41,
        seed: 7,
        dt: 1.0 / 24.0,
        cur,
        prev: Some(prev),
        spawn: &sp,
        amount: 1.0,
        mask: None,
    };
    let mut out = Births::new();
    b.bench_local(|| {
        e.emit(&ctx, &mut out);
        out.len()
    });
}

#[divan::bench]
fn birth(b: divan::Bencher) {
    bench_birth(b, &PhysicsBirth::default());
}

/// The neural birth of the same frame (the embedded generator over every voxel with density > 0,
/// then the classification and spawning of the kept ones).
#[divan::bench]
fn neural_birth(b: divan::Bencher) {
    let e = fireflakes::neural::NeuralBirth::new(std::sync::Arc::new(
        fireflakes::nn::Model::embedded_default(),
    ));
    bench_birth(b, &e);
}

#[divan::bench]
fn pack_field(b: divan::Bencher) {
    let (_, cur) = frames();
    let mut pf = PackedField::new(cur);
    b.bench_local(|| pf.rebuild(cur));
}

#[divan::bench(args = [10_000, 50_000, 100_000])]
fn advect(b: divan::Bencher, n: usize) {
    advect_with(b, n, false)
}

/// The same flakes in birth-like order (sorted by voxel, as the emitter appends them).
#[divan::bench(args = [50_000])]
fn advect_voxel_order(b: divan::Bencher, n: usize) {
    advect_with(b, n, true)
}

fn advect_with(b: divan::Bencher, n: usize, sorted: bool) {
    let (_, cur) = frames();
    let adv = PhysicsAdvector::new(MotionParams::default());
    let ctx = ctx(cur, None, None);
    let mut base = flakes(cur, n);
    if sorted {
        let key = |i: usize| {
            let v = cur.voxel_of(cur.world_to_local([base.px[i], base.py[i], base.pz[i]]));
            cur.dims.idx(v[0], v[1], v[2])
        };
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| key(i));
        let mut s = Flakes::with_capacity(n);
        for i in order {
            s.push(base.get(i));
        }
        base = s;
    }
    b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
        adv.advect(&ctx, &mut fl);
        fl
    });
}

/// The cost of each ember term (docs/physics.md, "Embers beyond the paper") on top of the paper's
/// advection of 50 000 flakes: compare each row with `none`.
#[divan::bench(args = ["none", "wind", "turbulence", "collision", "ash_gravity", "tumble", "life_cycle"])]
fn ember_term(b: divan::Bencher, term: &str) {
    use fireflakes::ember::collide::{Collider, CollisionParams};
    use fireflakes::ember::grid::{Outside, WorldGrid};
    use fireflakes::ember::{end_frame, EmberParams, Forces, FramePass};
    let (_, cur) = frames();
    let m = MotionParams::default();
    let adv = PhysicsAdvector::new(m);
    let mut e = EmberParams::default();
    match term {
        "wind" => e.wind = [0.5, 0.0, 0.0],
        "turbulence" => e.turbulence = 0.3,
        "tumble" => e.tumble = true,
        "life_cycle" => {
            e.extinguish_temperature = 0.2;
            e.burn_rate = 0.15;
        }
        _ => {}
    }
    let ash = term == "ash_gravity";
    let forces = Forces::for_frame(&e, &m, 7, 1.7, ash);
    // a sphere in the middle of the plume column on a 64³ grid
    let (lo, hi) = cur.world_bounds();
    let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let r = 0.15 * (hi[0] - lo[0]);
    let h = (hi[1] - lo[1]) as f64 / 64.0;
    let origin = [0, 1, 2].map(|a| lo[a] as f64 + 0.5 * h);
    let sphere = WorldGrid::from_fn("sphere", [64; 3], h, origin, Outside::Distance, |p| {
        ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt() - r
    })
    .unwrap();
    let collider = (term == "collision")
        .then(|| Collider::new(&sphere, None, 1.0 / 24.0, CollisionParams::default()));
    let ctx = ctx(cur, collider.as_ref(), forces.as_ref());
    let mut base = flakes(cur, 50_000);
    if ash || collider.is_some() || term == "life_cycle" {
        base.track_state();
    }
    if ash {
        base.state
            .as_mut()
            .unwrap()
            .fill(fireflakes::flakes::state::ASH);
    }
    if e.tumble {
        fireflakes::ember::orient_births(7, &mut base, 0);
    }
    b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
        adv.advect(&ctx, &mut fl);
        end_frame(
            &FramePass {
                fire: cur,
                motion: &m,
                ember: &e,
                forces: forces.as_ref(),
                dt: 1.0 / 24.0,
            },
            &mut fl,
        );
        fl
    });
}

/// Ash under the neural method (docs/physics.md, "Embers beyond the paper"): one frame of 50 000
/// flakes, a fraction of them ash, under `models/per-frame-local.safetensors` (L2) with the ember
/// preset's forces; the network evaluates every flake, and the ash then moves by the physics
/// integrator (its packed field built on the frame: `pack_field` above alone). Compare each row
/// with `0`: the difference over the ash count is the cost per ash flake.
#[divan::bench(args = [0.0, 0.5, 1.0])]
fn neural_ash(b: divan::Bencher, ash: f64) {
    use fireflakes::ember::{EmberParams, Forces};
    let (_, cur) = frames();
    let mut adv = l2_advector();
    adv.ash_motion = fireflakes::neural::AshMotion::Physics;
    let m = MotionParams::default();
    let forces = Forces::for_frame(&EmberParams::ember(), &m, 7, 1.7, true);
    let ctx = ctx(cur, None, forces.as_ref());
    let n = 50_000;
    let mut base = flakes(cur, n);
    base.track_state();
    let k = (ash * n as f64) as usize;
    // every other flake first, so both halves of the chunks get ash
    let s = base.state.as_mut().unwrap();
    for i in (0..n).step_by(2).chain((1..n).step_by(2)).take(k) {
        s[i] = fireflakes::flakes::state::ASH;
    }
    b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
        adv.advect(&ctx, &mut fl);
        fl
    });
}

/// The neural method's advection alone (`models/per-frame-local.safetensors`, L2, the run's
/// default kernel path) of `n` flakes in the plume column, put in the slab order every frame of a
/// run leaves its flakes in: the per-flake cost next to `advect` (physics) above; at 100k and 1M
/// the padded field is built every call (its per-frame cost is in these rows).
#[divan::bench(args = [100_000, 1_000_000], sample_count = 20)]
fn neural_advect(b: divan::Bencher, n: usize) {
    let (_, cur) = frames();
    let adv = l2_advector();
    let ctx = ctx(cur, None, None);
    let mut base = flakes(cur, n);
    fireflakes::pipeline::sort_by_slab(cur, &mut base);
    b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
        adv.advect(&ctx, &mut fl);
        fl
    });
}

/// The end of a frame's compute at 600k flakes: the slab sort (`slab_order`: the survivors of
/// flakes left in slab order by the previous frame, every tenth dead, the last 16k newborn in
/// random slabs; `slab_order_fragmented`: the same with 12 % of the survivors moved to a
/// neighbouring slab, runs of a few flakes as in a run of fireball), the compaction gather (90 % survivors in an order like the slab sort's: mostly
/// sequential), the writer's snapshot copy, and the gather that makes the snapshot in the same
/// pass (`gather_copy`: what a run does, against `gather` + `snapshot`), each column in parallel
/// chunks, and the frame's means (`means`, serial: `pipeline::frame_means`); run with `RAYON_NUM_THREADS=1` for the one-thread figure.
#[divan::bench(
    args = ["slab_order", "slab_order_fragmented", "gather", "snapshot", "gather_copy", "means"],
    sample_count = 30
)]
fn frame_end(b: divan::Bencher, what: &str) {
    let (_, cur) = frames();
    let n = 600_000;
    let base = flakes(cur, n);
    let order: Vec<u32> = (0..n as u32).filter(|i| i % 10 != 3).collect();
    match what {
        "slab_order" | "slab_order_fragmented" => {
            let fragmented = what == "slab_order_fragmented";
            let mut sorted = base.clone();
            fireflakes::pipeline::sort_by_slab(cur, &mut sorted);
            let nz = cur.dims.as_array()[2];
            let (oz, h) = (cur.transform.origin[2], cur.transform.voxel_size[2]);
            let layer = |z: f32| (((z as f64 - oz) / h + 0.5).max(0.0) as usize).min(nz - 1) as u32;
            let mut c = Counter::new(3, 0, 0, Stream::Training);
            let slabs: Vec<u32> = (0..n)
                .map(|i| {
                    if i >= n - 16_000 {
                        (c.uniform() * nz as f32) as u32 % nz as u32
                    } else if i % 10 == 3 {
                        fireflakes::pipeline::DEAD_SLAB
                    } else if fragmented && c.uniform() < 0.12 {
                        // a flake that crossed into a neighbouring layer this frame
                        let l = layer(sorted.pz[i]);
                        if c.uniform() < 0.5 {
                            l.saturating_sub(1)
                        } else {
                            (l + 1).min(nz as u32 - 1)
                        }
                    } else {
                        layer(sorted.pz[i])
                    }
                })
                .collect();
            let mut out = Vec::new();
            // the run's path: the per-chunk buffers kept between calls (a frame's step keeps them)
            let mut sc = fireflakes::pipeline::SlabScratch::default();
            b.bench_local(|| fireflakes::pipeline::slab_order_with(&slabs, nz, &mut out, &mut sc));
        }
        "gather" => {
            let mut sc = fireflakes::flakes::GatherScratch::default();
            b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
                fl.gather_order_with(&order, &mut sc);
                fl
            });
        }
        "means" => {
            b.bench_local(|| fireflakes::pipeline::frame_means(&base));
        }
        "gather_copy" => {
            let mut sc = fireflakes::flakes::GatherScratch::default();
            let mut snap = base.clone();
            b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
                fl.gather_order_copy(&order, &mut sc, &mut snap);
                fl
            });
        }
        _ => {
            let mut snap = base.clone();
            b.bench_local(|| snap.copy_from(&base));
        }
    }
}

/// The cheapest motion of ash one could put in the physics integrator's place (not what the tool
/// does: a measurement of what a closed form would save): one exact relaxation per frame of
/// `dv/dτ = k (u − v) − g up` with `u` the fire velocity at the flake's voxel and the drag rate
/// `k = c_flow + c_drag |u − v|` frozen at the start, and the trapezoid position step; 50 000
/// flakes, 2 threads' chunks as the advectors use.
#[divan::bench]
fn ash_closed_form(b: divan::Bencher) {
    use fireflakes::ember::fire_velocity;
    use rayon::prelude::*;
    let (_, cur) = frames();
    let m = MotionParams::default();
    let g = 9.81f32;
    let dt = 1.0f32 / 24.0;
    let base = flakes(cur, 50_000);
    b.with_inputs(|| base.clone()).bench_local_values(|mut fl| {
        let (px, py, pz) = (&mut fl.px, &mut fl.py, &mut fl.pz);
        let (vx, vy, vz) = (&mut fl.vx, &mut fl.vy, &mut fl.vz);
        (
            px.par_chunks_mut(1024),
            py.par_chunks_mut(1024),
            pz.par_chunks_mut(1024),
            vx.par_chunks_mut(1024),
            vy.par_chunks_mut(1024),
            vz.par_chunks_mut(1024),
        )
            .into_par_iter()
            .for_each(|(px, py, pz, vx, vy, vz)| {
                for i in 0..px.len() {
                    let p = [px[i], py[i], pz[i]];
                    let v = [vx[i], vy[i], vz[i]];
                    let u = fire_velocity(cur, p);
                    let r = [u[0] - v[0], u[1] - v[1], u[2] - v[2]];
                    let k = m.c_flow + m.c_drag * (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
                    let e = (-k * dt).exp();
                    let phi = (1.0 - e) / k;
                    let a = [0.0, -g, 0.0];
                    let w = [0, 1, 2].map(|c| u[c] - r[c] * e + a[c] * phi);
                    px[i] += 0.5 * dt * (v[0] + w[0]);
                    py[i] += 0.5 * dt * (v[1] + w[1]);
                    pz[i] += 0.5 * dt * (v[2] + w[2]);
                    [vx[i], vy[i], vz[i]] = w;
                }
            });
        fl
    });
}
