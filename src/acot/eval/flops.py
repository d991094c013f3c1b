"""Model FLOPs, counted exactly by running the model on the meta device under FlopCounterMode (no memory, no
compute), so they are available at paper size on any machine. Divide by measured time and the accelerator's
peak to get utilization (MFU)."""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from acot.config import ModelConfig
from acot.data.synthetic import random_observation, targets_for
from acot.models import ACoTPolicy


def _meta_policy(cfg: ModelConfig) -> ACoTPolicy:
    with torch.device("meta"):
        return ACoTPolicy(cfg)


def inference_flops(cfg: ModelConfig) -> int:
    """FLOPs of one `sample_actions` call for one observation (prefix + all denoising steps)."""
    policy = _meta_policy(cfg)
    obs = random_observation(cfg, 1).to("meta")
    with FlopCounterMode(display=False) as counter:
        policy.sample_actions(obs)
    return counter.get_total_flops()


def training_flops_per_sample(cfg: ModelConfig) -> int:
    """FLOPs of forward + backward of `compute_loss` for one sample."""
    policy = _meta_policy(cfg)
    obs = random_observation(cfg, 1)
    targets = targets_for(obs, cfg).to("meta")
    with FlopCounterMode(display=False) as counter:
        policy.compute_loss(obs.to("meta"), targets)["loss"].backward()
    return counter.get_total_flops()
