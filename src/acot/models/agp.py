"""Action-Guided Prediction (paper Sec. 3.4): the noisy action tokens query the explicit and implicit priors.

    a      = action_in_proj(x_t)                     "b t d"   the head's own input projection
    Z_ex   = EAR.action_in_proj(reference)           "b r d_ear"
    Z_im   = IAR features, one per VLM layer         "b n d"

"official" (acot_vla.py, the model that scored the paper's numbers), built from UnifiedAttentionModules
(UAM: q_proj, kv_proj, a 4-head multi-head attention with its own projections, fc_out; no norm, residual,
mask or positions):
    S_ex = UAM(a, Z_ex),  S_im = UAM(a, Z_im)
    both:  h = UAM_self([Linear([a; S_ex]) ; Linear([a; S_im])])      (2d in, d hidden, d out)
    one:   h = MLP([a; S])                                            (three Linears, no activation)
"residual" (this project's variant): pre-norm residual blocks, S_ex with RoPE on frame time (step j of a
trajectory with shift s sits at frame j * s), padded steps masked, h = SelfAttn(Linear([S_ex ; S_im])).
Either way h ("b t d") is the head expert's input; [.;.] concatenates per action step on the feature axis.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from acot.config import ModelConfig
from acot.models.layers import RMSNorm, attention, merge_heads, rope, rope_tables, split_heads


# ------------------------------------------------------------------------------------------------ official
class MultiHeadAttention(nn.Module):
    """flax nnx.MultiHeadAttention without mask or dropout: query/key/value/out Linears with bias."""

    def __init__(self, width: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.query = nn.Linear(width, width)
        self.key = nn.Linear(width, width)
        self.value = nn.Linear(width, width)
        self.out = nn.Linear(width, width)

    def forward(self, q, k, v, kv_valid: torch.Tensor | None = None) -> torch.Tensor:
        """q "b t d", k/v "b r d", kv_valid "b r" bool (None: attend to all)."""
        return self.attend(q, self.keys_values(k, v), kv_valid)

    def keys_values(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ "b r d" -> projected keys and values "b h r e" (what `attend` needs of the guidance)."""
        return split_heads(self.key(k), self.num_heads), split_heads(self.value(v), self.num_heads)

    def attend(self, q, kv: tuple[torch.Tensor, torch.Tensor], kv_valid: torch.Tensor | None = None) -> torch.Tensor:
        q = split_heads(self.query(q), self.num_heads)
        mask = None if kv_valid is None else kv_valid[:, None, None, :]
        return self.out(merge_heads(F.scaled_dot_product_attention(q, *kv, attn_mask=mask)))


class UnifiedAttention(nn.Module):
    """The official UnifiedAttentionModule: fc_out(MHA(q_proj(x), split(kv_proj(z)))); "b t i" x "b r j"."""

    def __init__(self, in_q: int, in_kv: int, out: int, hidden: int, num_heads: int):
        super().__init__()
        self.q_proj = nn.Linear(in_q, hidden)
        self.kv_proj = nn.Linear(in_kv, 2 * hidden)
        self.attn = MultiHeadAttention(hidden, num_heads)
        self.fc_out = nn.Linear(hidden, out)

    def forward(self, x: torch.Tensor, z: torch.Tensor, z_valid: torch.Tensor | None = None) -> torch.Tensor:
        return self.attend(x, self.keys_values(z), z_valid)

    def keys_values(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The part that depends on z alone: computed once per chunk when z is fixed over the Euler steps."""
        return self.attn.keys_values(*self.kv_proj(z).chunk(2, dim=-1))

    def attend(self, x: torch.Tensor, kv, z_valid: torch.Tensor | None = None) -> torch.Tensor:
        return self.fc_out(self.attn.attend(self.q_proj(x), kv, z_valid))


class LinearMLP(nn.Module):
    """The official single-guidance fusion: fc3(fc2(fc1(x))) with activate=False."""

    def __init__(self, in_dim: int, hidden: int, out: int):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc3 = nn.Linear(hidden, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.fc2(self.fc1(x)))


class OfficialAGP(nn.Module):
    """Module names follow acot_vla.py, so a converted official checkpoint maps 1:1 onto them."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w, heads = cfg.head_expert.width, cfg.agp_num_heads
        both = cfg.use_ear and cfg.use_iar
        if cfg.use_ear:
            self.explicit_action_reasoner = UnifiedAttention(w, cfg.ear_expert.width, w, w, heads)
        if cfg.use_iar:
            self.implicit_action_reasoner_interact = UnifiedAttention(w, w, w, w, heads)
        if both:
            self.explicit_action_reason_proj = nn.Linear(2 * w, w)
            self.implicit_action_reason_proj = nn.Linear(2 * w, w)
            self.action_reasoning_fusion = UnifiedAttention(2 * w, 2 * w, w, w, heads)
        else:
            self.action_reasoning_fusion = LinearMLP(2 * w, w, w)
        self.both, self.use_ear, self.use_iar = both, cfg.use_ear, cfg.use_iar

    def forward(self, query, z_ex=None, z_ex_valid=None, z_im=None, query_valid=None) -> torch.Tensor:
        """query "b t d", z_ex "b r d_ear", z_im "b n d"; z_ex_valid "b r" / query_valid "b t" mask padded steps
        as keys. The official code has no masks because its steps past the episode end repeat the last frame
        and count as valid (the default data pipeline): with all-valid masks this is exactly the official AGP."""
        return self.guide(z_ex, z_ex_valid, z_im, query_valid)(query)

    def guide(self, z_ex=None, z_ex_valid=None, z_im=None, query_valid=None) -> Callable[[torch.Tensor], torch.Tensor]:
        """query -> head input, with the guidance's keys and values projected once (they are the same at every
        Euler step of the head)."""
        check_guidance(self, z_ex, z_im)
        kv_ex = None if z_ex is None else self.explicit_action_reasoner.keys_values(z_ex)
        kv_im = None if z_im is None else self.implicit_action_reasoner_interact.keys_values(z_im)
        return functools.partial(self._guided, kv_ex=kv_ex, z_ex_valid=z_ex_valid, kv_im=kv_im,
                                 query_valid=query_valid)  # fmt: skip

    def _guided(self, query, kv_ex, z_ex_valid, kv_im, query_valid) -> torch.Tensor:
        if self.both:
            s_ex = self.explicit_action_reasoner.attend(query, kv_ex, z_ex_valid)
            ex = self.explicit_action_reason_proj(torch.cat([query, s_ex], dim=-1))
            im = torch.cat([query, self.implicit_action_reasoner_interact.attend(query, kv_im)], dim=-1)
            fused = torch.cat([ex, self.implicit_action_reason_proj(im)], dim=-1)
            return self.action_reasoning_fusion(fused, fused, query_valid)
        if kv_ex is not None:
            guided = self.explicit_action_reasoner.attend(query, kv_ex, z_ex_valid)
        else:
            guided = self.implicit_action_reasoner_interact.attend(query, kv_im)
        return self.action_reasoning_fusion(torch.cat([query, guided], dim=-1))


# ------------------------------------------------------------------------------------------------ residual
class AttentionBlock(nn.Module):
    """x + o(Attn(q(norm(x)), k(norm(z)), v(norm(z)))); self-attention when z is None."""

    def __init__(self, width: int, num_heads: int, cross: bool = True, z_width: int | None = None):
        super().__init__()
        z_width = z_width or width
        self.num_heads = num_heads
        self.norm_q = RMSNorm(width)
        self.norm_kv = RMSNorm(z_width) if cross else None
        self.q_proj = nn.Linear(width, width, bias=False)
        self.k_proj = nn.Linear(z_width, width, bias=False)
        self.v_proj = nn.Linear(z_width, width, bias=False)
        self.o_proj = nn.Linear(width, width, bias=False)

    def forward(
        self,
        x: torch.Tensor,
        z: torch.Tensor | None = None,
        z_valid: torch.Tensor | None = None,
        x_pos: torch.Tensor | None = None,
        z_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x "b t d", z "b r d_z" (default: x), z_valid "b r" bool; x_pos "t" / z_pos "r" turn on RoPE."""
        hx = self.norm_q(x)
        if (z is None) != (self.norm_kv is None):
            raise ValueError("a cross-attention block needs z; a self-attention block takes none")
        hz = hx if z is None else self.norm_kv(z)
        q = split_heads(self.q_proj(hx), self.num_heads)
        k = split_heads(self.k_proj(hz), self.num_heads)
        v = split_heads(self.v_proj(hz), self.num_heads)
        if x_pos is not None and z_pos is not None:
            q = rope(q, rope_tables(x_pos[None], q.shape[-1]))
            k = rope(k, rope_tables(z_pos[None], k.shape[-1]))
        mask = (
            torch.ones(1, 1, 1, k.shape[2], dtype=torch.bool, device=x.device)
            if z_valid is None
            else (z_valid[:, None, None, :])
        )
        return x + self.o_proj(merge_heads(attention(q, k, v, mask)))


class ResidualAGP(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w, heads = cfg.head_expert.width, cfg.agp_num_heads
        self.explicit = AttentionBlock(w, heads, z_width=cfg.ear_expert.width) if cfg.use_ear else None
        self.implicit = AttentionBlock(w, heads) if cfg.use_iar else None
        self.fuse_in = nn.Linear(2 * w, w) if cfg.use_ear and cfg.use_iar else None
        self.fusion = AttentionBlock(w, heads, cross=False)
        self.use_ear, self.use_iar = cfg.use_ear, cfg.use_iar
        self.register_buffer("action_time", torch.arange(cfg.head.horizon) * float(cfg.head.shift), persistent=False)
        self.register_buffer(
            "ref_time", torch.arange(cfg.reference.horizon) * float(cfg.reference.shift), persistent=False
        )

    def guide(self, z_ex=None, z_ex_valid=None, z_im=None, query_valid=None) -> Callable[[torch.Tensor], torch.Tensor]:
        return functools.partial(self, z_ex=z_ex, z_ex_valid=z_ex_valid, z_im=z_im, query_valid=query_valid)

    def forward(self, query, z_ex=None, z_ex_valid=None, z_im=None, query_valid=None) -> torch.Tensor:
        """query "b t d" (noisy action tokens), z_ex "b r d_ear", z_ex_valid "b r", z_im "b n d", query_valid "b t"."""
        check_guidance(self, z_ex, z_im)
        parts = []
        if self.explicit is not None:
            parts.append(self.explicit(query, z_ex, z_ex_valid, self.action_time, self.ref_time))
        if self.implicit is not None:
            parts.append(self.implicit(query, z_im))
        fused = parts[0] if self.fuse_in is None else self.fuse_in(torch.cat(parts, dim=-1))
        return self.fusion(fused, z_valid=query_valid)


def check_guidance(agp: nn.Module, z_ex: torch.Tensor | None, z_im: torch.Tensor | None) -> None:
    if (z_ex is None) == agp.use_ear or (z_im is None) == agp.use_iar:
        raise ValueError("AGP got guidance that does not match its config (EAR / IAR on or off)")


def make_agp(cfg: ModelConfig) -> nn.Module:
    """The configured AGP variant; forward(query, z_ex, z_ex_valid, z_im, query_valid) -> head input "b t d";
    guide(z_ex, z_ex_valid, z_im, query_valid) -> that as a function of the query alone."""
    return OfficialAGP(cfg) if cfg.agp == "official" else ResidualAGP(cfg)
