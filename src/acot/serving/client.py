"""A small synchronous client for `acot serve` (and any openpi policy server): `infer(frame) -> reply`.

It offers the same interface as an in-process policy (acot.policy.Policy), so the evaluation harness runs a
remote policy unchanged.
"""

from __future__ import annotations

import contextlib
from urllib.parse import parse_qs, urlparse

from websockets.sync.client import connect

from acot.serving.wire import packb, unpackb


class ServerError(RuntimeError):
    """The server answered with an error message (a bad request, or a failure on its side)."""


class PolicyClient:
    def __init__(self, host: str = "localhost", port: int = 8000, api_key: str = "", timeout: float = 60.0):
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self.uri = f"ws://{host}:{port}"
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(connect(self.uri, additional_headers=headers, max_size=None,
                                                     compression=None, open_timeout=timeout, proxy=None))  # fmt: skip
        self.timeout = timeout
        self.metadata = unpackb(self._ws.recv(timeout=timeout))

    @classmethod
    def from_url(cls, url: str) -> PolicyClient:
        """ws://host:port[?api_key=KEY]"""
        u = urlparse(url)
        key = parse_qs(u.query).get("api_key", [""])[0]
        return cls(u.hostname or "localhost", u.port or 8000, key)

    def send_raw(self, data: bytes | str):
        """Send a frame as is; -> the decoded reply (tests use this for malformed frames)."""
        self._ws.send(data)
        reply = self._ws.recv(timeout=self.timeout)
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def infer(self, frame: dict) -> dict:
        return self.send_raw(packb(frame))

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
