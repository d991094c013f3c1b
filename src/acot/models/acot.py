"""ACoT-VLA: the VLM prefix, the EAR, the IAR and AGP wired together. Two public methods, nothing else:

    compute_loss(obs, targets)  -> {"loss", "loss_head", "loss_ref"}     (paper Eq. total loss)
    sample_actions(obs)         -> {"actions", "coarse_actions"}

Training: one prefix pass; one shared t per sample for the EAR and the head (as the official code); the EAR is
trained by flow matching on the reference chunk; Z_ex is the EAR's action_in_proj of the ground-truth reference
(teacher forcing), so the head loss reaches the EAR through that projection only.
Inference: one prefix pass reused by every denoising step; the EAR integrates its reference, which is embedded
once; the IAR features are computed once; the head integrates.
With EAR and IAR both off this is pi0.5 (or pi0), and the loss is the head loss alone.
"""

from __future__ import annotations

import functools

import torch
from torch import nn

from acot.config import ModelConfig
from acot.models.agp import make_agp
from acot.models.backbone import PrefixCache, VLMBackbone
from acot.models.ear import ExplicitActionReasoner
from acot.models.expert import FlowDenoiser, Guide
from acot.models.flow import euler_times, interpolate, masked_mse, sample_time, velocity_target
from acot.models.iar import ImplicitActionReasoner
from acot.types import ActionTargets, Observation


class ACoTPolicy(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = VLMBackbone(cfg)
        self.head = FlowDenoiser(cfg, cfg.head_expert)
        self.ear = ExplicitActionReasoner(cfg) if cfg.use_ear else None
        self.iar = ImplicitActionReasoner(cfg) if cfg.use_iar else None
        self.agp = make_agp(cfg) if cfg.uses_agp else None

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
        return functools.partial(self.agp, z_ex=z_ex, z_ex_valid=z_ex_valid, z_im=z_im, query_valid=query_valid)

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
            v_ref = self.ear.velocity(
                interpolate(ref, ref_noise, t), t, cache, valid=targets.reference_valid, state=state
            )
            loss_ref = masked_mse(v_ref, velocity_target(ref, ref_noise), targets.reference_valid, targets.dim_mask)
            z_ex = self.ear.embed(ref)  # teacher forcing: the ground-truth reference guides the head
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
    ) -> dict[str, torch.Tensor | None]:
        """-> actions "b H a" and coarse_actions "b H_ref a" (None without EAR), in the model's action space.

        reference "b H_ref a": guide the head with this reference instead of the EAR's (training's teacher
        forcing at inference; for analysis, e.g. how much the head relies on the reference being right)."""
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
                functools.partial(self.ear.velocity, cache=cache, state=state),
                coarse.float(),
                ref_num_steps or cfg.reference.num_steps,
            )
            if reference is not None:
                self._check_chunk("reference", reference, cfg.reference.horizon, b)
            z_ex = self.ear.embed(coarse if reference is None else reference.float())
        shape = (b, cfg.head.horizon, cfg.action_dim)
        x = torch.randn(shape, generator=generator, device=device) if noise is None else noise
        self._check_chunk("noise", x, cfg.head.horizon, b)
        guide = self._guide(z_ex, None, z_im, None)
        x = self._integrate(
            functools.partial(self.head, cache=cache, state=state, guide=guide),
            x.float(),
            num_steps or cfg.head.num_steps,
        )
        return {"actions": x, "coarse_actions": coarse}

    @staticmethod
    def _integrate(velocity, x: torch.Tensor, num_steps: int) -> torch.Tensor:
        for t, dt in euler_times(num_steps):
            x = x - dt * velocity(x, torch.full((x.shape[0],), t, device=x.device))
        return x
