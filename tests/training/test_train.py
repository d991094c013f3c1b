import dataclasses
import json
import math

import pytest
import torch

from acot.checkpoints import CheckpointError, latest_checkpoint, list_checkpoints, load_weights, training_seconds
from acot.cli import main
from acot.config import ModelConfig, make_config
from acot.data.dataset import DataConfig
from acot.models import ACoTPolicy
from acot.training import checkpoint as ckpt_mod
from acot.training.train import TrainConfig, recipe_model, train, train_preset
from tests.data.helpers import write_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=3, length=20)
    main(["stats", "--root", str(root), "--delta-mask", "True", "True", "True", "False"])
    return root


def DATA_ARGS(dataset) -> list[str]:  # noqa: N802 - the CLI twin of config()'s data settings
    return ["--data.root", str(dataset), "--data.delta-mask", "True", "True", "True", "False"]


def config(dataset, out, **kw) -> TrainConfig:
    base = TrainConfig(
        model=recipe_model("acot", "tiny"),
        data=DataConfig(root=str(dataset), delta_mask=(True, True, True, False)),
        out_dir=str(out),
        steps=20,
        batch_size=4,
        peak_lr=1e-3,
        warmup_steps=2,
        decay_steps=20,
        final_lr=1e-4,
        save_every=10,
        log_every=5,
        device="cpu",
    )
    return dataclasses.replace(base, **kw)


def test_stats_train_checkpoint_and_loss_falls(dataset, tmp_path):
    assert (dataset / "meta/acot_norm_stats.json").is_file()
    result = train(config(dataset, tmp_path / "run", steps=40, save_every=20), progress=False)
    losses = result["losses"]
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < first * 0.7, f"loss {first:.3f} -> {last:.3f}"
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["step_000020", "step_000040"]
    ck = latest_checkpoint(tmp_path / "run")
    saved = json.loads((ck / "config.json").read_text())
    # The official recipe freezes the VLM's LLM (not its embedder choice, SigLIP or the experts) for ACoT models.
    assert ModelConfig.from_dict(saved["model"]) == dataclasses.replace(make_config("acot", "tiny"), freeze_llm=True)
    # The official ACoT data configs normalize by z-score (use_quantile_norm=False); pi0.5 by quantiles.
    assert json.loads((ck / "norm_stats.json").read_text())["mode"] == "mean_std"
    metrics = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert metrics[-1]["step"] == 40 and {"loss", "lr", "samples_per_s", "grad_norm"} <= set(metrics[-1])
    policy = ACoTPolicy(make_config("acot", "tiny"))
    load_weights(ck, policy, "ema")  # EMA weights load into a fresh model


def test_resume_matches_an_uninterrupted_run(dataset, tmp_path):
    full = train(config(dataset, tmp_path / "full"), progress=False)["losses"]
    first = train(config(dataset, tmp_path / "split", steps=20, save_every=10), progress=False)
    # Simulate the interruption after step 10: drop the step-20 checkpoint, resume from step 10.
    import shutil

    shutil.rmtree(tmp_path / "split/step_000020")
    resumed = train(config(dataset, tmp_path / "split", resume=True), progress=False)["losses"]
    assert len(resumed) == 10
    torch.testing.assert_close(torch.tensor(first["losses"][:10] + resumed), torch.tensor(full), rtol=1e-4, atol=1e-5)
    # The interrupted session's rows past step 10 are the resumed run's to log: every step once, in both logs.
    assert _logged_steps(tmp_path / "split") == ([5, 10, 15, 20], [5, 10, 15, 20])
    # Each checkpoint records the training wall-clock up to it; the resumed session adds to the first's.
    at_10, at_20 = training_seconds(tmp_path / "split/step_000010"), training_seconds(tmp_path / "split/step_000020")
    assert 0 < at_10 < at_20
    # A checkpoint without that record (older ones) gives checkpoints that do not claim one.
    state_file = tmp_path / "split/step_000010/train_state.json"
    state = json.loads(state_file.read_text())
    state_file.write_text(json.dumps({k: v for k, v in state.items() if k != "train_s"}))
    shutil.rmtree(tmp_path / "split/step_000020")
    with (tmp_path / "split/metrics.jsonl").open("a") as f:  # a kill mid-write leaves a torn line
        f.write('{"step": 25, "lo')
    train(config(dataset, tmp_path / "split", resume=True), progress=False)
    assert training_seconds(tmp_path / "split/step_000020") is None
    assert _logged_steps(tmp_path / "split") == ([5, 10, 15, 20], [5, 10, 15, 20])
    # A record that is not seconds is named, for the reader and for a resume alike.
    state_file.write_text(json.dumps(state | {"train_s": "soon"}))
    with pytest.raises(CheckpointError, match=r"step_000010/train_state.json: train_s='soon' is not a number"):
        training_seconds(tmp_path / "split/step_000010")
    with pytest.raises(CheckpointError, match="train_s='soon'"):
        ckpt_mod.load_training_state(tmp_path / "split/step_000010")


def _logged_steps(run) -> tuple[list[int], list[int]]:
    """The steps of metrics.jsonl and of the loss TensorBoard shows."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["step"] for r in rows], [e.step for e in events.Scalars("train/loss")]


def test_existing_run_is_not_overwritten(dataset, tmp_path):
    train(config(dataset, tmp_path / "run", steps=10), progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        train(config(dataset, tmp_path / "run", steps=10), progress=False)


def test_crash_mid_checkpoint_leaves_no_checkpoint(dataset, tmp_path, monkeypatch):
    train(config(dataset, tmp_path / "run", steps=10), progress=False)
    before = list_checkpoints(tmp_path / "run")
    real = ckpt_mod.save_file

    def crash(tensors, path, *a, **k):
        if str(path).endswith("ema.safetensors"):
            raise OSError("disk full")
        return real(tensors, path, *a, **k)

    monkeypatch.setattr(ckpt_mod, "save_file", crash)
    with pytest.raises(OSError, match="disk full"):
        train(config(dataset, tmp_path / "run", steps=20, resume=True), progress=False)
    assert list_checkpoints(tmp_path / "run") == before
    assert not [p for p in (tmp_path / "run").iterdir() if p.name.startswith(".tmp")]


def test_mismatched_checkpoint_is_an_error(dataset, tmp_path):
    train(config(dataset, tmp_path / "run", steps=10), progress=False)
    other = ACoTPolicy(make_config("pi05", "tiny"))
    with pytest.raises(CheckpointError, match="unexpected"):
        load_weights(latest_checkpoint(tmp_path / "run"), other)
    (latest_checkpoint(tmp_path / "run") / "ema.safetensors").unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        load_weights(latest_checkpoint(tmp_path / "run"), other)


def test_missing_stats_is_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=8)
    with pytest.raises(FileNotFoundError, match="acot stats"):
        train(config(root, tmp_path / "run"), progress=False)


def test_train_cli_with_overrides(dataset, tmp_path, capsys):
    main(
        [
            "train",
            "tiny",
            *DATA_ARGS(dataset),
            "--steps",
            "3",
            "--batch-size",
            "2",
            "--save-every",
            "3",
            "--out-dir",
            str(tmp_path / "cli"),
            "--device",
            "cpu",
        ]
    )
    assert "final loss" in capsys.readouterr().out
    assert latest_checkpoint(tmp_path / "cli").name == "step_000003"


def test_train_refuses_stats_computed_with_other_settings(dataset, tmp_path):
    cfg = TrainConfig(data=DataConfig(root=str(dataset)), steps=1, batch_size=2, out_dir=str(tmp_path / "x"))
    with pytest.raises(ValueError, match="delta_mask"):
        train(cfg, progress=False)
    assert not (tmp_path / "x").exists()


def test_train_refuses_stats_without_reference_statistics(dataset, tmp_path):
    """A stats file from before the EAR reference had its own statistics is named, with the command to fix it."""
    stats = json.loads((dataset / "meta/acot_norm_stats.json").read_text())
    del stats["features"]["coarse_actions"]
    (tmp_path / "old.json").write_text(json.dumps(stats))
    cfg = config(dataset, tmp_path / "x", steps=1, batch_size=2, norm_stats=str(tmp_path / "old.json"))
    with pytest.raises(ValueError, match="'coarse_actions'.*rerun `acot stats`"):
        train(cfg, progress=False)
    assert not (tmp_path / "x").exists()


def _run_torchrun(dataset, out, nproc, *extra):
    import os
    import subprocess
    import sys

    args = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        f"--nproc_per_node={nproc}",
        "--standalone",
        "-m",
        "acot.cli",
        "train",
        "tiny",
        *DATA_ARGS(dataset),
        "--steps",
        "4",
        "--batch-size",
        "4",
        "--log-every",
        "1",
        "--save-every",
        "4",
        "--peak-lr",
        "1e-3",
        "--warmup-steps",
        "1",
        "--out-dir",
        str(out),
        "--device",
        "cpu",
        *extra,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(args, check=True, env=env, capture_output=True, timeout=600)
    return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def one_process_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    return _run_torchrun(dataset, out, 1), out


def _assert_same_run(one, one_dir, two, two_dir):
    from safetensors.torch import load_file

    torch.testing.assert_close(torch.tensor(two), torch.tensor(one), rtol=2e-3, atol=1e-4)
    for name in ("model.safetensors", "ema.safetensors"):
        w1 = load_file(latest_checkpoint(one_dir) / name)
        w2 = load_file(latest_checkpoint(two_dir) / name)
        assert set(w1) == set(w2)
        for key in w1:
            torch.testing.assert_close(w2[key], w1[key], rtol=1e-3, atol=1e-4)


def test_two_process_ddp_matches_one_process(one_process_run, dataset, tmp_path):
    """gloo, 2 processes x 2 samples vs 1 process x 4 samples: same batches, noise, losses and weights."""
    one, one_dir = one_process_run
    two = _run_torchrun(dataset, tmp_path / "two", 2)
    _assert_same_run(one, one_dir, two, tmp_path / "two")


def test_two_process_fsdp2_matches_one_process_and_resumes(one_process_run, dataset, tmp_path):
    """FSDP2 (sharded) on gloo: same losses and gathered weights as one process; its checkpoint is in the
    single-process format, and an FSDP2 run resumes from it."""
    one, one_dir = one_process_run
    two = _run_torchrun(dataset, tmp_path / "fsdp", 2, "--fsdp")
    _assert_same_run(one, one_dir, two, tmp_path / "fsdp")
    policy = ACoTPolicy(make_config("acot", "tiny"))
    load_weights(latest_checkpoint(tmp_path / "fsdp"), policy, "model")  # loads in one unsharded process
    resumed = _run_torchrun(dataset, tmp_path / "fsdp", 2, "--fsdp", "--resume", "--steps", "6")
    assert len(resumed) == 6 and latest_checkpoint(tmp_path / "fsdp").name == "step_000006"
    assert all(math.isfinite(x) for x in resumed)


def test_gradient_checkpointing_gives_the_same_gradients():
    from acot.data.synthetic import random_observation, targets_for
    from acot.training.memory import enable_gradient_checkpointing

    cfg = make_config("acot", "tiny")
    grads = []
    for ckpt in (False, True):
        torch.manual_seed(0)
        policy = ACoTPolicy(cfg)
        if ckpt:
            assert enable_gradient_checkpointing(policy) == cfg.head_expert.depth + cfg.ear_expert.depth
        g = torch.Generator().manual_seed(3)
        obs = random_observation(cfg, 2, generator=g)
        out = policy.compute_loss(obs, targets_for(obs, cfg), generator=g)
        out["loss"].backward()
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    assert set(grads[0]) == set(grads[1])
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], rtol=1e-4, atol=1e-6)


def test_metrics_reach_tensorboard(dataset, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train(config(dataset, tmp_path / "run", steps=10, log_every=5), progress=False)
    events = EventAccumulator(str(tmp_path / "run/tensorboard"))
    events.Reload()
    assert {"train/loss", "train/lr", "train/samples_per_s"} <= set(events.Tags()["scalars"])
    assert [e.step for e in events.Scalars("train/loss")] == [5, 10]
    rows = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert [e.value for e in events.Scalars("train/loss")] == pytest.approx([r["loss"] for r in rows])


def test_init_from_a_pi05_checkpoint_writes_a_report(dataset, tmp_path):
    from safetensors.torch import save_file

    source = ACoTPolicy(make_config("pi05", "tiny"))
    tensors = {}
    for k, v in source.state_dict().items():  # openpi's PyTorch names
        if k.startswith("backbone.paligemma."):
            k = "paligemma_with_expert.paligemma.model." + k.removeprefix("backbone.paligemma.")
        elif k.startswith("head.expert."):
            k = "paligemma_with_expert.gemma_expert.model." + k.removeprefix("head.expert.")
        else:
            k = k.removeprefix("head.")
        tensors[k] = v.contiguous()
    (tmp_path / "pi05").mkdir()
    save_file(tensors, tmp_path / "pi05/model.safetensors")
    train(config(dataset, tmp_path / "run", steps=2, save_every=2, init_from=str(tmp_path / "pi05")), progress=False)
    report = json.loads((tmp_path / "run/init_report.json").read_text())
    assert report["layout"] == "openpi_pytorch" and not report["missing"]
    assert report["copied"]["ear.denoiser.action_in_proj.weight"] == "head.action_in_proj.weight"


def test_official_recipe_freezes_the_llm_of_acot_models_only():
    acot = train_preset("tiny", "acot").model
    assert acot.freeze_llm and acot.freeze_llm_embedder
    assert acot == dataclasses.replace(make_config("acot"), freeze_llm=True)  # nothing else of the preset changes
    assert not train_preset("tiny", "pi05").model.freeze_llm
    assert not recipe_model("pi0").freeze_llm
    assert not train_preset("vlabench").model.freeze_llm_embedder  # official VLABench trains it
    g1 = train_preset("agibot_g1").model
    assert (g1.head.horizon, g1.reference.horizon, g1.reference.shift) == (30, 30, 2)
    assert g1.llm == make_config("acot", "paper").llm
    policy = ACoTPolicy(dataclasses.replace(acot, freeze_llm_embedder=False))
    lm = policy.backbone.language_model
    assert lm.embed_tokens.weight.requires_grad
    assert not any(p.requires_grad for n, p in lm.named_parameters() if not n.startswith("embed_tokens."))
    assert all(p.requires_grad for p in policy.backbone.paligemma.vision_tower.parameters())
    assert all(p.requires_grad for p in policy.backbone.paligemma.multi_modal_projector.parameters())
