//! Several stateless `taco-server` replicas behind one [`Tuner`]: client-side balancing with
//! health checks and failover, what gRPC's `round_robin` policy with `healthCheckConfig` does
//! in the C-core clients (tonic's own balancer has neither health checks nor failover).
//!
//! - Requests go round robin over the replicas that are up; each replica may hold several
//!   HTTP/2 connections (the load test's), also taken round robin.
//! - A call that fails because of the replica (connection refused or lost: UNAVAILABLE; no reply
//!   in its share of the deadline) marks it down and moves on to the next replica within the
//!   same deadline, so one dead replica costs no vehicle its replanning period. A shed request
//!   (RESOURCE_EXHAUSTED) is tried on one more replica. Any other status (the request itself is
//!   wrong) is answered at once.
//! - With more than one replica, a watch task per replica asks grpc.health.v1 `Check` for the
//!   tuner service every `health_period` and marks it up or down (a draining server says
//!   NOT_SERVING before it stops), so a restarted replica takes requests again.
//! - When every replica is down the calls still try them all (the health view may be stale).

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use serde::Serialize;
use taco_core::BudgetRequest;

use crate::error::GainLoopError;
use crate::grpc::{
    CallError, ClientSecurity, GrpcTuner, classify, query_to_pb, reply_from_pb, secure_endpoint,
    tune_error,
};
use crate::scheduler::Failure;
use crate::tuner::{TuneError, TuneReply, TuneRequest, Tuner};

/// How a [`ReplicaSet`] connects and watches.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplicaOptions {
    pub connect_timeout: Duration,
    /// Period of the health checks (only with more than one replica).
    pub health_period: Duration,
    /// HTTP/2 connections per replica.
    pub connections: usize,
    /// Share of the time left that an attempt gets while other replicas remain to be tried
    /// (the last attempt gets all of it).
    pub attempt_share: f64,
    /// TLS roots and token, the same for every replica.
    pub security: ClientSecurity,
}

impl Default for ReplicaOptions {
    fn default() -> Self {
        Self {
            connect_timeout: Duration::from_secs(1),
            health_period: Duration::from_millis(250),
            connections: 1,
            attempt_share: 0.6,
            security: ClientSecurity::default(),
        }
    }
}

/// One replica's counters, for the reports.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ReplicaStats {
    pub url: String,
    /// Up at the time of the report.
    pub up: bool,
    /// Calls it answered.
    pub answered: u64,
    /// Calls that failed on it (each moved on to another replica where one was left).
    pub failed: u64,
    /// Times it was marked down (by a failed call or a health check).
    pub went_down: u64,
    /// Times a health check or an answer brought it back up.
    pub came_back: u64,
}

struct Replica {
    url: String,
    /// Up/down is tracked only where there is another replica to fail over to (a lone
    /// replica under load would flap between the two on every timeout).
    tracked: bool,
    connections: Vec<GrpcTuner>,
    next_connection: AtomicUsize,
    up: AtomicBool,
    answered: AtomicU64,
    failed: AtomicU64,
    went_down: AtomicU64,
    came_back: AtomicU64,
}

impl Replica {
    fn new(url: String, connections: Vec<GrpcTuner>, tracked: bool) -> Self {
        Self {
            url,
            tracked,
            connections,
            next_connection: AtomicUsize::new(0),
            up: AtomicBool::new(true),
            answered: AtomicU64::new(0),
            failed: AtomicU64::new(0),
            went_down: AtomicU64::new(0),
            came_back: AtomicU64::new(0),
        }
    }

    fn connection(&self) -> &GrpcTuner {
        let k = self.next_connection.fetch_add(1, Ordering::Relaxed);
        &self.connections[k % self.connections.len()]
    }

    fn set_up(&self, up: bool) {
        if !self.tracked {
            return;
        }
        if self.up.swap(up, Ordering::Relaxed) != up {
            let c = if up { &self.came_back } else { &self.went_down };
            c.fetch_add(1, Ordering::Relaxed);
            if up {
                tracing::info!(replica = %self.url, "replica up");
            } else {
                tracing::warn!(replica = %self.url, "replica down");
            }
        }
    }

    fn stats(&self) -> ReplicaStats {
        ReplicaStats {
            url: self.url.clone(),
            up: self.up.load(Ordering::Relaxed),
            answered: self.answered.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
            went_down: self.went_down.load(Ordering::Relaxed),
            came_back: self.came_back.load(Ordering::Relaxed),
        }
    }
}

/// Replicas of one service, balanced and failed over per call (see the module docs). Dropping
/// it stops the health watch.
pub struct ReplicaSet {
    replicas: Arc<[Replica]>,
    next: AtomicUsize,
    options: ReplicaOptions,
    watch: Vec<tokio::task::AbortHandle>,
}

impl std::fmt::Debug for ReplicaSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplicaSet")
            .field("urls", &self.urls())
            .finish_non_exhaustive()
    }
}

impl Drop for ReplicaSet {
    fn drop(&mut self) {
        for w in &self.watch {
            w.abort();
        }
    }
}

fn check_options(urls: &[String], o: &ReplicaOptions) -> Result<(), GainLoopError> {
    use taco_core::FieldError;
    if urls.is_empty() {
        return Err(FieldError::new("server", "at least one endpoint is required").into());
    }
    if o.connections == 0 {
        return Err(FieldError::new("connections", "must be >= 1").into());
    }
    if o.health_period.is_zero() {
        return Err(FieldError::new("health_period", "must be > 0").into());
    }
    if !(o.attempt_share > 0.0 && o.attempt_share <= 1.0) {
        return Err(FieldError::new("attempt_share", "must be in (0, 1]").into());
    }
    Ok(())
}

impl ReplicaSet {
    /// Replicas at `urls` that connect on first use (an unreachable replica is a failed call,
    /// not an error here). Must be called inside a tokio runtime (the health watch runs on it).
    pub fn connect_lazy(
        urls: &[String],
        budget: Option<BudgetRequest>,
        options: ReplicaOptions,
    ) -> Result<Self, GainLoopError> {
        check_options(urls, &options)?;
        let mut replicas = Vec::with_capacity(urls.len());
        for url in urls {
            let conns = (0..options.connections)
                .map(|_| {
                    GrpcTuner::connect_lazy_with(url, options.connect_timeout, &options.security)
                        .map(|t| t.with_budget(budget))
                })
                .collect::<Result<Vec<_>, _>>()?;
            replicas.push(Replica::new(
                crate::grpc::normalize_url(url),
                conns,
                urls.len() > 1,
            ));
        }
        Ok(Self::start(replicas, options))
    }

    /// Replicas at `urls`, every connection established now: fails naming the first replica
    /// that cannot be reached within the connect timeout.
    pub async fn connect(
        urls: &[String],
        budget: Option<BudgetRequest>,
        options: ReplicaOptions,
    ) -> Result<Self, GainLoopError> {
        check_options(urls, &options)?;
        let mut replicas = Vec::with_capacity(urls.len());
        for url in urls {
            let mut conns = Vec::with_capacity(options.connections);
            for _ in 0..options.connections {
                let ch = secure_endpoint(url, options.connect_timeout, &options.security)?
                    .connect()
                    .await
                    .map_err(|e| GainLoopError::Unreachable {
                        url: url.clone(),
                        reason: match std::error::Error::source(&e) {
                            Some(s) => format!("{e}: {s}"),
                            None => e.to_string(),
                        },
                    })?;
                conns.push(
                    GrpcTuner::from_channel(ch)
                        .with_budget(budget)
                        .with_security(&options.security)?,
                );
            }
            replicas.push(Replica::new(
                crate::grpc::normalize_url(url),
                conns,
                urls.len() > 1,
            ));
        }
        Ok(Self::start(replicas, options))
    }

    fn start(replicas: Vec<Replica>, options: ReplicaOptions) -> Self {
        let replicas: Arc<[Replica]> = replicas.into();
        let mut watch = Vec::new();
        if replicas.len() > 1 {
            for i in 0..replicas.len() {
                let rs = replicas.clone();
                let period = options.health_period;
                let task = tokio::spawn(async move {
                    let r = &rs[i];
                    let mut tick = tokio::time::interval(period);
                    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                    loop {
                        tick.tick().await;
                        let up = r.connections[0]
                            .is_serving(period.max(Duration::from_millis(100)))
                            .await;
                        r.set_up(up);
                    }
                });
                watch.push(task.abort_handle());
            }
        }
        Self {
            replicas,
            next: AtomicUsize::new(0),
            options,
            watch,
        }
    }

    /// The replicas' URLs, in the order given.
    /// A connection of replica `k % replicas` (round robin over its connections), for calls
    /// that stay on one replica (TuneStream).
    pub fn connection(&self, k: usize) -> GrpcTuner {
        self.replicas[k % self.replicas.len()].connection().clone()
    }

    pub fn urls(&self) -> Vec<String> {
        self.replicas.iter().map(|r| r.url.clone()).collect()
    }

    /// Every replica's counters, in the order given.
    pub fn stats(&self) -> Vec<ReplicaStats> {
        self.replicas.iter().map(Replica::stats).collect()
    }

    /// The order in which a call tries the replicas: those up first, from the round-robin
    /// cursor on, then the others.
    fn order(&self) -> Vec<usize> {
        let n = self.replicas.len();
        let start = self.next.fetch_add(1, Ordering::Relaxed) % n;
        let ring = (0..n).map(|k| (start + k) % n);
        let up = |i: &usize| self.replicas[*i].up.load(Ordering::Relaxed);
        ring.clone()
            .filter(up)
            .chain(ring.filter(|i| !up(i)))
            .collect()
    }

    /// Runs `call(replica index, connection, time)` on one replica after another (see the module docs) until one
    /// answers, the request is refused for its own sake, or `timeout` has passed. Returns the
    /// answer and the index of the replica that gave it.
    pub async fn call<T, F, Fut>(&self, timeout: Duration, call: F) -> Result<(T, usize), CallError>
    where
        F: Fn(usize, GrpcTuner, Duration) -> Fut,
        Fut: Future<Output = Result<T, CallError>>,
    {
        let deadline = Instant::now() + timeout;
        let order = self.order();
        let mut overload_retries = 0;
        let mut last = CallError::Timeout;
        for (k, &i) in order.iter().enumerate() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let is_last = k + 1 == order.len();
            let share = if is_last {
                left
            } else {
                left.mul_f64(self.options.attempt_share)
            };
            let r = &self.replicas[i];
            match call(i, r.connection().clone(), share).await {
                Ok(v) => {
                    r.answered.fetch_add(1, Ordering::Relaxed);
                    r.set_up(true);
                    return Ok((v, i));
                }
                Err(e) => {
                    r.failed.fetch_add(1, Ordering::Relaxed);
                    let again = match classify(e.code()) {
                        Failure::Unreachable | Failure::Timeout => {
                            r.set_up(false);
                            true
                        }
                        Failure::Overloaded => {
                            overload_retries += 1;
                            overload_retries <= 1
                        }
                        Failure::Rejected => false,
                    };
                    last = e;
                    if !again {
                        break;
                    }
                }
            }
        }
        Err(last)
    }
}

impl Tuner for ReplicaSet {
    async fn tune(&self, request: TuneRequest) -> Result<TuneReply, TuneError> {
        let t0 = Instant::now();
        let q = query_to_pb(
            &request.vehicle_id,
            &request.snapshot,
            request.current_gains,
            request.airframe,
        );
        let (r, _) = self
            .call(request.timeout, |_, t, left| {
                let q = q.clone();
                async move { t.optimize(vec![q], left).await }
            })
            .await
            .map_err(|e| {
                let mut err = tune_error(&e, t0.elapsed());
                if self.replicas.len() > 1 {
                    err.message += &format!(" (from {} replicas)", self.replicas.len());
                }
                err
            })?;
        reply_from_pb(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    #[test]
    fn bad_settings_name_their_field() {
        let rt = rt();
        let _g = rt.enter();
        let e = ReplicaSet::connect_lazy(&[], None, ReplicaOptions::default()).unwrap_err();
        assert!(e.to_string().starts_with("server: "), "{e}");
        let urls = vec!["127.0.0.1:1".to_string()];
        for (o, field) in [
            (
                ReplicaOptions {
                    connections: 0,
                    ..Default::default()
                },
                "connections",
            ),
            (
                ReplicaOptions {
                    attempt_share: 0.0,
                    ..Default::default()
                },
                "attempt_share",
            ),
            (
                ReplicaOptions {
                    health_period: Duration::ZERO,
                    ..Default::default()
                },
                "health_period",
            ),
        ] {
            let e = ReplicaSet::connect_lazy(&urls, None, o).unwrap_err();
            assert!(e.to_string().starts_with(field), "{e}");
        }
        let e = ReplicaSet::connect_lazy(&["http://a b:1".to_string()], None, Default::default())
            .unwrap_err();
        assert!(matches!(e, GainLoopError::BadUrl { .. }), "{e:?}");
    }

    fn set(n: usize) -> (tokio::runtime::Runtime, ReplicaSet) {
        let rt = rt();
        let urls: Vec<String> = (0..n).map(|i| format!("127.0.0.1:{}", i + 1)).collect();
        let s = {
            let _g = rt.enter();
            ReplicaSet::connect_lazy(&urls, None, ReplicaOptions::default()).unwrap()
        };
        (rt, s)
    }

    /// Which replica each attempt went to, and what it answered.
    fn run(
        rt: &tokio::runtime::Runtime,
        s: &ReplicaSet,
        answer: impl Fn(usize) -> Result<u8, CallError>,
    ) -> (Result<(u8, usize), CallError>, Vec<usize>) {
        let tried = std::sync::Mutex::new(Vec::new());
        let r = rt.block_on(s.call(Duration::from_secs(1), |i, _t, _left| {
            tried.lock().unwrap().push(i);
            let a = answer(i);
            async move { a }
        }));
        (r, tried.into_inner().unwrap())
    }

    #[test]
    fn round_robin_over_replicas_that_are_up() {
        let (rt, s) = set(3);
        let mut firsts = Vec::new();
        for _ in 0..6 {
            let (r, tried) = run(&rt, &s, |i| Ok(i as u8));
            let (v, i) = r.unwrap();
            assert_eq!(usize::from(v), i);
            assert_eq!(tried, vec![i]);
            firsts.push(i);
        }
        assert_eq!(firsts, vec![0, 1, 2, 0, 1, 2]);
        assert!(s.stats().iter().all(|r| r.answered == 2 && r.failed == 0));
    }

    #[test]
    fn an_unreachable_replica_fails_over_and_is_skipped_until_it_is_back() {
        let (rt, s) = set(3);
        let down = |i: usize| {
            if i == 1 {
                Err(CallError::Status(tonic::Status::unavailable("refused")))
            } else {
                Ok(i as u8)
            }
        };
        // Cursor 0 → replica 0 answers; cursor 1 → replica 1 fails, replica 2 answers.
        assert_eq!(run(&rt, &s, down).1, vec![0]);
        let (r, tried) = run(&rt, &s, down);
        assert_eq!(tried, vec![1, 2]);
        assert_eq!(r.unwrap().1, 2);
        let st = &s.stats()[1];
        assert!(!st.up && st.failed == 1 && st.went_down == 1, "{st:?}");
        // While it is down nothing is sent to it first.
        for _ in 0..6 {
            let (_, tried) = run(&rt, &s, down);
            assert_ne!(tried[0], 1, "{tried:?}");
        }
        // An answer brings it back.
        s.replicas[1].set_up(true);
        let st = &s.stats()[1];
        assert!(st.up && st.came_back == 1, "{st:?}");
    }

    #[test]
    fn refusals_are_not_retried_and_sheds_only_once() {
        let (rt, s) = set(3);
        let (r, tried) = run(&rt, &s, |_| {
            Err(CallError::Status(tonic::Status::invalid_argument(
                "vehicles[0]: bad",
            )))
        });
        assert_eq!(tried.len(), 1);
        assert_eq!(r.unwrap_err().code(), tonic::Code::InvalidArgument);
        let (r, tried) = run(&rt, &s, |_| {
            Err(CallError::Status(tonic::Status::resource_exhausted("shed")))
        });
        assert_eq!(tried.len(), 2, "{tried:?}");
        assert_eq!(r.unwrap_err().code(), tonic::Code::ResourceExhausted);
        // Shedding does not mark a replica down.
        assert!(s.stats().iter().all(|r| r.up));
        // All down: every replica is still tried, the last error returned.
        let (r, tried) = run(&rt, &s, |_| {
            Err(CallError::Status(tonic::Status::unavailable("refused")))
        });
        assert_eq!(tried.len(), 3);
        assert_eq!(r.unwrap_err().code(), tonic::Code::Unavailable);
        assert!(s.stats().iter().all(|r| !r.up));
        let (_, tried) = run(&rt, &s, |i| Ok(i as u8));
        assert_eq!(tried.len(), 1);
    }

    #[test]
    fn a_lone_replica_gets_the_whole_deadline_and_no_up_down_state() {
        let (rt, s) = set(1);
        let shares = std::sync::Mutex::new(Vec::new());
        let r = rt.block_on(s.call(Duration::from_millis(100), |_, _t, left| {
            shares.lock().unwrap().push(left);
            async move { Err::<u8, _>(CallError::Status(tonic::Status::unavailable("down"))) }
        }));
        assert_eq!(r.unwrap_err().code(), tonic::Code::Unavailable);
        let shares = shares.into_inner().unwrap();
        assert_eq!(shares.len(), 1);
        assert!(shares[0] > Duration::from_millis(90), "{shares:?}");
        let st = &s.stats()[0];
        assert!(st.up && st.went_down == 0 && st.failed == 1, "{st:?}");
        assert!(s.watch.is_empty());
    }

    #[test]
    fn attempts_share_the_deadline() {
        let (rt, s) = set(2);
        let shares = std::sync::Mutex::new(Vec::new());
        let r = rt.block_on(s.call(Duration::from_millis(100), |_, _t, left| {
            shares.lock().unwrap().push(left);
            async move { Err::<u8, _>(CallError::Timeout) }
        }));
        assert!(matches!(r, Err(CallError::Timeout)));
        let shares = shares.into_inner().unwrap();
        assert_eq!(shares.len(), 2);
        assert!(shares[0] <= Duration::from_millis(60), "{shares:?}");
        assert!(shares[1] > Duration::from_millis(90), "{shares:?}");
    }
}
