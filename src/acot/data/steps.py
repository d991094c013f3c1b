"""The input steps: small named transforms, each with one job, that every user of the model composes.

A step is a callable `data -> data` on a dict (openpi's DataTransformFn shape): it reads the keys it needs, writes
its results and passes every other key through. `Compose` runs steps in order. The compositions:

    InputTransform (training, CheckpointPolicy):  Validate -> Normalize -> Images [-> Augment] -> Prompt -> PadState
    the server:      Validate (once, before any work) -> the rest of InputTransform, without validating again
    LeRobot plugin:  Images [-> Augment] -> Prompt -> PadState (LeRobot's processors have normalized the state)
    training:        the above per frame, and Chunking for the action targets of the same frame

Only Validate checks the frame; the later steps trust what it returns. Steps run on one sample (no batch axis);
`collate_observations` (acot.data.pipeline) stacks their outputs into the model's Observation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from acot.data.transforms import (
    AugmentStyle,
    Normalizer,
    PadSteps,
    PromptStyle,
    augment,
    chunk_rows,
    image_to_model,
    resize_with_pad,
    to_delta,
    tokenize,
)

# What the model steps leave for the model: InputTransform returns exactly these keys.
SAMPLE_KEYS = ("images", "image_masks", "tokens", "token_mask", "state")


class Step(Protocol):
    def __call__(self, data: dict) -> dict: ...


@dataclass(frozen=True)
class Compose:
    """Steps run in order, each on the previous one's output."""

    steps: tuple[Step, ...]

    def __call__(self, data: dict) -> dict:
        for step in self.steps:
            data = step(data)
        return data


def pad_to(x: np.ndarray, dim: int) -> np.ndarray:
    """Zero-pad the last axis to `dim` (float32)."""
    if x.shape[-1] > dim:
        raise ValueError(f"a feature with {x.shape[-1]} dims does not fit the model's {dim}")
    out = np.zeros((*x.shape[:-1], dim), dtype=np.float32)
    out[..., : x.shape[-1]] = x
    return out


def as_array(value) -> np.ndarray | None:
    """An array, or an object numpy reads as one (a torch tensor, a PIL image); None for anything else (lists
    are read by the callers that accept them)."""
    if isinstance(value, np.ndarray):
        return value
    return np.asarray(value) if hasattr(value, "__array__") else None


# ------------------------------------------------------------------------------------------------ validate
@dataclass(frozen=True)
class Validate:
    """frame -> the fields the policy reads, checked once, under the frame's keys; anything else is dropped.

    cameras: the frame keys of the camera images, each uint8 "h w c" with h, w > 0 and c = 3. state_key: the
    frame key of the state (None: the state is not read), a finite numeric vector (an integer or float array, or
    a list of ints and floats, returned as an array) of `state_dim` entries (None: any). "prompt": a string.
    Every problem is a ValueError naming the key (a missing key a KeyError naming it).
    """

    cameras: tuple[str, ...]
    state_key: str | None = None
    state_dim: int | None = None

    @property
    def keys(self) -> list[str]:
        """The keys a frame must carry."""
        return [*self.cameras, *([self.state_key] if self.state_key else []), "prompt"]

    def __call__(self, frame: Mapping) -> dict:
        missing = [k for k in self.keys if k not in frame]
        if missing:
            raise KeyError(f"frame lacks {missing}; the policy reads {self.keys}")
        out = {key: self.image(key, frame[key]) for key in self.cameras}
        if self.state_key is not None:
            out[self.state_key] = self.state(frame[self.state_key])
        out["prompt"] = self.prompt(frame["prompt"])
        return out

    @staticmethod
    def image(key: str, value) -> np.ndarray:
        x = as_array(value)
        if x is None or not (x.dtype == np.uint8 and x.ndim == 3 and x.shape[-1] == 3 and x.size > 0):
            got = type(value).__name__ if x is None else f"{x.dtype} {x.shape}"
            raise ValueError(f"image {key!r} must be uint8 (h, w, 3) with h, w > 0, got {got}")
        return x

    def state(self, value) -> np.ndarray:
        name, dim = self.state_key, self.state_dim
        want = "a numeric vector" if dim is None else f"a numeric vector of shape ({dim},)"
        x = as_array(value)
        if isinstance(value, list | tuple) and all(type(v) in (int, float) for v in value):  # not bools or lists
            x = np.asarray(value)  # int64 or float64; ints beyond int64 give an object array, refused below
        if x is None:
            raise ValueError(f"state {name!r} must be {want}, got {type(value).__name__}")
        if x.dtype.kind not in "iuf" or x.ndim != 1:
            raise ValueError(f"state {name!r} must be {want} (integer or float), got {x.dtype} {x.shape}")
        if dim is not None and x.shape != (dim,):
            raise ValueError(f"state {name!r} must be {want}, got {x.dtype} {x.shape}: its normalization statistics "
                             f"have {dim} dims")  # fmt: skip
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            raise ValueError(f"state {name!r} must be finite, got NaN or infinite values")
        return x

    @staticmethod
    def prompt(value) -> str:
        if not isinstance(value, str):
            raise ValueError(f"prompt must be a string, got {type(value).__name__}")
        return value


# ------------------------------------------------------------------------------------------------ normalize
@dataclass(frozen=True, eq=False)
class Normalize:
    """The features under `keys` normalized with their statistics (float64, same shape)."""

    normalizer: Normalizer
    keys: tuple[str, ...]

    def __call__(self, data: dict) -> dict:
        return {**data, **{k: self.normalizer.normalize(k, np.asarray(data[k], dtype=np.float64)) for k in self.keys}}


# ------------------------------------------------------------------------------------------------ images
@dataclass(frozen=True)
class Images:
    """The camera images (uint8 "h w c" under their frame keys) -> "images": model camera -> "c s s" in [-1, 1],
    resized with padding, and "image_masks": model camera -> bool. cameras: model camera -> frame key; model
    cameras without one get a black, masked-out image (openpi's convention for robots with fewer cameras)."""

    cameras: Mapping[str, str]
    image_keys: tuple[str, ...]  # the model's cameras, in order
    size: int

    def __call__(self, data: dict) -> dict:
        images, masks = {}, {}
        for camera in self.image_keys:
            if camera in self.cameras:
                images[camera] = image_to_model(resize_with_pad(np.asarray(data[self.cameras[camera]]), self.size))
                masks[camera] = True
            else:
                images[camera] = torch.full((3, self.size, self.size), -1.0)
                masks[camera] = False
        rest = {k: v for k, v in data.items() if k not in self.cameras.values()}
        return {**rest, "images": images, "image_masks": masks}


@dataclass(frozen=True, eq=False)
class Augment:
    """Training only: each masked-in model image augmented (acot.data.transforms.augment), in the model's camera
    order. generator: one for every camera, drawn from in that order, or one per model camera."""

    style: AugmentStyle
    generator: torch.Generator | Mapping[str, torch.Generator]

    def __call__(self, data: dict) -> dict:
        images = dict(data["images"])
        for camera, present in data["image_masks"].items():
            if present:
                g = self.generator[camera] if isinstance(self.generator, Mapping) else self.generator
                images[camera] = augment(images[camera], g, camera, self.style)
        return {**data, "images": images}


# ------------------------------------------------------------------------------------------------ prompt, state
@dataclass(frozen=True, eq=False)
class Prompt:
    """The prompt (+ the normalized state under `state_key` for pi0.5's discretized state; None: pi0's prompt)
    -> "tokens" "l" int64 and "token_mask" "l" bool (acot.data.transforms.tokenize)."""

    tokenizer: object
    max_len: int
    vocab_size: int
    style: PromptStyle = "openpi"
    state_key: str | None = None

    def __call__(self, data: dict) -> dict:
        state = None if self.state_key is None else data[self.state_key]
        tokens, mask = tokenize(self.tokenizer, data["prompt"], state, self.max_len, self.vocab_size, self.style)
        return {**data, "tokens": torch.from_numpy(tokens), "token_mask": torch.from_numpy(mask)}


@dataclass(frozen=True)
class PadState:
    """The (normalized) state under `state_key` -> "state" float32, zero-padded to the model's `dim` (zeros when
    `state_key` is None). Runs after Prompt, which reads the state under its frame key (that may be "state")."""

    state_key: str | None
    dim: int

    def __call__(self, data: dict) -> dict:
        state = np.zeros(1) if self.state_key is None else data[self.state_key]
        return {**data, "state": torch.from_numpy(pad_to(state, self.dim))}


# ------------------------------------------------------------------------------------------------ chunking
@dataclass(frozen=True, eq=False)
class Chunking:
    """Training targets of one frame from its dataset's action column: the head chunk (horizon, shift) and the
    EAR reference (horizon, shift), both cut from the same future actions, deltas against the frame's state where
    `delta_mask` is True, normalized (the reference with `reference_key`'s statistics) and zero-padded to the
    model's `action_dim`."""

    action_key: str
    head: tuple[int, int]
    reference: tuple[int, int]
    action_dim: int
    pad_steps: PadSteps = "repeat"
    delta_mask: tuple[bool, ...] = ()
    normalizer: Normalizer | None = None  # None: `cut` only (statistics are computed from the cut chunks)
    reference_key: str = field(default="")  # "" = the normalizer's reference key for action_key

    def cut(self, actions: np.ndarray, state: np.ndarray | None, row: int, episode_end: int, horizon: int,
            shift: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Un-normalized chunk (delta where configured) "t a_data" starting at `row`, and its valid mask "t"."""
        rows, valid = chunk_rows(row, episode_end, horizon, shift, self.pad_steps)
        chunk = actions[rows]
        if self.delta_mask:
            chunk = to_delta(chunk, state[row], np.asarray(self.delta_mask))
        return chunk, valid

    def __call__(self, actions: np.ndarray, state: np.ndarray | None, row: int, episode_end: int) -> dict:
        """-> {"actions" "t a", "actions_valid" "t", "reference" "t_ref a", "reference_valid" "t_ref"}."""
        norm = self.normalizer
        if norm is None:
            raise ValueError("Chunking needs normalization statistics to make targets; run `acot stats`")
        ref_key = self.reference_key or norm.reference_key(self.action_key)
        out = {}
        for name, key, (horizon, shift) in (("actions", self.action_key, self.head),
                                            ("reference", ref_key, self.reference)):  # fmt: skip
            chunk, valid = self.cut(actions, state, row, episode_end, horizon, shift)
            out[name] = torch.from_numpy(pad_to(norm.normalize(key, chunk), self.action_dim))
            out[f"{name}_valid"] = torch.from_numpy(valid)
        return out
