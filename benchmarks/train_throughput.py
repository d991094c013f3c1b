"""Training throughput (samples/s, median of several steps after warm-up) of the tiny presets on this machine,
with the model FLOPs per training sample (forward + backward, counted on the meta device) so utilization can be
computed on any accelerator; the FLOPs at paper size are printed as well.

    python benchmarks/train_throughput.py [--batch 16 --steps 8 --device cpu]
"""

from __future__ import annotations

import statistics
import time

import torch
import tyro

from acot.config import make_config
from acot.data.synthetic import random_observation, targets_for
from acot.eval.flops import training_flops_per_sample
from acot.eval.latency import LABELS, MODULE_ABLATION
from acot.models import ACoTPolicy


def main(batch: int = 16, steps: int = 8, warmup: int = 2, device: str = "cpu") -> None:
    dev = torch.device(device)
    lines = [
        "| model | preset | tiny samples/s | ratio | tiny GFLOPs/sample | achieved GFLOP/s | paper TFLOPs/sample |",
        "|---|---|---|---|---|---|---|",
    ]
    base = None
    for preset in MODULE_ABLATION:
        cfg = make_config(preset, "tiny")
        torch.manual_seed(0)
        policy = ACoTPolicy(cfg).to(dev)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
        gen = torch.Generator().manual_seed(0)
        obs = random_observation(cfg, batch, gen)
        targets = targets_for(obs, cfg)
        obs, targets = obs.to(dev), targets.to(dev)
        times = []
        for i in range(warmup + steps):
            start = time.perf_counter()
            loss = policy.compute_loss(obs, targets)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if i >= warmup:
                times.append(time.perf_counter() - start)
        sps = batch / statistics.median(times)
        base = base or sps
        tiny_gf = training_flops_per_sample(cfg) / 1e9
        paper_tf = training_flops_per_sample(make_config(preset, "paper")) / 1e12
        lines.append(
            f"| {LABELS[preset]} | {preset} | {sps:.1f} | {sps / base:.2f} | {tiny_gf:.2f} | {tiny_gf * sps:.1f} | "
            f"{paper_tf:.2f} |"
        )
    print("\n".join(lines))


if __name__ == "__main__":
    tyro.cli(main)
