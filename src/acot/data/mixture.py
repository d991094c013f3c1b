"""The training data as one dataset: the datasets of `--data.root A B ...` concatenated (one dataset is the
common case: a mixture of one).

Global row r is row r - offsets[i] of dataset i, the one whose range holds r. Each dataset keeps its own camera,
state and action keys (DataConfig.sources) and its own tasks, so every frame is prompted with its own dataset's
task; all of them are normalized with one set of statistics (acot.data.dataset.compute_stats over the mixture)
and must share the action and state dims. Only the `acot.data.LeRobotDataset` API is used, so datasets of any
format version the reader reads mix. Which rows a step reads is acot.data.sampling's job.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.dataset import ACoTDataset, DataConfig, check_same_dims, inputs_spec
from acot.data.transforms import Normalizer


class MixtureDataset(torch.utils.data.Dataset):
    def __init__(self, members: Sequence[ACoTDataset]):
        if not members:
            raise ValueError("a mixture needs at least one dataset")
        check_same_dims(list(members))
        self.members = list(members)
        self.sizes = [len(m) for m in self.members]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(np.int64)

    @classmethod
    def build(cls, cfg: DataConfig, model: ModelConfig, normalizer: Normalizer | None, train: bool = True):
        """Every dataset of CFG, in --data.root order."""
        return cls([ACoTDataset(cfg, model, normalizer, train, source=i) for i in range(len(cfg.roots))])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, row: int) -> tuple[int, int]:
        """Global row -> (dataset index, its row)."""
        if not 0 <= row < len(self):
            raise IndexError(f"row {row} is outside the mixture's {len(self)} frames")
        i = int(np.searchsorted(self.offsets, row, side="right")) - 1
        return i, row - int(self.offsets[i])

    def frame(self, row: int) -> dict:
        i, local = self.locate(row)
        return self.members[i].frame(local)

    def __getitem__(self, item: int | tuple[int, int]) -> dict:
        """item: a global row, or (row, augmentation seed), as ACoTDataset takes them."""
        row, seed = item if isinstance(item, tuple) else (item, None)
        i, local = self.locate(int(row))
        return self.members[i][(local, seed) if seed is not None else local]

    def inputs_spec(self) -> dict:
        """The first dataset's inputs spec (the keys inference expects); a mixture adds each dataset's keys and
        frame count, and the sampling weights ([] = proportional to frame counts)."""
        spec = inputs_spec(self.members[0])
        if len(self.members) > 1:
            spec["datasets"] = [
                {"root": m.source.root, "frames": n, "cameras": m.cameras, "state_key": m.source.state_key,
                 "action_key": m.source.action_key}
                for m, n in zip(self.members, self.sizes, strict=True)
            ]  # fmt: skip
            spec["weights"] = list(self.members[0].cfg.weights)
        return spec
