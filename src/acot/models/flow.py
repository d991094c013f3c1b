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


# ------------------------------------------------------------------------------------------------ real-time chunking
# Guided real-time chunking (Black et al. 2025, "Real-Time Execution of Action Chunking Flow Policies"), with the
# definitions of LeRobot 0.6.1's RTCProcessor (policies/rtc/modeling_rtc.py). LeRobot writes tau = 1 - t for the
# paper's time (tau=0 is noise); with our t=1-is-noise convention its formulas read as below.
RTC_SCHEDULES = ("zeros", "ones", "linear", "exp")


def rtc_prefix_weights(delay: int, horizon: int, total: int, schedule: str = "linear") -> torch.Tensor:
    """How strongly each of `total` chunk steps is pulled toward the previous chunk, shape "t" (float32).

    The first `delay` steps (executed while the chunk is computed) get 1, steps from `horizon` on get 0, and the
    ones between follow the schedule: "zeros" (0 there), "ones" (1 there), "linear" (1 -> 0, ends excluded),
    "exp" (the linear ramp w times expm1(w) / (e - 1)). delay is capped at horizon."""
    if schedule not in RTC_SCHEDULES:
        raise ValueError(f"RTC schedule {schedule!r}: choose one of {', '.join(RTC_SCHEDULES)}")
    if delay < 0 or horizon < 0 or total <= 0:
        raise ValueError(f"RTC prefix weights need delay, horizon >= 0 and total > 0, got {delay}, {horizon}, {total}")
    start = min(delay, horizon)
    if schedule == "zeros":
        weights = torch.zeros(total)
        weights[:start] = 1.0
        return weights
    if schedule == "ones":
        weights = torch.ones(total)
        weights[horizon:] = 0.0
        return weights
    ramp_len = min(horizon, total) - start
    ramp = torch.linspace(1, 0, ramp_len + 2)[1:-1] if ramp_len > 0 and horizon > start else torch.zeros(0)
    if schedule == "exp":
        ramp = ramp * torch.expm1(ramp).div(math.e - 1)
    return torch.cat([torch.ones(min(start, total)), ramp, torch.zeros(max(total - horizon, 0))])


def rtc_guidance_weight(t: float, max_weight: float) -> torch.Tensor:
    """The guidance weight at time t (t=1 noise), a float32 scalar tensor: min(c / r^2, max_weight) with
    c = (1 - tau) / tau and 1 / r^2 = ((1 - tau)^2 + tau^2) / (1 - tau)^2, tau = 1 - t (infinities -> max_weight)."""
    cap = torch.as_tensor(max_weight)
    tau = torch.as_tensor(1 - t)
    inv_r2 = ((1 - tau) ** 2 + tau**2) / (1 - tau) ** 2
    c = torch.nan_to_num((1 - tau) / tau, posinf=cap)
    return torch.minimum(torch.nan_to_num(c * inv_r2, posinf=cap), cap)


def rtc_velocity(
    velocity,
    x: torch.Tensor,
    t: float,
    target: torch.Tensor,
    weights: torch.Tensor,
    max_weight: float,
    jacobian: str = "identity",
) -> torch.Tensor:
    """The guided velocity at x "b t a", time t: v - w(t) * J^T [(target - x0) * weights], x0 = x - t v the clean
    chunk v implies, target "b t a" the previous chunk zero-padded to x's shape, weights "b t" or "t".

    velocity(x, t "b") -> "b t a". jacobian "identity": J = I, as LeRobot 0.6.1 computes it (its x requires grad
    only after the velocity is evaluated, so the vector-Jacobian product sees x0 = x - t v with v constant) and
    one velocity evaluation per step; "model": J = d x0 / d x through the denoiser, the paper's vector-Jacobian
    product (one backward pass through the expert per step)."""
    tt = torch.full((x.shape[0],), t, device=x.device)
    w = weights.to(x.device, x.dtype)
    w = w[None, :, None] if w.ndim == 1 else w[:, :, None]
    if jacobian == "identity":
        v = velocity(x, tt)
        correction = (target - (x - t * v)) * w
    elif jacobian == "model":
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = velocity(xg, tt)
            x0 = xg - t * v
            error = ((target - x0) * w).detach()
            (correction,) = torch.autograd.grad(x0, xg, error)
        v = v.detach()
    else:
        raise ValueError(f"RTC jacobian {jacobian!r}: choose 'identity' or 'model'")
    return v - rtc_guidance_weight(t, max_weight).to(x.device) * correction
