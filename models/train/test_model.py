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
