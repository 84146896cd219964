"""Gradient graph of the predictor: c, J = wᵀc and ∂J/∂x in one ONNX model.

Contract (relied on by the Rust crate models/taco-model, `CostGradient`): next to a model
`<name>.onnx` a single-file ONNX model `<name>_grad.onnx`, opset 17, named in the metadata as
the optional field `"grad_onnx": "<name>_grad.onnx"`, with

- inputs  `x` float32 [batch, D] (the forward model's input, raw physical units) and
          `w` float32 [batch, 8] (cost weights, one row per input row);
- outputs `c` float32 [batch, 8] (the forward model's c, same weights, same op sequence),
          `cost` float32 [batch] (= Σ_k w_k c_k) and
          `dcost_dx` float32 [batch, D] (= ∂cost/∂x, per row).

The backward pass is written by hand in torch ops (autograd does not export, see
docs/ecosystem.md §4a) and differentiates the whole `TacoMLP.forward`:
clamp to [c_min, c_max] (zero gradient outside the open interval), where(log_mask, ·, ·),
exp(min(y, y_cap)) (zero gradient above the cap), y = z·σ_y + μ_y, the ReLU MLP (masks
pre-activation > 0, as torch's ReLU backward), and x̂ = (x − μₓ)/σₓ. At the kinks (ties of a
clamp, a cap or a ReLU pre-activation exactly 0) it takes the one-sided value 0; torch's
autograd splits ties of min/max in half. Both are valid subgradients; ties have measure zero.

Export checks: the hand backward against torch.autograd (max error), onnxruntime against the
PyTorch module (c, cost) and autograd (dcost_dx). Fixture `fixtures/<name>_grad_parity.json`
= {"model", "input_dim", "inputs", "w", "c", "cost", "dcost_dx"}: the PyTorch module's c,
Σ w·c in float32 and torch.autograd's ∂cost/∂x, every number a float32 written as the shortest
decimal of its exact double value.

Generating the shipped one (from the repository root, CPU only):

    python -m models.train.grad models/full.json --checkpoint /work/runs/full/checkpoint.pt \
        --val /work/data/val

The module is rebuilt from the ONNX file's own initializers (so the gradient is exactly that of
the shipped weights); `--checkpoint` is cross-checked against them bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import torch
from torch import nn

from .model import TacoMLP

OPSET = 17
GRAD_INPUTS = ("x", "w")
GRAD_OUTPUTS = ("c", "cost", "dcost_dx")
#: |ort − torch| ≤ C_ATOL · (1 + |c|) for c and cost (as export.PARITY_ATOL).
C_ATOL = 1e-5
#: |ort − autograd| ≤ GRAD_ATOL · (1 + max_j |∂J/∂x_j|) per row for dcost_dx (float32 GEMMs
#: accumulate in different orders: typically ≤ 1e-6, the worst of 8,752 rows of the shipped
#: model 1.2e-5), except in at most GRAD_KINK_FRACTION of the rows: a ReLU pre-activation within
#: rounding of 0 can flip its mask between torch and ort (a kink of the function, not a bug).
GRAD_ATOL = 5e-5
GRAD_KINK_FRACTION = 1e-3
#: Hand backward vs torch.autograd in torch (same float32 ops: expected ≈ 0).
HAND_ATOL = 1e-6
#: The TacoMLP buffers, in the names of its state_dict (and of the ONNX initializers).
BUFFERS = ("x_mean", "x_std", "y_mean", "y_std", "log_mask", "shift", "y_cap", "c_min", "c_max")


class CostGrad(nn.Module):
    """(x, w) → (c, cost, dcost_dx) for a `TacoMLP`, the backward pass written by hand."""

    def __init__(self, model: TacoMLP):
        super().__init__()
        mods = list(model.net)
        ok = len(mods) % 2 == 1 and all(isinstance(m, nn.Linear) for m in mods[0::2]) \
            and all(isinstance(m, nn.ReLU) for m in mods[1::2])
        if not ok:
            raise TypeError(f"expected Linear, ReLU, …, Linear; got {model.net}")
        self.model = model.eval()
        self.hidden = mods[0:-1:2]
        self.head = mods[-1]

    def forward(self, x: torch.Tensor, w: torch.Tensor):
        m = self.model
        # Forward: the same op sequence as TacoMLP.forward (c bit-identical in torch).
        signs = m.canonical_signs(x) if m.canonical else None
        if signs is not None:  # the canonical mirror image (TacoMLP.make_canonical)
            x = x * signs
        h = (x - m.x_mean) / m.x_std
        masks = []
        for lin in self.hidden:
            pre = lin(h)
            masks.append((pre > 0).to(x.dtype))
            h = torch.relu(pre)
        y = self.head(h) * m.y_std + m.y_mean
        e = torch.exp(torch.minimum(y, m.y_cap))
        c_pre = torch.where(m.log_mask, e - m.shift, y)
        c = torch.minimum(torch.maximum(c_pre, m.c_min), m.c_max)
        cost = (c * w).sum(dim=1)
        # Backward, output to input.
        inside = ((c_pre > m.c_min) & (c_pre < m.c_max)).to(x.dtype)  # clamp
        below_cap = (y < m.y_cap).to(x.dtype)                         # min(y, y_cap)
        dc_dy = torch.where(m.log_mask, e * below_cap, torch.ones_like(e))
        g = (w * inside * dc_dy * m.y_std) @ self.head.weight          # [B, H_last]
        for lin, mask in zip(reversed(self.hidden), reversed(masks)):
            g = (g * mask) @ lin.weight
        g = g / m.x_std
        return c, cost, (g * signs if signs is not None else g)


def onnx_initializers(path: str) -> dict[str, np.ndarray]:
    """The initializers of an ONNX file as numpy arrays (exact copies)."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(path)
    return {i.name: numpy_helper.to_array(i).copy() for i in proto.graph.initializer}


def taco_mlp_from_state(state: dict) -> TacoMLP:
    """A `TacoMLP` with exactly the given tensors (state_dict names: `BUFFERS`, `net.K.weight`,
    `net.K.bias`); the layer sizes are read from the weights."""
    arr = {k: np.asarray(v.detach().cpu().numpy() if torch.is_tensor(v) else v)
           for k, v in state.items()}
    missing = [k for k in BUFFERS if k not in arr]
    if missing:
        raise KeyError(f"missing tensors {missing}")
    lin = sorted({int(k.split(".")[1]) for k in arr if k.startswith("net.")})
    hidden = [arr[f"net.{i}.weight"].shape[0] for i in lin[:-1]]
    n_out = arr[f"net.{lin[-1]}.weight"].shape[0]
    model = TacoMLP(*(arr[k] for k in BUFFERS), hidden=hidden, n_out=n_out,
                    x_log_mask=arr.get("x_log_mask"), canonical="canon_a" in arr)
    sd = model.state_dict()
    if set(sd) != set(arr):
        raise KeyError(f"tensor names {sorted(arr)} do not match TacoMLP's {sorted(sd)}")
    model.load_state_dict({k: torch.from_numpy(np.asarray(arr[k], dtype=sd[k].numpy().dtype))
                           for k in sd})
    for k, v in model.state_dict().items():  # bit-exact copy
        if not np.array_equal(v.numpy(), arr[k].astype(v.numpy().dtype)):
            raise RuntimeError(f"tensor {k} changed on load")
    return model.eval()


def same_state(a: dict, b: dict) -> list[str]:
    """Names of the tensors that differ (bitwise) between two state dicts."""
    def np_(v):
        return v.detach().cpu().numpy() if torch.is_tensor(v) else np.asarray(v)
    diff = sorted(set(a) ^ set(b))
    for k in sorted(set(a) & set(b)):
        x, y = np_(a[k]), np_(b[k])
        if x.shape != y.shape or x.tobytes() != y.astype(x.dtype).tobytes():
            diff.append(k)
    return diff


def autograd_reference(model: TacoMLP, x: np.ndarray, w: np.ndarray):
    """c (module), cost = Σ w·c (float32) and ∂cost/∂x from torch.autograd."""
    model = model.eval()
    xt = torch.tensor(np.asarray(x, dtype=np.float32), requires_grad=True)
    wt = torch.from_numpy(np.asarray(w, dtype=np.float32))
    c = model(xt)
    cost = (c * wt).sum(dim=1)
    (dx,) = torch.autograd.grad(cost.sum(), xt)
    return c.detach().numpy(), cost.detach().numpy(), dx.numpy()


@torch.no_grad()
def hand_grad(module: CostGrad, x: np.ndarray, w: np.ndarray):
    c, cost, dx = module(torch.from_numpy(np.asarray(x, dtype=np.float32)),
                         torch.from_numpy(np.asarray(w, dtype=np.float32)))
    return c.numpy(), cost.numpy(), dx.numpy()


def export_grad_onnx(module: CostGrad, path: str) -> None:
    """Exports `module` to a single-file ONNX model and checks its signature."""
    import onnx

    d = module.model.d_in
    n_out = module.model.n_out
    dummy = (torch.zeros(2, d), torch.ones(2, n_out))
    torch.onnx.export(
        module.eval(), dummy, path,
        input_names=list(GRAD_INPUTS), output_names=list(GRAD_OUTPUTS),
        dynamic_axes={k: {0: "batch"} for k in GRAD_INPUTS + GRAD_OUTPUTS},
        opset_version=OPSET, dynamo=False,
    )
    proto = onnx.load(path, load_external_data=False)
    onnx.checker.check_model(proto)
    for init in proto.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise RuntimeError(f"{path}: initializer {init.name} uses external data")
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    want = {"x": [d], "w": [n_out], "c": [n_out], "cost": [], "dcost_dx": [d]}
    got = [(v.name, dims(v)) for v in list(proto.graph.input) + list(proto.graph.output)]
    if [n for n, _ in got] != list(GRAD_INPUTS + GRAD_OUTPUTS):
        raise RuntimeError(f"{path}: unexpected signature {got}")
    for v in list(proto.graph.input) + list(proto.graph.output):
        shape = dims(v)
        if shape[1:] != want[v.name] or isinstance(shape[0], int) \
                or v.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
            raise RuntimeError(f"{path}: {v.name} is {shape} (elem type "
                               f"{v.type.tensor_type.elem_type}), expected float32 "
                               f"[batch, *{want[v.name]}]")


def check_grad(module: CostGrad, path: str, batches: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Hand backward vs torch.autograd, and onnxruntime vs both, on (x, w) batches; raises
    when a tolerance (C_ATOL, GRAD_ATOL, HAND_ATOL) is exceeded. Returns the worst errors."""
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    worst = {"hand_vs_autograd_dcost_dx_abs": 0.0, "hand_vs_autograd_dcost_dx_scaled": 0.0,
             "hand_vs_module_c_abs": 0.0,
             "ort_vs_torch_c_abs": 0.0, "ort_vs_torch_c_scaled": 0.0,
             "ort_vs_torch_cost_abs": 0.0, "ort_vs_torch_cost_scaled": 0.0,
             "ort_vs_autograd_dcost_dx_abs": 0.0, "ort_vs_autograd_dcost_dx_scaled": 0.0,
             "ort_vs_autograd_dcost_dx_rel_l2": 0.0, "rows_over_grad_atol": 0}

    def upd(key, v):
        worst[key] = max(worst[key], float(v))

    for x, w in batches:
        x = np.ascontiguousarray(x, dtype=np.float32)
        w = np.ascontiguousarray(w, dtype=np.float32)
        c_ref, cost_ref, dx_ref = autograd_reference(module.model, x, w)
        c_h, cost_h, dx_h = hand_grad(module, x, w)
        c_o, cost_o, dx_o = sess.run(list(GRAD_OUTPUTS), {"x": x, "w": w})
        for a, ref in ((c_o, c_ref), (cost_o, cost_ref), (dx_o, dx_ref)):
            if a.shape != ref.shape or a.dtype != np.float32:
                raise RuntimeError(f"onnxruntime output {a.shape} {a.dtype}, expected "
                                   f"{ref.shape} float32")
        row_scale = 1.0 + np.abs(dx_ref.astype(np.float64)).max(axis=1, keepdims=True)
        e_h = np.abs(dx_h.astype(np.float64) - dx_ref)
        upd("hand_vs_autograd_dcost_dx_abs", e_h.max())
        upd("hand_vs_autograd_dcost_dx_scaled", (e_h / row_scale).max())
        upd("hand_vs_module_c_abs", np.abs(c_h.astype(np.float64) - c_ref).max())
        e_c = np.abs(c_o.astype(np.float64) - c_ref)
        upd("ort_vs_torch_c_abs", e_c.max())
        upd("ort_vs_torch_c_scaled", (e_c / (1.0 + np.abs(c_ref))).max())
        e_j = np.abs(cost_o.astype(np.float64) - cost_ref)
        upd("ort_vs_torch_cost_abs", e_j.max())
        # J = Σ w_k c_k: the per-output bound C_ATOL·(1 + |c_k|) sums to
        # C_ATOL·Σ |w_k| (1 + |c_k|), the scale of J's rounding.
        j_scale = np.maximum((np.abs(w) * (1.0 + np.abs(c_ref))).sum(axis=1), 1.0)
        upd("ort_vs_torch_cost_scaled", (e_j / j_scale).max())
        e_g = np.abs(dx_o.astype(np.float64) - dx_ref)
        upd("ort_vs_autograd_dcost_dx_abs", e_g.max())
        upd("ort_vs_autograd_dcost_dx_scaled", (e_g / row_scale).max())
        # Rows at a ReLU kink (float32 rounding puts a pre-activation on the other side of
        # 0 in one runtime) are counted against GRAD_KINK_FRACTION; the relative L2 error is
        # taken over the other rows, so one kink row in a small batch does not decide it.
        kink = (e_g / row_scale).max(axis=1) > GRAD_ATOL
        upd("ort_vs_autograd_dcost_dx_rel_l2",
            np.linalg.norm(e_g[~kink]) / max(np.linalg.norm(dx_ref[~kink]), 1e-30))
        worst["rows_over_grad_atol"] += int(kink.sum())
    worst["rows"] = int(sum(len(x) for x, _ in batches))
    limits = [("hand_vs_module_c_abs", 0.0), ("hand_vs_autograd_dcost_dx_scaled", HAND_ATOL),
              ("ort_vs_torch_c_scaled", C_ATOL), ("ort_vs_torch_cost_scaled", C_ATOL),
              ("ort_vs_autograd_dcost_dx_rel_l2", GRAD_ATOL),
              ("rows_over_grad_atol", int(GRAD_KINK_FRACTION * worst["rows"]))]
    for key, lim in limits:
        if not worst[key] <= lim:
            raise RuntimeError(f"{path}: {key} = {worst[key]:.3g} > {lim} ({worst})")
    return worst


def weight_rows(default_w, n: int, rng: np.random.Generator) -> np.ndarray:
    """Cost-weight rows: the default weights, then scaled defaults, then random weights of
    either sign on every output (so each output's gradient path is exercised)."""
    w0 = np.asarray(default_w, dtype=np.float64)
    rows = []
    for i in range(n):
        if i % 4 == 0:
            rows.append(w0)
        elif i % 4 == 1:
            rows.append(w0 * rng.uniform(0.5, 2.0, size=w0.shape))
        else:
            rows.append(rng.normal(0.0, 1.0, size=w0.shape))
    return np.asarray(rows, dtype=np.float32)


def _f32(a) -> list:
    a = np.asarray(a, dtype=np.float32)
    if a.ndim == 1:
        return [float(v) for v in a]
    return [[float(v) for v in row] for row in a]


def write_grad_fixture(module: CostGrad, path: str, onnx_name: str, x: np.ndarray,
                       w: np.ndarray) -> None:
    c, cost, dx = autograd_reference(module.model, x, w)
    fixture = {"model": onnx_name, "input_dim": int(x.shape[1]), "inputs": _f32(x),
               "w": _f32(w), "c": _f32(c), "cost": _f32(cost), "dcost_dx": _f32(dx)}
    if not all(np.isfinite(a).all() for a in (c, cost, dx)):
        raise RuntimeError(f"{path}: non-finite reference values")
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(fixture, f)
        f.write("\n")


def add_grad_field(json_path: str, grad_name: str, indent: int) -> None:
    """Sets `"grad_onnx": grad_name` in a metadata file (inserted after `"onnx"`), leaving every
    other key and the formatting (`json.dump(indent=indent)`) as they were."""
    with open(json_path) as f:
        text = f.read()
    meta = json.loads(text)
    if json.dumps(meta, indent=indent) + "\n" != text:
        raise RuntimeError(f"{json_path}: not formatted as json.dump(indent={indent}); "
                           "refusing to rewrite it")
    meta.pop("grad_onnx", None)
    out = {}
    for k, v in meta.items():
        out[k] = v
        if k == "onnx":
            out["grad_onnx"] = grad_name
    with open(json_path, "w") as f:
        json.dump(out, f, indent=indent)
        f.write("\n")


def fd_check(sess_fwd, x: np.ndarray, w: np.ndarray, dx: np.ndarray, cols,
             step: float = 3e-4) -> dict:
    """Central finite differences of J = Σ w·c through the forward ONNX model (float32),
    h = step·max(1, |x_j|): relative L2 error and cosine of the FD vs analytic gradient over
    `cols` (all rows together). Larger steps cross ReLU kinks (the shipped model: 8 % relative
    L2 error on the lookahead block at 1e-2, 0.6 % at 3e-4)."""
    fd = np.zeros((len(x), len(cols)))
    for n, j in enumerate(cols):
        h = step * np.maximum(1.0, np.abs(x[:, j].astype(np.float64)))
        xp, xm = x.copy(), x.copy()
        xp[:, j] += h.astype(np.float32)
        xm[:, j] -= h.astype(np.float32)
        hp = xp[:, j].astype(np.float64) - x[:, j]
        hm = x[:, j].astype(np.float64) - xm[:, j]
        (cp,) = sess_fwd.run(["c"], {"x": xp})
        (cm,) = sess_fwd.run(["c"], {"x": xm})
        jp = (cp.astype(np.float64) * w).sum(1)
        jm = (cm.astype(np.float64) * w).sum(1)
        fd[:, n] = (jp - jm) / (hp + hm)
    an = dx[:, cols].astype(np.float64)
    rel = np.linalg.norm(fd - an) / max(np.linalg.norm(an), 1e-30)
    cos = float((fd * an).sum() / max(np.linalg.norm(fd) * np.linalg.norm(an), 1e-30))
    return {"rel_l2": float(rel), "cosine": cos}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("metadata", help="model metadata <name>.json (its ONNX file is next to it)")
    p.add_argument("--checkpoint", help="training checkpoint to cross-check against the ONNX")
    p.add_argument("--val", help="validation dataset folder for the export check (optional)")
    p.add_argument("--rows", type=int, default=16, help="rows of the parity fixture")
    p.add_argument("--indent", type=int, default=1, help="JSON indent of the metadata file")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import onnxruntime as ort

    with open(args.metadata) as f:
        meta = json.load(f)
    name = meta["name"]
    base = os.path.dirname(os.path.abspath(args.metadata))
    onnx_path = os.path.join(base, meta["onnx"])
    init = onnx_initializers(onnx_path)
    model = taco_mlp_from_state(init)
    source = onnx_path
    if args.checkpoint:
        ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)["state_dict"]
        diff = same_state(ck, init)
        if diff:
            print(f"WARNING: {args.checkpoint} differs from {onnx_path} in {diff}: "
                  f"using the ONNX initializers")
        else:
            model = taco_mlp_from_state(ck)
            source = args.checkpoint
            print(f"{args.checkpoint}: bit-identical to the initializers of {onnx_path}")
    # The module must reproduce the shipped model's parity fixture (PyTorch outputs) exactly.
    fix_path = os.path.join(base, "fixtures", f"{name}_parity.json")
    with open(fix_path) as f:
        fix = json.load(f)
    fx = np.asarray(fix["inputs"], dtype=np.float32)
    with torch.no_grad():
        c_mod = model(torch.from_numpy(fx)).numpy()
    if not np.array_equal(c_mod, np.asarray(fix["outputs"], dtype=np.float32)):
        raise RuntimeError(f"the module from {source} does not reproduce {fix_path} exactly")
    sess_fwd = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    (c_fwd,) = sess_fwd.run(["c"], {"x": fx})
    print(f"module from {source}: reproduces {fix_path} bit-exactly; forward ort vs module "
          f"max |diff| {np.abs(c_fwd - c_mod).max():.3g}")

    module = CostGrad(model)
    grad_name = f"{name}_grad.onnx"
    grad_path = os.path.join(base, grad_name)
    export_grad_onnx(module, grad_path)
    rng = np.random.default_rng(20240601)
    if args.val:
        from . import data as D
        from .export import parity_batches

        val = D.load_dataset(args.val, name, verify_sha256=False, limit=50000)
        xs = parity_batches(val.x, meta["gain_bounds"], rng)
    else:
        xs = [fx, fx[:1], fx[:7]]
    batches = [(x, weight_rows(meta["default_cost_weights"], len(x), rng)) for x in xs]
    batches.append((fx, weight_rows(meta["default_cost_weights"], len(fx), rng)))
    stats = check_grad(module, grad_path, batches)
    print(f"{grad_path}: {json.dumps(stats)}")

    # Fixture: the first rows of the parity fixture minus its edge rows, plus the edge rows
    # (the last 6: gains at their bounds, hover, fastest state; several hit the clamp).
    n_edge = min(6, args.rows // 2)
    fx_rows = np.vstack([fx[:args.rows - n_edge], fx[len(fx) - n_edge:]])
    w_rows = weight_rows(meta["default_cost_weights"], len(fx_rows), np.random.default_rng(7))
    write_grad_fixture(module, os.path.join(base, "fixtures", f"{name}_grad_parity.json"),
                       grad_name, fx_rows, w_rows)
    _, _, dx = autograd_reference(model, fx_rows, w_rows)
    la = list(range(18, model.d_in))
    print(f"finite differences (lookahead block, {len(fx_rows)} rows): "
          f"{fd_check(sess_fwd, fx_rows, w_rows.astype(np.float64), dx, la)}; "
          f"all columns: {fd_check(sess_fwd, fx_rows, w_rows.astype(np.float64), dx, range(model.d_in))}")
    add_grad_field(args.metadata, grad_name, args.indent)
    print(f"{args.metadata}: grad_onnx = {grad_name!r}")


if __name__ == "__main__":
    main()
