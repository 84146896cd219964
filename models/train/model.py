"""The predictor F̂(g, o, τ̄) → c: an MLP with its input and output normalisation built in.

The exported graph takes raw inputs x (physical units, layout of `data.INPUT_LAYOUTS`) and
returns c in physical units: normalisation statistics are registered buffers, so the ONNX file
is self-contained.

Targets are trained in a transformed, standardised space. Per output i the transform is
    y_i = log(c_i + s_i)   for "log" outputs (s_i > 0 a shift), or  y_i = c_i  otherwise,
followed by z_i = (y_i − μ_i) / σ_i. The network predicts z; `forward` inverts both steps and
clamps c to the range of the training targets [c_min, c_max] (c_max is the crash penalty, so no
prediction is worse than a crash; without the clamp, exp() of an extrapolated y can produce
absurd values).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .data import mirror_columns

HIDDEN = (512, 512, 256, 256)
TARGET_TRANSFORMS = ("standard", "log1p", "log")
#: Index of mean_thrust_n, which can be negative (commanded collective thrust) and is never
#: log-transformed.
THRUST_INDEX = 5


class TargetTransform:
    """Forward transform c → y (numpy), parameterised by a mask of log outputs and shifts."""

    def __init__(self, kind: str, train_c: np.ndarray):
        if kind not in TARGET_TRANSFORMS:
            raise ValueError(f"unknown target transform {kind!r}; expected {TARGET_TRANSFORMS}")
        n_out = train_c.shape[1]
        self.kind = kind
        self.log_mask = np.zeros(n_out, dtype=bool)
        self.shift = np.zeros(n_out, dtype=np.float64)
        if kind != "standard":
            self.log_mask[:] = train_c.min(axis=0) >= 0.0
            self.log_mask[THRUST_INDEX] = False
            if kind == "log1p":
                self.shift[self.log_mask] = 1.0
            else:  # log(c + 1 % of the median): relative errors count, tiny values stay finite
                med = np.median(train_c, axis=0)
                self.shift[self.log_mask] = 0.01 * med[self.log_mask]
        # Output range (training targets) and the matching cap on y before exp().
        self.c_min = train_c.min(axis=0).astype(np.float64)
        self.c_max = train_c.max(axis=0).astype(np.float64)
        self.y_cap = np.where(self.log_mask, np.log(np.maximum(self.c_max + self.shift, 1e-30)),
                              0.0)

    @classmethod
    def of_model(cls, kind: str, model: "TacoMLP") -> "TargetTransform":
        """The transform a trained model was built with (from its buffers), for warm starts
        that keep the model's training space."""
        t = cls.__new__(cls)
        t.kind = kind
        t.log_mask = model.log_mask.numpy().astype(bool)
        t.shift = model.shift.double().numpy()
        t.c_min = model.c_min.double().numpy()
        t.c_max = model.c_max.double().numpy()
        t.y_cap = model.y_cap.double().numpy()
        return t

    def __call__(self, c: np.ndarray) -> np.ndarray:
        c = c.astype(np.float64)
        y = c.copy()
        y[:, self.log_mask] = np.log(c[:, self.log_mask] + self.shift[self.log_mask])
        return y

    def describe(self) -> dict:
        return {"kind": self.kind, "log_outputs": self.log_mask.tolist(),
                "shift": self.shift.tolist(), "output_min": self.c_min.tolist(),
                "output_max": self.c_max.tolist()}


#: Floor of the inputs the model takes the log of (`x_log_mask`): a 0 drag term stays finite.
LOG_INPUT_FLOOR = 1e-12


def log_inputs(x: np.ndarray, x_log_mask) -> np.ndarray:
    """The inputs as the network's standardisation sees them: log of the `x_log_mask` columns
    (the multi-airframe model's positive airframe parameters, spanning orders of magnitude)."""
    if x_log_mask is None or not np.any(x_log_mask):
        return x
    x = np.array(x, dtype=np.float64)
    m = np.asarray(x_log_mask, dtype=bool)
    x[:, m] = np.log(np.maximum(x[:, m], LOG_INPUT_FLOOR))
    return x


class TacoMLP(nn.Module):
    """MLP with ReLU hidden layers; raw x in, physical c out. With `x_log_mask`, the masked
    inputs enter as their log (before the standardisation, whose statistics are of the log)."""

    def __init__(self, x_mean, x_std, y_mean, y_std, log_mask, shift, y_cap, c_min, c_max,
                 hidden=HIDDEN, n_out: int = 8, x_log_mask=None, canonical: bool = False):
        super().__init__()
        d_in = len(x_mean)
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        if x_log_mask is not None and np.any(x_log_mask):
            self.register_buffer("x_log_mask",
                                 torch.as_tensor(np.asarray(x_log_mask, dtype=bool)))
        else:
            self.x_log_mask = None
        self.register_buffer("x_mean", f32(x_mean))
        self.register_buffer("x_std", f32(x_std))
        self.register_buffer("y_mean", f32(y_mean))
        self.register_buffer("y_std", f32(y_std))
        self.register_buffer("log_mask", torch.as_tensor(np.asarray(log_mask, dtype=bool)))
        self.register_buffer("shift", f32(shift))
        self.register_buffer("y_cap", f32(y_cap))
        self.register_buffer("c_min", f32(c_min))
        self.register_buffer("c_max", f32(c_max))
        layers, d = [], d_in
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        layers.append(nn.Linear(d, n_out))
        self.net = nn.Sequential(*layers)
        self.d_in, self.n_out, self.hidden = d_in, n_out, tuple(hidden)
        self.canonical = False
        if canonical:
            self.make_canonical()

    def make_canonical(self) -> None:
        """Maps every input to its canonical mirror image before the network sees it.

        An X quadrotor with a diagonal inertia flying a yaw-0 reference is symmetric under the
        mirrors x → −x and y → −y (and so under the half turn about z): the mirrored state,
        reference and rotor layout give the mirrored flight, with the same gains and the same
        measures (per-axis |error|, norms). The simulator reproduces this to 1e-15
        (taco-sim's test `mirrored_flights_mirror_each_other`). So F̂(g, o, τ̄) = F̂(g, Mo, Mτ̄)
        for the four mirrors M, and the network only needs to learn the quarter of the input
        space where the lookahead's mean displacement has x ≥ 0 and y ≥ 0: each input is
        flipped there (sign changes of some columns, the same for every candidate gain of a
        state, so a search's ranking is that of the canonical state). No extra FLOPs; part of
        the exported graph."""
        a, b, tx, ty = (torch.as_tensor(v, dtype=torch.float32)
                        for v in mirror_columns(self.d_in))
        self.register_buffer("canon_a", a)
        self.register_buffer("canon_b", b)
        self.register_buffer("canon_tau_x", tx)
        self.register_buffer("canon_tau_y", ty)
        self.canonical = True

    def canonical_signs(self, x: torch.Tensor) -> torch.Tensor:
        """The ±1 per element of `x` that maps each row to its canonical mirror image
        (`make_canonical`); constant between the mirror planes, so it is also the chain rule's
        factor from the canonical inputs' gradient to the raw inputs'."""
        one = torch.ones((), dtype=x.dtype)
        sx = torch.where((x * self.canon_tau_x).sum(dim=1, keepdim=True) < 0, -one, one)
        sy = torch.where((x * self.canon_tau_y).sum(dim=1, keepdim=True) < 0, -one, one)
        return (1 + self.canon_a * (sx - 1)) * (1 + self.canon_b * (sy - 1))

    def canonicalize(self, x: torch.Tensor) -> torch.Tensor:
        """`x` with every row mapped to its canonical mirror image (`make_canonical`)."""
        return x * self.canonical_signs(x)

    def normalized(self, x: torch.Tensor) -> torch.Tensor:
        """Standardised prediction z (the training space)."""
        if self.canonical:
            x = self.canonicalize(x)
        if self.x_log_mask is not None:
            x = torch.where(self.x_log_mask, torch.log(torch.clamp(x, min=LOG_INPUT_FLOOR)), x)
        return self.net((x - self.x_mean) / self.x_std)

    def physical(self, z: torch.Tensor) -> torch.Tensor:
        """c in physical units from a standardised prediction z (inverse transform + clamp)."""
        y = z * self.y_std + self.y_mean
        c_log = torch.exp(torch.minimum(y, self.y_cap)) - self.shift
        c = torch.where(self.log_mask, c_log, y)
        return torch.minimum(torch.maximum(c, self.c_min), self.c_max)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.physical(self.normalized(x))


def model_from_state_dict(sd: dict) -> TacoMLP:
    """A model with the shapes, normalisation and weights of a saved state dict."""
    linear = sorted(int(k.split(".")[1]) for k in sd
                    if k.startswith("net.") and k.endswith(".weight"))
    hidden = [sd[f"net.{i}.weight"].shape[0] for i in linear[:-1]]
    n = lambda k: sd[k].numpy()  # noqa: E731
    m = TacoMLP(n("x_mean"), n("x_std"), n("y_mean"), n("y_std"), n("log_mask"), n("shift"),
                n("y_cap"), n("c_min"), n("c_max"), hidden=hidden, n_out=sd["y_mean"].shape[0],
                x_log_mask=n("x_log_mask") if "x_log_mask" in sd else None,
                canonical="canon_a" in sd)
    m.load_state_dict(sd)
    return m


def input_stats(x_train: np.ndarray, x_log_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the (log-masked) inputs; constant features pass through unscaled."""
    xs = log_inputs(x_train, x_log_mask)
    x_mean = xs.mean(axis=0, dtype=np.float64)
    x_std = xs.std(axis=0, dtype=np.float64)
    return x_mean, np.where(x_std < 1e-6, 1.0, x_std)


def expand_inputs(model: TacoMLP, x_train: np.ndarray, x_log_mask) -> TacoMLP:
    """`model` with inputs appended (the columns of `x_train` beyond the model's): their
    standardisation from the training set and zero first-layer weights, so the expanded model
    predicts exactly what `model` does until training gives the new inputs weight (a warm
    start of the multi-airframe model from the single-airframe one)."""
    d_old, d_new = model.d_in, x_train.shape[1]
    if d_new <= d_old:
        raise ValueError(f"expand_inputs: {d_new} columns, the model already takes {d_old}")
    mask = np.asarray(x_log_mask if x_log_mask is not None else np.zeros(d_new, bool), bool)
    if mask[:d_old].any():
        raise ValueError("expand_inputs: only the new inputs may be log-transformed")
    mean_new, std_new = input_stats(x_train[:, d_old:], mask[d_old:])
    b = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    out = TacoMLP(np.concatenate([b["x_mean"], mean_new]), np.concatenate([b["x_std"], std_new]),
                  b["y_mean"], b["y_std"], b["log_mask"], b["shift"], b["y_cap"], b["c_min"],
                  b["c_max"], hidden=model.hidden, n_out=model.n_out, x_log_mask=mask,
                  canonical=model.canonical)
    sd = out.state_dict()
    for k, v in model.state_dict().items():
        if k.startswith("net."):
            sd[k] = v.clone()
    w0 = model.net[0].weight.detach()
    sd["net.0.weight"] = torch.cat([w0, torch.zeros(w0.shape[0], d_new - d_old)], dim=1)
    out.load_state_dict(sd)
    return out


def widen_hidden(model: TacoMLP, hidden, seed: int = 0) -> TacoMLP:
    """`model` with wider hidden layers (`hidden[i]` >= its widths, same depth) that predicts
    what `model` does, up to float rounding: each new unit gets random incoming weights
    (PyTorch's default initialisation of the layer it joins, drawn with `seed`) and zero
    outgoing weights, so the new units are active but unused until training gives them weight.
    The warm start of a wider predictor (the 0.5 M-parameter MLP underfits, docs/results.md)
    from a trained one; the function-preserving growth of Net2Net (Chen et al. 2016) without
    its symmetric copies."""
    hidden = tuple(int(h) for h in hidden)
    if len(hidden) != len(model.hidden) or any(h < o for h, o in zip(hidden, model.hidden)):
        raise ValueError(f"widen_hidden: {list(hidden)} must be as deep as and no narrower "
                         f"than {list(model.hidden)}")
    b = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    torch.manual_seed(seed)
    out = TacoMLP(b["x_mean"], b["x_std"], b["y_mean"], b["y_std"], b["log_mask"], b["shift"],
                  b["y_cap"], b["c_min"], b["c_max"], hidden=hidden, n_out=model.n_out,
                  x_log_mask=b.get("x_log_mask"), canonical=model.canonical)
    sd = out.state_dict()
    old_lin = [m for m in model.net if isinstance(m, nn.Linear)]
    new_idx = [i for i, m in enumerate(out.net) if isinstance(m, nn.Linear)]
    for layer, (old, i) in enumerate(zip(old_lin, new_idx)):
        w, bias = sd[f"net.{i}.weight"].clone(), sd[f"net.{i}.bias"].clone()
        n_o, n_i = old.weight.shape
        w[:n_o, :n_i] = old.weight.detach()
        bias[:n_o] = old.bias.detach()
        w[:n_o, n_i:] = 0.0  # the old units ignore the previous layer's new units
        if layer == len(old_lin) - 1:  # the output layer: the new units' outgoing weights
            w[:, n_i:] = 0.0
        sd[f"net.{i}.weight"], sd[f"net.{i}.bias"] = w, bias
    out.load_state_dict(sd)
    return out


def widen_output_range(model: TacoMLP, c_lo: np.ndarray, c_hi: np.ndarray) -> None:
    """Widens the model's output clamp [c_min, c_max] (and the cap y_cap of its log outputs) to
    hold [c_lo, c_hi] as well; the transform's log mask and shifts stay."""
    with torch.no_grad():
        lo = np.minimum(model.c_min.double().numpy(), c_lo)
        hi = np.maximum(model.c_max.double().numpy(), c_hi)
        mask = model.log_mask.numpy().astype(bool)
        cap = np.where(mask, np.log(np.maximum(hi + model.shift.double().numpy(), 1e-30)), 0.0)
        model.c_min.copy_(torch.as_tensor(lo, dtype=torch.float32))
        model.c_max.copy_(torch.as_tensor(hi, dtype=torch.float32))
        model.y_cap.copy_(torch.as_tensor(cap, dtype=torch.float32))


def restandardise_outputs(model: TacoMLP, y_train: np.ndarray) -> None:
    """Moves the model's output standardisation to the mean and std of `y_train` (transformed
    targets) and rescales its last layer so that every prediction stays the same: z' = (z σ + μ
    − μ') / σ'. For a warm start on data whose measures span another range (the larger
    airframes' thrust and moments), which would otherwise sit hundreds of σ out."""
    mu = y_train.mean(axis=0)
    sd = y_train.std(axis=0)
    sd = np.where(sd < 1e-12, 1.0, sd)
    with torch.no_grad():
        mu_old, sd_old = model.y_mean.double(), model.y_std.double()
        mu_t, sd_t = torch.as_tensor(mu), torch.as_tensor(sd)
        last = model.net[-1]
        scale = (sd_old / sd_t)
        last.weight.copy_((last.weight.double() * scale[:, None]).float())
        last.bias.copy_(((last.bias.double() * sd_old + mu_old - mu_t) / sd_t).float())
        model.y_mean.copy_(mu_t.float())
        model.y_std.copy_(sd_t.float())


def build_model(x_train: np.ndarray, c_train: np.ndarray, transform: TargetTransform,
                x_log_mask=None, hidden=HIDDEN) -> TacoMLP:
    """A fresh model whose normalisation statistics come from the training set."""
    x_mean, x_std = input_stats(x_train, x_log_mask)
    y = transform(c_train)
    y_mean, y_std = y.mean(axis=0), y.std(axis=0)
    y_std = np.where(y_std < 1e-12, 1.0, y_std)
    return TacoMLP(x_mean, x_std, y_mean, y_std, transform.log_mask, transform.shift,
                   transform.y_cap, transform.c_min, transform.c_max, hidden=hidden,
                   x_log_mask=x_log_mask)
