"""Import flattened JAX param trees ("/"-joined flax paths, as scripts/convert_jax_checkpoint.py writes them).

Two trees, one plan:
  official_acot  the official ACoT-VLA (AgibotTech/ACoT-VLA, flax nnx on openpi): PaliGemma/{img,llm}/..., a
                 3-expert Gemma (VLM, EAR `_1`, head `_2`), coarse_* (EAR), action_* / time_mlp_* (head), the AGP
                 and IAR modules by their own names.
  openpi_jax     openpi's pi0 / pi0.5 (src/openpi/models/pi0.py): the same names with a 2-expert Gemma (VLM, action
                 expert `_1`) and no coarse_*, AGP or IAR. Into an ACoT preset, the EAR and the action head both
                 start from the action expert and the head's projections, as the official recipe's
                 ACOTCheckpointWeightLoader does (action_* copied to coarse_action_*, each `_1` param cloned into
                 `_2`); the IAR and the AGP start fresh.
The plan is built from the model's own tensors (`official_plan`): scanned layers are unstacked and einsum /
LinearGeneral kernels reshaped onto this project's names. LoRA factors load unmerged into the stacks the model
adapts (their slices of the stacked factors) and are folded into the dense weights of the others
(acot.models.jax_lora); a tree without factors leaves a LoRA model's factors at their init.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from acot.models.jax_lora import check_lora_configs, fold_lora, is_lora_key, lora_rank, own_lora
from acot.models.weight_io import (
    ACOT_ONLY,
    HEAD_PARTS,
    TOKEN_EMBEDDING,
    LoadReport,
    Source,
    WeightsError,
    check_float,
)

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
# Every parameter name openpi's pi0 / pi0.5 (src/openpi/models/pi0.py) has, LoRA factors folded: the VLM without
# suffix, the action expert `_1`, the head's projections without `coarse_`; nothing of the IAR or AGP.
KNOWN_OPENPI = re.compile("|".join([
    r"PaliGemma/img/(embedding/(kernel|bias)|pos_embedding|head/(kernel|bias)|Transformer/encoder_norm/(scale|bias)"
    r"|Transformer/encoderblock/(LayerNorm_[01]/(scale|bias)|MlpBlock_0/Dense_[01]/(kernel|bias)"
    r"|MultiHeadDotProductAttention_0/(query|key|value|out)/(kernel|bias)))",
    r"PaliGemma/llm/embedder/input_embedding",
    r"PaliGemma/llm/layers/attn/(q_einsum|kv_einsum|attn_vec_einsum)(_1)?/w",
    r"PaliGemma/llm/layers/mlp(_1)?/(gating_einsum|linear)",
    r"PaliGemma/llm/(layers/pre_attention_norm|layers/pre_ffw_norm|final_norm)(_1)?/(scale|Dense_0/(kernel|bias))",
    r"(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out|action_time_mlp_in|action_time_mlp_out|state_proj)"
    r"/(kernel|bias)",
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
    m = re.fullmatch(r"(self_attn|mlp)\.(\w+)_proj\.lora_([ab])", part)
    if m:
        return _official_lora(m.group(2), m.group(3), shape, suffix, depth, pick)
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


def _official_lora(proj: str, ab: str, shape: tuple[int, ...], suffix: str, depth: int, pick: Callable):
    """A LoRA factor of one projection (acot.models.lora keeps openpi's factor shapes less the layer axis) -> the
    stacked factor of its einsum: q "L N D r" / "L N r H", kv "L 2 K D r" / "L 2 K r H" (k, then v), attn_vec
    "L N H r" / "L N r D", gating_einsum_lora "L 2 D r" / "L 2 r F" (gate, then up), linear_lora "L F r" / "L r D"."""
    llm = "PaliGemma/llm/layers/"
    if proj in ("q", "o"):
        einsum = "q_einsum" if proj == "q" else "attn_vec_einsum"
        return f"{llm}attn/{einsum}{suffix}/lora_{ab}", (depth, *shape), pick(_same)
    if proj in ("k", "v"):
        j = 0 if proj == "k" else 1
        return f"{llm}attn/kv_einsum{suffix}/lora_{ab}", (depth, 2, *shape), pick(lambda w: w[j])
    if proj in ("gate", "up"):
        j = 0 if proj == "gate" else 1
        return f"{llm}mlp{suffix}/gating_einsum_lora_{ab}", (depth, 2, *shape), pick(lambda w: w[j])
    if proj == "down":
        return f"{llm}mlp{suffix}/linear_lora_{ab}", (depth, *shape), pick(_same)
    return None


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


def openpi_name(official: str) -> str | None:
    """The official tree's name -> the openpi tree's, or None for the ACoT-only modules (IAR, AGP)."""
    if official.startswith("PaliGemma/llm/"):
        return re.sub(r"_2(?=/|$)", "_1", official)  # the head's expert `_2` and the EAR's `_1` both read `_1`
    if official.startswith(("PaliGemma/img/", "state_proj/")):
        return official
    base = official.removeprefix("coarse_")
    return base if base.split("/")[0] in HEAD_PARTS else None


def openpi_plan(plan: dict[str, OfficialTensor], report: LoadReport) -> dict[str, OfficialTensor]:
    """The official plan re-keyed by openpi's names: the EAR's tensors come from the action expert and the
    action head's projections, as ACOTCheckpointWeightLoader starts them (report.copied); the IAR and AGP are fresh
    (report.initialized)."""
    merged: dict[str, OfficialTensor] = {}
    for official, entry in plan.items():
        name = openpi_name(official)
        if name is None:
            report.initialized += [target for target, _ in entry.targets]
            continue
        into = merged.setdefault(name, OfficialTensor(entry.shape))
        if into.shape != entry.shape:
            raise WeightsError(f"{name}: {entry.targets[0][0]} needs {entry.shape}, {into.targets[0][0]} {into.shape}: "
                               "the EAR and the action head both start from the tree's one action expert, so their "
                               "geometries must agree")  # fmt: skip
        into.targets += entry.targets
        report.copied |= {target: name for target, _ in entry.targets if target.startswith("ear.")}
    return merged


def without_nnx_value(source: Source) -> Source:
    """openpi's save_state (an nnx.State) leaves a trailing /value on every name: removed."""
    if not source.tensors or not all(key.endswith("/value") for key in source.tensors):
        return source
    rename = {key: key.removesuffix("/value") for key in source.tensors}
    return Source({rename[k]: v for k, v in source.tensors.items()}, {rename[k]: v for k, v in source.files.items()},
                  source.aliases, source.metadata)  # fmt: skip


def jax_state(source: Source, model: torch.nn.Module, report: LoadReport) -> tuple[dict, list[str]]:
    """A flattened JAX tree (report.layout: `official_acot` or `openpi_jax`) -> the model's new state; -> (state,
    names the tree's model never has). LoRA factors are folded in first; missing tensors, wrong shapes and model
    tensors without a counterpart go to the report."""
    cfg = getattr(model, "cfg", None)
    if cfg is None:
        raise WeightsError(
            f"a JAX param tree ({report.layout}) loads into an ACoTPolicy (its config gives the geometry)"
        )
    own = model.state_dict()
    plan, orphans = official_plan(own, cfg)
    known = KNOWN_OFFICIAL
    if report.layout == "openpi_jax":
        plan, known = openpi_plan(plan, report), KNOWN_OPENPI
        report.initialized += [name for name in orphans if name.startswith(ACOT_ONLY)]
        orphans = [name for name in orphans if not name.startswith(ACOT_ONLY)]
    # The factors of a stack the model adapts load as they are (unmerged); every other pair is folded in.
    source = without_nnx_value(source)
    unmerged = {key for key in plan if is_lora_key(key) and key in source.tensors}
    check_lora_configs(source, {key: own_lora(cfg, plan[key].targets[0][0]) for key in unmerged})
    source = fold_lora(source, report, keep=unmerged)
    unknown = sorted(key for key in source.tensors if key not in plan and not known.fullmatch(key))
    report.unexpected += sorted(key for key in source.tensors if key not in plan)
    new_state = {}
    for key, entry in plan.items():
        if key not in source.tensors and is_lora_key(key):  # a tree without LoRA: the factors keep their init
            report.initialized += [name for name, _ in entry.targets]
            continue
        if key not in source.tensors:
            more = f" and {len(entry.targets) - 1} more" if len(entry.targets) > 1 else ""
            report.missing.append(f"{key} (for {entry.targets[0][0]}{more})")
            continue
        tensor = source.tensors[key]
        check_float(entry.targets[0][0], tensor, own[entry.targets[0][0]], key, source.files[key])
        if tuple(tensor.shape) != entry.shape:
            rank = f"; LoRA rank {lora_rank(key, tensor.shape)} in the tree, {lora_rank(key, entry.shape)} in the " \
                   "model" if is_lora_key(key) else ""  # fmt: skip
            report.mismatched.append(f"{key}: {tuple(tensor.shape)} vs {entry.shape} (for {entry.targets[0][0]}{rank})")
            continue
        for name, fn in entry.targets:
            new_state[name] = fn(tensor).to(own[name].dtype).contiguous()
            report.loaded.append(name)
    side = "official" if report.layout == "official_acot" else "openpi"
    report.missing += [f"{name} (no {side} counterpart)" for name in orphans]
    return new_state, unknown
