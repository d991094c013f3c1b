"""`acot export --merge-lora`: a LoRA checkpoint as a dense policy folder that loads, serves and evaluates with no
LoRA code and gives the unmerged model's actions."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from acot.cli import main
from acot.config import make_config, with_lora
from acot.data.dataset import ACoTDataset, DataConfig, default_stats_path, inputs_spec, norm_mode_for
from acot.data.transforms import Normalizer
from acot.models import ACoTPolicy
from acot.models.lora import LoraLinear
from acot.policy import CheckpointPolicy
from acot.training.checkpoint import save_checkpoint
from acot.training.export import export_policy
from tests.data.helpers import write_dataset

DELTA = (True, True, True, False)


def _checkpoint(tmp, cfg, data: DataConfig, name: str):
    loaded = Normalizer.load(default_stats_path(data.root))
    normalizer = Normalizer(loaded.stats, norm_mode_for(data, cfg), loaded.meta)
    dataset = ACoTDataset(data, cfg, normalizer, train=False)
    policy = ACoTPolicy(cfg)
    with torch.no_grad():  # open the experts' adaRMS gates (zero at init) so every stack's LoRA shows in the actions
        for key, p in policy.named_parameters():
            if ".dense." in key:
                p.normal_(0, 0.05)
    state = policy.state_dict()
    config = {"model": cfg.to_dict(), "train": {"model": "acot", "size": "tiny"}, "inputs": inputs_spec(dataset)}
    step = save_checkpoint(tmp / name, 1, state, state, {"state": {}, "param_groups": []}, {}, config,
                           normalizer.to_json())  # fmt: skip
    return step, dataset


@pytest.fixture(scope="module")
def lora_checkpoint(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lora")
    root = write_dataset(tmp / "ds", episodes=1, length=8)
    main(["stats", "--root", str(root), "--delta-mask", *map(str, DELTA)])
    data = DataConfig(root=str(root), delta_mask=DELTA)
    cfg = with_lora(make_config("acot"), "llm,experts")
    cfg = dataclasses.replace(cfg, lora_llm=dataclasses.replace(cfg.lora_llm, init_std=0.1),
                              lora_experts=dataclasses.replace(cfg.lora_experts, init_std=0.1))  # fmt: skip
    step, dataset = _checkpoint(tmp, cfg, data, "run")
    plain, _ = _checkpoint(tmp, make_config("acot"), data, "plain")
    return step, plain, dataset


def test_merged_export_serves_the_unmerged_actions(lora_checkpoint, tmp_path):
    step, _, dataset = lora_checkpoint
    out = tmp_path / "merged"
    main(["export", str(step), str(out), "--merge-lora"])
    config = json.loads((out / "config.json").read_text())
    assert "lora_llm" not in config["model"] and "lora_experts" not in config["model"]
    assert config["exported_from"]["merged_lora"]["lora_llm"]["rank"] == 16
    assert not any("lora_" in name for name in load_file(out / "model.safetensors"))
    merged, unmerged = CheckpointPolicy(out, seed=3), CheckpointPolicy(step, seed=3)
    assert not any(isinstance(m, LoraLinear) for m in merged.model.modules())
    assert any(isinstance(m, LoraLinear) for m in unmerged.model.modules())
    frame = dataset.frame(2)
    ours, theirs = merged.infer(frame)["actions"], unmerged.infer(frame)["actions"]
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5)
    plain = export_policy(step, tmp_path / "unmerged")  # the LoRA model as it is: loads with its LoRA layers
    np.testing.assert_array_equal(CheckpointPolicy(plain, seed=3).infer(frame)["actions"], theirs)
    base = dict(unmerged.model.state_dict())
    dense = load_file(out / "model.safetensors")
    name = "head.expert.layers.1.self_attn.o_proj.weight"
    assert (dense[name] - base[name]).abs().max() > 1e-3  # the product is in the weights


def test_merging_a_model_without_lora_is_an_error_and_writes_nothing(lora_checkpoint, tmp_path):
    _, plain, _ = lora_checkpoint
    with pytest.raises(ValueError, match=r"config.json: the model has no LoRA to merge"):
        export_policy(plain, tmp_path / "out", merge_lora=True)
    assert not list(tmp_path.iterdir())


def test_weights_that_do_not_fit_the_lora_model_are_an_error_and_write_nothing(lora_checkpoint, tmp_path):
    step, _, _ = lora_checkpoint
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in step.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    tensors = load_file(bad / "ema.safetensors")
    name = "head.expert.layers.0.self_attn.q_proj.lora_a"
    save_file({k: v for k, v in tensors.items() if k != name}, bad / "ema.safetensors")
    with pytest.raises(ValueError, match=rf"ema.safetensors: does not fit the model: missing \['{name}'\]"):
        export_policy(bad, tmp_path / "out", merge_lora=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]
