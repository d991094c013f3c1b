"""Shared by the golden tests against other people's implementations (openpi's PyTorch pi0.5, LeRobot's pi05, the
official JAX ACoT-VLA): loading a fixture into our policy, observations, the prefix comparison and our velocity and
loss at a fixture's inputs. Each fixture's golden.safetensors holds the inputs under images.<camera>,
image_masks.<camera>, tokens, token_mask and the per-layer prefix_keys.<i> / prefix_values.<i> (the pi0.5 ones also
x_t, time, noise, actions); its meta.json the overrides of one of our tiny presets that the other side was built at,
under overrides_of_make_config_<preset>_tiny."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from acot.config import GemmaConfig, IARConfig, ModelConfig, TrajectoryConfig, VisionConfig, make_config
from acot.models import ACoTPolicy
from acot.models.backbone import PrefixCache
from acot.models.weights import LoadReport, load_pretrained
from acot.types import ActionTargets, Observation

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


def load_fixture(
    folder: Path, preset: str, weights: Path | None = None
) -> tuple[dict, dict[str, torch.Tensor], ACoTPolicy, LoadReport]:
    """-> (meta.json, golden.safetensors, our policy at the fixture's config, the report of loading `weights`
    (default folder/model.safetensors) into it through our own loader)."""
    meta = json.loads((folder / "meta.json").read_text())
    golden = load_file(str(folder / "golden.safetensors"))
    policy = ACoTPolicy(config_with_overrides(preset, meta[f"overrides_of_make_config_{preset}_tiny"])).eval()
    report = load_pretrained(policy, folder / "model.safetensors" if weights is None else weights)
    return meta, golden, policy, report


def assert_loads_every_tensor(report: LoadReport, policy: ACoTPolicy, layout: str) -> None:
    """Recognised as `layout`; nothing missing, mismatched, unexpected or left at its init; each of our tensors
    loaded once."""
    assert report.layout == layout
    assert not report.missing and not report.mismatched and not report.unexpected and not report.initialized
    assert sorted(report.loaded) == sorted(policy.state_dict())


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


def prefix_cache(policy: ACoTPolicy, golden: dict, obs: Observation | None = None) -> PrefixCache:
    """Our prefix K/V for the fixture's observation (or `obs`)."""
    with torch.no_grad():
        return policy.backbone(observation(policy.cfg, golden) if obs is None else obs)


def head_velocity(policy: ACoTPolicy, golden: dict, cache: PrefixCache | None = None) -> torch.Tensor:
    """Our pi0.5 head's velocity at the fixture's x_t and time, over `cache` (default: the fixture's prefix)."""
    cache = prefix_cache(policy, golden) if cache is None else cache
    with torch.no_grad():
        return policy.head(golden["x_t"], golden["time"], cache)


def head_loss(policy: ACoTPolicy, golden: dict) -> torch.Tensor:
    """Our pi0.5 compute_loss's loss_head on the fixture's actions (all valid) at its noise and time."""
    actions = golden["actions"]
    targets = ActionTargets(actions=actions, actions_valid=torch.ones(actions.shape[:2], dtype=torch.bool))
    with torch.no_grad():
        losses = policy.compute_loss(
            observation(policy.cfg, golden), targets, noise=golden["noise"], time=golden["time"]
        )
    return losses["loss_head"]
