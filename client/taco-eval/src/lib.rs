//! taco's simulated flights and the paper's experiments, on the shared gain loop.
//!
//! ```text
//! error    EvalError (every fallible call of the crate), UnknownName; configs fail with
//!          taco_core::FieldError naming the field
//! fly      SimFleet (the BatchSim adapter of the gain loop) and simulated flights
//! oracle   Oracle (Static/Adaptive): CMA-ES (cmaes crate) on true rollouts
//! methods  METHODS: the one table of Table II's methods (name, title, how it flies)
//! eval     `taco-sim eval table2`: the paper's Table II (test sets, run_table2)
//! server   start_server / serve: the experiments' taco-server (given URL or started child)
//! speeds   `taco-sim eval speeds`: Tables I and III
//! adapt    `taco-sim eval adapt`: receding AdaptTrajectory, keypoint error
//! plot     `fly --plot` SVG (plotters)
//! ```
pub mod adapt;
pub mod error;
pub mod eval;
pub mod fly;
pub mod methods;
pub mod oracle;
pub mod plot;
pub mod server;
pub mod speeds;

pub use error::EvalError;
