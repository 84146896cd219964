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
//! Deterministic and sharded like `taco-sim datagen`: a flight's choices depend only on the
//! flight (its random stream and the search's stream `(seed, state_index · 2¹⁶ + replan)`), and
//! the search's result does not depend on which flights share a forward pass. It lives outside
//! the simulator so that taco-sim stays free of ONNX (ARCHITECTURE.md).

use std::path::{Path, PathBuf};

use rand::Rng;
use taco_core::{
    FieldError, GainBounds, Gains, ModelKind, NUM_MEASURES, Observation, SearchBudget,
};
use taco_model::{ModelError, Predictor};
use taco_sim::datagen::{DatagenConfig, GainPolicy, PolicyFlight, query_lookahead, random_gains};
use taco_tuner::{BatchPredictor, Query, RngStream, SearchError};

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

/// Settings of the tuner policy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TunerPolicyConfig {
    /// Probability that a flight takes uniform gains instead of the tuner's at a replan.
    pub explore: f64,
    /// The search budget per replan (the server's default is 256 + 2 × 512 rows).
    pub budget: SearchBudget,
    /// Seed of the search's random streams.
    pub seed: u64,
}

impl Default for TunerPolicyConfig {
    fn default() -> Self {
        Self {
            explore: 0.2,
            budget: SearchBudget::default(),
            seed: 0,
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
        self.budget.validate().map_err(|e| e.under("budget"))
    }
}

/// The learned tuner as the closed-loop flights' [`GainPolicy`].
pub struct TunerPolicy {
    predictor: Chunked,
    kind: ModelKind,
    bounds: GainBounds,
    weights: [f64; NUM_MEASURES],
    cfg: TunerPolicyConfig,
    /// What the manifest records: the model files and their SHA-256.
    record: serde_json::Value,
}

impl TunerPolicy {
    /// The policy of the model `json` (its metadata; the ONNX file beside it).
    pub fn load(json: &Path, cfg: TunerPolicyConfig) -> Result<Self, DaggerError> {
        cfg.validate()?;
        let predictor = Predictor::load(json)?;
        let hash = |p: &Path| {
            taco_sim::dataset::sha256_file(p).map_err(|source| DaggerError::Hash {
                path: p.to_path_buf(),
                source,
            })
        };
        let record = serde_json::json!({
            "kind": "taco-tuner",
            "model": json.display().to_string(),
            "model_name": predictor.metadata().name,
            "metadata_sha256": hash(json)?,
            "onnx_sha256": hash(predictor.onnx_path())?,
            "explore": cfg.explore,
            "budget": cfg.budget,
            "search_seed": cfg.seed,
        });
        Ok(Self {
            kind: predictor.kind(),
            bounds: predictor.gain_bounds(),
            weights: predictor.default_weights(),
            predictor: Chunked(predictor),
            cfg,
            record,
        })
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
                current: None,
            });
            asked.push(i);
        }
        if !queries.is_empty() {
            let (choices, _) = taco_tuner::search(
                &mut self.predictor,
                &self.bounds,
                &queries,
                &self.cfg.budget,
            )?;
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
