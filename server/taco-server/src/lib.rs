//! `taco-server`: the `taco.v1.GainTuner` gRPC service.
//!
//! Layers, outside in:
//! - [`server`]: the tonic router (GainTuner, `grpc.health.v1`, reflection v1) and graceful
//!   shutdown;
//! - [`service`]: the tonic trait implementation, which only converts ([`convert`]), runs the
//!   engine on the blocking pool and maps errors ([`error`]);
//! - [`engine`]: domain-level and synchronous; owns the predictor ([`predictor`], the ONNX
//!   model as a `taco_tuner::BatchPredictor`), validates against the model and the limits,
//!   runs the search and predictions.

// ARCHITECTURE.md: no `unwrap` in server and proto code outside tests (tests may; clippy.toml).
#![deny(clippy::unwrap_used)]

pub mod batcher;
pub mod bench;
pub mod convert;
pub mod engine;
pub mod error;
pub mod metrics;
pub mod predictor;
pub mod server;
pub mod service;

pub use engine::{Engine, EngineConfig, Limits};
pub use error::ServerError;
pub use server::{ServeConfig, serve};
pub use taco_core::SearchBudget;
