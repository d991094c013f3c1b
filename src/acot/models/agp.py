"""Action-Guided Prediction (paper Sec. 3.4): the noisy action tokens query the explicit and implicit priors.

    Q      = action_in_proj(x_t)                               "b t d"   (the head's own input projection)
    S_ex   = CrossAttn(Q, Z_ex)                                 "b t d"   Z_ex: the reference embedding "b r d"
    S_im   = CrossAttn(Q, Z_im)                                 "b t d"   Z_im: IAR features, one per VLM layer
    h_bar  = SelfAttn(Linear([S_ex ; S_im]))                    "b t d"   -> the action-head expert's input

[S_ex ; S_im] is concatenated per action step (feature axis), so the fused sequence keeps one token per step and
the head expert is unchanged in length. Every block is pre-norm and residual, so the noisy actions themselves
reach the head (a bare cross-attention output would only carry them through its attention weights). With only
one guidance enabled (the EAR-only / IAR-only ablations) its S goes straight into the fusion block.
In the explicit cross-attention, RoPE runs on frame time (step j of a trajectory with shift s sits at frame
j * s), so an action step and the reference steps around it know how they line up in time.
"""

from __future__ import annotations

import torch
from torch import nn

from acot.config import ModelConfig
from acot.models.layers import RMSNorm, attention, merge_heads, rope, rope_tables, split_heads


class AttentionBlock(nn.Module):
    """x + o(Attn(q(norm(x)), k(norm(z)), v(norm(z)))); self-attention when z is None."""

    def __init__(self, width: int, num_heads: int, cross: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.norm_q = RMSNorm(width)
        self.norm_kv = RMSNorm(width) if cross else None
        self.q_proj = nn.Linear(width, width, bias=False)
        self.k_proj = nn.Linear(width, width, bias=False)
        self.v_proj = nn.Linear(width, width, bias=False)
        self.o_proj = nn.Linear(width, width, bias=False)

    def forward(
        self,
        x: torch.Tensor,
        z: torch.Tensor | None = None,
        z_valid: torch.Tensor | None = None,
        x_pos: torch.Tensor | None = None,
        z_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x "b t d", z "b r d" (default: x), z_valid "b r" bool; x_pos "t" / z_pos "r" turn on RoPE."""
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


class ActionGuidedPrediction(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w, heads = cfg.head_expert.width, cfg.agp_num_heads
        self.explicit = AttentionBlock(w, heads) if cfg.use_ear else None
        self.implicit = AttentionBlock(w, heads) if cfg.use_iar else None
        self.fuse_in = nn.Linear(2 * w, w) if cfg.use_ear and cfg.use_iar else None
        self.fusion = AttentionBlock(w, heads, cross=False)
        self.register_buffer("action_time", torch.arange(cfg.head.horizon) * float(cfg.head.shift), persistent=False)
        self.register_buffer(
            "ref_time", torch.arange(cfg.reference.horizon) * float(cfg.reference.shift), persistent=False
        )

    def forward(
        self,
        query: torch.Tensor,
        z_ex: torch.Tensor | None = None,
        z_ex_valid: torch.Tensor | None = None,
        z_im: torch.Tensor | None = None,
        query_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """query "b t d" (noisy action tokens), z_ex "b r d", z_ex_valid "b r", z_im "b n d", query_valid "b t"."""
        if (z_ex is None) != (self.explicit is None) or (z_im is None) != (self.implicit is None):
            raise ValueError("AGP got guidance that does not match its config (EAR / IAR on or off)")
        parts = []
        if self.explicit is not None:
            parts.append(self.explicit(query, z_ex, z_ex_valid, self.action_time, self.ref_time))
        if self.implicit is not None:
            parts.append(self.implicit(query, z_im))
        fused = parts[0] if self.fuse_in is None else self.fuse_in(torch.cat(parts, dim=-1))
        return self.fusion(fused, z_valid=query_valid)
