"""Start from pretrained weights: PaliGemma (Hugging Face folders), pi0.5 (openpi's PyTorch conversion and
LeRobot's `pi05` format) and this project's own checkpoints, all from local paths.

Every source is first renamed into this project's parameter names, then loaded with a report of what was
loaded, what starts fresh, and what is missing, unexpected or of the wrong shape. A tensor the model needs
that the source should have but lacks (or has in another shape) is an error: never silently random weights.

Key layouts handled (one loader, rules applied in order):
    LeRobot pi05         model.<openpi key>
    openpi PyTorch       paligemma_with_expert.paligemma.<HF PaliGemma key>
                         paligemma_with_expert.gemma_expert.model.{layers.N.*, norm.*}
                         action_in_proj / action_out_proj / time_mlp_in / time_mlp_out (pi0.5)
                         state_proj / action_time_mlp_in / action_time_mlp_out (pi0)
    HF PaliGemma         model.{vision_tower,multi_modal_projector,language_model}.*   (transformers >= 4.52)
                         vision_tower.vision_model.* / language_model.model.*          (older saves)
    acot checkpoints     this project's names (a step folder: EMA weights)

As in the official ACoT-VLA recipe, the EAR and the action head both start from the pi0.5 action expert; the
ACoT-only modules (IAR, AGP, the reference projector) start fresh.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open


class WeightsError(ValueError):
    pass


# Modules that never exist in a pi0.5 or PaliGemma source: they start from their own initialization.
ACOT_ONLY = ("iar.", "agp.", "ear.ref_proj_in.", "ear.ref_proj_out.")
HEAD_PARTS = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out", "state_proj",
              "action_time_mlp_in", "action_time_mlp_out")  # fmt: skip
IGNORED = (re.compile(r"(^|\.)lm_head\."), re.compile(r"gemma_expert\.model\.embed_tokens\."))


@dataclass
class LoadReport:
    source: str
    layout: str
    loaded: list[str] = field(default_factory=list)
    initialized: list[str] = field(default_factory=list)  # fresh by design (ACoT-only, or absent from a VLM source)
    copied: dict[str, str] = field(default_factory=dict)  # target <- source name (EAR from the pi0.5 expert)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)  # "name: source shape vs model shape"

    def summary(self) -> str:
        counts = (f"{len(self.loaded)} tensors loaded ({len(self.copied)} copied into the EAR), "
                  f"{len(self.initialized)} newly initialized, {len(self.missing)} missing, "
                  f"{len(self.unexpected)} unexpected, {len(self.mismatched)} mismatched")  # fmt: skip
        lines = [f"{self.source} ({self.layout}): {counts}"]
        for name, items in (("missing", self.missing), ("mismatched", self.mismatched),
                            ("unexpected", self.unexpected)):  # fmt: skip
            if items:
                lines.append(f"  {name}: {', '.join(items[:8])}{' ...' if len(items) > 8 else ''}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


# ------------------------------------------------------------------------------------------------ reading
def _safetensors_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    index = path / "model.safetensors.index.json"
    if index.is_file():
        try:
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        except (json.JSONDecodeError, KeyError) as exc:
            raise WeightsError(f"{index}: malformed shard index ({exc})") from None
        missing = [s for s in shards if not (path / s).is_file()]
        if missing:
            raise WeightsError(f"{index}: shards {missing} are missing")
        return [path / s for s in shards]
    for name in ("ema.safetensors", "model.safetensors"):
        if (path / name).is_file():
            return [path / name]
    found = sorted(path.glob("*.safetensors"))
    if not found:
        raise WeightsError(f"{path}: no safetensors weights found")
    return found


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.exists():
        raise WeightsError(f"{path}: not found")
    out: dict[str, torch.Tensor] = {}
    for file in _safetensors_files(path):
        try:
            with safe_open(str(file), framework="pt") as f:
                for key in f.keys():
                    out[key] = f.get_tensor(key)
        except Exception as exc:  # safetensors raises its own error types for corrupt headers
            raise WeightsError(f"{file}: cannot read safetensors ({exc})") from None
    return out


def detect_layout(keys) -> str:
    keys = set(keys)
    if any(k.startswith("model.paligemma_with_expert.") for k in keys):
        return "lerobot_pi05"
    if any(k.startswith("paligemma_with_expert.") for k in keys):
        return "openpi_pytorch"
    if any(k.startswith(("backbone.", "head.")) for k in keys):
        return "acot"
    if any(k.startswith(("model.vision_tower.", "vision_tower.", "model.language_model.", "language_model."))
           for k in keys):  # fmt: skip
        return "hf_paligemma"
    raise WeightsError("unrecognized weight layout: expected PaliGemma, openpi/LeRobot pi0.5 or acot tensor names")


# ------------------------------------------------------------------------------------------------ renaming
def paligemma_name(key: str) -> str:
    """HF PaliGemma (any transformers version) -> this project's PaliGemmaModel names."""
    key = key.removeprefix("model.")
    key = key.replace("vision_tower.vision_model.", "vision_tower.", 1)
    return key.replace("language_model.model.", "language_model.", 1)


def rename(key: str, layout: str) -> str | None:
    """A source tensor name -> this project's, or None for tensors with no counterpart (e.g. lm_head)."""
    if any(p.search(key) for p in IGNORED):
        return None
    if layout == "acot":
        return key
    if layout == "hf_paligemma":
        return "backbone.paligemma." + paligemma_name(key)
    if layout == "lerobot_pi05":
        key = key.removeprefix("model.")
    if key.startswith("paligemma_with_expert.paligemma."):
        return "backbone.paligemma." + paligemma_name(key.removeprefix("paligemma_with_expert.paligemma."))
    if key.startswith("paligemma_with_expert.gemma_expert.model."):
        return "head.expert." + key.removeprefix("paligemma_with_expert.gemma_expert.model.")
    if key.split(".")[0] in HEAD_PARTS:
        return "head." + key
    return key  # reported as unexpected


def _fresh(name: str, layout: str) -> bool:
    if name.startswith(ACOT_ONLY):
        return True
    return layout == "hf_paligemma" and not name.startswith("backbone.")


# ------------------------------------------------------------------------------------------------ loading
def load_pretrained(model: torch.nn.Module, path: str | Path, strict: bool = True) -> LoadReport:
    """Load a pretrained source into `model` (an ACoTPolicy); -> the report. Raises WeightsError (with the
    report) when a required tensor is missing or has the wrong shape, unless strict=False."""
    path = Path(path)
    if path.is_dir() and (path / "train_state.json").is_file():  # one of our step folders: its EMA weights
        path = path / "ema.safetensors"
    if path.is_dir() and hasattr(model, "backbone"):
        check_paligemma_config(path, model.backbone.paligemma.config.to_dict())
    source = read_tensors(path)
    layout = detect_layout(source)
    report = LoadReport(str(path), layout)
    own = model.state_dict()
    renamed: dict[str, torch.Tensor] = {}
    for key, tensor in source.items():
        name = rename(key, layout)
        if name is None:
            continue
        if name not in own:
            report.unexpected.append(key)
            continue
        renamed[name] = tensor
    # The EAR (when the model has one) starts from the pi0.5 action expert, like the head.
    if not any(k.startswith("ear.") for k in renamed):
        for name in own:
            if name.startswith("ear.denoiser."):
                src = "head." + name.removeprefix("ear.denoiser.")
                if src in renamed:
                    renamed[name] = renamed[src]
                    report.copied[name] = src
    new_state = {}
    for name, target in own.items():
        if name in renamed:
            t = renamed[name]
            if tuple(t.shape) != tuple(target.shape):
                report.mismatched.append(f"{name}: {tuple(t.shape)} vs {tuple(target.shape)}")
                continue
            new_state[name] = t.to(target.dtype)
            report.loaded.append(name)
        elif _fresh(name, layout):
            report.initialized.append(name)
        else:
            report.missing.append(name)
    if strict and (report.missing or report.mismatched):
        raise WeightsError(f"cannot initialize from {path}:\n{report.summary()}")
    model.load_state_dict(new_state, strict=False)
    return report


def check_paligemma_config(path: str | Path, hf_config: dict) -> None:
    """The folder's config.json must describe the model's VLM geometry (a clear error otherwise)."""
    file = Path(path) / "config.json"
    if not file.is_file():
        return
    try:
        theirs = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{file}: not valid JSON ({exc})") from None
    if theirs.get("model_type") != "paligemma":
        return
    text, vision = theirs.get("text_config", {}), theirs.get("vision_config", {})
    want_text, want_vision = hf_config["text_config"], hf_config["vision_config"]
    diffs = {f"text_config.{k}": (text.get(k), want_text[k])
             for k in ("hidden_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads", "head_dim")
             if k in text and text.get(k) != want_text[k]}  # fmt: skip
    diffs |= {f"vision_config.{k}": (vision.get(k), want_vision[k])
              for k in ("hidden_size", "num_hidden_layers", "patch_size", "image_size")
              if k in vision and vision.get(k) != want_vision[k]}  # fmt: skip
    if diffs:
        raise WeightsError(f"{file}: PaliGemma geometry (folder, model) differs: {diffs}; choose the matching size")
