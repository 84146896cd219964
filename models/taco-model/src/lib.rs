//! taco's learned performance predictor F̂(g, o, τ̄) → c, run with ONNX Runtime.
//!
//! A model is a pair `X.json` (metadata, format `taco-model/1`) + `X.onnx` (input `"x"`
//! f32 `[batch, D]`, output `"c"` f32 `[batch, 8]` in physical units; normalisation lives
//! inside the graph). [`Predictor::load`] refuses any model whose metadata or graph disagrees
//! with the contract in [`contract`] (layouts, horizon, lookahead, names and dims).
//!
//! ONNX Runtime is loaded at run time (ort's `load-dynamic`): set `ORT_DYLIB_PATH` to
//! `libonnxruntime.so.1.32.0` from the PyPI `onnxruntime==1.32.0` wheel, or pass
//! [`PredictorConfig::dylib_path`]. A missing library is an error, not a panic.
//!
//! A model may also ship a gradient graph (metadata field `grad_onnx`): [`CostGradient`]
//! returns c, J = wᵀc and ∂J/∂x per row (see [`gradient`]).
//!
//! ```no_run
//! use taco_core::cost;
//! use taco_model::{Context, Predictor};
//!
//! let mut p = Predictor::load("models/full.json")?;
//! let ctx = Context::Full { obs: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], lookahead: [[0.0; 3]; 21] };
//! let gains = [[4.0, 4.0, 8.0, 3.0, 3.0, 5.0, 400.0, 45.0]];
//! let c = p.predict_gains(&ctx, &gains)?;
//! let j = cost(&p.default_weights(), &c[0]);
//! # let _ = j;
//! # Ok::<(), taco_model::ModelError>(())
//! ```
//!
//! Building rows and costs needs no runtime:
//! ```
//! use taco_core::{ModelKind, cost};
//! use taco_model::full_row;
//!
//! let gains = [4.0, 4.0, 8.0, 3.0, 3.0, 5.0, 400.0, 45.0];
//! let obs = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
//! let lookahead: [[f64; 3]; 21] = std::array::from_fn(|k| [0.05 * k as f64, 0.0, 0.0]);
//! let row = full_row(&gains, &obs, &lookahead);
//! assert_eq!(row.len(), 81);
//! let layout = ModelKind::Full.input_layout();
//! assert_eq!(layout[18..21], ["tau0_x", "tau0_y", "tau0_z"]);
//! assert_eq!(row[layout.iter().position(|n| n == "tau20_x").unwrap()], 1.0);
//! assert_eq!(cost(&[1.0; 8], &[0.5; 8]), 4.0);
//! ```

pub use ndarray;

pub mod contract;
pub mod error;
pub mod gradient;
pub mod input;
pub mod metadata;
pub mod predictor;
pub mod proposal;
pub mod runtime;

pub use error::{InputError, MetadataError, ModelError, Result};
pub use gradient::{CostGrad, CostGradient};
pub use input::{Context, Gains, InputBatch, Lookahead, Obs, full_row, notraj_row};
pub use metadata::{EnsembleSpec, GuardSpec, ModelMetadata, Role};
pub use predictor::{Predictor, PredictorConfig};
pub use proposal::{ProposalBudget, ProposalMetadata, Proposer};
