//! taco-mpc: the nonlinear MPC baseline of the paper's Table II — the MPC of Torrente,
//! Kaufmann, Föhn & Scaramuzza, "Data-Driven MPC for Quadrotors" (RA-L 2021;
//! `uzh-rpg/data_driven_mpc`, see `shared/docs/peers.md` §1.7) without its learned
//! aerodynamic module, re-implemented on Clarabel for the simulated Crazyflie of `taco-sim`.
//!
//! - 13-state model (p, q, v, ω) with the four rotor thrusts as inputs ([`model`]);
//! - horizon 1 s with 10 multiple-shooting nodes, RK4 per interval, Q = diag(10 ×3, 0.1 ×3,
//!   0.05 ×3, 0.05 ×3), R = 0.1 per motor, no terminal cost ([`config`]);
//! - references from the flat outputs by differential flatness ([`reference`]);
//! - one Gauss–Newton SQP real-time iteration per 10 ms control step, the sparse QP solved by
//!   Clarabel with input bounds from the rotor speed limits ([`qp`], [`controller`]);
//! - closed-loop flights on the simulator's plant with error, crash and solve-time statistics
//!   ([`flight`]).
//!
//! Quaternions are x, y, z, w and `world_from_body` at every boundary, as in `taco-sim`.

pub mod config;
pub mod controller;
pub mod flight;
pub mod model;
pub mod qp;
pub mod reference;

use taco_core::FieldError;
use taco_sim::SimError;

pub use config::MpcConfig;
pub use controller::{Mpc, MpcStep};
pub use flight::{MpcFlight, SIM_DT_S, fly, fly_many};
pub use reference::AttitudeReference;

/// Everything that can go wrong in this crate (a failed QP is not an error: it is counted).
/// The invalid-value variants carry a [`FieldError`] naming the field (`nodes`, `mass_kg`,
/// `duration_s`, ...).
#[derive(Debug, thiserror::Error)]
pub enum MpcError {
    #[error("invalid MPC config: {0}")]
    InvalidConfig(#[source] FieldError),
    #[error("invalid vehicle parameters: {0}")]
    InvalidParams(#[source] FieldError),
    #[error("the vehicle state or the time is not finite")]
    NonFiniteState,
    #[error("invalid flight: {0}")]
    InvalidFlight(#[source] FieldError),
    /// The simulator refused the plant model of a flight.
    #[error("plant model: {0}")]
    Plant(#[from] SimError),
}

impl MpcError {
    /// The invalid field, where the error is about one.
    pub fn field_error(&self) -> Option<&FieldError> {
        match self {
            Self::InvalidConfig(e) | Self::InvalidParams(e) | Self::InvalidFlight(e) => Some(e),
            Self::Plant(e) => e.field_error(),
            Self::NonFiniteState => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_field_and_wrap_the_simulator() {
        let e = MpcError::from(SimError::from(FieldError::new("dt_s", "must be > 0")));
        assert!(matches!(e, MpcError::Plant(SimError::Invalid(_))));
        assert_eq!(e.to_string(), "plant model: dt_s: must be > 0");
        assert_eq!(e.field_error().unwrap().field, "dt_s");
        assert!(
            MpcError::from(SimError::SingularAllocation)
                .field_error()
                .is_none()
        );
        assert!(MpcError::NonFiniteState.field_error().is_none());
        let c = MpcError::InvalidConfig(FieldError::new("nodes", "must be in 1..=200, got 0"));
        assert_eq!(
            c.to_string(),
            "invalid MPC config: nodes: must be in 1..=200, got 0"
        );
        assert!(std::error::Error::source(&c).is_some());
    }
}
