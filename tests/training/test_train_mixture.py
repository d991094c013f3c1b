"""A tiny training run on a weighted mixture of two datasets with different key names: `acot stats --root A B`,
`acot train --data.root A B --data.weights ...`, and an exact resume."""

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import torch

from acot.checkpoints import latest_checkpoint
from acot.cli import main
from acot.data import LeRobotDataset
from acot.data.dataset import DataConfig
from acot.policy import CheckpointPolicy
from acot.training.train import TrainConfig, recipe_model, train
from tests.data.helpers import write_keyed_dataset

KEYS = ["--state-key", "observation.state", "robot.state", "--action-key", "action", "robot.action"]
CAMERAS = {"0:base_0_rgb": "observation.images.front", "1:base_0_rgb": "observation.images.top",
           "1:wrist_0_rgb": "observation.images.hand"}  # fmt: skip


@pytest.fixture(scope="module")
def mixture(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mix")
    a, _ = write_keyed_dataset(tmp / "a", lengths=(12, 10), task="pick the cube", seed=0)
    b, _ = write_keyed_dataset(tmp / "b", lengths=(9, 14), task="place the cup", seed=1, state_key="robot.state",
                               action_key="robot.action",
                               cameras=("observation.images.top", "observation.images.hand"))  # fmt: skip
    stats = tmp / "mix_stats.json"
    main(["stats", "--root", str(a), str(b), *KEYS, "--output", str(stats)])
    return a, b, stats


def config(mixture, out, **kw) -> TrainConfig:
    a, b, stats = mixture
    data = DataConfig(root=(str(a), str(b)), weights=(3.0, 1.0), cameras=CAMERAS,
                      state_key=("observation.state", "robot.state"),
                      action_key=("action", "robot.action"))  # fmt: skip
    base = TrainConfig(model=recipe_model("acot"), data=data, norm_stats=str(stats), out_dir=str(out), steps=6,
                       batch_size=4, peak_lr=1e-3, warmup_steps=1, decay_steps=6, save_every=3, log_every=3,
                       device="cpu", tensorboard=False)  # fmt: skip
    return dataclasses.replace(base, **kw)


def test_a_weighted_mixture_trains_and_resumes_exactly(mixture, tmp_path):
    full = train(config(mixture, tmp_path / "full"), progress=False)
    assert len(full["losses"]) == 6 and all(math.isfinite(x) for x in full["losses"])
    saved = json.loads((full["checkpoint"] / "config.json").read_text())
    assert saved["train"]["data"]["root"] == [str(mixture[0]), str(mixture[1])]
    assert saved["train"]["data"]["weights"] == [3.0, 1.0]
    inputs = saved["inputs"]
    assert inputs["state_key"] == "observation.state"
    assert inputs["cameras"] == {"base_0_rgb": "observation.images.front"}
    assert [d["frames"] for d in inputs["datasets"]] == [22, 23] and inputs["weights"] == [3.0, 1.0]
    assert json.loads((full["checkpoint"] / "norm_stats.json").read_text())["computed_with"]["roots"] == [
        str(mixture[0]), str(mixture[1])]  # fmt: skip
    # The policy expects the first dataset's keys (and answers its frames in its action space).
    policy = CheckpointPolicy(full["checkpoint"])
    frame = LeRobotDataset(mixture[0])
    reply = policy.infer(
        {
            "observation.images.front": frame.image("observation.images.front", 0),
            "observation.state": frame.column("observation.state")[0],
            "prompt": frame.task(0),
        }
    )
    assert reply["actions"].shape == (10, 4) and np.isfinite(reply["actions"]).all()
    # Interrupted after step 3, resumed: the same batches, noise and losses as the uninterrupted run.
    split = config(mixture, tmp_path / "split")
    train(split, progress=False)
    shutil.rmtree(tmp_path / "split/step_000006")
    resumed = train(dataclasses.replace(split, resume=True), progress=False)["losses"]
    torch.testing.assert_close(torch.tensor(resumed), torch.tensor(full["losses"][3:]), rtol=1e-4, atol=1e-5)


def test_train_cli_takes_roots_weights_and_per_dataset_keys(mixture, tmp_path, capsys):
    a, b, stats = mixture
    cameras = [x for k, v in CAMERAS.items() for x in (k, v)]
    common = ["--data.root", str(a), str(b), "--data.weights", "3", "1", "--data.cameras", *cameras,
              "--data.state-key", "observation.state", "robot.state", "--data.action-key", "action", "robot.action",
              "--steps", "2", "--batch-size", "2", "--save-every", "2", "--device", "cpu"]  # fmt: skip
    main(["train", "tiny", *common, "--norm-stats", str(stats), "--out-dir", str(tmp_path / "cli")])
    assert "final loss" in capsys.readouterr().out
    assert latest_checkpoint(tmp_path / "cli").name == "step_000002"
    with pytest.raises(ValueError, match="no default statistics file"):
        main(["train", "tiny", *common, "--out-dir", str(tmp_path / "none")])
    with pytest.raises(ValueError, match=r"statistics were computed with different settings .*'roots'"):
        main(["train", "tiny", *common[:1], str(b), str(a), *common[3:], "--norm-stats", str(stats),
              "--out-dir", str(tmp_path / "swapped")])  # fmt: skip
    assert not (tmp_path / "none").exists() and not (tmp_path / "swapped").exists()
