"""Train one TACO predictor (Full or No-Traj), evaluate it and export it.

Example (from the repository root):

    /work/venv-torch/bin/python -m models.train.train --model full \
        --data /work/data/train1m --val /work/data/val --rank /work/data/rank \
        --epochs 30 --time-budget-s 3000 --out models --run-dir /work/runs/full

Writes, with --out: <out>/<model>.onnx, <out>/<model>.json (metadata),
<out>/fixtures/<model>_parity.json and <out>/plots/<model>_*.png. Always writes
<run-dir>/summary.json (history + metrics) and <run-dir>/checkpoint.pt (re-export without
retraining: --resume <run-dir>/checkpoint.pt --epochs 0). After every epoch it writes
<run-dir>/partial.pt; `--continue` with the same command resumes an interrupted run from there
(weights, optimizer, LR schedule position, shuffling stream and history).

Warm start (`--init-from CKPT`): fine-tune a trained model on another dataset (e.g. the
closed-loop states of `taco-sim datagen --closed-loop-fraction`). The model keeps its
normalisation, target transform and output range, so its training space is unchanged: the crash
penalty is the model's output maximum and the new training targets are clipped to its output
range (a non-crashed sample worse than a crash counts as a crash).

Ranking loss (`--group-data DIR... --rank-loss-weight λ`): datasets of `--gains-per-state G`
(G consecutive rows share one state and differ only in the gains) join the training rows, and
each step adds λ times a within-state loss on their groups: the mean squared error of the
*centred* log cost, ((log Ĵᵢ − mean_group log Ĵ) − (log Jᵢ − mean_group log J))², with
J = wᵀc (+ 1 % of the median J). The state's overall difficulty cancels out of it, so it
trains exactly what the gain search uses: how J changes with the gains at one state.

Listwise term (`--listwise-loss-weight μ --listwise-temperature T`, with the ranking loss's
groups): μ times the cross-entropy between the group's true and predicted softmax(−log J / T)
(ListNet, Cao et al. 2007, on log cost). The centred MSE weighs every candidate alike; this
term concentrates on the candidates near the group's best, which is all that argmin Ĵ uses.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import sys
import time

import numpy as np
import torch

from . import data as D
from . import export as E
from . import metrics as M
from .model import (HIDDEN, TARGET_TRANSFORMS, TacoMLP, TargetTransform, build_model,
                    expand_inputs, model_from_state_dict, restandardise_outputs,
                    widen_hidden, widen_output_range)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", choices=list(D.INPUT_LAYOUTS), required=True)
    p.add_argument("--data", required=True, nargs="+",
                   help="training dataset folder(s) (taco-sim datagen / taco-dagger; several are "
                        "concatenated in order)")
    p.add_argument("--group-data", nargs="*", default=[],
                   help="training datasets of --gains-per-state G > 1 whose groups also enter "
                        "the ranking loss (see --rank-loss-weight)")
    p.add_argument("--group-limit", type=int,
                   help="use only the first GROUP_LIMIT rows of each --group-data dataset")
    p.add_argument("--group-size", type=int,
                   help="rank within consecutive runs of this many rows instead of each "
                        "--group-data dataset's G (it must divide every G: a run of a group "
                        "shares its state too), so datasets of different G train together")
    p.add_argument("--rank-loss-weight", type=float, default=0.0,
                   help="weight λ of the within-state centred log-J loss on --group-data")
    p.add_argument("--listwise-loss-weight", type=float, default=0.0,
                   help="weight μ of the within-state listwise cross-entropy on --group-data "
                        "(module docs)")
    p.add_argument("--listwise-temperature", type=float, default=0.1,
                   help="temperature T of the listwise term, in log-J units")
    p.add_argument("--val", required=True, help="held-out validation dataset folder")
    p.add_argument("--rank", help="ranking dataset folder (--gains-per-state > 1)")
    p.add_argument("--limit", type=int, help="use only the first LIMIT training samples")
    p.add_argument("--val-limit", type=int, help="use only the first VAL_LIMIT validation samples")
    p.add_argument("--epoch-val-limit", type=int,
                   help="per-epoch validation loss on the first N validation rows only "
                        "(final metrics always use all of them)")
    p.add_argument("--epochs", type=int, default=18)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (Adam)")
    p.add_argument("--lr-final", type=float, default=1e-2, help="final LR as a fraction of --lr")
    p.add_argument("--warmup-steps", type=int, default=500,
                   help="warm-up steps (at most 5 %% of the planned steps)")
    p.add_argument("--target-transform", choices=TARGET_TRANSFORMS, default="log")
    p.add_argument("--cost-weights", type=float, nargs=8, default=M.DEFAULT_COST_WEIGHTS)
    p.add_argument("--time-budget-s", type=float,
                   help="wall-time budget of the training loop (LR schedule follows it)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bootstrap", action="store_true",
                   help="train on a bootstrap resample of the training rows (drawn with --seed): "
                        "ensemble members that differ in their data as well as their order")
    p.add_argument("--export-name",
                   help="file stem of the exported model (default: the model kind, e.g. full); "
                        "the metadata's name stays the kind")
    p.add_argument("--out", help="export folder (models/); no export without it")
    p.add_argument("--run-dir", required=True, help="folder for checkpoint.pt and summary.json")
    p.add_argument("--resume", help="checkpoint.pt to start from (with --epochs 0: re-export)")
    p.add_argument("--continue", dest="continue_run", action="store_true",
                   help="continue an interrupted run of the same command from "
                        "<run-dir>/partial.pt (written after every epoch)")
    p.add_argument("--init-from", help="checkpoint.pt or exported .onnx to fine-tune (warm start, "
                                       "module docs)")
    p.add_argument("--extra-val", nargs="*", default=[],
                   help="further validation datasets, reported under extra_validation")
    p.add_argument("--no-verify", action="store_true", help="skip the sha256 check of the data")
    p.add_argument("--hidden", type=int, nargs="+", default=list(HIDDEN),
                   help="hidden layer widths (default: the predictor's)")
    p.add_argument("--parity-atol", type=float, default=E.PARITY_ATOL,
                   help="the export's ONNX Runtime vs PyTorch parity tolerance (scaled, "
                        "export.check_parity); the multi-airframe model's 96 inputs need 2e-5")
    p.add_argument("--widen", type=int, nargs="+",
                   help="with --init-from: grow the hidden layers to these widths, keeping the "
                        "model's predictions (model.widen_hidden)")
    p.add_argument("--canonical", action="store_true",
                   help="map every input to its canonical mirror image (the X quadrotor's "
                        "mirror symmetries, model.TacoMLP.make_canonical); a warm start keeps "
                        "its weights")
    p.add_argument("--horizon-steps", type=int, default=D.HORIZON_STEPS,
                   help="the datasets' horizon H in control steps: 100 (1 s) for the predictor "
                        "F̂; longer for a horizon guard (models/README.md)")
    args = p.parse_args(argv)
    if args.listwise_loss_weight and not (args.group_data and args.rank_loss_weight):
        p.error("--listwise-loss-weight is added to the ranking loss: it needs --group-data "
                "and --rank-loss-weight > 0")
    if not (args.listwise_temperature > 0 and math.isfinite(args.listwise_temperature)):
        p.error(f"--listwise-temperature must be finite and > 0, got {args.listwise_temperature}")
    return args


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def lr_factor(progress: float, step: int, warmup: int, final_frac: float) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay from 1 to `final_frac` as
    `progress` goes from 0 to 1 (a multiplier of the peak LR)."""
    if step < warmup:
        return (step + 1) / warmup
    t = min(1.0, max(0.0, progress))
    return final_frac + (1.0 - final_frac) * 0.5 * (1.0 + math.cos(math.pi * t))


@torch.no_grad()
def z_loss(model: TacoMLP, x: torch.Tensor, z: torch.Tensor, batch: int = 8192) -> float:
    """Mean squared error in the standardised target space (the training loss)."""
    model.eval()
    total = 0.0
    for i in range(0, len(x), batch):
        total += float(((model.normalized(x[i:i + batch]) - z[i:i + batch]) ** 2).sum())
    return total / z.numel()


def group_rows(first: int, groups: np.ndarray, g: int) -> np.ndarray:
    """The row indices of the whole groups `groups` of G = `g` rows each (the groups start at
    row `first`), in group order."""
    return (first + groups[:, None] * g + np.arange(g)).reshape(-1)


class RankLoss:
    """The within-state ranking loss on groups of G rows (module docstring): centred log J.
    `c_groups` are the grouped rows' targets, in physical units."""

    def __init__(self, model: TacoMLP, c_groups: np.ndarray, g: int, w, weight: float,
                 listwise_weight: float = 0.0, temperature: float = 0.1):
        self.g, self.weight = g, weight
        self.listwise_weight, self.temperature = listwise_weight, temperature
        self.w = torch.as_tensor(np.asarray(w, dtype=np.float32))
        j = c_groups.astype(np.float64) @ np.asarray(w, dtype=np.float64)
        self.eps = float(0.01 * np.median(j))
        self.c = torch.from_numpy(np.ascontiguousarray(c_groups, dtype=np.float32))
        self.model = model

    def log_j_centred(self, c: torch.Tensor) -> torch.Tensor:
        lj = torch.log(c @ self.w + self.eps).view(-1, self.g)
        return lj - lj.mean(dim=1, keepdim=True)

    def __call__(self, z_pred: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For the standardised predictions `z_pred` of the grouped rows `rows` (indices into
        `c_groups`, whole groups in order): (the centred log-J MSE, the weighted sum of it and
        the listwise term that the step adds)."""
        c = self.model.physical(z_pred)
        pred, true = self.log_j_centred(c), self.log_j_centred(self.c[rows])
        mse = ((pred - true) ** 2).mean()
        total = self.weight * mse
        if self.listwise_weight:
            total = total + self.listwise_weight * listwise_ce(pred, true, self.temperature)
        return mse, total


def listwise_ce(log_j_pred: torch.Tensor, log_j_true: torch.Tensor, t: float) -> torch.Tensor:
    """Mean over groups (rows of the [groups, G] inputs) of the cross-entropy between the true
    and the predicted softmax(−log J / t): small when the predicted low-cost candidates are the
    true ones."""
    p = torch.softmax(-log_j_true / t, dim=1)
    return -(p * torch.log_softmax(-log_j_pred / t, dim=1)).sum(dim=1).mean()


def fit(model, x_tr, z_tr, x_val, z_val, args, history, n_plain=None, rank_loss=None):
    """Adam over `args.epochs` epochs with a warm-up + cosine LR schedule; appends one record
    per epoch to `history`.

    With `args.time_budget_s`, the schedule's progress is max(steps done / steps planned,
    seconds spent in training steps / budget) and training stops when it reaches 1, so the run
    ends on time with a fully annealed LR even on a loaded machine (the epochs actually run are
    recorded). The per-epoch validation pass is not counted in the budget, so that runs of
    different sizes get the same training compute per sample.

    With `rank_loss`, rows from `n_plain` on are groups of `rank_loss.g` (one state each, in
    the order of the loss's `c_groups`): each batch takes whole groups in proportion to their
    share of the rows and adds the ranking loss on them.
    """
    n = len(x_tr)
    g = rank_loss.g if rank_loss is not None else 1
    n_plain = n if n_plain is None else n_plain
    n_groups = (n - n_plain) // g
    per_batch_groups = round(args.batch * (n - n_plain) / n / g) if n_groups else 0
    per_batch_plain = args.batch - per_batch_groups * g
    steps_per_epoch = math.ceil(n / args.batch)
    total_steps = args.epochs * steps_per_epoch
    warmup = min(args.warmup_steps, max(1, total_steps // 20))  # short runs: 5 % warm-up
    budget = args.time_budget_s or float("inf")
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)
    t0, t_train, step, done = time.time(), 0.0, 0, False
    wall_before = 0.0  # wall time of the interrupted run's epochs (--continue)
    partial = os.path.join(args.run_dir, "partial.pt")
    if getattr(args, "continue_run", False) and os.path.isfile(partial):
        # An interrupted run of the same command: weights, optimizer, schedule position, the
        # shuffling stream and the history exactly as after its last finished epoch.
        p = torch.load(partial, weights_only=False)
        if p["steps_per_epoch"] != steps_per_epoch or p["total_steps"] != total_steps:
            raise SystemExit(f"{partial}: another run's checkpoint ({p['total_steps']} planned "
                             f"steps, this run {total_steps})")
        model.load_state_dict(p["state_dict"])
        opt.load_state_dict(p["opt"])
        gen.set_state(p["gen"])
        step, t_train = p["step"], p["t_train"]
        history[:] = p["history"]
        wall_before = p.get("wall_s", history[-1]["elapsed_s"] if history else 0.0)
        log(f"continuing {partial} at step {step} of {total_steps} ({t_train:.0f} s trained)")
    while not done and step < total_steps:
        model.train()
        perm = torch.randperm(n_plain, generator=gen)
        gperm = torch.randperm(n_groups, generator=gen) if n_groups else None
        run, seen, run_rank = 0.0, 0, 0.0
        t_epoch = time.time()
        for k in range(steps_per_epoch):
            progress = max(step / total_steps, (t_train + time.time() - t_epoch) / budget)
            if progress >= 1.0:
                done = True
                break
            lr = args.lr * lr_factor(progress, step, warmup, args.lr_final)
            for group in opt.param_groups:
                group["lr"] = lr
            idx = perm[k * per_batch_plain:(k + 1) * per_batch_plain]
            if gperm is not None:
                grp = gperm[k * per_batch_groups:(k + 1) * per_batch_groups]
                rows = torch.from_numpy(group_rows(0, grp.numpy(), g))
                idx = torch.cat([idx, n_plain + rows])
            if len(idx) == 0:
                break
            z_pred = model.normalized(x_tr[idx])
            loss = mse = ((z_pred - z_tr[idx]) ** 2).mean()
            if gperm is not None and len(grp):
                rl, weighted = rank_loss(z_pred[-len(rows):], rows)
                run_rank += rl.item() * len(idx)
                loss = loss + weighted
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            run += mse.item() * len(idx)
            seen += len(idx)
        t_train += time.time() - t_epoch
        if seen == 0:
            break
        rec = {"epoch": round(step / steps_per_epoch, 3), "train_loss": run / seen,
               **({"train_rank_loss": run_rank / seen} if rank_loss is not None else {}),
               "val_loss": z_loss(model, x_val, z_val), "lr_end": lr,
               "train_s": round(t_train, 1), "elapsed_s": round(time.time() - t0, 1)}
        history.append(rec)
        log(f"epoch {rec['epoch']:7.3f}  train {rec['train_loss']:.5f}  val {rec['val_loss']:.5f}"
            f"  lr {rec['lr_end']:.2e}  {rec['elapsed_s']:.0f} s")
        torch.save({"state_dict": model.state_dict(), "opt": opt.state_dict(),
                    "gen": gen.get_state(), "step": step, "t_train": t_train,
                    "history": list(history), "steps_per_epoch": steps_per_epoch,
                    "total_steps": total_steps, "wall_s": wall_before + time.time() - t0},
                   partial + ".tmp")
        os.replace(partial + ".tmp", partial)
    return wall_before + time.time() - t0, step


def evaluate(model, val, penalty, baseline, w, rank=None) -> dict:
    """Validation metrics in physical units (see README: all rows with the crash-target rule,
    and non-crashed rows only), cost J metrics, and ranking quality on the ranking set."""
    c_val = D.targets(val, penalty)
    pred = E.torch_predict(model, val.x)
    ok = ~val.crashed
    out = {
        "dataset": D.dataset_info(val),
        "cost_weights": list(map(float, w)),
        "all_rows": M.regression_metrics(pred, c_val, baseline, D.MEASURE_NAMES),
        "non_crashed_rows": M.regression_metrics(pred[ok], c_val[ok], baseline, D.MEASURE_NAMES),
        "cost_all_rows": M.cost_metrics(pred, c_val, baseline, w),
        "cost_non_crashed_rows": M.cost_metrics(pred[ok], c_val[ok], baseline, w),
    }
    if rank is not None:
        rp = E.torch_predict(model, rank.x)
        out["ranking"] = {"dataset": D.dataset_info(rank),
                          **M.ranking_metrics(rp, rank.measures, rank.crashed,
                                              rank.gains_per_state, w)}
    return out


def plot_training_curve(history, path, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # a time-budgeted run ends with a short partial epoch whose train loss is noise: drop it
    if len(history) > 1 and history[-1]["epoch"] - history[-2]["epoch"] < 0.25:
        history = history[:-1]
    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ep, [h["train_loss"] for h in history], "o-", ms=3, label="train")
    ax.plot(ep, [h["val_loss"] for h in history], "s-", ms=3, label="validation (seed 3)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE, standardised targets")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cost_scatter(pred_j, true_j, path, title, n=20000, seed=0):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = np.random.default_rng(seed).choice(len(true_j), min(n, len(true_j)), replace=False)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(true_j[idx], pred_j[idx], s=1, alpha=0.3)
    lo = max(1e-3, min(true_j[idx].min(), pred_j[idx].min()))
    hi = max(true_j[idx].max(), pred_j[idx].max())
    ax.plot([lo, hi], [lo, hi], "k--", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("true J = wᵀc")
    ax.set_ylabel("predicted J")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if not (args.parity_atol > 0 and math.isfinite(args.parity_atol)):
        raise SystemExit(f"--parity-atol must be positive, got {args.parity_atol}")
    E.PARITY_ATOL = args.parity_atol
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    os.makedirs(args.run_dir, exist_ok=True)
    command = " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable), "-m",
                                                "models.train.train", *(argv or sys.argv[1:])])
    verify = not args.no_verify
    log(f"loading {args.data} ({args.model})")
    train = D.concat([D.load_dataset(p, args.model, verify, args.limit, args.horizon_steps)
                      for p in args.data])
    n_plain, group_g = train.samples, None
    if args.group_data:
        groups = [D.load_dataset(p, args.model, verify, args.group_limit,
                                 args.horizon_steps)
                  for p in args.group_data]
        sizes = {ds.gains_per_state for ds in groups}
        if args.group_size is not None:
            if args.group_size < 2 or any(g % args.group_size for g in sizes):
                raise SystemExit(f"--group-size {args.group_size}: must be >= 2 and divide "
                                 f"every --group-data G, got {sorted(sizes)}")
            sizes = {args.group_size}
        if len(sizes) != 1 or min(sizes) < 2:
            raise SystemExit(f"--group-data: every dataset needs the same --gains-per-state "
                             f"G > 1 (or give --group-size), got {sorted(sizes)}")
        group_g = sizes.pop()
        for ds in groups:
            if ds.samples % group_g:
                raise SystemExit(f"{ds.path}: {ds.samples} rows are not whole groups of "
                                 f"{group_g}")
        train = D.concat([train, *groups])
        del groups
        log(f"{train.samples - n_plain} grouped rows ({group_g} gains per state)")
    elif args.rank_loss_weight:
        raise SystemExit("--rank-loss-weight needs --group-data")
    if args.bootstrap:
        # Rows resampled with replacement; grouped rows as whole groups (a group is one state).
        rng = np.random.default_rng(args.seed)
        pick = rng.integers(0, n_plain, n_plain)
        if group_g:
            n_groups = (train.samples - n_plain) // group_g
            g_pick = rng.integers(0, n_groups, n_groups)
            pick = np.concatenate([pick, group_rows(n_plain, g_pick, group_g)])
        train = D.Dataset(path=train.path, manifest={**train.manifest, "bootstrap_seed": args.seed},
                          x=train.x[pick], measures=train.measures[pick],
                          crashed=train.crashed[pick], traj_kind=train.traj_kind[pick])
        log(f"bootstrap resample of {train.samples} rows (seed {args.seed}), "
            f"{len(np.unique(pick))} distinct")
    val = D.load_dataset(args.val, args.model, verify, args.val_limit, args.horizon_steps)
    rank = (D.load_dataset(args.rank, args.model, verify, horizon_steps=args.horizon_steps)
            if args.rank else None)
    if val.manifest["checksum"] == train.manifest["checksum"]:
        raise SystemExit("--val must be a different dataset from --data")
    bounds = train.manifest["config"]["gain_bounds"]
    for other in [val] + ([rank] if rank else []):
        if other.manifest["config"]["gain_bounds"] != bounds:
            raise SystemExit(f"{other.path}: gain bounds differ from the training set's")

    if args.resume and args.init_from:
        raise SystemExit("--resume and --init-from exclude each other")
    if args.widen and not args.init_from:
        raise SystemExit("--widen needs --init-from (a new model takes --hidden)")
    warm_start = None
    init_airframe_box = None  # the airframes the warm start was trained on (full_airframe)
    if args.init_from:
        if args.init_from.endswith(".onnx"):  # an exported model: its exact tensors
            from .grad import onnx_initializers, taco_mlp_from_state
            model = taco_mlp_from_state(onnx_initializers(args.init_from))
            init = {"steps": 0, "wall_time_s": 0.0,
                    "airframe_bounds": exported_airframe_bounds(args.init_from)}
        else:
            init = torch.load(args.init_from, weights_only=False)
            model = model_from_state_dict(init["state_dict"])
        init_airframe_box = init.get("airframe_bounds")
        if args.model == "full_airframe" and model.d_in == train.x.shape[1] \
                and init_airframe_box is None:
            log(f"warning: {args.init_from} records no airframe box; the exported "
                f"airframe_bounds cover this run's rows only")
        expanded = (args.model == "full_airframe"
                    and model.d_in == len(D.INPUT_LAYOUTS["full"]))
        if expanded:
            # The single-airframe Full model grows the airframe inputs with zero weights; its
            # output range widens to the airframes' measures (the larger vehicles' thrust and
            # moments) and its output standardisation moves to the new targets, the last layer
            # rescaled to keep its predictions; the target transform (log mask, shifts) stays.
            model = expand_inputs(model, train.x, D.input_log_mask(args.model))
            ok = ~train.crashed
            widen_output_range(model, train.measures[ok].min(axis=0),
                               train.measures[ok].max(axis=0))
            wide = TargetTransform.of_model(args.target_transform, model)
            restandardise_outputs(model, wide(np.clip(
                D.targets(train, wide.c_max.astype(np.float32)), wide.c_min, wide.c_max)))
            log(f"expanded {args.init_from}'s inputs to {model.d_in} (airframe, zero weights)")
        widened_from = None
        if args.widen:
            widened_from = list(model.hidden)
            try:
                model = widen_hidden(model, args.widen, args.seed)
            except ValueError as e:
                raise SystemExit(f"--widen: {e}") from None
            log(f"widened the hidden layers {widened_from} -> {list(model.hidden)}")
        if model.d_in != train.x.shape[1]:
            raise SystemExit(f"--init-from: the model has {model.d_in} inputs, the data "
                             f"{train.x.shape[1]}")
        transform = TargetTransform.of_model(args.target_transform, model)
        penalty = transform.c_max.astype(np.float32)
        c_tr = np.clip(D.targets(train, penalty), transform.c_min, transform.c_max) \
            .astype(np.float32)
        warm_start = {"checkpoint": args.init_from, "previous_steps": init.get("steps", 0),
                      **({"expanded_inputs_from": len(D.INPUT_LAYOUTS["full"])}
                         if expanded else {}),
                      **({"widened_from": widened_from} if widened_from else {}),
                      "previous_wall_time_s": init.get("wall_time_s", 0.0),
                      "previous_epochs": len(init.get("history", [])),
                      "previous_command": (init.get("args") or {}).get("data")}
        log(f"warm start from {args.init_from} ({warm_start['previous_steps']} steps)")
    else:
        penalty = D.crash_penalty(train.measures, train.crashed)
        c_tr = D.targets(train, penalty)
        transform = TargetTransform(args.target_transform, c_tr)
        model = build_model(train.x, c_tr, transform, D.input_log_mask(args.model),
                            hidden=args.hidden)
    if args.canonical and not model.canonical:
        if args.model not in ("full", "full_airframe"):
            raise SystemExit(f"--canonical: the {args.model} layout has no lookahead to "
                             f"mirror by")
        model.make_canonical()
        log("inputs mapped to their canonical mirror image (model.TacoMLP.make_canonical)")
    baseline = c_tr.mean(axis=0, dtype=np.float64)  # the predict-the-mean baseline
    history = []
    if args.resume:
        ckpt = torch.load(args.resume, weights_only=False)
        if "canon_a" in ckpt["state_dict"] and not model.canonical:
            model.make_canonical()
        model.load_state_dict(ckpt["state_dict"])
        history = ckpt["history"]
        init_airframe_box = ckpt.get("airframe_bounds")
        log(f"resumed {args.resume} after {len(history)} epochs")
        if ckpt.get("warm_start"):
            # A fine-tune: its provenance, and the training space of the model it started from
            # (crash penalty = the model's output maximum), not statistics of the data.
            warm_start = ckpt["warm_start"]
            transform = TargetTransform.of_model(args.target_transform, model)
            penalty = transform.c_max.astype(np.float32)
            c_tr = np.clip(D.targets(train, penalty), transform.c_min, transform.c_max) \
                .astype(np.float32)
            baseline = c_tr.mean(axis=0, dtype=np.float64)

    def to_z(c):
        z = (transform(c) - model.y_mean.double().numpy()) / model.y_std.double().numpy()
        return torch.from_numpy(z.astype(np.float32))

    x_tr, z_tr = torch.from_numpy(train.x), to_z(c_tr)
    x_val, z_val = torch.from_numpy(val.x), to_z(D.targets(val, penalty))
    if args.epoch_val_limit:
        x_val, z_val = x_val[:args.epoch_val_limit], z_val[:args.epoch_val_limit]
    n_params = sum(p.numel() for p in model.parameters())
    log(f"{train.samples} train / {val.samples} val samples, D={model.d_in}, {n_params} parameters,"
        f" {args.epochs} epochs of {math.ceil(train.samples / args.batch)} steps")
    rank_loss = RankLoss(model, c_tr[n_plain:], group_g, args.cost_weights,
                         args.rank_loss_weight, args.listwise_loss_weight,
                         args.listwise_temperature) if group_g else None
    wall, steps = fit(model, x_tr, z_tr, x_val, z_val, args, history, n_plain, rank_loss) \
        if args.epochs > 0 else (0.0, 0)
    prev = torch.load(args.resume, weights_only=False) if args.resume else {}
    if warm_start and not args.resume:  # a resumed checkpoint's totals include its start
        prev = {"wall_time_s": warm_start["previous_wall_time_s"],
                "steps": warm_start["previous_steps"]}
    wall_total = prev.get("wall_time_s", 0.0) + wall
    steps_total = prev.get("steps", 0) + steps
    airframe_box = (union_box(init_airframe_box, rows_airframe_box(train))
                    if args.model == "full_airframe" else None)
    torch.save({"state_dict": model.state_dict(), "history": history, "wall_time_s": wall_total,
                "steps": steps_total, "args": vars(args), "warm_start": warm_start,
                "airframe_bounds": airframe_box},
               os.path.join(args.run_dir, "checkpoint.pt"))

    log("evaluating")
    validation = evaluate(model, val, penalty, baseline, args.cost_weights, rank)
    for path in args.extra_val:
        extra = D.load_dataset(path, args.model, verify, horizon_steps=args.horizon_steps)
        validation.setdefault("extra_validation", {})[path] = evaluate(
            model, extra, penalty, baseline, args.cost_weights,
            extra if extra.gains_per_state > 1 else None)
        log(f"{path}: J R² {validation['extra_validation'][path]['cost_all_rows']['r2']:.4f}")
    training = {
        "epochs": round(steps_total / math.ceil(train.samples / args.batch), 3),
        "steps": steps_total,
        "epochs_this_run": round(steps / math.ceil(train.samples / args.batch), 3),
        "epochs_planned": args.epochs,
        "time_budget_s": args.time_budget_s,
        "batch": args.batch,
        "lr": args.lr,
        "lr_schedule": f"linear warm-up over min({args.warmup_steps}, 5 % of planned) steps, "
                       f"then cosine decay per "
                       f"step to {args.lr_final} x lr over max(step fraction, training-time "
                       f"budget fraction)",
        "optimizer": "Adam (betas 0.9, 0.999, no weight decay)",
        "loss": "MSE on standardised transformed targets"
                + (f" + {args.rank_loss_weight} x within-state centred log-J MSE on "
                   f"{train.samples - n_plain} grouped rows (G = {group_g})" if group_g else "")
                + (f" + {args.listwise_loss_weight} x listwise softmax(-log J / "
                   f"{args.listwise_temperature}) cross-entropy" if group_g and
                   args.listwise_loss_weight else ""),
        "target_transform": transform.describe(),
        "crash_penalty": dict(zip(D.MEASURE_NAMES, map(float, penalty))),
        "warm_start": warm_start,
        "hidden": list(model.hidden),
        "parameters": n_params,
        "wall_time_s": round(wall_total, 1),
        "threads": args.threads,
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "seed": args.seed,
        "command": command,
        "history": history,
    }
    summary = {"model": args.model, "train_samples": train.samples,
               "validation": validation, "training": training}
    E.write_json(os.path.join(args.run_dir, "summary.json"), summary)
    log(f"val mean R² {validation['non_crashed_rows']['mean_r2']:.4f} (non-crashed), "
        f"J R² {validation['cost_all_rows']['r2']:.4f}"
        + (f", rank Spearman mean {validation['ranking']['spearman_mean']:.4f}" if rank else ""))

    if args.out:
        export(args, model, train, val, validation, training, airframe_box)
    return summary


def rows_airframe_box(ds) -> list:
    """The box [[lo, hi], …] of a multi-airframe dataset's airframe parameters."""
    af = ds.x[:, len(D.INPUT_LAYOUTS["full"]):].astype(np.float64)
    return np.stack([af.min(axis=0), af.max(axis=0)], axis=1).tolist()


def union_box(a, b) -> list:
    """The smallest box holding the boxes `a` (or None) and `b`."""
    if a is None:
        return b
    if len(a) != len(b):
        raise SystemExit(f"airframe boxes of {len(a)} and {len(b)} parameters")
    return [[min(x[0], y[0]), max(x[1], y[1])] for x, y in zip(a, b)]


def exported_airframe_bounds(onnx_path: str):
    """The `airframe_bounds` of the metadata JSON beside an exported model (None without)."""
    meta_path = os.path.splitext(onnx_path)[0] + ".json"
    if not os.path.isfile(meta_path):
        return None
    with open(meta_path) as f:
        return json.load(f).get("airframe_bounds")


def export(args, model, train, val, validation, training, airframe_box) -> None:
    name = args.model
    stem = args.export_name or name
    onnx_name = f"{stem}.onnx"
    onnx_path = os.path.join(args.out, onnx_name)
    os.makedirs(os.path.join(args.out, "plots"), exist_ok=True)
    log(f"exporting {onnx_path}")
    E.export_onnx(model, onnx_path)
    bounds = train.manifest["config"]["gain_bounds"]
    rng = np.random.default_rng(12345)
    parity = E.check_parity(model, onnx_path, E.parity_batches(val.x, bounds, rng))
    log(f"onnxruntime parity: {parity}")
    validation = {**validation, "onnxruntime_parity": parity}
    cfg = train.manifest["config"]
    meta = {
        "format": E.METADATA_FORMAT,
        "name": name,
        "onnx": onnx_name,
        "input_name": "x",
        "output_name": "c",
        "input_dim": model.d_in,
        "input_layout": D.INPUT_LAYOUTS[name],
        "output_names": D.MEASURE_NAMES,
        "output_units": D.MEASURE_UNITS,
        "gain_bounds": bounds,
        "default_cost_weights": list(map(float, args.cost_weights)),
        "horizon_steps": cfg["horizon_steps"],
        "dt_s": cfg["dt_s"],
        "lookahead_points": D.LOOKAHEAD_POINTS,
        "lookahead_dt_s": cfg["lookahead_dt_s"],
        "quaternion_order": "xyzw",
        "crash_target_rule": D.CRASH_TARGET_RULE,
        "dataset": D.dataset_info(train),
        "validation": validation,
        "training": training,
    }
    if name == "full_airframe":
        # The admissible airframes: the box of every row the model was trained on (this
        # run's and, through the checkpoints, its warm starts').
        meta["airframe_names"] = D.AIRFRAME_NAMES
        meta["airframe_bounds"] = airframe_box
    if model.canonical:
        meta["input_symmetry"] = (
            "canonical mirror image: each input is mapped, inside the graph, to the mirror "
            "image (x -> -x and/or y -> -y of v, q, omega and the lookahead) whose lookahead "
            "displacements sum to x >= 0 and y >= 0; the X quadrotor's flights are symmetric "
            "under these mirrors (models/train/model.py, TacoMLP.make_canonical)")
    assert len(meta["input_layout"]) == meta["input_dim"]
    E.write_json(os.path.join(args.out, f"{stem}.json"), meta)
    inputs = E.fixture_inputs(val.x, val.crashed, bounds, rng)
    E.write_fixture(model, os.path.join(args.out, "fixtures", f"{stem}_parity.json"),
                    onnx_name, inputs)
    title = {"full": "Full (g, o, τ̄)", "notraj": "No-Traj (g, o, pos_err)",
             "full_airframe": "Full, multi-airframe (g, o, τ̄, airframe)"}[name]
    plot_training_curve(training["history"], os.path.join(args.out, "plots",
                                                          f"{stem}_training.png"), title)
    penalty = np.array(list(training["crash_penalty"].values()), dtype=np.float32)
    w = np.asarray(args.cost_weights)
    plot_cost_scatter(E.torch_predict(model, val.x) @ w, D.targets(val, penalty) @ w,
                      os.path.join(args.out, "plots", f"{stem}_cost_scatter.png"),
                      f"{title}: validation J")
    log("done")


if __name__ == "__main__":
    main()
