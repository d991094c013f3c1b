"""Fold openpi's LoRA factors into the dense weights of a flattened JAX param tree, exactly as openpi computes them.

openpi's LoRA (src/openpi/models/lora.py) gives each Gemma attention einsum (`q_einsum`, `kv_einsum`, `qkv_einsum`,
`attn_vec_einsum`) factors `lora_a` / `lora_b` beside its `w`, and the FeedForward `gating_einsum_lora_a/b` and
`linear_lora_a/b` beside `gating_einsum` / `linear`. A factor pair replaces the dense weight's last two axes
(x, y) by (x, rank) and (rank, y); the scanned layers lead, stacked. What the forward pass adds:

  - an einsum runs `eqn_a` (the weight's last axis renamed to the rank) on the input, then `eqn_b` (the
    second-to-last renamed) on that, times `alpha / rank` (`alpha / sqrt(rank)` with rslora). A weight axis that
    `eqn_b` finds in neither its input nor its output is summed over: `attn_vec_einsum` ("BTNH,NHD->BTD") adds
    x_(n,h) a_(n,h) summed over every head, times b summed over the heads, not a per-head product;
  - the FeedForward adds x a b unscaled (its `_dot` does not apply the LoRA scaling).

The param tree holds no alpha: scripts/convert_jax_checkpoint.py records it, with rslora, per expert in the file's
metadata under `lora` (JSON {expert suffix: {"alpha": float, "rslora": bool}}; "" is the VLM, "_1" openpi's action
expert). Every folded tensor is listed in the load report. The factors of a stack the model itself adapts
(cfg.lora_llm / cfg.lora_experts, acot.models.lora) are not folded: they load into its LoRA layers unmerged, and
must match its rank, alpha and rslora.
"""

from __future__ import annotations

import json
import math
import re

import torch

from acot.config import LoraConfig, ModelConfig
from acot.models.weight_io import LoadReport, Source, WeightsError

LORA_METADATA = "lora"
# gemma.py's equation of each attention einsum (its digits as letters: torch.einsum takes letters only).
EQUATIONS = {"q_einsum": "BTD,NDH->BTNH", "kv_einsum": "BSD,JKDH->JBSKH", "qkv_einsum": "BSD,JKDH->JBSKH",
             "attn_vec_einsum": "BTNH,NHD->BTD"}  # fmt: skip
ATTN_FACTOR = re.compile(
    r"(PaliGemma/llm/layers/attn/(q_einsum|kv_einsum|qkv_einsum|attn_vec_einsum)(_\d+)?)"
    r"/lora_([ab])"
)
FFN_FACTOR = re.compile(r"(PaliGemma/llm/layers/mlp(_\d+)?/(gating_einsum|linear))_lora_([ab])")


def einsum_delta(eqn: str, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The weight that `eqn` would need to compute openpi's `eqn_b(eqn_a(x, a), b)`; leading (layer) axes batch."""
    lhs_out = re.fullmatch(r"(\w+),(\w+)->(\w+)", eqn)
    _, rhs, out = lhs_out.groups()
    a_label, b_label = rhs[-2], rhs[-1]
    a_rhs, a_out, b_rhs = rhs.replace(b_label, "L"), out.replace(b_label, "L"), rhs.replace(a_label, "L")
    # A letter of b's that eqn_b sees in neither its input nor its output is summed over b alone.
    b_rhs = "".join(c.lower() if c not in a_out and c not in out else c for c in b_rhs)
    return torch.einsum(f"...{a_rhs},...{b_rhs}->...{rhs}", a, b)


def _configs(source: Source, key: str) -> dict:
    text = source.metadata.get(LORA_METADATA)
    if text is None:
        return {}
    try:
        configs = json.loads(text)
        return {s: (float(c["alpha"]), bool(c["rslora"])) for s, c in configs.items()}
    except (json.JSONDecodeError, AttributeError, KeyError, TypeError, ValueError) as exc:
        raise WeightsError(f"{source.files[key]}: metadata `{LORA_METADATA}` is not a JSON object of "
                           f'{{suffix: {{"alpha": float, "rslora": bool}}}} ({exc!r})') from None  # fmt: skip


def is_lora_key(key: str) -> bool:
    """A LoRA factor's name in an openpi / official JAX tree."""
    return bool(ATTN_FACTOR.fullmatch(key) or FFN_FACTOR.fullmatch(key))


def lora_rank(key: str, shape: tuple[int, ...]) -> int:
    """The rank a factor of this shape has: lora_a's last axis, lora_b's second-to-last."""
    return shape[-1] if key.endswith("lora_a") else shape[-2]


def own_lora(cfg: ModelConfig, target: str) -> LoraConfig | None:
    """The model's LoRA config of the stack that holds `target` (one of its tensor names)."""
    return cfg.lora_llm if target.startswith("backbone.") else cfg.lora_experts


def check_lora_configs(source: Source, ours: dict[str, LoraConfig]) -> None:
    """Factors that load unmerged (key -> the model's LoRA config of their stack) come in pairs and must have been
    trained with the model's alpha and rslora (the file's metadata): the attention's LoRA product is scaled by
    them. Else a WeightsError naming the file, the key and both configs."""
    for key, lora in sorted(ours.items()):
        partner = key[:-1] + ("b" if key.endswith("a") else "a")
        if partner not in source.tensors:
            raise WeightsError(f"{source.files[key]}: {key} has no partner {partner}")
        m = ATTN_FACTOR.fullmatch(key)
        if m is None:  # openpi's FeedForward LoRA is unscaled: its alpha does not matter
            continue
        suffix = m.group(3) or ""
        configs = _configs(source, key)
        if suffix not in configs:
            raise WeightsError(f"{source.files[key]}: {key}: LoRA factors, but the metadata's `{LORA_METADATA}` has "
                               f"no config (alpha, rslora) for the expert '{suffix}': write the file with "
                               "scripts/convert_jax_checkpoint.py, which records it")  # fmt: skip
        if configs[suffix] != (float(lora.alpha), bool(lora.rslora)):
            alpha, rslora = configs[suffix]
            raise WeightsError(f"{source.files[key]}: {key} was trained with alpha {alpha:g}, rslora {rslora}; the "
                               f"model's LoRA has alpha {lora.alpha:g}, rslora {lora.rslora}: set the model's "
                               "LoraConfig to the tree's")  # fmt: skip


def fold_lora(source: Source, report: LoadReport, keep: set[str] = frozenset()) -> Source:
    """-> a Source without LoRA factors (but those in `keep`, which stay as they are) whose dense tensors (float32)
    carry the LoRA products. A factor without its partner or its dense weight, of the wrong shape, of a rank unlike
    its siblings', or an einsum factor without a LoRA config in the metadata is a WeightsError naming the file and
    the key; nothing is changed in `source`."""
    pairs: dict[str, dict[str, str]] = {}  # dense key -> {"a": key, "b": key}
    kinds: dict[str, tuple[str, str]] = {}  # dense key -> (einsum equation or "ffn", expert suffix)
    for key in source.tensors:
        if key in keep:
            continue
        m = ATTN_FACTOR.fullmatch(key)
        if m:
            dense, kind, suffix, ab = f"{m.group(1)}/w", EQUATIONS[m.group(2)], m.group(3) or "", m.group(4)
        elif m := FFN_FACTOR.fullmatch(key):
            dense, kind, suffix, ab = m.group(1), "ffn", m.group(2) or "", m.group(4)
        else:
            continue
        pairs.setdefault(dense, {})[ab] = key
        kinds[dense] = (kind, suffix)
    if not pairs:
        return source
    tensors = dict(source.tensors)
    ranks: dict[tuple[str, str], tuple[int, str]] = {}  # (attn | ffn, suffix) -> (rank, the key that set it)
    for dense, factors in sorted(pairs.items()):
        key = next(iter(factors.values()))
        file = source.files[key]
        if set(factors) != {"a", "b"}:
            have = factors.get("a") or factors["b"]
            raise WeightsError(f"{file}: {have} has no partner lora_{'b' if 'a' in factors else 'a'} factor")
        if dense not in source.tensors:
            raise WeightsError(f"{file}: {key} is a LoRA factor of {dense}, which the tree lacks")
        w, a, b = source.tensors[dense], source.tensors[factors["a"]], source.tensors[factors["b"]]
        if not (w.is_floating_point() and a.is_floating_point() and b.is_floating_point()):
            raise WeightsError(f"{file}: {dense} and its LoRA factors must be floating-point")
        rank = a.shape[-1] if a.ndim else 0
        want_a, want_b = (*w.shape[:-1], rank), (*w.shape[:-2], rank, w.shape[-1])
        for name, factor, want in ((factors["a"], a, want_a), (factors["b"], b, want_b)):
            if tuple(factor.shape) != want:
                raise WeightsError(f"{file}: {name} has shape {tuple(factor.shape)}, but {dense} {tuple(w.shape)} "
                                   f"with rank {rank} (from {factors['a']}) needs {want}")  # fmt: skip
        kind, suffix = kinds[dense]
        group = ("ffn" if kind == "ffn" else "attn", suffix)
        first = ranks.setdefault(group, (rank, factors["a"]))
        if first[0] != rank:
            raise WeightsError(f"{file}: {factors['a']} has rank {rank}, but {first[1]} of the same expert and "
                               f"LoRA config has rank {first[0]}")  # fmt: skip
        if kind == "ffn":
            scale, delta = 1.0, a.float() @ b.float()
        else:
            configs = _configs(source, key)
            if suffix not in configs:
                raise WeightsError(f"{file}: {key}: LoRA factors, but the metadata's `{LORA_METADATA}` has no "
                                   f"config (alpha, rslora) for the expert '{suffix}': write the file with "
                                   "scripts/convert_jax_checkpoint.py, which records it")  # fmt: skip
            alpha, rslora = configs[suffix]
            scale = alpha / math.sqrt(rank) if rslora else alpha / rank
            delta = einsum_delta(kind, a.float(), b.float())
        tensors[dense] = w.float() + scale * delta
        del tensors[factors["a"]], tensors[factors["b"]]
        report.folded[dense] = f"{scale:g} x lora_a lora_b (rank {rank})"
    return Source(tensors, {k: source.files[k] for k in tensors}, source.aliases, source.metadata)
