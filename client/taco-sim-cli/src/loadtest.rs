//! `taco-sim loadtest` and `taco-sim latency`: many virtual vehicles against one server, and
//! sequential single-vehicle round trips.
//!
//! Load test: M virtual vehicles, each sending one OptimizeGains (one vehicle per request) at
//! `rate_hz` on a fixed schedule with a random phase (open loop: a slow reply delays only that
//! vehicle's next request, and the delay is reported as send lag), each request cancelled at its
//! deadline. The requests replay realistic flights ([`QueryPool`]). It stops by itself after
//! the duration plus at most one deadline.
//!
//! With `streams`, each vehicle opens one TuneStream for the whole test and sends its requests
//! through it; a stream carries one request at a time, so a tick whose previous request is
//! still unanswered is skipped (counted), and an answer later than the deadline is a miss. Each
//! message carries the deadline (`deadline_ms`), so the server sheds in band
//! (RESOURCE_EXHAUSTED) what it cannot answer in time instead of answering late.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use taco_core::BudgetRequest;
use tokio::time::Instant;

use crate::queries::QueryPool;
use taco_gain_loop::grpc::{ClientSecurity, GrpcTuner, first_choice_gains, query_to_pb};
use taco_gain_loop::replicas::{ReplicaOptions, ReplicaSet, ReplicaStats};
use taco_gain_loop::stats::{Summary, cpu_seconds};

/// Settings of a load test.
#[derive(Debug, Clone)]
pub struct LoadtestConfig {
    /// The server replicas (one or more), balanced and failed over by a [`ReplicaSet`].
    pub urls: Vec<String>,
    pub vehicles: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub deadline: Duration,
    /// HTTP/2 connections per replica, shared by the vehicles (round robin).
    pub connections: usize,
    pub seed: u64,
    /// The servers' pids, to report their CPU time (same machine only).
    pub server_pids: Vec<u32>,
    /// One TuneStream per vehicle (closed loop: the next request only after the answer).
    pub streams: bool,
    pub budget: Option<BudgetRequest>,
    /// TLS roots and token.
    pub security: ClientSecurity,
}

impl LoadtestConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.vehicles == 0 {
            return Err("--vehicles must be >= 1".into());
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err("--rate-hz must be > 0".into());
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 3600.0) {
            return Err("--duration-s must be in (0, 3600]".into());
        }
        if self.deadline.is_zero() {
            return Err("the deadline must be > 0".into());
        }
        if self.urls.is_empty() {
            return Err("--server: at least one endpoint is required".into());
        }
        if self.connections == 0 {
            return Err("--connections must be >= 1".into());
        }
        Ok(())
    }
}

/// Default connection count: one per 100 vehicles, 1 … 64.
pub fn default_connections(vehicles: usize) -> usize {
    vehicles.div_ceil(100).clamp(1, 64)
}

/// What a load test measured.
#[derive(Debug, Clone, Serialize)]
pub struct LoadtestReport {
    /// The replicas, comma-separated.
    pub target: String,
    pub vehicles: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub deadline_ms: f64,
    pub connections: usize,
    /// vehicles × rate.
    pub offered_rps: f64,
    pub sent: u64,
    pub ok: u64,
    /// Requests sent per second of the test window.
    pub sent_rps: f64,
    /// Successful replies per second of the test window.
    pub achieved_rps: f64,
    /// Requests without a reply before their deadline: client timeouts (counted as
    /// DeadlineExceeded), DEADLINE_EXCEEDED and CANCELLED (the server's grpc-timeout) answers.
    pub deadline_misses: u64,
    /// The deadline misses whose answer did arrive, after the deadline (TuneStream only: a
    /// unary call is cancelled at its deadline). The rest got no answer or DEADLINE_EXCEEDED.
    pub late_answers: u64,
    /// Failed requests by gRPC code name (deadline misses included as DeadlineExceeded).
    pub errors_by_code: BTreeMap<String, u64>,
    /// Round trip of the successful requests, ms.
    pub latency_ms: Option<Summary>,
    /// The server's compute time of the successful requests, ms.
    pub server_compute_ms: Option<Summary>,
    /// How late requests left compared with their schedule, ms (client saturation).
    pub send_lag_ms: Option<Summary>,
    /// Streams: how many were opened and accepted, ticks skipped because the previous request
    /// was still unanswered, and streams the server closed or broke before the end.
    pub streams: Option<StreamCounts>,
    pub wall_s: f64,
    pub client_cpu_s: Option<f64>,
    /// CPU time of the --server-pid processes together.
    pub server_cpu_s: Option<f64>,
    /// Per replica: calls answered and failed (a failed call moved on to the next replica).
    pub replicas: Vec<ReplicaStats>,
}

/// What the TuneStream mode counts besides the requests.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct StreamCounts {
    pub opened: u64,
    pub skipped_ticks: u64,
    pub broken: u64,
}

const CODES: usize = 17;

#[derive(Default)]
struct Record {
    sent: u64,
    ok: u64,
    timeouts: u64,
    late: u64,
    codes: [u64; CODES],
    latency_ms: Vec<f32>,
    compute_ms: Vec<f32>,
    lag_ms: Vec<f32>,
    streams: StreamCounts,
}

fn code_name(i: usize) -> String {
    format!("{:?}", tonic::Code::from_i32(i as i32))
}

/// CPU seconds of all `pids` together (`None` if one cannot be read).
fn servers_cpu_s(pids: &[u32]) -> Option<f64> {
    if pids.is_empty() {
        return None;
    }
    pids.iter().map(|p| cpu_seconds(Some(*p))).sum()
}

/// One vehicle's request schedule: ticks at `t0 + k · period` before `end`.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    t0: Instant,
    period: Duration,
    end: Instant,
    deadline: Duration,
}

/// One vehicle over one TuneStream (module docs).
async fn stream_vehicle(tuner: GrpcTuner, v: usize, pool: &QueryPool, s: Schedule) -> Record {
    let mut rec = Record::default();
    let fail = |rec: &mut Record, c: tonic::Code| rec.codes[(c as usize).min(CODES - 1)] += 1;
    let mut stream = match tuner.open_stream(Duration::from_secs(5)).await {
        Ok(st) => st,
        Err(e) => {
            rec.streams.broken += 1;
            fail(&mut rec, e.code());
            return rec;
        }
    };
    rec.streams.opened += 1;
    let id = format!("lt{v}");
    let mut current: Option<taco_core::Gains> = None;
    // The request in flight: (sequence, sent at).
    let mut pending: Option<(u64, Instant)> = None;
    let mut k = 0u64;
    loop {
        let at = s.t0 + s.period * u32::try_from(k).unwrap_or(u32::MAX);
        let ticking = at < s.end;
        if !ticking && pending.is_none() {
            break;
        }
        // After the last tick, wait for the pending answer until its deadline at most.
        let give_up = pending.map_or(s.end, |(_, sent)| sent + s.deadline);
        tokio::select! {
            () = tokio::time::sleep_until(at), if ticking => {
                k += 1;
                if pending.is_some() {
                    rec.streams.skipped_ticks += 1;
                    continue;
                }
                let sent = Instant::now();
                rec.lag_ms.push(((sent - at).as_secs_f64() * 1e3) as f32);
                let q = query_to_pb(&id, pool.get(v, k - 1), current, None);
                rec.sent += 1;
                if let Err(e) = stream.send(k - 1, q, Some(s.deadline)).await {
                    rec.streams.broken += 1;
                    fail(&mut rec, e.code());
                    break;
                }
                pending = Some((k - 1, sent));
            }
            () = tokio::time::sleep_until(give_up), if !ticking => {
                rec.timeouts += 1;
                fail(&mut rec, tonic::Code::DeadlineExceeded);
                break;
            }
            answer = stream.next() => match answer {
                Ok(Some(a)) => {
                    let Some((seq, sent)) = pending else { continue };
                    if a.sequence != seq {
                        continue;
                    }
                    pending = None;
                    let lat = sent.elapsed();
                    match a.result {
                        _ if lat > s.deadline => {
                            rec.timeouts += 1;
                            rec.late += 1;
                            fail(&mut rec, tonic::Code::DeadlineExceeded);
                        }
                        Ok((g, compute_ms)) => {
                            rec.ok += 1;
                            rec.latency_ms.push((lat.as_secs_f64() * 1e3) as f32);
                            rec.compute_ms.push(compute_ms as f32);
                            current = Some(g);
                        }
                        Err((code, _)) => {
                            // The server's in-band DEADLINE_EXCEEDED is a miss as in unary mode.
                            if code == tonic::Code::DeadlineExceeded {
                                rec.timeouts += 1;
                            }
                            fail(&mut rec, code);
                        }
                    }
                }
                Ok(None) => {
                    rec.streams.broken += 1;
                    break;
                }
                Err(e) => {
                    rec.streams.broken += 1;
                    fail(&mut rec, e.code());
                    break;
                }
            },
        }
    }
    rec
}

/// Runs the load test (inside a tokio runtime).
pub async fn loadtest(
    cfg: &LoadtestConfig,
    pool: Arc<QueryPool>,
) -> Result<LoadtestReport, String> {
    cfg.validate()?;
    let replicas = Arc::new(
        ReplicaSet::connect(
            &cfg.urls,
            cfg.budget,
            ReplicaOptions {
                connect_timeout: Duration::from_secs(5),
                connections: cfg.connections,
                security: cfg.security.clone(),
                ..Default::default()
            },
        )
        .await
        .map_err(|e| e.to_string())?,
    );
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let phases: Vec<Duration> = (0..cfg.vehicles)
        .map(|_| period.mul_f64(rng.random::<f64>()))
        .collect();
    let cpu0 = (cpu_seconds(None), servers_cpu_s(&cfg.server_pids));
    // Start once every task is spawned.
    let t0 = Instant::now() + Duration::from_millis(100);
    let end = t0 + Duration::from_secs_f64(cfg.duration_s);
    let mut tasks = Vec::with_capacity(cfg.vehicles);
    for (v, phase) in phases.into_iter().enumerate() {
        let replicas = replicas.clone();
        let pool = pool.clone();
        let deadline = cfg.deadline;
        if cfg.streams {
            let tuner = replicas.connection(v);
            let sched = Schedule {
                t0: t0 + phase,
                period,
                end,
                deadline,
            };
            tasks.push(tokio::spawn(async move {
                stream_vehicle(tuner, v, &pool, sched).await
            }));
            continue;
        }
        tasks.push(tokio::spawn(async move {
            let mut rec = Record::default();
            let id = format!("lt{v}");
            // The gains this vehicle flies: the last answer (sent with every request, as the
            // gain loop does).
            let mut current: Option<taco_core::Gains> = None;
            for k in 0u32.. {
                let at = t0 + phase + period * k;
                if at >= end {
                    break;
                }
                tokio::time::sleep_until(at).await;
                let sent = Instant::now();
                rec.lag_ms.push(((sent - at).as_secs_f64() * 1e3) as f32);
                let q = query_to_pb(&id, pool.get(v, u64::from(k)), current, None);
                rec.sent += 1;
                let r = replicas
                    .call(deadline, |_, t, left| {
                        let q = q.clone();
                        async move { t.optimize(vec![q], left).await }
                    })
                    .await;
                let lat = sent.elapsed();
                match r {
                    Ok((resp, _)) => {
                        rec.ok += 1;
                        rec.latency_ms.push((lat.as_secs_f64() * 1e3) as f32);
                        current = first_choice_gains(&resp).or(current);
                        if let Some(t) = resp.timing {
                            rec.compute_ms.push(t.compute_ms as f32);
                        }
                    }
                    Err(e) => {
                        let c = e.code();
                        // The server answers CANCELLED when the grpc-timeout (our deadline)
                        // expires first.
                        if matches!(c, tonic::Code::DeadlineExceeded | tonic::Code::Cancelled) {
                            rec.timeouts += 1;
                        }
                        rec.codes[(c as usize).min(CODES - 1)] += 1;
                    }
                }
            }
            rec
        }));
    }
    let mut all = Record::default();
    for t in tasks {
        let r = t.await.map_err(|e| format!("vehicle task failed: {e}"))?;
        all.sent += r.sent;
        all.ok += r.ok;
        all.timeouts += r.timeouts;
        all.late += r.late;
        for (a, b) in all.codes.iter_mut().zip(r.codes) {
            *a += b;
        }
        all.latency_ms.extend(r.latency_ms);
        all.compute_ms.extend(r.compute_ms);
        all.lag_ms.extend(r.lag_ms);
        all.streams.opened += r.streams.opened;
        all.streams.skipped_ticks += r.streams.skipped_ticks;
        all.streams.broken += r.streams.broken;
    }
    let wall = (Instant::now() - t0).as_secs_f64();
    let cpu1 = (cpu_seconds(None), servers_cpu_s(&cfg.server_pids));
    let f64s = |v: &[f32]| v.iter().map(|x| f64::from(*x)).collect::<Vec<_>>();
    Ok(LoadtestReport {
        target: cfg.urls.join(","),
        vehicles: cfg.vehicles,
        rate_hz: cfg.rate_hz,
        duration_s: cfg.duration_s,
        deadline_ms: cfg.deadline.as_secs_f64() * 1e3,
        connections: cfg.connections,
        offered_rps: cfg.vehicles as f64 * cfg.rate_hz,
        sent: all.sent,
        ok: all.ok,
        sent_rps: all.sent as f64 / cfg.duration_s,
        achieved_rps: all.ok as f64 / cfg.duration_s,
        deadline_misses: all.timeouts,
        late_answers: all.late,
        errors_by_code: all
            .codes
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(i, n)| (code_name(i), *n))
            .collect(),
        latency_ms: Summary::of(&f64s(&all.latency_ms)),
        server_compute_ms: Summary::of(&f64s(&all.compute_ms)),
        send_lag_ms: Summary::of(&f64s(&all.lag_ms)),
        streams: cfg.streams.then_some(all.streams),
        wall_s: wall,
        client_cpu_s: cpu0.0.zip(cpu1.0).map(|(a, b)| b - a),
        server_cpu_s: cpu0.1.zip(cpu1.1).map(|(a, b)| b - a),
        replicas: replicas.stats(),
    })
}

impl std::fmt::Display for LoadtestReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "loadtest {}: {} vehicles × {} Hz for {} s (offered {:.0} req/s), deadline {:.0} ms, {} connections per replica",
            self.target,
            self.vehicles,
            self.rate_hz,
            self.duration_s,
            self.offered_rps,
            self.deadline_ms,
            self.connections
        )?;
        writeln!(
            f,
            "sent {} ({:.1} req/s), ok {} ({:.1} req/s achieved), deadline misses {} ({:.2}%; {} \
             answered late)",
            self.sent,
            self.sent_rps,
            self.ok,
            self.achieved_rps,
            self.deadline_misses,
            100.0 * self.deadline_misses as f64 / self.sent.max(1) as f64,
            self.late_answers
        )?;
        if self.errors_by_code.is_empty() {
            writeln!(f, "errors: none")?;
        } else {
            let e: Vec<String> = self
                .errors_by_code
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            writeln!(f, "errors: {}", e.join(", "))?;
        }
        if let Some(l) = self.latency_ms {
            writeln!(
                f,
                "latency (ok replies): p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms, mean {:.2} ms",
                l.p50, l.p90, l.p99, l.max, l.mean
            )?;
        }
        if let Some(c) = self.server_compute_ms {
            writeln!(
                f,
                "server compute: p50 {:.2} ms, p99 {:.2} ms",
                c.p50, c.p99
            )?;
        }
        if let Some(l) = self.send_lag_ms {
            writeln!(
                f,
                "send lag behind schedule: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
                l.p50, l.p99, l.max
            )?;
        }
        if let Some(st) = self.streams {
            writeln!(
                f,
                "TuneStreams: {} of {} opened, {} ticks skipped (previous request unanswered), {} closed or broken early",
                st.opened, self.vehicles, st.skipped_ticks, st.broken
            )?;
        }
        if self.replicas.len() > 1 {
            for r in &self.replicas {
                writeln!(
                    f,
                    "replica {}: answered {}, failed {}, went down {}×, came back {}×",
                    r.url, r.answered, r.failed, r.went_down, r.came_back
                )?;
            }
        }
        let cpu = |s: Option<f64>| {
            s.map_or("n/a".to_string(), |s| {
                format!("{s:.2} s ({:.2} cores)", s / self.wall_s)
            })
        };
        write!(
            f,
            "cpu over {:.2} s: client {}, server {}",
            self.wall_s,
            cpu(self.client_cpu_s),
            cpu(self.server_cpu_s)
        )
    }
}

/// What `taco-sim latency` measured.
#[derive(Debug, Clone, Serialize)]
pub struct LatencyReport {
    pub target: String,
    pub requests: usize,
    pub warmup: usize,
    pub errors: u64,
    pub latency_ms: Option<Summary>,
    pub server_compute_ms: Option<Summary>,
}

/// `requests` sequential single-vehicle OptimizeGains (after `warmup` unrecorded ones), at the
/// server's default budget unless the tuner carries one.
pub async fn latency(
    url: &str,
    tuner: &GrpcTuner,
    pool: &QueryPool,
    requests: usize,
    warmup: usize,
    timeout: Duration,
) -> LatencyReport {
    let (mut lat, mut comp, mut errors) = (Vec::new(), Vec::new(), 0);
    for k in 0..warmup + requests {
        let q = query_to_pb("latency", pool.get(k, k as u64), None, None);
        let t = Instant::now();
        let r = tuner.optimize(vec![q], timeout).await;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if k < warmup {
            continue;
        }
        match r {
            Ok(resp) => {
                lat.push(ms);
                if let Some(t) = resp.timing {
                    comp.push(t.compute_ms);
                }
            }
            Err(e) => {
                errors += 1;
                tracing::warn!(error = %e, "request failed");
            }
        }
    }
    LatencyReport {
        target: url.to_string(),
        requests,
        warmup,
        errors,
        latency_ms: Summary::of(&lat),
        server_compute_ms: Summary::of(&comp),
    }
}

impl std::fmt::Display for LatencyReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "latency {}: {} sequential OptimizeGains (1 vehicle, {} warm-up), {} errors",
            self.target, self.requests, self.warmup, self.errors
        )?;
        if let Some(l) = self.latency_ms {
            write!(
                f,
                "\nround trip: p50 {:.3} ms, p90 {:.3} ms, p99 {:.3} ms, mean {:.3} ms, max {:.3} ms",
                l.p50, l.p90, l.p99, l.mean, l.max
            )?;
        }
        if let Some(c) = self.server_compute_ms {
            write!(
                f,
                "\nserver compute: p50 {:.3} ms, p99 {:.3} ms, mean {:.3} ms",
                c.p50, c.p99, c.mean
            )?;
        }
        Ok(())
    }
}
