//! What the loop asks a tuner, and the small trait every tuner implements (the gRPC adapter in
//! [`crate::grpc`], fakes in tests).

use std::future::Future;
use std::time::Duration;

use taco_core::Gains;
use taco_core::layout::{LOOKAHEAD_DT_S, Lookahead};
use taco_sim::dynamics::VehicleState;
use taco_sim::traj::Trajectory;

use crate::scheduler::Failure;

/// A vehicle's state and upcoming reference at one instant: everything a gain request carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    pub pos_world_m: [f64; 3],
    pub vel_world_m_s: [f64; 3],
    /// world_from_body, x y z w.
    pub quat_xyzw: [f64; 4],
    pub omega_body_rad_s: [f64; 3],
    /// τ̄: τ(t + k·0.05 s) − x(t), k = 0..=20, world frame, m.
    pub lookahead_m: Lookahead,
}

impl Snapshot {
    /// The snapshot of a vehicle in `state` following `traj` at trajectory time `t_s`.
    pub fn new(state: &VehicleState, traj: &impl Trajectory, t_s: f64) -> Self {
        let x = state.pos_world_m;
        Self {
            pos_world_m: x,
            vel_world_m_s: state.vel_world_m_s,
            quat_xyzw: state.quat_xyzw,
            omega_body_rad_s: state.omega_body_rad_s,
            lookahead_m: std::array::from_fn(|k| {
                let p = traj.eval(t_s + k as f64 * LOOKAHEAD_DT_S).pos_world_m;
                std::array::from_fn(|a| p[a] - x[a])
            }),
        }
    }
}

/// One gain request.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneRequest {
    pub vehicle_id: String,
    pub snapshot: Snapshot,
    /// The gains the vehicle flies now (the server's cascade search starts from them).
    pub current_gains: Option<Gains>,
    /// The tuner must give up after this long (the reply would be ignored anyway).
    pub timeout: Duration,
    /// The vehicle's airframe when it is not the Crazyflie 2.0 (issue 16; [`Fleet::airframe`]).
    ///
    /// [`Fleet::airframe`]: crate::gain_loop::Fleet::airframe
    pub airframe: Option<taco_core::Airframe>,
}

/// A tuner's answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TuneReply {
    pub gains: Gains,
    pub predicted_cost: f64,
    /// The server's compute time, ms (0 when unknown).
    pub server_compute_ms: f64,
}

/// A failed request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{failure:?}: {message}")]
pub struct TuneError {
    pub failure: Failure,
    pub message: String,
}

impl TuneError {
    pub fn new(failure: Failure, message: impl Into<String>) -> Self {
        Self {
            failure,
            message: message.into(),
        }
    }
}

/// Something that picks gains for a vehicle. Implementations must return within the request's
/// timeout (give up with [`Failure::Timeout`]).
pub trait Tuner: Send + Sync + 'static {
    fn tune(
        &self,
        request: TuneRequest,
    ) -> impl Future<Output = Result<TuneReply, TuneError>> + Send;
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_core::LOOKAHEAD_POINTS;
    use taco_sim::datagen::DatagenConfig;
    use taco_sim::params::VehicleParams;
    use taco_sim::traj::{AnyTrajectory, MinSnap};

    #[test]
    fn lookahead_matches_the_dataset_definition() {
        assert_eq!(DatagenConfig::default().lookahead_dt_s, LOOKAHEAD_DT_S);
        let ms = MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.0, 0.5, 1.2], [2.0, 0.0, 1.0]], 1.0)
            .unwrap();
        let traj = AnyTrajectory::from(ms);
        let mut st = VehicleState::hover_at(&VehicleParams::crazyflie(), [0.1, -0.1, 1.05]);
        st.vel_world_m_s = [0.3, 0.0, 0.0];
        let s = Snapshot::new(&st, &traj, 0.7);
        let want = taco_sim::datagen::lookahead(&traj, 0.7, LOOKAHEAD_DT_S, st.pos_world_m);
        for k in 0..LOOKAHEAD_POINTS {
            for a in 0..3 {
                assert!((s.lookahead_m[k][a] - f64::from(want[3 * k + a])).abs() < 1e-6);
            }
        }
        assert_eq!(s.vel_world_m_s, [0.3, 0.0, 0.0]);
    }
}
