//! Measures the MPC baseline: tracking error and per-step solve time on a hover step and on
//! random MinSnap trajectories at several average speeds.
//!
//! `cargo run --release -p taco-mpc --example mpc_bench -- [trajectories per speed] [--drag]`

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;
use taco_core::Gains;
use taco_mpc::{MpcConfig, fly, fly_many};
use taco_sim::batch::{BatchSim, VehicleSetup, VehicleStatus};
use taco_sim::dynamics::Model;
use taco_sim::dynamics::VehicleState;
use taco_sim::params::VehicleParams;
use taco_sim::traj::{Hover, MinSnap, Trajectory, WaypointSampler};

/// Mean error and crashes of the nominal SE(3) controller on the same trajectories (for scale).
fn nominal(p: &VehicleParams, trajs: &[MinSnap]) -> (f64, usize) {
    let model = Model::new(p.clone(), 0.01, Model::DEFAULT_SUBSTEPS).unwrap();
    let setups = trajs
        .iter()
        .map(|t| VehicleSetup {
            state: VehicleState::hover_at(p, t.eval(0.0).pos_world_m),
            gains: Gains::NOMINAL,
            trajectory: Arc::new(t.clone()),
            t0_s: 0.0,
        })
        .collect();
    let mut sim = BatchSim::new(model, setups);
    let mut sum = vec![0.0; trajs.len()];
    let mut n = vec![0u64; trajs.len()];
    let mut crashed = vec![false; trajs.len()];
    let end: Vec<u64> = trajs
        .iter()
        .map(|t| (t.duration_s().unwrap() / 0.01).round() as u64)
        .collect();
    let last = *end.iter().max().unwrap();
    for k in 0..=last {
        for i in 0..trajs.len() {
            if k > end[i] || crashed[i] {
                continue;
            }
            if sim.status(i) != VehicleStatus::Flying {
                crashed[i] = true;
                continue;
            }
            let s = sim.state(i);
            let r = sim.reference(i);
            sum[i] += (0..3)
                .map(|a| (s.pos_world_m[a] - r.pos_world_m[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            n[i] += 1;
        }
        sim.step(1);
    }
    let ok: Vec<f64> = (0..trajs.len())
        .filter(|&i| !crashed[i])
        .map(|i| sum[i] / n[i] as f64)
        .collect();
    (
        ok.iter().sum::<f64>() / ok.len().max(1) as f64,
        trajs.len() - ok.len(),
    )
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let per_speed: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(5);
    let mut cfg = MpcConfig::paper();
    cfg.model_rotor_drag = args.iter().any(|a| a == "--drag");
    let p = VehicleParams::crazyflie();

    let hover = Hover {
        pos_world_m: [0.0, 0.0, 1.0],
    };
    let start = VehicleState::hover_at(&p, [0.5, 0.0, 1.0]);
    let f = fly(&p, &hover, 3.0, &start, &cfg).unwrap();
    println!("hover step 0.5 m: {f:?}");

    let sampler = WaypointSampler::new([-2.0, -2.0, 0.5], [2.0, 2.0, 2.0], 0.8, 1.5).unwrap();
    for speed in [1.0, 1.5, 2.0, 2.5] {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let trajs: Vec<MinSnap> = (0..per_speed)
            .map(|_| {
                let wp = sampler.sample(5, None, &mut rng).unwrap();
                MinSnap::with_avg_speed(&wp, speed).unwrap()
            })
            .collect();
        let t0 = std::time::Instant::now();
        let res = fly_many(&p, &trajs, &cfg);
        let wall = t0.elapsed().as_secs_f64();
        let ok: Vec<_> = res.iter().map(|r| r.as_ref().unwrap()).collect();
        let good: Vec<_> = ok.iter().filter(|f| !f.crashed).collect();
        let mean = good.iter().map(|f| f.mean_err_m).sum::<f64>() / good.len().max(1) as f64;
        let steps: u64 = ok.iter().map(|f| f.steps).sum();
        let fails: u64 = ok.iter().map(|f| f.qp_failures).sum();
        let solve_mean = ok
            .iter()
            .map(|f| f.solve_ms_mean * f.steps as f64)
            .sum::<f64>()
            / steps as f64;
        let p99 = ok.iter().map(|f| f.solve_ms_p99).fold(0.0, f64::max);
        let mut p50s: Vec<f64> = ok.iter().map(|f| f.solve_ms_p50).collect();
        p50s.sort_by(f64::total_cmp);
        let p50 = p50s[p50s.len() / 2];
        let max = ok.iter().map(|f| f.solve_ms_max).fold(0.0, f64::max);
        println!(
            "v_avg {speed} m/s: {} trajs, mean err {mean:.4} m, crashes {}, steps {steps}, qp failures {fails}, solve ms mean {solve_mean:.3} / median p50 {p50:.3} / worst p99 {p99:.3} / max {max:.3}, wall {wall:.1} s",
            ok.len(),
            ok.len() - good.len()
        );
        let (nom, nom_crash) = nominal(&p, &trajs);
        println!("   nominal SE(3): mean err {nom:.4} m, crashes {nom_crash}");
        if !args.iter().any(|a| a == "-v") {
            continue;
        }
        for f in &ok {
            println!(
                "   mean {:.4} rms {:.4} max {:.4} crashed {} p50 {:.3} ms",
                f.mean_err_m, f.rms_err_m, f.max_err_m, f.crashed, f.solve_ms_p50
            );
        }
    }
}
