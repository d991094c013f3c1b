"""The research drivers, shortened: the pretrained base (collection of held-out-free tasks -> tiny pi05 -> a checkpoint
that initializes ACoT exactly as a real pi0.5 does) and the fine-tuning grid (cells, resumption, paired report)."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from acot.checkpoints import training_seconds
from acot.config import ModelConfig, make_config
from acot.experiments.cells import Budget, Cell
from acot.experiments.grid import GridConfig, cell_key, grid_cell
from acot.experiments.grid_run import grid
from acot.experiments.pretrain import HELD_OUT, PretrainConfig, export_base, pretrain, pretrain_tasks, resolve_base
from acot.experiments.records import RecordError, base_fingerprint
from acot.experiments.tables import grid_tables
from acot.models import ACoTPolicy
from acot.models.weights import load_pretrained
from acot.sim import metaworld as mw

TINY = Budget(steps=2, batch_size=4, warmup_steps=1, eval_episodes=2, max_steps=8, workers=1, videos=0)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("base")
    cfg = PretrainConfig(out=str(out), tasks=("handle-press-v3", "reach-wall-v3"), demos=1, steps=2, batch_size=4,
                         warmup_steps=1, workers=0)  # fmt: skip
    return out, pretrain(cfg, progress=False)


def test_pretraining_tasks_exclude_every_evaluation_task():
    tasks = pretrain_tasks()
    assert len(tasks) == 40 and not set(tasks) & set(HELD_OUT)
    assert set(mw.DEFAULT_TASKS) <= set(HELD_OUT) and set(mw.MT10) <= set(HELD_OUT)
    with pytest.raises(ValueError, match=r"\['reach-v3'\] are evaluation tasks"):
        PretrainConfig(tasks=("reach-wall-v3", "reach-v3"))


def test_base_is_an_ordinary_checkpoint_with_a_measured_budget(base):
    out, timing = base
    ckpt = resolve_base(out)
    assert ckpt == out / "train" / "step_000002" and resolve_base(ckpt) == ckpt
    saved = json.loads((out / "budget.json").read_text())
    assert saved["frames"] > 0 and saved["collect_s"] > 0 and saved["train_s"] > 0 and saved["steps"] == 2
    assert saved["tasks"] == ["handle-press-v3", "reach-wall-v3"] and saved["collect_frames_per_s"] > 0
    saved_model = json.loads((ckpt / "config.json").read_text())["model"]
    assert ModelConfig.from_dict(saved_model) == make_config("pi05")
    assert saved["train_s"] == training_seconds(ckpt)  # the checkpoint's own clock, kept over stopped sessions
    # A rerun reads the finished stages back (nothing is recollected or retrained).
    again = pretrain(PretrainConfig(out=str(out), tasks=tuple(saved["tasks"]), demos=1, steps=2, batch_size=4,
                                    warmup_steps=1, workers=0), progress=False)  # fmt: skip
    assert again["collect_s"] == saved["collect_s"] and again["train_s"] == saved["train_s"]
    with pytest.raises(FileNotFoundError, match="run `acot pretrain"):
        resolve_base(out / "nothing")


def test_acot_from_the_base_starts_both_experts_from_its_action_expert(base):
    """As from a real pi0.5: the EAR and the head get the base's action expert (its EMA weights), the VLM the base's
    VLM, IAR and AGP start fresh."""
    out, _ = base
    ckpt = resolve_base(out)
    source = load_file(str(ckpt / "ema.safetensors"))
    acot = ACoTPolicy(make_config("acot", "tiny"))
    report = load_pretrained(acot, ckpt)
    own = acot.state_dict()
    head = {k: v for k, v in source.items() if k.startswith("head.")}
    assert head and all(k.startswith(("backbone.", "head.")) for k in source)
    for name, tensor in head.items():
        torch.testing.assert_close(own[name], tensor, rtol=0, atol=0)
        torch.testing.assert_close(own["ear.denoiser." + name.removeprefix("head.")], tensor, rtol=0, atol=0)
    for name, tensor in source.items():
        torch.testing.assert_close(own[name], tensor, rtol=0, atol=0)
    ear = [k for k in own if k.startswith("ear.")]
    assert sorted(report.copied) == sorted(ear) and len(ear) == len(head)
    assert report.initialized and all(k.startswith(("iar.", "agp.")) for k in report.initialized)
    assert not report.missing and not report.mismatched and not report.unexpected
    assert "copied into the EAR" in (out / "acot_init_report.txt").read_text()


def test_the_exported_base_stands_in_for_its_checkpoint(base):
    """`acot pretrain` also exports the base (EMA weights, config, statistics: what a later machine keeps); --base
    takes the export, with the checkpoint's fingerprint, and an ACoT model starts from it exactly as from the
    checkpoint."""
    out, _ = base
    ckpt, export = resolve_base(out), out / "export"
    assert resolve_base(export) == export and not (export / "train_state.json").exists()
    assert base_fingerprint(export) == base_fingerprint(ckpt)
    policies = [ACoTPolicy(make_config("acot", "tiny")) for _ in range(2)]
    for policy, source in zip(policies, (ckpt, export), strict=True):
        torch.manual_seed(0)  # IAR and AGP start fresh: the same draws for both
        policy.load_state_dict({k: torch.randn_like(v) for k, v in policy.state_dict().items()})
        load_pretrained(policy, source)
    theirs = policies[1].state_dict()
    for name, tensor in policies[0].state_dict().items():
        torch.testing.assert_close(theirs[name], tensor, rtol=0, atol=0, msg=name)


def test_the_export_follows_the_base_it_was_made_from(base, tmp_path):
    """A base trained on (more steps) gets a new export; the same step keeps its own; anything else there stays."""
    out, _ = base
    ckpt = resolve_base(out)
    later = tmp_path / "train" / "step_000004"
    shutil.copytree(ckpt, later)
    export = export_base(later, tmp_path / "export")
    assert json.loads((export / "config.json").read_text())["exported_from"]["checkpoint"] == str(later)
    assert export_base(ckpt, export) == export
    assert json.loads((export / "config.json").read_text())["exported_from"]["checkpoint"] == str(ckpt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export", "train"]
    when = (export / "model.safetensors").stat().st_mtime_ns
    export_base(ckpt, export)
    assert (export / "model.safetensors").stat().st_mtime_ns == when  # already this step's export: not rewritten
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="mine exists and is not an export"):
        export_base(ckpt, tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    (tmp_path / "mine" / "config.json").write_text(json.dumps({"exported_from": "by hand"}))
    with pytest.raises(FileExistsError, match="mine exists and is not an export"):
        export_base(ckpt, tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_grid_cells_share_equal_trainings():
    cfg = GridConfig(models=("pi05", "acot", "acot_ref_noise"), ref_noise_std=(0.5, 0.25))
    names = {grid_cell(cfg, m, i, r, 0, "B").folder for m, i, r in cfg.rows()}
    # pi0.5's official recipe trains the LLM: official and trainable are one cell per start.
    pi05 = {n for n in names if n.startswith("pi05")}
    assert pi05 == {"pi05-scratch-llm_trained_seed0", "pi05-base-llm_trained_seed0"}
    assert "acot-base-llm_frozen_seed0" in names and "acot-base-llm_trained_seed0" in names
    assert "acot_ref_noise-scratch-llm_frozen-noise_0.5_0.25_seed0" in names
    assert len(names) == 2 + 4 + 4
    cell = grid_cell(cfg, "acot", "base", "official", 1, "B")
    assert (cell.init_from, cell.freeze_llm, cell.ref_noise_std) == ("B", True, ())
    assert grid_cell(cfg, "acot", "scratch", "trainable", 1, "B").init_from == ""
    with pytest.raises(ValueError, match="baseline 'pi0' must be one of"):
        GridConfig(baseline="pi0")
    with pytest.raises(ValueError, match="recipes"):
        GridConfig(recipes=("frozen",))


def test_grid_tables_show_a_training_of_two_recipes_once():
    cfg = GridConfig(models=("pi05", "acot"), inits=("scratch", "base"), recipes=("official", "trainable"),
                     seeds=(0,), tasks=("reach-v3",), resamples=200)  # fmt: skip
    errors = {"heldout": "h", "frames": 4, "errors": {"head": 0.5, "reference": 0.25, "reference_rms": [0.5]}}
    results = {}
    for k, (model, init, recipe) in enumerate(cfg.rows()):
        outcomes = {("reach-v3", e): (e + k) % 3 == 0 for e in range(12)}
        results[(model, init, recipe)] = [{"outcomes": outcomes, "timing": {"train_s": 60.0, "eval_s": 6.0},
                                           "action_errors": errors}]  # fmt: skip
    # ACoT all trainable from the base wins 4 configurations its official run loses and loses 2 it wins.
    results[("acot", "base", "trainable")][0]["outcomes"] = {("reach-v3", e): e % 2 == 0 for e in range(12)}
    table, numbers = grid_tables(cfg, results)
    lines = table.splitlines()
    # pi0.5 trains its LLM under both recipes: one training, so one line in each of the three tables ...
    assert sum(line.startswith("| pi05 | base | trained |") for line in lines) == 2  # success, action errors
    assert sum(line.startswith("| pi05 | scratch | trained |") for line in lines) == 2
    assert sum(line.startswith("| pi05 | trained |") for line in lines) == 1  # the base's effect
    # ... while ACoT's two recipes are two trainings, each listed.
    assert sum(line.startswith("| acot | base | frozen |") for line in lines) == 2
    assert sum(line.startswith("| acot | base | trained |") for line in lines) == 2
    assert [line.startswith(("| acot | frozen |", "| acot | trained |")) for line in lines].count(True) == 2
    # The numbers keep a row per recipe, so every recipe's comparison finds its baseline.
    assert [(r["model"], r["init"], r["recipe"]) for r in numbers["rows"]] == cfg.rows()
    assert all("vs_baseline" in r for r in numbers["rows"] if r["model"] == "acot")
    assert len(numbers["base_effect"]) == 4 and len(numbers["action_errors"]) == 8
    # Each action-error row names the data its frames came from.
    assert {e["frames"] for e in numbers["action_errors"]} == {"h"}
    assert sum(line.startswith("| acot | base | frozen |") and line.endswith("| h |") for line in lines) == 1
    # The recipe's effect pairs ACoT's two trainings of one start (pi0.5's recipes are one training: no row).
    effect = {(e["model"], e["init"]): e for e in numbers["recipe_effect"]}
    assert sorted(effect) == [("acot", "base"), ("acot", "scratch")]
    a, b = (np.array([[results[("acot", "base", r)][0]["outcomes"][("reach-v3", e)] for e in range(12)]])
            for r in ("trainable", "official"))  # fmt: skip
    mc = effect[("acot", "base")]["mcnemar"]
    assert (mc["a_only"], mc["b_only"]) == (int((a & ~b).sum()), int((~a & b).sum())) == (4, 2)
    assert effect[("acot", "base")]["difference"]["mean"] == pytest.approx(a.mean() - b.mean())
    assert "| acot | base | +16.7 [" in table and "| 4 / 2 | 0.688 |" in table
    assert "| model | start | trainable - official [95% CI] | only trainable / only official | McNemar p |" in lines


@pytest.fixture(scope="module")
def finished_grid(base, tmp_path_factory):
    out, _ = base
    root = tmp_path_factory.mktemp("grid")
    cfg = GridConfig(out=str(root / "grid"), models=("pi05", "acot"), inits=("scratch", "base"),
                     recipes=("official",), seeds=(0,), base=str(out), tasks=("reach-v3",), demos=1, budget=TINY,
                     heldout_demos=1, heldout_frames=4, resamples=200)  # fmt: skip
    return cfg, grid(cfg, progress=False)


def test_grid_trains_evaluates_pairs_and_resumes(finished_grid, tmp_path, monkeypatch):
    cfg, result = finished_grid
    cells = Path(cfg.out) / "cells"
    assert sorted(p.name for p in cells.iterdir()) == [
        "acot-base-llm_frozen_seed0",
        "acot-scratch-llm_frozen_seed0",
        "pi05-base-llm_trained_seed0",
        "pi05-scratch-llm_trained_seed0",
    ]
    # The base cells started from the base: the ACoT EAR copied from its action expert.
    init = json.loads((cells / "acot-base-llm_frozen_seed0" / "train" / "init_report.json").read_text())
    assert init["copied"] and not (cells / "acot-scratch-llm_frozen_seed0" / "train" / "init_report.json").exists()
    frozen = json.loads((cells / "acot-base-llm_frozen_seed0" / "train" / "step_000002" / "config.json").read_text())
    assert frozen["model"]["freeze_llm"] is True
    # Every model was evaluated on the same episode configurations.
    for cell in cells.iterdir():
        episodes = json.loads((cell / "eval" / "results.json").read_text())["episodes"]
        assert [(e["task"], e["episode"]) for e in episodes] == [("reach-v3", 0), ("reach-v3", 1)]
    table = result["table"]
    rows = {(r["model"], r["init"]): r for r in result["numbers"]["rows"]}
    assert set(rows) == {("pi05", "scratch"), ("acot", "scratch"), ("pi05", "base"), ("acot", "base")}
    assert "vs_baseline" in rows[("acot", "base")] and "vs_baseline" not in rows[("pi05", "base")]
    assert "the base's effect" in table and "### action errors" in table
    assert (Path(cfg.out) / "finetune.md").read_text().endswith(table)
    # A base row's cost counts the base's measured pretraining, read from its budget.json (the quickstart shows it).
    spent = json.loads((Path(cfg.base) / "budget.json").read_text())
    assert result["numbers"]["base_min"] == pytest.approx((spent["collect_s"] + spent["train_s"]) / 60)
    errors = json.loads((cells / "acot-base-llm_frozen_seed0" / "action_errors.json").read_text())["errors"]
    # The EAR's error per action dim (the noise scale of acot_ref_noise) averages back to its overall error.
    assert len(errors["reference_rms"]) == 4
    assert sum(x * x for x in errors["reference_rms"]) / 4 == pytest.approx(errors["reference"], rel=1e-6)
    # A rerun reads every cell back: nothing trains or evaluates again.
    _no_work(monkeypatch)
    assert grid(cfg, progress=False)["table"] == table
    # Cells run before records existed are recorded from their folders, still without any work.
    again = dataclasses.replace(cfg, records=str(tmp_path / "again"))
    assert grid(again, progress=False)["table"] == table
    assert sorted(p.name for p in (tmp_path / "again").iterdir()) == sorted(f"{p.name}.json" for p in cells.iterdir())
    # Results of other episode configurations are never compared.
    with pytest.raises(RecordError, match=r"made under other settings \(episodes: recorded .*'episodes': 2"):
        grid(dataclasses.replace(cfg, budget=dataclasses.replace(TINY, eval_episodes=3)), progress=False)
    assert grid(dataclasses.replace(cfg, plan=True), progress=False)["cells"]


def _no_work(monkeypatch):
    import acot.eval.rollout
    import acot.sim.collect
    import acot.training.train

    monkeypatch.setattr(acot.training.train, "train", lambda *a, **k: pytest.fail("trained a recorded cell"))
    monkeypatch.setattr(acot.eval.rollout, "evaluate", lambda *a, **k: pytest.fail("evaluated a recorded cell"))
    monkeypatch.setattr(acot.sim.collect, "collect", lambda *a, **k: pytest.fail("collected for a recorded cell"))


def test_a_report_rebuilds_from_committed_records_alone(finished_grid, tmp_path, monkeypatch):
    """The runs are lost with the machine; the records (small JSON, committed) rebuild the same report on a fresh
    clone, and a record made under other settings, or from other data or another base, is refused by name."""
    cfg, result = finished_grid
    robust = dataclasses.replace(cfg, robustness_level=1, robustness_episodes=1)
    robust_table = grid(robust, progress=False)["table"]
    assert robust_table.startswith(result["table"]) and "### robustness (level 1, 1 episodes" in robust_table
    records = tmp_path / "records"
    shutil.copytree(Path(cfg.out) / "records", records)
    saved = {p.name: p.read_text() for p in records.iterdir()}
    assert sorted(saved) == [f"{c}.json" for c in sorted(p.name for p in (Path(cfg.out) / "cells").iterdir())]
    record = json.loads(saved["acot-base-llm_frozen_seed0.json"])
    assert record["key"]["init"] == "base" and len(record["key"]["base"]) == 16 and record["key"]["data"]
    assert [o[:2] for o in record["outcomes"]] == [["reach-v3", 0], ["reach-v3", 1]]
    assert record["timing"]["train_s"] > 0 and set(record["action_errors"]) == {"heldout", "frames", "errors"}
    fresh = dataclasses.replace(cfg, out=str(tmp_path / "fresh"), base=str(tmp_path / "no-base"), records=str(records))
    _no_work(monkeypatch)
    assert grid(fresh, progress=False)["table"] == result["table"]
    assert grid(dataclasses.replace(fresh, robustness_level=1, robustness_episodes=1), progress=False)["table"] == (
        robust_table
    )
    assert {p.name: p.read_text() for p in records.iterdir()} == saved  # read, never rewritten
    # The reports can go elsewhere (beside committed records); without the base here, its cost is unknown.
    moved = grid(dataclasses.replace(fresh, reports=str(tmp_path / "reports")), progress=False)
    assert json.loads((tmp_path / "reports" / "finetune.json").read_text())["base_min"] is None
    assert (tmp_path / "reports" / "finetune.md").read_text().endswith(moved["table"])
    bad = tmp_path / "bad-base"
    bad.mkdir()
    cases = {"{not json": "not valid JSON",
             "[1, 2]": "expected a JSON object at the top level, got list",  # valid JSON, not pretrain's object
             '{"collect_s": "fast", "train_s": 60}': "collect_s and train_s must be numbers"}  # fmt: skip
    for text, problem in cases.items():
        (bad / "budget.json").write_text(text)
        with pytest.warns(UserWarning, match=rf"cost is left out of the report: [^ ]*budget.json: {problem}") as got:
            assert grid(dataclasses.replace(fresh, base=str(bad)), progress=False)["numbers"]["base_min"] is None
        assert [str(w.message).count("budget.json") for w in got] == [1], "the file is named once"
    with pytest.raises(ValueError, match=r"--reports .*finetune.md is a file, not a folder"):
        grid(dataclasses.replace(fresh, reports=str(tmp_path / "reports" / "finetune.md")), progress=False)
    with pytest.raises(RecordError, match=r"lacks its robustness rates \(level2_episodes1\), and the cell's"):
        grid(dataclasses.replace(fresh, robustness_level=2, robustness_episodes=1), progress=False)
    # Another training budget: the record names what differs.
    with pytest.raises(RecordError, match=r"pi05-scratch-llm_trained_seed0.json was made under other settings "
                                          r"\(budget: recorded .*'steps': 2"):  # fmt: skip
        grid(dataclasses.replace(fresh, budget=dataclasses.replace(TINY, steps=3)), progress=False)
    # Records of two datasets in one report.
    other = json.loads(saved["acot-scratch-llm_frozen_seed0.json"])
    other["key"]["data"] = "0" * 16
    (records / "acot-scratch-llm_frozen_seed0.json").write_text(json.dumps(other))
    with pytest.raises(RecordError, match="records come from different data"):
        grid(fresh, progress=False)
    # Data on this machine that is not the records' data (here: the original data with one parquet changed).
    (records / "acot-scratch-llm_frozen_seed0.json").write_text(saved["acot-scratch-llm_frozen_seed0.json"])
    data = tmp_path / "fresh" / "data"
    shutil.copytree(Path(cfg.out) / "data", data)
    next((data / "data").rglob("*.parquet")).write_bytes(b"other")
    with pytest.raises(RecordError, match=r"made under other settings \(data: recorded"):
        grid(fresh, progress=False)
    shutil.rmtree(data)
    # A record without the held-out measurement, whose checkpoint is gone, is not trained again silently.
    bare = {k: v for k, v in json.loads(saved["pi05-base-llm_trained_seed0.json"]).items() if k != "action_errors"}
    (records / "pi05-base-llm_trained_seed0.json").write_text(json.dumps(bare))
    with pytest.raises(RecordError, match="pi05-base-llm_trained_seed0.json lacks action errors"):
        grid(fresh, progress=False)
    with pytest.raises(RecordError, match=r"--records .*seed0.json is a file, not a folder"):
        grid(dataclasses.replace(fresh, records=str(records / "pi05-base-llm_trained_seed0.json")), progress=False)
    (records / "pi05-base-llm_trained_seed0.json").write_text("{not json")
    with pytest.raises(RecordError, match="pi05-base-llm_trained_seed0.json: not valid JSON"):
        grid(fresh, progress=False)


def test_grid_command_line(tmp_path, capsys):
    from acot.cli import main

    main(["grid", "reference", "--out", str(tmp_path), "--inits", "scratch", "--seeds", "0", "--plan"])
    printed = capsys.readouterr().out
    assert "acot_ref_sample-scratch-llm_frozen_seed0" in printed and "4 cells; to run 4" in printed
    assert not Path(tmp_path, "cells").exists()


def test_a_measured_noise_scale_reaches_the_noisy_truth_model_only():
    measured = Cell("n", "acot_ref_noise", ref_noise_std=(0.5, 0.25)).model_config()
    assert measured.head_reference.noise_std == (0.5, 0.25)
    preset = Cell("n", "acot_ref_noise").model_config().head_reference
    assert preset == make_config("acot_ref_noise").head_reference
    teacher = Cell("t", "acot", ref_noise_std=(0.5,)).model_config()
    assert teacher.head_reference.mode == "teacher" and teacher.head_reference.noise_std == ()


def test_an_interrupted_base_training_keeps_the_collection_budget(tmp_path, monkeypatch):
    """The collection's wall-clock is measured once (a resumed run finds the data): it must be on disk before
    training starts, or a training killed mid-way loses it for good."""
    import acot.experiments.cells

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(acot.experiments.cells, "train_cell", interrupted)
    cfg = PretrainConfig(out=str(tmp_path), tasks=("handle-press-v3",), demos=1, steps=2, batch_size=4,
                         warmup_steps=1, workers=0)  # fmt: skip
    with pytest.raises(KeyboardInterrupt):
        pretrain(cfg, progress=False)
    saved = json.loads((tmp_path / "budget.json").read_text())
    assert saved["collect_s"] > 0 and saved["frames"] > 0 and "train_s" not in saved


def test_the_lora_grid_pairs_lora_with_the_official_fine_tuning(tmp_path, capsys):
    """`acot grid lora`: LoRA cells beside the finetune grid's official cells (whose committed records it reads),
    and a LoRA-minus-official table paired by configuration and over seeds, with samples/s and estimated memory."""
    from acot.cli import main
    from acot.experiments.grid import GRIDS

    main(["grid", "lora", "--out", str(tmp_path), "--base", "results/base", "--records", "results/research", "--plan"])
    printed = capsys.readouterr().out
    assert "acot-base-lora_seed0" in printed and "pi05-base-lora_seed2" in printed
    cell = grid_cell(GRIDS["lora"], "acot", "base", "lora", 0, base="results/base")
    model = cell.model_config()
    assert model.lora_llm.rank == 16 and model.lora_experts.rank == 32 and cell.lora == "llm,experts"
    key = cell_key(GRIDS["lora"], cell, "base", "d", "b")
    assert key["lora"] == "llm,experts"
    official = grid_cell(GRIDS["lora"], "acot", "base", "official", 0)
    assert "lora" not in cell_key(GRIDS["lora"], official, "base", "d", "b")  # the finetune grid's keys unchanged
    rng = np.random.default_rng(0)
    configs = [("reach-v3", e) for e in range(20)]

    def runs(p: float, seconds: float) -> list[dict]:
        return [{"outcomes": {c: bool(rng.random() < p) for c in configs}, "timing": {"train_s": seconds * (1 + s)}}
                for s in range(3)]  # fmt: skip

    cfg = dataclasses.replace(GRIDS["lora"], models=("pi05",), tasks=("reach-v3",), resamples=100,
                              budget=dataclasses.replace(GRIDS["lora"].budget, steps=10, batch_size=4))  # fmt: skip
    rows = {("pi05", "base", "official"): runs(0.9, 60.0), ("pi05", "base", "lora"): runs(0.2, 30.0)}
    text, numbers = grid_tables(cfg, rows)
    (row,) = numbers["lora_effect"]
    assert row["difference"]["mean"] < -0.4 and row["seeds"]["mean"] < -0.4 and row["seeds"]["p_holm"] is not None
    assert row["samples_per_s"] == pytest.approx([40 / (30 * 2), 40 / (60 * 2)])
    assert row["peak_mib"][0] < row["peak_mib"][1]
    assert "### LoRA's effect" in text and "| pi05 | base |" in text
    # The research page's block shows the same row at the seed level, from the report's numbers.
    from acot.experiments import docs

    (tmp_path / docs.REPORTS).mkdir(parents=True)
    (tmp_path / docs.REPORTS / "lora.json").write_text(json.dumps(numbers, default=float))
    block = docs.reports(tmp_path).splitlines()
    table = block[next(i for i, x in enumerate(block) if x.startswith("LoRA minus the official")) :]
    (line,) = [x for x in table if x.startswith("| pi05 | base | ")]
    cells = [c.strip() for c in line.split("|")[1:-1]]
    assert cells[2].startswith(f"{100 * row['seeds']['mean']:+.1f} [") and cells[4] == f"{row['seeds']['p_holm']:.2g}"
    assert cells[7] == f"{row['samples_per_s'][0]:.1f} / {row['samples_per_s'][1]:.1f}"
    assert cells[8] == f"{row['peak_mib'][0]:.0f} / {row['peak_mib'][1]:.0f}"


def test_each_action_error_row_averages_one_set_of_frames(tmp_path):
    """Rows may read their frames from different data (the table names each row's); one row's seeds may not."""
    root = Path(__file__).resolve().parent.parent
    records = tmp_path / "records"
    records.mkdir()
    for name, fp in [("acot-base-llm_frozen_seed0", "x"), ("acot-base-llm_frozen_seed2", "x"),
                     ("acot_ear-base-llm_frozen_seed0", "y"), ("acot_ear-base-llm_frozen_seed2", "y")]:  # fmt: skip
        record = json.loads((root / "results" / "research" / f"{name}.json").read_text())
        record["action_errors"]["heldout"] = fp
        (records / f"{name}.json").write_text(json.dumps(record))
    cfg = GridConfig(out=str(tmp_path), models=("acot", "acot_ear"), inits=("base",), recipes=("official",),
                     baseline="acot", seeds=(0, 2), base=str(root / "results" / "base"), records=str(records),
                     heldout_demos=10, resamples=200)  # fmt: skip
    result = grid(cfg, progress=False)
    assert {(e["model"], e["frames"]) for e in result["numbers"]["action_errors"]} == {("acot", "x"), ("acot_ear", "y")}
    assert "| acot_ear | base | frozen |" in result["table"] and "| y |" in result["table"]
    record = json.loads((records / "acot-base-llm_frozen_seed2.json").read_text())
    record["action_errors"]["heldout"] = "y"
    (records / "acot-base-llm_frozen_seed2.json").write_text(json.dumps(record))
    with pytest.raises(RecordError, match=r"acot/base/official measured action errors on different held-out data"):
        grid(cfg, progress=False)
