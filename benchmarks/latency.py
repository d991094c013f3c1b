"""Latency of sample_actions for baseline / +EAR / +IAR / +EAR+IAR and the ratio to the baseline (same run).

python benchmarks/latency.py                      # tiny presets, CPU, fp32
python benchmarks/latency.py --size paper --device cuda --dtype bfloat16
"""

import tyro

from acot.cli import bench_latency

if __name__ == "__main__":
    import torch

    torch.set_num_threads(max(1, torch.get_num_threads()))
    tyro.cli(bench_latency)
