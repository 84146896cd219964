//! The tonic implementation of `taco.v1.GainTuner`: converts, runs the engine on the
//! blocking pool, maps errors. No domain logic here.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use taco_proto::pb;
use taco_proto::pb::gain_tuner_server::GainTuner;
use tokio::sync::Semaphore;
use tonic::{Request, Response, Status};

use crate::convert;
use crate::engine::{Engine, Limits};
use crate::error::ServerError;

/// Set once shutdown begins; requests arriving afterwards get UNAVAILABLE.
#[derive(Debug, Default)]
pub struct ShutdownFlag(AtomicBool);

impl ShutdownFlag {
    pub fn begin(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_set(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// The GainTuner service. Cheap to clone; all clones share one engine.
#[derive(Debug, Clone)]
pub struct TunerService {
    engine: Arc<Mutex<Engine>>,
    limits: Limits,
    info: Arc<pb::ModelInfo>,
    pending: Arc<Semaphore>,
    max_pending: usize,
    shutdown: Arc<ShutdownFlag>,
}

impl TunerService {
    /// `max_pending`: requests queued or running at once; more get RESOURCE_EXHAUSTED.
    pub fn new(engine: Engine, max_pending: usize) -> Self {
        let limits = *engine.limits();
        let info = Arc::new(convert::model_info_to_pb(engine.info()));
        Self {
            engine: Arc::new(Mutex::new(engine)),
            limits,
            info,
            pending: Arc::new(Semaphore::new(max_pending)),
            max_pending,
            shutdown: Arc::default(),
        }
    }

    pub fn shutdown_flag(&self) -> Arc<ShutdownFlag> {
        self.shutdown.clone()
    }

    /// Runs `f` on the engine in the blocking pool; returns its result and the time the
    /// request waited (from `arrived` until it held the engine).
    async fn run<T, F>(&self, arrived: Instant, f: F) -> Result<(T, Duration), ServerError>
    where
        T: Send + 'static,
        F: FnOnce(&mut Engine) -> Result<T, ServerError> + Send + 'static,
    {
        if self.shutdown.is_set() {
            return Err(ServerError::Unavailable(
                "the server is shutting down".into(),
            ));
        }
        let permit = self.pending.clone().try_acquire_owned().map_err(|_| {
            ServerError::Overloaded(format!("more than {} requests pending", self.max_pending))
        })?;
        let engine = self.engine.clone();
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let mut engine = engine.lock().unwrap_or_else(PoisonError::into_inner);
            let queued = arrived.elapsed();
            f(&mut engine).map(|t| (t, queued))
        })
        .await
        .map_err(|e| ServerError::Internal(format!("engine task failed: {e}")))?
    }
}

#[tonic::async_trait]
impl GainTuner for TunerService {
    async fn optimize_gains(
        &self,
        request: Request<pb::OptimizeGainsRequest>,
    ) -> Result<Response<pb::OptimizeGainsResponse>, Status> {
        let arrived = Instant::now();
        let req = convert::optimize_request(request.into_inner(), &self.limits)?;
        let (out, queued) = self.run(arrived, move |e| e.optimize(req)).await?;
        Ok(Response::new(convert::optimize_response(out, queued)))
    }

    async fn predict_performance(
        &self,
        request: Request<pb::PredictPerformanceRequest>,
    ) -> Result<Response<pb::PredictPerformanceResponse>, Status> {
        let arrived = Instant::now();
        let rows = convert::predict_request(request.into_inner(), &self.limits)?;
        let (out, queued) = self.run(arrived, move |e| e.predict(rows)).await?;
        Ok(Response::new(convert::predict_response(out, queued)))
    }

    async fn get_model_info(
        &self,
        _request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        Ok(Response::new((*self.info).clone()))
    }

    type TuneStreamStream = std::pin::Pin<
        Box<dyn tokio_stream::Stream<Item = Result<pb::TuneStreamResponse, Status>> + Send>,
    >;

    async fn tune_stream(
        &self,
        _request: Request<tonic::Streaming<pb::TuneStreamRequest>>,
    ) -> Result<Response<Self::TuneStreamStream>, Status> {
        Err(Status::unimplemented("TuneStream: work in progress"))
    }

    async fn adapt_trajectory(
        &self,
        _request: Request<pb::AdaptTrajectoryRequest>,
    ) -> Result<Response<pb::AdaptTrajectoryResponse>, Status> {
        Err(Status::unimplemented("AdaptTrajectory: work in progress"))
    }
}
