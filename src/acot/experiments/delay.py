"""`acot grid delay`: Meta-World success and action jumps when inference takes d control steps, for synchronous
execution, naive asynchronous switching and guided real-time chunking (acot.eval.execution), per model and seed.

The cells are the research grid's (`grid_cell(..., "scratch", "official", seed)`: pi05 and acot from scratch with
the official recipe, trained by `train_cell` into OUT/cells/CELL/train), so an OUT where `acot grid` or another
process trained them is picked up as it is. Conditions: every delay x mode; naive at delay 0 is left out (it is
sync: the same requests from the same frames, each chunk from its step 0); rtc at delay 0 stays (its chunk start is
still guided toward the old chunk's remainder); a model with an EAR runs rtc once per reference option
(RTCConfig.reference). Sync at delay 0 is the grid's own evaluation (OUT/cells/CELL/eval); the other conditions
evaluate into OUT/cells/CELL/delay/CONDITION.

Resumable: each (cell, condition) evaluation is kept on disk and added to the cell's record (RECORDS/CELL.json, keyed
like the grid's records: model, seed, recipe, budget, episode configurations, data fingerprint; each condition with
its execution settings) as soon as it finishes, so the report rebuilds from committed records without checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from acot.config import PRESETS, make_config
from acot.eval.execution import EXECUTIONS, JUMP_KEYS, pooled_jumps
from acot.eval.rollout import EXECUTION_DEFAULTS, evaluate_cached
from acot.eval.stats import holm, mcnemar_exact, mean_interval, p_text, paired_bootstrap, paired_over_seeds
from acot.experiments.cells import Budget, Cell, ensure_dataset, eval_config, finished, train_cell
from acot.experiments.grid import GridConfig, cell_key, grid_cell
from acot.experiments.records import (
    RecordError,
    agreed_fingerprints,
    check_folders,
    check_key,
    code_version,
    data_fingerprint,
)
from acot.files import read_json, write_json
from acot.models.rtc import RTC_REFERENCES
from acot.sim import metaworld as mw

VERSION = 1
KIND = "delay"


@dataclass(frozen=True)
class Condition:
    """How one evaluation executes chunks: EvalConfig.execution, .delay and .rtc_reference."""

    execution: str
    delay: int
    rtc_reference: str = ""

    @property
    def name(self) -> str:
        mode = f"rtc_{self.rtc_reference}" if self.rtc_reference else self.execution
        return f"{mode}_d{self.delay}"

    @property
    def label(self) -> str:
        return f"rtc ({self.rtc_reference})" if self.rtc_reference else self.execution

    def settings(self) -> dict:
        return {"execution": self.execution, "delay": self.delay, "rtc_reference": self.rtc_reference}


@dataclass(frozen=True)
class DelayConfig:
    name: str = "delay"  # the report: REPORTS/NAME.md and REPORTS/NAME.json
    out: str = "runs/research"  # the grid's OUT: cells/CELL/train (trained here unless there), data/
    models: tuple[str, ...] = ("pi05", "acot")
    seeds: tuple[int, ...] = (0, 1, 2)  # training seeds (also the evaluation's policy-noise seed)
    delays: tuple[int, ...] = (0, 2, 4)  # control steps one inference takes
    modes: tuple[str, ...] = EXECUTIONS
    references: tuple[str, ...] = RTC_REFERENCES  # the rtc reference options run for a model with an EAR
    data: str = ""  # the training data; "" = OUT/data, collected like the quickstart's (tasks x demos)
    tasks: tuple[str, ...] = mw.DEFAULT_TASKS
    demos: int = 25
    budget: Budget = GridConfig().budget  # the grid's: 50 episodes per task (configurations 0-49 of the split)
    records: str = ""  # one JSON record per cell; "" = OUT/delay_records
    reports: str = ""  # where NAME.md and NAME.json go; "" = OUT
    train: bool = True  # False: a cell without a finished checkpoint is an error (OUT trained by another process)
    resamples: int = 10_000  # bootstrap replicates
    plan: bool = False  # list the cells and conditions and what is recorded; run nothing

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in PRESETS]
        if unknown:
            raise ValueError(f"unknown model presets {unknown}; known presets: {', '.join(PRESETS)}")
        if not self.models or not self.seeds or not self.delays:
            raise ValueError("at least one model, seed and delay")
        if any(d < 0 for d in self.delays):
            raise ValueError(f"delays {list(self.delays)} must be >= 0")
        if "sync" not in self.modes or set(self.modes) - set(EXECUTIONS):
            raise ValueError(f"modes {list(self.modes)}: sync (every comparison's baseline) and any of "
                             f"{', '.join(EXECUTIONS[1:])}")  # fmt: skip
        if not self.references or set(self.references) - set(RTC_REFERENCES):
            raise ValueError(f"references {list(self.references)}: choose from {', '.join(RTC_REFERENCES)}")

    def grid(self) -> GridConfig:
        """The grid whose scratch, official-recipe cells these are."""
        return GridConfig(out=self.out, models=self.models, baseline=self.models[0], inits=("scratch",),
                          recipes=("official",), seeds=self.seeds, data=self.data, tasks=self.tasks,
                          demos=self.demos, budget=self.budget)  # fmt: skip

    def cell(self, model: str, seed: int) -> Cell:
        return grid_cell(self.grid(), model, "scratch", "official", seed)


def conditions(cfg: DelayConfig, model: str) -> list[Condition]:
    """The conditions of MODEL, by delay: sync first, then naive, then rtc (per reference option with an EAR)."""
    ear = make_config(model, "tiny").use_ear
    out = []
    for d in cfg.delays:
        for mode in cfg.modes:
            if mode == "naive" and d == 0:
                continue
            if mode == "rtc" and ear:
                out += [Condition("rtc", d, ref) for ref in cfg.references]
            else:
                out.append(Condition(mode, d))
    return out


# ------------------------------------------------------------------------------------------------ records
def read_delay_record(path: Path) -> dict | None:
    """The record at PATH, None when there is none; a file that is not a delay record of this version is an
    error naming it."""
    if not path.is_file():
        return None
    record = read_json(path, RecordError)
    if record.get("version") != VERSION or record.get("kind") != KIND or not isinstance(record.get("key"), dict):
        raise RecordError(f"{path}: not an acot delay record of version {VERSION} (move it away to rerun the cell)")
    runs = record.get("conditions")
    if not isinstance(runs, dict):
        raise RecordError(f"{path}: 'conditions' must be an object (condition name -> its evaluation)")
    for name, run in runs.items():
        outcomes = run.get("outcomes") if isinstance(run, dict) else None
        if not isinstance(outcomes, list) or not all(isinstance(o, list) and len(o) == 3 for o in outcomes):
            raise RecordError(f"{path}: conditions.{name}.outcomes must be a list of [task, episode, success]")
        if not isinstance(run.get("settings"), dict) or set(run["settings"]) != set(EXECUTION_DEFAULTS):
            raise RecordError(f"{path}: conditions.{name}.settings must hold {', '.join(EXECUTION_DEFAULTS)}")
        jumps = run.get("jumps")
        if jumps is not None and (not isinstance(jumps, dict) or set(jumps) != set(JUMP_KEYS)):
            raise RecordError(f"{path}: conditions.{name}.jumps must be null or hold {', '.join(JUMP_KEYS)}")
    return record


def condition_result(evaluation: dict, seconds: float | None) -> dict:
    """An evaluation's results -> what a record keeps of it: the outcomes, the pooled jump sums (None when an
    episode was evaluated without them), the held steps and the mean episode length."""
    episodes = evaluation["episodes"]
    jumps = None
    if all("jumps" in e for e in episodes):
        jumps = {k: sum(e["jumps"][k] for e in episodes) for k in JUMP_KEYS}
        jumps = {k: int(v) if k.endswith("_n") else float(v) for k, v in jumps.items()}
    return {"outcomes": sorted([e["task"], int(e["episode"]), bool(e["success"])] for e in episodes),
            "jumps": jumps, "held": int(sum(e.get("held", 0) for e in episodes)),
            "mean_length": float(np.mean([e["length"] for e in episodes])), "eval_s": seconds}  # fmt: skip


class DelayCells:
    """The cells' records, checked against this run's settings, and the work that fills their missing conditions."""

    def __init__(self, cfg: DelayConfig, progress: bool):
        self.cfg, self.progress = cfg, progress
        self.root = Path(cfg.out)
        self.records_dir = Path(cfg.records) if cfg.records else self.root / "delay_records"
        self.data_dir = Path(cfg.data) if cfg.data else self.root / "data"
        check_folders(self.records_dir, cfg.reports)
        self.records: dict[str, dict] = {}
        self._data_fp: str | None = None

    def path(self, folder: str) -> Path:
        return self.records_dir / f"{folder}.json"

    def data(self) -> tuple[Path, str]:
        """The training data (collected unless given or there) and its fingerprint."""
        if self._data_fp is None:
            if not self.cfg.data:
                ensure_dataset(self.data_dir, self.cfg.tasks, self.cfg.demos, self.cfg.budget.workers, self.progress)
            self._data_fp = data_fingerprint(self.data_dir)
        return self.data_dir, self._data_fp

    def key(self, cell: Cell, data_fp: str | None) -> dict:
        return cell_key(self.cfg.grid(), cell, "scratch", data_fp, None)

    def checkpoint(self, cell: Cell) -> Path:
        """The cell's final checkpoint: trained (or resumed) here, or with --no-train the one already there."""
        from acot.checkpoints import latest_checkpoint

        out = self.root / "cells" / cell.folder
        if self.cfg.train:
            return train_cell(cell, self.data()[0], out, self.cfg.budget, self.progress)
        last = latest_checkpoint(out / "train")
        if not finished(last, self.cfg.budget.steps):
            raise RecordError(f"{out / 'train'} has no finished {self.cfg.budget.steps}-step checkpoint (latest: "
                              f"{last.name if last else 'none'}) and --no-train is set: let its training finish, "
                              "or run with --train")  # fmt: skip
        return last

    def eval_dir(self, cell: Cell, condition: Condition) -> Path:
        folder = self.root / "cells" / cell.folder
        return folder / "eval" if condition == Condition("sync", 0) else folder / "delay" / condition.name

    def run(self) -> dict[str, dict]:
        """Every cell's record with every condition, read or evaluated (each one recorded as it finishes)."""
        here = self.data_dir / "meta" / "info.json"
        data_fp = data_fingerprint(self.data_dir) if here.is_file() else None
        todo: list[tuple[Cell, list[Condition]]] = []
        for seed in self.cfg.seeds:  # seed by seed: every model's first seed is complete first
            for model in self.cfg.models:
                cell = self.cfg.cell(model, seed)
                record = read_delay_record(self.path(cell.folder))
                if record is not None:
                    check_key(self.path(cell.folder), record, self.key(cell, data_fp))
                    for name, run in record["conditions"].items():
                        ours = next((c for c in conditions(self.cfg, model) if c.name == name), None)
                        if ours is not None and run["settings"] != ours.settings():
                            raise RecordError(f"{self.path(cell.folder)}: condition {name} was run with "
                                              f"{run['settings']}, not {ours.settings()}")  # fmt: skip
                    self.records[cell.folder] = record
                missing = [c for c in conditions(self.cfg, model) if c.name not in (record or {}).get("conditions", {})]
                if missing:
                    todo.append((cell, missing))
        agreed = agreed_fingerprints(self.records)["data"]
        for cell, missing in todo:
            ckpt = self.checkpoint(cell)
            fp = self.data()[1]
            if agreed is not None and fp != agreed:
                raise RecordError(f"the data here ({fp}) is not the data of the records in {self.records_dir} "
                                  f"({agreed}): one report needs one dataset")  # fmt: skip
            for condition in missing:
                plain = eval_config(self.cfg.tasks, self.cfg.budget, cell.seed)
                ev = dataclasses.replace(plain, **condition.settings())
                out = self.eval_dir(cell, condition)
                had = (out / "results.json").is_file()
                start = time.perf_counter()
                evaluation = evaluate_cached(str(ckpt), ev, out, self.progress)
                seconds = None if had else time.perf_counter() - start
                self._add(cell, fp, condition, condition_result(evaluation, seconds))
        return self.records

    def _add(self, cell: Cell, data_fp: str, condition: Condition, result: dict) -> None:
        record = self.records.get(cell.folder) or {"version": VERSION, "kind": KIND, "cell": cell.folder,
                                                   "key": self.key(cell, data_fp), "conditions": {}}  # fmt: skip
        runs = {**record["conditions"], condition.name: {"settings": condition.settings(), **result}}
        record = {**record, "recorded_by": code_version(), "conditions": dict(sorted(runs.items()))}
        self.records_dir.mkdir(parents=True, exist_ok=True)
        write_json(self.path(cell.folder), json.loads(json.dumps(record, default=float)))
        self.records[cell.folder] = record


# ------------------------------------------------------------------------------------------------ report
def _fmt(x: float | None, scale: float = 100, sign: bool = False, digits: int = 1) -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return f"{scale * x:{'+' if sign else ''}.{digits}f}"


def delay_tables(cfg: DelayConfig, records: dict[str, dict]) -> tuple[str, dict]:
    """The records of every cell -> (markdown tables, numbers). A row is a model x condition with all its seeds
    recorded; its success is compared with sync at the same delay (sync rows: with sync at delay 0), paired over
    seeds (t over seeds) and pooled (two-way bootstrap, McNemar); the jumps pool every seed's episodes. A second
    table pairs the rows RTC is judged by: rtc against naive at the same delay (success and the jump at chunk
    switches, each seed's own), and with an EAR the head_only reference against ear_and_head. Holm adjusts every
    seed-level p of both tables as one family."""
    rows, missing, comparisons = [], [], []
    for model in cfg.models:
        runs = {}
        for condition in conditions(cfg, model):
            per_seed = [records.get(cfg.cell(model, s).folder, {}).get("conditions", {}).get(condition.name)
                        for s in cfg.seeds]  # fmt: skip
            if any(r is None for r in per_seed):
                missing.append(f"{model} {condition.name}")
                continue
            runs[condition] = per_seed
        for condition, per_seed in runs.items():
            base = Condition("sync", condition.delay if condition.execution != "sync" else 0)
            rows.append(_row(model, condition, per_seed, runs.get(base) if base != condition else None, base, cfg))
        comparisons += _comparisons(model, runs, cfg)
    family = [r["vs"]["seeds"] for r in rows if r.get("vs")]
    family += [c[k]["seeds"] for c in comparisons for k in ("success", "switch_jump") if c[k]["seeds"]]
    for test, p in zip(family, holm([t["p"] for t in family]), strict=True):
        test["p_holm"] = p
    head = ("| model | d | execution | success [95% CI] | vs | paired over seeds [95% CI] | p | Holm p | pooled "
            "[95% CI] | McNemar p | jump at switch | jump within | ratio | held steps |")  # fmt: skip
    lines = [head, "|" + "---|" * 14]
    for r in rows:
        m, lo, hi = r["success"]["mean"], *r["success"]["ci95"]
        cells = [r["model"], str(r["delay"]), r["label"], f"{_fmt(m)} [{_fmt(lo)}, {_fmt(hi)}]"]
        vs = r.get("vs")
        cells += ["-"] * 6 if vs is None else [vs["against"], *_tested(vs)]
        j = r["jumps"]
        cells += [_fmt(j["switch"], 1, digits=3), _fmt(j["within"], 1, digits=3), _fmt(j["ratio"], 1, digits=2),
                  f"{r['held_per_episode']:.1f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    if comparisons:
        lines += ["", "| model | d | execution | vs | success: paired over seeds [95% CI] | p | Holm p | pooled [95% "
                  "CI] | McNemar p | jump at switch: paired over seeds [95% CI] | p | Holm p |",
                  "|" + "---|" * 12]  # fmt: skip
        for c in comparisons:
            j = c["switch_jump"]["seeds"]
            jump = ["-"] * 3 if j is None else [_interval(j, scale=1, digits=3), p_text(j["p"]), p_text(j["p_holm"])]
            cells = [c["model"], str(c["delay"]), c["label"], c["against"], *_tested(c["success"]), *jump]
            lines.append("| " + " | ".join(cells) + " |")
    if missing:
        lines += ["", f"Not yet recorded for every seed {list(cfg.seeds)}: {', '.join(missing)}."]
    numbers = {"rows": rows, "comparisons": comparisons, "missing": missing}
    if not missing:
        lines += ["", delay_reading(numbers, len(family))]
    return "\n".join(lines), numbers


def delay_reading(numbers: dict, tests: int, alpha: float = 0.05) -> str:
    """What the tables say, from their numbers (so the docs' reading is generated, not typed): the seed-level
    tests that survive Holm, sync's loss at each delay, and per kind of comparison the range of its success
    differences (how many with an unadjusted seed-level p at most ALPHA) and of the seeds' jump differences, with
    how many comparisons lower the jump on every seed."""
    rows, comparisons = numbers["rows"], numbers["comparisons"]

    def below(test: dict | None, key: str) -> bool:
        return test is not None and test.get(key) is not None and test[key] <= alpha

    found = [f"{r['model']} {r['label']} d={r['delay']} vs {r['vs']['against']} (success)" for r in rows
             if r.get("vs") and below(r["vs"]["seeds"], "p_holm")]  # fmt: skip
    found += [f"{c['model']} {c['label']} vs {c['against']} d={c['delay']} ({what.replace('_', ' ')})"
              for c in comparisons for what in ("success", "switch_jump")
              if below(c[what]["seeds"], "p_holm")]  # fmt: skip
    out = [
        f"Reading (generated from the numbers above): {len(found)} of the {tests} seed-level tests "
        f"{'has' if len(found) == 1 else 'have'} Holm p <= {alpha:g}{': ' + '; '.join(found) if found else ''}."
    ]
    sync = [r for r in rows if r["settings"]["execution"] == "sync" and r.get("vs")]
    if sync:
        out.append(
            "Sync's success against sync at d=0: "
            + ", ".join(f"{r['model']} d={r['delay']} {_fmt(r['vs']['seeds']['mean'], sign=True)}" for r in sync)
            + " points."
        )
    kinds = {}
    for c in comparisons:
        kinds.setdefault(f"{c['model']} {c['kind']}", []).append(c)
    for kind, group in kinds.items():
        success = [c["success"]["seeds"] for c in group]
        text = (f"{kind} ({len(group)} comparison{'s' * (len(group) > 1)}): success "
                f"{_span([s['mean'] for s in success], 100, 1)} points, unadjusted seed-level p <= {alpha:g} in "
                f"{sum(below(s, 'p') for s in success)} of {len(group)}")  # fmt: skip
        jumps = [c["switch_jump"]["seeds"] for c in group if c["switch_jump"]["seeds"]]
        if jumps:
            seeds = [d for j in jumps for d in j["per_seed"]]
            lower = sum(all(d < 0 for d in j["per_seed"]) for j in jumps)
            text += (f"; jump at switches {_span(seeds, 1, 3)} per seed, the first's lower on every seed in {lower} "
                     f"of {len(jumps)}")  # fmt: skip
        out.append(text + ".")
    return " ".join(out)


def _span(values: list[float], scale: float, digits: int) -> str:
    """The range of signed VALUES at SCALE ("+1.0 to +4.3"), or the one value they all print as."""
    lo, hi = _fmt(min(values), scale, True, digits), _fmt(max(values), scale, True, digits)
    return lo if lo == hi else f"{lo} to {hi}"


def _tested(vs: dict) -> list[str]:
    """A success comparison's cells: paired over seeds, p, Holm p, pooled, McNemar p."""
    s, p = vs["seeds"], vs["pooled"]
    return [_interval(s), p_text(s["p"]), p_text(s.get("p_holm")), _interval(p), p_text(p["mcnemar"]["p"])]


def _interval(d: dict, scale: float = 100, digits: int = 1) -> str:
    """A difference {"mean", "ci95"}: in percentage points, or at SCALE with DIGITS."""
    lo, hi = d["ci95"]
    return (f"{_fmt(d['mean'], scale, True, digits)} [{_fmt(lo, scale, True, digits)}, "
            f"{_fmt(hi, scale, True, digits)}]")  # fmt: skip


def _outcomes(run: dict) -> tuple[list, np.ndarray]:
    pairs = sorted((t, int(e), bool(s)) for t, e, s in run["outcomes"])
    return [(t, e) for t, e, _ in pairs], np.array([s for *_, s in pairs], dtype=np.float64)


def _row(model: str, condition: Condition, per_seed: list[dict], base: list[dict] | None, base_condition: Condition,
         cfg: DelayConfig) -> dict:  # fmt: skip
    _, a = _stacked(per_seed, f"{model} {condition.name}")
    rates = a.mean(axis=1).tolist()
    m, lo, hi = mean_interval(rates)
    jumps = [r["jumps"] for r in per_seed]
    row = {"model": model, "condition": condition.name, "label": condition.label, "delay": condition.delay,
           "settings": condition.settings(), "per_seed": rates, "success": {"mean": m, "ci95": [lo, hi]},
           "jumps": pooled_jumps(jumps) if all(j is not None for j in jumps) else
           {"switch": None, "within": None, "ratio": None},
           "held_per_episode": sum(r["held"] for r in per_seed) / a.size}  # fmt: skip
    if base is not None:
        row["vs"] = {"against": f"sync d={base_condition.delay}"} | _paired(
            per_seed, base, f"{model} {condition.name} and {base_condition.name}", cfg
        )
    return row


def _stacked(per_seed: list[dict], what: str) -> tuple[list, np.ndarray]:
    """Each seed's outcomes -> (the configurations, seeds x configurations successes)."""
    read = [_outcomes(r) for r in per_seed]
    configs = read[0][0]
    if any(c != configs for c, _ in read):
        raise RecordError(f"{what}: the seeds' records hold different episode configurations")
    return configs, np.stack([o for _, o in read])


def _paired(a_runs: list[dict], b_runs: list[dict], what: str, cfg: DelayConfig) -> dict:
    """Success of A against B, paired by seed and configuration: {"seeds": t over seeds, "pooled": bootstrap +
    McNemar}."""
    configs, a = _stacked(a_runs, what)
    configs_b, b = _stacked(b_runs, what)
    if configs_b != configs:
        raise RecordError(f"{what} hold different episode configurations")
    pooled = paired_bootstrap(a, b, [t for t, _ in configs], cfg.resamples) | {"mcnemar": mcnemar_exact(a, b)}
    return {"seeds": paired_over_seeds(a.mean(axis=1).tolist(), b.mean(axis=1).tolist()), "pooled": pooled}


def _switch_jump(run: dict) -> float:
    """One evaluation's mean jump at chunk switches (NaN without any)."""
    return pooled_jumps([run["jumps"]])["switch"] if run["jumps"] else float("nan")


def _comparisons(model: str, runs: dict[Condition, list[dict]], cfg: DelayConfig) -> list[dict]:
    """The pairs RTC is judged by, among MODEL's fully recorded conditions: each rtc row against naive at its
    delay (d > 0), and the head_only reference against ear_and_head at each delay."""
    pairs = []
    for c in runs:
        if c.execution == "rtc" and c.delay > 0:
            pairs.append((c, Condition("naive", c.delay), "rtc against naive"))
        if c.rtc_reference == "head_only":
            pairs.append((c, Condition("rtc", c.delay, "ear_and_head"), "head_only against ear_and_head"))
    out = []
    for a, b, kind in pairs:
        if b not in runs:
            continue
        ja, jb = [_switch_jump(r) for r in runs[a]], [_switch_jump(r) for r in runs[b]]
        jumps = paired_over_seeds(ja, jb) if np.isfinite(ja + jb).all() else None  # a run without switches: none
        out.append({"model": model, "kind": kind, "condition": a.name, "label": a.label, "delay": a.delay,
                    "against": b.label, "against_condition": b.name, "success": _paired(runs[a], runs[b],
                    f"{model} {a.name} and {b.name}", cfg), "switch_jump": {"seeds": jumps}})  # fmt: skip
    return out


def delay(cfg: DelayConfig, progress: bool = True) -> dict:
    """Evaluate (or read from records) every cell x condition, then write REPORTS/NAME.md and .json -> {"table",
    "numbers"} ({"cells"} with --plan)."""
    cells = DelayCells(cfg, progress)
    if cfg.plan:
        from acot.checkpoints import latest_checkpoint

        lines, todo = [], 0
        for model in cfg.models:
            for seed in cfg.seeds:
                cell = cfg.cell(model, seed)
                record = read_delay_record(cells.path(cell.folder)) or {"conditions": {}}
                left = [c.name for c in conditions(cfg, model) if c.name not in record["conditions"]]
                todo += len(left)
                trained = finished(latest_checkpoint(cells.root / "cells" / cell.folder / "train"), cfg.budget.steps)
                lines.append(f"{cell.folder:32s} trained={trained} recorded {len(record['conditions'])}; to run: "
                             f"{' '.join(left) or '-'}")  # fmt: skip
        print("\n".join(lines) + f"\n{todo} evaluations to run (records: {cells.records_dir})")
        return {"cells": lines}
    records = cells.run()
    table, numbers = delay_tables(cfg, records)
    data_fp = agreed_fingerprints(records)["data"]
    budget = cfg.budget
    header = (f"# {cfg.name}\n\nMeta-World {', '.join(cfg.tasks)}: configurations 0-{budget.eval_episodes - 1} of "
              f"the evaluation split per task, replan every {budget.replan} steps, {budget.max_steps}-step limit; "
              f"cells trained from scratch with the official recipe on data {data_fp}, {budget.steps} steps at "
              f"batch {budget.batch_size}, seeds {list(cfg.seeds)}. {DELAY_NOTES}\n\n")  # fmt: skip
    reports = Path(cfg.reports) if cfg.reports else cells.root
    reports.mkdir(parents=True, exist_ok=True)
    for suffix, text in ((".md", header + table + "\n"), (".json", json.dumps(numbers, indent=2, default=float))):
        tmp = reports / f".{cfg.name}{suffix}.tmp"
        tmp.write_text(text)
        tmp.replace(reports / f"{cfg.name}{suffix}")
    print(table)
    print(f"report: {reports / (cfg.name + '.md')}")
    return {"table": table, "numbers": numbers}


DELAY_NOTES = (
    "d: control steps one inference takes; sync holds still (zero xyz delta, gripper command kept) for d steps at "
    "every request, naive and rtc keep executing the previous chunk and switch to the new one at its step d (the "
    "first chunk of an episode is waited for in every mode). Success: mean over seeds with a Student-t 95% "
    "interval; vs: the row it is paired with by seed and configuration (sync at the same d; sync rows: sync at "
    "d=0); paired over seeds: t over the seeds' success differences; pooled: two-way bootstrap over seeds and "
    "configurations and McNemar's exact p over all pairs (counts a seed's luck as evidence). Jumps: mean "
    "|a_t - a_{t-1}| over the 4 action dims at chunk switches and within chunks, pooled over every seed's "
    "episodes, held steps left out; held steps: per episode. The second table pairs rtc with naive at the same d, "
    "and the head_only reference with ear_and_head, in success and in each seed's jump at switches (t over the "
    "seeds' differences, the jump in action units). Holm adjusts every seed-level p of both tables as one family."
)


def _shared(key: dict) -> dict:
    """A record's key without what tells its cells apart (the model, its recipe and the seed, which also seeds
    the evaluation's policy noise)."""
    out = {k: v for k, v in key.items() if k not in ("model", "seed", "freeze_llm")}
    return out | {"episodes": {k: v for k, v in out.get("episodes", {}).items() if k != "seed"}}


def delay_block(records: Path, cfg: DelayConfig | None = None, shown: str = "") -> str:
    """The docs' table from the committed records in RECORDS (named SHOWN in the text; no checkpoints, no data), or
    a line saying there are none yet."""
    cfg = cfg or DelayConfig()
    found = {}
    for model in cfg.models:
        for seed in cfg.seeds:
            folder = cfg.cell(model, seed).folder
            record = read_delay_record(records / f"{folder}.json")
            if record is not None:
                found[folder] = record
    if not found:
        return (f"No records yet in `{shown or records}/`: run `acot grid delay` (above) and commit its "
                "records; this table is built from them.")  # fmt: skip
    keys = [_shared(r["key"]) for r in found.values()]
    differ = sorted({k for key in keys[1:] for k in set(key) | set(keys[0]) if key.get(k) != keys[0].get(k)})
    if differ:
        raise RecordError(f"the delay records in {records} were made under different settings ({differ})")
    table, _ = delay_tables(cfg, found)
    ep = keys[0]["episodes"]
    return (f"Success (%) on {', '.join(ep['tasks'])}, {ep['episodes']} configurations per task, "
            f"{keys[0]['budget']['steps']} training steps, data {keys[0]['data']}, seeds {list(cfg.seeds)}. "
            f"{DELAY_NOTES}\n\n{table}")  # fmt: skip
