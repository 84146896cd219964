//! Dynamic batching: one engine thread owns the predictor; requests queue in front of it and
//! every OptimizeGains request waiting when the engine becomes free is coalesced into shared
//! forward passes ([`Engine::optimize_batch`]). Under load a batch grows by itself (requests
//! arrive while the previous batch runs), so no coalescing window adds latency when idle.
//!
//! The queue is bounded by the service's permits (every job holds one), so memory stays
//! bounded. Jobs whose caller went away (deadline passed, client cancelled) are dropped
//! before they reach the predictor. Batches are deadline-aware: jobs are taken newest
//! first, and a job joins a batch only while the batch is predicted (from the measured
//! time per predictor row) to finish before every member's deadline (`grpc-timeout`, or a
//! TuneStream message's `deadline_ms`). A job that cannot make its deadline, alone now or after
//! the batch being started, is refused at once instead of holding the engine: shed with
//! RESOURCE_EXHAUSTED when the queue made it late, DEADLINE_EXCEEDED when its deadline is
//! shorter than its own work or passed in the queue — so under overload the engine spends its
//! time on answers that arrive in time, and a refused caller learns before its deadline.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, oneshot};

use crate::engine::{
    AdaptOutcome, AdaptRequest, Engine, OptimizeOutcome, OptimizeRequest, PredictOutcome,
    PredictionRow, PreparedOptimize,
};
use crate::error::ServerError;
use crate::metrics;

/// Result of a job plus the time it waited in the queue.
pub type Reply<T> = oneshot::Sender<Result<(T, Duration), ServerError>>;

/// The work of one request.
#[derive(Debug)]
pub enum Job {
    Optimize(OptimizeRequest, Reply<OptimizeOutcome>),
    Predict(Vec<PredictionRow>, Reply<PredictOutcome>),
    Adapt(Box<AdaptRequest>, Reply<AdaptOutcome>),
}

impl Job {
    fn is_cancelled(&self) -> bool {
        match self {
            Self::Optimize(_, r) => r.is_closed(),
            Self::Predict(_, r) => r.is_closed(),
            Self::Adapt(_, r) => r.is_closed(),
        }
    }

    fn fail(self, e: ServerError) {
        match self {
            Self::Optimize(_, r) => drop(r.send(Err(e))),
            Self::Predict(_, r) => drop(r.send(Err(e))),
            Self::Adapt(_, r) => drop(r.send(Err(e))),
        }
    }
}

/// A queued job.
#[derive(Debug)]
pub struct Envelope {
    pub job: Job,
    pub arrived: Instant,
    /// When the engine must have finished: the client's deadline less the answer margin the
    /// service keeps for the way back (`ServeConfig::deadline_margin`); `None`: no deadline.
    pub deadline: Option<Instant>,
    /// Released when the job is answered.
    pub permit: OwnedSemaphorePermit,
}

/// Handle to the engine thread. Dropping every handle stops the thread after the queue drains.
#[derive(Debug, Clone)]
pub struct Batcher {
    tx: mpsc::Sender<Envelope>,
    depth: Arc<AtomicUsize>,
}

/// Most OptimizeGains requests coalesced into one batch.
pub const MAX_COALESCED_REQUESTS: usize = 1024;

impl Batcher {
    /// Starts the engine thread; a coalesced batch is kept below `max_batch_time` of predicted
    /// work (a single job may take longer).
    pub fn spawn(engine: Engine, max_batch_time: Duration) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel::<Envelope>();
        let depth = Arc::new(AtomicUsize::new(0));
        let d = depth.clone();
        std::thread::Builder::new()
            .name("taco-engine".into())
            .spawn(move || run(engine, rx, d, max_batch_time))?;
        Ok(Self { tx, depth })
    }

    /// Queues a job; fails only if the engine thread is gone.
    pub fn submit(&self, env: Envelope) -> Result<(), ServerError> {
        let depth = self.depth.fetch_add(1, Ordering::SeqCst) + 1;
        metrics::queue_depth(depth);
        self.tx.send(env).map_err(|e| {
            self.depth.fetch_sub(1, Ordering::SeqCst);
            e.0.job
                .fail(ServerError::Internal("the engine thread stopped".into()));
            ServerError::Internal("the engine thread stopped".into())
        })
    }

    /// Jobs queued and not yet picked up by the engine.
    pub fn depth(&self) -> usize {
        self.depth.load(Ordering::SeqCst)
    }
}

/// A validated OptimizeGains job waiting for a batch.
struct Waiting {
    prepared: PreparedOptimize,
    reply: Reply<OptimizeOutcome>,
    arrived: Instant,
    deadline: Option<Instant>,
    _permit: OwnedSemaphorePermit,
    rows: usize,
}

impl Waiting {
    /// Refuses a job that cannot finish before its deadline `d` when its work would end
    /// `work_until` from now (`cost` estimates its own work). If the deadline would have held
    /// had the job started the moment it arrived, the queue made it late: the server sheds it
    /// (RESOURCE_EXHAUSTED, "retry later", the overload answer). Otherwise its deadline is
    /// shorter than its own work and it fails with DEADLINE_EXCEEDED.
    fn refuse(self, cost: &RowCost, work_until: Duration, d: Instant) {
        let e = refusal(
            self.arrived,
            cost.time(self.rows),
            work_until,
            d,
            Instant::now(),
        );
        metrics::dropped(match e {
            ServerError::Overloaded(_) => "shed",
            _ => "deadline",
        });
        drop(self.reply.send(Err(e)));
    }
}

/// [`Waiting::refuse`]'s verdict at `now` on a job that arrived at `arrived`, needs `own_work`
/// alone and would end `work_until` from now, past its deadline `d` (pure, for the tests).
fn refusal(
    arrived: Instant,
    own_work: Duration,
    work_until: Duration,
    d: Instant,
    now: Instant,
) -> ServerError {
    let queued_ms = now.saturating_duration_since(arrived).as_secs_f64() * 1e3;
    let left_ms = d.saturating_duration_since(now).as_secs_f64() * 1e3;
    if arrived + own_work <= d {
        ServerError::Overloaded(format!(
            "shed: after {queued_ms:.1} ms in the queue, about {:.1} ms of work would end past \
             its deadline ({left_ms:.1} ms left)",
            work_until.as_secs_f64() * 1e3
        ))
    } else {
        ServerError::DeadlineExceeded(format!(
            "its deadline ({left_ms:.1} ms left after {queued_ms:.1} ms queued) is shorter than \
             its own work (about {:.1} ms)",
            own_work.as_secs_f64() * 1e3
        ))
    }
}

/// Running estimate of the engine's seconds per predictor row (exponential average over
/// batches), used to keep a batch within the deadlines of its members.
#[derive(Debug, Default, Clone, Copy)]
struct RowCost {
    s_per_row: Option<f64>,
}

impl RowCost {
    fn time(&self, rows: usize) -> Duration {
        Duration::from_secs_f64(self.s_per_row.unwrap_or(0.0) * rows as f64)
    }

    fn update(&mut self, rows: usize, took: Duration) {
        if rows == 0 {
            return;
        }
        let x = took.as_secs_f64() / rows as f64;
        self.s_per_row = Some(self.s_per_row.map_or(x, |e| 0.7 * e + 0.3 * x));
    }
}

/// Largest batch, in predictor rows, when no member has a deadline (bounds how long a batch
/// holds the engine).
pub const MAX_BATCH_ROWS: usize = 1 << 17;

fn run(
    mut engine: Engine,
    rx: mpsc::Receiver<Envelope>,
    depth: Arc<AtomicUsize>,
    max_batch_time: Duration,
) {
    let mut waiting: Vec<Waiting> = Vec::new();
    let mut cost = RowCost::default();
    loop {
        let mut batch = Vec::new();
        if waiting.is_empty() {
            match rx.recv() {
                Ok(e) => batch.push(e),
                Err(_) => break,
            }
        }
        while batch.len() < MAX_COALESCED_REQUESTS {
            match rx.try_recv() {
                Ok(e) => batch.push(e),
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) if waiting.is_empty() && batch.is_empty() => {
                    tracing::debug!("engine thread stopped");
                    return;
                }
                Err(mpsc::TryRecvError::Disconnected) => break,
            }
        }
        let left = depth.fetch_sub(batch.len(), Ordering::SeqCst) - batch.len();
        metrics::queue_depth(left + waiting.len());
        admit(&mut engine, batch, &mut waiting);
        run_optimize(&mut engine, &mut waiting, &mut cost, max_batch_time);
    }
    tracing::debug!("engine thread stopped");
}

/// Drops cancelled and expired jobs, runs Predict and Adapt jobs, and validates OptimizeGains
/// jobs into `waiting`.
fn admit(engine: &mut Engine, batch: Vec<Envelope>, waiting: &mut Vec<Waiting>) {
    let picked = Instant::now();
    for env in batch {
        let Envelope {
            job,
            arrived,
            deadline,
            permit,
        } = env;
        if job.is_cancelled() {
            metrics::dropped("cancelled");
            continue;
        }
        if deadline.is_some_and(|d| d <= picked) {
            metrics::dropped("deadline");
            job.fail(ServerError::DeadlineExceeded(format!(
                "the deadline (less the answer margin) passed after {:.1} ms in the queue",
                arrived.elapsed().as_secs_f64() * 1e3
            )));
            continue;
        }
        let queued = picked.duration_since(arrived);
        match job {
            Job::Optimize(req, reply) => match engine.prepare_optimize(req) {
                Ok(prepared) => waiting.push(Waiting {
                    rows: prepared.total_rows(),
                    prepared,
                    reply,
                    arrived,
                    deadline,
                    _permit: permit,
                }),
                Err(e) => drop(reply.send(Err(e))),
            },
            Job::Predict(rows, reply) => {
                let r = engine.predict(rows).map(|o| (o, queued));
                drop(reply.send(r));
            }
            Job::Adapt(req, reply) => {
                let r = engine.adapt(*req).map(|o| (o, queued));
                drop(reply.send(r));
            }
        }
    }
}

/// Picks the next batch from `waiting` (newest first; a job joins only while the batch is
/// predicted to take at most `max_batch_time` and to finish before every member's deadline), fails jobs that cannot meet
/// their deadline even alone, runs the batch, and leaves the rest waiting.
fn run_optimize(
    engine: &mut Engine,
    waiting: &mut Vec<Waiting>,
    cost: &mut RowCost,
    max_batch_time: Duration,
) {
    if waiting.is_empty() {
        return;
    }
    let now = Instant::now();
    // Newest first: under overload a fresh answer is worth more to a control loop than an
    // old one (its state is current), and old jobs expire instead of delaying every answer.
    waiting.sort_by_key(|w| std::cmp::Reverse(w.arrived));
    let mut chosen: Vec<Waiting> = Vec::new();
    let mut keep = Vec::new();
    let (mut rows, mut first_deadline) = (0usize, None::<Instant>);
    for w in waiting.drain(..) {
        if w.reply.is_closed() {
            metrics::dropped("cancelled");
            continue;
        }
        if let Some(d) = w.deadline
            && now + cost.time(w.rows) > d
        {
            let until = cost.time(w.rows);
            w.refuse(cost, until, d);
            continue;
        }
        let finish = now + cost.time(rows + w.rows);
        let fits = rows + w.rows <= MAX_BATCH_ROWS
            && cost.time(rows + w.rows) <= max_batch_time
            && first_deadline.is_none_or(|d| finish <= d)
            && w.deadline.is_none_or(|d| finish <= d);
        if chosen.is_empty() || fits {
            rows += w.rows;
            first_deadline = match (first_deadline, w.deadline) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            chosen.push(w);
        } else {
            keep.push(w);
        }
    }
    // A job left for a later batch starts after this one at the earliest: shed it now if it
    // cannot finish in time even then, so its caller learns at once instead of at its deadline.
    let after = now + cost.time(rows);
    *waiting = keep
        .into_iter()
        .filter_map(|w| match w.deadline {
            Some(d) if after + cost.time(w.rows) > d => {
                let until = cost.time(rows + w.rows);
                w.refuse(cost, until, d);
                None
            }
            _ => Some(w),
        })
        .collect();
    if chosen.is_empty() {
        return;
    }
    metrics::batch(
        chosen.len(),
        chosen.iter().map(|w| w.prepared.round_rows()).sum(),
    );
    let started = Instant::now();
    let (prepared, rest): (Vec<_>, Vec<_>) = chosen
        .into_iter()
        .map(|w| (w.prepared, (w.reply, w.arrived, w._permit)))
        .unzip();
    let results = engine.optimize_batch(prepared);
    cost.update(rows, started.elapsed());
    for (r, (reply, arrived, _permit)) in results.into_iter().zip(rest) {
        let queued = started.saturating_duration_since(arrived);
        if let Ok(o) = &r {
            for c in &o.choices {
                crate::metrics::answer(c.selection.name(), c.answer.name());
            }
        }
        drop(reply.send(r.map(|o| (o, queued))));
    }
}

/// Parses a `grpc-timeout` header value (`1..8` ASCII digits and a unit H, M, S, m, u, n).
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use taco_core::{Observation, VehicleQuery};
    use tokio::sync::Semaphore;

    use super::*;
    use crate::engine::EngineConfig;
    use taco_core::BudgetRequest;

    fn request(seed: u64) -> OptimizeRequest {
        OptimizeRequest {
            vehicles: vec![VehicleQuery {
                vehicle_id: "a".into(),
                obs: Observation {
                    vel_world_m_s: [0.0; 3],
                    quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                    omega_body_rad_s: [0.0; 3],
                    pos_world_m: None,
                },
                lookahead: [[0.0; 3]; 21],
                weights: None,
                current_gains: None,
                airframe: None,
            }],
            budget: BudgetRequest::default(),
            seed: Some(seed),
        }
    }

    #[test]
    fn expired_jobs_fail_and_live_ones_run() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models/taco-model/tests/fixtures/tiny_full.json");
        let engine = Engine::load(path, 1, EngineConfig::default()).expect("tiny_full loads");
        let b = Batcher::spawn(engine, Duration::from_millis(20)).unwrap();
        let permits = Arc::new(Semaphore::new(8));
        let submit = |deadline: Option<Instant>, seed| {
            let (tx, rx) = oneshot::channel();
            b.submit(Envelope {
                job: Job::Optimize(request(seed), tx),
                arrived: Instant::now(),
                deadline,
                permit: permits.clone().try_acquire_owned().unwrap(),
            })
            .unwrap();
            rx
        };
        let expired = submit(Some(Instant::now()), 1);
        let live = submit(Some(Instant::now() + Duration::from_secs(30)), 2);
        let free = submit(None, 3);
        assert!(matches!(
            expired.blocking_recv().unwrap(),
            Err(ServerError::DeadlineExceeded(_))
        ));
        let (a, _) = live.blocking_recv().unwrap().unwrap();
        let (c, _) = free.blocking_recv().unwrap().unwrap();
        assert_eq!(a.choices.len(), 1);
        assert_eq!(c.choices.len(), 1);
        // Every permit came back.
        for _ in 0..100 {
            if permits.available_permits() == 8 {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(permits.available_permits(), 8);
    }

    #[test]
    fn late_by_the_queue_is_shed_late_by_its_own_work_is_a_deadline() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        // 10 ms of work, a 500 ms deadline, 495 ms spent queued: the queue made it late.
        let e = refusal(t0, ms(10), ms(10), t0 + ms(500), t0 + ms(495));
        assert!(matches!(e, ServerError::Overloaded(_)), "{e}");
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(
            e.to_string().contains("shed: after 495.0 ms in the queue"),
            "{e}"
        );
        // Left for a later batch at once: 30 ms of batch ahead of it would end past the deadline.
        let e = refusal(t0, ms(10), ms(40), t0 + ms(30), t0);
        assert!(matches!(e, ServerError::Overloaded(_)), "{e}");
        // Its own 600 ms of work cannot fit a 500 ms deadline even with an empty queue.
        let e = refusal(t0, ms(600), ms(600), t0 + ms(500), t0 + ms(1));
        assert!(matches!(e, ServerError::DeadlineExceeded(_)), "{e}");
        assert!(e.to_string().contains("shorter than its own work"), "{e}");
    }

    #[test]
    fn row_cost_tracks_the_measured_rate() {
        let mut c = RowCost::default();
        assert_eq!(c.time(1000), Duration::ZERO);
        c.update(1000, Duration::from_millis(10));
        assert_eq!(c.time(2000), Duration::from_millis(20));
        c.update(1000, Duration::from_millis(20));
        let t = c.time(1000).as_secs_f64();
        assert!((t - 0.013).abs() < 1e-9, "{t}");
    }

    #[test]
    fn grpc_timeout_values() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("5M"), Some(Duration::from_secs(300)));
        assert_eq!(parse_grpc_timeout("7u"), Some(Duration::from_micros(7)));
        assert_eq!(parse_grpc_timeout("9n"), Some(Duration::from_nanos(9)));
        for bad in ["", "m", "12", "123456789m", "1x", "-1m", "1.5S"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad:?}");
        }
    }
}
