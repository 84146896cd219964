"""Evaluation: per-output R²/MAE against a predict-the-mean baseline, and ranking quality."""

from __future__ import annotations

import numpy as np

#: Default cost weights w for J = wᵀc: per-axis mean position error, small velocity-error and
#: body-rate terms, no effort terms, terminal position error (emphasises tracking).
DEFAULT_COST_WEIGHTS = [1.0, 1.0, 1.0, 0.1, 0.01, 0.0, 0.0, 1.0]


def rankdata(a: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 of a 1-D array, ties sharing their average rank."""
    a = np.asarray(a)
    order = np.argsort(a, kind="mergesort")
    s = a[order]
    ranks = np.empty(len(a), dtype=np.float64)
    # boundaries of runs of equal values
    edges = np.flatnonzero(np.r_[True, s[1:] != s[:-1], True])
    for lo, hi in zip(edges[:-1], edges[1:]):
        ranks[order[lo:hi]] = 0.5 * (lo + hi - 1)
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (NaN when either side is constant)."""
    ra, rb = rankdata(a), rankdata(b)
    ra -= ra.mean()
    rb -= rb.mean()
    den = np.sqrt((ra * ra).sum() * (rb * rb).sum())
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


def regression_metrics(pred: np.ndarray, true: np.ndarray, baseline: np.ndarray,
                       names: list[str]) -> dict:
    """Per-output R² and MAE of `pred` and of the constant `baseline` prediction."""
    pred, true = pred.astype(np.float64), true.astype(np.float64)
    base = np.broadcast_to(np.asarray(baseline, dtype=np.float64), true.shape)
    ss_tot = ((true - true.mean(axis=0)) ** 2).sum(axis=0)

    def r2(p):
        return 1.0 - ((true - p) ** 2).sum(axis=0) / np.where(ss_tot > 0, ss_tot, np.nan)

    out = {
        "samples": int(len(true)),
        "r2": dict(zip(names, r2(pred).tolist())),
        "mae": dict(zip(names, np.abs(pred - true).mean(axis=0).tolist())),
        "baseline_r2": dict(zip(names, r2(base).tolist())),
        "baseline_mae": dict(zip(names, np.abs(base - true).mean(axis=0).tolist())),
    }
    out["mean_r2"] = float(np.nanmean(list(out["r2"].values())))
    out["baseline_mean_r2"] = float(np.nanmean(list(out["baseline_r2"].values())))
    return out


def cost_metrics(pred: np.ndarray, true: np.ndarray, baseline: np.ndarray, w) -> dict:
    """R² and MAE of the scalar cost J = wᵀc, for the model and the baseline."""
    w = np.asarray(w, dtype=np.float64)
    jp, jt = pred.astype(np.float64) @ w, true.astype(np.float64) @ w
    jb = float(np.asarray(baseline, dtype=np.float64) @ w)
    ss_tot = ((jt - jt.mean()) ** 2).sum()
    return {
        "r2": float(1.0 - ((jt - jp) ** 2).sum() / ss_tot),
        "mae": float(np.abs(jt - jp).mean()),
        "baseline_r2": float(1.0 - ((jt - jb) ** 2).sum() / ss_tot),
        "baseline_mae": float(np.abs(jt - jb).mean()),
        "spearman": spearman(jp, jt),
    }


def per_state_costs(pred: np.ndarray, measures: np.ndarray, crashed: np.ndarray, group: int,
                    w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[states, group] arrays of a ranking set (consecutive blocks of `group` candidates):
    predicted J = wᵀĉ, true J = wᵀc with crashed candidates at +inf, and the crash flags."""
    w = np.asarray(w, dtype=np.float64)
    n = len(pred) // group
    cr = crashed.reshape(n, group).astype(bool)
    jp = (pred.astype(np.float64) @ w).reshape(n, group)
    jt = np.where(cr, np.inf, (measures.astype(np.float64) @ w).reshape(n, group))
    return jp, jt, cr


def ranking_metrics(pred: np.ndarray, measures: np.ndarray, crashed: np.ndarray,
                    group: int, w) -> dict:
    """Per-state ranking quality on a ranking set (consecutive blocks of `group` candidates).

    True J = wᵀc uses the measured c of non-crashed candidates; crashed candidates are the
    worst (J = +inf, tied among themselves). States whose true J is constant (every candidate
    crashed) have no defined correlation and are left out (counted in `states_undefined`).
    Also reports where the predicted-best candidate ranks under the true J
    (`top1_true_percentile`: 0 = it is the true best, 1 = the true worst), which is what a
    gain search that picks argmin Ĵ experiences.
    """
    jp, jt, _ = per_state_costs(pred, measures, crashed, group, w)
    n = len(jp)
    rho, top1 = [], []
    for s in range(n):
        r = spearman(jp[s], jt[s])
        if np.isnan(r):
            continue
        rho.append(r)
        true_rank = rankdata(jt[s])
        top1.append(true_rank[np.argmin(jp[s])] / (group - 1))
    rho, top1 = np.array(rho), np.array(top1)
    return {
        "states": int(n),
        "candidates_per_state": int(group),
        "states_undefined": int(n - len(rho)),
        "spearman_mean": float(rho.mean()),
        "spearman_median": float(np.median(rho)),
        "spearman_p10": float(np.percentile(rho, 10)),
        "top1_true_percentile_mean": float(top1.mean()),
        "top1_true_percentile_median": float(np.median(top1)),
        # Share of states whose predicted-best candidate is in the true best 10 %.
        "top1_in_true_top10": float((top1 <= 0.1).mean()),
    }


def selection_safety(pred: np.ndarray, guard_pred: np.ndarray, measures: np.ndarray,
                     crashed: np.ndarray, group: int, w, lambdas) -> dict:
    """How safe the search's choice rule argmin (Ĵ + λ·Ĵ_guard) is on a ranking set, per λ
    (λ = 0: F̂ alone).

    Closed-loop crash counts are Poisson-noisy (about ±7 for 50 crashes); this measures the
    same failure offline on thousands of states: over the *mixed* states (some candidates
    crash within the dataset's horizon, some survive), the share whose chosen candidate
    crashes (`crash_pick`; `random` is the share a uniform choice would crash, the crashed
    fraction of those states), and over the states whose choice survives, the median ratio of
    its true J to the state's true best (`j_ratio_median`, the tracking price of the rule)."""
    jf, jt, cr = per_state_costs(pred, measures, crashed, group, w)
    jg, _, _ = per_state_costs(guard_pred, measures, crashed, group, w)
    n = len(jf)
    mixed = cr.any(1) & ~cr.all(1)
    alive = ~cr.all(1)
    rows = np.arange(n)
    out = {"states": int(n), "mixed_states": int(mixed.sum()),
           "random": float(cr[mixed].mean()) if mixed.any() else float("nan"), "rules": {}}
    for lam in lambdas:
        # NaN scores never win (as in the server's search).
        pick = np.nan_to_num(jf + float(lam) * jg, nan=np.inf).argmin(1)
        crash_pick = cr[rows, pick]
        ok = alive & ~crash_pick
        out["rules"][str(lam)] = {
            "crash_pick": float(crash_pick[mixed].mean()) if mixed.any() else float("nan"),
            "j_ratio_median": float(np.median(jt[rows, pick][ok] / jt.min(1)[ok])),
        }
    return out
