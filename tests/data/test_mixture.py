"""Training on several datasets: the weighted sampler, one normalization over the mixture, per-dataset key maps,
each frame's own task, and the errors for settings that do not fit."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from acot.config import make_config
from acot.data.dataset import DataConfig, check_stats_meta, collate, compute_stats, default_stats_path, stats_meta
from acot.data.mixture import MixtureDataset
from acot.data.sampling import StepBatches, WeightedBatches, batch_sampler
from acot.data.transforms import Normalizer
from tests.data.helpers import write_keyed_dataset

REPO = Path(__file__).resolve().parents[2]
MODEL = make_config("acot", "tiny")
DELTA = (True, True, True, False)
# Dataset B names its cameras, state and actions differently from dataset A.
B_KEYS = {"cameras": ("observation.images.top", "observation.images.hand"), "state_key": "robot.state",
          "action_key": "robot.action"}  # fmt: skip
MAPS = {"0:base_0_rgb": "observation.images.front", "0:wrist_0_rgb": "observation.images.wrist",
        "1:base_0_rgb": "observation.images.top", "1:wrist_0_rgb": "observation.images.hand"}  # fmt: skip


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """Datasets A (2 episodes, 15 frames, task "pick the cube") and B (3 episodes, 21 frames, "place the cup")."""
    tmp = tmp_path_factory.mktemp("mix")
    a = write_keyed_dataset(tmp / "a", lengths=(6, 9), task="pick the cube", seed=0)
    b = write_keyed_dataset(tmp / "b", lengths=(5, 7, 9), task="place the cup", seed=1, **B_KEYS)
    cfg = DataConfig(root=(str(a[0]), str(b[0])), cameras=MAPS, state_key=("observation.state", "robot.state"),
                     action_key=("action", "robot.action"), delta_mask=DELTA)  # fmt: skip
    return cfg, a[1], b[1]


def _counts(sampler, offsets) -> tuple[np.ndarray, np.ndarray]:
    rows = np.array([r for batch in sampler for r, _ in batch])
    return np.bincount(np.searchsorted(offsets, rows, side="right") - 1, minlength=len(offsets) - 1), rows


def _within_binomial(counts: np.ndarray, probs: np.ndarray, sigmas: float = 4.0) -> None:
    n = counts.sum()
    tolerance = sigmas * np.sqrt(n * probs * (1 - probs))
    assert (np.abs(counts - n * probs) <= tolerance).all(), f"counts {counts}, expected {n * probs} +- {tolerance}"


def test_the_weighted_sampler_draws_datasets_by_weight_and_frames_uniformly():
    sizes, weights = [40, 25, 10], [0.5, 0.2, 0.3]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    sampler = WeightedBatches(sizes, weights, batch=64, seed=3, start=0, stop=300)
    counts, rows = _counts(sampler, offsets)
    _within_binomial(counts, np.array(weights))
    # Within a dataset every frame is as likely: each row's count is binomial with p = w_i / size_i.
    per_row = np.bincount(rows, minlength=offsets[-1])
    _within_binomial(per_row, np.repeat(np.array(weights) / sizes, sizes))
    # Any scale of weights is the same distribution; a zero weight leaves a dataset out.
    assert list(WeightedBatches(sizes, [5, 2, 3], 64, 3, 0, 5)) == list(WeightedBatches(sizes, weights, 64, 3, 0, 5))
    counts, _ = _counts(WeightedBatches(sizes, [1, 0, 1], 64, 3, 0, 50), offsets)
    assert counts[1] == 0 and counts.min(initial=1) == 0 and counts[0] > 0 and counts[2] > 0


def test_without_weights_frames_are_drawn_uniformly_from_the_concatenation():
    """The official default: MultiLeRobotDataset shuffled, i.e. each dataset in proportion to its frames."""
    sizes = [40, 25, 10]
    sampler = batch_sampler(sizes, (), batch=64, seed=3, start=0, stop=300)
    assert isinstance(sampler, StepBatches) and sampler.n == 75
    counts, _ = _counts(sampler, np.concatenate([[0], np.cumsum(sizes)]))
    _within_binomial(counts, np.array(sizes) / 75)
    # One dataset reads the same rows with or without a weight: its training runs do not change.
    assert list(batch_sampler([75], (2.0,), 8, 0, 0, 3)) == list(StepBatches(75, 8, 0, 0, 3))


def test_the_weighted_sampler_is_a_function_of_seed_and_step():
    """What exact resume relies on: a sampler started at step k yields what an uninterrupted one yields from k,
    and the ranks' parts of a batch make up the whole batch."""
    args = ([40, 25, 10], [0.5, 0.2, 0.3], 8, 7)
    full = list(WeightedBatches(*args, start=0, stop=10))
    assert list(WeightedBatches(*args, start=0, stop=4)) + list(WeightedBatches(*args, start=4, stop=10)) == full
    assert list(WeightedBatches(*args[:3], 8, start=0, stop=10)) != full
    halves = [list(WeightedBatches(*args, 0, 10, part=slice(i * 4, (i + 1) * 4))) for i in (0, 1)]
    assert [a + b for a, b in zip(*halves, strict=True)] == full
    assert len({seed for batch in full for _, seed in batch}) > 70  # per-sample augmentation seeds


def test_mixture_statistics_are_the_statistics_of_the_concatenated_frames(two):
    cfg, a, b = two
    stats = compute_stats(cfg, MODEL)
    assert set(stats.stats) == {"observation.state", "action", "coarse_actions"}  # the first dataset's names

    def chunks(data, horizon, shift):
        """Every frame's chunk, steps past its episode's end repeating the last frame, as deltas (numpy only; the
        reader reads numbers as float64)."""
        action, state = data["action"].astype(np.float64), data["state"].astype(np.float64)
        out, start = [], 0
        for n in data["lengths"]:
            for t in range(n):
                rows = start + np.minimum(t + shift * np.arange(horizon), n - 1)
                out.append(action[rows] - np.where(np.array(DELTA), state[start + t], 0))
            start += n
        return np.concatenate(out)

    want = {"observation.state": np.concatenate([a["state"], b["state"]])}
    for key, traj in (("action", MODEL.head), ("coarse_actions", MODEL.reference)):
        want[key] = np.concatenate([chunks(a, traj.horizon, traj.shift), chunks(b, traj.horizon, traj.shift)])
    for key, x in want.items():
        x = x.astype(np.float64)
        got = stats.stats[key]
        for name, value in (("mean", x.mean(0)), ("std", x.std(0)), ("q01", np.quantile(x, 0.01, axis=0)),
                            ("q99", np.quantile(x, 0.99, axis=0))):  # fmt: skip
            np.testing.assert_allclose(getattr(got, name), value, rtol=1e-12, atol=1e-12, err_msg=f"{key} {name}")
    # Not the statistics of either dataset alone (their means differ by construction).
    alone = compute_stats(dataclasses.replace(cfg, root=cfg.roots[0], cameras={}, state_key="observation.state",
                                              action_key="action"), MODEL)  # fmt: skip
    assert not np.allclose(alone.stats["observation.state"].mean, stats.stats["observation.state"].mean)
    assert stats.meta["roots"] == list(cfg.roots) and stats.meta["state_key"] == ["observation.state", "robot.state"]


def test_per_dataset_key_maps_give_one_batch_layout_and_each_frame_its_own_task(two):
    cfg, a, b = two
    norm = compute_stats(cfg, MODEL)
    mix = MixtureDataset.build(cfg, MODEL, norm, train=False)
    assert len(mix) == 36 and mix.sizes == [15, 21] and mix.locate(15) == (1, 0) and mix.locate(14) == (0, 14)
    assert [m.cameras for m in mix.members] == [
        {"base_0_rgb": "observation.images.front", "wrist_0_rgb": "observation.images.wrist"},
        {"base_0_rgb": "observation.images.top", "wrist_0_rgb": "observation.images.hand"},
    ]
    obs, targets = collate([mix[3], mix[15 + 4]])
    assert {k: v.tolist() for k, v in obs.image_masks.items()} == {"base_0_rgb": [True] * 2, "wrist_0_rgb": [True] * 2}
    # The same camera of both datasets landed on the same model camera (camera 0 holds 40, camera 1 80).
    for key, level in (("base_0_rgb", 40), ("wrist_0_rgb", 80)):
        img = obs.images[key]
        assert torch.allclose(img[0], img[1]) and abs(float(img[0, :, 56, 56].mean()) - (level / 127.5 - 1)) < 1e-3
    # Each frame's state and actions come from its own dataset's columns, normalized with the joint statistics.
    np.testing.assert_allclose(norm.unnormalize("observation.state", obs.state[1, :4].double().numpy()),
                               b["state"][4], rtol=1e-5, atol=1e-5)  # fmt: skip
    assert targets.actions.shape == (2, MODEL.head.horizon, MODEL.action_dim)
    # Each frame is prompted with its own dataset's task.
    assert mix.frame(3)["prompt"] == "pick the cube" and mix.frame(19)["prompt"] == "place the cup"
    for i, task in ((0, "pick the cube"), (1, "place the cup")):
        text = bytes((obs.tokens[i][obs.token_mask[i]][1:] - 2).tolist()).decode()
        assert text.startswith(f"Task: {task}, State: ")
    spec = mix.inputs_spec()
    assert spec["state_key"] == "observation.state" and spec["cameras"] == mix.members[0].cameras
    assert [d["state_key"] for d in spec["datasets"]] == ["observation.state", "robot.state"]
    assert [d["frames"] for d in spec["datasets"]] == [15, 21]
    # Shared camera entries apply to every dataset; "I:" entries override them for dataset I.
    shared = DataConfig(root=cfg.root, cameras={"base_0_rgb": "x", "1:base_0_rgb": "y", "1:wrist_0_rgb": "z"})
    assert [s.cameras for s in shared.sources()] == [{"base_0_rgb": "x"}, {"base_0_rgb": "y", "wrist_0_rgb": "z"}]


def test_settings_that_do_not_fit_the_datasets_are_named(two, tmp_path):
    cfg, _, _ = two
    a, b = cfg.roots
    with pytest.raises(ValueError, match=r"weights has 1 entries \[1.0\] for 2 datasets"):
        dataclasses.replace(cfg, weights=(1.0,))
    with pytest.raises(ValueError, match=r"finite and >= 0, got \[1.0, -0.5\]"):
        dataclasses.replace(cfg, weights=(1.0, -0.5))
    with pytest.raises(ValueError, match=r"finite and >= 0, got \[1.0, nan\]"):
        dataclasses.replace(cfg, weights=(1.0, float("nan")))
    with pytest.raises(ValueError, match=r"all zero \(\[0.0, 0.0\]\)"):
        dataclasses.replace(cfg, weights=(0.0, 0.0))
    with pytest.raises(ValueError, match=r"state_key names 3 keys .* for 2 datasets"):
        dataclasses.replace(cfg, state_key=("s", "t", "u"))
    with pytest.raises(ValueError, match=r"'2:base_0_rgb': dataset 2 does not exist"):
        dataclasses.replace(cfg, cameras={"2:base_0_rgb": "x"})
    with pytest.raises(ValueError, match=r"b: the dataset has no state column 'observation.state'"):
        compute_stats(DataConfig(root=(a, b)), MODEL)  # B's state is called robot.state
    wide, _ = write_keyed_dataset(tmp_path / "wide", lengths=(5,), dims=(4, 6), seed=2)
    with pytest.raises(ValueError, match=rf"differ in action dims \({a} 'action': 4, {wide} 'action': 6\)"):
        compute_stats(DataConfig(root=(a, str(wide))), MODEL)
    tall, _ = write_keyed_dataset(tmp_path / "tall", lengths=(5,), dims=(5, 4), seed=2)
    with pytest.raises(ValueError, match=rf"differ in state dims \({a} 'observation.state': 4, {tall} .*: 5\)"):
        MixtureDataset.build(DataConfig(root=(a, str(tall))), MODEL, None)
    with pytest.raises(ValueError, match=r"no default statistics file: .*acot stats --root .*a .*b --output FILE"):
        default_stats_path(cfg.root)


def test_statistics_of_another_mixture_are_refused(two):
    cfg, _, _ = two
    a, b = cfg.roots
    norm = compute_stats(cfg, MODEL)
    check_stats_meta(norm, cfg, MODEL, "mix.json")
    # Datasets match by folder name, so moving them keeps the statistics.
    moved = dataclasses.replace(cfg, root=tuple(str(Path("/elsewhere") / Path(r).name) for r in cfg.roots))
    check_stats_meta(norm, moved, MODEL, "mix.json")
    plain = {"state_key": "observation.state", "action_key": "action", "cameras": {}}
    for roots in ((b, a), (a, b, a)):
        other = dataclasses.replace(cfg, root=roots, **plain)
        with pytest.raises(ValueError, match=r"mix.json: statistics were computed with different settings .*roots"):
            check_stats_meta(norm, other, MODEL, "mix.json")
    single = DataConfig(root=a, delta_mask=DELTA)
    with pytest.raises(ValueError, match=r"'roots': \(\[.*\], None\)"):  # mixture statistics, one dataset trained
        check_stats_meta(norm, single, MODEL, "mix.json")
    one = compute_stats(single, MODEL)
    assert "roots" not in one.meta  # one dataset's statistics file stays as it was
    with pytest.raises(ValueError, match=r"'roots': \(None, \["):
        check_stats_meta(one, dataclasses.replace(cfg, state_key="observation.state", action_key="action"), MODEL,
                         "one.json")  # fmt: skip
    with pytest.raises(ValueError, match=r"'state_key': \(\['observation.state', 'robot.state'\], 'robot.state'\)"):
        check_stats_meta(norm, dataclasses.replace(cfg, state_key="robot.state"), MODEL, "mix.json")
    # One name for every dataset is the same setting however it is written.
    same = dataclasses.replace(cfg, state_key="s")
    written = Normalizer(norm.stats, "mean_std", stats_meta(same, MODEL))
    check_stats_meta(written, dataclasses.replace(same, state_key=("s", "s")), MODEL, "same.json")


def test_configs_saved_with_one_root_load_unchanged():
    """Checkpoint configs (results/base/config.json) store `root` as a string; JSON gives lists for tuples."""
    saved = json.loads((REPO / "results/base/config.json").read_text())["train"]["data"]
    cfg = DataConfig(**saved)
    assert cfg.root == saved["root"] and cfg.roots == (saved["root"],) and cfg.delta_mask == ()
    assert cfg == DataConfig(root=saved["root"])
    assert {k: v for k, v in dataclasses.asdict(cfg).items() if k in saved} == {**saved, "delta_mask": ()}
    assert DataConfig(root=["x"]) == DataConfig(root="x") and DataConfig(root=("x",), state_key=["s"]).state_key == "s"
    mix = DataConfig(root=("x", "y"), weights=(2.0, 1.0), state_key=("s", "t"))
    assert DataConfig(**json.loads(json.dumps(dataclasses.asdict(mix)))) == mix


def test_lerobot_v2_and_v3_datasets_mix():
    """The v2.1 dataset lerobot 0.3.3 recorded and the v3 one lerobot 0.6.1 recorded, as one mixture: one
    normalization over the frames lerobot reads from both, each frame with the task lerobot gives it."""
    from safetensors.numpy import load_file

    fixtures = REPO / "tests" / "fixtures"
    names = ("lerobot_dataset_v21", "lerobot_dataset_v3")
    cfg = DataConfig(root=tuple(str(fixtures / n / "dataset") for n in names))
    stats = compute_stats(cfg, MODEL)
    theirs = [load_file(str(fixtures / n / "expected.safetensors")) for n in names]
    state = np.concatenate([t["observation.state"] for t in theirs]).astype(np.float64)
    got = stats.stats["observation.state"]
    for name, value in (("mean", state.mean(0)), ("std", state.std(0)), ("q01", np.quantile(state, 0.01, axis=0)),
                        ("q99", np.quantile(state, 0.99, axis=0))):  # fmt: skip
        np.testing.assert_allclose(getattr(got, name), value, rtol=1e-12, atol=1e-12, err_msg=name)
    mix = MixtureDataset.build(cfg, MODEL, stats, train=False)
    assert [m.ds.version for m in mix.members] == ["v2.1", "v3.0"] and len(mix) == len(state)
    tasks = [t for n in names for t in json.loads((fixtures / n / "expected.json").read_text())["task"]]
    assert [mix.frame(i)["prompt"] for i in range(len(mix))] == tasks
