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


# ------------------------------------------------------------------------------------------------ paired comparisons
def paired_bootstrap(
    a: np.ndarray,
    b: np.ndarray | None = None,
    strata: list | np.ndarray | None = None,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> dict:
    """Mean of a - b with a two-way bootstrap interval; b=None gives the interval of a's own mean.

    a, b: "s n" outcomes (training seeds x episode configurations; a 1-D array is one seed), paired by position:
    a[i, j] and b[i, j] share the seed and the configuration (task, episode), so whatever makes a configuration
    easy or hard cancels in the difference. Each replicate resamples the seeds and, within each stratum (the task
    of each column), the configurations, independently and with replacement: both the seeds (which models got
    trained) and the configurations (which starts got drawn) are sources of variance. With one seed only the
    configurations are resampled. Percentile interval. -> {"mean", "ci95": [lo, hi], "seeds", "configs"}.
    """
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    d = a if b is None else a - _paired_like(a, b)
    s, n = d.shape
    if s == 0 or n == 0:
        raise ValueError(f"paired_bootstrap needs at least one seed and one configuration, got shape {d.shape}")
    if resamples <= 0 or not 0 < level < 1:
        raise ValueError(f"resamples must be positive and level in (0, 1), got {resamples}, {level}")
    groups = [np.arange(n)] if strata is None else _strata(strata, n)
    rng = np.random.default_rng(seed)
    rows = rng.multinomial(s, np.full(s, 1 / s), size=resamples) if s > 1 else np.ones((resamples, 1))
    cols = np.zeros((resamples, n))
    for g in groups:
        cols[:, g] = rng.multinomial(len(g), np.full(len(g), 1 / len(g)), size=resamples)
    means = np.einsum("bs,sn,bn->b", rows, d, cols) / (s * n)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return {"mean": float(d.mean()), "ci95": [float(lo), float(hi)], "seeds": s, "configs": n}


def _paired_like(a: np.ndarray, b) -> np.ndarray:
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    if b.shape != a.shape:
        raise ValueError(f"paired outcomes must have the same shape (seeds x configurations): {a.shape} vs {b.shape}")
    return b


def _strata(strata, n: int) -> list[np.ndarray]:
    labels = np.asarray(strata)
    if labels.shape != (n,):
        raise ValueError(f"strata must label each of the {n} configurations, got shape {labels.shape}")
    return [np.flatnonzero(labels == value) for value in dict.fromkeys(labels.tolist())]


def mcnemar_exact(a, b) -> dict:
    """Exact McNemar test of paired binary outcomes (any shape, paired by position): only the discordant pairs
    count, and under "no difference" each is a's win with probability 1/2. -> {"a_only", "b_only", "p"} with the
    two-sided p = min(1, 2 P(Binomial(a_only + b_only, 1/2) <= min(a_only, b_only))). Pairs are treated as
    independent: pooling pairs of several training seeds ignores the seed's variance (use paired_bootstrap)."""
    x, y = np.asarray(a).astype(bool), np.asarray(b).astype(bool)
    if x.shape != y.shape:
        raise ValueError(f"paired outcomes must have the same shape: {x.shape} vs {y.shape}")
    a_only, b_only = int((x & ~y).sum()), int((~x & y).sum())
    n, k = a_only + b_only, min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n  # exact integers, one correctly rounded division
    return {"a_only": a_only, "b_only": b_only, "p": min(1.0, 2 * tail)}


def student_t_two_sided_p(t: float, df: int) -> float:
    """P(|T| >= |t|) for Student's t with integer DF, by the closed forms of Abramowitz & Stegun 26.7.3-4."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if not math.isfinite(t):
        return 0.0 if not math.isnan(t) else float("nan")
    theta = math.atan(abs(t) / math.sqrt(df))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if df % 2:  # odd: 2/pi (theta + sin cos (1 + 2/3 cos^2 + 2*4/(3*5) cos^4 + ...)), df - 3 terms after 1
        series, term = (1.0, 1.0) if df > 1 else (0.0, 0.0)
        for k in range(1, (df - 1) // 2):
            term *= c2 * (2 * k) / (2 * k + 1)
            series += term
        inside = 2 / math.pi * (theta + s * math.cos(theta) * series)
    else:  # even: sin (1 + 1/2 cos^2 + 1*3/(2*4) cos^4 + ...), df / 2 terms
        series, term = 1.0, 1.0
        for k in range(1, df // 2):
            term *= c2 * (2 * k - 1) / (2 * k)
            series += term
        inside = s * series
    return min(1.0, max(0.0, 1.0 - inside))


def paired_over_seeds(a: list[float], b: list[float]) -> dict:
    """Seed-level paired comparison of two rows (one rate per training seed, paired by seed): the mean of the
    per-seed differences a - b with its Student-t 95% interval and the paired t-test's two-sided p (df = seeds - 1;
    p is None with one seed). The seed is the unit here, so a seed's luck is not counted as evidence. Where every
    seed's difference is the same (success counts tie often) the t statistic is undefined, and p is the exact
    sign-flip test's instead: 1 for no difference, else 2 / 2^seeds, the smallest p so few seeds can give."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired seeds: {len(a)} and {len(b)} rates")
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    mean, lo, hi = mean_interval(d.tolist())
    p = None
    if len(d) > 1:
        sd = float(d.std(ddof=1))
        if sd <= 1e-12 * max(1.0, abs(mean)):  # equal differences, up to the rates' rounding
            p = 1.0 if abs(mean) <= 1e-12 else 2.0 / 2 ** len(d)
        else:
            p = student_t_two_sided_p(mean / (sd / math.sqrt(len(d))), len(d) - 1)
    return {"mean": mean, "ci95": [lo, hi], "p": p, "seeds": len(d), "per_seed": d.tolist()}


def holm(pvalues: list[float | None]) -> list[float | None]:
    """Holm-Bonferroni adjusted p-values (same order; None stays None and does not count): a comparison is
    significant at level alpha across the family when its adjusted p <= alpha."""
    valid = sorted((p, i) for i, p in enumerate(pvalues) if p is not None)
    m, out, running = len(valid), list(pvalues), 0.0
    for rank, (p, i) in enumerate(valid):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


def p_text(p: float | None) -> str:
    """A p-value as the tables print it: two significant digits, "-" where there is none."""
    return "-" if p is None else f"{p:.2g}"
