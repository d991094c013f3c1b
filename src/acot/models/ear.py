"""Explicit Action Reasoner (paper Sec. 3.2): a coarse reference trajectory by flow matching, and its embedding.

The EAR is its own action expert (`FlowDenoiser`) over the reference chunk (H_ref steps, shift s_ref), reading
the same prefix cache as the head. Its reference - the ground truth under teacher forcing in training, its own
sample at inference - is embedded into Z_ex ("b r d_ear"), the explicit guidance of AGP, by the EAR's own
`action_in_proj`, as the official code does (`coarse_action_in_proj`; loaded from pi0.5's, and trained by the
head loss as well as the reference loss).
"""

from __future__ import annotations

import torch
from torch import nn

from acot.config import ModelConfig
from acot.models.backbone import PrefixCache
from acot.models.expert import FlowDenoiser


class ExplicitActionReasoner(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.ear_expert is None:
            raise ValueError("ExplicitActionReasoner needs cfg.ear_expert")
        self.denoiser = FlowDenoiser(cfg, cfg.ear_expert)

    def velocity(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        cache: PrefixCache,
        *,
        valid: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Noisy reference "b r a", time "b" -> velocity "b r a"."""
        return self.denoiser(x_t, t, cache, valid=valid, state=state)

    def velocity_field(self, cache: PrefixCache, horizon: int, *, state: torch.Tensor | None = None):
        """(x_t, t) -> velocity, for sampling: what is the same at every Euler step is computed once."""
        return self.denoiser.velocity_field(cache, horizon, state=state)

    def embed(self, reference: torch.Tensor) -> torch.Tensor:
        """Reference trajectory "b r a" -> Z_ex "b r d_ear"."""
        proj = self.denoiser.action_in_proj
        return proj(reference.to(proj.weight.dtype))
