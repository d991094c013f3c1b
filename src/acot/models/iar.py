"""Implicit Action Reasoner (paper Sec. 3.3): latent action priors pulled out of every VLM layer's K/V cache.

For VLM layer i, as the official extractors (acot_vla.py) compute it:

    Q_i   = query_params[i]  ("M x c", learnable)  or  mean_p K_i  (attention pooling, "1 x c")
    a_i   = softmax((Q_i W_q)(K_i W_k)^T / sqrt(e)) (V_i W_v)     per head, h heads of e = dim / h
    z_i   = out_proj(mean over the M queries of a_i)               "d_head"

with K_i / V_i layer i's cached keys (after RoPE) and values, c = num_kv_heads * head_dim (the head_dim 256 of
pi0.5's single KV head). Z_im stacks the n layers: "b n d_head". The variants differ in Q and in the attention
width `dim` (official: d' = head_dim / 2 = 128 for downsample, 8 x 256 for query and attention pooling).
W_q, W_k, W_v and out_proj (Linears with bias) are shared by groups of `share_every` consecutive layers;
the queries are per layer. The official code attends to every prefix token, padding included (`masked`
turns masking on). All layers run as one batched einsum, which keeps the IAR's latency a few ops.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from acot.config import ModelConfig
from acot.models.backbone import PrefixCache


def _linears(n: int, fan_in: int, fan_out: int) -> nn.ModuleList:
    return nn.ModuleList(nn.Linear(fan_in, fan_out) for _ in range(n))


def _stacked(linears: nn.ModuleList, group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-layer (weight "n in out", bias "n out") from the per-group Linears."""
    w = torch.stack([lin.weight for lin in linears]).transpose(1, 2)
    b = torch.stack([lin.bias for lin in linears])
    return w[group], b[group]


class ImplicitActionReasoner(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.iar is None:
            raise ValueError("ImplicitActionReasoner needs cfg.iar")
        iar, llm = cfg.iar, cfg.llm
        self.variant, self.masked, self.num_heads = iar.variant, iar.masked, iar.num_heads
        self.num_layers = llm.depth
        groups = llm.depth // iar.share_every
        self.register_buffer("group_of_layer", torch.arange(llm.depth) // iar.share_every, persistent=False)
        c = llm.kv_dim
        if iar.variant != "attention_pooling":
            # Official init: standard normal queries (jax.random.normal).
            self.query_params = nn.ParameterList(
                nn.Parameter(torch.randn(iar.num_queries, c)) for _ in range(llm.depth)
            )
        self.q_proj = _linears(groups, c, iar.dim)
        self.k_proj = _linears(groups, c, iar.dim)
        self.v_proj = _linears(groups, c, iar.dim)
        self.out_proj = _linears(groups, iar.dim, cfg.head_expert.width)

    def forward(self, cache: PrefixCache) -> torch.Tensor:
        """Prefix cache -> Z_im "b n d_head"."""
        if cache.num_layers != self.num_layers:
            raise ValueError(f"prefix cache has {cache.num_layers} layers, the IAR expects {self.num_layers}")
        grp = self.group_of_layer
        dtype = self.q_proj[0].weight.dtype
        keys = torch.stack(cache.keys).transpose(2, 3).flatten(3).to(dtype)  # "n b p c"
        values = torch.stack(cache.values).transpose(2, 3).flatten(3).to(dtype)
        n, b = keys.shape[:2]
        valid = cache.mask[None, :, :, None].to(dtype)  # "1 b p 1"
        if self.variant == "attention_pooling":
            if self.masked:
                q_in = (keys * valid).sum(2, keepdim=True) / valid.sum(2, keepdim=True).clamp_min(1.0)
            else:
                q_in = keys.mean(dim=2, keepdim=True)  # "n b 1 c"
        else:
            q_in = torch.stack(list(self.query_params))[:, None].expand(n, b, -1, -1)  # "n b m c"
        wq, bq = _stacked(self.q_proj, grp)
        wk, bk = _stacked(self.k_proj, grp)
        wv, bv = _stacked(self.v_proj, grp)
        q = self._heads(torch.einsum("nbmc,ncd->nbmd", q_in, wq) + bq[:, None, None])  # "n b h m e"
        k = self._heads(torch.einsum("nbpc,ncd->nbpd", keys, wk) + bk[:, None, None])
        v = self._heads(torch.einsum("nbpc,ncd->nbpd", values, wv) + bv[:, None, None])
        logits = torch.einsum("nbhme,nbhpe->nbhmp", q, k) / math.sqrt(q.shape[-1])
        if self.masked:
            logits = logits.masked_fill(~cache.mask[None, :, None, None, :], torch.finfo(logits.dtype).min)
        pooled = torch.einsum("nbhmp,nbhpe->nbhme", logits.softmax(dim=-1), v).mean(dim=3)  # "n b h e"
        # The official query and downsample extractors flatten the heads as "(e h)" before out_proj (a transpose
        # before the reshape), attention pooling as "(h e)"; the order matters for their weights.
        pooled = pooled.flatten(2) if self.variant == "attention_pooling" else pooled.transpose(2, 3).flatten(2)
        wo, bo = _stacked(self.out_proj, grp)
        z = torch.einsum("nbd,ndo->nbo", pooled, wo) + bo[:, None]
        return z.transpose(0, 1)  # "b n d_head"

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """ "n b s (h e)" -> "n b h s e"."""
        return x.unflatten(-1, (self.num_heads, -1)).transpose(2, 3)
