"""Small building blocks shared by the VLM prefix and the action experts: Gemma norms, RoPE, attention, MLP."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

ROPE_THETA = 10_000.0  # Gemma


class RMSNorm(nn.Module):
    """Gemma RMSNorm: x / rms(x) * (1 + weight), computed in fp32."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.square().mean(-1, keepdim=True) + self.eps) * (1.0 + self.weight.float())
        return y.type_as(x)


class AdaRMSNorm(nn.Module):
    """pi0.5 adaptive RMSNorm: a zero-initialised Dense(cond) gives (scale, shift, gate) per norm.

    y = x / rms(x) * (1 + scale) + shift, and the caller adds `gate * f(y)` to the residual stream. As in openpi
    the Dense starts at zero, so every gated block starts closed (identity) and the gates train open.
    """

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.dense.weight)
        nn.init.zeros_(self.dense.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        if cond is None:
            raise ValueError("AdaRMSNorm needs a conditioning vector (the time embedding)")
        scale, shift, gate = self.dense(cond)[:, None, :].chunk(3, dim=-1)  # each "b 1 d"
        xf = x.float()
        y = xf * torch.rsqrt(xf.square().mean(-1, keepdim=True) + self.eps)
        y = y * (1.0 + scale.float()) + shift.float()
        return y.type_as(x), gate


def gated_residual(x: torch.Tensor, y: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
    return x + y if gate is None else x + y * gate


def rope_tables(positions: torch.Tensor, head_dim: int, theta: float = ROPE_THETA):
    """(cos, sin), each "b 1 s e/2", for positions "b s": computed once and shared by all layers."""
    half = head_dim // 2
    inv_freq = 1.0 / theta ** (torch.arange(0, half, device=positions.device, dtype=torch.float32) / half)
    angle = positions.float()[:, None, :, None] * inv_freq
    return angle.cos(), angle.sin()


def rope(x: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Rotary embedding (Gemma / HF "rotate half" layout): x "b k s e", tables from `rope_tables`."""
    cos, sin = tables
    half = x.shape[-1] // 2
    x1, x2 = x.float()[..., :half], x.float()[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).type_as(x)


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Grouped-query attention. q "b h s e", k/v "b k p e", mask bool broadcastable to "b h s p"."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=q.shape[1] != k.shape[1])


def split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """ "b s (h e)" -> "b h s e"."""
    b, s, _ = x.shape
    return x.view(b, s, num_heads, -1).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """ "b h s e" -> "b s (h e)"."""
    b, h, s, e = x.shape
    return x.transpose(1, 2).reshape(b, s, h * e)


class GeGLU(nn.Module):
    """Gemma MLP: down(gelu_tanh(gate(x)) * up(x)); key names as in transformers' GemmaMLP."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.gate_proj = nn.Linear(dim, hidden, bias=False)
        self.up_proj = nn.Linear(dim, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))
