//! taco-sim: a batched quadrotor simulator faithful to RotorPy (Crazyflie 2.0), the geometric
//! SE(3) controller, reference trajectories and the TACO performance measures.
pub mod airframes;
pub mod batch;
pub mod bench;
pub mod control;
pub mod datagen;
pub mod dataset;
pub mod dynamics;
pub mod error;
pub mod lanes;
pub mod measures;
pub mod params;
pub mod scenario;
pub mod traj;

pub use error::{FieldError, SimError};
