"""Policy-wide tests on the tiny size, for every preset (STYLE tier 1 and 2)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.config import PRESETS, make_config
from acot.data.synthetic import random_observation, targets_for
from acot.models import ACoTPolicy
from tests.models.reference import joint_forward, reference_sample

ALL = list(PRESETS)
MAIN = ["pi05", "pi0", "acot_ear", "acot_iar", "acot"]


def build(preset: str, batch: int = 2, seed: int = 0):
    cfg = make_config(preset, "tiny")
    torch.manual_seed(seed)
    policy = ACoTPolicy(cfg)
    _randomize_gates(policy)
    obs = random_observation(cfg, batch, torch.Generator().manual_seed(seed))
    return cfg, policy, obs


def _randomize_gates(policy: ACoTPolicy) -> None:
    """adaRMS Dense layers start at zero (closed gates, identity blocks), which would hide bugs in the experts."""
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if ".dense." in name:
                p.normal_(0, 0.05)


def fixed_noise(cfg, batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(batch, cfg.head.horizon, cfg.action_dim, generator=g)
    ref_noise = torch.randn(batch, cfg.reference.horizon, cfg.action_dim, generator=g)
    return noise, ref_noise


@pytest.mark.parametrize("preset", ALL)
def test_output_shapes(preset):
    cfg, policy, obs = build(preset)
    out = policy.sample_actions(obs)
    assert out["actions"].shape == (2, cfg.head.horizon, cfg.action_dim)
    assert torch.isfinite(out["actions"]).all()
    if cfg.use_ear:
        assert out["coarse_actions"].shape == (2, cfg.reference.horizon, cfg.action_dim)
    else:
        assert out["coarse_actions"] is None
    losses = policy.compute_loss(obs, targets_for(obs, cfg))
    assert set(losses) == {"loss", "loss_head", "loss_ref"}
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
    cache = policy.backbone(obs)
    assert len(cache.keys) == cfg.llm.depth
    assert cache.keys[0].shape == (2, cfg.llm.num_kv_heads, cfg.prefix_len, cfg.llm.head_dim)
    if cfg.use_iar:
        assert policy.iar(cache).shape == (2, cfg.llm.depth, cfg.head_expert.width)


@pytest.mark.parametrize("preset", MAIN)
def test_prefix_never_sees_the_suffix(preset):
    cfg, policy, obs = build(preset)
    cache = policy.backbone(obs)
    state = None if cfg.discrete_state else obs.state
    x1, x2 = fixed_noise(cfg, 2, 1)[0], fixed_noise(cfg, 2, 2)[0]
    t = torch.full((2,), 0.5)
    with torch.no_grad():
        v1, k1, val1 = joint_forward(policy, obs, policy.head, x1, t, state=state)
        v2, k2, val2 = joint_forward(policy, obs, policy.head, x2, t, state=state)
    assert not torch.allclose(v1, v2)  # the suffix did change what the suffix computes
    for i in range(cfg.llm.depth):
        torch.testing.assert_close(k1[i], k2[i], rtol=0, atol=0)
        torch.testing.assert_close(val1[i], val2[i], rtol=0, atol=0)
        torch.testing.assert_close(k1[i], cache.keys[i], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(val1[i], cache.values[i], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("preset", MAIN + ["acot_iar_query", "acot_iar_attention_pooling"])
def test_cached_sampling_matches_uncached_reference(preset):
    cfg, policy, obs = build(preset)
    noise, ref_noise = fixed_noise(cfg, 2)
    out = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    with torch.no_grad():
        actions, coarse = reference_sample(policy, obs, noise, ref_noise)
    torch.testing.assert_close(out["actions"], actions, rtol=1e-4, atol=1e-4)
    if cfg.use_ear:
        torch.testing.assert_close(out["coarse_actions"], coarse, rtol=1e-4, atol=1e-4)


def test_prefix_cache_is_computed_once_per_sample(monkeypatch):
    cfg, policy, obs = build("acot")
    calls = []
    original = policy.backbone.forward
    monkeypatch.setattr(policy.backbone, "forward", lambda o: calls.append(1) or original(o))
    policy.sample_actions(obs)
    assert len(calls) == 1


@pytest.mark.parametrize("preset", ALL)
def test_deterministic_with_injected_noise_and_time(preset):
    cfg, policy, obs = build(preset)
    targets = targets_for(obs, cfg)
    noise, ref_noise = fixed_noise(cfg, 2)
    t = torch.tensor([0.3, 0.8])
    a = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=t)
    b = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=t)
    for key in a:
        assert torch.equal(a[key], b[key])
    s1 = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    s2 = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    assert torch.equal(s1["actions"], s2["actions"])
    # A different noise gives different samples (the injected noise is really used).
    s3 = policy.sample_actions(obs, noise=fixed_noise(cfg, 2, seed=5)[0], ref_noise=ref_noise)
    assert not torch.allclose(s1["actions"], s3["actions"])


@pytest.mark.parametrize("preset", ["acot_ear", "acot"])
def test_teacher_forcing_in_training_sampled_reference_at_inference(preset, monkeypatch):
    cfg, policy, obs = build(preset)
    targets = targets_for(obs, cfg)
    noise, ref_noise = fixed_noise(cfg, 2)
    t = torch.tensor([0.3, 0.8])
    seen = []
    original = policy.ear.embed
    monkeypatch.setattr(policy.ear, "embed", lambda ref: seen.append(ref.detach().clone()) or original(ref))

    losses = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=t)
    assert len(seen) == 1 and torch.equal(seen[0], targets.reference.float())
    # The head loss depends on the ground-truth reference ...
    shifted = dataclasses.replace(targets, reference=targets.reference + 0.5)
    other = policy.compute_loss(obs, shifted, noise=noise, ref_noise=ref_noise, time=t)
    assert not torch.allclose(losses["loss_head"], other["loss_head"])
    # ... and its gradient reaches the EAR only through the EAR's action_in_proj, which embeds Z_ex (official).
    policy.zero_grad()
    losses["loss_head"].backward()
    ear_grads = {n: p.grad for n, p in policy.ear.denoiser.named_parameters() if p.grad is not None}
    assert all(torch.count_nonzero(g) == 0 for n, g in ear_grads.items() if not n.startswith("action_in_proj."))
    assert ear_grads["action_in_proj.weight"].abs().sum() > 0

    seen.clear()
    out = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    assert len(seen) == 1 and torch.equal(seen[0], out["coarse_actions"])
    assert not torch.allclose(out["coarse_actions"], targets.reference)
    # A supplied reference replaces the EAR's in the guidance (teacher forcing at inference, for analysis):
    # supplying the EAR's own reference changes nothing, the true one changes the actions.
    same = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise, reference=out["coarse_actions"])
    torch.testing.assert_close(same["actions"], out["actions"], rtol=0, atol=0)
    forced = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise, reference=targets.reference)
    assert torch.equal(forced["coarse_actions"], out["coarse_actions"])
    assert not torch.allclose(forced["actions"], out["actions"])
    with pytest.raises(ValueError, match="reference has shape"):
        policy.sample_actions(obs, noise=noise, ref_noise=ref_noise, reference=targets.reference[:, :3])


@pytest.mark.parametrize("preset", MAIN)
def test_padded_steps_do_not_change_the_loss(preset):
    cfg, policy, obs = build(preset)
    targets = targets_for(obs, cfg, valid_steps=7)  # head steps 7..9 and reference steps 4..14 are padding
    assert not targets.actions_valid.all() and not targets.reference_valid.all()
    noise, ref_noise = fixed_noise(cfg, 2)
    t = torch.tensor([0.3, 0.8])
    base = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=t)
    junk = dataclasses.replace(
        targets,
        actions=torch.where(targets.actions_valid[..., None], targets.actions, torch.full_like(targets.actions, 9.0)),
        reference=torch.where(targets.reference_valid[..., None], targets.reference, -7.0),
    )
    noise2 = torch.where(targets.actions_valid[..., None], noise, 3.0)
    ref_noise2 = torch.where(targets.reference_valid[..., None], ref_noise, 3.0)
    other = policy.compute_loss(obs, junk, noise=noise2, ref_noise=ref_noise2, time=t)
    for key in base:
        torch.testing.assert_close(base[key], other[key], rtol=1e-5, atol=1e-6)
    # Changing a valid step does change it (the check above can fail).
    moved = dataclasses.replace(targets, actions=targets.actions + 1.0)
    assert not torch.allclose(
        policy.compute_loss(obs, moved, noise=noise, ref_noise=ref_noise, time=t)["loss"], base["loss"]
    )


@pytest.mark.parametrize("preset", MAIN)
def test_overfit_one_batch(preset):
    cfg, policy, obs = build(preset, batch=4)
    targets = targets_for(obs, cfg)
    noise, ref_noise = fixed_noise(cfg, 4)
    t = torch.tensor([0.2, 0.5, 0.7, 0.9])
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    losses = []
    for _ in range(60):
        loss = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=t)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10, f"{preset}: loss {losses[0]:.4f} -> {losses[-1]:.4f}"


def test_missing_camera_and_bad_shapes_are_named():
    cfg, policy, obs = build("acot")
    missing = dataclasses.replace(obs, images={k: v for k, v in obs.images.items() if k != "wrist_0_rgb"})
    with pytest.raises(KeyError, match="wrist_0_rgb"):
        policy.sample_actions(missing)
    small = dataclasses.replace(obs, images={k: v[:, :, :64, :64] for k, v in obs.images.items()})
    with pytest.raises(ValueError, match="base_0_rgb"):
        policy.sample_actions(small)
    targets = targets_for(obs, cfg)
    with pytest.raises(ValueError, match="targets.reference"):
        policy.compute_loss(obs, dataclasses.replace(targets, reference=None))
    with pytest.raises(ValueError, match="noise"):
        policy.sample_actions(obs, noise=torch.zeros(2, 3, cfg.action_dim))


def test_pi0_requires_state():
    cfg, policy, obs = build("pi0")
    with pytest.raises(ValueError, match="observation.state"):
        policy.sample_actions(dataclasses.replace(obs, state=None))


@pytest.mark.parametrize("preset", ["acot_residual", "acot"])
def test_absent_camera_is_masked_out(preset):
    """Masked camera tokens reach nothing, except the official IAR, which attends to every prefix token."""
    cfg, policy, obs = build(preset)
    noise, ref_noise = fixed_noise(cfg, 2)
    masks = {**obs.image_masks, "wrist_0_rgb": torch.tensor([False, True])}
    absent = dataclasses.replace(obs, image_masks=masks)
    scrambled = dataclasses.replace(
        absent, images={**obs.images, "wrist_0_rgb": torch.rand_like(obs.images["wrist_0_rgb"])}
    )
    a = policy.sample_actions(absent, noise=noise, ref_noise=ref_noise)["actions"]
    b = policy.sample_actions(scrambled, noise=noise, ref_noise=ref_noise)["actions"]
    if cfg.iar.masked:
        torch.testing.assert_close(a[0], b[0], rtol=1e-5, atol=1e-5)  # sample 0 cannot see that camera
    else:
        assert not torch.allclose(a[0], b[0])
    assert not torch.allclose(a[1], b[1])


def test_freeze_llm_flag():
    cfg = dataclasses.replace(make_config("acot", "tiny"), freeze_llm=True)
    policy = ACoTPolicy(cfg)
    assert not any(p.requires_grad for p in policy.backbone.language_model.parameters())
    assert all(p.requires_grad for p in policy.backbone.paligemma.vision_tower.parameters())
    assert all(p.requires_grad for p in policy.head.parameters())


@pytest.mark.parametrize("preset", ["acot", "acot_iar_query", "acot_iar_attention_pooling"])
def test_iar_feature_i_reads_vlm_layer_i_only(preset):
    """Z_im[:, i] is a function of layer i's K/V alone (the official extractors loop l over the layers)."""
    cfg, policy, obs = build(preset)
    with torch.no_grad():
        cache = policy.backbone(obs)
        base = policy.iar(cache)
        for i in range(cfg.llm.depth):
            keys = list(cache.keys)
            keys[i] = keys[i] + torch.randn_like(keys[i])
            moved = policy.iar(dataclasses.replace(cache, keys=tuple(keys)))
            changed = [j for j in range(cfg.llm.depth) if not torch.allclose(moved[:, j], base[:, j])]
            assert changed == [i], f"perturbing VLM layer {i} changed IAR features {changed}"


def test_iar_projectors_are_shared_by_groups_of_layers():
    cfg, policy, _ = build("acot")
    share, depth = cfg.iar.share_every, cfg.llm.depth
    assert len(policy.iar.q_proj) == len(policy.iar.out_proj) == depth // share
    assert len(policy.iar.query_params) == depth
    assert policy.iar.group_of_layer.tolist() == [i // share for i in range(depth)]


@pytest.mark.parametrize("preset", ["acot_ear", "acot"])
def test_ear_and_head_share_one_time_per_sample(preset, monkeypatch):
    """As the official compute_loss: one t ~ Beta per sample drives both flow-matching losses."""
    cfg, policy, obs = build(preset)
    seen = {}

    def recording(name, forward):
        def wrapped(x_t, t, *args, **kwargs):
            seen[name] = t.clone()
            return forward(x_t, t, *args, **kwargs)

        return wrapped

    for name, module in (("ear", policy.ear.denoiser), ("head", policy.head)):
        monkeypatch.setattr(module, "forward", recording(name, module.forward))
    policy.compute_loss(obs, targets_for(obs, cfg), generator=torch.Generator().manual_seed(5))
    assert set(seen) == {"ear", "head"}
    torch.testing.assert_close(seen["ear"], seen["head"], rtol=0, atol=0)
