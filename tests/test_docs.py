"""The docs: generated blocks match the committed records, README stays short, and what it names exists."""

import json
import re
import shutil
from pathlib import Path

import pytest

from acot import cli
from acot.experiments import docs
from acot.experiments.records import RecordError

ROOT = Path(__file__).resolve().parents[1]


def test_generated_blocks_match_the_committed_records():
    assert docs.stale_pages(ROOT) == [], "run `acot docs` and commit the result"


@pytest.fixture
def copy(tmp_path):
    for page in docs.PAGES:
        (tmp_path / page).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / page, tmp_path / page)
    shutil.copytree(ROOT / docs.RECORDS, tmp_path / docs.RECORDS, ignore=shutil.ignore_patterns("reports"))
    return tmp_path


def test_a_changed_record_makes_the_page_stale_and_acot_docs_rewrites_it(copy):
    record = copy / docs.RECORDS / "acot_iar-scratch-llm_frozen_seed1.json"
    data = json.loads(record.read_text())
    data["outcomes"] = [[t, e, False] for t, e, _ in data["outcomes"]]  # every episode of one seed fails
    record.write_text(json.dumps(data))
    assert docs.stale_pages(copy) == ["README.md"]
    assert docs.write_pages(copy) == ["README.md"]
    assert docs.stale_pages(copy) == []
    rates = []
    for seed in (0, 2):
        outcomes = json.loads((record.with_name(f"acot_iar-scratch-llm_frozen_seed{seed}.json")).read_text())[
            "outcomes"
        ]
        rates.append(sum(s for *_, s in outcomes) / len(outcomes))
    table = (copy / "README.md").read_text().splitlines()
    row = next(line for line in table if line.startswith("| acot_iar | scratch | frozen"))
    assert row.split(" | ")[3].startswith(f"{100 * sum(rates) / 3:.1f} [")  # seed 1 now counts 0


def test_a_missing_record_or_an_unknown_block_is_named(copy):
    (copy / docs.RECORDS / "pi05-base-llm_trained_seed2.json").unlink()
    with pytest.raises(RecordError, match="pi05-base-llm_trained_seed2.json: missing"):
        docs.stale_pages(copy)
    with pytest.raises(ValueError, match="unknown generated block 'nope'"):
        docs.render("<!-- generated: nope (acot docs) -->\n<!-- end generated -->\n", copy)


def test_readme_is_short_and_names_only_commands_and_files_that_exist():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 350
    verbs = set(re.findall(r"(?:\.venv/bin/acot|acot\.cli|^acot) ([a-z][a-z-]*)", text, flags=re.M))
    known = {*cli.COMMANDS, *cli.RAW, "bench"}
    assert verbs and verbs <= known, sorted(verbs - known)
    for link in re.findall(r"\]\(([^)#]+)\)", text):
        if "://" not in link:
            assert (ROOT / link).exists(), link
    assert not re.search(r"\bissue \d+|\b[0-9a-f]{7}\b(?=[ ,;)])", text), "no issue numbers or commit hashes"
