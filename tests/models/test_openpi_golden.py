"""Golden test: our pi0.5 computes what openpi's own PyTorch pi0.5 (PI0Pytorch, pi05=True) computes on the same weights.

tests/fixtures/openpi_pi05_tiny/ was written by scripts/openpi_golden.py (openpi in a side venv with
transformers 4.53.2 + openpi's transformers_replace): openpi's state dict saved as openpi's converter saves it
(safetensors.torch.save_model, so the tied embed_tokens is only an alias of lm_head in the file's metadata), and
openpi's outputs on fixed inputs: the training forward's velocity and loss at a given (noise, t), the prefix K/V of
every layer, and sample_actions with fixed noise. The weights are loaded through our own loader, by real names.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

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

FIXTURE = Path(__file__).parents[1] / "fixtures" / "openpi_pi05_tiny"


@pytest.fixture(scope="module")
def fixture():
    return load_fixture(FIXTURE, "pi05")


def test_every_tensor_loads_by_openpi_name(fixture):
    _, _, policy, report = fixture
    assert_loads_every_tensor(report, policy, "openpi_pytorch")
    # The tied embedding is stored once, as lm_head, and aliased: it must still land in embed_tokens.
    lm_head = load_file(str(FIXTURE / "model.safetensors"))["paligemma_with_expert.paligemma.lm_head.weight"]
    embed = policy.state_dict()["backbone.paligemma.language_model.embed_tokens.weight"]
    torch.testing.assert_close(embed, lm_head, rtol=0, atol=0)


def test_prefix_cache_matches_openpi(fixture):
    _, golden, policy, _ = fixture
    assert_prefix_matches(prefix_cache(policy, golden), golden)


def test_velocity_matches_openpi_training_forward(fixture):
    _, golden, policy, _ = fixture
    torch.testing.assert_close(head_velocity(policy, golden), golden["v_t"], **TOL)


def test_loss_matches_openpi(fixture):
    _, golden, policy, _ = fixture
    torch.testing.assert_close(head_loss(policy, golden), golden["loss"].mean(), **TOL)


def openpi_euler(velocity, x: torch.Tensor, num_steps: int) -> torch.Tensor:
    """openpi's sampling loop (pi0_pytorch.py sample_actions): t starts at 1.0 and accumulates dt = -1/num_steps
    in float32, so from the third step on its t is a few ulp below i/num_steps (0.79999995 for 0.8)."""
    dt = torch.tensor(-1.0 / num_steps, dtype=torch.float32)
    t = torch.tensor(1.0, dtype=torch.float32)
    while t >= -dt / 2:
        x = x + dt * velocity(x, t.expand(x.shape[0]))
        t = t + dt
    return x


def test_denoising_matches_openpi_on_its_time_schedule(fixture):
    meta, golden, policy, _ = fixture
    cache = prefix_cache(policy, golden)
    with torch.no_grad():
        actions = openpi_euler(lambda x, t: policy.head(x, t, cache), golden["sample_noise"], meta["num_steps"])
    torch.testing.assert_close(actions, golden["sample_actions"], **TOL)


def test_sample_actions_matches_openpi(fixture):
    meta, golden, policy, _ = fixture
    out = policy.sample_actions(
        observation(policy.cfg, golden), noise=golden["sample_noise"], num_steps=meta["num_steps"]
    )
    torch.testing.assert_close(out["actions"], golden["sample_actions"], **TOL)
