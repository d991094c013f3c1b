"""Serving throughput and latency: 1 / 4 / 16 / 64 clients against `acot serve`, batching off and on, one run.

python benchmarks/serving.py                                   # tiny ACoT trained one step on synthetic data, CPU
python benchmarks/serving.py --checkpoint runs/x/step_002000 --seconds 20
python benchmarks/serving.py --baseline-src /tmp/head/src      # also another source tree's server (unbatched)

Each configuration starts `acot serve` in its own process (batching off: --max-batch 1; on: the defaults) and
runs closed-loop clients in this process, each sending a LIBERO-like frame (two 224x224 cameras, a state, a
prompt) as soon as its previous reply came back. After a warm-up, it takes the replies that arrive within a fixed
window: p50 / p99 round-trip latency, requests per second, the mean batch size the server reports, and the ratio
of requests per second against batching off at the same number of clients.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from websockets.asyncio.client import connect

from acot.serving.wire import packb, unpackb


@dataclass(frozen=True)
class Config:
    checkpoint: str = ""  # "" = a tiny ACoT trained one step on a synthetic dataset in a temporary folder
    clients: tuple[int, ...] = (1, 4, 16, 64)
    seconds: float = 10.0  # measured window per configuration
    warmup: float = 3.0  # seconds of requests before the window
    image_size: int = 224
    batching: tuple[str, ...] = ("off", "on")  # off: --max-batch 1; on: the serve defaults
    max_batch: int | None = None  # the "on" server's --max-batch (None: the serve default)
    batch_wait_ms: float | None = None  # the "on" server's --batch-wait-ms (None: the serve default)
    baseline_src: str = ""  # a source tree (its src/ folder) whose unbatched server is measured too
    frames: int = 8  # distinct frames the clients cycle through


def tiny_checkpoint(folder: Path) -> Path:
    """A tiny ACoT checkpoint: two 32 px cameras, a 4-value state, trained one step on a synthetic dataset."""
    from acot.checkpoints import latest_checkpoint
    from acot.cli import main
    from acot.data.dataset import DataConfig
    from acot.data.writer import LeRobotWriter
    from acot.training.train import TrainConfig, train

    rng, n = np.random.default_rng(0), 12
    cams = ("observation.images.front", "observation.images.wrist")
    features = {k: {"dtype": "image", "shape": [32, 32, 3], "names": ["height", "width", "c"]} for k in cams}
    features |= {k: {"dtype": "float32", "shape": [4], "names": None} for k in ("observation.state", "action")}
    writer = LeRobotWriter(folder / "data", fps=10, features=features, video=False)
    for e in range(2):
        state = np.cumsum(rng.normal(0, 0.1, (n, 4)), axis=0)
        episode = {k: rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8) for k in cams}
        writer.add_episode({**episode, "observation.state": state, "action": state + 0.1}, task=f"reach goal {e}")
    root = writer.finalize()
    main(["stats", "--root", str(root)])
    cfg = TrainConfig(data=DataConfig(root=str(root)), out_dir=str(folder / "run"), steps=1, batch_size=2,
                      save_every=1, device="cpu", tensorboard=False)  # fmt: skip
    train(cfg, progress=False)
    return latest_checkpoint(folder / "run")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(checkpoint: str, args: list[str], src: str = "") -> tuple[subprocess.Popen, int]:
    port = free_port()
    env = {**os.environ, **({"PYTHONPATH": src} if src else {})}
    cmd = [sys.executable, "-m", "acot.cli", "serve", checkpoint, "--host", "127.0.0.1", "--port", str(port), *args]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {' '.join(cmd)}\n{proc.stderr.read()}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                return proc, port
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not answer /healthz within 120 s")


def make_frames(metadata: dict, n: int, size: int) -> list[bytes]:
    rng, keys = np.random.default_rng(0), metadata["frame_keys"]
    state_dim = (metadata.get("state_shape") or [4])[0]
    out = []
    for i in range(n):
        frame = {k: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for k in keys[:2]}
        frame |= {keys[2]: rng.normal(size=state_dim).astype(np.float32), "prompt": f"reach goal {i % 2}"}
        out.append(packb(frame))
    return out


async def load(port: int, clients: int, warmup: float, seconds: float, frames: list[bytes]) -> dict:
    """Closed-loop clients; -> latencies (ms), replies per second and mean batch size within the window."""
    t0 = time.perf_counter() + warmup
    t1 = t0 + seconds
    done: list[tuple[float, float, int]] = []

    async def client(i: int) -> None:
        async with connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None, open_timeout=60) as ws:
            unpackb(await ws.recv())  # the metadata
            k = i
            while time.perf_counter() < t1:
                start = time.perf_counter()
                await ws.send(frames[k % len(frames)])
                reply = await ws.recv()
                end = time.perf_counter()
                if isinstance(reply, str):
                    raise RuntimeError(f"server error: {reply}")
                if t0 <= end <= t1:  # every reply of the window, however long ago it was asked for
                    batch = unpackb(reply).get("server_timing", {}).get("batch_size", 1)
                    done.append((start, end, batch))
                k += clients

    await asyncio.gather(*(client(i) for i in range(clients)))
    ms = np.array([(e - s) * 1000 for s, e, _ in done])
    return {"requests": len(done), "p50": np.percentile(ms, 50), "p99": np.percentile(ms, 99),
            "rps": len(done) / seconds, "batch": float(np.mean([b for *_, b in done]))}  # fmt: skip


def metadata_of(port: int) -> dict:
    async def get():
        async with connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None) as ws:
            return unpackb(await ws.recv())

    return asyncio.run(get())


def main(cfg: Config) -> None:
    tmp = tempfile.TemporaryDirectory()
    checkpoint = cfg.checkpoint or str(tiny_checkpoint(Path(tmp.name)))
    on = [*(["--max-batch", str(cfg.max_batch)] if cfg.max_batch else []),
          *(["--batch-wait-ms", str(cfg.batch_wait_ms)] if cfg.batch_wait_ms is not None else [])]  # fmt: skip
    servers = {"off": (["--max-batch", "1"], ""), "on": (on, "")}
    runs = {name: servers[name] for name in cfg.batching}
    if cfg.baseline_src:
        runs["baseline"] = ([], cfg.baseline_src)
    print(f"checkpoint {checkpoint}; {os.cpu_count()} CPUs; {cfg.seconds:g} s window after {cfg.warmup:g} s warm-up; "
          f"frames: two {cfg.image_size}x{cfg.image_size} cameras, state, prompt", flush=True)  # fmt: skip
    results: dict[tuple[str, int], dict] = {}
    for name, (args, src) in runs.items():
        proc, port = start_server(checkpoint, [*args, "--log-every", "0"] if not src else args, src)
        try:
            frames = make_frames(metadata_of(port), cfg.frames, cfg.image_size)
            for n in cfg.clients:
                results[name, n] = r = asyncio.run(load(port, n, cfg.warmup, cfg.seconds, frames))
                print(f"  {name:8s} {n:3d} clients: {r['rps']:.1f} req/s, p50 {r['p50']:.0f} ms", flush=True)
        finally:
            proc.terminate()
            proc.wait(30)
    print("\n| clients | batching | requests | p50 ms | p99 ms | requests/s | x batching off | mean batch |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for n in cfg.clients:
        for name in runs:
            r, base = results[name, n], results.get(("off", n))
            ratio = f"{r['rps'] / base['rps']:.2f}" if base else "-"
            print(f"| {n} | {name} | {r['requests']} | {r['p50']:.0f} | {r['p99']:.0f} | {r['rps']:.1f} | {ratio} "
                  f"| {r['batch']:.1f} |")  # fmt: skip
    tmp.cleanup()


if __name__ == "__main__":
    main(tyro.cli(Config))
