//! Every RPC against the real server with the tiny fixture models.

use taco_e2e::taco_proto::pb;
use taco_e2e::*;

fn start(model: &str, extra: &[&str]) -> Server {
    Server::start(
        std::path::Path::new(env!("CARGO_BIN_EXE_taco-server")),
        &fixture(model),
        extra,
    )
}

const DEFAULT_WEIGHTS: [f64; 8] = [1.0, 1.0, 1.0, 0.1, 0.01, 0.0, 0.1, 1.0];

fn assert_close(a: f64, b: f64, rel: f64, what: &str) {
    assert!(
        (a - b).abs() <= rel * a.abs().max(b.abs()).max(1.0),
        "{what}: {a} vs {b}"
    );
}

fn request(seed: Option<u64>) -> pb::OptimizeGainsRequest {
    let mut by_traj = query("traj", 0.0);
    by_traj.reference = Some(pb::vehicle_query::Reference::Trajectory(trajectory()));
    let mut weighted = query("weighted", 0.3);
    weighted.weights = Some(pb::CostWeights {
        values: vec![2.0, 0.0, 0.5, 0.0, 0.0, 0.1, 0.0, 3.0],
    });
    pb::OptimizeGainsRequest {
        vehicles: vec![query("cf1", 0.1), by_traj, weighted],
        budget: Some(small_budget()),
        seed,
    }
}

#[tokio::test]
async fn optimize_predict_and_info_on_the_full_model() {
    let server = start("tiny_full.json", &["--max-vehicles", "32"]);
    let mut c = server.client().await;

    let info = c
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "full");
    assert_eq!(info.input_layout.len(), 81);
    assert_eq!(info.output_names.len(), 8);
    assert_eq!(info.output_units.len(), 8);
    assert_eq!(info.horizon_steps, 100);
    assert_eq!(info.lookahead_points, 21);
    assert_close(info.dt_s, 0.01, 1e-12, "dt_s");
    assert_close(info.lookahead_dt_s, 0.05, 1e-12, "lookahead_dt_s");
    assert_eq!(info.max_vehicles_per_request, 32);
    let names: Vec<_> = info.gain_bounds.iter().map(|b| b.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k_r", "k_omega"
        ]
    );
    assert_eq!(
        (info.gain_bounds[6].min, info.gain_bounds[6].max),
        (200.0, 600.0)
    );
    assert_eq!(info.default_weights.unwrap().values, DEFAULT_WEIGHTS);
    let b = info.default_budget.unwrap();
    assert_eq!(
        (b.uniform_samples, b.perturbations, b.iterations),
        (256, 256, 2)
    );

    let out = c
        .optimize_gains(request(Some(42)))
        .await
        .unwrap()
        .into_inner();
    let ids: Vec<_> = out.choices.iter().map(|c| c.vehicle_id.as_str()).collect();
    assert_eq!(ids, ["cf1", "traj", "weighted"]);
    let t = out.timing.unwrap();
    assert_eq!(t.forward_passes, 3);
    assert_eq!(t.rows_evaluated, 3 * (64 + 2 * (64 + 32)));
    assert!(t.compute_ms > 0.0 && t.queue_ms >= 0.0, "{t:?}");
    let custom = [2.0, 0.0, 0.5, 0.0, 0.0, 0.1, 0.0, 3.0];
    for (choice, w) in out
        .choices
        .iter()
        .zip([DEFAULT_WEIGHTS, DEFAULT_WEIGHTS, custom])
    {
        let g = gains_array(choice.gains.as_ref().unwrap());
        for (k, (v, b)) in g.iter().zip(&info.gain_bounds).enumerate() {
            assert!(
                (b.min..=b.max).contains(v),
                "{}: gain {k} = {v} outside [{}, {}]",
                choice.vehicle_id,
                b.min,
                b.max
            );
        }
        let m = measures(choice.predicted.as_ref().unwrap());
        assert!(m.iter().all(|v| v.is_finite()));
        let j: f64 = w.iter().zip(&m).map(|(w, c)| w * c).sum();
        assert_close(choice.predicted_cost, j, 1e-9, "predicted_cost vs w·c");
    }

    // Same seed and inputs → same gains; another seed → other gains; no seed = seed 0.
    let again = c
        .optimize_gains(request(Some(42)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.choices, out.choices);
    let other = c
        .optimize_gains(request(Some(43)))
        .await
        .unwrap()
        .into_inner();
    assert_ne!(other.choices[0].gains, out.choices[0].gains);
    let unseeded = c.optimize_gains(request(None)).await.unwrap().into_inner();
    let zero = c
        .optimize_gains(request(Some(0)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(unseeded.choices, zero.choices);

    // A vehicle's result does not depend on the others in the request.
    let mut alone = request(Some(42));
    alone.vehicles.truncate(1);
    let alone = c.optimize_gains(alone).await.unwrap().into_inner();
    assert_eq!(alone.choices[0], out.choices[0]);

    // Zero budget fields take the server's defaults (256, 256, 2).
    let defaults = c
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![query("d", 0.0)],
            budget: Some(pb::SearchBudget {
                iterations: 1,
                ..Default::default()
            }),
            seed: None,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(defaults.timing.unwrap().rows_evaluated, 256 + 512);

    // PredictPerformance of the chosen gains reproduces the search's prediction.
    let chosen = out.choices[0].gains.unwrap();
    let p = c
        .predict_performance(pb::PredictPerformanceRequest {
            rows: vec![row(chosen, 0.1), row(gains(), 0.0), row(gains(), 0.5)],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(p.measures.len(), 3);
    let t = p.timing.unwrap();
    assert_eq!((t.forward_passes, t.rows_evaluated), (1, 3));
    let predicted = measures(out.choices[0].predicted.as_ref().unwrap());
    for (a, b) in measures(&p.measures[0]).iter().zip(predicted) {
        assert_close(
            *a,
            b,
            1e-4,
            "PredictPerformance vs OptimizeGains prediction",
        );
    }
    assert!(
        p.measures
            .iter()
            .all(|m| measures(m).iter().all(|v| v.is_finite()))
    );
    assert_ne!(p.measures[1], p.measures[2], "the reference must matter");
}

#[tokio::test]
async fn notraj_model() {
    let server = start("tiny_notraj.json", &[]);
    let mut c = server.client().await;
    let info = c
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "notraj");
    assert_eq!(info.input_layout.len(), 21);
    let out = c
        .optimize_gains(request(Some(1)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(out.choices.len(), 3);
    for choice in &out.choices {
        let g = gains_array(choice.gains.as_ref().unwrap());
        for (v, b) in g.iter().zip(&info.gain_bounds) {
            assert!((b.min..=b.max).contains(v));
        }
    }
    let p = c
        .predict_performance(pb::PredictPerformanceRequest {
            rows: vec![row(gains(), 0.0)],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(p.measures.len(), 1);
}

/// A model with a screening model (and a proposal): GetModelInfo describes every mode, the
/// default is the proposal search (`--mode auto`: the model ships a proposal) unless `--mode
/// cascade`, old requests (no mode, no current gains) are answered, and the timing reports the
/// rows of both models.
#[tokio::test]
async fn cascade_mode_over_the_wire() {
    {
        let server = start("tiny_cascade.json", &[]);
        let mut c = server.client().await;
        let info = c
            .get_model_info(pb::GetModelInfoRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            info.default_budget.unwrap().mode,
            pb::SearchMode::Proposal as i32
        );
        assert_eq!(info.search_modes.len(), 3);
    }
    let server = start("tiny_cascade.json", &["--mode", "cascade"]);
    let mut c = server.client().await;
    let info = c
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    let b = info.default_budget.unwrap();
    assert_eq!(b.mode, pb::SearchMode::Cascade as i32);
    assert_eq!((b.uniform_samples, b.confirm_candidates), (96, 8));
    let names: Vec<_> = info.search_modes.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names, ["full", "cascade", "proposal"]);
    assert!(
        info.search_modes[2]
            .proposal_model
            .starts_with("tiny_proposal.json (2 heads")
    );
    let cascade = &info.search_modes[1];
    assert!(cascade.mflops_per_vehicle > 0.0 && !cascade.description.is_empty());
    assert!(info.search_modes[0].mflops_per_vehicle > cascade.mflops_per_vehicle);

    // An old client: no budget, no current gains.
    let old = c
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![query("old", 0.1)],
            budget: None,
            seed: None,
        })
        .await
        .unwrap()
        .into_inner();
    let t = old.timing.unwrap();
    assert_eq!(
        (t.screen_rows_evaluated, t.rows_evaluated),
        (256 + 1, 8 + 1)
    );
    assert!(t.predictor_mflops > 0.0);

    // A warm vehicle, and the same in Full mode.
    let mut warm = query("warm", 0.1);
    warm.current_gains = old.choices[0].gains;
    let w = c
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![warm.clone()],
            budget: None,
            seed: None,
        })
        .await
        .unwrap()
        .into_inner();
    let t = w.timing.unwrap();
    assert_eq!(
        (t.screen_rows_evaluated, t.rows_evaluated),
        (256 + 2 + 64, 8 + 2)
    );
    let full = c
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![warm.clone()],
            budget: Some(pb::SearchBudget {
                mode: pb::SearchMode::Full as i32,
                ..Default::default()
            }),
            seed: None,
        })
        .await
        .unwrap()
        .into_inner();
    let t = full.timing.unwrap();
    assert_eq!((t.screen_rows_evaluated, t.rows_evaluated), (0, 1280));
    // The proposal mode: 2 heads + current + nominal, then 1 round of 24 perturbations.
    let proposal = c
        .optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![warm.clone(), query("cold", 0.3)],
            budget: Some(pb::SearchBudget {
                mode: pb::SearchMode::Proposal as i32,
                ..Default::default()
            }),
            seed: None,
        })
        .await
        .unwrap()
        .into_inner();
    let t = proposal.timing.unwrap();
    assert_eq!(
        (
            t.screen_rows_evaluated,
            t.rows_evaluated,
            t.proposal_rows_evaluated
        ),
        (0, (2 + 2 + 24) + (2 + 1 + 24), 2)
    );
    assert_eq!(t.forward_passes, 2, "round 0 and one refinement round on F̂");

    // Bad inputs name their fields.
    let refused = |r: Result<tonic::Response<pb::OptimizeGainsResponse>, tonic::Status>| {
        let s = r.unwrap_err();
        assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
        s.message().to_string()
    };
    let mut bad = warm.clone();
    bad.current_gains.as_mut().unwrap().k_r = 1e5;
    let msg = refused(
        c.optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![bad],
            budget: None,
            seed: None,
        })
        .await,
    );
    assert!(msg.starts_with("vehicles[0].current_gains.k_r"), "{msg}");
    let msg = refused(
        c.optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![warm.clone()],
            budget: Some(pb::SearchBudget {
                mode: 9,
                ..Default::default()
            }),
            seed: None,
        })
        .await,
    );
    assert!(msg.starts_with("budget.mode"), "{msg}");
    let msg = refused(
        c.optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![warm],
            budget: Some(pb::SearchBudget {
                mode: pb::SearchMode::Cascade as i32,
                confirm_candidates: 5000,
                ..Default::default()
            }),
            seed: None,
        })
        .await,
    );
    assert!(msg.starts_with("budget.confirm_candidates"), "{msg}");
    let msg = refused(
        c.optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![query("p", 0.0)],
            budget: Some(pb::SearchBudget {
                mode: pb::SearchMode::Proposal as i32,
                confirm_candidates: 2,
                ..Default::default()
            }),
            seed: None,
        })
        .await,
    );
    assert!(msg.starts_with("budget.confirm_candidates"), "{msg}");
}

/// Several hosted models (issue 16): the single-airframe model answers the Crazyflies, the
/// multi-airframe model the other airframes; a request no one model serves is refused naming
/// the field.
#[tokio::test]
async fn several_models_route_by_airframe() {
    use pb::vehicle_query::Airframe as Af;
    let server = start(
        "tiny_full.json",
        &[
            "--model",
            fixture("tiny_full_airframe.json").to_str().unwrap(),
        ],
    );
    let mut c = server.client().await;
    let info = c
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "full");
    assert_eq!(info.airframes.as_ref().unwrap().presets, ["crazyflie"]);
    assert_eq!(info.hosted_models.len(), 1);
    let other = &info.hosted_models[0];
    assert_eq!(other.name, "full_airframe");
    assert_eq!(other.input_layout.len(), 96);
    let a = other.airframes.as_ref().unwrap();
    assert_eq!(a.presets, ["crazyflie", "hummingbird"]);
    assert_eq!(a.ranges[0].name, "mass_kg");
    assert_eq!((a.ranges[0].min, a.ranges[0].max), (0.03, 0.5));

    let ask = |airframe: Option<Af>| pb::OptimizeGainsRequest {
        vehicles: vec![pb::VehicleQuery {
            airframe,
            ..query("v", 0.1)
        }],
        budget: Some(small_budget()),
        seed: Some(1),
    };
    let cf = c.optimize_gains(ask(None)).await.unwrap().into_inner();
    assert!(cf.model.starts_with("full "), "{}", cf.model);
    let hb = c
        .optimize_gains(ask(Some(Af::AirframePreset("hummingbird".into()))))
        .await
        .unwrap()
        .into_inner();
    assert!(hb.model.starts_with("full_airframe "), "{}", hb.model);
    // Between the two presets: only the multi-airframe model serves it.
    let mut mid = taco_proto::airframe_to_pb(&taco_core::airframe::HUMMINGBIRD);
    mid.mass_kg = 0.2;
    let r = c
        .optimize_gains(ask(Some(Af::AirframeParams(mid))))
        .await
        .unwrap()
        .into_inner();
    assert!(r.model.starts_with("full_airframe "), "{}", r.model);
    // Outside every model's ranges: INVALID_ARGUMENT naming the parameter.
    let s = c
        .optimize_gains(ask(Some(Af::AirframePreset("crazyflie-brushless".into()))))
        .await
        .unwrap_err();
    assert_eq!(s.code(), tonic::Code::InvalidArgument);
    assert!(
        s.message().starts_with("vehicles[0].airframe.mass_kg"),
        "{}",
        s.message()
    );
    assert!(
        s.message().contains("full, full_airframe"),
        "{}",
        s.message()
    );
    // Unknown preset: refused by the conversion.
    let s = c
        .optimize_gains(ask(Some(Af::AirframePreset("typhoon".into()))))
        .await
        .unwrap_err();
    assert!(
        s.message().starts_with("vehicles[0].airframe_preset"),
        "{}",
        s.message()
    );
}
