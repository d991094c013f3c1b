"""Start from pretrained weights: PaliGemma (Hugging Face folders), pi0.5 (openpi's PyTorch conversion and
LeRobot's `pi05` format) and this project's own checkpoints, all from local paths.

Every source is first renamed into this project's parameter names, then loaded with a report of what was
loaded, what starts fresh, and what is missing, unexpected or of the wrong shape. A tensor the model needs
that the source should have but lacks (or has in another shape) is an error: never silently random weights.

Key layouts handled (one loader, rules applied in order):
    LeRobot pi05         model.<openpi key>   (LeRobot's own saves; the pi0.5 files it publishes use openpi's keys)
    openpi PyTorch       paligemma_with_expert.paligemma.<HF PaliGemma key>
                         paligemma_with_expert.gemma_expert.model.{layers.N.*, norm.*}
                         action_in_proj / action_out_proj / time_mlp_in / time_mlp_out (pi0.5)
                         state_proj / action_time_mlp_in / action_time_mlp_out (pi0)
    HF PaliGemma         model.{vision_tower,multi_modal_projector,language_model}.*   (transformers >= 4.52)
                         vision_tower.vision_model.* / language_model.model.*          (older saves)
    acot checkpoints     this project's names (a step folder: EMA weights)
    JAX param trees      orbax `params` flattened with "/" (scripts/convert_jax_checkpoint.py writes them):
                         the official ACoT-VLA's (`official_acot`: coarse_* and a 3-expert Gemma) and openpi's
                         pi0 / pi0.5 (`openpi_jax`), LoRA factors folded in (or, into a model with LoRA on
                         that stack, loaded unmerged); see acot.models.jax_tree

Two properties of real sources need care:
  - PaliGemma ties its token embedding to `lm_head`. Writers that deduplicate shared tensors
    (`safetensors.torch.save_model`, used by openpi's conversion and LeRobot <= 0.6, and huggingface_hub's
    `save_torch_state_dict`, used by LeRobot since) store only `...paligemma.lm_head.weight` of a tied pair
    and name `embed_tokens` as its alias in the file's metadata (converted and published pi0.5 files; LeRobot
    0.6.1's own pi05 unties the two, so its saves hold both and the stored embed_tokens wins). The embedding is
    read through that alias, or, in a file without it, from the VLM's lm_head (as LeRobot's loader does); the
    report lists it under `tied`.
  - Hugging Face's PaliGemma checkpoints pad the token table to 257216 rows; pi0 uses the first 257152
    (256000 Gemma + 1024 location + 128 segmentation tokens). A larger table keeps its first rows (`truncated`
    in the report); a smaller one is an error.

As in the official ACoT-VLA recipe, the EAR and the action head both start from the pi0.5 action expert; the
ACoT-only modules (IAR, AGP) start fresh; the EAR's action_in_proj, which also embeds Z_ex, comes from pi0.5's.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from acot.models.jax_tree import jax_state
from acot.models.weight_io import (  # noqa: F401  (re-exported: the loader's public names)
    ACOT_ONLY,
    HEAD_PARTS,
    TOKEN_EMBEDDING,
    LoadReport,
    Source,
    WeightsError,
    check_float,
    read_source,
    read_tensors,
)

IGNORED = (re.compile(r"(^|\.)lm_head\."), re.compile(r"gemma_expert\.model\.embed_tokens\."))
# The VLM's lm_head in each layout (after LeRobot's `model.` prefix is removed): PaliGemma ties it to the table.
VLM_LM_HEADS = ("paligemma_with_expert.paligemma.lm_head.weight", "lm_head.weight", "language_model.lm_head.weight")


def detect_layout(keys) -> str:
    keys = set(keys)
    if any("/" in k for k in keys):  # a flattened JAX param tree
        if any(k.startswith(("coarse_action_in_proj/", "PaliGemma/llm/layers/attn/q_einsum_2/")) for k in keys):
            return "official_acot"
        if any(k.startswith("PaliGemma/") for k in keys):
            return "openpi_jax"
        raise WeightsError("a '/'-named (JAX) param tree without PaliGemma/...: neither an official ACoT-VLA nor an "
                           "openpi pi0 / pi0.5 tree")  # fmt: skip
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


def is_vlm_lm_head(key: str, layout: str) -> bool:
    if layout == "acot":
        return False
    return (key.removeprefix("model.") if layout == "lerobot_pi05" else key) in VLM_LM_HEADS


def _fresh(name: str, layout: str) -> bool:
    if name.startswith(ACOT_ONLY) or name.endswith((".lora_a", ".lora_b")):  # LoRA factors absent: their init
        return True
    return layout == "hf_paligemma" and not name.startswith("backbone.")


# ------------------------------------------------------------------------------------------------ matching
def match_names(source: Source, layout: str, own: dict, report: LoadReport) -> dict[str, str]:
    """-> {model name: stored source name}. A name the writer deduplicated resolves to the tensor it shares."""
    origin: dict[str, str] = {}
    names = {key: key for key in source.tensors} | source.aliases
    for key, stored in names.items():
        name = rename(key, layout)
        if name is None:
            continue
        if name not in own:
            report.unexpected.append(key)
            continue
        origin[name] = stored
        if stored != key:
            report.tied[name] = stored
    return origin


def tie_token_embedding(source: Source, layout: str, origin: dict[str, str], report: LoadReport) -> None:
    """A source that stores PaliGemma's lm_head but no embedding (and no alias for it) is a tied pair written by
    a tool that dropped the metadata; LeRobot's loader fills the embedding from the lm_head the same way."""
    if TOKEN_EMBEDDING in origin:
        return
    heads = [key for key in source.tensors if is_vlm_lm_head(key, layout)]
    if heads:
        origin[TOKEN_EMBEDDING] = report.tied[TOKEN_EMBEDDING] = heads[0]


def copy_expert_into_ear(own: dict, origin: dict[str, str], report: LoadReport) -> None:
    """The EAR (when the model has one and the source has none) starts from the pi0.5 action expert, like the head."""
    if any(name.startswith("ear.") for name in origin):
        return
    for name in own:
        if name.startswith("ear.denoiser."):
            src = "head." + name.removeprefix("ear.denoiser.")
            if src in origin:
                origin[name] = origin[src]
                report.copied[name] = src


# ------------------------------------------------------------------------------------------------ fitting


def leading_rows(name: str, tensor: torch.Tensor, target: torch.Tensor) -> torch.Tensor | None:
    """The first rows of a larger token table whose extra rows are a pure tail (same width, more rows): HF's
    PaliGemma pads pi0's 257152 tokens to 257216 rows, and token i is row i in both. None when not so."""
    if name != TOKEN_EMBEDDING or tensor.ndim != 2 or tensor.shape[1:] != target.shape[1:]:
        return None
    if tensor.shape[0] <= target.shape[0]:
        return None
    return tensor[: target.shape[0]]


def fit_tensors(source: Source, origin: dict[str, str], own: dict, report: LoadReport) -> dict[str, torch.Tensor]:
    """-> the model's new state (in the model's dtypes); mismatches, missing and fresh tensors go to the report."""
    new_state = {}
    for name, target in own.items():
        if name not in origin:
            (report.initialized if _fresh(name, report.layout) else report.missing).append(name)
            continue
        key = origin[name]
        tensor = source.tensors[key]
        check_float(name, tensor, target, key, source.files[key])
        if tensor.shape != target.shape:
            rows = leading_rows(name, tensor, target)
            if rows is None:
                report.mismatched.append(f"{name}: {tuple(tensor.shape)} vs {tuple(target.shape)}")
                continue
            report.truncated[name] = f"{tensor.shape[0]} -> {target.shape[0]} rows"
            tensor = rows
        new_state[name] = tensor.to(target.dtype)
        report.loaded.append(name)
    return new_state


# ------------------------------------------------------------------------------------------------ loading
def load_pretrained(model: torch.nn.Module, path: str | Path, strict: bool = True) -> LoadReport:
    """Load a pretrained source into `model` (an ACoTPolicy); -> the report. Raises WeightsError (with the
    report) when a required tensor is missing or has the wrong shape, unless strict=False. A corrupt file, a
    non-float tensor where floats are needed, or a folder config of another geometry is an error either way."""
    path = Path(path)
    if path.is_dir() and (path / "train_state.json").is_file():  # one of our step folders: its EMA weights
        path = path / "ema.safetensors"
    notes = []
    if path.is_dir() and hasattr(model, "backbone"):
        notes = check_paligemma_config(path, model.backbone.paligemma.config.to_dict())
    source = read_source(path)
    layout = detect_layout(source.tensors)
    report = LoadReport(str(path), layout, notes=notes)
    own = model.state_dict()
    unknown: list[str] = []
    if layout in ("official_acot", "openpi_jax"):
        new_state, unknown = jax_state(source, model, report)
    else:
        origin = match_names(source, layout, own, report)
        tie_token_embedding(source, layout, origin, report)
        copy_expert_into_ear(own, origin, report)
        new_state = fit_tensors(source, origin, own, report)
    if strict and (report.missing or report.mismatched or unknown):
        extra = f"\n  unknown names in the {layout} tree: {', '.join(unknown[:8])}{' ...' if len(unknown) > 8 else ''}"
        raise WeightsError(f"cannot initialize from {path}:\n{report.summary()}{extra if unknown else ''}")
    # load_state_dict copies into the model's own parameters: the source tensors are never written.
    model.load_state_dict(new_state, strict=False)
    return report


def check_paligemma_config(path: str | Path, hf_config: dict) -> list[str]:
    """The folder's config.json must describe the model's VLM geometry (a clear error otherwise); -> notes on
    what differs but still loads (a larger vocabulary, whose tail is dropped)."""
    file = Path(path) / "config.json"
    if not file.is_file():
        return []
    try:
        theirs = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{file}: not valid JSON ({exc})") from None
    if not isinstance(theirs, dict):
        raise WeightsError(f"{file}: not a JSON object")
    if theirs.get("model_type") != "paligemma":
        return []
    text, vision = theirs.get("text_config") or {}, theirs.get("vision_config") or {}
    if not isinstance(text, dict) or not isinstance(vision, dict):
        raise WeightsError(f"{file}: text_config and vision_config must be JSON objects")
    want_text, want_vision = hf_config["text_config"], hf_config["vision_config"]
    diffs = {f"text_config.{k}": (text.get(k), want_text[k])
             for k in ("hidden_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads", "head_dim")
             if k in text and text.get(k) != want_text[k]}  # fmt: skip
    diffs |= {f"vision_config.{k}": (vision.get(k), want_vision[k])
              for k in ("hidden_size", "num_hidden_layers", "patch_size", "image_size")
              if k in vision and vision.get(k) != want_vision[k]}  # fmt: skip
    if diffs:
        raise WeightsError(f"{file}: PaliGemma geometry (folder, model) differs: {diffs}; choose the matching size")
    return check_vocab_size(file, text.get("vocab_size"), want_text["vocab_size"])


def check_vocab_size(file: Path, theirs: int | None, ours: int) -> list[str]:
    """A larger vocabulary loads its first `ours` rows (HF pads PaliGemma's table past pi0's 257152 tokens); a
    smaller one would leave token ids without an embedding."""
    if theirs is None or theirs == ours:
        return []
    if not isinstance(theirs, int):
        raise WeightsError(f"{file}: text_config.vocab_size is {theirs!r}, not a number")
    if theirs < ours:
        raise WeightsError(f"{file}: text_config.vocab_size {theirs} is smaller than the model's {ours}: token "
                           f"ids {theirs}..{ours - 1} would have no embedding; choose a source with the full "
                           "vocabulary")  # fmt: skip
    return [f"text_config.vocab_size {theirs} > the model's {ours}: the token embedding's last {theirs - ours} rows "
            "(padding past the tokenizer's ids) are truncated"]  # fmt: skip
