//! `fireflakes bench`: physics vs neural on a built-in scene held in memory, per-stage medians, the
//! MLP kernels' GFLOP/s next to the FMA peak, and a scaling table (resolution, live flakes).

use super::run::load_model;
use anyhow::Context;
use fireflakes::advect::{AdvectContext, Advector, MotionParams, PhysicsAdvector};
use fireflakes::emit::{EmitContext, Emitter, PhysicsBirth};
use fireflakes::field::FireFrame;
use fireflakes::flakes::{Flake, Flakes};
use fireflakes::math::median;
use fireflakes::neural::{NeuralAdvector, NeuralBirth};
use fireflakes::nn::{self, Isa, Model};
use fireflakes::pipeline::{self, Params, State};
use fireflakes::rng::{Counter, Stream};
use fireflakes::session::Method;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Resolution NXxNYxNZ of the scene, voxels.
    #[arg(long, value_name = "NXxNYxNZ", default_value = "65x130x130")]
    pub res: String,
    /// Number of frames simulated (and timed), a count N.
    #[arg(long, value_name = "N", default_value_t = 24)]
    pub frames: usize,
    /// Built-in scene.
    #[arg(long, default_value = "fireball")]
    pub scene: String,
    /// Neural model (default: the built-in one).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Write every measured row as CSV (times in ms).
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Skip the scaling table (2× resolution and 10k/100k/1M flakes).
    #[arg(long)]
    pub no_scaling: bool,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn simulate(scene: &str, res: [usize; 3], frames: usize) -> anyhow::Result<Vec<FireFrame>> {
    let spec = fireflakes::firesim::scenes::preset(scene)?;
    let mut p = fireflakes::firesim::scenes::SceneParams::new(&spec);
    p.res = res;
    p.frames = frames;
    let mut out = Vec::new();
    fireflakes::firesim::scenes::simulate(&spec, &p, |f| {
        out.push(f);
        Ok(())
    })?;
    Ok(out)
}

/// Runs the frames through one method; returns per-frame (birth, advect) ms and the final state.
fn run_method(
    params: &Params,
    frames: &[FireFrame],
    e: &dyn Emitter,
    a: &dyn Advector,
) -> anyhow::Result<State> {
    let mut st = State::new();
    for f in frames {
        pipeline::step(params, &mut st, f.clone(), e, a)?;
    }
    Ok(st)
}

/// `n` flakes seeded uniformly in the burning voxels of `fire` (moving with the fire).
fn seed_flakes(fire: &FireFrame, n: usize) -> Flakes {
    let burning: Vec<usize> = (0..fire.len()).filter(|&i| fire.density[i] > 0.0).collect();
    let mut fl = Flakes::default();
    if burning.is_empty() {
        return fl;
    }
    for id in 0..n as u32 {
        let mut c = Counter::new(1, fire.frame, id as u64, Stream::Jitter);
        let v = burning[((c.uniform() as f64) * burning.len() as f64) as usize % burning.len()];
        let ijk = fire.dims.ijk(v);
        let q = [0, 1, 2].map(|a| ijk[a] as f32 + c.uniform() - 0.5);
        fl.push(Flake {
            p: fire.local_to_world(q),
            v: fire.sample_vel(q),
            temperature: 0.5,
            age: 0.0,
            life: 1e9,
            pscale: 0.01,
            id,
        });
    }
    fl
}

fn time_advect(a: &dyn Advector, params: &Params, fire: &FireFrame, fl: &Flakes) -> f64 {
    let mut v = Vec::new();
    for _ in 0..3 {
        let mut f = fl.clone();
        let t = Instant::now();
        a.advect(
            &AdvectContext {
                frame: fire.frame,
                seed: params.seed,
                dt: params.dt(),
                substeps: params.substeps,
                fire,
            },
            &mut f,
        );
        v.push(ms(t));
    }
    median(v)
}

fn time_birth(e: &dyn Emitter, params: &Params, prev: &FireFrame, fire: &FireFrame) -> f64 {
    let mut out = fireflakes::emit::Births::new();
    let mut v = Vec::new();
    for _ in 0..3 {
        let t = Instant::now();
        e.emit(
            &EmitContext {
                frame: fire.frame,
                seed: params.seed,
                dt: params.dt(),
                cur: fire,
                prev: Some(prev),
                spawn: &params.spawn,
            },
            &mut out,
        );
        v.push(ms(t));
    }
    median(v)
}

pub fn run(a: &BenchArgs) -> anyhow::Result<ExitCode> {
    let res = fireflakes::firesim::scenes::parse_res(&a.res).context("--res")?;
    if a.frames < 2 {
        anyhow::bail!("--frames: at least 2");
    }
    let model: Arc<Model> = Arc::new(load_model(a.model.as_deref())?);
    let params = Params::default();
    let mut csv = String::from("section,method,res,frames,flakes,birth_ms,advect_ms,compute_ms\n");
    let mut out = String::new();

    let t = Instant::now();
    let frames = simulate(&a.scene, res, a.frames)?;
    eprintln!(
        "scene {} {} × {} frames simulated in {:.1} s",
        a.scene,
        a.res,
        a.frames,
        t.elapsed().as_secs_f64()
    );
    let pb = PhysicsBirth::default();
    let pa = PhysicsAdvector::new(MotionParams::default());
    let phys = run_method(&params, &frames, &pb, &pa)?;
    let total: u64 = phys.stats.iter().map(|s| s.born).sum();
    // neural with the same total births (calibrated --amount)
    let mut nb = NeuralBirth::new(model.clone());
    let mut rs = Vec::new();
    for f in &frames {
        nb.amount_candidates(
            &EmitContext {
                frame: f.frame,
                seed: params.seed,
                dt: params.dt(),
                cur: f,
                prev: None,
                spawn: &params.spawn,
            },
            &mut rs,
        );
    }
    let (th, cand) = fireflakes::neural::calibrate_amount(&mut rs, total);
    nb.amount = th;
    let na = NeuralAdvector::new(model.clone());
    let neur = run_method(&params, &frames, &nb, &na)?;
    writeln!(
        out,
        "scene {} {}, {} frames; neural --amount {th:.4} (of {cand} classified births) to match physics' {total} births",
        a.scene, a.res, a.frames
    )?;
    out.push_str(&pipeline::summary_table("physics", &phys.stats));
    out.push_str(&pipeline::summary_table("neural", &neur.stats));
    let sp = pipeline::summarize(&phys.stats);
    let sn = pipeline::summarize(&neur.stats);
    for (m, s) in [("physics", &sp), ("neural", &sn)] {
        writeln!(
            csv,
            "run,{m},{},{},{},{:.4},{:.4},{:.4}",
            a.res, s.frames, s.max_alive, s.median.birth, s.median.advect, s.median_compute
        )?;
    }
    writeln!(
        out,
        "neural/physics compute time ratio: {:.3} (physics/neural speed-up {:.2}×; the paper reports 2.4×)",
        sn.median_compute / sp.median_compute.max(1e-9),
        sp.median_compute / sn.median_compute.max(1e-9)
    )?;
    // kernels
    let isa = Isa::detect();
    let peak = nn::fma_peak_gflops();
    let g_gen = nn::measure_forward_gflops(isa, &model.generator, 200_000, 0.3);
    let g_mod = nn::measure_forward_gflops(isa, &model.modifier, 50_000, 0.3);
    writeln!(
        out,
        "MLP kernels ({isa:?}, {} threads): generator {g_gen:.1} GFLOP/s, modifier {g_mod:.1} GFLOP/s; FMA peak {peak:.1} GFLOP/s (one core)",
        rayon::current_num_threads()
    )?;
    writeln!(csv, "kernels,generator,,,,{g_gen:.3},,")?;
    writeln!(csv, "kernels,modifier,,,,,{g_mod:.3},")?;
    writeln!(csv, "kernels,fma_peak,,,,{peak:.3},,")?;

    if !a.no_scaling {
        writeln!(
            out,
            "\nscaling (ms/frame, median of 3; birth on the last frame, advection of N seeded flakes)"
        )?;
        writeln!(
            out,
            "{:<8} {:<14} {:>9} {:>10} {:>10} {:>10}",
            "method", "res", "flakes", "birth", "advect", "compute"
        )?;
        let n = frames.len();
        let mut cases: Vec<(String, Vec<FireFrame>)> = vec![(a.res.clone(), frames)];
        let res2 = res.map(|x| 2 * x);
        let r2 = format!("{}x{}x{}", res2[0], res2[1], res2[2]);
        let t = Instant::now();
        let big = simulate(&a.scene, res2, 3)?;
        eprintln!("2× scene simulated in {:.1} s", t.elapsed().as_secs_f64());
        cases.push((r2, big));
        let _ = n;
        for (r, fr) in &cases {
            let last = &fr[fr.len() - 1];
            let prev = &fr[fr.len() - 2];
            for count in [10_000usize, 100_000, 1_000_000] {
                let fl = seed_flakes(last, count);
                for (m, e, adv) in [
                    (Method::Physics, &pb as &dyn Emitter, &pa as &dyn Advector),
                    (Method::Neural, &nb as &dyn Emitter, &na as &dyn Advector),
                ] {
                    let b = time_birth(e, &params, prev, last);
                    let ad = time_advect(adv, &params, last, &fl);
                    let name = format!("{m:?}").to_lowercase();
                    writeln!(
                        out,
                        "{:<8} {:<14} {:>9} {:>10.2} {:>10.2} {:>10.2}",
                        name,
                        r,
                        count,
                        b,
                        ad,
                        b + ad
                    )?;
                    writeln!(
                        csv,
                        "scaling,{name},{r},1,{count},{b:.4},{ad:.4},{:.4}",
                        b + ad
                    )?;
                }
            }
        }
    }
    print!("{out}");
    if let Some(p) = &a.csv {
        fireflakes::atomic::write_bytes(p, csv.as_bytes())
            .with_context(|| format!("--csv {}", p.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
