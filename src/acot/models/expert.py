"""A Gemma-style action expert that attends, layer by layer, to the VLM prefix cache (pi0's mixture of experts).

Expert layer i attends jointly (one softmax) to the cached keys/values of VLM layer i and to its own tokens;
the prefix never sees the suffix. `FlowDenoiser` wraps a stack with the pi0 / pi0.5 input and output
projections and time conditioning, turning (x_t, t, prefix cache) into a velocity; the EAR and the action head
are each one `FlowDenoiser`. Module and parameter names follow openpi's PyTorch port (`action_in_proj`,
`time_mlp_in`, `layers.N.self_attn.q_proj`, `input_layernorm.dense`, ...) so pi0.5 weights map onto them.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from acot.config import GemmaConfig, ModelConfig
from acot.models.backbone import PrefixCache
from acot.models.flow import sincos_time_embedding
from acot.models.layers import (
    AdaRMSNorm,
    GeGLU,
    RMSNorm,
    attention,
    gated_residual,
    merge_heads,
    rope,
    rope_tables,
    split_heads,
)

Guide = Callable[[torch.Tensor], torch.Tensor]  # action tokens "b t d" -> guided tokens "b t d" (AGP)


class ExpertAttention(nn.Module):
    def __init__(self, g: GemmaConfig, width: int):
        super().__init__()
        self.q_proj = nn.Linear(width, g.num_heads * g.head_dim, bias=False)
        self.k_proj = nn.Linear(width, g.kv_dim, bias=False)
        self.v_proj = nn.Linear(width, g.kv_dim, bias=False)
        self.o_proj = nn.Linear(g.num_heads * g.head_dim, width, bias=False)


class ExpertLayer(nn.Module):
    def __init__(self, g: GemmaConfig, adarms: bool):
        super().__init__()
        w = g.width
        self.input_layernorm = AdaRMSNorm(w, w) if adarms else RMSNorm(w)
        self.self_attn = ExpertAttention(g, w)
        self.post_attention_layernorm = AdaRMSNorm(w, w) if adarms else RMSNorm(w)
        self.mlp = GeGLU(w, g.mlp_dim)
        self.g = g

    def forward(self, x, cache_k, cache_v, positions, mask, cond):
        """x "b s d" attends to [cache_k/v "b kv p dh", its own keys]; mask "b 1 s (p+s)"; -> "b s d"."""
        g = self.g
        h, gate = _norm(self.input_layernorm, x, cond)
        sa = self.self_attn
        q = rope(split_heads(sa.q_proj(h), g.num_heads), positions)
        k = rope(split_heads(sa.k_proj(h), g.num_kv_heads), positions)
        v = split_heads(sa.v_proj(h), g.num_kv_heads)
        k = torch.cat([cache_k.to(k.dtype), k], dim=2)
        v = torch.cat([cache_v.to(v.dtype), v], dim=2)
        x = gated_residual(x, sa.o_proj(merge_heads(attention(q, k, v, mask))), gate)
        h, gate = _norm(self.post_attention_layernorm, x, cond)
        return gated_residual(x, self.mlp(h), gate)


def _norm(norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None):
    return norm(x, cond) if isinstance(norm, AdaRMSNorm) else (norm(x), None)


class ActionExpert(nn.Module):
    def __init__(self, g: GemmaConfig, adarms: bool):
        super().__init__()
        self.g = g
        self.layers = nn.ModuleList(ExpertLayer(g, adarms) for _ in range(g.depth))
        self.norm = AdaRMSNorm(g.width, g.width) if adarms else RMSNorm(g.width)

    def forward(
        self,
        x: torch.Tensor,
        cache: PrefixCache,
        positions: torch.Tensor,
        suffix_mask: torch.Tensor,
        cond: torch.Tensor | None,
    ) -> torch.Tensor:
        """x "b s d", positions "b s", suffix_mask "b s s" bool (query row attends to key column), cond "b d"."""
        if cache.num_layers != len(self.layers):
            raise ValueError(f"prefix cache has {cache.num_layers} layers, the expert {len(self.layers)}")
        b, s, _ = x.shape
        prefix = cache.mask[:, None, :].expand(b, s, cache.mask.shape[1])
        mask = torch.cat([prefix, suffix_mask], dim=-1)[:, None]  # "b 1 s (p+s)"
        positions = rope_tables(positions, self.g.head_dim)
        for i, layer in enumerate(self.layers):
            x = layer(x, cache.keys[i], cache.values[i], positions, mask, cond)
        return _norm(self.norm, x, cond)[0]


class FlowDenoiser(nn.Module):
    """(noisy chunk x_t "b t a", time t "b", prefix cache) -> velocity "b t a".

    pi0.5 ("adarms"): tokens = action_in_proj(x_t); time -> sincos -> MLP -> adaRMS conditioning of every norm.
    pi0 ("concat"): a continuous state token first, then action_time_mlp([action_in_proj(x_t); sincos(t)]);
    the state token does not attend to the action tokens.
    """

    def __init__(self, cfg: ModelConfig, expert: GemmaConfig):
        super().__init__()
        w = expert.width
        self.adarms = cfg.time_conditioning == "adarms"
        self.action_in_proj = nn.Linear(cfg.action_dim, w)
        self.action_out_proj = nn.Linear(w, cfg.action_dim)
        if self.adarms:
            self.time_mlp_in = nn.Linear(w, w)
            self.time_mlp_out = nn.Linear(w, w)
        else:
            self.state_proj = nn.Linear(cfg.state_dim, w)
            self.action_time_mlp_in = nn.Linear(2 * w, w)
            self.action_time_mlp_out = nn.Linear(w, w)
        self.expert = ActionExpert(expert, self.adarms)
        self.width = w

    def embed_suffix(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        *,
        valid: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        guide: Guide | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """-> suffix tokens "b s d", suffix attention mask "b s s" bool, adaRMS conditioning "b d" (or None)."""
        b, horizon, _ = x_t.shape
        dtype = self.action_in_proj.weight.dtype
        tokens = self.action_in_proj(x_t.to(dtype))
        if guide is not None:
            tokens = guide(tokens)
        time_emb = sincos_time_embedding(t, self.width).to(dtype)
        if valid is None:
            valid = torch.ones(b, horizon, dtype=torch.bool, device=x_t.device)
        if self.adarms:
            cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_emb))))
            return tokens, valid[:, None, :].expand(b, horizon, horizon), cond
        if state is None:
            raise ValueError("this pi0-style model needs observation.state (a continuous state token)")
        mixed = torch.cat([tokens, time_emb[:, None, :].expand(b, horizon, -1)], dim=-1)
        tokens = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(mixed)))
        tokens = torch.cat([self.state_proj(state.to(dtype))[:, None, :], tokens], dim=1)
        keys_valid = torch.cat([valid.new_ones(b, 1), valid], dim=1)
        suffix_mask = keys_valid[:, None, :].expand(b, horizon + 1, horizon + 1).clone()
        suffix_mask[:, 0, 1:] = False  # the state token sees only the prefix and itself
        return tokens, suffix_mask, None

    def forward(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        cache: PrefixCache,
        *,
        valid: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        guide: Guide | None = None,
    ) -> torch.Tensor:
        """valid "b t" masks padded steps out of every attention (None = all valid); guide is AGP's hook."""
        tokens, suffix_mask, cond = self.embed_suffix(x_t, t, valid=valid, state=state, guide=guide)
        positions = cache.next_position[:, None] + torch.arange(tokens.shape[1], device=x_t.device)[None, :]
        out = self.expert(tokens, cache, positions, suffix_mask, cond)
        return self.action_out_proj(out[:, -x_t.shape[1] :]).float()
