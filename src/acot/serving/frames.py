"""What a request must hold, checked before any work is spent on it, in the client's own key names.

A request is a map of the policy's frame keys (or the client's names for them, `--repack CLIENT_KEY FRAME_KEY`):
camera keys -> uint8 "h w c" images with h, w > 0 and c = 3; the state key -> a finite numeric vector (an
integer or float array, or a list of ints and floats) of the length the checkpoint was trained with (its
normalization statistics); "prompt" -> a string of at most `max_prompt_chars` characters. An optional "seed"
(an integer in [0, 2**63); nil = none) gives the request its own sampling noise, so its actions never depend on
which other requests it was batched with. Optional "prev_actions" (a finite numeric "t a" array, or a list of
equal-length lists of numbers, in the reply's action space, 1 <= t <= the chunk's steps, a = its action dim) with
"inference_delay" (an integer in [0, t]; nil = none for both) ask for guided real-time chunking: the chunk
continues those not yet executed steps, its first `inference_delay` as close to them as the guidance gets
(acot.policy). Other keys are ignored.
"""

from __future__ import annotations

import re

import numpy as np

from acot.models.rtc import INFERENCE_DELAY, PREV_ACTIONS, check_rtc_fields

SEED_KEY = "seed"
MAX_SEED = 2**63


class FrameChecker:
    def __init__(self, policy, repack: dict[str, str], max_prompt_chars: int):
        """policy: a CheckpointPolicy (its metadata, spec and normalizer); repack: client key -> frame key."""
        self.frame_keys = list(policy.metadata["frame_keys"])
        unknown = sorted(set(repack.values()) - set(self.frame_keys))
        if unknown:
            raise ValueError(f"--repack renames to {unknown}, which this policy does not read; its frame keys are "
                             f"{self.frame_keys}")  # fmt: skip
        seen: dict[str, str] = {}
        for client, key in repack.items():
            if key in seen:
                raise ValueError(f"--repack maps both {seen[key]!r} and {client!r} to {key!r}; give each frame key "
                                 "one client name")  # fmt: skip
            seen[key] = client
        self.repack = {c: k for c, k in repack.items() if c != k}
        self._client_name = {k: c for c, k in self.repack.items()}
        self.client_keys = [self.shown(k) for k in self.frame_keys]
        self.cameras = list(policy.spec["cameras"].values())
        self.state_key = policy.spec["state_key"] if policy.spec["use_state"] else None
        stats = policy.normalizer.stats.get(self.state_key) if self.state_key else None
        self.state_shape = None if stats is None else (len(stats.mean),)
        self.max_prompt_chars = max_prompt_chars
        self.action_steps, self.action_dim = policy.metadata["action_horizon"], policy.metadata["action_dim"]
        names = sorted(self._client_name, key=len, reverse=True)
        self._names = re.compile("|".join(re.escape(repr(k)) for k in names)) if names else None

    def shown(self, key: str) -> str:
        """A frame key under the client's name for it."""
        return self._client_name.get(key, key)

    def client_words(self, message: str) -> str:
        """An error message from the policy, with its frame keys put in the client's names."""
        if self._names is None:
            return message
        return self._names.sub(lambda m: repr(self.shown(m.group(0)[1:-1])), message)

    def __call__(self, request: dict) -> tuple[dict, int | None]:
        """A decoded request (string keys) -> (the frame under the policy's keys, its seed or None); ValueError
        naming the problem otherwise."""
        for client, key in self.repack.items():
            if client in request and key in request and key not in self.repack:
                raise ValueError(f"request carries both {client!r} and {key!r}, two names of one field "
                                 f"(--repack {client} {key}); send one")  # fmt: skip
        frame = {self.repack.get(k, k): v for k, v in request.items()}
        missing = [self.shown(k) for k in self.frame_keys if k not in frame]
        if missing:
            raise ValueError(f"request lacks {missing}; the policy needs {self.client_keys}")
        for key in self.cameras:
            self._check_image(key, frame[key])
        if self.state_key is not None:
            frame[self.state_key] = self._state(frame[self.state_key])
        self._check_prompt(frame["prompt"])
        return {k: frame[k] for k in self.frame_keys} | self._rtc(request), self._seed(request.get(SEED_KEY))

    def _rtc(self, request: dict) -> dict:
        """The real-time chunking fields, checked ({} when the request carries neither); msgpack's lists of
        equal-length lists of numbers become an array first."""
        prev = request.get(PREV_ACTIONS)
        if isinstance(prev, list) and all(
            isinstance(r, list) and all(type(x) in (int, float) for x in r) for r in prev
        ):
            if len({len(r) for r in prev}) == 1:
                prev = np.asarray(prev, dtype=np.float64)
        fields = check_rtc_fields(prev, request.get(INFERENCE_DELAY), self.action_steps, self.action_dim)
        return {} if fields is None else {PREV_ACTIONS: fields[0], INFERENCE_DELAY: fields[1]}

    def _check_image(self, key: str, image) -> None:
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
                and image.shape[-1] == 3 and image.size > 0):  # fmt: skip
            got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ValueError(f"image {self.shown(key)!r} must be uint8 (h, w, 3) with h, w > 0, got {got}")

    def _state(self, value) -> np.ndarray:
        name = self.shown(self.state_key)
        want = "a numeric vector" if self.state_shape is None else f"a numeric vector of shape {self.state_shape}"
        state = value if isinstance(value, np.ndarray) else None
        if isinstance(value, list) and all(type(x) in (int, float) for x in value):  # not bools, not nested lists
            state = np.asarray(value)  # int64 or float64; ints beyond int64 give an object array, refused below
        if state is None:
            raise ValueError(f"state {name!r} must be {want}, got {type(value).__name__}")
        if state.dtype.kind not in "iuf" or state.ndim != 1 or (self.state_shape and state.shape != self.state_shape):
            raise ValueError(f"state {name!r} must be {want} (integer or float), got {state.dtype} {state.shape}")
        if state.dtype.kind == "f" and not np.isfinite(state).all():
            raise ValueError(f"state {name!r} contains NaN or infinite values")
        return state

    def _check_prompt(self, prompt) -> None:
        if not isinstance(prompt, str):
            raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
        if len(prompt) > self.max_prompt_chars:
            raise ValueError(f"prompt of {len(prompt)} characters exceeds the server's limit of "
                             f"{self.max_prompt_chars} (--max-prompt-chars)")  # fmt: skip

    @staticmethod
    def _seed(seed) -> int | None:
        if seed is None:
            return None
        if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or not 0 <= seed < MAX_SEED:
            raise ValueError(f"{SEED_KEY!r} must be an integer in [0, 2**63), got {seed!r:.40}")
        return int(seed)
