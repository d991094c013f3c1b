"""LeRobot v3 datasets both ways with the real `lerobot` 0.6.1 (`make test-lerobot`).

LeRobot runs in the side venv of scripts/lerobot_dataset_interop.py (made on first use). It writes datasets (video
and image cameras, several data / video / metadata files, episodes that switch tasks, a resumed recording) and our
reader must give every value it gives; we write datasets (the writer API and `acot collect`) and LeRobot must read
every row, task, `delta_timestamps` window and statistic of them, extend them (resume + add_frame + save_episode),
edit them (delete_episodes), merge them (with themselves and with a dataset it records) and recompute their
statistics, and our reader must read each result as LeRobot does.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from acot.data.reader import LeRobotDataset
from acot.data.writer import LeRobotWriter

pytestmark = pytest.mark.lerobot

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
import lerobot_dataset_interop as interop  # noqa: E402

TASKS = ("open the drawer", "close the drawer", "wave")


@pytest.fixture(scope="module")
def side() -> Path:
    return interop.side_python()


def assert_reads_as(ds: LeRobotDataset, arrays: dict[str, np.ndarray], tasks: list[str]) -> None:
    """Our reader gives what LeRobot gave: every feature of every row (cameras decoded), and every row's task."""
    assert len(ds) == len(tasks)
    assert set(arrays) == {k for k, f in ds.features.items() if f["dtype"] not in ("string", "language")}
    for key, want in arrays.items():
        got = np.stack([ds.image(key, i) for i in range(len(ds))]) if key in ds.camera_keys else ds.column(key)
        np.testing.assert_array_equal(got.reshape(want.shape).astype(want.dtype), want, err_msg=f"{ds.root}: {key}")
    assert [ds.task(i) for i in range(len(ds))] == tasks


# ------------------------------------------------------------------------------------------------ LeRobot writes
def test_we_read_every_value_of_what_lerobot_wrote(side, tmp_path):
    interop.run_lerobot(side, "write", tmp_path)
    for name, spec in interop.SPECS.items():
        root = tmp_path / name / "dataset"
        ds = LeRobotDataset(root)
        expected = json.loads((tmp_path / name / "expected.json").read_text())
        assert_reads_as(ds, load_file(str(tmp_path / name / "expected.safetensors")), expected["task"])
        assert [(e.index, e.length, sorted(e.tasks)) for e in ds.episodes] == [
            (e["episode_index"], e["length"], e["tasks"]) for e in expected["episodes"]
        ]
        assert len(ds.episodes) == len(spec["episodes"]) + len(spec["resumed"])
        assert any(len(e.tasks) > 1 for e in ds.episodes)  # episodes that switch tasks
        assert len(list(root.glob("data/*/*.parquet"))) > 1 and len(list(root.glob("meta/episodes/*/*"))) > 1
        for cam in ds.video_keys:
            assert len(list(root.glob(f"videos/{cam}/*/*.mp4"))) > 1


# ------------------------------------------------------------------------------------------------ we write
def frames_of(features: dict, episode: int, n: int, rng) -> dict:
    out = {}
    for key, ft in features.items():
        if ft["dtype"] in ("video", "image"):
            h, w, _ = ft["shape"]
            y, x = np.mgrid[:h, :w]
            t = np.arange(n)[:, None, None]
            out[key] = np.stack([(x * 6 + t * 9) % 256, (y * 7 + episode * 40 + 0 * t) % 256,
                                 (x + y + t * 3) % 256], -1).astype(np.uint8)  # fmt: skip
        else:
            out[key] = rng.normal(size=(n, ft["shape"][0])).astype(ft["dtype"]) * (10 if ft["dtype"] == "int64" else 1)
    return out


def write_ours(root: Path, video: bool | None) -> tuple[Path, dict, list[str]]:
    """A dataset from our writer: several data / video files, episodes that switch tasks -> (root, source, tasks)."""
    cams = {"observation.images.front": "video", "observation.images.side": "video", "observation.images.hand": "image"}
    names = ["height", "width", "channels"]
    features = {k: {"dtype": d, "shape": [24, 32, 3], "names": names} for k, d in cams.items()}
    features |= {"observation.state": {"dtype": "float32", "shape": [5], "names": [f"s{i}" for i in range(5)]},
                 "action": {"dtype": "float32", "shape": [4], "names": None},
                 "observation.force": {"dtype": "float64", "shape": [1], "names": None},
                 "observation.step": {"dtype": "int64", "shape": [2], "names": None}}  # fmt: skip
    rng = np.random.default_rng(0)
    source = {k: [] for k in features}
    tasks = []
    with LeRobotWriter(root, fps=15, features=features, robot_type="sim", video=video, data_file_mb=0.002,
                       video_file_mb=0.001) as writer:  # fmt: skip
        for e, n in enumerate((7, 12, 5, 9, 16, 6)):
            frames = frames_of(features, e, n, rng)
            ep_tasks = [TASKS[(e + (e % 2) * (3 * i >= n) + (e % 2) * (3 * i >= 2 * n)) % 3] for i in range(n)]
            writer.add_episode(frames, task=ep_tasks)
            for k, v in frames.items():
                source[k].append(v)
            tasks += ep_tasks
        writer.finalize()
    return root, {k: np.concatenate(v) for k, v in source.items()}, tasks


def collected(root: Path) -> tuple[Path, dict, list[str]]:
    from acot.sim.collect import CollectConfig, collect

    cfg = CollectConfig(out=str(root), tasks=("reach-v3", "drawer-close-v3"), episodes=1, image_size=64, workers=0)
    ds = LeRobotDataset(collect(cfg, progress=False))
    source = {k: np.stack([ds.image(k, i) for i in range(len(ds))]) for k in ds.camera_keys}
    source |= {k: ds.column(k) for k in ("observation.state", "action")}
    return root, source, [ds.task(i) for i in range(len(ds))]


def check_lerobot_read(ours: LeRobotDataset, source: dict, tasks: list[str], out: Path) -> None:
    results = json.loads((out / "results.json").read_text())
    read = {name: load_file(str(out / f"read_{name}.safetensors")) for name in
            ("original", "resumed", "deleted", "merged", "merged_native")}  # fmt: skip
    n = len(ours)

    # Every row as written; video frames as our reader decodes them (the same decoder and conversion).
    for key, want in source.items():
        got = read["original"][key]
        if ours.features[key]["dtype"] == "video":
            want = np.stack([ours.image(key, i) for i in range(n)])
            assert np.abs(got.astype(int) - source[key]).mean() < 8, key  # and close to what was recorded
        np.testing.assert_array_equal(got.reshape(np.shape(want)), np.asarray(want).astype(got.dtype), err_msg=key)
    assert results["original"]["task"] == tasks
    assert results["get_task_index"] == ours_tasks(ours)
    stats = json.loads((ours.root / "meta/stats.json").read_text())
    assert set(results["stats"]) == set(ours.features)  # images and index columns too, as LeRobot writes its own
    for cam in ours.camera_keys:
        assert np.shape(results["stats"][cam]["mean"]) == (3, 1, 1)
    for key, st in stats.items():
        for s, v in st.items():
            np.testing.assert_allclose(results["stats"][key][s], v, rtol=1e-12, err_msg=f"{key}/{s}")

    # delta_timestamps: the action chunk clamped to the episode and flagged past its end, the previous frame.
    windows = load_file(str(out / "delta.safetensors"))
    cam = results["delta"]["camera"]
    for row in results["delta"]["rows"]:
        ep = ours.episodes[ours._episode_of(row)]
        end = ep.start + ep.length
        idx = [min(row + k, end - 1) for k in range(3)]
        np.testing.assert_array_equal(windows[f"{row}/action"], source["action"][idx])
        np.testing.assert_array_equal(windows[f"{row}/action_is_pad"], [row + k >= end for k in range(3)])
        prev = [max(row - 1, ep.start), row]
        np.testing.assert_array_equal(windows[f"{row}/camera"], np.stack([ours.image(cam, i) for i in prev]))
        np.testing.assert_array_equal(windows[f"{row}/camera_is_pad"], [row - 1 < ep.start, False])

    # Every dataset LeRobot made from ours reads here as it reads there.
    for name, arrays in read.items():
        assert_reads_as(LeRobotDataset(results[name]["root"]), arrays, results[name]["task"])
    resumed = LeRobotDataset(results["resumed"]["root"])
    added = load_file(str(out / "added.safetensors"))
    assert len(resumed) == n + 5 and [resumed.task(i) for i in range(n, n + 5)] == results["added_task"]
    for key, value in added.items():
        if key in ours.camera_keys:
            got = np.stack([resumed.image(key, i) for i in range(n, n + 5)])
            assert np.abs(got.astype(int) - value).mean() < 8, key
        else:
            np.testing.assert_array_equal(resumed.column(key)[n:].reshape(value.shape), value)
    for key in ("action", "observation.state"):
        np.testing.assert_array_equal(resumed.column(key)[:n], ours.column(key))
    ep1 = ours.episodes[1]
    keep = np.r_[0 : ep1.start, ep1.start + ep1.length : n + 5]
    deleted, merged = LeRobotDataset(results["deleted"]["root"]), LeRobotDataset(results["merged"]["root"])
    np.testing.assert_array_equal(deleted.column("action"), resumed.column("action")[keep])
    np.testing.assert_array_equal(merged.column("action"), np.concatenate([ours.column("action"),
                                                                           deleted.column("action")]))  # fmt: skip
    assert len(LeRobotDataset(results["merged_native"]["root"])) == 7 + n
    # LeRobot aggregates the per-episode stats columns into the edited dataset's stats.json: exact means.
    deleted_stats = json.loads((deleted.root / "meta/stats.json").read_text())
    np.testing.assert_allclose(deleted_stats["action"]["mean"], deleted.column("action").mean(0), rtol=1e-6)

    # recompute_stats from the data files agrees with the stats we wrote. LeRobot computes float32 features in
    # float32 (its std from E[x^2] - E[x]^2) and quantiles from 5000-bin histograms: tolerances to match.
    tol = {"min": 1e-7, "max": 1e-7, "count": 0, "mean": 1e-5, "std": 1e-3}
    for key, theirs in results["recomputed"].items():
        if key in ours.camera_keys:
            continue
        mine = stats[key]
        for s, rtol in tol.items():
            np.testing.assert_allclose(theirs[s], mine[s], rtol=rtol, atol=1e-6, err_msg=f"{key}/{s}")
        width = (np.asarray(mine["max"]) - np.asarray(mine["min"])) / 5000
        for q in ("q01", "q10", "q50", "q90", "q99"):
            assert (np.abs(np.subtract(theirs[q], mine[q])) <= 2 * width + 1e-6).all(), (key, q, theirs[q], mine[q])


def ours_tasks(ds: LeRobotDataset) -> dict[str, int]:
    return {task: index for index, task in ds.tasks.items()}


@pytest.mark.parametrize("video", [None, False], ids=["video_and_image", "image"])
def test_lerobot_reads_extends_edits_and_merges_what_we_wrote(side, tmp_path, video):
    root, source, tasks = write_ours(tmp_path / "ours", video)
    ours = LeRobotDataset(root)
    assert len(list(root.glob("data/*/*.parquet"))) > 1
    if video is None:
        assert len(list(root.glob("videos/observation.images.front/*/*.mp4"))) > 1
    interop.run_lerobot(side, "read", tmp_path / "lerobot", "--root", str(root))
    check_lerobot_read(ours, source, tasks, tmp_path / "lerobot")


def test_lerobot_reads_what_acot_collect_wrote(side, tmp_path):
    root, source, tasks = collected(tmp_path / "mw")
    interop.run_lerobot(side, "read", tmp_path / "lerobot", "--root", str(root))
    check_lerobot_read(LeRobotDataset(root), source, tasks, tmp_path / "lerobot")
