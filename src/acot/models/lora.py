"""LoRA on the Gemma stacks with openpi's semantics (src/openpi/models/lora.py, gemma.py), unmerged, and its merge.

Where: `cfg.lora_llm` adapts the VLM's Gemma (backbone.paligemma.language_model), `cfg.lora_experts` the action
experts (head.expert and, with the EAR, ear.denoiser.expert). In every layer of an adapted stack the seven
projections openpi's einsums and FeedForward cover get factors: self_attn.{q,k,v,o}_proj and mlp.{gate,up,down}_proj.

A small module of our own, not peft: openpi's factors are not one low-rank pair per nn.Linear. Its q / kv einsums
have one pair per head (a "g d r", b "g r e": a block-diagonal B, which peft's LoraLayer cannot express); its
attn_vec_einsum ("BTNH,NHD->BTD") sums x a over every head and multiplies by b summed over the heads; its
FeedForward ignores the scaling; both factors start normal(0.01) (peft starts B at zero). Keeping openpi's factor
shapes (less the scanned layer axis) also makes the JAX import a slice and the export a plain state dict.

State-dict names: the base weight keeps its name (`...q_proj.weight`, so every non-LoRA source loads as before);
the factors sit beside it as `<projection>.lora_a` and `<projection>.lora_b`, shaped per kind:
    q_proj, k_proj, v_proj   lora_a "heads width rank", lora_b "heads rank head_dim"     (openpi q / kv einsum)
    o_proj                   lora_a "heads head_dim rank", lora_b "heads rank width"     (openpi attn_vec_einsum)
    gate_proj, up_proj       lora_a "width rank", lora_b "rank mlp_dim"                  (gating_einsum_lora_*)
    down_proj                lora_a "mlp_dim rank", lora_b "rank width"                  (linear_lora_*)
A model without LoRA has none of these names: its state dict is unchanged.

Freezing (openpi's `get_freeze_filter` for its low-memory configs): an adapted stack is frozen whole, norms and
adaRMS Dense included, except its factors; with lora_llm the token embedding stays frozen unless
cfg.freeze_llm_embedder is False (the official ACoT-VLA's option). SigLIP and its projector, the experts'
input / output / time projections, the IAR and the AGP stay trainable.
"""

from __future__ import annotations

import dataclasses
import re

import torch
import torch.nn.functional as F
from torch import nn

from acot.config import LoraConfig, ModelConfig
from acot.models.backbone import UNUSED_IN_LAST_LAYER

# projection -> (kind, which GemmaConfig attribute gives its head count, whether the scaling applies)
PROJECTIONS = {
    "self_attn.q_proj": ("heads_out", "num_heads", True),
    "self_attn.k_proj": ("heads_out", "num_kv_heads", True),
    "self_attn.v_proj": ("heads_out", "num_kv_heads", True),
    "self_attn.o_proj": ("heads_in", "num_heads", True),
    "mlp.gate_proj": ("dense", None, False),  # openpi's FeedForward._dot adds x a b without the scaling
    "mlp.up_proj": ("dense", None, False),
    "mlp.down_proj": ("dense", None, False),
}
LLM = "backbone.paligemma.language_model"
EXPERTS = ("head.expert", "ear.denoiser.expert")
FACTOR = re.compile(
    rf"({re.escape(LLM)}|{'|'.join(map(re.escape, EXPERTS))})\.layers\.\d+\.({'|'.join(map(re.escape, PROJECTIONS))})"
    r"\.lora_([ab])"
)


def is_lora_factor(name: str) -> bool:
    return name.endswith((".lora_a", ".lora_b"))


def delta(kind: str, x: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """openpi's unscaled LoRA product for input x "... in" -> "... out", in openpi's einsum order."""
    if kind == "dense":
        return (x @ a) @ b
    if kind == "heads_out":  # q / kv einsum: eqn_a "BTD,NDL->BTNL", eqn_b "BTNL,NLH->BTNH"
        return torch.einsum("...gr,gre->...ge", torch.einsum("...d,gdr->...gr", x, a), b).flatten(-2)
    # attn_vec_einsum: eqn_a "BTNH,NHL->BTL" sums over the heads, eqn_b "BTL,NLD->BTD" sums b over them
    z = torch.einsum("...ge,ger->...r", x.unflatten(-1, (a.shape[0], a.shape[1])), a)
    return torch.einsum("...r,grd->...d", z, b)


def delta_weight(kind: str, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The unscaled "out in" matrix D with x D^T == delta(kind, x, a, b), in float32."""
    a, b = a.float(), b.float()
    if kind == "dense":
        return (a @ b).T
    if kind == "heads_out":
        g, d, _ = a.shape
        return torch.einsum("gdr,gre->ged", a, b).reshape(g * b.shape[2], d)
    g, e, _ = a.shape
    return torch.einsum("ger,rd->dge", a, b.sum(0)).reshape(b.shape[2], g * e)


def factor_shapes(kind: str, heads: int | None, in_features: int, out_features: int, rank: int):
    if kind == "dense":
        return (in_features, rank), (rank, out_features)
    if kind == "heads_out":
        return (heads, in_features, rank), (heads, rank, out_features // heads)
    return (heads, in_features // heads, rank), (heads, rank, out_features)


class LoraLinear(nn.Linear):
    """An nn.Linear (its own `weight` / `bias`, shared with the layer it replaces) plus openpi's LoRA:
    forward(x) = x W^T (+ bias) + scale * delta(x). Factors run in the input's dtype, as openpi casts them."""

    def __init__(self, base: nn.Linear, kind: str, heads: int | None, rank: int, scale: float, init_std: float):
        nn.Module.__init__(self)
        self.in_features, self.out_features = base.in_features, base.out_features
        self.weight = base.weight
        self.bias = base.bias
        self.kind, self.scale = kind, float(scale)
        self.unused = False  # set for the VLM's last-layer projections that never run
        shape_a, shape_b = factor_shapes(kind, heads, base.in_features, base.out_features, rank)
        w = base.weight
        self.lora_a = nn.Parameter(torch.empty(shape_a, dtype=w.dtype, device=w.device))
        self.lora_b = nn.Parameter(torch.empty(shape_b, dtype=w.dtype, device=w.device))
        if w.device.type != "meta":
            nn.init.normal_(self.lora_a, std=init_std)
            nn.init.normal_(self.lora_b, std=init_std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lora = delta(self.kind, x, self.lora_a.to(x.dtype), self.lora_b.to(x.dtype))
        return F.linear(x, self.weight, self.bias) + lora * self.scale

    def merged_weight(self) -> torch.Tensor:
        """W + scale * D in W's dtype (summed in float32): the dense weight the layer amounts to."""
        d = delta_weight(self.kind, self.lora_a, self.lora_b)
        return (self.weight.float() + self.scale * d).to(self.weight.dtype)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, lora={self.kind} rank {self.lora_a.shape[-1]} scale {self.scale:g}"


def lora_stacks(policy: nn.Module) -> list[tuple[str, nn.ModuleList, object, LoraConfig]]:
    """(name prefix, layers, GemmaConfig, LoraConfig) of every stack the policy's config adapts."""
    cfg: ModelConfig = policy.cfg
    stacks = []
    if cfg.lora_llm is not None:
        stacks.append((LLM, policy.backbone.language_model.layers, cfg.llm, cfg.lora_llm))
    if cfg.lora_experts is not None:
        stacks.append(("head.expert", policy.head.expert.layers, cfg.head_expert, cfg.lora_experts))
        if policy.ear is not None:
            stacks.append(("ear.denoiser.expert", policy.ear.denoiser.expert.layers, cfg.ear_expert, cfg.lora_experts))
    return stacks


def add_lora(policy: nn.Module) -> None:
    """Replace the seven projections of every layer of each adapted stack by LoraLinear (fresh factors), then
    freeze as openpi's low-memory configs do (`apply_lora_freeze`). Called by ACoTPolicy for a config with LoRA."""
    for prefix, layers, g, lora in lora_stacks(policy):
        for i, layer in enumerate(layers):
            for path, (kind, heads_attr, scaled) in PROJECTIONS.items():
                parent_name, attr = path.split(".")
                parent = getattr(layer, parent_name)
                base = getattr(parent, attr)
                if isinstance(base, LoraLinear):
                    raise ValueError(f"{prefix}.layers.{i}.{path} already has LoRA")
                heads = getattr(g, heads_attr) if heads_attr else None
                module = LoraLinear(base, kind, heads, lora.rank, lora.scaling if scaled else 1.0, lora.init_std)
                module.unused = prefix == LLM and i == len(layers) - 1 and path.startswith(UNUSED_IN_LAST_LAYER)
                setattr(parent, attr, module)
    apply_lora_freeze(policy)


def frozen_by_lora(policy: nn.Module) -> list[str]:
    """The parameter names openpi's LoRA freeze filter freezes in this policy: every parameter of an adapted stack
    but its LoRA factors (and the LLM's token embedding when cfg.freeze_llm_embedder is False)."""
    prefixes = tuple(prefix + "." for prefix, *_ in lora_stacks(policy))
    if not prefixes:
        return []
    embedder = f"{LLM}.embed_tokens."
    keep_embedder = policy.cfg.lora_llm is not None and not policy.cfg.freeze_llm_embedder
    names = []
    for name, _ in policy.named_parameters():
        if not name.startswith(prefixes) or is_lora_factor(name):
            continue
        if keep_embedder and name.startswith(embedder):
            continue
        names.append(name)
    return names


def apply_lora_freeze(policy: nn.Module) -> None:
    """requires_grad False on `frozen_by_lora(policy)`; the factors of a projection whose base weight takes no
    gradient (the VLM's last layer: only its K/V are computed) are frozen with it, as nothing reaches them."""
    params = dict(policy.named_parameters())
    for name in frozen_by_lora(policy):
        params[name].requires_grad_(False)
    for module in policy.modules():
        if isinstance(module, LoraLinear) and module.unused:
            module.lora_a.requires_grad_(False)
            module.lora_b.requires_grad_(False)


def trainable_names(policy: nn.Module) -> list[str]:
    return [name for name, p in policy.named_parameters() if p.requires_grad]


# ------------------------------------------------------------------------------------------------ merge
def _stack_lora(cfg: ModelConfig, name: str) -> LoraConfig | None:
    return cfg.lora_llm if name.startswith(LLM + ".") else cfg.lora_experts


def merge_lora_state(cfg: ModelConfig, state: dict[str, torch.Tensor]) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    """A LoRA model's (config, state dict) -> (the config without LoRA, its dense state dict): each adapted
    weight becomes W + scale * D (float32 sum, W's dtype), the factors are dropped. Every factor must belong to a
    stack `cfg` adapts and come with its partner and its weight, else a ValueError naming the tensor."""
    if not cfg.has_lora:
        raise ValueError("the model has no LoRA to merge (its config sets neither lora_llm nor lora_experts)")
    out = {name: t for name, t in state.items() if not is_lora_factor(name)}
    for name in state:
        if not is_lora_factor(name):
            continue
        m = FACTOR.fullmatch(name)
        lora = _stack_lora(cfg, name) if m else None
        if m is None or lora is None:
            raise ValueError(f"{name}: a LoRA factor where the config has no LoRA")
        if m.group(3) == "b":
            continue
        base = name.removesuffix(".lora_a")
        for other in (f"{base}.lora_b", f"{base}.weight"):
            if other not in state:
                raise ValueError(f"{name}: no {other} beside it")
        kind, _, scaled = PROJECTIONS[m.group(2)]
        w = state[f"{base}.weight"]
        d = delta_weight(kind, state[name], state[f"{base}.lora_b"])
        if d.shape != w.shape:
            raise ValueError(f"{name}: the LoRA product has shape {tuple(d.shape)}, {base}.weight {tuple(w.shape)}")
        out[f"{base}.weight"] = (w.float() + (lora.scaling if scaled else 1.0) * d).to(w.dtype)
    return dataclasses.replace(cfg, lora_llm=None, lora_experts=None), out


def merge_lora(policy: nn.Module) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    """-> (config without LoRA, dense state dict) that an ACoTPolicy of that config loads strictly and that
    computes what `policy` computes (to float32 rounding)."""
    state = {name: t.detach() for name, t in policy.state_dict().items()}
    return merge_lora_state(policy.cfg, state)
