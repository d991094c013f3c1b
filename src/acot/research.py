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
import shutil
import warnings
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
)
from acot.files import read_json, write_json
from acot.records import (
    RecordError,
    agreed_fingerprints,
    base_fingerprint,
    check_key,
    data_fingerprint,
    read_record,
    record_path,
    record_result,
    write_record,
)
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
    from acot.data.reader import LeRobotDataset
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
    # The base without its training state (EMA weights, config, statistics; 14 MB at the tiny size): what to keep
    # past this machine. --base and --init-from take it as they take the checkpoint, with the same fingerprint.
    export_base(ckpt, root / "export")
    print(f"base checkpoint: {ckpt} ({frames} frames of {len(tasks)} tasks); fine-tune with --init-from {ckpt}")
    print(f"to keep it: {root / 'export'} (its EMA weights; --base and --init-from take it like the checkpoint)")
    print(report.summary().splitlines()[0])
    return timing


def export_base(ckpt: Path, out: Path) -> Path:
    """OUT: CKPT exported, unless it already is; an export of another step (a base trained on with more steps) is
    replaced, the new one written beside it first."""
    from acot.training.export import export_policy

    if out.exists():
        source = read_json(out / "config.json").get("exported_from") if (out / "config.json").is_file() else None
        if not isinstance(source, dict) or not source.get("checkpoint"):
            raise FileExistsError(f"{out} exists and is not an export of a base checkpoint; move it away")
        if source["checkpoint"] == str(ckpt):
            return out
    fresh = out.with_name(out.name + ".new")
    if fresh.exists():  # left by a run stopped between the export and the swap: a complete export, of some step
        shutil.rmtree(fresh)
    export_policy(ckpt, fresh)
    if out.exists():
        shutil.rmtree(out)
    fresh.rename(out)
    return out


def base_minutes(base: Path) -> float | None:
    """The base's measured pretraining in minutes (collection + training), from the budget.json of `acot
    pretrain`'s OUT: BASE itself (OUT or a committed copy of it), or above it (OUT/export, OUT/train/step_N); None
    where there is none."""
    for folder in (base, base.parent, base.parent.parent):
        budget = folder / "budget.json"
        if not budget.is_file():
            continue
        try:  # read_json's errors name the file; the numbers' do not
            spent = read_json(budget)
            try:
                return (float(spent.get("collect_s", 0.0)) + float(spent.get("train_s", 0.0))) / 60
            except (ValueError, TypeError) as exc:
                raise ValueError(f"{budget}: collect_s and train_s must be numbers of seconds ({exc})") from None
        except ValueError as exc:  # the report still comes, its base cost unknown
            warnings.warn(f"the base's cost is left out of the report: {exc}", stacklevel=2)
            return None
    return None


def resolve_base(path: str | Path) -> Path:
    """A step folder, an exported policy (`acot export`: the base's EMA weights, the form to keep or commit), a run
    folder (its latest step) or `acot pretrain`'s OUT (OUT/train's latest step)."""
    from acot.training.checkpoint import EXPORTED, latest_checkpoint

    path = Path(path)
    if (path / "train_state.json").is_file() or all((path / f).is_file() for f in EXPORTED):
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
    records: str = ""  # one JSON record per cell, read instead of rerunning it; "" = OUT/records
    ref_noise_std: tuple[float, ...] = ()  # acot_ref_noise's noise scale; () = the preset's
    robustness_level: int = 0  # > 0: the seven-dimension table for the best baseline row and the best ACoT row
    robustness_episodes: int = 10  # per task and dimension
    resamples: int = 10_000  # bootstrap replicates
    plan: bool = False  # list the cells and what is finished; run nothing
    reports: str = ""  # where NAME.md and NAME.json are written; "" = OUT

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


def cell_key(cfg: GridConfig, cell: Cell, init: str, data_fp: str | None, base_fp: str | None) -> dict:
    """What a cell's numbers depend on, as its record keeps it (the base and data by content, not by path)."""
    from acot.eval.rollout import EPISODE_KEYS

    b, ev = cfg.budget, json.loads(json.dumps(dataclasses.asdict(eval_config(cfg.tasks, cfg.budget, cell.seed))))
    return {"model": cell.model, "init": init, "seed": cell.seed, "freeze_llm": cell.freeze_llm,
            "ref_horizon": cell.ref_horizon, "ref_shift": cell.ref_shift, "pad_steps": cell.pad_steps,
            "ref_noise_std": list(cell.ref_noise_std),
            "budget": {k: getattr(b, k) for k in ("steps", "batch_size", "peak_lr", "warmup_steps")},
            "episodes": {k: ev[k] for k in EPISODE_KEYS}, "data": data_fp,
            "base": base_fp if init == "base" else None}  # fmt: skip


def run_grid_cell(cell: Cell, data: Path, out: Path, cfg: GridConfig, heldout: tuple[Path, str] | None,
                  progress: bool) -> dict:  # fmt: skip
    """Train, evaluate and (with HELDOUT, its path and fingerprint) measure one cell; -> {"outcomes": {(task,
    episode): success}, "timing", "action_errors"?}."""
    ckpt, evaluation, timing = timed_cell(cell, data, out, cfg.budget, eval_config(cfg.tasks, cfg.budget, cell.seed),
                                          progress)  # fmt: skip
    episodes = evaluation["episodes"]
    result = {"cell": cell.folder, "checkpoint": str(ckpt), "timing": timing,
              "outcomes": {(e["task"], e["episode"]): bool(e["success"]) for e in episodes}}  # fmt: skip
    if heldout is not None:
        result["action_errors"] = measured_errors(ckpt, out, cfg, heldout)
    return result


def measured_errors(ckpt: Path, out: Path, cfg: GridConfig, heldout: tuple[Path, str]) -> dict:
    """The held-out action errors of CKPT, kept in OUT/action_errors.json -> {"heldout": fingerprint, "frames",
    "errors"}."""
    from acot.eval.offline import action_errors

    file = out / "action_errors.json"
    key = {"heldout": str(heldout[0]), "frames": cfg.heldout_frames}
    saved = json.loads(file.read_text()) if file.is_file() else {}
    if {k: saved.get(k) for k in key} != key:
        saved = key | {"errors": action_errors(ckpt, heldout[0], cfg.heldout_frames, per_dim=True)}
        file.write_text(json.dumps(saved, indent=2))
    return {"heldout": heldout[1], "frames": cfg.heldout_frames, "errors": saved["errors"]}


def _matrix(results: list[dict], configs: list[tuple[str, int]]) -> np.ndarray:
    """Per-seed results -> "s n" outcomes in the order of CONFIGS."""
    return np.array([[float(r["outcomes"][c]) for c in configs] for r in results])


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _llm(model: str, recipe: str) -> str:
    return "frozen" if frozen_llm(model, recipe) else "trained"


def _mean_timing(runs: list[dict], key: str) -> float:
    return float(np.mean([r["timing"].get(key, np.nan) for r in runs])) / 60


def _effect_table(
    title: str, what: str, label: str, pairs: list, mats: dict, boot: dict, listed: set, out: list
) -> list[str]:
    """Markdown lines of one row per (a, b) pair of rows of one model, a minus b paired by configuration and seed,
    with the discordant pairs and McNemar's exact p; LABEL is the column telling the pairs apart ("LLM": the
    recipe, "start": the start). Each pair's numbers are appended to OUT. No pairs: no lines."""
    if not pairs:
        return []
    only = " / ".join(f"only {side}" for side in what.split(" - "))
    text = [f"### {title}, paired (%)", "", f"| model | {label} | {what} [95% CI] | {only} | McNemar p |",
            "|---|---|---|---|---|"]  # fmt: skip
    for a, b in pairs:
        (model, init, recipe), mc = a, mcnemar_exact(mats[a], mats[b])
        stat = paired_bootstrap(mats[a], mats[b], **boot)
        out.append({"model": model, "init": init, "recipe": recipe, "versus": list(b), "difference": stat,
                    "mcnemar": mc})  # fmt: skip
        if a in listed:
            which = _llm(model, recipe) if label == "LLM" else init
            text.append(
                f"| {model} | {which} | {pct_interval(stat, signed=True)} | {mc['a_only']} / "
                f"{mc['b_only']} | {mc['p']:.3g} |"
            )
    return [*text, ""]


def grid_tables(cfg: GridConfig, results: dict[tuple[str, str, str], list[dict]]) -> tuple[str, dict]:
    """The report (markdown) and its numbers: one row per (model, start, recipe) with per-task success (mean over
    seeds), overall success with its two-way bootstrap interval, the paired difference against the baseline at
    the same start and recipe, the discordant pairs and McNemar's exact p, and wall-clock; then the effect of the
    base per model and recipe, and of the recipe (all trainable minus LLM frozen) per ACoT model and start; then
    the held-out action errors when measured. A training listed under two recipes (pi0.5 trains its LLM in each)
    is one line of each table; the numbers keep a row per recipe."""
    configs = sorted(next(iter(results.values()))[0]["outcomes"])
    tasks_of = [task for task, _ in configs]
    boot = dict(strata=tasks_of, resamples=cfg.resamples)
    mats = {row: _matrix(runs, configs) for row, runs in results.items()}
    numbers: dict = {"rows": [], "configs": len(configs), "seeds": list(cfg.seeds)}
    head = ["model", "start", "LLM", *cfg.tasks, "overall [95% CI]", f"vs {cfg.baseline} [95% CI]",
            "only this / only baseline", "McNemar p", "train / eval (min)"]  # fmt: skip
    text = [f"## {cfg.name}: success (%) over seeds {list(cfg.seeds)} and {len(configs)} episode configurations", "",
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    trainings: dict[str, tuple[str, str, str]] = {}  # the cell's name says what was trained: its first row lists it
    for row in mats:
        trainings.setdefault(grid_cell(cfg, *row, cfg.seeds[0]).name, row)
    listed = set(trainings.values())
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
        if (model, init, recipe) in listed:
            text.append("| " + " | ".join(cells) + " |")
    text.append("")
    pairs = [((model, "base", recipe), (model, "scratch", recipe)) for model, init, recipe in mats
             if init == "base" and (model, "scratch", recipe) in mats]  # fmt: skip
    text += _effect_table("the base's effect: base minus scratch", "base - scratch", "LLM", pairs, mats, boot,
                          listed, numbers.setdefault("base_effect", []))  # fmt: skip
    # Only where the recipes are two trainings: ACoT models, whose official recipe freezes the LLM.
    pairs = [
        ((model, init, "trainable"), (model, init, "official"))
        for model, init, recipe in mats
        if recipe == "trainable" and frozen_llm(model, "official") and (model, init, "official") in mats
    ]
    text += _effect_table("the recipe's effect: everything trainable minus the official recipe (LLM frozen)",
                          "trainable - official", "start", pairs, mats, boot, listed,
                          numbers.setdefault("recipe_effect", []))  # fmt: skip
    measured = {row: runs for row, runs in results.items() if all("action_errors" in r for r in runs)}
    if measured:
        text += ["### held-out action errors (normalized MSE in each model's own normalization, mean over seeds)", "",
                 "| model | start | LLM | head | head, true reference | EAR reference | EAR reference RMS per dim |",
                 "|---|---|---|---|---|---|---|"]  # fmt: skip
        for (model, init, recipe), runs in measured.items():
            errs = [r["action_errors"]["errors"] for r in runs]
            keys = [k for k in ("head", "head_true_ref", "reference") if all(k in e for e in errs)]
            mean = {k: float(np.mean([e[k] for e in errs])) for k in keys}
            rms = np.mean([e["reference_rms"] for e in errs], axis=0).tolist() if "reference" in mean else []
            numbers.setdefault("action_errors", []).append({"model": model, "init": init, "recipe": recipe, **mean,
                                                            "reference_rms": rms})  # fmt: skip
            cells = [f"{mean[k]:.4f}" if k in mean else "-" for k in ("head", "head_true_ref", "reference")]
            cells.append(" ".join(f"{x:.3f}" for x in rms) or "-")
            if (model, init, recipe) in listed:
                text.append(f"| {model} | {init} | {_llm(model, recipe)} | " + " | ".join(cells) + " |")
        text.append("")
    return "\n".join(text), numbers


def _robustness_rows(cfg: GridConfig, numbers: dict, cells: _Cells) -> str:
    """The seven-dimension table for the best baseline row and the best ACoT row (by overall success); each seed's
    rates are kept in its cell's record."""
    from acot.eval.robustness import COLUMNS, robustness, robustness_table

    rows = numbers["rows"]
    picks = [max((r for r in rows if r["model"] == cfg.baseline), key=lambda r: r["overall"]["mean"], default=None),
             max((r for r in rows if make_config(r["model"], "tiny").uses_agp), key=lambda r: r["overall"]["mean"],
                 default=None)]  # fmt: skip
    name = f"level{cfg.robustness_level}_episodes{cfg.robustness_episodes}"
    table = {}
    for pick in filter(None, picks):
        per_seed = []
        for seed in cfg.seeds:
            row = (pick["model"], pick["init"], pick["recipe"])
            folder = grid_cell(cfg, *row, seed).folder
            record = cells.records[folder]
            if name not in record.get("robustness", {}):
                ckpt = cells.checkpoint(folder, f"its robustness rates ({name})")
                ev = dataclasses.replace(eval_config(cfg.tasks, cfg.budget, seed), episodes=cfg.robustness_episodes,
                                         videos=0)  # fmt: skip
                out = cells.dir / folder / f"robustness_level{cfg.robustness_level}"
                rates = robustness(str(ckpt), ev, out, cfg.robustness_level, cells.progress)
                record = cells.update(folder, "robustness", record.get("robustness", {}) | {name: rates})
            per_seed.append(record["robustness"][name])
        label = f"{pick['model']} ({pick['init']}, LLM {_llm(pick['model'], pick['recipe'])})"
        table[label] = {k: mean_interval([r[k] for r in per_seed])[0] for k in ["clean", *COLUMNS]}
    return (f"### robustness (level {cfg.robustness_level}, {cfg.robustness_episodes} episodes per task, mean over "
            f"seeds {list(cfg.seeds)}; rows chosen by overall success above)\n\n{robustness_table(table)}")  # fmt: skip


class _Cells:
    """A grid's cells and their records. The fine-tuning data, the base and the held-out data are looked for when a
    record is checked and made (collected, for the data) only when a cell must run, so a report whose cells are
    all recorded rebuilds without them."""

    def __init__(self, cfg: GridConfig, progress: bool):
        self.cfg, self.progress = cfg, progress
        self.root = Path(cfg.out)
        self.dir = self.root / "cells"
        self.records_dir = Path(cfg.records) if cfg.records else self.root / "records"
        self.data_dir = Path(cfg.data) if cfg.data else self.root / "data"
        self.heldout_dir = Path(cfg.heldout) if cfg.heldout else self.root / "heldout"
        self.wants_heldout = bool(cfg.heldout) or cfg.heldout_demos > 0
        if self.records_dir.exists() and not self.records_dir.is_dir():
            raise RecordError(f"--records {self.records_dir} is a file, not a folder of cell records")
        if cfg.reports and Path(cfg.reports).exists() and not Path(cfg.reports).is_dir():
            raise ValueError(f"--reports {cfg.reports} is a file, not a folder for the reports")
        self.records: dict[str, dict] = {}
        self._data: Path | None = None
        self._base: Path | None = None
        self._digests: dict[Path, str] = {}  # each dataset or base is hashed once per run

    def fingerprint(self, path: Path, base: bool = False) -> str:
        if path not in self._digests:
            self._digests[path] = base_fingerprint(path) if base else data_fingerprint(path)
        return self._digests[path]

    def fingerprints(self) -> tuple[str | None, str | None]:
        """(data, base) fingerprints of what is on this machine; None for what is not."""
        data = self.fingerprint(self.data_dir) if (self.data_dir / "meta" / "info.json").is_file() else None
        base = None
        if "base" in self.cfg.inits:
            try:
                base = self.fingerprint(resolve_base(self.cfg.base), base=True)
            except FileNotFoundError:
                pass
        return data, base

    def heldout_fingerprint(self) -> str | None:
        return self.fingerprint(self.heldout_dir) if (self.heldout_dir / "meta" / "info.json").is_file() else None

    def data(self) -> Path:
        if self._data is None:
            if self.cfg.data:
                self._data = self.data_dir
            else:
                self._data = ensure_dataset(self.data_dir, self.cfg.tasks, self.cfg.demos, self.cfg.budget.workers,
                                            self.progress)  # fmt: skip
        return self._data

    def base(self) -> str:
        if self._base is None:
            self._base = resolve_base(self.cfg.base)
        return str(self._base)

    def heldout(self) -> tuple[Path, str]:
        from acot.sim.collect import CollectConfig, collect

        if not self.cfg.heldout and not (self.heldout_dir / "meta" / "info.json").is_file():
            collect(CollectConfig(out=str(self.heldout_dir), tasks=self.cfg.tasks, episodes=self.cfg.heldout_demos,
                                  workers=self.cfg.budget.workers, split="eval"), progress=self.progress)  # fmt: skip
        return self.heldout_dir, self.fingerprint(self.heldout_dir)

    def cell(self, row: tuple[str, str, str], seed: int) -> Cell:
        return grid_cell(self.cfg, *row, seed, self.base() if row[1] == "base" else "")

    def checkpoint(self, folder: str, what: str) -> Path:
        """The finished checkpoint of a recorded cell, needed to measure WHAT; a record without one is an error
        (training again would measure another model than the one recorded)."""
        from acot.training.checkpoint import latest_checkpoint

        last = latest_checkpoint(self.dir / folder / "train")
        if not finished(last, self.cfg.budget.steps):
            raise RecordError(f"{record_path(self.records_dir, folder)} lacks {what}, and the cell's "
                              f"checkpoint is not in {self.dir / folder}: move the record away to train the "
                              "cell again")  # fmt: skip
        return last

    def update(self, folder: str, name: str, value: dict) -> dict:
        record = self.records[folder] | {name: value}
        write_json(record_path(self.records_dir, folder), record)
        self.records[folder] = record
        return record

    def run(self, order: list[tuple[tuple[str, str, str], int]]) -> dict[str, dict]:
        """Every cell's result, from its record or by running it (then recorded) -> {cell folder: result}."""
        data_fp, base_fp = self.fingerprints()
        heldout_fp = self.heldout_fingerprint() if self.wants_heldout else None
        keys, todo = {}, []
        for row, seed in order:
            folder = grid_cell(self.cfg, *row, seed).folder
            if folder in keys:
                continue
            keys[folder] = (row, seed)
            path = record_path(self.records_dir, folder)
            record = read_record(path)
            if record is None:
                todo.append(folder)
                continue
            check_key(path, record, cell_key(self.cfg, grid_cell(self.cfg, *row, seed), row[1], data_fp, base_fp))
            self.records[folder] = record
        agreed = agreed_fingerprints(self.records)
        for folder in todo:
            row, seed = keys[folder]
            cell = self.cell(row, seed)
            data = self.data()
            key = cell_key(self.cfg, cell, row[1], self.fingerprint(data),
                           self.fingerprint(Path(cell.init_from), base=True) if cell.init_from else None)  # fmt: skip
            for name in ("data", "base"):
                if agreed[name] is not None and key[name] is not None and key[name] != agreed[name]:
                    raise RecordError(f"the {name} here ({key[name]}) is not the {name} of the records in "
                                      f"{self.records_dir} ({agreed[name]}): one report needs one {name}; write this "
                                      "run's records to another folder (--records)")  # fmt: skip
            heldout = self.heldout() if self.wants_heldout else None
            result = run_grid_cell(cell, data, self.dir / folder, self.cfg, heldout, self.progress)
            self.records[folder] = write_record(record_path(self.records_dir, folder), key, result)
        if self.wants_heldout:
            for folder in keys:
                errors = self.records[folder].get("action_errors", {})
                # Without the held-out data here, a recorded measurement stands (checked for agreement below).
                if errors.get("frames") == self.cfg.heldout_frames and heldout_fp in (None, errors.get("heldout")):
                    continue
                what = f"action errors on {self.heldout_dir} ({self.cfg.heldout_frames} frames)"
                ckpt = self.checkpoint(folder, what)
                self.update(folder, "action_errors", measured_errors(ckpt, self.dir / folder, self.cfg, self.heldout()))
            fps = {r["action_errors"].get("heldout") for r in self.records.values()}
            if len(fps) > 1:
                raise RecordError(f"the records in {self.records_dir} measured action errors on different held-out "
                                  f"data ({sorted(fps)}); one report needs one")  # fmt: skip
        return {folder: record_result(self.records[folder]) for folder in keys}


def grid(cfg: GridConfig, progress: bool = True) -> dict:
    """Run (or resume, or read from records) every cell, then write OUT/NAME.md and OUT/NAME.json; -> {"table",
    "numbers"}."""
    from acot.training.checkpoint import latest_checkpoint

    cells = _Cells(cfg, progress)
    order = [(row, seed) for seed in cfg.seeds for row in cfg.rows()]  # seed by seed: early seeds complete first
    if cfg.plan:
        seen = {}
        for row, seed in order:
            folder = grid_cell(cfg, *row, seed).folder
            last = latest_checkpoint(cells.dir / folder / "train")
            seen[folder] = (finished(last, cfg.budget.steps), (cells.dir / folder / "eval" / "results.json").is_file(),
                            record_path(cells.records_dir, folder).is_file())  # fmt: skip
        lines = [f"{name:60s} trained={t} evaluated={e} recorded={r}" for name, (t, e, r) in seen.items()]
        todo = sum(not r for *_, r in seen.values())
        print("\n".join(lines) + f"\n{len(seen)} cells; to run {todo} (the others are recorded in "
              f"{cells.records_dir})")  # fmt: skip
        return {"cells": seen}
    done = cells.run(order)
    results = {row: [done[grid_cell(cfg, *row, seed).folder] for seed in cfg.seeds] for row in cfg.rows()}
    table, numbers = grid_tables(cfg, results)
    if cfg.robustness_level:
        table += "\n" + _robustness_rows(cfg, numbers, cells)
    budget = cfg.budget
    data_fp, base_fp = (agreed_fingerprints(cells.records)[k] for k in ("data", "base"))
    header = (f"# {cfg.name}\n\nFine-tuning data {cells.data_dir} ({', '.join(cfg.tasks)}; fingerprint {data_fp}); "
              f"{budget.steps} steps at batch {budget.batch_size} per cell; base {cfg.base if base_fp else '-'} "
              f"(fingerprint {base_fp or '-'}); {budget.eval_episodes} evaluation episodes per task (the same "
              f"configurations of the evaluation split for every model, paired by seed and configuration). "
              f"Intervals: 95% two-way bootstrap over seeds and configurations (configurations resampled within "
              f"their task, {cfg.resamples} replicates); McNemar's p pools the pairs of all seeds. Each cell's "
              f"numbers are in its record, {cells.records_dir}/CELL.json.\n\n")  # fmt: skip
    # A base row's cost includes the base's pretraining (the quickstart's recipe section reads it from here).
    numbers["base_min"] = base_minutes(Path(cfg.base)) if base_fp else None
    reports = Path(cfg.reports) if cfg.reports else cells.root
    reports.mkdir(parents=True, exist_ok=True)
    (reports / f"{cfg.name}.md").write_text(header + table)
    (reports / f"{cfg.name}.json").write_text(json.dumps(numbers, indent=2, default=float))
    print(table)
    print(f"report: {reports / (cfg.name + '.md')}")
    return {"table": table, "numbers": numbers}


# The tables, one command each: `acot grid finetune`, `acot grid reference`, `acot grid robustness`.
GRIDS: dict[str, GridConfig] = {
    "finetune": GridConfig(),
    "reference": GridConfig(name="reference", models=("acot", "acot_ref_sample", "acot_ref_noise", "acot_ref_onestep"),
                            baseline="acot", recipes=("official",), heldout_demos=10),
    "robustness": GridConfig(name="robustness", robustness_level=2),
}  # fmt: skip
