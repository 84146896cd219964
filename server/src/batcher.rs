//! Dynamic batching: one engine thread owns the predictor; requests queue in front of it and
//! every OptimizeGains request waiting when the engine becomes free is coalesced into shared
//! forward passes ([`Engine::optimize_batch`]). Under load a batch grows by itself (requests
//! arrive while the previous batch runs), so no coalescing window adds latency when idle.
//!
//! The queue is bounded by the service's permits (every job holds one), so memory stays
//! bounded. Jobs whose caller went away (deadline passed, client cancelled) are dropped
//! before they reach the predictor.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, oneshot};

use crate::engine::{
    AdaptOutcome, AdaptRequest, Engine, OptimizeOutcome, OptimizeRequest, PredictOutcome,
    PredictionRow,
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
    /// Starts the engine thread.
    pub fn spawn(engine: Engine) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel::<Envelope>();
        let depth = Arc::new(AtomicUsize::new(0));
        let d = depth.clone();
        std::thread::Builder::new()
            .name("taco-engine".into())
            .spawn(move || run(engine, rx, d))?;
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

fn run(mut engine: Engine, rx: mpsc::Receiver<Envelope>, depth: Arc<AtomicUsize>) {
    while let Ok(first) = rx.recv() {
        let mut batch = vec![first];
        while batch.len() < MAX_COALESCED_REQUESTS {
            match rx.try_recv() {
                Ok(e) => batch.push(e),
                Err(_) => break,
            }
        }
        let left = depth.fetch_sub(batch.len(), Ordering::SeqCst) - batch.len();
        metrics::queue_depth(left);
        run_batch(&mut engine, batch);
    }
    tracing::debug!("engine thread stopped");
}

fn run_batch(engine: &mut Engine, batch: Vec<Envelope>) {
    let picked = Instant::now();
    let mut optimize = Vec::new();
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
                "the deadline passed after {:.1} ms in the queue",
                arrived.elapsed().as_secs_f64() * 1e3
            )));
            continue;
        }
        let queued = picked.duration_since(arrived);
        match job {
            Job::Optimize(req, reply) => match engine.prepare_optimize(req) {
                Ok(p) => optimize.push((p, reply, queued, permit)),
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
    if optimize.is_empty() {
        return;
    }
    metrics::batch(
        optimize.len(),
        optimize.iter().map(|(p, ..)| p.round_rows()).sum(),
    );
    let (prepared, rest): (Vec<_>, Vec<_>) = optimize
        .into_iter()
        .map(|(p, reply, queued, permit)| (p, (reply, queued, permit)))
        .unzip();
    for (r, (reply, queued, _permit)) in engine.optimize_batch(prepared).into_iter().zip(rest) {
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
    use super::*;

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
