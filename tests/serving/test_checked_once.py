"""A served frame is checked once: by the policy's Validate step (acot.data.steps) and its real-time chunking
step, called from the server before any work is spent on it, and not again when the policy prepares it."""

import traceback

import numpy as np
import pytest

from acot.data.steps import Validate
from acot.policy import CheckpointPolicy, RTCFields
from acot.serving.client import PolicyClient, ServerError
from acot.serving.server import ServeConfig
from tests.serving.helpers import Running, frame


@pytest.fixture
def counted(monkeypatch) -> dict[str, int]:
    calls = {"validate": 0, "rtc": 0}
    validate, rtc = Validate.__call__, RTCFields.__call__

    def count_validate(self, f):
        calls["validate"] += 1
        return validate(self, f)

    def count_rtc(self, f):
        calls["rtc"] += 1
        return rtc(self, f)

    monkeypatch.setattr(Validate, "__call__", count_validate)
    monkeypatch.setattr(RTCFields, "__call__", count_rtc)
    return calls


def test_a_served_frame_is_checked_once(checkpoint, counted):
    policy = CheckpointPolicy(checkpoint, seed=0)
    request = {**frame(policy), "prev_actions": np.zeros((6, 4), np.float32), "inference_delay": 2}
    with Running(policy, ServeConfig(host="127.0.0.1", port=0)) as running:
        with PolicyClient("127.0.0.1", running.port) as client:
            assert client.infer(request)["actions"].shape == (10, 4)
            assert counted == {"validate": 1, "rtc": 1}
            with pytest.raises(ServerError, match="bad request: prompt must be a string"):
                client.infer({**request, "prompt": 3})
            assert counted == {"validate": 2, "rtc": 1}  # refused by Validate: nothing more runs
    policy.infer(request)  # in process: the same one check
    assert counted == {"validate": 3, "rtc": 2}


def test_the_servers_refusal_comes_from_the_validate_step(checkpoint):
    policy = CheckpointPolicy(checkpoint)
    with Running(policy, ServeConfig(host="127.0.0.1", port=0)) as running:
        bad = {**frame(policy), "observation.state": np.zeros(5, np.float32)}
        with pytest.raises(ValueError, match=r"shape \(4,\)") as info:
            running.server.frames(bad)
    origin = traceback.extract_tb(info.value.__traceback__)[-1]
    assert origin.filename.endswith("acot/data/steps.py") and origin.name == "state"
