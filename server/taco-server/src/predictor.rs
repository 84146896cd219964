//! Adapter: the ONNX predictor of `taco-model` as the tuner's [`BatchPredictor`].

use taco_core::{GainBounds, ModelKind, NUM_GAINS, NUM_MEASURES};
use taco_model::{ModelError, ModelMetadata, Predictor, Proposer};
use taco_tuner::adapt::CostGradient;
use taco_tuner::{BatchPredictor, GainProposer};

/// A loaded [`Predictor`] that accepts batches of any size (split into `max_batch` chunks).
#[derive(Debug)]
pub struct ModelPredictor {
    inner: Predictor,
}

impl ModelPredictor {
    pub fn new(inner: Predictor) -> Self {
        Self { inner }
    }

    /// The context the model takes after the gains.
    pub fn context_kind(&self) -> ModelKind {
        self.inner.kind()
    }

    pub fn metadata(&self) -> &ModelMetadata {
        self.inner.metadata()
    }

    /// The model's gain bounds.
    pub fn gain_bounds(&self) -> GainBounds {
        self.inner.gain_bounds()
    }

    pub fn default_weights(&self) -> [f64; NUM_MEASURES] {
        self.inner.default_weights()
    }

    /// Rows per ONNX Runtime call.
    pub fn max_batch(&self) -> usize {
        self.inner.config().max_batch
    }

    /// ONNX Runtime calls needed for `rows` rows.
    pub fn passes_for(&self, rows: usize) -> usize {
        rows.div_ceil(self.max_batch())
    }
}

impl BatchPredictor for ModelPredictor {
    type Error = ModelError;

    fn input_dim(&self) -> usize {
        self.inner.input_dim()
    }

    fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>, ModelError> {
        self.inner.predict_chunked(x, rows)
    }
}

/// Adapter: a loaded [`Proposer`] as the tuner's [`GainProposer`] (batches of any size, split
/// into `max_batch` chunks by [`Proposer::propose_chunked`]).
#[derive(Debug)]
pub struct ModelProposer {
    inner: Proposer,
}

impl ModelProposer {
    pub fn new(inner: Proposer) -> Self {
        Self { inner }
    }

    pub fn proposer(&self) -> &Proposer {
        &self.inner
    }
}

impl GainProposer for ModelProposer {
    type Error = ModelError;

    fn input_dim(&self) -> usize {
        self.inner.input_dim()
    }

    fn heads(&self) -> usize {
        self.inner.heads()
    }

    fn propose(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_GAINS]>, ModelError> {
        self.inner.propose_chunked(x, rows)
    }
}

/// Adapter: the model's gradient graph as the adaptation's [`CostGradient`].
#[derive(Debug)]
pub struct GradModel {
    inner: taco_model::CostGradient,
}

impl GradModel {
    pub fn new(inner: taco_model::CostGradient) -> Self {
        Self { inner }
    }
}

impl CostGradient for GradModel {
    type Error = ModelError;

    fn cost_grad(
        &mut self,
        x: &[f32],
        w: &[f32],
        rows: usize,
    ) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
        let taco_model::CostGrad { cost, dcost_dx, .. } = self.inner.cost_grad(x, w, rows)?;
        Ok((cost, dcost_dx))
    }
}
