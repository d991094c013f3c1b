"""Which rows each training step reads: pure functions of (seed, step), so a resumed run reads what an
uninterrupted one would have.

Rows are global rows of the training data (a mixture's datasets concatenated, see acot.data.mixture). With one
dataset, or a mixture without weights, a step draws its rows uniformly from all of them (plain concatenation, as
the official code's shuffled MultiLeRobotDataset); with weights, each sample first draws a dataset by weight,
then a row of it uniformly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def sampling_probs(weights: Sequence[float], name: str = "weights") -> np.ndarray:
    """Sampling weights of any scale -> probabilities summing to 1; NAME names them in the errors."""
    w = np.asarray(weights, dtype=np.float64)
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"{name} must be finite and >= 0, got {list(weights)}")
    if w.sum() == 0:
        raise ValueError(f"{name} are all zero ({list(weights)}): no dataset would be sampled")
    return w / w.sum()


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


class StepBatches(torch.utils.data.Sampler):
    """Batch k = rows drawn from a generator seeded by (seed, k), with per-sample augmentation seeds."""

    def __init__(self, n: int, batch: int, seed: int, start: int, stop: int, part: slice = slice(None)):
        """Yields the `part` of each global batch (a rank's slice under DDP)."""
        self.n, self.batch, self.seed, self.start, self.stop, self.part = n, batch, seed, start, stop, part

    def __iter__(self):
        for k in range(self.start, self.stop):
            g = step_generator(self.seed, k)
            rows = torch.randint(0, self.n, (self.batch,), generator=g).tolist()
            seeds = torch.randint(0, 2**31, (self.batch,), generator=g).tolist()
            yield list(zip(rows, seeds, strict=True))[self.part]

    def __len__(self) -> int:
        return self.stop - self.start


class WeightedBatches(torch.utils.data.Sampler):
    """Batch k: each sample draws dataset i with probability weights[i] / sum(weights), then one of its
    sizes[i] rows uniformly (global row offset_i + row), from a generator seeded by (seed, k); with
    per-sample augmentation seeds."""

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], batch: int, seed: int, start: int,
                 stop: int, part: slice = slice(None)):  # fmt: skip
        if len(sizes) != len(weights):
            raise ValueError(f"{len(weights)} weights for {len(sizes)} datasets")
        probs = sampling_probs(weights)
        empty = [i for i, (n, p) in enumerate(zip(sizes, probs, strict=True)) if n <= 0 and p > 0]
        if empty:
            raise ValueError(f"datasets {empty} have weight but no frames (sizes {list(sizes)})")
        self.probs = torch.from_numpy(probs)
        self.sizes = torch.tensor(list(sizes), dtype=torch.float64)
        self.offsets = torch.tensor(np.concatenate([[0], np.cumsum(sizes)[:-1]]), dtype=torch.int64)
        self.batch, self.seed, self.start, self.stop, self.part = batch, seed, start, stop, part

    def __iter__(self):
        for k in range(self.start, self.stop):
            g = step_generator(self.seed, k)
            which = torch.multinomial(self.probs, self.batch, replacement=True, generator=g)
            local = (torch.rand(self.batch, dtype=torch.float64, generator=g) * self.sizes[which]).long()
            rows = (self.offsets[which] + local).tolist()
            seeds = torch.randint(0, 2**31, (self.batch,), generator=g).tolist()
            yield list(zip(rows, seeds, strict=True))[self.part]

    def __len__(self) -> int:
        return self.stop - self.start


def batch_sampler(sizes: Sequence[int], weights: Sequence[float], batch: int, seed: int, start: int, stop: int,
                  part: slice = slice(None)) -> torch.utils.data.Sampler:  # fmt: skip
    """The training batches of datasets with SIZES frames (concatenated in order): weighted when a mixture has
    weights, uniform over all rows otherwise (one dataset always: its batches do not depend on a weight)."""
    if len(sizes) > 1 and weights:
        return WeightedBatches(sizes, weights, batch, seed, start, stop, part)
    return StepBatches(int(sum(sizes)), batch, seed, start, stop, part)
