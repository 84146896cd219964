//! Health, reflection and graceful shutdown of the real binary.

use std::time::{Duration, Instant};

use taco_e2e::taco_proto::pb;
use taco_e2e::*;

fn start(model: &str, extra: &[&str]) -> Server {
    Server::start(
        std::path::Path::new(env!("CARGO_BIN_EXE_taco-server")),
        &fixture(model),
        extra,
    )
}
use tokio_stream::StreamExt;
use tonic::Code;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

fn check(service: &str) -> HealthCheckRequest {
    HealthCheckRequest {
        service: service.into(),
    }
}

#[tokio::test]
async fn health_reports_serving() {
    let server = start("tiny_full.json", &[]);
    let mut h = HealthClient::new(server.channel().await);
    for service in ["", "taco.v1.GainTuner"] {
        let r = h.check(check(service)).await.unwrap().into_inner();
        assert_eq!(r.status(), ServingStatus::Serving, "{service:?}");
    }
    let e = h.check(check("no.such.Service")).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
}

#[tokio::test]
async fn reflection_lists_the_services() {
    let server = start("tiny_full.json", &[]);
    let mut r = ServerReflectionClient::new(server.channel().await);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = r
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let resp = stream.next().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else {
        panic!("unexpected reflection response {resp:?}");
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    for want in [
        "taco.v1.GainTuner",
        "grpc.health.v1.Health",
        "grpc.reflection.v1.ServerReflection",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
}

#[tokio::test]
async fn sigterm_drains_in_flight_requests_and_exits_0() {
    let mut server = start("tiny_full.json", &[]);
    let mut c = server.client().await;
    let mut h = HealthClient::new(server.channel().await);
    // Most of a second of work for the tiny model, so that SIGTERM arrives mid-request.
    let req = pb::OptimizeGainsRequest {
        vehicles: vec![query("slow", 0.0); 16],
        budget: Some(pb::SearchBudget {
            uniform_samples: 4096,
            perturbations: 4096,
            iterations: 7,
            perturbation_std: 0.05,
            mode: pb::SearchMode::Full as i32,
            confirm_candidates: 0,
            selection: pb::SelectionRule::Argmin as i32,
        }),
        seed: None,
    };
    let in_flight = tokio::spawn(async move {
        let r = c.optimize_gains(req).await;
        (r, Instant::now())
    });
    let watch = tokio::spawn(async move {
        let mut s = h
            .watch(check("taco.v1.GainTuner"))
            .await
            .unwrap()
            .into_inner();
        let mut seen = Vec::new();
        while let Some(Ok(m)) = s.next().await {
            seen.push(m.status());
            if m.status() == ServingStatus::NotServing {
                break;
            }
        }
        seen
    });
    tokio::time::sleep(Duration::from_millis(200)).await;
    server.signal(SIGTERM);
    let signalled = Instant::now();
    let (out, done) = in_flight.await.unwrap();
    let out = out.expect("the in-flight request completes");
    assert!(
        done > signalled,
        "the request finished before SIGTERM: nothing was drained"
    );
    assert_eq!(out.into_inner().choices.len(), 16);
    let seen = tokio::time::timeout(Duration::from_secs(10), watch)
        .await
        .expect("health watch ends")
        .unwrap();
    assert_eq!(
        seen,
        [ServingStatus::Serving, ServingStatus::NotServing],
        "health goes NOT_SERVING on shutdown"
    );
    let status = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(15)))
        .await
        .unwrap();
    assert!(status.success(), "exit status {status}");
}

#[tokio::test]
async fn sigint_exits_0() {
    let mut server = start("tiny_notraj.json", &[]);
    let mut c = server.client().await;
    c.get_model_info(pb::GetModelInfoRequest {}).await.unwrap();
    server.signal(SIGINT);
    let status = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(15)))
        .await
        .unwrap();
    assert!(status.success(), "exit status {status}");
}

/// Regression (CI stop 8): a SIGINT that arrives right after `listening on`, before the first
/// request, used to hit the default disposition because the handler was installed lazily.
#[tokio::test]
async fn sigint_right_after_listening_exits_0() {
    for _ in 0..3 {
        let mut server = start("tiny_notraj.json", &[]);
        server.signal(SIGINT);
        let status = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(15)))
            .await
            .unwrap();
        assert!(status.success(), "exit status {status}");
    }
}
