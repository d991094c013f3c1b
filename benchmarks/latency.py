"""Latency of sample_actions for baseline / +EAR / +IAR / +EAR+IAR, eager and compiled in one run, with the ratios
to the baseline (same run) and the compiled speedup: `acot bench latency --compile`, whose flags it takes.

python benchmarks/latency.py                      # tiny presets, CPU, fp32, eager and compiled
python benchmarks/latency.py --size paper --device cuda --dtype bfloat16
python benchmarks/latency.py --no-compile         # eager only (the table of `acot bench latency`)
"""

import sys

from acot.cli import main

if __name__ == "__main__":
    main(["bench", "latency", "--compile", *sys.argv[1:]])  # a later --no-compile wins
