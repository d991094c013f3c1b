"""`acot serve`: a checkpoint behind openpi's websocket policy protocol.

    connect            -> the server sends the policy metadata (one msgpack frame)
    request (msgpack)  -> {"actions": "t a", "coarse_actions": "t_ref a", "policy_timing", "server_timing"}
    bad request        -> a text frame naming the problem (openpi's client raises it); the connection stays open
    GET /healthz       -> 200 OK

An existing openpi client (e.g. its LIBERO example) drives an ACoT policy unchanged; `--repack` renames its keys
(observation/image -> the camera key the model was trained with). Inference runs in a worker thread behind a
lock, so one slow request never stops the server from accepting and reading other clients' frames.
"""

from __future__ import annotations

import asyncio
import http
import logging
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from acot.serving.wire import WireError, packb, unpackb

log = logging.getLogger("acot.serve")


@dataclass(frozen=True)
class ServeConfig:
    host: str = "0.0.0.0"
    port: int = 8000
    api_key: str = ""  # when set, clients must send "Authorization: Api-Key <key>" (openpi's header)
    repack: dict[str, str] = field(default_factory=dict)  # incoming key -> the policy's frame key
    max_frame_mb: float = 16.0  # larger frames get an error reply; 4x larger ones close that connection

    def __post_init__(self) -> None:
        if not 0 <= self.port < 65536:  # 0 = any free port
            raise ValueError(f"port {self.port} is not a TCP port")
        if self.max_frame_mb <= 0:
            raise ValueError("max_frame_mb must be positive")


def as_map(frame) -> dict:
    """The request must be a map; byte keys (from other msgpack encoders) become strings."""
    if not isinstance(frame, dict):
        raise ValueError(f"request must be a map of observation keys, got {type(frame).__name__}")
    return {k.decode() if isinstance(k, bytes) else k: v for k, v in frame.items()}


def check_frame(frame: dict, keys: list[str]) -> dict:
    """Every key the policy needs must be there; arrays must be finite."""
    missing = [k for k in keys if k not in frame]
    if missing:
        raise ValueError(f"request lacks {missing}; the policy needs {keys}")
    for k, v in frame.items():
        if isinstance(v, np.ndarray) and v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ValueError(f"{k!r} contains NaN or infinite values")
    return frame


class PolicyServer:
    def __init__(self, policy, cfg: ServeConfig):
        self.policy, self.cfg = policy, cfg
        self.metadata = {**policy.metadata, "protocol": "openpi-websocket-msgpack"}
        self._lock = asyncio.Lock()
        self.max_bytes = int(cfg.max_frame_mb * 2**20)

    def _authorized(self, connection: ServerConnection, request) -> object | None:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.cfg.api_key and request.headers.get("Authorization") != f"Api-Key {self.cfg.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    def _repack(self, frame: dict) -> dict:
        return {self.cfg.repack.get(k, k): v for k, v in frame.items()}

    async def _reply(self, message) -> bytes | str:
        """bytes: a msgpack reply; str: an error naming the problem."""
        if isinstance(message, str):
            return "expected a binary msgpack frame, got a text frame"
        if len(message) > self.max_bytes:
            return f"frame of {len(message)} bytes exceeds the server limit of {self.max_bytes} bytes"
        try:
            frame = check_frame(self._repack(as_map(unpackb(message))), self.policy.metadata["frame_keys"])
        except (WireError, ValueError) as exc:
            return f"bad request: {exc}"
        start = time.perf_counter()
        async with self._lock:
            try:
                reply = await asyncio.to_thread(self.policy.infer, frame)
            except (KeyError, ValueError, TypeError) as exc:
                return f"bad request: {exc.args[0] if exc.args else exc}"
            except Exception:  # the server outlives any one request
                log.error("inference failed:\n%s", traceback.format_exc())
                return f"internal error during inference: {traceback.format_exc(limit=1).strip().splitlines()[-1]}"
        reply = dict(reply)
        reply["server_timing"] = {"infer_ms": (time.perf_counter() - start) * 1000}
        return packb(reply)

    async def handle(self, ws: ServerConnection) -> None:
        await ws.send(packb(self.metadata))
        try:
            async for message in ws:
                await ws.send(await self._reply(message))
        except ConnectionClosed:
            pass

    async def serve(self, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None) -> None:
        async with serve(self.handle, self.cfg.host, self.cfg.port, process_request=self._authorized,
                         max_size=4 * self.max_bytes, compression=None) as server:  # fmt: skip
            self.port = server.sockets[0].getsockname()[1] if server.sockets else self.cfg.port
            log.info("serving on ws://%s:%d", self.cfg.host, self.port)
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.Future())


def run_server(policy, cfg: ServeConfig) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    asyncio.run(PolicyServer(policy, cfg).serve())
