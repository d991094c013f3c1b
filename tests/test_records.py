"""Cell records: content fingerprints, the settings check and the one-dataset-one-base rule (the grid's use of them
is in test_research.py)."""

import json

import pytest
import torch
from safetensors.torch import save_file

from acot.experiments.records import (
    RecordError,
    agreed_fingerprints,
    base_fingerprint,
    check_key,
    data_fingerprint,
    read_record,
    record_result,
    write_record,
)


def _dataset(root, actions=b"a"):
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text('{"fps": 10}')
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000" / "file-000.parquet").write_bytes(actions)
    (root / "videos").mkdir()
    return root


def test_fingerprints_follow_the_demonstrations_not_the_videos_or_the_path(tmp_path):
    a = _dataset(tmp_path / "a")
    fp = data_fingerprint(a)
    assert len(fp) == 16 and data_fingerprint(_dataset(tmp_path / "b")) == fp
    (a / "videos" / "x.mp4").write_bytes(b"re-encoded")
    assert data_fingerprint(a) == fp
    assert data_fingerprint(_dataset(tmp_path / "c", b"other actions")) != fp
    (a / "meta" / "info.json").write_text('{"fps": 20}')
    assert data_fingerprint(a) != fp
    with pytest.raises(RecordError, match="not a collected dataset"):
        data_fingerprint(tmp_path / "missing")


def _weights(folder, name, tensors, **metadata):
    folder.mkdir(exist_ok=True)
    save_file(tensors, str(folder / name), metadata=metadata or None)
    return folder


def test_the_base_fingerprint_follows_the_weights_init_from_loads(tmp_path):
    """A step folder's EMA weights (not its raw weights) and an exported policy holding them agree; file metadata
    and the raw weights do not count, any value does."""
    ema = {"head.w": torch.arange(6.0).reshape(2, 3), "head.b": torch.zeros(2, dtype=torch.bfloat16)}
    step = _weights(tmp_path / "step", "ema.safetensors", ema)
    _weights(step, "model.safetensors", {"head.w": torch.ones(2, 3), "head.b": torch.ones(2, dtype=torch.bfloat16)})
    for f in ("optimizer.safetensors", "train_state.json", "config.json", "norm_stats.json"):
        (step / f).write_text("{}")
    export = _weights(tmp_path / "export", "model.safetensors", ema, source=str(step))
    for f in ("config.json", "norm_stats.json"):
        (export / f).write_text("{}")
    fp = base_fingerprint(step)
    assert len(fp) == 16 and base_fingerprint(export) == fp
    _weights(step, "model.safetensors", {"head.w": torch.full((2, 3), 7.0)})  # the raw weights are not loaded
    assert base_fingerprint(step) == fp
    changed = {**ema, "head.w": ema["head.w"] + 1e-3}
    assert base_fingerprint(_weights(export, "model.safetensors", changed)) != fp
    renamed = {"head.v" if k == "head.w" else k: v for k, v in ema.items()}
    assert base_fingerprint(_weights(export, "model.safetensors", renamed)) != fp
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordError, match="empty: no base weights to fingerprint"):
        base_fingerprint(tmp_path / "empty")
    (export / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(RecordError, match="export: no base weights to fingerprint"):
        base_fingerprint(export)


KEY = {"model": "acot", "seed": 1, "budget": {"steps": 2000}, "data": "d" * 16, "base": "b" * 16}


def test_a_record_round_trips_and_refuses_other_settings(tmp_path):
    path = tmp_path / "acot-base-llm_frozen_seed1.json"
    result = {"timing": {"train_s": 3.0}, "outcomes": {("reach-v3", 1): True, ("reach-v3", 0): False},
              "action_errors": {"heldout": "h", "frames": 4, "errors": {"head": 0.5}}}  # fmt: skip
    written = write_record(path, KEY, result)
    record = read_record(path)
    assert record == written and record["cell"] == path.stem and record["outcomes"][0] == ["reach-v3", 0, False]
    back = record_result(record)
    assert back["outcomes"] == result["outcomes"] and back["action_errors"] == result["action_errors"]
    check_key(path, record, dict(KEY))
    check_key(path, record, KEY | {"data": None, "base": None})  # not on this machine: not compared here
    with pytest.raises(RecordError, match=r"other settings \(budget: recorded \{'steps': 2000\}, now \{'steps': 10"):
        check_key(path, record, KEY | {"budget": {"steps": 10}})
    with pytest.raises(RecordError, match=r"other settings \(base: recorded 'bbbb"):
        check_key(path, record, KEY | {"base": "c" * 16})
    with pytest.raises(RecordError, match=r"ref_shift: recorded None, now 2"):
        check_key(path, record, KEY | {"ref_shift": 2})
    assert read_record(tmp_path / "none.json") is None
    path.write_text(json.dumps({"version": 0, "key": {}}))
    with pytest.raises(RecordError, match="not an acot cell record of version 1"):
        read_record(path)
    path.write_text(json.dumps({"version": 1, "key": {}, "outcomes": [["reach-v3", 0]]}))
    with pytest.raises(RecordError, match=r"'outcomes' must be a list of \[task, episode, success\]"):
        read_record(path)


def test_one_report_holds_one_dataset_and_one_base():
    records = {"a": {"key": KEY}, "b": {"key": KEY | {"base": None}}, "c": {"key": KEY}}
    assert agreed_fingerprints(records) == {"data": KEY["data"], "base": KEY["base"]}
    assert agreed_fingerprints({}) == {"data": None, "base": None}
    with pytest.raises(RecordError, match=r"different base .*'cccccccccccccccc': \['c'\]"):
        agreed_fingerprints(records | {"c": {"key": KEY | {"base": "c" * 16}}})


def test_every_committed_record_resolves_to_its_cell_and_model():
    """Each record under results/research/ is rebuilt from its key: the grid cell of (model, start, recipe, seed)
    has the record's folder name and key, and the model it trains carries the key's freezing (or LoRA) and noise
    scale."""
    from pathlib import Path

    from acot.experiments.grid import GridConfig, cell_key, frozen_llm, grid_cell

    records = sorted((Path(__file__).parent.parent / "results" / "research").glob("*.json"))
    assert len(records) >= 50
    for path in records:
        record = json.loads(path.read_text())
        key = record["key"]
        if key.get("lora"):
            recipe = "lora"
        else:
            recipe = "official" if frozen_llm(key["model"], "official") == key["freeze_llm"] else "trainable"
        cfg = GridConfig(ref_noise_std=tuple(key["ref_noise_std"]))
        cell = grid_cell(cfg, key["model"], key["init"], recipe, key["seed"], base="results/base")
        assert cell.folder == record["cell"] == path.stem
        assert cell_key(cfg, cell, key["init"], key["data"], key["base"]) == key, path.name
        model = cell.model_config()
        if recipe == "lora":  # openpi's variants on the key's stacks; the LLM as the official recipe has it
            assert key["freeze_llm"] is None and key["lora"] == "llm,experts", path.name
            assert (model.lora_llm.rank, model.lora_experts.rank) == (16, 32)
            assert model.freeze_llm == frozen_llm(key["model"], "official")
        else:
            assert model.freeze_llm == key["freeze_llm"]
        if key["ref_noise_std"]:
            assert model.head_reference.noise_std == tuple(key["ref_noise_std"])
        assert (model.reference.horizon, model.reference.shift) == (15, 2)  # no record overrides the reference
