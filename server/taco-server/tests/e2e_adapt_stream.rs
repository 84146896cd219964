//! AdaptTrajectory, TuneStream, dynamic batching and overload against the real server.

use std::time::Duration;

use taco_e2e::taco_proto::pb;
use taco_e2e::*;
use tokio_stream::StreamExt;
use tonic::Code;

fn bin() -> &'static std::path::Path {
    std::path::Path::new(env!("CARGO_BIN_EXE_taco-server"))
}

fn start(model: &str, extra: &[&str]) -> Server {
    Server::start(bin(), &fixture(model), extra)
}

/// A 3-piece degree-7 trajectory (MinSnap through 4 waypoints, physical coefficients).
fn minsnap() -> pb::PiecewisePolynomial {
    let wps = [
        [0.0, 0.0, 1.0],
        [1.0, 0.6, 1.2],
        [2.0, -0.4, 1.0],
        [3.0, 0.0, 1.4],
    ];
    let ms = taco_sim_poly(&wps);
    taco_e2e::taco_proto::polynomial_to_pb(&ms)
}

fn taco_sim_poly(wps: &[[f64; 3]]) -> taco_sim::traj::PiecewisePolynomial {
    taco_sim::traj::MinSnap::with_avg_speed(wps, 1.5)
        .unwrap()
        .into_polynomial()
}

fn adapt_request() -> pb::AdaptTrajectoryRequest {
    let mut s = state();
    s.position_world_m = Some(v3(0.0, 0.0, 1.0));
    pb::AdaptTrajectoryRequest {
        trajectory: Some(minsnap()),
        state: Some(s),
        start_time_s: 0.0,
        gains: Some(gains()),
        weights: None,
        steps: 10,
        step_size: 0.0,
        max_step_m: 0.0,
        eval_period_s: 0.0,
        optimize_gains: false,
        budget: Some(small_budget()),
        seed: Some(5),
    }
}

fn eval(p: &pb::PiecewisePolynomial, t: f64) -> [f64; 3] {
    let poly = taco_e2e::taco_proto::polynomial_from_pb(Some(p.clone()), "t").unwrap();
    use taco_sim::traj::Trajectory;
    poly.eval(t).pos_world_m
}

#[tokio::test]
async fn adapt_trajectory_keeps_waypoints_and_lowers_the_predicted_cost() {
    let server = Server::start(bin(), &workspace_root().join("models/full.json"), &[]);
    let mut c = server.client().await;
    let info = c
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(info.supports_adaptation);
    assert_eq!(info.max_trajectory_pieces, 64);
    let input = minsnap();
    let out = c
        .adapt_trajectory(adapt_request())
        .await
        .unwrap()
        .into_inner();
    let traj = out.trajectory.as_ref().unwrap();
    assert_eq!(traj.pieces.len(), input.pieces.len());
    assert_eq!(out.cost_per_step.len(), 10);
    assert!(out.final_predicted_cost <= out.initial_predicted_cost);
    assert_eq!(out.initial_predicted_cost, out.cost_per_step[0]);
    assert!(
        out.max_constraint_residual < 1e-9,
        "{}",
        out.max_constraint_residual
    );
    assert!(out.evaluation_points >= 5);
    let mut t = 0.0;
    for (a, b) in input.pieces.iter().zip(&traj.pieces) {
        assert_eq!(a.duration_s, b.duration_s);
        assert_eq!(a.yaw, b.yaw);
        for tt in [t, t + a.duration_s] {
            let (pa, pb_) = (eval(&input, tt), eval(traj, tt));
            for k in 0..3 {
                assert!((pa[k] - pb_[k]).abs() < 1e-9, "waypoint moved at t={tt}");
            }
        }
        t += a.duration_s;
    }
    let g = out.gains.unwrap();
    assert_eq!(
        gains_array(g.gains.as_ref().unwrap()),
        gains_array(&gains())
    );
    // With optimize_gains the gains come from the search, within the model's bounds.
    let tuned = c
        .adapt_trajectory(pb::AdaptTrajectoryRequest {
            optimize_gains: true,
            ..adapt_request()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(tuned.trajectory, out.trajectory, "deterministic adaptation");
    let tg = gains_array(tuned.gains.unwrap().gains.as_ref().unwrap());
    for (v, b) in tg.iter().zip(&info.gain_bounds) {
        assert!((b.min..=b.max).contains(v));
    }
}

#[tokio::test]
async fn adapt_trajectory_refusals() {
    let server = start("tiny_full.json", &["--max-trajectory-pieces", "2"]);
    let mut c = server.client().await;
    let field = |s: tonic::Status| {
        assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
        s.message().split(':').next().unwrap().to_string()
    };
    // 3 pieces > limit 2.
    assert_eq!(
        field(c.adapt_trajectory(adapt_request()).await.unwrap_err()),
        "trajectory.pieces"
    );
    let server = start("tiny_full.json", &[]);
    let mut c = server.client().await;
    let mut r = adapt_request();
    r.trajectory.as_mut().unwrap().pieces[1].y[3] = f64::NAN;
    assert_eq!(
        field(c.adapt_trajectory(r).await.unwrap_err()),
        "trajectory.pieces[1].y[3]"
    );
    let r = pb::AdaptTrajectoryRequest {
        start_time_s: 100.0,
        ..adapt_request()
    };
    assert_eq!(
        field(c.adapt_trajectory(r).await.unwrap_err()),
        "start_time_s"
    );
    let r = pb::AdaptTrajectoryRequest {
        steps: 5000,
        ..adapt_request()
    };
    assert_eq!(field(c.adapt_trajectory(r).await.unwrap_err()), "steps");
    let r = pb::AdaptTrajectoryRequest {
        step_size: -1.0,
        ..adapt_request()
    };
    assert_eq!(field(c.adapt_trajectory(r).await.unwrap_err()), "step_size");
    let mut r = adapt_request();
    r.state.as_mut().unwrap().position_world_m = None;
    assert_eq!(
        field(c.adapt_trajectory(r).await.unwrap_err()),
        "state.position_world_m"
    );
    let mut r = adapt_request();
    r.gains.as_mut().unwrap().k_omega = 1e5;
    assert_eq!(
        field(c.adapt_trajectory(r).await.unwrap_err()),
        "gains.k_omega"
    );
    // A model without a gradient graph cannot adapt.
    let nt = start("tiny_notraj.json", &[]);
    let s = nt
        .client()
        .await
        .adapt_trajectory(adapt_request())
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
}

fn stream_msg(seq: u64, offset: f64) -> pb::TuneStreamRequest {
    pb::TuneStreamRequest {
        sequence: seq,
        query: Some(query("cf", offset)),
        budget: Some(small_budget()),
        seed: Some(9),
        deadline_ms: None,
    }
}

#[tokio::test]
async fn tune_stream_answers_in_order_with_in_band_errors() {
    let server = start("tiny_full.json", &[]);
    let mut c = server.client().await;
    let mut bad = stream_msg(2, 0.0);
    if let Some(pb::vehicle_query::Reference::Lookahead(l)) =
        bad.query.as_mut().unwrap().reference.as_mut()
    {
        l.relative_position_m.pop();
    }
    let msgs = vec![
        stream_msg(1, 0.0),
        bad,
        stream_msg(3, 0.2),
        pb::TuneStreamRequest {
            sequence: 4,
            ..Default::default()
        },
        pb::TuneStreamRequest {
            deadline_ms: Some(0),
            ..stream_msg(5, 0.2)
        },
        pb::TuneStreamRequest {
            deadline_ms: Some(60_000),
            ..stream_msg(6, 0.2)
        },
    ];
    let mut answers = c
        .tune_stream(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let mut got = Vec::new();
    while let Some(a) = tokio::time::timeout(Duration::from_secs(30), answers.next())
        .await
        .expect("the stream answers")
    {
        got.push(a.unwrap());
    }
    // The stream ended after the client closed its side and every message was answered.
    assert_eq!(
        got.iter().map(|a| a.sequence).collect::<Vec<_>>(),
        [1, 2, 3, 4, 5, 6]
    );
    use pb::tune_stream_response::Result as R;
    let choice = |a: &pb::TuneStreamResponse| match &a.result {
        Some(R::Choice(c)) => c.clone(),
        other => panic!("expected a choice, got {other:?}"),
    };
    let error = |a: &pb::TuneStreamResponse| match &a.result {
        Some(R::Error(e)) => e.clone(),
        other => panic!("expected an error, got {other:?}"),
    };
    let e = error(&got[1]);
    assert_eq!(e.code, "INVALID_ARGUMENT");
    assert_eq!(e.field, "query.lookahead.relative_position_m");
    assert_eq!(error(&got[3]).field, "query");
    let e = error(&got[4]);
    assert_eq!(
        (e.code.as_str(), e.field.as_str()),
        ("INVALID_ARGUMENT", "deadline_ms")
    );
    // A deadline the server can keep changes nothing in the answer.
    assert_eq!(choice(&got[5]), choice(&got[2]));
    // A stream answer equals the unary answer to the same question.
    let unary = c
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![query("cf", 0.2)],
            budget: Some(small_budget()),
            seed: Some(9),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(choice(&got[2]), unary.choices[0]);
    assert!(got[0].timing.is_some());
}

#[tokio::test]
async fn open_streams_end_with_unavailable_on_shutdown() {
    let mut server = start("tiny_full.json", &["--shutdown-grace-s", "20"]);
    let mut c = server.client().await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut answers = c
        .tune_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(stream_msg(1, 0.0)).await.unwrap();
    let first = answers.next().await.unwrap().unwrap();
    assert_eq!(first.sequence, 1);
    let t0 = std::time::Instant::now();
    server.signal(SIGTERM);
    let end = tokio::time::timeout(Duration::from_secs(10), answers.next())
        .await
        .expect("the stream ends on shutdown");
    match end {
        Some(Err(s)) => assert_eq!(s.code(), Code::Unavailable, "{s:?}"),
        other => panic!("expected UNAVAILABLE, got {other:?}"),
    }
    drop(tx);
    let status = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(15)))
        .await
        .unwrap();
    assert!(status.success(), "exit status {status}");
    assert!(
        t0.elapsed() < Duration::from_secs(15),
        "an open stream held the shutdown until the grace period"
    );
}

/// Concurrent requests share forward passes, and sharing does not change any answer.
#[tokio::test]
async fn concurrent_requests_are_coalesced_without_changing_answers() {
    let server = start("tiny_full.json", &["--max-pending", "256"]);
    let c = server.client().await;
    let req = |i: u64| pb::OptimizeGainsRequest {
        vehicles: vec![query(&format!("v{i}"), 0.01 * i as f64)],
        budget: Some(small_budget()),
        seed: Some(i),
    };
    let mut alone = Vec::new();
    for i in 0..32 {
        alone.push(c.clone().optimize_gains(req(i)).await.unwrap().into_inner());
    }
    let mut coalesced = 0;
    for _round in 0..5 {
        let handles: Vec<_> = (0..32)
            .map(|i| {
                let mut c = c.clone();
                tokio::spawn(async move { c.optimize_gains(req(i)).await })
            })
            .collect();
        for (i, h) in handles.into_iter().enumerate() {
            let r = h.await.unwrap().unwrap().into_inner();
            assert_eq!(r.choices, alone[i].choices, "request {i}");
            let t = r.timing.unwrap();
            assert_eq!(t.rows_evaluated, alone[i].timing.unwrap().rows_evaluated);
            coalesced = coalesced.max(t.coalesced_requests);
        }
        if coalesced > 1 {
            break;
        }
    }
    assert!(coalesced > 1, "32 concurrent requests never shared a batch");
}

/// A bounded queue: beyond --max-pending requests get RESOURCE_EXHAUSTED, the rest succeed.
#[tokio::test]
async fn overload_sheds_with_resource_exhausted() {
    let server = start("tiny_full.json", &["--max-pending", "2"]);
    let c = server.client().await;
    let big = pb::SearchBudget {
        uniform_samples: 4096,
        perturbations: 4096,
        iterations: 6,
        perturbation_std: 0.05,
        mode: pb::SearchMode::Full as i32,
        confirm_candidates: 0,
        selection: pb::SelectionRule::Argmin as i32,
    };
    let handles: Vec<_> = (0..24)
        .map(|i| {
            let mut c = c.clone();
            let budget = big;
            tokio::spawn(async move {
                c.optimize_gains(pb::OptimizeGainsRequest {
                    vehicles: vec![query(&format!("v{i}"), 0.0)],
                    budget: Some(budget),
                    seed: Some(i),
                })
                .await
            })
        })
        .collect();
    let (mut ok, mut shed) = (0, 0);
    for h in handles {
        match h.await.unwrap() {
            Ok(_) => ok += 1,
            Err(s) if s.code() == Code::ResourceExhausted => shed += 1,
            Err(s) => panic!("unexpected {s:?}"),
        }
    }
    assert!(ok >= 1 && shed >= 1, "ok {ok}, shed {shed}");
    // The server still answers afterwards.
    c.clone()
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![query("after", 0.0)],
            budget: Some(small_budget()),
            seed: None,
        })
        .await
        .unwrap();
}
