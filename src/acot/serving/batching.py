"""Dynamic batching: requests that arrive while the model is busy run as one `sample_actions` batch.

The model runs in one worker thread, one batch at a time. When it is free it takes every prepared request
waiting (up to `max_batch`); while the batch has room and some open connection has no request in it, it waits
up to `wait_s` for more, and beyond that for requests already received and being prepared (decoded, checked,
tokenized: they are moments away). A lone client therefore never waits, and a fleet that queries at once is
gathered.
Each request brings its own noise (`CheckpointPolicy.prepare`), so its chunk is the one it would get alone; if
a batch fails, its requests run again one by one, so a failure stays with the request that caused it.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass


@dataclass(frozen=True)
class Result:
    chunk: dict  # the policy's normalized chunk ({"actions", "coarse_actions"})
    batch_size: int
    model_ms: float  # the batch's sample_actions time


class Batcher:
    def __init__(self, policy, max_batch: int, wait_s: float):
        self.policy, self.max_batch, self.wait_s = policy, max_batch, wait_s
        self.connections = 0  # open connections (each has at most one request in flight)
        self.preparing = 0  # requests received and being prepared in worker threads
        self._pending: deque[tuple[object, asyncio.Future]] = deque()
        self._arrived = asyncio.Event()
        self._model = ThreadPoolExecutor(1, thread_name_prefix="acot-model")  # the model lock: one batch at a time

    def joined(self) -> None:
        self.connections += 1

    def left(self) -> None:
        self.connections -= 1
        self._arrived.set()  # a batch waiting for this connection's request stops waiting

    @contextlib.contextmanager
    def preparation(self):
        """Around the preparation of a received request: a batch being gathered waits for it."""
        self.preparing += 1
        try:
            yield
        finally:
            self.preparing -= 1
            self._arrived.set()

    async def submit(self, prepared) -> Result:
        future = asyncio.get_running_loop().create_future()
        self._pending.append((prepared, future))
        self._arrived.set()
        return await future

    async def run(self) -> None:
        """The batching loop; runs until cancelled."""
        loop = asyncio.get_running_loop()
        try:
            while True:
                while not self._pending:
                    self._arrived.clear()
                    await self._arrived.wait()
                deadline = loop.time() + self.wait_s
                while len(self._pending) < min(self.max_batch, self.connections):
                    left = deadline - loop.time()
                    if left <= 0 and not self.preparing:
                        break
                    self._arrived.clear()
                    try:
                        await asyncio.wait_for(self._arrived.wait(), left if left > 0 else None)
                    except TimeoutError:
                        if not self.preparing:
                            break
                batch = [self._pending.popleft() for _ in range(min(self.max_batch, len(self._pending)))]
                batch = [(p, f) for p, f in batch if not f.done()]  # a request whose client left is dropped
                if batch:
                    await self._run(loop, batch)
        finally:
            self._model.shutdown(wait=False, cancel_futures=True)

    async def _run(self, loop, batch: list[tuple[object, asyncio.Future]]) -> None:
        start = time.perf_counter()
        try:
            chunks = await loop.run_in_executor(self._model, self.policy.sample, [p for p, _ in batch])
        except Exception as exc:  # noqa: BLE001 - handed to the request(s) it belongs to
            if len(batch) == 1:
                _settle(batch[0][1], exc=exc)
            else:
                for one in batch:
                    await self._run(loop, [one])
            return
        ms = (time.perf_counter() - start) * 1000
        for (_, future), chunk in zip(batch, chunks, strict=True):
            _settle(future, Result(chunk, len(batch), ms))


def _settle(future: asyncio.Future, result: Result | None = None, exc: BaseException | None = None) -> None:
    if not future.done():
        future.set_exception(exc) if exc is not None else future.set_result(result)
