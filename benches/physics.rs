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

#[divan::bench]
fn birth(b: divan::Bencher) {
    let (prev, cur) = frames();
    let sp = SpawnParams::default();
    let e = PhysicsBirth::default();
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
    let ctx = AdvectContext {
        frame: 41,
        seed: 7,
        dt: 1.0 / 24.0,
        substeps: 4,
        fire: cur,
        collider: None,
        forces: None,
    };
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
    let ctx = AdvectContext {
        frame: 41,
        seed: 7,
        dt: 1.0 / 24.0,
        substeps: 4,
        fire: cur,
        collider: collider.as_ref(),
        forces: forces.as_ref(),
    };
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
