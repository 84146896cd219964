//! The gRPC tuner adapter: `taco.v1.GainTuner/OptimizeGains` over a lazily connected tonic
//! channel (tonic reconnects on the next call after a failure; the scheduler's backoff decides
//! when that call happens), one vehicle per request, a deadline per request.

use std::net::IpAddr;
use std::time::{Duration, Instant};

use taco_core::Gains;
use taco_core::{BudgetRequest, Observation, VehicleQuery};
use taco_proto::pb;
use taco_proto::pb::gain_tuner_client::GainTunerClient;
use taco_sim::dynamics::VehicleState;
use taco_sim::traj::PiecewisePolynomial;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Uri};

use crate::error::GainLoopError;
use crate::scheduler::Failure;
use crate::tuner::{Snapshot, TuneError, TuneReply, TuneRequest, Tuner};

/// `host:port` → `http://host:port`; URLs with a scheme are kept.
pub fn normalize_url(url: &str) -> String {
    if url.contains("://") {
        url.to_string()
    } else {
        format!("http://{url}")
    }
}

/// Whether `url` points at this machine: a loopback IP (127.0.0.0/8, ::1) or `localhost`.
pub fn is_loopback(url: &str) -> Result<bool, GainLoopError> {
    let bad = |reason: String| GainLoopError::BadUrl {
        url: url.to_string(),
        reason,
    };
    let uri: Uri = normalize_url(url)
        .parse()
        .map_err(|e| bad(format!("not a URL: {e}")))?;
    let host = uri
        .host()
        .ok_or_else(|| bad("no host".into()))?
        .trim_start_matches('[')
        .trim_end_matches(']');
    if host.eq_ignore_ascii_case("localhost") {
        return Ok(true);
    }
    Ok(host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback()))
}

/// Refuses a non-loopback target unless `allow_remote`.
pub fn check_target(url: &str, allow_remote: bool) -> Result<(), GainLoopError> {
    if is_loopback(url)? || allow_remote {
        Ok(())
    } else {
        Err(GainLoopError::NotLoopback {
            url: url.to_string(),
        })
    }
}

/// The failure a gRPC status code means for the scheduler.
pub fn classify(code: tonic::Code) -> Failure {
    match code {
        tonic::Code::DeadlineExceeded | tonic::Code::Cancelled => Failure::Timeout,
        tonic::Code::Unavailable => Failure::Unreachable,
        tonic::Code::ResourceExhausted => Failure::Overloaded,
        _ => Failure::Rejected,
    }
}

/// The gains of an OptimizeGains answer's first choice (`None` if missing or malformed).
pub fn first_choice_gains(resp: &pb::OptimizeGainsResponse) -> Option<Gains> {
    let g = resp.choices.first()?.gains?;
    taco_proto::gains_from_pb(Some(g), "gains").ok()
}

/// A snapshot as a wire query (the reference as a lookahead), with the gains flown now when
/// known.
pub fn query_to_pb(
    vehicle_id: &str,
    s: &Snapshot,
    current_gains: Option<Gains>,
    airframe: Option<taco_core::Airframe>,
) -> pb::VehicleQuery {
    taco_proto::vehicle_query_to_pb(&VehicleQuery {
        vehicle_id: vehicle_id.to_string(),
        obs: Observation {
            vel_world_m_s: s.vel_world_m_s,
            quat_xyzw: s.quat_xyzw,
            omega_body_rad_s: s.omega_body_rad_s,
            pos_world_m: Some(s.pos_world_m),
        },
        lookahead: s.lookahead_m,
        weights: None,
        current_gains,
        airframe,
    })
}

/// Why a call failed: no answer in time, or a status.
#[derive(Debug, Clone, thiserror::Error)]
pub enum CallError {
    #[error("no reply before the deadline")]
    Timeout,
    #[error("{:?}: {}", .0.code(), .0.message())]
    Status(tonic::Status),
}

impl CallError {
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::Timeout => tonic::Code::DeadlineExceeded,
            Self::Status(s) => s.code(),
        }
    }
}

/// How a client reaches a server that is not on plain loopback: TLS with the given roots
/// (the URL must then be `https://`) and the server's bearer token (`--auth-token-file` there).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientSecurity {
    /// PEM root certificate(s) the server's certificate must chain to.
    pub tls_ca_pem: Option<Vec<u8>>,
    /// Sent as `authorization: Bearer <token>` on every GainTuner call.
    pub token: Option<String>,
}

impl ClientSecurity {
    /// From a PEM file of roots and a file whose first line is the token (as the server reads
    /// its `--auth-token-file`); either may be absent.
    pub fn from_files(
        tls_ca: Option<&std::path::Path>,
        token_file: Option<&std::path::Path>,
    ) -> Result<Self, GainLoopError> {
        let read = |p: &std::path::Path| {
            std::fs::read(p).map_err(|source| GainLoopError::Read {
                path: p.to_path_buf(),
                source,
            })
        };
        let tls_ca_pem = tls_ca.map(read).transpose()?;
        let token = match token_file {
            None => None,
            Some(p) => {
                let text = String::from_utf8_lossy(&read(p)?).into_owned();
                let t = text.lines().next().unwrap_or("").trim().to_string();
                if t.is_empty() {
                    return Err(taco_core::FieldError::new(
                        "token_file",
                        format!("{}: the first line is empty", p.display()),
                    )
                    .into());
                }
                Some(t)
            }
        };
        Ok(Self { tls_ca_pem, token })
    }

    /// The `authorization` header value, checked.
    fn header(&self) -> Result<Option<MetadataValue<Ascii>>, GainLoopError> {
        self.token
            .as_ref()
            .map(|t| {
                MetadataValue::try_from(format!("Bearer {t}")).map_err(|_| {
                    taco_core::FieldError::new("token", "must be printable ASCII").into()
                })
            })
            .transpose()
    }
}

/// A `GainTuner` client asking for one vehicle's gains per call.
#[derive(Debug, Clone)]
pub struct GrpcTuner {
    client: GainTunerClient<Channel>,
    channel: Channel,
    budget: Option<pb::SearchBudget>,
    authorization: Option<MetadataValue<Ascii>>,
}

/// A budget as the wire sends it (`None`: the server's default).
fn budget_to_pb(budget: Option<&BudgetRequest>) -> Option<pb::SearchBudget> {
    budget.map(taco_proto::budget_request_to_pb)
}

impl GrpcTuner {
    /// A client for `url` that connects on first use (and reconnects after failures). Must be
    /// called inside a tokio runtime.
    pub fn connect_lazy(url: &str, connect_timeout: Duration) -> Result<Self, GainLoopError> {
        Self::connect_lazy_with(url, connect_timeout, &ClientSecurity::default())
    }

    /// [`Self::connect_lazy`] with TLS and a token.
    pub fn connect_lazy_with(
        url: &str,
        connect_timeout: Duration,
        security: &ClientSecurity,
    ) -> Result<Self, GainLoopError> {
        Self::from_channel(secure_endpoint(url, connect_timeout, security)?.connect_lazy())
            .with_security(security)
    }

    /// Sends `security`'s token on every GainTuner call (the channel's TLS is the endpoint's).
    pub fn with_security(mut self, security: &ClientSecurity) -> Result<Self, GainLoopError> {
        self.authorization = security.header()?;
        Ok(self)
    }

    pub fn from_channel(channel: Channel) -> Self {
        Self {
            client: GainTunerClient::new(channel.clone()),
            channel,
            budget: None,
            authorization: None,
        }
    }

    /// Sends this search budget instead of the server's default (`None`: the default).
    pub fn with_budget(mut self, budget: Option<BudgetRequest>) -> Self {
        self.budget = budget_to_pb(budget.as_ref());
        self
    }

    /// One OptimizeGains call; gives up (cancelling it) after `timeout`, which is also sent as
    /// the gRPC deadline.
    pub async fn optimize(
        &self,
        vehicles: Vec<pb::VehicleQuery>,
        timeout: Duration,
    ) -> Result<pb::OptimizeGainsResponse, CallError> {
        let mut req = tonic::Request::new(pb::OptimizeGainsRequest {
            vehicles,
            budget: self.budget,
            seed: None,
        });
        req.set_timeout(timeout);
        self.authorize(&mut req);
        let mut client = self.client.clone();
        match tokio::time::timeout(timeout, client.optimize_gains(req)).await {
            Err(_) => Err(CallError::Timeout),
            Ok(Err(s)) => Err(CallError::Status(s)),
            Ok(Ok(r)) => Ok(r.into_inner()),
        }
    }
}

impl GrpcTuner {
    /// The budget this client sends (`None`: the server's default).
    pub fn budget(&self) -> Option<pb::SearchBudget> {
        self.budget
    }

    /// Opens a TuneStream (one vehicle's requests in order, answers in order, errors in
    /// band). Fails if the server does not accept the stream within `timeout`.
    pub async fn open_stream(&self, timeout: Duration) -> Result<TuneStreamClient, CallError> {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
        self.authorize(&mut req);
        let mut client = self.client.clone();
        match tokio::time::timeout(timeout, client.tune_stream(req)).await {
            Err(_) => Err(CallError::Timeout),
            Ok(Err(s)) => Err(CallError::Status(s)),
            Ok(Ok(r)) => Ok(TuneStreamClient {
                tx,
                answers: r.into_inner(),
                budget: self.budget,
            }),
        }
    }
}

/// An open TuneStream: [`TuneStreamClient::send`] one message per request,
/// [`TuneStreamClient::next`] the answers in the order sent.
#[derive(Debug)]
pub struct TuneStreamClient {
    tx: tokio::sync::mpsc::Sender<pb::TuneStreamRequest>,
    answers: tonic::Streaming<pb::TuneStreamResponse>,
    budget: Option<pb::SearchBudget>,
}

/// One TuneStream answer in domain terms.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamAnswer {
    pub sequence: u64,
    /// The gains and the server's compute time (ms), or the in-band error's code and message.
    pub result: Result<(Gains, f64), (tonic::Code, String)>,
}

impl TuneStreamClient {
    /// Sends one request (`query` from [`query_to_pb`]) with the client's budget; with a
    /// `deadline`, the server answers within it or refuses the message in band
    /// (RESOURCE_EXHAUSTED when shed, DEADLINE_EXCEEDED when it passed) instead of answering
    /// late. It is sent in whole milliseconds, at least 1.
    pub async fn send(
        &self,
        sequence: u64,
        query: pb::VehicleQuery,
        deadline: Option<Duration>,
    ) -> Result<(), CallError> {
        let deadline_ms = deadline.map(|d| u32::try_from(d.as_millis()).unwrap_or(u32::MAX).max(1));
        self.tx
            .send(pb::TuneStreamRequest {
                sequence,
                query: Some(query),
                budget: self.budget,
                seed: None,
                deadline_ms,
            })
            .await
            .map_err(|_| CallError::Status(tonic::Status::unavailable("the stream is closed")))
    }

    /// The next answer; `None` when the server closed the stream.
    pub async fn next(&mut self) -> Result<Option<StreamAnswer>, CallError> {
        let Some(r) = self.answers.message().await.map_err(CallError::Status)? else {
            return Ok(None);
        };
        let compute = r.timing.map_or(0.0, |t| t.compute_ms);
        let result = match r.result {
            Some(pb::tune_stream_response::Result::Choice(c)) => {
                taco_proto::gains_from_pb(c.gains, "choice.gains")
                    .map(|g| (g, compute))
                    .map_err(|e| (tonic::Code::Internal, e.to_string()))
            }
            Some(pb::tune_stream_response::Result::Error(e)) => {
                Err((taco_proto::code_from_name(&e.code), e.message))
            }
            None => Err((tonic::Code::Internal, "an answer without a result".into())),
        };
        Ok(Some(StreamAnswer {
            sequence: r.sequence,
            result,
        }))
    }
}

/// One AdaptTrajectory call in domain terms (see `taco.v1.AdaptTrajectoryRequest`).
#[derive(Debug, Clone)]
pub struct AdaptCall {
    /// The trajectory to reshape, from the vehicle's current time (`start_time_s` 0).
    pub trajectory: PiecewisePolynomial,
    pub state: VehicleState,
    pub gains: Gains,
    /// Gradient steps (0: the server's default, 20).
    pub steps: u32,
    /// Also re-pick the gains on the adapted trajectory.
    pub optimize_gains: bool,
    pub seed: Option<u64>,
}

/// What AdaptTrajectory returned.
#[derive(Debug, Clone)]
pub struct AdaptAnswer {
    pub trajectory: PiecewisePolynomial,
    pub gains: Gains,
    pub initial_predicted_cost: f64,
    pub final_predicted_cost: f64,
    pub max_constraint_residual: f64,
}

impl GrpcTuner {
    /// One AdaptTrajectory call, given up after `timeout`.
    pub async fn adapt(
        &self,
        call: &AdaptCall,
        timeout: Duration,
    ) -> Result<AdaptAnswer, GainLoopError> {
        let s = &call.state;
        let mut req = tonic::Request::new(pb::AdaptTrajectoryRequest {
            trajectory: Some(taco_proto::polynomial_to_pb(&call.trajectory)),
            state: Some(taco_proto::observation_to_pb(&Observation {
                vel_world_m_s: s.vel_world_m_s,
                quat_xyzw: s.quat_xyzw,
                omega_body_rad_s: s.omega_body_rad_s,
                pos_world_m: Some(s.pos_world_m),
            })),
            start_time_s: 0.0,
            gains: Some(taco_proto::gains_to_pb(&call.gains)),
            weights: None,
            steps: call.steps,
            step_size: 0.0,
            max_step_m: 0.0,
            eval_period_s: 0.0,
            optimize_gains: call.optimize_gains,
            budget: self.budget,
            seed: call.seed,
        });
        req.set_timeout(timeout);
        self.authorize(&mut req);
        let mut client = self.client.clone();
        let r = match tokio::time::timeout(timeout, client.adapt_trajectory(req)).await {
            Err(_) => return Err(CallError::Timeout.into()),
            Ok(Err(st)) => return Err(CallError::Status(st).into()),
            Ok(Ok(r)) => r.into_inner(),
        };
        let pb::AdaptTrajectoryResponse {
            trajectory,
            initial_predicted_cost,
            final_predicted_cost,
            cost_per_step: _,
            evaluation_points: _,
            max_constraint_residual,
            gains,
            timing: _,
        } = r;
        let trajectory = taco_proto::polynomial_from_pb(trajectory, "trajectory")
            .map_err(GainLoopError::BadReply)?;
        let gains = taco_proto::gains_from_pb(gains.and_then(|g| g.gains), "gains.gains")
            .map_err(GainLoopError::BadReply)?;
        Ok(AdaptAnswer {
            trajectory,
            gains,
            initial_predicted_cost,
            final_predicted_cost,
            max_constraint_residual,
        })
    }
}

/// [`endpoint`] with TLS where `security` has roots: then the URL must be `https://`, and an
/// `https://` URL needs roots.
pub fn secure_endpoint(
    url: &str,
    connect_timeout: Duration,
    security: &ClientSecurity,
) -> Result<Endpoint, GainLoopError> {
    let ep = endpoint(url, connect_timeout)?;
    let https = ep.uri().scheme_str() == Some("https");
    let bad = |reason: &str| GainLoopError::BadUrl {
        url: url.to_string(),
        reason: reason.to_string(),
    };
    match (&security.tls_ca_pem, https) {
        (None, false) => Ok(ep),
        (None, true) => Err(bad(
            "https:// needs the server's root certificate (--tls-ca)",
        )),
        (Some(_), false) => Err(bad("--tls-ca needs an https:// URL")),
        (Some(pem), true) => {
            let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            if let Some(host) = ep.uri().host() {
                tls = tls.domain_name(host.trim_start_matches('[').trim_end_matches(']'));
            }
            ep.tls_config(tls).map_err(|e| GainLoopError::BadUrl {
                url: url.to_string(),
                reason: format!("TLS: {e}"),
            })
        }
    }
}

/// An endpoint for `url` with the client's transport settings.
pub fn endpoint(url: &str, connect_timeout: Duration) -> Result<Endpoint, GainLoopError> {
    let url = normalize_url(url);
    Ok(Endpoint::from_shared(url.clone())
        .map_err(|e| {
            // tonic's error says only "transport error"; the reason is its source.
            let reason = match std::error::Error::source(&e) {
                Some(s) => format!("{e}: {s}"),
                None => e.to_string(),
            };
            GainLoopError::BadUrl { url, reason }
        })?
        .connect_timeout(connect_timeout)
        .tcp_nodelay(true))
}

impl GrpcTuner {
    fn authorize<T>(&self, req: &mut tonic::Request<T>) {
        if let Some(v) = &self.authorization {
            req.metadata_mut().insert("authorization", v.clone());
        }
    }
}

/// The service name the server's grpc.health.v1 reports for the tuner.
pub const TUNER_SERVICE: &str = "taco.v1.GainTuner";

impl GrpcTuner {
    /// grpc.health.v1 Check of the tuner service: whether the server says SERVING within
    /// `timeout` (a draining server says NOT_SERVING; a dead one does not answer).
    pub async fn is_serving(&self, timeout: Duration) -> bool {
        use tonic_health::pb::health_check_response::ServingStatus;
        let mut client = tonic_health::pb::health_client::HealthClient::new(self.channel.clone());
        let mut req = tonic::Request::new(tonic_health::pb::HealthCheckRequest {
            service: TUNER_SERVICE.to_string(),
        });
        req.set_timeout(timeout);
        match tokio::time::timeout(timeout, client.check(req)).await {
            Ok(Ok(r)) => r.into_inner().status == ServingStatus::Serving as i32,
            _ => false,
        }
    }
}

/// The one choice of a one-vehicle OptimizeGains reply, in domain terms (a malformed reply is
/// [`Failure::Rejected`]).
pub fn reply_from_pb(r: pb::OptimizeGainsResponse) -> Result<TuneReply, TuneError> {
    let compute = r.timing.map_or(0.0, |t| t.compute_ms);
    let choice = match &r.choices[..] {
        [c] => c,
        other => {
            return Err(TuneError::new(
                Failure::Rejected,
                format!("expected 1 choice, got {}", other.len()),
            ));
        }
    };
    let gains = taco_proto::gains_from_pb(choice.gains, "choices[0].gains")
        .map_err(|e| TuneError::new(Failure::Rejected, e.to_string()))?;
    Ok(TuneReply {
        gains,
        predicted_cost: choice.predicted_cost,
        server_compute_ms: compute,
    })
}

/// A failed call as the scheduler sees it, with the time it took.
pub fn tune_error(e: &CallError, elapsed: Duration) -> TuneError {
    TuneError::new(
        classify(e.code()),
        format!("{e} (after {:.1} ms)", elapsed.as_secs_f64() * 1e3),
    )
}

impl Tuner for GrpcTuner {
    async fn tune(&self, request: TuneRequest) -> Result<TuneReply, TuneError> {
        let t0 = Instant::now();
        let q = query_to_pb(
            &request.vehicle_id,
            &request.snapshot,
            request.current_gains,
            request.airframe,
        );
        let r = self
            .optimize(vec![q], request.timeout)
            .await
            .map_err(|e| tune_error(&e, t0.elapsed()))?;
        reply_from_pb(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_core::FieldError;

    #[test]
    fn loopback_targets() {
        for u in [
            "127.0.0.1:50051",
            "http://127.0.0.1:1",
            "http://127.1.2.3:80",
            "http://[::1]:50051",
            "localhost:50051",
            "http://LOCALHOST:1",
        ] {
            assert!(is_loopback(u).unwrap(), "{u}");
        }
        for u in [
            "10.0.0.1:50051",
            "http://example.com:80",
            "http://[2001:db8::1]:1",
        ] {
            assert!(!is_loopback(u).unwrap(), "{u}");
            let e = check_target(u, false).unwrap_err();
            assert!(
                matches!(&e, GainLoopError::NotLoopback { url } if url == u),
                "{e:?}"
            );
            assert!(e.to_string().contains("--allow-remote"), "{e}");
            assert!(check_target(u, true).is_ok());
        }
        for bad in ["http://", "http://a b:1"] {
            let e = is_loopback(bad).unwrap_err();
            assert!(
                matches!(&e, GainLoopError::BadUrl { url, .. } if url == bad),
                "{e:?}"
            );
            // A target that is not a URL is refused even with --allow-remote.
            assert!(check_target(bad, true).is_err());
        }
    }

    #[test]
    fn endpoints_refuse_what_is_not_a_url() {
        assert!(endpoint("127.0.0.1:50051", Duration::from_secs(1)).is_ok());
        let e = endpoint("http://a b:1", Duration::from_secs(1)).unwrap_err();
        let GainLoopError::BadUrl { url, reason } = &e else {
            panic!("{e:?}");
        };
        assert_eq!(url, "http://a b:1");
        assert!(reason.contains("invalid"), "{reason}");
    }

    #[test]
    fn call_errors_keep_their_status() {
        let e = GainLoopError::from(CallError::Status(tonic::Status::unavailable("down")));
        assert_eq!(e.to_string(), "Unavailable: down");
        assert!(matches!(&e, GainLoopError::Call(c) if c.code() == tonic::Code::Unavailable));
        let e = GainLoopError::from(CallError::Timeout);
        assert_eq!(e.to_string(), "no reply before the deadline");
        let e = GainLoopError::BadReply(FieldError::new("gains.gains", "required"));
        assert_eq!(e.to_string(), "reply: gains.gains: required");
    }

    #[test]
    fn adapt_without_a_server_is_a_call_error() {
        use taco_sim::params::VehicleParams;
        use taco_sim::traj::MinSnap;
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        // Nothing listens on port 1: the connection is refused (UNAVAILABLE), or at worst the
        // deadline passes.
        let tuner = {
            let _guard = rt.enter();
            GrpcTuner::connect_lazy("127.0.0.1:1", Duration::from_millis(200)).unwrap()
        };
        let ms = MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], 0.5).unwrap();
        let call = AdaptCall {
            trajectory: ms.into(),
            state: VehicleState::hover_at(&VehicleParams::crazyflie(), [0.0, 0.0, 1.0]),
            gains: Gains::NOMINAL,
            steps: 0,
            optimize_gains: false,
            seed: None,
        };
        let e = rt
            .block_on(tuner.adapt(&call, Duration::from_secs(2)))
            .unwrap_err();
        assert!(
            matches!(
                &e,
                GainLoopError::Call(c)
                    if matches!(c.code(), tonic::Code::Unavailable | tonic::Code::DeadlineExceeded)
            ),
            "{e:?}"
        );
    }

    #[test]
    fn security_files_and_urls() {
        let dir = std::env::temp_dir().join(format!("taco-gl-sec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (tok, empty) = (dir.join("tok"), dir.join("empty"));
        std::fs::write(&tok, "  abc  \nignored\n").unwrap();
        std::fs::write(&empty, "\n").unwrap();
        let s = ClientSecurity::from_files(None, Some(&tok)).unwrap();
        assert_eq!(s.token.as_deref(), Some("abc"));
        let e = ClientSecurity::from_files(None, Some(&empty)).unwrap_err();
        assert!(e.to_string().starts_with("token_file: "), "{e}");
        let e = ClientSecurity::from_files(Some(&dir.join("nope.pem")), None).unwrap_err();
        assert!(matches!(e, GainLoopError::Read { .. }), "{e:?}");
        let bad = ClientSecurity {
            token: Some("a\nb".into()),
            ..Default::default()
        };
        assert!(bad.header().is_err());
        let t = Duration::from_secs(1);
        let tls = ClientSecurity {
            tls_ca_pem: Some(b"not checked until the handshake".to_vec()),
            token: None,
        };
        assert!(secure_endpoint("http://127.0.0.1:1", t, &tls).is_err());
        assert!(secure_endpoint("https://localhost:1", t, &ClientSecurity::default()).is_err());
        assert!(secure_endpoint("http://127.0.0.1:1", t, &ClientSecurity::default()).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn codes_map_to_failures() {
        assert_eq!(classify(tonic::Code::Unavailable), Failure::Unreachable);
        assert_eq!(
            classify(tonic::Code::ResourceExhausted),
            Failure::Overloaded
        );
        assert_eq!(classify(tonic::Code::DeadlineExceeded), Failure::Timeout);
        assert_eq!(classify(tonic::Code::InvalidArgument), Failure::Rejected);
        assert_eq!(classify(tonic::Code::Internal), Failure::Rejected);
    }

    #[test]
    fn queries_convert_back_through_the_proto_crate() {
        let s = Snapshot {
            pos_world_m: [1.0, 2.0, 3.0],
            vel_world_m_s: [0.1, 0.2, 0.3],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            omega_body_rad_s: [0.01, 0.02, 0.03],
            lookahead_m: std::array::from_fn(|k| [k as f64 * 0.01, 0.0, -0.5]),
        };
        let q = taco_proto::vehicle_query_from_pb(query_to_pb("cf7", &s, None, None)).unwrap();
        assert_eq!(q.vehicle_id, "cf7");
        assert_eq!(q.obs.vel_world_m_s, s.vel_world_m_s);
        assert_eq!(q.obs.pos_world_m, Some(s.pos_world_m));
        assert_eq!(q.lookahead, s.lookahead_m);
    }
}
