//! The `taco.v1` API: generated wire types ([`pb`]) and all conversions between them and the
//! domain types of `taco-core`, `taco-sim` and `taco-tuner`. Wire types never leave this crate's
//! users' service layer: conversions destructure every field and fail with a
//! [`FieldError`] that names the field path (e.g. `vehicles[3].state.attitude`).

// ARCHITECTURE.md: no `unwrap` in server and proto code outside tests (tests may; clippy.toml).
#![deny(clippy::unwrap_used)]

use taco_core::error::finite;
use taco_core::{
    Airframe, Answer, BudgetRequest, FieldError, Gains, LOOKAHEAD_POINTS, Lookahead, Observation,
    SearchBudget, SearchMode, Selection, VehicleQuery,
};
use taco_sim::datagen::query_lookahead;
use taco_sim::traj::PiecewisePolynomial;

/// Generated code for `taco.v1`.
pub mod pb {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("taco.v1");
    /// Encoded descriptor set, for gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("taco_descriptor");
}

/// Largest accepted `vehicle_id`, bytes.
pub const MAX_VEHICLE_ID_BYTES: usize = 128;
/// Largest accepted trajectory, pieces.
pub const MAX_PIECES: usize = 4096;
/// Largest accepted |coordinate| of a position or lookahead point, m.
pub const MAX_ABS_POSITION_M: f64 = 1.0e4;

/// A conversion fails with the path of the offending field (`vehicles[3].state.attitude`).
type Result<T> = std::result::Result<T, FieldError>;

fn required<T>(v: Option<T>, field: &str) -> Result<T> {
    v.ok_or_else(|| FieldError::new(field, "required"))
}

fn vec3(v: Option<pb::Vec3>, field: &str, max_abs: f64) -> Result<[f64; 3]> {
    let pb::Vec3 { x, y, z } = required(v, field)?;
    let out = [
        finite(format!("{field}.x"), x)?,
        finite(format!("{field}.y"), y)?,
        finite(format!("{field}.z"), z)?,
    ];
    for (c, name) in out.iter().zip(["x", "y", "z"]) {
        if c.abs() > max_abs {
            return Err(FieldError::new(
                format!("{field}.{name}"),
                format!("|{c}| exceeds {max_abs}"),
            ));
        }
    }
    Ok(out)
}

/// Quaternion, required to be unit within 1e-3 (then renormalised).
fn quaternion(q: Option<pb::Quaternion>, field: &str) -> Result<[f64; 4]> {
    let pb::Quaternion { x, y, z, w } = required(q, field)?;
    let q = [x, y, z, w];
    for (c, name) in q.iter().zip(["x", "y", "z", "w"]) {
        finite(format!("{field}.{name}"), *c)?;
    }
    let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if (n - 1.0).abs() > 1e-3 {
        return Err(FieldError::new(
            field,
            format!("must be a unit quaternion (x, y, z, w), norm is {n}"),
        ));
    }
    Ok(q.map(|c| c / n))
}

/// Wire gains → domain gains (finite, ≥ 0; the server checks the model's bounds).
pub fn gains_from_pb(g: Option<pb::Gains>, field: &str) -> Result<Gains> {
    let pb::Gains {
        kp_x,
        kp_y,
        kp_z,
        kv_x,
        kv_y,
        kv_z,
        k_r,
        k_omega,
    } = required(g, field)?;
    let vals = [kp_x, kp_y, kp_z, kv_x, kv_y, kv_z, k_r, k_omega];
    const NAMES: [&str; 8] = [
        "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k_r", "k_omega",
    ];
    for (v, name) in vals.iter().zip(NAMES) {
        if !(v.is_finite() && *v >= 0.0) {
            return Err(FieldError::new(
                format!("{field}.{name}"),
                format!("must be finite and >= 0, got {v}"),
            ));
        }
    }
    Ok(Gains::from_array(vals))
}

pub fn gains_to_pb(g: &Gains) -> pb::Gains {
    let [kp_x, kp_y, kp_z, kv_x, kv_y, kv_z, k_r, k_omega] = g.to_array();
    pb::Gains {
        kp_x,
        kp_y,
        kp_z,
        kv_x,
        kv_y,
        kv_z,
        k_r,
        k_omega,
    }
}

pub fn measures_to_pb(c: &[f32; 8]) -> pb::PerformanceMeasures {
    let [a, b, cc, d, e, f, g, h] = c.map(f64::from);
    pb::PerformanceMeasures {
        mean_abs_pos_err_x_m: a,
        mean_abs_pos_err_y_m: b,
        mean_abs_pos_err_z_m: cc,
        mean_vel_err_m_s: d,
        mean_body_rate_rad_s: e,
        mean_thrust_n: f,
        mean_moment_nm: g,
        terminal_pos_err_m: h,
    }
}

/// Cost weights: exactly 8 finite numbers ≥ 0.
pub fn weights_from_pb(w: Option<pb::CostWeights>, field: &str) -> Result<Option<[f64; 8]>> {
    let Some(pb::CostWeights { values }) = w else {
        return Ok(None);
    };
    let arr: [f64; 8] = values.try_into().map_err(|v: Vec<f64>| {
        FieldError::new(
            format!("{field}.values"),
            format!("expected 8 weights, got {}", v.len()),
        )
    })?;
    for (k, v) in arr.iter().enumerate() {
        if !(v.is_finite() && *v >= 0.0) {
            return Err(FieldError::new(
                format!("{field}.values[{k}]"),
                format!("must be finite and >= 0, got {v}"),
            ));
        }
    }
    Ok(Some(arr))
}

pub fn weights_to_pb(w: &[f64; 8]) -> pb::CostWeights {
    pb::CostWeights { values: w.to_vec() }
}

/// Wire vehicle state → observation (finite, bounded, unit quaternion); `field` prefixes errors.
pub fn observation_from_pb(s: Option<pb::VehicleState>, field: &str) -> Result<Observation> {
    let pb::VehicleState {
        velocity_world_m_s,
        attitude,
        body_rates_body_rad_s,
        position_world_m,
    } = required(s, field)?;
    Ok(Observation {
        vel_world_m_s: vec3(
            velocity_world_m_s,
            &format!("{field}.velocity_world_m_s"),
            1e3,
        )?,
        quat_xyzw: quaternion(attitude, &format!("{field}.attitude"))?,
        omega_body_rad_s: vec3(
            body_rates_body_rad_s,
            &format!("{field}.body_rates_body_rad_s"),
            1e4,
        )?,
        pos_world_m: match position_world_m {
            Some(p) => Some(vec3(
                Some(p),
                &format!("{field}.position_world_m"),
                MAX_ABS_POSITION_M,
            )?),
            None => None,
        },
    })
}

fn vec3_to_pb([x, y, z]: [f64; 3]) -> pb::Vec3 {
    pb::Vec3 { x, y, z }
}

/// Domain observation → wire vehicle state.
pub fn observation_to_pb(o: &Observation) -> pb::VehicleState {
    let Observation {
        vel_world_m_s,
        quat_xyzw: [x, y, z, w],
        omega_body_rad_s,
        pos_world_m,
    } = *o;
    pb::VehicleState {
        velocity_world_m_s: Some(vec3_to_pb(vel_world_m_s)),
        attitude: Some(pb::Quaternion { x, y, z, w }),
        body_rates_body_rad_s: Some(vec3_to_pb(omega_body_rad_s)),
        position_world_m: pos_world_m.map(vec3_to_pb),
    }
}

/// Domain airframe → wire.
pub fn airframe_to_pb(a: &Airframe) -> pb::Airframe {
    let Airframe {
        mass_kg,
        ixx_kg_m2,
        iyy_kg_m2,
        izz_kg_m2,
        arm_length_m,
        k_eta_n_s2,
        k_m_n_m_s2,
        k_d_kg,
        k_z_kg,
        k_h_kg_m,
        c_dx_n_s2_m2,
        c_dy_n_s2_m2,
        c_dz_n_s2_m2,
        tau_m_s,
        rotor_speed_max_rad_s,
    } = *a;
    pb::Airframe {
        mass_kg,
        ixx_kg_m2,
        iyy_kg_m2,
        izz_kg_m2,
        arm_length_m,
        k_eta_n_s2,
        k_m_n_m_s2,
        k_d_kg,
        k_z_kg,
        k_h_kg_m,
        c_dx_n_s2_m2,
        c_dy_n_s2_m2,
        c_dz_n_s2_m2,
        tau_m_s,
        rotor_speed_max_rad_s,
    }
}

/// Wire airframe → domain: every parameter physical ([`Airframe::validate`]), the error naming
/// `{field}.mass_kg` etc.
pub fn airframe_from_pb(a: pb::Airframe, field: &str) -> Result<Airframe> {
    let pb::Airframe {
        mass_kg,
        ixx_kg_m2,
        iyy_kg_m2,
        izz_kg_m2,
        arm_length_m,
        k_eta_n_s2,
        k_m_n_m_s2,
        k_d_kg,
        k_z_kg,
        k_h_kg_m,
        c_dx_n_s2_m2,
        c_dy_n_s2_m2,
        c_dz_n_s2_m2,
        tau_m_s,
        rotor_speed_max_rad_s,
    } = a;
    let out = Airframe {
        mass_kg,
        ixx_kg_m2,
        iyy_kg_m2,
        izz_kg_m2,
        arm_length_m,
        k_eta_n_s2,
        k_m_n_m_s2,
        k_d_kg,
        k_z_kg,
        k_h_kg_m,
        c_dx_n_s2_m2,
        c_dy_n_s2_m2,
        c_dz_n_s2_m2,
        tau_m_s,
        rotor_speed_max_rad_s,
    };
    out.validate().map_err(|e| e.under(field))?;
    Ok(out)
}

/// Domain query → wire (the inverse of [`vehicle_query_from_pb`] for valid queries; an airframe
/// travels as its parameters).
pub fn vehicle_query_to_pb(q: &VehicleQuery) -> pb::VehicleQuery {
    let VehicleQuery {
        vehicle_id,
        obs,
        lookahead,
        weights,
        current_gains,
        airframe,
    } = q;
    pb::VehicleQuery {
        vehicle_id: vehicle_id.clone(),
        state: Some(observation_to_pb(obs)),
        reference: Some(pb::vehicle_query::Reference::Lookahead(lookahead_to_pb(
            lookahead,
        ))),
        weights: weights.as_ref().map(weights_to_pb),
        current_gains: current_gains.as_ref().map(gains_to_pb),
        airframe: airframe
            .as_ref()
            .map(|a| pb::vehicle_query::Airframe::AirframeParams(airframe_to_pb(a))),
    }
}

/// Wire piecewise polynomial → domain (1 … [`MAX_PIECES`] pieces of 8 coefficients per axis).
pub fn polynomial_from_pb(
    p: Option<pb::PiecewisePolynomial>,
    field: &str,
) -> Result<PiecewisePolynomial> {
    let pb::PiecewisePolynomial { pieces } = required(p, field)?;
    if pieces.is_empty() || pieces.len() > MAX_PIECES {
        return Err(FieldError::new(
            format!("{field}.pieces"),
            format!("need 1 to {MAX_PIECES} pieces, got {}", pieces.len()),
        ));
    }
    let mut durations = Vec::with_capacity(pieces.len());
    let mut coeffs = Vec::with_capacity(pieces.len());
    for (i, piece) in pieces.into_iter().enumerate() {
        let f = format!("{field}.pieces[{i}]");
        let pb::PolynomialPiece {
            duration_s,
            x,
            y,
            z,
            yaw,
        } = piece;
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(FieldError::new(
                format!("{f}.duration_s"),
                format!("must be finite and > 0, got {duration_s}"),
            ));
        }
        let axis = |v: Vec<f64>, name: &str| -> Result<[f64; 8]> {
            let a: [f64; 8] = v.try_into().map_err(|v: Vec<f64>| {
                FieldError::new(
                    format!("{f}.{name}"),
                    format!("expected 8 coefficients, got {}", v.len()),
                )
            })?;
            if let Some(k) = a.iter().position(|c| !c.is_finite()) {
                return Err(FieldError::new(
                    format!("{f}.{name}[{k}]"),
                    "must be finite",
                ));
            }
            Ok(a)
        };
        coeffs.push([
            axis(x, "x")?,
            axis(y, "y")?,
            axis(z, "z")?,
            axis(yaw, "yaw")?,
        ]);
        durations.push(duration_s);
    }
    PiecewisePolynomial::new(durations, coeffs).map_err(|e| FieldError::new(field, e.to_string()))
}

/// Domain piecewise polynomial → wire.
pub fn polynomial_to_pb(p: &PiecewisePolynomial) -> pb::PiecewisePolynomial {
    pb::PiecewisePolynomial {
        pieces: p
            .durations_s()
            .iter()
            .zip(p.coeffs())
            .map(|(d, [x, y, z, yaw])| pb::PolynomialPiece {
                duration_s: *d,
                x: x.to_vec(),
                y: y.to_vec(),
                z: z.to_vec(),
                yaw: yaw.to_vec(),
            })
            .collect(),
    }
}

/// Domain lookahead → wire.
pub fn lookahead_to_pb(l: &Lookahead) -> pb::Lookahead {
    pb::Lookahead {
        relative_position_m: l.iter().map(|p| vec3_to_pb(*p)).collect(),
    }
}

fn lookahead(l: pb::Lookahead, field: &str) -> Result<Lookahead> {
    let pb::Lookahead {
        relative_position_m,
    } = l;
    if relative_position_m.len() != LOOKAHEAD_POINTS {
        return Err(FieldError::new(
            format!("{field}.relative_position_m"),
            format!(
                "expected {LOOKAHEAD_POINTS} points (t … t + 1 s every 0.05 s), got {}",
                relative_position_m.len()
            ),
        ));
    }
    let mut out = [[0.0; 3]; LOOKAHEAD_POINTS];
    for (k, p) in relative_position_m.into_iter().enumerate() {
        out[k] = vec3(
            Some(p),
            &format!("{field}.relative_position_m[{k}]"),
            MAX_ABS_POSITION_M,
        )?;
    }
    Ok(out)
}

/// The `reference` oneof of a query or prediction row, as the lookahead τ̄ of the vehicle at
/// `obs` (a trajectory is sampled at its `time_s` relative to the vehicle's position, which it
/// then requires).
fn reference(
    lookahead_pb: Option<pb::Lookahead>,
    trajectory: Option<pb::TrajectoryReference>,
    obs: &Observation,
    field: &str,
) -> Result<Lookahead> {
    match (lookahead_pb, trajectory) {
        (Some(l), None) => lookahead(l, &format!("{field}lookahead")),
        (None, Some(pb::TrajectoryReference { trajectory, time_s })) => {
            let f = format!("{field}trajectory");
            let poly = polynomial_from_pb(trajectory, &format!("{f}.trajectory"))?;
            if !(time_s.is_finite() && time_s >= 0.0) {
                return Err(FieldError::new(
                    format!("{f}.time_s"),
                    format!("must be finite and >= 0, got {time_s}"),
                ));
            }
            let pos = obs.pos_world_m.ok_or_else(|| {
                FieldError::new(
                    format!("{field}state.position_world_m"),
                    "required when the reference is a trajectory",
                )
            })?;
            Ok(query_lookahead(&poly, time_s, pos))
        }
        (None, None) => Err(FieldError::new(
            format!("{field}reference"),
            "one of `lookahead` or `trajectory` is required",
        )),
        (Some(_), Some(_)) => unreachable!("a oneof holds one value"),
    }
}

fn split_vq(
    r: Option<pb::vehicle_query::Reference>,
) -> (Option<pb::Lookahead>, Option<pb::TrajectoryReference>) {
    match r {
        Some(pb::vehicle_query::Reference::Lookahead(l)) => (Some(l), None),
        Some(pb::vehicle_query::Reference::Trajectory(t)) => (None, Some(t)),
        None => (None, None),
    }
}

fn split_row(
    r: Option<pb::prediction_row::Reference>,
) -> (Option<pb::Lookahead>, Option<pb::TrajectoryReference>) {
    match r {
        Some(pb::prediction_row::Reference::Lookahead(l)) => (Some(l), None),
        Some(pb::prediction_row::Reference::Trajectory(t)) => (None, Some(t)),
        None => (None, None),
    }
}

/// Wire query → domain query.
pub fn vehicle_query_from_pb(q: pb::VehicleQuery) -> Result<VehicleQuery> {
    let pb::VehicleQuery {
        vehicle_id,
        state,
        reference: r,
        weights,
        current_gains,
        airframe,
    } = q;
    if vehicle_id.len() > MAX_VEHICLE_ID_BYTES {
        return Err(FieldError::new(
            "vehicle_id",
            format!("longer than {MAX_VEHICLE_ID_BYTES} bytes"),
        ));
    }
    let obs = observation_from_pb(state, "state")?;
    let (l, t) = split_vq(r);
    let lookahead = reference(l, t, &obs, "")?;
    Ok(VehicleQuery {
        vehicle_id,
        obs,
        lookahead,
        weights: weights_from_pb(weights, "weights")?,
        current_gains: current_gains
            .map(|g| gains_from_pb(Some(g), "current_gains"))
            .transpose()?,
        airframe: match airframe {
            Some(pb::vehicle_query::Airframe::AirframePreset(n)) => {
                Some(taco_core::airframe::preset_named(&n, "airframe_preset")?)
            }
            Some(pb::vehicle_query::Airframe::AirframeParams(a)) => {
                Some(airframe_from_pb(a, "airframe_params")?)
            }
            None => None,
        },
    })
}

/// A prediction row: gains plus a query without id or weights.
pub fn prediction_row_from_pb(r: pb::PredictionRow) -> Result<(Gains, VehicleQuery)> {
    let pb::PredictionRow {
        gains,
        state,
        reference: rf,
        airframe,
    } = r;
    let g = gains_from_pb(gains, "gains")?;
    let obs = observation_from_pb(state, "state")?;
    let (l, t) = split_row(rf);
    Ok((
        g,
        VehicleQuery {
            vehicle_id: String::new(),
            obs,
            lookahead: reference(l, t, &obs, "")?,
            weights: None,
            current_gains: None,
            airframe: match airframe {
                Some(pb::prediction_row::Airframe::AirframePreset(n)) => {
                    Some(taco_core::airframe::preset_named(&n, "airframe_preset")?)
                }
                Some(pb::prediction_row::Airframe::AirframeParams(a)) => {
                    Some(airframe_from_pb(a, "airframe_params")?)
                }
                None => None,
            },
        },
    ))
}

/// The canonical gRPC name of a code (`INVALID_ARGUMENT`), as in the gRPC spec: what
/// `StreamError.code` carries.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code;
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// The code of a canonical name ([`code_name`]'s inverse); `Unknown` for other names.
pub fn code_from_name(name: &str) -> tonic::Code {
    (0..=16)
        .map(tonic::Code::from_i32)
        .find(|c| code_name(*c) == name)
        .unwrap_or(tonic::Code::Unknown)
}

/// Per-request overrides → wire (`None` fields are sent as 0: the server's defaults).
pub fn budget_request_to_pb(b: &BudgetRequest) -> pb::SearchBudget {
    let BudgetRequest {
        uniform_samples,
        perturbations,
        iterations,
        perturbation_std,
        mode,
        confirm,
        selection,
    } = *b;
    let count = |v: Option<usize>| v.map_or(0, |v| u32::try_from(v).unwrap_or(u32::MAX));
    pb::SearchBudget {
        uniform_samples: count(uniform_samples),
        perturbations: count(perturbations),
        iterations: count(iterations),
        perturbation_std: perturbation_std.unwrap_or(0.0),
        mode: mode.map_or(pb::SearchMode::Unspecified, search_mode_to_pb) as i32,
        confirm_candidates: count(confirm),
        selection: selection.map_or(pb::SelectionRule::Unspecified, selection_to_pb) as i32,
    }
}

/// Domain selection rule → wire.
pub fn selection_to_pb(s: Selection) -> pb::SelectionRule {
    match s {
        Selection::Argmin => pb::SelectionRule::Argmin,
        Selection::Pessimistic => pb::SelectionRule::Pessimistic,
    }
}

/// Wire selection rule → domain (`None`: unspecified, the server's default).
pub fn selection_from_pb(v: i32, field: &str) -> Result<Option<Selection>> {
    match pb::SelectionRule::try_from(v) {
        Ok(pb::SelectionRule::Unspecified) => Ok(None),
        Ok(pb::SelectionRule::Argmin) => Ok(Some(Selection::Argmin)),
        Ok(pb::SelectionRule::Pessimistic) => Ok(Some(Selection::Pessimistic)),
        Err(_) => Err(FieldError::new(
            field,
            format!("unknown selection rule {v} (1 = argmin, 2 = pessimistic)"),
        )),
    }
}

/// Domain answer → wire.
pub fn answer_to_pb(a: Answer) -> pb::Answer {
    match a {
        Answer::Search => pb::Answer::Search,
        Answer::CurrentGains => pb::Answer::CurrentGains,
        Answer::NominalGains => pb::Answer::NominalGains,
    }
}

/// Wire answer → domain (clients reading replies; unspecified: an old server, the search).
pub fn answer_from_pb(v: i32) -> Answer {
    match pb::Answer::try_from(v) {
        Ok(pb::Answer::CurrentGains) => Answer::CurrentGains,
        Ok(pb::Answer::NominalGains) => Answer::NominalGains,
        _ => Answer::Search,
    }
}

/// Domain mode → wire.
pub fn search_mode_to_pb(m: SearchMode) -> pb::SearchMode {
    match m {
        SearchMode::Full => pb::SearchMode::Full,
        SearchMode::Cascade => pb::SearchMode::Cascade,
        SearchMode::Proposal => pb::SearchMode::Proposal,
    }
}

/// Wire mode → domain (`None`: unspecified, the server's default).
pub fn search_mode_from_pb(v: i32, field: &str) -> Result<Option<SearchMode>> {
    match pb::SearchMode::try_from(v) {
        Ok(pb::SearchMode::Unspecified) => Ok(None),
        Ok(pb::SearchMode::Full) => Ok(Some(SearchMode::Full)),
        Ok(pb::SearchMode::Cascade) => Ok(Some(SearchMode::Cascade)),
        Ok(pb::SearchMode::Proposal) => Ok(Some(SearchMode::Proposal)),
        Err(_) => Err(FieldError::new(
            field,
            format!("unknown search mode {v} (1 = full, 2 = cascade, 3 = proposal)"),
        )),
    }
}

/// Wire budget → per-request overrides (zero fields take the server's defaults).
pub fn budget_from_pb(b: Option<pb::SearchBudget>) -> Result<BudgetRequest> {
    let Some(pb::SearchBudget {
        uniform_samples,
        perturbations,
        iterations,
        perturbation_std,
        mode,
        confirm_candidates,
        selection,
    }) = b
    else {
        return Ok(BudgetRequest::default());
    };
    let count = |v: u32| (v != 0).then_some(v as usize);
    finite("budget.perturbation_std", perturbation_std)?;
    Ok(BudgetRequest {
        uniform_samples: count(uniform_samples),
        perturbations: count(perturbations),
        iterations: count(iterations),
        perturbation_std: (perturbation_std != 0.0).then_some(perturbation_std),
        mode: search_mode_from_pb(mode, "budget.mode")?,
        confirm: count(confirm_candidates),
        selection: selection_from_pb(selection, "budget.selection")?,
    })
}

/// Domain budget → wire. Every field is sent, so the server's defaults do not apply.
pub fn budget_to_pb(b: &SearchBudget) -> pb::SearchBudget {
    let sat = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
    pb::SearchBudget {
        uniform_samples: sat(b.uniform_samples),
        perturbations: sat(b.perturbations),
        iterations: sat(b.iterations),
        perturbation_std: b.perturbation_std,
        mode: search_mode_to_pb(b.mode) as i32,
        confirm_candidates: sat(b.confirm),
        selection: selection_to_pb(b.selection) as i32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v3(x: f64, y: f64, z: f64) -> Option<pb::Vec3> {
        Some(pb::Vec3 { x, y, z })
    }

    fn good_query() -> pb::VehicleQuery {
        pb::VehicleQuery {
            vehicle_id: "cf1".into(),
            state: Some(pb::VehicleState {
                velocity_world_m_s: v3(0.1, 0.0, 0.0),
                attitude: Some(pb::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
                body_rates_body_rad_s: v3(0.0, 0.0, 0.0),
                position_world_m: None,
            }),
            reference: Some(pb::vehicle_query::Reference::Lookahead(pb::Lookahead {
                relative_position_m: (0..21)
                    .map(|k| pb::Vec3 {
                        x: 0.05 * k as f64,
                        y: 0.0,
                        z: 0.0,
                    })
                    .collect(),
            })),
            weights: None,
            current_gains: None,
            airframe: None,
        }
    }

    #[test]
    fn airframes_convert_by_preset_or_parameters() {
        use pb::vehicle_query::Airframe as Af;
        let hb = taco_core::airframe::HUMMINGBIRD;
        let mut q = good_query();
        q.airframe = Some(Af::AirframePreset("hummingbird".into()));
        assert_eq!(vehicle_query_from_pb(q.clone()).unwrap().airframe, Some(hb));
        q.airframe = Some(Af::AirframeParams(airframe_to_pb(&hb)));
        let d = vehicle_query_from_pb(q.clone()).unwrap();
        assert_eq!(d.airframe, Some(hb));
        // Round trip: the domain query travels with its airframe's parameters.
        assert_eq!(vehicle_query_to_pb(&d).airframe, q.airframe);
        assert_eq!(vehicle_query_from_pb(good_query()).unwrap().airframe, None);
        q.airframe = Some(Af::AirframePreset("typhoon".into()));
        let e = vehicle_query_from_pb(q.clone()).unwrap_err();
        assert_eq!(e.field, "airframe_preset");
        assert!(e.msg.contains("hummingbird"), "{e}");
        let mut bad = airframe_to_pb(&hb);
        bad.tau_m_s = f64::NAN;
        q.airframe = Some(Af::AirframeParams(bad));
        assert_eq!(
            vehicle_query_from_pb(q).unwrap_err().field,
            "airframe_params.tau_m_s"
        );
        let row = pb::PredictionRow {
            gains: Some(gains_to_pb(&Gains::NOMINAL)),
            state: good_query().state,
            reference: Some(pb::prediction_row::Reference::Lookahead(lookahead_to_pb(
                &[[0.0; 3]; LOOKAHEAD_POINTS],
            ))),
            airframe: Some(pb::prediction_row::Airframe::AirframeParams(pb::Airframe {
                mass_kg: -1.0,
                ..airframe_to_pb(&hb)
            })),
        };
        assert_eq!(
            prediction_row_from_pb(row).unwrap_err().field,
            "airframe_params.mass_kg"
        );
    }

    #[test]
    fn good_query_converts() {
        let q = vehicle_query_from_pb(good_query()).unwrap();
        assert_eq!(q.vehicle_id, "cf1");
        assert_eq!(q.lookahead[20][0], 1.0);
    }

    /// x(t) = 1 + 0.5 t from t = 0 for 2 s.
    fn line_trajectory(time_s: f64) -> pb::vehicle_query::Reference {
        let mut x = vec![0.0; 8];
        x[0] = 1.0;
        x[1] = 0.5;
        let mut z = vec![0.0; 8];
        z[0] = 1.0;
        pb::vehicle_query::Reference::Trajectory(pb::TrajectoryReference {
            trajectory: Some(pb::PiecewisePolynomial {
                pieces: vec![pb::PolynomialPiece {
                    duration_s: 2.0,
                    x,
                    y: vec![0.0; 8],
                    z,
                    yaw: vec![0.0; 8],
                }],
            }),
            time_s,
        })
    }

    #[test]
    fn a_trajectory_reference_is_sampled_relative_to_the_position() {
        let mut q = good_query();
        q.reference = Some(line_trajectory(0.0));
        assert_eq!(
            vehicle_query_from_pb(q.clone()).unwrap_err().field,
            "state.position_world_m"
        );
        q.state.as_mut().unwrap().position_world_m = v3(1.0, 0.0, 1.0);
        let la = vehicle_query_from_pb(q).unwrap().lookahead;
        // τ̄_k = 0.5 · 0.05 k in x, 0 elsewhere.
        for (k, p) in la.iter().enumerate() {
            assert!(
                (p[0] - 0.025 * k as f64).abs() < 1e-6 && p[1].abs() < 1e-9 && p[2].abs() < 1e-9,
                "{k}: {p:?}"
            );
        }
    }

    #[test]
    fn errors_name_the_field() {
        let field = |q: pb::VehicleQuery| vehicle_query_from_pb(q).unwrap_err().field;
        let mut q = good_query();
        q.state.as_mut().unwrap().attitude = Some(pb::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 2.0,
        });
        assert_eq!(field(q), "state.attitude");
        let mut q = good_query();
        q.state.as_mut().unwrap().velocity_world_m_s = v3(0.0, f64::NAN, 0.0);
        assert_eq!(field(q), "state.velocity_world_m_s.y");
        let mut q = good_query();
        q.state.as_mut().unwrap().body_rates_body_rad_s = None;
        assert_eq!(field(q), "state.body_rates_body_rad_s");
        let mut q = good_query();
        if let Some(pb::vehicle_query::Reference::Lookahead(l)) = &mut q.reference {
            l.relative_position_m.pop();
        }
        assert_eq!(field(q), "lookahead.relative_position_m");
        let mut q = good_query();
        q.reference = None;
        assert_eq!(field(q), "reference");
        let mut q = good_query();
        q.weights = Some(pb::CostWeights {
            values: vec![1.0; 7],
        });
        assert_eq!(field(q), "weights.values");
        let mut q = good_query();
        q.weights = Some(pb::CostWeights {
            values: vec![1.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        });
        assert_eq!(field(q), "weights.values[2]");
        let mut q = good_query();
        q.vehicle_id = "x".repeat(200);
        assert_eq!(field(q), "vehicle_id");
        let mut q = good_query();
        q.current_gains = Some(pb::Gains {
            k_r: f64::NAN,
            ..gains_to_pb(&Gains::NOMINAL)
        });
        assert_eq!(field(q), "current_gains.k_r");
        let mut q = good_query();
        q.reference = Some(pb::vehicle_query::Reference::Trajectory(
            pb::TrajectoryReference {
                trajectory: Some(pb::PiecewisePolynomial {
                    pieces: vec![pb::PolynomialPiece {
                        duration_s: 1.0,
                        x: vec![0.0; 8],
                        y: vec![0.0; 7],
                        z: vec![0.0; 8],
                        yaw: vec![0.0; 8],
                    }],
                }),
                time_s: 0.0,
            },
        ));
        assert_eq!(field(q), "trajectory.trajectory.pieces[0].y");
        assert_eq!(
            FieldError::new("state", "x").under("vehicles[3]").field,
            "vehicles[3].state"
        );
    }

    #[test]
    fn vehicle_query_roundtrip() {
        let q = VehicleQuery {
            vehicle_id: "cf7".into(),
            obs: Observation {
                vel_world_m_s: [0.1, -0.2, 0.3],
                quat_xyzw: [0.0, 0.6, 0.0, 0.8],
                omega_body_rad_s: [1.0, 2.0, -3.0],
                pos_world_m: Some([1.0, 2.0, 3.0]),
            },
            lookahead: std::array::from_fn(|k| [0.05 * k as f64, 0.0, 0.1]),
            weights: Some([1.0, 1.0, 1.0, 0.1, 0.01, 0.0, 0.0, 1.0]),
            current_gains: Some(Gains::NOMINAL),
            airframe: None,
        };
        assert_eq!(vehicle_query_from_pb(vehicle_query_to_pb(&q)).unwrap(), q);
    }

    #[test]
    fn polynomial_roundtrip_and_gains() {
        let p = PiecewisePolynomial::new(
            vec![1.0, 2.0],
            vec![[[1.0; 8], [2.0; 8], [3.0; 8], [0.0; 8]]; 2],
        )
        .unwrap();
        let back = polynomial_from_pb(Some(polynomial_to_pb(&p)), "t").unwrap();
        assert_eq!(back.coeffs(), p.coeffs());
        assert_eq!(back.durations_s(), p.durations_s());
        let g = Gains::NOMINAL;
        assert_eq!(gains_from_pb(Some(gains_to_pb(&g)), "g").unwrap(), g);
        let mut bad = gains_to_pb(&g);
        bad.k_omega = -1.0;
        assert_eq!(
            gains_from_pb(Some(bad), "g").unwrap_err().field,
            "g.k_omega"
        );
    }

    #[test]
    fn budget_zero_fields_take_defaults() {
        assert_eq!(budget_from_pb(None).unwrap(), BudgetRequest::default());
        let b = budget_from_pb(Some(pb::SearchBudget {
            uniform_samples: 10,
            perturbations: 0,
            iterations: 3,
            perturbation_std: 0.0,
            ..Default::default()
        }))
        .unwrap();
        assert_eq!(
            b,
            BudgetRequest {
                uniform_samples: Some(10),
                perturbations: None,
                iterations: Some(3),
                perturbation_std: None,
                mode: None,
                confirm: None,
                selection: None,
            }
        );
        let d = SearchBudget::default();
        assert_eq!(b.resolve(&d).perturbations, d.perturbations);
        let err = budget_from_pb(Some(pb::SearchBudget {
            perturbation_std: f64::NAN,
            ..Default::default()
        }))
        .unwrap_err();
        assert_eq!(err.field, "budget.perturbation_std");
        assert_eq!(err.msg, "must be finite, got NaN");
        let err = budget_from_pb(Some(pb::SearchBudget {
            mode: 7,
            ..Default::default()
        }))
        .unwrap_err();
        assert_eq!(err.field, "budget.mode");
        let err = budget_from_pb(Some(pb::SearchBudget {
            selection: 9,
            ..Default::default()
        }))
        .unwrap_err();
        assert_eq!(err.field, "budget.selection");
        for r in Selection::ALL {
            assert_eq!(
                selection_from_pb(selection_to_pb(r) as i32, "s").unwrap(),
                Some(r)
            );
        }
        for a in [Answer::Search, Answer::CurrentGains, Answer::NominalGains] {
            assert_eq!(answer_from_pb(answer_to_pb(a) as i32), a);
        }
    }

    #[test]
    fn code_names_round_trip() {
        for i in 0..=16 {
            let c = tonic::Code::from_i32(i);
            assert_eq!(code_from_name(code_name(c)), c);
        }
        assert_eq!(
            code_name(tonic::Code::ResourceExhausted),
            "RESOURCE_EXHAUSTED"
        );
        assert_eq!(code_from_name("NOT_A_CODE"), tonic::Code::Unknown);
    }

    #[test]
    fn budget_requests_round_trip() {
        for b in [
            BudgetRequest::default(),
            BudgetRequest::exactly(SearchBudget::default()),
            BudgetRequest::exactly(SearchBudget::CASCADE),
            BudgetRequest {
                mode: Some(SearchMode::Cascade),
                ..Default::default()
            },
            BudgetRequest {
                selection: Some(Selection::Pessimistic),
                ..Default::default()
            },
            BudgetRequest {
                iterations: Some(1),
                perturbation_std: Some(0.2),
                ..Default::default()
            },
        ] {
            assert_eq!(budget_from_pb(Some(budget_request_to_pb(&b))).unwrap(), b);
        }
    }
}
