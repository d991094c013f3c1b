"""The input and output transforms, as objects shared by the training dataset and the inference policy.

A *frame* is what a robot, a simulator or a dataset row offers at one time step, under the dataset's keys:
camera keys -> uint8 "h w c" images, the state key -> a float vector, and "prompt" -> the task text.
`InputTransform` turns a frame into a model sample (tensors without a batch axis); `OutputTransform` turns the
model's normalized action chunk back into the dataset's action space (un-normalize, then undo the deltas).
Because both ends run the same objects, what the model sees never depends on where it runs.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.transforms import (
    AUGMENT_STYLES,
    PROMPT_STYLES,
    AugmentStyle,
    ByteTokenizer,
    HFTokenizer,
    Normalizer,
    PromptStyle,
    augment,
    check_choice,
    from_delta,
    image_to_model,
    resize_with_pad,
    tokenize,
)


def make_tokenizer(path: str):
    """A local tokenizer.json folder (e.g. PaliGemma's) when given; the offline byte tokenizer otherwise."""
    return HFTokenizer(path) if path else ByteTokenizer()


def pad_to(x: np.ndarray, dim: int) -> np.ndarray:
    """Zero-pad the last axis to `dim` (float32)."""
    if x.shape[-1] > dim:
        raise ValueError(f"a feature with {x.shape[-1]} dims does not fit the model's {dim}")
    out = np.zeros((*x.shape[:-1], dim), dtype=np.float32)
    out[..., : x.shape[-1]] = x
    return out


class InputTransform:
    """frame -> {"images", "image_masks", "tokens", "token_mask", "state"} for one sample.

    cameras: model camera name -> frame key. Model cameras without a frame key get a black, masked-out image
    (openpi's convention for robots with fewer cameras than the model).
    prompt_style: "openpi" (PaligemmaTokenizer's cleaning and layout) or "lowercase" (lower-cased prompts, the
    state clipped before binning); training and inference must use the same. augment_style: see `augment`.
    """

    def __init__(
        self,
        model: ModelConfig,
        normalizer: Normalizer,
        cameras: Mapping[str, str],
        state_key: str,
        use_state: bool,
        tokenizer: str = "",
        prompt_style: PromptStyle = "openpi",
        augment_style: AugmentStyle = "openpi",
    ):
        check_choice("prompt_style", prompt_style, PROMPT_STYLES)
        check_choice("augment_style", augment_style, AUGMENT_STYLES)
        bad = sorted(set(cameras) - set(model.image_keys))
        if bad:
            raise KeyError(f"camera map names model cameras {bad}; the model's cameras are {list(model.image_keys)}")
        self.model, self.normalizer, self.cameras = model, normalizer, dict(cameras)
        self.state_key, self.use_state = state_key, use_state
        self.tokenizer = make_tokenizer(tokenizer)
        self.prompt_style, self.augment_style = prompt_style, augment_style

    @property
    def frame_keys(self) -> list[str]:
        """The keys a frame must carry."""
        return [*self.cameras.values(), *([self.state_key] if self.use_state else []), "prompt"]

    def __call__(self, frame: Mapping, generator: torch.Generator | None = None) -> dict:
        """generator: training augmentation seed; None = no augmentation (inference)."""
        m = self.model
        missing = [k for k in self.frame_keys if k not in frame]
        if missing:
            raise KeyError(f"observation lacks {missing}; expected keys {self.frame_keys}")
        images, masks = {}, {}
        for key in m.image_keys:
            if key in self.cameras:
                raw = np.asarray(frame[self.cameras[key]])
                if raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[-1] != 3:
                    raise ValueError(
                        f"image {self.cameras[key]!r} must be uint8 (h, w, 3), got {raw.dtype} {raw.shape}"
                    )
                img = image_to_model(resize_with_pad(raw, m.vision.image_size))
                images[key] = img if generator is None else augment(img, generator, key, self.augment_style)
                masks[key] = True
            else:
                images[key] = torch.full((3, m.vision.image_size, m.vision.image_size), -1.0)
                masks[key] = False
        state = None
        if self.use_state:
            raw_state = np.asarray(frame[self.state_key], dtype=np.float64)
            if raw_state.ndim != 1 or not np.isfinite(raw_state).all():
                raise ValueError(f"state {self.state_key!r} must be a finite 1-D vector, got shape {raw_state.shape}")
            state = self.normalizer.normalize(self.state_key, raw_state)
        prompt = frame["prompt"]
        if not isinstance(prompt, str):
            raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
        tokens, token_mask = tokenize(self.tokenizer, prompt, state if m.discrete_state else None, m.max_token_len,
                                      m.llm.vocab_size, self.prompt_style)  # fmt: skip
        return {
            "images": images,
            "image_masks": masks,
            "tokens": torch.from_numpy(tokens),
            "token_mask": torch.from_numpy(token_mask),
            "state": torch.from_numpy(pad_to(np.zeros(1) if state is None else state, m.state_dim)),
        }


class OutputTransform:
    """Normalized model chunk "t a_model" -> dataset action space "t a_data": un-normalize, then undo deltas.

    `__call__` takes the head's chunk; `reference` the EAR's, un-normalized with the reference statistics (or,
    for statistics written before those existed, with the action statistics its model was trained with).
    """

    def __init__(self, normalizer: Normalizer, action_key: str, delta_mask: tuple[bool, ...] = ()):
        self.normalizer, self.action_key = normalizer, action_key
        self.action_dim = len(normalizer.stats[action_key].mean) if action_key in normalizer.stats else None
        if self.action_dim is None:
            raise KeyError(f"normalization statistics lack the action key {action_key!r}")
        if delta_mask and len(delta_mask) != self.action_dim:
            raise ValueError(f"delta_mask has {len(delta_mask)} entries, the actions {self.action_dim} dims")
        self.delta_mask = np.asarray(delta_mask, dtype=bool) if delta_mask else None

    def __call__(self, actions: np.ndarray, state: np.ndarray | None, key: str | None = None) -> np.ndarray:
        out = self.normalizer.unnormalize(key or self.action_key, actions[..., : self.action_dim].astype(np.float64))
        if self.delta_mask is not None:
            if state is None:
                raise ValueError("delta actions need the raw state to be turned back into absolute actions")
            out = from_delta(out, np.asarray(state, dtype=np.float64), self.delta_mask)
        return out.astype(np.float32)

    def reference(self, coarse_actions: np.ndarray, state: np.ndarray | None) -> np.ndarray:
        key = self.normalizer.reference_key(self.action_key)
        return self(coarse_actions, state, key)
