"""The smoke demo: tiny pi0.5 baseline vs tiny ACoT on synthetic data, end to end on the CPU.

Each model trains on the same stream of synthetic batches (curves set by the prompt and the image, see
acot.data.synthetic), then samples actions for held-out observations; the table reports the flow-matching loss
before/after, the held-out action error of the sampled chunks, parameters and latency.
"""

from __future__ import annotations

import time

import torch
from tqdm import tqdm

from acot.config import make_config
from acot.data.synthetic import random_observation, targets_for
from acot.eval.latency import LABELS, measure_latency
from acot.models import ACoTPolicy


def run_demo(presets: tuple[str, ...] = ("pi05", "acot"), steps: int = 150, batch: int = 8, seed: int = 0) -> str:
    torch.manual_seed(seed)
    rows = []
    held_out = random_observation(make_config(presets[0], "tiny"), 16, torch.Generator().manual_seed(10_000 + seed))
    for preset in presets:
        cfg = make_config(preset, "tiny")
        torch.manual_seed(seed)
        policy = ACoTPolicy(cfg)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=1e-4)
        gen = torch.Generator().manual_seed(seed)
        losses = []
        start = time.perf_counter()
        for _ in tqdm(range(steps), desc=f"train {preset}", leave=False):
            obs = random_observation(cfg, batch, gen)
            loss = policy.compute_loss(obs, targets_for(obs, cfg), generator=gen)["loss"]
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            opt.step()
            losses.append(loss.item())
        train_s = time.perf_counter() - start
        policy.eval()
        out = policy.sample_actions(held_out, generator=torch.Generator().manual_seed(1))
        err = (out["actions"] - targets_for(held_out, cfg).actions).square().mean().item()
        first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
        rows.append((preset, first, last, err, train_s))
    latency = {r.preset: r for r in measure_latency(presets, "tiny", runs=10)}
    lines = [
        "| model | preset | params | loss (first 10 steps) | loss (last 10) | held-out action MSE | train time | "
        "latency | ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for preset, first, last, err, train_s in rows:
        lat = latency[preset]
        lines.append(
            f"| {LABELS.get(preset, preset)} | {preset} | {lat.params / 1e6:.2f}M | {first:.3f} | {last:.3f} | "
            f"{err:.4f} | {train_s:.0f} s | {lat.median_ms:.1f} ms | {lat.ratio:.2f} |"
        )
    return "\n".join(lines)
