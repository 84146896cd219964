//! `taco-server bench`: in-process measurements of the engine, against the anchors the API
//! promises are compared with — the FLOP floor (candidate rows × MLP FLOPs ÷ a measured f32
//! GEMM rate on the model's layer shapes) for OptimizeGains, and the paper's ~1 s per
//! adaptation for AdaptTrajectory — plus the quality/latency trade-off of search budgets.
//!
//! Queries are realistic: random MinSnap trajectories (1.5 m/s, 5 waypoints in a 4 × 4 × 2 m
//! box), a vehicle near the reference (±5 cm, reference velocity, flat attitude and rates).
//! Quality is the predicted cost J = wᵀF̂ the search reaches, compared with a large reference
//! budget on the same queries (regret); it measures the optimiser, not the model.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use taco_core::{
    BudgetRequest, Gains, Observation, SearchBudget, SearchMode, Selection, VehicleQuery,
};
use taco_sim::datagen::query_lookahead;
use taco_sim::traj::{MinSnap, Trajectory, WaypointSampler};
use taco_tuner::adapt::{AdaptConfig, flat_attitude};

use crate::engine::{AdaptRequest, Engine, OptimizeRequest};
use crate::error::ServerError;

/// Hidden-layer widths are read from nothing: the shipped MLP's shapes (models/train/model.py
/// HIDDEN = 512, 512, 256, 256; 8 outputs).
const HIDDEN: [usize; 4] = [512, 512, 256, 256];

/// FLOPs of one forward row of the MLP with `input_dim` inputs (2 per multiply-add).
pub fn mlp_flops_per_row(input_dim: usize) -> f64 {
    let mut dims = vec![input_dim];
    dims.extend(HIDDEN);
    dims.push(8);
    dims.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum()
}

/// One layer's GEMM operands: A (rows × k), B (k × n), C (rows × n), k, n.
type Layer = (Vec<f32>, Vec<f32>, Vec<f32>, usize, usize);

/// Sustained f32 GEMM rate (FLOP/s) on the MLP's layer shapes for `rows` rows, with `threads`
/// independent single-threaded GEMM streams (matrixmultiply's sgemm, AVX2/FMA kernels).
pub fn gemm_rate(input_dim: usize, rows: usize, threads: usize, min_time: Duration) -> f64 {
    let mut dims = vec![input_dim];
    dims.extend(HIDDEN);
    dims.push(8);
    let run = || {
        let mut mats: Vec<Layer> = dims
            .windows(2)
            .map(|w| {
                let (k, n) = (w[0], w[1]);
                (
                    vec![0.5f32; rows * k],
                    vec![0.25f32; k * n],
                    vec![0f32; rows * n],
                    k,
                    n,
                )
            })
            .collect();
        let flops_per_pass: f64 = mats
            .iter()
            .map(|(_, _, _, k, n)| 2.0 * (rows * k * n) as f64)
            .sum();
        let start = Instant::now();
        let mut passes = 0usize;
        while start.elapsed() < min_time || passes < 3 {
            for (a, b, c, k, n) in mats.iter_mut() {
                // SAFETY: a is rows×k, b is k×n, c is rows×n, all row-major and live.
                #[allow(unsafe_code)]
                unsafe {
                    matrixmultiply::sgemm(
                        rows,
                        *k,
                        *n,
                        1.0,
                        a.as_ptr(),
                        *k as isize,
                        1,
                        b.as_ptr(),
                        *n as isize,
                        1,
                        0.0,
                        c.as_mut_ptr(),
                        *n as isize,
                        1,
                    );
                }
            }
            passes += 1;
        }
        flops_per_pass * passes as f64 / start.elapsed().as_secs_f64()
    };
    std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads).map(|_| s.spawn(run)).collect();
        hs.into_iter().map(|h| h.join().unwrap_or(0.0)).sum()
    })
}

/// Latency percentiles in milliseconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub max_ms: f64,
    pub samples: usize,
}

pub fn percentiles(mut d: Vec<Duration>) -> Percentiles {
    d.sort();
    let ms = |x: Duration| x.as_secs_f64() * 1e3;
    let n = d.len().max(1);
    let at = |q: f64| ms(d[((q * (n - 1) as f64).round() as usize).min(d.len() - 1)]);
    Percentiles {
        p50_ms: at(0.5),
        p99_ms: at(0.99),
        mean_ms: d.iter().map(|x| ms(*x)).sum::<f64>() / n as f64,
        max_ms: d.last().map_or(0.0, |x| ms(*x)),
        samples: d.len(),
    }
}

/// A vehicle exactly on `poly` at time `t_s`: the reference's position and velocity, the
/// attitude and body rates of differential flatness.
fn on_reference(poly: &taco_sim::traj::PiecewisePolynomial, t_s: f64) -> Observation {
    let f = poly.eval(t_s);
    let (q, w) = flat_attitude(
        f.acc_world_m_s2,
        f.jerk_world_m_s3,
        f.yaw_rad,
        f.yaw_rate_rad_s,
    );
    Observation {
        vel_world_m_s: f.vel_world_m_s,
        quat_xyzw: q,
        omega_body_rad_s: w,
        pos_world_m: Some(f.pos_world_m),
    }
}

/// A random MinSnap trajectory and a vehicle near it at time `t_s`.
fn scenario(rng: &mut ChaCha8Rng) -> (taco_sim::traj::PiecewisePolynomial, f64, Observation) {
    let sampler =
        WaypointSampler::new([-2.0, -2.0, 0.5], [2.0, 2.0, 2.5], 1.0, 2.0).expect("valid sampler");
    loop {
        let Ok(wps) = sampler.sample(5, None, rng) else {
            continue;
        };
        let Ok(ms) = MinSnap::with_avg_speed(&wps, 1.5) else {
            continue;
        };
        let poly = ms.into_polynomial();
        let t = rng.random::<f64>() * (poly.total_duration_s() - 1.0).max(0.1);
        let mut obs = on_reference(&poly, t);
        let r = obs.pos_world_m.unwrap_or_default();
        obs.pos_world_m = Some(std::array::from_fn(|a| {
            r[a] + 0.05 * (2.0 * rng.random::<f64>() - 1.0)
        }));
        return (poly, t, obs);
    }
}

/// Queries whose vehicles fly the answer of the paper's search (Full, 1 280 rows) 0.5 s
/// earlier on the same trajectory (the vehicle then on the reference, flat attitude): the
/// `current_gains` a gain-scheduling vehicle sends.
fn warm_queries(
    engine: &mut Engine,
    n: usize,
    seed: u64,
) -> Result<Vec<VehicleQuery>, ServerError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let (poly, t, obs) = scenario(&mut rng);
            let pos = obs.pos_world_m.unwrap_or_default();
            let tp = (t - 0.5).max(0.0);
            let obs_before = on_reference(&poly, tp);
            let before = VehicleQuery {
                vehicle_id: format!("q{i}-0.5s"),
                lookahead: query_lookahead(&poly, tp, obs_before.pos_world_m.unwrap_or_default()),
                obs: obs_before,
                weights: None,
                current_gains: None,
                airframe: None,
            };
            let prev = engine.optimize(OptimizeRequest {
                vehicles: vec![before],
                budget: budget_request(&SearchBudget::default()),
                seed: Some(1000 + i as u64),
            })?;
            Ok(VehicleQuery {
                vehicle_id: format!("q{i}"),
                obs,
                lookahead: query_lookahead(&poly, t, pos),
                weights: None,
                current_gains: prev.choices.first().map(|c| c.gains),
                airframe: None,
            })
        })
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct BudgetPoint {
    pub mode: SearchMode,
    pub uniform_samples: usize,
    pub perturbations: usize,
    pub iterations: usize,
    pub confirm: usize,
    /// Rows on the model F̂ per vehicle.
    pub rows_per_vehicle: usize,
    /// Rows on the screening model per vehicle (cascade).
    pub screen_rows_per_vehicle: usize,
    /// Predictor MFLOPs per vehicle (both models).
    pub mflops_per_vehicle: f64,
    /// The default (Full, 1 280 rows) budget's MFLOPs per vehicle ÷ this point's.
    pub flops_reduction: f64,
    pub latency: Percentiles,
    /// FLOP floor of one request at the single-stream GEMM rate, ms.
    pub flop_floor_ms: f64,
    /// Mean of J(budget) − J(reference) over the queries.
    pub mean_regret: f64,
    /// Mean of (J(budget) − J(reference)) / J(reference).
    pub mean_relative_regret: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub model: String,
    pub onnx_threads: usize,
    pub load_average: Option<[f64; 3]>,
    pub mlp_mflops_per_row: f64,
    pub gemm_gflops_1_stream: f64,
    pub gemm_gflops_2_streams: f64,
    /// Best achieved rate of one ONNX Runtime forward pass of 512, 2 048 or 8 192 rows (MLP
    /// FLOPs ÷ time).
    pub ort_gflops: f64,
    pub default_budget: BudgetPoint,
    pub budgets: Vec<BudgetPoint>,
    pub reference_budget: [usize; 3],
    pub adapt_steps: usize,
    pub adapt_evaluation_points: usize,
    pub adapt_per_step: Percentiles,
    pub adapt_total: Percentiles,
}

fn load_average() -> Option<[f64; 3]> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    let mut it = s.split_whitespace().map(|v| v.parse::<f64>().ok());
    Some([it.next()??, it.next()??, it.next()??])
}

fn budget_request(b: &SearchBudget) -> BudgetRequest {
    BudgetRequest::exactly(*b)
}

/// Runs every measurement; `requests` latency samples per budget, `quality_queries` queries
/// for the regret.
pub fn run(
    engine: &mut Engine,
    model: &str,
    onnx_threads: usize,
    requests: usize,
    quality_queries: usize,
    budgets: &[SearchBudget],
    progress: &mut dyn FnMut(&str),
) -> Result<BenchReport, ServerError> {
    let input_dim = engine.info().input_layout.len();
    let flops_row = mlp_flops_per_row(input_dim);
    progress("GEMM rate");
    let rows_default = {
        let b = engine.info().default_budget;
        b.uniform_samples + b.perturbations
    };
    let gemm1 = gemm_rate(input_dim, rows_default, 1, Duration::from_millis(1500));
    let gemm2 = gemm_rate(input_dim, rows_default, 2, Duration::from_millis(1500));
    progress("ONNX Runtime forward throughput");
    engine.time_forward(1024, 3)?; // warm-up
    let mut ort_rate = 0f64;
    for rows in [512, 2048, 8192] {
        let t = engine.time_forward(rows, 5)?.as_secs_f64();
        ort_rate = ort_rate.max(rows as f64 * flops_row / t);
    }
    // The floor uses the fastest measured rate on as many cores as ONNX Runtime may use.
    let floor_rate = if onnx_threads >= 2 { gemm2 } else { gemm1 }.max(ort_rate);
    let reference = SearchBudget {
        uniform_samples: 4096,
        perturbations: 4096,
        iterations: 4,
        perturbation_std: 0.05,
        mode: SearchMode::Full,
        confirm: 0,
        selection: Selection::Argmin,
    };
    progress("warm-start queries (the paper's search 0.5 s earlier)");
    let qs = warm_queries(engine, quality_queries, 7)?;
    let cost_of = |e: &mut Engine, b: &SearchBudget| -> Result<Vec<f64>, ServerError> {
        qs.iter()
            .enumerate()
            .map(|(i, q)| {
                let out = e.optimize(OptimizeRequest {
                    vehicles: vec![q.clone()],
                    budget: budget_request(b),
                    seed: Some(i as u64),
                })?;
                Ok(out.choices[0].cost)
            })
            .collect()
    };
    progress("reference budget");
    let j_ref = cost_of(engine, &reference)?;
    let latency_qs = warm_queries(engine, requests.max(1), 11)?;
    let paper_mflops = engine.mflops_per_vehicle(&SearchBudget::default());
    let point = |e: &mut Engine, b: &SearchBudget, progress: &mut dyn FnMut(&str)| {
        progress(&format!(
            "budget {} N={} N_r={} iterations={} confirm={}",
            b.mode, b.uniform_samples, b.perturbations, b.iterations, b.confirm
        ));
        let js = cost_of(e, b)?;
        // Warm-up, then one request at a time.
        for q in latency_qs.iter().take(5) {
            e.optimize(OptimizeRequest {
                vehicles: vec![q.clone()],
                budget: budget_request(b),
                seed: None,
            })?;
        }
        let mut lat = Vec::with_capacity(requests);
        for (i, q) in latency_qs.iter().enumerate() {
            let t = Instant::now();
            e.optimize(OptimizeRequest {
                vehicles: vec![q.clone()],
                budget: budget_request(b),
                seed: Some(i as u64),
            })?;
            lat.push(t.elapsed());
        }
        let (screen_rows, rows) = e.rows_per_vehicle(b);
        let mflops = e.mflops_per_vehicle(b);
        let n = js.len().max(1) as f64;
        Ok::<_, ServerError>(BudgetPoint {
            mode: b.mode,
            uniform_samples: b.uniform_samples,
            perturbations: b.perturbations,
            iterations: b.iterations,
            confirm: b.confirm,
            rows_per_vehicle: rows,
            screen_rows_per_vehicle: screen_rows,
            mflops_per_vehicle: mflops,
            flops_reduction: paper_mflops / mflops,
            latency: percentiles(lat),
            flop_floor_ms: mflops * 1e6 / floor_rate * 1e3,
            mean_regret: js.iter().zip(&j_ref).map(|(j, r)| j - r).sum::<f64>() / n,
            mean_relative_regret: js
                .iter()
                .zip(&j_ref)
                .map(|(j, r)| (j - r) / r.abs().max(1e-9))
                .sum::<f64>()
                / n,
        })
    };
    let default = engine.info().default_budget;
    let default_point = point(engine, &default, progress)?;
    let mut points = Vec::new();
    for b in budgets {
        if !engine.info().search_modes.iter().any(|m| m.mode == b.mode) {
            progress(&format!(
                "skipping {} budgets: the model does not serve that mode",
                b.mode
            ));
            continue;
        }
        points.push(point(engine, b, progress)?);
    }

    progress("AdaptTrajectory");
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let steps = AdaptConfig::default().steps;
    let (mut per_step, mut total) = (Vec::new(), Vec::new());
    let mut k_points = 0;
    if engine.info().supports_adaptation {
        for _ in 0..(requests / 10).clamp(5, 30) {
            // From hover at the first waypoint, as the paper's adaptation experiment.
            let (poly, _, _) = scenario(&mut rng);
            let obs = Observation {
                pos_world_m: Some(poly.eval(0.0).pos_world_m),
                vel_world_m_s: [0.0; 3],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
            };
            let t = Instant::now();
            let out = engine.adapt(AdaptRequest {
                trajectory: poly,
                obs,
                start_time_s: 0.0,
                gains: Gains::NOMINAL,
                weights: None,
                config: AdaptConfig::default(),
                optimize_gains: false,
                budget: BudgetRequest::default(),
                seed: None,
            })?;
            let el = t.elapsed();
            k_points = out.adapted.evaluation_points;
            total.push(el);
            per_step.push(el / (out.adapted.cost_per_step.len() as u32 + 1));
        }
    }
    Ok(BenchReport {
        model: model.into(),
        onnx_threads,
        load_average: load_average(),
        mlp_mflops_per_row: flops_row / 1e6,
        gemm_gflops_1_stream: gemm1 / 1e9,
        gemm_gflops_2_streams: gemm2 / 1e9,
        ort_gflops: ort_rate / 1e9,
        default_budget: default_point,
        budgets: points,
        reference_budget: [
            reference.uniform_samples,
            reference.perturbations,
            reference.iterations,
        ],
        adapt_steps: steps,
        adapt_evaluation_points: k_points,
        adapt_per_step: percentiles(per_step),
        adapt_total: percentiles(total),
    })
}

/// The report as Markdown.
pub fn markdown(r: &BenchReport) -> String {
    let mut s = String::new();
    let la = r.load_average.map_or("n/a".into(), |l| {
        format!("{:.2} {:.2} {:.2}", l[0], l[1], l[2])
    });
    s += &format!(
        "model `{}`, ONNX Runtime intra-op threads {}, load average {la}\n\n",
        r.model, r.onnx_threads
    );
    s += &format!(
        "MLP {:.3} MFLOP/row; f32 GEMM (matrixmultiply sgemm) on the layer shapes: {:.1} GFLOP/s \
         (1 stream), {:.1} GFLOP/s (2 streams); ONNX Runtime forward (best of 512/2 048/8 192 rows): {:.1} GFLOP/s. \
         FLOP floor = rows × MFLOP/row ÷ the faster of the ONNX Runtime rate and the sgemm rate with as many streams as ONNX threads (max 2).\n\n",
        r.mlp_mflops_per_row, r.gemm_gflops_1_stream, r.gemm_gflops_2_streams, r.ort_gflops
    );
    s += "| mode | N | N_r | iterations | confirm | rows/vehicle (screen + F̂) | MFLOP/vehicle | FLOPs ÷ | p50 ms | p99 ms | FLOP floor ms | p50 / floor | mean regret | mean rel. regret |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    let row = |p: &BudgetPoint, tag: &str| {
        format!(
            "| {}{tag} | {} | {} | {} | {} | {} + {} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {:.4} | {:.2} % |\n",
            p.mode,
            p.uniform_samples,
            p.perturbations,
            p.iterations,
            p.confirm,
            p.screen_rows_per_vehicle,
            p.rows_per_vehicle,
            p.mflops_per_vehicle,
            p.flops_reduction,
            p.latency.p50_ms,
            p.latency.p99_ms,
            p.flop_floor_ms,
            p.latency.p50_ms / p.flop_floor_ms,
            p.mean_regret,
            100.0 * p.mean_relative_regret
        )
    };
    s += &row(&r.default_budget, " (default)");
    for p in &r.budgets {
        s += &row(p, "");
    }
    s += &format!(
        "\nregret: predicted cost (on F̂) above the reference budget N = N_r = {}, {} iterations, on the same queries; every query's vehicle flies the paper search's answer of 0.5 s earlier (current_gains, the cascade's warm start)\n",
        r.reference_budget[0], r.reference_budget[2]
    );
    if r.adapt_total.samples > 0 {
        s += &format!(
            "\nAdaptTrajectory ({} steps, {} evaluation points): {:.2} ms per step p50 ({:.2} p99); {:.1} ms per call p50\n",
            r.adapt_steps,
            r.adapt_evaluation_points,
            r.adapt_per_step.p50_ms,
            r.adapt_per_step.p99_ms,
            r.adapt_total.p50_ms
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flops_of_the_shipped_mlp() {
        // 2·(81·512 + 512·512 + 512·256 + 256·256 + 256·8)
        assert_eq!(mlp_flops_per_row(81), 1_004_544.0);
    }

    #[test]
    fn percentiles_of_known_samples() {
        let d: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        let p = percentiles(d);
        assert!((p.p50_ms - 51.0).abs() < 1e-9 || (p.p50_ms - 50.0).abs() < 1e-9);
        assert!((p.p99_ms - 99.0).abs() < 1.01);
        assert_eq!(p.max_ms, 100.0);
        assert_eq!(p.samples, 100);
    }

    #[test]
    fn gemm_rate_is_positive() {
        assert!(gemm_rate(81, 64, 1, Duration::from_millis(10)) > 0.0);
    }

    #[test]
    fn scenarios_are_deterministic() {
        let draw = || {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            (0..3)
                .map(|_| {
                    let (_, t, obs) = scenario(&mut rng);
                    (t, obs)
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(draw(), draw());
    }
}
