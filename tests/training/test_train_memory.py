"""What lets a large model fit one GPU: gradient accumulation (the summed micro-batch gradients are the batch's),
frozen weights stored in bf16, and an EMA of the trainable weights only."""

import dataclasses

import pytest
import torch
from safetensors.torch import load_file

from acot.cli import main
from acot.data.dataset import DataConfig
from acot.training import train as train_mod
from acot.training.train import TrainConfig, recipe_model, train
from tests.data.helpers import write_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=3, length=20)
    main(["stats", "--root", str(root)])
    return root


def config(dataset, out, **kw) -> TrainConfig:
    base = TrainConfig(model=recipe_model("acot"), data=DataConfig(root=str(dataset)), out_dir=str(out), steps=2,
                       batch_size=8, peak_lr=1e-3, warmup_steps=1, decay_steps=2, save_every=2, log_every=1,
                       device="cpu", tensorboard=False, grad_clip=1e9)  # fmt: skip
    return dataclasses.replace(base, **kw)


def _gradients(monkeypatch, cfg) -> tuple[list[dict[str, torch.Tensor]], list[float]]:
    """Every step's gradients as the optimizer gets them (read at the clipping call) and the logged losses."""
    seen = []
    real = torch.nn.utils.clip_grad_norm_

    def record(params, *a, **k):
        seen.append([p.grad.detach().clone() for p in params])
        return real(params, *a, **k)

    monkeypatch.setattr(train_mod.torch.nn.utils, "clip_grad_norm_", record)
    losses = train(cfg, progress=False)["losses"]
    monkeypatch.undo()
    return seen, losses


@pytest.mark.parametrize("parts", [2, 4])
def test_accumulated_micro_batches_give_the_batch_gradient(dataset, tmp_path, monkeypatch, parts):
    whole, loss_whole = _gradients(monkeypatch, config(dataset, tmp_path / "whole"))
    split, loss_split = _gradients(monkeypatch, config(dataset, tmp_path / "split", grad_accum=parts))
    assert len(whole) == len(split) == 2
    for step_whole, step_split in zip(whole, split, strict=True):
        for a, b in zip(step_whole, step_split, strict=True):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(torch.tensor(loss_split), torch.tensor(loss_whole), rtol=1e-5, atol=1e-7)
    ours = load_file(tmp_path / "split/step_000002/model.safetensors")
    theirs = load_file(tmp_path / "whole/step_000002/model.safetensors")
    # AdamW divides by the gradient's own scale, so where a gradient is ~0 its rounding moves the weight by up to a
    # tenth of the learning rate (1e-3); everywhere else the weights agree to fp32 rounding.
    for k, v in theirs.items():
        torch.testing.assert_close(ours[k], v, rtol=1e-4, atol=1e-4)


def test_accumulation_must_divide_the_batch(dataset, tmp_path):
    with pytest.raises(ValueError, match="grad_accum=3 micro-batches"):
        train(config(dataset, tmp_path / "x", grad_accum=3), progress=False)
    with pytest.raises(ValueError, match="grad_accum must be positive"):
        config(dataset, tmp_path / "x", grad_accum=0)


def test_frozen_weights_stored_in_bf16_and_the_ema_follows_trainable_ones(dataset, tmp_path):
    cfg = config(dataset, tmp_path / "bf16", frozen_dtype="bfloat16")
    assert cfg.model.freeze_llm
    train(cfg, progress=False)
    model = load_file(tmp_path / "bf16/step_000002/model.safetensors")
    ema = load_file(tmp_path / "bf16/step_000002/ema.safetensors")
    llm = [k for k in model if k.startswith("backbone.paligemma.language_model.") and "embed" not in k]
    assert llm and all(model[k].dtype == torch.bfloat16 for k in llm)
    trained = [k for k in model if k.startswith(("head.", "ear.", "backbone.paligemma.vision_tower."))]
    assert trained and all(model[k].dtype == torch.float32 for k in trained)
    # The frozen LLM is the initial one, rounded once to bf16; its EMA is the weights themselves.
    torch.manual_seed(cfg.seed)
    initial = train_mod.build_policy(cfg).state_dict()
    for k in llm:
        assert torch.equal(model[k], initial[k].to(torch.bfloat16)) and torch.equal(ema[k], model[k])
    assert any(not torch.equal(ema[k], model[k]) for k in trained)  # the trainable weights are averaged


def test_no_ema_saves_the_weights_as_the_ema_file(dataset, tmp_path):
    train(config(dataset, tmp_path / "noema", ema_decay=0.0), progress=False)
    model = load_file(tmp_path / "noema/step_000002/model.safetensors")
    ema = load_file(tmp_path / "noema/step_000002/ema.safetensors")
    assert model.keys() == ema.keys() and all(torch.equal(model[k], ema[k]) for k in model)
