"""An amortised gain proposal π(o, τ̄, w) → K gain candidates, trained through F̂ (issue 14:
swarm-scale decisions).

The paper's search spends 1 280 rows of F̂ per decision to find argmin_g wᵀF̂(g, o, τ̄). The
proposal network learns that argmin once, offline (amortised optimisation, Amos 2022): its
loss is the predicted cost of its own output, L = log J with J = wᵀ F̂(π(o, τ̄, w), o, τ̄)
(the log makes every state's relative improvement count alike; plain J is dominated by the
states with large errors), minimised by gradient descent through the frozen F̂ over many
states. It has K heads (several basins of the cost landscape); the loss is a relaxed
winner-takes-all over them, (1 − ε) min_k L_k + ε mean_k L_k (Guzman-Rivera et al. 2012; the
ε term keeps every head alive). The server's
proposal search evaluates the K proposals, the nominal and the current gains on F̂, then
refines the best by a few Gaussian perturbations on F̂ (taco-tuner `proposal_search`): no
random search over the whole box.

Gains are squashed into the model's bounds (g = lo + sigmoid(z) · (hi − lo)), so every output is
admissible. The cost weights w are an input: half of the training rows use the model's default
weights, the others the defaults scaled per measure by a log-uniform factor in [1/3, 3]
(requests may weight measures differently; the search on F̂ uses the request's weights anyway).
States come from a `taco-sim datagen` folder (its o and τ̄ only; gains and measures are not
used).

Contract (models/taco-model `Proposer`): single-file ONNX, opset 17, input "x" float32
[batch, 81] = [o (10) | τ̄ (63) | w (8)] in the layout of the metadata's `input_layout`, output
"g" float32 [batch, K, 8] in physical units inside `gain_bounds`; metadata `<name>.json` of
format `taco-proposal/1`, naming the predictor it was trained through (and that file's
sha256); fixture `fixtures/<name>_parity.json` = {"model", "input_dim", "heads", "inputs",
"outputs"}.

Resumable: `--run-dir` holds a checkpoint after every epoch; rerunning the same command
continues where it stopped.

    python -m models.train.proposal --predictor models/full.json \
        --states /work/data/distill_states --out models --run-dir /work/runs/proposal
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import shlex
import sys
import time

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")  # CPU unless asked otherwise

import numpy as np  # noqa: E402
import torch  # noqa: E402

from . import data as D  # noqa: E402
from .export import OPSET, write_json  # noqa: E402
from .grad import onnx_initializers, taco_mlp_from_state  # noqa: E402

FORMAT = "taco-proposal/1"
#: taco_core::Gains::NOMINAL (the Crazyflie preset's gains, RotorPy's SE3Control).
NOMINAL_GAINS = [6.5, 6.5, 15.0, 4.0, 4.0, 9.0, 544.0, 46.64]
WEIGHT_NAMES = [f"w_{m}" for m in D.MEASURE_NAMES]
PARITY_ATOL = 1e-4


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--predictor", required=True, help="metadata JSON of F̂ (full.json)")
    p.add_argument("--states", required=True, help="datagen folder whose states are used")
    p.add_argument("--states-limit", type=int, default=300_000)
    p.add_argument("--extra-states", nargs="*", default=[],
                   help="more datagen/taco-dagger folders whose states join the training set "
                        "only (validation stays the tail of --states); a dataset with "
                        "gains_per_state G > 1 gives each state once (its group's first row)")
    p.add_argument("--extra-limit", type=int, default=0,
                   help="states taken from each --extra-states folder (0: all)")
    p.add_argument("--val-states", type=int, default=20_000,
                   help="the last states, held out for validation")
    p.add_argument("--heads", type=int, default=4, help="K proposals per query")
    p.add_argument("--wta-eps", type=float, default=0.05)
    p.add_argument("--loss", choices=["log_j", "j"], default="log_j",
                   help="log_j: log J per head (every state's relative improvement counts "
                        "alike); j: J itself (dominated by the states with large errors)")
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--init-from", help="an exported proposal (.onnx) to fine-tune instead of a "
                                       "fresh network (its widths and heads are kept)")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--time-budget-s", type=float, default=0.0,
                   help="stop after this many seconds of training in this run (0: none)")
    p.add_argument("--compare-states", type=int, default=400,
                   help="validation states on which the proposal search is compared with the "
                        "paper's 1 280-row random search on F̂ (0: skip)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--search-budget", nargs=3, metavar=("N_R", "ITERATIONS", "STD"),
                   help="the proposal search's budget chosen for this π on closed-loop "
                        "validation flights, written as the metadata's `search_budget` (the "
                        "server's Proposal-mode default for its predictor; without it the "
                        "server's 24 × 1, σ 0.1)")
    p.add_argument("--name", default="full_proposal", help="output file stem")
    p.add_argument("--out", help="export folder (the models folder)")
    p.add_argument("--run-dir", required=True)
    return p.parse_args(argv)


class ProposalNet(torch.nn.Module):
    """[o | τ̄ | w] → K gain vectors inside the bounds."""

    def __init__(self, in_mean, in_std, lo, hi, hidden, heads: int):
        super().__init__()
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        self.register_buffer("in_mean", f32(in_mean))
        self.register_buffer("in_std", f32(in_std))
        self.register_buffer("lo", f32(lo))
        self.register_buffer("width", f32(np.asarray(hi) - np.asarray(lo)))
        layers, d = [], len(in_mean)
        for h in hidden:
            layers += [torch.nn.Linear(d, h), torch.nn.ReLU()]
            d = h
        layers.append(torch.nn.Linear(d, heads * 8))
        self.net = torch.nn.Sequential(*layers)
        self.heads, self.d_in, self.hidden = heads, len(in_mean), tuple(hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.net((x - self.in_mean) / self.in_std).reshape(-1, self.heads, 8)
        return self.lo + torch.sigmoid(z) * self.width


def proposal_from_onnx(path: str) -> ProposalNet:
    """The ProposalNet of an exported file (its initializers are the state dict)."""
    init = onnx_initializers(path)
    n_lin = sum(1 for k in init if k.startswith("net.") and k.endswith(".weight"))
    hidden = [init[f"net.{2 * i}.weight"].shape[0] for i in range(n_lin - 1)]
    heads = init[f"net.{2 * (n_lin - 1)}.weight"].shape[0] // 8
    lo = init["lo"]
    net = ProposalNet(init["in_mean"], init["in_std"], lo, lo + init["width"], hidden, heads)
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in init.items()})
    return net.eval()


def sample_weights(w0: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Half default rows, half defaults scaled per measure by a factor in [1/3, 3]."""
    f = np.exp(rng.uniform(-math.log(3.0), math.log(3.0), size=(n, len(w0))))
    keep = rng.random(n) < 0.5
    f[keep] = 1.0
    return (w0[None, :] * f).astype(np.float32)


def cost(model, g: torch.Tensor, ctx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """J = wᵀF̂(g, o, τ̄) for g [B, K, 8], ctx [B, 73], w [B, 8] → [B, K]."""
    b, k, _ = g.shape
    x = torch.cat([g, ctx[:, None, :].expand(b, k, ctx.shape[1])], dim=2).reshape(b * k, -1)
    return (model(x).reshape(b, k, -1) * w[:, None, :]).sum(dim=2)


def flops_per_row(d_in: int, hidden, n_out: int) -> int:
    dims = [d_in, *hidden, n_out]
    return sum(2 * a * b for a, b in zip(dims, dims[1:]))


def load_states(folder: str, limit: int, variant: str = "full") -> np.ndarray:
    """The predictor's context after the gains ([o | τ̄], and the airframe for
    "full_airframe") of a dataset's states, float32: one row per state (every G-th row of a
    dataset with gains_per_state G), the first `limit` states (0: all)."""
    with open(os.path.join(folder, "manifest.json")) as f:
        g = int(json.load(f).get("config", {}).get("gains_per_state", 1))
    if variant == "full":  # memory-mapped: the 8 M-row sets never build their whole input matrix
        obs = np.load(os.path.join(folder, "obs.npy"), mmap_mode="r")[::g]
        la = np.load(os.path.join(folder, "lookahead.npy"), mmap_mode="r")[::g]
        n = len(obs) if limit <= 0 else min(limit, len(obs))
        ctx = np.concatenate([np.asarray(obs[:n]), np.asarray(la[:n]).reshape(n, -1)], 1)
    else:
        ds = D.load_dataset(folder, variant, verify_sha256=False,
                            limit=None if limit <= 0 else limit * g)
        ctx = ds.x[::g, len(D.GAIN_NAMES):]
        ctx = ctx if limit <= 0 else ctx[:limit]
    ctx = np.ascontiguousarray(ctx, dtype=np.float32)
    if not np.isfinite(ctx).all():
        raise SystemExit(f"{folder}: states with non-finite values")
    return ctx


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@torch.no_grad()
def random_search(model, ctx, w, lo, hi, n, n_r, iterations, std, gen):
    """The paper's search (taco-tuner `search`) in torch: returns the best J per state."""
    v = ctx.shape[0]
    width = hi - lo
    best_g, best_j = None, torch.full((v,), float("inf"))
    for rnd in range(iterations + 1):
        parts = [lo + torch.rand(v, n, 8, generator=gen) * width]
        if rnd > 0:
            parts.insert(0, (best_g[:, None] + torch.randn(v, n_r, 8, generator=gen)
                             * std * width).clamp(lo, hi))
        g = torch.cat(parts, 1)
        j = cost(model, g, ctx, w)
        jm, arg = j.min(1)
        better = jm < best_j
        cand = g[torch.arange(v), arg]
        best_g = cand if best_g is None else torch.where(better[:, None], cand, best_g)
        best_j = torch.where(better, jm, best_j)
    return best_j


@torch.no_grad()
def proposal_search(model, net, ctx, w, lo, hi, n_r, iterations, std, gen):
    """taco-tuner `proposal_search` in torch (without current gains): the K proposals and the
    nominal gains, then `iterations` rounds of n_r perturbations of the best so far."""
    v = ctx.shape[0]
    width = hi - lo
    g = torch.cat([net(torch.cat([ctx, w], 1)),
                   torch.tensor(NOMINAL_GAINS).expand(v, 1, 8)], 1)
    j = cost(model, g, ctx, w)
    best_j, arg = j.min(1)
    best_g = g[torch.arange(v), arg]
    for _ in range(iterations):
        g = (best_g[:, None] + torch.randn(v, n_r, 8, generator=gen) * std * width).clamp(lo, hi)
        j = cost(model, g, ctx, w)
        jm, arg = j.min(1)
        better = jm < best_j
        best_g = torch.where(better[:, None], g[torch.arange(v), arg], best_g)
        best_j = torch.where(better, jm, best_j)
    return best_j


def compare(model, net, ctx, w0, lo, hi, n_states, seed) -> dict:
    """Predicted J of the proposal searches against the paper's 1 280-row search on F̂
    (default weights, validation states)."""
    ctx = ctx[:n_states]
    w = torch.as_tensor(w0, dtype=torch.float32).expand(len(ctx), 8)
    gen = torch.Generator().manual_seed(seed)
    ref = torch.cat([random_search(model, ctx[i:i + 50], w[i:i + 50], lo, hi, 256, 256, 2, 0.05,
                                   gen) for i in range(0, len(ctx), 50)])
    out = {"states": len(ctx), "random_search_1280": {"mean_j": float(ref.mean())}}
    for n_r, it, std in [(0, 0, 0.05), (16, 1, 0.05), (32, 1, 0.1), (48, 1, 0.1), (24, 2, 0.1),
                         (24, 2, 0.05), (32, 2, 0.1), (64, 1, 0.1)]:
        j = proposal_search(model, net, ctx, w, lo, hi, n_r, it, std, gen)
        rel = ((j - ref) / ref.abs()).numpy()
        out[f"proposal_{n_r}x{it}_std{std}"] = {
            "rows_per_vehicle": net.heads + 1 + n_r * it,
            "mean_j": float(j.mean()),
            "mean_rel_j_above_search": float(rel.mean()),
            "median_rel_j_above_search": float(np.median(rel)),
            "fraction_at_least_as_good": float((j <= ref).float().mean()),
        }
        log(f"  {n_r}×{it} σ {std}: mean J {float(j.mean()):.4f} vs search {float(ref.mean()):.4f}"
            f" ({rel.mean():+.3f}), ≤ search on {float((j <= ref).float().mean()):.2f}")
    return out


def export(net: ProposalNet, path: str) -> None:
    import onnx

    net = net.eval()
    torch.onnx.export(net, (torch.zeros(2, net.d_in),), path, input_names=["x"],
                      output_names=["g"], dynamic_axes={"x": {0: "batch"}, "g": {0: "batch"}},
                      opset_version=OPSET, dynamo=False)
    onnx.checker.check_model(onnx.load(path))


def parity(net: ProposalNet, path: str, x: np.ndarray) -> float:
    import onnxruntime as ort

    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    (g_ort,) = sess.run(["g"], {"x": x})
    with torch.no_grad():
        g_t = net(torch.from_numpy(x)).numpy()
    err = float(np.max(np.abs(g_ort - g_t) / np.maximum(1.0, np.abs(g_t))))
    if not err <= PARITY_ATOL:
        raise RuntimeError(f"{path}: onnxruntime differs from torch by {err:.3g}")
    return err


def search_budget(arg) -> dict:
    """`--search-budget N_R ITERATIONS STD` as the metadata's `search_budget` (taco-model
    `ProposalBudget`, checked by the server like a request's budget)."""
    n_r, iterations, std = int(arg[0]), int(arg[1]), float(arg[2])
    if n_r < 0 or iterations < 0 or not 0 < std <= 1:
        raise SystemExit(f"--search-budget: N_R, ITERATIONS >= 0 and STD in (0, 1], got {arg}")
    return {"perturbations": n_r, "iterations": iterations, "perturbation_std": std}


def write_model(net: ProposalNet, out: str, name: str, predictor_json: str,
                fixture_rows: np.ndarray, extra: dict) -> tuple[str, float]:
    """Exports `net` as `<out>/<name>.onnx` with its metadata `<name>.json` (naming the
    predictor `predictor_json` and its ONNX file's sha256) and the parity fixture
    `<out>/fixtures/<name>_parity.json` on `fixture_rows`; returns (onnx path, parity error)."""
    with open(predictor_json) as f:
        pmeta = json.load(f)
    onnx_path = os.path.join(os.path.dirname(predictor_json), pmeta["onnx"])
    onnx_out = os.path.join(out, f"{name}.onnx")
    export(net, onnx_out)
    err = parity(net, onnx_out, fixture_rows)
    with torch.no_grad():
        fx_out = net(torch.from_numpy(fixture_rows)).numpy()
    fixture = {"model": f"{name}.onnx", "input_dim": int(fixture_rows.shape[1]),
               "heads": net.heads, "inputs": [[float(v) for v in r] for r in fixture_rows],
               "outputs": [[[float(v) for v in g] for g in r] for r in fx_out]}
    os.makedirs(os.path.join(out, "fixtures"), exist_ok=True)
    with open(os.path.join(out, "fixtures", f"{name}_parity.json"), "w") as f:
        json.dump(fixture, f)
        f.write("\n")
    meta = {
        "format": FORMAT,
        "name": name,
        "onnx": f"{name}.onnx",
        "input_name": "x",
        "output_name": "g",
        "input_dim": int(net.d_in),
        "input_layout": pmeta["input_layout"][8:] + WEIGHT_NAMES,
        "heads": net.heads,
        "gain_names": D.GAIN_NAMES,
        "gain_bounds": pmeta["gain_bounds"],
        "predictor": {"metadata": os.path.basename(predictor_json), "onnx": pmeta["onnx"],
                      "onnx_sha256": sha256(onnx_path)},
        "flops_per_row": flops_per_row(net.d_in, net.hidden, net.heads * 8),
        "parity_max_rel_err": err,
        **extra,
    }
    write_json(os.path.join(out, f"{name}.json"), meta)
    return onnx_out, err


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    os.makedirs(args.run_dir, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)

    with open(args.predictor) as f:
        pmeta = json.load(f)
    onnx_path = os.path.join(os.path.dirname(args.predictor), pmeta["onnx"])
    model = taco_mlp_from_state(onnx_initializers(onnx_path)).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    bounds = np.asarray(pmeta["gain_bounds"], dtype=np.float32)
    lo, hi = torch.from_numpy(bounds[:, 0].copy()), torch.from_numpy(bounds[:, 1].copy())
    w0 = np.asarray(pmeta["default_cost_weights"], dtype=np.float32)
    variant = D.variant_of(pmeta)
    if variant not in ("full", "full_airframe"):
        raise SystemExit(f"{args.predictor}: not a Full or FullAirframe model (its context is "
                         f"{pmeta['input_layout'][8:11]}…)")

    ctx = load_states(args.states, args.states_limit, variant)
    n = len(ctx)
    n_val = args.val_states
    extra_ctx = [load_states(d, args.extra_limit, variant) for d in args.extra_states]
    c_tr = torch.from_numpy(np.concatenate([ctx[:-n_val], *extra_ctx]))
    c_va = torch.from_numpy(ctx[-n_val:])
    if extra_ctx:
        log(f"{len(c_tr)} training states ({n - n_val} from {args.states}, "
            + ", ".join(f"{len(e)} from {d}" for e, d in zip(extra_ctx, args.extra_states))
            + f"), {n_val} validation states")
    w_tr = torch.from_numpy(sample_weights(w0, len(c_tr), rng))
    w_va = torch.as_tensor(w0).expand(n_val, 8)
    in_all = torch.cat([c_tr, w_tr], 1)
    in_mean, in_std = in_all.mean(0), in_all.std(0).clamp_min(1e-6)
    hidden = [int(h) for h in args.hidden.split(",") if h]
    if args.init_from:
        # A warm start: an exported π (its weights and input standardisation) fine-tuned
        # through this F̂, e.g. when F̂ is retrained and π's training states are not at hand.
        net = proposal_from_onnx(args.init_from).train()
        if net.d_in != in_all.shape[1] or not np.allclose(net.lo.numpy(), bounds[:, 0]) \
                or not np.allclose((net.lo + net.width).numpy(), bounds[:, 1]):
            raise SystemExit(f"--init-from {args.init_from}: its inputs or gain bounds differ "
                             f"from {args.predictor}'s")
        hidden, args.heads = list(net.hidden), net.heads
        log(f"warm start from {args.init_from} ({hidden}, {net.heads} heads)")
    else:
        net = ProposalNet(in_mean.numpy(), in_std.numpy(), bounds[:, 0], bounds[:, 1], hidden,
                          args.heads)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    steps_per_epoch = len(c_tr) // args.batch
    total = steps_per_epoch * args.epochs
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=total)
    ckpt_path = os.path.join(args.run_dir, "checkpoint.pt")
    state = {"epoch": 0, "history": [], "train_s": 0.0}
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        net.load_state_dict(ck["net"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        state = ck["state"]
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed at epoch {state['epoch']} from {ckpt_path}")

    @torch.no_grad()
    def val_j() -> tuple[float, float]:
        js = []
        for i in range(0, n_val, 4096):
            c, w = c_va[i:i + 4096], w_va[i:i + 4096]
            js.append(cost(model, net(torch.cat([c, w], 1)), c, w).min(1).values)
        jn = cost(model, torch.tensor(NOMINAL_GAINS).expand(len(c_va[:4096]), 1, 8),
                  c_va[:4096], w_va[:4096]).mean()
        return float(torch.cat(js).mean()), float(jn)

    t_run = time.time()
    eps = args.wta_eps
    while state["epoch"] < args.epochs:
        if args.time_budget_s and time.time() - t_run > args.time_budget_s:
            log("time budget reached; rerun the same command to continue")
            break
        t0 = time.time()
        net.train()
        perm = torch.randperm(len(c_tr))
        tot = 0.0
        for i in range(steps_per_epoch):
            idx = perm[i * args.batch:(i + 1) * args.batch]
            c, w = c_tr[idx], w_tr[idx]
            j = cost(model, net(torch.cat([c, w], 1)), c, w)
            if args.loss == "log_j":
                j = torch.log(j.clamp_min(1e-6))
            loss = ((1 - eps) * j.min(1).values + eps * j.mean(1)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach())
        net.eval()
        vj, vn = val_j()
        state["epoch"] += 1
        state["train_s"] += time.time() - t0
        state["history"].append({"epoch": state["epoch"], "train_loss": tot / steps_per_epoch,
                                 "val_best_head_j": vj, "val_nominal_j": vn,
                                 "train_s": round(state["train_s"], 1)})
        log(f"epoch {state['epoch']}/{args.epochs}: train {tot / steps_per_epoch:.4f}, val J "
            f"{vj:.4f} (nominal {vn:.4f}), {state['train_s']:.0f} s")
        torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                    "state": state, "torch_rng": torch.get_rng_state()}, ckpt_path + ".tmp")
        os.replace(ckpt_path + ".tmp", ckpt_path)
    if state["epoch"] < args.epochs:
        return {"finished": False, "epoch": state["epoch"]}

    net.eval()
    summary = {"history": state["history"]}
    if args.compare_states:
        log(f"comparing with the 1 280-row search on {args.compare_states} validation states")
        summary["compare"] = compare(model, net, c_va, w0, lo, hi, args.compare_states,
                                     args.seed + 1)
    with open(os.path.join(args.run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    if not args.out:
        return summary

    fx_rows = np.ascontiguousarray(
        np.concatenate([ctx[-32:], sample_weights(w0, 32, np.random.default_rng(7))], 1))
    ds = json.load(open(os.path.join(args.states, "manifest.json")))
    extra = {
        "states": {"path_hint": args.states, "samples_used": n, "validation": n_val,
                   "seed": ds.get("config", {}).get("seed"),
                   "closed_loop_fraction": ds.get("config", {}).get("closed_loop_fraction"),
                   **({"extra": [{"path_hint": d, "states": len(e)}
                                 for d, e in zip(args.extra_states, extra_ctx)]}
                      if extra_ctx else {})},
        "training": {
            "loss": f"relaxed winner-takes-all over the heads of "
                    f"{'log ' if args.loss == 'log_j' else ''}J, J = wᵀF̂(π(o, τ̄, w), o, τ̄): "
                    f"(1 − {eps}) min_k L_k + {eps} mean_k L_k",
            "weights": "half the rows the default weights, half scaled per measure by "
                       "exp(U(−ln 3, ln 3))",
            "hidden": hidden, "init_from": args.init_from,
            "epochs": args.epochs, "batch": args.batch, "lr": args.lr,
            "lr_schedule": "one-cycle (torch OneCycleLR)", "optimizer": "Adam",
            "wall_time_s": round(state["train_s"], 1), "threads": args.threads,
            "history": state["history"],
            "torch_version": torch.__version__, "python_version": platform.python_version(),
            "seed": args.seed,
            "command": "python -m models.train.proposal " + shlex.join(sys.argv[1:]),
        },
        "compare": summary.get("compare"),
        **({"search_budget": search_budget(args.search_budget)} if args.search_budget else {}),
    }
    onnx_out, err = write_model(net, args.out, args.name, args.predictor, fx_rows, extra)
    log(f"exported {onnx_out} (parity {err:.2g}) and {args.name}.json")
    return summary


if __name__ == "__main__":
    main()
