"""A LeRobot dataset as ACoT training samples: (Observation, ActionTargets) with the shared transforms.

Per sample (one frame of one episode): every camera resized-with-pad to the model's image size (augmented in
training), the normalized state (continuous for pi0, discretized into the prompt for pi0.5), the task prompt,
and both chunks cut from one window of future actions: the head chunk (H steps every s frames) and the EAR
reference (H_ref steps every s_ref frames). Past the episode end both repeat its last frame; by default
(pad_steps="repeat", the official code) those steps are real targets, with pad_steps="mask" they are marked invalid.
The reference is normalized with its own statistics (REFERENCE_STATS_KEY), as the official pipeline does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.pipeline import InputTransform, pad_to
from acot.data.reader import LeRobotDataset
from acot.data.transforms import (
    REFERENCE_STATS_KEY,
    AugmentStyle,
    FeatureStats,
    Normalizer,
    NormMode,
    PadSteps,
    PromptStyle,
    check_choice,
    chunk_rows,
    to_delta,
)
from acot.types import ActionTargets, Observation


@dataclass(frozen=True)
class DataConfig:
    root: str = ""
    # model camera name -> dataset feature key; an empty dict maps the dataset's cameras in order.
    cameras: dict[str, str] = field(default_factory=dict)
    state_key: str = "observation.state"  # dataset feature of the robot state
    action_key: str = "action"  # dataset feature of the actions
    # True for the action dims that become deltas relative to the state (grippers stay absolute); () = absolute.
    delta_mask: tuple[bool, ...] = ()
    # None = as the official code for the model: z-score for ACoT models (the official data configs set
    # use_quantile_norm=False), quantiles for pi0.5 and z-score for pi0 (openpi). The stats file holds both.
    norm_mode: NormMode | None = None
    use_state: bool = True  # LIBERO in the paper trains without state
    tokenizer: str = ""  # a local folder with tokenizer.json; "" = the offline byte tokenizer
    augment: bool = True
    # The defaults below follow the official ACoT-VLA code; "mask" / "legacy" are this project's earlier choices.
    pad_steps: PadSteps = "repeat"  # chunk steps past the episode end: repeated last frame, supervised ("repeat")
    augment_style: AugmentStyle = "openpi"  # openpi's crop/rotate (non-wrist cameras) + colour jitter
    prompt_style: PromptStyle = "openpi"  # openpi's PaligemmaTokenizer cleaning (case kept) and token layout

    def __post_init__(self) -> None:
        check_choice("DataConfig.pad_steps", self.pad_steps, ("repeat", "mask"))
        check_choice("DataConfig.augment_style", self.augment_style, ("openpi", "legacy"))
        check_choice("DataConfig.prompt_style", self.prompt_style, ("openpi", "legacy"))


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
        "reference_horizon": model.reference.horizon,
        "reference_shift": model.reference.shift,
        "pad_steps": cfg.pad_steps,
    }


def norm_mode_for(cfg: DataConfig, model: ModelConfig) -> NormMode:
    if cfg.norm_mode is not None:
        return cfg.norm_mode
    if model.uses_agp:
        return "mean_std"
    return "quantile" if model.time_conditioning == "adarms" else "mean_std"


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
            self.inputs = InputTransform(model, normalizer, self.cameras, cfg.state_key, cfg.use_state, cfg.tokenizer,
                                         cfg.prompt_style, cfg.augment_style)  # fmt: skip
            # Statistics from before the reference had its own (training refuses them for EAR models, see
            # check_stats_meta) normalized it with the action statistics; evaluating such a checkpoint keeps that.
            self._reference_key = normalizer.reference_key(cfg.action_key)
        self._episode_end = np.zeros(len(self.ds), dtype=np.int64)
        for ep in self.ds.episodes:
            self._episode_end[ep.start : ep.start + ep.length] = ep.start + ep.length

    def __len__(self) -> int:
        return len(self.ds)

    def action_chunk(self, row: int, horizon: int, shift: int) -> tuple[np.ndarray, np.ndarray]:
        """Un-normalized chunk (delta where configured) "t a_data" and its valid mask "t"."""
        rows, valid = chunk_rows(row, int(self._episode_end[row]), horizon, shift, self.cfg.pad_steps)
        chunk = self.actions[rows]
        if self.cfg.delta_mask:
            chunk = to_delta(chunk, self.state[row], np.asarray(self.cfg.delta_mask))
        return chunk, valid

    def frame(self, row: int) -> dict:
        """The raw frame at `row`, under the dataset's keys (what a robot would send at inference)."""
        out = {key: self.ds.image(key, row) for key in self.cameras.values()}
        if self.state is not None:
            out[self.cfg.state_key] = self.state[row]
        out["prompt"] = self.ds.task(row)  # the frame's own task: LeRobot episodes may switch tasks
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
            reference=torch.from_numpy(pad_to(norm.normalize(self._reference_key, ref), m.action_dim)),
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
    """Statistics of what the model is trained on: the state; the actions after the delta transform over every
    step of every head chunk (so delta statistics match the deltas the model sees); and, under
    REFERENCE_STATS_KEY, the same over every step of every EAR reference chunk (H_ref steps every s_ref frames).

    As the official scripts/compute_norm_stats.py ("state", "actions", "coarse_actions" after the data
    transforms), steps past the episode end count as the repeated last frame they are trained as; under
    pad_steps="mask" only valid steps count. The official script samples ~10% of the batches and one frame of
    each; this uses every frame (the same quantities, without the sampling noise)."""
    ds = ACoTDataset(cfg, model, normalizer=None, train=False)
    stats = {}
    if ds.state is not None:
        stats[cfg.state_key] = FeatureStats.of(ds.state)
    for key, traj in ((cfg.action_key, model.head), (REFERENCE_STATS_KEY, model.reference)):
        chunks = []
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
        "state_key": cfg.state_key,
        "use_state": cfg.use_state,
        "action_key": cfg.action_key,
        "delta_mask": list(cfg.delta_mask),
        "tokenizer": cfg.tokenizer,
        "prompt_style": cfg.prompt_style,  # inference must build the same prompts (absent = "legacy" checkpoints)
        "action_dim": int(ds.actions.shape[-1]),
    }


def default_stats_path(root: str | Path) -> Path:
    return Path(root) / "meta" / "acot_norm_stats.json"
