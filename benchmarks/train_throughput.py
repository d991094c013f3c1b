"""Training throughput (samples/s, median of several steps after warm-up) of the tiny presets on this machine, eager
and compiled (acot.models.compile.compile_for_training: prefix / SigLIP layers, denoisers and IAR by region) in one
run, with the model FLOPs per training sample (forward + backward, counted on the meta device) so utilization can
be computed on any accelerator; the FLOPs at paper size are printed as well.

Each step is what `acot train` does per batch: compute_loss, backward, AdamW step, with the LLM frozen for ACoT
models as the training recipe has it (freeze_llm=None).

`--lora llm,experts` adds a second table, eager: each preset's official recipe against LoRA on those stacks
(openpi's variants, each adapted stack's own weights frozen: what `acot train --lora` and the LoRA grid's cells
train), the two timed in turn, step by step, in the same run, with the trainable parameters of each.

    python benchmarks/train_throughput.py [--batch 32 --steps 6 --device cpu --no-compile --lora llm,experts]
"""

from __future__ import annotations

import statistics
import time

import torch
import tyro

from acot.config import ModelConfig, with_lora
from acot.data.synthetic import random_observation, targets_for
from acot.eval.flops import training_flops_per_sample
from acot.eval.latency import LABELS, MODULE_ABLATION
from acot.models import ACoTPolicy
from acot.training.train import recipe_model as recipe


class Stepper:
    """One policy's training step on a fixed batch: `step()` runs compute_loss, backward and AdamW, -> seconds."""

    def __init__(self, cfg: ModelConfig, batch: int, device: torch.device, compile: bool, backend: str = "inductor"):
        from acot.models.compile import compile_for_training

        torch.manual_seed(0)
        self.policy = ACoTPolicy(cfg).to(device)
        if compile:
            torch._dynamo.reset()
            compile_for_training(self.policy, backend=backend)
        trainable = [p for p in self.policy.parameters() if p.requires_grad]
        self.trainable = sum(p.numel() for p in trainable)
        self.opt = torch.optim.AdamW(trainable, lr=1e-4)
        gen = torch.Generator().manual_seed(0)
        obs = random_observation(cfg, batch, gen)
        targets = targets_for(obs, cfg)
        self.obs, self.targets, self.device = obs.to(device), targets.to(device), device

    def step(self) -> float:
        start = time.perf_counter()
        loss = self.policy.compute_loss(self.obs, self.targets)["loss"]
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start


def step_times(cfg: ModelConfig, batch: int, steps: int, warmup: int, device: torch.device, compile: bool,
               backend: str = "inductor") -> tuple[list[float], float]:  # fmt: skip
    """-> (seconds of each timed step, seconds of the first step)."""
    stepper = Stepper(cfg, batch, device, compile, backend)
    times = [stepper.step() for _ in range(1 + warmup + steps)]
    if compile:
        torch._dynamo.reset()
    return times[1 + warmup :], times[0]


def lora_table(presets: tuple[str, ...], lora: str, batch: int, steps: int, warmup: int, device: torch.device) -> str:
    """Markdown: per preset, the official recipe's and LoRA's eager samples/s (median of STEPS steps each, the two
    stepped in turn after WARMUP steps each) and trainable parameters."""
    lines = [f"| model | preset | official samples/s | LoRA ({lora}) samples/s | LoRA / official "
             "| trainable, official | trainable, LoRA |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for preset in presets:
        full = Stepper(recipe(preset, "tiny"), batch, device, compile=False)
        adapted = Stepper(with_lora(recipe(preset, "tiny"), lora), batch, device, compile=False)
        for _ in range(1 + warmup):
            full.step(), adapted.step()
        times = [(full.step(), adapted.step()) for _ in range(steps)]
        sps = [batch / statistics.median(t) for t in zip(*times, strict=True)]
        lines.append(f"| {LABELS.get(preset, preset)} | {preset} | {sps[0]:.1f} | {sps[1]:.1f} | {sps[1] / sps[0]:.2f} "
                     f"| {full.trainable / 1e6:.2f} M | {adapted.trainable / 1e6:.2f} M |")  # fmt: skip
        del full, adapted
    return "\n".join(lines)


def main(
    batch: int = 32,
    steps: int = 6,
    warmup: int = 2,
    device: str = "cpu",
    presets: tuple[str, ...] = MODULE_ABLATION,
    compile: bool = True,
    compile_backend: str = "inductor",
    threads: int = 0,
    lora: str = "",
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
    if lora:
        print("\n" + lora_table(presets, lora, batch, steps, warmup, dev), flush=True)


if __name__ == "__main__":
    tyro.cli(main)
