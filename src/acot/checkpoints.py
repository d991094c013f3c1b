"""Reading checkpoints and exported policies: the one place that opens them, for the policy, training, export and
the experiments. A training checkpoint is a step folder (see acot.training.checkpoint, which writes them); an
exported policy (`acot export`) holds model.safetensors, config.json and norm_stats.json; a run folder stands for
its latest step. Every error names the file.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch
from safetensors.torch import load_file

from acot.config import ModelConfig
from acot.data.transforms import Normalizer
from acot.files import read_json

STEP_DIR = re.compile(r"^step_(\d{6,})$")


REQUIRED = ("model.safetensors", "ema.safetensors", "train_state.json", "config.json", "norm_stats.json")


EXPORTED = ("model.safetensors", "config.json", "norm_stats.json")  # an exported policy (`acot export`)


class CheckpointError(ValueError):
    pass


def list_checkpoints(out_dir: str | Path) -> list[Path]:
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    found = [p for p in out_dir.iterdir() if p.is_dir() and STEP_DIR.match(p.name)]
    return sorted(found, key=lambda p: int(STEP_DIR.match(p.name).group(1)))


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    ckpts = list_checkpoints(out_dir)
    return ckpts[-1] if ckpts else None


def check_checkpoint(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint folder not found")
    missing = [f for f in REQUIRED if not (path / f).is_file()]
    if missing:
        raise CheckpointError(f"{path}: incomplete checkpoint, missing {missing}")
    return path


def check_state_fits(own: dict[str, torch.Tensor], tensors: dict[str, torch.Tensor], source: str) -> None:
    """Every tensor of the model present with the right shape, and nothing else; else a CheckpointError."""
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    mismatched = [k for k in set(own) & set(tensors) if own[k].shape != tensors[k].shape]
    if missing or unexpected or mismatched:
        raise CheckpointError(
            f"{source}: does not fit the model: missing {missing[:5]}"
            f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}, shape mismatch {mismatched[:5]}"
        )


def recorded_seconds(state: dict, path: Path) -> float | None:
    """train_state.json's "train_s": None when absent (older checkpoints); anything but seconds is an error."""
    value = state.get("train_s")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise CheckpointError(f"{path / 'train_state.json'}: train_s={value!r} is not a number of seconds >= 0")
    return float(value)


def training_seconds(path: str | Path) -> float | None:
    """The training wall-clock a checkpoint records up to its step (None: older checkpoints did not record it)."""
    path = check_checkpoint(path)
    return recorded_seconds(json.loads((path / "train_state.json").read_text()), path)


def resolve_policy_path(path: str | Path) -> Path:
    """A step folder or exported policy as given; a run folder (holding step_* folders) -> its latest step."""
    path = Path(path)
    if path.is_dir() and not (path / "train_state.json").is_file() and not (path / "config.json").is_file():
        return latest_checkpoint(path) or path
    return path


def weights_file(path: str | Path, which: str = "ema") -> Path:
    """A training checkpoint's `which` weights, or an exported policy's model.safetensors (see `acot export`)."""
    path = Path(path)
    if (path / "train_state.json").is_file():
        return check_checkpoint(path) / f"{which}.safetensors"
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint folder not found")
    missing = [f for f in EXPORTED if not (path / f).is_file()]
    if missing:
        raise CheckpointError(f"{path}: neither a training checkpoint nor an exported policy (missing {missing})")
    return path / "model.safetensors"


def load_weights(path: str | Path, model: torch.nn.Module, which: str = "ema") -> None:
    """Load `ema` (default) or `model` weights of a checkpoint (an exported folder has one set); every tensor
    must be present with the right shape."""
    file = weights_file(path, which)
    tensors = load_file(file)
    check_state_fits(model.state_dict(), tensors, str(file))
    model.load_state_dict(tensors)


def load_checkpoint_parts(path: str | Path) -> tuple[ModelConfig, dict, Normalizer, dict]:
    """-> (model config, inputs spec, normalizer, whole config.json) of a checkpoint or exported policy, with
    errors naming the file."""
    weights_file(path)
    path = Path(path)
    config = read_json(path / "config.json", CheckpointError)
    try:
        model_cfg = ModelConfig.from_dict(config["model"])
        spec = config["inputs"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path / 'config.json'}: malformed checkpoint config ({exc!r})") from None
    normalizer = Normalizer.from_json(read_json(path / "norm_stats.json", CheckpointError), str(path))
    return model_cfg, spec, normalizer, config
