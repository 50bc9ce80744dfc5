//! Analytic and determinism tests of the ember terms through the pipeline (both methods).

use super::collide::CollisionParams;
use super::emission::Keys;
use super::grid::{Outside, WorldGrid};
use super::*;
use crate::advect::{MotionParams, PhysicsAdvector};
use crate::emit::{Births, EmitContext, Emitter, PhysicsBirth};
use crate::neural::{NeuralAdvector, NeuralBirth};
use crate::pipeline::{step_with, Params, State};
use fireflakes_base::field::{IndexBox, Transform};
use fireflakes_base::flakes::{Ember, Flake};
use fireflakes_firesim::plume::{plume_frame, PlumeParams};
use fireflakes_nn::Model;
use std::sync::Arc;

/// No births.
struct Nothing;
impl Emitter for Nothing {
    fn emit(&self, _: &EmitContext, out: &mut Births) {
        out.clear();
    }
}

/// A still, cold fire on a 20³ box of edge 0.2 (4 world units), centred at the origin.
fn still_air(frame: i64) -> FireFrame {
    let b = IndexBox::new([-10, -10, -10], [9, 9, 9]);
    FireFrame::zeroed(
        frame,
        b,
        Transform {
            voxel_size: [0.2; 3],
            origin: [0.1; 3],
        },
    )
}

fn ash_flake(p: [f32; 3], v: [f32; 3]) -> (Flake, Ember) {
    (
        Flake {
            p,
            v,
            temperature: 0.0,
            age: 0.0,
            life: f32::MAX,
            pscale: 0.01,
            id: 0,
        },
        Ember {
            state: state::ASH,
            ..Ember::default()
        },
    )
}

fn params(ember: EmberParams) -> Params {
    Params {
        min_speed: 0.0,
        domain_padding: 1e6,
        ember,
        ..Params::default()
    }
}

#[test]
fn ash_under_gravity_and_drag_reaches_the_derived_terminal_velocity() {
    // a = −g − c_flow v − c_drag |v| v (still air, cold flake: no buoyancy, no lift), so the
    // terminal speed solves c_drag v² + c_flow v = g:  v_t = (−c_flow + √(c_flow² + 4 c_drag g)) / (2 c_drag)
    let mut errors = Vec::new();
    for (c_flow, c_drag, fps) in [
        (2.0f32, 0.5f32, 24.0f32),
        (2.0, 0.5, 48.0),
        (0.0, 1.2, 24.0),
        (3.0, 0.0, 60.0),
    ] {
        let g = 9.81f32;
        let vt = if c_drag > 0.0 {
            (-c_flow + (c_flow * c_flow + 4.0 * c_drag * g).sqrt()) / (2.0 * c_drag)
        } else {
            g / c_flow
        };
        let motion = MotionParams {
            c_flow,
            c_drag,
            ..MotionParams::default()
        };
        let mut p = params(EmberParams {
            gravity: g,
            ..EmberParams::default()
        });
        p.fps = fps;
        p.motion = motion;
        let adv = PhysicsAdvector::new(motion);
        let mut st = State::new();
        st.flakes.track_state();
        let (f, e) = ash_flake([0.0, 0.0, 0.0], [0.0; 3]);
        st.flakes.push_ember(f, e);
        let mut last = 0.0;
        for frame in 1..=(4.0 * fps) as i64 {
            step_with(
                &p,
                &FrameInputs::default(),
                &mut st,
                still_air(frame),
                &Nothing,
                &adv,
            )
            .unwrap();
            last = st.flakes.vy[0];
            // the box is 4 units: keep the flake inside by moving it back up (velocity untouched)
            st.flakes.py[0] = 0.0;
        }
        // gravity applied after each substep's drag (operator splitting) reaches the terminal
        // velocity to first order in the substep: < 1 % at 24 fps × 4 substeps (measured 0.53 %)
        let err = -last / vt - 1.0;
        assert!(
            err.abs() < 1e-2,
            "c_flow {c_flow} c_drag {c_drag}: {last} vs −{vt}"
        );
        errors.push(err.abs());
        assert_eq!([st.flakes.vx[0], st.flakes.vz[0]], [0.0, 0.0]);
    }
    // first order: twice the frame rate, about half the error
    assert!(
        errors[1] < 0.6 * errors[0] && errors[1] > 0.4 * errors[0],
        "{errors:?}"
    );
    // linear drag alone: the splitting is exact
    assert!(errors[3] < 1e-5, "{errors:?}");
}

#[test]
fn a_flake_in_uniform_wind_settles_at_the_wind_speed() {
    // the physics drag towards the (still) fire plus the correction add up to the drag of the
    // air. (The neural method's drag is the network's; the correction assumes it is the physics
    // drag it was trained on, so the same settle is checked on the trained model in
    // tests/integration/ember.rs.)
    let wind = [1.5f32, 0.0, -0.5];
    let motion = MotionParams::default();
    let mut p = params(EmberParams {
        wind,
        ..EmberParams::default()
    });
    p.motion = motion;
    let adv = PhysicsAdvector::new(motion);
    let mut st = State::new();
    st.flakes.push(Flake {
        life: f32::MAX,
        ..Flake::default()
    });
    for frame in 1..=96 {
        step_with(
            &p,
            &FrameInputs::default(),
            &mut st,
            still_air(frame),
            &Nothing,
            &adv,
        )
        .unwrap();
        st.flakes.px[0] = 0.0;
        st.flakes.pz[0] = 0.0;
    }
    let v = [st.flakes.vx[0], st.flakes.vy[0], st.flakes.vz[0]];
    for a in 0..3 {
        // second order in the substep (5e-5 relative measured)
        assert!((v[a] - wind[a]).abs() < 1e-3, "{v:?}");
    }
}

#[test]
fn burning_flakes_go_out_below_the_extinguish_temperature_and_shrink_until_then() {
    let e = EmberParams {
        extinguish_temperature: 0.3,
        burn_rate: 0.5,
        ..EmberParams::default()
    };
    let motion = MotionParams {
        heat_rate: 0.0,
        cool_rate: 1.0,
        ..MotionParams::default()
    };
    let mut p = params(e);
    p.motion = motion;
    let adv = PhysicsAdvector::new(motion);
    let mut st = State::new();
    st.flakes.push(Flake {
        temperature: 1.0,
        life: f32::MAX,
        pscale: 0.1,
        v: [0.0, 1.0, 0.0],
        ..Flake::default()
    });
    let dt = 1.0 / 24.0f32;
    // t = e^{−τ}: out when e^{−τ} < 0.3, i.e. after τ = ln(1/0.3) = 1.204 s → frame 29
    let mut out_at = None;
    for frame in 1..=40 {
        step_with(
            &p,
            &FrameInputs::default(),
            &mut st,
            still_air(frame),
            &Nothing,
            &adv,
        )
        .unwrap();
        if out_at.is_none() && st.flakes.is_ash(0) {
            out_at = Some(frame);
        }
    }
    assert_eq!(out_at, Some(29));
    // shrinking only while burning: 28 frames of e^{−0.5 dt}
    let want = 0.1 * (-0.5 * 28.0 * dt).exp();
    assert!(
        (st.flakes.pscale[0] / want - 1.0).abs() < 1e-5,
        "{} vs {want}",
        st.flakes.pscale[0]
    );
    assert_eq!(st.stats.last().unwrap().ash, 1);
    // --ash kill removes it the frame it goes out
    let mut p2 = p;
    p2.ember.ash = AshMode::Kill;
    let mut st = State::new();
    st.flakes.push(Flake {
        temperature: 1.0,
        life: f32::MAX,
        pscale: 0.1,
        v: [0.0, 1.0, 0.0],
        ..Flake::default()
    });
    for frame in 1..=40 {
        step_with(
            &p2,
            &FrameInputs::default(),
            &mut st,
            still_air(frame),
            &Nothing,
            &adv,
        )
        .unwrap();
        assert_eq!(st.flakes.len(), usize::from(frame < 29), "frame {frame}");
    }
}

fn plane_sdf(y0: f32) -> WorldGrid {
    WorldGrid::from_fn(
        "plane",
        [24, 24, 24],
        0.2,
        [-2.3; 3],
        Outside::Distance,
        |p| p[1] - y0,
    )
    .unwrap()
}

#[test]
fn falling_ash_bounces_off_a_plane_with_the_restitution_and_never_ends_inside() {
    let sdf = plane_sdf(-1.0);
    for method in ["physics", "neural"] {
        let e = EmberParams {
            gravity: 9.81,
            collision: CollisionParams {
                bounce: 0.5,
                friction: 0.0,
                stick: false,
            },
            ..EmberParams::default()
        };
        // no drag: a ballistic flake (the physics integrator with zero coefficients; the neural
        // method, which moves ash by that integrator with its own coefficients, with the same
        // ones and a modifier that outputs Δv = 0)
        let motion = MotionParams {
            c_flow: 0.0,
            c_drag: 0.0,
            c_lift: 0.0,
            c_buoy: 0.0,
            ..MotionParams::default()
        };
        let mut p = params(e);
        p.motion = motion;
        let phys = PhysicsAdvector::new(motion);
        let mut m = Model::untrained(1);
        for l in &mut m.modifier.layers {
            l.w.iter_mut().for_each(|w| *w = 0.0);
            l.b.iter_mut().for_each(|b| *b = 0.0);
        }
        m.mod_out_norm.mean = vec![0.0; 3];
        let mut neural = NeuralAdvector::new(Arc::new(m));
        neural.motion = motion;
        let adv: &dyn crate::advect::Advector = if method == "physics" { &phys } else { &neural };
        let mut st = State::new();
        st.flakes.track_state();
        let (f, em) = ash_flake([0.3, 0.0, -0.2], [0.5, 0.0, 0.0]);
        st.flakes.push_ember(f, em);
        let inputs = FrameInputs {
            collider: Some(&sdf),
            ..FrameInputs::default()
        };
        let mut prev_vy = 0.0f32;
        let mut bounces = Vec::new();
        for frame in 1..=30 {
            step_with(&p, &inputs, &mut st, still_air(frame), &Nothing, adv).unwrap();
            let y = st.flakes.py[0];
            assert!(
                sdf.sample([st.flakes.px[0], y, st.flakes.pz[0]]) >= 0.0,
                "{method}: inside at frame {frame}: y {y}"
            );
            let vy = st.flakes.vy[0];
            if prev_vy < 0.0 && vy > 0.0 {
                bounces.push((prev_vy, vy));
            }
            prev_vy = vy;
        }
        assert!(!bounces.is_empty(), "{method}: no bounce");
        // at the bounce the normal velocity is reversed and scaled by e; within the frame gravity
        // adds at most g·dt before the contact (faster into the plane) or after it (slower out)
        let (down, up) = bounces[0];
        let g_dt = 9.81 / 24.0;
        assert!(
            up <= 0.5 * (-down + g_dt) + 1e-4 && up >= 0.5 * -down - g_dt - 1e-4,
            "{method}: {down} → {up}"
        );
        // the tangential velocity is untouched without friction
        assert!((st.flakes.vx[0] - 0.5).abs() < 1e-5, "{method}");
    }
}

fn plume_run(
    threads: usize,
    e: EmberParams,
    inputs: impl Fn(i64) -> f32 + Sync,
    mask: Option<&WorldGrid>,
    neural: bool,
    frames: i64,
) -> State {
    let pp = PlumeParams::small();
    let p = Params {
        seed: 7,
        ember: e,
        ..Params::default()
    };
    let birth = PhysicsBirth {
        birth_chance: 0.5,
        ..PhysicsBirth::default()
    };
    let adv = PhysicsAdvector::new(p.motion);
    let m = Arc::new(Model::untrained(3));
    let nb = NeuralBirth::new(m.clone());
    let na = NeuralAdvector::new(m);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| {
            let mut st = State::new();
            for f in 1..=frames {
                let fi = FrameInputs {
                    amount: inputs(f),
                    mask,
                    ..FrameInputs::default()
                };
                if neural {
                    step_with(&p, &fi, &mut st, plume_frame(&pp, f), &nb, &na).unwrap();
                } else {
                    step_with(&p, &fi, &mut st, plume_frame(&pp, f), &birth, &adv).unwrap();
                }
            }
            st
        })
}

fn born(st: &State) -> Vec<u64> {
    st.stats.iter().map(|s| s.born).collect()
}

#[test]
fn a_zero_mask_gives_no_births_and_a_half_mask_about_half() {
    let pp = PlumeParams::small();
    let fire = plume_frame(&pp, 1);
    let (lo, hi) = fire.world_bounds();
    assert!(hi.iter().zip(&lo).all(|(h, l)| h - l < 5.0));
    let mask_of = |v: f32| {
        WorldGrid::from_fn(
            "mask",
            [8, 8, 8],
            1.0,
            [lo[0] as f64 - 1.0, lo[1] as f64 - 1.0, lo[2] as f64 - 1.0],
            Outside::Value(0.0),
            |_| v,
        )
        .unwrap()
    };
    let zero = mask_of(0.0);
    let half = mask_of(0.5);
    let one = mask_of(1.0);
    for neural in [false, true] {
        let full: u64 = born(&plume_run(
            1,
            EmberParams::default(),
            |_| 1.0,
            None,
            neural,
            12,
        ))
        .iter()
        .sum();
        let ones: u64 = born(&plume_run(
            1,
            EmberParams::default(),
            |_| 1.0,
            Some(&one),
            neural,
            12,
        ))
        .iter()
        .sum();
        assert_eq!(ones, full, "a mask of 1 changes nothing (neural {neural})");
        let z = plume_run(1, EmberParams::default(), |_| 1.0, Some(&zero), neural, 12);
        assert_eq!(born(&z).iter().sum::<u64>(), 0, "neural {neural}");
        let h: u64 = born(&plume_run(
            1,
            EmberParams::default(),
            |_| 1.0,
            Some(&half),
            neural,
            12,
        ))
        .iter()
        .sum();
        // each birth survives with probability ½ (independent draws per voxel): binomial with
        // σ = √(N/4); 4σ
        let n = full as f64;
        let tol = 4.0 * (n / 4.0).sqrt();
        assert!(full > 400, "{full}");
        assert!(
            (h as f64 - n / 2.0).abs() <= tol,
            "neural {neural}: {h} of {full} (tolerance ±{tol:.0})"
        );
    }
}

#[test]
fn keyframed_amount_zero_gives_no_births_on_those_frames() {
    let keys = Keys::parse("1:1,3:0,5:0,7:1", "amount").unwrap();
    for neural in [false, true] {
        let st = plume_run(1, EmberParams::default(), |f| keys.at(f), None, neural, 8);
        let b = born(&st);
        assert!(b[0] > 0 && b[6] > 0 && b[7] > 0, "{b:?}");
        assert_eq!((b[2], b[3], b[4]), (0, 0, 0), "neural {neural}: {b:?}");
        assert!(
            b[1] > 0 && b[1] < b[0] * 3 / 4,
            "half-way frame thinned: {b:?}"
        );
    }
}

#[test]
fn orientations_stay_unit_and_everything_is_identical_across_thread_counts() {
    let e = EmberParams {
        turbulence: 0.8,
        turbulence_frequency: 1.5,
        wind: [0.3, 0.0, -0.2],
        ..EmberParams::ember()
    };
    for neural in [false, true] {
        let a = plume_run(1, e, |_| 1.0, None, neural, 24);
        let b = plume_run(2, e, |_| 1.0, None, neural, 24);
        assert_eq!(a.flakes, b.flakes, "neural {neural}");
        let s = a.flakes.spin.as_ref().unwrap();
        assert!(a.flakes.len() > 50);
        let mut spinning = 0;
        for n in 0..a.flakes.len() {
            let q = s.orient(n);
            let l = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
            assert!((l - 1.0).abs() < 1e-5, "|q| = {l}");
            spinning += usize::from(norm(s.w(n)) > 0.1);
        }
        assert!(
            spinning > a.flakes.len() / 4,
            "the swirl spins the flakes: {spinning}"
        );
        assert!(
            a.flakes.ash_count() > 0,
            "neural {neural}: some flakes went out"
        );
        // turbulence and wind change the result
        let c = plume_run(1, EmberParams::ember(), |_| 1.0, None, neural, 24);
        assert_ne!(a.flakes.px, c.flakes.px);
    }
}

#[test]
fn the_paper_preset_tracks_no_columns_and_changes_nothing() {
    let a = plume_run(1, EmberParams::paper(), |_| 1.0, None, false, 10);
    assert!(a.flakes.spin.is_none() && a.flakes.state.is_none());
    // the same as the pipeline's plain step
    let pp = PlumeParams::small();
    let p = Params {
        seed: 7,
        ..Params::default()
    };
    let birth = PhysicsBirth {
        birth_chance: 0.5,
        ..PhysicsBirth::default()
    };
    let adv = PhysicsAdvector::new(p.motion);
    let mut st = State::new();
    for f in 1..=10 {
        crate::pipeline::step(&p, &mut st, plume_frame(&pp, f), &birth, &adv).unwrap();
    }
    assert_eq!(st.flakes, a.flakes);
}
