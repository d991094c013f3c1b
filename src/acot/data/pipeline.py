"""The input and output transforms, as objects shared by the training dataset and the inference policy.

A *frame* is what a robot, a simulator or a dataset row offers at one time step, under the dataset's keys:
camera keys -> uint8 "h w c" images, the state key -> a float vector, and "prompt" -> the task text.
`InputTransform` turns a frame into a model sample (tensors without a batch axis): the composition of the named
steps of acot.data.steps, which the server and the LeRobot plugin compose in part. `OutputTransform` turns the
model's normalized action chunk back into the dataset's action space (un-normalize, then undo the deltas).
`collate_observations` stacks samples into the model's Observation. Because both ends run the same steps, what
the model sees never depends on where it runs.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.steps import (
    SAMPLE_KEYS,
    Augment,
    Compose,
    Images,
    Normalize,
    PadState,
    Prompt,
    Validate,
)
from acot.data.transforms import (
    AUGMENT_STYLES,
    PROMPT_STYLES,
    AugmentStyle,
    ByteTokenizer,
    HFTokenizer,
    Normalizer,
    PromptStyle,
    check_choice,
    from_delta,
)
from acot.types import Observation


def make_tokenizer(path: str):
    """A local tokenizer.json folder (e.g. PaliGemma's) when given; the offline byte tokenizer otherwise."""
    return HFTokenizer(path) if path else ByteTokenizer()


def model_steps(
    model: ModelConfig,
    cameras: Mapping[str, str],
    state_key: str | None,
    tokenizer,
    prompt_style: PromptStyle = "openpi",
) -> tuple[Images, Prompt, PadState]:
    """The steps from a checked frame with its state normalized to the model sample: Images, Prompt, PadState.
    state_key: None when the model reads no state. tokenizer: an object with `encode` (see make_tokenizer)."""
    prompt_state = state_key if model.discrete_state else None  # pi0.5 writes the state into the prompt
    return (
        Images(dict(cameras), tuple(model.image_keys), model.vision.image_size),
        Prompt(tokenizer, model.max_token_len, model.llm.vocab_size, prompt_style, prompt_state),
        PadState(state_key, model.state_dim),
    )


class InputTransform:
    """frame -> {"images", "image_masks", "tokens", "token_mask", "state"} for one sample:
    Validate -> Normalize -> Images [-> Augment] -> Prompt -> PadState (acot.data.steps).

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
        read = state_key if use_state else None
        stats = normalizer.stats.get(state_key) if use_state else None
        self.validate = Validate(tuple(self.cameras.values()), read, None if stats is None else len(stats.mean))
        self.normalize = Normalize(normalizer, (state_key,) if use_state else ())
        self.images, self.prompt, self.pad_state = model_steps(model, self.cameras, read, self.tokenizer, prompt_style)

    @property
    def frame_keys(self) -> list[str]:
        """The keys a frame must carry."""
        return self.validate.keys

    def steps(self, generator: torch.Generator | None = None) -> Compose:
        """The steps after Validate; generator: training augmentation seed, None = no augmentation (inference)."""
        augment = () if generator is None else (Augment(self.augment_style, generator),)
        return Compose((self.normalize, self.images, *augment, self.prompt, self.pad_state))

    def __call__(self, frame: Mapping, generator: torch.Generator | None = None) -> dict:
        """generator: training augmentation seed; None = no augmentation (inference)."""
        return self.prepare(self.validate(frame), generator)

    def prepare(self, frame: dict, generator: torch.Generator | None = None) -> dict:
        """A frame `validate` has checked (and returned) -> the sample, without checking it again."""
        data = self.steps(generator)(frame)
        return {k: data[k] for k in SAMPLE_KEYS}


def collate_observations(samples: list[dict]) -> Observation:
    """InputTransform outputs -> one batched Observation."""
    stack = lambda key: torch.stack([s[key] for s in samples])  # noqa: E731
    return Observation(
        images={k: torch.stack([s["images"][k] for s in samples]) for k in samples[0]["images"]},
        image_masks={k: torch.tensor([s["image_masks"][k] for s in samples]) for k in samples[0]["image_masks"]},
        tokens=stack("tokens"),
        token_mask=stack("token_mask"),
        state=stack("state"),
    )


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
