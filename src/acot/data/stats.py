"""Per-episode and dataset statistics as LeRobot computes and stores them."""

from __future__ import annotations

import numpy as np

from acot.data.format import QUANTILES


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-episode statistics of a numeric feature "n d": each "d"; count "1".

    Quantiles are the inverse empirical distribution (the smallest value with at least q of the frames at or
    below it), which LeRobot's 5000-bin histograms approximate."""
    x = values.astype(np.float64).reshape(len(values), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0, method="inverted_cdf")
    return out


def image_sample(n: int, limit: int = 100) -> np.ndarray:
    """Frames of an n-frame episode that its image statistics use: all of them up to `limit`, else `limit`
    evenly spaced ones (LeRobot takes int(n^0.75) of longer episodes: the same frames up to 470)."""
    return np.unique(np.round(np.linspace(0, n - 1, min(n, limit))).astype(np.int64))


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of uint8 "n h w c" frames in [0, 1], shaped "c 1 1" as LeRobot stores them; count
    is the number of frames. Frames of 300 px or more are strided to about 150 px first (as LeRobot does)."""
    sample = images[image_sample(len(images))]
    step = max(sample.shape[1:3]) // 150 if max(sample.shape[1:3]) >= 300 else 1
    sample = sample[:, ::step, ::step]
    channels = sample.shape[-1]
    hist = np.stack([np.bincount(sample[..., c].ravel(), minlength=256) for c in range(channels)]).astype(np.float64)
    levels = np.arange(256) / 255.0
    total = hist.sum(1)
    mean = hist @ levels / total
    out = {
        "min": levels[np.argmax(hist > 0, axis=1)],
        "max": levels[255 - np.argmax(hist[:, ::-1] > 0, axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(hist @ levels**2 / total - mean**2, 0.0)),
    }
    cdf = np.cumsum(hist, axis=1)
    for name, q in QUANTILES.items():
        out[name] = levels[np.argmax(cdf >= q * total[:, None], axis=1)]
    shaped = {k: v.reshape(channels, 1, 1) for k, v in out.items()}
    return {**{k: shaped[k] for k in ("min", "max", "mean", "std")}, "count": np.array([len(sample)]),
            **{k: shaped[k] for k in QUANTILES}}  # fmt: skip


def aggregate_stats(episodes: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from per-episode ones, as LeRobot aggregates them: min of mins, max of maxes, the
    count-weighted mean, the pooled variance, and count-weighted means of the quantiles."""
    out = {}
    for key in dict.fromkeys(k for ep in episodes for k in ep):
        parts = [ep[key] for ep in episodes if key in ep]
        counts = np.array([float(p["count"][0]) for p in parts])
        w = counts.reshape(-1, *([1] * np.ndim(parts[0]["mean"]))) / counts.sum()
        mean = sum(wi * p["mean"] for wi, p in zip(w, parts, strict=True))
        var = sum(wi * (p["std"] ** 2 + (p["mean"] - mean) ** 2) for wi, p in zip(w, parts, strict=True))
        stats = {
            "min": np.min([p["min"] for p in parts], axis=0),
            "max": np.max([p["max"] for p in parts], axis=0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(counts.sum())]),
        }
        for q in QUANTILES:
            stats[q] = sum(wi * p[q] for wi, p in zip(w, parts, strict=True))
        out[key] = stats
    return out
