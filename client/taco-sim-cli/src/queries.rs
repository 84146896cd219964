//! Realistic gain requests for load and latency tests: trajectories of the training
//! distribution (`taco-sim datagen`'s mix of MinSnap, per-segment MinSnap, random polynomials
//! and ZigZag), flown with the nominal gains, one [`Snapshot`] every replanning period.

use std::sync::Arc;

use taco_core::Gains;
use taco_sim::batch::{BatchSim, VehicleSetup, VehicleStatus};
use taco_sim::datagen::{DatagenConfig, group_trajectory};
use taco_sim::dynamics::{Model, VehicleState};
use taco_sim::traj::Trajectory;

use taco_gain_loop::tuner::Snapshot;

/// Snapshots of `trajectories` flights, each a sequence in time order.
#[derive(Debug, Clone)]
pub struct QueryPool {
    pub flights: Vec<Vec<Snapshot>>,
}

impl QueryPool {
    /// Flies trajectory groups 0..`trajectories` of dataset seed `seed` and keeps a snapshot
    /// every `period_s` while each vehicle flies its trajectory.
    pub fn build(seed: u64, trajectories: usize, period_s: f64) -> Result<Self, String> {
        if trajectories == 0 || !(period_s.is_finite() && period_s > 0.0) {
            return Err("need >= 1 trajectory and a period > 0".into());
        }
        let cfg = DatagenConfig {
            seed,
            ..Default::default()
        };
        let model = Model::new(cfg.vehicle.clone(), cfg.dt_s, Model::DEFAULT_SUBSTEPS)
            .map_err(|e| e.to_string())?;
        let mut setups = Vec::with_capacity(trajectories);
        let mut durations = Vec::with_capacity(trajectories);
        for g in 0..trajectories as u64 {
            let (_, traj) = group_trajectory(&cfg, g).map_err(|e| e.to_string())?;
            durations.push(traj.duration_s().unwrap_or(10.0));
            setups.push(VehicleSetup {
                state: VehicleState::hover_at(&cfg.vehicle, traj.eval(0.0).pos_world_m),
                gains: Gains::NOMINAL,
                trajectory: Arc::new(traj),
                t0_s: 0.0,
            });
        }
        let mut sim = BatchSim::new(model, setups);
        let every = ((period_s / cfg.dt_s).round() as u64).max(1);
        let last = durations.iter().fold(0.0f64, |a, b| a.max(*b));
        let steps = (last / cfg.dt_s).ceil() as u64;
        let mut flights = vec![Vec::new(); trajectories];
        let mut k = 0;
        loop {
            for (i, f) in flights.iter_mut().enumerate() {
                let t = sim.vehicle_time_s(i);
                if sim.status(i) == VehicleStatus::Flying && t < durations[i] {
                    f.push(Snapshot::new(&sim.state(i), &**sim.trajectory(i), t));
                }
            }
            if k >= steps {
                break;
            }
            sim.step(every);
            k += every;
        }
        flights.retain(|f| !f.is_empty());
        if flights.is_empty() {
            return Err("every flight crashed at once".into());
        }
        Ok(Self { flights })
    }

    /// The `k`-th request of virtual vehicle `v`: vehicles take the flights in turn, starting
    /// at different points along them, and replay them in a loop.
    pub fn get(&self, v: usize, k: u64) -> &Snapshot {
        let f = &self.flights[v % self.flights.len()];
        let start = (v / self.flights.len()).wrapping_mul(7);
        &f[(start + k as usize) % f.len()]
    }

    /// Snapshots in the pool (tests).
    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.flights.iter().map(Vec::len).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshots_are_varied_and_valid() {
        let p = QueryPool::build(1, 12, 0.5).unwrap();
        assert!(p.flights.len() >= 10);
        assert!(p.len() > 50);
        let speeds: Vec<f64> = p
            .flights
            .iter()
            .flatten()
            .map(|s| s.vel_world_m_s.iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect();
        let max = speeds.iter().cloned().fold(0.0, f64::max);
        assert!(max > 0.8, "max speed {max}");
        for s in p.flights.iter().flatten() {
            let n: f64 = s.quat_xyzw.iter().map(|c| c * c).sum();
            assert!((n - 1.0).abs() < 1e-6);
            assert!(s.lookahead_m.iter().flatten().all(|v| v.is_finite()));
        }
        // Different vehicles on the same flight start at different points.
        let n = p.flights.len();
        assert_ne!(p.get(0, 0), p.get(n, 0));
        assert_eq!(p.get(3, 0), &p.flights[3][0]);
    }
}
