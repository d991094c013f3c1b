import dataclasses

import numpy as np
import pytest
import torch

from acot.config import make_config
from acot.data.dataset import ACoTDataset, DataConfig, check_stats_meta, collate, compute_stats
from acot.data.transforms import REFERENCE_STATS_KEY, FeatureStats, Normalizer
from tests.data.helpers import write_dataset

DELTA = np.array([True, True, True, False])


@pytest.fixture
def setup(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=20)
    model = make_config("acot", "tiny")
    data = DataConfig(root=str(root), delta_mask=(True, True, True, False))
    return data, model, compute_stats(data, model)


def test_samples_have_model_shapes_and_pad_masks(setup):
    data, model, norm = setup
    ds = ACoTDataset(dataclasses.replace(data, pad_steps="mask"), model, norm, train=True)
    obs, targets = collate([ds[(0, 1)], ds[(18, 2)]])
    assert obs.images["base_0_rgb"].shape == (2, 3, 112, 112)
    assert obs.images["base_0_rgb"].min() >= -1 and obs.images["base_0_rgb"].max() <= 1
    assert targets.actions.shape == (2, 10, model.action_dim)
    assert targets.reference.shape == (2, 15, model.action_dim)
    assert targets.actions_valid[0].all() and targets.actions_valid[1].sum() == 2  # rows 18, 19 of a 20-frame ep
    assert targets.reference_valid[1].sum() == 1
    # Padded dims are zero targets that the loss trains (no dim mask), as in openpi.
    assert targets.dim_mask is None
    assert (targets.actions[..., 4:] == 0).all() and (targets.reference[..., 4:] == 0).all()
    assert (targets.actions[..., 4:] == 0).all()
    text = bytes((obs.tokens[0][obs.token_mask[0]][1:] - 2).tolist()).decode()
    assert text.startswith("Task: reach goal 0, State: ")
    # The same (row, seed) gives the same augmented sample; another seed a different one.
    a, b, c = ds[(5, 3)], ds[(5, 3)], ds[(5, 4)]
    assert torch.equal(a["images"]["base_0_rgb"], b["images"]["base_0_rgb"])
    assert not torch.equal(a["images"]["base_0_rgb"], c["images"]["base_0_rgb"])


def test_steps_past_the_episode_end_repeat_the_last_frame_and_are_supervised(setup):
    """The official pipeline: LeRobot clamps the window to the episode, openpi drops `actions_is_pad`, and
    LiberoACOTInputs cuts both chunks from it, so the repeated last frame is a real target (no mask)."""
    data, model, norm = setup
    assert data.pad_steps == "repeat"
    ds = ACoTDataset(data, model, norm, train=False)
    obs, targets = collate([ds[18]])  # rows 18, 19 of a 20-frame episode, then row 19 again
    assert targets.actions_valid.all() and targets.reference_valid.all()
    last = ds.actions[19] - np.where(DELTA, ds.state[18], 0)
    np.testing.assert_allclose(targets.actions[0, 1:, :4].numpy(), np.tile(norm.normalize("action", last), (9, 1)),
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    ref_last = norm.normalize(REFERENCE_STATS_KEY, last)
    np.testing.assert_allclose(targets.reference[0, 1:, :4].numpy(), np.tile(ref_last, (14, 1)), rtol=1e-5, atol=1e-5)


def test_reference_has_its_own_statistics(setup):
    """As scripts/compute_norm_stats.py's "coarse_actions": the reference chunk (15 steps every 2nd frame, after
    the delta transform, repeated last frames included) has statistics of its own, and normalizes with them."""
    data, model, norm = setup
    ds = ACoTDataset(data, model, None, train=False)
    chunks = [ds.action_chunk(row, 15, 2)[0] for row in range(len(ds))]
    want = FeatureStats.of(np.concatenate(chunks))
    have = norm.stats[REFERENCE_STATS_KEY]
    for f in ("mean", "std", "q01", "q99"):
        np.testing.assert_allclose(getattr(have, f), getattr(want, f), rtol=1e-9)
    assert not np.allclose(have.std, norm.stats["action"].std)  # a 30-frame window spreads wider than 10 frames
    sample = ACoTDataset(data, model, norm, train=False)[3]
    raw = ds.actions[np.minimum(3 + 2 * np.arange(15), 19)] - np.where(DELTA, ds.state[3], 0)  # episode 0: rows 0-19
    np.testing.assert_allclose(sample["reference"][:, :4].numpy(), norm.normalize(REFERENCE_STATS_KEY, raw),
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    assert norm.meta["reference_shift"] == 2 and norm.meta["pad_steps"] == "repeat"


def test_stats_without_reference_statistics_are_refused_for_ear_models(setup):
    data, model, norm = setup
    old = Normalizer({k: v for k, v in norm.stats.items() if k != REFERENCE_STATS_KEY}, norm.mode, norm.meta)
    with pytest.raises(ValueError, match=f"{REFERENCE_STATS_KEY!r}.*rerun `acot stats`"):
        check_stats_meta(old, data, model, "old.json")
    check_stats_meta(old, data, make_config("pi05", "tiny"), "old.json")  # no EAR: the reference is never read
    check_stats_meta(norm, data, model, "new.json")


def test_mask_option_keeps_valid_steps_only_in_the_statistics(setup):
    data, model, _ = setup
    masked = compute_stats(dataclasses.replace(data, pad_steps="mask"), model)
    ds = ACoTDataset(data, model, None, train=False)
    valid = [ds.action_chunk(r, 15, 2)[0][: (20 - r % 20 + 1) // 2] for r in range(len(ds))]
    np.testing.assert_allclose(masked.stats[REFERENCE_STATS_KEY].mean, FeatureStats.of(np.concatenate(valid)).mean)


def test_chunk_targets_are_normalized_deltas(setup):
    data, model, norm = setup
    ds = ACoTDataset(data, model, norm, train=False)
    sample = ds[3]
    raw = ds.actions[3:13] - np.where([True, True, True, False], ds.state[3], 0)
    np.testing.assert_allclose(sample["actions"][:, :4].numpy(), norm.normalize("action", raw), rtol=1e-5, atol=1e-5)


def test_bad_configs_are_named(setup):
    data, model, norm = setup
    with pytest.raises(KeyError, match="observation.images.top"):
        ACoTDataset(dataclasses.replace(data, cameras={"base_0_rgb": "observation.images.top"}), model, norm)
    with pytest.raises(ValueError, match="delta_mask"):
        ACoTDataset(dataclasses.replace(data, delta_mask=(True,)), model, norm)
    with pytest.raises(ValueError, match="acot stats"):
        ACoTDataset(data, model, None)[0]


def test_output_transform_unnormalizes_the_reference_with_its_statistics(setup):
    from acot.data.pipeline import OutputTransform

    _, _, norm = setup
    z = np.full((15, 32), 0.5)
    got = OutputTransform(norm, "action").reference(z, None)
    np.testing.assert_allclose(got, norm.unnormalize(REFERENCE_STATS_KEY, z[:, :4]), rtol=1e-6)
    # Statistics from before: the reference was trained with the action statistics, so it comes back with them.
    old = Normalizer({k: v for k, v in norm.stats.items() if k != REFERENCE_STATS_KEY}, norm.mode)
    np.testing.assert_allclose(OutputTransform(old, "action").reference(z, None), old.unnormalize("action", z[:, :4]),
                               rtol=1e-6)  # fmt: skip


def test_norm_mode_follows_the_official_code_per_model():
    from acot.config import make_config
    from acot.data.dataset import DataConfig, norm_mode_for

    auto = DataConfig()
    assert norm_mode_for(auto, make_config("acot", "tiny")) == "mean_std"  # official ACoT: z-score
    assert norm_mode_for(auto, make_config("acot_iar", "tiny")) == "mean_std"
    assert norm_mode_for(auto, make_config("pi05", "tiny")) == "quantile"  # openpi pi0.5
    assert norm_mode_for(auto, make_config("pi0", "tiny")) == "mean_std"  # openpi pi0
    assert norm_mode_for(DataConfig(norm_mode="quantile"), make_config("acot", "tiny")) == "quantile"
