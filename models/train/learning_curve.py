"""Learning curve: validation error vs training-set size.

Trains one model per size on nested prefixes of the training set, without exporting, then
collects the runs (optionally adding the shipped 1M runs) into <out>/learning_curve.json and
<out>/plots/learning_curve.png. Every size gets the same number of epochs (--epochs; the
shipped models ran ~18), i.e. the same compute per sample. (--budget-s-per-1m instead gives
each size a training-time budget proportional to its size; on a machine whose load changes
that does not give equal compute, so the shipped learning curve uses fixed epochs.)

    /work/venv-torch/bin/python -m models.train.learning_curve --model full \
        --data /work/data/train1m --val /work/data/val --rank /work/data/rank \
        --sizes 62500 125000 250000 500000 --epochs 18 \
        --run-root /work/runs/lc \
        --extra-run /work/runs/full --out models

--plot-only skips training and only collects existing runs of every model under --run-root.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

from . import train as T
from .export import write_json


def summarize(summary: dict) -> dict:
    v = summary["validation"]
    h = summary["training"]["history"]
    return {
        "model": summary["model"],
        "train_samples": summary["train_samples"],
        "epochs": summary["training"]["epochs"],
        "wall_time_s": summary["training"]["wall_time_s"],
        "final_val_loss": h[-1]["val_loss"] if h else None,
        "best_val_loss": min(r["val_loss"] for r in h) if h else None,
        "final_train_loss": h[-1]["train_loss"] if h else None,
        "mean_r2_non_crashed": v["non_crashed_rows"]["mean_r2"],
        "cost_r2_all": v["cost_all_rows"]["r2"],
        "cost_mae_all": v["cost_all_rows"]["mae"],
        "cost_mae_non_crashed": v["cost_non_crashed_rows"]["mae"],
        "spearman_mean": v.get("ranking", {}).get("spearman_mean"),
        "spearman_median": v.get("ranking", {}).get("spearman_median"),
    }


def collect(run_dirs) -> list[dict]:
    rows = []
    for d in run_dirs:
        path = os.path.join(d, "summary.json")
        if os.path.isfile(path):
            with open(path) as f:
                rows.append(summarize(json.load(f)))
    return sorted(rows, key=lambda r: (r["model"], r["train_samples"]))


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("final_val_loss", "val MSE (standardised targets)", True),
              ("cost_mae_all", "val MAE of J = wᵀc", True),
              ("mean_r2_non_crashed", "val mean R² (non-crashed)", False),
              ("spearman_mean", "ranking Spearman (mean over states)", False)]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (key, label, logy) in zip(axes.flat, panels):
        for model in sorted({r["model"] for r in rows}):
            pts = [(r["train_samples"], r[key]) for r in rows
                   if r["model"] == model and r[key] is not None]
            if pts:
                ax.plot(*zip(*pts), "o-", label=model)
        ax.set_xscale("log")
        if logy:
            ax.set_yscale("log")
        ax.set_xlabel("training samples")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("Learning curve (validation: seed-3 set; ranking: seed-2 set)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description="learning curve: validation error vs training size")
    p.add_argument("--model", choices=["full", "notraj"])
    p.add_argument("--data")
    p.add_argument("--val")
    p.add_argument("--rank")
    p.add_argument("--sizes", type=int, nargs="*", default=[62500, 125000, 250000, 500000])
    p.add_argument("--epochs", type=int, default=24)
    p.add_argument("--budget-s-per-1m", type=float,
                   help="training time budget per million samples (scaled to each size)")
    p.add_argument("--epoch-val-limit", type=int, default=50000,
                   help="validation rows for the per-epoch loss (final metrics use all)")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--target-transform", default="log")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--run-root", required=True)
    p.add_argument("--extra-run", nargs="*", default=[], help="run dirs to include (shipped runs)")
    p.add_argument("--out", required=True, help="folder for learning_curve.json and plots/")
    p.add_argument("--plot-only", action="store_true")
    a = p.parse_args(argv)
    if not a.plot_only:
        for n in a.sizes:
            run_dir = os.path.join(a.run_root, f"{a.model}_{n}")
            T.main(["--model", a.model, "--data", a.data, "--val", a.val,
                    *(["--rank", a.rank] if a.rank else []), "--limit", str(n),
                    "--epochs", str(a.epochs), "--batch", str(a.batch),
                    "--target-transform", a.target_transform, "--threads", str(a.threads),
                    "--run-dir", run_dir, "--epoch-val-limit", str(a.epoch_val_limit),
                    *(["--time-budget-s", str(a.budget_s_per_1m * n / 1e6)]
                      if a.budget_s_per_1m else [])])
    rows = collect(sorted(glob.glob(os.path.join(a.run_root, "*"))) + a.extra_run)
    os.makedirs(os.path.join(a.out, "plots"), exist_ok=True)
    write_json(os.path.join(a.out, "learning_curve.json"), {"runs": rows})
    plot(rows, os.path.join(a.out, "plots", "learning_curve.png"))
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
