//! [`CostGradient`]: the gradient graph of a model, J = wᵀc and ∂J/∂x in one ONNX session.
//!
//! A model may ship a second ONNX file next to its forward graph, named by the optional
//! metadata field `grad_onnx` (written by `models/train/grad.py`). Its contract:
//!
//! | | name | dtype, shape |
//! |---|---|---|
//! | input | `x` | f32 `[batch, D]`, the forward model's input rows |
//! | input | `w` | f32 `[batch, 8]`, cost weights, one row per input row |
//! | output | `c` | f32 `[batch, 8]`, the forward model's c (same weights) |
//! | output | `cost` | f32 `[batch]`, J = Σₖ wₖ cₖ |
//! | output | `dcost_dx` | f32 `[batch, D]`, ∂J/∂x per row |
//!
//! The backward pass covers the whole graph (input standardisation, ReLU MLP, exp of the log
//! outputs and its cap, the output clamp: zero gradient where c is clamped). At kinks (a ReLU
//! pre-activation or a clamp exactly at its threshold) it gives a one-sided value.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::{Outlet, TensorElementType, TensorRef, ValueType};

use crate::contract::{GRAD_COST_NAME, GRAD_DX_NAME, GRAD_WEIGHTS_NAME, INPUT_NAME, OUTPUT_NAME};
use crate::error::{InputError, ModelError, Result};
use taco_core::ModelKind;
use taco_core::{MEASURE_NAMES, NUM_MEASURES};

use crate::metadata::ModelMetadata;
use crate::predictor::{Predictor, PredictorConfig, check_rows, describe};

/// The result of [`CostGradient::cost_grad`] for `rows` input rows.
#[derive(Debug, Clone, PartialEq)]
pub struct CostGrad {
    /// Predicted measures c per row (equal to [`Predictor::predict`] up to float rounding).
    pub c: Vec<[f32; NUM_MEASURES]>,
    /// J = Σₖ wₖ cₖ per row.
    pub cost: Vec<f32>,
    /// ∂J/∂x, row-major `rows` × D (layout of [`ModelKind::input_layout`]).
    pub dcost_dx: Vec<f32>,
    /// D.
    pub input_dim: usize,
}

impl CostGrad {
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.cost.len()
    }

    /// ∂J/∂x of row `row` (length D). Panics if `row` is out of range.
    pub fn grad_row(&self, row: usize) -> &[f32] {
        &self.dcost_dx[row * self.input_dim..(row + 1) * self.input_dim]
    }
}

/// One ONNX Runtime session of a model's gradient graph (see the [module docs](self)).
///
/// Load it with [`CostGradient::load`] / [`load_with`](Self::load_with), or from a loaded
/// [`Predictor`] with [`Predictor::cost_gradient`]. A model whose metadata has no `grad_onnx`
/// field gives [`ModelError::NoGradient`]; the forward [`Predictor`] never loads the gradient
/// graph. Like `Predictor`, it is `Send + Sync` and [`cost_grad`](Self::cost_grad) takes
/// `&mut self`.
pub struct CostGradient {
    session: Session,
    metadata: ModelMetadata,
    kind: ModelKind,
    json_path: PathBuf,
    grad_path: PathBuf,
    config: PredictorConfig,
}

impl std::fmt::Debug for CostGradient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CostGradient")
            .field("kind", &self.kind)
            .field("json_path", &self.json_path)
            .field("grad_path", &self.grad_path)
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// Checks that `outlets` are exactly the f32 tensors `expected` (name, dims; -1 = dynamic),
/// in any order.
fn check_signature(
    path: &Path,
    what: &'static str,
    outlets: &[Outlet],
    expected: &[(&str, &[i64])],
) -> Result<()> {
    let want = || {
        let items: Vec<String> = expected
            .iter()
            .map(|(n, dims)| {
                let dims: Vec<String> = dims
                    .iter()
                    .map(|d| match d {
                        -1 => "batch".to_string(),
                        d => d.to_string(),
                    })
                    .collect();
                format!("{n:?}: f32 [{}]", dims.join(", "))
            })
            .collect();
        format!("[{}]", items.join(", "))
    };
    let ok = outlets.len() == expected.len()
        && expected.iter().all(|(name, dims)| {
            outlets.iter().any(|o| {
                o.name() == *name
                    && matches!(
                        o.dtype(),
                        ValueType::Tensor { ty: TensorElementType::Float32, shape, .. }
                            if **shape == **dims
                    )
            })
        });
    if ok {
        Ok(())
    } else {
        Err(ModelError::OnnxMismatch {
            path: path.to_path_buf(),
            what,
            expected: want(),
            found: describe(outlets),
        })
    }
}

impl CostGradient {
    /// Loads the gradient graph of the model `json_path` (metadata), with the default config.
    pub fn load(json_path: impl AsRef<Path>) -> Result<Self> {
        Self::load_with(json_path, PredictorConfig::default())
    }

    /// Loads with an explicit config (its `intra_threads`, `intra_op_spinning`, `max_batch`
    /// and `dylib_path` apply as for [`Predictor::load_with`]).
    pub fn load_with(json_path: impl AsRef<Path>, config: PredictorConfig) -> Result<Self> {
        let json_path = json_path.as_ref().to_path_buf();
        let metadata = ModelMetadata::from_file(&json_path)?;
        Self::from_metadata(metadata, json_path, config)
    }

    /// `metadata` must be validated already (it is by [`ModelMetadata::from_file`]).
    pub(crate) fn from_metadata(
        metadata: ModelMetadata,
        json_path: PathBuf,
        config: PredictorConfig,
    ) -> Result<Self> {
        if config.intra_threads == 0 {
            return Err(ModelError::Config("intra_threads must be ≥ 1".into()));
        }
        if config.max_batch == 0 {
            return Err(ModelError::Config("max_batch must be ≥ 1".into()));
        }
        let kind = metadata
            .kind()
            .expect("validated metadata has a known name");
        let Some(grad_path) = metadata.grad_onnx_path(&json_path) else {
            return Err(ModelError::NoGradient { path: json_path });
        };
        if let Err(source) = std::fs::metadata(&grad_path) {
            return Err(ModelError::Io {
                path: grad_path,
                source,
            });
        }
        let env = crate::runtime::environment(config.dylib_path.as_deref())?;
        let session = Predictor::session(&env, &config, &grad_path)?;
        let d = metadata.input_dim as i64;
        let n = NUM_MEASURES as i64;
        check_signature(
            &grad_path,
            "gradient graph inputs",
            session.inputs(),
            &[(INPUT_NAME, &[-1, d]), (GRAD_WEIGHTS_NAME, &[-1, n])],
        )?;
        check_signature(
            &grad_path,
            "gradient graph outputs",
            session.outputs(),
            &[
                (OUTPUT_NAME, &[-1, n]),
                (GRAD_COST_NAME, &[-1]),
                (GRAD_DX_NAME, &[-1, d]),
            ],
        )?;
        Ok(Self {
            session,
            metadata,
            kind,
            json_path,
            grad_path,
            config,
        })
    }

    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    pub fn kind(&self) -> ModelKind {
        self.kind
    }

    /// Input width D.
    pub fn input_dim(&self) -> usize {
        self.metadata.input_dim
    }

    pub fn config(&self) -> &PredictorConfig {
        &self.config
    }

    pub fn json_path(&self) -> &Path {
        &self.json_path
    }

    /// The gradient graph's ONNX file.
    pub fn grad_onnx_path(&self) -> &Path {
        &self.grad_path
    }

    /// Checks `x` (rows × D) and `w` (rows × 8, row-major) without running the graph: the
    /// same checks as [`Predictor::check_input`] on `x`, then the length and finiteness of `w`.
    pub fn check_input(&self, x: &[f32], w: &[f32], rows: usize) -> Result<(), InputError> {
        check_rows(self.kind, self.config.max_batch, x, rows)?;
        let expected = rows.saturating_mul(NUM_MEASURES);
        if w.len() != expected {
            return Err(InputError::WeightsLength {
                rows,
                expected,
                found: w.len(),
            });
        }
        if let Some(i) = w.iter().position(|v| !v.is_finite()) {
            return Err(InputError::NonFiniteWeight {
                row: i / NUM_MEASURES,
                column: i % NUM_MEASURES,
                measure: MEASURE_NAMES[i % NUM_MEASURES],
                value: w[i],
            });
        }
        Ok(())
    }

    /// c, J = Σ w·c and ∂J/∂x for `rows` input rows `x` (row-major, rows × D) with per-row cost
    /// weights `w` (row-major, rows × 8). Refuses wrong lengths, non-finite inputs or weights
    /// and more than `max_batch` rows; also refuses non-finite outputs.
    pub fn cost_grad(&mut self, x: &[f32], w: &[f32], rows: usize) -> Result<CostGrad> {
        self.check_input(x, w, rows)?;
        let d = self.input_dim();
        if rows == 0 {
            return Ok(CostGrad {
                c: Vec::new(),
                cost: Vec::new(),
                dcost_dx: Vec::new(),
                input_dim: d,
            });
        }
        let tx = TensorRef::from_array_view(([rows, d], x))
            .map_err(|e| ModelError::ort("creating the input tensor", e))?;
        let tw = TensorRef::from_array_view(([rows, NUM_MEASURES], w))
            .map_err(|e| ModelError::ort("creating the weight tensor", e))?;
        let outputs = self
            .session
            .run(ort::inputs![INPUT_NAME => tx, GRAD_WEIGHTS_NAME => tw])
            .map_err(|e| ModelError::ort("running the gradient graph", e))?;
        let extract = |name: &str, dims: &[i64]| -> Result<Vec<f32>> {
            let value = outputs
                .get(name)
                .ok_or_else(|| ModelError::Output(format!("no output named {name:?}")))?;
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| ModelError::ort("reading an output tensor", e))?;
            if **shape != *dims {
                return Err(ModelError::Output(format!(
                    "{name:?} has shape {shape}, expected {dims:?}"
                )));
            }
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                let width = dims.get(1).copied().unwrap_or(1) as usize;
                return Err(ModelError::Output(format!(
                    "{name:?} row {}, column {} is not finite: {}",
                    i / width,
                    i % width,
                    data[i]
                )));
            }
            Ok(data.to_vec())
        };
        let r = rows as i64;
        let c = extract(OUTPUT_NAME, &[r, NUM_MEASURES as i64])?;
        let cost = extract(GRAD_COST_NAME, &[r])?;
        let dcost_dx = extract(GRAD_DX_NAME, &[r, d as i64])?;
        Ok(CostGrad {
            c: c.chunks_exact(NUM_MEASURES)
                .map(|c| c.try_into().expect("chunks of NUM_MEASURES"))
                .collect(),
            cost,
            dcost_dx,
            input_dim: d,
        })
    }

    /// [`cost_grad`](Self::cost_grad) with the same weights for every row (e.g. the metadata's
    /// [`default_weights`](ModelMetadata::default_weights)), converted to f32.
    pub fn cost_grad_shared(
        &mut self,
        x: &[f32],
        weights: &[f64; NUM_MEASURES],
        rows: usize,
    ) -> Result<CostGrad> {
        if rows > self.config.max_batch {
            return Err(InputError::TooManyRows {
                rows,
                max_batch: self.config.max_batch,
            }
            .into());
        }
        let row: [f32; NUM_MEASURES] = std::array::from_fn(|k| weights[k] as f32);
        let w: Vec<f32> = row
            .iter()
            .copied()
            .cycle()
            .take(rows * NUM_MEASURES)
            .collect();
        self.cost_grad(x, &w, rows)
    }
}
