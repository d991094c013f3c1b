"""Synthetic observations and action targets at a model's shapes: for tests, benchmarks and the smoke demo.

The actions are not noise: each sample's chunk is a smooth curve whose shape is set by its first prompt token
and the mean brightness of its first camera, so a model that reads its inputs can fit them and one that does
not cannot.
"""

from __future__ import annotations

import torch

from acot.config import ModelConfig
from acot.types import ActionTargets, Observation


def random_observation(cfg: ModelConfig, batch: int, generator: torch.Generator | None = None) -> Observation:
    size = cfg.vision.image_size
    images = {k: torch.rand(batch, 3, size, size, generator=generator) * 2 - 1 for k in cfg.image_keys}
    tokens = torch.randint(1, cfg.llm.vocab_size, (batch, cfg.max_token_len), generator=generator)
    lengths = torch.randint(cfg.max_token_len // 2, cfg.max_token_len + 1, (batch,), generator=generator)
    token_mask = torch.arange(cfg.max_token_len)[None, :] < lengths[:, None]
    return Observation(
        images=images,
        image_masks={k: torch.ones(batch, dtype=torch.bool) for k in cfg.image_keys},
        tokens=tokens * token_mask,
        token_mask=token_mask,
        state=torch.randn(batch, cfg.state_dim, generator=generator),
    )


def _trajectory(obs: Observation, frames: torch.Tensor, action_dim: int) -> torch.Tensor:
    """ "b t a": a per-sample curve over frame times `frames` ("t")."""
    first = obs.images[next(iter(obs.images))]
    phase = first.mean(dim=(1, 2, 3))[:, None, None] * 3.0  # "b 1 1"
    freq = (obs.tokens[:, :1].float() % 5 + 1)[:, :, None] * 0.05  # "b 1 1"
    dims = torch.arange(action_dim, dtype=torch.float32)[None, None, :]
    return 0.8 * torch.sin(freq * frames[None, :, None] + phase + dims)


def targets_for(obs: Observation, cfg: ModelConfig, valid_steps: int | None = None) -> ActionTargets:
    """Head and reference chunks cut from one trajectory; steps at frame >= `valid_steps` are padding."""
    b = obs.batch_size
    head_frames = torch.arange(cfg.head.horizon, dtype=torch.float32) * cfg.head.shift
    ref_frames = torch.arange(cfg.reference.horizon, dtype=torch.float32) * cfg.reference.shift
    end = float("inf") if valid_steps is None else valid_steps
    return ActionTargets(
        actions=_trajectory(obs, head_frames, cfg.action_dim),
        actions_valid=(head_frames < end)[None].expand(b, -1).clone(),
        reference=_trajectory(obs, ref_frames, cfg.action_dim),
        reference_valid=(ref_frames < end)[None].expand(b, -1).clone(),
    )
