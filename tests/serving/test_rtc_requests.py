"""Real-time chunking fields in `acot serve` requests: a request with prev_actions + inference_delay gets the guided
chunk the in-process policy computes, bad fields get a text reply naming them, and batches that mix guided and
plain requests give each the chunk it gets alone."""

import numpy as np
import pytest

from acot.policy import CheckpointPolicy
from acot.serving.client import PolicyClient, ServerError
from acot.serving.server import ServeConfig
from tests.serving.helpers import Running, frame


@pytest.fixture(scope="module")
def served(checkpoint):
    policy = CheckpointPolicy(checkpoint, seed=0)
    running = Running(policy, ServeConfig(host="127.0.0.1", port=0))
    yield policy, running
    running.close()


def guided(policy, seed: int = 0, steps: int = 7, delay: int = 3) -> dict:
    rng = np.random.default_rng(100 + seed)
    prev = rng.normal(size=(steps, policy.metadata["action_dim"])).astype(np.float32)
    return {**frame(policy, np.random.default_rng(seed)), "prev_actions": prev, "inference_delay": delay, "seed": 7}


def test_a_guided_request_gets_the_in_process_guided_chunk(served, checkpoint):
    policy, running = served
    local = CheckpointPolicy(checkpoint)
    request = guided(policy)
    with PolicyClient("127.0.0.1", running.port) as client:
        remote = client.infer(request)
        plain = client.infer({k: v for k, v in request.items() if k not in ("prev_actions", "inference_delay")})
    mine = local.infer({k: v for k, v in request.items() if k != "seed"}, seed=7)
    np.testing.assert_array_equal(remote["actions"], mine["actions"])
    # The guidance pulls the first inference_delay steps onto prev_actions, in the reply's action space.
    prev = request["prev_actions"][:3]
    assert np.abs(remote["actions"][:3] - prev).mean() < 0.5 * np.abs(plain["actions"][:3] - prev).mean()


def test_bad_rtc_fields_get_a_text_reply_naming_them(served):
    policy, running = served
    good = guided(policy)
    adim = policy.metadata["action_dim"]
    bad = {
        "prev alone": ({k: v for k, v in good.items() if k != "inference_delay"}, "'prev_actions' needs"),
        "delay alone": ({k: v for k, v in good.items() if k != "prev_actions"}, "'inference_delay' needs"),
        "width": ({**good, "prev_actions": np.zeros((5, adim + 1))}, "'prev_actions' must be"),
        "too long": ({**good, "prev_actions": np.zeros((11, adim))}, "'prev_actions' must be"),
        "empty": ({**good, "prev_actions": np.zeros((0, adim))}, "'prev_actions' must be"),
        "1-d": ({**good, "prev_actions": np.zeros(adim)}, "'prev_actions' must be"),
        "ragged": ({**good, "prev_actions": [[0.0] * adim, [0.0]]}, "'prev_actions' must be"),
        "string": ({**good, "prev_actions": "abc"}, "'prev_actions' must be"),
        "NaN": ({**good, "prev_actions": np.full((5, adim), np.nan)}, "NaN"),
        "delay range": ({**good, "inference_delay": 8}, "'inference_delay' must be an integer in \\[0, 7\\]"),
        "delay negative": ({**good, "inference_delay": -1}, "'inference_delay' must be"),
        "delay bool": ({**good, "inference_delay": True}, "'inference_delay' must be"),
        "delay float": ({**good, "inference_delay": 2.0}, "'inference_delay' must be"),
    }
    with PolicyClient("127.0.0.1", running.port) as client:
        for name, (payload, message) in bad.items():
            with pytest.raises(ValueError, match=message):  # refused by the checks of acot.serving.frames
                running.server.frames(payload)
            with pytest.raises(ServerError, match=message):
                client.infer(payload)
            assert client.infer(good)["actions"].shape == (10, adim), f"server stopped answering after {name}"
        lists = {**good, "prev_actions": good["prev_actions"].astype(float).tolist()}  # msgpack lists work too
        np.testing.assert_allclose(client.infer(lists)["actions"], client.infer(good)["actions"], atol=1e-6)


def test_mixed_batches_give_each_request_its_own_chunk(checkpoint):
    policy = CheckpointPolicy(checkpoint)
    plain = [frame(policy, np.random.default_rng(s)) for s in (1, 2)]
    rtc = [{k: v for k, v in guided(policy, s, steps=4 + s, delay=s).items() if k != "seed"} for s in (3, 4)]
    mixed = policy.infer_batch([plain[0], rtc[0], plain[1], rtc[1]], seeds=[11, 12, 13, 14])
    plain_only = policy.infer_batch(plain, seeds=[11, 13])
    for got, want in zip((mixed[0], mixed[2]), plain_only, strict=True):  # the plain group is the plain batch
        np.testing.assert_array_equal(got["actions"], want["actions"])
    for got, f, seed in zip((mixed[1], mixed[3]), rtc, (12, 14), strict=True):
        np.testing.assert_allclose(got["actions"], policy.infer(f, seed=seed)["actions"], atol=1e-5, rtol=1e-5)
