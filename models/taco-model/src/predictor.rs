//! [`Predictor`]: one ONNX Runtime session of a validated model.

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{Outlet, TensorElementType, TensorRef, ValueType};

use crate::error::{InputError, ModelError, Result};
use crate::gradient::CostGradient;
use crate::input::{Context, Gains, InputBatch};
use taco_core::ModelKind;
use taco_core::{GainBounds, NUM_MEASURES};

use crate::metadata::{ModelMetadata, Role};

/// Session settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictorConfig {
    /// Intra-op threads of the session (default 1: on a shared 2-vCPU machine more threads
    /// rarely help; get throughput from one predictor per worker thread instead).
    pub intra_threads: usize,
    /// Spin-wait in the intra-op pool (default off; only matters with `intra_threads > 1`).
    pub intra_op_spinning: bool,
    /// Largest batch [`Predictor::predict`] accepts (default 65 536 rows).
    pub max_batch: usize,
    /// The ONNX Runtime library; `None`: `$ORT_DYLIB_PATH`, else `libonnxruntime.so` on the
    /// loader path. Only the first library loaded in a process counts.
    pub dylib_path: Option<PathBuf>,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        Self {
            intra_threads: 1,
            intra_op_spinning: false,
            max_batch: 1 << 16,
            dylib_path: None,
        }
    }
}

/// The learned performance predictor F̂: input rows → measures c (physical units).
///
/// # Thread safety
/// `Predictor` is `Send + Sync`, but [`predict`](Self::predict) takes `&mut self` (ort's
/// `Session::run` does): share one behind a `Mutex`, or load one per worker thread (each
/// session then has its own `intra_threads` pool, default 1).
pub struct Predictor {
    session: Session,
    metadata: ModelMetadata,
    kind: ModelKind,
    json_path: PathBuf,
    onnx_path: PathBuf,
    config: PredictorConfig,
}

impl std::fmt::Debug for Predictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Predictor")
            .field("kind", &self.kind)
            .field("json_path", &self.json_path)
            .field("onnx_path", &self.onnx_path)
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

pub(crate) fn describe(outlets: &[Outlet]) -> String {
    let items: Vec<String> = outlets
        .iter()
        .map(|o| format!("{:?}: {}", o.name(), o.dtype()))
        .collect();
    format!("[{}]", items.join(", "))
}

/// Checks `rows` input rows `x` (row-major, layout of `kind`): batch limit, length, finiteness.
pub(crate) fn check_rows(
    kind: ModelKind,
    max_batch: usize,
    x: &[f32],
    rows: usize,
) -> Result<(), InputError> {
    let d = kind.input_dim();
    if rows > max_batch {
        return Err(InputError::TooManyRows { rows, max_batch });
    }
    let expected = rows.saturating_mul(d);
    if x.len() != expected {
        return Err(InputError::Length {
            rows,
            input_dim: d,
            expected,
            found: x.len(),
        });
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(InputError::NonFinite {
            row: i / d,
            column: i % d,
            feature: kind.input_layout().swap_remove(i % d),
            value: x[i],
        });
    }
    Ok(())
}

/// Checks that a session has exactly one f32 tensor `name` of shape [dynamic batch, width].
fn check_outlets(
    path: &Path,
    io: &'static str,
    outlets: &[Outlet],
    name: &str,
    width: usize,
    allow_unknown_width: bool,
) -> Result<()> {
    let err = |what: &'static str, expected: String, found: String| ModelError::OnnxMismatch {
        path: path.to_path_buf(),
        what,
        expected,
        found,
    };
    let (count, name_what, dtype_what, rank_what, batch_what, width_what) = match io {
        "input" => (
            "number of inputs",
            "input name",
            "input dtype",
            "input rank",
            "input batch dimension",
            "input width",
        ),
        _ => (
            "number of outputs",
            "output name",
            "output dtype",
            "output rank",
            "output batch dimension",
            "output width",
        ),
    };
    let [outlet] = outlets else {
        return Err(err(count, format!("1 ({name:?})"), describe(outlets)));
    };
    if outlet.name() != name {
        return Err(err(
            name_what,
            format!("{name:?}"),
            format!("{:?}", outlet.name()),
        ));
    }
    let ValueType::Tensor { ty, shape, .. } = outlet.dtype() else {
        return Err(err(
            dtype_what,
            "f32 tensor".into(),
            outlet.dtype().to_string(),
        ));
    };
    if *ty != TensorElementType::Float32 {
        return Err(err(dtype_what, "f32".into(), format!("{ty:?}")));
    }
    if shape.len() != 2 {
        return Err(err(rank_what, "2 ([batch, D])".into(), format!("{shape}")));
    }
    if shape[0] != -1 {
        return Err(err(batch_what, "dynamic".into(), shape[0].to_string()));
    }
    let w = shape[1];
    if !(w == width as i64 || (allow_unknown_width && w == -1)) {
        let found = if w == -1 {
            "dynamic".into()
        } else {
            w.to_string()
        };
        return Err(err(width_what, width.to_string(), found));
    }
    Ok(())
}

impl Predictor {
    /// Loads `json_path` (metadata) and the ONNX file it names, with the default config.
    pub fn load(json_path: impl AsRef<Path>) -> Result<Self> {
        Self::load_with(json_path, PredictorConfig::default())
    }

    /// Loads with an explicit config. Validates the metadata against the contract, then the
    /// session's input and output against the metadata.
    pub fn load_with(json_path: impl AsRef<Path>, config: PredictorConfig) -> Result<Self> {
        Self::load_as(json_path, config, Role::Predictor)
    }

    /// [`Predictor::load_with`] for a model file of `role` (a horizon guard's metadata has a
    /// longer horizon; see [`Role`]).
    pub fn load_as(
        json_path: impl AsRef<Path>,
        config: PredictorConfig,
        role: Role,
    ) -> Result<Self> {
        let json_path = json_path.as_ref().to_path_buf();
        if config.intra_threads == 0 {
            return Err(ModelError::Config("intra_threads must be ≥ 1".into()));
        }
        if config.max_batch == 0 {
            return Err(ModelError::Config("max_batch must be ≥ 1".into()));
        }
        let metadata = ModelMetadata::from_file_as(&json_path, role)?;
        let kind = metadata
            .kind()
            .expect("validated metadata has a known name");
        let onnx_path = metadata.onnx_path(&json_path);
        if let Err(source) = std::fs::metadata(&onnx_path) {
            return Err(ModelError::Io {
                path: onnx_path,
                source,
            });
        }
        let env = crate::runtime::environment(config.dylib_path.as_deref())?;
        let session = Self::session(&env, &config, &onnx_path)?;
        check_outlets(
            &onnx_path,
            "input",
            session.inputs(),
            &metadata.input_name,
            metadata.input_dim,
            false,
        )?;
        check_outlets(
            &onnx_path,
            "output",
            session.outputs(),
            &metadata.output_name,
            NUM_MEASURES,
            true,
        )?;
        Ok(Self {
            session,
            metadata,
            kind,
            json_path,
            onnx_path,
            config,
        })
    }

    pub(crate) fn session(
        env: &ort::environment::Environment,
        config: &PredictorConfig,
        onnx_path: &Path,
    ) -> Result<Session> {
        let opt = |e: ort::Error<_>| ModelError::ort("session options", e);
        Session::builder(env)
            .map_err(|e| ModelError::ort("session builder", e))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(opt)?
            .with_intra_threads(config.intra_threads)
            .map_err(opt)?
            .with_inter_threads(1)
            .map_err(opt)?
            .with_intra_op_spinning(config.intra_op_spinning)
            .map_err(opt)?
            .commit_from_file(onnx_path)
            .map_err(|e| ModelError::ort("loading the ONNX model", e))
    }

    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    pub fn kind(&self) -> ModelKind {
        self.kind
    }

    /// Input width D (81 for Full, 21 for No-Traj).
    pub fn input_dim(&self) -> usize {
        self.metadata.input_dim
    }

    pub fn config(&self) -> &PredictorConfig {
        &self.config
    }

    pub fn json_path(&self) -> &Path {
        &self.json_path
    }

    pub fn onnx_path(&self) -> &Path {
        &self.onnx_path
    }

    /// The metadata's default cost weights w.
    pub fn default_weights(&self) -> [f64; NUM_MEASURES] {
        self.metadata.default_weights()
    }

    /// The metadata's gain bounds.
    pub fn gain_bounds(&self) -> GainBounds {
        self.metadata.gain_box()
    }

    /// Checks `x` (row-major, `rows` × D) without running the model.
    pub fn check_input(&self, x: &[f32], rows: usize) -> Result<(), InputError> {
        check_rows(self.kind, self.config.max_batch, x, rows)
    }

    /// Whether the metadata names a gradient graph (`grad_onnx`), i.e. whether
    /// [`cost_gradient`](Self::cost_gradient) can succeed.
    pub fn has_gradient(&self) -> bool {
        self.metadata.grad_onnx.is_some()
    }

    /// Loads this model's gradient graph (metadata field `grad_onnx`) as a [`CostGradient`]
    /// with the same metadata and config. [`ModelError::NoGradient`] if the metadata names
    /// none.
    pub fn cost_gradient(&self) -> Result<CostGradient> {
        CostGradient::from_metadata(
            self.metadata.clone(),
            self.json_path.clone(),
            self.config.clone(),
        )
    }

    /// [`predict`](Self::predict) for any number of rows: runs them in chunks of `max_batch`
    /// (the rows' results do not depend on the chunking).
    pub fn predict_chunked(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>> {
        let max = self.config.max_batch;
        if rows <= max {
            return self.predict(x, rows);
        }
        let d = self.input_dim();
        if x.len() != rows.saturating_mul(d) {
            return Err(InputError::Length {
                rows,
                input_dim: d,
                expected: rows.saturating_mul(d),
                found: x.len(),
            }
            .into());
        }
        let mut out = Vec::with_capacity(rows);
        for chunk in x.chunks(max * d) {
            out.extend(self.predict(chunk, chunk.len() / d)?);
        }
        Ok(out)
    }

    /// Predicts c for `rows` input rows (row-major `x`, length rows × D, layout
    /// [`ModelKind::input_layout`]). Refuses wrong lengths, non-finite inputs and more than
    /// `max_batch` rows; also refuses non-finite outputs.
    pub fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>> {
        self.check_input(x, rows)?;
        if rows == 0 {
            return Ok(Vec::new());
        }
        let d = self.input_dim();
        let tensor = TensorRef::from_array_view(([rows, d], x))
            .map_err(|e| ModelError::ort("creating the input tensor", e))?;
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(|e| ModelError::ort("running the model", e))?;
        let name = self.metadata.output_name.as_str();
        let value = outputs
            .get(name)
            .ok_or_else(|| ModelError::Output(format!("no output named {name:?}")))?;
        let (shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| ModelError::ort("reading the output tensor", e))?;
        if **shape != [rows as i64, NUM_MEASURES as i64] {
            return Err(ModelError::Output(format!(
                "shape {shape}, expected [{rows}, {NUM_MEASURES}]"
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Output(format!(
                "row {}, measure {} ({}) is not finite: {}",
                i / NUM_MEASURES,
                i % NUM_MEASURES,
                taco_core::MEASURE_NAMES[i % NUM_MEASURES],
                data[i]
            )));
        }
        Ok(data
            .chunks_exact(NUM_MEASURES)
            .map(|c| c.try_into().expect("chunks of NUM_MEASURES"))
            .collect())
    }

    /// Predicts an ndarray batch `[rows, D]` (any memory layout) into an array `[rows, 8]`.
    pub fn predict_view(
        &mut self,
        x: ndarray::ArrayView2<'_, f32>,
    ) -> Result<ndarray::Array2<f32>> {
        let rows = x.nrows();
        if x.ncols() != self.input_dim() {
            return Err(InputError::Length {
                rows,
                input_dim: self.input_dim(),
                expected: rows * self.input_dim(),
                found: x.len(),
            }
            .into());
        }
        let x = x.as_standard_layout();
        let flat = x.as_slice().expect("standard layout is contiguous");
        let c = self.predict(flat, rows)?;
        Ok(
            ndarray::Array2::from_shape_vec((rows, NUM_MEASURES), c.into_flattened())
                .expect("rows × 8 values"),
        )
    }

    /// Predicts one row.
    pub fn predict_one(&mut self, row: &[f32]) -> Result<[f32; NUM_MEASURES]> {
        Ok(self.predict(row, 1)?[0])
    }

    /// Predicts a batch built with [`InputBatch`] (its kind must be this model's).
    pub fn predict_batch(&mut self, batch: &InputBatch) -> Result<Vec<[f32; NUM_MEASURES]>> {
        if batch.kind() != self.kind {
            return Err(InputError::WrongKind {
                expected: self.kind,
                found: batch.kind(),
            }
            .into());
        }
        self.predict(batch.as_slice(), batch.rows())
    }

    /// Predicts c for each gain vector in one context.
    pub fn predict_gains(
        &mut self,
        ctx: &Context,
        gains: &[Gains],
    ) -> Result<Vec<[f32; NUM_MEASURES]>> {
        let mut batch = InputBatch::with_capacity(self.kind, gains.len());
        batch.push_gains(gains, ctx).map_err(|e| match e {
            InputError::WrongKind { found, .. } => InputError::WrongKind {
                expected: self.kind,
                found,
            },
            e => e,
        })?;
        self.predict_batch(&batch)
    }
}
