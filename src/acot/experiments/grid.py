"""What a research grid is: models x {scratch, base} x {official recipe, all trainable} x seeds, its cells (one
(model, start, recipe, seed) each; cells that resolve to the same training share a folder, so a grid never trains
the same thing twice) and the key each cell's record is checked against. `grid_run` runs it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Literal

from acot.config import PRESETS, make_config
from acot.experiments.cells import Budget, Cell, eval_config
from acot.sim import metaworld as mw

Init = Literal["scratch", "base"]


Recipe = Literal["official", "trainable", "lora"]
# The LoRA recipe: openpi's low-memory fine-tuning (gemma_2b_lora on the LLM, gemma_300m_lora on the experts, the
# adapted stacks' own weights frozen, no EMA), as `acot train --lora llm,experts` runs it.
LORA_TARGETS = "llm,experts"


@dataclass(frozen=True)
class GridConfig:
    name: str = "finetune"  # the report: OUT/NAME.md and OUT/NAME.json
    out: str = "runs/research"  # cells/, data/, heldout/ and the reports
    models: tuple[str, ...] = ("pi05", "acot_ear", "acot_iar", "acot")
    baseline: str = "pi05"  # every row's paired difference is against this model at the same start and recipe
    inits: tuple[Init, ...] = ("scratch", "base")  # from scratch, or from the pretrained base (--base)
    # official: the LLM frozen for ACoT; trainable: all; lora: LoRA on the LLM and experts (LORA_TARGETS)
    recipes: tuple[Recipe, ...] = ("official", "trainable")
    seeds: tuple[int, ...] = (0, 1, 2)  # training seeds (also the evaluation's policy-noise seed)
    base: str = "runs/base"  # `acot pretrain`'s OUT, a run folder or a step folder
    data: str = ""  # fine-tuning data; "" = OUT/data, collected like the quickstart's (tasks x demos)
    tasks: tuple[str, ...] = mw.DEFAULT_TASKS  # fine-tuning and evaluation tasks
    demos: int = 25  # fine-tuning demonstrations per task (when OUT/data is collected here)
    budget: Budget = Budget(eval_episodes=50, videos=0)  # 50 episodes per task: configurations 0-49 of the split
    heldout: str = ""  # a `collect --split heldout` dataset for the action-error columns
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
                                     ("recipes", self.recipes, ("official", "trainable", "lora"))):  # fmt: skip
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
    lora = LORA_TARGETS if recipe == "lora" else ""
    name = f"{model}-{init}-{'lora' if lora else 'llm_frozen' if frozen else 'llm_trained'}"
    if noise:
        name += "-noise_" + "_".join(f"{x:g}" for x in noise)
    return Cell(name, model, seed, init_from=base if init == "base" else "", freeze_llm=None if lora else frozen,
                ref_noise_std=noise, lora=lora)  # fmt: skip


def cell_key(cfg: GridConfig, cell: Cell, init: str, data_fp: str | None, base_fp: str | None) -> dict:
    """What a cell's numbers depend on, as its record keeps it (the base and data by content, not by path)."""
    from acot.eval.rollout import EPISODE_KEYS

    b, ev = cfg.budget, json.loads(json.dumps(dataclasses.asdict(eval_config(cfg.tasks, cfg.budget, cell.seed))))
    return {"model": cell.model, "init": init, "seed": cell.seed, "freeze_llm": cell.freeze_llm,
            "ref_horizon": cell.ref_horizon, "ref_shift": cell.ref_shift, "pad_steps": cell.pad_steps,
            "ref_noise_std": list(cell.ref_noise_std),
            "budget": {k: getattr(b, k) for k in ("steps", "batch_size", "peak_lr", "warmup_steps")},
            "episodes": {k: ev[k] for k in EPISODE_KEYS}, "data": data_fp,
            "base": base_fp if init == "base" else None} | ({"lora": cell.lora} if cell.lora else {})  # fmt: skip


# The grids, one command each: `acot grid finetune`, `acot grid reference`, `acot grid robustness`.
GRIDS: dict[str, GridConfig] = {
    "finetune": GridConfig(),
    "reference": GridConfig(name="reference", models=("acot", "acot_ref_sample", "acot_ref_noise", "acot_ref_onestep"),
                            baseline="acot", recipes=("official",), heldout_demos=10),
    "robustness": GridConfig(name="robustness", robustness_level=2),
    # LoRA fine-tuning against the official recipe's full fine-tuning, from the base (`acot grid lora --base
    # results/base`): the official rows are the finetune grid's cells, so their records are reused.
    "lora": GridConfig(name="lora", models=("pi05", "acot"), inits=("base",), recipes=("official", "lora")),
}  # fmt: skip
