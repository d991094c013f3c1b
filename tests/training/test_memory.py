"""The memory estimator (acot.training.memory.estimate_memory) against memory measured by PyTorch's own profiler on
a real CPU training step at the tiny size, and its bookkeeping at paper size on the meta device."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.profiler import ProfilerActivity, profile

from acot.config import make_config
from acot.data.synthetic import random_observation, targets_for
from acot.models import ACoTPolicy
from acot.training.memory import (
    SETTINGS,
    GiB,
    MemorySetting,
    enable_gradient_checkpointing,
    estimate_memory,
    memory_table,
)

BATCH = 8
CPU_FP32 = MemorySetting("cpu_fp32", "fp32 training on the CPU", batch=BATCH, ema=False, autocast=False)


def _bytes(*trees) -> int:
    storages = {t.untyped_storage()._cdata: t.untyped_storage().nbytes()
                for t in torch.utils._pytree.tree_leaves(trees) if isinstance(t, torch.Tensor)}  # fmt: skip
    return sum(storages.values())


def measured_peak(preset: str, checkpointing: bool) -> int:
    """Peak bytes over one training step as train.py takes it (zero_grad to None, backward, AdamW step), after a
    first step created AdamW's state: the tensors alive before the step (weights, gradients, AdamW state, the
    batch) plus the highest point of the CPU allocator's allocations and frees during it, from the profiler."""
    cfg = make_config(preset, "tiny")
    torch.manual_seed(0)
    policy = ACoTPolicy(cfg)
    if checkpointing:
        enable_gradient_checkpointing(policy)
    policy.train()
    obs = random_observation(cfg, BATCH, torch.Generator().manual_seed(0))
    targets = targets_for(obs, cfg)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)

    def step():
        loss = policy.compute_loss(obs, targets)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()
    params = list(policy.parameters())
    before = _bytes(params, [p.grad for p in params], opt.state_dict()["state"], obs.__dict__, targets.__dict__)
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        step()
    events = sorted((e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"),
                    key=lambda e: e.start_ns())  # fmt: skip
    assert len(events) > 1000
    live = peak = 0
    for e in events:
        live += e.nbytes()  # + allocation, - free
        peak = max(peak, live)
    return before + peak


@pytest.mark.parametrize("checkpointing", [False, True])
def test_estimate_is_within_20_percent_of_the_measured_peak(checkpointing):
    estimate = estimate_memory("acot", CPU_FP32, "tiny").total(checkpointing)
    measured = measured_peak("acot", checkpointing)
    assert abs(estimate - measured) <= 0.2 * measured, f"estimate {estimate / 2**20:.1f} MiB, measured " \
                                                       f"{measured / 2**20:.1f} MiB"  # fmt: skip


def test_bookkeeping_and_table():
    """Static parts are exact parameter arithmetic (bf16 inference at paper size; FSDP2 shards over 8 GPUs)."""
    from acot.sizes import parameter_counts

    n = parameter_counts("pi05", "paper")["total"]
    inference = estimate_memory("pi05", "inference_bf16", "paper")
    assert 2 * n <= inference.weights < 2 * n + 2**20  # bf16 weights (+ small buffers)
    assert inference.gradients == inference.optimizer == inference.ema == 0
    assert 0 < inference.activations < 1 * GiB  # batch 1: the K/V cache and one layer's working set
    fsdp = estimate_memory("pi05", "full_b128_fsdp8", "tiny")  # the same arithmetic at any size
    cfg = dataclasses.replace(make_config("pi05", "tiny"), freeze_llm=False)
    with torch.device("meta"):
        trainable = sum(p.numel() for p in ACoTPolicy(cfg).parameters() if p.requires_grad)
    assert fsdp.gradients == 4 * trainable // 8 and fsdp.optimizer == 8 * trainable // 8
    assert fsdp.activations_ckpt < fsdp.activations  # recomputation keeps only the layer inputs
    assert fsdp.gathered > 0 and fsdp.total(True) < fsdp.total(False)
    table = memory_table([inference, fsdp])
    assert table.count("\n") == 3 and "<= 9" in table and f"<= {SETTINGS['full_b128_fsdp8'].goal_gib:g}" in table
