"""AsyncChunkBroker against a fake slow policy that answers when the test lets it: the schedule (which step asks,
which step switches, which step of the new chunk runs) and what each request carries are exact."""

import threading

import numpy as np
import pytest

from acot.policy import AsyncChunkBroker


class SlowPolicy:
    """Chunk k (k = 1, 2, ...) is 100 k + step, one action dim. Every request after the first waits for `gate`."""

    metadata: dict = {}

    def __init__(self, horizon: int = 10):
        self.horizon, self.calls, self.gate = horizon, [], threading.Semaphore(0)
        self._called = threading.Condition()

    def requests(self, n: int) -> list[dict]:
        """The first n requests, once the background thread has made them."""
        with self._called:
            assert self._called.wait_for(lambda: len(self.calls) >= n, timeout=10)
        return self.calls[:n]

    def infer(self, frame: dict) -> dict:
        with self._called:
            self.calls.append(frame)
            self._called.notify_all()
        if len(self.calls) > 1:
            assert self.gate.acquire(timeout=10), "the test never let the policy answer"
        return {"actions": (100.0 * len(self.calls) + np.arange(self.horizon))[:, None]}


def run(broker, steps: int, start: int = 0) -> list[tuple[float, dict | None]]:
    out = []
    for i in range(start, start + steps):
        action, reply = broker.act({"step": i})
        out.append((float(action[0]), reply))
    return out


def test_requests_run_in_the_background_and_switch_after_the_measured_delay():
    policy = SlowPolicy()
    broker = AsyncChunkBroker(policy, replan=4, initial_delay=1)
    first = run(broker, 5)  # step 0 fetches chunk 1 synchronously; step 4 requests chunk 2
    assert [a for a, _ in first] == [100, 101, 102, 103, 104]
    assert first[0][1] is not None and all(r is None for _, r in first[1:])
    assert len(policy.requests(2)) == 2 and policy.calls[1]["step"] == 4
    np.testing.assert_array_equal(policy.calls[1]["prev_actions"][:, 0], 100 + np.arange(4, 10))
    assert policy.calls[1]["inference_delay"] == 1  # nothing measured yet: initial_delay
    assert [a for a, _ in run(broker, 2, 5)] == [105, 106]  # chunk 1 goes on while chunk 2 is computed
    policy.gate.release()
    broker.wait()
    (action, reply), (after, _) = run(broker, 2, 7)
    assert reply["rtc_delay"] == 3 and action == 203  # steps 4, 5, 6 ran from chunk 1: chunk 2 from its step 3
    assert after == 204 and policy.requests(3)[2]["step"] == 8  # chunk 2's step 4 (= replan) asks for chunk 3
    assert policy.calls[2]["inference_delay"] == 3  # the measured delay
    np.testing.assert_array_equal(policy.calls[2]["prev_actions"][:, 0], 200 + np.arange(4, 10))
    # Chunk 3 is late: chunk 2 runs out (steps 9..13 are its steps 5..9) and act waits for the reply.
    assert [a for a, _ in run(broker, 5, 9)] == [205, 206, 207, 208, 209]
    threading.Timer(0.2, policy.gate.release).start()
    ((action, reply),) = run(broker, 1, 14)
    assert action == 306 and reply["rtc_delay"] == 6 and list(broker.delays) == [3, 6]
    assert policy.requests(4)[3]["step"] == 14  # chunk 3 is at its step 6 >= replan: chunk 4 is asked for at once
    policy.gate.release()
    broker.close()


def test_naive_async_sends_no_previous_chunk():
    policy = SlowPolicy()
    broker = AsyncChunkBroker(policy, replan=3, rtc=False)
    run(broker, 4)
    policy.requests(2)
    policy.gate.release()
    broker.wait()
    (action, reply), *_ = run(broker, 1, 4)
    assert "prev_actions" not in policy.calls[1] and "inference_delay" not in policy.calls[1]
    assert reply["rtc_delay"] == 1 and action == 201
    broker.close()


def test_simulated_delay_switches_that_many_steps_later():
    policy = SlowPolicy()
    for _ in range(5):
        policy.gate.release()  # answers at once: the delay is simulated
    broker = AsyncChunkBroker(policy, replan=5, simulated_delay=2, initial_delay=2)
    actions = [a for a, _ in run(broker, 12)]
    # requests at steps 5 (chunk 2, switch at step 7 to its step 2) and 10 (chunk 3, from chunk 2's step 5)
    assert actions == [100, 101, 102, 103, 104, 105, 106, 202, 203, 204, 205, 206]
    assert [c["step"] for c in policy.calls] == [0, 5, 10] and policy.calls[2]["inference_delay"] == 2
    broker.reset()
    assert [a for a, _ in run(broker, 1)] == [400]


def test_bad_settings_are_refused():
    for kwargs in ({"replan": 0}, {"replan": 3, "initial_delay": -1}, {"replan": 3, "simulated_delay": -2}):
        with pytest.raises(ValueError, match="AsyncChunkBroker"):
            AsyncChunkBroker(SlowPolicy(), **kwargs)
