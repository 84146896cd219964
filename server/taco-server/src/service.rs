//! The tonic implementation of `taco.v1.GainTuner`: converts, queues the work on the engine
//! thread ([`Batcher`]) of the model that serves the request's airframes, maps errors. No
//! domain logic here.
//!
//! Several models (issue 16): each hosted model has its own engine thread; a request goes to
//! the first model, in the order given, whose airframe ranges hold every vehicle of it (a
//! vehicle naming no airframe is the Crazyflie 2.0), so a single-airframe Full model first and
//! a multi-airframe model second serve the Crazyflies on the first and the rest on the second.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use taco_proto::pb;
use taco_proto::pb::gain_tuner_server::GainTuner;
use tokio::sync::{Semaphore, oneshot, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataMap;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::batcher::{Batcher, Envelope, Job, Reply, parse_grpc_timeout};
use crate::convert;
use crate::engine::{Engine, Limits};
use crate::error::{ServerError, code_name};
use crate::metrics;
use taco_core::{Airframe, FieldError};
use taco_tuner::api::AirframeInfo;

/// Set once shutdown begins; requests arriving afterwards get UNAVAILABLE and open streams
/// end with UNAVAILABLE.
#[derive(Debug)]
pub struct ShutdownFlag(watch::Sender<bool>);

impl Default for ShutdownFlag {
    fn default() -> Self {
        Self(watch::channel(false).0)
    }
}

impl ShutdownFlag {
    pub fn begin(&self) {
        self.0.send_replace(true);
    }

    pub fn is_set(&self) -> bool {
        *self.0.borrow()
    }

    /// Completes once shutdown has begun.
    pub async fn wait(&self) {
        let mut rx = self.0.subscribe();
        // `wait_for` checks the current value first; an error means the sender is gone.
        let _ = rx.wait_for(|v| *v).await;
    }
}

/// The GainTuner service. Cheap to clone; all clones share the engine threads.
#[derive(Debug, Clone)]
pub struct TunerService {
    hosted: Arc<[Hosted]>,
    limits: Limits,
    /// The first model's info, the others' under `hosted_models`.
    info: Arc<pb::ModelInfo>,
    pending: Arc<Semaphore>,
    max_pending: usize,
    deadline_margin: Duration,
    shutdown: Arc<ShutdownFlag>,
}

/// One hosted model: its engine thread and the airframes it serves.
#[derive(Debug)]
struct Hosted {
    batcher: Batcher,
    name: String,
    /// `name version`, what a response's `model` says.
    label: String,
    airframes: AirframeInfo,
}

/// The time a client set with `grpc-timeout`, if any.
fn grpc_timeout(md: &MetadataMap) -> Option<Duration> {
    md.get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

/// The instant the engine must finish a job that arrived at `arrived` with `timeout` to
/// answer: `margin` (at most a tenth of `timeout`) before the client's deadline, for the
/// answer's way back.
fn finish_by(arrived: Instant, timeout: Duration, margin: Duration) -> Instant {
    arrived + timeout - margin.min(timeout / 10)
}

impl TunerService {
    /// `engines`: the hosted models in routing order (at least one; the first one's limits
    /// apply). `max_pending`: requests queued or running at once, all models together; more
    /// get RESOURCE_EXHAUSTED. `max_batch_time`: predicted work of one coalesced batch.
    /// `deadline_margin`: time kept free before each deadline ([`crate::ServeConfig`]).
    pub fn new(
        engines: Vec<Engine>,
        max_pending: usize,
        max_batch_time: Duration,
        deadline_margin: Duration,
    ) -> std::io::Result<Self> {
        let first = engines.first().ok_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "no model to serve")
        })?;
        let limits = *first.limits();
        let mut infos: Vec<pb::ModelInfo> = engines
            .iter()
            .map(|e| convert::model_info_to_pb(e.info()))
            .collect();
        let mut info = infos.remove(0);
        info.hosted_models = infos;
        let hosted = engines
            .into_iter()
            .map(|e| {
                let name = e.info().name.clone();
                let label = format!("{} {}", e.info().name, e.info().version);
                let airframes = e.info().airframes.clone();
                Ok(Hosted {
                    batcher: Batcher::spawn(e, max_batch_time)?,
                    name,
                    label,
                    airframes,
                })
            })
            .collect::<std::io::Result<Vec<_>>>()?;
        Ok(Self {
            hosted: hosted.into(),
            limits,
            info: Arc::new(info),
            pending: Arc::new(Semaphore::new(max_pending)),
            max_pending,
            deadline_margin,
            shutdown: Arc::default(),
        })
    }

    pub fn shutdown_flag(&self) -> Arc<ShutdownFlag> {
        self.shutdown.clone()
    }

    /// The first hosted model that serves every airframe of a request (`field(i)` names the
    /// airframe of its i-th vehicle or row); else INVALID_ARGUMENT naming the first airframe no
    /// model serves, or saying that no one model serves them all together.
    fn route<'a>(
        &self,
        airframes: impl Iterator<Item = Option<&'a Airframe>> + Clone,
        field: impl Fn(usize) -> String,
    ) -> Result<&Hosted, ServerError> {
        if let Some(h) = self
            .hosted
            .iter()
            .find(|h| airframes.clone().all(|a| h.airframes.check(a).is_ok()))
        {
            return Ok(h);
        }
        for (i, a) in airframes.enumerate() {
            let refusals: Vec<FieldError> = self
                .hosted
                .iter()
                .filter_map(|h| h.airframes.check(a).err())
                .collect();
            if refusals.len() == self.hosted.len() {
                let e = refusals[0].clone().under(&field(i));
                let names: Vec<&str> = self.hosted.iter().map(|h| h.name.as_str()).collect();
                return Err(ServerError::invalid(
                    e.field,
                    format!(
                        "{} (no hosted model serves this airframe; hosted: {}, see GetModelInfo \
                         airframes)",
                        e.msg,
                        names.join(", ")
                    ),
                ));
            }
        }
        Err(ServerError::invalid(
            field(0)
                .rsplit_once('[')
                .map_or("vehicles", |(f, _)| f)
                .to_string(),
            "no one hosted model serves all of these airframes together: send them in separate \
             requests",
        ))
    }

    /// When the engine must finish a job that arrived at `arrived` with this `timeout`
    /// (`None`: no deadline).
    fn deadline(&self, timeout: Option<Duration>, arrived: Instant) -> Option<Instant> {
        timeout.map(|t| finish_by(arrived, t, self.deadline_margin))
    }

    /// Queues a job built by `make` on `model`'s engine and waits for its answer and queue
    /// time.
    async fn run<T>(
        &self,
        model: &Hosted,
        arrived: Instant,
        deadline: Option<Instant>,
        make: impl FnOnce(Reply<T>) -> Job,
    ) -> Result<(T, Duration), ServerError> {
        if self.shutdown.is_set() {
            return Err(ServerError::Unavailable(
                "the server is shutting down".into(),
            ));
        }
        let permit = self.pending.clone().try_acquire_owned().map_err(|_| {
            ServerError::Overloaded(format!("more than {} requests pending", self.max_pending))
        })?;
        let (tx, rx) = oneshot::channel();
        model.batcher.submit(Envelope {
            job: make(tx),
            arrived,
            deadline,
            permit,
        })?;
        rx.await
            .map_err(|_| ServerError::Internal("the engine dropped the request".into()))?
    }

    /// One TuneStream message → its answer (errors in-band).
    async fn stream_answer(&self, msg: pb::TuneStreamRequest) -> pb::TuneStreamResponse {
        let arrived = Instant::now();
        let sequence = msg.sequence;
        let result = async {
            let (req, deadline) = convert::stream_request(msg, &self.limits)?;
            let model = self.route(req.vehicles.iter().map(|v| v.airframe.as_ref()), |_| {
                "query.airframe".to_string()
            })?;
            let deadline = self.deadline(deadline, arrived);
            self.run(model, arrived, deadline, |tx| Job::Optimize(req, tx))
                .await
        }
        .await;
        metrics::request(
            "TuneStream",
            result.as_ref().map_or_else(|e| e.code(), |_| Code::Ok),
            arrived.elapsed(),
        );
        match result {
            Ok((out, queued)) => convert::stream_response(sequence, out, queued),
            Err(e) => {
                tracing::debug!(error = %e, "stream message refused");
                pb::TuneStreamResponse {
                    sequence,
                    result: Some(pb::tune_stream_response::Result::Error(pb::StreamError {
                        code: code_name(e.code()).into(),
                        field: e.field().unwrap_or_default().into(),
                        message: e.to_string(),
                    })),
                    timing: None,
                }
            }
        }
    }
}

/// Records the request metric and converts the error.
fn finish<T>(rpc: &'static str, arrived: Instant, r: Result<T, ServerError>) -> Result<T, Status> {
    let code = r.as_ref().map_or_else(|e| e.code(), |_| Code::Ok);
    metrics::request(rpc, code, arrived.elapsed());
    r.map_err(Status::from)
}

type TuneStreamOut = Pin<Box<dyn Stream<Item = Result<pb::TuneStreamResponse, Status>> + Send>>;

#[tonic::async_trait]
impl GainTuner for TunerService {
    async fn optimize_gains(
        &self,
        request: Request<pb::OptimizeGainsRequest>,
    ) -> Result<Response<pb::OptimizeGainsResponse>, Status> {
        let arrived = Instant::now();
        let deadline = self.deadline(grpc_timeout(request.metadata()), arrived);
        let r = async {
            let req = convert::optimize_request(request.into_inner(), &self.limits)?;
            let model = self.route(req.vehicles.iter().map(|v| v.airframe.as_ref()), |i| {
                format!("vehicles[{i}].airframe")
            })?;
            let (out, queued) = self
                .run(model, arrived, deadline, |tx| Job::Optimize(req, tx))
                .await?;
            Ok(convert::optimize_response(out, queued, &model.label))
        }
        .await;
        finish("OptimizeGains", arrived, r).map(Response::new)
    }

    async fn predict_performance(
        &self,
        request: Request<pb::PredictPerformanceRequest>,
    ) -> Result<Response<pb::PredictPerformanceResponse>, Status> {
        let arrived = Instant::now();
        let deadline = self.deadline(grpc_timeout(request.metadata()), arrived);
        let r = async {
            let rows = convert::predict_request(request.into_inner(), &self.limits)?;
            let model = self.route(rows.iter().map(|r| r.query.airframe.as_ref()), |i| {
                format!("rows[{i}].airframe")
            })?;
            let (out, queued) = self
                .run(model, arrived, deadline, |tx| Job::Predict(rows, tx))
                .await?;
            Ok(convert::predict_response(out, queued, &model.label))
        }
        .await;
        finish("PredictPerformance", arrived, r).map(Response::new)
    }

    async fn get_model_info(
        &self,
        _request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let arrived = Instant::now();
        finish("GetModelInfo", arrived, Ok((*self.info).clone())).map(Response::new)
    }

    async fn adapt_trajectory(
        &self,
        request: Request<pb::AdaptTrajectoryRequest>,
    ) -> Result<Response<pb::AdaptTrajectoryResponse>, Status> {
        let arrived = Instant::now();
        let deadline = self.deadline(grpc_timeout(request.metadata()), arrived);
        let r = async {
            let req = convert::adapt_request(request.into_inner(), &self.limits)?;
            // Trajectory adaptation is for the first model (the Crazyflie's, with a gradient).
            let (out, queued) = self
                .run(&self.hosted[0], arrived, deadline, |tx| {
                    Job::Adapt(Box::new(req), tx)
                })
                .await?;
            Ok(convert::adapt_response(out, queued))
        }
        .await;
        finish("AdaptTrajectory", arrived, r).map(Response::new)
    }

    type TuneStreamStream = TuneStreamOut;

    async fn tune_stream(
        &self,
        request: Request<Streaming<pb::TuneStreamRequest>>,
    ) -> Result<Response<Self::TuneStreamStream>, Status> {
        if self.shutdown.is_set() {
            return Err(Status::unavailable("the server is shutting down"));
        }
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let svc = self.clone();
        metrics::stream_opened();
        tokio::spawn(async move {
            loop {
                let msg = tokio::select! {
                    m = inbound.message() => m,
                    () = svc.shutdown.wait() => {
                        let _ = tx.send(Err(Status::unavailable("the server is shutting down"))).await;
                        break;
                    }
                };
                match msg {
                    Ok(Some(m)) => {
                        let answer = svc.stream_answer(m).await;
                        if tx.send(Ok(answer)).await.is_err() {
                            break; // the client went away
                        }
                    }
                    Ok(None) => break, // the client closed its side
                    Err(status) => {
                        tracing::debug!(%status, "TuneStream inbound error");
                        break;
                    }
                }
            }
            metrics::stream_closed();
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_engine_finishes_a_margin_before_the_deadline_at_most_a_tenth_of_it() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        assert_eq!(finish_by(t0, ms(500), ms(25)), t0 + ms(475));
        // A short deadline keeps nine tenths of itself for the work.
        assert_eq!(finish_by(t0, ms(100), ms(25)), t0 + ms(90));
        assert_eq!(finish_by(t0, ms(500), Duration::ZERO), t0 + ms(500));
        assert_eq!(finish_by(t0, Duration::ZERO, ms(25)), t0);
    }
}
