"""The websocket policy server with real clients: round trips, bad input, concurrency, API keys, /healthz."""

import http.client
import logging
import threading

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus

from acot.policy import CheckpointPolicy
from acot.serving.client import PolicyClient, ServerError
from acot.serving.server import PolicyServer, ServeConfig
from acot.serving.wire import WireError, packb, unpackb
from tests.serving.helpers import Running, frame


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
        for path in ("/healthz", "/healthz?x=1"):  # a load balancer's probe may add a query string
            conn = http.client.HTTPConnection("127.0.0.1", running.port, timeout=10)
            conn.request("GET", path)
            assert conn.getresponse().status == 200, path
        conn = http.client.HTTPConnection("127.0.0.1", running.port, timeout=10)
        conn.request("GET", "/other?healthz")
        assert conn.getresponse().status == 401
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
            # The metadata and the errors speak the client's names, not the checkpoint's.
            assert client.metadata["frame_keys"] == ["observation/image", "observation/wrist_image",
                                                     "observation/state", "prompt"]  # fmt: skip
            no_state = {k: v for k, v in openpi.items() if k != "observation/state"}
            with pytest.raises(ServerError, match=r"lacks \['observation/state'\]") as info:
                client.infer(no_state)
            assert "observation.state" not in str(info.value)
            with pytest.raises(ServerError, match=r"'observation/state' must be .* shape \(4,\)"):
                client.infer({**openpi, "observation/state": np.zeros(3, np.float32)})
            with pytest.raises(ServerError, match=r"'observation/image' must be uint8"):
                client.infer({**openpi, "observation/image": np.zeros((4, 4), np.uint8)})
            # Both names of one field: which one would the model see? Neither; the client is told.
            for both in ({**openpi, cams[0]: f[cams[0]]}, {**openpi, "observation.state": f["observation.state"]}):
                with pytest.raises(ServerError, match="bad request: request carries both"):
                    client.infer(both)
            assert client.infer(openpi)["actions"].shape == (10, 4)
    finally:
        running.close()


def test_repack_names_must_fit_the_policy(checkpoint):
    policy = CheckpointPolicy(checkpoint)
    with pytest.raises(ValueError, match="does not read"):
        PolicyServer(policy, ServeConfig(repack={"observation/image": "observation.images.frnt"}))
    cam = policy.spec["cameras"]["base_0_rgb"]
    with pytest.raises(ValueError, match="maps both"):
        PolicyServer(policy, ServeConfig(repack={"a": cam, "b": cam}))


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


def _npscalar(data, dtype: str) -> dict:
    return {b"__npgeneric__": True, b"data": data, b"dtype": dtype}


def _ndarray(shape, dtype: str = "<f4", data: bytes = b"") -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def test_holes_a_client_and_a_fuzzer_found_are_bad_requests(served):
    """Each of these once escaped as an OverflowError (connection closed with 1011), an internal error, or was
    silently accepted (a (1,) state broadcast over four dims, a datetime state, a 15 MB prompt tokenized)."""
    policy, running = served
    good = frame(policy)
    cam = policy.spec["cameras"]["base_0_rgb"]
    state = "observation.state"
    cases = {
        "int8 scalar out of range": ({**good, "extra": _npscalar(1000, "|i1")}, "1000 does not fit dtype int8"),
        "uint scalar below zero": ({**good, state: _npscalar(-1, "<u2")}, "does not fit dtype uint16"),
        "int64 scalar too big": ({**good, "extra": _npscalar(2**64 - 1, "<i8")}, "does not fit dtype int64"),
        "float16 overflow": ({**good, "extra": _npscalar(1e10, "<f2")}, "does not fit dtype float16"),
        "shape holding inf": ({**good, state: _ndarray([float("inf")])}, "shape must be a list of non-negative"),
        "negative shape": ({**good, state: _ndarray([-1], data=b"\0" * 16)}, "non-negative integers"),
        "shape of floats": ({**good, state: _ndarray([4.0], data=b"\0" * 16)}, "non-negative integers"),
        "dtype None": ({**good, state: {**_ndarray([4], data=b"\0" * 16), b"dtype": None}}, "dtype string"),
        "state of one value": ({**good, state: np.array([5.0], np.float32)}, r"shape \(4,\)"),
        "state of five values": ({**good, state: np.zeros(5, np.float32)}, r"shape \(4,\)"),
        "datetime state": ({**good, state: np.zeros(4, "datetime64[s]")}, r"integer or float\), got datetime64"),
        "string state": ({**good, state: np.array(list("abcd"))}, "integer or float"),
        "bool list state": ({**good, state: [True, False, True, 1]}, "must be a numeric vector"),
        "2-D state": ({**good, state: np.zeros((1, 4), np.float32)}, r"shape \(4,\)"),
        "long prompt": ({**good, "prompt": "x" * 50_000}, "50000 characters exceeds the server's limit of 2000"),
        "0x0 image": ({**good, cam: np.zeros((0, 0, 3), np.uint8)}, r"h, w > 0, got uint8 \(0, 0, 3\)"),
        "0xW image": ({**good, cam: np.zeros((0, 30, 3), np.uint8)}, r"h, w > 0, got uint8 \(0, 30, 3\)"),
        "Hx0 image": ({**good, cam: np.zeros((24, 0, 3), np.uint8)}, "h, w > 0"),
        "seed not an integer": ({**good, "seed": 1.5}, "'seed' must be an integer"),
        "negative seed": ({**good, "seed": -3}, "'seed' must be an integer"),
        "integer keys": ({**good, 7: 1}, "request keys must be strings"),
    }
    with PolicyClient("127.0.0.1", running.port) as client:
        for name, (payload, message) in cases.items():
            with pytest.raises(ServerError, match=f"^bad request: .*{message}"):
                client.send_raw(packb(payload))
            assert client.infer(good)["actions"].shape == (10, 4), f"server stopped answering after {name}"
        # What stays valid: an integer state, a list state, a seed, byte keys (other msgpack encoders).
        for ok in ({**good, state: np.arange(4, dtype=np.int16)}, {**good, state: [0.1, 0.2, 0.3, 0.4]},
                   {**good, "seed": np.uint32(7)}, {k.encode(): v for k, v in good.items()}):  # fmt: skip
            assert client.infer(ok)["actions"].shape == (10, 4)


def test_frames_beyond_four_times_the_limit_close_that_connection_with_1009(served):
    """What README says: up to --max-frame-mb served, up to 4x a text reply, above 4x closed (1009) unread."""
    policy, running = served
    limit = running.server.max_bytes
    with PolicyClient("127.0.0.1", running.port) as other, PolicyClient("127.0.0.1", running.port) as client:
        with pytest.raises(ServerError, match="exceeds the server limit"):
            client.send_raw(b"\x00" * (4 * limit))
        with pytest.raises(ConnectionClosed) as info:
            client.send_raw(b"\x00" * (4 * limit + 1))
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
        assert other.infer(frame(policy))["actions"].shape == (10, 4)  # the other connection is untouched


def test_a_log_line_per_n_requests_with_rolling_latency_and_batch_size(checkpoint, caplog):
    policy = CheckpointPolicy(checkpoint)
    with caplog.at_level(logging.INFO, logger="acot.serve"):
        with Running(policy, ServeConfig(host="127.0.0.1", port=0, log_every=3)) as running:
            with PolicyClient("127.0.0.1", running.port) as client:
                for i in range(7):
                    if i == 1:
                        with pytest.raises(ServerError):
                            client.infer({"prompt": "no images"})
                    else:
                        client.infer(frame(policy))
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("requests ")]
    assert len(lines) == 2, lines
    assert lines[0].startswith("requests 3 (errors 1) | last 3: p50 ") and "mean batch 1.0" in lines[0]
    assert lines[1].startswith("requests 6 (errors 1) | last 3: p50 ") and " ms p99 " in lines[1]
