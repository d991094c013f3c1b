"""Dynamic batching: concurrent requests run as one sample_actions batch; each reply is the one it gets alone."""

import threading

import numpy as np
import pytest

from acot.policy import CheckpointPolicy
from acot.serving.client import PolicyClient, ServerError
from acot.serving.server import ServeConfig
from tests.serving.helpers import Running, frame

# The IAR's batched einsums round differently for a batch of 1 and of n (measured: at most 2.4e-7 on actions of
# order 1); everything else, the noise above all, is the request's own.
ROUNDING = 1e-5


def concurrently(port: int, payloads: list[dict], close_after_error: bool = False) -> list:
    """Connect one client per payload, then send them all at once; -> each reply, or the ServerError it raised."""
    clients = [PolicyClient("127.0.0.1", port, timeout=20) for _ in payloads]
    barrier, out = threading.Barrier(len(payloads)), [None] * len(payloads)

    def send(i):
        barrier.wait()
        try:
            out[i] = clients[i].infer(payloads[i])
        except ServerError as exc:
            out[i] = exc
            if close_after_error:
                clients[i].close()

    threads = [threading.Thread(target=send, args=(i,)) for i in range(len(payloads))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for c in clients:
        c.close()
    return out


def seeded_frames(policy, n: int) -> list[dict]:
    return [{**frame(policy, np.random.default_rng(i)), "seed": 100 + i} for i in range(n)]


def alone(local: CheckpointPolicy, f: dict) -> dict:
    return local.infer({k: v for k, v in f.items() if k != "seed"}, seed=f["seed"])


def assert_same(remote: dict, mine: dict, atol: float) -> None:
    for key in ("actions", "coarse_actions"):
        np.testing.assert_allclose(remote[key], mine[key], rtol=0, atol=atol)


def test_batched_replies_are_the_ones_each_request_gets_alone(checkpoint):
    local = CheckpointPolicy(checkpoint)
    frames = seeded_frames(local, 4)
    # A batch waits (here: up to a minute) until every open connection has a request in it.
    cfg = ServeConfig(host="127.0.0.1", port=0, max_batch=4, batch_wait_ms=60_000)
    with Running(CheckpointPolicy(checkpoint, seed=9), cfg) as running:
        replies = concurrently(running.port, frames)
        assert [r["server_timing"]["batch_size"] for r in replies] == [4] * 4
        for f, r in zip(frames, replies, strict=True):
            assert_same(r, alone(local, f), ROUNDING)
        # Batches of different sizes give each request the same reply too.
        again = concurrently(running.port, frames[1:3])
        assert [r["server_timing"]["batch_size"] for r in again] == [2, 2]
        for a, b in zip(again, replies[1:3], strict=True):
            assert_same(a, b, ROUNDING)
        # Alone through the server is bit for bit the in-process policy alone.
        with PolicyClient("127.0.0.1", running.port) as client:
            r = client.infer(frames[0])
        assert r["server_timing"]["batch_size"] == 1
        assert_same(r, alone(local, frames[0]), 0.0)


def test_without_batching_requests_run_one_at_a_time(checkpoint):
    local = CheckpointPolicy(checkpoint)
    frames = seeded_frames(local, 3)
    with Running(CheckpointPolicy(checkpoint), ServeConfig(host="127.0.0.1", port=0, max_batch=1)) as running:
        replies = concurrently(running.port, frames)
    assert [r["server_timing"]["batch_size"] for r in replies] == [1] * 3
    for f, r in zip(frames, replies, strict=True):
        assert_same(r, alone(local, f), 0.0)


def test_a_bad_frame_in_a_batch_fails_only_its_own_request(checkpoint):
    local = CheckpointPolicy(checkpoint)
    frames = seeded_frames(local, 4)
    frames[2] = {**frames[2], "observation.state": np.array([5.0], np.float32)}
    cfg = ServeConfig(host="127.0.0.1", port=0, max_batch=4, batch_wait_ms=60_000)
    with Running(CheckpointPolicy(checkpoint), cfg) as running:
        # The bad request is answered at once; its client then leaves, so the batch stops waiting for it.
        replies = concurrently(running.port, frames, close_after_error=True)
    assert isinstance(replies[2], ServerError) and "shape (4,)" in str(replies[2])
    for i in (0, 1, 3):
        assert replies[i]["server_timing"]["batch_size"] == 3
        assert_same(replies[i], alone(local, frames[i]), ROUNDING)


class Poisoned(CheckpointPolicy):
    """A policy whose model fails on any batch holding a state starting with 123 (a stand-in for a failure no
    check foresaw)."""

    def sample(self, batch):
        if any(p.state is not None and p.state[0] == 123 for p in batch):
            raise RuntimeError("poisoned sample")
        return super().sample(batch)


def test_a_failing_batch_runs_again_one_by_one_so_only_the_culprit_fails(checkpoint):
    local = CheckpointPolicy(checkpoint)
    frames = seeded_frames(local, 3)
    frames[1]["observation.state"] = np.array([123, 0, 0, 0], np.float32)
    cfg = ServeConfig(host="127.0.0.1", port=0, max_batch=3, batch_wait_ms=60_000)
    with Running(Poisoned(checkpoint), cfg) as running:
        replies = concurrently(running.port, frames)
        with PolicyClient("127.0.0.1", running.port) as client:  # and the server goes on serving
            assert client.infer(frames[0])["actions"].shape == (10, 4)
    assert isinstance(replies[1], ServerError)
    assert str(replies[1]) == "internal error during inference: RuntimeError: poisoned sample"
    for i in (0, 2):
        assert replies[i]["server_timing"]["batch_size"] == 1  # the retry, alone
        assert_same(replies[i], alone(local, frames[i]), 0.0)


def test_a_lone_client_never_waits_for_a_batch(checkpoint):
    """With one connection open there is nobody to wait for: a minute of --batch-wait-ms is never spent."""
    policy = CheckpointPolicy(checkpoint)
    cfg = ServeConfig(host="127.0.0.1", port=0, max_batch=8, batch_wait_ms=60_000)
    with Running(policy, cfg) as running, PolicyClient("127.0.0.1", running.port, timeout=20) as client:
        for _ in range(2):
            assert client.infer(frame(policy))["server_timing"]["batch_size"] == 1


def test_a_batch_stops_waiting_for_a_client_that_leaves(checkpoint):
    """A batch waits for every open connection; one that closes is no longer waited for."""
    policy = CheckpointPolicy(checkpoint)
    cfg = ServeConfig(host="127.0.0.1", port=0, max_batch=8, batch_wait_ms=60_000)
    with Running(policy, cfg) as running, PolicyClient("127.0.0.1", running.port, timeout=20) as client:
        idle = PolicyClient("127.0.0.1", running.port)
        threading.Timer(0.5, idle.close).start()
        assert client.infer(frame(policy))["server_timing"]["batch_size"] == 1


def test_batching_settings_are_checked():
    with pytest.raises(ValueError, match="max_batch must be at least 1"):
        ServeConfig(max_batch=0)
    with pytest.raises(ValueError, match="batch_wait_ms"):
        ServeConfig(batch_wait_ms=-1)
