//! What a vehicle asks the tuner and how hard the tuner may search, in domain terms: the
//! clients build these, `taco-proto` converts them to and from the wire, the server's search
//! consumes them. A trajectory reference on the wire is sampled into the lookahead when it is
//! converted, so a query always carries τ̄.

use serde::{Deserialize, Serialize};

use crate::error::FieldError;
use crate::layout::{Lookahead, ModelKind, Observation};
use crate::measures::NUM_MEASURES;

/// One vehicle's question to the tuner.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleQuery {
    pub vehicle_id: String,
    pub obs: Observation,
    /// τ̄ relative to the vehicle's position.
    pub lookahead: Lookahead,
    /// Cost weights w of J = wᵀc; `None` takes the model's defaults.
    pub weights: Option<[f64; NUM_MEASURES]>,
}

impl VehicleQuery {
    /// The model context after the gains.
    pub fn context(&self, kind: ModelKind) -> Vec<f32> {
        kind.context(&self.obs, &self.lookahead)
    }
}

/// The random-search budget (paper §IV-B): N uniform candidates, then `iterations` rounds of
/// N_r Gaussian perturbations of the best so far plus N fresh uniform ones.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SearchBudget {
    /// N: uniform samples in the first round and in every iteration.
    pub uniform_samples: usize,
    /// N_r: Gaussian perturbations of the best candidate per iteration.
    pub perturbations: usize,
    /// Refinement iterations after the first round.
    pub iterations: usize,
    /// Perturbation standard deviation as a fraction of each gain's bound width.
    pub perturbation_std: f64,
}

impl Default for SearchBudget {
    fn default() -> Self {
        Self {
            uniform_samples: 256,
            perturbations: 256,
            iterations: 2,
            perturbation_std: 0.05,
        }
    }
}

impl SearchBudget {
    /// Upper bound on candidates per vehicle; budgets above it are refused.
    pub const MAX_CANDIDATES_PER_VEHICLE: usize = 1 << 16;

    /// Candidates evaluated per vehicle.
    pub fn candidates_per_vehicle(&self) -> usize {
        self.uniform_samples + self.iterations * (self.perturbations + self.uniform_samples)
    }

    /// N ≥ 1, σ ∈ (0, 1], at most [`Self::MAX_CANDIDATES_PER_VEHICLE`] candidates.
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.uniform_samples == 0 {
            return Err(FieldError::new("uniform_samples", "must be >= 1"));
        }
        if !(self.perturbation_std.is_finite()
            && self.perturbation_std > 0.0
            && self.perturbation_std <= 1.0)
        {
            return Err(FieldError::new(
                "perturbation_std",
                format!("must be in (0, 1], got {}", self.perturbation_std),
            ));
        }
        let n = self
            .uniform_samples
            .checked_add(self.perturbations)
            .and_then(|r| r.checked_mul(self.iterations))
            .and_then(|r| r.checked_add(self.uniform_samples));
        match n {
            Some(n) if n <= Self::MAX_CANDIDATES_PER_VEHICLE => Ok(()),
            _ => Err(FieldError::new(
                "budget",
                format!(
                    "more than {} candidates per vehicle",
                    Self::MAX_CANDIDATES_PER_VEHICLE
                ),
            )),
        }
    }
}

/// A request's budget: `None` fields take the server's defaults.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BudgetRequest {
    pub uniform_samples: Option<usize>,
    pub perturbations: Option<usize>,
    pub iterations: Option<usize>,
    pub perturbation_std: Option<f64>,
}

impl BudgetRequest {
    /// The whole budget, as a request that overrides every default.
    pub fn exactly(b: SearchBudget) -> Self {
        let SearchBudget {
            uniform_samples,
            perturbations,
            iterations,
            perturbation_std,
        } = b;
        Self {
            uniform_samples: Some(uniform_samples),
            perturbations: Some(perturbations),
            iterations: Some(iterations),
            perturbation_std: Some(perturbation_std),
        }
    }

    /// `Some(self)` unless every field takes the default (`None`: send no budget at all).
    pub fn overrides(self) -> Option<Self> {
        (self != Self::default()).then_some(self)
    }

    pub fn resolve(&self, defaults: &SearchBudget) -> SearchBudget {
        SearchBudget {
            uniform_samples: self.uniform_samples.unwrap_or(defaults.uniform_samples),
            perturbations: self.perturbations.unwrap_or(defaults.perturbations),
            iterations: self.iterations.unwrap_or(defaults.iterations),
            perturbation_std: self.perturbation_std.unwrap_or(defaults.perturbation_std),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_counts_and_limits() {
        let b = SearchBudget::default();
        assert_eq!(b.candidates_per_vehicle(), 256 + 2 * 512);
        assert!(b.validate().is_ok());
        let big = SearchBudget {
            iterations: usize::MAX,
            ..b
        };
        assert_eq!(big.validate().unwrap_err().field, "budget");
        let zero = SearchBudget {
            uniform_samples: 0,
            ..b
        };
        assert_eq!(zero.validate().unwrap_err().field, "uniform_samples");
    }

    #[test]
    fn requests_resolve_against_defaults() {
        let d = SearchBudget::default();
        let r = BudgetRequest {
            iterations: Some(5),
            ..Default::default()
        };
        assert_eq!(r.resolve(&d).iterations, 5);
        assert_eq!(r.resolve(&d).uniform_samples, d.uniform_samples);
        let exact = SearchBudget {
            uniform_samples: 7,
            perturbations: 3,
            iterations: 1,
            perturbation_std: 0.2,
        };
        assert_eq!(BudgetRequest::exactly(exact).resolve(&d), exact);
    }
}
