"""Parameter counts of the presets, built on the meta device (no memory allocated): the paper's Table
"model efficiency" (baseline 3.35B, +EAR 3.80B, +IAR 3.36B, +EAR+IAR 3.81B)."""

from __future__ import annotations

import torch

from acot.config import SizeName, make_config
from acot.eval.flops import inference_flops
from acot.models import ACoTPolicy

PAPER_PARAMS_B = {"pi05": 3.35, "acot_ear": 3.80, "acot_iar": 3.36, "acot": 3.81}
MODULES = ("backbone", "head", "ear", "iar", "agp")


def parameter_counts(preset: str, size: SizeName = "paper") -> dict[str, int]:
    """Parameters per top-level module plus "total", counted on the meta device."""
    with torch.device("meta"):
        policy = ACoTPolicy(make_config(preset, size))
    counts = {name: 0 for name in MODULES}
    for name, module in policy.named_children():
        counts[name] = sum(p.numel() for p in module.parameters())
    counts["total"] = sum(counts.values())
    return counts


def params_table(presets: list[str], size: SizeName = "paper", flops: bool = False) -> str:
    """With `flops`, adds the FLOPs of one sample_actions call (meta device) and the ratio to the first preset."""
    header = f"| preset | {' | '.join(MODULES)} | total | paper |" + (
        " inference GFLOPs | FLOPs ratio |" if flops else ""
    )
    lines = [header, "|" + "---|" * (len(MODULES) + 3 + 2 * flops)]
    base = None
    for preset in presets:
        c = parameter_counts(preset, size)
        scale, unit = (1e9, "B") if size == "paper" else (1e6, "M")
        paper = PAPER_PARAMS_B.get(preset) if size == "paper" else None
        cells = [f"{c[m] / 1e6:.1f}M" for m in MODULES]
        line = (
            f"| {preset} | {' | '.join(cells)} | {c['total'] / scale:.3f}{unit} | "
            f"{'-' if paper is None else f'{paper:.2f}B'} |"
        )
        if flops:
            gflops = inference_flops(make_config(preset, size)) / 1e9
            base = base or gflops
            line += f" {gflops:.1f} | {gflops / base:.3f} |"
        lines.append(line)
    return "\n".join(lines)
