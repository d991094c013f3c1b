"""Golden test: our pi0.5 computes what LeRobot's own `pi05` policy (PI05Policy / PI05Pytorch) computes on the same
weights, loaded through our loader from the file LeRobot's save_pretrained wrote.

tests/fixtures/lerobot_pi05_tiny/ was written by scripts/lerobot_golden.py (lerobot 0.6.1 in a side venv, torch 2.11,
transformers 5.5): LeRobot's config.json and model.safetensors as its save_pretrained writes them, and its outputs on
fixed inputs, at model level (the training forward's velocity and loss at a given (noise, t), the prefix K/V of every
layer, sample_actions with fixed noise and its per-step velocities) and at policy level (predict_action_chunk and
forward on a batch of LeRobot's keys, images in [0, 1]).

Two conventions differ, and only these (with both aligned, everything agrees to ~1e-6):
  * time features: LeRobot (as openpi's PyTorch port) computes pi0's sine-cosine time embedding in float64; ours is
    float32, op by op as the JAX code that trained pi0.5 (acot.models.flow.sincos_time_embedding). At the shortest
    period (4e-3) the angle reaches ~1.3e3 rad, where a float32 ulp is ~1e-4 rad: velocities move by up to ~2e-5.
  * sampling times: LeRobot's euler_integrate takes t = float32(1.0 + i * dt) (dt = -1/n in Python floats), so t is
    exactly float32(1 - i/n); ours (openpi, official JAX) accumulates t += dt in float32 (0.79999995 for 0.8).
The tests that compare LeRobot's numbers at 1e-5 use LeRobot's two conventions (`lerobot_time_features`,
`lerobot_euler`); the tests of our model as it is allow the measured gap (KNOWN_GAP), far below what a wrong weight,
norm, mask or position would do (~1e-1).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import acot.models.expert
from acot.models import ACoTPolicy
from acot.models.weights import load_pretrained
from acot.types import Observation
from tests.models.golden import (
    TOL,
    assert_loads_every_tensor,
    assert_prefix_matches,
    head_loss,
    head_velocity,
    load_fixture,
    observation,
    prefix_cache,
)

FIXTURE = Path(__file__).parents[1] / "fixtures" / "lerobot_pi05_tiny"
KNOWN_GAP = {"atol": 5e-5, "rtol": 1e-5}  # float32 time features and openpi's time schedule; measured up to 2.9e-5
EMBED = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
LM_HEAD = "model.paligemma_with_expert.paligemma.lm_head.weight"


@pytest.fixture(scope="module")
def fixture():
    torch.set_num_threads(1)
    return load_fixture(FIXTURE, "pi05")


def sincos_float64(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """LeRobot's create_sinusoidal_pos_embedding (vla_utils.py): the same formula in float64, then float32."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = (1.0 / period * 2 * math.pi)[None, :] * t[:, None]
    return torch.cat([angle.sin(), angle.cos()], dim=1).to(t.dtype)


@pytest.fixture
def lerobot_time_features(monkeypatch):
    monkeypatch.setattr(acot.models.expert, "sincos_time_embedding", sincos_float64)


def lerobot_euler(velocity, x: torch.Tensor, num_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """LeRobot's euler_integrate (common/flow_matching.py): t = float32(1.0 + i * dt) -> (actions, "b step t a")."""
    dt, velocities = -1.0 / num_steps, []
    for i in range(num_steps):
        v = velocity(x, torch.tensor(1.0 + i * dt, dtype=torch.float32).expand(x.shape[0]))
        velocities.append(v)
        x = x + dt * v
    return x, torch.stack(velocities, dim=1)


def policy_observation(cfg, golden: dict) -> Observation:
    """What PI05Policy made of its batch: images in [0, 1] -> [-1, 1], every camera present."""
    return Observation(
        images={k: golden[f"pixels.{k}"] * 2.0 - 1.0 for k in cfg.image_keys},
        image_masks={k: torch.ones(golden["tokens"].shape[0], dtype=torch.bool) for k in cfg.image_keys},
        tokens=golden["tokens"],
        token_mask=golden["token_mask"],
    )


def test_every_tensor_loads_by_lerobot_name(fixture):
    _, golden, policy, report = fixture
    assert_loads_every_tensor(report, policy, "lerobot_pi05")
    own = policy.state_dict()
    # LeRobot 0.6.1's PI05 does not tie PaliGemma's lm_head to embed_tokens (it replaces the inner model after
    # transformers ties them), so its save stores both, here with different values: the embedding must be
    # embed_tokens, which is also what LeRobot's from_pretrained ends up with (the stored key overrides its copy).
    stored = load_file(str(FIXTURE / "model.safetensors"))
    assert not torch.equal(stored[EMBED], stored[LM_HEAD]) and not report.tied
    torch.testing.assert_close(own["backbone.paligemma.language_model.embed_tokens.weight"], stored[EMBED],
                               rtol=0, atol=0)  # fmt: skip
    # The folder as LeRobot wrote it (its config.json beside the weights) loads the same tensors.
    again = ACoTPolicy(policy.cfg).eval()
    assert load_pretrained(again, FIXTURE).loaded == report.loaded
    for name, tensor in again.state_dict().items():
        assert torch.equal(tensor, own[name]), name


def test_prefix_cache_matches_lerobot(fixture):
    _, golden, policy, _ = fixture
    assert_prefix_matches(prefix_cache(policy, golden), golden)


def test_velocity_matches_lerobot_training_forward(fixture, lerobot_time_features):
    _, golden, policy, _ = fixture
    torch.testing.assert_close(head_velocity(policy, golden), golden["v_t"], **TOL)


def test_velocity_with_our_float32_time_features(fixture):
    _, golden, policy, _ = fixture
    torch.testing.assert_close(head_velocity(policy, golden), golden["v_t"], **KNOWN_GAP)


def test_loss_matches_lerobot(fixture, lerobot_time_features):
    _, golden, policy, _ = fixture
    torch.testing.assert_close(head_loss(policy, golden), golden["loss"].mean(), **TOL)


def test_denoising_matches_lerobot_on_its_time_schedule(fixture, lerobot_time_features):
    meta, golden, policy, _ = fixture
    cache = prefix_cache(policy, golden)
    with torch.no_grad():
        actions, velocities = lerobot_euler(lambda x, t: policy.head(x, t, cache), golden["sample_noise"],
                                            meta["num_steps"])  # fmt: skip
    torch.testing.assert_close(velocities, golden["sample_velocities"], **TOL)
    torch.testing.assert_close(actions, golden["sample_actions"], **TOL)


def test_sample_actions_matches_lerobot(fixture):
    """Our sample_actions as it is: float32 time features and openpi's time schedule."""
    meta, golden, policy, _ = fixture
    for obs, key in ((observation(policy.cfg, golden), "sample_actions"),
                     (policy_observation(policy.cfg, golden), "policy_actions")):  # fmt: skip
        out = policy.sample_actions(obs, noise=golden["sample_noise"], num_steps=meta["num_steps"])
        torch.testing.assert_close(out["actions"], golden[key], **KNOWN_GAP, msg=key)


def test_policy_entry_points_match_lerobot(fixture, lerobot_time_features):
    """PI05Policy.forward (per-sample loss, its velocity) and predict_action_chunk on LeRobot's batch keys."""
    meta, golden, policy, _ = fixture
    cache = prefix_cache(policy, golden, policy_observation(policy.cfg, golden))
    v_t = head_velocity(policy, golden, cache)
    with torch.no_grad():
        actions, _ = lerobot_euler(lambda x, t: policy.head(x, t, cache), golden["sample_noise"], meta["num_steps"])
    torch.testing.assert_close(v_t, golden["policy_v_t"], **TOL)
    loss = (v_t - (golden["noise"] - golden["actions"])).square().mean(dim=(1, 2))
    torch.testing.assert_close(loss, golden["policy_loss"], **TOL)
    torch.testing.assert_close(actions, golden["policy_actions"], **TOL)
