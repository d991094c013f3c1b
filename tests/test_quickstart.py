"""A shortened quickstart pipeline end to end: every artifact of the report exists and is well-formed."""

import dataclasses
import json

import av
import pytest

from acot.experiments.ablate import AblateConfig, ablate
from acot.experiments.cells import Budget
from acot.experiments.quickstart import QuickstartConfig, quickstart


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("qs")
    budget = Budget(steps=4, batch_size=4, warmup_steps=1, eval_episodes=1, max_steps=12, workers=1, videos=1)
    cfg = QuickstartConfig(
        out=str(out),
        tasks=("reach-v3", "drawer-close-v3"),
        demos=1,
        budget=budget,
        research=(str(out / "no_grid.json"),),
    )
    return cfg, quickstart(cfg, progress=False)


def test_quickstart_writes_every_artifact(short_run):
    cfg, result = short_run
    root = __import__("pathlib").Path(cfg.out)
    report = (root / "report.md").read_text()
    for model in cfg.models:
        assert f"| {model} |" in report
        run = root / f"{model}_seed0"
        assert (run / "train/step_000004/ema.safetensors").is_file()
        assert (run / "train/tensorboard").is_dir()
        ev = json.loads((run / "eval/results.json").read_text())
        assert ev["summary"]["overall"]["episodes"] == 2 and len(ev["episodes"]) == 2
        for task in cfg.tasks:
            with av.open(str(run / f"eval/videos/{task}_ep000.mp4")) as video:
                assert sum(1 for _ in video.decode(video=0)) >= 2
            assert (run / f"eval/plots/{task}_ep000.png").read_bytes()[:4] == b"\x89PNG"
        assert "| **overall** |" in (run / "eval/report.md").read_text()
    assert (root / "training_curves.png").read_bytes()[:4] == b"\x89PNG"
    saved = json.loads((root / "results.json").read_text())
    assert set(saved["results"]) == set(cfg.models) and saved["timing"]["total_s"] > 0
    assert (root / "data/meta/acot_norm_stats.json").is_file()
    assert "## Which recipe wins" in report and "were not found" in report  # no grid was run for this one


def grid_row(model: str, init: str, overall: float, versus: tuple[float, float, float] | None, p=0.01) -> dict:
    """A report row; VERSUS (mean, low, high) is both the pooled and the seed-level difference, P the seed-level p."""
    row = {"model": model, "init": init, "recipe": "official", "frozen_llm": model != "pi05", "train_min": 20.0,
           "eval_min": 5.0, "overall": {"mean": overall, "ci95": [overall - 0.1, overall + 0.1]}}  # fmt: skip
    if versus:
        row["vs_baseline"] = {"mean": versus[0], "ci95": list(versus[1:])}
        row["vs_baseline_seeds"] = {"mean": versus[0], "ci95": list(versus[1:]), "p": p, "seeds": 3}
    return row


def test_the_report_says_which_recipe_wins_and_its_cost(tmp_path):
    from acot.experiments.tables import recipe_section
    from acot.files import write_json

    grid = tmp_path / "finetune.json"
    rows = [grid_row("pi05", "scratch", 0.5, None), grid_row("acot", "scratch", 0.52, (0.02, -0.05, 0.09), p=0.4),
            grid_row("pi05", "base", 0.6, None),
            grid_row("acot", "base", 0.75, (0.15, 0.05, 0.25), p=0.01)]  # fmt: skip
    write_json(grid, {"rows": [*rows, grid_row("pi05", "base", 0.6, None)], "seeds": [0, 1, 2], "configs": 150,
                      "base_min": 100.0})  # fmt: skip
    text = "\n".join(recipe_section([grid], 60.0, 49.0))
    assert text.count("| pi05 | base |") == 1  # pi0.5's one training under both recipes is listed once
    assert (
        "| acot | base | frozen | 75.0 [65.0, 85.0] | +15.0 [+5.0, +25.0] | +15.0 [+5.0, +25.0], p 0.01 | "
        "125 (base 100) |" in text
    )
    assert "| acot | scratch | frozen | 52.0 [42.0, 62.0] | +2.0 [-5.0, +9.0] | +2.0 [-5.0, +9.0], p 0.4 | 25 |" in text
    # Holm over the section's 2 comparisons: 2 x 0.01 = 0.02 wins; its cost counts the base's pretraining.
    assert "Verdict over the 2 seed-level comparisons above, Holm-adjusted:" in text
    assert (
        "**acot from base, LLM frozen** (finetune.json) beats the baseline: paired over seeds +15.0 [+5.0, +25.0] "
        "points (Holm-adjusted p 0.02)" in text
    )
    assert "does not fit the 60-minute budget" in text
    assert "**acot from scratch" not in text  # under either LLM
    # A p that wins alone loses once the family grows: 0.03 x 2 = 0.06.
    rows[3] = grid_row("acot", "base", 0.75, (0.15, 0.05, 0.25), p=0.03)
    write_json(grid, {"rows": rows, "seeds": [0, 1, 2], "configs": 150, "base_min": 100.0})
    assert "**No ACoT recipe beats the baseline**" in "\n".join(recipe_section([grid], 60.0, 49.0))
    # A positive pooled interval alone is no win: the seed-level p decides (a lucky seed is not evidence).
    rows[3] = grid_row("acot", "base", 0.75, (0.15, 0.05, 0.25), p=0.2)
    write_json(grid, {"rows": rows, "seeds": [0, 1, 2], "configs": 150, "base_min": 100.0})
    assert "**No ACoT recipe beats the baseline**" in "\n".join(recipe_section([grid], 60.0, 49.0))
    # Several reports (a grid run here, the committed ones): each is listed with its own rows and its own base
    # cost (base_min), reports not found are skipped, and a win in any one is named; the family is all of them.
    other = tmp_path / "finetune_base.json"
    won = [grid_row("pi05", "base", 0.6, None), grid_row("acot", "base", 0.8, (0.2, 0.1, 0.3), p=0.001)]
    write_json(other, {"rows": won, "seeds": [0, 1, 2], "configs": 150, "base_min": 10.0})
    text = "\n".join(recipe_section([tmp_path / "absent.json", grid, other], 60.0, 49.0))
    assert f"report {grid} (seeds [0, 1, 2]" in text and f"report {other} (seeds [0, 1, 2]" in text
    assert "absent" not in text and "Verdict over the 3 seed-level comparisons" in text
    assert (
        "| acot | base | frozen | 80.0 [70.0, 90.0] | +20.0 [+10.0, +30.0] | +20.0 [+10.0, +30.0], p 0.001 | "
        "35 (base 10) |" in text
    )
    assert (
        "**acot from base, LLM frozen** (finetune_base.json) beats the baseline" in text
        and "(Holm-adjusted p 0.003)" in text
    )
    assert "35 min per model, which fits" in text and "No ACoT recipe" not in text
    # A training two reports share with the same numbers is one comparison, named with both reports.
    write_json(tmp_path / "copy.json", {"rows": won, "seeds": [0, 1, 2], "configs": 150, "base_min": 10.0})
    text = "\n".join(recipe_section([other, tmp_path / "copy.json"], 60.0, 49.0))
    assert "Verdict over the 1 seed-level comparisons" in text
    assert (
        "**acot from base, LLM frozen** (finetune_base.json, copy.json) beats" in text
        and "(Holm-adjusted p 0.001)" in text
    )
    # A one-seed report has no seed-level p: it is listed and never declares a win.
    one = tmp_path / "one_seed.json"
    write_json(one, {"rows": [won[0], grid_row("acot", "base", 0.8, (0.2, 0.1, 0.3), p=None)], "seeds": [0],
                     "configs": 150, "base_min": 10.0})  # fmt: skip
    text = "\n".join(recipe_section([one], 60.0, 49.0))
    assert "+20.0 [+10.0, +30.0], p - |" in text and "**No ACoT recipe beats the baseline**" in text
    # A report that does not record its base's cost (base_min null) claims no cost for its base rows: it never
    # borrows another base's, and never says a win fits the budget.
    write_json(other, {"rows": won, "seeds": [0, 1, 2], "configs": 150, "base_min": None})
    text = "\n".join(recipe_section([other], 60.0, 49.0))
    assert "| 25 + base (not recorded) |" in text
    assert (
        "beats the baseline: paired over seeds +20.0 [+10.0, +30.0] points (Holm-adjusted p 0.001), at a cost "
        "this report cannot give" in text
    )
    assert "min per model" not in text
    # A report an older `acot grid` wrote (no seed-level statistics) is named and left out.
    old = dict(won[1])
    old.pop("vs_baseline_seeds")
    write_json(other, {"rows": [won[0], old], "seeds": [0, 1, 2], "configs": 150, "base_min": 10.0})
    with pytest.warns(UserWarning, match="no seed-level statistics"):
        text = "\n".join(recipe_section([other], 60.0, 49.0))
    assert "rebuild it from its records" in text and "| acot |" not in text
    none = "\n".join(recipe_section([tmp_path / "absent.json"], 60.0, 49.0))
    assert f"its reports ({tmp_path / 'absent.json'}) were not found" in none
    # Unreadable numbers leave the section out with the reason; the report still comes and the file is untouched.
    missing = json.dumps({"rows": [{"model": "acot"}], "seeds": [0]})
    for broken, reason in (('{"rows": [', "not valid JSON"), (missing, "malformed field (KeyError: 'init')")):
        grid.write_text(broken)
        with pytest.warns(UserWarning, match="recipe section leaves out"):
            text = "\n".join(recipe_section([grid], 60.0, 49.0))
        assert f"({grid}) could not be read" in text and reason in text
        assert "| acot |" not in text and grid.read_text() == broken


def test_quickstart_resumes_without_recomputing(short_run, monkeypatch):
    import acot.eval.rollout
    import acot.sim.collect
    import acot.training.train

    cfg, first = short_run
    monkeypatch.setattr(acot.training.train, "train", lambda *a, **k: pytest.fail("trained a finished cell"))
    monkeypatch.setattr(acot.eval.rollout, "evaluate", lambda *a, **k: pytest.fail("evaluated a finished cell"))
    monkeypatch.setattr(acot.sim.collect, "collect", lambda *a, **k: pytest.fail("collected again"))
    again = quickstart(cfg, progress=False)
    assert again["table"] == first["table"]
    # The report keeps the wall-clock of the run that did the work, not the rerun's seconds.
    assert again["timing"] == first["timing"] and again["timing"]["collect_s"] > 0
    for model in cfg.models:
        assert again["results"][model]["timing"] == first["results"][model]["timing"]
        assert first["results"][model]["timing"]["train_s"] > 0


def test_ablate_reuses_cells_and_prints_tables(short_run, tmp_path):
    cfg, _ = short_run
    abl = AblateConfig(out=str(tmp_path / "abl"), tables=("modules",), seeds=(0, 1), tasks=cfg.tasks[:1], demos=1,
                       budget=cfg.budget)  # fmt: skip
    tables = ablate(abl, progress=False)
    rows = tables["modules"].splitlines()
    assert [r.split("|")[1].strip() for r in rows[2:]] == ["baseline", "+EAR", "+IAR", "+EAR+IAR"]
    assert all(r.split("|")[-2].strip() == "2" for r in rows[2:])  # two seeds per row
    assert (tmp_path / "abl/ablations.md").is_file()
    # A subset of rows reads the finished cells back.
    some = ablate(dataclasses.replace(abl, cells=("baseline", "+EAR+IAR")), progress=False)["modules"].splitlines()
    assert [r.split("|")[1].strip() for r in some[2:]] == ["baseline", "+EAR+IAR"] and some[2] == rows[2]
    with pytest.raises(ValueError, match="unknown ablation"):
        AblateConfig(tables=("nope",))
    with pytest.raises(ValueError, match="in none of the tables"):
        AblateConfig(tables=("modules",), cells=("600M head",))
