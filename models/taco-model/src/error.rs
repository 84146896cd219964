//! Error types. Every error names the file, field or input it is about.

use std::path::PathBuf;

use taco_core::{FieldError, ModelKind};

/// A problem with a model's metadata (`X.json`): the model is refused at load time.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetadataError {
    #[error("field `format`: expected {expected:?}, found {found:?}")]
    Format {
        expected: &'static str,
        found: String,
    },
    #[error(
        "field `name`: unknown model name {found:?} (expected \"full\", \"notraj\" or \"full_airframe\")"
    )]
    UnknownName { found: String },
    /// A string or integer field that must equal the crate's contract value.
    #[error("field `{field}`: expected {expected}, found {found}")]
    Mismatch {
        field: &'static str,
        expected: String,
        found: String,
    },
    #[error("field `input_layout` ({kind:?} model): {detail}")]
    InputLayout { kind: ModelKind, detail: String },
    #[error("field `output_names`: {detail}")]
    OutputNames { detail: String },
    #[error("field `output_units`: {detail}")]
    OutputUnits { detail: String },
    #[error("field `gain_bounds`: {detail}")]
    GainBounds { detail: String },
    #[error("field `default_cost_weights`: {detail}")]
    CostWeights { detail: String },
    #[error("field `onnx`: {detail}")]
    OnnxPath { detail: String },
    #[error("field `grad_onnx`: {detail}")]
    GradOnnxPath { detail: String },
    #[error("field `ensemble`: {detail}")]
    Ensemble { detail: String },
    #[error("field `guard`: {detail}")]
    Guard { detail: String },
    /// `airframe_names` or `airframe_bounds`.
    #[error("field `{field}`: {detail}")]
    Airframes { field: &'static str, detail: String },
    /// A proposal's `search_budget` (its field named, e.g. `search_budget.iterations`).
    #[error("field `search_budget.{field}`: {detail}")]
    SearchBudget { field: String, detail: String },
}

impl MetadataError {
    /// The metadata field the error is about.
    pub fn field(&self) -> &'static str {
        match self {
            Self::Format { .. } => "format",
            Self::UnknownName { .. } => "name",
            Self::Mismatch { field, .. } => field,
            Self::InputLayout { .. } => "input_layout",
            Self::OutputNames { .. } => "output_names",
            Self::OutputUnits { .. } => "output_units",
            Self::GainBounds { .. } => "gain_bounds",
            Self::CostWeights { .. } => "default_cost_weights",
            Self::OnnxPath { .. } => "onnx",
            Self::GradOnnxPath { .. } => "grad_onnx",
            Self::Ensemble { .. } => "ensemble",
            Self::Guard { .. } => "guard",
            Self::Airframes { field, .. } => field,
            Self::SearchBudget { .. } => "search_budget",
        }
    }
}

/// A problem with the input handed to [`Predictor::predict`](crate::Predictor::predict) or
/// [`CostGradient::cost_grad`](crate::CostGradient::cost_grad).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error(
        "input length {found} does not match rows × input_dim = {rows} × {input_dim} = {expected}"
    )]
    Length {
        rows: usize,
        input_dim: usize,
        expected: usize,
        found: usize,
    },
    #[error("{rows} rows exceed the configured max batch of {max_batch}")]
    TooManyRows { rows: usize, max_batch: usize },
    #[error("input row {row}, column {column} (`{feature}`) is not finite: {value}")]
    NonFinite {
        row: usize,
        column: usize,
        feature: String,
        value: f32,
    },
    #[error("an input batch for the {found:?} model was given to the {expected:?} model")]
    WrongKind {
        expected: ModelKind,
        found: ModelKind,
    },
    /// The cost weights `w` of [`CostGradient::cost_grad`](crate::CostGradient::cost_grad)
    /// (row-major, rows × 8) have the wrong length.
    #[error("cost-weight length {found} does not match rows × 8 = {rows} × 8 = {expected}")]
    WeightsLength {
        rows: usize,
        expected: usize,
        found: usize,
    },
    #[error("cost weight row {row}, column {column} (`{measure}`) is not finite: {value}")]
    NonFiniteWeight {
        row: usize,
        column: usize,
        measure: &'static str,
        value: f32,
    },
}

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The metadata is not valid JSON or lacks a field / has a field of the wrong type;
    /// `field` is the JSON path of the offending value (e.g. `gain_bounds[2][0]`).
    #[error("parsing {path}: field `{}`: {}", .error.field, .error.msg)]
    Json { path: PathBuf, error: FieldError },
    #[error("model metadata {path} refused: {source}")]
    Metadata {
        path: PathBuf,
        #[source]
        source: MetadataError,
    },
    /// The ONNX graph disagrees with its metadata (`what`: the input/output name, dtype or dims).
    #[error(
        "ONNX model {path} does not match its metadata: {what}: expected {expected}, found {found}"
    )]
    OnnxMismatch {
        path: PathBuf,
        what: &'static str,
        expected: String,
        found: String,
    },
    /// The ONNX Runtime shared library could not be loaded.
    #[error(
        "ONNX Runtime library unavailable ({path}): {message}. Set ORT_DYLIB_PATH to \
         libonnxruntime.so.1.32.0 (from the PyPI onnxruntime==1.32.0 wheel; .ci/run downloads it \
         into target/ort/)"
    )]
    Runtime { path: PathBuf, message: String },
    /// ONNX Runtime failed to create the session or to run it.
    #[error("ONNX Runtime: {context}: {message}")]
    Ort {
        context: &'static str,
        message: String,
    },
    #[error("invalid predictor input: {0}")]
    Input(#[from] InputError),
    /// Cost gradients were asked of a model whose metadata names no gradient graph.
    #[error(
        "model metadata {path} has no `grad_onnx` field: this model ships no gradient graph \
         (export one with `python -m models.train.grad <name>.json`)"
    )]
    NoGradient { path: PathBuf },
    #[error("invalid predictor config: {0}")]
    Config(String),
    /// The model produced an output of the wrong shape or a non-finite value.
    #[error("model output: {0}")]
    Output(String),
}

impl ModelError {
    pub(crate) fn ort(context: &'static str, e: impl std::fmt::Display) -> Self {
        Self::Ort {
            context,
            message: e.to_string(),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
