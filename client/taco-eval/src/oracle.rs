//! The oracle baselines of Table II (TACO paper §V-B): gains optimised on the *true* simulator,
//! with perfect knowledge of the trajectory — upper references for what gain tuning can give,
//! not deployable methods.
//!
//! - **Oracle (Static)**: one gain set per trajectory, minimising the flight's mean position
//!   error (the very metric of Table II) over full closed-loop rollouts from hover.
//! - **Oracle (Adaptive)**: every 0.5 s, from the vehicle's exact current state (rotor speeds
//!   included), the gains minimising TACO's objective J = wᵀc (the model's default weights,
//!   terminal position error included) over a true rollout of the next H = 100 steps (1 s); the
//!   vehicle flies them until the next replan, with no latency.
//!
//! The paper used Bayesian optimisation; here the optimiser is CMA-ES from the maintained
//! `cmaes` crate (0.2), chosen because a closed-loop rollout costs well under a millisecond in
//! this simulator, so hundreds of evaluations per problem are cheap and a Gaussian-process
//! surrogate would cost more than it saves. Gains are searched in the box of the shipped models
//! (`gain_bounds`), log-scaled to [0, 1]⁸ (the gains span 0.5–30 and 30–600); points outside
//! the box are clamped for the rollout and penalised by their squared distance to it, so the
//! search stays inside. Every problem has its own seed (set seed, trajectory, replan index),
//! and problems run in parallel with rayon, each sequentially, so results are identical for any
//! thread count.

use std::sync::Arc;
use std::time::Instant;

use cmaes::{CMAESOptions, DVector};
use rayon::prelude::*;
use serde::Serialize;
use taco_core::measures::DEFAULT_COST_WEIGHTS;
use taco_core::{FieldError, Gains, NUM_MEASURES, TRAINING_GAIN_BOUNDS};
use taco_sim::batch::{BatchSim, VehicleSetup};
use taco_sim::dynamics::{Model, VehicleState};
use taco_sim::params::VehicleParams;
use taco_sim::traj::AnyTrajectory;

use crate::error::EvalError;
use crate::fly::{FlyOutcome, FlySpec, SimFleet, fly_with};
use taco_gain_loop::gain_loop::Fleet;

/// A static-oracle objective for a flight that crashed: above every flight that did not
/// (whose mean error is < 5 m), and lower the later the crash.
const CRASH_COST: f64 = 10.0;

/// Settings of one oracle.
#[derive(Debug, Clone, Serialize)]
pub struct OracleConfig {
    /// CMA-ES population λ.
    pub population: usize,
    /// Objective evaluations per optimisation.
    pub max_evals: usize,
    /// Initial step size in the unit cube.
    pub sigma: f64,
    pub seed: u64,
    pub bounds: [[f64; 2]; 8],
    /// Adaptive: the objective's weights, the rollout horizon and the replanning period.
    pub weights: [f64; NUM_MEASURES],
    pub horizon_steps: u64,
    pub replan_steps: u64,
    /// Adaptive: the optimised gains are applied this many control steps after the state they
    /// were optimised from (0: at once, the paper's oracle). With 5 (50 ms) the oracle meets
    /// the same delay as TACO's lockstep replies, so the two differ only in the predictor and
    /// the search.
    pub latency_steps: u64,
}

impl OracleConfig {
    /// Oracle (Static): 600 full-flight rollouts per trajectory.
    pub fn static_default(seed: u64) -> Self {
        Self {
            population: 12,
            max_evals: 600,
            sigma: 0.2,
            seed,
            bounds: TRAINING_GAIN_BOUNDS.0,
            weights: DEFAULT_COST_WEIGHTS,
            horizon_steps: 100,
            replan_steps: 50,
            latency_steps: 0,
        }
    }

    /// Oracle (Adaptive): 240 one-second rollouts per replan.
    pub fn adaptive_default(seed: u64) -> Self {
        Self {
            max_evals: 240,
            sigma: 0.15,
            ..Self::static_default(seed)
        }
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        if self.population < 2 {
            return Err(FieldError::new("population", "must be at least 2"));
        }
        if self.max_evals < self.population {
            return Err(FieldError::new(
                "max_evals",
                format!(
                    "must be at least one population ({}), got {}",
                    self.population, self.max_evals
                ),
            ));
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0 && self.sigma <= 1.0) {
            return Err(FieldError::new(
                "sigma",
                format!("must be in (0, 1], got {}", self.sigma),
            ));
        }
        for (i, [lo, hi]) in self.bounds.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite() && *lo > 0.0 && lo < hi) {
                return Err(FieldError::new(
                    format!("bounds[{i}]"),
                    format!("need 0 < lo < hi, got [{lo}, {hi}]"),
                ));
            }
        }
        if self.weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(FieldError::new(
                "weights",
                "must be finite and non-negative",
            ));
        }
        if self.horizon_steps == 0 {
            return Err(FieldError::new("horizon_steps", "must be positive"));
        }
        if self.replan_steps == 0 {
            return Err(FieldError::new("replan_steps", "must be positive"));
        }
        if self.latency_steps >= self.replan_steps {
            return Err(FieldError::new(
                "latency_steps",
                format!(
                    "must be below replan_steps ({}), got {}",
                    self.replan_steps, self.latency_steps
                ),
            ));
        }
        Ok(())
    }
}

/// The log-scaled unit cube ↔ gains map.
#[derive(Debug, Clone, Copy)]
struct Coder {
    log_lo: [f64; 8],
    log_span: [f64; 8],
}

impl Coder {
    fn new(bounds: &[[f64; 2]; 8]) -> Self {
        Self {
            log_lo: bounds.map(|[lo, _]| lo.ln()),
            log_span: bounds.map(|[lo, hi]| hi.ln() - lo.ln()),
        }
    }

    fn encode(&self, g: &Gains) -> [f64; 8] {
        let a = g.to_array();
        std::array::from_fn(|k| ((a[k].ln() - self.log_lo[k]) / self.log_span[k]).clamp(0.0, 1.0))
    }

    /// The gains of `x` clamped into the box, and the squared distance of `x` to the box.
    fn decode(&self, x: &[f64]) -> (Gains, f64) {
        let mut out = 0.0;
        let a: [f64; 8] = std::array::from_fn(|k| {
            let c = x[k].clamp(0.0, 1.0);
            out += (x[k] - c).powi(2);
            (self.log_lo[k] + c * self.log_span[k]).exp()
        });
        (Gains::from_array(a), out)
    }
}

/// One optimisation's outcome.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Optimum {
    pub gains: Gains,
    pub cost: f64,
    pub evals: usize,
}

/// Minimises `cost(gains)` over the box by CMA-ES from `start`.
fn minimise(
    cfg: &OracleConfig,
    seed: u64,
    start: &Gains,
    mut cost: impl FnMut(&Gains) -> f64,
) -> Optimum {
    let coder = Coder::new(&cfg.bounds);
    let mut evals = 0;
    let mut best = (cost(start), *start);
    evals += 1;
    let objective = |x: &DVector<f64>| {
        let (g, out) = coder.decode(x.as_slice());
        let j = cost(&g);
        evals += 1;
        if j < best.0 {
            best = (j, g);
        }
        j + out
    };
    let mut es = CMAESOptions::new(coder.encode(start).to_vec(), cfg.sigma)
        .population_size(cfg.population)
        .max_function_evals(cfg.max_evals)
        .seed(seed)
        .build(objective)
        .expect("validated CMA-ES options");
    let _ = es.run();
    drop(es);
    Optimum {
        gains: best.1,
        cost: best.0,
        evals,
    }
}

/// A per-problem seed: (oracle seed, trajectory, replan) mixed by SplitMix64.
fn problem_seed(seed: u64, traj: u64, replan: u64) -> u64 {
    let mut z = seed
        ^ traj.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ replan.wrapping_mul(0xD1B5_4A32_D192_ED69);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Mean position error of one full flight with fixed gains (the Table II metric), or
/// [`CRASH_COST`] + mean error when it crashes.
fn flight_cost(traj: &Arc<AnyTrajectory>, params: &VehicleParams, gains: &Gains) -> f64 {
    let spec = FlySpec {
        trajectories: vec![traj.clone()],
        params: params.clone(),
        gains: *gains,
        record_traces: false,
        realtime_speed: None,
    };
    let v = &fly_with(&spec, |_, _| {}).vehicles[0];
    if v.crashed || !v.mean_err_m.is_finite() {
        CRASH_COST + v.mean_err_m.min(CRASH_COST)
    } else {
        v.mean_err_m
    }
}

/// Oracle (Static) for each trajectory (index `i` seeds problem `i`), in parallel.
pub fn static_gains(
    trajs: &[Arc<AnyTrajectory>],
    params: &VehicleParams,
    cfg: &OracleConfig,
) -> Result<Vec<Optimum>, EvalError> {
    cfg.validate()?;
    Ok(trajs
        .par_iter()
        .enumerate()
        .map(|(i, t)| {
            minimise(
                cfg,
                problem_seed(cfg.seed, i as u64, 0),
                &Gains::NOMINAL,
                |g| flight_cost(t, params, g),
            )
        })
        .collect())
}

/// J = wᵀc of a true rollout of `horizon_steps` from `state` at trajectory time `t_s`.
fn horizon_cost(
    model: &Model,
    traj: &Arc<AnyTrajectory>,
    state: &VehicleState,
    t_s: f64,
    gains: &Gains,
    cfg: &OracleConfig,
) -> f64 {
    let mut sim = BatchSim::new(
        model.clone(),
        vec![VehicleSetup {
            state: *state,
            gains: *gains,
            trajectory: traj.clone(),
            t0_s: t_s,
        }],
    );
    sim.step(cfg.horizon_steps);
    let m = sim.measures()[0];
    (0..NUM_MEASURES).map(|k| cfg.weights[k] * m.c[k]).sum()
}

/// What an adaptive-oracle flight did besides flying.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct AdaptiveStats {
    pub replans: u64,
    pub evals: u64,
    /// Wall time spent optimising, s.
    pub optimise_s: f64,
}

/// Flies `spec` (its gains are the first replan's start) with Oracle (Adaptive) gains: every
/// `replan_steps` steps, every active vehicle's gains are re-optimised (vehicles in parallel).
pub fn fly_adaptive(
    spec: &FlySpec,
    cfg: &OracleConfig,
) -> Result<(FlyOutcome, Vec<AdaptiveStats>), EvalError> {
    cfg.validate()?;
    let model =
        Model::new(spec.params.clone(), 0.01, Model::DEFAULT_SUBSTEPS).map_err(EvalError::Sim)?;
    let n = spec.trajectories.len();
    let mut stats = vec![AdaptiveStats::default(); n];
    let mut step = 0u64;
    // Gains found at a replan, applied `latency_steps` later (right after it with 0).
    let mut pending: Vec<(usize, Gains)> = Vec::new();
    let out = fly_with(spec, |fleet: &mut SimFleet, _now_s| {
        let k = step;
        step += 1;
        if k.is_multiple_of(cfg.replan_steps) {
            let replan = k / cfg.replan_steps;
            let jobs: Vec<(usize, VehicleState, f64, Gains)> = (0..n)
                .filter(|&i| fleet.is_active(i))
                .map(|i| {
                    let sim = fleet.sim();
                    (i, sim.state(i), sim.vehicle_time_s(i), sim.gains(i))
                })
                .collect();
            let t0 = Instant::now();
            let found: Vec<(usize, Optimum)> = jobs
                .par_iter()
                .map(|(i, state, t_s, start)| {
                    let traj = &spec.trajectories[*i];
                    let seed = problem_seed(cfg.seed, *i as u64, replan + 1);
                    let o = minimise(cfg, seed, start, |g| {
                        horizon_cost(&model, traj, state, *t_s, g, cfg)
                    });
                    (*i, o)
                })
                .collect();
            let dt = t0.elapsed().as_secs_f64() / found.len().max(1) as f64;
            for (i, o) in found {
                pending.push((i, o.gains));
                stats[i].replans += 1;
                stats[i].evals += o.evals as u64;
                stats[i].optimise_s += dt;
            }
        }
        if k % cfg.replan_steps == cfg.latency_steps {
            for (i, g) in pending.drain(..) {
                if fleet.is_active(i) {
                    fleet.apply_gains(i, &g);
                }
            }
        }
    });
    Ok((out, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::traj::{MinSnap, Trajectory};

    fn traj() -> Arc<AnyTrajectory> {
        let wps = [
            [0.0, 0.0, 1.0],
            [1.5, 0.5, 1.2],
            [2.0, 2.0, 1.5],
            [0.0, 2.5, 1.0],
            [-1.0, 1.0, 1.4],
        ];
        Arc::new(MinSnap::with_avg_speed(&wps, 2.5).unwrap().into())
    }

    fn small(seed: u64) -> OracleConfig {
        OracleConfig {
            population: 8,
            max_evals: 96,
            ..OracleConfig::static_default(seed)
        }
    }

    #[test]
    fn coder_round_trips_and_penalises_the_outside() {
        let c = Coder::new(&TRAINING_GAIN_BOUNDS.0);
        let x = c.encode(&Gains::NOMINAL);
        let (g, out) = c.decode(&x);
        for (a, b) in g.to_array().iter().zip(Gains::NOMINAL.to_array()) {
            assert!((a - b).abs() < 1e-9 * b);
        }
        assert_eq!(out, 0.0);
        let (g, out) = c.decode(&[-0.5, 1.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]);
        assert_eq!(g.kp[0], 0.5);
        assert!((g.kp[1] - 20.0).abs() < 1e-9);
        assert!((out - 0.5).abs() < 1e-12);
    }

    #[test]
    fn static_oracle_beats_nominal_and_is_deterministic() {
        let t = vec![traj()];
        let params = VehicleParams::crazyflie();
        let nominal = flight_cost(&t[0], &params, &Gains::NOMINAL);
        let a = static_gains(&t, &params, &small(3)).unwrap();
        assert!(a[0].cost < nominal, "{} vs nominal {nominal}", a[0].cost);
        assert_eq!(a[0].cost, flight_cost(&t[0], &params, &a[0].gains));
        assert!(a[0].evals <= 96 + 1 + 8);
        let b = static_gains(&t, &params, &small(3)).unwrap();
        assert_eq!(a[0].gains, b[0].gains);
        for (k, g) in a[0].gains.to_array().iter().enumerate() {
            assert!(
                (TRAINING_GAIN_BOUNDS.0[k][0]..=TRAINING_GAIN_BOUNDS.0[k][1] + 1e-9).contains(g)
            );
        }
    }

    #[test]
    fn adaptive_oracle_flies_better_than_nominal() {
        let params = VehicleParams::crazyflie();
        let spec = FlySpec {
            trajectories: vec![traj()],
            params: params.clone(),
            gains: Gains::NOMINAL,
            record_traces: false,
            realtime_speed: None,
        };
        let nominal = fly_with(&spec, |_, _| {}).vehicles[0].mean_err_m;
        let cfg = OracleConfig {
            max_evals: 48,
            ..OracleConfig::adaptive_default(1)
        };
        let (out, stats) = fly_adaptive(&spec, &cfg).unwrap();
        let v = &out.vehicles[0];
        assert!(!v.crashed);
        assert!(
            v.mean_err_m < nominal,
            "{} vs nominal {nominal}",
            v.mean_err_m
        );
        let flown = (traj().duration_s().unwrap() / 0.01).round() as u64;
        assert_eq!(stats[0].replans, flown.div_ceil(50));
        let (again, _) = fly_adaptive(&spec, &cfg).unwrap();
        assert_eq!(again.vehicles[0].mean_err_m, v.mean_err_m);
        // With a 50 ms delay the same optimisations land later: a different, still
        // deterministic flight, and the same number of replans.
        let late = OracleConfig {
            latency_steps: 5,
            ..cfg.clone()
        };
        let (d, d_stats) = fly_adaptive(&spec, &late).unwrap();
        assert_ne!(d.vehicles[0].mean_err_m, v.mean_err_m);
        assert_eq!(d_stats[0].replans, stats[0].replans);
        let (d2, _) = fly_adaptive(&spec, &late).unwrap();
        assert_eq!(d2.vehicles[0].mean_err_m, d.vehicles[0].mean_err_m);
    }

    #[test]
    fn bad_configs_are_rejected() {
        let mut c = OracleConfig::static_default(0);
        c.population = 1;
        assert!(c.validate().is_err());
        let mut c = OracleConfig::static_default(0);
        c.sigma = f64::NAN;
        assert!(c.validate().is_err());
        let mut c = OracleConfig::adaptive_default(0);
        c.latency_steps = c.replan_steps;
        assert_eq!(c.validate().unwrap_err().field, "latency_steps");
        let mut c = OracleConfig::static_default(0);
        c.bounds[6] = [600.0, 200.0];
        assert_eq!(c.validate().unwrap_err().field, "bounds[6]");
        let mut c = OracleConfig::static_default(0);
        c.max_evals = 4;
        assert_eq!(c.validate().unwrap_err().field, "max_evals");
        assert!(matches!(
            static_gains(&[traj()], &VehicleParams::crazyflie(), &c),
            Err(EvalError::Config(_))
        ));
    }
}
