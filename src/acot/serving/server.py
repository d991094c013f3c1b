"""`acot serve`: a checkpoint behind openpi's websocket policy protocol.

    connect            -> the server sends the policy metadata (one msgpack frame)
    request (msgpack)  -> {"actions": "t a", "coarse_actions": "t_ref a", "policy_timing", "server_timing"};
                          with "prev_actions" + "inference_delay" the chunk is guided by real-time chunking
                          (acot.serving.frames); batches run guided and plain requests as two model calls
    bad request        -> a text frame "bad request: ..." naming the problem (openpi's client raises it); the
                          connection stays open
    GET /healthz       -> 200 OK (any query string; no API key; never waits for the model)

An existing openpi client (e.g. its LIBERO example) drives an ACoT policy unchanged; `--repack` renames its keys
(observation/image -> the camera key the model was trained with), and the metadata and every error speak the
client's names. Per request, decoding, checking (acot.serving.frames) and tokenizing run in worker threads, in
parallel with the model; the model runs requests that arrive while it is busy as one batch
(acot.serving.batching).

Frame sizes: a frame up to --max-frame-mb is served; a larger one up to 4x that gets a text reply and the
connection stays open; above 4x the websocket layer closes the connection with code 1009 (message too big)
before reading the frame's body. A connection's frames are read one request at a time (max_queue=1: reading
pauses while one more frame waits), so a client cannot make the server hold more than a couple of frames of at
most 4x --max-frame-mb.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from acot.serving.batching import Batcher
from acot.serving.frames import FrameChecker
from acot.serving.wire import WireError, packb, unpackb

log = logging.getLogger("acot.serve")


@dataclass(frozen=True)
class ServeConfig:
    host: str = "0.0.0.0"
    port: int = 8000
    api_key: str = ""  # when set, clients must send "Authorization: Api-Key <key>" (openpi's header)
    repack: dict[str, str] = field(default_factory=dict)  # incoming key -> the policy's frame key
    max_frame_mb: float = 16.0  # larger frames get an error reply; 4x larger ones close that connection (1009)
    max_batch: int = 16  # requests per sample_actions call; 1 = no batching
    batch_wait_ms: float = 5.0  # how long a batch with room waits for requests of other open connections
    max_prompt_chars: int = 2000  # longer prompts are a bad request (checked before tokenizing)
    log_every: int = 100  # one log line per this many requests (rolling p50/p99, batch size); 0 = none

    def __post_init__(self) -> None:
        if not 0 <= self.port < 65536:  # 0 = any free port
            raise ValueError(f"port {self.port} is not a TCP port")
        if self.max_frame_mb <= 0:
            raise ValueError("max_frame_mb must be positive")
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be at least 1 (1 = no batching), got {self.max_batch}")
        if self.batch_wait_ms < 0:
            raise ValueError(f"batch_wait_ms must be >= 0, got {self.batch_wait_ms}")
        if self.max_prompt_chars < 1:
            raise ValueError(f"max_prompt_chars must be positive, got {self.max_prompt_chars}")
        if self.log_every < 0:
            raise ValueError(f"log_every must be >= 0 (0 = no log lines), got {self.log_every}")


def as_map(frame) -> dict:
    """The request must be a map with string keys; byte keys (from other msgpack encoders) become strings."""
    if not isinstance(frame, dict):
        raise ValueError(f"request must be a map of observation keys, got {type(frame).__name__}")
    out = {}
    for k, v in frame.items():
        if isinstance(k, bytes):
            try:
                k = k.decode()
            except UnicodeDecodeError:
                raise ValueError(f"request key {k!r:.40} is not UTF-8") from None
        if not isinstance(k, str):
            raise ValueError(f"request keys must be strings, got {type(k).__name__} {k!r:.40}")
        if k in out:
            raise ValueError(f"request holds the key {k!r:.60} twice (as a string and as bytes)")
        out[k] = v
    return out


class LatencyLog:
    """One log line per `every` requests: rolling p50/p99 of the server time and the mean batch size."""

    def __init__(self, every: int):
        self.every, self.count, self.errors = every, 0, 0
        self._ms: deque[float] = deque(maxlen=max(every, 1))
        self._batch: deque[int] = deque(maxlen=max(every, 1))
        self._since = time.perf_counter()

    def add(self, ms: float, batch_size: int) -> None:
        """batch_size 0: a request that got an error reply."""
        self.count += 1
        self.errors += batch_size == 0
        self._ms.append(ms)
        if batch_size:
            self._batch.append(batch_size)
        if self.every and self.count % self.every == 0:
            log.info(self.line())

    def line(self) -> str:
        now, ms = time.perf_counter(), np.asarray(self._ms)
        rate, self._since = len(ms) / max(now - self._since, 1e-9), now
        batch = np.mean(self._batch) if self._batch else 0.0
        return (f"requests {self.count} (errors {self.errors}) | last {len(ms)}: p50 {np.percentile(ms, 50):.1f} ms "
                f"p99 {np.percentile(ms, 99):.1f} ms, mean batch {batch:.1f}, {rate:.1f} req/s")  # fmt: skip


class PolicyServer:
    def __init__(self, policy, cfg: ServeConfig):
        """policy: a CheckpointPolicy (its prepare / sample / finish split a request around the batched model)."""
        self.policy, self.cfg = policy, cfg
        self.frames = FrameChecker(policy, cfg.repack, cfg.max_prompt_chars)
        self.max_bytes = int(cfg.max_frame_mb * 2**20)
        self.metadata = {
            **policy.metadata,
            "frame_keys": self.frames.client_keys,
            "state_shape": None if self.frames.state_shape is None else list(self.frames.state_shape),
            "max_prompt_chars": cfg.max_prompt_chars,
            "max_frame_bytes": self.max_bytes,
            "max_batch": cfg.max_batch,
            "protocol": "openpi-websocket-msgpack",
        }
        self.batcher = Batcher(policy, cfg.max_batch, cfg.batch_wait_ms / 1000)
        self.latency = LatencyLog(cfg.log_every)

    def _authorized(self, connection: ServerConnection, request) -> object | None:
        if urlsplit(request.path).path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.cfg.api_key and request.headers.get("Authorization") != f"Api-Key {self.cfg.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    def _prepare(self, message: bytes):
        """Decode, check (once) and tokenize one request (in a worker thread, outside the model)."""
        frame, seed = self.frames(as_map(unpackb(message)))
        return self.policy.prepare(frame, seed, checked=True)

    async def _reply(self, message) -> tuple[bytes | str, int]:
        """-> (a msgpack reply, or a str naming the problem; the batch size, 0 for an error)."""
        if isinstance(message, str):
            return "bad request: expected a binary msgpack frame, got a text frame", 0
        if len(message) > self.max_bytes:
            return f"bad request: frame of {len(message)} bytes exceeds the server limit of {self.max_bytes} bytes", 0
        start = time.perf_counter()
        try:
            with self.batcher.preparation():
                prepared = await asyncio.to_thread(self._prepare, message)
        except (WireError, KeyError, ValueError, TypeError) as exc:
            return f"bad request: {self.frames.client_words(str(exc.args[0] if exc.args else exc))}", 0
        except Exception:  # noqa: BLE001 - the server outlives any one request
            return self._internal("preparing the request"), 0
        try:
            result = await self.batcher.submit(prepared)
            reply = self.policy.finish(prepared, result.chunk)
        except Exception:  # noqa: BLE001
            return self._internal("inference"), 0
        reply["policy_timing"] = {"infer_ms": result.model_ms}
        reply["server_timing"] = {"infer_ms": (time.perf_counter() - start) * 1000, "batch_size": result.batch_size}
        return packb(reply), result.batch_size

    @staticmethod
    def _internal(what: str) -> str:
        log.error("%s failed:\n%s", what, traceback.format_exc())
        return f"internal error during {what}: {traceback.format_exc(limit=1).strip().splitlines()[-1]}"

    async def handle(self, ws: ServerConnection) -> None:
        self.batcher.joined()
        try:
            await ws.send(packb(self.metadata))
            async for message in ws:
                start = time.perf_counter()
                reply, batch_size = await self._reply(message)
                await ws.send(reply)
                self.latency.add((time.perf_counter() - start) * 1000, batch_size)
        except ConnectionClosed:
            pass
        finally:
            self.batcher.left()

    async def serve(self, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None) -> None:
        batching = asyncio.create_task(self.batcher.run())
        try:
            async with serve(self.handle, self.cfg.host, self.cfg.port, process_request=self._authorized,
                             max_size=4 * self.max_bytes, max_queue=1, compression=None) as server:  # fmt: skip
                self.port = server.sockets[0].getsockname()[1] if server.sockets else self.cfg.port
                log.info("serving on ws://%s:%d (max batch %d, batch wait %g ms)", self.cfg.host, self.port,
                         self.cfg.max_batch, self.cfg.batch_wait_ms)  # fmt: skip
                if ready is not None:
                    ready.set()
                await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            batching.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await batching


def run_server(policy, cfg: ServeConfig) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    asyncio.run(PolicyServer(policy, cfg).serve())
