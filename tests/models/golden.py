"""Shared by the golden tests against other people's implementations (openpi's PyTorch pi0.5, the official JAX
ACoT-VLA): fixture configs, observations and the prefix comparison. Each fixture's golden.safetensors holds the
inputs under images.<camera>, image_masks.<camera>, tokens, token_mask and the per-layer prefix_keys.<i> /
prefix_values.<i>; its meta.json the overrides of one of our tiny presets that the other side was built at."""

from __future__ import annotations

import dataclasses

import torch

from acot.config import GemmaConfig, IARConfig, ModelConfig, TrajectoryConfig, VisionConfig, make_config
from acot.models.backbone import PrefixCache
from acot.types import Observation

TOL = {"atol": 1e-5, "rtol": 1e-5}
_KINDS = {"vision": VisionConfig, "llm": GemmaConfig, "ear_expert": GemmaConfig, "head_expert": GemmaConfig,
          "head": TrajectoryConfig, "reference": TrajectoryConfig, "iar": IARConfig}  # fmt: skip


def config_with_overrides(preset: str, overrides: dict) -> ModelConfig:
    """make_config(preset, "tiny") with a fixture's JSON overrides (nested configs as dicts, tuples as lists)."""
    fields = {}
    for key, value in overrides.items():
        if key in _KINDS and value is not None:
            value = _KINDS[key](**value)
        fields[key] = tuple(value) if isinstance(value, list) else value
    return dataclasses.replace(make_config(preset, "tiny"), **fields)


def observation(cfg: ModelConfig, golden: dict) -> Observation:
    return Observation(
        images={k: golden[f"images.{k}"] for k in cfg.image_keys},
        image_masks={k: golden[f"image_masks.{k}"] for k in cfg.image_keys},
        tokens=golden["tokens"],
        token_mask=golden["token_mask"],
    )


def assert_prefix_matches(cache: PrefixCache, golden: dict) -> None:
    """Every layer's keys and values, padded tokens included: the official IAR reads every prefix token's K/V, so
    the padded tokens' (openpi: positions that repeat the last valid one, an all-masked attention row) count."""
    assert not cache.mask.all()  # the fixture has padded tokens and an absent camera
    for i in range(cache.num_layers):
        for name, ours in (("keys", cache.keys[i]), ("values", cache.values[i])):
            theirs = golden[f"prefix_{name}.{i}"]
            assert ours.shape == theirs.shape, name
            torch.testing.assert_close(ours, theirs, **TOL, msg=f"layer {i} {name}")
