//! taco's gain-scheduling loop: what every vehicle adapter shares (the simulator client's
//! `SimFleet`, the Crazyflie bridge). Only the vehicle side differs between them
//! ([`gain_loop::Fleet`]); the algorithm, its failsafe and the tuner are here.
//!
//! ```text
//! error       GainLoopError: the crate's error (validation fails with taco_core::FieldError)
//! scheduler   pure state machine of one vehicle: ticks, deadlines, misses, nominal fallback,
//!             backoff (no I/O, no clock of its own)
//! tuner       Snapshot (state + 1 s lookahead) and the Tuner trait
//! grpc        Tuner over taco.v1.GainTuner/OptimizeGains (tonic), loopback check; the only
//!             module that sees wire types
//! replicas    several server replicas behind one Tuner: round robin, health checks, failover
//! guard       training-envelope guard: nominal gains far outside the predictor's states
//! gain_loop   the driver: one Scheduler per vehicle of a Fleet, requests on tokio
//! stats       latency percentiles and process resource use for the reports
//! ```
pub mod error;
pub mod gain_loop;
pub mod grpc;
pub mod guard;
pub mod replicas;
pub mod scheduler;
pub mod stats;
pub mod tuner;

pub use error::GainLoopError;
