"""Flow matching as in pi0 / pi0.5: pure functions, t=1 is noise (see acot.types)."""

from __future__ import annotations

import math

import numpy as np
import torch


def sample_time(batch_size: int, *, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
    """t ~ Beta(1.5, 1) * 0.999 + 0.001, shape "b".

    Beta(alpha, 1) has CDF x**alpha, so U**(1/alpha) samples it exactly and honours `generator`.
    """
    u = torch.rand(batch_size, generator=generator, device=device)
    return u.pow(1.0 / 1.5) * 0.999 + 0.001


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t = t * noise + (1 - t) * actions; actions/noise "b t a", t "b"."""
    t = t.to(actions.dtype)[:, None, None]
    return t * noise + (1 - t) * actions


def velocity_target(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """u = d x_t / d t = noise - actions."""
    return noise - actions


@torch.compiler.assume_constant_result  # a pure function of an int: a compiled sample_actions takes its floats
def euler_times(num_steps: int) -> list[tuple[float, float]]:
    """(t, dt) for each Euler step from t=1 down to t=0.

    t is stepped in float32 exactly as openpi and the official ACoT code do (`time += dt` while
    `time >= -dt / 2`): from the third step on it sits an ulp or two off 1 - i/n, and the sincos time features
    (shortest period 4e-3) see that difference.
    """
    if num_steps <= 0:
        raise ValueError(f"num_steps must be positive, got {num_steps}")
    dt = np.float32(-1.0 / num_steps)
    t, out = np.float32(1.0), []
    while t >= -dt / 2:
        out.append((float(t), float(-dt)))
        t = np.float32(t + dt)
    return out


def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, dim_mask: torch.Tensor | None = None):
    """Mean squared error over valid steps (and valid dims); "b t a", valid "b t", dim_mask "a" or "b a".

    Padded steps are excluded from numerator and denominator alike, so padding never dilutes or changes the loss.
    Each sample's error is averaged over its own valid elements, then samples are averaged: every sample weighs
    the same, and the loss of a batch split across data-parallel ranks averages to the loss of the whole batch.
    """
    weight = valid.to(pred.dtype)[:, :, None].expand_as(pred)
    if dim_mask is not None:
        dims = dim_mask.to(pred.dtype)
        weight = weight * (dims[None, None, :] if dims.ndim == 1 else dims[:, None, :])
    err = (pred.float() - target.float()).square() * weight
    return (err.sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp_min(1.0)).mean()


def sincos_time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """pi0's sine-cosine embedding of a scalar time in [0, 1]: "b" -> "b d".

    In float32, op by op as the JAX `posemb_sincos` that trained pi0.5 and the official ACoT model
    (openpi's PyTorch port uses float64): at the shortest period the angle reaches ~1.5e3 rad, where a float32
    ulp is ~1e-4 rad, enough to move velocities by a few 1e-5.
    """
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    f32 = dict(device=t.device, dtype=torch.float32)
    fraction = torch.linspace(0.0, 1.0, dim // 2, **f32)
    period = torch.tensor(min_period, **f32) * torch.tensor(max_period / min_period, **f32) ** fraction
    freq = 1.0 / period * 2 * torch.tensor(math.pi, **f32)
    angle = t.float()[:, None] * freq[None, :]
    return torch.cat([angle.sin(), angle.cos()], dim=-1)
