"""End-to-end `sample_actions` latency of presets, measured in one run so the ratios are comparable.

Medians over `runs` calls after `warmup` calls, batch size 1 (one robot), inference mode. Each preset is timed
eager and, with `compile`, compiled (acot.models.compile: regional torch.compile; on CUDA the whole call replayed
as one CUDA graph), one right after the other on the same weights and observation. The ratio columns are
against the first preset (the baseline) in the same mode, from the same run, device and dtype.
"""

from __future__ import annotations

import functools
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
    compiled_ms: float | None = None
    compiled_p90_ms: float | None = None
    compiled_ratio: float | None = None
    compile_s: float | None = None  # the first compiled call (tracing, code generation, CUDA graph capture)
    max_abs_diff: float | None = None  # compiled vs eager actions, same noise

    @property
    def speedup(self) -> float | None:
        return None if self.compiled_ms is None else self.median_ms / self.compiled_ms


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_calls(fn, device: torch.device, warmup: int, runs: int) -> list[float]:
    """Milliseconds of each of `runs` calls after `warmup` untimed ones, sorted."""
    times = []
    for i in range(warmup + runs):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        if i >= warmup:
            times.append((time.perf_counter() - start) * 1e3)
    return sorted(times)


def _p90(times: list[float]) -> float:
    return times[int(0.9 * (len(times) - 1))]


def _time_preset(cfg, dev: torch.device, dtype, warmup: int, runs: int, seed: int, compile: bool, backend: str):
    """-> (params, eager times, compiled fields of LatencyRow) of one preset."""
    from acot.models.compile import compile_for_inference

    torch.manual_seed(seed)
    with torch.device(dev):  # built where it runs: no paper-size copy through host memory
        policy = ACoTPolicy(cfg).to(dtype).eval()
    g = torch.Generator().manual_seed(seed)
    obs = random_observation(cfg, 1, g).to(dev)
    noise = torch.randn(1, cfg.head.horizon, cfg.action_dim, generator=g).to(dev)
    ref_noise = torch.randn(1, cfg.reference.horizon, cfg.action_dim, generator=g).to(dev)
    call = functools.partial(policy.sample_actions, obs, noise=noise, ref_noise=ref_noise)
    compiled = {}
    with torch.inference_mode():
        eager_out = call()["actions"]
        times = time_calls(call, dev, warmup, runs)
        if compile:
            torch._dynamo.reset()  # each preset starts from an empty compile cache (and recompile budget)
            compile_for_inference(policy, buckets=(1,), backend=backend)
            call = functools.partial(policy.sample_actions, obs, noise=noise, ref_noise=ref_noise)
            _sync(dev)
            start = time.perf_counter()
            out = call()["actions"]
            _sync(dev)
            compiled["compile_s"] = time.perf_counter() - start
            compiled["max_abs_diff"] = float((out.float() - eager_out.float()).abs().max())
            ctimes = time_calls(call, dev, warmup, runs)
            compiled["compiled_ms"], compiled["compiled_p90_ms"] = statistics.median(ctimes), _p90(ctimes)
            torch._dynamo.reset()
    return sum(p.numel() for p in policy.parameters()), times, compiled


def measure_latency(
    presets: tuple[str, ...] = MODULE_ABLATION,
    size: SizeName = "tiny",
    *,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    warmup: int = 3,
    runs: int = 20,
    seed: int = 0,
    compile: bool = False,
    compile_backend: str = "inductor",
) -> list[LatencyRow]:
    dev = torch.device(device)
    rows: list[LatencyRow] = []
    for preset in presets:
        cfg = make_config(preset, size)
        params, times, compiled = _time_preset(cfg, dev, dtype, warmup, runs, seed, compile, compile_backend)
        median, gflops = statistics.median(times), inference_flops(cfg) / 1e9
        base = rows[0] if rows else None
        if compile:
            base_ms = base.compiled_ms if base else compiled["compiled_ms"]
            compiled["compiled_ratio"] = compiled["compiled_ms"] / base_ms
        rows.append(LatencyRow(preset, params, median, _p90(times), median / (base.median_ms if base else median),
                               gflops, gflops / (base.gflops if base else gflops), **compiled))  # fmt: skip
    return rows


def latency_table(rows: list[LatencyRow]) -> str:
    compiled = any(r.compiled_ms is not None for r in rows)
    head = "| model | preset | params | median latency | p90 | latency ratio |"
    if compiled:
        head += " compiled | compiled p90 | compiled ratio | speedup | first compiled call | max abs diff |"
    head += " GFLOPs | FLOPs ratio |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        line = (
            f"| {LABELS.get(r.preset, r.preset)} | {r.preset} | {r.params / 1e6:.2f}M | {r.median_ms:.1f} ms | "
            f"{r.p90_ms:.1f} ms | {r.ratio:.2f} |"
        )
        if compiled:
            line += (
                f" {r.compiled_ms:.1f} ms | {r.compiled_p90_ms:.1f} ms | {r.compiled_ratio:.2f} | {r.speedup:.2f}x |"
                f" {r.compile_s:.1f} s | {r.max_abs_diff:.1e} |"
            )
        lines.append(line + f" {r.gflops:.2f} | {r.flops_ratio:.3f} |")
    return "\n".join(lines)
