//! Bearer-token auth, TLS, Prometheus metrics and the `health` subcommand.

use std::io::{Read, Write};
use std::process::Command;
use std::time::Duration;

use taco_e2e::taco_proto::pb;
use taco_e2e::taco_proto::pb::gain_tuner_client::GainTunerClient;
use taco_e2e::*;
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

fn bin() -> &'static std::path::Path {
    std::path::Path::new(env!("CARGO_BIN_EXE_taco-server"))
}

fn tls_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tls")
}

fn small_request() -> pb::OptimizeGainsRequest {
    pb::OptimizeGainsRequest {
        vehicles: vec![query("a", 0.0)],
        budget: Some(small_budget()),
        seed: None,
    }
}

#[tokio::test]
async fn bearer_token_guards_the_tuner_but_not_health() {
    let dir = std::env::temp_dir().join(format!("taco-auth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let token_file = dir.join("token");
    std::fs::write(&token_file, "s3cret-token\n").unwrap();
    let server = Server::start(
        bin(),
        &fixture("tiny_full.json"),
        &["--auth-token-file", token_file.to_str().unwrap()],
    );
    let mut c = server.client().await;
    let s = c.optimize_gains(small_request()).await.unwrap_err();
    assert_eq!(s.code(), Code::Unauthenticated, "{s:?}");
    let with = |token: &str| {
        let mut r = tonic::Request::new(small_request());
        r.metadata_mut()
            .insert("authorization", format!("Bearer {token}").parse().unwrap());
        r
    };
    let s = c.optimize_gains(with("wrong")).await.unwrap_err();
    assert_eq!(s.code(), Code::Unauthenticated);
    c.optimize_gains(with("s3cret-token")).await.unwrap();
    // Health stays open for probes.
    let mut h = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let st = h
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        st.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[tokio::test]
async fn tls_serves_verified_clients_only() {
    let dir = tls_dir();
    let server = Server::start(
        bin(),
        &fixture("tiny_full.json"),
        &[
            "--tls-cert",
            dir.join("server.crt").to_str().unwrap(),
            "--tls-key",
            dir.join("server.key").to_str().unwrap(),
        ],
    );
    let ca = std::fs::read(dir.join("ca.crt")).unwrap();
    let channel = Channel::from_shared(format!("https://localhost:{}", server.addr.port()))
        .unwrap()
        .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca)))
        .unwrap()
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .expect("TLS connect");
    GainTunerClient::new(channel)
        .optimize_gains(small_request())
        .await
        .unwrap();
    // A plaintext client gets no answer.
    let plain = Channel::from_shared(server.url())
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(2))
        .connect()
        .await;
    if let Ok(ch) = plain {
        assert!(
            GainTunerClient::new(ch)
                .optimize_gains(small_request())
                .await
                .is_err()
        );
    }
    // The health subcommand speaks TLS with --tls-ca.
    let out = Command::new(bin())
        .args([
            "health",
            "--addr",
            &format!("localhost:{}", server.addr.port()),
        ])
        .args(["--tls-ca", dir.join("ca.crt").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
}

/// A free loopback port (bound and released; the exporter binds it right after).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn scrape(port: u16) -> String {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut body = String::new();
    s.read_to_string(&mut body).unwrap();
    body
}

#[tokio::test]
async fn prometheus_metrics_count_requests_and_batches() {
    let port = free_port();
    let server = Server::start(
        bin(),
        &fixture("tiny_full.json"),
        &["--metrics-listen", &format!("127.0.0.1:{port}")],
    );
    let mut c = server.client().await;
    for _ in 0..3 {
        c.optimize_gains(small_request()).await.unwrap();
    }
    let _ = c
        .optimize_gains(pb::OptimizeGainsRequest::default())
        .await
        .unwrap_err();
    let text = scrape(port);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(
        text.contains(r#"taco_requests_total{rpc="OptimizeGains",code="OK"} 3"#),
        "{text}"
    );
    assert!(
        text.contains(r#"taco_requests_total{rpc="OptimizeGains",code="INVALID_ARGUMENT"} 1"#),
        "{text}"
    );
    for name in [
        "taco_request_duration_seconds_bucket",
        "taco_batch_requests_bucket",
        "taco_batch_rows_bucket",
        "taco_queue_depth",
    ] {
        assert!(text.contains(name), "{name} missing:\n{text}");
    }
}

#[tokio::test]
async fn health_subcommand_exit_codes() {
    let server = Server::start(bin(), &fixture("tiny_full.json"), &[]);
    let run = |addr: String| {
        Command::new(bin())
            .args(["health", "--addr", &addr, "--timeout-s", "2"])
            .output()
            .unwrap()
    };
    let ok = run(server.addr.to_string());
    assert!(ok.status.success(), "{ok:?}");
    assert_eq!(String::from_utf8_lossy(&ok.stdout).trim(), "SERVING");
    let down = run(format!("127.0.0.1:{}", free_port()));
    assert!(!down.status.success());
    assert!(
        String::from_utf8_lossy(&down.stderr).contains("cannot connect"),
        "{down:?}"
    );
}
