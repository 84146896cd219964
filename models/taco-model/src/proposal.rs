//! [`Proposer`]: the amortised gain proposal π(o, τ̄, w) → K gain vectors (issue 14), one ONNX
//! Runtime session.
//!
//! The paper's search finds argmin_g wᵀF̂(g, o, τ̄) with 1 280 rows of F̂ per decision. A
//! proposal network learns that argmin offline, by gradient descent through the frozen F̂
//! (models/train/proposal.py); the server's proposal search then needs only its K outputs and
//! a few perturbations of the best on F̂. The contract:
//!
//! | | name | dtype, shape |
//! |---|---|---|
//! | metadata | `X.json` | format [`FORMAT`], `predictor` names the F̂ it was trained through |
//! | input | `x` | f32 `[batch, C + 8]`: the predictor's context (o, τ̄) then the cost weights w |
//! | output | `g` | f32 `[batch, K, 8]`: K gain vectors in physical units, inside `gain_bounds` |

use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::{Deserialize, Serialize};
use taco_core::{GAIN_NAMES, MEASURE_NAMES, ModelKind, NUM_GAINS, SearchBudget};

use crate::error::{InputError, MetadataError, ModelError, Result};
use crate::metadata::{mismatch, read_json};
use crate::predictor::{Predictor, PredictorConfig, describe};

/// Metadata format tag of a proposal model.
pub const FORMAT: &str = "taco-proposal/1";
/// Name of the ONNX input tensor.
pub const INPUT_NAME: &str = "x";
/// Name of the ONNX output tensor.
pub const OUTPUT_NAME: &str = "g";
/// Largest number of heads a proposal model may have.
pub const MAX_HEADS: usize = 64;

/// The input layout of a proposal for the predictor `kind`: its context, then one weight per
/// measure (`w_<measure>`).
pub fn input_layout(kind: ModelKind) -> Vec<String> {
    let mut layout = kind.input_layout().split_off(NUM_GAINS);
    layout.extend(MEASURE_NAMES.iter().map(|m| format!("w_{m}")));
    layout
}

/// The F̂ a proposal was trained through.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProposalPredictor {
    /// The predictor's metadata file name.
    pub metadata: String,
    pub onnx: String,
    /// sha256 of that ONNX file (hex): a proposal serves only the F̂ it was trained through.
    pub onnx_sha256: String,
}

/// The proposal search's budget a proposal was chosen with on closed-loop validation flights
/// (optional `search_budget`; issue 16): the server's Proposal-mode default for the predictor
/// this proposal serves, unless the command line sets the fields. Without it the mode's
/// [`SearchBudget::PROPOSAL`] applies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProposalBudget {
    /// N_r: Gaussian perturbations of the best candidate per iteration.
    pub perturbations: usize,
    pub iterations: usize,
    /// σ as a fraction of each gain's bound width, (0, 1].
    pub perturbation_std: f64,
}

impl ProposalBudget {
    /// The whole Proposal-mode budget: [`SearchBudget::PROPOSAL`] with these fields.
    pub fn budget(&self) -> SearchBudget {
        let Self {
            perturbations,
            iterations,
            perturbation_std,
        } = *self;
        SearchBudget {
            perturbations,
            iterations,
            perturbation_std,
            ..SearchBudget::PROPOSAL
        }
    }
}

/// The metadata file of a proposal model (`X_proposal.json`). Unknown keys are kept in `extra`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProposalMetadata {
    pub format: String,
    pub name: String,
    /// The ONNX file, relative to the metadata file.
    pub onnx: String,
    pub input_name: String,
    pub output_name: String,
    pub input_dim: usize,
    pub input_layout: Vec<String>,
    /// K: gain vectors per input row.
    pub heads: usize,
    pub gain_names: Vec<String>,
    pub gain_bounds: Vec<[f64; 2]>,
    pub predictor: ProposalPredictor,
    /// FLOPs of one input row (all heads).
    pub flops_per_row: f64,
    /// The Proposal-mode budget this proposal was chosen with ([`ProposalBudget`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub search_budget: Option<ProposalBudget>,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl ProposalMetadata {
    /// Reads and parses a metadata file (see [`ProposalMetadata::validate`]).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        read_json(path.as_ref())
    }

    /// The Proposal-mode budget of the predictor this proposal serves: its `search_budget`,
    /// else [`SearchBudget::PROPOSAL`].
    pub fn budget(&self) -> SearchBudget {
        self.search_budget
            .map_or(SearchBudget::PROPOSAL, |b| b.budget())
    }

    /// Checks the format, tensor names, layout (for a predictor of `kind`), heads and gains.
    pub fn validate(&self, kind: ModelKind) -> std::result::Result<(), MetadataError> {
        if self.format != FORMAT {
            return Err(MetadataError::Format {
                expected: FORMAT,
                found: self.format.clone(),
            });
        }
        if self.input_name != INPUT_NAME {
            return Err(mismatch("input_name", INPUT_NAME, &self.input_name));
        }
        if self.output_name != OUTPUT_NAME {
            return Err(mismatch("output_name", OUTPUT_NAME, &self.output_name));
        }
        let layout = input_layout(kind);
        if self.input_layout != layout {
            let at = layout
                .iter()
                .zip(&self.input_layout)
                .position(|(a, b)| a != b)
                .unwrap_or(layout.len().min(self.input_layout.len()));
            return Err(MetadataError::InputLayout {
                kind,
                detail: format!(
                    "a proposal takes the predictor's context and the cost weights ({} names); \
                     {} names given, first difference at entry {at}",
                    layout.len(),
                    self.input_layout.len()
                ),
            });
        }
        if self.input_dim != layout.len() {
            return Err(mismatch("input_dim", layout.len(), self.input_dim));
        }
        if !(1..=MAX_HEADS).contains(&self.heads) {
            return Err(mismatch("heads", format!("1..={MAX_HEADS}"), self.heads));
        }
        if self.gain_names != GAIN_NAMES {
            return Err(mismatch(
                "gain_names",
                format!("{GAIN_NAMES:?}"),
                format!("{:?}", self.gain_names),
            ));
        }
        if self.gain_bounds.len() != NUM_GAINS {
            return Err(MetadataError::GainBounds {
                detail: format!("{} pairs, expected {NUM_GAINS}", self.gain_bounds.len()),
            });
        }
        if !(self.flops_per_row.is_finite() && self.flops_per_row >= 0.0) {
            return Err(mismatch(
                "flops_per_row",
                "a finite count",
                self.flops_per_row,
            ));
        }
        if let Some(b) = self.search_budget {
            b.budget()
                .validate()
                .map_err(|e| MetadataError::SearchBudget {
                    field: e.field,
                    detail: e.msg,
                })?;
        }
        Ok(())
    }
}

/// The sha256 of a file, lower-case hex.
pub fn file_sha256(path: &Path) -> Result<String> {
    use sha2::Digest;
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(sha2::Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// One ONNX Runtime session of a proposal model, checked against the predictor it serves.
pub struct Proposer {
    session: Session,
    metadata: ProposalMetadata,
    json_path: PathBuf,
    max_batch: usize,
}

impl std::fmt::Debug for Proposer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Proposer")
            .field("json_path", &self.json_path)
            .field("heads", &self.metadata.heads)
            .finish_non_exhaustive()
    }
}

impl Proposer {
    /// Loads the proposal `json_path` for `predictor`: its layout must be the predictor's
    /// context plus the weights, its gain bounds the predictor's, and the predictor's ONNX file
    /// the one it was trained through (by sha256). `config` as for the predictor.
    pub fn load_for(
        json_path: impl AsRef<Path>,
        predictor: &Predictor,
        config: &PredictorConfig,
    ) -> Result<Self> {
        let json_path = json_path.as_ref().to_path_buf();
        let metadata = ProposalMetadata::from_file(&json_path)?;
        let refused = |source| ModelError::Metadata {
            path: json_path.clone(),
            source,
        };
        metadata.validate(predictor.kind()).map_err(refused)?;
        if metadata.gain_bounds != predictor.metadata().gain_bounds {
            return Err(refused(MetadataError::GainBounds {
                detail: format!(
                    "{:?} differ from the predictor's {:?}",
                    metadata.gain_bounds,
                    predictor.metadata().gain_bounds
                ),
            }));
        }
        let sha = file_sha256(predictor.onnx_path())?;
        if sha != metadata.predictor.onnx_sha256 {
            return Err(refused(mismatch(
                "predictor.onnx_sha256",
                format!("{sha} ({})", predictor.onnx_path().display()),
                &metadata.predictor.onnx_sha256,
            )));
        }
        let dir = json_path.parent().unwrap_or(Path::new("."));
        let onnx_path = dir.join(&metadata.onnx);
        if let Err(source) = std::fs::metadata(&onnx_path) {
            return Err(ModelError::Io {
                path: onnx_path,
                source,
            });
        }
        let env = crate::runtime::environment(config.dylib_path.as_deref())?;
        let session = Predictor::session(&env, config, &onnx_path)?;
        let dims = |outlets: &[ort::value::Outlet], name: &str| -> Option<Vec<i64>> {
            let [o] = outlets else { return None };
            match o.dtype() {
                ValueType::Tensor {
                    ty: TensorElementType::Float32,
                    shape,
                    ..
                } if o.name() == name => Some(shape.to_vec()),
                _ => None,
            }
        };
        let (d, k) = (metadata.input_dim as i64, metadata.heads as i64);
        let signature =
            |what, outlets: &[ort::value::Outlet], name, want: &[i64]| match dims(outlets, name) {
                Some(s) if s == want => Ok(()),
                _ => Err(ModelError::OnnxMismatch {
                    path: onnx_path.clone(),
                    what,
                    expected: format!("{name:?}: f32 {want:?} (-1: batch)"),
                    found: describe(outlets),
                }),
            };
        signature("proposal input", session.inputs(), INPUT_NAME, &[-1, d])?;
        signature(
            "proposal output",
            session.outputs(),
            OUTPUT_NAME,
            &[-1, k, NUM_GAINS as i64],
        )?;
        Ok(Self {
            session,
            metadata,
            json_path,
            max_batch: config.max_batch,
        })
    }

    pub fn metadata(&self) -> &ProposalMetadata {
        &self.metadata
    }

    pub fn json_path(&self) -> &Path {
        &self.json_path
    }

    /// K.
    pub fn heads(&self) -> usize {
        self.metadata.heads
    }

    /// Input width (context + 8 weights).
    pub fn input_dim(&self) -> usize {
        self.metadata.input_dim
    }

    /// [`propose`](Self::propose) for any number of rows: runs them in chunks of `max_batch`
    /// (the rows' proposals do not depend on the chunking).
    pub fn propose_chunked(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_GAINS]>> {
        let d = self.input_dim();
        if rows <= self.max_batch || d == 0 {
            return self.propose(x, rows);
        }
        let mut out = Vec::with_capacity(rows * self.heads());
        for chunk in x.chunks(self.max_batch * d) {
            out.extend(self.propose(chunk, chunk.len() / d)?);
        }
        Ok(out)
    }

    /// K gain vectors per row of `x` (rows × [`Self::input_dim`], row-major), row-major:
    /// row r's heads are entries r·K .. (r+1)·K. Refuses wrong lengths, non-finite inputs, more
    /// than `max_batch` rows and non-finite outputs.
    pub fn propose(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_GAINS]>> {
        let (d, k) = (self.input_dim(), self.heads());
        if rows > self.max_batch {
            return Err(InputError::TooManyRows {
                rows,
                max_batch: self.max_batch,
            }
            .into());
        }
        if x.len() != rows.saturating_mul(d) {
            return Err(InputError::Length {
                rows,
                input_dim: d,
                expected: rows * d,
                found: x.len(),
            }
            .into());
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(InputError::NonFinite {
                row: i / d,
                column: i % d,
                feature: self.metadata.input_layout[i % d].clone(),
                value: x[i],
            }
            .into());
        }
        if rows == 0 {
            return Ok(Vec::new());
        }
        let tensor = TensorRef::from_array_view(([rows, d], x))
            .map_err(|e| ModelError::ort("creating the proposal input tensor", e))?;
        let outputs = self
            .session
            .run(ort::inputs![tensor])
            .map_err(|e| ModelError::ort("running the proposal model", e))?;
        let value = outputs
            .get(OUTPUT_NAME)
            .ok_or_else(|| ModelError::Output(format!("no output named {OUTPUT_NAME:?}")))?;
        let (shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| ModelError::ort("reading the proposal output", e))?;
        if **shape != [rows as i64, k as i64, NUM_GAINS as i64] {
            return Err(ModelError::Output(format!(
                "proposal shape {shape}, expected [{rows}, {k}, {NUM_GAINS}]"
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Output(format!(
                "proposal row {}, head {}, gain {} is not finite: {}",
                i / (k * NUM_GAINS),
                i / NUM_GAINS % k,
                GAIN_NAMES[i % NUM_GAINS],
                data[i]
            )));
        }
        Ok(data
            .chunks_exact(NUM_GAINS)
            .map(|g| g.try_into().expect("chunks of NUM_GAINS"))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_is_the_context_then_the_weights() {
        let l = input_layout(ModelKind::Full);
        assert_eq!(l.len(), 73 + 8);
        assert_eq!(l[0], "vx_world_m_s");
        assert_eq!(l[73], "w_mean_abs_pos_err_x_m");
        assert_eq!(l[80], "w_terminal_pos_err_m");
    }
}
