//! The model file contract: the format tag and the ONNX tensor names. The input and output
//! layouts and the dataset constants a model must agree with are taco-core's
//! ([`taco_core::layout`], [`taco_core::measures`], [`taco_core::gains`]); a model whose
//! metadata disagrees with any of them is refused.

/// Metadata format tag.
pub const FORMAT: &str = "taco-model/1";
/// Name of the ONNX input tensor.
pub const INPUT_NAME: &str = "x";
/// Name of the ONNX output tensor.
pub const OUTPUT_NAME: &str = "c";

/// Gradient graph (`grad_onnx`): name of the cost-weight input, f32 `[batch, 8]` (the other
/// input is [`INPUT_NAME`], f32 `[batch, D]`).
pub const GRAD_WEIGHTS_NAME: &str = "w";
/// Gradient graph: name of the cost output J = Σ w·c, f32 `[batch]` (the measures are output
/// as [`OUTPUT_NAME`], f32 `[batch, 8]`).
pub const GRAD_COST_NAME: &str = "cost";
/// Gradient graph: name of the gradient output ∂J/∂x, f32 `[batch, D]`.
pub const GRAD_DX_NAME: &str = "dcost_dx";
