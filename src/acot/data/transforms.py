"""Transforms shared by training and inference: chunk cutting, delta actions, normalization, images, prompts.

The same functions run in the dataset (training) and in the policy wrapper (inference), so what the model sees
never depends on where it runs. Augmentation is the only training-only step.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

NormMode = Literal["mean_std", "quantile"]


# ------------------------------------------------------------------------------------------------ chunking
def chunk_rows(row: int, episode_end: int, horizon: int, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the chunk that starts at `row` (the current frame's action first), every `shift` frames.

    Steps past the episode end repeat its last row and are marked invalid. -> rows "t", valid "t" bool.
    """
    rows = row + shift * np.arange(horizon)
    valid = rows < episode_end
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

    def _get(self, key: str) -> FeatureStats:
        if key not in self.stats:
            raise KeyError(f"no normalization statistics for {key!r} (have {sorted(self.stats)}); run `acot stats`")
        return self.stats[key]

    def normalize(self, key: str, x: np.ndarray) -> np.ndarray:
        s = self._get(key)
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
        Path(path).write_text(json.dumps(self.to_json(), indent=2))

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


def augment(image: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Training-only: random crop (95% area) resized back, rotation within +-5 deg, colour jitter. "c h w"."""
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


# ------------------------------------------------------------------------------------------------ prompts
class ByteTokenizer:
    """The offline default: UTF-8 bytes shifted by 2 (0 = pad, 1 = BOS). Needs no files and no download."""

    vocab_size = 258

    def encode(self, text: str) -> list[int]:
        return [1] + [b + 2 for b in text.encode("utf-8")]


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

    def encode(self, text: str) -> list[int]:
        return self._bos + self._tok.encode(text, add_special_tokens=False).ids


def discretize_state(state: np.ndarray, bins: int = 256) -> list[int]:
    """Normalized state in [-1, 1] -> bin indices, as pi0.5 writes them into the prompt."""
    edges = np.linspace(-1, 1, bins + 1)[:-1]
    return (np.digitize(np.clip(state, -1, 1), edges) - 1).tolist()


def make_prompt(task: str, state: np.ndarray | None) -> str:
    """pi0.5 prompt ("Task: ..., State: ...;\\nAction: ") when a normalized state is given; pi0's otherwise."""
    task = task.strip().replace("_", " ").lower()
    if state is None:
        return task + "\n"
    return f"Task: {task}, State: {' '.join(map(str, discretize_state(state)))};\nAction: "


def tokenize(tokenizer, text: str, max_len: int, vocab_size: int) -> tuple[np.ndarray, np.ndarray]:
    """-> ids "l" (zero-padded / truncated to max_len) and mask "l" bool."""
    ids = tokenizer.encode(text)[:max_len]
    if ids and max(ids) >= vocab_size:
        raise ValueError(f"token id {max(ids)} >= model vocab size {vocab_size}: tokenizer and model do not match")
    out = np.zeros(max_len, dtype=np.int64)
    out[: len(ids)] = ids
    return out, np.arange(max_len) < len(ids)
