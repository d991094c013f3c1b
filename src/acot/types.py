"""The tensors that cross module boundaries, and the axis vocabulary used in every shape annotation.

Axis names:
    b  batch                      l  prompt tokens            p  prefix tokens (images then prompt)
    c  image channels (3)         h, w  image height / width  n  VLM layers
    t  action steps of a chunk    a  model action dim (actions are zero-padded up to it)
    k  key/value heads            e  head dim                 d  model width of a module
    s  suffix tokens (the tokens an action expert processes)

Flow-matching convention (pi0 / pi0.5): time t=1 is pure noise and t=0 is data,
x_t = t * noise + (1 - t) * actions, and the network predicts the velocity u = noise - actions, so one Euler
step from t to t - dt is x <- x - dt * u.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch


@dataclass(frozen=True)
class Observation:
    """What the policy sees at one time step, already transformed (the data pipeline owns the transforms).

    images:       camera name -> "b c h w" float in [-1, 1], at the model's image size
    image_masks:  camera name -> "b" bool, False where the camera is absent for that sample
    tokens:       "b l" long prompt token ids (pi0.5: the discretized state is part of the prompt)
    token_mask:   "b l" bool, True for real tokens
    state:        "b a" float proprioceptive state, zero-padded to the model dim (pi0-style models only)
    """

    images: dict[str, torch.Tensor]
    image_masks: dict[str, torch.Tensor]
    tokens: torch.Tensor
    token_mask: torch.Tensor
    state: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> Observation:
        """The observation with FN applied to every tensor (moving, slicing, padding, cloning)."""
        return replace(
            self,
            images={k: fn(v) for k, v in self.images.items()},
            image_masks={k: fn(v) for k, v in self.image_masks.items()},
            tokens=fn(self.tokens),
            token_mask=fn(self.token_mask),
            state=None if self.state is None else fn(self.state),
        )

    def tensors(self) -> list[torch.Tensor]:
        """Every tensor, in a fixed order (the order `map` visits them)."""
        out = [*self.images.values(), *self.image_masks.values(), self.tokens, self.token_mask]
        return out if self.state is None else [*out, self.state]

    def to(self, device: torch.device | str) -> Observation:
        return self.map(lambda x: x.to(device))


@dataclass(frozen=True)
class ActionTargets:
    """The two chunks ACoT is trained on, cut from one window of future actions (data/ does the cutting).

    actions:         "b t a" head chunk (H steps, every `head.shift` frames), zero-padded to the model dim
    actions_valid:   "b t" bool, False for steps past the episode end under the data's pad_steps="mask" (they then
                     never enter a loss or an attention); all True by default (the official code supervises the
                     repeated last frame)
    reference:       "b t a" EAR chunk (H_ref steps, every `reference.shift` frames); None for models without EAR
    reference_valid: "b t" bool
    dim_mask:        "a" or "b a" bool, True for the dims that count in the loss; None = all dims (the default, as
                     in openpi: zero-padded dims are trained toward zero, which the EAR's reference relies on)
    """

    actions: torch.Tensor
    actions_valid: torch.Tensor
    reference: torch.Tensor | None = None
    reference_valid: torch.Tensor | None = None
    dim_mask: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> ActionTargets:
        move = lambda x: None if x is None else x.to(device)  # noqa: E731
        return ActionTargets(*(move(getattr(self, f)) for f in self.__dataclass_fields__))
