"""Latency of sample_actions for baseline / +EAR / +IAR / +EAR+IAR, eager and compiled in one run, with the ratios
to the baseline (same run) and the compiled speedup.

python benchmarks/latency.py                      # tiny presets, CPU, fp32, eager and compiled
python benchmarks/latency.py --size paper --device cuda --dtype bfloat16
python benchmarks/latency.py --no-compile         # eager only (the table of `acot bench latency`)
"""

from typing import Literal

import tyro

from acot.cli import bench_latency


def main(
    size: Literal["paper", "tiny"] = "tiny",
    device: str = "cpu",
    dtype: Literal["float32", "bfloat16"] = "float32",
    runs: int = 20,
    warmup: int = 3,
    presets: tuple[str, ...] = (),
    compile: bool = True,
    compile_backend: str = "inductor",
    threads: int = 0,
) -> None:
    bench_latency(size, device, dtype, runs, warmup, presets, compile, compile_backend, threads)


if __name__ == "__main__":
    tyro.cli(main)
