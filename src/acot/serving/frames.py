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

The frame itself is checked by the policy (`CheckpointPolicy.check`: the Validate step of acot.data.steps and the
real-time chunking fields), once: the server prepares the checked frame without checking it again. This module
adds what only a server has: the client's key names, the prompt length limit and the seed.
"""

from __future__ import annotations

import re

import numpy as np

SEED_KEY = "seed"
MAX_SEED = 2**63


class FrameChecker:
    def __init__(self, policy, repack: dict[str, str], max_prompt_chars: int):
        """policy: a CheckpointPolicy (its metadata and its `check`); repack: client key -> frame key."""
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
        self.check = policy.check
        validate = policy.validate
        self.state_shape = None if validate.state_key is None or validate.state_dim is None else (validate.state_dim,)
        self.max_prompt_chars = max_prompt_chars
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
        """A decoded request (string keys) -> (the checked frame under the policy's keys, its seed or None); a
        ValueError or KeyError naming the problem otherwise."""
        for client, key in self.repack.items():
            if client in request and key in request and key not in self.repack:
                raise ValueError(f"request carries both {client!r} and {key!r}, two names of one field "
                                 f"(--repack {client} {key}); send one")  # fmt: skip
        frame = self.check({self.repack.get(k, k): v for k, v in request.items()})
        if len(frame["prompt"]) > self.max_prompt_chars:
            raise ValueError(f"prompt of {len(frame['prompt'])} characters exceeds the server's limit of "
                             f"{self.max_prompt_chars} (--max-prompt-chars)")  # fmt: skip
        return frame, self._seed(request.get(SEED_KEY))

    @staticmethod
    def _seed(seed) -> int | None:
        if seed is None:
            return None
        if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or not 0 <= seed < MAX_SEED:
            raise ValueError(f"{SEED_KEY!r} must be an integer in [0, 2**63), got {seed!r:.40}")
        return int(seed)
