"""The comparisons' markdown tables and their statistics: success per model, paired differences, effects.

Pure functions of finished results (no training or evaluation here), so a report rebuilds from records.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from acot.eval.stats import holm, mcnemar_exact, mean_interval, paired_bootstrap, paired_over_seeds
from acot.experiments.grid import frozen_llm, grid_cell
from acot.files import read_json

if TYPE_CHECKING:
    from acot.experiments.grid import GridConfig


def pct_interval(stat: dict, signed: bool = False) -> str:
    """{"mean", "ci95"} in percent: "51.0 [48.0, 54.0]"; signed (differences): "+1.0 [-2.0, +4.0]"."""
    f = "+.1f" if signed else ".1f"
    lo, hi = stat["ci95"]
    return f"{100 * stat['mean']:{f}} [{100 * lo:{f}}, {100 * hi:{f}}]"


def row_llm(row: dict) -> str:
    """A grid report row's LLM, as its tables name it: "frozen" or "trained"."""
    return "frozen" if row["frozen_llm"] else "trained"


def seeds_interval(stat: dict) -> str:
    """A seed-level paired difference (`paired_over_seeds`) in points with its p: "+1.0 [-2.0, +4.0], p 0.31"."""
    p = stat.get("p")
    return f"{pct_interval(stat, signed=True)}, p {'-' if p is None else f'{p:.2g}'}"


def _recipe_table(numbers: dict) -> tuple[list[str], list[tuple[dict, float | None]]]:
    """The recipe section's table rows and its candidate winners (row, cost per model in minutes) from the grid's
    numbers: the rows with a seed-level difference to the baseline. A base row's cost adds the base's pretraining,
    the report's base_min; a report without it (its grid ran where the base's budget.json was not) leaves that cost
    unknown (None) rather than borrowing another base's."""
    lines = ["| model | start | LLM | overall (%) [95% CI] | vs baseline, paired [95% CI] | vs baseline over seeds "
             "[95% CI], p | cost per model (min) |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    candidates, seen = [], set()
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
        if versus and "vs_baseline_seeds" not in row:
            raise ValueError(f"row {row['model']} ({row['init']}) has no seed-level statistics: the report was "
                             "written by an older `acot grid`; rebuild it from its records")  # fmt: skip
        seeds = row.get("vs_baseline_seeds")
        lines.append(f"| {row['model']} | {row['init']} | {row_llm(row)} | {pct_interval(row['overall'])} | "
                     f"{pct_interval(versus, signed=True) if versus else '-'} | "
                     f"{seeds_interval(seeds) if seeds else '-'} | {shown} |")  # fmt: skip
        if seeds and seeds.get("p") is not None:
            candidates.append((row, cost))
    return lines, candidates


def recipe_section(research: list[Path], budget_min: float, run_min: float) -> list[str]:
    """The report's answer to "which recipe wins, and at what cost": every row of each of `acot grid`'s reports
    found in RESEARCH, with its paired differences to the baseline (per episode, and over seeds) and its wall-clock
    (a base row adds the base's measured pretraining, the report's base_min), and the verdict over all of them: a
    row wins when its seed-level paired difference is above zero with a Holm-adjusted p below 0.05 across every
    comparison the section makes (the seed is the unit: a lucky seed is not evidence). Without any report, where
    to get them. An unreadable report is named and left out; the files stay as they are."""
    head = ["## Which recipe wins", "",
            f"This run trains both models from scratch: that recipe fits the quickstart's {budget_min:.0f}-minute "
            f"budget on 2 cores (this run: {run_min:.0f} min)."]  # fmt: skip
    found = [path for path in research if path.is_file()]
    if not found:
        names = ", ".join(str(path) for path in research) or "none given"
        return [*head[:-1], head[-1] + f" The other recipes (the pretrained base of `acot pretrain`, the official "
                f"frozen-LLM fine-tuning, everything trainable) are compared by `acot grid finetune`; its reports "
                f"({names}) were not found, so this report cannot say whether one of them wins.", ""]  # fmt: skip
    # Each comparison (model, start, LLM, seed-level difference, cost) and the reports that show it: a training
    # found in several reports with the same numbers (a row the module and the recipe grids share) counts once.
    lines, compared = head, {}
    for path in found:
        try:
            numbers = read_json(path)
            table, candidates = _recipe_table(numbers)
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
        for row, cost in candidates:
            seeds = row["vs_baseline_seeds"]
            key = (row["model"], row["init"], row_llm(row), pct_interval(seeds, signed=True), seeds["p"], cost)
            compared.setdefault(key, []).append(path.name)
    keys = list(compared)
    adjusted = holm([key[4] for key in keys])
    winners = [(key, p) for key, p in zip(keys, adjusted, strict=True) if p < 0.05 and key[3].startswith("+")
               and not key[3].startswith("+0.0 ")]  # fmt: skip
    lines += ["", f"Verdict over the {len(keys)} seed-level comparisons above, Holm-adjusted:"]
    if not winners:
        lines.append("**No ACoT recipe beats the baseline** at the same start and recipe: no seed-level paired "
                     "difference is above zero with an adjusted p below 0.05.")  # fmt: skip
    for (model, init, llm, diff, _, cost), p in winners:
        if cost is None:
            price = ("at a cost this report cannot give: it does not record the base's pretraining (rerun its grid "
                     "with the base's budget.json beside the base)")  # fmt: skip
        else:
            price = (f"at {cost:.0f} min per model, which {'fits' if cost <= budget_min else 'does not fit'} the "
                     f"{budget_min:.0f}-minute budget")  # fmt: skip
        names = compared[(model, init, llm, diff, _, cost)]
        lines.append(f"**{model} from {init}, LLM {llm}** ({', '.join(names)}) beats the baseline: paired over "
                     f"seeds {diff} points (Holm-adjusted p {p:.2g}), {price}.")  # fmt: skip
    return [*lines, ""]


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


def _matrix(results: list[dict], configs: list[tuple[str, int]]) -> np.ndarray:
    """Per-seed results -> "s n" outcomes in the order of CONFIGS."""
    return np.array([[float(r["outcomes"][c]) for c in configs] for r in results])


def _p(p: float | None) -> str:
    return "-" if p is None else f"{p:.3g}"


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def rms_text(rms: list[float]) -> str:
    """The EAR reference's RMS per action dim as the tables print it, "-" where there is none."""
    return " ".join(f"{x:.3f}" for x in rms) or "-"


def llm_label(model: str, recipe: str) -> str:
    return "LoRA" if recipe == "lora" else "frozen" if frozen_llm(model, recipe) else "trained"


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
            which = llm_label(model, recipe) if label == "LLM" else init
            text.append(
                f"| {model} | {which} | {pct_interval(stat, signed=True)} | {mc['a_only']} / "
                f"{mc['b_only']} | {mc['p']:.3g} |"
            )
    return [*text, ""]


def lora_effect(cfg: GridConfig, results: dict, mats: dict, boot: dict, numbers: dict) -> list[str]:
    """LoRA minus the official recipe's fine-tuning per model and start: paired by configuration and seed (pooled)
    and over seeds (Holm across the table), with each row's training samples/s (the budget's samples over the
    measured training wall-clock) and the estimated peak memory of its training step at the cells' size."""
    from acot.training.memory import MemorySetting, estimate_memory

    pairs = [((model, init, "lora"), (model, init, "official")) for model, init, recipe in mats
             if recipe == "lora" and (model, init, "official") in mats]  # fmt: skip
    if not pairs:
        return []
    samples = cfg.budget.steps * cfg.budget.batch_size

    def cost(row) -> tuple[float, float]:
        model, init, recipe = row
        cell = grid_cell(cfg, model, init, recipe, cfg.seeds[0])
        setting = MemorySetting("cell", "a grid cell's training step", batch=cfg.budget.batch_size,
                                ema=not cell.lora, autocast=False)  # fmt: skip
        peak = estimate_memory(model, setting, "tiny", model=cell.model_config()).total() / 2**20
        return samples / (60 * _mean_timing(results[row], "train_s")), peak

    rows = []
    for a, b in pairs:
        seeds = paired_over_seeds(mats[a].mean(axis=1).tolist(), mats[b].mean(axis=1).tolist())
        (rate_a, peak_a), (rate_b, peak_b) = cost(a), cost(b)
        rows.append({"model": a[0], "init": a[1], "versus": list(b), "difference": paired_bootstrap(mats[a], mats[b],
                     **boot), "mcnemar": mcnemar_exact(mats[a], mats[b]), "seeds": seeds,
                     "samples_per_s": [rate_a, rate_b], "peak_mib": [peak_a, peak_b]})  # fmt: skip
    for row, adjusted in zip(rows, holm([r["seeds"]["p"] for r in rows]), strict=True):
        row["seeds"]["p_holm"] = adjusted
    numbers["lora_effect"] = rows
    text = ["### LoRA's effect: LoRA minus the official recipe's fine-tuning, paired (%)", "",
            "| model | start | LoRA - official [95% CI] | only LoRA / only official | McNemar p | over seeds [95% CI] "
            "| p (seeds) | Holm p (seeds) | samples/s, LoRA / official | est. peak MiB, LoRA / official |",
            "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        mc, s = r["mcnemar"], r["seeds"]
        text.append(f"| {r['model']} | {r['init']} | {pct_interval(r['difference'], signed=True)} | {mc['a_only']} / "
                    f"{mc['b_only']} | {mc['p']:.3g} | {pct_interval(s, signed=True)} | {_p(s['p'])} | "
                    f"{_p(s['p_holm'])} | {r['samples_per_s'][0]:.1f} / {r['samples_per_s'][1]:.1f} | "
                    f"{r['peak_mib'][0]:.0f} / {r['peak_mib'][1]:.0f} |")  # fmt: skip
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
            "only this / only baseline", "McNemar p", f"vs {cfg.baseline} over seeds [95% CI]", "p (seeds)",
            "Holm p (seeds)", "train / eval (min)"]  # fmt: skip
    text = [f"## {cfg.name}: success (%) over seeds {list(cfg.seeds)} and {len(configs)} episode configurations", "",
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    trainings: dict[str, tuple[str, str, str]] = {}  # the cell's name says what was trained: its first row lists it
    for row in mats:
        trainings.setdefault(grid_cell(cfg, *row, cfg.seeds[0]).name, row)
    listed = set(trainings.values())
    drafts = []
    for (model, init, recipe), m in mats.items():
        runs = results[(model, init, recipe)]
        per_task = [float(m[:, [t == task for t in tasks_of]].mean()) for task in cfg.tasks]
        row = {"model": model, "init": init, "recipe": recipe, "frozen_llm": frozen_llm(model, recipe),
               "per_task": dict(zip(cfg.tasks, per_task, strict=True)), "overall": paired_bootstrap(m, **boot),
               "per_seed": m.mean(axis=1).tolist(), "train_min": _mean_timing(runs, "train_s"),
               "eval_min": _mean_timing(runs, "eval_s")}  # fmt: skip
        cells = [model, init, llm_label(model, recipe), *map(pct, per_task), pct_interval(row["overall"])]
        baseline = mats.get((cfg.baseline, init, recipe))
        if model != cfg.baseline and baseline is not None:
            row["vs_baseline"], row["mcnemar"] = paired_bootstrap(m, baseline, **boot), mcnemar_exact(m, baseline)
            row["vs_baseline_seeds"] = paired_over_seeds(m.mean(axis=1).tolist(), baseline.mean(axis=1).tolist())
            mc = row["mcnemar"]
            diff = pct_interval(row["vs_baseline"], signed=True)
            cells += [diff, f"{mc['a_only']} / {mc['b_only']}", f"{mc['p']:.3g}"]
        else:
            cells += ["-", "-", "-"]
        numbers["rows"].append(row)
        drafts.append(((model, init, recipe), cells, row))
    # Holm across this report's seed-level comparisons against the baseline (one per listed training).
    family = [(i, d[2]["vs_baseline_seeds"]["p"]) for i, d in enumerate(drafts) if d[0] in listed
              and "vs_baseline_seeds" in d[2]]  # fmt: skip
    for (i, _), adjusted in zip(family, holm([p for _, p in family]), strict=True):
        drafts[i][2]["vs_baseline_seeds"]["p_holm"] = adjusted
    for key, cells, row in drafts:
        seeds = row.get("vs_baseline_seeds")
        if seeds is None:
            cells += ["-", "-", "-"]
        else:
            cells += [pct_interval(seeds, signed=True), _p(seeds["p"]), _p(seeds.get("p_holm"))]
        cells.append(f"{row['train_min']:.1f} / {row['eval_min']:.1f}")
        if key in listed:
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
    text += lora_effect(cfg, results, mats, boot, numbers)
    measured = {row: runs for row, runs in results.items() if all("action_errors" in r for r in runs)}
    if measured:
        text += ["### action errors (normalized MSE in each model's own normalization, mean over seeds; "
                 "frames: the fingerprint of the data they were read from)", "",
                 "| model | start | LLM | head | head, true reference | EAR reference | EAR reference RMS per dim "
                 "| frames |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for (model, init, recipe), runs in measured.items():
            errs = [r["action_errors"]["errors"] for r in runs]
            frames = " ".join(sorted({str(r["action_errors"].get("heldout", "-")) for r in runs}))
            keys = [k for k in ("head", "head_true_ref", "reference") if all(k in e for e in errs)]
            mean = {k: float(np.mean([e[k] for e in errs])) for k in keys}
            rms = np.mean([e["reference_rms"] for e in errs], axis=0).tolist() if "reference" in mean else []
            numbers.setdefault("action_errors", []).append({"model": model, "init": init, "recipe": recipe, **mean,
                                                            "reference_rms": rms, "frames": frames})  # fmt: skip
            cells = [f"{mean[k]:.4f}" if k in mean else "-" for k in ("head", "head_true_ref", "reference")]
            cells += [rms_text(rms), frames]
            if (model, init, recipe) in listed:
                text.append(f"| {model} | {init} | {llm_label(model, recipe)} | " + " | ".join(cells) + " |")
        text.append("")
    return "\n".join(text), numbers
