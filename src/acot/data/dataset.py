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
from acot.data.transforms import (
    ByteTokenizer,
    FeatureStats,
    HFTokenizer,
    Normalizer,
    NormMode,
    augment,
    chunk_rows,
    image_to_model,
    make_prompt,
    resize_with_pad,
    to_delta,
    tokenize,
)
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
    if cfg.cameras:
        mapping = dict(cfg.cameras)
    else:
        if len(ds.camera_keys) < len(model.image_keys):
            # Cameras the dataset lacks are fed as masked-out black images (as openpi does for LIBERO).
            mapping = dict(zip(model.image_keys[: len(ds.camera_keys)], ds.camera_keys, strict=True))
        else:
            mapping = dict(zip(model.image_keys, ds.camera_keys[: len(model.image_keys)], strict=True))
    unknown = {k: v for k, v in mapping.items() if v not in ds.camera_keys}
    if unknown:
        raise KeyError(f"camera map {unknown} names features the dataset lacks; dataset cameras: {ds.camera_keys}")
    bad = sorted(set(mapping) - set(model.image_keys))
    if bad:
        raise KeyError(f"camera map names model cameras {bad}; the model's cameras are {list(model.image_keys)}")
    return mapping


def make_tokenizer(cfg: DataConfig):
    return HFTokenizer(cfg.tokenizer) if cfg.tokenizer else ByteTokenizer()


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
        if cfg.delta_mask and self.state is None:
            raise ValueError(f"delta actions need the state column {cfg.state_key!r}, which the dataset lacks")
        self.normalizer = normalizer
        self.tokenizer = make_tokenizer(cfg)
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

    def _pad(self, x: np.ndarray, dim: int) -> np.ndarray:
        out = np.zeros((*x.shape[:-1], dim), dtype=np.float32)
        out[..., : x.shape[-1]] = x
        return out

    def __getitem__(self, item: int | tuple[int, int]) -> dict:
        """item: a row, or (row, augmentation seed) so that training batches are reproducible."""
        row, seed = item if isinstance(item, tuple) else (item, None)
        m, norm = self.model, self.normalizer
        if norm is None:
            raise ValueError("ACoTDataset needs normalization statistics to produce samples; run `acot stats`")
        gen = None
        if self.train:
            gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31, ()).item()) if seed is None else seed)
        images, masks = {}, {}
        for key in m.image_keys:
            if key in self.cameras:
                img = image_to_model(resize_with_pad(self.ds.image(self.cameras[key], row), m.vision.image_size))
                images[key] = augment(img, gen) if self.train and self.cfg.augment else img
                masks[key] = True
            else:
                images[key] = torch.full((3, m.vision.image_size, m.vision.image_size), -1.0)
                masks[key] = False
        state = None
        if self.cfg.use_state and self.state is not None:
            state = norm.normalize(self.cfg.state_key, self.state[row])
        ep = self.ds.episodes[self._task[row]]
        prompt = make_prompt(ep.task, state if m.discrete_state else None)
        tokens, token_mask = tokenize(self.tokenizer, prompt, m.max_token_len, m.llm.vocab_size)
        head, head_valid = self.action_chunk(row, m.head.horizon, m.head.shift)
        ref, ref_valid = self.action_chunk(row, m.reference.horizon, m.reference.shift)
        a_dim = self.actions.shape[-1]
        sample = {
            "images": images,
            "image_masks": masks,
            "tokens": torch.from_numpy(tokens),
            "token_mask": torch.from_numpy(token_mask),
            "state": torch.from_numpy(self._pad(np.zeros(1) if state is None else state, m.state_dim)),
            "actions": torch.from_numpy(self._pad(norm.normalize(self.cfg.action_key, head), m.action_dim)),
            "actions_valid": torch.from_numpy(head_valid),
            "reference": torch.from_numpy(self._pad(norm.normalize(self.cfg.action_key, ref), m.action_dim)),
            "reference_valid": torch.from_numpy(ref_valid),
            "dim_mask": torch.arange(m.action_dim) < a_dim,
        }
        return sample


def collate(samples: list[dict]) -> tuple[Observation, ActionTargets]:
    stack = lambda key: torch.stack([s[key] for s in samples])  # noqa: E731
    obs = Observation(
        images={k: torch.stack([s["images"][k] for s in samples]) for k in samples[0]["images"]},
        image_masks={k: torch.tensor([s["image_masks"][k] for s in samples]) for k in samples[0]["image_masks"]},
        tokens=stack("tokens"),
        token_mask=stack("token_mask"),
        state=stack("state"),
    )
    targets = ActionTargets(
        actions=stack("actions"),
        actions_valid=stack("actions_valid"),
        reference=stack("reference"),
        reference_valid=stack("reference_valid"),
        dim_mask=stack("dim_mask"),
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
    return Normalizer(stats, mode or cfg.norm_mode)


def default_stats_path(root: str | Path) -> Path:
    return Path(root) / "meta" / "acot_norm_stats.json"
