"""A Gemma-style action expert that attends, layer by layer, to the VLM prefix cache (pi0's mixture of experts).

Expert layer i attends jointly (one softmax) to the cached keys/values of VLM layer i and to its own tokens;
the prefix never sees the suffix. `FlowDenoiser` wraps a stack with the pi0 / pi0.5 input and output
projections and time conditioning, turning (x_t, t, prefix cache) into a velocity; the EAR and the action head
are each one `FlowDenoiser`. Module and parameter names follow openpi's PyTorch port (`action_in_proj`,
`time_mlp_in`, `layers.N.self_attn.q_proj`, `input_layernorm.dense`, ...) so pi0.5 weights map onto them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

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

    def attention_inputs(self, cache: PrefixCache, positions: torch.Tensor, suffix_mask: torch.Tensor):
        """positions "b s", suffix_mask "b s s" -> (mask "b 1 s (p+s)" over [prefix; suffix], RoPE tables)."""
        if cache.num_layers != len(self.layers):
            raise ValueError(f"prefix cache has {cache.num_layers} layers, the expert {len(self.layers)}")
        b, s, _ = suffix_mask.shape
        prefix = cache.mask[:, None, :].expand(b, s, cache.mask.shape[1])
        mask = torch.cat([prefix, suffix_mask], dim=-1)[:, None]  # "b 1 s (p+s)"
        return mask, rope_tables(positions, self.g.head_dim)

    def run(self, x: torch.Tensor, cache: PrefixCache, mask: torch.Tensor, rope, cond: torch.Tensor | None):
        """x "b s d" through every layer, with `attention_inputs`' mask and tables; cond "b d" -> "b s d"."""
        for i, layer in enumerate(self.layers):
            x = layer(x, cache.keys[i], cache.values[i], rope, mask, cond)
        return _norm(self.norm, x, cond)[0]

    def forward(
        self,
        x: torch.Tensor,
        cache: PrefixCache,
        positions: torch.Tensor,
        suffix_mask: torch.Tensor,
        cond: torch.Tensor | None,
    ) -> torch.Tensor:
        """x "b s d", positions "b s", suffix_mask "b s s" bool (query row attends to key column), cond "b d"."""
        mask, rope = self.attention_inputs(cache, positions, suffix_mask)
        return self.run(x, cache, mask, rope, cond)


@dataclass(frozen=True)
class Trajectory:
    """What every Euler step of one chunk shares, computed once by `FlowDenoiser.trajectory`: the prefix cache,
    the suffix's attention mask "b 1 s (p+s)" over [prefix; suffix], the RoPE tables of its positions, and pi0's
    state token "b 1 d" (None for pi0.5). None of it depends on x_t or t."""

    cache: PrefixCache
    mask: torch.Tensor
    rope: tuple[torch.Tensor, torch.Tensor]
    state_token: torch.Tensor | None


class FlowDenoiser(nn.Module):
    """(noisy chunk x_t "b t a", time t "b", prefix cache) -> velocity "b t a".

    pi0.5 ("adarms"): tokens = action_in_proj(x_t); time -> sincos -> MLP -> adaRMS conditioning of every norm.
    pi0 ("concat"): a continuous state token first, then action_time_mlp([action_in_proj(x_t); sincos(t)]);
    the state token does not attend to the action tokens.
    forward(x_t, t, cache) = step(x_t, t, trajectory(cache, horizon)); sampling builds the trajectory once per chunk
    and calls `step` once per Euler step (`velocity_field`).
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

    def _suffix_mask(self, b: int, horizon: int, valid: torch.Tensor | None, device) -> torch.Tensor:
        """ "b s s" bool: which suffix token (row) attends to which (column)."""
        if valid is None:
            valid = torch.ones(b, horizon, dtype=torch.bool, device=device)
        if self.adarms:
            return valid[:, None, :].expand(b, horizon, horizon)
        keys_valid = torch.cat([valid.new_ones(b, 1), valid], dim=1)
        suffix_mask = keys_valid[:, None, :].expand(b, horizon + 1, horizon + 1).clone()
        suffix_mask[:, 0, 1:] = False  # the state token sees only the prefix and itself
        return suffix_mask

    def _state_token(self, state: torch.Tensor | None) -> torch.Tensor | None:
        if self.adarms:
            return None
        if state is None:
            raise ValueError("this pi0-style model needs observation.state (a continuous state token)")
        return self.state_proj(state.to(self.action_in_proj.weight.dtype))[:, None, :]

    def _tokens(self, x_t: torch.Tensor, t: torch.Tensor, guide: Guide | None, state_token: torch.Tensor | None):
        """-> suffix tokens "b s d" and adaRMS conditioning "b d" (or None)."""
        b, horizon, _ = x_t.shape
        dtype = self.action_in_proj.weight.dtype
        tokens = self.action_in_proj(x_t.to(dtype))
        if guide is not None:
            tokens = guide(tokens)
        time_emb = sincos_time_embedding(t, self.width).to(dtype)
        if self.adarms:
            return tokens, F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_emb))))
        mixed = torch.cat([tokens, time_emb[:, None, :].expand(b, horizon, -1)], dim=-1)
        tokens = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(mixed)))
        return torch.cat([state_token, tokens], dim=1), None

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
        tokens, cond = self._tokens(x_t, t, guide, self._state_token(state))
        return tokens, self._suffix_mask(b, horizon, valid, x_t.device), cond

    def trajectory(
        self,
        cache: PrefixCache,
        horizon: int,
        *,
        valid: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> Trajectory:
        b = cache.mask.shape[0]
        suffix_mask = self._suffix_mask(b, horizon, valid, cache.mask.device)
        positions = cache.next_position[:, None] + torch.arange(suffix_mask.shape[1], device=cache.mask.device)[None]
        mask, rope = self.expert.attention_inputs(cache, positions, suffix_mask)
        return Trajectory(cache, mask, rope, self._state_token(state))

    def step(self, x_t: torch.Tensor, t: torch.Tensor, traj: Trajectory, guide: Guide | None = None) -> torch.Tensor:
        """One velocity evaluation on a prepared trajectory: x_t "b t a", t "b" -> "b t a"."""
        tokens, cond = self._tokens(x_t, t, guide, traj.state_token)
        out = self.expert.run(tokens, traj.cache, traj.mask, traj.rope, cond)
        return self.action_out_proj(out[:, -x_t.shape[1] :]).float()

    def velocity_field(
        self,
        cache: PrefixCache,
        horizon: int,
        *,
        valid: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
        guide: Guide | None = None,
    ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """(x_t, t) -> velocity for chunks of `horizon` steps, with everything that does not change between Euler
        steps computed here, once."""
        return functools.partial(self.step, traj=self.trajectory(cache, horizon, valid=valid, state=state),
                                 guide=guide)  # fmt: skip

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
        return self.step(x_t, t, self.trajectory(cache, x_t.shape[1], valid=valid, state=state), guide)
