"""The LIBERO-Plus-shaped robustness table: success under each of the seven perturbation dimensions.

Each cell is one `evaluate` run written to OUT/<dimension>/results.json; finished cells are read back instead of
recomputed, so an interrupted table resumes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from acot.eval.rollout import EvalConfig, evaluate_cached
from acot.sim.perturb import DIMENSIONS

COLUMNS = ("camera", "robot", "language", "light", "background", "noise", "layout")  # the paper's column order
HEADERS = {"camera": "Camera", "robot": "Robot", "language": "Language", "light": "Light",
           "background": "Background", "noise": "Noise", "layout": "Layout"}  # fmt: skip
assert set(COLUMNS) == set(DIMENSIONS)


def robustness(policy, cfg: EvalConfig, out_dir: str | Path, level: int = 2, progress: bool = True) -> dict:
    """-> {"clean": rate, dim: rate, ..., "average": mean over the seven dims}; rates in [0, 1]."""
    out_dir = Path(out_dir)
    rates = {"clean": evaluate_cached(policy, dataclasses.replace(cfg, perturb=""), out_dir / "clean", progress)}
    for dim in COLUMNS:
        perturbed = dataclasses.replace(cfg, perturb=f"{dim}:{level}")
        rates[dim] = evaluate_cached(policy, perturbed, out_dir / dim, progress)
    return {k: v["summary"]["overall"]["success_rate"] for k, v in rates.items()}


def robustness_table(rows: dict[str, dict[str, float]]) -> str:
    """rows: model name -> robustness() output. Markdown, one column per dimension plus the average."""
    head = ["Model", "Clean", *(HEADERS[c] for c in COLUMNS), "Avg"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        avg = sum(r[c] for c in COLUMNS) / len(COLUMNS)
        cells = [f"{100 * r['clean']:.1f}", *(f"{100 * r[c]:.1f}" for c in COLUMNS), f"{100 * avg:.1f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
