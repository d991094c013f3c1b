import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from acot.data.lerobot import DatasetError, LeRobotDataset
from tests.data.helpers import write_dataset


@pytest.mark.parametrize("video", [True, False])
def test_write_then_read_round_trip(tmp_path, video):
    root = write_dataset(tmp_path / "ds", episodes=3, length=10, video=video)
    ds = LeRobotDataset(root)
    assert len(ds) == 30 and [e.length for e in ds.episodes] == [10, 10, 10]
    assert ds.tasks == {0: "reach goal 0", 1: "reach goal 1"}
    assert ds.camera_keys == ["observation.images.front", "observation.images.wrist"]
    assert ds.column("action").shape == (30, 4)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 30
    # frame 13 = episode 1, frame 3: the wrist image brightness encodes the frame index
    img = ds.image("observation.images.wrist", 13)
    assert img.shape == (32, 32, 3) and abs(int(img.mean()) - 30) <= 3
    if video:
        assert (root / "videos/observation.images.front/chunk-000/file-000.mp4").is_file()


def test_writer_never_overwrites(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=5)
    with pytest.raises(FileExistsError):
        write_dataset(root)


def test_missing_info_is_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=5)
    (root / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match="info.json"):
        LeRobotDataset(root)


def test_nan_actions_are_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=5, video=False)
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    actions = table["action"].to_pylist()
    actions[7][2] = float("nan")
    pq.write_table(table.set_column(table.column_names.index("action"), "action", pa.array(actions)), path)
    with pytest.raises(DatasetError, match=r"file-000.parquet.*'action'.*row 7"):
        LeRobotDataset(root)


def test_mismatched_lengths_are_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=5, video=False)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[1]["length"] = 9
    pq.write_table(pa.Table.from_pylist(rows), path)
    with pytest.raises(DatasetError, match="episode lengths sum to 14"):
        LeRobotDataset(root)


def test_missing_column_is_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=5, video=False)
    path = root / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).drop(["action"]), path)
    with pytest.raises(DatasetError, match="missing column 'action'"):
        LeRobotDataset(root)


def test_missing_video_is_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=5)
    (root / "videos/observation.images.front/chunk-000/file-000.mp4").unlink()
    ds = LeRobotDataset(root)
    with pytest.raises(DatasetError, match="file-000.mp4"):
        ds.image("observation.images.front", 0)
    np.testing.assert_equal(ds.image("observation.images.wrist", 0).shape, (32, 32, 3))
