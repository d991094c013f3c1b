"""Against LeRobot v2.1 / v2.0 datasets the real `lerobot` 0.3.3 recorded (tests/fixtures/lerobot_dataset_v21/ and
_v20/, made by scripts/lerobot_v2_golden.py): our reader gives every value LeRobot's reader gave, names what is
wrong in a broken copy, and `acot stats` / `acot train` run on them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from safetensors.numpy import load_file

from acot.data import LeRobotDataset
from acot.data.format import DatasetError

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
VERSIONS = {"v2.1": FIXTURES / "lerobot_dataset_v21", "v2.0": FIXTURES / "lerobot_dataset_v20"}
FRONT, WRIST = "observation.images.front", "observation.images.wrist"
VIDEO_ATOL = 2  # decoder rounding allowed between LeRobot's torchvision/pyav frames and ours (measured: 0)


def assert_reads_as_lerobot(folder: Path) -> LeRobotDataset:
    """Our reader on folder/dataset gives what LeRobot read back (folder/expected.*): every feature of every row
    (numbers and PNG images exactly, video frames within decoder rounding), every row's task, the episodes."""
    ds = LeRobotDataset(folder / "dataset")
    expected = load_file(str(folder / "expected.safetensors"))
    listed = json.loads((folder / "expected.json").read_text())
    assert ds.version == listed["version"]
    assert set(expected) == {k for k, f in ds.features.items() if f["dtype"] not in ("string", "language")}
    for key, want in expected.items():
        if key in ds.video_keys:
            got = np.stack([ds.image(key, i) for i in range(len(ds))])
            assert got.shape == want.shape, key
            assert np.abs(got.astype(int) - want.astype(int)).max() <= VIDEO_ATOL, key
        elif key in ds.camera_keys:
            np.testing.assert_array_equal(np.stack([ds.image(key, i) for i in range(len(ds))]), want, err_msg=key)
        else:
            np.testing.assert_array_equal(ds.column(key).reshape(want.shape).astype(want.dtype), want, err_msg=key)
    assert [ds.task(i) for i in range(len(ds))] == listed["task"]
    assert [(e.index, e.length, sorted(e.tasks)) for e in ds.episodes] == [
        (e["episode_index"], e["length"], e["tasks"]) for e in listed["episodes"]
    ]
    return ds


@pytest.mark.parametrize("version", VERSIONS)
def test_we_read_every_value_lerobot_read(version):
    ds = assert_reads_as_lerobot(VERSIONS[version])
    root = ds.root
    # What the fixtures cover: two chunk folders, one mp4 per episode, episodes that switch tasks, the version's
    # own statistics file.
    assert {p.parent.name for p in root.glob("data/*/episode_*.parquet")} == {"chunk-000", "chunk-001"}
    assert len({e.video[FRONT].path for e in ds.episodes}) == len(ds.episodes)
    assert sum(len(e.tasks) > 1 for e in ds.episodes) == 2
    assert (root / "meta/episodes_stats.jsonl").is_file() == (version == "v2.1")
    assert (root / "meta/stats.json").is_file() == (version == "v2.0")


def test_training_prompts_follow_each_frames_task():
    from acot.config import make_config
    from acot.data.dataset import ACoTDataset, DataConfig

    folder = VERSIONS["v2.1"]
    ds = ACoTDataset(DataConfig(root=str(folder / "dataset")), make_config("acot", "tiny"), None, train=False)
    tasks = json.loads((folder / "expected.json").read_text())["task"]
    assert [ds.frame(row)["prompt"] for row in range(len(ds))] == tasks


@pytest.fixture
def copy(tmp_path) -> Path:
    """A copy of the v2.1 fixture (folder with dataset/ and expected.*) to break or extend."""
    shutil.copytree(VERSIONS["v2.1"], tmp_path / "v21")
    return tmp_path / "v21"


def test_variable_length_list_columns_read_the_same(copy):
    """Older `datasets` wrote vectors as variable-length lists (as in the v2.0 datasets on the hubs)."""
    for path in (copy / "dataset/data").glob("*/*.parquet"):
        table = pq.read_table(path)
        for name in ("observation.state", "action"):
            col = table[name].cast(pa.list_(pa.float32()))
            table = table.set_column(table.column_names.index(name), name, col)
        pq.write_table(table, path)
    assert pq.read_schema(path).field("action").type == pa.list_(pa.float32())
    assert_reads_as_lerobot(copy)


def _lines(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def test_a_missing_episode_file_is_named(copy):
    root = copy / "dataset"
    (root / "data/chunk-001/episode_000002.parquet").unlink()
    match = r"episode_000002.parquet: file not found \(episode 2, .*episodes.jsonl, line 3"
    with pytest.raises(DatasetError, match=match):
        LeRobotDataset(root)


def test_a_missing_episode_video_is_named(copy):
    root = copy / "dataset"
    (root / f"videos/chunk-001/{FRONT}/episode_000003.mp4").unlink()
    match = rf"episode_000003.mp4: video file not found \(camera '{FRONT}', episodes \[3\]"
    with pytest.raises(DatasetError, match=match):
        LeRobotDataset(root)


def test_a_short_episode_video_is_named(copy):
    from acot.data.video import encode_video

    root = copy / "dataset"
    encode_video(root / f"videos/chunk-000/{FRONT}/episode_000001.mp4", np.zeros((4, 16, 32, 3), np.uint8), 10)
    with pytest.raises(DatasetError, match=r"episode_000001.mp4: holds 4 frames, but episode 1 \(rows 4..9"):
        LeRobotDataset(root)


@pytest.mark.parametrize("name", ["episodes.jsonl", "tasks.jsonl", "episodes_stats.jsonl"])
def test_a_jsonl_line_that_does_not_parse_is_named(copy, name):
    root = copy / "dataset"
    _lines(root / "meta" / name, lambda lines: [lines[0], lines[1][:-3], *lines[2:]])
    with pytest.raises(DatasetError, match=rf"meta/{name}, line 2: not valid JSON"):
        LeRobotDataset(root)


def test_a_jsonl_line_without_a_key_is_named(copy):
    root = copy / "dataset"
    _lines(root / "meta/episodes.jsonl", lambda ls: [ls[0], json.dumps({"episode_index": 1, "tasks": []}), *ls[2:]])
    with pytest.raises(DatasetError, match=r"episodes.jsonl, line 2: no key 'length'"):
        LeRobotDataset(root)


def test_a_task_index_with_no_task_is_named(copy):
    root = copy / "dataset"
    path = root / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    values = table["task_index"].to_pylist()
    values[2] = 7
    pq.write_table(table.set_column(table.column_names.index("task_index"), "task_index", pa.array(values)), path)
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: task_index values \[7\] are not in .*tasks.jsonl"):
        LeRobotDataset(root)


def test_an_episode_task_with_no_task_index_is_named(copy):
    root = copy / "dataset"
    _lines(root / "meta/tasks.jsonl", lambda lines: lines[:2])
    with pytest.raises(DatasetError, match=r"episodes.jsonl, line 2: episode 1 has tasks \['press the green button'\]"):
        LeRobotDataset(root)


def test_lengths_that_disagree_are_named(copy):
    root = copy / "dataset"
    episodes = root / "meta/episodes.jsonl"
    original = episodes.read_text()
    _lines(episodes, lambda lines: [lines[0], lines[1].replace('"length": 6', '"length": 9'), *lines[2:]])
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: holds 6 rows, but .*episodes.jsonl, line 2 gives "
                       r"episode 1 length 9"):  # fmt: skip
        LeRobotDataset(root)
    episodes.write_text(original)
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(info | {"total_frames": 20}))
    with pytest.raises(DatasetError, match=r"info.json: 'total_frames' is 20, but the metadata files give 18"):
        LeRobotDataset(root)


def test_an_unlisted_data_file_is_named(copy):
    root = copy / "dataset"
    shutil.copy(root / "data/chunk-001/episode_000003.parquet", root / "data/chunk-001/episode_000004.parquet")
    with pytest.raises(DatasetError, match=r"episode_000004.parquet: a data file that .*episodes.jsonl does not list"):
        LeRobotDataset(root)


def test_other_versions_are_refused_by_name(copy):
    root = copy / "dataset"
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(info | {"codebase_version": "v1.6"}))
    with pytest.raises(DatasetError, match=r"info.json: codebase_version 'v1.6', expected v3.x, v2.1 or v2.0"):
        LeRobotDataset(root)


@pytest.mark.parametrize("version", VERSIONS)
def test_stats_and_a_tiny_train_run_on_a_v2_dataset(version, tmp_path, capsys):
    from acot.checkpoints import latest_checkpoint
    from acot.cli import main

    root = shutil.copytree(VERSIONS[version] / "dataset", tmp_path / "dataset")
    main(["stats", "--root", str(root)])
    stats = json.loads((root / "meta/acot_norm_stats.json").read_text())
    assert {"observation.state", "action", "coarse_actions"} <= set(stats["features"])
    state = LeRobotDataset(root).column("observation.state")
    np.testing.assert_allclose(stats["features"]["observation.state"]["mean"], state.mean(0), rtol=1e-6)
    main(["train", "tiny", "--data.root", str(root), "--steps", "2", "--batch-size", "2", "--save-every", "2",
          "--out-dir", str(tmp_path / "run"), "--device", "cpu"])  # fmt: skip
    assert "final loss" in capsys.readouterr().out
    assert latest_checkpoint(tmp_path / "run").name == "step_000002"
