import dataclasses

import numpy as np
import pytest
import torch

from acot.config import make_config
from acot.data.dataset import ACoTDataset, DataConfig, collate, compute_stats
from tests.data.helpers import write_dataset


@pytest.fixture
def setup(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=20)
    model = make_config("acot", "tiny")
    data = DataConfig(root=str(root), delta_mask=(True, True, True, False))
    return data, model, compute_stats(data, model)


def test_samples_have_model_shapes_and_pad_masks(setup):
    data, model, norm = setup
    ds = ACoTDataset(data, model, norm, train=True)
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
