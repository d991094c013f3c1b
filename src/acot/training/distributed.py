"""How the policy is laid out across processes: one process, DDP (replicated) or FSDP2 (sharded).

Both layouts hand the training loop the same things: a module whose forward is the loss, and full (gathered,
unsharded) state dicts for checkpoints, in the single-process format, so a checkpoint written under FSDP2
loads in one process and the other way round. Processes are started by torchrun; nothing here spawns any.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

from acot.models import ACoTPolicy


class LossModule(torch.nn.Module):
    """DDP and FSDP2 hook into forward(); this makes compute_loss the forward."""

    def __init__(self, policy: ACoTPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, obs, targets, **kw):
        return self.policy.compute_loss(obs, targets, **kw)


def init_distributed() -> tuple[int, int]:
    """(rank, world size); initializes torch.distributed when launched by torchrun with WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


class Replicated:
    """One process, or DDP: every rank holds the whole model; gradients are all-reduced in backward()."""

    def __init__(self, policy: ACoTPolicy, device: torch.device, world: int):
        self.policy = policy
        self.forward = LossModule(policy)
        if world > 1:
            ids = [device] if device.type == "cuda" else None
            self.forward = torch.nn.parallel.DistributedDataParallel(self.forward, device_ids=ids)

    def model_state(self) -> dict[str, torch.Tensor]:
        return self.policy.state_dict()

    def full(self, ema: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return ema

    def optimizer_state(self, optimizer: torch.optim.Optimizer) -> dict:
        return optimizer.state_dict()

    def load(self, state: dict, optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
        """Restore model and optimizer from full state dicts; -> the EMA laid out like the parameters."""
        self.policy.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        device = next(self.policy.parameters()).device
        return {k: v.to(device) for k, v in state["ema"].items()}


class Sharded:
    """FSDP2: parameters, gradients and optimizer state sharded over ranks, one unit per transformer layer."""

    def __init__(self, policy: ACoTPolicy, device: torch.device, world: int, mixed_bf16: bool = False):
        from acot.training.memory import shard_fsdp2

        self.policy = policy
        self.forward = shard_fsdp2(LossModule(policy), policy, mixed_bf16=mixed_bf16)
        self._prefix = "policy."

    def _options(self, **kw):
        from torch.distributed.checkpoint.state_dict import StateDictOptions

        return StateDictOptions(full_state_dict=True, **kw)

    def model_state(self) -> dict[str, torch.Tensor]:
        """Collective: every rank must call it; rank 0 receives the full state, the others {}."""
        from torch.distributed.checkpoint.state_dict import get_model_state_dict

        full = get_model_state_dict(self.forward, options=self._options(cpu_offload=True))
        return {k.removeprefix(self._prefix): v for k, v in full.items()}

    def full(self, ema: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Collective: gathers the sharded EMA."""
        return {k: v.full_tensor() if hasattr(v, "full_tensor") else v for k, v in ema.items()}

    def _names(self, optimizer: torch.optim.Optimizer) -> list[str]:
        """FQNs in optimizer order: the single-process state dict numbers parameters 0.. across groups."""
        name_of = {id(p): n for n, p in self.forward.named_parameters()}
        return [name_of[id(p)] for g in optimizer.param_groups for p in g["params"]]

    def optimizer_state(self, optimizer: torch.optim.Optimizer) -> dict:
        """Collective. The gathered state, renumbered to the single-process format."""
        from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

        full = get_optimizer_state_dict(self.forward, optimizer, options=self._options(cpu_offload=True))
        if not full:
            return {}  # with cpu_offload only rank 0 receives the gathered state
        index = {n: i for i, n in enumerate(self._names(optimizer))}
        groups = [{**g, "params": [index[n] for n in g["params"]]} for g in full["param_groups"]]
        return {"state": {index[n]: s for n, s in full["state"].items()}, "param_groups": groups}

    def load(self, state: dict, optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
        from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict
        from torch.distributed.tensor import distribute_tensor

        set_model_state_dict(self.forward, {self._prefix + k: v for k, v in state["model"].items()},
                             options=self._options())  # fmt: skip
        names = self._names(optimizer)
        opt = state["optimizer"]
        groups = [{**g, "params": [names[int(i)] for i in g["params"]]} for g in opt["param_groups"]]
        full = {"state": {names[int(i)]: s for i, s in opt["state"].items()}, "param_groups": groups}
        set_optimizer_state_dict(self.forward, optimizer, full, options=self._options())
        own = self.policy.state_dict()
        return {
            k: distribute_tensor(v.to(own[k].device_mesh.device_type), own[k].device_mesh, own[k].placements)
            if hasattr(own[k], "device_mesh") else v.to(own[k].device)
            for k, v in state["ema"].items()
        }  # fmt: skip
