//! Run the physics method on the analytic paper-size plume (65×130×130, 100 frames) and print the
//! per-frame counts and the Table-1-style summary. Used to tune the defaults (docs/physics.md).
//!
//! `cargo run --release --example plume_physics [frames] [birth_chance]`

use fireflakes::advect::{MotionParams, PhysicsAdvector};
use fireflakes::emit::PhysicsBirth;
use fireflakes::pipeline::{self, Params, State};
use fireflakes::plume::{plume_frame, PlumeParams};
use std::time::Instant;

fn main() {
    let mut args = std::env::args().skip(1);
    let frames: i64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(100);
    let mut birth = PhysicsBirth::default();
    if let Some(c) = args.next().and_then(|s| s.parse().ok()) {
        birth.birth_chance = c;
    }
    let pp = PlumeParams::paper();
    let params = Params::default();
    let adv = PhysicsAdvector::new(MotionParams::default());
    let mut st = State::new();
    for f in 1..=frames {
        let t = Instant::now();
        let fire = plume_frame(&pp, f);
        let read = t.elapsed().as_secs_f64() * 1e3;
        let s = pipeline::step(&params, &mut st, fire, &birth, &adv).expect("step");
        st.record_io(read, 0.0);
        if f % 10 == 0 || f <= 3 {
            println!(
                "frame {f:4}: born {:6} died {:6} alive {:7} mean speed {:.3} mean T {:.3}",
                s.born, s.died, s.alive, s.mean_speed, s.mean_temperature
            );
        }
    }
    print!("{}", pipeline::summary_table("physics", &st.stats));
}
