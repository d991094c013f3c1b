"""A served checkpoint for the serving tests: a server on a free port in a background thread, and valid frames."""

from __future__ import annotations

import asyncio
import threading

import numpy as np

from acot.serving.server import PolicyServer, ServeConfig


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

    def __enter__(self) -> Running:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def frame(policy, rng=None) -> dict:
    """A valid frame under the policy's own keys (two cameras, a 4-value state, a prompt)."""
    rng = rng or np.random.default_rng(0)
    out = {k: rng.integers(0, 255, (24, 30, 3), dtype=np.uint8) for k in policy.spec["cameras"].values()}
    out["observation.state"] = rng.normal(size=4).astype(np.float32)
    out["prompt"] = "reach goal 1"
    return out
