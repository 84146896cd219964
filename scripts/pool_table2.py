#!/usr/bin/env python3
"""Pooled, paired comparison of `taco-sim eval table2 --out` folders over several seeds.

Single flights decide a 50-trajectory Table II mean (a crash drops a flight, a near-crash adds
~1 m), so settings are compared here over several seeds at once: per set, the summed mean
error of TACO (Full) over the flights that both the candidate and the baseline survive,
against the baseline's (paired), plus all crashes, crash* (TACO crashes, Nominal survives) and
the flights, both alive, where TACO is worse than Nominal, and the number of seeds on which the
candidate's TACO crashes are ≤ the baseline's (issue 14's per-seed "no extra crashes").
Standard library only; tests/taco-e2e/tests/pool_table2.rs runs it on synthetic folders.

    python3 scripts/pool_table2.py BASELINE CANDIDATE [CANDIDATE ...]

Each argument is a comma-separated list of table2 output folders (results.csv, results.json),
one per seed, in the same seed order for every argument; the runs must include the `full` and
`nominal` methods. Example (docs/results.md, "a validation-seed protocol"):

    python3 scripts/pool_table2.py out/full_s100,out/full_s101 out/prop_s100,out/prop_s101
"""

import csv
import json
import os
import sys

SETS = ["minsnap", "minsnap-hard", "minsnap-varying", "zigzag", "lissajous"]


def load(folder):
    """{(method, set, trajectory): (mean_err_m, crashed)} and the run's seed."""
    for name in ("results.json", "results.csv"):
        if not os.path.isfile(os.path.join(folder, name)):
            raise SystemExit(f"{folder}: no {name} (not a `taco-sim eval table2 --out` folder, "
                             "or its run has not finished)")
    with open(os.path.join(folder, "results.json")) as f:
        seed = json.load(f)["config"]["seed"]
    rows = {}
    with open(os.path.join(folder, "results.csv")) as f:
        for r in csv.DictReader(f):
            rows[(r["method"], r["set"], int(r["trajectory"]))] = (
                float(r["mean_err_m"]), r["crashed"] == "true")
    return rows, seed


def pooled(base, cand):
    """One line of the table for `cand` (list of loaded runs) against `base`."""
    cells, crashes, crash_star, worse = [], 0, 0, 0
    for s in SETS:
        a = b = 0.0
        n_crash = 0
        for (d, _), (r, _) in zip(cand, base):
            for key, (err, crashed) in d.items():
                method, st, t = key
                if method != "full" or st != s:
                    continue
                ref = r.get(key)
                nom = d.get(("nominal", st, t))
                if ref is None or nom is None:
                    raise SystemExit(f"{st} trajectory {t}: missing in the baseline or Nominal")
                n_crash += crashed
                crash_star += crashed and not nom[1]
                worse += (not crashed) and (not nom[1]) and err > nom[0]
                if not crashed and not ref[1]:
                    a += err
                    b += ref[0]
        crashes += n_crash
        cells.append(f"{100 * (a / b - 1):+.1f} % ({n_crash})" if b > 0 else f"— ({n_crash})")
    seeds_ok = sum(
        tacos(d) <= tacos(r) for (d, _), (r, _) in zip(cand, base))
    return cells, crashes, crash_star, worse, seeds_ok


def tacos(rows):
    """TACO (Full)'s crashes in one run."""
    return sum(crashed for (method, _, _), (_, crashed) in rows.items() if method == "full")


def main(argv):
    if len(argv) < 2:
        raise SystemExit(__doc__)
    runs = [[load(f) for f in arg.split(",")] for arg in argv]
    seeds = [s for _, s in runs[0]]
    for arg, r in zip(argv, runs):
        if [s for _, s in r] != seeds:
            raise SystemExit(f"{arg}: seeds {[s for _, s in r]} differ from the baseline's {seeds}")
    print(f"seeds {seeds}; paired error against {argv[0].split(',')[0]} … (crashes)")
    print("| run | " + " | ".join(SETS) + " | crashes | crash* | worse | seeds ≤ base crashes |")
    print("|---" * (len(SETS) + 5) + "|")
    for arg, r in zip(argv, runs):
        cells, c, cs, w, ok = pooled(runs[0], r)
        print(f"| {arg.split(',')[0]} … | " + " | ".join(cells)
              + f" | {c} | {cs} | {w} | {ok} of {len(seeds)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
