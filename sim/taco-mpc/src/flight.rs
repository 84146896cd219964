//! Closed-loop flights of the MPC on the simulator's own vehicle model — the numbers of
//! Table II's MPC row. The plant is `taco_sim::dynamics::Model` exactly as `BatchSim` and
//! `taco-sim fly` build it (dt = 10 ms, [`Model::DEFAULT_SUBSTEPS`], exact first-order rotor
//! lag, rotor drag, clipping of the commands and of the rotor speeds), stepped as a chunk with
//! one live lane; the MPC re-plans at every 10 ms step.
//!
//! Error and crash are defined as in `taco_eval::fly` / `taco_sim::batch`: the position error
//! ‖x_k − r(t_k)‖ is taken at every step k = 0..=K (K = round(duration/dt), t = 0 included);
//! a vehicle crashes when that error exceeds [`CRASH_POS_ERR_M`] (5 m) or its state turns
//! non-finite, and its flight stops there. The crashing row counts when its error is finite, a
//! non-finite one never does, so no mean is NaN.

use rayon::prelude::*;
use taco_sim::batch::CRASH_POS_ERR_M;
use taco_sim::dynamics::{Model, StateX4, VehicleState};
use taco_sim::lanes::{LANES, V};
use taco_sim::params::VehicleParams;
use taco_sim::traj::Trajectory;

use taco_core::FieldError;

use crate::MpcError;
use crate::config::MpcConfig;
use crate::controller::Mpc;

/// The simulator's control period, s.
pub const SIM_DT_S: f64 = 0.01;

/// One closed-loop MPC flight.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcFlight {
    /// Flown (or planned, if crashed) duration, s.
    pub duration_s: f64,
    /// Position error over the recorded steps, m.
    pub mean_err_m: f64,
    pub rms_err_m: f64,
    pub max_err_m: f64,
    /// Error at the last recorded step, m.
    pub final_err_m: f64,
    /// Error > 5 m or a non-finite state before the end.
    pub crashed: bool,
    /// Control steps (MPC solves) taken.
    pub steps: u64,
    /// Steps whose QP failed (the previous input was applied).
    pub qp_failures: u64,
    /// Wall-clock time per control step, ms: mean, median, 99th percentile, maximum.
    pub solve_ms_mean: f64,
    pub solve_ms_p50: f64,
    pub solve_ms_p99: f64,
    pub solve_ms_max: f64,
}

impl MpcFlight {
    /// The flight without its timings (which vary run to run), for determinism checks.
    pub fn without_timings(&self) -> Self {
        Self {
            solve_ms_mean: 0.0,
            solve_ms_p50: 0.0,
            solve_ms_p99: 0.0,
            solve_ms_max: 0.0,
            ..self.clone()
        }
    }
}

/// Nearest-rank percentile of sorted data (0 for none).
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (p / 100.0 * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Flies `traj` for `duration_s` from `start` with the MPC in closed loop on the simulator.
pub fn fly<T: Trajectory + ?Sized>(
    params: &VehicleParams,
    traj: &T,
    duration_s: f64,
    start: &VehicleState,
    cfg: &MpcConfig,
) -> Result<MpcFlight, MpcError> {
    if !(duration_s.is_finite() && duration_s >= 0.0) {
        return Err(MpcError::InvalidFlight(FieldError::new(
            "duration_s",
            format!("must be finite and >= 0, got {duration_s}"),
        )));
    }
    if !start.is_finite() {
        return Err(MpcError::InvalidFlight(FieldError::new(
            "start",
            "the state is not finite",
        )));
    }
    let mut mpc = Mpc::new(params, cfg.clone())?;
    let model = Model::new(params.clone(), SIM_DT_S, Model::DEFAULT_SUBSTEPS)?;
    let dt = model.dt_s;
    let end_step = (duration_s / dt).round() as u64;
    // Lanes 1.. are idle padding hovering at the origin, exactly as in BatchSim.
    let pad = VehicleState::hover_at(params, [0.0; 3]);
    let pad_cmd = params.hover_rotor_speed_rad_s();
    let mut lanes = [pad; LANES];
    lanes[0] = *start;
    let mut sx = StateX4::from_lanes(&lanes);
    let (mut sum, mut sum_sq, mut max, mut last, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0u64);
    let mut crashed = false;
    let mut times_ms = Vec::with_capacity(end_step as usize);
    for k in 0..=end_step {
        let s = sx.lane(0);
        let t = k as f64 * dt;
        let r = traj.eval(t).pos_world_m;
        let err = (0..3)
            .map(|i| (s.pos_world_m[i] - r[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        if !s.is_finite() || !err.is_finite() {
            crashed = true;
            break;
        }
        sum += err;
        sum_sq += err * err;
        max = max.max(err);
        last = err;
        n += 1;
        if err > CRASH_POS_ERR_M {
            crashed = true;
            break;
        }
        if k == end_step {
            break;
        }
        let step = mpc.control(&s, traj, t)?;
        times_ms.push(step.solve_time_s * 1e3);
        let cmd: [V; 4] = std::array::from_fn(|i| {
            let mut l = [pad_cmd; LANES];
            l[0] = step.rotor_cmd_rad_s[i];
            V::new(l)
        });
        sx = model.step(&sx, &cmd);
    }
    let mean_ms = if times_ms.is_empty() {
        0.0
    } else {
        times_ms.iter().sum::<f64>() / times_ms.len() as f64
    };
    let mut sorted = times_ms.clone();
    sorted.sort_by(f64::total_cmp);
    Ok(MpcFlight {
        duration_s,
        mean_err_m: if n > 0 {
            sum / n as f64
        } else {
            CRASH_POS_ERR_M
        },
        rms_err_m: if n > 0 {
            (sum_sq / n as f64).sqrt()
        } else {
            CRASH_POS_ERR_M
        },
        max_err_m: if n > 0 { max } else { CRASH_POS_ERR_M },
        final_err_m: if n > 0 { last } else { CRASH_POS_ERR_M },
        crashed,
        steps: mpc.steps(),
        qp_failures: mpc.qp_failures(),
        solve_ms_mean: mean_ms,
        solve_ms_p50: percentile(&sorted, 50.0),
        solve_ms_p99: percentile(&sorted, 99.0),
        solve_ms_max: sorted.last().copied().unwrap_or(0.0),
    })
}

/// Flies every trajectory over its own duration from hover at its start point (as
/// `taco-sim fly` does), in parallel with rayon. Results come in input order and, apart from
/// the timings, do not depend on the thread count. An infinite trajectory gives an
/// [`MpcError::InvalidFlight`] in its slot.
pub fn fly_many<T: Trajectory>(
    params: &VehicleParams,
    trajs: &[T],
    cfg: &MpcConfig,
) -> Vec<Result<MpcFlight, MpcError>> {
    trajs
        .par_iter()
        .map(|tr| {
            let duration = tr.duration_s().ok_or_else(|| {
                MpcError::InvalidFlight(FieldError::new("trajectory", "has no finite duration"))
            })?;
            let start = VehicleState::hover_at(params, tr.eval(0.0).pos_world_m);
            fly(params, tr, duration, &start, cfg)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::traj::{Hover, MinSnap};

    fn cf() -> VehicleParams {
        VehicleParams::crazyflie()
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 50.0);
        assert_eq!(percentile(&v, 99.0), 99.0);
        assert_eq!(percentile(&v, 100.0), 100.0);
        assert_eq!(percentile(&[], 50.0), 0.0);
        assert_eq!(percentile(&[3.0], 99.0), 3.0);
    }

    #[test]
    fn hover_step_settles() {
        // 0.5 m off in x and 0.3 m low: settles to a few cm within 3 s.
        let p = cf();
        let hover = Hover {
            pos_world_m: [0.0, 0.0, 1.0],
        };
        let start = VehicleState::hover_at(&p, [0.5, 0.0, 0.7]);
        let f = fly(&p, &hover, 3.0, &start, &MpcConfig::paper()).unwrap();
        assert!(!f.crashed, "{f:?}");
        assert_eq!(f.steps, 300);
        assert_eq!(f.qp_failures, 0, "{f:?}");
        assert!(f.final_err_m < 0.03, "{f:?}");
        assert!(
            (f.max_err_m - 0.5831).abs() < 1e-3,
            "starts 0.583 m off: {f:?}"
        );
        assert!(f.mean_err_m < 0.15, "{f:?}");
        assert!(f.solve_ms_mean > 0.0 && f.solve_ms_p50 <= f.solve_ms_p99);
        assert!(f.solve_ms_p99 <= f.solve_ms_max);
    }

    fn minsnap(speed: f64) -> MinSnap {
        let wp = [
            [0.0, 0.0, 1.0],
            [1.0, 0.5, 1.3],
            [1.5, -0.5, 0.8],
            [0.5, -1.2, 1.2],
            [-0.5, -0.5, 1.0],
        ];
        MinSnap::with_avg_speed(&wp, speed).unwrap()
    }

    #[test]
    fn minsnap_is_tracked() {
        let p = cf();
        let tr = minsnap(1.5);
        let d = tr.duration_s().unwrap();
        let start = VehicleState::hover_at(&p, tr.eval(0.0).pos_world_m);
        let f = fly(&p, &tr, d, &start, &MpcConfig::paper()).unwrap();
        assert!(!f.crashed, "{f:?}");
        assert_eq!(f.qp_failures, 0, "{f:?}");
        assert_eq!(f.steps, (d / SIM_DT_S).round() as u64);
        assert!(f.mean_err_m < 0.08, "{f:?}");
        assert!(f.max_err_m < 0.2, "{f:?}");
    }

    #[test]
    fn fly_many_keeps_order_and_matches_fly() {
        let p = cf();
        let trajs = [minsnap(2.0), minsnap(1.0), minsnap(2.5)];
        let cfg = MpcConfig::paper();
        let many = fly_many(&p, &trajs, &cfg);
        assert_eq!(many.len(), 3);
        for (tr, got) in trajs.iter().zip(&many) {
            let start = VehicleState::hover_at(&p, tr.eval(0.0).pos_world_m);
            let one = fly(&p, tr, tr.duration_s().unwrap(), &start, &cfg).unwrap();
            assert_eq!(
                got.as_ref().unwrap().without_timings(),
                one.without_timings()
            );
        }
        // Different speeds, different flights.
        let d: Vec<f64> = many
            .iter()
            .map(|f| f.as_ref().unwrap().duration_s)
            .collect();
        assert!(d[1] > d[0] && d[0] > d[2]);
        // An infinite trajectory is an error in its slot, not a panic.
        let r = fly_many(
            &p,
            &[Hover {
                pos_world_m: [0.0; 3],
            }],
            &cfg,
        );
        match &r[0] {
            Err(MpcError::InvalidFlight(e)) => assert_eq!(e.field, "trajectory", "{e}"),
            other => panic!("expected InvalidFlight, got {other:?}"),
        }
    }

    #[test]
    fn crash_and_bad_inputs_are_reported() {
        let p = cf();
        let hover = Hover {
            pos_world_m: [0.0, 0.0, 1.0],
        };
        // Starting 6 m away is a crash at step 0: the flight stops, the error is finite.
        let far = VehicleState::hover_at(&p, [6.0, 0.0, 1.0]);
        let f = fly(&p, &hover, 1.0, &far, &MpcConfig::paper()).unwrap();
        assert!(
            f.crashed && f.steps == 0 && (f.mean_err_m - 6.0).abs() < 1e-12,
            "{f:?}"
        );
        let mut nan = VehicleState::hover_at(&p, [0.0; 3]);
        nan.vel_world_m_s[0] = f64::NAN;
        let field = |r: Result<MpcFlight, MpcError>| match r {
            Err(e) => e.field_error().map(|f| f.field.clone()),
            Ok(f) => panic!("expected an error, flew {f:?}"),
        };
        assert!(matches!(
            fly(&p, &hover, 1.0, &nan, &MpcConfig::paper()),
            Err(MpcError::InvalidFlight(_))
        ));
        assert_eq!(
            field(fly(&p, &hover, 1.0, &nan, &MpcConfig::paper())).as_deref(),
            Some("start")
        );
        let start = VehicleState::hover_at(&p, [0.0, 0.0, 1.0]);
        let e = fly(&p, &hover, f64::NAN, &start, &MpcConfig::paper()).unwrap_err();
        assert!(matches!(e, MpcError::InvalidFlight(_)), "{e}");
        assert_eq!(
            e.to_string(),
            "invalid flight: duration_s: must be finite and >= 0, got NaN"
        );
        let bad = MpcConfig {
            nodes: 0,
            ..MpcConfig::paper()
        };
        let e = fly(&p, &hover, 1.0, &start, &bad).unwrap_err();
        assert!(matches!(e, MpcError::InvalidConfig(_)), "{e}");
        assert_eq!(e.field_error().unwrap().field, "nodes");
        let mut bad_p = cf();
        bad_p.mass_kg = -1.0;
        let e = fly(&bad_p, &hover, 1.0, &start, &MpcConfig::paper()).unwrap_err();
        assert!(matches!(e, MpcError::InvalidParams(_)), "{e}");
        assert_eq!(e.field_error().unwrap().field, "mass_kg");
    }
}
