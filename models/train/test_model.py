"""Tests of the training code that need PyTorch (not in CI, which has no PyTorch; run them in
the training environment: `python -m pytest models/train/test_model.py`)."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from .model import TacoMLP, widen_hidden  # noqa: E402
from .train import union_box  # noqa: E402


def small_model(hidden=(16, 16, 8), d_in=5, seed=0) -> TacoMLP:
    torch.manual_seed(seed)
    n = 8
    m = TacoMLP(np.zeros(d_in), np.ones(d_in), np.zeros(n), np.ones(n), np.ones(n, bool),
                np.full(n, 1e-3), np.full(n, 5.0), np.zeros(n), np.full(n, 100.0),
                hidden=hidden, n_out=n)
    with torch.no_grad():  # weights away from PyTorch's init, as a trained model's are
        for p in m.net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return m


def test_widen_keeps_predictions_and_trains_the_new_units():
    m = small_model()
    x = torch.randn(64, 5)
    wide = widen_hidden(m, (24, 20, 12), seed=3)
    assert wide.hidden == (24, 20, 12)
    # The new units only meet zero weights (equal up to the matmuls' summation order).
    torch.testing.assert_close(wide(x), m(x), rtol=1e-6, atol=1e-6)
    # The new units are active and their outgoing weights get gradient.
    z = wide.normalized(x)
    z.square().sum().backward()
    assert wide.net[-1].weight.grad[:, 8:].abs().sum() > 0
    assert wide.net[2].weight.grad[:16, 16:].abs().sum() > 0
    assert wide.net[4].weight.grad[:8, 16:].abs().sum() > 0


def test_widen_rejects_narrower_or_other_depth():
    m = small_model()
    with pytest.raises(ValueError):
        widen_hidden(m, (8, 16, 8))
    with pytest.raises(ValueError):
        widen_hidden(m, (16, 16))


def test_union_box():
    assert union_box(None, [[0, 1]]) == [[0, 1]]
    assert union_box([[0, 2], [5, 6]], [[1, 3], [4, 5]]) == [[0, 3], [4, 6]]


def test_rank_onnx_reads_a_guard_by_its_layout():
    # Regression: rank_onnx took the metadata's `name` as the input layout, so a guard
    # (`full_airframe_guard`, 200-step horizon) could not be ranked on its own 2 s datasets.
    import json
    import os

    from .data import variant_of
    here = os.path.join(os.path.dirname(__file__), "..")
    for name, variant in [("full_guard", "full"), ("full_airframe_guard", "full_airframe"),
                          ("full", "full"), ("notraj", "notraj")]:
        with open(os.path.join(here, f"{name}.json")) as f:
            assert variant_of(json.load(f)) == variant, name
    assert variant_of({"name": "x", "input_layout": ["kp_x"]}) is None
    from .rank_onnx import variant_of as named
    with pytest.raises(SystemExit):
        named({"name": "x", "input_layout": ["kp_x"]})


def test_split_local_ranks_each_part_as_its_own_set():
    from .metrics import ranking_metrics
    from .rank_onnx import split_local
    rng = np.random.default_rng(0)
    group, local, states = 6, 4, 5
    meas = rng.uniform(0.1, 1.0, (group * states, 8))
    crashed = np.zeros(group * states, dtype=bool)
    # the uniform part is ranked perfectly, the local part by its rows in reverse order
    pred = meas.copy()
    for s in range(states):
        loc = slice(s * group + group - local, (s + 1) * group)
        pred[loc] = meas[loc][::-1]
    w = [1.0] + [0.0] * 7
    out = split_local(pred, meas, crashed, group, local, w)
    assert out["uniform"]["spearman_mean"] == pytest.approx(1.0)
    assert out["uniform"]["candidates_per_state"] == group - local
    idx = np.concatenate([np.arange(s * group + group - local, (s + 1) * group)
                          for s in range(states)])
    assert out["local"] == ranking_metrics(pred[idx], meas[idx], crashed[idx], local, w)
    assert out["local"]["candidates_per_state"] == local


def test_selection_safety_counts_crashing_choices_on_mixed_states():
    from .metrics import selection_safety
    w = [1.0] + [0.0] * 7
    meas = np.zeros((8, 8))
    # state 0: candidates 0..3, candidate 0 crashes; state 1: none crashes
    meas[:, 0] = [0.0, 2.0, 3.0, 4.0, 1.0, 2.0, 3.0, 4.0]
    crashed = np.array([1, 0, 0, 0, 0, 0, 0, 0], bool)
    pred = np.zeros((8, 8))
    pred[:, 0] = [0.1, 0.5, 0.6, 0.7, 0.4, 0.3, 0.2, 0.1]  # F̂ picks the crash, then the worst
    guard = np.zeros((8, 8))
    guard[:, 0] = [9.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # the guard sees the crash
    out = selection_safety(pred, guard, meas, crashed, 4, w, [0.0, 1.0])
    assert out["mixed_states"] == 1 and out["random"] == 0.25
    assert out["rules"]["0.0"]["crash_pick"] == 1.0
    assert out["rules"]["1.0"]["crash_pick"] == 0.0
    # λ = 1: state 0 picks candidate 1 (J 2, best survivor 2), state 1 candidate 3 (J 4 of 1)
    assert out["rules"]["1.0"]["j_ratio_median"] == pytest.approx(2.5)


def test_listwise_ce_is_least_for_the_true_order_and_pulls_the_best_down():
    from .train import listwise_ce
    true = torch.tensor([[0.0, 0.5, 1.0, 2.0]])
    right = listwise_ce(true, true, 0.1)
    swapped = listwise_ce(torch.tensor([[0.5, 0.0, 1.0, 2.0]]), true, 0.1)
    assert right < swapped
    # Far-off candidates barely matter: reordering the two worst changes little.
    tail = listwise_ce(torch.tensor([[0.0, 0.5, 2.0, 1.0]]), true, 0.1)
    assert abs(float(tail - right)) < 0.01 * abs(float(swapped - right))
    # A descent step lowers the true best's predicted log J where the prediction ranks it
    # second, and raises the one it wrongly ranks first.
    pred = torch.tensor([[0.5, 0.0, 1.0, 2.0]], requires_grad=True)
    listwise_ce(pred, true, 0.1).backward()
    assert pred.grad[0, 0] > 0 > pred.grad[0, 1]


def test_the_listwise_term_needs_the_ranking_loss():
    from .train import parse_args
    base = ["--model", "full", "--data", "x", "--val", "x", "--run-dir", "/tmp/x"]
    with pytest.raises(SystemExit):
        parse_args(base + ["--listwise-loss-weight", "1"])
    with pytest.raises(SystemExit):
        parse_args(base + ["--group-data", "g", "--rank-loss-weight", "10",
                           "--listwise-loss-weight", "1", "--listwise-temperature", "0"])
    args = parse_args(base + ["--group-data", "g", "--rank-loss-weight", "10",
                              "--listwise-loss-weight", "1"])
    assert args.listwise_temperature == 0.1


def mirror(x, sx, sy):
    """The mirror image of `full` inputs (x → sx·x, y → sy·y): v and τ̄ as vectors, q and ω
    as a rotation and a pseudo-vector, gains unchanged."""
    x = x.clone()
    x[:, 8] *= sx
    x[:, 9] *= sy
    x[:, 11] *= sy
    x[:, 12] *= sx
    x[:, 13] *= sx * sy
    x[:, 15] *= sy
    x[:, 16] *= sx
    x[:, 17] *= sx * sy
    x[:, 18:81:3] *= sx
    x[:, 19:81:3] *= sy
    return x


def test_a_canonical_model_predicts_the_same_for_every_mirror_image():
    m = small_model(d_in=81)
    x = torch.randn(32, 81)
    plain = m(x)
    assert not torch.allclose(plain, m(mirror(x, -1, 1)))  # no symmetry without it
    m.make_canonical()
    c = m(x)
    for sx, sy in [(1, -1), (-1, 1), (-1, -1)]:
        torch.testing.assert_close(m(mirror(x, sx, sy)), c, rtol=0, atol=0)
    # Inputs already canonical (lookahead sums ≥ 0 in x and y) are left as they are.
    xc = torch.cat([mirror(r[None], -1 if r[18:81:3].sum() < 0 else 1,
                           -1 if r[19:81:3].sum() < 0 else 1) for r in x])
    torch.testing.assert_close(m.canonicalize(xc), xc, rtol=0, atol=0)
    torch.testing.assert_close(m(xc), c, rtol=0, atol=0)


def test_canonical_survives_the_state_dict_widening_and_onnx_tensors():
    from .grad import taco_mlp_from_state
    from .model import model_from_state_dict
    m = small_model(d_in=81)
    m.make_canonical()
    x = torch.randn(16, 81)
    for other in (model_from_state_dict(m.state_dict()), taco_mlp_from_state(m.state_dict()),
                  widen_hidden(m, (20, 20, 10))):
        assert other.canonical
        torch.testing.assert_close(other(mirror(x, -1, -1)), m(x), rtol=1e-6, atol=1e-6)


def test_the_hand_gradient_of_a_canonical_model_is_autograd_s():
    # grad.py writes ∂J/∂x by hand; through the mirror it is the canonical input's gradient
    # times the signs (a regression guard: without them half the rows' τ̄ gradients flip).
    from .grad import CostGrad
    m = small_model(d_in=81)
    m.make_canonical()
    x = torch.randn(64, 81, requires_grad=True)
    w = torch.rand(64, 8)
    c, cost, g = CostGrad(m)(x, w)
    (m(x) * w).sum().backward()
    torch.testing.assert_close(c, m(x))
    torch.testing.assert_close(g, x.grad, rtol=1e-5, atol=1e-6)
    assert (x[:, 18:81:3].sum(1) < 0).any() and (x[:, 19:81:3].sum(1) < 0).any()


def test_data_mirrored_is_the_mirror_image_and_an_involution():
    from .data import MIRRORS, mirrored
    x = np.random.default_rng(0).normal(size=(8, 96)).astype(np.float32)
    for sx, sy in MIRRORS:
        m = mirrored(x, sx, sy)
        np.testing.assert_array_equal(m[:, :81], mirror(torch.from_numpy(x), sx, sy)[:, :81])
        np.testing.assert_array_equal(m[:, 81:], x[:, 81:])  # the airframe never flips
        np.testing.assert_array_equal(mirrored(m, sx, sy), x)
