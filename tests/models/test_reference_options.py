"""Head reference options beyond teacher forcing (HeadReferenceConfig): each changes what the head sees in
training, and only that, in the intended way. The default stays the official teacher forcing (the golden test
against the official code, tests/models/test_official_golden.py, runs the default)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.config import METAWORLD_EAR_RMS, HeadReferenceConfig, ModelConfig, make_config
from acot.data.synthetic import random_observation, targets_for
from acot.models import ACoTPolicy
from acot.models.acot import guided_rows, head_reference, noisy_reference, one_step_estimate
from acot.models.flow import interpolate
from acot.types import Observation
from tests.models.reference import reference_sample
from tests.models.test_policy import _randomize_gates, fixed_noise

BATCH = 4
T = torch.tensor([0.2, 0.5, 0.7, 0.9])


def build(**option):
    cfg = dataclasses.replace(make_config("acot", "tiny"), head_reference=HeadReferenceConfig(**option))
    torch.manual_seed(0)
    policy = ACoTPolicy(cfg)
    _randomize_gates(policy)
    obs = random_observation(cfg, BATCH, torch.Generator().manual_seed(0))
    return policy, obs, targets_for(obs, cfg)


def seen_by_head(policy, obs, targets, monkeypatch):
    """-> (the reference the head was guided by in compute_loss, the losses)."""
    noise, ref_noise = fixed_noise(policy.cfg, BATCH)
    seen = []
    original = policy.ear.embed
    monkeypatch.setattr(policy.ear, "embed", lambda ref: seen.append(ref.detach().clone()) or original(ref))
    losses = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=T)
    assert len(seen) == 1
    return seen[0], losses, ref_noise


def ear_grads(policy, loss) -> dict[str, torch.Tensor]:
    policy.zero_grad()
    loss.backward()
    return {n: p.grad for n, p in policy.ear.denoiser.named_parameters() if p.grad is not None}


def only_action_in_proj(grads: dict[str, torch.Tensor]) -> bool:
    """The head loss reaches the EAR through its action_in_proj (Z_ex) and nowhere else."""
    others = all(torch.count_nonzero(g) == 0 for n, g in grads.items() if not n.startswith("action_in_proj."))
    return others and grads["action_in_proj.weight"].abs().sum() > 0


def rows_of(obs: Observation, n: int) -> Observation:
    return dataclasses.replace(obs, images={k: v[:n] for k, v in obs.images.items()},
                               image_masks={k: v[:n] for k, v in obs.image_masks.items()}, tokens=obs.tokens[:n],
                               token_mask=obs.token_mask[:n], state=obs.state[:n])  # fmt: skip


# ------------------------------------------------------------------------------------------------ pure parts
def test_one_step_estimate_recovers_the_clean_chunk_from_the_true_velocity():
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(3, 5, 2, generator=g), torch.randn(3, 5, 2, generator=g)
    t = torch.tensor([0.1, 0.5, 0.95])
    torch.testing.assert_close(one_step_estimate(interpolate(x0, noise, t), noise - x0, t), x0)


def test_noisy_reference_perturbs_the_leading_dims_by_their_std():
    ref, noise = torch.zeros(2, 3, 6), torch.ones(2, 3, 6)
    out = noisy_reference(ref, noise, (0.5, 2.0))
    assert torch.equal(out[..., 0], torch.full((2, 3), 0.5)) and torch.equal(out[..., 1], torch.full((2, 3), 2.0))
    assert torch.equal(out[..., 2:], ref[..., 2:])


def test_guided_rows_and_the_split_of_a_batch():
    assert [guided_rows(f, 32) for f in (0.0, 0.5, 0.26, 1.0)] == [0, 16, 8, 32]
    assert guided_rows(0.5, 1) == 1  # rounds half up: a one-sample batch still sees the option
    truth, noise = torch.zeros(4, 2, 1), torch.ones(4, 2, 1)
    opt = HeadReferenceConfig(mode="noisy_truth", fraction=0.5, noise_std=(1.0,))
    out = head_reference(opt, truth, noise, truth, truth, torch.ones(4))
    assert out[:2].eq(1).all() and out[2:].eq(0).all()
    assert head_reference(HeadReferenceConfig(), truth, noise, noise, noise, torch.ones(4)) is truth


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="needs a positive noise_std"):
        HeadReferenceConfig(mode="noisy_truth")
    with pytest.raises(ValueError, match="choose one of"):
        HeadReferenceConfig(mode="student")
    with pytest.raises(ValueError, match="fraction"):
        HeadReferenceConfig(mode="ear_sample", fraction=1.5)
    with pytest.raises(ValueError, match="needs the EAR"):
        dataclasses.replace(make_config("acot_iar", "tiny"), head_reference=HeadReferenceConfig(mode="ear_sample"))
    with pytest.raises(ValueError, match="9 entries, the model 8"):
        dataclasses.replace(make_config("acot", "tiny"),
                            head_reference=HeadReferenceConfig(mode="noisy_truth", noise_std=(0.1,) * 9))  # fmt: skip
    for name in ("acot_ref_sample", "acot_ref_noise", "acot_ref_onestep"):
        cfg = make_config(name, "tiny")
        assert cfg.head_reference.mode != "teacher"
        assert ModelConfig.from_dict(__import__("json").loads(__import__("json").dumps(cfg.to_dict()))) == cfg
    assert make_config("acot_ref_noise").head_reference.noise_std == METAWORLD_EAR_RMS
    # Teacher forcing (every other preset) writes no head_reference: configs of earlier checkpoints compare equal.
    assert "head_reference" not in make_config("acot", "tiny").to_dict()
    assert make_config("acot", "tiny").head_reference == HeadReferenceConfig()


# ------------------------------------------------------------------------------------------------ in compute_loss
def test_teacher_forcing_is_the_default_and_a_zero_fraction(monkeypatch):
    policy, obs, targets = build()
    seen, losses, _ = seen_by_head(policy, obs, targets, monkeypatch)
    assert torch.equal(seen, targets.reference.float())
    for mode, extra in (("ear_sample", {}), ("noisy_truth", {"noise_std": (1.0,)}), ("ear_one_step", {})):
        other, obs2, targets2 = build(mode=mode, fraction=0.0, **extra)
        seen2, losses2, _ = seen_by_head(other, obs2, targets2, monkeypatch)
        assert torch.equal(seen2, seen) and torch.equal(losses2["loss"], losses["loss"])


def test_noisy_truth_adds_the_pass_reference_noise_scaled_per_dim(monkeypatch):
    std = (0.3, 0.0, 1.2)
    policy, obs, targets = build(mode="noisy_truth", fraction=0.5, noise_std=std)
    seen, losses, ref_noise = seen_by_head(policy, obs, targets, monkeypatch)
    truth = targets.reference.float()
    scale = torch.tensor([*std, *[0.0] * (truth.shape[-1] - len(std))])
    torch.testing.assert_close(seen[:2], truth[:2] + ref_noise[:2] * scale, rtol=0, atol=1e-6)
    assert torch.equal(seen[2:], truth[2:])
    assert torch.equal(seen[:2, :, 1], truth[:2, :, 1]) and torch.equal(seen[:2, :, 3:], truth[:2, :, 3:])
    teacher, obs_t, targets_t = build()
    assert not torch.allclose(losses["loss_head"], seen_by_head(teacher, obs_t, targets_t, monkeypatch)[1]["loss_head"])
    torch.testing.assert_close(losses["loss_ref"], seen_by_head(teacher, obs_t, targets_t, monkeypatch)[1]["loss_ref"])


def test_one_step_estimate_of_the_training_pass_is_detached(monkeypatch):
    policy, obs, targets = build(mode="ear_one_step")
    seen, losses, ref_noise = seen_by_head(policy, obs, targets, monkeypatch)
    truth = targets.reference.float()
    with torch.no_grad():
        x_t = interpolate(truth, ref_noise, T)
        v = policy.ear.velocity(x_t, T, policy.backbone(obs), valid=targets.reference_valid)
    torch.testing.assert_close(seen, x_t - T[:, None, None] * v, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(seen, truth, atol=1e-2)
    # The head loss trains the EAR's action_in_proj (Z_ex) only: the estimate carries no gradient into the EAR.
    assert only_action_in_proj(ear_grads(policy, losses["loss_head"]))


def test_ear_sample_is_the_ears_own_few_step_reference_without_gradient(monkeypatch):
    policy, obs, targets = build(mode="ear_sample", fraction=0.5, sample_steps=2)
    seen, losses, ref_noise = seen_by_head(policy, obs, targets, monkeypatch)
    # What the EAR samples at inference from the same noise in 2 steps, by the naive uncached reference forward.
    two_steps = dataclasses.replace(policy.cfg, reference=dataclasses.replace(policy.cfg.reference, num_steps=2))
    naive = ACoTPolicy(two_steps)
    naive.load_state_dict(policy.state_dict())
    head_noise = fixed_noise(policy.cfg, BATCH)[0]
    with torch.no_grad():
        _, coarse = reference_sample(naive, rows_of(obs, 2), head_noise[:2], ref_noise[:2])
    torch.testing.assert_close(seen[:2], coarse, rtol=1e-4, atol=1e-4)
    assert torch.equal(seen[2:], targets.reference[2:].float())
    assert only_action_in_proj(ear_grads(policy, losses["loss_head"]))
    # The number of steps is the option's.
    one = dataclasses.replace(policy.cfg, head_reference=dataclasses.replace(policy.cfg.head_reference, sample_steps=1))
    other = ACoTPolicy(one)
    other.load_state_dict(policy.state_dict())
    assert not torch.allclose(seen_by_head(other, obs, targets, monkeypatch)[0][:2], seen[:2], atol=1e-3)
