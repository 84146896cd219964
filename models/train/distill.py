"""A small screening predictor F̂_s distilled from a trained model F̂ (issue 14: swarm-scale
decisions).

The cascade search of taco-tuner ranks many gain candidates on F̂_s and re-evaluates only the
best few on F̂; F̂_s therefore has to rank candidates the way F̂ does on the candidates the
search produces, not to be accurate on the simulator's truth by itself. It is trained on F̂'s
own predictions (knowledge distillation, Hinton et al. 2015): for every state of a datagen
dataset (its o and τ̄; the dataset's gains and measures are not used) the gains are drawn as the
search draws them — uniform in the bounds, the nominal gains, and Gaussian perturbations
(σ = 5 % and 15 % of each bound width) of the teacher's best uniform candidate — and labelled
by the teacher through onnxruntime. The loss is the teacher's own: MSE on the standardised,
transformed targets (`model.TargetTransform`, the teacher's shifts and output range), so the
exported student has the same contract (input "x" [batch, D], output "c" [batch, 8], physical
units) and the same clamping as the teacher.

Resumable: `--run-dir` holds the labelled rows (`distill_rows.npz`) and a checkpoint after
every epoch; rerunning the same command continues where it stopped.

    python -m models.train.distill --teacher models/full.json --states /work/data/distill_states \
        --rank /work/data/rank_val43 --hidden 128,128,64 --out models --run-dir /work/runs/screen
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
from .model import TacoMLP, TargetTransform

#: taco_core::Gains::NOMINAL (the Crazyflie preset's gains, RotorPy's SE3Control).
NOMINAL_GAINS = [6.5, 6.5, 15.0, 4.0, 4.0, 9.0, 544.0, 46.64]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--teacher", required=True, help="metadata JSON of the teacher (full.json)")
    p.add_argument("--states", required=True, help="datagen folder whose states are used")
    p.add_argument("--states-limit", type=int, default=200_000)
    p.add_argument("--val-fraction", type=float, default=0.05,
                   help="last fraction of the states held out for the distillation loss")
    p.add_argument("--uniform", type=int, default=31, help="uniform gains per state (+ nominal)")
    p.add_argument("--near", type=int, default=24, help="σ = 5 %% perturbations of the best")
    p.add_argument("--mid", type=int, default=8, help="σ = 15 %% perturbations of the best")
    p.add_argument("--rank", help="datagen ranking folder (gains-per-state > 1) for the "
                                  "cascade check against the simulator's truth")
    p.add_argument("--hidden", default="128,128,64")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--batch", type=int, default=2048)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--lr-final", type=float, default=0.02)
    p.add_argument("--time-budget-s", type=float, default=0.0,
                   help="stop after this many seconds of training in this run (0: none)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default="full_screen", help="output file stem")
    p.add_argument("--out", help="export folder (the models folder)")
    p.add_argument("--run-dir", required=True)
    return p.parse_args(argv)


def teacher_session(meta_path: str, threads: int):
    import onnxruntime as ort
    with open(meta_path) as f:
        meta = json.load(f)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    sess = ort.InferenceSession(os.path.join(os.path.dirname(meta_path), meta["onnx"]), so,
                                providers=["CPUExecutionProvider"])

    def predict(x: np.ndarray, batch: int = 16384) -> np.ndarray:
        return np.concatenate([sess.run(["c"], {"x": x[i:i + batch]})[0]
                               for i in range(0, len(x), batch)])
    return meta, predict


def label_rows(states: np.ndarray, meta: dict, teacher, args, rng) -> tuple[np.ndarray, np.ndarray]:
    """Gains drawn as the search draws them for every state, labelled by the teacher."""
    lo, hi = np.asarray(meta["gain_bounds"], dtype=np.float64).T
    w = np.asarray(meta["default_cost_weights"])
    ctx = states[:, 8:]
    n, d = len(states), states.shape[1]
    xs, cs = [], []
    chunk = 4096
    t0 = time.time()
    for s in range(0, n, chunk):
        c_ctx = ctx[s:s + chunk]
        m = len(c_ctx)
        g_uni = rng.uniform(lo, hi, size=(m, args.uniform, 8))
        g_nom = np.broadcast_to(np.asarray(NOMINAL_GAINS), (m, 1, 8))
        g0 = np.concatenate([g_nom, g_uni], axis=1)
        x0 = np.concatenate([g0, np.broadcast_to(c_ctx[:, None], (m, g0.shape[1], d - 8))], 2)
        x0 = x0.reshape(-1, d).astype(np.float32)
        c0 = teacher(x0)
        j0 = (c0 @ w).reshape(m, -1)
        best = g0[np.arange(m), j0.argmin(axis=1)]
        width = hi - lo
        near = best[:, None] + rng.standard_normal((m, args.near, 8)) * 0.05 * width
        mid = best[:, None] + rng.standard_normal((m, args.mid, 8)) * 0.15 * width
        g1 = np.clip(np.concatenate([near, mid], axis=1), lo, hi)
        x1 = np.concatenate([g1, np.broadcast_to(c_ctx[:, None], (m, g1.shape[1], d - 8))], 2)
        x1 = x1.reshape(-1, d).astype(np.float32)
        c1 = teacher(x1)
        xs += [x0, x1]
        cs += [c0, c1]
        if (s // chunk) % 10 == 0:
            log(f"labelled {s + m}/{n} states ({time.time() - t0:.0f} s)")
    return np.concatenate(xs), np.concatenate(cs)


def transform_of(meta: dict) -> TargetTransform:
    tt = meta["training"]["target_transform"]
    t = TargetTransform.__new__(TargetTransform)
    t.kind = tt["kind"]
    t.log_mask = np.asarray(tt["log_outputs"], dtype=bool)
    t.shift = np.asarray(tt["shift"], dtype=np.float64)
    t.c_min = np.asarray(tt["output_min"], dtype=np.float64)
    t.c_max = np.asarray(tt["output_max"], dtype=np.float64)
    t.y_cap = np.where(t.log_mask, np.log(np.maximum(t.c_max + t.shift, 1e-30)), 0.0)
    return t


def flops_per_row(d_in: int, hidden, n_out: int = 8) -> int:
    dims = [d_in, *hidden, n_out]
    return sum(2 * a * b for a, b in zip(dims, dims[1:]))


@torch.no_grad()
def predict(model: TacoMLP, x: np.ndarray, batch: int = 16384) -> np.ndarray:
    return E.torch_predict(model, x, batch)


def cascade_check(model: TacoMLP, teacher, rank: D.Dataset, w: np.ndarray, penalty: np.ndarray,
                  tops=(1, 4, 8, 16)) -> dict:
    """On true closed-loop outcomes (states × gains of a ranking set): the percentile (0 = best)
    of the true cost of the candidate each rule picks, and the Spearman correlations."""
    g = rank.gains_per_state
    n = rank.samples // g
    true_j = (D.targets(rank, penalty) @ w).reshape(n, g)
    j_s = (predict(model, rank.x) @ w).reshape(n, g)
    j_t = (teacher(rank.x) @ w).reshape(n, g)
    true_rank = true_j.argsort(axis=1).argsort(axis=1) / (g - 1)

    def spearman(a, b):
        ra, rb = a.argsort(1).argsort(1).astype(float), b.argsort(1).argsort(1).astype(float)
        ra -= ra.mean(1, keepdims=True)
        rb -= rb.mean(1, keepdims=True)
        den = np.sqrt((ra ** 2).sum(1) * (rb ** 2).sum(1))
        ok = den > 0
        return float(np.mean((ra * rb).sum(1)[ok] / den[ok]))

    out = {"states": int(n), "candidates_per_state": int(g),
           "spearman_student_truth": spearman(j_s, true_j),
           "spearman_teacher_truth": spearman(j_t, true_j),
           "spearman_student_teacher": spearman(j_s, j_t),
           "teacher_pick_percentile_mean": float(true_rank[np.arange(n), j_t.argmin(1)].mean()),
           "teacher_pick_in_top10_fraction": float(
               (true_rank[np.arange(n), j_t.argmin(1)] <= 0.1).mean())}
    for k in tops:
        top = np.argsort(j_s, axis=1)[:, :k]
        pick = top[np.arange(n), np.take_along_axis(j_t, top, 1).argmin(1)]
        pct = true_rank[np.arange(n), pick]
        out[f"cascade_top{k}_percentile_mean"] = float(pct.mean())
        out[f"cascade_top{k}_in_top10_fraction"] = float((pct <= 0.1).mean())
    return out


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    os.makedirs(args.run_dir, exist_ok=True)
    command = " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable), "-m",
                                                "models.train.distill", *(argv or sys.argv[1:])])
    meta, teacher = teacher_session(args.teacher, args.threads)
    hidden = [int(h) for h in args.hidden.split(",")]
    rows_path = os.path.join(args.run_dir, "distill_rows.npz")
    states_ds = D.load_dataset(args.states, meta["name"], limit=args.states_limit)
    if os.path.exists(rows_path):
        z = np.load(rows_path)
        x, c, n_states = z["x"], z["c"], int(z["n_states"])
        log(f"labelled rows from {rows_path}: {len(x)}")
    else:
        rng = np.random.default_rng(args.seed)
        t0 = time.time()
        x, c = label_rows(states_ds.x, meta, teacher, args, rng)
        n_states = states_ds.samples
        np.savez(rows_path, x=x, c=c, n_states=n_states, label_s=time.time() - t0)
        log(f"labelled {len(x)} rows in {time.time() - t0:.0f} s")
    per_state = len(x) // n_states
    # Rows are grouped per chunk of states, not per state; hold out whole trailing chunks.
    n_val = int(len(x) * args.val_fraction)
    x_tr, c_tr, x_va, c_va = x[:-n_val], c[:-n_val], x[-n_val:], c[-n_val:]
    transform = transform_of(meta)
    x_mean = x_tr.mean(0, dtype=np.float64)
    x_std = np.where(x_tr.std(0, dtype=np.float64) < 1e-6, 1.0, x_tr.std(0, dtype=np.float64))
    y = transform(c_tr)
    y_mean, y_std = y.mean(0), np.where(y.std(0) < 1e-12, 1.0, y.std(0))
    model = TacoMLP(x_mean, x_std, y_mean, y_std, transform.log_mask, transform.shift,
                    transform.y_cap, transform.c_min, transform.c_max, hidden=hidden)
    to_z = lambda cc: torch.from_numpy(((transform(cc) - y_mean) / y_std).astype(np.float32))  # noqa: E731
    xt, zt = torch.from_numpy(x_tr), to_z(c_tr)
    xv, zv = torch.from_numpy(x_va), to_z(c_va)
    ckpt_path = os.path.join(args.run_dir, "checkpoint.pt")
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    history, wall = [], 0.0
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, weights_only=False)
        if ck["hidden"] != hidden:
            raise SystemExit(f"{ckpt_path} is a {ck['hidden']} model, --hidden is {hidden}")
        model.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["opt"])
        history, wall = ck["history"], ck["wall_time_s"]
        log(f"resumed after {len(history)} epochs")
    steps_per_epoch = math.ceil(len(xt) / args.batch)
    total = steps_per_epoch * args.epochs
    g = torch.Generator().manual_seed(args.seed)
    run_start = time.time()
    for epoch in range(len(history), args.epochs):
        if args.time_budget_s and time.time() - run_start > args.time_budget_s:
            log("time budget spent; rerun the command to continue")
            break
        model.train()
        t0 = time.time()
        perm = torch.randperm(len(xt), generator=g)
        acc = 0.0
        for b in range(steps_per_epoch):
            step = epoch * steps_per_epoch + b
            frac = step / total
            lr = args.lr * (args.lr_final + (1 - args.lr_final) * 0.5 * (1 + math.cos(math.pi * frac)))
            for pg in opt.param_groups:
                pg["lr"] = lr
            idx = perm[b * args.batch:(b + 1) * args.batch]
            loss = torch.mean((model.normalized(xt[idx]) - zt[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            acc += float(loss)
        model.eval()
        with torch.no_grad():
            vl = float(np.mean([torch.mean((model.normalized(xv[i:i + 16384]) - zv[i:i + 16384]) ** 2)
                                for i in range(0, len(xv), 16384)]))
        wall += time.time() - t0
        history.append({"epoch": epoch + 1, "train_loss": acc / steps_per_epoch, "val_loss": vl,
                        "lr_end": lr, "train_s": round(wall, 1)})
        log(f"epoch {epoch + 1}/{args.epochs}: train {acc / steps_per_epoch:.4f} val {vl:.4f} "
            f"({time.time() - t0:.0f} s)")
        torch.save({"state_dict": model.state_dict(), "opt": opt.state_dict(), "hidden": hidden,
                    "history": history, "wall_time_s": wall}, ckpt_path)
    w = np.asarray(meta["default_cost_weights"])
    penalty = transform.c_max.astype(np.float32)
    cs = predict(model, x_va)
    jt, js = c_va @ w, cs @ w
    summary = {"distill_val_rows": int(len(x_va)), "distill_val_z_mse": history[-1]["val_loss"]
               if history else None,
               "distill_val_cost_r2": float(1 - np.mean((js - jt) ** 2) / np.var(jt))}
    if args.rank:
        rank = D.load_dataset(args.rank, meta["name"])
        summary["cascade_on_truth"] = cascade_check(model, teacher, rank, w, penalty)
        summary["cascade_on_truth"]["dataset"] = D.dataset_info(rank)
    log(json.dumps(summary, indent=1))
    training = {
        "kind": "distillation",
        "teacher": os.path.basename(args.teacher),
        "teacher_checksum": meta.get("dataset", {}).get("checksum"),
        "states": D.dataset_info(states_ds),
        "rows": int(len(x)), "rows_per_state": per_state,
        "gain_draws": f"nominal + {args.uniform} uniform; {args.near} at σ 5 % and {args.mid} "
                      "at σ 15 % of the bound width around the teacher's best of those",
        "hidden": hidden, "parameters": sum(p.numel() for p in model.parameters()),
        "flops_per_row": flops_per_row(len(x_mean), hidden),
        "epochs": len(history), "batch": args.batch, "lr": args.lr,
        "lr_schedule": f"cosine per step to {args.lr_final} x lr",
        "optimizer": "Adam", "loss": "MSE on the teacher's standardised transformed targets",
        "target_transform": meta["training"]["target_transform"],
        "wall_time_s": round(wall, 1), "threads": args.threads,
        "torch_version": torch.__version__, "python_version": platform.python_version(),
        "command": command, "history": history,
    }
    E.write_json(os.path.join(args.run_dir, "summary.json"),
                 {"validation": summary, "training": training})
    if args.out:
        onnx_name = f"{args.name}.onnx"
        path = os.path.join(args.out, onnx_name)
        E.export_onnx(model, path)
        rng = np.random.default_rng(12345)
        parity = E.check_parity(model, path, E.parity_batches(x_va, meta["gain_bounds"], rng))
        log(f"onnxruntime parity: {parity}")
        out_meta = {k: meta[k] for k in (
            "format", "name", "input_name", "output_name", "input_dim", "input_layout",
            "output_names", "output_units", "gain_bounds", "default_cost_weights",
            "horizon_steps", "dt_s", "lookahead_points", "lookahead_dt_s", "quaternion_order",
            "crash_target_rule")}
        out_meta.update({"onnx": onnx_name, "role": "screen", "screen_of": os.path.basename(args.teacher),
                         "dataset": meta.get("dataset", {}),
                         "validation": {**summary, "onnxruntime_parity": parity},
                         "training": training})
        E.write_json(os.path.join(args.out, f"{args.name}.json"), out_meta)
        fixture_x = E.fixture_inputs(rank.x if args.rank else x_va,
                                     rank.crashed if args.rank else np.zeros(len(x_va), bool) | (np.arange(len(x_va)) < 2),
                                     meta["gain_bounds"], rng)
        E.write_fixture(model, os.path.join(args.out, "fixtures", f"{args.name}_parity.json"),
                        onnx_name, fixture_x)
        log(f"exported {path}")
    return summary


if __name__ == "__main__":
    main()
