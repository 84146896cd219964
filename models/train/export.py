"""ONNX export, parity check against onnxruntime, metadata and parity fixtures.

Contract (relied on by the Rust crate models/taco-model): a single-file ONNX model, opset 17,
one float32 input "x" of shape [batch, D] and one float32 output "c" of shape [batch, 8] in
physical units; metadata JSON `<name>.json` next to it; fixtures
`fixtures/<name>_parity.json` = {"model", "input_dim", "inputs", "outputs"} with the PyTorch
module's outputs for 32 input rows.

Optional gradient graph (models/train/grad.py, metadata field `grad_onnx`): `<name>_grad.onnx`
with inputs "x" float32 [batch, D] and "w" float32 [batch, 8] and outputs "c" [batch, 8] (as
above), "cost" [batch] (= Σ w·c) and "dcost_dx" [batch, D] (∂cost/∂x, backward written by
hand); fixture `fixtures/<name>_grad_parity.json` = {"model", "input_dim", "inputs", "w", "c",
"cost", "dcost_dx"}.
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from .model import TacoMLP

OPSET = 17
METADATA_FORMAT = "taco-model/1"
PARITY_ATOL = 1e-5


def export_onnx(model: TacoMLP, path: str) -> None:
    """Exports `model` (eval mode, float32) to a self-contained ONNX file and checks it."""
    import onnx

    model = model.eval()
    dummy = torch.zeros(2, model.d_in, dtype=torch.float32)
    torch.onnx.export(
        model, (dummy,), path,
        input_names=["x"], output_names=["c"],
        dynamic_axes={"x": {0: "batch"}, "c": {0: "batch"}},
        opset_version=OPSET, dynamo=False,
    )
    proto = onnx.load(path, load_external_data=False)
    onnx.checker.check_model(proto)
    for init in proto.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise RuntimeError(f"{path}: initializer {init.name} uses external data")
    (inp,), (out,) = proto.graph.input, proto.graph.output
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    if inp.name != "x" or out.name != "c" or dims(inp)[1:] != [model.d_in] \
            or dims(out)[1:] != [model.n_out] or isinstance(dims(inp)[0], int):
        raise RuntimeError(f"{path}: unexpected signature {inp.name}{dims(inp)} -> "
                           f"{out.name}{dims(out)}")
    for v in (inp, out):
        if v.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
            raise RuntimeError(f"{path}: {v.name} is not float32")


@torch.no_grad()
def torch_predict(model: TacoMLP, x: np.ndarray, batch: int = 8192) -> np.ndarray:
    """The PyTorch module's float32 output for float32 inputs."""
    model = model.eval()
    out = [model(torch.from_numpy(np.ascontiguousarray(x[i:i + batch], dtype=np.float32)))
           for i in range(0, len(x), batch)]
    return torch.cat(out).numpy()


def output_scale(model: TacoMLP) -> np.ndarray:
    """Per output, the standardisation σ_y that multiplies the network's float32 rounding: an
    output c = z σ + μ is off by about σ·|Δz| (the multi-airframe model's commanded thrust
    spans ±100 N), a log output c = exp(z σ + μ) − s by about |c| σ |Δz|."""
    return model.y_std.double().numpy()


def parity_scale(c: np.ndarray, scale: np.ndarray, log_outputs: np.ndarray) -> np.ndarray:
    """The denominator of the parity error: max(1, |c|, σ) for a linear output, max(1, |c|) ·
    max(1, σ) for a log output (taco-model's tests/common check_parity is the same)."""
    a = np.maximum(1.0, np.abs(c))
    return np.where(log_outputs, a * np.maximum(1.0, scale), np.maximum(a, scale))


def check_parity(model: TacoMLP, path: str, batches: list[np.ndarray]) -> dict:
    """Compares onnxruntime with PyTorch on `batches`; raises unless every output satisfies
    |c_ort − c_torch| ≤ PARITY_ATOL · max(1, |c_torch|, output_scale) (float32 GEMMs accumulate
    in different orders, so outputs differ by a few ulp of their scale)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    scale = output_scale(model)
    log_outputs = model.log_mask.numpy().astype(bool)
    worst_abs = worst_scaled = 0.0
    for x in batches:
        x = np.ascontiguousarray(x, dtype=np.float32)
        (c_ort,) = sess.run(["c"], {"x": x})
        c_pt = torch_predict(model, x)
        if c_ort.shape != c_pt.shape or c_ort.dtype != np.float32:
            raise RuntimeError(f"onnxruntime output {c_ort.shape} {c_ort.dtype}, "
                               f"expected {c_pt.shape} float32")
        diff = np.abs(c_ort.astype(np.float64) - c_pt)
        worst_abs = max(worst_abs, float(diff.max()))
        worst_scaled = max(worst_scaled,
                           float((diff / parity_scale(c_pt, scale, log_outputs)).max()))
    if not worst_scaled <= PARITY_ATOL:
        raise RuntimeError(f"{path}: onnxruntime differs from PyTorch by {worst_scaled:.3g} "
                           f"(scaled by parity_scale) > {PARITY_ATOL}")
    return {"max_abs_diff": worst_abs, "max_scaled_diff": worst_scaled,
            "output_scale": scale.tolist(), "rows": int(sum(len(b) for b in batches))}


def parity_batches(x_val: np.ndarray, gain_bounds, rng: np.random.Generator) -> list[np.ndarray]:
    """Random test batches: validation rows, the same rows with uniform random gains, and
    batch sizes 1 and odd, to exercise the dynamic batch axis."""
    lo, hi = np.asarray(gain_bounds, dtype=np.float64).T
    out = []
    for size in (1, 7, 256, 4096):
        x = x_val[rng.choice(len(x_val), size, replace=False)].copy()
        out.append(x)
        x2 = x.copy()
        x2[:, :8] = rng.uniform(lo, hi, size=(size, 8))
        out.append(x2.astype(np.float32))
    return out


def fixture_inputs(x_val: np.ndarray, crashed_val: np.ndarray, gain_bounds,
                   rng: np.random.Generator, rows: int = 32) -> np.ndarray:
    """`rows` realistic inputs: validation rows (two of them crashed samples) plus edge rows
    (gains at their bounds, a hover state with a still reference, the fastest state)."""
    lo, hi = np.asarray(gain_bounds, dtype=np.float32).T
    d = x_val.shape[1]
    edge = []
    base = x_val[rng.integers(len(x_val))]
    for gains in (lo, hi, np.where(np.arange(8) % 2 == 0, lo, hi), 0.5 * (lo + hi)):
        r = base.copy()
        r[:8] = gains
        edge.append(r)
    hover = np.zeros(d, dtype=np.float32)
    hover[14] = 1.0  # qw: identity attitude; zero velocity, rate and reference offsets
    hover[:8] = 0.5 * (lo + hi)
    edge.append(hover)
    fastest = x_val[np.argmax(np.linalg.norm(x_val[:, 8:11], axis=1))].copy()
    fastest[:8] = hi
    edge.append(fastest)
    n_val = rows - len(edge)
    crashed_idx = rng.choice(np.flatnonzero(crashed_val), 2, replace=False)
    ok_idx = rng.choice(np.flatnonzero(~crashed_val), n_val - 2, replace=False)
    picked = x_val[np.sort(np.r_[ok_idx, crashed_idx])]
    return np.ascontiguousarray(np.vstack([picked, np.stack(edge)]), dtype=np.float32)


def _f32_list(a: np.ndarray) -> list:
    # float(np.float32) is the exact value of the float32 as a double; JSON writes it with
    # shortest round-trip digits, so parsing as f64 and casting to f32 recovers it bit-exactly.
    return [[float(v) for v in row] for row in np.asarray(a, dtype=np.float32)]


def write_fixture(model: TacoMLP, path: str, onnx_name: str, inputs: np.ndarray) -> None:
    outputs = torch_predict(model, inputs)
    fixture = {
        "model": onnx_name,
        "input_dim": int(inputs.shape[1]),
        "inputs": _f32_list(inputs),
        "outputs": _f32_list(outputs),
        # Per output, σ_y and whether it is a log output (the parity error's scale,
        # parity_scale).
        "output_scale": output_scale(model).tolist(),
        "log_outputs": model.log_mask.numpy().astype(bool).tolist(),
    }
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(fixture, f)
        f.write("\n")


def write_json(path: str, obj: dict) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
