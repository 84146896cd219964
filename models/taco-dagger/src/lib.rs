//! On-policy training states for the predictor (DAgger; issue #13).
//!
//! The predictor is only as good as it is on the states the vehicle visits when TACO itself
//! schedules the gains, and those drift far from the perturbed states of the base dataset. This
//! crate is the [`GainPolicy`] of `taco-sim`'s dataset generator that flies each closed-loop
//! flight with the tuner's own choice: every `closed_loop_gain_hold_s` (0.5 s, TACO's replanning
//! period) the random search of `taco-tuner` on the current model picks the gains from the
//! flight's state and its 1 s lookahead; with probability `explore` the flight takes uniform
//! gains instead. The sample gains and measures stay those of the generator (uniform gains,
//! true rollouts), so a round is: train → fly with the model → add the states → retrain.
//!
//! The policy searches as the server would: the budget's mode (Full, or Proposal when the
//! model names a gain proposal), the flight's current gains as the anchor the gain-scheduling
//! loop sends, and the model's horizon guard at its metadata's weight (or
//! [`TunerPolicyConfig::guard_weight`]), so a round's states are those the served tuner visits.
//!
//! Deterministic and sharded like `taco-sim datagen`: a flight's choices depend only on the
//! flight (its random stream and the search's stream `(seed, state_index · 2¹⁶ + replan)`), and
//! the search's result does not depend on which flights share a forward pass. It lives outside
//! the simulator so that taco-sim stays free of ONNX (ARCHITECTURE.md).

use std::path::{Path, PathBuf};

use rand::Rng;
use taco_core::{
    FieldError, GainBounds, Gains, ModelKind, NUM_GAINS, NUM_MEASURES, Observation, SearchBudget,
    SearchMode,
};
use taco_model::{ModelError, Predictor, Proposer, Role};
use taco_sim::datagen::{DatagenConfig, GainPolicy, PolicyFlight, query_lookahead, random_gains};
use taco_tuner::{BatchPredictor, GainProposer, Guard, Query, RngStream, SearchError};

/// Replans per flight the search's random streams leave room for (`state_index · 2¹⁶ + replan`).
pub const REPLAN_STRIDE: u64 = 1 << 16;

/// Why the on-policy generator failed.
#[derive(Debug, thiserror::Error)]
pub enum DaggerError {
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("gain search: {0}")]
    Search(#[from] SearchError<ModelError>),
    #[error("{0}")]
    Unsupported(String),
    #[error("hashing {path}: {source}", path = .path.display())]
    Hash {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The loaded model as the search's predictor (any number of rows per call).
struct Chunked(Predictor);

impl BatchPredictor for Chunked {
    type Error = ModelError;

    fn input_dim(&self) -> usize {
        self.0.input_dim()
    }

    fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>, ModelError> {
        self.0.predict_chunked(x, rows)
    }
}

/// The model's gain proposal as the search's proposer (any number of rows per call).
struct ChunkedProposer(Proposer);

impl GainProposer for ChunkedProposer {
    type Error = ModelError;

    fn input_dim(&self) -> usize {
        self.0.input_dim()
    }

    fn heads(&self) -> usize {
        self.0.heads()
    }

    fn propose(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_GAINS]>, ModelError> {
        self.0.propose_chunked(x, rows)
    }
}

/// Settings of the tuner policy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TunerPolicyConfig {
    /// Probability that a flight takes uniform gains instead of the tuner's at a replan.
    pub explore: f64,
    /// The search budget per replan; its mode picks the search (Full or Proposal; the
    /// server's defaults are [`SearchMode::default_budget`]).
    pub budget: SearchBudget,
    /// Seed of the search's random streams.
    pub seed: u64,
    /// λ of the model's horizon guard: `None` takes the metadata's weight, 0 flies unguarded
    /// (as `taco-server --guard-weight`). Ignored for a model without a guard.
    pub guard_weight: Option<f64>,
}

impl Default for TunerPolicyConfig {
    fn default() -> Self {
        Self {
            explore: 0.2,
            budget: SearchBudget::default(),
            seed: 0,
            guard_weight: None,
        }
    }
}

impl TunerPolicyConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        if !(0.0..=1.0).contains(&self.explore) {
            return Err(FieldError::new(
                "explore",
                format!("must be in [0, 1], got {}", self.explore),
            ));
        }
        if let Some(w) = self.guard_weight
            && !(w.is_finite() && w >= 0.0)
        {
            return Err(FieldError::new(
                "guard_weight",
                format!("must be finite and >= 0, got {w}"),
            ));
        }
        self.budget.validate().map_err(|e| e.under("budget"))
    }
}

/// The learned tuner as the closed-loop flights' [`GainPolicy`].
pub struct TunerPolicy {
    predictor: Chunked,
    /// The gain proposal (Proposal mode).
    proposer: Option<ChunkedProposer>,
    /// The horizon guard and its λ (a model with a guard, λ > 0).
    guard: Option<(Chunked, f64)>,
    kind: ModelKind,
    bounds: GainBounds,
    weights: [f64; NUM_MEASURES],
    cfg: TunerPolicyConfig,
    /// What the manifest records: the model files and their SHA-256.
    record: serde_json::Value,
}

/// The budget taco-server uses for `mode` on the model `json` when a request names only the
/// mode: in Proposal mode the proposal's own `search_budget` (issue 16; the multi-airframe
/// π's 0/24/2), else the mode's constant ([`SearchMode::default_budget`]). A model without a
/// proposal gets the constant here and fails in [`TunerPolicy::load`].
pub fn served_budget(json: &Path, mode: SearchMode) -> Result<SearchBudget, DaggerError> {
    if mode != SearchMode::Proposal {
        return Ok(mode.default_budget());
    }
    let meta = taco_model::ModelMetadata::from_file(json)?;
    let Some(path) = meta.proposal_model_path(json) else {
        return Ok(SearchBudget::PROPOSAL);
    };
    Ok(taco_model::ProposalMetadata::from_file(&path)?.budget())
}

impl TunerPolicy {
    /// The policy of the model `json` (its metadata; the ONNX file beside it, and the gain
    /// proposal and horizon guard it names).
    pub fn load(json: &Path, cfg: TunerPolicyConfig) -> Result<Self, DaggerError> {
        cfg.validate()?;
        let predictor = Predictor::load(json)?;
        let hash = |p: &Path| {
            taco_sim::dataset::sha256_file(p).map_err(|source| DaggerError::Hash {
                path: p.to_path_buf(),
                source,
            })
        };
        let meta = predictor.metadata();
        let proposer = match cfg.budget.mode {
            SearchMode::Full => None,
            SearchMode::Proposal => {
                let Some(path) = meta.proposal_model_path(json) else {
                    return Err(DaggerError::Unsupported(format!(
                        "mode proposal: the model {} names no proposal_model",
                        json.display()
                    )));
                };
                let pi = Proposer::load_for(&path, &predictor, predictor.config())?;
                Some((ChunkedProposer(pi), hash(&path)?))
            }
            SearchMode::Cascade => {
                return Err(DaggerError::Unsupported(
                    "mode cascade: the on-policy flights search in full or proposal mode".into(),
                ));
            }
        };
        let guard = match meta.guard.as_ref().zip(meta.guard_path(json)) {
            Some((spec, path)) => {
                let weight = cfg.guard_weight.unwrap_or(spec.weight);
                if weight > 0.0 {
                    let g = Predictor::load_as(&path, predictor.config().clone(), Role::Guard)?;
                    if g.input_dim() != predictor.input_dim() {
                        return Err(DaggerError::Unsupported(format!(
                            "the guard {} takes {} inputs, the model {}",
                            path.display(),
                            g.input_dim(),
                            predictor.input_dim()
                        )));
                    }
                    let sha = hash(&path)?;
                    Some((Chunked(g), weight, sha))
                } else {
                    None
                }
            }
            None => None,
        };
        let record = serde_json::json!({
            "kind": "taco-tuner",
            "model": json.display().to_string(),
            "model_name": meta.name,
            "metadata_sha256": hash(json)?,
            "onnx_sha256": hash(predictor.onnx_path())?,
            "mode": cfg.budget.mode.name(),
            "proposal_sha256": proposer.as_ref().map(|(_, sha)| sha),
            "guard": guard.as_ref().map(|(g, weight, sha)| serde_json::json!({
                "model": g.0.json_path().display().to_string(),
                "metadata_sha256": sha,
                "weight": weight,
            })),
            "explore": cfg.explore,
            "budget": cfg.budget,
            "search_seed": cfg.seed,
        });
        Ok(Self {
            kind: predictor.kind(),
            bounds: predictor.gain_bounds(),
            weights: predictor.default_weights(),
            predictor: Chunked(predictor),
            proposer: proposer.map(|(p, _)| p),
            guard: guard.map(|(g, w, _)| (g, w)),
            cfg,
            record,
        })
    }

    /// The search of [`TunerPolicyConfig::budget`]'s mode on `queries`.
    fn search(&mut self, queries: &[Query]) -> Result<Vec<taco_tuner::Choice>, DaggerError> {
        let guard = self.guard.as_mut().map(|(predictor, weight)| Guard {
            predictor,
            weight: *weight,
        });
        let (choices, _) = match self.proposer.as_mut() {
            Some(pi) => taco_tuner::proposal_search_guarded(
                pi,
                &mut self.predictor,
                guard,
                &self.bounds,
                queries,
                &self.cfg.budget,
            )?,
            None => taco_tuner::search_guarded(
                &mut self.predictor,
                guard,
                &self.bounds,
                queries,
                &self.cfg.budget,
            )?,
        };
        Ok(choices)
    }
}

impl GainPolicy for TunerPolicy {
    type Error = DaggerError;

    fn choose(
        &mut self,
        cfg: &DatagenConfig,
        flights: &mut [PolicyFlight<'_>],
    ) -> Result<Vec<Gains>, DaggerError> {
        let mut out: Vec<Option<Gains>> = vec![None; flights.len()];
        let mut queries = Vec::new();
        let mut asked = Vec::new();
        for (i, f) in flights.iter_mut().enumerate() {
            if f.rng.random::<f64>() < self.cfg.explore {
                out[i] = Some(random_gains(cfg, &mut *f.rng));
                continue;
            }
            let s = &f.state;
            let obs = Observation {
                vel_world_m_s: s.vel_world_m_s,
                quat_xyzw: s.quat_xyzw,
                omega_body_rad_s: s.omega_body_rad_s,
                pos_world_m: Some(s.pos_world_m),
            };
            let la = query_lookahead(f.trajectory, f.t_s, s.pos_world_m);
            // The flight's own airframe (a multi-airframe dataset draws one per run of
            // samples; a vehicle outside the X family can only be served by a model that
            // does not take the airframe).
            let airframe = cfg
                .vehicle
                .airframe()
                .unwrap_or(taco_core::airframe::DEFAULT);
            let context = self.kind.context(&obs, &la, &airframe);
            if context.iter().any(|v| !v.is_finite()) {
                // A diverged flight: its state is never used; fly anything deterministic.
                out[i] = Some(Gains::NOMINAL);
                continue;
            }
            queries.push(Query {
                context,
                weights: self.weights,
                rng: RngStream::new(
                    self.cfg.seed,
                    f.state_index.wrapping_mul(REPLAN_STRIDE) + f.replan % REPLAN_STRIDE,
                ),
                current: f.gains.map(|g| g.to_array()),
            });
            asked.push(i);
        }
        if !queries.is_empty() {
            let choices = self.search(&queries)?;
            for (i, c) in asked.into_iter().zip(choices) {
                out[i] = Some(Gains::from_array(c.gains));
            }
        }
        Ok(out
            .into_iter()
            .map(|g| g.unwrap_or(Gains::NOMINAL))
            .collect())
    }

    fn describe(&self) -> Option<serde_json::Value> {
        Some(self.record.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_is_validated() {
        assert!(TunerPolicyConfig::default().validate().is_ok());
        let bad = TunerPolicyConfig {
            explore: 1.5,
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "explore");
        let bad = TunerPolicyConfig {
            budget: SearchBudget {
                uniform_samples: 0,
                ..SearchBudget::default()
            },
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "budget.uniform_samples");
    }
}
