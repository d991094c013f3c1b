"""End-to-end `sample_actions` latency of presets, measured in one run so the ratios are comparable.

Medians over `runs` calls after `warmup` calls, batch size 1 (one robot), inference mode. The ratio column is
against the first preset (the baseline) measured in the same run, on the same device and dtype.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import torch

from acot.config import SizeName, make_config
from acot.data.synthetic import random_observation
from acot.eval.flops import inference_flops
from acot.models import ACoTPolicy

MODULE_ABLATION = ("pi05", "acot_ear", "acot_iar", "acot")
LABELS = {"pi05": "baseline", "acot_ear": "+EAR", "acot_iar": "+IAR", "acot": "+EAR+IAR"}


@dataclass(frozen=True)
class LatencyRow:
    preset: str
    params: int
    median_ms: float
    p90_ms: float
    ratio: float
    gflops: float  # per sample_actions call, counted on the meta device
    flops_ratio: float


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure_latency(
    presets: tuple[str, ...] = MODULE_ABLATION,
    size: SizeName = "tiny",
    *,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    warmup: int = 3,
    runs: int = 20,
    seed: int = 0,
) -> list[LatencyRow]:
    dev = torch.device(device)
    rows: list[LatencyRow] = []
    for preset in presets:
        cfg = make_config(preset, size)
        torch.manual_seed(seed)
        policy = ACoTPolicy(cfg).to(dev, dtype).eval()
        obs = random_observation(cfg, 1, torch.Generator().manual_seed(seed)).to(dev)
        times = []
        with torch.inference_mode():
            for i in range(warmup + runs):
                _sync(dev)
                start = time.perf_counter()
                policy.sample_actions(obs)
                _sync(dev)
                if i >= warmup:
                    times.append((time.perf_counter() - start) * 1e3)
        times.sort()
        median = statistics.median(times)
        gflops = inference_flops(cfg) / 1e9
        base, base_flops = (rows[0].median_ms, rows[0].gflops) if rows else (median, gflops)
        rows.append(
            LatencyRow(
                preset,
                sum(p.numel() for p in policy.parameters()),
                median,
                times[int(0.9 * (len(times) - 1))],
                median / base,
                gflops,
                gflops / base_flops,
            )
        )
        del policy
    return rows


def latency_table(rows: list[LatencyRow]) -> str:
    lines = [
        "| model | preset | params | median latency | p90 | latency ratio | GFLOPs | FLOPs ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {LABELS.get(r.preset, r.preset)} | {r.preset} | {r.params / 1e6:.2f}M | {r.median_ms:.1f} ms | "
            f"{r.p90_ms:.1f} ms | {r.ratio:.2f} | {r.gflops:.2f} | {r.flops_ratio:.3f} |"
        )
    return "\n".join(lines)
