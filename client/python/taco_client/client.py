"""``TacoClient``: a thin synchronous wrapper of the taco.v1.GainTuner channel.

Methods take the request's parts (messages or anything ``taco_client.messages`` turns into
them) or a ready-made request message, and return the response messages of
``taco_client.pb`` unchanged. Errors are ``grpc.RpcError`` (``e.code()``, ``e.details()``);
invalid arguments come back as ``INVALID_ARGUMENT`` with a message that starts with the
offending field, e.g. ``vehicles[0].state.velocity_world_m_s.y: …``.
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2

from . import messages as m
from ._stubs import pb, pb_grpc

# The server offers reflection v1; grpcio-reflection ships only v1alpha's messages, which are the
# same on the wire, so they are used under v1's method path.
_REFLECTION_V1 = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"

TUNER_SERVICE = "taco.v1.GainTuner"

# Client-side balancing over replicas, done by gRPC's C core: round robin over the addresses
# whose grpc.health.v1 status of the tuner service is SERVING (a draining or dead replica leaves
# the rotation, a restarted one rejoins), and a call that finds its replica gone (UNAVAILABLE)
# is retried on another one.
BALANCED_SERVICE_CONFIG = {
    "loadBalancingConfig": [{"round_robin": {}}],
    "healthCheckConfig": {"serviceName": TUNER_SERVICE},
    "methodConfig": [
        {
            "name": [{"service": TUNER_SERVICE}],
            "retryPolicy": {
                "maxAttempts": 3,
                "initialBackoff": "0.01s",
                "maxBackoff": "0.1s",
                "backoffMultiplier": 2,
                "retryableStatusCodes": ["UNAVAILABLE"],
            },
        }
    ],
}


def _host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise ValueError(f"replica address {address!r}: expected HOST:PORT")
    return host.strip("[]"), int(port)


def balanced_target(addresses: Sequence[str]) -> str:
    """The gRPC target for several ``HOST:PORT`` replicas: ``ipv4:a:p,b:q`` (or ``ipv6:``), the
    host names resolved now (all replicas must be of one address family)."""
    resolved = []
    for a in addresses:
        host, port = _host_port(a)
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            try:
                infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
            except socket.gaierror as e:
                raise ValueError(f"replica address {a!r}: cannot resolve {host!r}: {e}") from e
            ip = ipaddress.ip_address(infos[0][4][0])
        resolved.append((ip, port))
    versions = {ip.version for ip, _ in resolved}
    if len(versions) != 1:
        raise ValueError(f"replicas {list(addresses)!r} mix IPv4 and IPv6 addresses")
    if versions == {4}:
        return "ipv4:" + ",".join(f"{ip}:{port}" for ip, port in resolved)
    return "ipv6:" + ",".join(f"[{ip}]:{port}" for ip, port in resolved)


class TacoClient:
    """A client of one taco server, or of several replicas.

    ``address``: ``host:port``; several replicas as a list or a comma-separated string
    (``"10.0.0.5:50051,10.0.0.6:50051"``), or a ``dns:///name:port`` target whose name resolves
    to every replica (a Kubernetes headless Service). With several replicas (or ``dns:``) the
    channel balances round robin over the healthy ones and retries a call whose replica is gone
    (``BALANCED_SERVICE_CONFIG``); with TLS the certificate is checked against the first host
    name unless ``options`` sets ``grpc.ssl_target_name_override``. ``token``: sent as ``authorization: Bearer <token>`` metadata on
    every call. ``tls_root_cert``: PEM bytes or a path to a PEM file of the root certificate(s)
    to trust, or ``True`` for the system's roots; None (default) → plaintext. ``timeout``: the
    default deadline of every call in seconds (None: none). Use as a context manager or call
    ``close()``.
    """

    def __init__(
        self,
        address: str | Sequence[str],
        token: str | None = None,
        tls_root_cert: bytes | str | os.PathLike[str] | bool | None = None,
        *,
        timeout: float | None = None,
        options: list[tuple[str, Any]] | None = None,
    ) -> None:
        if isinstance(address, str):
            replicas = [a.strip() for a in address.split(",") if a.strip()]
        else:
            replicas = [a.strip() for a in address]
        if not replicas:
            raise ValueError("address: at least one HOST:PORT is required")
        self.address = ",".join(replicas)
        self.timeout = timeout
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        options = list(options or [])
        if len(replicas) > 1 or replicas[0].startswith("dns:"):
            target = replicas[0] if len(replicas) == 1 else balanced_target(replicas)
            if len(replicas) > 1:
                # The target's text would be the :authority, and a comma-separated list is not a
                # valid one (the server resets such streams); name the first replica instead.
                options.append(("grpc.default_authority", replicas[0]))
            options.append(("grpc.service_config", json.dumps(BALANCED_SERVICE_CONFIG)))
            options.append(("grpc.enable_retries", 1))
            # Reconnect to a restarted replica within about a second (gRPC's default backoff
            # grows to two minutes).
            options.append(("grpc.initial_reconnect_backoff_ms", 100))
            options.append(("grpc.min_reconnect_backoff_ms", 100))
            options.append(("grpc.max_reconnect_backoff_ms", 1000))
            if len(replicas) > 1 and tls_root_cert not in (None, False):
                keys = {k for k, _ in options}
                if "grpc.ssl_target_name_override" not in keys:
                    options.append(("grpc.ssl_target_name_override", _host_port(replicas[0])[0]))
        else:
            target = replicas[0]
        if tls_root_cert is None or tls_root_cert is False:
            self._channel = grpc.insecure_channel(target, options=options)
        else:
            if tls_root_cert is True:
                roots = None
            elif isinstance(tls_root_cert, bytes):
                roots = tls_root_cert
            else:
                with open(tls_root_cert, "rb") as f:
                    roots = f.read()
            creds = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(target, creds, options=options)
        self.stub = pb_grpc.GainTunerStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)
        self._reflection = self._channel.stream_stream(
            _REFLECTION_V1,
            request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
            response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
        )

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def channel(self) -> grpc.Channel:
        return self._channel

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Blocks until the channel is connected; ``grpc.FutureTimeoutError`` after ``timeout``."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> TacoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _kw(self, timeout: float | None) -> dict[str, Any]:
        return {
            "metadata": self._metadata,
            "timeout": self.timeout if timeout is None else timeout,
        }

    # -- taco.v1.GainTuner -------------------------------------------------------------------

    def model_info(self, *, timeout: float | None = None) -> pb.ModelInfo:
        """GetModelInfo: version, input layout, gain bounds, default weights and budget, limits."""
        return self.stub.GetModelInfo(pb.GetModelInfoRequest(), **self._kw(timeout))

    def optimize_gains(
        self,
        vehicles: pb.OptimizeGainsRequest | pb.VehicleQuery | Iterable[pb.VehicleQuery],
        *,
        budget: Any = None,
        seed: int | None = None,
        timeout: float | None = None,
    ) -> pb.OptimizeGainsResponse:
        """OptimizeGains for one VehicleQuery or several (see ``messages.vehicle_query``).

        ``budget``: a SearchBudget or a dict of ``messages.search_budget``'s arguments; None →
        the server's defaults. ``seed``: same seed and inputs → same gains. The choices come
        in request order.
        """
        if isinstance(vehicles, pb.OptimizeGainsRequest):
            request = vehicles
        else:
            if isinstance(vehicles, pb.VehicleQuery):
                vehicles = [vehicles]
            request = pb.OptimizeGainsRequest(vehicles=list(vehicles))
            if budget is not None:
                request.budget.CopyFrom(m._budget(budget))
            if seed is not None:
                request.seed = seed
        return self.stub.OptimizeGains(request, **self._kw(timeout))

    def predict_performance(
        self,
        rows: pb.PredictPerformanceRequest | pb.PredictionRow | Iterable[pb.PredictionRow],
        *,
        timeout: float | None = None,
    ) -> pb.PredictPerformanceResponse:
        """PredictPerformance: the predictor's 8 measures for each row
        (``messages.prediction_row``), in row order."""
        if isinstance(rows, pb.PredictPerformanceRequest):
            request = rows
        else:
            if isinstance(rows, pb.PredictionRow):
                rows = [rows]
            request = pb.PredictPerformanceRequest(rows=list(rows))
        return self.stub.PredictPerformance(request, **self._kw(timeout))

    def adapt_trajectory(
        self,
        trajectory: Any,
        state: Any = None,
        gains: Any = None,
        *,
        start_time_s: float = 0.0,
        weights: Any = None,
        steps: int = 0,
        step_size: float = 0.0,
        max_step_m: float = 0.0,
        eval_period_s: float = 0.0,
        optimize_gains: bool = False,
        budget: Any = None,
        seed: int | None = None,
        timeout: float | None = None,
    ) -> pb.AdaptTrajectoryResponse:
        """AdaptTrajectory: reshapes a degree-7 piecewise polynomial (a PiecewisePolynomial or
        pieces for ``messages.piecewise_polynomial``) by gradient steps on the predicted cost,
        keeping its waypoints, end conditions and C⁴ continuity. ``state`` is the vehicle's at
        trajectory time ``start_time_s`` (its position is required); ``gains`` the gains flown.
        Zero ``steps`` / ``step_size`` / ``max_step_m`` / ``eval_period_s`` take the server's
        defaults (20, 0.05, 0.05 m, 0.5 s). Or pass an AdaptTrajectoryRequest as ``trajectory``.
        """
        if isinstance(trajectory, pb.AdaptTrajectoryRequest):
            request = trajectory
        else:
            if state is None or gains is None:
                raise ValueError("adapt_trajectory needs state and gains")
            request = pb.AdaptTrajectoryRequest(
                trajectory=m.piecewise_polynomial(trajectory),
                state=m._state(state),
                start_time_s=start_time_s,
                gains=m.gains(gains),
                steps=steps,
                step_size=step_size,
                max_step_m=max_step_m,
                eval_period_s=eval_period_s,
                optimize_gains=optimize_gains,
            )
            if weights is not None:
                request.weights.CopyFrom(m.cost_weights(weights))
            if budget is not None:
                request.budget.CopyFrom(m._budget(budget))
            if seed is not None:
                request.seed = seed
        return self.stub.AdaptTrajectory(request, **self._kw(timeout))

    def tune_stream(
        self, requests: Iterable[pb.TuneStreamRequest], *, timeout: float | None = None
    ) -> Iterator[pb.TuneStreamResponse]:
        """TuneStream: sends the TuneStreamRequests (``messages.tune_request``) of ``requests``,
        an iterable or generator consumed in a background thread, and returns the iterator of
        answers, one per request in request order. A malformed message gets an answer with
        ``error`` set (``code``, ``field``, ``message``) and the stream goes on. The returned
        object is also a ``grpc.Call``: ``cancel()`` ends the stream."""
        return self.stub.TuneStream(iter(requests), **self._kw(timeout))

    # -- grpc.health.v1 and reflection -------------------------------------------------------

    def health(self, service: str = "", *, timeout: float | None = None) -> str:
        """grpc.health.v1 Check: the status name (``"SERVING"``, ``"NOT_SERVING"``, …) of
        ``service`` (``""``: the server; ``"taco.v1.GainTuner"``: the tuner)."""
        r = self._health.Check(health_pb2.HealthCheckRequest(service=service), **self._kw(timeout))
        return health_pb2.HealthCheckResponse.ServingStatus.Name(r.status)

    def list_services(self, *, timeout: float | None = None) -> list[str]:
        """The services the server lists through reflection v1."""
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        call = self._reflection(iter([request]), **self._kw(timeout))
        try:
            r = next(call, None)
        finally:
            call.cancel()
        if r is None:
            raise RuntimeError("reflection: no answer")
        if r.HasField("error_response"):
            raise RuntimeError(f"reflection: {r.error_response.error_message}")
        return [s.name for s in r.list_services_response.service]
