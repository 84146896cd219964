"""Ranking quality of a model as shipped (its ONNX file, through ONNX Runtime) on a ranking
dataset (`gains_per_state` > 1: consecutive samples share a state and differ in their gains).

Needs numpy and onnxruntime only, not PyTorch, so it runs wherever the models are served:

    python -m models.train.rank_onnx --model models/full.json --data /work/data/rank_onpolicy

Prints the metrics of `metrics.ranking_metrics` as JSON (Spearman of predicted vs true
J = wᵀc per state, where the predicted-best candidate ranks under the true J). With `--guard
G.json` (a horizon guard, ranked on its own longer-horizon set) it adds the guard's ranking and
`metrics.selection_safety`: how often the search's rule argmin (Ĵ + λ·Ĵ_guard) picks a
candidate that crashes within the horizon, per λ:

    python -m models.train.rank_onnx --model models/full_airframe.json \
        --guard models/full_airframe_guard.json --data /work/data/gd/op_hb_val_s0

With `--mirror-average` it adds the ranking of the mean prediction over the input's four mirror
images (`mirror_average`): the X quadrotor's flights are mirror-symmetric, so the gap to the
plain ranking is what the model's own asymmetry costs (docs/results.md, "Mirror symmetry").

A set with local gain labels (its config's `local_gains_per_state` L > 0: the last L candidates
of each state perturb the gains its flight flew there) also gets `local` and `uniform`: the
ranking among those L candidates and among the others, as the proposal search compares
candidates close together (docs/results.md, "Local gain labels").
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from . import data as D
from . import metrics as M


def predict(onnx_path: str, x: np.ndarray, batch: int = 65536) -> np.ndarray:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(onnx_path, opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return np.concatenate([sess.run(None, {name: x[i:i + batch]})[0]
                           for i in range(0, len(x), batch)])


def split_local(pred: np.ndarray, measures: np.ndarray, crashed: np.ndarray, group: int,
                local: int, w) -> dict:
    """Ranking among each state's last `local` candidates (`local`) and its first
    `group - local` (`uniform`), each a ranking set of its own."""
    s = np.arange(len(pred)).reshape(-1, group)
    out = {}
    for name, idx in (("uniform", s[:, :group - local]), ("local", s[:, group - local:])):
        k = idx.shape[1]
        if k >= 2:
            idx = idx.reshape(-1)
            out[name] = M.ranking_metrics(pred[idx], measures[idx], crashed[idx], k, w)
    return out


def variant_of(meta: dict) -> str:
    """data.variant_of, or an error naming the model."""
    variant = D.variant_of(meta)
    if variant is None:
        raise SystemExit(f"{meta.get('name')}: its input_layout is none of {list(D.INPUT_LAYOUTS)}")
    return variant


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/full.json", help="model metadata JSON")
    p.add_argument("--data", required=True, help="ranking dataset folder (taco-sim / taco-dagger)")
    p.add_argument("--ensemble", action="store_true",
                   help="also rank by every member of the model's `ensemble` and by the members' "
                        "mean prediction (J = wᵀc is linear, so the mean of the members' J)")
    p.add_argument("--guard", help="a horizon guard's metadata JSON (the model's inputs): also "
                   "report metrics.selection_safety of argmin (Ĵ + λ·Ĵ_guard) for --lambdas")
    p.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 0.3, 0.6, 1.0],
                   help="guard weights λ for --guard")
    p.add_argument("--mirror-average", action="store_true",
                   help="also rank by the mean prediction over the input's four mirror images "
                        "(data.MIRRORS; 4x the rows): how much the model's own asymmetry costs")
    args = p.parse_args()
    with open(args.model) as f:
        meta = json.load(f)
    # The dataset's horizon is the model's, or with --guard the guard's (a 1 s F̂ scored on
    # the guard's 2 s rows: does its choice survive the longer horizon?).
    gmeta = None
    if args.guard:
        with open(args.guard) as f:
            gmeta = json.load(f)
        if variant_of(gmeta) != variant_of(meta):
            raise SystemExit(f"{args.guard}: its input layout differs from {args.model}'s")
    horizon = gmeta or meta
    ds = D.load_dataset(args.data, variant_of(meta),
                        horizon_steps=int(horizon.get("horizon_steps", D.HORIZON_STEPS)))
    group = int(ds.manifest["config"].get("gains_per_state", 1))
    if group < 2:
        raise SystemExit(f"{args.data}: gains_per_state is {group}; a ranking set needs >= 2")
    if args.mirror_average and variant_of(meta) not in ("full", "full_airframe"):
        raise SystemExit(f"--mirror-average: {args.model} has no lookahead to mirror")
    here = os.path.dirname(args.model)
    onnx = os.path.join(here, meta["onnx"])
    pred = predict(onnx, ds.x)
    w = meta["default_cost_weights"]
    out = M.ranking_metrics(pred, ds.measures, ds.crashed, group, w)
    local = int(ds.manifest["config"].get("local_gains_per_state", 0))
    if 0 < local < group:
        out.update(split_local(pred, ds.measures, ds.crashed, group, local, w))
    if args.mirror_average:
        assert D.MIRRORS[0] == (1.0, 1.0)  # the identity: `pred` itself
        mean = np.mean([pred] + [predict(onnx, D.mirrored(ds.x, sx, sy))
                                 for sx, sy in D.MIRRORS[1:]], axis=0)
        out["mirror_average"] = M.ranking_metrics(mean, ds.measures, ds.crashed, group, w)
    if args.ensemble:
        members = (meta.get("ensemble") or {}).get("members") or []
        if not members:
            raise SystemExit(f"{args.model}: no `ensemble` in the metadata")
        preds = [pred]
        out["members"] = {}
        for m in members:
            with open(os.path.join(here, m)) as f:
                mm = json.load(f)
            preds.append(predict(os.path.join(here, mm["onnx"]), ds.x))
            out["members"][m] = M.ranking_metrics(preds[-1], ds.measures, ds.crashed, group, w)
        out["ensemble_mean"] = M.ranking_metrics(np.mean(preds, axis=0), ds.measures,
                                                 ds.crashed, group, w)
    if gmeta is not None:
        gpred = predict(os.path.join(os.path.dirname(args.guard), gmeta["onnx"]), ds.x)
        out["guard"] = args.guard
        out["guard_ranking"] = M.ranking_metrics(gpred, ds.measures, ds.crashed, group, w)
        out["selection_safety"] = M.selection_safety(pred, gpred, ds.measures, ds.crashed,
                                                     group, w, args.lambdas)
    out["model"] = args.model
    out["data"] = args.data
    out["policy"] = ds.manifest.get("policy")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
