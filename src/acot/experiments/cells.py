"""One cell of a comparison: a preset trained on the given data with a fixed budget, then evaluated.

Every model of a comparison gets the same `Budget` (data, steps, batch, schedule, evaluation episodes). Each stage
leaves its result on disk and a rerun reads it back, or resumes an interrupted training.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

from acot.config import ModelConfig, with_lora
from acot.eval.rollout import EvalConfig, evaluate_cached
from acot.files import read_json, write_json
from acot.training.train import override, recipe_model, train_preset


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
    pad_steps: str = "repeat"  # "mask": steps past the episode end are masked out of the loss
    init_from: str = ""  # a pretrained start (`acot pretrain`'s base checkpoint); "" = from scratch
    freeze_llm: bool | None = None  # None = the official recipe of the model (recipe_model)
    # acot_ref_noise only (the noisy_truth head reference): its noise scale instead of the preset's, e.g. the EAR
    # error measured for the model at hand (`acot action-errors`, last column)
    ref_noise_std: tuple[float, ...] = ()
    lora: str = ""  # LoRA targets (acot.config.with_lora: "llm", "experts", "llm,experts"), trained without EMA

    @property
    def folder(self) -> str:
        return f"{self.name}_seed{self.seed}"

    def model_config(self) -> ModelConfig:
        """The model this cell trains: its preset at the tiny size as the official recipe trains it
        (recipe_model), with the cell's reference, freezing and noise-scale changes."""
        cfg = recipe_model(self.model, "tiny")
        changes = {f"reference.{k}": v for k, v in (("horizon", self.ref_horizon), ("shift", self.ref_shift)) if v}
        if self.freeze_llm is not None:
            changes["freeze_llm"] = self.freeze_llm
        if self.ref_noise_std and cfg.head_reference.mode == "noisy_truth":
            changes["head_reference.noise_std"] = tuple(self.ref_noise_std)
        cfg = override(cfg, changes)
        return with_lora(cfg, self.lora) if self.lora else cfg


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
    from acot.checkpoints import latest_checkpoint
    from acot.data.dataset import DataConfig
    from acot.training.train import train

    run = out / "train"
    last = latest_checkpoint(run)
    if finished(last, budget.steps):
        return last
    cfg = dataclasses.replace(
        train_preset("tiny", cell.model),
        model=cell.model_config(),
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
        ema_decay=0.0 if cell.lora else train_preset("tiny").ema_decay,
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
    from acot.checkpoints import latest_checkpoint, training_seconds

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
