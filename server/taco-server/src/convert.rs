//! Whole requests and answers of `taco.v1.GainTuner`: wire ↔ the domain types of
//! `taco_tuner::api`, for the service (`crate::service`). Requests are validated here (with the
//! field conversions of `taco-proto`); every error names its field path. This is the server's
//! gRPC adapter, so that `taco-proto` (which clients link) never depends on the search crate.

use std::time::Duration;

use taco_core::error::finite;
use taco_core::{AIRFRAME_NAMES, FieldError, GAIN_NAMES};
use taco_proto::{
    answer_to_pb, budget_from_pb, budget_to_pb, gains_from_pb, gains_to_pb, measures_to_pb,
    observation_from_pb, pb, polynomial_from_pb, polynomial_to_pb, prediction_row_from_pb,
    search_mode_to_pb, selection_to_pb, vehicle_query_from_pb, weights_from_pb, weights_to_pb,
};
use taco_tuner::adapt::AdaptConfig;
use taco_tuner::api::{
    AdaptOutcome, AdaptRequest, AirframeInfo, GainChoice, GuardInfo, Limits, ModelInfo,
    OptimizeOutcome, OptimizeRequest, PredictOutcome, PredictionRow, SearchModeInfo, SelectionInfo,
    Work,
};

/// Validates and converts an OptimizeGains request (the vehicle count is checked before any
/// vehicle is converted).
pub fn optimize_request(
    req: pb::OptimizeGainsRequest,
    limits: &Limits,
) -> Result<OptimizeRequest, FieldError> {
    let pb::OptimizeGainsRequest {
        vehicles,
        budget,
        seed,
    } = req;
    limits.check_vehicles(vehicles.len())?;
    let vehicles = vehicles
        .into_iter()
        .enumerate()
        .map(|(i, v)| vehicle_query_from_pb(v).map_err(|e| e.under(&format!("vehicles[{i}]"))))
        .collect::<Result<Vec<_>, FieldError>>()?;
    Ok(OptimizeRequest {
        vehicles,
        budget: budget_from_pb(budget)?,
        seed,
    })
}

/// Validates and converts a PredictPerformance request.
pub fn predict_request(
    req: pb::PredictPerformanceRequest,
    limits: &Limits,
) -> Result<Vec<PredictionRow>, FieldError> {
    let pb::PredictPerformanceRequest { rows } = req;
    limits.check_rows(rows.len())?;
    rows.into_iter()
        .enumerate()
        .map(|(i, r)| {
            prediction_row_from_pb(r)
                .map(|(gains, query)| PredictionRow { gains, query })
                .map_err(|e| e.under(&format!("rows[{i}]")))
        })
        .collect()
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

pub fn timing_to_pb(queue: Duration, w: &Work) -> pb::Timing {
    let Work {
        compute,
        forward_passes,
        rows_evaluated,
        screen_rows_evaluated,
        proposal_rows_evaluated,
        ensemble_rows_evaluated,
        guard_rows_evaluated,
        predictor_mflops,
        coalesced_requests,
    } = *w;
    pb::Timing {
        queue_ms: ms(queue),
        compute_ms: ms(compute),
        forward_passes: u32::try_from(forward_passes).unwrap_or(u32::MAX),
        rows_evaluated: rows_evaluated as u64,
        coalesced_requests: u32::try_from(coalesced_requests).unwrap_or(u32::MAX),
        screen_rows_evaluated: screen_rows_evaluated as u64,
        proposal_rows_evaluated: proposal_rows_evaluated as u64,
        ensemble_rows_evaluated: ensemble_rows_evaluated as u64,
        guard_rows_evaluated: guard_rows_evaluated as u64,
        predictor_mflops,
    }
}

fn choice_to_pb(c: GainChoice) -> pb::GainChoice {
    let GainChoice {
        vehicle_id,
        gains,
        predicted,
        cost,
        selection,
        answer,
        ensemble,
        guard_cost,
    } = c;
    pb::GainChoice {
        vehicle_id,
        gains: Some(gains_to_pb(&gains)),
        predicted: Some(measures_to_pb(&predicted)),
        predicted_cost: cost,
        selection: selection_to_pb(selection) as i32,
        answer: answer_to_pb(answer) as i32,
        ensemble_cost_mean: ensemble.map(|e| e.0),
        ensemble_cost_std: ensemble.map(|e| e.1),
        guard_cost,
    }
}

/// One TuneStream message → a one-vehicle OptimizeGains request (fields under `query`).
pub fn stream_request(
    msg: pb::TuneStreamRequest,
    _limits: &Limits,
) -> Result<(OptimizeRequest, Option<Duration>), FieldError> {
    let pb::TuneStreamRequest {
        sequence: _,
        query,
        budget,
        seed,
        deadline_ms,
    } = msg;
    let deadline = taco_tuner::api::stream_deadline(deadline_ms)?;
    let query = query.ok_or_else(|| FieldError::new("query", "required"))?;
    let vehicle = vehicle_query_from_pb(query).map_err(|e| e.under("query"))?;
    let req = OptimizeRequest {
        vehicles: vec![vehicle],
        budget: budget_from_pb(budget)?,
        seed,
    };
    Ok((req, deadline))
}

pub fn stream_response(
    sequence: u64,
    out: OptimizeOutcome,
    queue: Duration,
) -> pb::TuneStreamResponse {
    let OptimizeOutcome { choices, work } = out;
    pb::TuneStreamResponse {
        sequence,
        result: choices
            .into_iter()
            .next()
            .map(|c| pb::tune_stream_response::Result::Choice(choice_to_pb(c))),
        timing: Some(timing_to_pb(queue, &work)),
    }
}

/// Validates and converts an AdaptTrajectory request; zero step settings take the defaults.
pub fn adapt_request(
    req: pb::AdaptTrajectoryRequest,
    limits: &Limits,
) -> Result<AdaptRequest, FieldError> {
    let pb::AdaptTrajectoryRequest {
        trajectory,
        state,
        start_time_s,
        gains,
        weights,
        steps,
        step_size,
        max_step_m,
        eval_period_s,
        optimize_gains,
        budget,
        seed,
    } = req;
    if let Some(t) = &trajectory
        && t.pieces.len() > limits.max_trajectory_pieces
    {
        return Err(FieldError::new(
            "trajectory.pieces",
            format!(
                "{} pieces exceed the server's limit of {}",
                t.pieces.len(),
                limits.max_trajectory_pieces
            ),
        ));
    }
    let trajectory = polynomial_from_pb(trajectory, "trajectory")?;
    let obs = observation_from_pb(state, "state")?;
    if obs.pos_world_m.is_none() {
        return Err(FieldError::new(
            "state.position_world_m",
            "required for adaptation",
        ));
    }
    let gains = gains_from_pb(gains, "gains")?;
    let weights = weights_from_pb(weights, "weights")?;
    let d = AdaptConfig::default();
    let real = |v: f64, name: &str, default: f64| -> Result<f64, FieldError> {
        if !v.is_finite() || v < 0.0 {
            Err(FieldError::new(
                name,
                format!("must be finite and >= 0 (0 = default), got {v}"),
            ))
        } else if v == 0.0 {
            Ok(default)
        } else {
            Ok(v)
        }
    };
    finite("start_time_s", start_time_s)?;
    Ok(AdaptRequest {
        trajectory,
        obs,
        start_time_s,
        gains,
        weights,
        config: AdaptConfig {
            steps: if steps == 0 { d.steps } else { steps as usize },
            step_size: real(step_size, "step_size", d.step_size)?,
            max_step_m: real(max_step_m, "max_step_m", d.max_step_m)?,
            eval_period_s: real(eval_period_s, "eval_period_s", d.eval_period_s)?,
        },
        optimize_gains,
        budget: budget_from_pb(budget)?,
        seed,
    })
}

pub fn adapt_response(out: AdaptOutcome, queue: Duration) -> pb::AdaptTrajectoryResponse {
    let AdaptOutcome {
        adapted,
        gains,
        work,
    } = out;
    let taco_tuner::adapt::Adapted {
        trajectory,
        initial_cost,
        final_cost,
        cost_per_step,
        evaluation_points,
        max_constraint_residual,
        first_gradient_norm: _,
    } = adapted;
    pb::AdaptTrajectoryResponse {
        trajectory: Some(polynomial_to_pb(&trajectory)),
        initial_predicted_cost: initial_cost,
        final_predicted_cost: final_cost,
        cost_per_step,
        evaluation_points: u32::try_from(evaluation_points).unwrap_or(u32::MAX),
        max_constraint_residual,
        gains: Some(choice_to_pb(gains)),
        timing: Some(timing_to_pb(queue, &work)),
    }
}

/// The answer of `model` (its `name version`).
pub fn optimize_response(
    out: OptimizeOutcome,
    queue: Duration,
    model: &str,
) -> pb::OptimizeGainsResponse {
    let OptimizeOutcome { choices, work } = out;
    pb::OptimizeGainsResponse {
        choices: choices.into_iter().map(choice_to_pb).collect(),
        timing: Some(timing_to_pb(queue, &work)),
        model: model.into(),
    }
}

/// The answer of `model` (its `name version`).
pub fn predict_response(
    out: PredictOutcome,
    queue: Duration,
    model: &str,
) -> pb::PredictPerformanceResponse {
    let PredictOutcome { measures, work } = out;
    pb::PredictPerformanceResponse {
        measures: measures.iter().map(measures_to_pb).collect(),
        timing: Some(timing_to_pb(queue, &work)),
        model: model.into(),
    }
}

pub fn model_info_to_pb(info: &ModelInfo) -> pb::ModelInfo {
    let ModelInfo {
        name,
        version,
        input_layout,
        output_names,
        output_units,
        gain_bounds,
        default_weights,
        horizon_steps,
        dt_s,
        lookahead_points,
        lookahead_dt_s,
        default_budget,
        limits,
        supports_adaptation,
        search_modes,
        selection_rules,
        airframes,
        guard,
    } = info;
    pb::ModelInfo {
        name: name.clone(),
        version: version.clone(),
        input_layout: input_layout.clone(),
        output_names: output_names.clone(),
        output_units: output_units.clone(),
        gain_bounds: GAIN_NAMES
            .iter()
            .zip(gain_bounds.0)
            .map(|(n, [min, max])| pb::GainBound {
                name: (*n).into(),
                min,
                max,
            })
            .collect(),
        default_weights: Some(weights_to_pb(default_weights)),
        horizon_steps: *horizon_steps,
        dt_s: *dt_s,
        lookahead_points: u32::try_from(*lookahead_points).unwrap_or(u32::MAX),
        lookahead_dt_s: *lookahead_dt_s,
        default_budget: Some(budget_to_pb(default_budget)),
        max_vehicles_per_request: u32::try_from(limits.max_vehicles).unwrap_or(u32::MAX),
        supports_adaptation: *supports_adaptation,
        max_trajectory_pieces: u32::try_from(limits.max_trajectory_pieces).unwrap_or(u32::MAX),
        search_modes: search_modes.iter().map(search_mode_info_to_pb).collect(),
        selection_rules: selection_rules.iter().map(selection_info_to_pb).collect(),
        airframes: Some(airframes_to_pb(airframes)),
        guard: guard.as_ref().map(guard_info_to_pb),
        hosted_models: Vec::new(),
    }
}

fn guard_info_to_pb(g: &GuardInfo) -> pb::HorizonGuardInfo {
    let GuardInfo {
        model,
        weight,
        horizon_steps,
        description,
    } = g;
    pb::HorizonGuardInfo {
        model: model.clone(),
        weight: *weight,
        horizon_steps: *horizon_steps,
        description: description.clone(),
    }
}

fn airframes_to_pb(a: &AirframeInfo) -> pb::ModelAirframes {
    let AirframeInfo { presets, bounds } = a;
    pb::ModelAirframes {
        presets: presets.clone(),
        ranges: AIRFRAME_NAMES
            .iter()
            .zip(bounds.0)
            .map(|(n, [min, max])| pb::AirframeRange {
                name: (*n).into(),
                min,
                max,
            })
            .collect(),
    }
}

fn selection_info_to_pb(r: &SelectionInfo) -> pb::SelectionRuleInfo {
    let SelectionInfo {
        rule,
        description,
        ensemble_members,
        kappa,
        ensemble,
    } = r;
    pb::SelectionRuleInfo {
        rule: selection_to_pb(*rule) as i32,
        name: rule.name().into(),
        description: description.clone(),
        ensemble_members: u32::try_from(*ensemble_members).unwrap_or(u32::MAX),
        kappa: *kappa,
        ensemble: ensemble.clone(),
    }
}

fn search_mode_info_to_pb(m: &SearchModeInfo) -> pb::SearchModeInfo {
    let SearchModeInfo {
        mode,
        description,
        default_budget,
        mflops_per_vehicle,
        screen_model,
        proposal_model,
    } = m;
    pb::SearchModeInfo {
        mode: search_mode_to_pb(*mode) as i32,
        name: mode.name().into(),
        description: description.clone(),
        default_budget: Some(budget_to_pb(default_budget)),
        mflops_per_vehicle: *mflops_per_vehicle,
        screen_model: screen_model.clone(),
        proposal_model: proposal_model.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicle_errors_carry_the_index() {
        let good = pb::VehicleQuery {
            vehicle_id: "a".into(),
            state: Some(pb::VehicleState {
                velocity_world_m_s: Some(pb::Vec3::default()),
                attitude: Some(pb::Quaternion {
                    w: 1.0,
                    ..Default::default()
                }),
                body_rates_body_rad_s: Some(pb::Vec3::default()),
                position_world_m: None,
            }),
            reference: Some(pb::vehicle_query::Reference::Lookahead(pb::Lookahead {
                relative_position_m: vec![pb::Vec3::default(); 21],
            })),
            weights: None,
            current_gains: None,
            airframe: None,
        };
        let mut bad = good.clone();
        bad.state.as_mut().unwrap().attitude = Some(pb::Quaternion {
            w: 2.0,
            ..Default::default()
        });
        let req = pb::OptimizeGainsRequest {
            vehicles: vec![good.clone(), good.clone(), good.clone(), bad],
            budget: None,
            seed: None,
        };
        let err = optimize_request(req, &Limits::default()).unwrap_err();
        assert_eq!(err.field, "vehicles[3].state.attitude");
        assert!(err.msg.starts_with("must be a unit quaternion"), "{err}");
        let too_many = pb::OptimizeGainsRequest {
            vehicles: vec![good; 3],
            ..Default::default()
        };
        let limits = Limits {
            max_vehicles: 2,
            ..Limits::default()
        };
        let err = optimize_request(too_many, &limits).unwrap_err();
        assert_eq!(err.field, "vehicles");
        assert!(err.msg.starts_with("3 vehicles exceed"), "{err}");
    }
}
