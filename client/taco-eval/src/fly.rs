//! Simulated flights: N Crazyflies in one [`BatchSim`], stepped in lockstep, with fixed gains
//! or gains scheduled through a [`GainLoop`]; per-vehicle tracking error.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use taco_core::Gains;
use taco_sim::batch::{BatchSim, VehicleSetup, VehicleStatus};
use taco_sim::dynamics::{Model, VehicleState};
use taco_sim::params::VehicleParams;
use taco_sim::scenario::TraceRow;
use taco_sim::traj::{AnyTrajectory, Trajectory};

use taco_gain_loop::gain_loop::{Fleet, GainChange, GainLoop};
use taco_gain_loop::scheduler::SchedulerStats;
use taco_gain_loop::stats::Summary;
use taco_gain_loop::tuner::{Snapshot, Tuner};

/// The simulated-vehicle adapter: vehicles of a [`BatchSim`], each active until the end of its
/// trajectory or a crash.
pub struct SimFleet {
    sim: BatchSim<AnyTrajectory>,
    end_step: Vec<u64>,
    /// The simulated airframe when it is not the default (sent with every request).
    airframe: Option<taco_core::Airframe>,
}

impl SimFleet {
    pub fn new(sim: BatchSim<AnyTrajectory>, end_step: Vec<u64>) -> Self {
        assert_eq!(sim.len(), end_step.len());
        let airframe = sim
            .model()
            .params
            .airframe()
            .filter(|a| *a != taco_core::airframe::DEFAULT);
        Self {
            sim,
            end_step,
            airframe,
        }
    }

    pub fn sim(&self) -> &BatchSim<AnyTrajectory> {
        &self.sim
    }

    pub fn sim_mut(&mut self) -> &mut BatchSim<AnyTrajectory> {
        &mut self.sim
    }
}

impl Fleet for SimFleet {
    fn len(&self) -> usize {
        self.sim.len()
    }

    fn is_active(&self, i: usize) -> bool {
        self.sim.status(i) == VehicleStatus::Flying && self.sim.steps_taken() < self.end_step[i]
    }

    fn observe(&self, i: usize) -> Snapshot {
        Snapshot::new(
            &self.sim.state(i),
            &**self.sim.trajectory(i),
            self.sim.vehicle_time_s(i),
        )
    }

    fn apply_gains(&mut self, i: usize, gains: &Gains) {
        self.sim.set_gains(i, gains);
    }

    fn airframe(&self, _i: usize) -> Option<taco_core::Airframe> {
        self.airframe
    }
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct FlySpec {
    /// One trajectory per vehicle; each starts in hover at its trajectory's start.
    pub trajectories: Vec<Arc<AnyTrajectory>>,
    pub params: VehicleParams,
    /// The gains flown (without a tuner) or flown until the first reply.
    pub gains: Gains,
    pub record_traces: bool,
    /// Realtime pacing: simulated seconds per wall-clock second (`None`: as fast as possible).
    pub realtime_speed: Option<f64>,
}

/// One vehicle's flight.
#[derive(Debug, Clone, Serialize)]
pub struct VehicleReport {
    pub vehicle: usize,
    pub duration_s: f64,
    /// Position error |x − τ| over the rows (one per 10 ms step, including t = 0), m.
    pub mean_err_m: f64,
    pub rms_err_m: f64,
    pub max_err_m: f64,
    /// Error > 5 m or a non-finite state before the end of the trajectory.
    pub crashed: bool,
    /// The gain loop's counters (`None` without a tuner).
    pub loop_stats: Option<SchedulerStats>,
    /// Round-trip times of the applied replies, ms.
    pub latency_ms: Option<Summary>,
    #[serde(skip)]
    pub trace: Vec<TraceRow>,
}

/// Every vehicle's flight plus the gain changes.
#[derive(Debug, Clone, Serialize)]
pub struct FlyOutcome {
    pub vehicles: Vec<VehicleReport>,
    pub gain_changes: Vec<GainChange>,
    pub wall_s: f64,
}

#[derive(Default)]
struct ErrAcc {
    sum: f64,
    sum_sq: f64,
    max: f64,
    n: u64,
    done: bool,
    crashed: bool,
}

impl ErrAcc {
    fn add(&mut self, e: f64) {
        self.sum += e;
        self.sum_sq += e * e;
        self.max = self.max.max(e);
        self.n += 1;
    }
}

fn row(sim: &BatchSim<AnyTrajectory>, i: usize) -> TraceRow {
    let r = sim.reference(i);
    TraceRow {
        t_s: sim.time_s(),
        state: sim.state(i),
        ref_pos_world_m: r.pos_world_m,
        ref_vel_world_m_s: r.vel_world_m_s,
    }
}

fn err(r: &TraceRow) -> f64 {
    (0..3)
        .map(|k| (r.state.pos_world_m[k] - r.ref_pos_world_m[k]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Flies `spec`; with a loop, its `poll` runs after every step (and at t = 0).
pub fn fly<T: Tuner>(spec: &FlySpec, gain_loop: Option<&mut GainLoop<T>>) -> FlyOutcome {
    let Some(l) = gain_loop else {
        return fly_with(spec, |_, _| {});
    };
    let mut out = fly_with(spec, |fleet, now_s| l.poll(fleet, now_s));
    for v in &mut out.vehicles {
        v.loop_stats = Some(*l.stats(v.vehicle));
        v.latency_ms = Summary::of(l.latencies_ms(v.vehicle));
    }
    out.gain_changes = l.gain_changes().to_vec();
    out
}

/// Flies `spec` with `hook(fleet, now_s)` called at t = 0 and after every step: the one place
/// where flights are stepped and scored, whatever picks the gains (the gain loop, an oracle).
pub fn fly_with(spec: &FlySpec, mut hook: impl FnMut(&mut SimFleet, f64)) -> FlyOutcome {
    let n = spec.trajectories.len();
    let model = Model::new(spec.params.clone(), 0.01, Model::DEFAULT_SUBSTEPS)
        .expect("dt 0.01 s and the default substeps are valid");
    let dt = model.dt_s;
    let durations: Vec<f64> = spec
        .trajectories
        .iter()
        .map(|t| t.duration_s().expect("flown trajectories are finite"))
        .collect();
    let end_step: Vec<u64> = durations.iter().map(|d| (d / dt).round() as u64).collect();
    let setups = spec
        .trajectories
        .iter()
        .map(|t| VehicleSetup {
            state: VehicleState::hover_at(&spec.params, t.eval(0.0).pos_world_m),
            gains: spec.gains,
            trajectory: t.clone(),
            t0_s: 0.0,
        })
        .collect();
    let mut fleet = SimFleet::new(BatchSim::new(model, setups), end_step.clone());
    let mut acc: Vec<ErrAcc> = (0..n).map(|_| ErrAcc::default()).collect();
    let mut traces: Vec<Vec<TraceRow>> = vec![Vec::new(); n];
    let record = |fleet: &SimFleet, i: usize, acc: &mut ErrAcc, trace: &mut Vec<TraceRow>| {
        let r = row(fleet.sim(), i);
        acc.add(err(&r));
        if spec.record_traces {
            trace.push(r);
        }
    };
    for i in 0..n {
        record(&fleet, i, &mut acc[i], &mut traces[i]);
        acc[i].done = end_step[i] == 0;
    }
    let wall0 = Instant::now();
    hook(&mut fleet, 0.0);
    let last = end_step.iter().copied().max().unwrap_or(0);
    for k in 1..=last {
        if let Some(speed) = spec.realtime_speed {
            let at = Duration::from_secs_f64(k as f64 * dt / speed);
            if let Some(wait) = at.checked_sub(wall0.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        fleet.sim_mut().step(1);
        for i in 0..n {
            let a = &mut acc[i];
            if a.done {
                continue;
            }
            if fleet.sim().status(i) != VehicleStatus::Flying {
                a.done = true;
                a.crashed = true;
                continue;
            }
            record(&fleet, i, a, &mut traces[i]);
            a.done = k >= end_step[i];
        }
        let now = fleet.sim().time_s();
        hook(&mut fleet, now);
        if acc.iter().all(|a| a.done) {
            break;
        }
    }
    let wall_s = wall0.elapsed().as_secs_f64();
    let vehicles = acc
        .into_iter()
        .zip(traces)
        .enumerate()
        .map(|(i, (a, trace))| VehicleReport {
            vehicle: i,
            duration_s: durations[i],
            mean_err_m: a.sum / a.n as f64,
            rms_err_m: (a.sum_sq / a.n as f64).sqrt(),
            max_err_m: a.max,
            crashed: a.crashed,
            loop_stats: None,
            latency_ms: None,
            trace,
        })
        .collect();
    FlyOutcome {
        vehicles,
        gain_changes: Vec::new(),
        wall_s,
    }
}

impl VehicleReport {
    /// `tracking error: mean … m, rms … m, max … m` (the single-vehicle line of `taco-sim fly`).
    pub fn error_text(&self) -> String {
        format!(
            "tracking error: mean {:.4} m, rms {:.4} m, max {:.4} m{}",
            self.mean_err_m,
            self.rms_err_m,
            self.max_err_m,
            if self.crashed {
                " — CRASHED (position error > 5 m or non-finite state)"
            } else {
                ""
            }
        )
    }

    /// The gain loop's counters in one line (empty without a loop).
    pub fn loop_text(&self) -> String {
        let Some(s) = self.loop_stats else {
            return String::new();
        };
        let mut t = format!(
            "requests {}, applied {}, misses {} (late {}, unreachable {}, overloaded {}, rejected {}, skipped {}), late replies ignored {}, fallbacks to nominal {}",
            s.requests,
            s.replies,
            s.misses(),
            s.late,
            s.unreachable,
            s.overloaded,
            s.rejected,
            s.skipped,
            s.late_replies_ignored,
            s.fallbacks
        );
        if let Some(l) = self.latency_ms {
            t += &format!(", latency p50 {:.2} ms, max {:.2} ms", l.p50, l.max);
        }
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::scenario::rollout_trace;
    use taco_sim::traj::MinSnap;

    struct Never;
    impl Tuner for Never {
        async fn tune(
            &self,
            _: taco_gain_loop::tuner::TuneRequest,
        ) -> Result<taco_gain_loop::tuner::TuneReply, taco_gain_loop::tuner::TuneError> {
            unreachable!()
        }
    }

    #[test]
    fn fixed_gains_match_the_single_vehicle_rollout() {
        let ms = MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.5]], 1.2)
            .unwrap();
        let traj = Arc::new(AnyTrajectory::from(ms));
        let params = VehicleParams::crazyflie();
        let spec = FlySpec {
            trajectories: vec![traj.clone(); 5],
            params: params.clone(),
            gains: Gains::NOMINAL,
            record_traces: true,
            realtime_speed: None,
        };
        let out = fly::<Never>(&spec, None);
        let model = Model::new(params.clone(), 0.01, Model::DEFAULT_SUBSTEPS).unwrap();
        let steps = (traj.duration_s().unwrap() / 0.01).round() as u64;
        let rows = rollout_trace(
            model,
            VehicleState::hover_at(&params, traj.eval(0.0).pos_world_m),
            Gains::NOMINAL,
            traj.clone(),
            steps,
        );
        let errs: Vec<f64> = rows.iter().map(err).collect();
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        for v in &out.vehicles {
            assert_eq!(v.trace.len(), rows.len());
            assert_eq!(v.mean_err_m, mean);
            assert!(!v.crashed);
            assert!(v.loop_stats.is_none());
        }
        assert_eq!(
            out.vehicles[3].trace.last().unwrap().state,
            rows.last().unwrap().state
        );
    }
}
