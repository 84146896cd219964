"""Prints the README's metric tables (markdown) from the shipped metadata and learning curve.

    /work/venv-torch/bin/python -m models.train.report models
"""

from __future__ import annotations

import json
import os
import sys


def _load(path):
    with open(path) as f:
        return json.load(f)


def per_output_table(metas: dict) -> str:
    names = next(iter(metas.values()))["output_names"]
    head = "| output | " + " | ".join(
        f"{m} R² | {m} MAE" for m in metas) + " | mean-baseline R² | mean-baseline MAE |"
    lines = [head, "|" + "---|" * (2 * len(metas) + 3)]
    for blk, label in [("non_crashed_rows", "non-crashed rows"), ("all_rows", "all rows")]:
        lines.append(f"| *{label}* |" + " |" * (2 * len(metas) + 2))
        for name in names:
            row = [name]
            for meta in metas.values():
                v = meta["validation"][blk]
                row += [f"{v['r2'][name]:.3f}", f"{v['mae'][name]:.4g}"]
            v = next(iter(metas.values()))["validation"][blk]
            row += [f"{v['baseline_r2'][name]:.3f}", f"{v['baseline_mae'][name]:.4g}"]
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def cost_table(metas: dict) -> str:
    lines = ["| | " + " | ".join(metas) + " | mean baseline |", "|---|" + "---|" * (len(metas) + 1)]
    for blk, label in [("cost_non_crashed_rows", "non-crashed"), ("cost_all_rows", "all rows")]:
        for key in ["r2", "mae", "spearman"]:
            row = [f"J {key} ({label})"] + [f"{m['validation'][blk][key]:.4f}" for m in metas.values()]
            base = next(iter(metas.values()))["validation"][blk].get(f"baseline_{key}")
            row.append(f"{base:.4f}" if base is not None else "–")
            lines.append("| " + " | ".join(row) + " |")
    for key in ["spearman_mean", "spearman_median", "spearman_p10",
                "top1_true_percentile_mean", "top1_true_percentile_median"]:
        row = [f"ranking {key}"] + [f"{m['validation']['ranking'][key]:.4f}" for m in metas.values()]
        lines.append("| " + " | ".join(row) + " | – |")
    return "\n".join(lines)


def learning_curve_table(path: str) -> str:
    rows = _load(path)["runs"]
    lines = ["| model | samples | epochs | val MSE (z) | mean R² (non-crashed) | J MAE (all) | "
             "J R² (all) | Spearman mean | Spearman median | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['train_samples']} | {r['epochs']:.3g} | "
                     f"{r['final_val_loss']:.4f} | {r['mean_r2_non_crashed']:.4f} | "
                     f"{r['cost_mae_all']:.4f} | {r['cost_r2_all']:.4f} | "
                     f"{r['spearman_mean']:.4f} | {r['spearman_median']:.4f} | "
                     f"{r['wall_time_s']:.0f} |")
    return "\n".join(lines)


def main(argv=None):
    folder = (argv or sys.argv[1:] or ["models"])[0]
    metas = {n: _load(os.path.join(folder, f"{n}.json")) for n in ["full", "notraj"]
             if os.path.isfile(os.path.join(folder, f"{n}.json"))}
    print(per_output_table(metas), end="\n\n")
    print(cost_table(metas), end="\n\n")
    lc = os.path.join(folder, "learning_curve.json")
    if os.path.isfile(lc):
        print(learning_curve_table(lc))


if __name__ == "__main__":
    main()
