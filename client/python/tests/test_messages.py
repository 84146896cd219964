"""The request builders, without a server."""

from __future__ import annotations

import pytest

from taco_client import (
    GAIN_NAMES,
    gains,
    gains_to_dict,
    lookahead,
    pb,
    piecewise_polynomial,
    polynomial_piece,
    search_budget,
    state,
    tune_request,
    vehicle_query,
)


def test_gains_from_list_dict_and_message():
    g = gains(range(1, 9))
    assert [getattr(g, k) for k in GAIN_NAMES] == [1.0, 2, 3, 4, 5, 6, 7, 8]
    assert gains(gains_to_dict(g)) == g
    assert gains(g) is g
    with pytest.raises(ValueError, match="expected 8"):
        gains([1.0] * 7)
    with pytest.raises(ValueError, match="unknown"):
        gains({**gains_to_dict(g), "kp_w": 1.0})


def test_state_quaternion_is_xyzw():
    s = state(velocity=(1, 2, 3), attitude=(0.1, 0.2, 0.3, 0.9), position=(4, 5, 6))
    q = s.attitude
    assert (q.x, q.y, q.z, q.w) == (0.1, 0.2, 0.3, 0.9)
    assert s.position_world_m.z == 6.0
    assert not state().HasField("position_world_m")


def test_lookahead_shape_and_origin():
    pts = [[k, 1.0, 2.0] for k in range(21)]
    look = lookahead(pts, origin=(0.0, 1.0, 2.0))
    assert len(look.relative_position_m) == 21
    assert look.relative_position_m[3] == pb.Vec3(x=3.0, y=0.0, z=0.0)
    with pytest.raises(ValueError, match="21"):
        lookahead(pts[:-1])
    with pytest.raises(ValueError, match="expected 3"):
        lookahead([[0.0, 0.0]] * 21)


def test_vehicle_query_needs_exactly_one_reference():
    s = state()
    pts = [[0.0, 0.0, 0.0]] * 21
    with pytest.raises(ValueError, match="exactly one"):
        vehicle_query("a", s)
    traj = [(2.0, [0] * 8, [0] * 8, [1] + [0] * 7)]
    with pytest.raises(ValueError, match="exactly one"):
        vehicle_query("a", s, lookahead=pts, trajectory=traj)
    q = vehicle_query("a", s, trajectory=traj, time_s=0.5, weights=[1] * 8)
    assert q.WhichOneof("reference") == "trajectory"
    assert q.trajectory.time_s == 0.5
    assert q.trajectory.trajectory.pieces[0].yaw == [0.0] * 8
    assert list(q.weights.values) == [1.0] * 8
    assert vehicle_query("b", s, lookahead=pts).WhichOneof("reference") == "lookahead"


def test_pieces_and_stream_requests():
    p = polynomial_piece(1.0, [0] * 8, [0] * 8, [0] * 8)
    t = piecewise_polynomial([p, {"duration_s": 2.0, "x": [1] * 8, "y": [0] * 8, "z": [0] * 8}])
    assert [q.duration_s for q in t.pieces] == [1.0, 2.0]
    with pytest.raises(ValueError, match="expected 8"):
        polynomial_piece(1.0, [0] * 7, [0] * 8, [0] * 8)
    r = tune_request(7, vehicle_query("a", state(), lookahead=[[0, 0, 0]] * 21), seed=3)
    assert (r.sequence, r.seed, r.HasField("budget")) == (7, 3, False)
    assert not tune_request(8, r.query).HasField("seed")
    assert not tune_request(8, r.query).HasField("deadline_ms")
    assert tune_request(9, r.query, deadline_ms=500).deadline_ms == 500



def test_budget_mode_and_current_gains():
    b = search_budget(mode="cascade", confirm_candidates=4)
    assert b.mode == pb.SEARCH_MODE_CASCADE and b.confirm_candidates == 4
    assert search_budget().mode == pb.SEARCH_MODE_UNSPECIFIED
    assert search_budget(mode="proposal").mode == pb.SEARCH_MODE_PROPOSAL
    with pytest.raises(ValueError, match="mode"):
        search_budget(mode="fastest")
    assert search_budget(selection="pessimistic").selection == pb.SELECTION_RULE_PESSIMISTIC
    assert search_budget().selection == pb.SELECTION_RULE_UNSPECIFIED
    with pytest.raises(ValueError, match="selection"):
        search_budget(selection="safest")
    q = vehicle_query("cf1", state(), lookahead=[[0.0, 0.0, 0.0]] * 21,
                      current_gains=[6.5, 6.5, 15.0, 4.0, 4.0, 9.0, 544.0, 46.64])
    assert q.HasField("current_gains") and q.current_gains.k_r == 544.0
