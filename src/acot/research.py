"""The paper's recipe at small scale, and past it (issue 16), on the default Meta-World benchmark.

    pretrain:  scripted demonstrations of the MT50 tasks outside the evaluation set (MT10 and the quickstart's
               tasks are held out) -> tiny pi0.5 trained on them -> an ordinary checkpoint, the "base" that
               `--init-from` takes (for ACoT models the EAR and the head both start from its action expert,
               IAR and AGP fresh, exactly as from a real pi0.5)
    grid:      models x {scratch, base} x {official recipe, all trainable} x seeds, fine-tuned on the same data
               and budget and evaluated on the same episode configurations; each row's success with a two-way
               bootstrap interval (seeds and configurations) and its paired difference against a baseline;
               optionally the held-out action errors (`acot action-errors`) and the robustness table

Resumable like the quickstart: the datasets, checkpoints and per-cell results stay on disk, a rerun reads finished
cells back and resumes an interrupted training. A cell is one (model, start, recipe, seed); cells that resolve to
the same training (pi0.5's official recipe trains the LLM, so "official" and "trainable" are one run) share a
folder, so a grid never trains the same thing twice.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from acot.config import PRESETS, make_config
from acot.eval.stats import mcnemar_exact, mean_interval, paired_bootstrap
from acot.experiments import (
    Budget,
    Cell,
    ensure_dataset,
    eval_config,
    finished,
    pct_interval,
    timed_cell,
    timed_dataset,
    timed_train,
    train_cell,
)
from acot.files import write_json
from acot.sim import metaworld as mw

# Evaluation tasks never seen in pretraining: the quickstart's and the MT10 set (sim/metaworld.py).
HELD_OUT = tuple(dict.fromkeys((*mw.DEFAULT_TASKS, *mw.MT10)))


def pretrain_tasks() -> tuple[str, ...]:
    """Every Meta-World v3 (MT50) task with a scripted expert, except the held-out evaluation tasks."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    def has_expert(task: str) -> bool:
        try:
            mw.expert_for(task)
        except ValueError:
            return False
        return True

    return tuple(t for t in ALL_V3_ENVIRONMENTS if t not in HELD_OUT and has_expert(t))


# ------------------------------------------------------------------------------------------------ pretrain
@dataclass(frozen=True)
class PretrainConfig:
    out: str = "runs/base"
    tasks: tuple[str, ...] = ()  # () = pretrain_tasks(): the 40 MT50 tasks outside MT10
    demos: int = 10  # scripted demonstrations per task
    model: str = "pi05"
    steps: int = 8000  # ~90 min at the measured 47.7 samples/s (batch 32, 2 cores); collection ~6 min (README)
    batch_size: int = 32
    peak_lr: float = 5e-4
    warmup_steps: int = 200
    workers: int = 2  # collection processes
    seed: int = 0

    def __post_init__(self) -> None:
        held = [t for t in self.tasks if t in HELD_OUT]
        if held:
            raise ValueError(f"pretraining tasks {held} are evaluation tasks (MT10 / quickstart): the base must "
                             "never see them")  # fmt: skip
        if self.demos <= 0 or self.steps <= 0 or self.batch_size <= 0:
            raise ValueError("demos, steps and batch_size must be positive")
        if self.model not in PRESETS:
            raise ValueError(f"unknown model preset {self.model!r}; known presets: {', '.join(PRESETS)}")


def _metrics_rate(metrics: Path) -> float:
    """Median training throughput (samples/s) over the logged rows of a run (the first row includes start-up)."""
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()] if metrics.is_file() else []
    rates = [r["samples_per_s"] for r in rows[1:] or rows]
    return float(np.median(rates)) if rates else float("nan")


def pretrain(cfg: PretrainConfig, progress: bool = True) -> dict:
    """Collect (resumable) -> train (resumable) -> OUT/train/step_N, the base checkpoint; OUT/budget.json holds
    the measured wall-clock of each stage (summed over the sessions that ran it) and the throughputs."""
    from acot.data.lerobot import LeRobotDataset
    from acot.models import ACoTPolicy
    from acot.models.weights import load_pretrained

    root = Path(cfg.out)
    root.mkdir(parents=True, exist_ok=True)
    budget_file = root / "budget.json"
    tasks = cfg.tasks or pretrain_tasks()
    data, timing = timed_dataset(root / "data", tasks, cfg.demos, cfg.workers, budget_file, progress)
    frames = len(LeRobotDataset(data))
    timing |= {"tasks": list(tasks), "demos_per_task": cfg.demos, "frames": frames}
    if timing.get("collect_s"):
        timing["collect_frames_per_s"] = frames / timing["collect_s"]
    write_json(budget_file, timing)  # now: an interrupted training must not lose it
    budget = Budget(steps=cfg.steps, batch_size=cfg.batch_size, peak_lr=cfg.peak_lr, warmup_steps=cfg.warmup_steps)
    ckpt, timing = timed_train(Cell("base", cfg.model, cfg.seed), data, root, budget, budget_file, progress)
    timing |= {"steps": cfg.steps, "batch_size": cfg.batch_size, "checkpoint": str(ckpt),
               "train_samples_per_s": _metrics_rate(root / "train" / "metrics.jsonl")}  # fmt: skip
    write_json(budget_file, timing)
    # What --init-from does with it for ACoT: the EAR and the head from its action expert, IAR and AGP fresh.
    report = load_pretrained(ACoTPolicy(make_config("acot", "tiny")), ckpt)
    (root / "acot_init_report.txt").write_text(report.summary() + "\n")
    print(f"base checkpoint: {ckpt} ({frames} frames of {len(tasks)} tasks); fine-tune with --init-from {ckpt}")
    print(report.summary().splitlines()[0])
    return timing


def resolve_base(path: str | Path) -> Path:
    """A step folder, a run folder (its latest step) or `acot pretrain`'s OUT (OUT/train's latest step)."""
    from acot.training.checkpoint import latest_checkpoint

    path = Path(path)
    if (path / "train_state.json").is_file():
        return path
    for run in (path, path / "train"):
        last = latest_checkpoint(run) if run.is_dir() else None
        if last is not None:
            return last
    raise FileNotFoundError(f"no base checkpoint in {path}: run `acot pretrain --out {path}` first (or pass --base)")


# ------------------------------------------------------------------------------------------------ grid
Init = Literal["scratch", "base"]
Recipe = Literal["official", "trainable"]


@dataclass(frozen=True)
class GridConfig:
    name: str = "finetune"  # the report: OUT/NAME.md and OUT/NAME.json
    out: str = "runs/research"  # cells/, data/, heldout/ and the reports
    models: tuple[str, ...] = ("pi05", "acot_ear", "acot_iar", "acot")
    baseline: str = "pi05"  # every row's paired difference is against this model at the same start and recipe
    inits: tuple[Init, ...] = ("scratch", "base")  # from scratch, or from the pretrained base (--base)
    recipes: tuple[Recipe, ...] = ("official", "trainable")  # official: the LLM frozen for ACoT; trainable: all
    seeds: tuple[int, ...] = (0, 1, 2)  # training seeds (also the evaluation's policy-noise seed)
    base: str = "runs/base"  # `acot pretrain`'s OUT, a run folder or a step folder
    data: str = ""  # fine-tuning data; "" = OUT/data, collected like the quickstart's (tasks x demos)
    tasks: tuple[str, ...] = mw.DEFAULT_TASKS  # fine-tuning and evaluation tasks
    demos: int = 25  # fine-tuning demonstrations per task (when OUT/data is collected here)
    budget: Budget = Budget(eval_episodes=50, videos=0)  # 50 episodes per task: configurations 0-49 of the split
    heldout: str = ""  # a `collect --split eval` dataset for the action-error columns
    heldout_demos: int = 0  # without --heldout: > 0 collects OUT/heldout with that many demos per task
    heldout_frames: int = 256  # frames of the held-out data per action-error measurement
    ref_noise_std: tuple[float, ...] = ()  # acot_ref_noise's noise scale; () = the preset's
    robustness_level: int = 0  # > 0: the seven-dimension table for the best baseline row and the best ACoT row
    robustness_episodes: int = 10  # per task and dimension
    resamples: int = 10_000  # bootstrap replicates
    plan: bool = False  # list the cells and what is finished; run nothing

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in PRESETS]
        if unknown:
            raise ValueError(f"unknown model presets {unknown}; known presets: {', '.join(PRESETS)}")
        if self.baseline not in self.models:
            raise ValueError(f"baseline {self.baseline!r} must be one of the models {list(self.models)}")
        for name, value, choices in (("inits", self.inits, ("scratch", "base")),
                                     ("recipes", self.recipes, ("official", "trainable"))):  # fmt: skip
            if not value or set(value) - set(choices):
                raise ValueError(f"{name} {list(value)}: choose from {list(choices)}")
        if not self.seeds:
            raise ValueError("at least one seed")
        if self.robustness_level not in (0, 1, 2, 3):
            raise ValueError(f"robustness_level {self.robustness_level}: 0 (none) or a level 1-3")

    def rows(self) -> list[tuple[str, str, str]]:
        """(model, init, recipe) in report order: grouped by start and recipe, the baseline first."""
        models = [self.baseline, *(m for m in self.models if m != self.baseline)]
        return [(m, i, r) for i in self.inits for r in self.recipes for m in models]


def frozen_llm(model: str, recipe: str) -> bool:
    """The official recipe freezes the LLM for ACoT models (every official acot_* preset) and trains it for
    pi0.5 (openpi); "trainable" trains everything."""
    return recipe == "official" and make_config(model, "tiny").uses_agp


def grid_cell(cfg: GridConfig, model: str, init: str, recipe: str, seed: int, base: str = "") -> Cell:
    """The cell of a row at a seed. Its name says what was trained, so equal trainings share a folder."""
    frozen = frozen_llm(model, recipe)
    noise = cfg.ref_noise_std if make_config(model, "tiny").head_reference.mode == "noisy_truth" else ()
    name = f"{model}-{init}-{'llm_frozen' if frozen else 'llm_trained'}"
    if noise:
        name += "-noise_" + "_".join(f"{x:g}" for x in noise)
    return Cell(name, model, seed, init_from=base if init == "base" else "", freeze_llm=frozen, ref_noise_std=noise)


def run_grid_cell(cell: Cell, data: Path, out: Path, cfg: GridConfig, heldout: Path | None, progress: bool) -> dict:
    """Train, evaluate and (with HELDOUT) measure one cell; -> {"outcomes": {(task, episode): success}, ...}."""
    from acot.eval.offline import action_errors

    ckpt, evaluation, timing = timed_cell(cell, data, out, cfg.budget, eval_config(cfg.tasks, cfg.budget, cell.seed),
                                          progress)  # fmt: skip
    episodes = evaluation["episodes"]
    result = {"cell": cell.folder, "checkpoint": str(ckpt), "timing": timing,
              "outcomes": {(e["task"], e["episode"]): bool(e["success"]) for e in episodes}}  # fmt: skip
    if heldout is not None:
        file = out / "action_errors.json"
        key = {"heldout": str(heldout), "frames": cfg.heldout_frames}
        saved = json.loads(file.read_text()) if file.is_file() else {}
        if {k: saved.get(k) for k in key} != key:
            saved = key | {"errors": action_errors(ckpt, heldout, cfg.heldout_frames, per_dim=True)}
            file.write_text(json.dumps(saved, indent=2))
        result["action_errors"] = saved["errors"]
    return result


def _matrix(results: list[dict], configs: list[tuple[str, int]]) -> np.ndarray:
    """Per-seed results -> "s n" outcomes in the order of CONFIGS."""
    return np.array([[float(r["outcomes"][c]) for c in configs] for r in results])


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _llm(model: str, recipe: str) -> str:
    return "frozen" if frozen_llm(model, recipe) else "trained"


def _mean_timing(runs: list[dict], key: str) -> float:
    return float(np.mean([r["timing"].get(key, np.nan) for r in runs])) / 60


def grid_tables(cfg: GridConfig, results: dict[tuple[str, str, str], list[dict]]) -> tuple[str, dict]:
    """The report (markdown) and its numbers: one row per (model, start, recipe) with per-task success (mean over
    seeds), overall success with its two-way bootstrap interval, the paired difference against the baseline at
    the same start and recipe, the discordant pairs and McNemar's exact p, and wall-clock; then the effect of the
    base per model and recipe; then the held-out action errors when measured."""
    configs = sorted(next(iter(results.values()))[0]["outcomes"])
    tasks_of = [task for task, _ in configs]
    boot = dict(strata=tasks_of, resamples=cfg.resamples)
    mats = {row: _matrix(runs, configs) for row, runs in results.items()}
    numbers: dict = {"rows": [], "base_effect": [], "configs": len(configs), "seeds": list(cfg.seeds)}
    head = ["model", "start", "LLM", *cfg.tasks, "overall [95% CI]", f"vs {cfg.baseline} [95% CI]",
            "only this / only baseline", "McNemar p", "train / eval (min)"]  # fmt: skip
    text = [f"## {cfg.name}: success (%) over seeds {list(cfg.seeds)} and {len(configs)} episode configurations", "",
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    for (model, init, recipe), m in mats.items():
        runs = results[(model, init, recipe)]
        per_task = [float(m[:, [t == task for t in tasks_of]].mean()) for task in cfg.tasks]
        row = {"model": model, "init": init, "recipe": recipe, "frozen_llm": frozen_llm(model, recipe),
               "per_task": dict(zip(cfg.tasks, per_task, strict=True)), "overall": paired_bootstrap(m, **boot),
               "train_min": _mean_timing(runs, "train_s"), "eval_min": _mean_timing(runs, "eval_s")}  # fmt: skip
        cells = [model, init, _llm(model, recipe), *map(_pct, per_task), pct_interval(row["overall"])]
        baseline = mats.get((cfg.baseline, init, recipe))
        if model != cfg.baseline and baseline is not None:
            row["vs_baseline"], row["mcnemar"] = paired_bootstrap(m, baseline, **boot), mcnemar_exact(m, baseline)
            mc = row["mcnemar"]
            diff = pct_interval(row["vs_baseline"], signed=True)
            cells += [diff, f"{mc['a_only']} / {mc['b_only']}", f"{mc['p']:.3g}"]
        else:
            cells += ["-", "-", "-"]
        cells.append(f"{row['train_min']:.1f} / {row['eval_min']:.1f}")
        numbers["rows"].append(row)
        text.append("| " + " | ".join(cells) + " |")
    text.append("")
    pairs = [(model, recipe) for model, init, recipe in mats if init == "base" and (model, "scratch", recipe) in mats]
    if pairs:
        text += ["### the base's effect: base minus scratch, paired (%)", "",
                 "| model | LLM | base - scratch [95% CI] |", "|---|---|---|"]  # fmt: skip
        for model, recipe in pairs:
            stat = paired_bootstrap(mats[(model, "base", recipe)], mats[(model, "scratch", recipe)], **boot)
            numbers["base_effect"].append({"model": model, "recipe": recipe, "difference": stat})
            text.append(f"| {model} | {_llm(model, recipe)} | {pct_interval(stat, signed=True)} |")
        text.append("")
    measured = {row: runs for row, runs in results.items() if all("action_errors" in r for r in runs)}
    if measured:
        text += ["### held-out action errors (normalized MSE in each model's own normalization, mean over seeds)", "",
                 "| model | start | LLM | head | head, true reference | EAR reference | EAR reference RMS per dim |",
                 "|---|---|---|---|---|---|---|"]  # fmt: skip
        for (model, init, recipe), runs in measured.items():
            errs = [r["action_errors"] for r in runs]
            keys = [k for k in ("head", "head_true_ref", "reference") if all(k in e for e in errs)]
            mean = {k: float(np.mean([e[k] for e in errs])) for k in keys}
            rms = np.mean([e["reference_rms"] for e in errs], axis=0).tolist() if "reference" in mean else []
            numbers.setdefault("action_errors", []).append({"model": model, "init": init, "recipe": recipe, **mean,
                                                            "reference_rms": rms})  # fmt: skip
            cells = [f"{mean[k]:.4f}" if k in mean else "-" for k in ("head", "head_true_ref", "reference")]
            cells.append(" ".join(f"{x:.3f}" for x in rms) or "-")
            text.append(f"| {model} | {init} | {_llm(model, recipe)} | " + " | ".join(cells) + " |")
        text.append("")
    return "\n".join(text), numbers


def _robustness_rows(cfg: GridConfig, numbers: dict, data: Path, cells_dir: Path, base: str, progress: bool) -> str:
    """The seven-dimension table for the best baseline row and the best ACoT row (by overall success)."""
    from acot.eval.robustness import COLUMNS, robustness, robustness_table

    rows = numbers["rows"]
    picks = [max((r for r in rows if r["model"] == cfg.baseline), key=lambda r: r["overall"]["mean"], default=None),
             max((r for r in rows if make_config(r["model"], "tiny").uses_agp), key=lambda r: r["overall"]["mean"],
                 default=None)]  # fmt: skip
    table = {}
    for pick in filter(None, picks):
        per_seed = []
        for seed in cfg.seeds:
            cell = grid_cell(cfg, pick["model"], pick["init"], pick["recipe"], seed, base)
            ckpt = train_cell(cell, data, cells_dir / cell.folder, cfg.budget, progress)
            ev = dataclasses.replace(eval_config(cfg.tasks, cfg.budget, seed), episodes=cfg.robustness_episodes,
                                     videos=0)  # fmt: skip
            out = cells_dir / cell.folder / f"robustness_level{cfg.robustness_level}"
            per_seed.append(robustness(str(ckpt), ev, out, cfg.robustness_level, progress))
        name = f"{pick['model']} ({pick['init']}, LLM {_llm(pick['model'], pick['recipe'])})"
        table[name] = {k: mean_interval([r[k] for r in per_seed])[0] for k in ["clean", *COLUMNS]}
    return (f"### robustness (level {cfg.robustness_level}, {cfg.robustness_episodes} episodes per task, mean over "
            f"seeds {list(cfg.seeds)}; rows chosen by overall success above)\n\n{robustness_table(table)}")  # fmt: skip


def grid(cfg: GridConfig, progress: bool = True) -> dict:
    """Run (or resume) every cell, then write OUT/NAME.md and OUT/NAME.json; -> {"table", "numbers"}."""
    from acot.sim.collect import CollectConfig, collect
    from acot.training.checkpoint import latest_checkpoint

    root = Path(cfg.out)
    cells_dir = root / "cells"
    order = [(row, seed) for seed in cfg.seeds for row in cfg.rows()]  # seed by seed: early seeds complete first
    if cfg.plan:
        try:
            base = str(resolve_base(cfg.base)) if "base" in cfg.inits else ""
        except FileNotFoundError as exc:
            base = ""
            print(f"note: {exc}")
        seen = {}
        for (model, init, recipe), seed in order:
            cell = grid_cell(cfg, model, init, recipe, seed, base)
            out = cells_dir / cell.folder
            last = latest_checkpoint(out / "train")
            seen[cell.folder] = (finished(last, cfg.budget.steps), (out / "eval" / "results.json").is_file())
        lines = [f"{name:60s} trained={t} evaluated={e}" for name, (t, e) in seen.items()]
        todo = sum(not t for t, _ in seen.values()), sum(not e for _, e in seen.values())
        print("\n".join(lines) + f"\n{len(seen)} cells; to train {todo[0]}, to evaluate {todo[1]}")
        return {"cells": seen}
    base = str(resolve_base(cfg.base)) if "base" in cfg.inits else ""
    data = Path(cfg.data) if cfg.data else ensure_dataset(root / "data", cfg.tasks, cfg.demos, cfg.budget.workers,
                                                          progress)  # fmt: skip
    heldout = Path(cfg.heldout) if cfg.heldout else None
    if heldout is None and cfg.heldout_demos > 0:
        heldout = root / "heldout"
        if not (heldout / "meta" / "info.json").is_file():
            collect(CollectConfig(out=str(heldout), tasks=cfg.tasks, episodes=cfg.heldout_demos,
                                  workers=cfg.budget.workers, split="eval"), progress=progress)  # fmt: skip
    results: dict[tuple[str, str, str], list[dict]] = {row: [] for row in cfg.rows()}
    done: dict[str, dict] = {}
    for row, seed in order:
        cell = grid_cell(cfg, *row, seed, base)
        if cell.folder not in done:
            done[cell.folder] = run_grid_cell(cell, data, cells_dir / cell.folder, cfg, heldout, progress)
        results[row].append(done[cell.folder])
    table, numbers = grid_tables(cfg, results)
    if cfg.robustness_level:
        table += "\n" + _robustness_rows(cfg, numbers, data, cells_dir, base, progress)
    budget = cfg.budget
    header = (f"# {cfg.name}\n\nFine-tuning data {data} ({', '.join(cfg.tasks)}); {budget.steps} steps at batch "
              f"{budget.batch_size} per cell; base {base or '-'}; {budget.eval_episodes} evaluation episodes per task "
              f"(the same configurations of the evaluation split for every model, paired by seed and "
              f"configuration). Intervals: 95% two-way bootstrap over seeds and configurations (configurations "
              f"resampled within their task, {cfg.resamples} replicates); McNemar's p pools the pairs of all "
              f"seeds.\n\n")  # fmt: skip
    (root / f"{cfg.name}.md").write_text(header + table)
    (root / f"{cfg.name}.json").write_text(json.dumps(numbers, indent=2, default=float))
    print(table)
    print(f"report: {root / (cfg.name + '.md')}")
    return {"table": table, "numbers": numbers}


# The tables, one command each: `acot grid finetune`, `acot grid reference`, `acot grid robustness`.
GRIDS: dict[str, GridConfig] = {
    "finetune": GridConfig(),
    "reference": GridConfig(name="reference", models=("acot", "acot_ref_sample", "acot_ref_noise", "acot_ref_onestep"),
                            baseline="acot", recipes=("official",), heldout_demos=10),
    "robustness": GridConfig(name="robustness", robustness_level=2),
}  # fmt: skip
