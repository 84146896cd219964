//! The crate's error. Settings and inputs outside their limits fail with the shared
//! [`FieldError`] (the field's path and why), wrapped as [`BridgeError::Invalid`] where a
//! function can also fail otherwise.

use taco_core::FieldError;
use taco_gain_loop::GainLoopError;
use taco_sim::SimError;
use taco_sim::traj::TrajError;

use crate::safety::{TrajectoryError, Violation};

#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A setting or input outside its limits.
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// Not a Crazyflie URI (`radio://N/CHANNEL/RATE[/ADDRESS]`, `usb://N`).
    #[error("`{uri}` is not a Crazyflie URI: {why} (e.g. radio://0/80/2M/E7E7E7E7E7)")]
    BadUri { uri: String, why: &'static str },
    /// An external pose datagram of the wrong size.
    #[error("expected 12 or 28 bytes, got {len}")]
    DatagramLength { len: usize },
    /// The reference cannot be built (CSV, minimum snap, time scaling).
    #[error(transparent)]
    Trajectory(#[from] TrajError),
    /// The reference leaves the geofence or needs too much tilt or thrust.
    #[error("trajectory refused: {0}")]
    TrajectoryRefused(#[from] TrajectoryError),
    /// The state at take-off violates a safety limit.
    #[error("not safe to take off: {0}")]
    UnsafeStart(#[source] Violation),
    /// The vehicle moves or is tilted at take-off.
    #[error(
        "the vehicle must rest level before take-off (speed {speed_m_s:.2} m/s, tilt {tilt_deg:.1}°)"
    )]
    NotAtRest { speed_m_s: f64, tilt_deg: f64 },
    /// The simulated vehicle's model.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The gain loop or its gRPC tuner.
    #[error(transparent)]
    GainLoop(#[from] GainLoopError),
    /// No connection to the Crazyflie within the connect timeout.
    #[error("connecting to {uri}: timed out")]
    ConnectTimeout { uri: String },
    /// The software-in-the-loop firmware (building or running it).
    #[error(transparent)]
    Sitl(#[from] crate::sitl::SitlError),
    /// A Crazyflie operation (connecting, a parameter, the log block) failed.
    #[error("{doing}: {source}")]
    Crazyflie {
        doing: String,
        #[source]
        source: crazyflie_lib::Error,
    },
}

impl BridgeError {
    /// The failed Crazyflie operation `doing`.
    pub fn crazyflie(doing: impl Into<String>) -> impl FnOnce(crazyflie_lib::Error) -> Self {
        let doing = doing.into();
        move |source| Self::Crazyflie { doing, source }
    }

    /// The invalid field, where the error is about one.
    pub fn field_error(&self) -> Option<&FieldError> {
        match self {
            Self::Invalid(e) => Some(e),
            _ => None,
        }
    }
}
