"""The pretrained base: scripted demonstrations of the MT50 tasks outside the evaluation set (MT10 and the
quickstart's tasks are held out) -> tiny pi0.5 trained on them -> an ordinary checkpoint that `--init-from` takes
(for ACoT models the EAR and the head both start from its action expert, IAR and AGP fresh, exactly as from a real
pi0.5). Its measured wall-clock goes to budget.json beside it.
"""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acot.config import PRESETS, make_config
from acot.experiments.cells import Budget, Cell, timed_dataset, timed_train
from acot.files import read_json, write_json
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
    from acot.checkpoints import EXPORTED, latest_checkpoint

    path = Path(path)
    if (path / "train_state.json").is_file() or all((path / f).is_file() for f in EXPORTED):
        return path
    for run in (path, path / "train"):
        last = latest_checkpoint(run) if run.is_dir() else None
        if last is not None:
            return last
    raise FileNotFoundError(f"no base checkpoint in {path}: run `acot pretrain --out {path}` first (or pass --base)")
