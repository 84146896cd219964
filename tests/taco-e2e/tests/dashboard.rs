//! The Grafana dashboard `deploy/grafana/taco-server.json` queries only metrics that a real
//! `taco-server` exports: the test starts the release binary with `--metrics-listen`, makes it
//! record every metric (OptimizeGains OK and INVALID_ARGUMENT, PredictPerformance, a
//! TuneStream left open, a job dropped for its deadline), scrapes `/metrics` over HTTP and
//! checks every `taco_*` name in every panel's `expr` (and in the template variables' queries)
//! against the scrape; and that every metric family the server exports has a panel.
//!
//! The server binary is `target/<profile>/taco-server` beside this test's `deps/` folder
//! (`cargo test --workspace` builds it; alone: `cargo build --release -p taco-server` first) or
//! `$TACO_SERVER_BIN`; ONNX Runtime comes from `$ORT_DYLIB_PATH` (scripts/test sets it).

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde_json::Value;
use taco_e2e::taco_proto::pb;
use taco_e2e::*;
use tonic::Code;

const DASHBOARD: &str = "deploy/grafana/taco-server.json";

fn server_bin() -> PathBuf {
    // target/<profile>/deps/dashboard-<hash>: the server is beside deps/.
    let exe = std::env::current_exe().expect("the test executable's path");
    taco_e2e::server_bin(exe.parent().expect("the test executable sits in deps/"))
}

/// PromQL queries of a dashboard: every panel's `targets[].expr` (rows' nested panels too) and
/// every query variable's query, each with where it was found.
fn queries(dashboard: &Value) -> Vec<(String, String)> {
    fn panels(list: &Value, out: &mut Vec<(String, String)>) {
        for p in list.as_array().into_iter().flatten() {
            let title = p["title"].as_str().unwrap_or("?");
            for t in p["targets"].as_array().into_iter().flatten() {
                if let Some(e) = t["expr"].as_str() {
                    let refid = t["refId"].as_str().unwrap_or("?");
                    out.push((format!("panel {title:?} query {refid}"), e.to_string()));
                }
            }
            panels(&p["panels"], out);
        }
    }
    let mut out = Vec::new();
    panels(&dashboard["panels"], &mut out);
    for v in dashboard["templating"]["list"]
        .as_array()
        .into_iter()
        .flatten()
    {
        let q = v["query"]["query"].as_str().or(v["query"].as_str());
        if v["type"] == "query"
            && let Some(q) = q
        {
            out.push((format!("variable {}", v["name"]), q.to_string()));
        }
    }
    out
}

/// The `taco_*` metric names a PromQL expression mentions: identifiers outside string literals
/// (so label values such as `rpc="OptimizeGains"` are not names).
fn metric_names(expr: &str) -> BTreeSet<String> {
    let mut names = BTreeSet::new();
    let mut chars = expr.char_indices().peekable();
    while let Some((start, c)) = chars.next() {
        if matches!(c, '"' | '\'' | '`') {
            let mut escaped = false;
            for (_, d) in chars.by_ref() {
                if escaped {
                    escaped = false;
                } else if d == '\\' && c != '`' {
                    escaped = true;
                } else if d == c {
                    break;
                }
            }
        } else if c.is_ascii_alphabetic() || c == '_' || c == ':' {
            let mut end = start + c.len_utf8();
            while let Some(&(i, d)) = chars.peek() {
                if !(d.is_ascii_alphanumeric() || d == '_' || d == ':') {
                    break;
                }
                end = i + d.len_utf8();
                chars.next();
            }
            let ident = &expr[start..end];
            if ident.starts_with("taco_") {
                names.insert(ident.to_string());
            }
        }
    }
    names
}

/// Sample names of a Prometheus text exposition (`name{labels} value` lines).
fn scraped_names(body: &str) -> BTreeSet<String> {
    body.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .filter_map(|l| l.split(['{', ' ']).next())
        .map(str::to_string)
        .collect()
}

/// The metric family of a sample name (histogram series share their family's panel).
fn family(name: &str) -> &str {
    ["_bucket", "_sum", "_count"]
        .iter()
        .find_map(|s| name.strip_suffix(s))
        .unwrap_or(name)
}

/// `where: name` for every `taco_*` name a dashboard query uses that the scrape lacks.
fn missing(dashboard: &Value, scraped: &BTreeSet<String>) -> Vec<String> {
    let mut out = Vec::new();
    for (place, expr) in queries(dashboard) {
        for name in metric_names(&expr) {
            if !scraped.contains(&name) {
                out.push(format!("{place}: {name}"));
            }
        }
    }
    out
}

/// GET /metrics over plain HTTP/1.1; the body (panics on anything but 200).
fn scrape(addr: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("{addr}: {e}"));
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, body) = raw.split_once("\r\n\r\n").expect("an HTTP response");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        dechunk(body)
    } else {
        body.to_string()
    }
}

fn dechunk(mut body: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = body.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).expect("a chunk size");
        if n == 0 {
            break;
        }
        out.push_str(&rest[..n]);
        body = rest[n..].trim_start_matches("\r\n");
    }
    out
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn dashboard() -> Value {
    let path = workspace_root().join(DASHBOARD);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{DASHBOARD}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{DASHBOARD}: {e}"))
}

#[tokio::test]
async fn every_metric_the_dashboard_queries_is_exported() {
    let dash = dashboard();
    let wanted: BTreeSet<String> = queries(&dash)
        .iter()
        .flat_map(|(_, e)| metric_names(e))
        .collect();
    assert!(
        wanted.len() >= 8,
        "{DASHBOARD} queries only {wanted:?}: the extraction or the dashboard is broken"
    );

    let metrics_addr = format!("127.0.0.1:{}", free_port());
    let server = Server::start(
        &server_bin(),
        &fixture("tiny_full.json"),
        &["--metrics-listen", &metrics_addr],
    );
    let mut c = server.client().await;
    // OptimizeGains, OK (this also calibrates the engine's time per row) and one invalid
    // request (INVALID_ARGUMENT: no vehicles).
    for i in 0..3 {
        c.optimize_gains(pb::OptimizeGainsRequest {
            vehicles: vec![query("cf", 0.1 * f64::from(i))],
            budget: Some(small_budget()),
            seed: Some(1),
        })
        .await
        .unwrap();
    }
    let invalid = c
        .optimize_gains(pb::OptimizeGainsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(invalid.code(), Code::InvalidArgument, "{invalid}");
    c.predict_performance(pb::PredictPerformanceRequest {
        rows: vec![row(gains(), 0.0)],
    })
    .await
    .unwrap();
    // A TuneStream that stays open while we scrape (taco_streams_open).
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::TuneStreamRequest {
        sequence: 1,
        query: Some(query("stream", 0.0)),
        budget: Some(small_budget()),
        seed: Some(2),
        deadline_ms: None,
    })
    .await
    .unwrap();
    let mut answers = c
        .tune_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let first = tokio::time::timeout(Duration::from_secs(30), answers.message())
        .await
        .expect("the stream answers")
        .unwrap()
        .expect("one answer");
    assert_eq!(first.sequence, 1);
    // A job dropped before it reaches the predictor (taco_jobs_dropped_total). `busy` keeps
    // the engine thread working for a while (about 2 M rows: about a second for the tiny model
    // here); `late`, the same search with a 100 ms deadline, then either waits behind it until its
    // deadline has passed, or, should `busy` be done already, is refused at once because the
    // engine, having timed `busy`, knows it cannot finish in time. Both count as dropped.
    let search = |id: &str| pb::OptimizeGainsRequest {
        vehicles: vec![query(id, 0.0); 32],
        budget: Some(pb::SearchBudget {
            uniform_samples: 4096,
            perturbations: 4096,
            iterations: 7,
            perturbation_std: 0.05,
            mode: pb::SearchMode::Full as i32,
            confirm_candidates: 0,
            selection: pb::SelectionRule::Argmin as i32,
        }),
        seed: Some(3),
    };
    let mut busy_client = c.clone();
    let busy_request = search("busy");
    let busy = tokio::spawn(async move { busy_client.optimize_gains(busy_request).await });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut late = tonic::Request::new(search("late"));
    late.set_timeout(Duration::from_millis(100));
    let late = c.optimize_gains(late).await.unwrap_err();
    assert!(
        matches!(late.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{late}"
    );

    // Every name the dashboard wants (the drop is counted on the engine thread once `busy` is
    // done, after the client gave up).
    let deadline = Instant::now() + Duration::from_secs(60);
    let (body, scraped) = loop {
        let body = scrape(&metrics_addr);
        let scraped = scraped_names(&body);
        if wanted.is_subset(&scraped) || Instant::now() > deadline {
            break (body, scraped);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let gaps = missing(&dash, &scraped);
    assert!(
        gaps.is_empty(),
        "{DASHBOARD} queries metrics the server does not export:\n  {}\n--- scrape ---\n{body}",
        gaps.join("\n  ")
    );
    // The histograms are exported as histograms (buckets), which histogram_quantile needs,
    // not as summaries (metrics-exporter-prometheus's default without set_buckets).
    for h in [
        "taco_request_duration_seconds",
        "taco_batch_requests",
        "taco_batch_rows",
    ] {
        assert!(
            body.contains(&format!("# TYPE {h} histogram")),
            "{h} is not a histogram:\n{body}"
        );
    }
    // And the other way round: every family the server exports has a panel.
    let queried: BTreeSet<&str> = wanted.iter().map(|n| family(n)).collect();
    let unqueried: Vec<&str> = scraped
        .iter()
        .filter(|n| n.starts_with("taco_"))
        .map(|n| family(n))
        .filter(|f| !queried.contains(f))
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    assert!(
        unqueried.is_empty(),
        "the server exports {unqueried:?}, which no panel of {DASHBOARD} shows"
    );
    drop(tx);
    busy.await.unwrap().expect("the busy search completes");
}

#[test]
fn a_metric_the_server_does_not_export_is_reported() {
    let dash: Value = serde_json::from_str(
        r#"{"panels": [
            {"title": "ok", "targets": [{"refId": "A",
                "expr": "sum by (rpc) (rate(taco_requests_total{code=\"OK\"}[5m]))"}]},
            {"type": "row", "title": "row", "panels": [
                {"title": "made up", "targets": [{"refId": "B",
                    "expr": "rate(taco_nonexistent_total[5m]) / rate(taco_requests_total[5m])"}]}]}
        ]}"#,
    )
    .unwrap();
    let scraped = scraped_names(
        "# TYPE taco_requests_total counter\n\
         taco_requests_total{rpc=\"OptimizeGains\",code=\"OK\"} 3\n",
    );
    assert_eq!(
        missing(&dash, &scraped),
        [r#"panel "made up" query B: taco_nonexistent_total"#]
    );
}

#[test]
fn names_are_identifiers_outside_strings() {
    let names = metric_names(
        r#"histogram_quantile(0.99, sum by (le) (rate(taco_request_duration_seconds_bucket{rpc="taco_not_a_metric", job=~"$job"}[$__rate_interval]))) / ignoring(x) my_taco_thing + taco_queue_depth"#,
    );
    assert_eq!(
        names.into_iter().collect::<Vec<_>>(),
        ["taco_queue_depth", "taco_request_duration_seconds_bucket"]
    );
    assert_eq!(family("taco_batch_rows_bucket"), "taco_batch_rows");
    assert_eq!(family("taco_queue_depth"), "taco_queue_depth");
}
