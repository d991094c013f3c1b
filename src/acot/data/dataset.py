"""A LeRobot dataset as ACoT training samples: (Observation, ActionTargets) with the shared transforms.

Per sample (one frame of one episode): every camera resized-with-pad to the model's image size (augmented in
training), the normalized state (continuous for pi0, discretized into the prompt for pi0.5), the task prompt,
and both chunks cut from one window of future actions: the head chunk (H steps every s frames) and the EAR
reference (H_ref steps every s_ref frames). Past the episode end both repeat its last frame; by default
(pad_steps="repeat", the official code) those steps are real targets, with pad_steps="mask" they are marked invalid.
The reference is normalized with its own statistics (REFERENCE_STATS_KEY), as the official pipeline does.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.pipeline import InputTransform, collate_observations
from acot.data.reader import LeRobotDataset
from acot.data.sampling import sampling_probs
from acot.data.steps import Chunking
from acot.data.transforms import (
    AUGMENT_STYLES,
    PROMPT_STYLES,
    REFERENCE_STATS_KEY,
    AugmentStyle,
    FeatureStats,
    Normalizer,
    NormMode,
    PadSteps,
    PromptStyle,
    check_choice,
    style_name,
)
from acot.types import ActionTargets, Observation


@dataclass(frozen=True)
class Source:
    """One dataset of the training data under its own feature names (DataConfig.sources)."""

    root: str
    cameras: dict[str, str]  # model camera name -> this dataset's camera key; empty = its cameras in order
    state_key: str
    action_key: str


@dataclass(frozen=True)
class DataConfig:
    # A LeRobot dataset, or several to train on their mixture (`--data.root A B`): their frames are concatenated,
    # each frame prompted with its own dataset's task, and one set of statistics covers all of them (`acot stats
    # --root A B --output FILE`, then `--norm-stats FILE`: a mixture has no default statistics file).
    root: str | tuple[str, ...] = ""
    # Sampling probability per dataset (any scale, normalized to sum 1; 0 leaves a dataset out of the batches):
    # each sample draws a dataset by weight, then a frame of it uniformly. () = proportional to the frame
    # counts, i.e. frames drawn uniformly from the concatenation (the official MultiLeRobotDataset, shuffled).
    weights: tuple[float, ...] = ()
    # Model camera name -> dataset feature key; an empty dict maps the dataset's cameras in order. An entry
    # "I:MODEL_CAMERA" applies to dataset I only (0-based, in --data.root order) and overrides a shared entry of
    # that camera, e.g. `--data.cameras base_0_rgb observation.images.top 1:base_0_rgb observation.images.high`.
    cameras: dict[str, str] = field(default_factory=dict)
    # Dataset features of the robot state and the actions: one name for every dataset, or one per dataset
    # (`--data.state-key observation.state state`). Statistics, frames and checkpoints use the first dataset's
    # names, so a policy trained on a mixture expects the first dataset's keys at inference.
    state_key: str | tuple[str, ...] = "observation.state"
    action_key: str | tuple[str, ...] = "action"
    # True for the action dims that become deltas relative to the state (grippers stay absolute); () = absolute.
    delta_mask: tuple[bool, ...] = ()
    # None = as the official code for the model: z-score for ACoT models (the official data configs set
    # use_quantile_norm=False), quantiles for pi0.5 and z-score for pi0 (openpi). The stats file holds both.
    norm_mode: NormMode | None = None
    use_state: bool = True  # LIBERO in the paper trains without state
    tokenizer: str = ""  # a local folder with tokenizer.json; "" = the offline byte tokenizer
    augment: bool = True
    # The defaults below follow the official ACoT-VLA code; the other values are this project's variants.
    pad_steps: PadSteps = "repeat"  # chunk steps past the episode end: repeated last frame, supervised ("repeat")
    augment_style: AugmentStyle = "openpi"  # openpi's crop/rotate (non-wrist cameras) + colour jitter
    prompt_style: PromptStyle = "openpi"  # openpi's PaligemmaTokenizer cleaning (case kept) and token layout

    def __post_init__(self) -> None:
        # Configs read back from JSON hold lists; one name in a tuple is that name (so a one-dataset config is
        # the same object, and saves the same JSON, however it was written).
        for name in ("root", "state_key", "action_key"):
            value = getattr(self, name)
            if isinstance(value, os.PathLike):
                object.__setattr__(self, name, os.fspath(value))
            elif isinstance(value, list | tuple):
                value = tuple(os.fspath(v) for v in value)
                object.__setattr__(self, name, value[0] if len(value) == 1 else value or "")
        for name in ("weights", "delta_mask"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        check_choice("DataConfig.pad_steps", self.pad_steps, ("repeat", "mask"))
        object.__setattr__(self, "augment_style", style_name("augment", self.augment_style))
        object.__setattr__(self, "prompt_style", style_name("prompt", self.prompt_style))
        check_choice("DataConfig.augment_style", self.augment_style, AUGMENT_STYLES)
        check_choice("DataConfig.prompt_style", self.prompt_style, PROMPT_STYLES)
        self.sources()  # the per-dataset settings must fit the roots
        check_weights(self.weights, self.roots)

    @property
    def roots(self) -> tuple[str, ...]:
        return (self.root,) if isinstance(self.root, str) else self.root

    def sources(self) -> list[Source]:
        """Each dataset with its own camera map and state / action keys."""
        roots = self.roots
        states = _per_dataset("state_key", self.state_key, roots)
        actions = _per_dataset("action_key", self.action_key, roots)
        cameras = _camera_maps(self.cameras, roots)
        return [Source(*args) for args in zip(roots, cameras, states, actions, strict=True)]


def _per_dataset(name: str, value: str | tuple[str, ...], roots: tuple[str, ...]) -> tuple[str, ...]:
    if isinstance(value, str):
        return (value,) * len(roots)
    if len(value) != len(roots):
        raise ValueError(f"DataConfig.{name} names {len(value)} keys {list(value)} for {len(roots)} datasets "
                         f"{list(roots)}: give one for all, or one per --data.root")  # fmt: skip
    return value


def _camera_maps(cameras: dict[str, str], roots: tuple[str, ...]) -> list[dict[str, str]]:
    """The shared entries, then each dataset's "I:MODEL_CAMERA" entries over them."""
    maps = [{k: v for k, v in cameras.items() if not re.match(r"^\d+:", k)} for _ in roots]
    for key, value in cameras.items():
        found = re.match(r"^(\d+):(.+)$", key)
        if not found:
            continue
        index = int(found.group(1))
        if index >= len(roots):
            raise ValueError(f"DataConfig.cameras entry {key!r}: dataset {index} does not exist; --data.root gives "
                             f"{len(roots)} datasets (0-based) {list(roots)}")  # fmt: skip
        maps[index][found.group(2)] = value
    return maps


def check_weights(weights: tuple[float, ...], roots: tuple[str, ...]) -> None:
    if not weights:
        return
    if len(weights) != len(roots):
        raise ValueError(f"DataConfig.weights has {len(weights)} entries {list(weights)} for {len(roots)} "
                         f"datasets {list(roots)}: give one per --data.root, or none (proportional to frame "
                         "counts)")  # fmt: skip
    sampling_probs(weights, "DataConfig.weights")


def _camera_map(cameras: dict[str, str], model: ModelConfig, ds: LeRobotDataset) -> dict[str, str]:
    """Model camera name -> dataset camera key (the per-embodiment repacking of the cameras)."""
    if cameras:
        mapping = dict(cameras)
    else:
        # Cameras the dataset lacks are fed as masked-out black images (as openpi does for LIBERO).
        n = min(len(ds.camera_keys), len(model.image_keys))
        mapping = dict(zip(model.image_keys[:n], ds.camera_keys[:n], strict=True))
    unknown = {k: v for k, v in mapping.items() if v not in ds.camera_keys}
    if unknown:
        raise KeyError(f"{ds.root}: camera map {unknown} names features the dataset lacks; dataset cameras: "
                       f"{ds.camera_keys}")  # fmt: skip
    bad = sorted(set(mapping) - set(model.image_keys))
    if bad:
        raise KeyError(f"camera map names model cameras {bad}; the model's cameras are {list(model.image_keys)}")
    return mapping


def _keys_meta(keys: list[str]) -> str | list[str]:
    """One name when every dataset uses it (however it was written), else the per-dataset list."""
    return keys[0] if len(set(keys)) == 1 else keys


def stats_meta(cfg: DataConfig, model: ModelConfig) -> dict:
    """What the statistics depend on; training refuses statistics computed with different settings. A mixture
    also records its roots (one dataset's statistics file, inside that dataset, does not)."""
    sources = cfg.sources()
    meta = {
        "action_key": _keys_meta([s.action_key for s in sources]),
        "state_key": _keys_meta([s.state_key for s in sources]),
        "delta_mask": list(cfg.delta_mask),
        "head_horizon": model.head.horizon,
        "head_shift": model.head.shift,
        "reference_horizon": model.reference.horizon,
        "reference_shift": model.reference.shift,
        "pad_steps": cfg.pad_steps,
    }
    if len(cfg.roots) > 1:
        meta["roots"] = list(cfg.roots)
    return meta


def norm_mode_for(cfg: DataConfig, model: ModelConfig) -> NormMode:
    if cfg.norm_mode is not None:
        return cfg.norm_mode
    if model.uses_agp:
        return "mean_std"
    return "quantile" if model.time_conditioning == "adarms" else "mean_std"


def _root_names(roots: list[str] | None) -> list[str] | None:
    """Datasets are matched by folder name, in order, so a mixture's statistics survive moving its datasets."""
    return None if roots is None else [Path(r).name for r in roots]


def check_stats_meta(normalizer: Normalizer, cfg: DataConfig, model: ModelConfig, source: str) -> None:
    if model.use_ear and REFERENCE_STATS_KEY not in normalizer.stats:
        raise ValueError(
            f"{source}: no statistics for {REFERENCE_STATS_KEY!r}, the EAR reference chunk (have "
            f"{sorted(normalizer.stats)}); the file predates separate reference statistics: rerun `acot stats`"
        )
    want = stats_meta(cfg, model)
    have = normalizer.meta
    if not have:
        return  # statistics from elsewhere (e.g. a converted openpi checkpoint) carry no settings
    # The horizon only changes which steps were counted, not what they mean: a mismatch there is harmless.
    diff = {k: (have.get(k), v) for k, v in want.items() if k in ("action_key", "state_key", "delta_mask")
            and have.get(k) != v}  # fmt: skip
    if _root_names(have.get("roots")) != _root_names(want.get("roots")):
        diff["roots"] = (have.get("roots"), want.get("roots"))  # None: one dataset
    if diff:
        raise ValueError(
            f"{source}: statistics were computed with different settings (stats, now): {diff}; "
            "rerun `acot stats` with the training settings"
        )


class ACoTDataset(torch.utils.data.Dataset):
    """The samples of one dataset: `cfg.sources()[source]` (a mixture's datasets are one ACoTDataset each,
    concatenated by acot.data.mixture). Its frames carry the state under the first dataset's state key, and its
    actions are normalized with the first dataset's action statistics: the names one mixture shares."""

    def __init__(
        self,
        cfg: DataConfig,
        model: ModelConfig,
        normalizer: Normalizer | None,
        train: bool = True,
        dataset: LeRobotDataset | None = None,
        source: int = 0,
    ):
        self.cfg, self.model, self.train = cfg, model, train
        sources = cfg.sources()
        self.source = src = sources[source]
        self.state_key, self.action_key = sources[0].state_key, sources[0].action_key
        self.ds = dataset or LeRobotDataset(src.root)
        self.cameras = _camera_map(src.cameras, model, self.ds)
        self.actions = self.ds.column(src.action_key)
        self.state = self.ds.column(src.state_key) if src.state_key in self.ds.features else None
        for key, values in ((src.action_key, self.actions), (src.state_key, self.state)):
            if values is not None and not np.isfinite(values).all():
                row = int(np.argwhere(~np.isfinite(values.reshape(len(values), -1)))[0][0])
                raise ValueError(f"{self.ds.root}: column {key!r} has NaN/inf (first at row {row})")
        if self.actions.shape[-1] > model.action_dim:
            raise ValueError(f"{self.ds.root}: dataset actions {src.action_key!r} have {self.actions.shape[-1]} "
                             f"dims, the model only {model.action_dim}")  # fmt: skip
        if cfg.delta_mask and len(cfg.delta_mask) != self.actions.shape[-1]:
            raise ValueError(f"{self.ds.root}: delta_mask has {len(cfg.delta_mask)} entries, the actions "
                             f"{src.action_key!r} {self.actions.shape[-1]} dims")  # fmt: skip
        if (cfg.delta_mask or cfg.use_state) and self.state is None:
            raise ValueError(
                f"{self.ds.root}: the dataset has no state column {src.state_key!r} "
                f"(features: {sorted(self.ds.features)}); set --data.state-key, or --data.use-state False"
            )
        self.normalizer = normalizer
        self.inputs = None
        if normalizer is not None:
            self.inputs = InputTransform(model, normalizer, self.cameras, self.state_key, cfg.use_state,
                                         cfg.tokenizer, cfg.prompt_style, cfg.augment_style)  # fmt: skip
        # The reference is normalized with its own statistics; statistics from before it had its own (training
        # refuses them for EAR models, see check_stats_meta) normalized it with the action statistics, and
        # evaluating such a checkpoint keeps that (Normalizer.reference_key).
        self.chunking = Chunking(self.action_key, (model.head.horizon, model.head.shift),
                                 (model.reference.horizon, model.reference.shift), model.action_dim, cfg.pad_steps,
                                 tuple(cfg.delta_mask), normalizer)  # fmt: skip
        self._episode_end = np.zeros(len(self.ds), dtype=np.int64)
        for ep in self.ds.episodes:
            self._episode_end[ep.start : ep.start + ep.length] = ep.start + ep.length

    def __len__(self) -> int:
        return len(self.ds)

    def action_chunk(self, row: int, horizon: int, shift: int) -> tuple[np.ndarray, np.ndarray]:
        """Un-normalized chunk (delta where configured) "t a_data" and its valid mask "t"."""
        return self.chunking.cut(self.actions, self.state, row, int(self._episode_end[row]), horizon, shift)

    def frame(self, row: int) -> dict:
        """The raw frame at `row`, under the dataset's camera keys (what a robot would send at inference)."""
        out = {key: self.ds.image(key, row) for key in self.cameras.values()}
        if self.state is not None:
            out[self.state_key] = self.state[row]
        out["prompt"] = self.ds.task(row)  # the frame's own task: LeRobot episodes may switch tasks
        return out

    def __getitem__(self, item: int | tuple[int, int]) -> dict:
        """item: a row, or (row, augmentation seed) so that training batches are reproducible."""
        row, seed = item if isinstance(item, tuple) else (item, None)
        if self.inputs is None:
            raise ValueError("ACoTDataset needs normalization statistics to produce samples; run `acot stats`")
        gen = None
        if self.train and self.cfg.augment:
            gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31, ()).item()) if seed is None else seed)
        sample = self.inputs(self.frame(row), gen)
        sample.update(self.chunking(self.actions, self.state, row, int(self._episode_end[row])))
        return sample


def check_same_dims(members: list[ACoTDataset]) -> None:
    """Datasets trained on together must agree on their action and state dims (after their key maps)."""
    for what in ("action", "state"):
        rows = []  # (root, key, dims or None)
        for m in members:
            values = m.actions if what == "action" else m.state
            rows.append((m.source.root, getattr(m.source, f"{what}_key"), None if values is None else values.shape[-1]))
        if len({dims for _, _, dims in rows}) > 1:
            detail = ", ".join(f"{root} {key!r}: {'none' if dims is None else dims}" for root, key, dims in rows)
            raise ValueError(f"the datasets differ in {what} dims ({detail}); datasets trained on together need "
                             f"the same {what} dims (choose the features with --data.{what}-key)")  # fmt: skip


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
    """Statistics of what the model is trained on: the state; the actions after the delta transform over every
    step of every head chunk (so delta statistics match the deltas the model sees); and, under
    REFERENCE_STATS_KEY, the same over every step of every EAR reference chunk (H_ref steps every s_ref frames).
    Over a mixture, the statistics of all its datasets' frames together (whatever the sampling weights), under
    the first dataset's names.

    As the official scripts/compute_norm_stats.py ("state", "actions", "coarse_actions" after the data
    transforms), steps past the episode end count as the repeated last frame they are trained as; under
    pad_steps="mask" only valid steps count. The official script samples ~10% of the batches and one frame of
    each; this uses every frame (the same quantities, without the sampling noise)."""
    members = [ACoTDataset(cfg, model, normalizer=None, train=False, source=i) for i in range(len(cfg.roots))]
    check_same_dims(members)
    stats = {}
    if members[0].state is not None:
        stats[members[0].state_key] = FeatureStats.of(np.concatenate([ds.state for ds in members]))
    for key, traj in ((members[0].action_key, model.head), (REFERENCE_STATS_KEY, model.reference)):
        chunks = []
        for ds in members:
            for row in range(len(ds)):
                chunk, valid = ds.action_chunk(row, traj.horizon, traj.shift)
                chunks.append(chunk[valid])
        stats[key] = FeatureStats.of(np.concatenate(chunks))
    return Normalizer(stats, mode or norm_mode_for(cfg, model), meta=stats_meta(cfg, model))


def inputs_spec(ds: ACoTDataset) -> dict:
    """What inference needs to rebuild the transforms of this training run; stored in every checkpoint."""
    cfg = ds.cfg
    return {
        "cameras": ds.cameras,
        "state_key": ds.state_key,
        "use_state": cfg.use_state,
        "action_key": ds.action_key,
        "delta_mask": list(cfg.delta_mask),
        "tokenizer": cfg.tokenizer,
        "prompt_style": cfg.prompt_style,  # inference must build the same prompts
        "action_dim": int(ds.actions.shape[-1]),
    }


def default_stats_path(root: str | Path | tuple[str, ...]) -> Path:
    """<root>/meta/acot_norm_stats.json for one dataset; a mixture's statistics file is named explicitly."""
    roots = (root,) if isinstance(root, str | Path) else tuple(root)
    if len(roots) != 1:
        raise ValueError(f"a mixture of {len(roots)} datasets has no default statistics file: write one with "
                         f"`acot stats --root {' '.join(map(str, roots))} --output FILE` and train with "
                         "--norm-stats FILE")  # fmt: skip
    return Path(roots[0]) / "meta" / "acot_norm_stats.json"
