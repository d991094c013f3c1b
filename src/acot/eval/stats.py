"""Success statistics: rates with Wilson 95% confidence intervals (correct at 0% and 100%, unlike +-1.96 SE)."""

from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion; (0, 1) when n == 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# Two-sided 95% Student-t quantiles by degrees of freedom: with 2-3 seeds a normal interval would be several
# times too narrow. Beyond 30 the normal 1.96 is used.
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
         11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110, 18: 2.101, 19: 2.093,
         20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060, 26: 2.056, 27: 2.052, 28: 2.048,
         29: 2.045, 30: 2.042}  # fmt: skip


def mean_interval(values: list[float]) -> tuple[float, float, float]:
    """Mean over seeds with its Student-t 95% interval: (mean, low, high); a single value has no spread."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(x.mean())
    if len(x) == 1:
        return m, m, m
    half = _T975.get(len(x) - 1, 1.96) * float(x.std(ddof=1)) / math.sqrt(len(x))
    return m, m - half, m + half


def summarize(results: list[dict]) -> dict:
    """Per-task and overall success rate with Wilson CI, mean episode length, policy latency median."""
    tasks = sorted({r["task"] for r in results}, key=[r["task"] for r in results].index)
    out = {"tasks": {}}

    def block(rows: list[dict]) -> dict:
        k, n = sum(r["success"] for r in rows), len(rows)
        lo, hi = wilson_interval(k, n)
        lat = [x for r in rows for x in r["latency_ms"]]
        return {
            "successes": k,
            "episodes": n,
            "success_rate": k / n if n else float("nan"),
            "ci95": [lo, hi],
            "mean_length": float(np.mean([r["length"] for r in rows])) if rows else float("nan"),
            "latency_ms_median": float(np.median(lat)) if lat else float("nan"),
        }

    for task in tasks:
        out["tasks"][task] = block([r for r in results if r["task"] == task])
    out["overall"] = block(results)
    return out
