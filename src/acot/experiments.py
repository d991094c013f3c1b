"""The main job and the paper's ablations, on the default Meta-World benchmark.

    quickstart: collect demonstrations -> stats -> train tiny pi0.5 and tiny ACoT on the same data and budget ->
                evaluate both -> report folder (table, training curves, rollout videos, reference plots)
    ablate:     the structure of the paper's ablation tables, several seeds, means with 95% CIs

Everything is resumable: each stage leaves its result on disk (dataset, checkpoints, results.json) and a rerun
reads finished results back instead of recomputing them, and resumes an interrupted training run.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from acot.eval.report import success_table
from acot.eval.rollout import EvalConfig, evaluate_cached
from acot.eval.stats import mean_interval
from acot.files import read_json, write_json
from acot.sim import metaworld as mw
from acot.training.train import TRAIN_PRESETS, TrainConfig


@dataclass(frozen=True)
class Budget:
    """What every model of a comparison gets: the same data, steps, batch, schedule and evaluation."""

    steps: int = 2000
    batch_size: int = 32
    peak_lr: float = 5e-4
    warmup_steps: int = 100
    eval_episodes: int = 10  # per task
    replan: int = 5
    max_steps: int = 200
    workers: int = 2
    videos: int = 1


@dataclass(frozen=True)
class Cell:
    """One trained-and-evaluated model: a preset (plus reference / padding overrides) and a seed."""

    name: str
    model: str
    seed: int = 0
    ref_horizon: int = 0
    ref_shift: int = 0
    pad_steps: str = "repeat"  # "mask": steps past the episode end are masked out (this project's earlier choice)
    init_from: str = ""  # a pretrained start (`acot pretrain`'s base checkpoint); "" = from scratch
    freeze_llm: bool | None = None  # None = the official recipe of the model (TrainConfig.freeze_llm)
    ref_noise_std: tuple[float, ...] = ()  # acot_ref_noise only: its noise scale instead of the preset's

    @property
    def folder(self) -> str:
        return f"{self.name}_seed{self.seed}"


@dataclass(frozen=True)
class NoiseScaleTrainConfig(TrainConfig):
    """A TrainConfig whose noisy_truth head reference (acot_ref_noise) has another noise scale than the preset's:
    the EAR error measured for the model at hand (`acot action-errors`, last column)."""

    ref_noise_std: tuple[float, ...] = ()

    def model_config(self):
        cfg = super().model_config()
        if cfg.head_reference.mode != "noisy_truth" or not self.ref_noise_std:
            return cfg
        ref = dataclasses.replace(cfg.head_reference, noise_std=tuple(self.ref_noise_std))
        return dataclasses.replace(cfg, head_reference=ref)


def tiny_preset(ref_noise_std: tuple[float, ...] = ()) -> TrainConfig:
    """The `tiny` train preset; with a noise scale, as a NoiseScaleTrainConfig."""
    tiny = TRAIN_PRESETS["tiny"]
    if not ref_noise_std:
        return tiny
    fields = {f.name: getattr(tiny, f.name) for f in dataclasses.fields(tiny)}
    return NoiseScaleTrainConfig(**fields, ref_noise_std=tuple(ref_noise_std))


def ensure_dataset(root: Path, tasks: tuple[str, ...], episodes: int, workers: int, progress: bool) -> Path:
    """Collect (resumable) and compute statistics unless already there."""
    from acot.config import make_config
    from acot.data.dataset import DataConfig, compute_stats, default_stats_path
    from acot.data.transforms import REFERENCE_STATS_KEY, Normalizer
    from acot.sim.collect import CollectConfig, collect

    if not (root / "meta" / "info.json").is_file():
        collect(CollectConfig(out=str(root), tasks=tasks, episodes=episodes, workers=workers), progress=progress)
    stats = default_stats_path(root)
    # Statistics written before the reference had its own are replaced (the dataset itself is unchanged).
    if not stats.is_file() or REFERENCE_STATS_KEY not in Normalizer.load(stats).stats:
        compute_stats(DataConfig(root=str(root)), make_config("acot", "tiny")).save(stats)
    return root


def timed_dataset(root: Path, tasks: tuple[str, ...], episodes: int, workers: int, timing_file: Path,
                  progress: bool) -> tuple[Path, dict]:  # fmt: skip
    """ensure_dataset, recording the wall-clock of the collection that wrote ROOT as TIMING_FILE's "collect_s" (a
    dataset already there adds nothing) -> (dataset root, the timing now in the file)."""
    timing = read_json(timing_file) if timing_file.is_file() else {}
    had = (root / "meta" / "info.json").is_file()
    start = time.perf_counter()
    data = ensure_dataset(root, tasks, episodes, workers, progress)
    if not had:
        timing["collect_s"] = time.perf_counter() - start
        timing_file.parent.mkdir(parents=True, exist_ok=True)
        write_json(timing_file, timing)
    return data, timing


def finished(checkpoint: Path | None, steps: int) -> bool:
    """Whether CHECKPOINT (a run's latest) is the final one of a STEPS-step training."""
    return checkpoint is not None and checkpoint.name == f"step_{steps:06d}"


def train_cell(cell: Cell, data: Path, out: Path, budget: Budget, progress: bool) -> Path:
    """Train (or resume, or skip when finished) -> the final checkpoint."""
    from acot.data.dataset import DataConfig
    from acot.training.checkpoint import latest_checkpoint
    from acot.training.train import train

    run = out / "train"
    last = latest_checkpoint(run)
    if finished(last, budget.steps):
        return last
    cfg = dataclasses.replace(
        tiny_preset(cell.ref_noise_std),
        model=cell.model,
        ref_horizon=cell.ref_horizon,
        ref_shift=cell.ref_shift,
        data=DataConfig(root=str(data), pad_steps=cell.pad_steps),
        out_dir=str(run),
        steps=budget.steps,
        decay_steps=budget.steps,
        batch_size=budget.batch_size,
        peak_lr=budget.peak_lr,
        warmup_steps=min(budget.warmup_steps, budget.steps // 2),
        save_every=max(1, budget.steps // 4),
        log_every=max(1, min(20, budget.steps // 10)),
        seed=cell.seed,
        resume=last is not None,
        init_from=cell.init_from,
        freeze_llm=cell.freeze_llm,
    )
    return Path(train(cfg, progress=progress)["checkpoint"])


def eval_config(tasks: tuple[str, ...], budget: Budget, seed: int, perturb: str = "") -> EvalConfig:
    return EvalConfig(tasks=tasks, episodes=budget.eval_episodes, replan=budget.replan, max_steps=budget.max_steps,
                      workers=budget.workers, perturb=perturb, seed=seed, videos=budget.videos)  # fmt: skip


def timed_train(cell: Cell, data: Path, out: Path, budget: Budget, timing_file: Path,
                progress: bool) -> tuple[Path, dict]:  # fmt: skip
    """train_cell, recording the training wall-clock as TIMING_FILE's "train_s" (a finished training adds nothing)
    -> (final checkpoint, the timing now in the file). The final checkpoint's own record is used: it sums every
    session up to its last checkpoint, so a session stopped mid-way still counts up to there. Checkpoints from
    before that record existed fall back to adding this session's wall-clock to the file's."""
    from acot.training.checkpoint import latest_checkpoint, training_seconds

    timing = read_json(timing_file) if timing_file.is_file() else {}
    last = latest_checkpoint(out / "train")
    start = time.perf_counter()
    ckpt = train_cell(cell, data, out, budget, progress)
    if last != ckpt:  # trained in this session
        recorded = training_seconds(ckpt)
        elapsed = timing.get("train_s", 0.0) + time.perf_counter() - start
        timing["train_s"] = elapsed if recorded is None else recorded
        timing_file.parent.mkdir(parents=True, exist_ok=True)
        write_json(timing_file, timing)
    return ckpt, timing


def timed_cell(cell: Cell, data: Path, out: Path, budget: Budget, ev: EvalConfig,
               progress: bool) -> tuple[Path, dict, dict]:  # fmt: skip
    """Train (or resume) and evaluate (or read back) one cell. OUT/timing.json keeps its measured wall-clock, so a
    rerun reports the run that did the work: "train_s" as in timed_train, "eval_s" of the evaluation that wrote
    OUT/eval/results.json. -> (final checkpoint, the evaluation's results, timing)."""
    timing_file = out / "timing.json"
    ckpt, timing = timed_train(cell, data, out, budget, timing_file, progress)
    had_eval = (out / "eval" / "results.json").is_file()
    start = time.perf_counter()
    results = evaluate_cached(str(ckpt), ev, out / "eval", progress)
    if not had_eval:
        timing["eval_s"] = time.perf_counter() - start
        write_json(timing_file, timing)
    return ckpt, results, timing


def run_cell(cell: Cell, data: Path, root: Path, tasks: tuple[str, ...], budget: Budget, progress: bool) -> dict:
    ev = eval_config(tasks, budget, cell.seed)
    ckpt, results, timing = timed_cell(cell, data, root / cell.folder, budget, ev, progress)
    return {"cell": dataclasses.asdict(cell), "checkpoint": str(ckpt), "summary": results["summary"], "timing": timing}


# ------------------------------------------------------------------------------------------------ quickstart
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


def pct_interval(stat: dict, signed: bool = False) -> str:
    """{"mean", "ci95"} in percent: "51.0 [48.0, 54.0]"; signed (differences): "+1.0 [-2.0, +4.0]"."""
    f = "+.1f" if signed else ".1f"
    lo, hi = stat["ci95"]
    return f"{100 * stat['mean']:{f}} [{100 * lo:{f}}, {100 * hi:{f}}]"


def _llm(row: dict) -> str:
    """A grid report row's LLM, as its tables name it: "frozen" or "trained"."""
    return "frozen" if row["frozen_llm"] else "trained"


def _recipe_table(numbers: dict) -> tuple[list[str], list[tuple[dict, float | None]]]:
    """The recipe section's table rows and its winners (row, cost per model in minutes) from the grid's numbers.
    A base row's cost adds the base's pretraining, the report's base_min; a report without it (its grid ran where
    the base's budget.json was not) leaves that cost unknown (None) rather than borrowing another base's."""
    lines = ["| model | start | LLM | overall (%) [95% CI] | vs baseline, paired [95% CI] | cost per model (min) |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    winners, seen = [], set()
    base_min = numbers.get("base_min")
    for row in numbers["rows"]:
        same = (row["model"], row["init"], row["frozen_llm"])
        if same in seen:  # one training listed under both recipes (pi0.5 trains its LLM in each)
            continue
        seen.add(same)
        cost = float(row["train_min"]) + float(row["eval_min"])
        shown = f"{cost:.0f}"
        if row["init"] == "base":
            cost = None if base_min is None else cost + float(base_min)
            shown = f"{shown} + base (not recorded)" if cost is None else f"{cost:.0f} (base {float(base_min):.0f})"
        versus = row.get("vs_baseline")
        lines.append(f"| {row['model']} | {row['init']} | {_llm(row)} | "
                     f"{pct_interval(row['overall'])} | {pct_interval(versus, signed=True) if versus else '-'} | "
                     f"{shown} |")  # fmt: skip
        if versus and versus["ci95"][0] > 0:
            winners.append((row, cost))
    return lines, winners


def recipe_section(research: list[Path], budget_min: float, run_min: float) -> list[str]:
    """The report's answer to "which recipe wins, and at what cost": every row of each of `acot grid`'s reports
    found in RESEARCH, with its paired difference to the baseline and its wall-clock (a base row adds the
    base's measured pretraining, the report's base_min), and the verdict over all of them; without any, where to
    get them. An unreadable report is named and left out; the files stay as they are."""
    head = ["## Which recipe wins", "",
            f"This run trains both models from scratch: that recipe fits the quickstart's {budget_min:.0f}-minute "
            f"budget on 2 cores (this run: {run_min:.0f} min)."]  # fmt: skip
    found = [path for path in research if path.is_file()]
    if not found:
        names = ", ".join(str(path) for path in research) or "none given"
        return [*head[:-1], head[-1] + f" The other recipes (the pretrained base of `acot pretrain`, the official "
                f"frozen-LLM fine-tuning, everything trainable) are compared by `acot grid finetune`; its reports "
                f"({names}) were not found, so this report cannot say whether one of them wins.", ""]  # fmt: skip
    # Each winner (model, start, LLM, paired difference, cost) and the reports that show it: a training found in
    # several reports with the same numbers (a row the module and the recipe grids share) is named once.
    lines, winners = head, {}
    for path in found:
        try:
            numbers = read_json(path)
            table, won = _recipe_table(numbers)
        except (ValueError, KeyError, TypeError, IndexError) as exc:  # the report still comes
            reason = (
                str(exc) if type(exc) is ValueError else f"a missing or malformed field ({type(exc).__name__}: {exc})"
            )
            warnings.warn(f"the report's recipe section leaves out {path}: {reason}", stacklevel=2)
            lines += ["", f"The numbers of the grid's report ({path}) could not be read: {reason}. Rerun the grid "
                      "that wrote them: it reads its finished cells back and writes them again."]  # fmt: skip
            continue
        lines += ["", f"The grid's report {path} (seeds {numbers.get('seeds', [])}, {numbers.get('configs')} "
                  "paired episode configurations) compares the recipes on the same data, steps and episodes:", "",
                  *table]  # fmt: skip
        for row, cost in won:
            key = (row["model"], row["init"], _llm(row), pct_interval(row["vs_baseline"], signed=True), cost)
            winners.setdefault(key, []).append(path.name)
    lines.append("")
    if not winners:
        lines.append("**No ACoT recipe beats the baseline** at the same start and recipe: every paired interval "
                     "includes zero or lies below it.")  # fmt: skip
    for (model, init, llm, diff, cost), names in winners.items():
        if cost is None:
            price = ("at a cost this report cannot give: it does not record the base's pretraining (rerun its grid "
                     "with the base's budget.json beside the base)")  # fmt: skip
        else:
            price = (f"at {cost:.0f} min per model, which {'fits' if cost <= budget_min else 'does not fit'} the "
                     f"{budget_min:.0f}-minute budget")  # fmt: skip
        lines.append(f"**{model} from {init}, LLM {llm}** ({', '.join(names)}) beats the baseline: paired "
                     f"difference {diff} points, {price}.")  # fmt: skip
    return [*lines, ""]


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


def comparison_table(results: dict[str, dict], tasks: tuple[str, ...]) -> str:
    """One row per model: success per task and overall (rate and Wilson 95% CI), latency."""
    head = ["model", *tasks, "overall", "latency (median)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results.items():
        s = r["summary"]
        cells = []
        for block in [*(s["tasks"][t] for t in tasks), s["overall"]]:
            lo, hi = block["ci95"]
            cells.append(f"{100 * block['success_rate']:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}]")
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {s['overall']['latency_ms_median']:.1f} ms |")
    return "\n".join(lines) + "\n"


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


# ------------------------------------------------------------------------------------------------ ablations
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
    # The official model against this project's earlier choices on the same budget: residual pre-norm AGP with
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


def seed_table(rows: dict[str, list[dict]], tasks: tuple[str, ...]) -> str:
    """rows: name -> per-seed summaries. Mean success over seeds with a Student-t 95% interval (clipped to
    [0, 100]), per task and overall."""
    head = ["", *tasks, "overall", "seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, summaries in rows.items():
        cells = []
        for key in [*tasks, None]:
            rates = [s["overall"] if key is None else s["tasks"][key] for s in summaries]
            m, lo, hi = mean_interval([r["success_rate"] for r in rates])
            lo, hi = max(lo, 0.0), min(hi, 1.0)  # a rate's interval, clipped to what a rate can be
            cells.append(f"{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]" if len(rates) > 1 else f"{100 * m:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {len(summaries)} |")
    return "\n".join(lines) + "\n"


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
