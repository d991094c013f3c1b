"""Transforms shared by training and inference: chunk cutting, delta actions, normalization, images, prompts.

The same functions run in the dataset (training) and in the policy wrapper (inference), so what the model sees
never depends on where it runs. Augmentation is the only training-only step.

Defaults follow the official ACoT-VLA code (openpi-based): chunk steps past the episode end repeat the last
frame and count as real steps, images are augmented as openpi's `preprocess_observation`, and prompts are cleaned
and tokenized as openpi's `PaligemmaTokenizer`. This project's variants stay available as named options.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

NormMode = Literal["mean_std", "quantile"]
# "repeat": steps past the episode end repeat its last frame and are supervised and attended to (the official
# code: LeRobot clamps the query indices and openpi drops the `*_is_pad` flags); "mask": they are marked invalid.
PadSteps = Literal["repeat", "mask"]
# "openpi": crop/resize/rotate for non-wrist cameras only, then openpi's (augmax) colour jitter on every camera;
# "all_cameras": a sqrt(0.95) area crop, rotation and multiplicative jitter on every camera, wrist cameras included.
AugmentStyle = Literal["openpi", "all_cameras"]
AUGMENT_STYLES = ("openpi", "all_cameras")
# "openpi": PaligemmaTokenizer's cleaning and layout; "lowercase": the task lower-cased, pi0's newline tokenized
# with the task, the state clipped to [-1, 1] before binning.
PromptStyle = Literal["openpi", "lowercase"]
PROMPT_STYLES = ("openpi", "lowercase")
# Checkpoints written before the styles had these names recorded them as "legacy", and the oldest recorded no
# prompt style at all (their prompts were the lowercase ones).
STYLE_NAMES = {"legacy": {"augment": "all_cameras", "prompt": "lowercase"}}


def style_name(kind: str, style: str) -> str:
    """KIND ("augment" or "prompt") style STYLE under today's name (see STYLE_NAMES)."""
    return STYLE_NAMES.get(style, {}).get(kind, style)


def prompt_style_of(spec: dict) -> str:
    """The prompt style a checkpoint's inputs spec records, under today's name."""
    return style_name("prompt", spec.get("prompt_style", "lowercase"))


# The key of the EAR reference's statistics in a stats file: the official norm_stats.json calls it
# "coarse_actions" (scripts/compute_norm_stats.py), next to "state" and "actions".
REFERENCE_STATS_KEY = "coarse_actions"


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r}: choose one of {', '.join(map(repr, choices))}")


# ------------------------------------------------------------------------------------------------ chunking
def chunk_rows(
    row: int, episode_end: int, horizon: int, shift: int, pad_steps: PadSteps = "repeat"
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the chunk that starts at `row` (the current frame's action first), every `shift` frames.

    Steps past the episode end repeat its last row; they are valid under pad_steps="repeat" (the official code:
    `raw_actions[:(H - 1) * s + 1:s]` of a LeRobot window clamped to the episode) and invalid under "mask".
    -> rows "t", valid "t" bool.
    """
    check_choice("pad_steps", pad_steps, ("repeat", "mask"))
    rows = row + shift * np.arange(horizon)
    valid = np.ones(horizon, dtype=bool) if pad_steps == "repeat" else rows < episode_end
    return np.minimum(rows, episode_end - 1), valid


# ------------------------------------------------------------------------------------------------ delta actions
def to_delta(actions: np.ndarray, state: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """actions "t a" relative to the current state "a" where mask "a" is True (grippers stay absolute)."""
    return actions - np.where(mask, state[: actions.shape[-1]], 0.0)


def from_delta(actions: np.ndarray, state: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return actions + np.where(mask, state[: actions.shape[-1]], 0.0)


# ------------------------------------------------------------------------------------------------ normalization
@dataclass(frozen=True)
class FeatureStats:
    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    @classmethod
    def of(cls, x: np.ndarray) -> FeatureStats:
        x = x.reshape(-1, x.shape[-1]).astype(np.float64)
        return cls(x.mean(0), x.std(0), np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0))


class Normalizer:
    """Per-feature normalization; mean_std: (x - mean) / std, quantile: [q01, q99] -> [-1, 1] (pi0.5)."""

    def __init__(self, stats: dict[str, FeatureStats], mode: NormMode = "quantile", meta: dict | None = None):
        """meta: the settings the statistics were computed with (action key, delta mask, ...), kept in the JSON."""
        if mode not in ("mean_std", "quantile"):
            raise ValueError(f"normalization mode {mode!r}: choose 'mean_std' or 'quantile'")
        self.stats, self.mode, self.meta = stats, mode, dict(meta or {})

    def reference_key(self, action_key: str) -> str:
        """The statistics the EAR reference is normalized with: its own, or, in files written before those
        existed, the action statistics the checkpoints of that time were trained with."""
        return REFERENCE_STATS_KEY if REFERENCE_STATS_KEY in self.stats else action_key

    def _get(self, key: str) -> FeatureStats:
        if key not in self.stats:
            raise KeyError(f"no normalization statistics for {key!r} (have {sorted(self.stats)}); run `acot stats`")
        return self.stats[key]

    def normalize(self, key: str, x: np.ndarray) -> np.ndarray:
        s = self._get(key)
        if x.shape[-1:] != s.mean.shape:  # numpy would broadcast a 1-entry vector over every dim
            raise ValueError(f"{key!r} has {x.shape[-1] if x.ndim else 'no'} dims (shape {x.shape}); its "
                             f"normalization statistics have {s.mean.shape[0]}")  # fmt: skip
        if self.mode == "mean_std":
            return (x - s.mean) / (s.std + 1e-6)
        return 2.0 * (x - s.q01) / (s.q99 - s.q01 + 1e-6) - 1.0

    def unnormalize(self, key: str, x: np.ndarray) -> np.ndarray:
        s = self._get(key)
        if self.mode == "mean_std":
            return x * (s.std + 1e-6) + s.mean
        return (x + 1.0) / 2.0 * (s.q99 - s.q01 + 1e-6) + s.q01

    def to_json(self) -> dict:
        return {
            "mode": self.mode,
            "computed_with": self.meta,
            "features": {
                k: {f: getattr(v, f).tolist() for f in ("mean", "std", "q01", "q99")} for k, v in self.stats.items()
            },
        }

    @classmethod
    def from_json(cls, data: dict, source: str = "norm stats") -> Normalizer:
        try:
            feats = {
                k: FeatureStats(*(np.asarray(v[f], dtype=np.float64) for f in ("mean", "std", "q01", "q99")))
                for k, v in data["features"].items()
            }
            return cls(feats, data["mode"], data.get("computed_with"))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{source}: malformed normalization statistics (missing {exc})") from None

    def save(self, path: str | Path) -> None:
        """Through a temporary file and a rename: an interrupted `acot stats` leaves no half-written file."""
        from acot.files import write_json

        write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: normalization statistics not found; run `acot stats` first")
        return cls.from_json(json.loads(path.read_text()), str(path))


# ------------------------------------------------------------------------------------------------ images
def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 "h w c" -> uint8 "size size c": keep the aspect ratio, pad with black (pi0's convention)."""
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        return image
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    t = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
    t = F.interpolate(t, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True)
    out = torch.zeros(1, image.shape[2], size, size)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[:, :, top : top + nh, left : left + nw] = t
    return out[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def image_to_model(image: np.ndarray) -> torch.Tensor:
    """uint8 "h w c" -> float "c h w" in [-1, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 127.5 - 1.0


# openpi's preprocess_observation (models/model.py): augmax.RandomCrop(int(w * 0.95), int(h * 0.95)) (95% per side,
# 90.25% of the area), Resize back, Rotate((-5, 5)) for cameras whose name lacks "wrist", then
# ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5) for every camera.
CROP_PER_SIDE = 0.95
ROTATE_DEG = 5.0
# augmax 0.4.1 (the version both lock files pin) ColorJitter: hue keeps its default 0.1 (a fraction of the colour
# wheel), the whole jitter is applied with its default probability p=0.5, and its saturation step discards its
# own result, so saturation=0.5 has no effect. These constants are what the official training actually ran.
JITTER_BRIGHTNESS, JITTER_CONTRAST, JITTER_HUE, JITTER_P = 0.3, 0.4, 0.1, 0.5


def is_wrist_camera(name: str) -> bool:
    """openpi skips the geometric augmentation for cameras whose model name contains "wrist"."""
    return "wrist" in name


def crop_resize_rotate(x: torch.Tensor, dy: float, dx: float, angle: float, crop: float = CROP_PER_SIDE):
    """One bilinear resampling of "c h w" (values in [0, 1]): a crop of int(crop * size) pixels per side centred
    `dy`, `dx` pixels off the image centre, resized back to h x w and rotated by `angle` radians about the centre;
    outside the image reads 0 (augmax: map_coordinates order 1, mode "constant")."""
    c, h, w = x.shape
    ch, cw = int(h * crop), int(w * crop)
    # augmax composes Crop @ Resize @ Rotate on output coordinates centred at (size / 2 - 0.5), rows first.
    ys = torch.arange(h, dtype=torch.float64) - (h / 2 - 0.5)
    xs = torch.arange(w, dtype=torch.float64) - (w / 2 - 0.5)
    yo, xo = torch.meshgrid(ys, xs, indexing="ij")
    cos, sin = math.cos(angle), math.sin(angle)
    yi = (cos * yo + sin * xo) * (ch / h) + dy
    xi = (-sin * yo + cos * xo) * (cw / w) + dx
    # grid_sample (align_corners=False) reads pixel index i at (2 i + 1) / size - 1 = 2 * centred / size.
    grid = torch.stack([2 * xi / w, 2 * yi / h], dim=-1)[None].to(x.dtype)
    return F.grid_sample(x[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


def rgb_to_hsv(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ "c h w" RGB in [0, 1] -> hue (fraction of a turn, augmax's range [-1/6, 5/6)), saturation, value."""
    value, argmax = x.max(0)
    span = value - x.min(0).values
    second = x.gather(0, ((argmax + 1) % 3)[None])[0]
    third = x.gather(0, ((argmax + 2) % 3)[None])[0]
    hue = torch.where(span == 0, 0.0, (2 * argmax + (second - third) / span.clamp_min(1e-12)) / 6)
    saturation = torch.where(value == 0, 0.0, span / value.clamp_min(1e-12))
    return hue, saturation, value


def hsv_to_rgb(hue: torch.Tensor, saturation: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    n = torch.tensor([5.0, 3.0, 1.0], dtype=value.dtype).view(3, 1, 1)
    k = torch.remainder(n + hue[None] * 6, 6)
    return value[None] - value[None] * saturation[None] * torch.minimum(k, 4 - k).clamp(0, 1)


def jitter_colors(x: torch.Tensor, brightness: float, contrast: float, hue: float) -> torch.Tensor:
    """augmax's ColorJitter with fixed amounts, "c h w" in [0, 1]: brightness and contrast act on the HSV value,
    hue shifts; each is a pixelwise bijection of [0, 1] (no clipping needed)."""
    h, s, v = rgb_to_hsv(x)
    v = v * (1 + brightness) if brightness < 0 else v * (1 - brightness) + brightness
    slant = math.tan((contrast + 1) * math.pi / 4)
    low = slant / (2 * (1 + slant))  # augmax's (slant - slant^2) / (2 (1 - slant^2)), without its 0/0 at slant=1
    v = torch.where(v < low, v / slant, torch.where(v > 1 - low, v / slant + 1 - 1 / slant, slant * (v - 0.5) + 0.5))
    return hsv_to_rgb(h + hue, s, v)


def augment_openpi(image: torch.Tensor, generator: torch.Generator, wrist: bool) -> torch.Tensor:
    """Training-only, "c h w" in [-1, 1]: openpi's augmentation (geometric part skipped for wrist cameras)."""
    c, h, w = image.shape
    u = lambda lo, hi: lo + (hi - lo) * torch.rand((), generator=generator, dtype=torch.float64).item()  # noqa: E731
    x = (image.float() + 1) / 2
    if not wrist:
        lim_y, lim_x = (h - int(h * CROP_PER_SIDE)) / 2, (w - int(w * CROP_PER_SIDE)) / 2
        dy, dx = u(-lim_y, lim_y), u(-lim_x, lim_x)
        x = crop_resize_rotate(x, dy, dx, math.radians(u(-ROTATE_DEG, ROTATE_DEG)))
    amounts = u(-JITTER_BRIGHTNESS, JITTER_BRIGHTNESS), u(-JITTER_CONTRAST, JITTER_CONTRAST), u(-JITTER_HUE, JITTER_HUE)
    if u(0, 1) < JITTER_P:
        x = jitter_colors(x, *amounts)
    return (x.clamp(0, 1) * 2 - 1).to(image.dtype)  # the maps keep [0, 1]; the clamp only catches rounding


def augment_all_cameras(image: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The all_cameras augmentation, "c h w": random crop (95% area) resized back, rotation within +-5 deg,
    multiplicative colour jitter, on every camera."""
    c, h, w = image.shape
    r = lambda: torch.rand((), generator=generator).item()  # noqa: E731
    scale = math.sqrt(0.95)
    ch, cw = int(h * scale), int(w * scale)
    top, left = int(r() * (h - ch + 1)), int(r() * (w - cw + 1))
    crop = image[None, :, top : top + ch, left : left + cw]
    out = F.interpolate(crop, size=(h, w), mode="bilinear", align_corners=False)
    angle = math.radians((r() * 2 - 1) * 5.0)
    theta = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0]])
    grid = F.affine_grid(theta[None], list(out.shape), align_corners=False)
    out = F.grid_sample(out, grid, align_corners=False, padding_mode="border")[0]
    x = (out + 1) / 2
    x = x * (0.7 + 0.6 * r())  # brightness
    mean = x.mean()
    x = (x - mean) * (0.6 + 0.8 * r()) + mean  # contrast
    gray = x.mean(0, keepdim=True)
    x = (x - gray) * (0.5 + 1.0 * r()) + gray  # saturation
    return (x.clamp(0, 1) * 2 - 1).to(image.dtype)


def augment(image: torch.Tensor, generator: torch.Generator, camera: str, style: AugmentStyle = "openpi"):
    """Training-only augmentation of the model camera `camera`'s "c h w" image in [-1, 1]."""
    check_choice("augment_style", style, AUGMENT_STYLES)
    if style == "all_cameras":
        return augment_all_cameras(image, generator)
    return augment_openpi(image, generator, wrist=is_wrist_camera(camera))


# ------------------------------------------------------------------------------------------------ prompts
class ByteTokenizer:
    """The offline default: UTF-8 bytes shifted by 2 (0 = pad, 1 = BOS). Needs no files and no download."""

    vocab_size = 258

    def encode(self, text: str, bos: bool = True) -> list[int]:
        return [1] * bos + [b + 2 for b in text.encode("utf-8")]


class HFTokenizer:
    """A tokenizer.json from a local folder (e.g. the PaliGemma tokenizer), through the `tokenizers` library."""

    def __init__(self, path: str | Path):
        from tokenizers import Tokenizer

        file = Path(path) / "tokenizer.json" if Path(path).is_dir() else Path(path)
        if not file.is_file():
            raise FileNotFoundError(f"{file}: tokenizer.json not found")
        self._tok = Tokenizer.from_file(str(file))
        self.vocab_size = self._tok.get_vocab_size()
        bos = self._tok.token_to_id("<bos>")
        self._bos = [] if bos is None else [bos]

    def encode(self, text: str, bos: bool = True) -> list[int]:
        """SentencePiece's encode(text, add_bos=bos): the file's own post-processor (which may add <bos>) is off."""
        return self._bos * bos + self._tok.encode(text, add_special_tokens=False).ids


def discretize_state(state: np.ndarray, bins: int = 256, clip: bool = False) -> list[int]:
    """Normalized state -> bin indices, as pi0.5 writes them into the prompt: openpi's
    np.digitize(state, linspace(-1, 1, bins + 1)[:-1]) - 1, unclipped (below -1 gives -1, above 1 gives bins - 1);
    clip=True (the lowercase prompt style) clips to [-1, 1] first."""
    edges = np.linspace(-1, 1, bins + 1)[:-1]
    return (np.digitize(np.clip(state, -1, 1) if clip else state, edges) - 1).tolist()


def clean_task(task: str, style: PromptStyle = "openpi") -> str:
    """openpi: strip, "_" -> " ", "\n" -> " " (case kept); lowercase: strip, "_" -> " ", lower-case."""
    check_choice("prompt_style", style, PROMPT_STYLES)
    if style == "lowercase":
        return task.strip().replace("_", " ").lower()
    return task.strip().replace("_", " ").replace("\n", " ")


def make_prompt(task: str, state: np.ndarray | None, style: PromptStyle = "openpi") -> str:
    """pi0.5 prompt ("Task: ..., State: ...;\nAction: ") when a normalized state is given; pi0's otherwise."""
    text = clean_task(task, style)
    if state is None:
        return text + "\n"
    return f"Task: {text}, State: {' '.join(map(str, discretize_state(state, clip=style == 'lowercase')))};\nAction: "


def encode_prompt(tokenizer, task: str, state: np.ndarray | None, style: PromptStyle = "openpi") -> list[int]:
    """Prompt token ids as openpi's PaligemmaTokenizer.tokenize builds them: pi0.5 encodes the whole prompt with
    BOS (its "\n" inside the text); pi0 encodes the task with BOS and then "\n" on its own (no BOS), so the
    newline is always the "start of answer" token and never merges with the task's last characters."""
    text = make_prompt(task, state, style)
    if state is None and style == "openpi":
        return tokenizer.encode(text[:-1]) + tokenizer.encode("\n", bos=False)
    return tokenizer.encode(text)


_WARNED_TRUNCATION = False


def pad_tokens(ids: list[int], max_len: int, vocab_size: int) -> tuple[np.ndarray, np.ndarray]:
    """-> ids "l" (zero-padded / truncated to max_len, as openpi truncates, with a warning once per process) and
    mask "l" bool."""
    if len(ids) > max_len:
        global _WARNED_TRUNCATION
        if not _WARNED_TRUNCATION:
            _WARNED_TRUNCATION = True
            warnings.warn(f"a prompt of {len(ids)} tokens is cut to the model's max_token_len={max_len}: the end of "
                          "the prompt (pi0.5: the state, or the end of the instruction) is lost; raise max_token_len "
                          "(`acot train --model.max-token-len N`; warned once per process)", stacklevel=2)  # fmt: skip
    ids = ids[:max_len]
    if ids and max(ids) >= vocab_size:
        raise ValueError(f"token id {max(ids)} >= model vocab size {vocab_size}: tokenizer and model do not match")
    out = np.zeros(max_len, dtype=np.int64)
    out[: len(ids)] = ids
    return out, np.arange(max_len) < len(ids)


def tokenize(
    tokenizer, task: str, state: np.ndarray | None, max_len: int, vocab_size: int, style: PromptStyle = "openpi"
) -> tuple[np.ndarray, np.ndarray]:
    """Task text (+ normalized state for pi0.5) -> ids "l" and mask "l" bool."""
    return pad_tokens(encode_prompt(tokenizer, task, state, style), max_len, vocab_size)
