"""The websocket policy server with real clients: round trips, bad input, concurrency, API keys, /healthz."""

import asyncio
import http.client
import threading

import msgpack
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus

from acot.cli import main
from acot.data.dataset import DataConfig
from acot.policy import CheckpointPolicy
from acot.serving.client import PolicyClient, ServerError
from acot.serving.server import PolicyServer, ServeConfig
from acot.serving.wire import WireError, packb, unpackb
from acot.training.checkpoint import latest_checkpoint
from acot.training.train import TrainConfig, train
from tests.data.helpers import write_dataset


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=12)
    main(["stats", "--root", str(root)])
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(data=DataConfig(root=str(root)), out_dir=str(out), steps=1, batch_size=2, save_every=1,
                      device="cpu", tensorboard=False)  # fmt: skip
    train(cfg, progress=False)
    return latest_checkpoint(out)


class Running:
    """A server on a free port in a background thread with its own event loop."""

    def __init__(self, policy, cfg: ServeConfig):
        self.server = PolicyServer(policy, cfg)
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._ready.wait(30), "server did not start"
        self.port = self.server.port

    def _run(self):
        asyncio.set_event_loop(self._loop)

        async def main():
            self._stop = asyncio.Event()
            ready = asyncio.Event()
            task = asyncio.create_task(self.server.serve(ready, self._stop))
            await ready.wait()
            self._ready.set()
            await task

        self._loop.run_until_complete(main())

    def close(self):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


def frame(policy, rng=None):
    rng = rng or np.random.default_rng(0)
    out = {k: rng.integers(0, 255, (24, 30, 3), dtype=np.uint8) for k in policy.spec["cameras"].values()}
    out["observation.state"] = rng.normal(size=4).astype(np.float32)
    out["prompt"] = "reach goal 1"
    return out


@pytest.fixture(scope="module")
def served(checkpoint):
    policy = CheckpointPolicy(checkpoint, seed=0)
    running = Running(policy, ServeConfig(host="127.0.0.1", port=0, max_frame_mb=0.1))
    yield policy, running
    running.close()


def test_round_trip_matches_the_in_process_policy(checkpoint):
    local = CheckpointPolicy(checkpoint, seed=5)
    running = Running(CheckpointPolicy(checkpoint, seed=5), ServeConfig(host="127.0.0.1", port=0))
    try:
        with PolicyClient("127.0.0.1", running.port) as client:
            assert client.metadata["frame_keys"] == local.metadata["frame_keys"]
            assert client.metadata["protocol"] == "openpi-websocket-msgpack"
            for seed in range(2):
                f = frame(local, np.random.default_rng(seed))
                remote, mine = client.infer(f), local.infer(f)
                np.testing.assert_array_equal(remote["actions"], mine["actions"])
                np.testing.assert_array_equal(remote["coarse_actions"], mine["coarse_actions"])
                assert remote["server_timing"]["infer_ms"] > 0
    finally:
        running.close()


def test_bad_input_gets_an_error_and_the_server_keeps_serving(served):
    policy, running = served
    good = frame(policy)
    cam = policy.spec["cameras"][policy.cfg.image_keys[0]]
    bad = {
        "missing key": ({k: v for k, v in good.items() if k != "observation.state"}, "observation.state"),
        "wrong shape": ({**good, cam: np.zeros((24, 30), np.uint8)}, "uint8 \\(h, w, 3\\)"),
        "wrong dtype": ({**good, cam: np.zeros((24, 30, 3), np.float32)}, "uint8"),
        "NaN": ({**good, "observation.state": np.array([0, np.nan, 0, 0], np.float32)}, "NaN"),
        "not a map": ([1, 2, 3], "must be a map"),
        "prompt type": ({**good, "prompt": 7}, "prompt must be a string"),
    }
    with PolicyClient("127.0.0.1", running.port) as client:
        for name, (payload, message) in bad.items():
            with pytest.raises(ServerError, match=message):
                client.infer(payload)
            assert client.infer(good)["actions"].shape == (10, 4), f"server stopped answering after {name}"
        for raw, message in [(b"\xc1\xc1 not msgpack", "not a msgpack frame"), ("hello", "text frame"),
                             (b"\x00" * 200_000, "exceeds the server limit")]:  # fmt: skip
            with pytest.raises(ServerError, match=message):
                client.send_raw(raw)
            assert client.infer(good)["actions"].shape == (10, 4)


def test_concurrent_clients_are_all_served(served):
    policy, running = served
    errors, shapes = [], []

    def worker(i):
        try:
            with PolicyClient("127.0.0.1", running.port) as client:
                for j in range(3):
                    reply = client.infer(frame(policy, np.random.default_rng(10 * i + j)))
                    shapes.append(reply["actions"].shape)
                    assert np.isfinite(reply["actions"]).all()
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(repr(exc))

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors and shapes == [(10, 4)] * 12


def test_api_key_and_healthz(checkpoint):
    policy = CheckpointPolicy(checkpoint)
    running = Running(policy, ServeConfig(host="127.0.0.1", port=0, api_key="s3cret"))
    try:
        with pytest.raises(InvalidStatus) as info:
            PolicyClient("127.0.0.1", running.port)
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            PolicyClient("127.0.0.1", running.port, api_key="wrong")
        with PolicyClient.from_url(f"ws://127.0.0.1:{running.port}?api_key=s3cret") as client:
            assert client.infer(frame(policy))["actions"].shape == (10, 4)
        conn = http.client.HTTPConnection("127.0.0.1", running.port, timeout=10)
        conn.request("GET", "/healthz")
        assert conn.getresponse().status == 200
    finally:
        running.close()


def test_openpi_style_client_keys_are_repacked(checkpoint):
    policy = CheckpointPolicy(checkpoint)
    cams = list(policy.spec["cameras"].values())
    repack = {"observation/image": cams[0], "observation/wrist_image": cams[1]}
    repack["observation/state"] = "observation.state"
    running = Running(policy, ServeConfig(host="127.0.0.1", port=0, repack=repack))
    try:
        f = frame(policy)
        openpi = {"observation/image": f[cams[0]], "observation/wrist_image": f[cams[1]],
                  "observation/state": f["observation.state"], "prompt": f["prompt"]}  # fmt: skip
        with PolicyClient("127.0.0.1", running.port) as client:
            assert client.infer(openpi)["actions"].shape == (10, 4)
    finally:
        running.close()


def test_wire_format_is_openpis():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    # What openpi's msgpack_numpy puts on the wire for an array and a numpy scalar.
    theirs = msgpack.packb({"a": {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": "<f4", b"shape": [2, 3]},
                            "s": {b"__npgeneric__": True, b"data": 3, b"dtype": "<i8"}}, use_bin_type=True)  # fmt: skip
    out = unpackb(theirs)
    np.testing.assert_array_equal(out["a"], arr)
    assert out["s"] == np.int64(3) and out["s"].dtype == np.int64
    np.testing.assert_array_equal(unpackb(packb({"a": arr}))["a"], arr)
    with pytest.raises(WireError, match="malformed array"):
        unpackb(msgpack.packb({b"__ndarray__": True, b"data": b"123", b"dtype": "<f4", b"shape": [2]}))
    with pytest.raises(WireError, match="not accepted"):
        unpackb(msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}))
