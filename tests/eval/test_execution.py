"""Delayed execution in rollouts (acot.eval.execution): the hold-still action, the step-limit accounting, the
switching schedules of sync, naive and rtc, and the action-jump metric; on a scripted environment whose every
executed action is logged."""

import json

import numpy as np
import pytest

from acot.eval.execution import action_jumps, pooled_jumps
from acot.eval.rollout import EPISODE_KEYS, EvalConfig, episode_keys, evaluate_cached, run_episode
from acot.sim.metaworld import MetaWorldEnv


class LoggedEnv:
    """Meta-World's interface without a simulator: the frame says the step; every executed action is logged."""

    task, prompt, cameras, step_limit = "reach-v3", "reach", (), 200
    hold_action = staticmethod(MetaWorldEnv.hold_action)

    def __init__(self, succeed_at: int | None = None):
        self.succeed_at, self.log, self.elapsed = succeed_at, [], 0

    def reset(self, episode: int) -> dict:
        self.log, self.elapsed = [], 0
        return {"t": 0, "prompt": self.prompt}

    def step(self, action):
        self.log.append(np.asarray(action, dtype=np.float64).copy())
        self.elapsed += 1
        return {"t": self.elapsed, "prompt": self.prompt}, self.elapsed == self.succeed_at


class Chunks:
    """Chunk k (from 1) is 10 steps of [100 k + i, 0, 0, 0.5]; each request's frame step and RTC fields kept."""

    metadata: dict = {}

    def __init__(self):
        self.requests = []

    def infer(self, frame: dict) -> dict:
        self.requests.append({k: v for k, v in frame.items() if k != "prompt"})
        k = len(self.requests)
        actions = np.zeros((10, 4), np.float32)
        actions[:, 0], actions[:, 3] = 100 * k + np.arange(10), 0.5
        return {"actions": actions}


def episode(execution: str, delay: int, max_steps: int = 20, succeed_at: int | None = None):
    env, policy = LoggedEnv(succeed_at), Chunks()
    cfg = EvalConfig(tasks=("reach-v3",), max_steps=max_steps, execution=execution, delay=delay, videos=0)
    result = run_episode(env, policy, 0, cfg, record=False)
    return result, [a[0] if a[0] else ("hold", a[3]) for a in env.log], policy.requests


def test_hold_still_is_a_zero_hand_delta_with_the_gripper_command_kept():
    np.testing.assert_array_equal(MetaWorldEnv.hold_action(None), [0, 0, 0, -1])  # reset's open command
    np.testing.assert_array_equal(MetaWorldEnv.hold_action(np.array([0.3, -0.2, 0.1, 0.75])), [0, 0, 0, 0.75])
    np.testing.assert_array_equal(MetaWorldEnv.hold_action(np.array([1, 1, 1, 3.0])), [0, 0, 0, 1])  # env clips
    assert MetaWorldEnv.hold_action(None).dtype == np.float32


def test_sync_holds_still_for_the_delay_at_every_request_within_the_step_limit():
    result, log, requests = episode("sync", 2)
    chunk = lambda k: [100 * k + i for i in range(5)]  # noqa: E731
    held = [("hold", 0.5)] * 2  # the gripper command of the last executed action kept
    # 20 steps: the held ones count against the limit, so chunk 3 runs 4 of its 5 steps.
    assert log == [("hold", -1.0)] * 2 + chunk(1) + held + chunk(2) + held + chunk(3)[:4]
    assert result["length"] == 20 and result["held"] == 6 and not result["success"]
    assert [r["t"] for r in requests] == [0, 7, 14]  # each chunk made from the frame before its holds
    assert all("prev_actions" not in r for r in requests)
    # The delay-free run executes the same chunks back to back.
    result, log, requests = episode("sync", 0)
    assert log == chunk(1) + chunk(2) + chunk(3) + chunk(4) and result["held"] == 0 and len(requests) == 4


def test_an_episode_ends_on_success_or_the_limit_even_while_holding():
    result, log, _ = episode("sync", 3, succeed_at=10)  # step 10 ends the second request's second held step
    assert result["success"] and result["length"] == 10 and log[-3:] == [104, ("hold", 0.5), ("hold", 0.5)]
    result, log, _ = episode("naive", 4, max_steps=3)  # the first chunk never arrives
    assert result["length"] == 3 and result["held"] == 3 and log == [("hold", -1.0)] * 3
    assert result["jumps"] == {"switch_sum": 0.0, "switch_n": 0, "within_sum": 0.0, "within_n": 0}


def test_naive_keeps_executing_the_old_chunk_and_switches_at_the_delay():
    result, log, requests = episode("naive", 2)
    # Held while the first chunk is computed, then chunk 1's steps 0-6 (asked for chunk 2 at its step 5, from the
    # frame of step 7), chunk 2 from its step 2 (asked for chunk 3 at its step 5, the frame of step 12), ...
    after = [202, 203, 204, 205, 206, 302, 303, 304, 305, 306, 402]
    assert log == [("hold", -1.0)] * 2 + [100 + i for i in range(7)] + after
    assert [r["t"] for r in requests] == [0, 7, 12, 17] and result["held"] == 2
    assert all("prev_actions" not in r for r in requests)
    # rtc: the same schedule, each request carrying the old chunk's remainder from its own step and the delay.
    result, log_rtc, requests = episode("rtc", 2)
    assert log_rtc == log and [r["t"] for r in requests] == [0, 7, 12, 17]
    np.testing.assert_array_equal(requests[1]["prev_actions"][:, 0], 100 + np.arange(5, 10))
    assert [r.get("inference_delay") for r in requests] == [None, 2, 2, 2]


def test_naive_at_delay_zero_is_sync_and_rtc_at_delay_zero_is_guided():
    sync, naive, rtc = (episode(m, 0) for m in ("sync", "naive", "rtc"))
    assert sync[1] == naive[1] == rtc[1]  # this policy ignores the guidance: the schedule is the same
    assert [r["t"] for r in sync[2]] == [r["t"] for r in naive[2]] == [0, 5, 10, 15]
    assert [r.get("inference_delay") for r in rtc[2]] == [None, 0, 0, 0]
    np.testing.assert_array_equal(rtc[2][1]["prev_actions"][:, 0], 100 + np.arange(5, 10))


def test_the_jump_metric_on_a_hand_made_sequence():
    actions = np.array([[0, 0], [1, 0], [1, 2], [3, 2]], dtype=np.float64)
    got = action_jumps(actions, np.array([False, False, True, False]))
    assert got == {"switch_sum": 1.0, "switch_n": 1, "within_sum": 1.5, "within_n": 2}
    other = {"switch_sum": 3.0, "switch_n": 1, "within_sum": 0.5, "within_n": 2}
    pooled = pooled_jumps([got, other])
    assert pooled["switch"] == 2.0 and pooled["within"] == 0.5 and pooled["ratio"] == 4.0  # not a mean of ratios
    assert np.isnan(pooled_jumps([action_jumps(np.zeros((0, 4)), np.zeros(0, bool))])["switch"])
    with pytest.raises(ValueError, match="switches"):
        action_jumps(actions, np.array([True]))


def test_rollout_jumps_skip_held_steps():
    result, _, _ = episode("sync", 2)
    # Policy actions 100..104, 200..204, 300..303: switches 104 -> 200 and 204 -> 300 (the holds between left
    # out); the x dim moves 1 within chunks; means over the 4 action dims.
    assert result["jumps"] == {"switch_sum": 2 * 96 / 4, "switch_n": 2, "within_sum": 11 * 1 / 4, "within_n": 11}
    result, _, _ = episode("naive", 2)
    assert result["jumps"]["switch_n"] == 3 and result["jumps"]["switch_sum"] == (96 + 96 + 96) / 4


def test_a_chunk_too_short_for_the_delay_is_an_error():
    class Short(Chunks):
        def infer(self, frame):
            return {"actions": super().infer(frame)["actions"][:6]}

    cfg = EvalConfig(tasks=("reach-v3",), max_steps=20, execution="naive", delay=2, videos=0)
    with pytest.raises(ValueError, match="needs chunks of at least 7 steps; the policy returned 6"):
        run_episode(LoggedEnv(), Short(), 0, cfg, record=False)


def test_bad_execution_settings_are_refused():
    for kwargs, problem in (({"execution": "async"}, "execution 'async'"), ({"delay": -1}, "delay -1"),
                            ({"rtc_reference": "head_only"}, "with execution 'rtc' only"),
                            ({"execution": "rtc", "rtc_reference": "both"}, "rtc_reference 'both'")):  # fmt: skip
        with pytest.raises(ValueError, match=problem):
            EvalConfig(tasks=("reach-v3",), **kwargs)


def test_default_execution_keys_as_before_and_saved_results_stay_valid(tmp_path):
    plain = EvalConfig(tasks=("reach-v3",), episodes=2)
    assert episode_keys(plain) == EPISODE_KEYS
    delayed = EvalConfig(tasks=("reach-v3",), episodes=2, execution="rtc", delay=2)
    assert episode_keys(delayed)[-3:] == ("execution", "delay", "rtc_reference")
    # Results saved before the execution keys existed are results of sync execution without delay.
    from dataclasses import asdict

    saved = {k: v for k, v in json.loads(json.dumps(asdict(plain))).items() if k not in ("execution", "delay",
                                                                                          "rtc_reference")}  # fmt: skip
    (tmp_path / "results.json").write_text(json.dumps({"config": saved, "summary": {}, "episodes": []}))
    assert evaluate_cached("unused", plain, tmp_path)["config"] == saved
    with pytest.raises(ValueError, match=r"other \['execution', 'delay'\] \(\['sync', 0\] vs \['rtc', 2\]\)"):
        evaluate_cached("unused", delayed, tmp_path)


def test_the_hold_action_keeps_a_real_meta_world_arm_still():
    env = MetaWorldEnv("reach-v3", "eval", render=False)
    try:
        env.reset(0)
        for _ in range(10):  # move, then close the gripper
            env.step(np.array([1.0, 0.0, 0.5, 1.0]))
        target = env.env.data.mocap_pos.copy()
        states = [env.step(env.hold_action(np.array([1.0, 0.0, 0.5, 1.0])))[0]["observation.state"] for _ in range(30)]
        # The hand's mocap target does not move; the hand (which lags it by a few cm after fast motion) settles
        # onto it and stops; the closing gripper closes on and settles.
        np.testing.assert_array_equal(env.env.data.mocap_pos, target)
        assert np.abs(states[-1][:3] - states[-6][:3]).max() < 3e-3 and np.linalg.norm(states[-1][:3] - target) < 0.02
        grips = [s[3] for s in states]
        assert grips[-1] < grips[0] - 0.1 and np.ptp(grips[-10:]) < 1e-3
        moved = env.step(np.array([1.0, 0.0, 0.0, 1.0]))[0]["observation.state"]  # a real command moves both
        assert np.abs(env.env.data.mocap_pos - target).max() > 5e-3 and np.abs(moved - states[-1]).max() > 5e-4
    finally:
        env.close()


def test_the_rtc_reference_reaches_the_policy_in_every_process(monkeypatch):
    from acot.eval import rollout
    from acot.models.rtc import RTCConfig
    from acot.policy import CheckpointPolicy

    made = []
    monkeypatch.setattr(rollout, "_WORKER", {})
    monkeypatch.setattr(CheckpointPolicy, "__init__", lambda self, path, rtc=None: made.append((path, rtc)))
    rollout._init_worker("ckpt", 1, False, "head_only")  # what each worker process runs first
    rollout.make_policy("ckpt")
    assert made == [("ckpt", RTCConfig(reference="head_only")), ("ckpt", None)]
    with pytest.raises(ValueError, match="the policy server at ws://h:1 guides as its `acot serve --rtc-reference`"):
        rollout.make_policy("ws://h:1", rtc_reference="head_only")

    class Guided(Chunks):
        rtc = RTCConfig(reference="ear_and_head")

    cfg = EvalConfig(tasks=("reach-v3",), episodes=1, execution="rtc", delay=2, rtc_reference="head_only", videos=0)
    with pytest.raises(ValueError, match="rtc_reference 'head_only', but the policy given guides 'ear_and_head'"):
        rollout.evaluate(Guided(), cfg, None, progress=False)
