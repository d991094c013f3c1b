"""`acot grid delay`: its conditions, records and report (on hand-made records), and the driver end to end on a
tiny setup (train, evaluate every condition, record, resume, rebuild from records alone)."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from acot.eval.stats import holm, paired_over_seeds
from acot.experiments.cells import Budget
from acot.experiments.delay import (
    Condition,
    DelayConfig,
    conditions,
    delay,
    delay_block,
    delay_reading,
    delay_tables,
    read_delay_record,
)
from acot.experiments.grid import cell_key
from acot.experiments.records import RecordError

TINY = Budget(steps=2, batch_size=4, warmup_steps=1, eval_episodes=2, max_steps=8, workers=1, videos=0)
TASKS = ("reach-v3", "drawer-close-v3")


def test_conditions_per_model():
    cfg = DelayConfig()
    assert [c.name for c in conditions(cfg, "pi05")] == ["sync_d0", "rtc_d0", "sync_d2", "naive_d2", "rtc_d2",
                                                         "sync_d4", "naive_d4", "rtc_d4"]  # fmt: skip
    acot = [c.name for c in conditions(cfg, "acot")]
    assert acot[:3] == ["sync_d0", "rtc_head_only_d0", "rtc_ear_and_head_d0"] and len(acot) == 11
    assert "naive_d0" not in acot  # naive at delay 0 is sync (tests/eval/test_execution.py)
    assert Condition("rtc", 2, "head_only").settings() == {"execution": "rtc", "delay": 2, "rtc_reference": "head_only"}
    assert cfg.cell("pi05", 1).folder == "pi05-scratch-llm_trained_seed1"
    assert cfg.cell("acot", 2).folder == "acot-scratch-llm_frozen_seed2"
    for kwargs, problem in (({"modes": ("naive",)}, "sync"), ({"delays": (-1,)}, "delays"),
                            ({"references": ("both",)}, "references"), ({"models": ("pi9",)}, "unknown")):  # fmt: skip
        with pytest.raises(ValueError, match=problem):
            DelayConfig(**kwargs)


def _records(cfg: DelayConfig, folder: Path, success, jumps) -> None:
    """Hand-made records: success(model, seed, condition, task, episode) -> bool; jumps(model, seed, condition) ->
    its jump sums."""
    folder.mkdir(parents=True, exist_ok=True)
    for model in cfg.models:
        for seed in cfg.seeds:
            cell = cfg.cell(model, seed)
            runs = {c.name: {"settings": c.settings(), "held": 2 * c.delay * (c.execution == "sync"),
                             "outcomes": [[t, e, success(model, seed, c, t, e)] for t in cfg.tasks for e in range(4)],
                             "jumps": jumps(model, seed, c), "mean_length": 100.0, "eval_s": 1.0}
                    for c in conditions(cfg, model)}  # fmt: skip
            record = {"version": 1, "kind": "delay", "cell": cell.folder, "recorded_by": "",
                      "key": cell_key(cfg.grid(), cell, "scratch", "f" * 16, None), "conditions": runs}  # fmt: skip
            (folder / f"{cell.folder}.json").write_text(json.dumps(record))


def _success(model, seed, c, task, e):
    # Per task, sync at d=0 wins episodes 0-2, sync at d > 0 and rtc 0-1, naive 0; sync also wins reach-v3's
    # episode 3 with seed 1, rtc drawer-close-v3's with seed 2 (so the seeds' differences vary).
    wins = {"sync": 3 - (c.delay > 0), "naive": 1, "rtc": 2}[c.execution]
    extra = {"sync": (1, "reach-v3"), "rtc": (2, "drawer-close-v3")}.get(c.execution)
    return e < wins or (e == 3 and (seed, task) == extra)


def _jumps(model, seed, c):
    switch = {"sync": 0.4, "naive": 0.8, "rtc": 0.2}[c.execution] + 0.1 * seed  # seeds 0-2 pool to + 0.1
    return {"switch_sum": switch * 10, "switch_n": 10, "within_sum": 0.2 * 40, "within_n": 40}


def test_the_report_pairs_each_condition_with_sync_at_its_delay(tmp_path):
    cfg = DelayConfig(delays=(0, 2), tasks=TASKS, resamples=500)
    _records(cfg, tmp_path, _success, _jumps)
    records = {p.stem: read_delay_record(p) for p in tmp_path.iterdir()}
    table, numbers = delay_tables(cfg, records)
    rows = {(r["model"], r["condition"]): r for r in numbers["rows"]}
    assert len(rows) == 5 + 7 and not numbers["missing"]
    naive = rows[("pi05", "naive_d2")]
    assert naive["per_seed"] == [0.25] * 3 and naive["vs"]["against"] == "sync d=2"
    sync = [0.5, 0.625, 0.5]
    assert rows[("pi05", "sync_d2")]["per_seed"] == sync
    want = paired_over_seeds([0.25] * 3, sync)
    assert naive["vs"]["seeds"]["mean"] == pytest.approx(-0.875 / 3) and naive["vs"]["seeds"]["p"] == want["p"]
    assert naive["vs"]["pooled"]["mcnemar"]["a_only"] == 0 and naive["vs"]["pooled"]["mcnemar"]["b_only"] == 7
    assert naive["vs"]["pooled"]["mean"] == pytest.approx(-7 / 24)
    assert rows[("pi05", "sync_d2")]["vs"]["against"] == "sync d=0" and "vs" not in rows[("pi05", "sync_d0")]
    assert rows[("acot", "rtc_ear_and_head_d0")]["vs"]["against"] == "sync d=0"
    # The second table: rtc against naive at d > 0 (pi05 once, acot per reference) and head_only against
    # ear_and_head at each d, in success and in each seed's jump at switches.
    pairs = {(c["model"], c["condition"], c["against_condition"]): c for c in numbers["comparisons"]}
    assert sorted(pairs) == [("acot", "rtc_ear_and_head_d2", "naive_d2"),
                             ("acot", "rtc_head_only_d0", "rtc_ear_and_head_d0"),
                             ("acot", "rtc_head_only_d2", "naive_d2"),
                             ("acot", "rtc_head_only_d2", "rtc_ear_and_head_d2"),
                             ("pi05", "rtc_d2", "naive_d2")]  # fmt: skip
    rtc = pairs[("pi05", "rtc_d2", "naive_d2")]
    assert rtc["success"]["seeds"]["per_seed"] == [0.25, 0.25, 0.375]
    assert rtc["success"]["seeds"]["p"] == paired_over_seeds([0.5, 0.5, 0.625], [0.25] * 3)["p"]
    assert rtc["success"]["pooled"]["mcnemar"]["a_only"] == 7 and rtc["success"]["pooled"]["mcnemar"]["b_only"] == 0
    assert rtc["switch_jump"]["seeds"]["per_seed"] == pytest.approx([-0.6] * 3)
    assert pairs[("acot", "rtc_head_only_d2", "rtc_ear_and_head_d2")]["success"]["seeds"]["mean"] == 0
    line = next(x for x in table.splitlines() if x.startswith("| pi05 | 2 | rtc | naive |"))  # jump: sign-flip p
    assert line.startswith("| pi05 | 2 | rtc | naive | +29.2 [") and "| -0.600 [-0.600, -0.600] | 0.25 |" in line
    # Holm over every seed-level p of both tables: the rows against sync (all but the two sync d=0 rows), then
    # each comparison's success and jump.
    tests = [r["vs"]["seeds"] for r in numbers["rows"] if "vs" in r]
    tests += [c[k]["seeds"] for c in numbers["comparisons"] for k in ("success", "switch_jump")]
    assert len(tests) == 10 + 2 * 5
    ps = [t["p"] for t in tests]
    assert [t["p_holm"] for t in tests] == holm(ps)
    assert any(0 < p < h < 1 for p, h in zip(ps, holm(ps), strict=True))  # the adjustment shows
    # The jumps pool the seeds' sums: switch over within.
    assert naive["jumps"]["switch"] == pytest.approx(0.9) and naive["jumps"]["ratio"] == pytest.approx(4.5)
    assert rows[("pi05", "sync_d2")]["held_per_episode"] == 4 / 8
    line = next(x for x in table.splitlines() if x.startswith("| pi05 | 2 | naive |"))
    assert "| sync d=2 | -29.2 [" in line and line.endswith("| 0.900 | 0.200 | 4.50 | 0.0 |")
    assert "| acot | 2 | rtc (ear_and_head) |" in table
    # The reading under the tables comes from these numbers: Holm's survivors, sync's loss, and per kind of
    # comparison its success range and how many comparisons lower the switch jump on every seed.
    reading = table.splitlines()[-1]
    assert reading.startswith("Reading (generated from the numbers above): 0 of the 20 seed-level tests have Holm")
    assert "Sync's success against sync at d=0: pi05 d=2 -25.0, acot d=2 -25.0 points." in reading
    assert ("pi05 rtc against naive (1 comparison): success +29.2 points, unadjusted seed-level p <= 0.05 in 1 of 1; "
            "jump at switches -0.600 per seed, the first's lower on every seed in 1 of 1.") in reading  # fmt: skip
    assert "acot head_only against ear_and_head (2 comparisons): success +0.0 points" in reading
    assert "+0.000 per seed, the first's lower on every seed in 0 of 2." in reading
    assert "acot rtc against naive (2 comparisons): success +29.2 points" in reading
    loose = delay_reading(numbers, 20, alpha=0.5)  # naive vs sync and rtc vs naive: Holm p 0.4
    assert loose.startswith(
        "Reading (generated from the numbers above): 5 of the 20 seed-level tests have Holm p <= 0.5: "
    )
    assert (
        "pi05 naive d=2 vs sync d=2 (success); acot naive d=2 vs sync d=2 (success); pi05 rtc vs naive d=2 (success)"
        in loose
    )
    # A condition some seed lacks is named, not shown; its comparisons are left out.
    record = json.loads((tmp_path / "acot-scratch-llm_frozen_seed2.json").read_text())
    del record["conditions"]["sync_d2"]
    (tmp_path / "acot-scratch-llm_frozen_seed2.json").write_text(json.dumps(record))
    # A seed whose episodes never switched chunks has no switch jump: the comparison shows none and leaves Holm.
    record = json.loads((tmp_path / "pi05-scratch-llm_trained_seed1.json").read_text())
    record["conditions"]["naive_d2"]["jumps"] |= {"switch_sum": 0.0, "switch_n": 0}
    (tmp_path / "pi05-scratch-llm_trained_seed1.json").write_text(json.dumps(record))
    records = {p.stem: read_delay_record(p) for p in tmp_path.iterdir()}
    table, numbers = delay_tables(cfg, records)
    assert numbers["missing"] == ["acot sync_d2"] and "Not yet recorded for every seed [0, 1, 2]: acot sync_d2" in table
    assert "Reading" not in table  # no reading of a partial grid
    assert "vs" not in {(r["model"], r["condition"]): r for r in numbers["rows"]}[("acot", "naive_d2")]
    rtc = next(c for c in numbers["comparisons"] if c["model"] == "pi05")
    assert rtc["switch_jump"]["seeds"] is None and rtc["success"]["seeds"]["p_holm"] is not None
    assert next(x for x in table.splitlines() if x.startswith("| pi05 | 2 | rtc | naive |")).endswith("| - | - | - |")


def test_the_docs_block_rebuilds_from_records_or_says_there_are_none(tmp_path):
    cfg = DelayConfig(delays=(0, 2), tasks=TASKS, resamples=500)
    assert delay_block(tmp_path / "delay", cfg, "results/research/delay").startswith(
        "No records yet in `results/research/delay/`"
    )
    _records(cfg, tmp_path / "delay", _success, _jumps)
    block = delay_block(tmp_path / "delay", cfg)
    assert block.startswith("Success (%) on reach-v3, drawer-close-v3, 50 configurations per task, 2000 training")
    assert delay_tables(cfg, {p.stem: read_delay_record(p) for p in (tmp_path / "delay").iterdir()})[0] in block
    record = json.loads((tmp_path / "delay" / "pi05-scratch-llm_trained_seed0.json").read_text())
    record["key"]["budget"]["steps"] = 1
    (tmp_path / "delay" / "pi05-scratch-llm_trained_seed0.json").write_text(json.dumps(record))
    with pytest.raises(RecordError, match=r"made under different settings \(\['budget'\]\)"):
        delay_block(tmp_path / "delay", cfg)


def test_bad_records_are_named(tmp_path):
    path = tmp_path / "pi05-scratch-llm_trained_seed0.json"
    assert read_delay_record(path) is None
    good = {"version": 1, "kind": "delay", "key": {}, "conditions": {"sync_d0": {
        "settings": {"execution": "sync", "delay": 0, "rtc_reference": ""}, "outcomes": [["reach-v3", 0, True]],
        "jumps": None}}}  # fmt: skip
    path.write_text(json.dumps(good))
    assert read_delay_record(path)["conditions"]["sync_d0"]["outcomes"] == [["reach-v3", 0, True]]
    grid_record = {"version": 1, "key": {}, "outcomes": []}
    cases = [(grid_record, "not an acot delay record"),
             ({**good, "conditions": []}, "'conditions' must be an object"),
             ({**good, "conditions": {"sync_d0": {**good["conditions"]["sync_d0"], "outcomes": [[1, 2]]}}},
              "conditions.sync_d0.outcomes must be"),
             ({**good, "conditions": {"sync_d0": {**good["conditions"]["sync_d0"], "settings": {}}}},
              "conditions.sync_d0.settings must hold execution, delay, rtc_reference"),
             ({**good, "conditions": {"sync_d0": {**good["conditions"]["sync_d0"], "jumps": {"switch_sum": 1}}}},
              "conditions.sync_d0.jumps must be null or hold")]  # fmt: skip
    for record, problem in cases:
        path.write_text(json.dumps(record))
        with pytest.raises(RecordError, match=rf"pi05-scratch-llm_trained_seed0.json: {problem}"):
            read_delay_record(path)
    path.write_text("{not json")
    with pytest.raises(RecordError, match="seed0.json: not valid JSON"):
        read_delay_record(path)


# ---------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("delay")
    cfg = DelayConfig(out=str(root / "out"), seeds=(0,), delays=(0, 2), tasks=("reach-v3",), demos=1, budget=TINY,
                      resamples=200)  # fmt: skip
    return cfg, delay(cfg, progress=False)


def _no_work(monkeypatch):
    import acot.eval.rollout
    import acot.sim.collect
    import acot.training.train

    monkeypatch.setattr(acot.training.train, "train", lambda *a, **k: pytest.fail("trained a recorded cell"))
    monkeypatch.setattr(acot.eval.rollout, "evaluate", lambda *a, **k: pytest.fail("evaluated a recorded condition"))
    monkeypatch.setattr(acot.sim.collect, "collect", lambda *a, **k: pytest.fail("collected for a recorded cell"))


def test_the_driver_trains_the_grid_cells_evaluates_every_condition_and_records_it(finished, tmp_path, monkeypatch):
    cfg, result = finished
    out = Path(cfg.out)
    cells = out / "cells"
    assert sorted(p.name for p in cells.iterdir()) == [cfg.cell("acot", 0).folder, cfg.cell("pi05", 0).folder]
    pi05 = cells / "pi05-scratch-llm_trained_seed0"
    assert (pi05 / "train" / "step_000002").is_dir()
    # Sync at delay 0 is the grid's own evaluation; the others have a folder each.
    assert sorted(p.name for p in (pi05 / "delay").iterdir()) == ["naive_d2", "rtc_d0", "rtc_d2", "sync_d2"]
    saved = json.loads((pi05 / "delay" / "naive_d2" / "results.json").read_text())
    assert (saved["config"]["execution"], saved["config"]["delay"]) == ("naive", 2)
    assert json.loads((pi05 / "eval" / "results.json").read_text())["config"]["execution"] == "sync"
    acot_runs = sorted(p.name for p in (cells / "acot-scratch-llm_frozen_seed0" / "delay").iterdir())
    assert acot_runs == ["naive_d2", "rtc_ear_and_head_d0", "rtc_ear_and_head_d2", "rtc_head_only_d0",
                         "rtc_head_only_d2", "sync_d2"]  # fmt: skip
    record = read_delay_record(out / "delay_records" / "pi05-scratch-llm_trained_seed0.json")
    assert record["key"]["model"] == "pi05" and record["key"]["episodes"]["episodes"] == 2 and record["key"]["data"]
    run = record["conditions"]["sync_d2"]
    assert [o[:2] for o in run["outcomes"]] == [["reach-v3", 0], ["reach-v3", 1]]
    # Sync at delay 2 with an 8-step limit: 2 held steps per request, the episodes end at the limit or earlier.
    assert run["held"] >= 2 * 2 and run["jumps"]["switch_n"] + run["jumps"]["within_n"] > 0
    assert len(result["numbers"]["rows"]) == 5 + 7 and (out / "delay.md").read_text().endswith(result["table"] + "\n")
    # A rerun reads every condition back; records alone (a fresh OUT, no data, no checkpoints) give the same table.
    _no_work(monkeypatch)
    assert delay(cfg, progress=False)["table"] == result["table"]
    records = tmp_path / "records"
    shutil.copytree(out / "delay_records", records)
    fresh = dataclasses.replace(cfg, out=str(tmp_path / "fresh"), records=str(records))
    assert delay(fresh, progress=False)["table"] == result["table"]
    # Another budget or episode set is refused by name; so is a condition recorded under other settings.
    with pytest.raises(RecordError, match=r"made under other settings \(budget: recorded .*'steps': 2"):
        delay(dataclasses.replace(fresh, budget=dataclasses.replace(TINY, steps=3)), progress=False)
    with pytest.raises(RecordError, match=r"made under other settings \(episodes: recorded"):
        delay(dataclasses.replace(fresh, budget=dataclasses.replace(TINY, eval_episodes=3)), progress=False)
    bad = json.loads((records / "pi05-scratch-llm_trained_seed0.json").read_text())
    bad["conditions"]["naive_d2"]["settings"]["delay"] = 3
    (records / "pi05-scratch-llm_trained_seed0.json").write_text(json.dumps(bad))
    with pytest.raises(RecordError, match="condition naive_d2 was run with"):
        delay(fresh, progress=False)


def test_a_new_condition_needs_the_checkpoint_and_no_train_never_trains(finished, tmp_path, monkeypatch):
    cfg, _ = finished
    records = tmp_path / "records"
    shutil.copytree(Path(cfg.out) / "delay_records", records)
    more = dataclasses.replace(cfg, models=("pi05",), delays=(0, 2, 3), records=str(records))
    plan = delay(dataclasses.replace(more, plan=True), progress=False)["cells"]
    assert any("pi05-scratch-llm_trained_seed0" in line and "to run: sync_d3 naive_d3 rtc_d3" in line for line in plan)
    # Without the checkpoints (a fresh OUT), --no-train refuses to train instead of training.
    fresh = dataclasses.replace(more, out=str(tmp_path / "fresh"), train=False)
    with pytest.raises(RecordError, match=r"has no finished 2-step checkpoint .*--no-train is set"):
        delay(fresh, progress=False)
    # With them, only the new delay is evaluated.
    import acot.experiments.delay

    ran = []
    real = acot.experiments.delay.evaluate_cached
    monkeypatch.setattr(acot.experiments.delay, "evaluate_cached", lambda p, ev, out, progress: ran.append(out.name)
                        or real(p, ev, out, progress))  # fmt: skip
    numbers = delay(dataclasses.replace(more, train=False), progress=False)["numbers"]
    assert ran == ["sync_d3", "naive_d3", "rtc_d3"]
    assert len(numbers["rows"]) == 8 and np.isfinite(numbers["rows"][-1]["success"]["mean"])


def test_every_committed_delay_record_resolves_to_its_cell_and_conditions():
    """Each record in results/research/delay/ is the default `acot grid delay` cell its name says: its key is the
    grid cell's, it holds every condition of its model with that condition's settings, each on the same 150
    configurations, with the jumps measured."""
    cfg = DelayConfig()
    folder = Path(__file__).parent.parent / "results" / "research" / "delay"
    records = sorted(folder.glob("*_seed*.json"))
    assert {p.stem for p in records} == {cfg.cell(m, s).folder for m in cfg.models for s in cfg.seeds}
    configs = None
    for path in records:
        record = read_delay_record(path)
        key = record["key"]
        cell = cfg.cell(key["model"], key["seed"])
        assert cell.folder == record["cell"] == path.stem
        assert cell_key(cfg.grid(), cell, "scratch", key["data"], None) == key, path.name
        want = {c.name: c.settings() for c in conditions(cfg, key["model"])}
        assert {name: run["settings"] for name, run in record["conditions"].items()} == want, path.name
        for name, run in record["conditions"].items():
            pairs = sorted((t, e) for t, e, _ in run["outcomes"])
            configs = configs or pairs
            assert pairs == configs and len(pairs) == len(cfg.tasks) * cfg.budget.eval_episodes, (path.name, name)
            assert run["jumps"] is not None and run["jumps"]["switch_n"] > 0, (path.name, name)
