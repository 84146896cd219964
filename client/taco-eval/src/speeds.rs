//! `taco-sim eval speeds`: Tables I and III of the TACO paper — one path flown at four speeds
//! (Slow, Med, Fast, X-Fast), gains tuned for each speed and tested on every speed. Shows that
//! good gains depend on the trajectory: the diagonal (tuned for the speed flown) should win.
//!
//! - Table I: one static gain set per speed from Oracle (Static) (CMA-ES on the true
//!   simulator, [`crate::oracle`]), flown on all four, plus the nominal gains.
//! - Table III: the gain schedule TACO (Full) chose while flying each speed (the gain loop
//!   every 0.5 s, lockstep, replies applied `latency_ms` after their request), replayed on all
//!   four by *phase*: a change at time t on a trajectory of duration T is applied at
//!   t/T · T′ on one of duration T′ (the paths are identical, only time is scaled). The
//!   diagonal therefore is TACO's own flight.
//!
//! The path: a closed MinSnap loop through five waypoints inside the datasets' box, flown from
//! hover at the first waypoint at average speeds 1, 1.75, 2.5 and 3.25 m/s.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use taco_core::{FieldError, Gains};
use taco_sim::params::VehicleParams;
use taco_sim::traj::{AnyTrajectory, MinSnap, Trajectory};

use crate::error::{EvalError, UnderField, check_latency_ms};
use crate::eval::{CRASH_ERROR_M, TimedTuner};
use crate::fly::{FlySpec, SimFleet, VehicleReport, fly, fly_with};
use crate::oracle::{self, OracleConfig};
use taco_gain_loop::gain_loop::{Fleet, GainChange, GainLoop, Pacing};
use taco_gain_loop::grpc::GrpcTuner;
use taco_gain_loop::scheduler::SchedulerConfig;

/// The loop's waypoints, m.
pub const WAYPOINTS: [[f64; 3]; 5] = [
    [-1.5, -1.5, 1.0],
    [1.5, -1.0, 1.5],
    [1.0, 1.5, 1.0],
    [-1.0, 1.0, 2.0],
    [-1.5, -1.5, 1.0],
];
/// Slow, Med, Fast, X-Fast average speeds, m/s.
pub const SPEEDS_M_S: [f64; 4] = [1.0, 1.75, 2.5, 3.25];
pub const SPEED_NAMES: [&str; 4] = ["Slow", "Med", "Fast", "X-Fast"];

/// The four trajectories.
pub fn trajectories() -> Result<Vec<Arc<AnyTrajectory>>, EvalError> {
    SPEEDS_M_S
        .iter()
        .map(|&v| {
            MinSnap::with_avg_speed(&WAYPOINTS, v)
                .map(|m| Arc::new(AnyTrajectory::from(m)))
                .map_err(|e| EvalError::trajectory(format!("the loop at {v} m/s"), e))
        })
        .collect()
}

/// What to run.
#[derive(Debug, Clone, Serialize)]
pub struct SpeedsConfig {
    pub oracle: OracleConfig,
    pub latency_ms: u32,
    #[serde(skip)]
    pub scheduler: SchedulerConfig,
}

impl SpeedsConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        self.oracle.validate().map_err(|e| e.under("oracle"))?;
        check_latency_ms("latency_ms", self.latency_ms)?;
        self.scheduler
            .validate()
            .map_err(|e| e.under_field("scheduler"))
    }
}

/// One flight of the tables.
#[derive(Debug, Clone, Serialize)]
pub struct Entry {
    /// The speed the gains were tuned for (`None`: nominal).
    pub tuned_for: Option<usize>,
    pub flown_on: usize,
    pub mean_err_m: f64,
    pub crashed: bool,
}

/// Tables I and III.
#[derive(Debug, Clone, Serialize)]
pub struct SpeedsReport {
    pub config: SpeedsConfig,
    pub durations_s: Vec<f64>,
    pub static_gains: Vec<[f64; 8]>,
    pub table1: Vec<Entry>,
    pub taco_schedules: Vec<Vec<GainChange>>,
    pub table3: Vec<Entry>,
    pub oracle_s: f64,
    pub taco_s: f64,
}

fn entry(tuned_for: Option<usize>, flown_on: usize, v: &VehicleReport) -> Entry {
    Entry {
        tuned_for,
        flown_on,
        mean_err_m: v.mean_err_m,
        crashed: v.crashed || !v.mean_err_m.is_finite() || v.mean_err_m > CRASH_ERROR_M,
    }
}

fn spec(t: &Arc<AnyTrajectory>, params: &VehicleParams, gains: Gains) -> FlySpec {
    FlySpec {
        trajectories: vec![t.clone()],
        params: params.clone(),
        gains,
        record_traces: false,
        realtime_speed: None,
    }
}

/// Flies `t` with the schedule `changes` (recorded on a trajectory of `from_s` seconds),
/// replayed by phase.
fn replay(
    t: &Arc<AnyTrajectory>,
    params: &VehicleParams,
    changes: &[GainChange],
    from_s: f64,
) -> VehicleReport {
    let to_s = t.duration_s().expect("finite");
    let mut next = 0;
    fly_with(
        &spec(t, params, Gains::NOMINAL),
        |fleet: &mut SimFleet, now_s| {
            while next < changes.len() && changes[next].t_s / from_s * to_s <= now_s + 1e-9 {
                fleet.apply_gains(0, &Gains::from_array(changes[next].gains));
                next += 1;
            }
        },
    )
    .vehicles
    .remove(0)
}

/// Runs both tables against the Full-model server at `url`.
pub fn run_speeds(cfg: &SpeedsConfig, url: &str) -> Result<SpeedsReport, EvalError> {
    cfg.validate()?;
    let params = VehicleParams::crazyflie();
    let trajs = trajectories()?;
    let durations_s: Vec<f64> = trajs
        .iter()
        .map(|t| t.duration_s().expect("finite"))
        .collect();

    let t0 = Instant::now();
    let best = oracle::static_gains(&trajs, &params, &cfg.oracle)?;
    let oracle_s = t0.elapsed().as_secs_f64();
    let mut table1 = Vec::new();
    for (j, t) in trajs.iter().enumerate() {
        let v = fly_with(&spec(t, &params, Gains::NOMINAL), |_, _| {})
            .vehicles
            .remove(0);
        table1.push(entry(None, j, &v));
    }
    for (i, o) in best.iter().enumerate() {
        for (j, t) in trajs.iter().enumerate() {
            let v = fly_with(&spec(t, &params, o.gains), |_, _| {})
                .vehicles
                .remove(0);
            table1.push(entry(Some(i), j, &v));
        }
    }

    let t1 = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(EvalError::Runtime)?;
    let tuner = {
        let _guard = rt.enter();
        let pad = Duration::from_millis(u64::from(cfg.latency_ms));
        Arc::new(TimedTuner::new(
            GrpcTuner::connect_lazy(url, Duration::from_secs(2)).map_err(EvalError::gain_loop)?,
            pad,
        ))
    };
    let mut schedules = Vec::new();
    for (i, t) in trajs.iter().enumerate() {
        let mut gl = GainLoop::new(
            tuner.clone(),
            rt.handle().clone(),
            Pacing::Lockstep,
            &cfg.scheduler,
            vec![format!("speed-{i}")],
            &[Gains::NOMINAL],
            0.0,
        )
        .map_err(EvalError::gain_loop)?
        .with_modelled_latency(Duration::from_millis(u64::from(cfg.latency_ms)));
        let out = fly(&spec(t, &params, Gains::NOMINAL), Some(&mut gl));
        schedules.push(out.gain_changes);
    }
    let taco_s = t1.elapsed().as_secs_f64();
    let mut table3 = Vec::new();
    for (i, sched) in schedules.iter().enumerate() {
        for (j, t) in trajs.iter().enumerate() {
            let v = replay(t, &params, sched, durations_s[i]);
            table3.push(entry(Some(i), j, &v));
        }
    }
    Ok(SpeedsReport {
        config: cfg.clone(),
        durations_s,
        static_gains: best.iter().map(|o| o.gains.to_array()).collect(),
        table1,
        taco_schedules: schedules,
        table3,
        oracle_s,
        taco_s,
    })
}

impl SpeedsReport {
    fn table(&self, entries: &[Entry], row_title: &str, with_nominal: bool) -> String {
        let mut s = format!("| {row_title} |");
        for (k, name) in SPEED_NAMES.iter().enumerate() {
            s += &format!(
                " {name} ({:.2} m/s, {:.1} s) |",
                SPEEDS_M_S[k], self.durations_s[k]
            );
        }
        s += "\n|---|";
        s += &"---|".repeat(SPEED_NAMES.len());
        s += "\n";
        let mut rows: Vec<Option<usize>> = (0..SPEED_NAMES.len()).map(Some).collect();
        if with_nominal {
            rows.insert(0, None);
        }
        for r in rows {
            s += &format!(
                "| {} |",
                r.map_or("Nominal".to_string(), |i| SPEED_NAMES[i].to_string())
            );
            let mine: Vec<&Entry> = entries.iter().filter(|e| e.tuned_for == r).collect();
            let best_j = |j: usize| {
                let col: Vec<f64> = entries
                    .iter()
                    .filter(|e| e.flown_on == j && !e.crashed)
                    .map(|e| e.mean_err_m)
                    .collect();
                col.into_iter().fold(f64::INFINITY, f64::min)
            };
            for e in mine {
                if e.crashed {
                    s += " crash |";
                } else if e.mean_err_m == best_j(e.flown_on) {
                    s += &format!(" **{:.3}** |", e.mean_err_m);
                } else {
                    s += &format!(" {:.3} |", e.mean_err_m);
                }
            }
            s += "\n";
        }
        s
    }

    /// Table I (rows: gains tuned by Oracle (Static) for a speed; columns: speed flown).
    pub fn table1_markdown(&self) -> String {
        self.table(&self.table1, "Gains tuned for ↓ / flown on →", true)
    }

    /// Table III (rows: the TACO schedule recorded at a speed; columns: speed flown).
    pub fn table3_markdown(&self) -> String {
        self.table(&self.table3, "TACO schedule from ↓ / flown on →", false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::peak_acc;
    use taco_gain_loop::scheduler::GainSource;

    #[test]
    fn the_four_speeds_share_one_path_and_stay_flyable() {
        let t = trajectories().unwrap();
        let d: Vec<f64> = t.iter().map(|t| t.duration_s().unwrap()).collect();
        for k in 1..4 {
            // Same path, time scaled by the speed ratio.
            let r = SPEEDS_M_S[k] / SPEEDS_M_S[0];
            assert!((d[0] / d[k] - r).abs() < 1e-9 * r, "{d:?}");
            for s in 0..=20 {
                let a = t[0].eval(d[0] * s as f64 / 20.0).pos_world_m;
                let b = t[k].eval(d[k] * s as f64 / 20.0).pos_world_m;
                for ax in 0..3 {
                    assert!((a[ax] - b[ax]).abs() < 1e-6, "speed {k} phase {s}");
                }
            }
        }
        assert!(peak_acc(&t[3], d[3]) <= crate::eval::MAX_REF_ACC_M_S2);
    }

    #[test]
    fn replay_by_phase_scales_change_times() {
        let t = trajectories().unwrap();
        let params = VehicleParams::crazyflie();
        let d: Vec<f64> = t.iter().map(|t| t.duration_s().unwrap()).collect();
        let g = [9.0, 9.0, 18.0, 5.0, 5.0, 10.0, 500.0, 45.0];
        let changes = [GainChange {
            t_s: d[0] / 2.0,
            vehicle: 0,
            gains: g,
            source: GainSource::Tuned,
        }];
        // Replayed on the same trajectory it equals switching at d/2 by hand.
        let a = replay(&t[3], &params, &changes, d[0]);
        let mut done = false;
        let b = fly_with(
            &spec(&t[3], &params, Gains::NOMINAL),
            |f: &mut SimFleet, now_s| {
                if !done && now_s >= d[3] / 2.0 - 1e-9 {
                    f.apply_gains(0, &Gains::from_array(g));
                    done = true;
                }
            },
        );
        assert_eq!(a.mean_err_m, b.vehicles[0].mean_err_m);
        let nominal = fly_with(&spec(&t[3], &params, Gains::NOMINAL), |_, _| {});
        assert_ne!(a.mean_err_m, nominal.vehicles[0].mean_err_m);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let ok = SpeedsConfig {
            oracle: OracleConfig::static_default(0),
            latency_ms: 50,
            scheduler: SchedulerConfig::default(),
        };
        assert!(ok.validate().is_ok());
        let e = SpeedsConfig {
            latency_ms: 5,
            ..ok.clone()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "latency_ms");
        let mut c = ok;
        c.oracle.population = 1;
        assert_eq!(c.validate().unwrap_err().field, "oracle.population");
        assert!(matches!(
            run_speeds(&c, "http://127.0.0.1:1"),
            Err(EvalError::Config(_))
        ));
    }
}
