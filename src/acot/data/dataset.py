"""A LeRobot dataset as ACoT training samples: (Observation, ActionTargets) with the shared transforms.

Per sample (one frame of one episode): every camera resized-with-pad to the model's image size (augmented in
training), the normalized state (continuous for pi0, discretized into the prompt for pi0.5), the task prompt,
and both chunks cut from one window of future actions: the head chunk (H steps every s frames) and the EAR
reference (H_ref steps every s_ref frames), each with a pad mask past the episode end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.lerobot import LeRobotDataset
from acot.data.pipeline import InputTransform, pad_to
from acot.data.transforms import FeatureStats, Normalizer, NormMode, chunk_rows, to_delta
from acot.types import ActionTargets, Observation


@dataclass(frozen=True)
class DataConfig:
    root: str = ""
    # model camera name -> dataset feature key; an empty dict maps the dataset's cameras in order.
    cameras: dict[str, str] = field(default_factory=dict)
    state_key: str = "observation.state"
    action_key: str = "action"
    # True for the action dims that become deltas relative to the state (grippers stay absolute); () = absolute.
    delta_mask: tuple[bool, ...] = ()
    norm_mode: NormMode = "quantile"
    use_state: bool = True  # LIBERO in the paper trains without state
    tokenizer: str = ""  # a local folder with tokenizer.json; "" = the offline byte tokenizer
    augment: bool = True


def _camera_map(cfg: DataConfig, model: ModelConfig, ds: LeRobotDataset) -> dict[str, str]:
    """Model camera name -> dataset camera key (the per-embodiment repacking of the cameras)."""
    if cfg.cameras:
        mapping = dict(cfg.cameras)
    else:
        # Cameras the dataset lacks are fed as masked-out black images (as openpi does for LIBERO).
        n = min(len(ds.camera_keys), len(model.image_keys))
        mapping = dict(zip(model.image_keys[:n], ds.camera_keys[:n], strict=True))
    unknown = {k: v for k, v in mapping.items() if v not in ds.camera_keys}
    if unknown:
        raise KeyError(f"camera map {unknown} names features the dataset lacks; dataset cameras: {ds.camera_keys}")
    bad = sorted(set(mapping) - set(model.image_keys))
    if bad:
        raise KeyError(f"camera map names model cameras {bad}; the model's cameras are {list(model.image_keys)}")
    return mapping


def stats_meta(cfg: DataConfig, model: ModelConfig) -> dict:
    """What the statistics depend on; training refuses statistics computed with different settings."""
    return {
        "action_key": cfg.action_key,
        "state_key": cfg.state_key,
        "delta_mask": list(cfg.delta_mask),
        "head_horizon": model.head.horizon,
        "head_shift": model.head.shift,
    }


def check_stats_meta(normalizer: Normalizer, cfg: DataConfig, model: ModelConfig, source: str) -> None:
    want = stats_meta(cfg, model)
    have = normalizer.meta
    if not have:
        return  # statistics from elsewhere (e.g. a converted openpi checkpoint) carry no settings
    # The horizon only changes which steps were counted, not what they mean: a mismatch there is harmless.
    diff = {k: (have.get(k), v) for k, v in want.items() if k in ("action_key", "state_key", "delta_mask")
            and have.get(k) != v}  # fmt: skip
    if diff:
        raise ValueError(
            f"{source}: statistics were computed with different settings (stats, now): {diff}; "
            "rerun `acot stats` with the training settings"
        )


class ACoTDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        cfg: DataConfig,
        model: ModelConfig,
        normalizer: Normalizer | None,
        train: bool = True,
        dataset: LeRobotDataset | None = None,
    ):
        self.cfg, self.model, self.train = cfg, model, train
        self.ds = dataset or LeRobotDataset(cfg.root)
        self.cameras = _camera_map(cfg, model, self.ds)
        self.actions = self.ds.column(cfg.action_key)
        self.state = self.ds.column(cfg.state_key) if cfg.state_key in self.ds.features else None
        if self.actions.shape[-1] > model.action_dim:
            raise ValueError(f"dataset actions have {self.actions.shape[-1]} dims, the model only {model.action_dim}")
        if cfg.delta_mask and len(cfg.delta_mask) != self.actions.shape[-1]:
            raise ValueError(f"delta_mask has {len(cfg.delta_mask)} entries, the actions {self.actions.shape[-1]} dims")
        if (cfg.delta_mask or cfg.use_state) and self.state is None:
            raise ValueError(
                f"{self.ds.root}: the dataset has no state column {cfg.state_key!r} "
                f"(features: {sorted(self.ds.features)}); set --data.state-key, or --data.use-state False"
            )
        self.normalizer = normalizer
        self.inputs = None
        if normalizer is not None:
            self.inputs = InputTransform(model, normalizer, self.cameras, cfg.state_key, cfg.use_state, cfg.tokenizer)
        self._episode_end = np.zeros(len(self.ds), dtype=np.int64)
        self._task = np.zeros(len(self.ds), dtype=np.int64)
        for i, ep in enumerate(self.ds.episodes):
            self._episode_end[ep.start : ep.start + ep.length] = ep.start + ep.length
            self._task[ep.start : ep.start + ep.length] = i

    def __len__(self) -> int:
        return len(self.ds)

    def action_chunk(self, row: int, horizon: int, shift: int) -> tuple[np.ndarray, np.ndarray]:
        """Un-normalized chunk (delta where configured) "t a_data" and its valid mask "t"."""
        rows, valid = chunk_rows(row, int(self._episode_end[row]), horizon, shift)
        chunk = self.actions[rows]
        if self.cfg.delta_mask:
            chunk = to_delta(chunk, self.state[row], np.asarray(self.cfg.delta_mask))
        return chunk, valid

    def frame(self, row: int) -> dict:
        """The raw frame at `row`, under the dataset's keys (what a robot would send at inference)."""
        out = {key: self.ds.image(key, row) for key in self.cameras.values()}
        if self.state is not None:
            out[self.cfg.state_key] = self.state[row]
        out["prompt"] = self.ds.episodes[self._task[row]].task
        return out

    def __getitem__(self, item: int | tuple[int, int]) -> dict:
        """item: a row, or (row, augmentation seed) so that training batches are reproducible."""
        row, seed = item if isinstance(item, tuple) else (item, None)
        m, norm = self.model, self.normalizer
        if self.inputs is None:
            raise ValueError("ACoTDataset needs normalization statistics to produce samples; run `acot stats`")
        gen = None
        if self.train and self.cfg.augment:
            gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31, ()).item()) if seed is None else seed)
        sample = self.inputs(self.frame(row), gen)
        head, head_valid = self.action_chunk(row, m.head.horizon, m.head.shift)
        ref, ref_valid = self.action_chunk(row, m.reference.horizon, m.reference.shift)
        sample.update(
            actions=torch.from_numpy(pad_to(norm.normalize(self.cfg.action_key, head), m.action_dim)),
            actions_valid=torch.from_numpy(head_valid),
            reference=torch.from_numpy(pad_to(norm.normalize(self.cfg.action_key, ref), m.action_dim)),
            reference_valid=torch.from_numpy(ref_valid),
        )
        return sample


def collate_observations(samples: list[dict]) -> Observation:
    """InputTransform outputs -> one batched Observation."""
    stack = lambda key: torch.stack([s[key] for s in samples])  # noqa: E731
    return Observation(
        images={k: torch.stack([s["images"][k] for s in samples]) for k in samples[0]["images"]},
        image_masks={k: torch.tensor([s["image_masks"][k] for s in samples]) for k in samples[0]["image_masks"]},
        tokens=stack("tokens"),
        token_mask=stack("token_mask"),
        state=stack("state"),
    )


def collate(samples: list[dict]) -> tuple[Observation, ActionTargets]:
    stack = lambda key: torch.stack([s[key] for s in samples])  # noqa: E731
    obs = collate_observations(samples)
    targets = ActionTargets(
        actions=stack("actions"),
        actions_valid=stack("actions_valid"),
        reference=stack("reference"),
        reference_valid=stack("reference_valid"),
        # No dim mask: as in openpi, the zero-padded action dims are trained toward zero. This matters for ACoT: AGP
        # embeds the EAR reference in every dim, so at inference the padded dims must be ~0 as they were in training.
        dim_mask=None,
    )
    return obs, targets


def compute_stats(cfg: DataConfig, model: ModelConfig, mode: NormMode | None = None) -> Normalizer:
    """Statistics of what the model is trained on: the state, and the actions after the delta transform, over
    every valid step of every head chunk (so delta statistics match the deltas the model sees)."""
    ds = ACoTDataset(cfg, model, normalizer=None, train=False)
    stats = {}
    if ds.state is not None:
        stats[cfg.state_key] = FeatureStats.of(ds.state)
    chunks = []
    for row in range(len(ds)):
        chunk, valid = ds.action_chunk(row, model.head.horizon, model.head.shift)
        chunks.append(chunk[valid])
    stats[cfg.action_key] = FeatureStats.of(np.concatenate(chunks))
    return Normalizer(stats, mode or cfg.norm_mode, meta=stats_meta(cfg, model))


def inputs_spec(ds: ACoTDataset) -> dict:
    """What inference needs to rebuild the transforms of this training run; stored in every checkpoint."""
    cfg = ds.cfg
    return {
        "cameras": ds.cameras,
        "state_key": cfg.state_key,
        "use_state": cfg.use_state,
        "action_key": cfg.action_key,
        "delta_mask": list(cfg.delta_mask),
        "tokenizer": cfg.tokenizer,
        "action_dim": int(ds.actions.shape[-1]),
    }


def default_stats_path(root: str | Path) -> Path:
    return Path(root) / "meta" / "acot_norm_stats.json"
