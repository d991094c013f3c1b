"""The VLM prefix: camera images + prompt -> per-layer key/value cache (PaliGemma through transformers).

Images come first (each camera's SigLIP patch tokens through the PaliGemma projector), then the prompt tokens;
attention within the prefix is bidirectional over the valid tokens. One pass gives, for every Gemma layer i,
the keys (after RoPE) and values that the action experts and the IAR read. The last layer's attention output
and MLP are never needed (nothing reads the prefix hidden states after the final K/V), so they are skipped.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import nn
from transformers import GemmaConfig as HFGemmaConfig
from transformers import PaliGemmaConfig, SiglipVisionConfig

from acot.compat import paligemma_model, scaled_token_embeddings
from acot.config import ModelConfig
from acot.models.layers import attention, merge_heads, rope, rope_tables, split_heads
from acot.types import Observation

# What the VLM's last layer never runs (only its K/V are computed): no gradient reaches it.
UNUSED_IN_LAST_LAYER = ("self_attn.q_proj", "self_attn.o_proj", "post_attention_layernorm", "mlp")


@dataclass(frozen=True)
class PrefixCache:
    """keys / values: n tensors "b k p e" (keys after RoPE); mask "b p" bool (valid prefix tokens);
    next_position "b" long: the RoPE position of the first suffix token (number of valid prefix tokens)."""

    keys: tuple[torch.Tensor, ...]
    values: tuple[torch.Tensor, ...]
    mask: torch.Tensor
    next_position: torch.Tensor

    @property
    def num_layers(self) -> int:
        return len(self.keys)


def paligemma_hf_config(cfg: ModelConfig) -> PaliGemmaConfig:
    """The transformers PaliGemma config for our sizes (so HF-format PaliGemma checkpoints map 1:1)."""
    v, g = cfg.vision, cfg.llm
    vision = SiglipVisionConfig(
        hidden_size=v.width,
        intermediate_size=v.mlp_dim,
        num_hidden_layers=v.depth,
        num_attention_heads=v.num_heads,
        patch_size=v.patch_size,
        image_size=v.image_size,
        vision_use_head=False,
        projection_dim=g.width,
    )
    text = HFGemmaConfig(
        hidden_size=g.width,
        intermediate_size=g.mlp_dim,
        num_hidden_layers=g.depth,
        num_attention_heads=g.num_heads,
        num_key_value_heads=g.num_kv_heads,
        head_dim=g.head_dim,
        vocab_size=g.vocab_size,
    )
    return PaliGemmaConfig(
        vision_config=vision.to_dict(),
        text_config=text.to_dict(),
        projection_dim=g.width,
        hidden_size=g.width,
    )


def prefix_layer(layer: nn.Module, g, h: torch.Tensor, positions, attn_mask: torch.Tensor, query_valid, last: bool):
    """One Gemma decoder layer over the prefix "b p d"; -> (h, K "b kv p dh" after RoPE, V "b kv p dh").

    attn_mask "b 1 p p" and query_valid "b 1 p 1" come from `prefix_masks`."""
    x = layer.input_layernorm(h)
    sa = layer.self_attn
    k = rope(split_heads(sa.k_proj(x), g.num_kv_heads), positions)
    v = split_heads(sa.v_proj(x), g.num_kv_heads)
    if last:
        return h, k, v
    q = rope(split_heads(sa.q_proj(x), g.num_heads), positions) * query_valid
    h = h + sa.o_proj(merge_heads(attention(q, k, v, attn_mask)))
    return h + layer.mlp(layer.post_attention_layernorm(h)), k, v


def prefix_masks(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Valid tokens "b p" -> (RoPE positions "b p", attention mask "b 1 p p", query scale "b 1 p 1").

    As openpi (JAX and PyTorch): positions count valid tokens from 0 (a padded token repeats its predecessor's;
    leading padding sits at -1); a valid token attends bidirectionally to the valid ones; a padded token's row
    is masked out entirely, which openpi's softmax over uniformly -2.4e38 logits turns into a uniform average
    over all tokens. Zeroing its query over an all-true row gives that same average. Only the padded tokens'
    own K/V depend on it, and those matter where something reads them unmasked (the official IAR).
    """
    positions = mask.long().cumsum(dim=1) - 1
    rows = mask[:, None, :, None]
    attn_mask = (rows & mask[:, None, None, :]) | ~rows
    return positions, attn_mask, rows.to(torch.float32)


class VLMBackbone(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.paligemma = paligemma_model(paligemma_hf_config(cfg))  # one SigLIP module tree on every version
        # Nothing reads the prefix hidden states after the last layer's K/V: its attention output, MLP and the
        # final norm never run, so they take no gradient (and DDP does not wait for one).
        lm = self.paligemma.language_model
        lm.norm.requires_grad_(False)
        for path in UNUSED_IN_LAST_LAYER:
            lm.layers[-1].get_submodule(path).requires_grad_(False)
        if cfg.freeze_llm:  # as the official freeze filter: the LLM, and its embedder unless told otherwise
            lm.requires_grad_(False)
            lm.embed_tokens.requires_grad_(not cfg.freeze_llm_embedder)
        # Each decoder layer runs `prefix_layer` as its forward: calls then go through nn.Module.__call__, where
        # FSDP2 unshards a layer's parameters and gradient checkpointing wraps it, with parameter names unchanged.
        for layer in lm.layers:
            layer.forward = functools.partial(prefix_layer, layer, cfg.llm)

    @property
    def language_model(self):
        return self.paligemma.language_model

    def embed_images(self, images: torch.Tensor) -> torch.Tensor:
        """ "b c h w" in [-1, 1] -> "b p d" image tokens in the LLM's width."""
        feats = self.paligemma.vision_tower(pixel_values=images).last_hidden_state
        return self.paligemma.multi_modal_projector(feats)

    def embed(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """Prefix embeddings "b p d" and validity "b p"."""
        cfg = self.cfg
        missing = [k for k in cfg.image_keys if k not in obs.images]
        if missing:
            raise KeyError(f"observation is missing camera(s) {missing}; the model expects {list(cfg.image_keys)}")
        b = obs.batch_size
        size = cfg.vision.image_size
        for key in cfg.image_keys:
            shape = tuple(obs.images[key].shape)
            if shape != (b, 3, size, size):
                raise ValueError(f"image {key!r} has shape {shape}, expected {(b, 3, size, size)}")
        if obs.tokens.ndim != 2 or obs.tokens.shape != obs.token_mask.shape:
            raise ValueError(
                f"tokens {tuple(obs.tokens.shape)} and token_mask {tuple(obs.token_mask.shape)} must both be 'b l'"
            )
        pixels = torch.cat([obs.images[k] for k in cfg.image_keys], dim=0)
        dtype = self.paligemma.multi_modal_projector.linear.weight.dtype
        img = self.embed_images(pixels.to(dtype))  # "(n b) p d"
        img = img.view(len(cfg.image_keys), b, *img.shape[1:]).transpose(0, 1).flatten(1, 2)  # "b (n p) d"
        per_image = cfg.vision.tokens_per_image
        img_mask = torch.stack([obs.image_masks[k].bool() for k in cfg.image_keys], dim=1)  # "b n"
        # expand + flatten, not repeat_interleave: no host round trip, so the prefix can be captured in a CUDA graph
        img_mask = img_mask[:, :, None].expand(-1, -1, per_image).flatten(1)
        txt = scaled_token_embeddings(self.language_model.embed_tokens, obs.tokens)  # PaliGemma's images: unscaled
        return torch.cat([img, txt.to(img.dtype)], dim=1), torch.cat([img_mask, obs.token_mask.bool()], dim=1)

    def forward(self, obs: Observation) -> PrefixCache:
        h, mask = self.embed(obs)
        positions, attn_mask, query_valid = prefix_masks(mask)
        positions = rope_tables(positions, self.cfg.llm.head_dim)
        query_valid = query_valid.to(h.dtype)
        keys, values = [], []
        layers = self.language_model.layers
        for i, layer in enumerate(layers):
            last = i == len(layers) - 1  # the final layer's outputs feed nothing: only its K/V are computed
            h, k, v = layer(h, positions, attn_mask, query_valid, last)
            keys.append(k)
            values.append(v)
        return PrefixCache(tuple(keys), tuple(values), mask, mask.long().sum(dim=1))
