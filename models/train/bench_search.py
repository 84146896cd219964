"""PyTorch baseline for the OptimizeGains search: latency of the same batched random search
(server/taco-tuner/src/lib.rs `search`) written in idiomatic PyTorch, on this machine's CPU.

What it measures, for each torch thread count (``torch.set_num_threads``):

1. **torch search** — one request end to end: numpy context [V, D−8] and weights [V, 8] in,
   chosen gains / predicted c / cost out as numpy. Inside, everything is torch (float32,
   ``torch.inference_mode``): round 0 draws N uniform samples in the gain bounds per vehicle;
   each of the ``iterations`` further rounds draws N_r Gaussian perturbations of the
   best-so-far (std = perturbation_std × bound width, clamped to the bounds; uniform while a
   vehicle has no finite prediction yet) plus N fresh uniform samples; every round is ONE
   batched forward pass of all candidates of all vehicles through `TacoMLP`, J = wᵀc, the
   best finite J is kept (ties keep the earlier candidate, as in Rust). Reported: p50 / p99 /
   mean ms over ``--requests`` timed requests after ``--warmup`` untimed ones.
2. **onnxruntime** — ``InferenceSession(full.onnx)`` with intra_op_num_threads = threads
   (inter-op 1, sequential): (a) the search's three forward passes (V·N, V·(N+N_r),
   V·(N+N_r) rows; 256 + 512 + 512 = 1280 rows per vehicle at the default budget), inputs
   prepared beforehand, i.e. the model-evaluation part of a request only; (b) one pass of all
   V·1280 rows as a single batch.
3. **GEMM rate** — ``torch.mm`` with the network's own weight matrices (x @ Wᵀ, the layout
   ``nn.Linear`` uses) on its five layer shapes at batch = rows of one request (1280 per
   vehicle): GFLOP/s = 2·rows·Σ in·out / time. The **FLOP floor** = rows × MLP FLOPs per row
   (2·Σ in·out over the 5 layers, bias/ReLU/normalisation not counted) ÷ that rate: the time
   the matrix products alone need at this machine's measured rate.

Differences from the Rust search, none of which change the amount of work: torch's RNG
(Philox/MT) instead of ChaCha8, J in float32 (Rust sums w·c in f64), the best-so-far per
vehicle found with ``min`` over the round rather than a running scan.

Checks (the script fails if they fail): the module, rebuilt from the training checkpoint
(default /work/runs/full/checkpoint.pt), matches onnxruntime on full.onnx to
|c_ort − c_torch| ≤ 1e-5·(1 + |c_torch|) on the parity-fixture rows and on a search-sized
batch; the torch search's chosen c re-evaluated by onnxruntime agrees the same way; chosen
gains lie within the bounds.

The machine is shared: ``os.getloadavg()`` is printed (and written) before and after each
thread count. On an oversubscribed machine torch's OpenMP workers spin-wait by default, and a
multi-threaded torch run then pays a scheduler time slice (~16 ms seen here) on every small
parallel op; ``OMP_WAIT_POLICY=PASSIVE`` (set in the environment, before the run) avoids it.
The threading variables in use are printed and recorded. CPU only (``CUDA_VISIBLE_DEVICES`` is emptied before torch is imported).

Run from the repository root:

    /work/venv-torch/bin/python -m models.train.bench_search \
        [--threads 1,2] [--requests 300] [--warmup 30] [--vehicles 1] \
        [--budget 256,256,2] [--std 0.05] [--json PATH]

Prints a Markdown table; ``--json PATH`` also writes all numbers (per-request samples
summarised, environment, load averages).
"""

from __future__ import annotations

import os

os.environ["CUDA_VISIBLE_DEVICES"] = ""  # CPU only, before torch is imported

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from .grad import taco_mlp_from_state  # noqa: E402
from .model import TacoMLP  # noqa: E402

NUM_GAINS = 8
PARITY_ATOL = 1e-5
#: Environment variables that change torch's threading; recorded in the output.
PARALLEL_ENV = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "GOMP_SPINCOUNT")
HERE = os.path.dirname(os.path.abspath(__file__))
MODELS = os.path.dirname(HERE)


# --------------------------------------------------------------------------------------------
# The search in PyTorch
# --------------------------------------------------------------------------------------------

class TorchSearch:
    """Batched random search over the gains, as server/taco-tuner `search`, in torch ops."""

    def __init__(self, model: TacoMLP, bounds: np.ndarray, n_uniform: int, n_perturb: int,
                 iterations: int, perturbation_std: float, seed: int = 0):
        self.model = model.eval()
        self.lo = torch.as_tensor(bounds[:, 0], dtype=torch.float32)
        self.hi = torch.as_tensor(bounds[:, 1], dtype=torch.float32)
        self.width = self.hi - self.lo
        self.n_uniform, self.n_perturb = n_uniform, n_perturb
        self.iterations, self.std = iterations, perturbation_std
        self.gen = torch.Generator().manual_seed(seed)
        self.forward_passes = 0
        self.rows = 0

    def _uniform(self, v: int, n: int) -> torch.Tensor:
        return self.lo + torch.rand(v, n, NUM_GAINS, generator=self.gen) * self.width

    @torch.inference_mode()
    def __call__(self, context: np.ndarray, weights: np.ndarray):
        """context [V, D−8], weights [V, 8] → (gains [V, 8], c [V, 8], cost [V]) as numpy."""
        ctx = torch.from_numpy(np.ascontiguousarray(context, dtype=np.float32))
        w = torch.from_numpy(np.ascontiguousarray(weights, dtype=np.float32))
        v, dc = ctx.shape
        best_g = torch.zeros(v, NUM_GAINS)
        best_c = torch.zeros(v, w.shape[1])
        best_j = torch.full((v,), float("inf"))
        for rnd in range(self.iterations + 1):
            parts = []
            if rnd > 0:
                noise = torch.randn(v, self.n_perturb, NUM_GAINS, generator=self.gen)
                pert = (best_g[:, None, :] + noise * (self.std * self.width)).clamp(self.lo,
                                                                                   self.hi)
                has = torch.isfinite(best_j)
                if not bool(has.all()):  # no finite prediction yet: keep exploring
                    pert = torch.where(has[:, None, None], pert,
                                       self._uniform(v, self.n_perturb))
                parts.append(pert)
            parts.append(self._uniform(v, self.n_uniform))
            g = torch.cat(parts, dim=1)                                  # [V, per, 8]
            per = g.shape[1]
            x = torch.cat([g, ctx[:, None, :].expand(v, per, dc)], dim=2).reshape(v * per, -1)
            c = self.model(x).reshape(v, per, -1)                        # one forward pass
            j = (c * w[:, None, :]).sum(dim=2)                           # J = wᵀc, [V, per]
            j = torch.where(torch.isfinite(j), j, torch.inf)             # NaN never wins
            j_min, arg = j.min(dim=1)
            better = j_min < best_j                                      # ties keep earlier
            idx = torch.arange(v)
            best_g = torch.where(better[:, None], g[idx, arg], best_g)
            best_c = torch.where(better[:, None], c[idx, arg], best_c)
            best_j = torch.where(better, j_min, best_j)
            self.forward_passes += 1
            self.rows += v * per
        if not bool(torch.isfinite(best_j).all()):
            raise RuntimeError("the predictor gave no finite cost for some vehicle")
        return best_g.numpy(), best_c.numpy(), best_j.numpy()


class TorchCascade(TorchSearch):
    """The cascade search of server/taco-tuner `cascade_search` in torch ops: the random-search
    rounds on the screening model, the anchors (current gains, nominal gains) and N_r
    perturbations of the current gains in round 0, then the `confirm` best screened
    candidates plus the anchors on the full model, which picks."""

    NOMINAL = (6.5, 6.5, 15.0, 4.0, 4.0, 9.0, 544.0, 46.64)

    def __init__(self, screen: TacoMLP, full: TacoMLP, bounds, n_uniform, n_perturb, iterations,
                 perturbation_std, confirm, seed=0):
        super().__init__(screen, bounds, n_uniform, n_perturb, iterations, perturbation_std,
                         seed)
        self.full = full.eval()
        self.confirm = confirm
        self.screen_rows = 0

    @torch.inference_mode()
    def __call__(self, context: np.ndarray, weights: np.ndarray, current: np.ndarray):
        ctx = torch.from_numpy(np.ascontiguousarray(context, dtype=np.float32))
        w = torch.from_numpy(np.ascontiguousarray(weights, dtype=np.float32))
        cur = torch.from_numpy(np.ascontiguousarray(current, dtype=np.float32))
        v, dc = ctx.shape
        nominal = torch.tensor(self.NOMINAL).clamp(self.lo, self.hi).expand(v, NUM_GAINS)
        anchors = torch.stack([cur, nominal], dim=1)                       # [V, 2, 8]
        seen_g, seen_j = [], []
        best_g, best_j = cur, torch.full((v,), float("inf"))
        for rnd in range(self.iterations + 1):
            centre = cur if rnd == 0 else best_g
            noise = torch.randn(v, self.n_perturb, NUM_GAINS, generator=self.gen)
            pert = (centre[:, None, :] + noise * (self.std * self.width)).clamp(self.lo, self.hi)
            parts = ([anchors] if rnd == 0 else []) + [pert, self._uniform(v, self.n_uniform)]
            g = torch.cat(parts, dim=1)
            per = g.shape[1]
            x = torch.cat([g, ctx[:, None, :].expand(v, per, dc)], dim=2).reshape(v * per, -1)
            j = (self.model(x).reshape(v, per, -1) * w[:, None, :]).sum(dim=2)
            j = torch.where(torch.isfinite(j), j, torch.inf)
            j_min, arg = j.min(dim=1)
            better = j_min < best_j
            best_g = torch.where(better[:, None], g[torch.arange(v), arg], best_g)
            best_j = torch.where(better, j_min, best_j)
            k0 = 2 if rnd == 0 else 0                                      # anchors go as such
            seen_g.append(g[:, k0:])
            seen_j.append(j[:, k0:])
            self.forward_passes += 1
            self.screen_rows += v * per
        g_all, j_all = torch.cat(seen_g, dim=1), torch.cat(seen_j, dim=1)
        top = torch.topk(j_all, self.confirm, dim=1, largest=False).indices
        g_top = torch.gather(g_all, 1, top[:, :, None].expand(v, self.confirm, NUM_GAINS))
        g = torch.cat([anchors, g_top], dim=1)
        per = g.shape[1]
        x = torch.cat([g, ctx[:, None, :].expand(v, per, dc)], dim=2).reshape(v * per, -1)
        c = self.full(x).reshape(v, per, -1)
        j = (c * w[:, None, :]).sum(dim=2)
        j = torch.where(torch.isfinite(j), j, torch.inf)
        j_min, arg = j.min(dim=1)
        idx = torch.arange(v)
        self.forward_passes += 1
        self.rows += v * per
        return g[idx, arg].numpy(), c[idx, arg].numpy(), j_min.numpy()


class TorchProposal(TorchSearch):
    """The proposal search of server/taco-tuner `proposal_search` in torch ops: one pass of the
    proposal network π, then round 0 on F̂ with the current gains, the nominal gains and the K
    proposals, then `iterations` rounds of N_r perturbations of the best so far (plus N
    uniform samples) on F̂."""

    def __init__(self, proposer, full: TacoMLP, bounds, n_uniform, n_perturb, iterations,
                 perturbation_std, seed=0):
        super().__init__(full, bounds, n_uniform, n_perturb, iterations, perturbation_std, seed)
        self.proposer = proposer.eval()
        self.proposal_rows = 0

    @torch.inference_mode()
    def __call__(self, context: np.ndarray, weights: np.ndarray, current: np.ndarray):
        ctx = torch.from_numpy(np.ascontiguousarray(context, dtype=np.float32))
        w = torch.from_numpy(np.ascontiguousarray(weights, dtype=np.float32))
        cur = torch.from_numpy(np.ascontiguousarray(current, dtype=np.float32))
        v, dc = ctx.shape
        heads = self.proposer(torch.cat([ctx, w], dim=1)).clamp(self.lo, self.hi)  # [V, K, 8]
        self.proposal_rows += v
        nominal = torch.tensor(TorchCascade.NOMINAL).clamp(self.lo, self.hi).expand(v, NUM_GAINS)
        best_g, best_j, best_c = cur, torch.full((v,), float("inf")), None
        for rnd in range(self.iterations + 1):
            if rnd == 0:
                parts = [torch.stack([cur, nominal], dim=1), heads]
            else:
                noise = torch.randn(v, self.n_perturb, NUM_GAINS, generator=self.gen)
                parts = [(best_g[:, None, :] + noise * (self.std * self.width)).clamp(self.lo,
                                                                                     self.hi)]
            if self.n_uniform:
                parts.append(self._uniform(v, self.n_uniform))
            g = torch.cat(parts, dim=1)
            per = g.shape[1]
            x = torch.cat([g, ctx[:, None, :].expand(v, per, dc)], dim=2).reshape(v * per, -1)
            c = self.model(x).reshape(v, per, -1)
            j = (c * w[:, None, :]).sum(dim=2)
            j = torch.where(torch.isfinite(j), j, torch.inf)
            j_min, arg = j.min(dim=1)
            better = j_min < best_j
            idx = torch.arange(v)
            best_g = torch.where(better[:, None], g[idx, arg], best_g)
            best_c = c[idx, arg] if best_c is None else torch.where(better[:, None],
                                                                    c[idx, arg], best_c)
            best_j = torch.where(better, j_min, best_j)
            self.forward_passes += 1
            self.rows += v * per
        return best_g.numpy(), best_c.numpy(), best_j.numpy()


def report(args, out: dict, key: str, title: str, rows_title: str, passes_title: str,
           other_rows: str) -> dict:
    """Prints the per-thread-count table of a cascade or proposal benchmark (`key`: the
    latency summary, `other_rows`: the rows on the model beside F̂) and writes `--json`."""
    print(f"| threads | {title} p50 / p99 / mean (ms) | {rows_title} | {passes_title} |")
    print("|---|---|---|---|")
    for r in out["results"]:
        s_ = r[key]
        print(f"| {r['threads']} | {s_['p50_ms']:.2f} / {s_['p99_ms']:.2f} / {s_['mean_ms']:.2f} "
              f"| {r[other_rows]:.0f} + {r['full_rows_per_request']:.0f} "
              f"| {r['forward_passes_per_request']:.0f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
            f.write("\n")
    return out


def proposal_main(args) -> dict:
    """`--mode proposal`: the torch proposal search on the metadata's proposal_model."""
    from .proposal import proposal_from_onnx
    with open(args.metadata) as f:
        meta = json.load(f)
    pmeta_path = os.path.join(os.path.dirname(args.metadata), meta["proposal_model"])
    with open(pmeta_path) as f:
        pmeta = json.load(f)
    full = load_model(os.path.join(os.path.dirname(args.metadata), meta["onnx"]))
    proposer = proposal_from_onnx(os.path.join(os.path.dirname(pmeta_path), pmeta["onnx"]))
    bounds = np.asarray(meta["gain_bounds"], dtype=np.float64)
    n_uniform, n_perturb, iterations = (int(x) for x in args.budget.split(","))
    v = args.vehicles
    contexts, weights, current = warm_inputs(meta, bounds, v)
    results = []
    for t in [int(x) for x in args.threads.split(",") if x.strip()]:
        torch.set_num_threads(t)
        la0 = load()
        search = TorchProposal(proposer, full, bounds, n_uniform, n_perturb, iterations, args.std,
                               seed=args.seed)
        samples, (bg, bc, bj) = bench_torch_cascade(search, contexts, weights, current,
                                                    args.requests, args.warmup)
        assert np.all((bg >= bounds[:, 0] - 1e-6) & (bg <= bounds[:, 1] + 1e-6))
        n = args.warmup + args.requests
        results.append({"threads": t, "torch_proposal": summary_ms(samples),
                        "full_rows_per_request": search.rows / n,
                        "proposal_rows_per_request": search.proposal_rows / n,
                        "forward_passes_per_request": search.forward_passes / n,
                        "loadavg_before": la0, "loadavg_after": load()})
    flops = (int(pmeta["flops_per_row"]), mlp_flops_per_row(full))
    out = {"what": "proposal search in PyTorch (CPU, float32)",
           "budget": {"uniform_samples": n_uniform, "perturbations": n_perturb,
                      "iterations": iterations, "perturbation_std": args.std},
           "vehicles": v, "flops_per_row": {"proposal": flops[0], "full": flops[1]},
           "heads": proposer.heads,
           "env": {"torch": torch.__version__, "python": platform.python_version()},
           "results": results}
    print(f"proposal N={n_uniform} N_r={n_perturb} iterations={iterations} σ={args.std}; "
          f"{v} vehicle(s); π {flops[0] / 1e3:.1f} kFLOP/row ({proposer.heads} heads), full "
          f"{flops[1] / 1e6:.3f} MFLOP/row\n")
    return report(args, out, "torch_proposal", "torch proposal", "π + full rows", "passes on F̂",
                  "proposal_rows_per_request")


def bench_torch_cascade(search: TorchCascade, contexts, weights, current, requests: int,
                        warmup: int):
    samples = []
    out = None
    for r in range(warmup + requests):
        ctx = contexts[r % len(contexts)]
        t0 = time.perf_counter_ns()
        out = search(ctx, weights, current)
        if r >= warmup:
            samples.append(time.perf_counter_ns() - t0)
    return samples, out


def warm_inputs(meta: dict, bounds: np.ndarray, v: int):
    """Requests of `v` vehicles for the cascade and proposal benchmarks: contexts from the
    model's parity fixture (one [V, D−8] array per request), the default weights and current
    gains 10 % above the nominal ones (clamped)."""
    fixture = os.path.join(MODELS, "fixtures", os.path.splitext(meta["onnx"])[0] + "_parity.json")
    with open(fixture) as f:
        ctx_pool = np.asarray(json.load(f)["inputs"], dtype=np.float32)[:, NUM_GAINS:]
    contexts = [np.stack([ctx_pool[(r * v + i) % len(ctx_pool)] for i in range(v)])
                for r in range(len(ctx_pool))]
    weights = np.tile(np.asarray(meta["default_cost_weights"], dtype=np.float32), (v, 1))
    current = np.tile(np.asarray(TorchCascade.NOMINAL, dtype=np.float32) * 1.1, (v, 1))
    return contexts, weights, np.clip(current, bounds[:, 0], bounds[:, 1]).astype(np.float32)


def cascade_main(args) -> dict:
    """`--mode cascade`: the torch cascade against onnxruntime on the same two models."""
    with open(args.metadata) as f:
        meta = json.load(f)
    screen_meta_path = os.path.join(os.path.dirname(args.metadata), meta["screen_model"])
    with open(screen_meta_path) as f:
        smeta = json.load(f)
    full = load_model(os.path.join(os.path.dirname(args.metadata), meta["onnx"]))
    screen = load_model(os.path.join(os.path.dirname(screen_meta_path), smeta["onnx"]))
    bounds = np.asarray(meta["gain_bounds"], dtype=np.float64)
    n_uniform, n_perturb, iterations, confirm = (int(x) for x in args.budget.split(","))
    v = args.vehicles
    contexts, weights, current = warm_inputs(meta, bounds, v)
    results = []
    for t in [int(x) for x in args.threads.split(",") if x.strip()]:
        torch.set_num_threads(t)
        la0 = load()
        search = TorchCascade(screen, full, bounds, n_uniform, n_perturb, iterations, args.std,
                              confirm, seed=args.seed)
        samples, (bg, bc, bj) = bench_torch_cascade(search, contexts, weights, current,
                                                    args.requests, args.warmup)
        n = args.warmup + args.requests
        results.append({"threads": t, "torch_cascade": summary_ms(samples),
                        "screen_rows_per_request": search.screen_rows / n,
                        "full_rows_per_request": search.rows / n,
                        "forward_passes_per_request": search.forward_passes / n,
                        "loadavg_before": la0, "loadavg_after": load()})
    flops = (mlp_flops_per_row(screen), mlp_flops_per_row(full))
    out = {"what": "cascade search in PyTorch (CPU, float32)",
           "budget": {"uniform_samples": n_uniform, "perturbations": n_perturb,
                      "iterations": iterations, "confirm": confirm,
                      "perturbation_std": args.std},
           "vehicles": v, "mlp_flops_per_row": {"screen": flops[0], "full": flops[1]},
           "env": {"torch": torch.__version__, "python": platform.python_version()},
           "results": results}
    print(f"cascade N={n_uniform} N_r={n_perturb} iterations={iterations} confirm={confirm}; "
          f"{v} vehicle(s); screen {flops[0] / 1e3:.1f} kFLOP/row, full {flops[1] / 1e6:.3f} "
          "MFLOP/row\n")
    return report(args, out, "torch_cascade", "torch cascade", "screen + full rows", "passes",
                  "screen_rows_per_request")


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------

def load_model(checkpoint: str) -> TacoMLP:
    """The module of a training checkpoint, or of an exported ONNX file (its initializers are
    the state dict: the export keeps the names)."""
    if checkpoint.endswith(".onnx"):
        import onnx
        from onnx import numpy_helper
        proto = onnx.load(checkpoint)
        return taco_mlp_from_state({i.name: numpy_helper.to_array(i)
                                    for i in proto.graph.initializer})
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]
    return taco_mlp_from_state(state)


def ort_session(path: str, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def scaled_err(c_ort: np.ndarray, c_ref: np.ndarray) -> float:
    c_ref = c_ref.astype(np.float64)
    return float(np.max(np.abs(c_ort.astype(np.float64) - c_ref) / (1.0 + np.abs(c_ref))))


def summary_ms(samples_ns: list[int]) -> dict:
    ms = np.asarray(samples_ns, dtype=np.float64) / 1e6
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "min_ms": float(ms.min()), "max_ms": float(ms.max()),
            "n": int(ms.size)}


def mlp_layers(model: TacoMLP) -> list[torch.Tensor]:
    return [m.weight.detach() for m in model.net if isinstance(m, torch.nn.Linear)]


def mlp_flops_per_row(model: TacoMLP) -> int:
    return sum(2 * w.shape[0] * w.shape[1] for w in mlp_layers(model))


def load() -> tuple[float, float, float]:
    return tuple(round(x, 2) for x in os.getloadavg())


# --------------------------------------------------------------------------------------------
# Benchmarks
# --------------------------------------------------------------------------------------------

def bench_torch_search(search: TorchSearch, contexts, weights, requests: int, warmup: int):
    samples = []
    for r in range(warmup + requests):
        ctx, w = contexts[r % len(contexts)], weights
        t0 = time.perf_counter_ns()
        out = search(ctx, w)
        t1 = time.perf_counter_ns()
        if r >= warmup:
            samples.append(t1 - t0)
    return samples, out


def bench_ort(sess, batches: list[np.ndarray], requests: int, warmup: int):
    name = sess.get_inputs()[0].name
    samples = []
    for r in range(warmup + requests):
        t0 = time.perf_counter_ns()
        for b in batches:
            sess.run(None, {name: b})
        t1 = time.perf_counter_ns()
        if r >= warmup:
            samples.append(t1 - t0)
    return samples


@torch.inference_mode()
def bench_gemm(model: TacoMLP, rows: int, reps: int, warmup: int) -> dict:
    """torch.mm x @ Wᵀ on every layer shape at batch `rows`; rate = total FLOPs ÷ median time."""
    gen = torch.Generator().manual_seed(1)
    ws = [w.t() for w in mlp_layers(model)]          # [in, out] views, as F.linear uses
    xs = [torch.randn(rows, w.shape[0], generator=gen) for w in ws]
    outs = [torch.empty(rows, w.shape[1]) for w in ws]
    per_layer, total = [], []
    for r in range(warmup + reps):
        t_layer = []
        for x, w, o in zip(xs, ws, outs):
            t0 = time.perf_counter_ns()
            torch.mm(x, w, out=o)
            t_layer.append(time.perf_counter_ns() - t0)
        if r >= warmup:
            per_layer.append(t_layer)
            total.append(sum(t_layer))
    flops = rows * mlp_flops_per_row(model)
    med = statistics.median(total)
    layers = []
    for k, w in enumerate(ws):
        t = statistics.median(p[k] for p in per_layer)
        f = 2 * rows * w.shape[0] * w.shape[1]
        layers.append({"shape": [rows, int(w.shape[0]), int(w.shape[1])],
                       "median_ms": t / 1e6, "gflops": f / t})
    return {"rows": rows, "flops": flops, "median_ms": med / 1e6, "gflops": flops / med,
            "layers": layers}


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------

def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", default="1,2", help="comma-separated torch/ort thread counts")
    p.add_argument("--requests", type=int, default=300)
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--vehicles", type=int, default=1, help="vehicles per request")
    p.add_argument("--budget", default="256,256,2", help="N,N_r,iterations")
    p.add_argument("--std", type=float, default=0.05, help="perturbation_std")
    p.add_argument("--metadata", default=os.path.join(MODELS, "full.json"))
    p.add_argument("--checkpoint", default="/work/runs/full/checkpoint.pt",
                   help="training checkpoint, or the exported .onnx (its initializers)")
    p.add_argument("--mode", choices=("full", "cascade", "proposal"), default="full",
                   help="cascade: --budget is N,N_r,iterations,confirm and the metadata's "
                        "screen_model is the screen; proposal: --budget N,N_r,iterations with "
                        "the metadata's proposal_model (e.g. --budget 0,24,2 --std 0.1)")
    p.add_argument("--gemm-reps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    if args.mode == "cascade":
        return cascade_main(args)
    if args.mode == "proposal":
        return proposal_main(args)

    threads = [int(t) for t in args.threads.split(",") if t.strip()]
    n_uniform, n_perturb, iterations = (int(v) for v in args.budget.split(","))
    v = args.vehicles
    t_start = time.perf_counter()
    load_start = load()

    with open(args.metadata) as f:
        meta = json.load(f)
    onnx_path = os.path.join(os.path.dirname(args.metadata), meta["onnx"])
    bounds = np.asarray(meta["gain_bounds"], dtype=np.float64)
    w_default = np.asarray(meta["default_cost_weights"], dtype=np.float32)
    d = int(meta["input_dim"])
    model = load_model(args.checkpoint)
    assert model.d_in == d, (model.d_in, d)

    # Contexts: the parity fixture's rows (validation rows and edge cases), gains dropped.
    fixture = os.path.join(MODELS, "fixtures", os.path.splitext(meta["onnx"])[0]
                           + "_parity.json")
    with open(fixture) as f:
        fx_inputs = np.asarray(json.load(f)["inputs"], dtype=np.float32)
    ctx_pool = fx_inputs[:, NUM_GAINS:]
    contexts = [np.stack([ctx_pool[(r * v + i) % len(ctx_pool)] for i in range(v)])
                for r in range(len(ctx_pool))]
    weights = np.tile(w_default, (v, 1))

    # Parity: torch module vs onnxruntime on full.onnx.
    rows_per_vehicle = n_uniform + iterations * (n_uniform + n_perturb)
    rows = v * rows_per_vehicle
    rng = np.random.default_rng(args.seed)
    g = rng.uniform(bounds[:, 0], bounds[:, 1], size=(rows, NUM_GAINS)).astype(np.float32)
    x_big = np.concatenate([g, ctx_pool[np.arange(rows) % len(ctx_pool)]], axis=1)
    sess1 = ort_session(onnx_path, 1)
    in_name = sess1.get_inputs()[0].name
    with torch.inference_mode():
        parity = {}
        for label, x in (("fixture", fx_inputs), ("search_batch", x_big)):
            c_t = model(torch.from_numpy(x)).numpy()
            c_o = sess1.run(None, {in_name: x})[0]
            parity[label] = {"rows": int(x.shape[0]), "max_scaled_err": scaled_err(c_o, c_t)}
            assert parity[label]["max_scaled_err"] <= PARITY_ATOL, (label, parity[label])

    # The batches the search's forward passes see (for the onnxruntime reference).
    pass_rows = [v * n_uniform] + [v * (n_uniform + n_perturb)] * iterations
    ort_batches = [x_big[:r] for r in pass_rows]

    results = []
    for t in threads:
        torch.set_num_threads(t)
        la0 = load()
        search = TorchSearch(model, bounds, n_uniform, n_perturb, iterations, args.std,
                             seed=args.seed)
        samples, (bg, bc, bj) = bench_torch_search(search, contexts, weights, args.requests,
                                                   args.warmup)
        # Check the last answer: in bounds, and its c matches onnxruntime.
        assert np.all(bg >= bounds[:, 0].astype(np.float32) - 1e-6) and \
            np.all(bg <= bounds[:, 1].astype(np.float32) + 1e-6), bg
        last_ctx = contexts[(args.warmup + args.requests - 1) % len(contexts)]
        x_best = np.concatenate([bg.astype(np.float32), last_ctx], axis=1)
        c_chk = sess1.run(None, {in_name: x_best})[0]
        search_err = scaled_err(c_chk, bc)
        assert search_err <= PARITY_ATOL, search_err
        passes_per_req = search.forward_passes / (args.warmup + args.requests)
        rows_per_req = search.rows / (args.warmup + args.requests)
        assert rows_per_req == rows, (rows_per_req, rows)

        sess = ort_session(onnx_path, t)
        ort3 = bench_ort(sess, ort_batches, args.requests, args.warmup)
        ort1 = bench_ort(sess, [x_big], args.requests, args.warmup)
        gemm = bench_gemm(model, rows, args.gemm_reps, max(5, args.gemm_reps // 10))
        floor_ms = rows * mlp_flops_per_row(model) / (gemm["gflops"] * 1e9) * 1e3
        la1 = load()
        results.append({
            "threads": t, "torch_threads": torch.get_num_threads(),
            "torch_search": summary_ms(samples),
            "forward_passes_per_request": passes_per_req, "rows_per_request": rows,
            "last_best_cost": [float(j) for j in bj], "last_search_vs_ort_err": search_err,
            "ort_search_passes": summary_ms(ort3), "ort_pass_rows": pass_rows,
            "ort_one_batch": summary_ms(ort1),
            "gemm": gemm, "flop_floor_ms": floor_ms,
            "loadavg_before": la0, "loadavg_after": la1,
        })

    out = {
        "what": "OptimizeGains search in PyTorch (CPU, float32) vs onnxruntime and GEMM floor",
        "model": onnx_path, "checkpoint": args.checkpoint,
        "budget": {"uniform_samples": n_uniform, "perturbations": n_perturb,
                   "iterations": iterations, "perturbation_std": args.std},
        "vehicles": v, "requests": args.requests, "warmup": args.warmup,
        "mlp_flops_per_row": mlp_flops_per_row(model), "parity": parity,
        "env": {"python": platform.python_version(), "torch": torch.__version__,
                "onnxruntime": __import__("onnxruntime").__version__,
                "numpy": np.__version__, "cpu_count": os.cpu_count(),
                "machine": platform.machine(), "processor": platform.processor(),
                "parallel_env": {k: os.environ.get(k) for k in PARALLEL_ENV}},
        "loadavg_start": load_start, "loadavg_end": load(),
        "wall_s": time.perf_counter() - t_start,
        "results": results,
    }

    print(f"model {onnx_path}; budget N={n_uniform}, N_r={n_perturb}, iterations={iterations}, "
          f"std={args.std}; {v} vehicle(s), {rows} rows/request in {len(pass_rows)} passes "
          f"{pass_rows}; {args.requests} requests after {args.warmup} warm-up; "
          f"MLP {mlp_flops_per_row(model) / 1e6:.3f} MFLOP/row")
    print(f"parity torch vs ort (max |Δc|/(1+|c|)): fixture {parity['fixture']['max_scaled_err']:.1e}"
          f", search batch {parity['search_batch']['max_scaled_err']:.1e}")
    print(f"torch {torch.__version__}, onnxruntime {out['env']['onnxruntime']}, "
          f"{os.cpu_count()} CPUs; load average at start {load_start}; "
          + ", ".join(f"{k}={os.environ.get(k, 'unset')}" for k in PARALLEL_ENV) + "\n")
    print("| threads | torch search p50 / p99 / mean (ms) | ort 3 passes p50 / p99 / mean (ms) "
          "| ort 1×[rows,81] p50 (ms) | GEMM GFLOP/s | FLOP floor (ms) | load avg before → after |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        s, o, o1 = r["torch_search"], r["ort_search_passes"], r["ort_one_batch"]
        print(f"| {r['threads']} | {s['p50_ms']:.2f} / {s['p99_ms']:.2f} / {s['mean_ms']:.2f} "
              f"| {o['p50_ms']:.2f} / {o['p99_ms']:.2f} / {o['mean_ms']:.2f} "
              f"| {o1['p50_ms']:.2f} | {r['gemm']['gflops']:.1f} | {r['flop_floor_ms']:.2f} "
              f"| {r['loadavg_before'][0]:.2f} → {r['loadavg_after'][0]:.2f} |")
    print(f"\nload average (1/5/15 min) at end {out['loadavg_end']}; wall {out['wall_s']:.1f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
            f.write("\n")
        print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    main()
