"""Reduced precision through ONNX Runtime (issue 14): the ranking loss and the speed of an int8
(dynamic quantization) copy of a shipped model against the float32 original.

Needs numpy and onnxruntime only (not PyTorch):

    python -m models.train.quant_check --model models/full.json \
        --data /work/data/rank_onpolicy_s33 /work/data/rank_cl

Writes the quantized copies to --out (default /tmp) and prints, per ranking set and variant,
the ranking metrics of `metrics.ranking_metrics`, then the time of one 1 280-row forward pass
(the paper's search round, 1 ONNX Runtime thread): median over 60 passes.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from . import data as D
from . import metrics as M


def session(path: str):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/full.json")
    p.add_argument("--data", nargs="+", required=True, help="ranking datasets (gains_per_state > 1)")
    p.add_argument("--out", default="/tmp")
    args = p.parse_args()
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with open(args.model) as f:
        meta = json.load(f)
    src = os.path.join(os.path.dirname(args.model), meta["onnx"])
    variants = {"float32": src}
    for name, kw in {"int8": {}, "int8_per_channel": {"per_channel": True}}.items():
        dst = os.path.join(args.out, f"{meta['name']}_{name}.onnx")
        quantize_dynamic(src, dst, weight_type=QuantType.QInt8, **kw)
        variants[name] = dst
    sessions = {k: session(v) for k, v in variants.items()}
    for k, v in variants.items():
        print(f"{k}: {os.path.getsize(v)} bytes")
    keys = ["spearman_mean", "spearman_median", "spearman_p10", "top1_in_true_top10",
            "top1_true_percentile_mean"]
    rows = None
    for path in args.data:
        ds = D.load_dataset(path, meta["name"])
        group = int(ds.manifest["config"]["gains_per_state"])
        rows = ds.x[:1280].copy() if rows is None else rows
        for k, s in sessions.items():
            pred = np.concatenate([s.run(None, {"x": ds.x[i:i + 65536]})[0]
                                   for i in range(0, len(ds.x), 65536)])
            r = M.ranking_metrics(pred, ds.measures, ds.crashed, group,
                                  meta["default_cost_weights"])
            print(path, k, {m: round(float(r[m]), 4) for m in keys})
    for k, s in sessions.items():
        for _ in range(5):
            s.run(None, {"x": rows})
        ts = []
        for _ in range(60):
            t = time.perf_counter()
            s.run(None, {"x": rows})
            ts.append(time.perf_counter() - t)
        print(f"{k}: 1280 rows, 1 thread: median {1e3 * np.median(ts):.2f} ms")


if __name__ == "__main__":
    main()
