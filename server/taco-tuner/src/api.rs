//! The tuner service's requests and answers in domain terms — what the wire messages of
//! `taco.v1` mean once validated (`taco-proto` converts between the two; the server's engine
//! consumes and produces these). No wire types here.

use std::time::Duration;

use taco_core::{Airframe, AirframeBounds};
use taco_core::{
    Answer, BudgetRequest, FieldError, GainBounds, Gains, NUM_MEASURES, Observation, SearchBudget,
    SearchMode, Selection, VehicleQuery,
};
use taco_sim::traj::PiecewisePolynomial;

use crate::adapt::{AdaptConfig, Adapted};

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

/// Most milliseconds a TuneStream message's `deadline_ms` may ask for (a minute: far beyond
/// any replanning period, so a larger value is a unit mistake).
pub const MAX_STREAM_DEADLINE_MS: u32 = 60_000;

/// A TuneStream message's `deadline_ms` (absent: no deadline) as a duration, or
/// INVALID_ARGUMENT `deadline_ms` outside 1 ..= [`MAX_STREAM_DEADLINE_MS`].
pub fn stream_deadline(deadline_ms: Option<u32>) -> Result<Option<Duration>, FieldError> {
    match deadline_ms {
        None => Ok(None),
        Some(ms @ 1..=MAX_STREAM_DEADLINE_MS) => Ok(Some(Duration::from_millis(u64::from(ms)))),
        Some(ms) => Err(FieldError::new(
            "deadline_ms",
            format!(
                "{ms} ms is outside 1 ..= {MAX_STREAM_DEADLINE_MS} ms (leave it out for no deadline)"
            ),
        )),
    }
}

fn count_check(n: usize, max: usize, field: &str, what: &str) -> Result<(), FieldError> {
    if n == 0 {
        Err(FieldError::new(
            field,
            format!("at least one {what} is required"),
        ))
    } else if n > max {
        Err(FieldError::new(
            field,
            format!("{n} {what}s exceed the server's limit of {max}"),
        ))
    } else {
        Ok(())
    }
}

impl Limits {
    /// 1 ≤ `n` ≤ `max_vehicles`, else INVALID_ARGUMENT `vehicles`.
    pub fn check_vehicles(&self, n: usize) -> Result<(), FieldError> {
        count_check(n, self.max_vehicles, "vehicles", "vehicle")
    }

    /// 1 ≤ `n` ≤ `max_rows`, else INVALID_ARGUMENT `rows`.
    pub fn check_rows(&self, n: usize) -> Result<(), FieldError> {
        count_check(n, self.max_rows, "rows", "row")
    }

    /// Every limit ≥ 1, else `config.<name>`.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (v, name) in [
            (self.max_vehicles, "max_vehicles"),
            (self.max_rows, "max_rows"),
            (self.max_round_rows, "max_round_rows"),
            (self.max_trajectory_pieces, "max_trajectory_pieces"),
        ] {
            if v == 0 {
                return Err(FieldError::new(format!("config.{name}"), "must be >= 1"));
            }
        }
        Ok(())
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
    /// The selection rule that answered.
    pub selection: Selection,
    /// Which candidate it answered with (argmin: always the search's).
    pub answer: Answer,
    /// Pessimistic rule: the ensemble's mean and standard deviation of J for the answer.
    pub ensemble: Option<(f64, f64)>,
    /// A model with a horizon guard: the guard's J for the answer.
    pub guard_cost: Option<f64>,
}

impl GainChoice {
    /// A prediction for given gains that no search or rule chose (AdaptTrajectory without
    /// the gain search).
    pub fn given(
        vehicle_id: String,
        gains: Gains,
        predicted: [f32; NUM_MEASURES],
        cost: f64,
    ) -> Self {
        Self {
            vehicle_id,
            gains,
            predicted,
            cost,
            selection: Selection::Argmin,
            answer: Answer::CurrentGains,
            ensemble: None,
            guard_cost: None,
        }
    }
}

/// Work counters of one request.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Work {
    pub compute: Duration,
    pub forward_passes: usize,
    /// Rows of F̂ evaluated for this request's vehicles.
    pub rows_evaluated: usize,
    /// Rows of the screening predictor F̂_s (cascade searches).
    pub screen_rows_evaluated: usize,
    /// Rows of the proposal network π (proposal searches: one per vehicle).
    pub proposal_rows_evaluated: usize,
    /// Rows of the pessimistic selection on the ensemble members other than F̂ (its rows on F̂
    /// are in `rows_evaluated`).
    pub ensemble_rows_evaluated: usize,
    /// Rows of the horizon guard (the same candidates as the search's rows on F̂).
    pub guard_rows_evaluated: usize,
    /// FLOPs of those rows on all the networks, in millions (0 when the model metadata does not
    /// record its layer widths).
    pub predictor_mflops: f64,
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
    pub default_budget: SearchBudget,
    pub limits: Limits,
    pub supports_adaptation: bool,
    /// Every mode the server answers.
    pub search_modes: Vec<SearchModeInfo>,
    /// Every selection rule the server answers (the default one is `default_budget.selection`).
    pub selection_rules: Vec<SelectionInfo>,
    /// The airframes the model serves.
    pub airframes: AirframeInfo,
    /// The horizon guard, when the model has one and it is on.
    pub guard: Option<GuardInfo>,
}

/// A model's horizon guard as GetModelInfo reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardInfo {
    /// Its metadata file name.
    pub model: String,
    /// λ in the search's score J_F̂ + λ·J_guard.
    pub weight: f64,
    pub horizon_steps: u32,
    pub description: String,
}

/// The airframes a model serves (issue 16).
#[derive(Debug, Clone, PartialEq)]
pub struct AirframeInfo {
    /// The preset names inside `bounds`.
    pub presets: Vec<String>,
    /// The admissible range of every parameter: a multi-airframe model's training ranges, the
    /// one point [`taco_core::airframe::DEFAULT`] for a single-airframe model.
    pub bounds: AirframeBounds,
}

impl AirframeInfo {
    /// The airframes of a model: `bounds` from its metadata, or the default airframe alone.
    pub fn new(bounds: Option<AirframeBounds>) -> Self {
        let bounds = bounds.unwrap_or_else(|| {
            AirframeBounds::enclosing([&taco_core::airframe::DEFAULT]).expect("one airframe")
        });
        let presets = taco_core::airframe::PRESETS
            .iter()
            .filter(|(_, a)| bounds.check(a).is_ok())
            .map(|(n, _)| n.to_string())
            .collect();
        Self { presets, bounds }
    }

    /// Whether the model serves `airframe` (`None`: [`taco_core::airframe::DEFAULT`]); the
    /// error names the first parameter outside the bounds.
    pub fn check(&self, airframe: Option<&Airframe>) -> Result<(), FieldError> {
        self.bounds
            .check(airframe.unwrap_or(&taco_core::airframe::DEFAULT))
    }
}

/// One selection rule as GetModelInfo describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct SelectionInfo {
    pub rule: Selection,
    pub description: String,
    /// Predictors scoring the finalists (F̂ included; 1 for argmin).
    pub ensemble_members: usize,
    /// Pessimistic: κ; 0 otherwise.
    pub kappa: f64,
    /// Pessimistic: the members' files and how they were trained; empty otherwise.
    pub ensemble: String,
}

/// One search mode as GetModelInfo describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct SearchModeInfo {
    pub mode: SearchMode,
    pub description: String,
    /// What a request naming only this mode gets.
    pub default_budget: SearchBudget,
    /// Predictor MFLOPs per vehicle at that budget (cascade: a vehicle that sends its current
    /// gains).
    pub mflops_per_vehicle: f64,
    /// Cascade: the screening model (name and version); empty otherwise.
    pub screen_model: String,
    /// Proposal: the proposal model (name and heads); empty otherwise.
    pub proposal_model: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_deadlines_within_bounds_others_name_the_field() {
        assert_eq!(stream_deadline(None), Ok(None));
        assert_eq!(stream_deadline(Some(1)), Ok(Some(Duration::from_millis(1))));
        assert_eq!(
            stream_deadline(Some(MAX_STREAM_DEADLINE_MS)),
            Ok(Some(Duration::from_secs(60)))
        );
        for bad in [0, MAX_STREAM_DEADLINE_MS + 1, u32::MAX] {
            let e = stream_deadline(Some(bad)).unwrap_err();
            assert_eq!(e.field, "deadline_ms");
            assert!(e.msg.contains(&bad.to_string()), "{e}");
        }
    }
}
