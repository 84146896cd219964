//! taco-crazyflie: flies a Crazyflie 2.x with the simulator's geometric position loop and TACO
//! gains from the shared gain-scheduling loop (`taco_gain_loop::gain_loop`), against a real
//! vehicle over Bitcraze's `crazyflie-lib` or a simulated one.
//!
//! ```text
//! error        BridgeError: the crate's error (validation fails with taco_core::FieldError)
//! bridge       gain loop over gRPC + the control thread (shared by the CLI and tests)
//! units        every unit and sign convention of the wire (thrust map, degrees, log formats)
//! vehicle      the Vehicle trait: latest estimate + age, RPYT setpoints, arm, stop, e-stop
//! crazyflie    CrazyflieVehicle: crazyflie-lib, log block, commander, params off the loop
//! sim_vehicle  SimVehicle: taco_sim Model + emulated firmware + emulated link
//! firmware     the emulated RPYT decoder, watchdog, supervisor and PID cascade
//! position     the geometric position loop → roll, pitch, yaw rate, thrust
//! safety       geofence, tilt, stale state, trajectory checks
//! plan         take-off, hold, track, hold, land; abort landing
//! mission      the mission state machine and the 100 Hz driver with the gain loop
//! clock        wall clock (real time) and virtual clock (simulation)
//! trajectory   CSV loading and generated figure-8 / circle
//! extpose      external pose datagrams (UDP) to forward to the vehicle
//! sitl         the real firmware (SITL build) on taco_sim's physics + a CRTP link to it
//! ```
pub mod bridge;
pub mod clock;
pub mod crazyflie;
pub mod error;
pub mod extpose;
pub mod firmware;
pub mod mission;
pub mod plan;
pub mod position;
pub mod safety;
pub mod sim_vehicle;
pub mod sitl;
pub mod trajectory;
pub mod units;
pub mod vehicle;

pub use error::BridgeError;
