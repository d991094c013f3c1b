"""The LeRobot policy plugin inside LeRobot 0.6.1 itself (run by `make test-compat`, in its side venv).

A tiny dataset written by lerobot's own LeRobotDataset (two image cameras under Meta-World's keys, 4-dim state and
actions, two tasks); 5 steps of `lerobot-train --policy.type=acot` on it (found through LeRobot's plugin
discovery); the checkpoint reloaded with LeRobot's from_pretrained and processors; the same checkpoint converted
(acot.training.from_lerobot) and run by acot's CheckpointPolicy on the same frame and noise: the action chunk and
the EAR reference must agree. Then `acot eval` rolls the converted checkpoint out in Meta-World.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.compat

from lerobot.configs import PreTrainedConfig  # noqa: E402
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata  # noqa: E402
from lerobot.policies import make_policy, make_pre_post_processors  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

import lerobot_policy_acot  # noqa: E402  (registers the policy type "acot")
from acot.data.reader import LeRobotDataset as OurReader  # noqa: E402
from acot.policy import CheckpointPolicy  # noqa: E402
from acot.training.from_lerobot import import_lerobot_policy  # noqa: E402

BIN = Path(sys.executable).parent
CAMERAS = ("observation.images.corner2", "observation.images.gripperPOV")  # the Meta-World adapter's keys
TASKS = ("reach the goal", "close the drawer")
FPS = 10


def _features(size: int = 112) -> dict:
    image = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    return {
        **{key: dict(image) for key in CAMERAS},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["hand_x", "hand_y", "hand_z", "grip"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]},
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Written by lerobot itself: 2 episodes (14 and 17 frames), images stored as PNG (no video decoder needed)."""
    root = tmp_path_factory.mktemp("lerobot") / "tiny"
    ds = LeRobotDataset.create(repo_id="local/tiny", fps=FPS, features=_features(), root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep, task in enumerate(TASKS):
        pos = rng.normal(size=3)
        for _ in range(14 + 3 * ep):
            step = rng.normal(scale=0.1, size=3)
            frame = {key: rng.integers(0, 256, (112, 112, 3), dtype=np.uint8) for key in CAMERAS}
            frame["observation.state"] = np.append(pos, rng.uniform()).astype(np.float32)
            frame["action"] = np.append(step, rng.uniform()).astype(np.float32)
            ds.add_frame({**frame, "task": task})
            pos = pos + step
        ds.save_episode()
    ds.finalize()
    return root


def _lerobot_train(dataset: Path, out: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [str(BIN / "lerobot-train"), "--policy.type=acot", f"--dataset.root={dataset}",
           "--dataset.repo_id=local/tiny", "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=5",
           "--batch_size=4", "--num_workers=0", "--save_freq=5", "--log_freq=1", "--wandb.enable=false", "--seed=3",
           f"--output_dir={out}", *args]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> tuple[Path, str]:
    """5 steps of LeRobot's own training loop; -> (pretrained_model folder, log)."""
    out = tmp_path_factory.mktemp("run") / "acot"
    done = _lerobot_train(dataset, out)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    return out / "checkpoints" / "000005" / "pretrained_model", log


def test_lerobot_train_runs_the_acot_policy(trained):
    folder, log = trained
    steps = [line for line in log.splitlines() if " step:" in line and "loss_ref:" in line]
    assert [line.split(" step:")[1].split()[0] for line in steps] == ["1", "2", "3", "4", "5"], log[-3000:]
    losses = [float(line.split(" loss:")[1].split()[0]) for line in steps]
    assert all(np.isfinite(losses)) and losses[-1] < losses[0], losses
    config = json.loads((folder / "config.json").read_text())
    assert config["type"] == "acot" and config["preset"] == "acot"
    assert config["cameras"] == {"base_0_rgb": CAMERAS[0], "wrist_0_rgb": CAMERAS[1]}  # resolved and saved
    assert config["normalization_mapping"] == {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
    # The official recipe's frozen LLM: LeRobot's optimizer got exactly the parameters acot train would train.
    policy = _reload(folder)[0]
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    assert f"num_learnable_params={trainable} " in log and trainable < sum(p.numel() for p in policy.parameters())
    assert not any(p.requires_grad for p in policy.model.backbone.language_model.layers.parameters())
    # The saved weights are the trained ones: Adam moments exist for every trainable tensor.
    moments = load_file(folder.parent / "training_state" / "optimizer_state.safetensors")
    assert sum(k.endswith("exp_avg") for k in moments) == sum(1 for p in policy.parameters() if p.requires_grad)


def _reload(folder: Path):
    policy_cls = lerobot_policy_acot.ACoTPolicy
    policy = policy_cls.from_pretrained(folder)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    return policy, pre, post


def _frame_batch(dataset: Path, row: int) -> dict:
    """One dataset frame as lerobot-eval hands it to the preprocessor (images in [0, 1], no batch axis)."""
    item = LeRobotDataset("local/tiny", root=dataset)[row]
    return {k: v for k, v in item.items() if k in (*CAMERAS, "observation.state", "task")}


def _our_frame(dataset: Path, row: int) -> dict:
    """The same frame as acot's policies take it (uint8 images, raw state, the prompt)."""
    ours = OurReader(dataset)
    episode = next(e for e in ours.episodes if e.start <= row < e.start + e.length)
    frame = {key: ours.image(key, row) for key in CAMERAS}
    return {**frame, "observation.state": ours.column("observation.state")[row], "prompt": episode.task}


@pytest.mark.parametrize("row", [3, 20])
def test_reloaded_chunk_equals_acot_checkpoint_policy(trained, dataset, tmp_path, row):
    folder, _ = trained
    policy, pre, post = _reload(folder)
    converted = import_lerobot_policy(folder, tmp_path / "acot_policy")
    ours = CheckpointPolicy(converted, seed=11)
    reply = ours.infer(_our_frame(dataset, row))
    # CheckpointPolicy's noise: head first, then the EAR reference, from one generator seeded 11.
    g = torch.Generator().manual_seed(11)
    m = policy.model_cfg
    noise = torch.randn(1, m.head.horizon, m.action_dim, generator=g)
    ref_noise = torch.randn(1, m.reference.horizon, m.action_dim, generator=g)
    batch = pre(_frame_batch(dataset, row))
    chunk = post(policy.predict_action_chunk(batch, noise=noise, ref_noise=ref_noise))
    coarse = post(policy.last_coarse_actions)
    assert chunk.shape == (1, 10, 4) and coarse.shape == (1, 15, 4)
    # Normalization agrees to acot's epsilon: LeRobot un-normalizes with std, acot with std + 1e-6.
    torch.testing.assert_close(chunk[0], torch.from_numpy(reply["actions"]), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(coarse[0], torch.from_numpy(reply["coarse_actions"]), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(chunk[0], coarse[0, :10], atol=1e-3)  # two different trajectories were compared


def test_select_action_runs_n_action_steps_of_each_chunk(trained, dataset):
    folder, _ = trained
    policy, pre, post = _reload(folder)
    batch = pre(_frame_batch(dataset, 5))
    torch.manual_seed(0)
    first = policy.predict_action_chunk(batch)
    torch.manual_seed(0)
    policy.reset()
    steps = [policy.select_action(batch) for _ in range(policy.config.n_action_steps)]
    torch.testing.assert_close(torch.stack(steps, dim=1), first[:, : policy.config.n_action_steps])
    assert not policy._action_queue
    torch.manual_seed(1)
    again = policy.select_action(batch)  # the queue ran empty: a new chunk, from new noise
    assert not torch.allclose(again, first[:, 0])


def test_rtc_arguments_of_lerobot_rollout(dataset):
    """lerobot-rollout's RTC engine accepts the plugin, and its arguments guide the chunk onto the previous one."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.rollout.inference.rtc import supports_rtc_inference

    meta = LeRobotDatasetMetadata("local/tiny", root=dataset)
    cfg = PreTrainedConfig.get_choice_class("acot")(device="cpu", preset="acot")
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    assert supports_rtc_inference(policy)
    batch = pre(_frame_batch(dataset, 5))
    noise = torch.randn(1, 10, policy.model_cfg.action_dim, generator=torch.Generator().manual_seed(0))
    ref_noise = torch.randn(1, 15, policy.model_cfg.action_dim, generator=torch.Generator().manual_seed(2))
    prev = torch.randn(6, 4, generator=torch.Generator().manual_seed(1))  # the rollout's 2-D left-over
    free = policy.predict_action_chunk(batch, noise=noise, ref_noise=ref_noise)
    rtc = dict(noise=noise, ref_noise=ref_noise, inference_delay=3, prev_chunk_left_over=prev)
    assert torch.equal(policy.predict_action_chunk(batch, **rtc), free)  # no rtc_config: unguided, as LeRobot
    policy.config.rtc_config = RTCConfig(execution_horizon=6)
    guided = policy.predict_action_chunk(batch, **rtc)
    assert (guided[0, :3] - prev[:3]).abs().mean() < 0.5 * (free[0, :3] - prev[:3]).abs().mean()


def test_loading_is_strict(trained, tmp_path):
    folder, _ = trained
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in folder.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    tensors = load_file(folder / "model.safetensors")
    tensors.pop("model.ear.denoiser.action_in_proj.weight")
    save_file(tensors, broken / "model.safetensors")
    with pytest.raises(RuntimeError, match="ear.denoiser.action_in_proj.weight"):
        lerobot_policy_acot.ACoTPolicy.from_pretrained(broken)


@pytest.mark.parametrize("preset", ["pi05", "acot_iar", "acot_ear_residual"])
def test_ablation_variants_through_the_config(dataset, preset):
    meta = LeRobotDatasetMetadata("local/tiny", root=dataset)
    cfg = PreTrainedConfig.get_choice_class("acot")(device="cpu", preset=preset)
    policy = make_policy(cfg, ds_meta=meta)
    assert policy.model.cfg == cfg.model_config()
    assert policy.model.cfg.use_ear == (preset not in ("pi05", "acot_iar"))
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("local/tiny", root=dataset,
                        delta_timestamps={"action": [i / FPS for i in cfg.action_delta_indices]})  # fmt: skip
    batch = pre(torch.utils.data.default_collate([ds[i] for i in (0, 13, 30)]))
    loss, parts = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and (parts["loss_ref"] == 0.0) == (not policy.model.cfg.use_ear)
    expected = "QUANTILES" if preset == "pi05" else "MEAN_STD"  # pi0.5 as openpi, ACoT as the official code
    assert cfg.normalization_mapping["ACTION"].value == expected


def test_bad_configs_name_the_problem():
    cls = PreTrainedConfig.get_choice_class("acot")
    with pytest.raises(ValueError, match="preset='acot_typo'"):
        cls(device="cpu", preset="acot_typo")
    with pytest.raises(ValueError, match="n_action_steps=11 must be in"):
        cls(device="cpu", n_action_steps=11)
    with pytest.raises(ValueError, match="model cameras"):
        cls(device="cpu", cameras={"left_wrist_0_rgb": CAMERAS[0]})


def test_plugin_discovery_by_flag_and_by_distribution():
    """A bare `--policy.type=acot` works through the installed lerobot_policy_acot distribution (the lerobot-train
    run above); `--policy.discover_packages_path=lerobot_policy_acot` loads it through LeRobot's load_plugin."""
    check = "from lerobot.configs import PreTrainedConfig as C; assert 'acot' not in C.get_known_choices(); "
    for register in ("from lerobot.utils.import_utils import register_third_party_plugins as r; r()",
                     "from lerobot.configs.parser import load_plugin; load_plugin('lerobot_policy_acot')"):  # fmt: skip
        code = f"{check}{register}; assert 'acot' in C.get_known_choices(); print('ok')"
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0 and done.stdout.strip().endswith("ok"), (register, done.stderr[-2000:])


def test_acot_eval_runs_the_plugins_checkpoint(trained, tmp_path):
    """LeRobot's own Meta-World env needs lerobot[metaworld], which pins metaworld 3.0.0 (acot-vla pins 3.1.1): the
    converted checkpoint is rolled out by `acot eval` instead."""
    folder, _ = trained
    converted = import_lerobot_policy(folder, tmp_path / "acot_policy")
    out = tmp_path / "eval"
    cmd = [str(BIN / "acot"), "eval", str(converted), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "10",
           "--workers", "1", "--videos", "0", "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "MUJOCO_GL": "egl"})
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    assert "reach-v3" in done.stdout and (out / "report.md").is_file()


logging.getLogger("lerobot").setLevel(logging.WARNING)
