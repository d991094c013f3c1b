"""Training throughput (samples/s, median of several steps after warm-up) of the tiny presets on this machine, eager
and compiled (acot.models.compile.compile_for_training: prefix / SigLIP layers, denoisers and IAR by region) in one
run, with the model FLOPs per training sample (forward + backward, counted on the meta device) so utilization can
be computed on any accelerator; the FLOPs at paper size are printed as well.

Each step is what `acot train` does per batch: compute_loss, backward, AdamW step, with the LLM frozen for ACoT
models as the training recipe has it (freeze_llm=None).

    python benchmarks/train_throughput.py [--batch 32 --steps 6 --device cpu --no-compile]
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch
import tyro

from acot.config import ModelConfig, make_config
from acot.data.synthetic import random_observation, targets_for
from acot.eval.flops import training_flops_per_sample
from acot.eval.latency import LABELS, MODULE_ABLATION
from acot.models import ACoTPolicy


def recipe(preset: str, size: str) -> ModelConfig:
    cfg = make_config(preset, size)
    return dataclasses.replace(cfg, freeze_llm=cfg.uses_agp)  # TrainConfig.freeze_llm=None: frozen for ACoT


def step_times(cfg: ModelConfig, batch: int, steps: int, warmup: int, device: torch.device, compile: bool,
               backend: str = "inductor") -> tuple[list[float], float]:  # fmt: skip
    """-> (seconds of each timed step, seconds of the first step)."""
    from acot.models.compile import compile_for_training

    torch.manual_seed(0)
    policy = ACoTPolicy(cfg).to(device)
    if compile:
        torch._dynamo.reset()
        compile_for_training(policy, backend=backend)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    obs = random_observation(cfg, batch, gen)
    targets = targets_for(obs, cfg)
    obs, targets = obs.to(device), targets.to(device)
    times = []
    for _ in range(1 + warmup + steps):
        start = time.perf_counter()
        loss = policy.compute_loss(obs, targets)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    if compile:
        torch._dynamo.reset()
    return times[1 + warmup :], times[0]


def main(
    batch: int = 32,
    steps: int = 6,
    warmup: int = 2,
    device: str = "cpu",
    presets: tuple[str, ...] = MODULE_ABLATION,
    compile: bool = True,
    compile_backend: str = "inductor",
    threads: int = 0,
) -> None:
    if threads:
        torch.set_num_threads(threads)
    dev = torch.device(device)
    head = "| model | preset | eager samples/s | ratio |"
    if compile:
        head += " compiled samples/s | compiled ratio | speedup | first compiled step |"
    head += " tiny GFLOPs/sample | achieved GFLOP/s | paper TFLOPs/sample |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    base = base_c = None
    for preset in presets:
        cfg = recipe(preset, "tiny")
        eager, _ = step_times(cfg, batch, steps, warmup, dev, compile=False)
        sps = batch / statistics.median(eager)
        base = base or sps
        line = f"| {LABELS.get(preset, preset)} | {preset} | {sps:.1f} | {sps / base:.2f} |"
        best = sps
        if compile:
            timed, first = step_times(cfg, batch, steps, warmup, dev, compile=True, backend=compile_backend)
            sps_c = batch / statistics.median(timed)
            base_c = base_c or sps_c
            best = max(best, sps_c)
            line += f" {sps_c:.1f} | {sps_c / base_c:.2f} | {sps_c / sps:.2f}x | {first:.1f} s |"
        tiny_gf = training_flops_per_sample(cfg) / 1e9
        paper_tf = training_flops_per_sample(recipe(preset, "paper")) / 1e12
        lines.append(line + f" {tiny_gf:.2f} | {tiny_gf * best:.1f} | {paper_tf:.2f} |")
        print(lines[-1] if len(lines) > 3 else "\n".join(lines), flush=True)


if __name__ == "__main__":
    tyro.cli(main)
