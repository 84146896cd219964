//! Prometheus metrics through the `metrics` facade: every name the server records is here.
//! Without an installed recorder (tests, `--metrics-listen` unset) the calls are no-ops.
//!
//! - `taco_requests_total{rpc, code}` — finished requests by gRPC code;
//! - `taco_request_duration_seconds{rpc}` — handler latency (histogram);
//! - `taco_batch_requests` / `taco_batch_rows` — OptimizeGains requests and candidate rows per
//!   round of one coalesced batch (histograms);
//! - `taco_queue_depth` — jobs waiting for the engine (gauge);
//! - `taco_jobs_dropped_total{reason}` — jobs skipped because their caller left
//!   (`cancelled`), the queue would have made them late (`shed`, answered RESOURCE_EXHAUSTED) or
//!   their deadline passed or is shorter than their work (`deadline`);
//! - `taco_streams_open` — open TuneStream streams (gauge);
//! - `taco_answers_total{selection, answer}` — OptimizeGains/TuneStream answers by selection
//!   rule and by the candidate that answered (search, current_gains, nominal_gains).

use std::net::SocketAddr;
use std::time::Duration;

use metrics::{counter, gauge, histogram};
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder};

/// Installs the global Prometheus recorder and serves `/metrics` on `addr` (plain HTTP).
/// Must be called from within a tokio runtime.
pub fn install(addr: SocketAddr) -> Result<(), BuildError> {
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(
            Matcher::Full("taco_request_duration_seconds".into()),
            &[
                0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0,
            ],
        )?
        .set_buckets_for_metric(
            Matcher::Full("taco_batch_requests".into()),
            &[
                1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0,
            ],
        )?
        .set_buckets_for_metric(
            Matcher::Full("taco_batch_rows".into()),
            &[
                512.0, 2048.0, 8192.0, 32768.0, 131072.0, 524288.0, 2097152.0,
            ],
        )?
        .install()?;
    describe();
    Ok(())
}

fn describe() {
    metrics::describe_counter!(
        "taco_requests_total",
        "Finished requests by RPC and gRPC code"
    );
    metrics::describe_histogram!(
        "taco_request_duration_seconds",
        metrics::Unit::Seconds,
        "Request latency inside the server"
    );
    metrics::describe_histogram!(
        "taco_batch_requests",
        "OptimizeGains requests coalesced into one engine batch"
    );
    metrics::describe_histogram!(
        "taco_batch_rows",
        "Candidate rows per search round of one engine batch"
    );
    metrics::describe_gauge!("taco_queue_depth", "Jobs waiting for the engine thread");
    metrics::describe_counter!(
        "taco_jobs_dropped_total",
        "Jobs skipped before reaching the predictor (cancelled: caller gone; shed: the queue would make it late; deadline: passed or shorter than its work)"
    );
    metrics::describe_gauge!("taco_streams_open", "Open TuneStream streams");
    metrics::describe_counter!(
        "taco_answers_total",
        "Vehicle answers by selection rule and the candidate that answered"
    );
}

/// One vehicle's answer.
pub fn answer(selection: &'static str, answer: &'static str) {
    counter!("taco_answers_total", "selection" => selection, "answer" => answer).increment(1);
}

/// A finished request.
pub fn request(rpc: &'static str, code: tonic::Code, elapsed: Duration) {
    counter!("taco_requests_total", "rpc" => rpc, "code" => crate::error::code_name(code))
        .increment(1);
    histogram!("taco_request_duration_seconds", "rpc" => rpc).record(elapsed.as_secs_f64());
}

pub fn queue_depth(depth: usize) {
    gauge!("taco_queue_depth").set(depth as f64);
}

pub fn batch(requests: usize, round_rows: usize) {
    histogram!("taco_batch_requests").record(requests as f64);
    histogram!("taco_batch_rows").record(round_rows as f64);
}

pub fn dropped(reason: &'static str) {
    counter!("taco_jobs_dropped_total", "reason" => reason).increment(1);
}

pub fn stream_opened() {
    gauge!("taco_streams_open").increment(1.0);
}

pub fn stream_closed() {
    gauge!("taco_streams_open").decrement(1.0);
}
