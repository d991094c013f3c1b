"""Memory options that wrap a built policy instead of branching inside its forward: gradient checkpointing and
FSDP2 sharding. Neither changes a parameter name, so checkpoints load the same with or without them."""

from __future__ import annotations

import functools

import torch
from torch.utils.checkpoint import checkpoint

from acot.models import ACoTPolicy
from acot.models.expert import ExpertLayer


def enable_gradient_checkpointing(policy: ACoTPolicy) -> int:
    """Recompute each transformer layer's activations in the backward pass (the VLM prefix layers, the SigLIP
    encoder, every layer of the EAR and head experts). -> the number of expert layers wrapped."""
    vision = policy.backbone.paligemma.vision_tower
    if hasattr(vision, "activation_checkpointing_enable"):  # transformers >= 5.x; the old name is deprecated
        vision.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    else:
        vision.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    layers = [*policy.backbone.language_model.layers, *(m for m in policy.modules() if isinstance(m, ExpertLayer))]
    for layer in layers:
        # An instance attribute shadows the class's forward; nn.Module.__call__ then runs the checkpoint.
        layer.forward = functools.partial(checkpoint, layer.forward, use_reentrant=False)
    wrapped = len(layers) - len(policy.backbone.language_model.layers)
    return wrapped


def shard_fsdp2(root: torch.nn.Module, policy: ACoTPolicy, mesh=None, mixed_bf16: bool = False) -> torch.nn.Module:
    """FSDP2 (`fully_shard`): one unit per transformer layer (VLM, SigLIP, both experts); `root` (the module
    whose forward the loop calls, holding `policy`) owns the rest: IAR, AGP, projections, embeddings.

    Each rank then holds 1/world of the parameters, gradients and optimizer state, which is what lets the
    3.8B paper-size model train with AdamW on 80 GB GPUs. Call after moving the policy to its device and
    before building the optimizer.
    """
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    kw = {"mesh": mesh}
    if mixed_bf16:
        kw["mp_policy"] = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    backbone = policy.backbone
    units = [*backbone.language_model.layers, *backbone.paligemma.vision_tower.encoder.layers]
    units += [m for m in policy.modules() if isinstance(m, ExpertLayer)]
    for unit in units:
        fully_shard(unit, **kw)
    fully_shard(root, **kw)
    return root
