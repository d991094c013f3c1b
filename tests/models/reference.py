"""A deliberately naive, non-cached reference: the whole [prefix; suffix] sequence runs through every layer
jointly (VLM weights for prefix tokens, expert weights for suffix tokens, one attention with a block mask),
recomputed at every denoising step. The cached implementation must match it."""

from __future__ import annotations

import functools

import torch

from acot.models.backbone import PrefixCache
from acot.models.expert import _norm
from acot.models.flow import euler_times
from acot.models.layers import attention, gated_residual, merge_heads, rope, rope_tables, split_heads


def joint_forward(policy, obs, denoiser, x_t, t, *, valid=None, state=None, guide=None):
    """-> (velocity "b t a", prefix keys per layer, prefix values per layer)."""
    g = policy.cfg.llm
    h_pre, pre_mask = policy.backbone.embed(obs)
    h_suf, suf_mask, cond = denoiser.embed_suffix(x_t, t, valid=valid, state=state, guide=guide)
    b, p, s = h_pre.shape[0], h_pre.shape[1], h_suf.shape[1]
    pos_pre = rope_tables(pre_mask.long().cumsum(1) - 1, g.head_dim)
    pos_suf = rope_tables(pre_mask.long().sum(1, keepdim=True) + torch.arange(s)[None], g.head_dim)
    # openpi's prefix pass: a padded prefix token's row is all masked, i.e. a uniform average over the prefix
    # (here: a zero query over all prefix keys).
    pad_row = ~pre_mask[:, :, None]
    top = torch.cat([pre_mask[:, None, :].expand(b, p, p) | pad_row, torch.zeros(b, p, s, dtype=torch.bool)], dim=2)
    q_scale = torch.cat([pre_mask, torch.ones(b, s, dtype=torch.bool)], dim=1)[:, None, :, None].float()
    bottom = torch.cat([pre_mask[:, None, :].expand(b, s, p), suf_mask], dim=2)
    mask = torch.cat([top, bottom], dim=1)[:, None]
    keys, values = [], []
    for vlm, exp in zip(policy.backbone.language_model.layers, denoiser.expert.layers, strict=True):
        xp = vlm.input_layernorm(h_pre)
        xs, gate = _norm(exp.input_layernorm, h_suf, cond)
        a, e = vlm.self_attn, exp.self_attn
        kp = rope(split_heads(a.k_proj(xp), g.num_kv_heads), pos_pre)
        vp = split_heads(a.v_proj(xp), g.num_kv_heads)
        keys.append(kp)
        values.append(vp)
        q = (
            torch.cat(
                [
                    rope(split_heads(a.q_proj(xp), g.num_heads), pos_pre),
                    rope(split_heads(e.q_proj(xs), g.num_heads), pos_suf),
                ],
                dim=2,
            )
            * q_scale
        )
        k = torch.cat([kp, rope(split_heads(e.k_proj(xs), g.num_kv_heads), pos_suf)], dim=2)
        v = torch.cat([vp, split_heads(e.v_proj(xs), g.num_kv_heads)], dim=2)
        out = attention(q, k, v, mask)
        h_pre = h_pre + a.o_proj(merge_heads(out[:, :, :p]))
        h_suf = gated_residual(h_suf, e.o_proj(merge_heads(out[:, :, p:])), gate)
        h_pre = h_pre + vlm.mlp(vlm.post_attention_layernorm(h_pre))
        xs, gate = _norm(exp.post_attention_layernorm, h_suf, cond)
        h_suf = gated_residual(h_suf, exp.mlp(xs), gate)
    out = _norm(denoiser.expert.norm, h_suf, cond)[0]
    return denoiser.action_out_proj(out[:, -x_t.shape[1] :]).float(), keys, values


def reference_sample(policy, obs, noise, ref_noise=None):
    cfg = policy.cfg
    state = None if cfg.discrete_state else obs.state
    dummy = torch.zeros_like(noise)
    _, keys, values = joint_forward(policy, obs, policy.head, dummy, torch.ones(noise.shape[0]), state=state)
    _, mask = policy.backbone.embed(obs)
    cache = PrefixCache(tuple(keys), tuple(values), mask, mask.long().sum(1))
    z_im = None if policy.iar is None else policy.iar(cache)

    def integrate(denoiser, x, steps, guide=None):
        for t, dt in euler_times(steps):
            tt = torch.full((x.shape[0],), t)
            x = x - dt * joint_forward(policy, obs, denoiser, x, tt, state=state, guide=guide)[0]
        return x

    z_ex = coarse = None
    if policy.ear is not None:
        coarse = integrate(policy.ear.denoiser, ref_noise, cfg.reference.num_steps)
        z_ex = policy.ear.embed(coarse)
    guide = None if policy.agp is None else functools.partial(policy.agp, z_ex=z_ex, z_im=z_im)
    return integrate(policy.head, noise, cfg.head.num_steps, guide), coarse
