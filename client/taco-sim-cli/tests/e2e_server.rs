//! The simulator client against the real `taco-server` on 127.0.0.1 with the shipped model:
//! `fly --server`, `loadtest`, `latency`, and a server killed and restarted mid-flight.
//!
//! The server binary is the one next to this package's `taco-sim` (`cargo test --workspace`
//! builds both; with `-p taco-sim-cli` alone, build it first: `cargo build -p taco-server`, same
//! profile), or `$TACO_SERVER_BIN`.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use taco_e2e::{Server, workspace_root};

fn taco_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap()
}

/// Runs `taco-sim`, asserting that it succeeds; its stdout.
fn taco_sim_ok(args: &[&str]) -> String {
    let o = taco_sim(args);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

fn server_bin() -> PathBuf {
    taco_e2e::server_bin(Path::new(env!("CARGO_BIN_EXE_taco-sim")))
}

fn model() -> PathBuf {
    workspace_root().join("models/full.json")
}

fn start() -> Server {
    Server::start(&server_bin(), &model(), &[])
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("taco-sim-cli-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn figure8() -> String {
    workspace_root()
        .join("sim/data/figure8.csv")
        .display()
        .to_string()
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A small search budget: keeps the round trip short on a loaded test machine.
const SMALL_BUDGET: [&str; 6] = [
    "--uniform-samples",
    "64",
    "--perturbations",
    "32",
    "--iterations",
    "1",
];

fn nominal_mean_error() -> f64 {
    let out = tmp("nominal.json");
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &figure8(),
        "--json",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    json(&out)["vehicles"][0]["mean_err_m"].as_f64().unwrap()
}

#[test]
fn fly_with_gains_from_the_server() {
    let server = start();
    let out = tmp("fly.json");
    let traj = figure8();
    let mut args = vec![
        "fly",
        "--trajectory",
        &traj,
        "--vehicles",
        "2",
        "--json",
        out.to_str().unwrap(),
    ];
    let url = server.url();
    args.extend(["--server", &url]);
    args.extend(SMALL_BUDGET);
    let o = taco_sim(&args);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("vehicle 1: 5.78 s, tracking error: mean"),
        "{stdout}"
    );
    assert!(stdout.contains("gain loop: requests 12"), "{stdout}");
    let v = json(&out);
    let nominal = nominal_mean_error();
    let vehicles = v["vehicles"].as_array().unwrap();
    assert_eq!(vehicles.len(), 2);
    for veh in vehicles {
        let st = &veh["loop_stats"];
        assert_eq!(st["requests"], 12, "{st}");
        // A loaded machine may miss a deadline now and then, not most of them.
        assert!(st["replies"].as_u64().unwrap() >= 10, "{st}");
        assert_eq!(veh["crashed"], false);
        let mean = veh["mean_err_m"].as_f64().unwrap();
        assert!(mean < nominal, "TACO {mean} m vs nominal {nominal} m");
    }
    let changes = v["gain_changes"].as_array().unwrap();
    assert!(changes.len() >= 20);
    assert!(changes.iter().all(|c| c["source"] == "tuned"));
}

#[test]
fn loadtest_and_latency_against_the_server() {
    let server = start();
    let url = server.url();
    let out = tmp("load.json");
    let mut args = vec![
        "loadtest",
        "--server",
        &url,
        "--vehicles",
        "20",
        "--duration-s",
        "2",
        "--json",
        out.to_str().unwrap(),
    ];
    let pid = server.pid().to_string();
    args.extend(["--server-pid", &pid]);
    args.extend(SMALL_BUDGET);
    let stdout = taco_sim_ok(&args);
    let v = json(&out);
    // 20 vehicles × 2 Hz × 2 s, each phase in [0, 0.5 s): exactly 4 requests per vehicle.
    assert_eq!(v["sent"], 80, "{stdout}");
    assert_eq!(v["ok"], 80, "{stdout}");
    assert_eq!(v["errors_by_code"], serde_json::json!({}), "{stdout}");
    assert_eq!(v["deadline_misses"], 0);
    assert!(v["latency_ms"]["p99"].as_f64().unwrap() < 500.0);
    assert!(v["server_cpu_s"].as_f64().unwrap() > 0.0);
    assert!(stdout.contains("latency (ok replies): p50"), "{stdout}");

    let out = tmp("latency.json");
    let mut args = vec![
        "latency",
        "--server",
        &url,
        "--requests",
        "20",
        "--warmup",
        "2",
        "--json",
        out.to_str().unwrap(),
    ];
    args.extend(SMALL_BUDGET);
    let o = taco_sim(&args);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}");
    assert!(stdout.contains("round trip: p50"), "{stdout}");
    let v = json(&out);
    assert_eq!(v["errors"], 0);
    assert_eq!(v["latency_ms"]["n"], 20);
}

/// `loadtest --streams`: one TuneStream per vehicle, 300 at once, every request answered on
/// its stream; and the pessimistic selection rule over the streams (the shipped ensemble).
#[test]
fn loadtest_over_tune_streams() {
    let server = Server::start(&server_bin(), &model(), &["--max-pending", "512"]);
    let url = server.url();
    let out = tmp("streams.json");
    let args = vec![
        "loadtest",
        "--server",
        &url,
        "--streams",
        "--vehicles",
        "300",
        "--duration-s",
        "2",
        "--deadline-ms",
        "5000",
        "--selection",
        "pessimistic",
        // A light search: the test is about the streams, not the engine's throughput.
        "--uniform-samples",
        "16",
        "--perturbations",
        "8",
        "--iterations",
        "1",
        "--json",
        out.to_str().unwrap(),
    ];
    let stdout = taco_sim_ok(&args);
    let v = json(&out);
    assert_eq!(v["streams"]["opened"], 300, "{stdout}");
    assert_eq!(v["streams"]["broken"], 0, "{stdout}");
    // Every tick that found its stream free sent a request, and each got its answer.
    let sent = v["sent"].as_u64().unwrap();
    let skipped = v["streams"]["skipped_ticks"].as_u64().unwrap();
    assert_eq!(sent + skipped, 1200, "{stdout}");
    assert_eq!(v["ok"], sent, "{stdout}");
    assert_eq!(v["errors_by_code"], serde_json::json!({}), "{stdout}");
    assert!(
        stdout.contains("TuneStreams: 300 of 300 opened"),
        "{stdout}"
    );
}

/// A server on a given port (the harness always picks a free one); killed on drop.
struct Restarted(Child);

impl Restarted {
    fn start(addr: &str) -> Self {
        let mut child = Command::new(server_bin())
            .arg("--model")
            .arg(model())
            .args(["--listen", addr])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let guard = Restarted(child);
        loop {
            match lines.next() {
                Some(Ok(l)) if l.starts_with("listening on ") => break,
                Some(Ok(_)) => continue,
                _ => panic!("restarted server exited before listening on {addr}"),
            }
        }
        // Keep draining stdout so the server never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        guard
    }
}

impl Drop for Restarted {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Chaos: the server is killed (SIGKILL) mid-flight and restarted on the same port; the
/// vehicles fly on in real time on their last good gains, then nominal, with every miss
/// counted, and take tuned gains again after the restart.
#[test]
fn server_killed_and_restarted_mid_flight() {
    let server = start();
    let addr = server.addr.to_string();
    let url = server.url();
    let out = tmp("chaos.json");
    let traj = figure8();
    let mut args = vec![
        "fly",
        "--trajectory",
        &traj,
        "--vehicles",
        "2",
        "--realtime",
        "--backoff-max-s",
        "0.5",
        "--json",
        out.to_str().unwrap(),
    ];
    args.extend(["--server", &url]);
    args.extend(SMALL_BUDGET);
    let t0 = Instant::now();
    let fly = Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let sleep_until = |s: f64| {
        if let Some(d) = Duration::from_secs_f64(s).checked_sub(t0.elapsed()) {
            std::thread::sleep(d);
        }
    };
    sleep_until(1.8);
    drop(server); // SIGKILL, then reaped
    sleep_until(3.3);
    let _restarted = Restarted::start(&addr);
    let o = fly.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(stderr.contains("falling back to nominal gains"), "{stderr}");
    let v = json(&out);
    for veh in v["vehicles"].as_array().unwrap() {
        let st = &veh["loop_stats"];
        assert_eq!(veh["crashed"], false, "{stdout}");
        assert!(
            veh["mean_err_m"].as_f64().unwrap() < 0.1,
            "tracking degraded: {stdout}"
        );
        let outage_misses = st["unreachable"].as_u64().unwrap() + st["late"].as_u64().unwrap();
        assert!(outage_misses >= 1, "{st}");
        assert!(st["fallbacks"].as_u64().unwrap() >= 1, "{st}");
        assert!(st["recoveries"].as_u64().unwrap() >= 1, "{st}");
        // Tuned before the kill (ticks at 0 … 1.5 s) and after the restart.
        assert!(st["replies"].as_u64().unwrap() >= 5, "{st}");
    }
}

/// Replicas: three servers on loopback, one killed (SIGKILL) mid-flight and restarted on its
/// port. Requests fail over to the others within the same deadline, so no vehicle misses more
/// than one replanning period or falls back to nominal; the restarted replica takes requests
/// again. The load test over the same replicas reports per-replica counts.
#[test]
fn replicas_fail_over_when_one_is_killed_and_restarted() {
    let mut servers: Vec<Option<Server>> = (0..3).map(|_| Some(start())).collect();
    let urls: Vec<String> = servers.iter().map(|s| s.as_ref().unwrap().url()).collect();
    let killed_addr = servers[1].as_ref().unwrap().addr.to_string();
    let out = tmp("replicas.json");
    let traj = figure8();
    let list = urls.join(",");
    let mut args = vec![
        "fly",
        "--trajectory",
        &traj,
        "--vehicles",
        "3",
        "--realtime",
        "--json",
        out.to_str().unwrap(),
        "--server",
        &list,
    ];
    args.extend(SMALL_BUDGET);
    let t0 = Instant::now();
    let fly = Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let sleep_until = |s: f64| {
        if let Some(d) = Duration::from_secs_f64(s).checked_sub(t0.elapsed()) {
            std::thread::sleep(d);
        }
    };
    sleep_until(1.8);
    servers[1] = None; // SIGKILL, then reaped
    sleep_until(3.0);
    let _restarted = Restarted::start(&killed_addr);
    let o = fly.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(!stderr.contains("falling back to nominal"), "{stderr}");
    let v = json(&out);
    for veh in v["vehicles"].as_array().unwrap() {
        let st = &veh["loop_stats"];
        assert_eq!(veh["crashed"], false, "{stdout}");
        assert_eq!(st["fallbacks"], 0, "{st}");
        let misses = st["late"].as_u64().unwrap()
            + st["unreachable"].as_u64().unwrap()
            + st["overloaded"].as_u64().unwrap()
            + st["rejected"].as_u64().unwrap();
        assert!(misses <= 1, "{st}\n{stdout}");
    }
    let replicas = v["replicas"].as_array().unwrap();
    assert_eq!(replicas.len(), 3, "{v}");
    let killed = &replicas[1];
    assert!(killed["went_down"].as_u64().unwrap() >= 1, "{killed}");
    assert!(killed["came_back"].as_u64().unwrap() >= 1, "{killed}");
    for r in replicas {
        assert!(r["answered"].as_u64().unwrap() > 0, "{r}");
    }
    assert!(stdout.contains("replica "), "{stdout}");

    // The load test over the three (the restarted one included): counts per replica.
    let out = tmp("replicas-load.json");
    let mut args = vec![
        "loadtest",
        "--server",
        &list,
        "--vehicles",
        "30",
        "--duration-s",
        "2",
        "--json",
        out.to_str().unwrap(),
    ];
    args.extend(SMALL_BUDGET);
    let stdout = taco_sim_ok(&args);
    let v = json(&out);
    assert_eq!(v["sent"], 120, "{stdout}");
    let per: Vec<u64> = v["replicas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["answered"].as_u64().unwrap())
        .collect();
    assert_eq!(per.len(), 3);
    assert_eq!(
        per.iter().sum::<u64>(),
        v["ok"].as_u64().unwrap(),
        "{stdout}"
    );
    assert!(per.iter().all(|n| *n >= 20), "{per:?}\n{stdout}");
    assert!(stdout.contains("replica http://"), "{stdout}");
}

/// A server with TLS and a bearer token: the clients reach it with --tls-ca and --token-file
/// (https:// URLs), and say precisely what is missing otherwise.
#[test]
fn clients_speak_tls_and_send_the_token() {
    let tls = workspace_root().join("server/taco-server/tests/fixtures/tls");
    let (cert, key, ca) = (
        tls.join("server.crt"),
        tls.join("server.key"),
        tls.join("ca.crt"),
    );
    let token = tmp("token");
    std::fs::write(&token, "s3cret-token\n").unwrap();
    let server = Server::start(
        &server_bin(),
        &model(),
        &[
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
            "--auth-token-file",
            token.to_str().unwrap(),
        ],
    );
    let https = format!("https://localhost:{}", server.addr.port());
    let (ca, token) = (ca.to_str().unwrap(), token.to_str().unwrap());
    let latency = |extra: &[&str]| {
        let mut a = vec!["latency", "--requests", "3", "--warmup", "0"];
        a.extend(SMALL_BUDGET);
        a.extend(extra);
        taco_sim(&a)
    };
    let o = latency(&["--server", &https, "--tls-ca", ca, "--token-file", token]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("0 errors"), "{stdout}");
    // The gain loop over TLS (ReplicaSet) too.
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &figure8(),
        "--server",
        &https,
        "--tls-ca",
        ca,
        "--token-file",
        token,
        "--uniform-samples",
        "64",
        "--perturbations",
        "32",
        "--iterations",
        "1",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}");
    assert!(stdout.contains("applied 12, misses 0"), "{stdout}");
    for (extra, want) in [
        (vec!["--server", &https, "--tls-ca", ca], "Unauthenticated"),
        (
            vec!["--server", &https],
            "needs the server's root certificate",
        ),
        (
            vec!["--server", "http://127.0.0.1:1", "--tls-ca", ca],
            "--tls-ca needs an https:// URL",
        ),
        (
            vec!["--server", &https, "--tls-ca", "/nonexistent.pem"],
            "reading /nonexistent.pem",
        ),
    ] {
        let o = latency(&extra);
        let out = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(!o.status.success(), "{extra:?}: {out}");
        assert!(out.contains(want), "{extra:?}: {out}");
    }
}
