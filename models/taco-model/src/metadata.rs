//! Model metadata (`X.json`, format `taco-model/1`) and its validation against the contract.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use taco_core::layout::{
    CONTROL_DT_S, HORIZON_STEPS, LOOKAHEAD_DT_S, LOOKAHEAD_POINTS, QUATERNION_ORDER,
};
use taco_core::{
    AIRFRAME_DIM, AIRFRAME_NAMES, AirframeBounds, FieldError, GainBounds, MEASURE_NAMES,
    MEASURE_UNITS, ModelKind, NUM_GAINS, NUM_MEASURES,
};

use crate::contract::{FORMAT, INPUT_NAME, OUTPUT_NAME};
use crate::error::{MetadataError, ModelError, Result};

/// The metadata file of a model. Unknown extra keys are kept in `extra`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMetadata {
    pub format: String,
    /// `"full"` or `"notraj"`; see [`ModelMetadata::kind`].
    pub name: String,
    /// The ONNX file, relative to the metadata file.
    pub onnx: String,
    /// Optional gradient graph (x, w) → (c, cost, dcost_dx), relative to the metadata file;
    /// see [`CostGradient`](crate::CostGradient).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_onnx: Option<String>,
    /// Optional screening model (`X_screen.json`, a small model distilled from this one, with
    /// the same input layout, outputs and gain bounds), relative to the metadata file; the
    /// server's cascade search ranks candidates on it (issue 14).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub screen_model: Option<String>,
    /// Optional gain proposal model (`X_proposal.json`, format `taco-proposal/1`, trained
    /// through this model), relative to the metadata file; the server's proposal search
    /// starts from its outputs (issue 14; see [`crate::proposal`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proposal_model: Option<String>,
    /// Optional ensemble for the pessimistic selection rule (issue 13; taco-tuner `select`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble: Option<EnsembleSpec>,
    /// Optional horizon guard (issue 13; taco-tuner `Guard`): a model of the same kind, inputs
    /// and outputs trained on a longer horizon, whose J the search adds to this model's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guard: Option<GuardSpec>,
    pub input_name: String,
    pub output_name: String,
    pub input_dim: usize,
    pub input_layout: Vec<String>,
    pub output_names: Vec<String>,
    pub output_units: Vec<String>,
    /// [lo, hi] per gain, in the order of [`GAIN_NAMES`](taco_core::GAIN_NAMES).
    pub gain_bounds: Vec<[f64; 2]>,
    pub default_cost_weights: Vec<f64>,
    pub horizon_steps: u32,
    pub dt_s: f64,
    pub lookahead_points: usize,
    pub lookahead_dt_s: f64,
    pub quaternion_order: String,
    /// Multi-airframe models (`full_airframe`): the airframe parameter names, in input order
    /// ([`taco_core::AIRFRAME_NAMES`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub airframe_names: Option<Vec<String>>,
    /// Multi-airframe models: [lo, hi] of every airframe parameter the model was trained on
    /// (the airframes it serves).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub airframe_bounds: Option<Vec<[f64; 2]>>,
    pub crash_target_rule: String,
    #[serde(default)]
    pub dataset: serde_json::Value,
    #[serde(default)]
    pub validation: serde_json::Value,
    #[serde(default)]
    pub training: serde_json::Value,
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// The other members of a model's ensemble (this model is member 0) and the pessimistic rule's
/// κ. Each member is a model metadata file of the same kind, input layout, outputs and gain
/// bounds (checked when loaded), relative to this metadata file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleSpec {
    pub members: Vec<String>,
    /// Standard deviations of the members' J a candidate pays (≥ 0).
    pub kappa: f64,
    /// How the members were trained (free text for GetModelInfo).
    #[serde(default)]
    pub description: String,
}

/// A model's horizon guard: its metadata file (relative to this one; a model of the same kind,
/// input layout, outputs and gain bounds whose `horizon_steps` is longer than the predictor's,
/// loaded as [`Role::Guard`]) and the weight λ of its J in the search's score
/// J_F̂ + λ·J_guard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GuardSpec {
    pub model: String,
    /// λ ≥ 0 (0: the server does not load the guard; taco-server `--guard-weight` overrides
    /// it).
    pub weight: f64,
    /// How the guard was trained (free text for GetModelInfo).
    #[serde(default)]
    pub description: String,
}

/// What a model file is loaded as: the predictor F̂ (and its screen and ensemble members),
/// whose horizon is [`HORIZON_STEPS`], or a horizon guard, whose horizon is longer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Role {
    #[default]
    Predictor,
    Guard,
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * b.abs().max(1.0)
}

pub(crate) fn mismatch(
    field: &'static str,
    expected: impl ToString,
    found: impl ToString,
) -> MetadataError {
    MetadataError::Mismatch {
        field,
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

/// First difference between two name lists, in words.
fn names_diff<S: AsRef<str>>(expected: &[S], found: &[String]) -> Option<String> {
    if found.len() != expected.len() {
        return Some(format!(
            "expected {} names, found {}",
            expected.len(),
            found.len()
        ));
    }
    expected
        .iter()
        .zip(found)
        .position(|(e, f)| e.as_ref() != f)
        .map(|i| {
            format!(
                "entry {i} is {:?}, expected {:?}",
                found[i],
                expected[i].as_ref()
            )
        })
}

/// Parses JSON into `T`, an error naming the field (`path` only names the source).
pub(crate) fn parse_json<T: serde::de::DeserializeOwned>(json: &str, path: &Path) -> Result<T> {
    let de = &mut serde_json::Deserializer::from_str(json);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let field = e.path().to_string();
        ModelError::Json {
            path: path.to_path_buf(),
            error: FieldError::new(field, e.into_inner().to_string()),
        }
    })
}

/// Reads and parses a JSON file into `T` ([`parse_json`]).
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_json(&text, path)
}

impl ModelMetadata {
    /// Parses metadata JSON (without validating it; see [`ModelMetadata::validate`]).
    /// `path` only names the source in errors.
    pub fn from_json_str(json: &str, path: &Path) -> Result<Self> {
        parse_json(json, path)
    }

    /// Reads, parses and validates a metadata file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_file_as(path, Role::Predictor)
    }

    /// Reads, parses and validates a metadata file as `role`.
    pub fn from_file_as(path: impl AsRef<Path>, role: Role) -> Result<Self> {
        let path = path.as_ref();
        let meta: Self = read_json(path)?;
        meta.validate_as(role)
            .map_err(|source| ModelError::Metadata {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(meta)
    }

    /// The model kind named by `name`.
    pub fn kind(&self) -> std::result::Result<ModelKind, MetadataError> {
        ModelKind::from_name(&self.name).ok_or_else(|| MetadataError::UnknownName {
            found: self.name.clone(),
        })
    }

    /// Checks the metadata against the crate's contract; returns the model kind.
    pub fn validate(&self) -> std::result::Result<ModelKind, MetadataError> {
        self.validate_as(Role::Predictor)
    }

    /// [`ModelMetadata::validate`] for a model loaded as `role`: a guard's horizon must be
    /// longer than [`HORIZON_STEPS`] (at most 10 000 steps), and it names no guard of its own.
    pub fn validate_as(&self, role: Role) -> std::result::Result<ModelKind, MetadataError> {
        if self.format != FORMAT {
            return Err(MetadataError::Format {
                expected: FORMAT,
                found: self.format.clone(),
            });
        }
        let kind = self.kind()?;
        if self.onnx.trim().is_empty() {
            return Err(MetadataError::OnnxPath {
                detail: "empty path".into(),
            });
        }
        if self
            .grad_onnx
            .as_deref()
            .is_some_and(|g| g.trim().is_empty())
        {
            return Err(MetadataError::GradOnnxPath {
                detail: "empty path".into(),
            });
        }
        if let Some(e) = &self.ensemble {
            let bad = |detail: String| Err(MetadataError::Ensemble { detail });
            if e.members.is_empty() {
                return bad("no members (omit `ensemble` for a single model)".into());
            }
            if let Some(i) = e.members.iter().position(|m| m.trim().is_empty()) {
                return bad(format!("members[{i}] is an empty path"));
            }
            if !(e.kappa.is_finite() && e.kappa >= 0.0) {
                return bad(format!("kappa must be finite and >= 0, got {}", e.kappa));
            }
        }
        if self.input_name != INPUT_NAME {
            return Err(mismatch(
                "input_name",
                format!("{INPUT_NAME:?}"),
                format!("{:?}", self.input_name),
            ));
        }
        if self.output_name != OUTPUT_NAME {
            return Err(mismatch(
                "output_name",
                format!("{OUTPUT_NAME:?}"),
                format!("{:?}", self.output_name),
            ));
        }
        let layout = kind.input_layout();
        if self.input_dim != layout.len() {
            return Err(mismatch("input_dim", layout.len(), self.input_dim));
        }
        if let Some(detail) = names_diff(&layout, &self.input_layout) {
            return Err(MetadataError::InputLayout { kind, detail });
        }
        if let Some(detail) = names_diff(&MEASURE_NAMES, &self.output_names) {
            return Err(MetadataError::OutputNames { detail });
        }
        if let Some(detail) = names_diff(&MEASURE_UNITS, &self.output_units) {
            return Err(MetadataError::OutputUnits { detail });
        }
        match role {
            Role::Predictor if self.horizon_steps != HORIZON_STEPS => {
                return Err(mismatch("horizon_steps", HORIZON_STEPS, self.horizon_steps));
            }
            Role::Guard if !(HORIZON_STEPS + 1..=10_000).contains(&self.horizon_steps) => {
                return Err(mismatch(
                    "horizon_steps",
                    format!("{}..=10000 (a guard's horizon)", HORIZON_STEPS + 1),
                    self.horizon_steps,
                ));
            }
            _ => {}
        }
        if let Some(g) = &self.guard {
            let bad = |detail: String| Err(MetadataError::Guard { detail });
            if role == Role::Guard {
                return bad("a guard names no guard of its own".into());
            }
            if g.model.trim().is_empty() {
                return bad("model is an empty path".into());
            }
            if !(g.weight.is_finite() && g.weight >= 0.0) {
                return bad(format!("weight must be finite and >= 0, got {}", g.weight));
            }
        }
        if !close(self.dt_s, CONTROL_DT_S) {
            return Err(mismatch("dt_s", CONTROL_DT_S, self.dt_s));
        }
        if self.lookahead_points != LOOKAHEAD_POINTS {
            return Err(mismatch(
                "lookahead_points",
                LOOKAHEAD_POINTS,
                self.lookahead_points,
            ));
        }
        if !close(self.lookahead_dt_s, LOOKAHEAD_DT_S) {
            return Err(mismatch(
                "lookahead_dt_s",
                LOOKAHEAD_DT_S,
                self.lookahead_dt_s,
            ));
        }
        if self.quaternion_order != QUATERNION_ORDER {
            return Err(mismatch(
                "quaternion_order",
                format!("{QUATERNION_ORDER:?}"),
                format!("{:?}", self.quaternion_order),
            ));
        }
        if self.gain_bounds.len() != NUM_GAINS {
            return Err(MetadataError::GainBounds {
                detail: format!(
                    "expected {NUM_GAINS} [lo, hi] pairs, found {}",
                    self.gain_bounds.len()
                ),
            });
        }
        for (i, [lo, hi]) in self.gain_bounds.iter().copied().enumerate() {
            let gain = taco_core::GAIN_NAMES[i];
            if !lo.is_finite() || !hi.is_finite() {
                return Err(MetadataError::GainBounds {
                    detail: format!("entry {i} ({gain}) is not finite: [{lo}, {hi}]"),
                });
            }
            if lo > hi {
                return Err(MetadataError::GainBounds {
                    detail: format!("entry {i} ({gain}) has lo > hi: [{lo}, {hi}]"),
                });
            }
        }
        match (
            kind.takes_airframe(),
            &self.airframe_names,
            &self.airframe_bounds,
        ) {
            (true, Some(names), Some(bounds)) => {
                if let Some(detail) = names_diff(&AIRFRAME_NAMES, names) {
                    return Err(MetadataError::Airframes {
                        field: "airframe_names",
                        detail,
                    });
                }
                let b: [[f64; 2]; AIRFRAME_DIM] =
                    bounds.clone().try_into().map_err(|b: Vec<[f64; 2]>| {
                        MetadataError::Airframes {
                            field: "airframe_bounds",
                            detail: format!(
                                "expected {AIRFRAME_DIM} [lo, hi] pairs, found {}",
                                b.len()
                            ),
                        }
                    })?;
                AirframeBounds(b)
                    .validate()
                    .map_err(|e| MetadataError::Airframes {
                        field: "airframe_bounds",
                        detail: e.to_string(),
                    })?;
            }
            (true, _, _) => {
                return Err(MetadataError::Airframes {
                    field: if self.airframe_names.is_none() {
                        "airframe_names"
                    } else {
                        "airframe_bounds"
                    },
                    detail: "a full_airframe model needs airframe_names and airframe_bounds".into(),
                });
            }
            (false, None, None) => {}
            (false, _, _) => {
                return Err(MetadataError::Airframes {
                    field: if self.airframe_names.is_some() {
                        "airframe_names"
                    } else {
                        "airframe_bounds"
                    },
                    detail: format!("belongs to full_airframe models, not {:?}", self.name),
                });
            }
        }
        if self.default_cost_weights.len() != NUM_MEASURES {
            return Err(MetadataError::CostWeights {
                detail: format!(
                    "expected {NUM_MEASURES} weights, found {}",
                    self.default_cost_weights.len()
                ),
            });
        }
        if let Some(i) = self
            .default_cost_weights
            .iter()
            .position(|w| !w.is_finite())
        {
            return Err(MetadataError::CostWeights {
                detail: format!(
                    "entry {i} ({}) is not finite: {}",
                    MEASURE_NAMES[i], self.default_cost_weights[i]
                ),
            });
        }
        Ok(kind)
    }

    /// The airframes a multi-airframe model serves (`None` for a single-airframe model, which
    /// serves [`taco_core::airframe::DEFAULT`] only); valid metadata has 15 pairs.
    pub fn airframe_box(&self) -> Option<AirframeBounds> {
        let b = self.airframe_bounds.as_ref()?;
        Some(AirframeBounds(std::array::from_fn(|i| b[i])))
    }

    /// The gain box (valid metadata has exactly 8 pairs).
    pub fn gain_box(&self) -> GainBounds {
        GainBounds(std::array::from_fn(|i| self.gain_bounds[i]))
    }

    /// Default cost weights w (valid metadata has exactly 8).
    pub fn default_weights(&self) -> [f64; NUM_MEASURES] {
        std::array::from_fn(|i| self.default_cost_weights[i])
    }

    /// The ONNX file, resolved relative to the directory of the metadata file `json_path`.
    pub fn onnx_path(&self, json_path: &Path) -> PathBuf {
        let dir = json_path.parent().unwrap_or_else(|| Path::new("."));
        dir.join(&self.onnx)
    }

    /// The screening model's metadata file (`screen_model`), if any, resolved like
    /// [`onnx_path`](Self::onnx_path).
    pub fn screen_model_path(&self, json_path: &Path) -> Option<PathBuf> {
        let dir = json_path.parent().unwrap_or_else(|| Path::new("."));
        self.screen_model.as_ref().map(|g| dir.join(g))
    }

    /// The proposal model's metadata file (`proposal_model`), if any, resolved like
    /// [`ModelMetadata::onnx_path`].
    pub fn proposal_model_path(&self, json_path: &Path) -> Option<PathBuf> {
        let dir = json_path.parent().unwrap_or(Path::new("."));
        self.proposal_model.as_ref().map(|g| dir.join(g))
    }

    /// The horizon guard's metadata file (`guard.model`), if any, resolved like
    /// [`ModelMetadata::onnx_path`].
    pub fn guard_path(&self, json_path: &Path) -> Option<PathBuf> {
        let dir = json_path.parent().unwrap_or_else(|| Path::new("."));
        self.guard.as_ref().map(|g| dir.join(&g.model))
    }

    /// The ensemble members' metadata files, resolved like [`ModelMetadata::onnx_path`]
    /// (empty without an ensemble).
    pub fn ensemble_paths(&self, json_path: &Path) -> Vec<PathBuf> {
        let dir = json_path.parent().unwrap_or(Path::new("."));
        self.ensemble
            .iter()
            .flat_map(|e| e.members.iter().map(|m| dir.join(m)))
            .collect()
    }

    /// FLOPs of one forward row (2 per multiply-add of the dense layers), from the hidden
    /// widths recorded in `training.hidden`; `None` when the metadata does not record them.
    pub fn flops_per_row(&self) -> Option<f64> {
        let hidden = self.training.get("hidden")?.as_array()?;
        let mut dims = vec![self.input_dim];
        for h in hidden {
            dims.push(usize::try_from(h.as_u64()?).ok()?);
        }
        dims.push(NUM_MEASURES);
        Some(dims.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum())
    }

    /// The gradient graph (`grad_onnx`), if any, resolved like [`onnx_path`](Self::onnx_path).
    pub fn grad_onnx_path(&self, json_path: &Path) -> Option<PathBuf> {
        let dir = json_path.parent().unwrap_or_else(|| Path::new("."));
        self.grad_onnx.as_ref().map(|g| dir.join(g))
    }
}
