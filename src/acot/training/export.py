"""`acot export`: a training checkpoint as a self-contained policy folder.

    OUT/config.json        model config, the training run's config, and the input spec (cameras, keys, deltas)
    OUT/model.safetensors  the EMA weights (what the paper evaluates)
    OUT/norm_stats.json    the normalization the model was trained with
    OUT/tokenizer.json     the prompt tokenizer, when the run used a local one (the byte tokenizer needs none)

`acot serve OUT`, `acot eval OUT` and `CheckpointPolicy(OUT)` load it like a checkpoint. `--merge-lora` writes a
LoRA model as dense weights and a config without LoRA (what it merged: `exported_from.merged_lora`). Written to a
temporary folder and renamed into place; an existing OUT is never overwritten.

`acot import` writes the same folder from a checkpoint trained elsewhere (an openpi PyTorch or LeRobot pi0.5
checkpoint, e.g. pi05_libero) plus openpi's norm_stats.json, so it can be evaluated and served here directly.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from safetensors.torch import load_file, save_file

from acot.checkpoints import check_checkpoint, resolve_policy_path
from acot.data.transforms import REFERENCE_STATS_KEY


def _new_folder(out: str | Path) -> Path:
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose a new folder")
    return out


def _tokenizer_file(path: str | Path) -> Path:
    """A folder holding tokenizer.json, or the file itself."""
    return Path(path) / "tokenizer.json" if Path(path).is_dir() else Path(path)


def _publish(out: Path, fill: Callable[[Path], None]) -> Path:
    """Fill a temporary sibling of OUT, then rename it into place: an error never leaves a half-written folder."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        fill(tmp)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def merged_lora_weights(model: dict, tensors: dict, file: Path) -> tuple[dict, dict]:
    """A LoRA model's config dict and weights -> (the config dict without LoRA, the dense weights): each adapted
    projection's W + scale * lora product (acot.models.lora.merge_lora_state). The weights must fit the model
    exactly, and the merged ones the dense model; else an error naming `file`."""
    import torch

    from acot.checkpoints import check_state_fits
    from acot.config import ModelConfig
    from acot.models import ACoTPolicy
    from acot.models.lora import merge_lora_state

    cfg = ModelConfig.from_dict(model)
    if not cfg.has_lora:
        raise ValueError(f"{file}: the model has no LoRA to merge (its config sets neither lora_llm nor lora_experts)")
    with torch.device("meta"):  # names and shapes only
        check_state_fits(ACoTPolicy(cfg).state_dict(), tensors, str(file))
    dense_cfg, dense = merge_lora_state(cfg, tensors)
    with torch.device("meta"):
        check_state_fits(ACoTPolicy(dense_cfg).state_dict(), dense, f"{file} merged")
    return dense_cfg.to_dict(), dense


def export_policy(checkpoint: str | Path, out: str | Path, weights: str = "ema", merge_lora: bool = False) -> Path:
    """merge_lora: write a LoRA model as the dense model it amounts to (config without LoRA, W + LoRA product per
    adapted projection), which loads, serves and evaluates with no LoRA code."""
    src = check_checkpoint(resolve_policy_path(checkpoint))
    out = _new_folder(out)
    config = json.loads((src / "config.json").read_text())
    if merge_lora and not ("lora_llm" in config.get("model", {}) or "lora_experts" in config.get("model", {})):
        raise ValueError(f"{src / 'config.json'}: the model has no LoRA to merge (no lora_llm or lora_experts)")

    def fill(tmp: Path) -> None:
        file = src / f"{weights}.safetensors"
        tensors = load_file(file)
        if merge_lora:
            lora = {k: config["model"][k] for k in ("lora_llm", "lora_experts") if k in config["model"]}
            config["model"], tensors = merged_lora_weights(config["model"], tensors, file)
        save_file(tensors, tmp / "model.safetensors", metadata={"source": str(src), "weights": weights})
        tokenizer = config.get("inputs", {}).get("tokenizer", "")
        if tokenizer:
            file = _tokenizer_file(tokenizer)
            if not file.is_file():
                raise FileNotFoundError(f"{file}: the run's tokenizer is gone; it cannot be exported")
            shutil.copy(file, tmp / "tokenizer.json")
        config["exported_from"] = {"checkpoint": str(src), "weights": weights}
        if merge_lora:
            config["exported_from"]["merged_lora"] = lora
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        shutil.copy(src / "norm_stats.json", tmp / "norm_stats.json")

    return _publish(out, fill)


# The openpi LIBERO example's cameras (base, then wrist), under the LeRobot LIBERO dataset keys that acot's LIBERO
# adapter produces; they fill the model's first two cameras, the others are masked out (as openpi does).
LIBERO_CAMERAS = ("observation.images.image", "observation.images.wrist_image")


def openpi_norm_stats(path: str | Path, state_key: str, action_key: str, mode: str = "quantile") -> dict:
    """openpi's norm_stats.json ({"norm_stats": {"state": {mean, std, q01, q99}, "actions": ...}}) -> this
    project's statistics in `mode` (openpi normalizes pi0.5 by quantiles, the official ACoT code by z-score).
    The official ACoT code's files also carry "coarse_actions", the EAR reference's statistics: taken when
    present."""
    path = Path(path)
    try:
        stats = json.loads(path.read_text())["norm_stats"]
        features = {}
        pairs = [("state", state_key), ("actions", action_key)]
        if "coarse_actions" in stats:
            pairs.append(("coarse_actions", REFERENCE_STATS_KEY))
        for theirs, ours in pairs:
            entry = stats[theirs]
            features[ours] = {f: np.asarray(entry[f], dtype=np.float64).reshape(-1).tolist()
                              for f in ("mean", "std", "q01", "q99")}  # fmt: skip
            if len({len(v) for v in features[ours].values()}) != 1:
                raise ValueError(f"{theirs}: mean/std/q01/q99 have different lengths")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: openpi norm stats not found (openpi keeps them under assets/*/)") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not openpi norm stats ({type(exc).__name__}: {exc}); expected "
                         '{"norm_stats": {"state": {...}, "actions": {...}}}') from None  # fmt: skip
    return {"mode": mode, "computed_with": {}, "features": features}


def import_policy(
    source: str | Path,
    out: str | Path,
    norm_stats: str | Path,
    model: str = "pi05",
    size: str = "paper",
    cameras: dict[str, str] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    use_state: bool = True,
    tokenizer: str = "",
) -> Path:
    """A policy folder from pretrained weights (strict: every tensor the preset needs must load) and openpi norm
    stats. cameras: model camera -> frame key (default: LIBERO's). tokenizer: a folder or tokenizer.json file;
    pi0.5 checkpoints need PaliGemma's tokenizer (the byte tokenizer does not match their embeddings)."""
    import torch

    from acot.config import make_config
    from acot.data.dataset import DataConfig, norm_mode_for
    from acot.models import ACoTPolicy
    from acot.models.weights import load_pretrained

    out = _new_folder(out)
    cfg = make_config(model, size)
    stats = openpi_norm_stats(norm_stats, state_key, action_key, norm_mode_for(DataConfig(), cfg))
    cameras = dict(cameras or zip(cfg.image_keys, LIBERO_CAMERAS, strict=False))  # 2 of 2 or 3 cameras
    unknown = sorted(set(cameras) - set(cfg.image_keys))
    if unknown:
        raise KeyError(f"cameras {unknown} are not model cameras; the model's cameras are {list(cfg.image_keys)}")
    action_dim = len(stats["features"][action_key]["mean"])
    if action_dim > cfg.action_dim:
        raise ValueError(f"{norm_stats}: {action_dim} action dims, more than the model's {cfg.action_dim}")
    tok_file = None
    if tokenizer:
        tok_file = _tokenizer_file(tokenizer)
        if not tok_file.is_file():
            raise FileNotFoundError(f"{tok_file}: tokenizer not found")
    with torch.device("cpu"):
        policy = ACoTPolicy(cfg)
    report = load_pretrained(policy, source, strict=True)
    if report.initialized:
        raise ValueError(f"{source} does not cover {len(report.initialized)} tensors of preset {model!r} (e.g. "
                         f"{report.initialized[0]}): import a model the checkpoint fully holds (pi05 from a pi0.5 "
                         "checkpoint), or fine-tune from it with acot train --init-from")  # fmt: skip
    inputs = {
        "cameras": cameras,
        "state_key": state_key,
        "use_state": use_state,
        "action_key": action_key,
        "delta_mask": [],
        "tokenizer": "tokenizer.json" if tok_file else "",
        "prompt_style": "openpi",  # openpi-trained weights saw openpi's prompts
        "action_dim": action_dim,
    }
    origin = {"weights": str(source), "norm_stats": str(norm_stats), "layout": report.layout}
    config = {"model": cfg.to_dict(), "train": {"model": model, "size": size}, "inputs": inputs,
              "imported_from": origin}  # fmt: skip

    def fill(tmp: Path) -> None:
        tensors = {k: v.contiguous() for k, v in policy.state_dict().items()}
        save_file(tensors, tmp / "model.safetensors", metadata={"source": str(source)})
        (tmp / "norm_stats.json").write_text(json.dumps(stats, indent=2))
        if tok_file:
            shutil.copy(tok_file, tmp / "tokenizer.json")
        (tmp / "config.json").write_text(json.dumps(config, indent=2))

    return _publish(out, fill)
