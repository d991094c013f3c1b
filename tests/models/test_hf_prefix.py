"""The prefix against transformers' own PaliGemma forward on the same weights (code nobody here wrote).

transformers builds the image tokens (SigLIP + projector), embeds and scales the prompt tokens, and runs every
Gemma layer; its per-layer cache holds the keys (after RoPE) and values that our experts and the IAR read. The
attention mask is pi0's bidirectional prefix mask over valid tokens, given to transformers as a 4-D mask, with
pi0's positions (valid tokens counted from 0). Norm weights are randomized so no norm is an identity.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from transformers import PaliGemmaForConditionalGeneration

from acot.config import make_config
from acot.data.synthetic import random_observation
from acot.models import ACoTPolicy
from acot.models.backbone import paligemma_hf_config
from acot.models.weights import paligemma_name


@pytest.fixture(scope="module", params=["pi05", "acot"])
def pair(request):
    cfg = make_config(request.param, "tiny")
    hf_cfg = paligemma_hf_config(cfg)
    hf_cfg.image_token_id = cfg.llm.vocab_size - 1  # a placeholder id inside the tiny vocabulary
    torch.manual_seed(0)
    hf = PaliGemmaForConditionalGeneration(hf_cfg).eval()
    with torch.no_grad():
        for name, p in hf.named_parameters():
            if "norm" in name:
                p.normal_(0.0, 0.3)
    policy = ACoTPolicy(cfg).eval()
    state = {"backbone.paligemma." + paligemma_name(k): v for k, v in hf.state_dict().items()}
    result = policy.load_state_dict({k: v for k, v in state.items() if not k.startswith("backbone.paligemma.lm_head")},
                                    strict=False)  # fmt: skip
    assert not result.unexpected_keys
    assert not [k for k in result.missing_keys if k.startswith("backbone.")]
    return cfg, hf, policy


def _hf_prefix_cache(cfg, hf, obs):
    """transformers' per-layer (keys, values) and the valid-token mask "b p" for our observation."""
    b, per = obs.batch_size, cfg.vision.tokens_per_image
    n = len(cfg.image_keys)
    ids = torch.cat([torch.full((b, n * per), hf.config.image_token_id), obs.tokens], dim=1)
    cams = torch.stack([obs.image_masks[k] for k in cfg.image_keys], dim=1).repeat_interleave(per, dim=1)
    mask = torch.cat([cams, obs.token_mask], dim=1)
    pixels = torch.stack([obs.images[k] for k in cfg.image_keys], dim=1).flatten(0, 1)  # sample-major, camera order
    square = mask[:, None, None, :].expand(b, 1, mask.shape[1], mask.shape[1])
    attn = torch.where(square, 0.0, torch.finfo(torch.float32).min)
    positions = (mask.long().cumsum(dim=1) - 1).clamp_min(0)
    with torch.no_grad():
        out = hf.model(input_ids=ids, pixel_values=pixels, attention_mask=attn, position_ids=positions, use_cache=True)
    cache = getattr(out, "cache", None) or out.past_key_values
    return [(layer.keys, layer.values) for layer in cache.layers], mask


def test_prefix_kv_equals_transformers_paligemma(pair):
    cfg, hf, policy = pair
    obs = random_observation(cfg, 2, torch.Generator().manual_seed(3))
    # Prompt ids below the image placeholder; one sample without its wrist camera.
    obs = dataclasses.replace(obs, tokens=obs.tokens.clamp(max=cfg.llm.vocab_size - 2) * obs.token_mask)
    obs.image_masks[cfg.image_keys[-1]][1] = False
    theirs, mask = _hf_prefix_cache(cfg, hf, obs)
    with torch.no_grad():
        ours = policy.backbone(obs)
    assert len(theirs) == ours.num_layers == cfg.llm.depth
    torch.testing.assert_close(ours.mask, mask, rtol=0, atol=0)
    valid = mask[:, None, :, None]  # padded tokens' K/V are never attended to: compare the valid ones
    for i, (k, v) in enumerate(theirs):
        assert k.shape == ours.keys[i].shape and v.shape == ours.values[i].shape
        assert k[valid.expand_as(k)].abs().max() > 0.1  # the comparison is not of zeros
        torch.testing.assert_close(ours.keys[i] * valid, k * valid, rtol=1e-5, atol=1e-5, msg=f"keys of layer {i}")
        torch.testing.assert_close(ours.values[i] * valid, v * valid, rtol=1e-5, atol=1e-5, msg=f"values of layer {i}")
