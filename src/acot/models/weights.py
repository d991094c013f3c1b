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
    official ACoT-VLA    the JAX param tree of the official code (AgibotTech/ACoT-VLA, flax nnx on openpi) flattened
                         with "/" (scripts/convert_official_acot.py writes it from an orbax checkpoint):
                         PaliGemma/{img,llm}/..., coarse_* (EAR), action_* / time_mlp_* (head), the AGP and IAR
                         modules by their own names; its scanned layers are unstacked and its einsum / LinearGeneral
                         kernels reshaped onto this project's names (`official_acot`, see `official_plan`)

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

import functools
import json
import re
from collections.abc import Callable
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
IGNORED = (re.compile(r"(^|\.)lm_head\."), re.compile(r"gemma_expert\.model\.embed_tokens\."))
# The VLM's token table: the one tensor that may come from a tied lm_head, and the one whose tail may be dropped.
TOKEN_EMBEDDING = "backbone.paligemma.language_model.embed_tokens.weight"
# The VLM's lm_head in each layout (after LeRobot's `model.` prefix is removed): PaliGemma ties it to the table.
VLM_LM_HEADS = ("paligemma_with_expert.paligemma.lm_head.weight", "lm_head.weight", "language_model.lm_head.weight")


@dataclass
class LoadReport:
    source: str
    layout: str
    loaded: list[str] = field(default_factory=list)
    initialized: list[str] = field(default_factory=list)  # fresh by design (ACoT-only, or absent from a VLM source)
    copied: dict[str, str] = field(default_factory=dict)  # target <- source name (EAR from the pi0.5 expert)
    tied: dict[str, str] = field(default_factory=dict)  # target <- the stored tensor it is tied to (lm_head)
    truncated: dict[str, str] = field(default_factory=dict)  # target: "source rows -> model rows"
    notes: list[str] = field(default_factory=list)  # what the source's config.json says about the load
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)  # "name: source shape vs model shape"

    def summary(self) -> str:
        counts = (f"{len(self.loaded)} tensors loaded ({len(self.copied)} copied into the EAR, {len(self.tied)} "
                  f"tied, {len(self.truncated)} truncated), {len(self.initialized)} newly initialized, "
                  f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                  f"{len(self.mismatched)} mismatched")  # fmt: skip
        lines = [f"{self.source} ({self.layout}): {counts}"]
        lines += [f"  tied: {name} <- {src}" for name, src in self.tied.items()]
        lines += [f"  truncated: {name}: {rows}" for name, rows in self.truncated.items()]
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


def detect_layout(keys) -> str:
    keys = set(keys)
    if any("/" in k for k in keys):  # a flattened JAX param tree
        if any(k.startswith(("coarse_action_in_proj/", "PaliGemma/llm/layers/attn/q_einsum_2/")) for k in keys):
            return "official_acot"
        raise WeightsError("a '/'-named (JAX) param tree without the official ACoT-VLA's coarse action expert: only "
                           "official ACoT-VLA trees load directly; convert openpi JAX pi0 / pi0.5 checkpoints with "
                           "openpi's convert_jax_model_to_pytorch.py first")  # fmt: skip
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
    if name.startswith(ACOT_ONLY):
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
def check_float(name: str, tensor: torch.Tensor, target: torch.Tensor, key: str, file: Path) -> None:
    """Casting integers (a quantized table, say) into float parameters would load nonsense without a sound."""
    if target.is_floating_point() and not tensor.is_floating_point():
        raise WeightsError(f"{file}: {key} is {tensor.dtype}, but {name} needs floating-point values (a quantized "
                           "checkpoint? dequantize it first)")  # fmt: skip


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


# ------------------------------------------------------------------------------------------------ official ACoT
# The official model's Gemma is one 3-expert mixture: no suffix = the VLM, `_1` = the coarse expert (EAR),
# `_2` = the action expert (head); our stacks by the same index.
OFFICIAL_STACKS = {"backbone.paligemma.language_model": "", "ear.denoiser.expert": "_1", "head.expert": "_2"}
OFFICIAL_DENOISERS = {"ear.denoiser.": "coarse_", "head.": ""}  # coarse_action_in_proj, ... vs action_in_proj, ...
OFFICIAL_VISION = "PaliGemma/img/Transformer/encoderblock/"
# Every parameter name the official ACOT_VLA (any of its variants) has. A name outside these is unknown (a typo, a
# LoRA weight, another model's tree): an error, never silently dropped. A known name the preset does not use (the
# coarse expert, which the official code always builds, in an IAR-only model) is only reported as unexpected.
KNOWN_OFFICIAL = re.compile("|".join([
    r"PaliGemma/img/(embedding/(kernel|bias)|pos_embedding|head/(kernel|bias)|Transformer/encoder_norm/(scale|bias)"
    r"|Transformer/encoderblock/(LayerNorm_[01]/(scale|bias)|MlpBlock_0/Dense_[01]/(kernel|bias)"
    r"|MultiHeadDotProductAttention_0/(query|key|value|out)/(kernel|bias)))",
    r"PaliGemma/llm/embedder/input_embedding",
    r"PaliGemma/llm/layers/attn/(q_einsum|kv_einsum|attn_vec_einsum)(_[12])?/w",
    r"PaliGemma/llm/layers/mlp(_[12])?/(gating_einsum|linear)",
    r"PaliGemma/llm/(layers/pre_attention_norm|layers/pre_ffw_norm|final_norm)(_[12])?/(scale|Dense_0/(kernel|bias))",
    r"(coarse_)?(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out|action_time_mlp_in|action_time_mlp_out)"
    r"/(kernel|bias)",
    r"state_proj/(kernel|bias)",
    r"(explicit_action_reasoner|implicit_action_reasoner_interact|action_reasoning_fusion)"
    r"/(q_proj|kv_proj|fc_out|attn/(query|key|value|out))/(kernel|bias)",
    r"action_reasoning_fusion/fc[123]/(kernel|bias)",
    r"(explicit|implicit)_action_reason_proj/(kernel|bias)",
    r"implicit_action_reasoner/(query_params/\d+|(q|k|v|out)_proj/\d+/(kernel|bias))",
]))  # fmt: skip


@dataclass
class OfficialTensor:
    """One tensor of the official tree: its shape there, and the model tensors cut from it (name, transform)."""

    shape: tuple[int, ...]
    targets: list[tuple[str, Callable[[torch.Tensor], torch.Tensor]]] = field(default_factory=list)


def _transposed(w: torch.Tensor) -> torch.Tensor:
    return w.T


def _same(w: torch.Tensor) -> torch.Tensor:
    return w


def _layer(i: int, fn: Callable) -> Callable:
    """Layer i of a scanned (stacked) official tensor, then fn."""
    return lambda w: fn(w[i])


def _official_linear(name: str, shape: tuple[int, ...], base: str) -> tuple[str, tuple[int, ...], Callable]:
    """An nn.Linear tensor -> the flax Dense / nnx.Linear one: kernel "in out" (the transpose of weight), bias."""
    if name.endswith(".weight"):
        return f"{base}/kernel", (shape[1], shape[0]), _transposed
    return f"{base}/bias", shape, _same


def _official_gemma(rest: str, shape: tuple[int, ...], suffix: str, g) -> tuple[str, tuple[int, ...], Callable] | None:
    """A tensor of one of our Gemma stacks (`rest` after the stack prefix) -> the official stacked tensor, with the
    layer cut out and the einsum reshaped: q_einsum "L N D H", kv_einsum "L 2 K D H", attn_vec_einsum "L N H D",
    gating_einsum "L 2 D F", linear "L F D", norms "L D" (scale) or Dense "L D 3D" (adaRMS)."""
    llm = "PaliGemma/llm/"
    n, k, h, depth = g.num_heads, g.num_kv_heads, g.head_dim, g.depth
    if rest in ("norm.weight", "norm.dense.weight", "norm.dense.bias"):
        leaf = {"norm.weight": "scale", "norm.dense.weight": "Dense_0/kernel", "norm.dense.bias": "Dense_0/bias"}[rest]
        fn = _transposed if rest == "norm.dense.weight" else _same
        return f"{llm}final_norm{suffix}/{leaf}", shape[::-1] if fn is _transposed else shape, fn
    m = re.fullmatch(r"layers\.(\d+)\.(.+)", rest)
    if m is None:
        return None
    i, part = int(m.group(1)), m.group(2)
    pick = functools.partial(_layer, i)
    if part == "self_attn.q_proj.weight":  # (N H, D) <- (N, D, H)
        d = shape[1]
        return (f"{llm}layers/attn/q_einsum{suffix}/w", (depth, n, d, h),
                pick(lambda w: w.transpose(1, 2).reshape(n * h, d)))  # fmt: skip
    if part in ("self_attn.k_proj.weight", "self_attn.v_proj.weight"):  # (K H, D) <- (2, K, D, H)
        d, j = shape[1], 0 if part.startswith("self_attn.k") else 1
        return (f"{llm}layers/attn/kv_einsum{suffix}/w", (depth, 2, k, d, h),
                pick(lambda w: w[j].transpose(1, 2).reshape(k * h, d)))  # fmt: skip
    if part == "self_attn.o_proj.weight":  # (D, N H) <- (N, H, D)
        d = shape[0]
        return f"{llm}layers/attn/attn_vec_einsum{suffix}/w", (depth, n, h, d), pick(lambda w: w.reshape(n * h, d).T)
    if part in ("mlp.gate_proj.weight", "mlp.up_proj.weight"):  # (F, D) <- (2, D, F)
        j = 0 if part.startswith("mlp.gate") else 1
        return f"{llm}layers/mlp{suffix}/gating_einsum", (depth, 2, shape[1], shape[0]), pick(lambda w: w[j].T)
    if part == "mlp.down_proj.weight":  # (D, F) <- (F, D)
        return f"{llm}layers/mlp{suffix}/linear", (depth, shape[1], shape[0]), pick(_transposed)
    m = re.fullmatch(r"(input_layernorm|post_attention_layernorm)\.(weight|dense\.weight|dense\.bias)", part)
    if m is None:
        return None
    norm = {"input_layernorm": "pre_attention_norm", "post_attention_layernorm": "pre_ffw_norm"}[m.group(1)]
    leaf = {"weight": "scale", "dense.weight": "Dense_0/kernel", "dense.bias": "Dense_0/bias"}[m.group(2)]
    if m.group(2) == "dense.weight":
        return f"{llm}layers/{norm}{suffix}/{leaf}", (depth, shape[1], shape[0]), pick(_transposed)
    return f"{llm}layers/{norm}{suffix}/{leaf}", (depth, *shape), pick(_same)


def _official_vision(rest: str, shape: tuple[int, ...], v) -> tuple[str, tuple[int, ...], Callable] | None:
    """A tensor of transformers' SiglipVisionModel -> the official (big_vision) SigLIP tensor."""
    fixed = {
        "embeddings.patch_embedding.weight": ("PaliGemma/img/embedding/kernel", (shape[2:] + shape[1::-1]) if
                                              len(shape) == 4 else shape, lambda w: w.permute(3, 2, 0, 1)),
        "embeddings.patch_embedding.bias": ("PaliGemma/img/embedding/bias", shape, _same),
        "embeddings.position_embedding.weight": ("PaliGemma/img/pos_embedding", (1, *shape), lambda w: w[0]),
        "post_layernorm.weight": ("PaliGemma/img/Transformer/encoder_norm/scale", shape, _same),
        "post_layernorm.bias": ("PaliGemma/img/Transformer/encoder_norm/bias", shape, _same),
    }  # fmt: skip
    if rest in fixed:
        return fixed[rest]
    m = re.fullmatch(r"encoder\.layers\.(\d+)\.(.+)\.(weight|bias)", rest)
    if m is None:
        return None
    i, part, kind = int(m.group(1)), m.group(2), m.group(3)
    depth, heads = v.depth, v.num_heads
    pick = functools.partial(_layer, i)
    if part in ("layer_norm1", "layer_norm2"):
        leaf = "scale" if kind == "weight" else "bias"
        return f"{OFFICIAL_VISION}LayerNorm_{0 if part == 'layer_norm1' else 1}/{leaf}", (depth, *shape), pick(_same)
    if part in ("mlp.fc1", "mlp.fc2"):
        base = f"{OFFICIAL_VISION}MlpBlock_0/Dense_{0 if part == 'mlp.fc1' else 1}"
        if kind == "weight":
            return f"{base}/kernel", (depth, shape[1], shape[0]), pick(_transposed)
        return f"{base}/bias", (depth, *shape), pick(_same)
    proj = {"self_attn.q_proj": "query", "self_attn.k_proj": "key", "self_attn.v_proj": "value",
            "self_attn.out_proj": "out"}.get(part)  # fmt: skip
    if proj is None:
        return None
    base = f"{OFFICIAL_VISION}MultiHeadDotProductAttention_0/{proj}"
    name, off_shape, fn = _official_attention(kind, shape, heads, base, proj == "out")
    return name, (depth, *off_shape), pick(fn)


def _official_attention(kind: str, shape: tuple[int, ...], heads: int, base: str, out: bool):
    """An attention projection (nn.Linear) -> flax's LinearGeneral: query / key / value kernel "in heads hd" and
    bias "heads hd"; out kernel "heads hd out" and bias "out"."""
    if kind == "bias":
        return (f"{base}/bias", shape, _same) if out else (f"{base}/bias", (heads, shape[0] // heads),
                                                            lambda w: w.reshape(-1))  # fmt: skip
    o, i = shape
    if out:
        return f"{base}/kernel", (heads, i // heads, o), lambda w: w.reshape(i, o).T
    return f"{base}/kernel", (i, heads, o // heads), lambda w: w.reshape(i, o).T


def _official_source(name: str, shape: tuple[int, ...], cfg) -> tuple[str, tuple[int, ...], Callable] | None:
    """Where one of our tensors comes from in the official tree: (official name, its shape there, transform)."""
    if name == TOKEN_EMBEDDING:
        return "PaliGemma/llm/embedder/input_embedding", shape, _same
    for prefix, suffix in OFFICIAL_STACKS.items():
        if name.startswith(prefix + "."):
            g = {"": cfg.llm, "_1": cfg.ear_expert, "_2": cfg.head_expert}[suffix]
            return _official_gemma(name.removeprefix(prefix + "."), shape, suffix, g)
    if name.startswith("backbone.paligemma.vision_tower."):
        return _official_vision(name.removeprefix("backbone.paligemma.vision_tower."), shape, cfg.vision)
    if name.startswith("backbone.paligemma.multi_modal_projector.linear."):
        return _official_linear(name, shape, "PaliGemma/img/head")
    for prefix, official in OFFICIAL_DENOISERS.items():
        m = re.fullmatch(re.escape(prefix) + r"(\w+)\.(weight|bias)", name)
        if m and m.group(1) in HEAD_PARTS:
            # The official pi0 variant has one state_proj, read by both experts' suffixes.
            base = "state_proj" if m.group(1) == "state_proj" else official + m.group(1)
            return _official_linear(name, shape, base)
    m = re.fullmatch(r"iar\.query_params\.(\d+)", name)
    if m:
        return f"implicit_action_reasoner/query_params/{m.group(1)}", shape, _same
    m = re.fullmatch(r"iar\.(q_proj|k_proj|v_proj|out_proj)\.(\d+)\.(weight|bias)", name)
    if m:
        return _official_linear(name, shape, f"implicit_action_reasoner/{m.group(1)}/{m.group(2)}")
    if cfg.agp != "official":  # this project's residual AGP has no official counterpart
        return None
    m = re.fullmatch(r"agp\.(\w+)\.attn\.(query|key|value|out)\.(weight|bias)", name)
    if m:
        base = f"{m.group(1)}/attn/{m.group(2)}"
        return _official_attention(m.group(3), shape, cfg.agp_num_heads, base, m.group(2) == "out")
    m = re.fullmatch(r"agp\.(\w+)(?:\.(q_proj|kv_proj|fc_out|fc1|fc2|fc3))?\.(weight|bias)", name)
    if m:
        return _official_linear(name, shape, "/".join(p for p in m.groups()[:2] if p))
    return None


def official_plan(own: dict, cfg) -> tuple[dict[str, OfficialTensor], list[str]]:
    """-> (official name -> its expected shape and the model tensors it fills, model names with no official
    counterpart). Built from the model's own tensors, so every preset gets exactly the official names it needs."""
    plan: dict[str, OfficialTensor] = {}
    orphans = []
    for name, tensor in own.items():
        found = _official_source(name, tuple(tensor.shape), cfg)
        if found is None:
            orphans.append(name)
            continue
        official, shape, fn = found
        entry = plan.setdefault(official, OfficialTensor(tuple(shape)))
        if entry.shape != tuple(shape):  # two of our tensors disagree on the official geometry: a config bug
            raise WeightsError(f"{official}: {name} implies shape {tuple(shape)}, another tensor {entry.shape}")
        entry.targets.append((name, fn))
    return plan, orphans


def official_state(source: Source, model: torch.nn.Module, report: LoadReport) -> tuple[dict, list[str]]:
    """The official tree -> the model's new state; -> (state, unknown official names). Missing official tensors,
    wrong shapes and model tensors without an official counterpart go to the report."""
    cfg = getattr(model, "cfg", None)
    if cfg is None:
        raise WeightsError("an official ACoT-VLA tree loads into an ACoTPolicy (its config gives the geometry)")
    own = model.state_dict()
    plan, orphans = official_plan(own, cfg)
    stored = {key: key for key in source.tensors}
    if stored and all(key.endswith("/value") for key in stored):  # saved from an nnx.State (openpi's save_state)
        stored = {key.removesuffix("/value"): key for key in stored}
    unknown = sorted(key for key in stored if key not in plan and not KNOWN_OFFICIAL.fullmatch(key))
    report.unexpected += sorted(key for key in stored if key not in plan)
    new_state = {}
    for official, entry in plan.items():
        if official not in stored:
            more = f" and {len(entry.targets) - 1} more" if len(entry.targets) > 1 else ""
            report.missing.append(f"{official} (for {entry.targets[0][0]}{more})")
            continue
        key = stored[official]
        tensor = source.tensors[key]
        check_float(entry.targets[0][0], tensor, own[entry.targets[0][0]], key, source.files[key])
        if tuple(tensor.shape) != entry.shape:
            report.mismatched.append(f"{official}: {tuple(tensor.shape)} vs {entry.shape} (for {entry.targets[0][0]})")
            continue
        for name, fn in entry.targets:
            new_state[name] = fn(tensor).to(own[name].dtype).contiguous()
            report.loaded.append(name)
    report.missing += [f"{name} (no official counterpart)" for name in orphans]
    return new_state, unknown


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
    if layout == "official_acot":
        new_state, unknown = official_state(source, model, report)
    else:
        origin = match_names(source, layout, own, report)
        tie_token_embedding(source, layout, origin, report)
        copy_expert_into_ear(own, origin, report)
        new_state = fit_tensors(source, origin, own, report)
    if strict and (report.missing or report.mismatched or unknown):
        extra = f"\n  unknown official names: {', '.join(unknown[:8])}{' ...' if len(unknown) > 8 else ''}"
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
