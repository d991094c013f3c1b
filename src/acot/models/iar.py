"""Implicit Action Reasoner (paper Sec. 3.3): latent action priors pulled out of every VLM layer's K/V cache.

For VLM layer i: a learnable query Q_i ("M x d"), cross-attention over that layer's cached keys/values, average
pooling over the M queries, then an MLP -> z_i; Z_im stacks the n layers ("b n d_head"). Three interaction
strategies (paper Table "KV-cache interaction strategies"):
    downsample         Q_i W_Q, K_i W_K, V_i W_V all projected to d' (=128) before attending (the paper's default)
    query              learnable queries attend to the original keys/values (in key space, dim k*e)
    attention_pooling  no learnable query: the query is the mean of layer i's valid keys
All layers run as one batched einsum (layer is a leading axis), which keeps the IAR's latency a few ops.
Layers i and j share projectors (W_Q, W_K, W_V and the MLP) when i // share_every == j // share_every; the
queries Q_i are always per layer.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from acot.config import ModelConfig
from acot.models.backbone import PrefixCache


def _param(*shape: int, fan_in: int) -> nn.Parameter:
    return nn.Parameter(torch.randn(*shape) / math.sqrt(fan_in))


class ImplicitActionReasoner(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.iar is None:
            raise ValueError("ImplicitActionReasoner needs cfg.iar")
        iar, llm = cfg.iar, cfg.llm
        self.variant = iar.variant
        self.num_layers = llm.depth
        groups = -(-llm.depth // iar.share_every)
        self.register_buffer("group_of_layer", torch.arange(llm.depth) // iar.share_every, persistent=False)
        kv = llm.kv_dim
        out = cfg.head_expert.width
        if iar.variant == "downsample":
            self.query = _param(llm.depth, iar.num_queries, llm.width, fan_in=1)  # Q_i in R^{M x d}
            self.w_q = _param(groups, llm.width, iar.dim, fan_in=llm.width)
            self.w_k = _param(groups, kv, iar.dim, fan_in=kv)
            self.w_v = _param(groups, kv, iar.dim, fan_in=kv)
            feat = iar.dim
        else:
            if iar.variant == "query":
                self.query = _param(llm.depth, iar.num_queries, kv, fan_in=1)
            feat = kv
        # MLP projector feat -> feat -> d_head, per group.
        self.mlp_w1 = _param(groups, feat, feat, fan_in=feat)
        self.mlp_b1 = nn.Parameter(torch.zeros(groups, feat))
        self.mlp_w2 = _param(groups, feat, out, fan_in=feat)
        self.mlp_b2 = nn.Parameter(torch.zeros(groups, out))

    def forward(self, cache: PrefixCache) -> torch.Tensor:
        """Prefix cache -> Z_im "b n d_head"."""
        if cache.num_layers != self.num_layers:
            raise ValueError(f"prefix cache has {cache.num_layers} layers, the IAR expects {self.num_layers}")
        dtype = self.mlp_w1.dtype
        keys = torch.stack(cache.keys).transpose(2, 3).flatten(3).to(dtype)  # "n b p (k e)"
        values = torch.stack(cache.values).transpose(2, 3).flatten(3).to(dtype)
        n, b = keys.shape[:2]
        grp = self.group_of_layer
        mask = cache.mask[None, :, None, :]  # "1 b 1 p"
        if self.variant == "downsample":
            k = torch.einsum("nbpc,ncd->nbpd", keys, self.w_k[grp])
            v = torch.einsum("nbpc,ncd->nbpd", values, self.w_v[grp])
            q = torch.einsum("nmc,ncd->nmd", self.query, self.w_q[grp])
            q = q[:, None].expand(n, b, *q.shape[1:])
        elif self.variant == "query":
            k, v = keys, values
            q = self.query[:, None].expand(n, b, *self.query.shape[1:])
        else:  # attention_pooling
            k, v = keys, values
            w = cache.mask.to(dtype)[None, :, :, None]
            q = (keys * w).sum(2, keepdim=True) / w.sum(2, keepdim=True).clamp_min(1.0)  # "n b 1 c"
        pooled = F.scaled_dot_product_attention(q, k, v, attn_mask=mask).mean(dim=2)  # "n b feat"
        h = F.gelu(torch.einsum("nbf,nfg->nbg", pooled, self.mlp_w1[grp]) + self.mlp_b1[grp, None])
        z = torch.einsum("nbf,nfo->nbo", h, self.mlp_w2[grp]) + self.mlp_b2[grp, None]
        return z.transpose(0, 1)  # "b n d_head"
