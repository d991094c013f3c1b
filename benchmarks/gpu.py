"""The GPU check, one short run: what the device does with this code at paper size.

    bash benchmarks/gpu.sh                    # = python benchmarks/gpu.py: paper size, CUDA, bf16
    python benchmarks/gpu.py --size tiny --device cpu --dtype float32 --compile-backend aot_eager   # (the test)

Prints, in order:
  1. the device (name, memory, the bf16 dense peak used for MFU) and versions;
  2. on CUDA, which SDPA kernels (flash / efficient / cudnn / math) accept the model's attention calls in bf16
     (the prefix's masked grouped-query attention and the experts' attention to [prefix; suffix]);
  3. the latency table of baseline / +EAR / +IAR / +EAR+IAR, eager and compiled (on CUDA: CUDA graphs), with
     ratios from the same run (`acot bench latency --compile`);
  4. peak memory of bf16 inference and of a few training steps of each memory setting of `acot bench memory`
     (with and without gradient checkpointing), measured, next to the estimate; a setting whose estimate exceeds
     the device is skipped, and the FSDP2 setting runs only under torchrun with its number of processes
     (`torchrun --nproc_per_node 8 benchmarks/gpu.py --only memory`);
  5. training MFU at this size: tokens/s x model FLOPs per token (meta-device count, forward + backward, no
     recomputation) over the device's peak.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from typing import Literal

import torch
import tyro

from acot.config import make_config, with_lora
from acot.data.synthetic import random_observation, targets_for
from acot.eval.flops import training_flops_per_sample
from acot.eval.latency import latency_table, measure_latency
from acot.models import ACoTPolicy
from acot.training.memory import (
    SETTINGS,
    GiB,
    LiveTensors,
    MemorySetting,
    enable_gradient_checkpointing,
    estimate_memory,
    shard_fsdp2,
    store_frozen,
)

# Dense bf16 tensor-core peaks (TFLOP/s) from the vendors' data sheets, matched against the device name.
PEAK_BF16_TFLOPS = {"H200": 989.4, "H100 PCIe": 756.0, "H100 NVL": 835.0, "H100": 989.4, "A100": 312.0,
                    "L40S": 362.1, "RTX 4090": 165.2, "A10G": 70.0, "L4": 121.0}  # fmt: skip
Section = Literal["device", "sdpa", "latency", "memory", "mfu"]


def peak_tflops(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    return next((v for k, v in PEAK_BF16_TFLOPS.items() if k in name), None)


def device_section(device: torch.device, peak: float | None) -> str:
    lines = [f"torch {torch.__version__}, Python {platform.python_version()}"]
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        lines.append(f"device: {p.name}, {p.total_memory / GiB:.1f} GiB, {p.multi_processor_count} SMs, "
                     f"CUDA {torch.version.cuda}")  # fmt: skip
    else:
        lines.append(f"device: {device.type} ({platform.processor() or platform.machine()}, "
                     f"{torch.get_num_threads()} threads)")  # fmt: skip
    lines.append(f"peak for MFU: {'unknown (pass --peak-tflops)' if peak is None else f'{peak:g} TFLOP/s bf16'}")
    return "\n".join(lines)


def sdpa_section(size: str, device: torch.device) -> str:
    """Which SDPA kernels run the model's attention shapes in bf16 (CUDA only)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    cfg = make_config("acot", size)
    g, p = cfg.llm, cfg.prefix_len
    s = cfg.reference.horizon
    shapes = {
        "prefix (masked, grouped-query)": ((1, g.num_heads, p, g.head_dim), (1, g.num_kv_heads, p, g.head_dim)),
        "expert (masked, grouped-query)": ((1, g.num_heads, s, g.head_dim), (1, g.num_kv_heads, p + s, g.head_dim)),
    }
    backends = {"flash": SDPBackend.FLASH_ATTENTION, "efficient": SDPBackend.EFFICIENT_ATTENTION,
                "cudnn": SDPBackend.CUDNN_ATTENTION, "math": SDPBackend.MATH}  # fmt: skip
    lines = ["| attention | " + " | ".join(backends) + " |", "|---|" + "---|" * len(backends)]
    for name, (qs, ks) in shapes.items():
        q = torch.randn(qs, device=device, dtype=torch.bfloat16)
        k = torch.randn(ks, device=device, dtype=torch.bfloat16)
        mask = torch.ones(1, 1, qs[2], ks[2], dtype=torch.bool, device=device)
        cells = []
        for backend in backends.values():
            try:
                with sdpa_kernel([backend]):
                    torch.nn.functional.scaled_dot_product_attention(q, k, k, attn_mask=mask, enable_gqa=True)
                cells.append("yes")
            except RuntimeError:
                cells.append("no")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ memory
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _tensor_bytes(*trees) -> int:
    seen, total = set(), 0
    for t in torch.utils._pytree.tree_leaves(trees):
        if isinstance(t, torch.Tensor) and t.untyped_storage()._cdata not in seen:
            seen.add(t.untyped_storage()._cdata)
            total += t.untyped_storage().nbytes()
    return total


def measure_inference(preset: str, size: str, device: torch.device, dtype: torch.dtype) -> int:
    """Peak bytes of one bf16 sample_actions at batch 1 (weights included)."""
    cfg = make_config(preset, size)
    _reset_peak(device)
    with torch.device(device):
        policy = ACoTPolicy(cfg).to(dtype).eval()
    obs = random_observation(cfg, 1).to(device)
    live = LiveTensors()
    with torch.inference_mode(), live:
        policy.sample_actions(obs)
    _sync(device)
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    return _tensor_bytes(list(policy.parameters()), list(policy.buffers())) + live.peak


def train_steps(setting: MemorySetting, preset: str, size: str, device: torch.device, steps: int, ckpt: bool,
                world: int) -> tuple[int, list[float]]:  # fmt: skip
    """A few steps as `acot train` takes them on this device (bf16 autocast on CUDA, AdamW, clipping, an fp32 EMA of
    the trainable weights; FSDP2 with bf16 compute for the FSDP setting; LoRA, bf16 frozen weights and
    micro-batches where the setting has them). -> (peak bytes on this process, seconds per step)."""
    cfg = dataclasses.replace(make_config(preset, size), freeze_llm=setting.freeze_llm)
    if setting.lora:
        cfg = with_lora(cfg, setting.lora)
    _reset_peak(device)
    torch.manual_seed(0)
    with torch.device(device):
        policy = ACoTPolicy(cfg)
    if setting.frozen_bf16 and device.type == "cuda":
        store_frozen(policy, torch.bfloat16)
    if ckpt:
        enable_gradient_checkpointing(policy)
    from acot.training.distributed import LossModule

    forward = LossModule(policy)
    if setting.fsdp:
        forward = shard_fsdp2(forward, policy, mixed_bf16=device.type == "cuda")
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5, betas=(0.9, 0.95), eps=1e-8)
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}
    ema = {k: v.detach().clone() for k, v in policy.state_dict().items() if k not in frozen} if setting.ema else {}
    micro = setting.batch // world // setting.grad_accum
    parts = []
    for i in range(setting.grad_accum):
        obs = random_observation(cfg, micro, torch.Generator().manual_seed(i))
        parts.append((obs.to(device), targets_for(obs, cfg).to(device)))
    autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda"
                else torch.autocast("cpu", enabled=False))  # fmt: skip
    live, times = LiveTensors(), []
    policy.train()
    for i in range(steps):
        _sync(device)
        start = time.perf_counter()
        with live if i == steps - 1 else _null():  # on CPU, the last step's own allocations
            opt.zero_grad(set_to_none=True)
            for obs, targets in parts:
                with autocast:
                    loss = forward(obs, targets)["loss"] / setting.grad_accum
                loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            with torch.no_grad():
                for k, v in policy.state_dict().items():
                    if k in ema and v.dtype.is_floating_point:
                        ema[k].lerp_(v, 1e-3)
        _sync(device)
        times.append(time.perf_counter() - start)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device)
    else:
        static = _tensor_bytes(list(policy.parameters()), list(policy.buffers()), opt.state_dict()["state"], ema)
        peak = static + live.peak
    del policy, forward, opt, ema
    return peak, times[1:] or times


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def memory_section(presets, size, device, dtype, steps, only_fsdp: bool, settings: tuple[str, ...] = ()):
    world = int(os.environ.get("WORLD_SIZE", "1"))
    capacity = torch.cuda.get_device_properties(device).total_memory if device.type == "cuda" else None
    lines = ["| preset | setting | gradient checkpointing | measured peak | estimate | estimate / measured | s/step |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    throughput = {}
    for preset in presets:
        for name, setting in SETTINGS.items():
            if (only_fsdp and not setting.fsdp) or (settings and name not in settings):
                continue
            # The estimate of what runs here: on a CPU without autocast, in the dtype given.
            setting = dataclasses.replace(setting, autocast=device.type == "cuda", dtype=dtype)
            est = estimate_memory(preset, setting, size)
            if not setting.train:
                measured = measure_inference(preset, size, device, dtype)
                lines.append(_row(preset, setting, "-", measured, est.total(), None))
                continue
            if setting.fsdp and world != setting.world:
                lines.append(f"| {preset} | {setting.description} | - | skipped: needs {setting.world} processes "
                             f"(torchrun --nproc_per_node {setting.world} benchmarks/gpu.py --only memory) | "
                             f"{est.total() / GiB:.2f} / {est.total(True) / GiB:.2f} GiB (ckpt) | - | - |")  # fmt: skip
                continue
            for ckpt in (False, True):
                want = est.total(ckpt)
                if capacity is not None and want > capacity:
                    lines.append(f"| {preset} | {setting.description} | {'yes' if ckpt else 'no'} | skipped: "
                                 f"estimate above the device's {capacity / GiB:.1f} GiB | {want / GiB:.2f} GiB | - | - |")  # fmt: skip  # noqa: E501
                    continue
                try:
                    peak, times = train_steps(setting, preset, size, device, steps, ckpt, world)
                except torch.OutOfMemoryError:
                    lines.append(f"| {preset} | {setting.description} | {'yes' if ckpt else 'no'} | out of memory | "
                                 f"{want / GiB:.2f} GiB | - | - |")  # fmt: skip
                    _reset_peak(device)
                    continue
                lines.append(_row(preset, setting, "yes" if ckpt else "no", peak, want, statistics.median(times)))
                throughput[(preset, name, ckpt)] = setting.local_batch / statistics.median(times)
    return "\n".join(lines), throughput


def _row(preset, setting, ckpt, measured, estimate, step_s) -> str:
    return (f"| {preset} | {setting.description} | {ckpt} | {measured / GiB:.2f} GiB | {estimate / GiB:.2f} GiB | "
            f"{estimate / measured:.2f} | {'-' if step_s is None else f'{step_s:.3f}'} |")  # fmt: skip


def mfu_section(throughput: dict, size: str, peak: float | None) -> str:
    lines = ["| preset | setting | gradient checkpointing | samples/s | tokens/s | GFLOPs/token | TFLOP/s | MFU |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for (preset, name, ckpt), sps in throughput.items():
        setting = SETTINGS[name]
        cfg = dataclasses.replace(make_config(preset, size), freeze_llm=setting.freeze_llm)
        flops = training_flops_per_sample(cfg)
        tokens = cfg.prefix_len + cfg.head.horizon + (cfg.reference.horizon if cfg.use_ear else 0)
        achieved = sps * flops / 1e12
        mfu = "-" if peak is None else f"{achieved / peak:.1%}"
        lines.append(f"| {preset} | {setting.description} | {'yes' if ckpt else 'no'} | {sps:.2f} | "
                     f"{sps * tokens:.0f} | {flops / tokens / 1e9:.3g} | {achieved:.3g} | {mfu} |")  # fmt: skip
    return "\n".join(lines)


def main(
    size: Literal["paper", "tiny"] = "paper",
    device: str = "cuda",
    dtype: Literal["float32", "bfloat16"] = "bfloat16",
    presets: tuple[str, ...] = ("pi05", "acot"),
    memory_presets: tuple[str, ...] = ("acot",),
    memory_settings: tuple[str, ...] = (),
    runs: int = 10,
    warmup: int = 3,
    steps: int = 3,
    only: tuple[Section, ...] = (),
    compile_backend: str = "inductor",
    peak_tflops_override: float = 0.0,
) -> None:
    """--only picks sections (device sdpa latency memory mfu); --memory-settings some of `acot bench memory`'s;
    --peak-tflops-override sets the MFU denominator."""
    dev = torch.device(device)
    if dev.type == "cuda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
        torch.distributed.init_process_group("nccl")
    rank0 = int(os.environ.get("RANK", "0")) == 0
    say = print if rank0 else (lambda *a, **k: None)
    want = set(only or ("device", "sdpa", "latency", "memory", "mfu"))
    peak = peak_tflops_override or peak_tflops(dev)
    if "device" in want:
        say("## device\n" + device_section(dev, peak), flush=True)
    if "sdpa" in want and dev.type == "cuda":
        say("\n## SDPA kernels (bf16)\n" + sdpa_section(size, dev), flush=True)
    if "latency" in want:
        rows = measure_latency(presets, size, device=str(dev), dtype=getattr(torch, dtype), warmup=warmup, runs=runs,
                               compile=True, compile_backend=compile_backend)  # fmt: skip
        say(f"\n## latency ({size}, {dtype}, batch 1)\n" + latency_table(rows), flush=True)
    throughput = {}
    if "memory" in want or "mfu" in want:
        only_fsdp = int(os.environ.get("WORLD_SIZE", "1")) > 1  # under torchrun: the FSDP2 setting alone
        table, throughput = memory_section(
            memory_presets, size, dev, getattr(torch, dtype), steps, only_fsdp, memory_settings
        )
        if "memory" in want:
            say(f"\n## memory ({size}, per GPU)\n" + table, flush=True)
    if "mfu" in want and throughput:
        say(f"\n## training MFU ({size})\n" + mfu_section(throughput, size, peak), flush=True)


if __name__ == "__main__":
    tyro.cli(main)
