"""openpi's own client (openpi-client 0.1.2, in a side venv) against `acot serve`: metadata, batched concurrent
inference, errors, API key and its ActionChunkBroker. Slow (it may build the venv): `make test-slow`.

The side venv lives in ~/.cache/acot/openpi-client-venv (or $ACOT_OPENPI_CLIENT_VENV); it is made on first use with
`python3.11 -m venv` and `pip install openpi-client==0.1.2 'numpy<2' typing_extensions` (the client forgets to
declare typing_extensions).
"""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from acot.policy import CheckpointPolicy
from acot.serving.server import ServeConfig
from tests.serving.helpers import Running, frame
from tests.serving.test_batching import ROUNDING

pytestmark = pytest.mark.slow

VENV = Path(os.environ.get("ACOT_OPENPI_CLIENT_VENV", Path.home() / ".cache/acot/openpi-client-venv"))

CLIENT = r"""
import sys, threading
import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy

port, key, inputs, outputs = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
data = np.load(inputs)
n = int(data["n"])
frames = [{"observation/image": data[f"image{i}"], "observation/wrist_image": data[f"wrist{i}"],
           "observation/state": data[f"state{i}"], "prompt": str(data["prompt"]), "seed": 100 + i} for i in range(n)]
out = {}
policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port, api_key=key)
out["frame_keys"] = np.array(policy.get_server_metadata()["frame_keys"])
clients = [websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port, api_key=key) for _ in range(n)]
barrier = threading.Barrier(n)
def run(i):
    barrier.wait()
    reply = clients[i].infer(frames[i])
    out[f"actions{i}"], out[f"coarse{i}"] = reply["actions"], reply["coarse_actions"]
    out[f"batch{i}"] = np.array(reply["server_timing"]["batch_size"])
threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
[t.start() for t in threads]
[t.join() for t in threads]
[c._ws.close() for c in clients]  # the client has no close(); an open connection makes a batch wait for it
try:
    policy.infer({**frames[0], "observation/state": np.zeros(1, np.float32)})
except RuntimeError as exc:
    out["error"] = np.array(str(exc))
broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=5)
out["broker"] = np.stack([broker.infer(frames[0])["actions"] for _ in range(7)])
np.savez(outputs, **out)
"""


@pytest.fixture(scope="module")
def openpi_python() -> Path:
    python = VENV / "bin" / "python"
    if not python.exists():
        subprocess.run(["python3.11", "-m", "venv", str(VENV)], check=True)
        subprocess.run([str(VENV / "bin/pip"), "install", "-q", "openpi-client==0.1.2", "numpy<2",
                        "typing_extensions"], check=True)  # fmt: skip
    version = subprocess.run([str(python), "-c", "import importlib.metadata as m; print(m.version('openpi-client'))"],
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    assert version == "0.1.2", f"{VENV} holds openpi-client {version}"
    return python


def test_openpi_client_against_a_batching_server(checkpoint, openpi_python, tmp_path):
    local = CheckpointPolicy(checkpoint)
    cams = local.spec["cameras"]
    repack = {"observation/image": cams["base_0_rgb"], "observation/wrist_image": cams["wrist_0_rgb"],
              "observation/state": "observation.state"}  # fmt: skip
    frames = [frame(local, np.random.default_rng(i)) for i in range(4)]
    inputs = {"n": 4, "prompt": frames[0]["prompt"]}
    for i, f in enumerate(frames):
        inputs |= {f"image{i}": f[cams["base_0_rgb"]], f"wrist{i}": f[cams["wrist_0_rgb"]],
                   f"state{i}": f["observation.state"]}  # fmt: skip
    np.savez(tmp_path / "in.npz", **inputs)
    cfg = ServeConfig(host="127.0.0.1", port=0, api_key="k3y", repack=repack, max_batch=4, batch_wait_ms=60_000)
    with Running(CheckpointPolicy(checkpoint), cfg) as running:
        done = subprocess.run([str(openpi_python), "-c", CLIENT, str(running.port), "k3y", str(tmp_path / "in.npz"),
                               str(tmp_path / "out.npz")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    assert list(out["frame_keys"]) == [*repack, "prompt"]
    for i, f in enumerate(frames):
        mine = local.infer(f, seed=100 + i)
        assert int(out[f"batch{i}"]) == 4
        np.testing.assert_allclose(out[f"actions{i}"], mine["actions"], rtol=0, atol=ROUNDING)
        np.testing.assert_allclose(out[f"coarse{i}"], mine["coarse_actions"], rtol=0, atol=ROUNDING)
    assert "bad request: state 'observation/state' must be a numeric vector of shape (4,)" in str(out["error"])
    chunks = [local.infer(frames[0], seed=100)["actions"]] * 2  # the broker re-queries after 5 steps, same seed
    np.testing.assert_allclose(out["broker"], np.concatenate([chunks[0][:5], chunks[1][:2]]), rtol=0, atol=ROUNDING)
