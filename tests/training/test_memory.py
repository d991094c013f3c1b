"""The memory estimator (acot.training.memory.estimate_memory) against memory measured by PyTorch's own profiler on
a real CPU training step at the tiny size, and its bookkeeping at paper size on the meta device."""

from __future__ import annotations

import contextlib
import dataclasses

import pytest
import torch
from torch.profiler import ProfilerActivity, profile

from acot.config import GemmaConfig, ModelConfig, VisionConfig, make_config, with_lora
from acot.data.synthetic import random_observation, targets_for
from acot.models import ACoTPolicy
from acot.training.memory import (
    SETTINGS,
    GiB,
    MemorySetting,
    enable_gradient_checkpointing,
    estimate_memory,
    memory_table,
    store_frozen,
)

BATCH = 8
CPU_FP32 = MemorySetting("cpu_fp32", "fp32 training on the CPU", batch=BATCH, ema=False, autocast=False)


def _bytes(*trees) -> int:
    storages = {t.untyped_storage()._cdata: t.untyped_storage().nbytes()
                for t in torch.utils._pytree.tree_leaves(trees) if isinstance(t, torch.Tensor)}  # fmt: skip
    return sum(storages.values())


def measured_peak(preset: str | ModelConfig, checkpointing: bool, batch: int = BATCH, grad_accum: int = 1,
                  frozen_bf16: bool = False) -> int:  # fmt: skip
    """Peak bytes over one training step as train.py takes it (zero_grad to None, GRAD_ACCUM micro-batch backwards,
    AdamW step; FROZEN_BF16: frozen weights stored in bf16 and the step under CPU bf16 autocast), after a first
    step created AdamW's state: the tensors alive before the step (weights, gradients, AdamW state, the batch)
    plus the highest point of the CPU allocator's allocations and frees during it, from the profiler."""
    cfg = make_config(preset, "tiny") if isinstance(preset, str) else preset
    torch.manual_seed(0)
    policy = ACoTPolicy(cfg)
    if frozen_bf16:
        store_frozen(policy, torch.bfloat16)
    if checkpointing:
        enable_gradient_checkpointing(policy)
    policy.train()
    micro = batch // grad_accum
    parts = []
    for i in range(grad_accum):
        obs = random_observation(cfg, micro, torch.Generator().manual_seed(i))
        parts.append((obs, targets_for(obs, cfg)))
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    autocast = torch.autocast("cpu", dtype=torch.bfloat16) if frozen_bf16 else contextlib.nullcontext()

    def step():
        opt.zero_grad(set_to_none=True)
        for obs, targets in parts:
            with autocast:
                loss = policy.compute_loss(obs, targets)["loss"] / grad_accum
            loss.backward()
        opt.step()

    step()
    params = list(policy.parameters())
    before = _bytes(params, [p.grad for p in params], opt.state_dict()["state"],
                    [(o.__dict__, t.__dict__) for o, t in parts])  # fmt: skip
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


# A size between tiny and paper that one CPU step still takes in seconds: 224 px images (256 tokens a camera), an
# LLM 4x the tiny one's width, experts twice theirs.
LARGER = dataclasses.replace(
    make_config("acot", "tiny"),
    vision=VisionConfig(width=384, depth=3, mlp_dim=1536, num_heads=6, patch_size=14, image_size=224),
    llm=GemmaConfig(width=768, depth=4, mlp_dim=3072, num_heads=4, num_kv_heads=1, head_dim=96, vocab_size=512),
    head_expert=GemmaConfig(width=384, depth=4, mlp_dim=1536, num_heads=4, num_kv_heads=1, head_dim=96),
    ear_expert=GemmaConfig(width=384, depth=4, mlp_dim=1536, num_heads=4, num_kv_heads=1, head_dim=96),
)


def _lora_setting(batch: int, grad_accum: int, frozen_bf16: bool) -> MemorySetting:
    return MemorySetting("cpu_lora", "LoRA on the CPU", batch=batch, lora="llm,experts", grad_accum=grad_accum,
                         frozen_bf16=frozen_bf16, ema=False, autocast=frozen_bf16)  # fmt: skip


@pytest.mark.parametrize(("model", "batch", "grad_accum", "frozen_bf16", "checkpointing"), [
    ("tiny", 8, 1, False, False),
    ("tiny", 8, 2, False, True),
    ("tiny", 8, 2, True, False),
    pytest.param("larger", 4, 2, True, True, marks=pytest.mark.slow),
    pytest.param("larger", 4, 1, False, False, marks=pytest.mark.slow),
])  # fmt: skip
def test_lora_estimate_is_within_20_percent_of_the_measured_peak(model, batch, grad_accum, frozen_bf16,
                                                                 checkpointing):  # fmt: skip
    """LoRA on the LLM and both experts (openpi's ranks), no EMA; micro-batches and bf16 frozen weights (under CPU
    bf16 autocast, as CUDA's) where asked; at the tiny size and at LARGER."""
    cfg = make_config("acot", "tiny") if model == "tiny" else LARGER
    setting = _lora_setting(batch, grad_accum, frozen_bf16)
    estimate = estimate_memory("acot", setting, "tiny", model=cfg).total(checkpointing)
    measured = measured_peak(with_lora(cfg, "llm,experts"), checkpointing, batch, grad_accum, frozen_bf16)
    assert abs(estimate - measured) <= 0.2 * measured, f"estimate {estimate / 2**20:.1f} MiB, measured " \
                                                       f"{measured / 2**20:.1f} MiB"  # fmt: skip
