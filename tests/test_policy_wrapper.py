"""The inference wrapper: same transforms as training, actions back in the dataset's action space."""

import numpy as np
import pytest
import torch

from acot.checkpoints import CheckpointError, latest_checkpoint
from acot.cli import main
from acot.data.dataset import ACoTDataset, DataConfig
from acot.data.transforms import Normalizer
from acot.policy import CheckpointPolicy
from acot.training.train import TrainConfig, train
from tests.data.helpers import write_dataset

DELTA = (True, True, True, False)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=16)
    main(["stats", "--root", str(root), "--delta-mask", *map(str, DELTA)])
    out = tmp_path_factory.mktemp("run")
    cfg = TrainConfig(data=DataConfig(root=str(root), delta_mask=DELTA), out_dir=str(out), steps=2, batch_size=2,
                      save_every=2, device="cpu", tensorboard=False)  # fmt: skip
    train(cfg, progress=False)
    return root, latest_checkpoint(out)


def test_policy_matches_the_training_transforms(checkpoint):
    root, ckpt = checkpoint
    policy = CheckpointPolicy(ckpt, seed=0)
    ds = ACoTDataset(DataConfig(root=str(root), delta_mask=DELTA), policy.cfg, policy.normalizer, train=False)
    frame = ds.frame(5)
    assert set(policy.metadata["frame_keys"]) == set(frame)
    sample = ds[5]
    inputs = policy.inputs(frame)
    for key in ("tokens", "token_mask", "state"):
        torch.testing.assert_close(inputs[key], sample[key])
    # The model's output, un-normalized and with the state added back on the delta dims.
    torch.manual_seed(0)
    reply = policy.infer(frame)
    assert reply["actions"].shape == (policy.cfg.head.horizon, 4) and reply["actions"].dtype == np.float32
    assert reply["coarse_actions"].shape == (policy.cfg.reference.horizon, 4)
    again = CheckpointPolicy(ckpt, seed=0).infer(frame)
    np.testing.assert_array_equal(reply["actions"], again["actions"])
    run_folder = CheckpointPolicy(ckpt.parent, seed=0)  # a run folder means its latest step
    assert run_folder.path == ckpt
    np.testing.assert_array_equal(run_folder.infer(frame)["actions"], reply["actions"])
    norm_chunk = ds.normalizer.normalize("action", reply["actions"] - np.where(DELTA, frame["observation.state"], 0))
    raw_back = policy.outputs(norm_chunk.astype(np.float32), frame["observation.state"])
    np.testing.assert_allclose(raw_back, reply["actions"], rtol=1e-4, atol=1e-4)


def test_output_transform_inverts_the_training_targets(checkpoint):
    root, ckpt = checkpoint
    policy = CheckpointPolicy(ckpt)
    ds = ACoTDataset(DataConfig(root=str(root), delta_mask=DELTA), policy.cfg, policy.normalizer, train=False)
    row = 3
    target = ds[row]["actions"].numpy()
    raw = policy.outputs(target, ds.frame(row)["observation.state"])
    expected = ds.actions[np.minimum(row + np.arange(policy.cfg.head.horizon), ds._episode_end[row] - 1)]
    np.testing.assert_allclose(raw, expected, rtol=1e-4, atol=1e-4)


def test_bad_frames_are_named(checkpoint):
    _, ckpt = checkpoint
    policy = CheckpointPolicy(ckpt)
    key = policy.spec["cameras"][policy.cfg.image_keys[0]]
    good = {
        key: np.zeros((32, 40, 3), np.uint8),
        "observation.state": np.zeros(4),
        "prompt": "pick",
    }
    for k in policy.spec["cameras"].values():
        good[k] = np.zeros((32, 40, 3), np.uint8)
    assert policy.infer(good)["actions"].shape[-1] == 4
    with pytest.raises(KeyError, match="observation.state"):
        policy.infer({k: v for k, v in good.items() if k != "observation.state"})
    with pytest.raises(ValueError, match="uint8"):
        policy.infer({**good, key: np.zeros((32, 40, 3), np.float32)})
    with pytest.raises(ValueError, match="finite"):
        policy.infer({**good, "observation.state": np.array([0, np.nan, 0, 0])})
    for wrong in (np.zeros(1), np.zeros(5)):  # a 1-entry state would broadcast over the 4 normalized dims
        with pytest.raises(ValueError, match=r"'observation.state' must be .* shape \(4,\), .*statistics have 4"):
            policy.infer({**good, "observation.state": wrong})
    with pytest.raises(ValueError, match="prompt"):
        policy.infer({**good, "prompt": 3})


def test_delta_actions_read_the_state_even_when_the_model_does_not(checkpoint, tmp_path):
    """use_state=False with delta actions: the state is no model input, but the policy needs it to undo the deltas,
    so it is one of the frame keys, checked, and handed on by the server too."""
    import json
    import shutil

    from acot.serving.server import PolicyServer, ServeConfig

    root, ckpt = checkpoint
    stateless = tmp_path / "ck"
    shutil.copytree(ckpt, stateless)
    config = json.loads((stateless / "config.json").read_text())
    config["inputs"]["use_state"] = False
    (stateless / "config.json").write_text(json.dumps(config))
    policy = CheckpointPolicy(stateless, seed=0)
    assert "observation.state" in policy.metadata["frame_keys"]
    frame = ACoTDataset(DataConfig(root=str(root), delta_mask=DELTA), policy.cfg, policy.normalizer).frame(4)
    assert policy.inputs(frame)["state"].eq(0).all()  # not a model input
    with pytest.raises(KeyError, match="observation.state"):
        policy.infer({k: v for k, v in frame.items() if k != "observation.state"})
    checked, _ = PolicyServer(policy, ServeConfig()).frames(frame)
    reply = policy.finish(policy.prepare(checked, checked=True), {"actions": np.zeros((10, 8)), "coarse_actions": None})
    np.testing.assert_allclose(reply["actions"], policy.outputs(np.zeros((10, 8)), frame["observation.state"]))


def test_broken_checkpoint_config_is_named(checkpoint, tmp_path):
    import shutil

    _, ckpt = checkpoint
    broken = tmp_path / "ck"
    shutil.copytree(ckpt, broken)
    (broken / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json"):
        CheckpointPolicy(broken)


def test_normalizer_json_keeps_its_settings(checkpoint):
    root, _ = checkpoint
    norm = Normalizer.load(root / "meta/acot_norm_stats.json")
    assert norm.meta["delta_mask"] == list(DELTA)
    again = Normalizer.from_json(norm.to_json())
    assert again.meta == norm.meta


def test_export_is_a_self_contained_policy(checkpoint, tmp_path):
    from acot.training.export import export_policy

    root, ckpt = checkpoint
    out = export_policy(ckpt.parent, tmp_path / "policy")  # a run folder: its latest checkpoint
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors", "norm_stats.json"]
    ds = ACoTDataset(DataConfig(root=str(root), delta_mask=DELTA), CheckpointPolicy(ckpt).cfg,
                     CheckpointPolicy(ckpt).normalizer, train=False)  # fmt: skip
    frame = ds.frame(2)
    np.testing.assert_array_equal(CheckpointPolicy(out, seed=3).infer(frame)["actions"],
                                  CheckpointPolicy(ckpt, seed=3).infer(frame)["actions"])  # fmt: skip
    with pytest.raises(FileExistsError):
        export_policy(ckpt, out)
    (out / "norm_stats.json").unlink()
    with pytest.raises(CheckpointError, match="norm_stats.json"):
        CheckpointPolicy(out)


def test_action_errors_with_and_without_the_true_reference(checkpoint, monkeypatch):
    from acot.data.dataset import collate
    from acot.eval import offline
    from acot.models.acot import ACoTPolicy

    root, ckpt = checkpoint
    errors = offline.action_errors(ckpt, root, frames=6, batch_size=4)
    assert set(errors) == {"head", "head_true_ref", "reference", "frames"} and errors["frames"] == 6
    assert all(np.isfinite(v) and v >= 0 for v in errors.values())
    assert errors["head"] != errors["head_true_ref"]  # the supplied reference really guides the head
    # A perfect EAR (its reference replaced by the truth) makes the two head errors equal.
    truths = []

    def recording(samples):
        obs, targets = collate(samples)
        truths.append(targets.reference)
        return obs, targets

    real = ACoTPolicy.sample_actions

    def perfect(self, obs, *, reference=None, **kw):
        return real(self, obs, reference=truths[-1] if reference is None else reference, **kw)

    monkeypatch.setattr(offline, "collate", recording)
    monkeypatch.setattr(ACoTPolicy, "sample_actions", perfect)
    again = offline.action_errors(ckpt, root, frames=6, batch_size=4)
    assert again["head"] == pytest.approx(again["head_true_ref"], rel=1e-6)


def test_action_errors_refuse_another_embodiment(checkpoint, tmp_path):
    import json
    import shutil

    from acot.eval.offline import action_errors

    root, ckpt = checkpoint
    other = shutil.copytree(ckpt, tmp_path / "step")
    config = json.loads((other / "config.json").read_text())
    config["inputs"]["action_dim"] = 3
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="4-dim 'action', but .* 3-dim actions"):
        action_errors(other, root, frames=2)
