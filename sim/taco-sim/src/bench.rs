//! Throughput benchmark behind `taco-sim bench`: B vehicles, each on its own random MinSnap
//! trajectory with its own random gains (OCCAM's bounds), flown in closed loop. The timed region
//! is `BatchSim::step` only — trajectory evaluation, the SE(3) controller, the dynamics and the
//! measure accumulation for every vehicle and step; construction is outside it.

use std::fmt;
use std::sync::Arc;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use taco_core::{Gains, TRAINING_GAIN_BOUNDS};

use crate::batch::{BatchSim, VehicleSetup, VehicleStatus};
use crate::dynamics::{Integrator, Model, VehicleState};
use crate::error::SimError;
use crate::params::VehicleParams;
use crate::traj::{AnyTrajectory, MinSnap, WaypointSampler};

/// Uniform gains within the training box [`TRAINING_GAIN_BOUNDS`].
pub fn random_gains(rng: &mut impl Rng) -> Gains {
    Gains::from_array(std::array::from_fn(|i| {
        let [lo, hi] = TRAINING_GAIN_BOUNDS.0[i];
        rng.random_range(lo..=hi)
    }))
}

#[derive(Debug, Clone)]
pub struct BenchConfig {
    pub batch: usize,
    pub integrator: Integrator,
    pub substeps: u32,
    pub steps: u64,
    pub seed: u64,
    pub reps: usize,
}

#[derive(Debug, Clone)]
pub struct BenchReport {
    pub config: BenchConfig,
    pub threads: usize,
    pub setup_s: f64,
    /// Vehicle-steps per second of each repetition (only steps actually flown count).
    pub rates: Vec<f64>,
    pub crashed: usize,
}

impl BenchReport {
    pub fn median(&self) -> f64 {
        let mut r = self.rates.clone();
        r.sort_by(f64::total_cmp);
        r[r.len() / 2]
    }

    pub fn best(&self) -> f64 {
        self.rates.iter().cloned().fold(0.0, f64::max)
    }
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.config;
        writeln!(
            f,
            "batch {} x {} steps (dt 10 ms, {:?} x{}), random MinSnap + random gains, {} threads, setup {:.2} s",
            c.batch, c.steps, c.integrator, c.substeps, self.threads, self.setup_s
        )?;
        let rates: Vec<String> = self.rates.iter().map(|r| format!("{r:.3e}")).collect();
        writeln!(f, "reps: {}", rates.join(" "))?;
        writeln!(f, "crashed vehicles (last rep): {}", self.crashed)?;
        write!(
            f,
            "vehicle-steps/s: median {:.3e}, best {:.3e}",
            self.median(),
            self.best()
        )
    }
}

/// One vehicle of the benchmark workload, drawn from its own RNG stream.
fn bench_vehicle(
    params: &VehicleParams,
    seed: u64,
    i: u64,
) -> Result<VehicleSetup<AnyTrajectory>, SimError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(i);
    let sampler = WaypointSampler::new([-3.0, -3.0, 0.5], [3.0, 3.0, 2.5], 1.0, 2.0)?;
    let waypoints = sampler.sample(8, None, &mut rng)?;
    // Speeds the Crazyflie can follow (thrust-to-weight 1.95): faster MinSnap through 1–2 m
    // spaced random waypoints asks for more thrust than the rotors have.
    let v_avg = rng.random_range(0.5..=1.5);
    let traj = MinSnap::with_avg_speed(&waypoints, v_avg)?;
    Ok(VehicleSetup {
        state: VehicleState::hover_at(params, waypoints[0]),
        gains: random_gains(&mut rng),
        trajectory: Arc::new(AnyTrajectory::Piecewise(traj.into_polynomial())),
        t0_s: 0.0,
    })
}

/// Builds the workload and times `reps` runs of `steps` steps from the same initial batch.
/// Fails with [`SimError::Invalid`] naming `substeps` when it is 0.
pub fn run_bench(cfg: &BenchConfig) -> Result<BenchReport, SimError> {
    let params = VehicleParams::crazyflie();
    let t = Instant::now();
    let vehicles = (0..cfg.batch as u64)
        .into_par_iter()
        .map(|i| bench_vehicle(&params, cfg.seed, i))
        .collect::<Result<Vec<_>, _>>()?;
    let model = Model::new(params, 0.01, cfg.substeps)?.with_integrator(cfg.integrator);
    let initial = BatchSim::new(model, vehicles);
    let setup_s = t.elapsed().as_secs_f64();
    let mut rates = Vec::with_capacity(cfg.reps);
    let mut crashed = 0;
    for _ in 0..cfg.reps {
        let mut sim = initial.clone();
        let t = Instant::now();
        sim.step(cfg.steps);
        let wall = t.elapsed().as_secs_f64();
        let mut flown = 0u64;
        crashed = 0;
        for i in 0..sim.len() {
            flown += match sim.status(i) {
                VehicleStatus::Flying => cfg.steps,
                VehicleStatus::Crashed { at_step, .. } => {
                    crashed += 1;
                    at_step
                }
            };
        }
        rates.push(flown as f64 / wall);
    }
    Ok(BenchReport {
        config: cfg.clone(),
        threads: rayon::current_num_threads(),
        setup_s,
        rates,
        crashed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(substeps: u32) -> BenchConfig {
        BenchConfig {
            batch: 5,
            integrator: Integrator::default(),
            substeps,
            steps: 3,
            seed: 1,
            reps: 2,
        }
    }

    #[test]
    fn zero_substeps_is_refused_and_a_small_bench_runs() {
        match run_bench(&cfg(0)) {
            Err(SimError::Invalid(e)) => assert_eq!(e.field, "substeps", "{e}"),
            other => panic!("expected SimError::Invalid, got {other:?}"),
        }
        let r = run_bench(&cfg(1)).unwrap();
        assert_eq!(r.rates.len(), 2);
        assert!(r.rates.iter().all(|v| *v > 0.0), "{r}");
    }
}
