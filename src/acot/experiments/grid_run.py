"""Running a research grid: every cell fine-tuned on the same data and budget and evaluated on the same episode
configurations, or read back from its record; then the report (each row's success with a two-way bootstrap
interval over seeds and configurations, its paired difference against the baseline, the held-out action errors
and the robustness table when asked for).

Resumable like the quickstart: the datasets, checkpoints and per-cell results stay on disk, a rerun reads finished
cells back and resumes an interrupted training; a report whose cells are all recorded rebuilds without them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from acot.config import make_config
from acot.eval.stats import mean_interval
from acot.experiments.cells import Cell, ensure_dataset, eval_config, finished, timed_cell
from acot.experiments.grid import GridConfig, cell_key, grid_cell
from acot.experiments.pretrain import base_minutes, resolve_base
from acot.experiments.records import (
    RecordError,
    agreed_fingerprints,
    base_fingerprint,
    check_folders,
    check_key,
    data_fingerprint,
    read_record,
    record_path,
    record_result,
    write_record,
)
from acot.experiments.tables import grid_tables, llm_label
from acot.files import write_json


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


def robustness_rows(cfg: GridConfig, numbers: dict, cells: GridCells) -> str:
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
        label = f"{pick['model']} ({pick['init']}, LLM {llm_label(pick['model'], pick['recipe'])})"
        table[label] = {k: mean_interval([r[k] for r in per_seed])[0] for k in ["clean", *COLUMNS]}
    return (f"### robustness (level {cfg.robustness_level}, {cfg.robustness_episodes} episodes per task, mean over "
            f"seeds {list(cfg.seeds)}; rows chosen by overall success above)\n\n{robustness_table(table)}")  # fmt: skip


class GridCells:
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
        check_folders(self.records_dir, cfg.reports)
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
            cfg = CollectConfig(out=str(self.heldout_dir), tasks=self.cfg.tasks, episodes=self.cfg.heldout_demos,
                                workers=self.cfg.budget.workers, split="heldout")  # fmt: skip
            collect(cfg, progress=self.progress)
        return self.heldout_dir, self.fingerprint(self.heldout_dir)

    def cell(self, row: tuple[str, str, str], seed: int) -> Cell:
        return grid_cell(self.cfg, *row, seed, self.base() if row[1] == "base" else "")

    def checkpoint(self, folder: str, what: str) -> Path:
        """The finished checkpoint of a recorded cell, needed to measure WHAT; a record without one is an error
        (training again would measure another model than the one recorded)."""
        from acot.checkpoints import latest_checkpoint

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
                what = f"action errors on {self.heldout_dir} ({self.cfg.heldout_frames} frames)" + (
                    f"; its own were read on data {errors.get('heldout')} ({errors.get('frames')} frames)"
                    if errors else "")  # fmt: skip
                ckpt = self.checkpoint(folder, what)
                self.update(folder, "action_errors", measured_errors(ckpt, self.dir / folder, self.cfg, self.heldout()))
            # The tables name each row's frames; one row's seeds average one set of frames.
            rows: dict[tuple, set] = {}
            for folder, (row, _) in keys.items():
                rows.setdefault(row, set()).add(self.records[folder]["action_errors"].get("heldout"))
            for row, fps in rows.items():
                if len(fps) > 1:
                    raise RecordError(f"the records in {self.records_dir} of {'/'.join(row)} measured action "
                                      f"errors on different held-out data ({sorted(map(str, fps))}); one row needs "
                                      "one")  # fmt: skip
        return {folder: record_result(self.records[folder]) for folder in keys}


def grid(cfg: GridConfig, progress: bool = True) -> dict:
    """Run (or resume, or read from records) every cell, then write OUT/NAME.md and OUT/NAME.json; -> {"table",
    "numbers"}."""
    from acot.checkpoints import latest_checkpoint

    cells = GridCells(cfg, progress)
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
        table += "\n" + robustness_rows(cfg, numbers, cells)
    budget = cfg.budget
    data_fp, base_fp = (agreed_fingerprints(cells.records)[k] for k in ("data", "base"))
    header = (f"# {cfg.name}\n\nFine-tuning data {cells.data_dir} ({', '.join(cfg.tasks)}; fingerprint {data_fp}); "
              f"{budget.steps} steps at batch {budget.batch_size} per cell; base {cfg.base if base_fp else '-'} "
              f"(fingerprint {base_fp or '-'}); {budget.eval_episodes} evaluation episodes per task (the same "
              f"configurations of the evaluation split for every model, paired by seed and configuration). "
              f"Intervals: 95% two-way bootstrap over seeds and configurations (configurations resampled within "
              f"their task, {cfg.resamples} replicates); McNemar's p pools the pairs of all seeds, so it counts a "
              f"seed's luck as evidence; the seed-level columns pair each seed's overall success (paired t over "
              f"seeds, Holm-adjusted across the table's comparisons) and are the ones to read. Each cell's "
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
