"""A checkpoint of the LeRobot plugin (`lerobot-train --policy.type=acot`) as this project's policy folder.

    python -m acot.training.from_lerobot OUTPUTS/train/RUN/checkpoints/last/pretrained_model OUT

LeRobot writes `pretrained_model/` with config.json (ACoTConfig, type "acot"), model.safetensors (this project's
parameter names under `model.`) and its processor pipelines, whose normalizer step holds the dataset statistics
the policy was trained with. OUT is the folder `acot export` writes (config.json, model.safetensors,
norm_stats.json, tokenizer.json when a local one was used), so `acot eval OUT`, `acot serve OUT` and
`CheckpointPolicy(OUT)` run the LeRobot-trained model with the same inputs and outputs as the plugin.

Needs neither lerobot nor its Python: the files are JSON and safetensors. The plugin normalizes the EAR reference
with the action statistics (LeRobot has one set); the statistics written here have no separate reference entry,
which is how `Normalizer.reference_key` reads that. Delta actions are not part of the plugin (its actions are the
dataset's), so the folder's delta mask is empty.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, load_model, save_file
from torch import nn

from acot.config import ModelConfig
from acot.data.transforms import FeatureStats, Normalizer
from acot.files import read_json
from acot.models import ACoTPolicy
from acot.training.export import _new_folder, _publish
from acot.training.train import override, recipe_model

# ACoTConfig fields that decide the model (LeRobot's flat `--policy.*` options; 0 / None = the preset's).
MODEL_FIELDS = ("preset", "size", "head_horizon", "ref_horizon", "ref_shift", "freeze_llm", "train_llm_embedder")
STATE_KEY, ACTION_KEY = "observation.state", "action"
# LeRobot's NormalizationMode values -> this project's Normalizer modes (the two both implement).
NORM_MODES = {"MEAN_STD": "mean_std", "QUANTILES": "quantile"}
PREPROCESSOR = "policy_preprocessor.json"


class LeRobotCheckpointError(ValueError):
    pass


def model_config_of(fields: dict) -> ModelConfig:
    """ACoTConfig fields (the object's or its config.json's) -> the ModelConfig: the preset as `acot train --model
    PRESET` starts from it (recipe_model), with the options set to other than 0 / None replacing its fields."""
    missing = sorted(set(MODEL_FIELDS) - set(fields))
    if missing:
        raise LeRobotCheckpointError(f"acot policy config lacks {missing}")
    for name in ("head_horizon", "ref_horizon", "ref_shift"):
        if not isinstance(fields[name], int) or fields[name] < 0:
            raise ValueError(f"ACoTConfig.{name} must be 0 (the preset's) or positive, got {fields[name]!r}")
    paths = {"head_horizon": "head.horizon", "ref_horizon": "reference.horizon", "ref_shift": "reference.shift"}
    changes = {path: fields[name] for name, path in paths.items() if fields[name]}
    if fields["freeze_llm"] is not None:
        changes["freeze_llm"] = bool(fields["freeze_llm"])
    changes["freeze_llm_embedder"] = not fields["train_llm_embedder"]
    return override(recipe_model(fields["preset"], fields["size"]), changes)


_NOT_FOUND = "file not found: not a LeRobot pretrained_model folder"


def read_normalizer(folder: Path) -> Normalizer:
    """The statistics and mode of the preprocessor's normalizer step."""
    pipeline = read_json(folder / PREPROCESSOR, LeRobotCheckpointError, _NOT_FOUND)
    steps = [s for s in pipeline.get("steps", []) if s.get("registry_name") == "normalizer_processor"]
    if len(steps) != 1:
        raise LeRobotCheckpointError(f"{folder / PREPROCESSOR}: expected one normalizer_processor step, got {steps}")
    step = steps[0]
    modes = {t: step["config"]["norm_map"].get(t, "IDENTITY") for t in ("STATE", "ACTION")}
    unsupported = {t: m for t, m in modes.items() if m not in NORM_MODES}
    if unsupported or modes["STATE"] != modes["ACTION"]:
        raise LeRobotCheckpointError(
            f"{folder / PREPROCESSOR}: normalization {modes}; acot policies take one of {sorted(NORM_MODES)} for "
            "both state and action"
        )
    state_file = folder / step.get("state_file", "")
    if not step.get("state_file") or not state_file.is_file():
        raise LeRobotCheckpointError(f"{folder}: the normalizer's statistics file {step.get('state_file')} is missing")
    tensors = load_file(state_file)
    stats = {}
    for key in (STATE_KEY, ACTION_KEY):
        names = {f: f"{key}.{f}" for f in ("mean", "std", "q01", "q99")}
        if not any(n in tensors for n in names.values()):
            continue  # a policy without state
        absent = [n for n in names.values() if n not in tensors]
        if absent:
            raise LeRobotCheckpointError(f"{state_file}: statistics {absent} missing")
        stats[key] = FeatureStats(*(tensors[names[f]].double().numpy() for f in ("mean", "std", "q01", "q99")))
    if ACTION_KEY not in stats:
        raise LeRobotCheckpointError(f"{state_file}: no statistics for {ACTION_KEY!r}")
    return Normalizer(stats, NORM_MODES[modes["ACTION"]], meta={"source": "lerobot"})


class _Wrapped(nn.Module):
    """The plugin policy's parameter layout (`model.` + this project's names), to read its file strictly."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.model = ACoTPolicy(cfg)


def import_lerobot_policy(folder: str | Path, out: str | Path) -> Path:
    """LeRobot `pretrained_model/` of an acot policy -> an exported policy folder at OUT (made, never overwritten)."""
    folder = Path(folder)
    config = read_json(folder / "config.json", LeRobotCheckpointError, _NOT_FOUND)
    if config.get("type") != "acot":
        raise LeRobotCheckpointError(f"{folder / 'config.json'}: policy type {config.get('type')!r}, not 'acot'")
    model_cfg = model_config_of(config)
    cameras = config.get("cameras") or {}
    if not cameras:
        raise LeRobotCheckpointError(f"{folder / 'config.json'}: no camera map (written by the plugin policy)")
    action = (config.get("output_features") or {}).get(ACTION_KEY)
    if action is None:
        raise LeRobotCheckpointError(f"{folder / 'config.json'}: no {ACTION_KEY!r} output feature")
    normalizer = read_normalizer(folder)
    if config["use_state"] and STATE_KEY not in normalizer.stats:
        raise LeRobotCheckpointError(f"{folder}: use_state is set but there are no {STATE_KEY!r} statistics")
    weights = folder / "model.safetensors"
    if not weights.is_file():
        raise LeRobotCheckpointError(f"{weights} not found")
    wrapped = _Wrapped(model_cfg)
    load_model(wrapped, str(weights), strict=True)  # every tensor present, nothing else (shared ones resolved)
    tokenizer = config.get("tokenizer", "")
    spec = {
        "cameras": dict(cameras),
        "state_key": STATE_KEY,
        "use_state": bool(config["use_state"]),
        "action_key": ACTION_KEY,
        "delta_mask": [],
        "tokenizer": tokenizer,
        "prompt_style": config["prompt_style"],
        "action_dim": int(action["shape"][-1]),
    }
    train = {k: config[k] for k in MODEL_FIELDS} | {"model": config["preset"], "source": str(folder)}
    out = _new_folder(out)

    def fill(tmp: Path) -> None:
        tensors = {k: v.detach().contiguous() for k, v in wrapped.model.state_dict().items()}
        save_file(tensors, tmp / "model.safetensors")
        doc = {"model": model_cfg.to_dict(), "train": train, "inputs": spec, "lerobot_config": config}
        (tmp / "config.json").write_text(json.dumps(doc, indent=2))
        normalizer.save(tmp / "norm_stats.json")
        if tokenizer:
            src = Path(tokenizer) / "tokenizer.json" if Path(tokenizer).is_dir() else Path(tokenizer)
            if not src.is_file():
                raise LeRobotCheckpointError(f"the policy's tokenizer {src} is not there to copy")
            shutil.copy2(src, tmp / "tokenizer.json")

    return _publish(out, fill)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pretrained_model", help="LeRobot checkpoint folder (.../checkpoints/STEP/pretrained_model)")
    parser.add_argument("out", help="policy folder to write (must not exist)")
    args = parser.parse_args(argv)
    torch.set_grad_enabled(False)
    out = import_lerobot_policy(args.pretrained_model, args.out)
    stats = json.loads((out / "norm_stats.json").read_text())
    print(f"wrote {out} ({stats['mode']} statistics of {sorted(stats['features'])}); `acot eval {out}` runs it")


if __name__ == "__main__":
    main()
