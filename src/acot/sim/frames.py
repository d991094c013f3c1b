"""Simulator frames whose camera images are rendered only when read.

Software rendering is most of a Meta-World step's time (two 112-pixel cameras: about 20 ms against 1 ms of
physics), while a rollout's policy reads the images only on the steps that request a chunk. A LazyFrame renders
an image on its first read, from the simulator state of the step that made the frame, so a rollout that reads
frames as it steps gets the very images an eagerly rendered frame holds. Reading an image after the simulator has
moved on is an error, never an image of another step.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

import numpy as np


class LazyFrame(Mapping):
    """values: the frame's entries that are already there (state, prompt); images: key -> a function rendering
    that image from the simulator's current state; stamp: the simulator's step counter (changes on every step and
    reset), read again on each render; made_at: its value at the frame's step (None: read now). Keys iterate images
    first, as an eager frame's."""

    def __init__(self, values: dict, images: dict[str, Callable[[], np.ndarray]], stamp: Callable[[], int],
                 made_at: int | None = None):  # fmt: skip
        self._values, self._images, self._stamp = dict(values), dict(images), stamp
        self._made_at = stamp() if made_at is None else made_at
        self._keys = list(images) + [k for k in values if k not in images]

    def __getitem__(self, key: str):
        if key in self._values:
            return self._values[key]
        render = self._images[key]  # KeyError for a key the frame does not have, as a dict's
        now = self._stamp()
        if now != self._made_at:
            raise RuntimeError(f"frame image {key!r} read after the simulator moved on (made at its step "
                               f"{self._made_at}, read at {now}): read a frame's images before stepping, or make "
                               "it a dict first")  # fmt: skip
        value = self._values[key] = render()
        return value

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def renamed(self, names: Mapping[str, str]) -> LazyFrame:
        """The same frame with keys renamed (old -> new; others kept), still rendering on first read."""
        return LazyFrame(renamed(self._values, names), renamed(self._images, names), self._stamp, self._made_at)


def renamed(frame: Mapping, names: Mapping[str, str]) -> Mapping:
    """FRAME with its keys renamed by NAMES (old -> new); a LazyFrame stays lazy."""
    if isinstance(frame, LazyFrame):
        return frame.renamed(names)
    return {names.get(k, k): v for k, v in frame.items()}


class ReadsFrames:
    """POLICY, given each request's frame as the plain dict it always gets (a LazyFrame's images rendered then, in
    the thread that asks; a rollout's brokers ask synchronously, at the step that made the frame)."""

    def __init__(self, policy):
        self.policy = policy

    def infer(self, frame: Mapping) -> dict:
        return self.policy.infer(dict(frame))
