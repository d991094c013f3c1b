"""Guided real-time chunking (RTC) at the sampler: what a sample_actions call needs to keep the start of its chunk on
the previous chunk (the math is in acot.models.flow: rtc_prefix_weights, rtc_guidance_weight, rtc_velocity).

While a chunk is computed the robot keeps executing the previous one, `delay` control steps of it. The new chunk
starts where the robot was when it was requested, so its first `delay` steps are already spoken for: the sampler is
guided to reproduce them, and to blend from the previous plan into its own over the steps up to the execution
horizon (LeRobot 0.6.1's guided RTC; its RTCConfig has the same three settings and defaults).

    RTCConfig   the settings: execution_horizon, max_guidance_weight, schedule, jacobian, reference
    RTCRequest  one call's inputs: the previous chunk's unexecuted remainder "b t' a'" (model space: normalized,
                t' <= H, a' <= the model's action dim; zero-padded as LeRobot pads), the delay per sample, and for
                reference="ear_and_head" the remainder of the previous reference at the EAR's spacing

reference (ACoT, whose EAR samples a coarse reference before the head samples its chunk; models without EAR ignore
it):
    "ear_and_head"  (default) the EAR's denoising is guided too, toward `prev_reference` (the previous plan at the
                    EAR's spacing, reference.shift frames per step, aligned to the new chunk's first frame), with
                    the delay and horizon converted from head steps to reference steps (rounded up). The head
                    attends to the reference (AGP), so a reference that agrees with the prefix the head is pulled
                    to keeps the two from pulling apart: in benchmarks/rtc_smoothness.py (acot, delays 2 and 4) the
                    step-to-step change within chunks stays at its synchronous size (0.21 vs 0.20), where
                    "head_only" raises it to 0.25-0.27; the jumps at chunk switches are removed alike by both.
    "head_only"     only the head's denoising is guided; the EAR samples its reference as without RTC (what
                    LeRobot's guidance does for its single denoiser; needs no prev_reference)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from acot.models.flow import RTC_SCHEDULES, rtc_prefix_weights

RTC_REFERENCES = ("head_only", "ear_and_head")
# A request's real-time chunking fields (a frame for CheckpointPolicy, a request to `acot serve`).
PREV_ACTIONS, INFERENCE_DELAY = "prev_actions", "inference_delay"


def check_rtc_fields(prev, delay, steps: int, action_dim: int) -> tuple[np.ndarray, int] | None:
    """A request's prev_actions / inference_delay, checked -> (prev "t a" array, delay), or None when it carries
    neither: both or neither; prev a numeric (t, action_dim) array with 1 <= t <= steps, finite; the delay an
    integer in [0, t]."""
    if prev is None and delay is None:
        return None
    if prev is None or delay is None:
        given, other = (PREV_ACTIONS, INFERENCE_DELAY) if delay is None else (INFERENCE_DELAY, PREV_ACTIONS)
        raise ValueError(f"{given!r} needs {other!r} too (both or neither)")
    want = f"a numeric (t, {action_dim}) array with 1 <= t <= {steps}"
    if not isinstance(prev, np.ndarray):
        raise ValueError(f"{PREV_ACTIONS!r} must be {want}, got {type(prev).__name__}")
    if prev.dtype.kind not in "iuf" or prev.ndim != 2 or not 1 <= prev.shape[0] <= steps or prev.shape[1] != action_dim:
        raise ValueError(f"{PREV_ACTIONS!r} must be {want}, got {prev.dtype} {prev.shape}")
    if prev.dtype.kind == "f" and not np.isfinite(prev).all():
        raise ValueError(f"{PREV_ACTIONS!r} contains NaN or infinite values")
    t = prev.shape[0]
    if isinstance(delay, bool | np.bool_) or not isinstance(delay, int | np.integer) or not 0 <= delay <= t:
        raise ValueError(f"{INFERENCE_DELAY!r} must be an integer in [0, {t}] (the steps of {PREV_ACTIONS!r}), "
                         f"got {delay!r:.40}")  # fmt: skip
    return prev, int(delay)


RTC_JACOBIANS = ("identity", "model")


@dataclass(frozen=True)
class RTCConfig:
    """execution_horizon: head steps over which the new chunk blends in (weights reach 0 there); capped per sample
    at the previous remainder's length. max_guidance_weight: the cap of the guidance weight (its value at t=1 is
    infinite). schedule: the prefix weights between the delay and the horizon (flow.rtc_prefix_weights).
    jacobian: "identity" (LeRobot 0.6.1's computation) or "model" (the paper's vector-Jacobian product through the
    denoiser, one backward pass per step; see flow.rtc_velocity)."""

    execution_horizon: int = 10
    max_guidance_weight: float = 10.0
    schedule: str = "linear"
    jacobian: str = "identity"
    reference: str = "ear_and_head"

    def __post_init__(self) -> None:
        if self.execution_horizon < 1:
            raise ValueError(f"RTCConfig.execution_horizon={self.execution_horizon} must be >= 1")
        if not self.max_guidance_weight > 0:
            raise ValueError(f"RTCConfig.max_guidance_weight={self.max_guidance_weight} must be positive")
        for name, value, choices in (("schedule", self.schedule, RTC_SCHEDULES),
                                     ("jacobian", self.jacobian, RTC_JACOBIANS),
                                     ("reference", self.reference, RTC_REFERENCES)):  # fmt: skip
            if value not in choices:
                raise ValueError(f"RTCConfig.{name}={value!r}: choose one of {', '.join(choices)}")


@dataclass(frozen=True)
class RTCRequest:
    """prev_chunk "b t' a'": the previous chunk's steps from the new chunk's first one on. delay: control steps
    executed while this chunk is computed, an int or "b" ints. prev_len "b": how many of the t' steps are real
    per sample (None: all). prev_reference "b t'' a'" / prev_reference_len "b": the same for the EAR's reference
    (reference="ear_and_head" only)."""

    prev_chunk: torch.Tensor
    delay: int | torch.Tensor
    prev_len: torch.Tensor | None = None
    config: RTCConfig = RTCConfig()
    prev_reference: torch.Tensor | None = None
    prev_reference_len: torch.Tensor | None = None


def steps_at_spacing(head_steps: int, head_shift: int, shift: int) -> int:
    """Head steps -> the steps of a trajectory at `shift` frames per step that start within them (rounded up)."""
    return -(-head_steps * head_shift // shift)


def resample(chunk: torch.Tensor, src_shift: int, dst_shift: int, offset: int = 0) -> torch.Tensor:
    """A chunk "... t a" at src_shift frames per step -> the same plan at dst_shift frames per step, starting
    `offset` frames later, linearly interpolated between steps; as many steps as fall within the chunk."""
    steps = chunk.shape[-2]
    positions = []
    while (pos := (offset + len(positions) * dst_shift) / src_shift) <= steps - 1:
        positions.append(pos)
    if not positions:
        return chunk[..., :0, :]
    pos = torch.tensor(positions, dtype=torch.float64)
    lo = pos.floor().long()
    hi = (lo + 1).clamp(max=steps - 1)
    frac = (pos - lo).to(chunk.dtype)[:, None]
    return chunk[..., lo, :] * (1 - frac) + chunk[..., hi, :] * frac


def _per_sample(value: int | torch.Tensor | None, batch: int, default: int, name: str) -> list[int]:
    if value is None:
        return [default] * batch
    if isinstance(value, int):
        return [value] * batch
    values = [int(v) for v in torch.as_tensor(value).reshape(-1).tolist()]
    if len(values) != batch:
        raise ValueError(f"RTC {name} has {len(values)} entries for a batch of {batch}")
    return values


def guidance_target(
    prev: torch.Tensor,
    lengths: torch.Tensor | None,
    delay: int | torch.Tensor,
    horizon: int,
    shape: tuple[int, int, int],
    schedule: str,
    name: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (prev zero-padded to `shape` "b t a" float32, prefix weights "b t"), the execution horizon capped per
    sample at its remainder's length (as LeRobot caps it at the remainder's)."""
    b, total, dim = shape
    if prev.ndim != 3 or prev.shape[0] != b or prev.shape[1] > total or prev.shape[2] > dim:
        raise ValueError(f"RTC {name} has shape {tuple(prev.shape)}; expected (b={b}, <= {total} steps, <= {dim} "
                         "action dims)")  # fmt: skip
    if not torch.isfinite(prev).all():
        raise ValueError(f"RTC {name} has non-finite values")
    lens = _per_sample(lengths, b, prev.shape[1], f"{name} lengths")
    delays = _per_sample(delay, b, 0, "delay")
    if any(not 0 <= n <= prev.shape[1] for n in lens) or any(d < 0 for d in delays):
        raise ValueError(f"RTC {name}: lengths {lens} must be in [0, {prev.shape[1]}] and delays {delays} >= 0")
    target = torch.zeros(shape, dtype=torch.float32, device=prev.device)
    target[:, : prev.shape[1], : prev.shape[2]] = prev.float()  # steps past a sample's length get weight 0
    pairs = zip(delays, lens, strict=True)
    weights = torch.stack([rtc_prefix_weights(d, min(horizon, n), total, schedule) for d, n in pairs])
    return target, weights.to(prev.device)


def from_lerobot(
    prev_chunk_left_over: torch.Tensor | None,
    inference_delay: int | None,
    execution_horizon: int | None,
    rtc_config,
    shifts: tuple[int, int] = (1, 2),
) -> RTCRequest | None:
    """LeRobot's predict_action_chunk RTC arguments -> an RTCRequest, or None where LeRobot samples unguided (no
    rtc_config, rtc_config.enabled False, or no previous chunk). rtc_config: LeRobot's RTCConfig (read by its
    attribute names: enabled, execution_horizon, max_guidance_weight, prefix_attention_schedule, an enum or
    string such as "LINEAR"); execution_horizon None means rtc_config's, as in LeRobot. shifts: the head's and the
    reference's frames per step; the EAR's prev_reference is the remainder resampled at the reference's spacing
    (the plugin normalizes the reference with the action statistics, so it is the same plan in the same space)."""
    if rtc_config is None or not getattr(rtc_config, "enabled", True) or prev_chunk_left_over is None:
        return None
    if inference_delay is None:
        raise ValueError("prev_chunk_left_over needs inference_delay (the steps executed while the chunk is computed)")
    schedule = getattr(rtc_config.prefix_attention_schedule, "value", rtc_config.prefix_attention_schedule)
    config = RTCConfig(
        execution_horizon=rtc_config.execution_horizon if execution_horizon is None else execution_horizon,
        max_guidance_weight=float(rtc_config.max_guidance_weight),
        schedule=str(schedule).lower(),
    )
    prev = prev_chunk_left_over if prev_chunk_left_over.ndim == 3 else prev_chunk_left_over[None]
    prev = prev.float()
    return RTCRequest(prev, int(inference_delay), config=config, prev_reference=resample(prev, *shifts))
