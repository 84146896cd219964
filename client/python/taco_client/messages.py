"""Request builders: taco.v1 messages from plain lists, tuples, dicts or numpy arrays.

Every builder also accepts the message it builds and returns it unchanged. Conventions are
the proto's: SI units, world frame z up, quaternions world_from_body in x, y, z, w order, gains
in ``GAIN_NAMES`` order, performance measures in ``MEASURE_NAMES`` order. The builders check
shapes (3-vectors, 21 lookahead points, 8 gains / weights / coefficients) and raise ValueError;
values themselves (finiteness, bounds, unit quaternions) are the server's to check.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from ._stubs import pb

GAIN_NAMES = ("kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k_r", "k_omega")
MEASURE_NAMES = (
    "mean_abs_pos_err_x_m",
    "mean_abs_pos_err_y_m",
    "mean_abs_pos_err_z_m",
    "mean_vel_err_m_s",
    "mean_body_rate_rad_s",
    "mean_thrust_n",
    "mean_moment_nm",
    "terminal_pos_err_m",
)
#: taco_core::AIRFRAME_NAMES: the fields of taco.v1.Airframe, in order (the unit is the suffix).
AIRFRAME_NAMES = (
    "mass_kg",
    "ixx_kg_m2",
    "iyy_kg_m2",
    "izz_kg_m2",
    "arm_length_m",
    "k_eta_n_s2",
    "k_m_n_m_s2",
    "k_d_kg",
    "k_z_kg",
    "k_h_kg_m",
    "c_dx_n_s2_m2",
    "c_dy_n_s2_m2",
    "c_dz_n_s2_m2",
    "tau_m_s",
    "rotor_speed_max_rad_s",
)
LOOKAHEAD_POINTS = 21  # τ̄: t, t + 0.05 s, …, t + 1.0 s
COEFFICIENTS_PER_AXIS = 8  # degree-7 polynomial pieces

_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _floats(values: Iterable[Any], n: int, what: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{what}: expected {n} numbers, got {len(out)}")
    return out


def vec3(v: Any) -> pb.Vec3:
    """A Vec3 from ``(x, y, z)``."""
    if isinstance(v, pb.Vec3):
        return v
    x, y, z = _floats(v, 3, "vec3")
    return pb.Vec3(x=x, y=y, z=z)


def quaternion(q: Any) -> pb.Quaternion:
    """A Quaternion from ``(x, y, z, w)`` (world_from_body; note: w last)."""
    if isinstance(q, pb.Quaternion):
        return q
    x, y, z, w = _floats(q, 4, "quaternion (x, y, z, w)")
    return pb.Quaternion(x=x, y=y, z=z, w=w)


def gains(g: Any) -> pb.Gains:
    """Gains from a dict keyed by ``GAIN_NAMES`` (all 8) or a sequence of 8 in that order."""
    if isinstance(g, pb.Gains):
        return g
    if isinstance(g, Mapping):
        keys = set(g)
        if keys != set(GAIN_NAMES):
            missing = sorted(set(GAIN_NAMES) - keys)
            extra = sorted(map(str, keys - set(GAIN_NAMES)))
            raise ValueError(f"gains: missing {missing}, unknown {extra}")
        return pb.Gains(**{k: float(g[k]) for k in GAIN_NAMES})
    return pb.Gains(**dict(zip(GAIN_NAMES, _floats(g, 8, "gains"), strict=True)))


_to_gains = gains  # for the functions whose parameter is called `gains`


def gains_to_list(g: pb.Gains) -> list[float]:
    return [getattr(g, k) for k in GAIN_NAMES]


def gains_to_dict(g: pb.Gains) -> dict[str, float]:
    return {k: getattr(g, k) for k in GAIN_NAMES}


def measures_to_list(m: pb.PerformanceMeasures) -> list[float]:
    return [getattr(m, k) for k in MEASURE_NAMES]


def measures_to_dict(m: pb.PerformanceMeasures) -> dict[str, float]:
    return {k: getattr(m, k) for k in MEASURE_NAMES}


def cost_weights(w: Any) -> pb.CostWeights:
    """CostWeights from 8 numbers in ``MEASURE_NAMES`` order (or a dict keyed by them)."""
    if isinstance(w, pb.CostWeights):
        return w
    if isinstance(w, Mapping):
        w = [w[k] for k in MEASURE_NAMES]
    return pb.CostWeights(values=_floats(w, 8, "weights"))


def search_budget(
    uniform_samples: int = 0,
    perturbations: int = 0,
    iterations: int = 0,
    perturbation_std: float = 0.0,
    mode: str | None = None,
    confirm_candidates: int = 0,
    selection: str | None = None,
) -> pb.SearchBudget:
    """A SearchBudget; zero fields take the server's defaults. ``mode``: None (the server's
    default), "full", "cascade" or "proposal" (GetModelInfo's ``search_modes``). ``selection``:
    None (the server's default rule), "argmin" or "pessimistic" (GetModelInfo's
    ``selection_rules``; the reply's ``answer`` says which candidate answered)."""
    modes = {None: pb.SEARCH_MODE_UNSPECIFIED, "full": pb.SEARCH_MODE_FULL,
             "cascade": pb.SEARCH_MODE_CASCADE, "proposal": pb.SEARCH_MODE_PROPOSAL}
    if mode not in modes:
        raise ValueError(
            f"mode: expected one of None, 'full', 'cascade', 'proposal', got {mode!r}")
    rules = {None: pb.SELECTION_RULE_UNSPECIFIED, "argmin": pb.SELECTION_RULE_ARGMIN,
             "pessimistic": pb.SELECTION_RULE_PESSIMISTIC}
    if selection not in rules:
        raise ValueError(
            f"selection: expected one of None, 'argmin', 'pessimistic', got {selection!r}")
    return pb.SearchBudget(
        uniform_samples=uniform_samples,
        perturbations=perturbations,
        iterations=iterations,
        perturbation_std=perturbation_std,
        mode=modes[mode],
        confirm_candidates=confirm_candidates,
        selection=rules[selection],
    )


def _budget(b: Any) -> pb.SearchBudget | None:
    if b is None or isinstance(b, pb.SearchBudget):
        return b
    if isinstance(b, Mapping):
        return search_budget(**b)
    raise TypeError(f"budget: expected SearchBudget or dict, got {type(b).__name__}")


def state(
    velocity: Any = (0.0, 0.0, 0.0),
    attitude: Any = _IDENTITY,
    body_rates: Any = (0.0, 0.0, 0.0),
    position: Any = None,
) -> pb.VehicleState:
    """The observation o: world velocity (m/s), attitude (x, y, z, w), body rates (rad/s) and,
    needed when the reference is a trajectory, the world position (m)."""
    s = pb.VehicleState(
        velocity_world_m_s=vec3(velocity),
        attitude=quaternion(attitude),
        body_rates_body_rad_s=vec3(body_rates),
    )
    if position is not None:
        s.position_world_m.CopyFrom(vec3(position))
    return s


def _state(s: Any) -> pb.VehicleState:
    if isinstance(s, pb.VehicleState):
        return s
    if isinstance(s, Mapping):
        return state(**s)
    raise TypeError(f"state: expected VehicleState or dict, got {type(s).__name__}")


def lookahead(points: Any, origin: Any = None) -> pb.Lookahead:
    """τ̄ from 21 × 3 positions (reference at t, t + 0.05 s, …, t + 1 s). They must be relative to
    the vehicle's position; give absolute positions and ``origin`` (the vehicle's position) to
    have it subtracted."""
    if isinstance(points, pb.Lookahead):
        return points
    rows = [_floats(p, 3, "lookahead point") for p in points]
    if len(rows) != LOOKAHEAD_POINTS:
        raise ValueError(f"lookahead: expected {LOOKAHEAD_POINTS} points, got {len(rows)}")
    if origin is not None:
        o = _floats(origin, 3, "lookahead origin")
        rows = [[p[i] - o[i] for i in range(3)] for p in rows]
    return pb.Lookahead(relative_position_m=[pb.Vec3(x=x, y=y, z=z) for x, y, z in rows])


def polynomial_piece(
    duration_s: float, x: Any, y: Any, z: Any, yaw: Any = None
) -> pb.PolynomialPiece:
    """One degree-7 piece: 8 coefficients per axis, ascending powers of the piece-local time (s).
    ``yaw`` defaults to zeros."""
    n = COEFFICIENTS_PER_AXIS
    return pb.PolynomialPiece(
        duration_s=float(duration_s),
        x=_floats(x, n, "piece x"),
        y=_floats(y, n, "piece y"),
        z=_floats(z, n, "piece z"),
        yaw=_floats([0.0] * n if yaw is None else yaw, n, "piece yaw"),
    )


def _piece(p: Any) -> pb.PolynomialPiece:
    if isinstance(p, pb.PolynomialPiece):
        return p
    if isinstance(p, Mapping):
        return polynomial_piece(**p)
    return polynomial_piece(*p)


def piecewise_polynomial(pieces: Any) -> pb.PiecewisePolynomial:
    """A PiecewisePolynomial from pieces: each a PolynomialPiece, a dict of ``polynomial_piece``'s
    arguments or a tuple ``(duration_s, x, y, z[, yaw])``."""
    if isinstance(pieces, pb.PiecewisePolynomial):
        return pieces
    return pb.PiecewisePolynomial(pieces=[_piece(p) for p in pieces])


def trajectory_reference(trajectory: Any, time_s: float) -> pb.TrajectoryReference:
    """A reference sampled by the server at trajectory time ``time_s``."""
    return pb.TrajectoryReference(trajectory=piecewise_polynomial(trajectory), time_s=float(time_s))


def _set_reference(msg: Any, look: Any, trajectory: Any, time_s: float | None) -> None:
    if (look is None) == (trajectory is None):
        raise ValueError("give exactly one reference: lookahead=… or trajectory=…")
    if look is not None:
        msg.lookahead.CopyFrom(lookahead(look))
    elif isinstance(trajectory, pb.TrajectoryReference):
        msg.trajectory.CopyFrom(trajectory)
    else:
        msg.trajectory.CopyFrom(trajectory_reference(trajectory, time_s or 0.0))


def airframe_params(a: Any) -> pb.Airframe:
    """An airframe's 15 parameters: a mapping by ``AIRFRAME_NAMES`` (all of them) or a sequence
    in that order."""
    if isinstance(a, pb.Airframe):
        return a
    if isinstance(a, Mapping):
        missing = [n for n in AIRFRAME_NAMES if n not in a]
        extra = [k for k in a if k not in AIRFRAME_NAMES]
        if missing or extra:
            raise ValueError(f"airframe: missing {missing}, unknown {extra}")
        return pb.Airframe(**{n: float(a[n]) for n in AIRFRAME_NAMES})
    return pb.Airframe(**dict(zip(AIRFRAME_NAMES, _floats(a, len(AIRFRAME_NAMES), "airframe"))))


def _set_airframe(msg: Any, airframe: Any) -> None:
    """A preset's name (str) or the parameters (``airframe_params``); None leaves it unset
    (the Crazyflie 2.0)."""
    if airframe is None:
        return
    if isinstance(airframe, str):
        msg.airframe_preset = airframe
    else:
        msg.airframe_params.CopyFrom(airframe_params(airframe))


def vehicle_query(
    vehicle_id: str,
    state: Any,
    *,
    lookahead: Any = None,
    trajectory: Any = None,
    time_s: float | None = None,
    weights: Any = None,
    current_gains: Any = None,
    airframe: Any = None,
) -> pb.VehicleQuery:
    """One vehicle's question: its state and one reference, a 21 × 3 ``lookahead`` or a
    ``trajectory`` (PiecewisePolynomial / pieces, sampled at ``time_s``; or a
    TrajectoryReference). ``weights``: 8 cost weights, the model's defaults when None.
    ``current_gains``: the gains the vehicle flies now (an anchor of the cascade and proposal
    searches, and the cascade's warm start). ``airframe``: a preset's name
    (``"hummingbird"``) or the 15 parameters (``airframe_params``); None is the Crazyflie 2.0."""
    q = pb.VehicleQuery(vehicle_id=vehicle_id, state=_state(state))
    _set_reference(q, lookahead, trajectory, time_s)
    if weights is not None:
        q.weights.CopyFrom(cost_weights(weights))
    if current_gains is not None:
        q.current_gains.CopyFrom(gains(current_gains))
    _set_airframe(q, airframe)
    return q


def prediction_row(
    gains: Any,
    state: Any,
    *,
    lookahead: Any = None,
    trajectory: Any = None,
    time_s: float | None = None,
    airframe: Any = None,
) -> pb.PredictionRow:
    """One PredictPerformance row: gains, state, one reference and the airframe (as in
    ``vehicle_query``)."""
    r = pb.PredictionRow(gains=_to_gains(gains), state=_state(state))
    _set_reference(r, lookahead, trajectory, time_s)
    _set_airframe(r, airframe)
    return r


def tune_request(
    sequence: int,
    query: pb.VehicleQuery,
    budget: Any = None,
    seed: int | None = None,
    deadline_ms: int | None = None,
) -> pb.TuneStreamRequest:
    """One TuneStream message; ``sequence`` is echoed back in its answer. With
    ``deadline_ms`` (1 to 60 000) the server answers within that many milliseconds of receiving
    it or refuses it in band (RESOURCE_EXHAUSTED when shed) instead of answering late."""
    r = pb.TuneStreamRequest(sequence=sequence, query=query)
    if budget is not None:
        r.budget.CopyFrom(_budget(budget))
    if seed is not None:
        r.seed = seed
    if deadline_ms is not None:
        r.deadline_ms = deadline_ms
    return r
