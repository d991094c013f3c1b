"""What every weight importer shares: the error type, the load report, reading safetensors sources (files,
sharded folders, the aliases of tensors their writer deduplicated) and the names of the tensors that need care."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open


class WeightsError(ValueError):
    pass


# Modules that never exist in a pi0.5 or PaliGemma source: they start from their own initialization.
ACOT_ONLY = ("iar.", "agp.")
HEAD_PARTS = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out", "state_proj",
              "action_time_mlp_in", "action_time_mlp_out")  # fmt: skip

# The VLM's token table: the one tensor that may come from a tied lm_head, and the one whose tail may be dropped.
TOKEN_EMBEDDING = "backbone.paligemma.language_model.embed_tokens.weight"


@dataclass
class LoadReport:
    source: str
    layout: str
    loaded: list[str] = field(default_factory=list)
    initialized: list[str] = field(default_factory=list)  # fresh by design (ACoT-only, or absent from a VLM source)
    copied: dict[str, str] = field(default_factory=dict)  # target <- source name (EAR from the pi0.5 expert)
    tied: dict[str, str] = field(default_factory=dict)  # target <- the stored tensor it is tied to (lm_head)
    truncated: dict[str, str] = field(default_factory=dict)  # target: "source rows -> model rows"
    folded: dict[str, str] = field(default_factory=dict)  # source dense tensor: the LoRA product added to it
    notes: list[str] = field(default_factory=list)  # what the source's config.json says about the load
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)  # "name: source shape vs model shape"

    def summary(self) -> str:
        counts = (f"{len(self.loaded)} tensors loaded ({len(self.copied)} copied into the EAR, {len(self.tied)} "
                  f"tied, {len(self.truncated)} truncated, {len(self.folded)} with LoRA folded in), "
                  f"{len(self.initialized)} newly initialized, "
                  f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                  f"{len(self.mismatched)} mismatched")  # fmt: skip
        lines = [f"{self.source} ({self.layout}): {counts}"]
        lines += [f"  tied: {name} <- {src}" for name, src in self.tied.items()]
        lines += [f"  truncated: {name}: {rows}" for name, rows in self.truncated.items()]
        lines += [f"  folded: {name} += {how}" for name, how in self.folded.items()]
        lines += [f"  note: {note}" for note in self.notes]
        for name, items in (("missing", self.missing), ("mismatched", self.mismatched),
                            ("unexpected", self.unexpected)):  # fmt: skip
            if items:
                lines.append(f"  {name}: {', '.join(items[:8])}{' ...' if len(items) > 8 else ''}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


# ------------------------------------------------------------------------------------------------ reading
@dataclass
class Source:
    """A source's stored tensors, the file each came from (for errors), and the names its writer deduplicated."""

    tensors: dict[str, torch.Tensor]
    files: dict[str, Path]
    aliases: dict[str, str]  # a name the file does not store -> the stored tensor it shares memory with
    metadata: dict[str, str] = field(default_factory=dict)  # the files' safetensors metadata, merged


def _safetensors_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    index = path / "model.safetensors.index.json"
    if index.is_file():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise WeightsError(f"{index}: malformed shard index ({exc!r})") from None
        if not isinstance(weight_map, dict):
            raise WeightsError(f"{index}: malformed shard index (weight_map is not a mapping of names to files)")
        shards = sorted(set(weight_map.values()))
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


def _aliases(metadata: dict[str, str], stored: set[str]) -> dict[str, str]:
    """save_model / save_torch_state_dict drop all but one name of tensors sharing memory and record each dropped
    name as a metadata entry `dropped -> kept`; other metadata (e.g. `format: pt`) names no stored tensor."""
    return {k: v for k, v in metadata.items() if k not in stored and v in stored}


def read_source(path: str | Path) -> Source:
    """Every tensor of a file, a sharded folder or a folder's weights file. Corrupt files are a WeightsError
    naming the file. The files are only read (get_tensor gives tensors of their own, not views of the file)."""
    path = Path(path)
    if not path.exists():
        raise WeightsError(f"{path}: not found")
    source = Source({}, {}, {})
    for file in _safetensors_files(path):
        try:
            with safe_open(str(file), framework="pt") as f:
                keys = set(f.keys())
                source.metadata |= f.metadata() or {}
                source.aliases |= _aliases(f.metadata() or {}, keys)
                for key in keys:
                    source.tensors[key] = f.get_tensor(key)
                    source.files[key] = file
        except Exception as exc:  # safetensors raises its own error types for corrupt headers and truncated data
            raise WeightsError(f"{file}: cannot read safetensors ({exc})") from None
    return source


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """The stored tensors only (no aliases): for callers that just want a source's state dict."""
    return read_source(path).tensors


def check_float(name: str, tensor: torch.Tensor, target: torch.Tensor, key: str, file: Path) -> None:
    """Casting integers (a quantized table, say) into float parameters would load nonsense without a sound."""
    if target.is_floating_point() and not tensor.is_floating_point():
        raise WeightsError(f"{file}: {key} is {tensor.dtype}, but {name} needs floating-point values (a quantized "
                           "checkpoint? dequantize it first)")  # fmt: skip
