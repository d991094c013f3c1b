"""The structure of the paper's ablation tables at small scale: several seeds, means with 95% intervals; every
table's first row is the pi0.5 baseline. Resumable cell by cell.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from acot.eval.stats import mean_interval
from acot.experiments.cells import Budget, Cell, ensure_dataset, eval_config, run_cell, train_cell
from acot.experiments.tables import seed_table
from acot.sim import metaworld as mw

# The paper's tables at small scale; every table's first row is the pi0.5 baseline.
REFERENCE_SETTINGS = ((1, 10), (2, 5), (1, 30), (2, 15), (2, 30), (3, 30))  # (shift, horizon), Table "ref. ablation"


TABLES: dict[str, list[Cell]] = {
    "modules": [Cell("baseline", "pi05"), Cell("+EAR", "acot_ear"), Cell("+IAR", "acot_iar"),
                Cell("+EAR+IAR", "acot")],
    "iar": [Cell("baseline", "pi05"), Cell("query", "acot_iar_query"),
            Cell("attention pooling", "acot_iar_attention_pooling"), Cell("downsample", "acot_iar")],
    "reference": [Cell("baseline", "pi05"),
                  *(Cell(f"+EAR s={s} H={h}", "acot_ear", ref_shift=s, ref_horizon=h) for s, h in REFERENCE_SETTINGS)],
    "matched": [Cell("baseline", "pi05"), Cell("600M head", "pi05_head600m"),
                Cell("600M head, 20 steps", "pi05_head600m_20steps"), Cell("EAR 5+5 steps", "acot_ear_5steps"),
                Cell("+EAR+IAR", "acot")],
    # The official model against this project's variants on the same budget: residual pre-norm AGP with
    # frame-time RoPE, masked IAR, masked padding steps.
    "variants": [Cell("+EAR+IAR", "acot"), Cell("project variant", "acot_residual", pad_steps="mask")],
}  # fmt: skip


@dataclass(frozen=True)
class AblateConfig:
    out: str = "runs/ablate"
    tables: tuple[str, ...] = ("modules", "iar", "reference", "matched", "variants", "robustness")
    seeds: tuple[int, ...] = (0, 1, 2)
    tasks: tuple[str, ...] = mw.DEFAULT_TASKS
    demos: int = 25
    budget: Budget = Budget()
    robustness_level: int = 2
    cells: tuple[str, ...] = ()  # only these rows (e.g. baseline +EAR+IAR) when compute is short; () = all

    def __post_init__(self) -> None:
        unknown = sorted(set(self.tables) - {*TABLES, "robustness"})
        if unknown:
            raise ValueError(f"unknown ablation tables {unknown}; choose from {[*TABLES, 'robustness']}")
        if not self.seeds:
            raise ValueError("at least one seed")
        names = {c.name for t in self.tables if t in TABLES for c in TABLES[t]} | {"baseline", "+EAR+IAR"}
        missing = sorted(set(self.cells) - names)
        if missing:
            raise ValueError(f"cells {missing} are in none of the tables {list(self.tables)}; rows: {sorted(names)}")

    def wants(self, cell: Cell) -> bool:
        return not self.cells or cell.name in self.cells


def ablate(cfg: AblateConfig, progress: bool = True) -> dict[str, str]:
    from acot.eval.robustness import COLUMNS, robustness, robustness_table

    root = Path(cfg.out)
    data = ensure_dataset(root / "data", cfg.tasks, cfg.demos, cfg.budget.workers, progress)
    cells_dir = root / "cells"
    tables: dict[str, str] = {}
    for table in cfg.tables:
        if table == "robustness":
            continue
        rows = {}
        for cell in filter(cfg.wants, TABLES[table]):
            runs = [run_cell(dataclasses.replace(cell, seed=s), data, cells_dir, cfg.tasks, cfg.budget, progress)
                    for s in cfg.seeds]  # fmt: skip
            rows[cell.name] = [r["summary"] for r in runs]
        tables[table] = seed_table(rows, cfg.tasks)
        print(f"## {table}\n\n{tables[table]}")
    if "robustness" in cfg.tables:
        rows = {}
        for cell in filter(cfg.wants, (Cell("baseline", "pi05"), Cell("+EAR+IAR", "acot"))):
            per_seed = []
            for s in cfg.seeds:
                c = dataclasses.replace(cell, seed=s)
                ckpt = train_cell(c, data, cells_dir / c.folder, cfg.budget, progress)
                ev = dataclasses.replace(eval_config(cfg.tasks, cfg.budget, s), videos=0)
                per_seed.append(robustness(str(ckpt), ev, cells_dir / c.folder / "robustness", cfg.robustness_level,
                                           progress))  # fmt: skip
            rows[cell.name] = {k: mean_interval([r[k] for r in per_seed])[0] for k in ["clean", *COLUMNS]}
        tables["robustness"] = robustness_table(rows)
        print(f"## robustness (level {cfg.robustness_level})\n\n{tables['robustness']}")
    md = "\n".join(f"## {name}\n\n{t}" for name, t in tables.items())
    (root / "ablations.md").write_text(f"# Ablations (seeds {list(cfg.seeds)}, {cfg.budget.steps} steps)\n\n{md}")
    return tables
