//! Fuzzing every RPC's decode + conversion path (issue #14): random bytes, and valid requests
//! whose encoding is mutated (flipped and inserted bytes, truncation, doubles overwritten with
//! NaN / ±∞ / extremes, repeated fields beyond the limits). Whatever prost decodes, the
//! conversion (`taco_server::convert`) must not panic, and an error must be INVALID_ARGUMENT
//! with a message that starts with the path of a field of that request.

use proptest::prelude::*;
use prost::Message;
use taco_core::{BudgetRequest, FieldError, Gains, Observation, VehicleQuery};
use taco_proto::pb;
use taco_server::ServerError;
use taco_server::convert;
use taco_sim::traj::{MinSnap, PiecewisePolynomial};
use taco_tuner::api::Limits;

fn observation() -> Observation {
    Observation {
        vel_world_m_s: [0.3, -0.1, 0.0],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        omega_body_rad_s: [0.01, 0.0, -0.02],
        pos_world_m: Some([0.0, 0.0, 1.0]),
    }
}

fn polynomial() -> PiecewisePolynomial {
    MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [0.5, 0.3, 1.1], [1.0, 0.0, 1.0]], 0.5)
        .unwrap()
        .into()
}

fn query(id: &str) -> pb::VehicleQuery {
    taco_proto::vehicle_query_to_pb(&VehicleQuery {
        vehicle_id: id.into(),
        obs: observation(),
        lookahead: std::array::from_fn(|k| [0.02 * k as f64, 0.0, 0.0]),
        weights: None,
        current_gains: None,
        airframe: None,
    })
}

/// A query whose reference is a trajectory (sampled into τ̄ by the conversion).
fn trajectory_query() -> pb::VehicleQuery {
    pb::VehicleQuery {
        reference: Some(pb::vehicle_query::Reference::Trajectory(
            pb::TrajectoryReference {
                trajectory: Some(taco_proto::polynomial_to_pb(&polynomial())),
                time_s: 0.4,
            },
        )),
        ..query("traj")
    }
}

fn budget() -> pb::SearchBudget {
    taco_proto::budget_request_to_pb(&BudgetRequest {
        uniform_samples: Some(64),
        perturbations: Some(32),
        iterations: Some(2),
        perturbation_std: Some(0.05),
        mode: Some(taco_core::SearchMode::Cascade),
        confirm: Some(4),
        // Unset (not encoded): the seed's bytes, and so the mutations' statistics, stay as
        // they were; the selection field's conversion is unit-tested in taco-proto.
        selection: None,
    })
}

fn optimize() -> pb::OptimizeGainsRequest {
    pb::OptimizeGainsRequest {
        vehicles: vec![query("cf1"), trajectory_query()],
        budget: Some(budget()),
        seed: Some(7),
    }
}

fn predict() -> pb::PredictPerformanceRequest {
    let q = query("row");
    pb::PredictPerformanceRequest {
        rows: vec![pb::PredictionRow {
            gains: Some(taco_proto::gains_to_pb(&Gains::NOMINAL)),
            state: q.state,
            reference: q.reference.map(|r| match r {
                pb::vehicle_query::Reference::Lookahead(l) => {
                    pb::prediction_row::Reference::Lookahead(l)
                }
                pb::vehicle_query::Reference::Trajectory(t) => {
                    pb::prediction_row::Reference::Trajectory(t)
                }
            }),
            // Its parameters are doubles the mutations overwrite with NaN, ±∞, ±MAX, …
            airframe: Some(pb::prediction_row::Airframe::AirframeParams(
                taco_proto::airframe_to_pb(&taco_core::airframe::HUMMINGBIRD),
            )),
        }],
    }
}

fn adapt() -> pb::AdaptTrajectoryRequest {
    pb::AdaptTrajectoryRequest {
        trajectory: Some(taco_proto::polynomial_to_pb(&polynomial())),
        state: Some(taco_proto::observation_to_pb(&observation())),
        start_time_s: 0.2,
        gains: Some(taco_proto::gains_to_pb(&Gains::NOMINAL)),
        weights: None,
        steps: 5,
        step_size: 0.0,
        max_step_m: 0.0,
        eval_period_s: 0.0,
        optimize_gains: true,
        budget: Some(budget()),
        seed: Some(3),
    }
}

fn stream() -> pb::TuneStreamRequest {
    pb::TuneStreamRequest {
        sequence: 9,
        query: Some(trajectory_query()),
        budget: Some(budget()),
        seed: None,
        deadline_ms: Some(500),
    }
}

/// The top-level fields of each request: every error path must start with one of them.
const OPTIMIZE_FIELDS: &[&str] = &["vehicles", "budget", "seed"];
const PREDICT_FIELDS: &[&str] = &["rows"];
const ADAPT_FIELDS: &[&str] = &[
    "trajectory",
    "state",
    "start_time_s",
    "gains",
    "weights",
    "steps",
    "step_size",
    "max_step_m",
    "eval_period_s",
    "budget",
    "seed",
];
const STREAM_FIELDS: &[&str] = &["query", "budget", "seed", "deadline_ms"];

/// The conversion's verdict on `e` as a client sees it, checked.
fn check_error(e: FieldError, fields: &[&str]) -> Result<(), TestCaseError> {
    prop_assert!(
        fields.iter().any(|f| e.field == *f
            || e.field.starts_with(&format!("{f}."))
            || e.field.starts_with(&format!("{f}["))),
        "error names no field of the request: {e}"
    );
    prop_assert!(!e.msg.is_empty(), "{e}");
    let field = e.field.clone();
    let status = tonic::Status::from(ServerError::from(e));
    prop_assert_eq!(status.code(), tonic::Code::InvalidArgument);
    prop_assert!(status.message().starts_with(&field), "{}", status.message());
    Ok(())
}

/// Decodes `bytes` as each request and converts what decodes.
fn decode_and_convert(bytes: &[u8]) -> Result<(), TestCaseError> {
    let limits = Limits::default();
    if let Ok(m) = pb::OptimizeGainsRequest::decode(bytes)
        && let Err(e) = convert::optimize_request(m, &limits)
    {
        check_error(e, OPTIMIZE_FIELDS)?;
    }
    if let Ok(m) = pb::PredictPerformanceRequest::decode(bytes)
        && let Err(e) = convert::predict_request(m, &limits)
    {
        check_error(e, PREDICT_FIELDS)?;
    }
    if let Ok(m) = pb::AdaptTrajectoryRequest::decode(bytes)
        && let Err(e) = convert::adapt_request(m, &limits)
    {
        check_error(e, ADAPT_FIELDS)?;
    }
    if let Ok(m) = pb::TuneStreamRequest::decode(bytes)
        && let Err(e) = convert::stream_request(m, &limits)
    {
        check_error(e, STREAM_FIELDS)?;
    }
    Ok(())
}

/// Values a mutated double takes.
const EXTREMES: [f64; 10] = [
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::MAX,
    f64::MIN,
    f64::MIN_POSITIVE,
    5e-324,
    -0.0,
    1e12,
    -1e12,
];

#[derive(Debug, Clone)]
enum Mutation {
    Flip { at: usize, byte: u8 },
    Insert { at: usize, bytes: Vec<u8> },
    Double { at: usize, which: usize },
    Truncate { keep: usize },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(at, byte)| Mutation::Flip { at, byte }),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..12))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        (any::<usize>(), 0..EXTREMES.len()).prop_map(|(at, which)| Mutation::Double { at, which }),
        any::<usize>().prop_map(|keep| Mutation::Truncate { keep }),
    ]
}

fn mutate(mut b: Vec<u8>, ms: &[Mutation]) -> Vec<u8> {
    for m in ms {
        if b.is_empty() {
            break;
        }
        match m {
            Mutation::Flip { at, byte } => {
                let i = at % b.len();
                b[i] ^= byte | 1;
            }
            Mutation::Insert { at, bytes } => {
                let i = at % (b.len() + 1);
                b.splice(i..i, bytes.iter().copied());
            }
            Mutation::Double { at, which } => {
                if b.len() >= 8 {
                    let i = at % (b.len() - 7);
                    b[i..i + 8].copy_from_slice(&EXTREMES[*which].to_le_bytes());
                }
            }
            Mutation::Truncate { keep } => b.truncate(keep % (b.len() + 1)),
        }
    }
    b
}

fn valid_encodings() -> Vec<Vec<u8>> {
    vec![
        optimize().encode_to_vec(),
        predict().encode_to_vec(),
        adapt().encode_to_vec(),
        stream().encode_to_vec(),
    ]
}

#[test]
fn the_seeds_convert() {
    let limits = Limits::default();
    convert::optimize_request(optimize(), &limits).unwrap();
    convert::predict_request(predict(), &limits).unwrap();
    convert::adapt_request(adapt(), &limits).unwrap();
    convert::stream_request(stream(), &limits).unwrap();
}

#[test]
fn a_non_field_error_would_be_caught() {
    // The check itself can fail: an error naming no field of the request is reported.
    let r = check_error(FieldError::new("nonexistent", "x"), OPTIMIZE_FIELDS);
    assert!(r.is_err());
    assert!(check_error(FieldError::new("vehicles[3].state", "x"), OPTIMIZE_FIELDS).is_ok());
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        decode_and_convert(&bytes)?;
    }

    #[test]
    fn mutated_requests_never_panic_and_name_the_field(
        which in 0usize..4,
        ms in prop::collection::vec(mutation(), 1..6),
    ) {
        let seed = valid_encodings().swap_remove(which);
        decode_and_convert(&mutate(seed, &ms))?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Well-formed but oversized: repeated fields beyond the limits are refused by count
    /// (before any element is converted) with the field named.
    #[test]
    fn oversized_requests_name_the_field(extra in 1usize..40) {
        let limits = Limits::default();
        let vehicles = vec![query("v"); limits.max_vehicles + extra];
        let e = convert::optimize_request(
            pb::OptimizeGainsRequest { vehicles, budget: None, seed: None },
            &limits,
        )
        .unwrap_err();
        prop_assert_eq!(e.field.as_str(), "vehicles");
        let row = predict().rows.remove(0);
        let rows = vec![row; limits.max_rows + extra];
        let e = convert::predict_request(pb::PredictPerformanceRequest { rows }, &limits)
            .unwrap_err();
        prop_assert_eq!(e.field.as_str(), "rows");
        let mut a = adapt();
        let mut t = a.trajectory.take().unwrap();
        let piece = t.pieces[0].clone();
        t.pieces = vec![piece; limits.max_trajectory_pieces + extra];
        a.trajectory = Some(t);
        let e = convert::adapt_request(a, &limits).unwrap_err();
        prop_assert!(e.field.starts_with("trajectory"), "{}", e);
    }
}

/// The mutations really reach the conversions: with a fixed seed, many mutated requests still
/// decode, and of those both accepted and refused ones occur (refusals checked as above).
#[test]
fn mutations_reach_the_conversions() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let limits = Limits::default();
    let (mut decoded, mut refused, mut accepted) = (0, 0, 0);
    for k in 0..2000 {
        let ms: Vec<Mutation> = (0..rng.random_range(1..4))
            .map(|_| match rng.random_range(0..3) {
                0 => Mutation::Flip {
                    at: rng.random::<u32>() as usize,
                    byte: rng.random(),
                },
                1 => Mutation::Double {
                    at: rng.random::<u32>() as usize,
                    which: rng.random_range(0..EXTREMES.len()),
                },
                _ => Mutation::Truncate {
                    keep: rng.random::<u32>() as usize,
                },
            })
            .collect();
        let b = mutate(optimize().encode_to_vec(), &ms);
        if let Ok(m) = pb::OptimizeGainsRequest::decode(&b[..]) {
            decoded += 1;
            match convert::optimize_request(m, &limits) {
                Ok(_) => accepted += 1,
                Err(e) => {
                    refused += 1;
                    check_error(e, OPTIMIZE_FIELDS).unwrap_or_else(|e| panic!("case {k}: {e}"));
                }
            }
        }
    }
    assert!(decoded > 500, "{decoded}");
    assert!(
        refused > 40 && accepted > 50,
        "refused {refused}, accepted {accepted}"
    );
}
