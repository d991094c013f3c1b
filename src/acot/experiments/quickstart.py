"""The main job on the default Meta-World benchmark: collect demonstrations -> stats -> train tiny pi0.5 and tiny
ACoT on the same data and budget -> evaluate both -> a report folder (table, training curves, rollout videos, the
recipe section read from the grids' reports). Resumable stage by stage.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from acot.eval.report import success_table
from acot.experiments.cells import Budget, Cell, run_cell, timed_dataset
from acot.experiments.tables import comparison_table, recipe_section
from acot.sim import metaworld as mw


@dataclass(frozen=True)
class QuickstartConfig:
    out: str = "runs/quickstart"
    tasks: tuple[str, ...] = mw.DEFAULT_TASKS
    demos: int = 25  # scripted demonstrations per task
    models: tuple[str, ...] = ("pi05", "acot")  # the baseline first
    budget: Budget = Budget()
    seed: int = 0
    # `acot grid`'s reports (NAME.json), for the report's recipe section: a grid run here, and the reports
    # committed with the project's records (rebuilt from them by README's commands); those not found are skipped.
    # Only three-seed reports: a one-seed report would name wins (acot from scratch at seed 0) that three do not.
    research: tuple[str, ...] = ("runs/research/finetune.json", "results/research/reports/finetune_scratch.json",
                                 "results/research/reports/finetune_base_seeds012.json",
                                 "results/research/reports/reference_base_vs_pi05_seeds012.json",
                                 "results/research/reports/reference_noise_base_vs_pi05_seeds012.json",
                                 "results/research/reports/module_base.json",
                                 "results/research/reports/module_scratch.json",
                                 "results/research/reports/module_scratch_trainable.json",
                                 "results/research/reports/module_base_trainable.json")  # fmt: skip
    budget_min: float = 60.0  # the quickstart's wall-clock budget on 2 cores


def plot_curves(runs: dict[str, Path], path: Path) -> None:
    """Training loss against step for every run (and the EAR's reference loss where there is one)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, metrics in runs.items():
        rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
        steps = [r["step"] for r in rows]
        ax.plot(steps, [r["loss_head"] for r in rows], label=f"{name}: head loss")
        if any(r["loss_ref"] for r in rows):
            ax.plot(steps, [r["loss_ref"] for r in rows], ls="--", label=f"{name}: EAR reference loss")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def quickstart(cfg: QuickstartConfig, progress: bool = True) -> dict:
    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    data, timing = timed_dataset(root / "data", cfg.tasks, cfg.demos, cfg.budget.workers, root / "timing.json",
                                 progress)  # fmt: skip
    results = {}
    for model in cfg.models:
        results[model] = run_cell(Cell(model, model, cfg.seed), data, root, cfg.tasks, cfg.budget, progress)
        print(success_table(results[model]["summary"], title=model))
    curves = root / "training_curves.png"
    plot_curves({m: root / Cell(m, m, cfg.seed).folder / "train" / "metrics.jsonl" for m in cfg.models}, curves)
    # The stages' wall-clock as measured by the runs that did them (a rerun of a finished quickstart reads it back).
    timing["total_s"] = timing.get("collect_s", 0.0) + sum(r["timing"].get("train_s", 0.0) + r["timing"].get(
        "eval_s", 0.0) for r in results.values())  # fmt: skip
    table = comparison_table(results, cfg.tasks)
    lines = [
        "# Quickstart: tiny pi0.5 vs tiny ACoT-VLA on Meta-World", "",
        f"Tasks {', '.join(cfg.tasks)}; {cfg.demos} scripted demonstrations per task; each model trained "
        f"{cfg.budget.steps} steps at batch {cfg.budget.batch_size} from scratch on the same data; "
        f"{cfg.budget.eval_episodes} evaluation episodes per task on configurations unseen in training, "
        f"replanning every {cfg.budget.replan} steps. Success rates with Wilson 95% intervals.", "",
        table, "![training curves](training_curves.png)", "",
        "| stage | wall-clock |", "|---|---|", f"| collect + stats | {timing.get('collect_s', float('nan')):.0f} s |",
        *(f"| {m}: train / eval | {r['timing']['train_s']:.0f} s / {r['timing']['eval_s']:.0f} s |"
          for m, r in results.items()),
        f"| total (the stages' sum) | {timing['total_s']:.0f} s |", "",
        *(f"- {m}: [evaluation report]({Cell(m, m, cfg.seed).folder}/eval/report.md)" for m in cfg.models), "",
        *recipe_section([Path(p) for p in cfg.research], cfg.budget_min, timing["total_s"] / 60),
    ]  # fmt: skip
    (root / "report.md").write_text("\n".join(lines) + "\n")
    (root / "results.json").write_text(json.dumps({"results": results, "timing": timing}, indent=2))
    print(table)
    print(f"report: {root / 'report.md'} ({timing['total_s'] / 60:.1f} min)")
    return {"results": results, "timing": timing, "table": table}
