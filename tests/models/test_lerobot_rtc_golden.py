"""Golden test: our guided real-time chunking computes what LeRobot 0.6.1's RTC (policies/rtc, RTCProcessor) computes
in its pi05, on the same weights, observation, sampling noise, previous chunk, delay and RTC settings.

tests/fixtures/lerobot_pi05_rtc_tiny/ was written by `scripts/lerobot_golden.py --rtc` (lerobot 0.6.1 in a side
venv): LeRobot's PI05Policy read by its from_pretrained from lerobot_pi05_tiny/ (whose weights and inputs this test
loads), `sample_actions(..., inference_delay=, prev_chunk_left_over=, execution_horizon=)` for five cases (four
prefix schedules, delays 0 to 4, guidance caps 2 to 10, previous chunks shorter and narrower than the chunk, which
LeRobot zero-pads, horizons it caps at the remainder's length), `predict_action_chunk` for the first, that case's
per-step guidance weights, prefix weights, error and correction from its debug tracker, and get_prefix_weights on a
table of (delay, horizon, total, schedule).

The conventions are those of test_lerobot_golden.py: at 1e-5 under LeRobot's float64 time features and its Euler
times t = float32(1 - i/n) (`lerobot_time_features`, `lerobot_schedule`); our sampler as it is stays within the
measured KNOWN_GAP. LeRobot's time tau = 1 - t (tau=0 noise) is ours with t=1 noise; its guidance correction is the
weighted error itself (it marks x_t as requiring grad after the velocity is computed, so the vector-Jacobian
product is through x0 = x_t - t v with v constant): our jacobian="identity", the default.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import acot.models.acot
from acot.models.flow import rtc_guidance_weight, rtc_prefix_weights
from acot.models.rtc import RTCConfig, RTCRequest, guidance_target
from tests.models.golden import TOL, load_fixture, observation
from tests.models.test_lerobot_golden import FIXTURE, KNOWN_GAP, lerobot_time_features, policy_observation

RTC_FIXTURE = Path(__file__).parents[1] / "fixtures" / "lerobot_pi05_rtc_tiny"
__all__ = ["lerobot_time_features"]  # a pytest fixture this module uses


@pytest.fixture(scope="module")
def fixture():
    torch.set_num_threads(1)
    meta, golden, policy, _ = load_fixture(FIXTURE, "pi05")
    rtc_meta = json.loads((RTC_FIXTURE / "meta.json").read_text())
    assert rtc_meta["weights_and_inputs"] == "tests/fixtures/lerobot_pi05_tiny"
    return rtc_meta, load_file(str(RTC_FIXTURE / "golden.safetensors")), golden, policy


def lerobot_euler_times(num_steps: int) -> list[tuple[float, float]]:
    """LeRobot's euler_integrate times: t = 1.0 + i * dt in Python floats (the guidance sees this t; the model
    float32(t)), and x <- x + dt * v with dt = -1/n."""
    return [(1.0 + i * (-1.0 / num_steps), 1.0 / num_steps) for i in range(num_steps)]


@pytest.fixture
def lerobot_schedule(monkeypatch):
    monkeypatch.setattr(acot.models.acot, "euler_times", lerobot_euler_times)


def request(rtc: dict, case: str, **config) -> RTCRequest:
    c = rtc[0]["cases"][case]
    settings = dict(execution_horizon=c["horizon"], max_guidance_weight=c["max_weight"], schedule=c["schedule"].lower())
    return RTCRequest(rtc[1][f"{case}.prev_chunk"], c["delay"], config=RTCConfig(**settings | config))


def sample(policy, golden, rtc_request, obs=None):
    obs = observation(policy.cfg, golden) if obs is None else obs
    return policy.sample_actions(obs, noise=golden["sample_noise"], num_steps=10, rtc=rtc_request)["actions"]


CASES = ["linear", "exp", "zeros", "ones", "delay0"]


def test_prefix_weights_match_lerobot(fixture):
    meta, rtc, _, _ = fixture
    for i, (delay, horizon, total, schedule) in enumerate(meta["prefix_weight_table"]):
        ours = rtc_prefix_weights(delay, horizon, total, schedule.lower())
        torch.testing.assert_close(ours, rtc[f"prefix_weights.{i}"], rtol=0, atol=1e-7,
                                   msg=f"{schedule} delay {delay} horizon {horizon} total {total}")  # fmt: skip


def test_guidance_weights_and_correction_match_lerobot(fixture):
    meta, rtc, golden, _ = fixture
    case = meta["cases"]["linear"]
    for t, weight in zip(rtc["linear.steps.time"].tolist(), rtc["linear.steps.guidance_weight"], strict=True):
        assert rtc_guidance_weight(t, case["max_weight"]).item() == weight.item(), t
    # LeRobot's correction is its weighted error, step by step: the identity Jacobian.
    assert torch.equal(rtc["linear.steps.correction"], rtc["linear.steps.err"])
    prev = rtc["linear.prev_chunk"]
    _, weights = guidance_target(prev, None, case["delay"], case["horizon"], golden["sample_noise"].shape,
                                 "linear", "prev_chunk")  # fmt: skip
    for step in rtc["linear.steps.weights"]:  # "1 t 1", the same at every step
        torch.testing.assert_close(weights, step[:, :, 0].expand_as(weights), rtol=0, atol=0)


@pytest.mark.parametrize("case", CASES)
def test_rtc_chunk_matches_lerobot(fixture, case, lerobot_time_features, lerobot_schedule):
    _, rtc, golden, policy = fixture
    torch.testing.assert_close(sample(policy, golden, request(fixture, case)), rtc[f"{case}.actions"], **TOL)


def test_rtc_policy_entry_point_matches_lerobot(fixture, lerobot_time_features, lerobot_schedule):
    """PI05Policy.predict_action_chunk with the RTC arguments, on LeRobot's batch keys."""
    _, rtc, golden, policy = fixture
    obs = policy_observation(policy.cfg, golden)
    torch.testing.assert_close(sample(policy, golden, request(fixture, "linear"), obs), rtc["linear.policy_actions"],
                               **TOL)  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_our_sampler_as_it_is_stays_within_the_known_gap(fixture, case):
    _, rtc, golden, policy = fixture
    torch.testing.assert_close(sample(policy, golden, request(fixture, case)), rtc[f"{case}.actions"], **KNOWN_GAP)


def test_the_golden_tells_the_papers_jacobian_and_the_guidance_apart(fixture, lerobot_time_features, lerobot_schedule):
    """What the golden can catch: the paper's full vector-Jacobian product, or no guidance at all, miss it by far."""
    _, rtc, golden, policy = fixture
    want = rtc["linear.actions"]
    assert (sample(policy, golden, request(fixture, "linear", jacobian="model")) - want).abs().max() > 1e-3
    assert (sample(policy, golden, None) - want).abs().max() > 1e-2
