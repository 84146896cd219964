//! Invalid requests come back as INVALID_ARGUMENT naming the field; the server keeps serving.

use taco_e2e::taco_proto::pb;
use taco_e2e::*;

fn start(model: &str, extra: &[&str]) -> Server {
    Server::start(
        std::path::Path::new(env!("CARGO_BIN_EXE_taco-server")),
        &fixture(model),
        extra,
    )
}
use tonic::Code;

#[track_caller]
fn assert_invalid<T: std::fmt::Debug>(r: Result<T, tonic::Status>, field: &str, contains: &str) {
    let s = r.expect_err("expected INVALID_ARGUMENT");
    assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
    assert!(
        s.message().starts_with(&format!("{field}: ")) && s.message().contains(contains),
        "expected `{field}: …{contains}…`, got {:?}",
        s.message()
    );
}

fn vehicles(v: Vec<pb::VehicleQuery>) -> pb::OptimizeGainsRequest {
    pb::OptimizeGainsRequest {
        vehicles: v,
        budget: Some(small_budget()),
        seed: None,
    }
}

#[tokio::test]
async fn invalid_requests_name_the_field() {
    let server = start(
        "tiny_full.json",
        &["--max-vehicles", "4", "--max-rows", "8"],
    );
    let mut c = server.client().await;
    let ok = || query("ok", 0.0);

    let mut q = ok();
    q.state.as_mut().unwrap().velocity_world_m_s = Some(v3(0.0, f64::NAN, 0.0));
    assert_invalid(
        c.optimize_gains(vehicles(vec![q])).await,
        "vehicles[0].state.velocity_world_m_s.y",
        "finite",
    );

    let mut q = ok();
    q.reference = Some(pb::vehicle_query::Reference::Lookahead(pb::Lookahead {
        relative_position_m: lookahead(0.0, 1.0).relative_position_m[..20].to_vec(),
    }));
    assert_invalid(
        c.optimize_gains(vehicles(vec![ok(), q])).await,
        "vehicles[1].lookahead.relative_position_m",
        "21",
    );

    let mut q = ok();
    q.reference = None;
    assert_invalid(
        c.optimize_gains(vehicles(vec![q])).await,
        "vehicles[0].reference",
        "required",
    );

    assert_invalid(
        c.optimize_gains(vehicles(vec![ok(); 5])).await,
        "vehicles",
        "limit of 4",
    );
    assert_invalid(
        c.optimize_gains(vehicles(vec![])).await,
        "vehicles",
        "at least one",
    );

    let mut q = ok();
    q.state.as_mut().unwrap().attitude = Some(pb::Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.5,
        w: 1.0,
    });
    assert_invalid(
        c.optimize_gains(vehicles(vec![ok(), ok(), ok(), q])).await,
        "vehicles[3].state.attitude",
        "must be a unit quaternion",
    );

    let mut q = ok();
    q.state = None;
    assert_invalid(
        c.optimize_gains(vehicles(vec![q])).await,
        "vehicles[0].state",
        "required",
    );

    let mut q = ok();
    q.weights = Some(pb::CostWeights {
        values: vec![1.0; 7],
    });
    assert_invalid(
        c.optimize_gains(vehicles(vec![q])).await,
        "vehicles[0].weights.values",
        "8",
    );

    let mut q = ok();
    q.reference = Some(pb::vehicle_query::Reference::Trajectory(trajectory()));
    q.state.as_mut().unwrap().position_world_m = None;
    assert_invalid(
        c.optimize_gains(vehicles(vec![q])).await,
        "vehicles[0].state.position_world_m",
        "required",
    );

    let mut r = vehicles(vec![ok()]);
    r.budget = Some(pb::SearchBudget {
        iterations: 1 << 20,
        ..small_budget()
    });
    assert_invalid(c.optimize_gains(r).await, "budget", "candidates");
    let mut r = vehicles(vec![ok()]);
    r.budget = Some(pb::SearchBudget {
        perturbation_std: 2.0,
        ..small_budget()
    });
    assert_invalid(
        c.optimize_gains(r).await,
        "budget.perturbation_std",
        "(0, 1]",
    );

    let predict = |rows| pb::PredictPerformanceRequest { rows };
    let mut g = gains();
    g.k_r = 1e4;
    assert_invalid(
        c.predict_performance(predict(vec![
            row(gains(), 0.0),
            row(gains(), 0.0),
            row(g, 0.0),
        ]))
        .await,
        "rows[2].gains.k_r",
        "outside the model's bounds",
    );
    let mut g = gains();
    g.kp_x = -1.0;
    assert_invalid(
        c.predict_performance(predict(vec![row(g, 0.0)])).await,
        "rows[0].gains.kp_x",
        ">= 0",
    );
    let mut bad = row(gains(), 0.0);
    bad.state.as_mut().unwrap().body_rates_body_rad_s = Some(v3(0.0, 0.0, f64::INFINITY));
    assert_invalid(
        c.predict_performance(predict(vec![row(gains(), 0.0), bad]))
            .await,
        "rows[1].state.body_rates_body_rad_s.z",
        "finite",
    );
    let mut bad = row(gains(), 0.0);
    bad.gains = None;
    assert_invalid(
        c.predict_performance(predict(vec![bad])).await,
        "rows[0].gains",
        "required",
    );
    assert_invalid(
        c.predict_performance(predict(vec![])).await,
        "rows",
        "at least one",
    );
    assert_invalid(
        c.predict_performance(predict(vec![row(gains(), 0.0); 9]))
            .await,
        "rows",
        "limit of 8",
    );

    // Still serving.
    let out = c
        .optimize_gains(vehicles(vec![ok(); 4]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(out.choices.len(), 4);
}
