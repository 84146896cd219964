//! Serving: the gRPC router (GainTuner, grpc.health.v1, reflection v1) and graceful shutdown.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use subtle::ConstantTimeEq;
use tonic::Status;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};

use taco_proto::pb;
use taco_proto::pb::gain_tuner_server::GainTunerServer;
use tokio::net::TcpListener;
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;

use crate::engine::Engine;
use crate::service::TunerService;

/// PEM contents of the server's certificate chain and private key.
#[derive(Clone, PartialEq, Eq)]
pub struct TlsPem {
    pub cert_chain: Vec<u8>,
    pub key: Vec<u8>,
}

impl std::fmt::Debug for TlsPem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsPem").finish_non_exhaustive()
    }
}

/// Settings of the transport around the engine.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// Requests queued or running at once (more: RESOURCE_EXHAUSTED). 256: 1 000 vehicles at
    /// 2 Hz on the 30-row proposal search are answered in time (64 shed 1.4 %; docs/results.md).
    pub max_pending: usize,
    /// After the shutdown signal, how long in-flight requests may take before the server
    /// stops anyway.
    pub shutdown_grace: Duration,
    /// Predicted work of one coalesced batch (dynamic batching trades latency for passes).
    pub max_batch_time: Duration,
    /// Time kept free before each request's deadline for the answer's way back to the client
    /// (at most a tenth of the deadline): the batcher plans every job to finish this long
    /// before its deadline and sheds what cannot.
    pub deadline_margin: Duration,
    /// Serve TLS instead of plaintext.
    pub tls: Option<TlsPem>,
    /// Require `authorization: Bearer <token>` on GainTuner calls (health and reflection stay
    /// open for probes and tooling).
    pub auth_token: Option<String>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            max_pending: 256,
            shutdown_grace: Duration::from_secs(10),
            max_batch_time: Duration::from_millis(20),
            deadline_margin: Duration::from_millis(25),
            tls: None,
            auth_token: None,
        }
    }
}

/// The bearer-token check on GainTuner calls; compares in constant time.
#[derive(Clone)]
pub struct BearerAuth {
    expected: Option<Arc<[u8]>>,
}

impl BearerAuth {
    pub fn new(token: Option<&str>) -> Self {
        Self {
            expected: token.map(|t| Arc::from(format!("Bearer {t}").into_bytes())),
        }
    }
}

impl Interceptor for BearerAuth {
    fn call(&mut self, req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        match req.metadata().get("authorization") {
            Some(v) if bool::from(v.as_bytes().ct_eq(expected)) => Ok(req),
            Some(_) => Err(Status::unauthenticated("invalid bearer token")),
            None => Err(Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata",
            )),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("reflection service: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("cannot start the engine thread: {0}")]
    Engine(std::io::Error),
    #[error("TLS: {0}")]
    Tls(tonic::transport::Error),
}

/// Largest accepted request message (tonic's default is 4 MiB, about 6 000 PredictPerformance
/// rows with lookaheads).
pub const MAX_REQUEST_BYTES: usize = 64 << 20;

/// The service name health reports for the tuner (`taco.v1.GainTuner`).
pub const SERVICE_NAME: &str = <GainTunerServer<TunerService> as tonic::server::NamedService>::NAME;

/// Serves the models of `engines` (routing order, see [`crate::service`]) on `listener` until
/// `shutdown` completes; then reports NOT_SERVING, stops accepting, and drains in-flight
/// requests (at most `shutdown_grace`).
pub async fn serve(
    engines: Vec<Engine>,
    config: ServeConfig,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let (health, health_svc) = tonic_health::server::health_reporter();
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let tuner = TunerService::new(
        engines,
        config.max_pending.max(1),
        config.max_batch_time,
        config.deadline_margin,
    )
    .map_err(ServeError::Engine)?;
    let auth = BearerAuth::new(config.auth_token.as_deref());
    let flag = tuner.shutdown_flag();
    health.set_serving::<GainTunerServer<TunerService>>().await;
    health.set_service_status("", ServingStatus::Serving).await;

    let (draining_tx, draining_rx) = tokio::sync::oneshot::channel::<()>();
    let signal = async move {
        shutdown.await;
        tracing::info!("shutdown requested: NOT_SERVING, draining in-flight requests");
        flag.begin();
        health
            .set_not_serving::<GainTunerServer<TunerService>>()
            .await;
        health
            .set_service_status("", ServingStatus::NotServing)
            .await;
        let _ = draining_tx.send(());
    };
    let mut builder = Server::builder();
    if let Some(TlsPem { cert_chain, key }) = &config.tls {
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert_chain, key)))
            .map_err(ServeError::Tls)?;
    }
    let tuner = InterceptedService::new(
        GainTunerServer::new(tuner).max_decoding_message_size(MAX_REQUEST_BYTES),
        auth,
    );
    let server = builder
        .add_service(health_svc)
        .add_service(reflection)
        .add_service(tuner)
        .serve_with_incoming_shutdown(TcpIncoming::from(listener).with_nodelay(Some(true)), signal);
    let grace = async move {
        if draining_rx.await.is_err() {
            std::future::pending::<()>().await;
        }
        tokio::time::sleep(config.shutdown_grace).await;
    };
    tokio::select! {
        r = server => r?,
        () = grace => tracing::warn!(
            grace_s = config.shutdown_grace.as_secs_f64(),
            "in-flight requests did not finish within the shutdown grace period; stopping"
        ),
    }
    tracing::info!("server stopped");
    Ok(())
}
