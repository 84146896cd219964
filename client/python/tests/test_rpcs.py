"""Every RPC of the real taco-server (models/full.json) through taco_client."""

from __future__ import annotations

import math
import queue
from math import comb, factorial

import grpc
import pytest

from conftest import Server
from taco_client import (
    AIRFRAME_NAMES,
    GAIN_NAMES,
    LOOKAHEAD_POINTS,
    MEASURE_NAMES,
    TacoClient,
    gains_to_list,
    lookahead,
    measures_to_list,
    pb,
    piecewise_polynomial,
    prediction_row,
    search_budget,
    state,
    tune_request,
    vehicle_query,
)

SMALL_BUDGET = search_budget(
    uniform_samples=64, perturbations=32, iterations=2, perturbation_std=0.05, mode="full"
)
CUSTOM_WEIGHTS = [2.0, 0.0, 0.5, 0.0, 0.0, 0.1, 0.0, 3.0]


def close(a: float, b: float, rel: float) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b), 1.0)


def hover_state(position=(0.0, 0.0, 1.0), velocity=(0.1, 0.0, 0.0)):
    return state(velocity=velocity, attitude=(0, 0, 0, 1), body_rates=(0, 0, 0), position=position)


def line_lookahead(offset_m: float = 0.0, speed_m_s: float = 1.0):
    """τ̄ of a reference moving along x at ``speed_m_s``, starting ``offset_m`` ahead."""
    return [[offset_m + speed_m_s * 0.05 * k, 0.0, 0.0] for k in range(LOOKAHEAD_POINTS)]


def line_trajectory():
    """x(t) = 0.5 t, z = 1: one 4 s piece."""
    return [(4.0, [0, 0.5, 0, 0, 0, 0, 0, 0], [0] * 8, [1, 0, 0, 0, 0, 0, 0, 0])]


def query(vehicle_id: str, offset_m: float = 0.0, weights=None):
    return vehicle_query(
        vehicle_id, hover_state(), lookahead=line_lookahead(offset_m), weights=weights
    )


def dot(w, c) -> float:
    return sum(a * b for a, b in zip(w, c, strict=True))


def assert_in_bounds(info, g, what: str) -> None:
    for name, v, b in zip(GAIN_NAMES, gains_to_list(g), info.gain_bounds, strict=True):
        assert b.min <= v <= b.max, f"{what}: {name} = {v} outside [{b.min}, {b.max}]"


def mid_gains(info) -> list[float]:
    return [(b.min + b.max) / 2 for b in info.gain_bounds]


def three_vehicles():
    return [
        query("cf1", 0.1),
        vehicle_query(
            "traj", hover_state(position=(0.0, 0.0, 1.0)), trajectory=line_trajectory(), time_s=1.0
        ),
        query("weighted", 0.3, weights=CUSTOM_WEIGHTS),
    ]


# -- GetModelInfo ------------------------------------------------------------------------------


def test_model_info(info):
    assert info.name == "full"
    assert info.version
    assert len(info.input_layout) == 81
    assert list(info.output_names) == list(MEASURE_NAMES)
    assert len(info.output_units) == 8
    assert [b.name for b in info.gain_bounds] == list(GAIN_NAMES)
    assert all(0 <= b.min < b.max for b in info.gain_bounds)
    assert len(info.default_weights.values) == 8
    assert info.horizon_steps == 100
    assert close(info.dt_s, 0.01, 1e-12)
    assert info.lookahead_points == LOOKAHEAD_POINTS
    assert close(info.lookahead_dt_s, 0.05, 1e-12)
    b = info.default_budget
    # The shipped model ships a gain proposal, so the server's default (--mode auto) is the
    # proposal search: no uniform samples, N_r perturbations per refinement round.
    assert b.mode == pb.SEARCH_MODE_PROPOSAL
    assert b.uniform_samples == 0 and b.perturbations > 0 and b.iterations > 0
    assert 0 < b.perturbation_std <= 1
    assert info.max_vehicles_per_request >= 3
    # The shipped Full model's horizon guard: a longer horizon, a non-negative weight.
    g = info.guard
    assert g.model == "full_guard.json"
    assert g.horizon_steps > info.horizon_steps and g.weight >= 0


# -- OptimizeGains -----------------------------------------------------------------------------


def test_optimize_one_vehicle(client, info):
    out = client.optimize_gains(query("cf1"), budget=SMALL_BUDGET, seed=7)
    assert len(out.choices) == 1
    c = out.choices[0]
    assert c.vehicle_id == "cf1"
    assert_in_bounds(info, c.gains, "cf1")
    m = measures_to_list(c.predicted)
    assert all(math.isfinite(v) for v in m)
    assert close(c.predicted_cost, dot(info.default_weights.values, m), 1e-9)
    t = out.timing
    assert t.rows_evaluated == 64 + 2 * (64 + 32)  # a uniform round + 2 refinement iterations
    # The shipped model's horizon guard scores the same rows (one more pass per round).
    assert info.HasField("guard")
    assert t.guard_rows_evaluated == t.rows_evaluated
    assert c.HasField("guard_cost") and math.isfinite(c.guard_cost)
    if t.coalesced_requests <= 1:  # ran alone: its own forward passes
        assert t.forward_passes == 3 * 2
    assert t.compute_ms > 0 and t.queue_ms >= 0


def test_optimize_several_vehicles(client, info):
    out = client.optimize_gains(three_vehicles(), budget=SMALL_BUDGET, seed=42)
    assert [c.vehicle_id for c in out.choices] == ["cf1", "traj", "weighted"]
    weights = [info.default_weights.values, info.default_weights.values, CUSTOM_WEIGHTS]
    for c, w in zip(out.choices, weights, strict=True):
        assert_in_bounds(info, c.gains, c.vehicle_id)
        assert close(c.predicted_cost, dot(w, measures_to_list(c.predicted)), 1e-9), c.vehicle_id
    # A vehicle's result does not depend on the others in the request.
    alone = client.optimize_gains(three_vehicles()[:1], budget=SMALL_BUDGET, seed=42)
    assert alone.choices[0] == out.choices[0]


def test_optimize_is_deterministic_for_a_seed(client):
    a = client.optimize_gains(three_vehicles(), budget=SMALL_BUDGET, seed=1234)
    b = client.optimize_gains(three_vehicles(), budget=SMALL_BUDGET, seed=1234)
    assert list(a.choices) == list(b.choices)
    other = client.optimize_gains(three_vehicles(), budget=SMALL_BUDGET, seed=1235)
    assert other.choices[0].gains != a.choices[0].gains
    # A ready-made request goes through unchanged.
    req = pb.OptimizeGainsRequest(vehicles=three_vehicles(), budget=SMALL_BUDGET, seed=1234)
    assert list(client.optimize_gains(req).choices) == list(a.choices)


# -- PredictPerformance ------------------------------------------------------------------------


def test_predict_matches_optimize(client, info):
    np = pytest.importorskip("numpy")
    out = client.optimize_gains(query("cf1", 0.1), budget=SMALL_BUDGET, seed=3)
    chosen = out.choices[0]
    # numpy inputs: an 8-vector of gains and a 21 × 3 lookahead.
    look = np.array(line_lookahead(0.1))
    rows = [
        prediction_row(np.array(gains_to_list(chosen.gains)), hover_state(), lookahead=look),
        prediction_row(mid_gains(info), hover_state(), lookahead=line_lookahead(0.0)),
        prediction_row(
            dict(zip(GAIN_NAMES, mid_gains(info), strict=True)),
            hover_state(),
            lookahead=line_lookahead(0.5),
        ),
    ]
    p = client.predict_performance(rows)
    assert len(p.measures) == 3
    assert p.timing.rows_evaluated == 3 and p.timing.forward_passes >= 1
    for a, b in zip(
        measures_to_list(p.measures[0]), measures_to_list(chosen.predicted), strict=True
    ):
        assert close(a, b, 1e-4), f"PredictPerformance {a} vs OptimizeGains {b}"
    assert all(math.isfinite(v) for m in p.measures for v in measures_to_list(m))
    assert p.measures[1] != p.measures[2], "the reference must matter"


# -- validation --------------------------------------------------------------------------------


def assert_invalid(call, field: str, contains: str) -> None:
    with pytest.raises(grpc.RpcError) as e:
        call()
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
    msg = e.value.details()
    assert msg.startswith(f"{field}: ") and contains in msg, (
        f"expected `{field}: …{contains}…`, got {msg!r}"
    )


def test_invalid_arguments_name_the_field(client, info):
    nan = vehicle_query(
        "nan", hover_state(velocity=(0.0, float("nan"), 0.0)), lookahead=line_lookahead()
    )
    assert_invalid(
        lambda: client.optimize_gains([nan], budget=SMALL_BUDGET),
        "vehicles[0].state.velocity_world_m_s.y",
        "finite",
    )
    short = query("short")
    del short.lookahead.relative_position_m[-1]  # 20 points
    assert_invalid(
        lambda: client.optimize_gains([query("ok"), short], budget=SMALL_BUDGET),
        "vehicles[1].lookahead.relative_position_m",
        "21",
    )
    bad = prediction_row(mid_gains(info), hover_state(), lookahead=line_lookahead())
    bad.gains.kp_x = -1.0
    assert_invalid(lambda: client.predict_performance([bad]), "rows[0].gains.kp_x", "")
    # An airframe the model does not serve (models/full.json: the Crazyflie 2.0 only), an
    # unknown preset.
    heavy = vehicle_query("hb", hover_state(), lookahead=line_lookahead(), airframe="hummingbird")
    assert_invalid(
        lambda: client.optimize_gains([heavy], budget=SMALL_BUDGET),
        "vehicles[0].airframe.mass_kg",
        "outside",
    )
    odd = vehicle_query("x", hover_state(), lookahead=line_lookahead(), airframe="typhoon")
    assert_invalid(
        lambda: client.optimize_gains([odd], budget=SMALL_BUDGET),
        "vehicles[0].airframe_preset",
        "unknown",
    )
    cf = dict(zip(AIRFRAME_NAMES, [0.03, 1.43e-5, 1.43e-5, 2.89e-5, 0.043, 2.3e-8, 7.8e-10,
                                   1.02506e-6, 7.553e-7, 0, 0, 0, 0, 0.005, 2500.0]))
    ok = vehicle_query("cf", hover_state(), lookahead=line_lookahead(), airframe=cf)
    assert len(client.optimize_gains([ok], budget=SMALL_BUDGET).choices) == 1
    assert [a for a in info.airframes.presets] == ["crazyflie"]
    with pytest.raises(ValueError, match="missing"):
        vehicle_query("x", hover_state(), lookahead=line_lookahead(), airframe={"mass_kg": 1})
    # The client-side builders check shapes before anything is sent.
    with pytest.raises(ValueError, match="21"):
        lookahead(line_lookahead()[:20])
    with pytest.raises(ValueError, match="8"):
        prediction_row([1.0] * 7, hover_state(), lookahead=line_lookahead())
    # Still serving.
    assert len(client.optimize_gains(query("ok"), budget=SMALL_BUDGET).choices) == 1


# -- AdaptTrajectory ---------------------------------------------------------------------------

DURATIONS = (1.5, 1.0, 2.0)
# A smooth curve as global polynomials of t (ascending powers, 8 coefficients), cut into pieces.
CURVE = {
    "x": [0.0, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "y": [0.0, 0.0, 0.3, -0.08, 0.005, 0.0, 0.0, 0.0],
    "z": [1.0, 0.1, -0.01, 0.0, 0.0, 0.0, 0.0, 0.0],
    "yaw": [0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
}


def shift(c, t0):
    """Coefficients of p(t0 + s) in s, for p with ascending coefficients ``c``."""
    return [sum(c[i] * comb(i, j) * t0 ** (i - j) for i in range(j, len(c))) for j in range(len(c))]


def deriv(c, s, k):
    """The k-th derivative at s of the polynomial with ascending coefficients ``c``."""
    return sum(c[i] * factorial(i) / factorial(i - k) * s ** (i - k) for i in range(k, len(c)))


def three_piece_trajectory():
    pieces, t0 = [], 0.0
    for d in DURATIONS:
        pieces.append({"duration_s": d, **{a: shift(c, t0) for a, c in CURVE.items()}})
        t0 += d
    return piecewise_polynomial(pieces)


def check_constraints(tin, tout):
    """MinSnap's constraints of the input hold on the output: the waypoints, C⁴ continuity at
    interior boundaries, the velocity / acceleration / jerk at both ends."""
    n = len(tin.pieces)
    for axis in ("x", "y", "z"):
        cin = [list(getattr(p, axis)) for p in tin.pieces]
        cout = [list(getattr(p, axis)) for p in tout.pieces]
        for k, p in enumerate(tin.pieces):
            for s in (0.0, p.duration_s):
                a, b = deriv(cout[k], s, 0), deriv(cin[k], s, 0)
                assert abs(a - b) <= 1e-9 * max(1.0, abs(b)), (
                    f"waypoint {axis} piece {k} s={s}: {a} vs {b}"
                )
        for k in range(n - 1):
            T = tin.pieces[k].duration_s
            for order in range(1, 5):
                # Continuity only: the values themselves are free (null-space directions).
                left, right = deriv(cout[k], T, order), deriv(cout[k + 1], 0.0, order)
                tol = 1e-8 * max(1.0, abs(left), abs(right))
                assert abs(left - right) <= tol, (
                    f"C{order} {axis} at boundary {k + 1}: {left} vs {right}"
                )
        for k, s in ((0, 0.0), (n - 1, tin.pieces[-1].duration_s)):
            for order in range(1, 4):
                a, b = deriv(cout[k], s, order), deriv(cin[k], s, order)
                assert abs(a - b) <= 1e-8 * max(1.0, abs(b)), (
                    f"end {axis} d{order} piece {k}: {a} vs {b}"
                )


def test_adapt_trajectory(client, info):
    assert info.supports_adaptation
    traj = three_piece_trajectory()
    p0 = [
        deriv(traj.pieces[0].x, 0, 0),
        deriv(traj.pieces[0].y, 0, 0),
        deriv(traj.pieces[0].z, 0, 0),
    ]
    v0 = [
        deriv(traj.pieces[0].x, 0, 1),
        deriv(traj.pieces[0].y, 0, 1),
        deriv(traj.pieces[0].z, 0, 1),
    ]
    s0 = state(velocity=v0, position=p0)
    g = mid_gains(info)
    steps = 10
    out = client.adapt_trajectory(traj, s0, g, start_time_s=0.0, steps=steps)
    assert [p.duration_s for p in out.trajectory.pieces] == list(DURATIONS)
    for pin, pout in zip(traj.pieces, out.trajectory.pieces, strict=True):
        for axis in ("x", "y", "z", "yaw"):
            assert len(getattr(pout, axis)) == 8
        assert list(pout.yaw) == list(pin.yaw)
    check_constraints(traj, out.trajectory)
    assert out.max_constraint_residual <= 1e-9
    assert out.evaluation_points >= 2
    assert len(out.cost_per_step) == steps
    assert close(out.cost_per_step[0], out.initial_predicted_cost, 1e-9)
    assert math.isfinite(out.initial_predicted_cost) and math.isfinite(out.final_predicted_cost)
    assert out.final_predicted_cost <= out.initial_predicted_cost + 1e-9 * abs(
        out.initial_predicted_cost
    )
    if out.final_predicted_cost < out.initial_predicted_cost:
        assert out.trajectory != traj, "a lower cost with the same trajectory"
    assert gains_to_list(out.gains.gains) == g  # optimize_gains off: the request's gains

    # Re-picking the gains on the adapted trajectory.
    again = client.adapt_trajectory(
        traj, s0, g, steps=2, optimize_gains=True, budget=SMALL_BUDGET, seed=5
    )
    assert_in_bounds(info, again.gains.gains, "adapt + optimize_gains")
    assert math.isfinite(again.gains.predicted_cost)


# -- TuneStream --------------------------------------------------------------------------------


def test_tune_stream(client, info):
    malformed = query("cf1")
    del malformed.lookahead.relative_position_m[5:]  # 5 points instead of 21
    requests = [
        tune_request(100, query("cf1", 0.1), budget=SMALL_BUDGET, seed=1),
        tune_request(101, malformed, budget=SMALL_BUDGET, seed=1),
        tune_request(
            102,
            vehicle_query("cf1", hover_state(), trajectory=line_trajectory(), time_s=0.5),
            budget=SMALL_BUDGET,
            seed=2,
        ),
        tune_request(103, query("cf1", 0.2, weights=CUSTOM_WEIGHTS), budget=SMALL_BUDGET, seed=3),
        tune_request(104, query("cf1", 0.1), budget=SMALL_BUDGET, seed=1, deadline_ms=0),
        tune_request(105, query("cf1", 0.1), budget=SMALL_BUDGET, seed=1, deadline_ms=60_000),
    ]
    # Ground-station style: each message is sent only after the previous one was answered.
    outbox: queue.Queue = queue.Queue()

    def messages():
        while (r := outbox.get()) is not None:
            yield r

    call = client.tune_stream(messages(), timeout=120.0)
    answers = []
    try:
        for r in requests:
            outbox.put(r)
            answers.append(next(call))
        outbox.put(None)  # half-close: the server ends the stream
        assert next(call, None) is None
    finally:
        outbox.put(None)
        call.cancel()
    assert [a.sequence for a in answers] == [100, 101, 102, 103, 104, 105]
    assert [a.WhichOneof("result") for a in answers] == [
        "choice",
        "error",
        "choice",
        "choice",
        "error",
        "choice",
    ]
    assert (answers[4].error.code, answers[4].error.field) == ("INVALID_ARGUMENT", "deadline_ms")
    assert answers[5].choice == answers[0].choice  # a deadline it can keep changes nothing
    err = answers[1].error
    assert err.code == "INVALID_ARGUMENT", err
    assert "lookahead" in err.field, err
    assert err.message, err
    default = info.default_weights.values
    for a, w in ((answers[0], default), (answers[2], default), (answers[3], CUSTOM_WEIGHTS)):
        assert a.choice.vehicle_id == "cf1"
        assert_in_bounds(info, a.choice.gains, f"stream #{a.sequence}")
        assert close(a.choice.predicted_cost, dot(w, measures_to_list(a.choice.predicted)), 1e-9)


# -- health, reflection, metadata, shutdown ----------------------------------------------------


def test_health_serving(client):
    assert client.health() == "SERVING"
    assert client.health("taco.v1.GainTuner") == "SERVING"


def test_reflection_lists_services(client):
    services = client.list_services()
    assert "taco.v1.GainTuner" in services
    assert "grpc.health.v1.Health" in services


def test_bearer_token_is_sent(server):
    # Without a token check on the server any token is accepted; the call must go through.
    with TacoClient(server.address, token="test-token", timeout=30.0) as c:
        assert c.model_info().name == "full"


def test_sigterm_exits_zero():
    s = Server()
    with TacoClient(s.address, timeout=30.0) as c:
        assert c.health() == "SERVING"
        assert len(c.optimize_gains(query("x"), budget=SMALL_BUDGET).choices) == 1
    rc = s.stop()
    assert rc == 0, f"exit code {rc} after SIGTERM\n{s.log()}"
