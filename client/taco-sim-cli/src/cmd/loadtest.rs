//! `taco-sim loadtest` and `taco-sim latency`: the client's load and latency tests against a
//! running taco-server (the measuring itself is [`crate::loadtest`], the requests
//! [`crate::queries`]).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use taco_gain_loop::grpc::{GrpcTuner, check_target, normalize_url};

use super::{runtime, write_json};
use crate::args::{BudgetArgs, SecurityArgs};
use crate::loadtest::{LoadtestConfig, default_connections, latency, loadtest};
use crate::queries::QueryPool;

#[derive(clap::Args)]
pub struct LoadtestArgs {
    /// Gain server, e.g. http://127.0.0.1:50051 (loopback unless --allow-remote). Several
    /// replicas: comma-separated or the flag repeated (balanced, failed over, counted per
    /// replica).
    #[arg(long, value_delimiter = ',', required = true)]
    server: Vec<String>,
    #[arg(long, default_value_t = 100)]
    vehicles: usize,
    /// Requests per second and vehicle.
    #[arg(long, default_value_t = 2.0)]
    rate_hz: f64,
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// Per-request deadline (default: the replanning period, 1 / rate).
    #[arg(long)]
    deadline_ms: Option<f64>,
    /// HTTP/2 connections per replica, shared by the vehicles (default: one per 100 vehicles
    /// of the replica's share, ≤ 64).
    #[arg(long)]
    connections: Option<usize>,
    /// Seed of the phases and of the simulated flights the requests replay.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The server's pid, to report its CPU time (several: comma-separated, summed).
    #[arg(long, value_delimiter = ',')]
    server_pid: Vec<u32>,
    /// One TuneStream per vehicle instead of one OptimizeGains call per request (each vehicle
    /// sends its next request only once the previous one is answered; a tick that finds it
    /// still pending is counted as skipped).
    #[arg(long)]
    streams: bool,
    #[command(flatten)]
    budget: BudgetArgs,
    /// Write the numbers as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long)]
    allow_remote: bool,
    #[command(flatten)]
    security: SecurityArgs,
}

#[derive(clap::Args)]
pub struct LatencyArgs {
    #[arg(long)]
    server: String,
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    requests: u64,
    #[arg(long, default_value_t = 50)]
    warmup: u64,
    #[arg(long, default_value_t = 5000.0)]
    timeout_ms: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    budget: BudgetArgs,
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long)]
    allow_remote: bool,
    #[command(flatten)]
    security: SecurityArgs,
}

/// `loadtest`.
pub fn run(a: LoadtestArgs) -> Result<()> {
    let LoadtestArgs {
        server,
        vehicles,
        rate_hz,
        duration_s,
        deadline_ms,
        connections,
        seed,
        server_pid,
        streams,
        budget,
        json,
        allow_remote,
        security,
    } = a;
    for url in &server {
        check_target(url, allow_remote)?;
    }
    let cfg = LoadtestConfig {
        urls: server.iter().map(|u| normalize_url(u)).collect(),
        vehicles,
        rate_hz,
        duration_s,
        deadline: Duration::try_from_secs_f64(deadline_ms.map_or(1.0 / rate_hz, |ms| ms / 1e3))
            .context("--deadline-ms")?,
        connections: connections
            .unwrap_or_else(|| default_connections(vehicles.div_ceil(server.len().max(1)))),
        seed,
        server_pids: server_pid,
        streams,
        budget: budget.budget(),
        security: security.security()?,
    };
    cfg.validate().map_err(anyhow::Error::msg)?;
    let pool = Arc::new(
        QueryPool::build(seed, vehicles.min(256), 1.0 / rate_hz).map_err(anyhow::Error::msg)?,
    );
    let report = runtime()?
        .block_on(loadtest(&cfg, pool))
        .map_err(anyhow::Error::msg)?;
    println!("{report}");
    if let Some(p) = json {
        write_json(&p, &report)?;
    }
    Ok(())
}

/// `latency`.
pub fn run_latency(a: LatencyArgs) -> Result<()> {
    let LatencyArgs {
        server,
        requests,
        warmup,
        timeout_ms,
        seed,
        budget,
        json,
        allow_remote,
        security,
    } = a;
    check_target(&server, allow_remote)?;
    let security = security.security()?;
    let url = normalize_url(&server);
    let timeout = Duration::try_from_secs_f64(timeout_ms / 1e3).context("--timeout-ms")?;
    let pool = QueryPool::build(seed, 64, 0.5).map_err(anyhow::Error::msg)?;
    let rt = runtime()?;
    let report = rt.block_on(async {
        let ch = taco_gain_loop::grpc::secure_endpoint(&url, Duration::from_secs(5), &security)?
            .connect()
            .await
            .with_context(|| format!("connecting to {url}"))?;
        let tuner = GrpcTuner::from_channel(ch)
            .with_budget(budget.budget())
            .with_security(&security)?;
        anyhow::Ok(
            latency(
                &url,
                &tuner,
                &pool,
                requests as usize,
                warmup as usize,
                timeout,
            )
            .await,
        )
    })?;
    println!("{report}");
    if let Some(p) = json {
        write_json(&p, &report)?;
    }
    if report.errors > 0 {
        bail!("{} of {requests} requests failed", report.errors);
    }
    Ok(())
}
