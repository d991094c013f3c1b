"""benchmarks/gpu.py, the GPU check, end to end on the CPU at the tiny size: every section prints its table."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_gpu_script_runs_end_to_end_on_cpu_at_tiny_size():
    args = ["--size", "tiny", "--device", "cpu", "--dtype", "float32", "--compile-backend", "aot_eager", "--runs",
            "2", "--warmup", "1", "--steps", "2", "--peak-tflops-override", "1"]  # fmt: skip
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks/gpu.py"), *args], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, check=True).stdout  # fmt: skip
    for section in ("## device", "## latency (tiny, float32, batch 1)", "## memory (tiny, per GPU)",
                    "## training MFU (tiny)"):  # fmt: skip
        assert section in out, out
    latency = [line for line in out.splitlines() if line.startswith(("| baseline", "| +EAR+IAR"))]
    assert len(latency) == 2 and all(line.count("ms") == 4 for line in latency), out  # eager and compiled
    memory = [line for line in out.splitlines() if line.startswith("| acot |")]
    assert any("bf16 inference" in line for line in memory)
    assert sum("LLM frozen" in line and "GiB" in line for line in memory) == 2  # without and with checkpointing
    assert any("skipped: needs 8 processes" in line for line in memory)
    ratios = [float(line.split("|")[6]) for line in memory if "GiB |" in line and "skipped" not in line]
    assert ratios and all(0.8 <= r <= 1.2 for r in ratios), memory  # the estimate of this very run, within 20%
    assert "%" in out.split("## training MFU")[1]
