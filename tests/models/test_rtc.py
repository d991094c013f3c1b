"""Guided real-time chunking in the sampler, on the tiny presets: RTC off is the unguided loop bit for bit, the
guidance pulls the chunk's prefix onto the previous chunk, per-sample delays batch, and bad inputs are named.
LeRobot's own numbers for the same guidance are in test_lerobot_rtc_golden.py."""

from __future__ import annotations

import types

import pytest
import torch

from acot.models.flow import euler_times, rtc_guidance_weight, rtc_prefix_weights
from acot.models.rtc import RTCConfig, RTCRequest, from_lerobot, resample, steps_at_spacing
from tests.models.test_policy import build, fixed_noise

PRESETS = ["pi05", "pi0", "acot_ear", "acot_iar", "acot"]


def unguided_reference(policy, obs, noise, ref_noise):
    """sample_actions' Euler loops as they are without RTC, written out: x <- x - dt * v(x, t)."""
    cfg = policy.cfg
    state = policy._state(obs)
    cache = policy.backbone(obs)
    z_im, z_ex = policy.implicit_guidance(cache), None
    if policy.ear is not None:
        field, x = policy.ear.velocity_field(cache, cfg.reference.horizon, state=state), ref_noise
        for t, dt in euler_times(cfg.reference.num_steps):
            x = x - dt * field(x, torch.full((x.shape[0],), t))
        z_ex = policy.ear.embed(x)
    field = policy.head.velocity_field(
        cache, cfg.head.horizon, state=state, guide=policy._guide(z_ex, None, z_im, None)
    )
    x = noise
    for t, dt in euler_times(cfg.head.num_steps):
        x = x - dt * field(x, torch.full((x.shape[0],), t))
    return x


def prev_chunk(cfg, batch: int, steps: int, seed: int = 5) -> torch.Tensor:
    return torch.randn(batch, steps, cfg.action_dim, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("preset", PRESETS)
def test_rtc_off_is_the_unguided_loop_bit_for_bit(preset):
    cfg, policy, obs = build(preset)
    noise, ref_noise = fixed_noise(cfg, 2)
    with torch.no_grad():
        expected = unguided_reference(policy, obs, noise, ref_noise)
    out = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    assert torch.equal(out["actions"], expected)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("jacobian", ["identity", "model"])
def test_guidance_pulls_the_prefix_onto_the_previous_chunk(preset, jacobian):
    cfg, policy, obs = build(preset)
    noise, ref_noise = fixed_noise(cfg, 2)
    prev, delay = prev_chunk(cfg, 2, 8), 3
    free = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    rtc = RTCRequest(prev, delay, config=RTCConfig(execution_horizon=6, jacobian=jacobian, reference="head_only"))
    out = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise, rtc=rtc)
    gap_free = (free["actions"][:, :delay] - prev[:, :delay]).abs().mean()
    gap = (out["actions"][:, :delay] - prev[:, :delay]).abs().mean()
    assert gap < 0.2 * gap_free, (gap, gap_free)
    # Past the execution horizon the weights are 0: the chunk is the model's own, not the previous one.
    assert (out["actions"][:, 6:8] - prev[:, 6:8]).abs().mean() > 0.5 * (
        free["actions"][:, 6:8] - prev[:, 6:8]
    ).abs().mean()
    if cfg.use_ear:  # head_only: the EAR samples exactly as without RTC
        assert torch.equal(out["coarse_actions"], free["coarse_actions"])


def test_model_jacobian_differs_from_identity():
    cfg, policy, obs = build("pi05")
    noise, _ = fixed_noise(cfg, 2)
    prev = prev_chunk(cfg, 2, 10)
    a, b = (policy.sample_actions(obs, noise=noise, rtc=RTCRequest(prev, 2, config=RTCConfig(jacobian=j)))["actions"]
            for j in ("identity", "model"))  # fmt: skip
    assert (a - b).abs().max() > 1e-4


def test_per_sample_delays_and_lengths_equal_separate_calls():
    cfg, policy, obs = build("acot", batch=2)
    noise, ref_noise = fixed_noise(cfg, 2)
    prev = prev_chunk(cfg, 2, 9)
    lengths, delays = torch.tensor([9, 6]), torch.tensor([2, 4])
    ref, ref_lengths = resample(prev, 1, 2), torch.tensor([5, 3])  # frames 0, 2, .. of each remainder
    rtc = RTCRequest(prev, delays, lengths, prev_reference=ref, prev_reference_len=ref_lengths)
    both = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise, rtc=rtc)
    for i in range(2):
        one = obs.map(lambda x, i=i: x[i : i + 1])
        prev_i = prev[i : i + 1, : lengths[i]]
        rtc_i = RTCRequest(prev_i, int(delays[i]), prev_reference=resample(prev_i, 1, 2))
        alone = policy.sample_actions(one, noise=noise[i : i + 1], ref_noise=ref_noise[i : i + 1], rtc=rtc_i)
        for key in ("actions", "coarse_actions"):
            torch.testing.assert_close(both[key][i : i + 1], alone[key], atol=1e-5, rtol=1e-5)


def test_ear_and_head_guides_the_reference():
    cfg, policy, obs = build("acot")
    noise, ref_noise = fixed_noise(cfg, 2)
    prev = prev_chunk(cfg, 2, 8)
    prev_ref = resample(prev, cfg.head.shift, cfg.reference.shift)
    assert prev_ref.shape[1] == 4  # frames 0, 2, 4, 6 of the 8
    free = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    config = RTCConfig()  # reference="ear_and_head", the default
    out = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise,
                                rtc=RTCRequest(prev, 4, config=config, prev_reference=prev_ref))  # fmt: skip
    d_ref = steps_at_spacing(4, cfg.head.shift, cfg.reference.shift)  # frames 0..3 -> reference steps 0, 1
    gap = (out["coarse_actions"][:, :d_ref] - prev_ref[:, :d_ref]).abs().mean()
    gap_free = (free["coarse_actions"][:, :d_ref] - prev_ref[:, :d_ref]).abs().mean()
    assert d_ref == 2 and gap < 0.2 * gap_free
    with pytest.raises(ValueError, match="prev_reference"):
        policy.sample_actions(obs, noise=noise, ref_noise=ref_noise, rtc=RTCRequest(prev, 4, config=config))


def test_bad_rtc_inputs_are_named():
    cfg, policy, obs = build("pi05")
    for prev, delay, match in ((prev_chunk(cfg, 2, 11), 1, "prev_chunk has shape"),
                               (prev_chunk(cfg, 1, 5), 1, "prev_chunk has shape"),
                               (prev_chunk(cfg, 2, 5) * float("nan"), 1, "non-finite"),
                               (prev_chunk(cfg, 2, 5), -1, "delays")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            policy.sample_actions(obs, rtc=RTCRequest(prev, delay))
    bad_configs = {"schedule": "cosine", "reference": "ear", "max_guidance_weight": 0.0, "execution_horizon": 0}
    for key, value in bad_configs.items():
        with pytest.raises(ValueError, match=key):
            RTCConfig(**{key: value})


def test_prefix_weights_and_guidance_weight():
    torch.testing.assert_close(rtc_prefix_weights(2, 6, 8), torch.tensor([1, 1, 0.8, 0.6, 0.4, 0.2, 0, 0]))
    assert rtc_prefix_weights(2, 6, 8, "zeros").tolist() == [1, 1, 0, 0, 0, 0, 0, 0]
    assert rtc_prefix_weights(2, 6, 8, "ones").tolist() == [1, 1, 1, 1, 1, 1, 0, 0]
    assert rtc_guidance_weight(1.0, 7.0).item() == 7.0  # infinite at pure noise: the cap
    # t = 0.5: tau = 0.5, c = 1, 1/r^2 = 2
    assert rtc_guidance_weight(0.5, 10.0).item() == 2.0


def test_resample_interpolates_between_steps():
    chunk = torch.arange(5.0)[None, :, None]  # frames 0..4
    assert resample(chunk, 1, 2).flatten().tolist() == [0, 2, 4]
    assert resample(chunk, 2, 1).flatten().tolist() == [0, 0.5, 1, 1.5, 2, 2.5, 3, 3.5, 4]
    assert resample(chunk, 1, 2, offset=1).flatten().tolist() == [1, 3]


def test_lerobot_arguments_become_a_request():
    schedule = types.SimpleNamespace(value="EXP")  # LeRobot's RTCAttentionSchedule is a str Enum
    config = types.SimpleNamespace(enabled=True, execution_horizon=7, max_guidance_weight=4.0,
                                   prefix_attention_schedule=schedule)  # fmt: skip
    prev = torch.randn(6, 3)
    request = from_lerobot(prev, 2, None, config)
    assert request.prev_chunk.shape == (1, 6, 3) and request.delay == 2
    assert request.config == RTCConfig(execution_horizon=7, max_guidance_weight=4.0, schedule="exp")
    assert request.prev_reference.shape == (1, 3, 3)  # frames 0, 2, 4 of the 6: the reference's spacing
    assert from_lerobot(prev, 2, 5, config).config.execution_horizon == 5
    assert from_lerobot(None, 2, None, config) is None and from_lerobot(prev, 2, None, None) is None
    assert from_lerobot(prev, 2, None, types.SimpleNamespace(**{**vars(config), "enabled": False})) is None
    with pytest.raises(ValueError, match="inference_delay"):
        from_lerobot(prev, None, None, config)
