"""ACoT-VLA: the VLM prefix, the EAR, the IAR and AGP wired together. Two public methods, nothing else:

    compute_loss(obs, targets)  -> {"loss", "loss_head", "loss_ref"}     (paper Eq. total loss)
    sample_actions(obs)         -> {"actions", "coarse_actions"}

Training: one prefix pass; one shared t per sample for the EAR and the head (as the official code); the EAR is
trained by flow matching on the reference chunk; Z_ex is the EAR's action_in_proj of the ground-truth reference
(teacher forcing), so the head loss reaches the EAR through that projection only. `cfg.head_reference` can
replace that reference for part of each batch (the EAR's no-grad sample, the truth plus noise, the EAR's detached
one-step estimate: `head_reference` below); the default is the official teacher forcing, untouched.
Inference: one prefix pass reused by every denoising step; the EAR integrates its reference, which is embedded
once; the IAR features are computed once; the head integrates.
With EAR and IAR both off this is pi0.5 (or pi0), and the loss is the head loss alone.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import torch
from torch import nn

from acot.config import HeadReferenceConfig, ModelConfig
from acot.models.agp import make_agp
from acot.models.backbone import PrefixCache, VLMBackbone
from acot.models.ear import ExplicitActionReasoner
from acot.models.expert import ExpertLayer, FlowDenoiser, Guide
from acot.models.flow import euler_times, interpolate, masked_mse, rtc_velocity, sample_time, velocity_target
from acot.models.iar import ImplicitActionReasoner
from acot.models.lora import add_lora
from acot.models.rtc import RTCRequest, guidance_target, steps_at_spacing
from acot.types import ActionTargets, Observation


# ------------------------------------------------------------------------------------------------ head reference
def one_step_estimate(x_t: torch.Tensor, velocity: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The clean chunk a velocity implies in one step: x_t = t noise + (1 - t) x_0 and v = noise - x_0 give
    x_0 = x_t - t v (exact for the true velocity). x_t, velocity "b r a"; t "b"."""
    return x_t - t.to(x_t.dtype)[:, None, None] * velocity


def noisy_reference(reference: torch.Tensor, noise: torch.Tensor, std: tuple[float, ...]) -> torch.Tensor:
    """reference + noise * std[d] on each leading action dim d < len(std); the other dims unchanged. "b r a"."""
    scale = torch.zeros(reference.shape[-1], dtype=reference.dtype, device=reference.device)
    scale[: len(std)] = torch.tensor(std, dtype=reference.dtype, device=reference.device)
    return reference + noise.to(reference.dtype) * scale


def guided_rows(fraction: float, batch: int) -> int:
    """How many samples of a batch (its first ones) get the option's reference: round(fraction * batch)."""
    return min(batch, math.floor(fraction * batch + 0.5))


def head_reference(
    opt: HeadReferenceConfig,
    truth: torch.Tensor,
    noise: torch.Tensor,
    x_t: torch.Tensor,
    velocity: torch.Tensor,
    t: torch.Tensor,
    sample=None,
) -> torch.Tensor:
    """The reference "b r a" that guides the head in training: the first guided_rows(opt.fraction, b) samples get
    the option's, the rest the ground truth `truth`. The inputs are those of the EAR's training pass: its noise,
    x_t, predicted velocity and t; sample(rows) -> the EAR's no-grad sample of the first `rows` samples.

    No extra randomness: the EAR sample starts from, and the noisy truth is perturbed by, the pass's own reference
    noise (the head never sees the EAR's x_t, and neither path carries gradient into the EAR's loss), so a
    training step stays a pure function of the injected noise and time (exact resume, deterministic tests)."""
    rows = guided_rows(opt.fraction, truth.shape[0])
    if opt.mode == "teacher" or rows == 0:
        return truth
    if opt.mode == "noisy_truth":
        other = noisy_reference(truth[:rows], noise[:rows], opt.noise_std)
    elif opt.mode == "ear_one_step":
        # Detached: the head loss must not reshape the EAR's velocity field (its sampler at inference); it still
        # trains the EAR's action_in_proj through Z_ex, as under teacher forcing.
        other = one_step_estimate(x_t[:rows], velocity[:rows], t[:rows]).detach()
    elif opt.mode == "ear_sample":
        other = sample(rows)
    else:
        raise ValueError(f"unknown head reference mode {opt.mode!r}")
    other = other.to(truth.dtype)
    return other if rows == truth.shape[0] else torch.cat([other, truth[rows:]])


def first_rows(cache: PrefixCache, rows: int) -> PrefixCache:
    """The cache of the batch's first `rows` samples."""
    return dataclasses.replace(cache, keys=tuple(k[:rows] for k in cache.keys),
                               values=tuple(v[:rows] for v in cache.values), mask=cache.mask[:rows],
                               next_position=cache.next_position[:rows])  # fmt: skip


class ACoTPolicy(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = VLMBackbone(cfg)
        self.head = FlowDenoiser(cfg, cfg.head_expert)
        self.ear = ExplicitActionReasoner(cfg) if cfg.use_ear else None
        self.iar = ImplicitActionReasoner(cfg) if cfg.use_iar else None
        self.agp = make_agp(cfg) if cfg.uses_agp else None
        if cfg.has_lora:  # after every other module: a model without LoRA draws the same initial weights
            add_lora(self)

    # ------------------------------------------------------------------------------------------------ layers
    def prefix_layers(self) -> list[nn.Module]:
        """The VLM prefix layers, then the SigLIP encoder layers."""
        return [*self.backbone.language_model.layers, *self.backbone.paligemma.vision_tower.encoder.layers]

    def expert_layers(self) -> list[nn.Module]:
        """Every layer of the head and EAR experts."""
        return [m for m in self.modules() if isinstance(m, ExpertLayer)]

    def transformer_layers(self) -> list[nn.Module]:
        """Every transformer layer, one by one: the units FSDP2 shards, and the regions a per-layer compile
        compiles (which must be the same modules, or a compiled region would span shards)."""
        return self.prefix_layers() + self.expert_layers()

    # ------------------------------------------------------------------------------------------------ helpers
    def _guide(
        self,
        z_ex: torch.Tensor | None,
        z_ex_valid: torch.Tensor | None,
        z_im: torch.Tensor | None,
        query_valid: torch.Tensor | None,
    ) -> Guide | None:
        if self.agp is None:
            return None
        return self.agp.guide(z_ex, z_ex_valid, z_im, query_valid)  # the guidance's keys/values projected once

    def _check_chunk(self, name: str, x: torch.Tensor | None, horizon: int, batch: int) -> None:
        expected = (batch, horizon, self.cfg.action_dim)
        if x is None or tuple(x.shape) != expected:
            got = None if x is None else tuple(x.shape)
            raise ValueError(f"{name} has shape {got}, expected {expected} ('b t a' at the model's action dim)")

    def _state(self, obs: Observation) -> torch.Tensor | None:
        if self.cfg.discrete_state:
            return None
        if obs.state is None or tuple(obs.state.shape) != (obs.batch_size, self.cfg.state_dim):
            got = None if obs.state is None else tuple(obs.state.shape)
            raise ValueError(f"observation.state has shape {got}, expected {(obs.batch_size, self.cfg.state_dim)}")
        return obs.state

    def implicit_guidance(self, cache: PrefixCache) -> torch.Tensor | None:
        return None if self.iar is None else self.iar(cache)

    # ------------------------------------------------------------------------------------------------ training
    def compute_loss(
        self,
        obs: Observation,
        targets: ActionTargets,
        *,
        noise: torch.Tensor | None = None,
        ref_noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        cfg, b = self.cfg, obs.batch_size
        self._check_chunk("targets.actions", targets.actions, cfg.head.horizon, b)
        device = targets.actions.device
        state = self._state(obs)
        t = sample_time(b, generator=generator, device=device) if time is None else time
        cache = self.backbone(obs)
        z_im = self.implicit_guidance(cache)
        z_ex = loss_ref = None
        if self.ear is not None:
            self._check_chunk("targets.reference", targets.reference, cfg.reference.horizon, b)
            ref = targets.reference.float()
            if ref_noise is None:
                ref_noise = torch.randn(ref.shape, generator=generator, device=device)
            x_ref = interpolate(ref, ref_noise, t)
            v_ref = self.ear.velocity(x_ref, t, cache, valid=targets.reference_valid, state=state)
            loss_ref = masked_mse(v_ref, velocity_target(ref, ref_noise), targets.reference_valid, targets.dim_mask)
            guide_ref = ref  # teacher forcing (official): the ground-truth reference guides the head
            if cfg.head_reference.mode != "teacher":
                guide_ref = head_reference(cfg.head_reference, ref, ref_noise, x_ref, v_ref, t,
                                           functools.partial(self._ear_sample, cache, state, ref_noise))  # fmt: skip
            z_ex = self.ear.embed(guide_ref)
        actions = targets.actions.float()
        if noise is None:
            noise = torch.randn(actions.shape, generator=generator, device=device)
        guide = self._guide(z_ex, targets.reference_valid, z_im, targets.actions_valid)
        v = self.head(interpolate(actions, noise, t), t, cache, valid=targets.actions_valid, state=state, guide=guide)
        loss_head = masked_mse(v, velocity_target(actions, noise), targets.actions_valid, targets.dim_mask)
        if loss_ref is None:
            return {"loss": loss_head, "loss_head": loss_head, "loss_ref": torch.zeros_like(loss_head)}
        loss = cfg.loss_weight_ref * loss_ref + cfg.loss_weight_head * loss_head
        return {"loss": loss, "loss_head": loss_head, "loss_ref": loss_ref}

    @torch.no_grad()
    def _ear_sample(self, cache: PrefixCache, state, noise: torch.Tensor, rows: int) -> torch.Tensor:
        """The EAR's reference for the first `rows` samples, integrated from `noise` in
        cfg.head_reference.sample_steps Euler steps, as at inference (no step mask), without gradient."""
        velocity = functools.partial(self.ear.velocity, cache=first_rows(cache, rows),
                                     state=None if state is None else state[:rows])  # fmt: skip
        return self._integrate(velocity, noise[:rows].float(), self.cfg.head_reference.sample_steps)

    # ------------------------------------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample_actions(
        self,
        obs: Observation,
        *,
        noise: torch.Tensor | None = None,
        ref_noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        ref_num_steps: int | None = None,
        generator: torch.Generator | None = None,
        reference: torch.Tensor | None = None,
        rtc: RTCRequest | None = None,
    ) -> dict[str, torch.Tensor | None]:
        """-> actions "b H a" and coarse_actions "b H_ref a" (None without EAR), in the model's action space.

        reference "b H_ref a": guide the head with this reference instead of the EAR's (training's teacher
        forcing at inference; for analysis, e.g. how much the head relies on the reference being right).
        rtc: guided real-time chunking toward the previous chunk's remainder (acot.models.rtc); None: unguided."""
        cfg, b = self.cfg, obs.batch_size
        device = obs.tokens.device
        state = self._state(obs)
        cache = self.backbone(obs)
        z_im = self.implicit_guidance(cache)
        coarse = z_ex = None
        if self.ear is not None:
            shape = (b, cfg.reference.horizon, cfg.action_dim)
            coarse = torch.randn(shape, generator=generator, device=device) if ref_noise is None else ref_noise
            self._check_chunk("ref_noise", coarse, cfg.reference.horizon, b)
            coarse = self._integrate(
                self.ear.velocity_field(cache, cfg.reference.horizon, state=state),
                coarse.float(),
                ref_num_steps or cfg.reference.num_steps,
                self._reference_guidance(rtc, coarse.shape),
            )
            if reference is not None:
                self._check_chunk("reference", reference, cfg.reference.horizon, b)
            z_ex = self.ear.embed(coarse if reference is None else reference.float())
        shape = (b, cfg.head.horizon, cfg.action_dim)
        x = torch.randn(shape, generator=generator, device=device) if noise is None else noise
        self._check_chunk("noise", x, cfg.head.horizon, b)
        guide = self._guide(z_ex, None, z_im, None)
        guidance = None
        if rtc is not None:
            c = rtc.config
            guidance = (*guidance_target(rtc.prev_chunk, rtc.prev_len, rtc.delay, c.execution_horizon, shape,
                                         c.schedule, "prev_chunk"), c)  # fmt: skip
        x = self._integrate(
            self.head.velocity_field(cache, cfg.head.horizon, state=state, guide=guide),
            x.float(),
            num_steps or cfg.head.num_steps,
            guidance,
        )
        return {"actions": x, "coarse_actions": coarse}

    def _reference_guidance(self, rtc: RTCRequest | None, shape: tuple[int, int, int]):
        """The EAR's RTC guidance under reference="ear_and_head": delay and horizon in reference steps."""
        if rtc is None or rtc.config.reference == "head_only":
            return None
        if rtc.prev_reference is None:
            raise ValueError("RTC reference='ear_and_head' needs prev_reference (the previous reference's remainder)")
        c, head, ref = rtc.config, self.cfg.head, self.cfg.reference
        delay = rtc.delay if isinstance(rtc.delay, int) else torch.as_tensor(rtc.delay)
        to_ref = lambda n: steps_at_spacing(n, head.shift, ref.shift)  # noqa: E731
        delay = to_ref(delay) if isinstance(delay, int) else torch.tensor([to_ref(int(d)) for d in delay.reshape(-1)])
        return (*guidance_target(rtc.prev_reference, rtc.prev_reference_len, delay, to_ref(c.execution_horizon),
                                 tuple(shape), c.schedule, "prev_reference"), c)  # fmt: skip

    @staticmethod
    def _integrate(velocity, x: torch.Tensor, num_steps: int, guidance=None) -> torch.Tensor:
        """Euler from t=1 to 0; guidance: (target "b t a", weights "b t", RTCConfig) for RTC, else None."""
        for t, dt in euler_times(num_steps):
            if guidance is None:
                v = velocity(x, torch.full((x.shape[0],), t, device=x.device))
            else:
                target, weights, c = guidance
                v = rtc_velocity(velocity, x, t, target, weights, c.max_guidance_weight, c.jacobian)
            x = x - dt * v
        return x
