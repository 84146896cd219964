//! The tuner service's requests and answers in domain terms — what the wire messages of
//! `taco.v1` mean once validated (`taco-proto` converts between the two; the server's engine
//! consumes and produces these). No wire types here.

use std::time::Duration;

use taco_sim::control::Gains;
use taco_sim::traj::PiecewisePolynomial;

use crate::adapt::{AdaptConfig, Adapted};
use crate::{GainBounds, NUM_GAINS, NUM_MEASURES, Observation, SearchConfig, VehicleQuery};

/// A request field that is invalid or outside a limit; `field` is its path in the request.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {msg}")]
pub struct InvalidField {
    pub field: String,
    pub msg: String,
}

impl InvalidField {
    pub fn new(field: impl Into<String>, msg: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            msg: msg.into(),
        }
    }
}

/// Gain names as the API spells them (fields of `taco.v1.Gains`), in gain order.
pub const GAIN_NAMES: [&str; NUM_GAINS] = [
    "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k_r", "k_omega",
];

/// Request size limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Vehicles per OptimizeGains request.
    pub max_vehicles: usize,
    /// Rows per PredictPerformance request.
    pub max_rows: usize,
    /// Candidate rows of one search round (vehicles × (N + N_r)); bounds the memory of a
    /// request.
    pub max_round_rows: usize,
    /// Pieces of an AdaptTrajectory trajectory (the null-space basis costs O(pieces³)).
    pub max_trajectory_pieces: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_vehicles: 256,
            max_rows: 65_536,
            max_round_rows: 1 << 18,
            max_trajectory_pieces: 64,
        }
    }
}

fn count_check(n: usize, max: usize, field: &str, what: &str) -> Result<(), InvalidField> {
    if n == 0 {
        Err(InvalidField::new(
            field,
            format!("at least one {what} is required"),
        ))
    } else if n > max {
        Err(InvalidField::new(
            field,
            format!("{n} {what}s exceed the server's limit of {max}"),
        ))
    } else {
        Ok(())
    }
}

impl Limits {
    /// 1 ≤ `n` ≤ `max_vehicles`, else INVALID_ARGUMENT `vehicles`.
    pub fn check_vehicles(&self, n: usize) -> Result<(), InvalidField> {
        count_check(n, self.max_vehicles, "vehicles", "vehicle")
    }

    /// 1 ≤ `n` ≤ `max_rows`, else INVALID_ARGUMENT `rows`.
    pub fn check_rows(&self, n: usize) -> Result<(), InvalidField> {
        count_check(n, self.max_rows, "rows", "row")
    }

    /// Every limit ≥ 1, else `config.<name>`.
    pub fn validate(&self) -> Result<(), InvalidField> {
        for (v, name) in [
            (self.max_vehicles, "max_vehicles"),
            (self.max_rows, "max_rows"),
            (self.max_round_rows, "max_round_rows"),
            (self.max_trajectory_pieces, "max_trajectory_pieces"),
        ] {
            if v == 0 {
                return Err(InvalidField::new(format!("config.{name}"), "must be >= 1"));
            }
        }
        Ok(())
    }
}

/// A random-search budget (paper §IV-B).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    pub uniform_samples: usize,
    pub perturbations: usize,
    pub iterations: usize,
    pub perturbation_std: f64,
}

impl Default for Budget {
    fn default() -> Self {
        let SearchConfig {
            uniform_samples,
            perturbations,
            iterations,
            perturbation_std,
        } = SearchConfig::default();
        Self {
            uniform_samples,
            perturbations,
            iterations,
            perturbation_std,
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
    pub fn resolve(&self, defaults: &Budget) -> Budget {
        Budget {
            uniform_samples: self.uniform_samples.unwrap_or(defaults.uniform_samples),
            perturbations: self.perturbations.unwrap_or(defaults.perturbations),
            iterations: self.iterations.unwrap_or(defaults.iterations),
            perturbation_std: self.perturbation_std.unwrap_or(defaults.perturbation_std),
        }
    }
}

/// OptimizeGains in domain terms.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimizeRequest {
    pub vehicles: Vec<VehicleQuery>,
    pub budget: BudgetRequest,
    /// `None`: seed 0 (deterministic).
    pub seed: Option<u64>,
}

/// The chosen gains of one vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct GainChoice {
    pub vehicle_id: String,
    pub gains: Gains,
    pub predicted: [f32; NUM_MEASURES],
    /// J = wᵀc with the vehicle's weights.
    pub cost: f64,
}

/// Work counters of one request.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Work {
    pub compute: Duration,
    pub forward_passes: usize,
    /// Rows evaluated for this request's vehicles.
    pub rows_evaluated: usize,
    /// Requests that shared the forward passes (1: ran alone).
    pub coalesced_requests: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct OptimizeOutcome {
    /// In request order.
    pub choices: Vec<GainChoice>,
    pub work: Work,
}

/// One PredictPerformance row: gains and the query they are evaluated for.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionRow {
    pub gains: Gains,
    pub query: VehicleQuery,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PredictOutcome {
    /// In row order.
    pub measures: Vec<[f32; NUM_MEASURES]>,
    pub work: Work,
}

/// AdaptTrajectory in domain terms (the trajectory, state, gains and optional weights are in
/// `problem`; `None` weights take the model's defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct AdaptRequest {
    pub trajectory: PiecewisePolynomial,
    pub obs: Observation,
    pub start_time_s: f64,
    pub gains: Gains,
    pub weights: Option<[f64; NUM_MEASURES]>,
    pub config: AdaptConfig,
    pub optimize_gains: bool,
    pub budget: BudgetRequest,
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct AdaptOutcome {
    pub adapted: Adapted,
    /// The request's gains (or the search's choice) with their prediction at t₀ on the adapted
    /// trajectory.
    pub gains: GainChoice,
    pub work: Work,
}

/// What GetModelInfo reports.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// `"full"` or `"notraj"`.
    pub name: String,
    pub version: String,
    pub input_layout: Vec<String>,
    pub output_names: Vec<String>,
    pub output_units: Vec<String>,
    pub gain_bounds: GainBounds,
    pub default_weights: [f64; NUM_MEASURES],
    pub horizon_steps: u32,
    pub dt_s: f64,
    pub lookahead_points: usize,
    pub lookahead_dt_s: f64,
    pub default_budget: Budget,
    pub limits: Limits,
    pub supports_adaptation: bool,
}
