import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from acot.data.format import DatasetError
from acot.data.reader import LeRobotDataset
from acot.data.writer import LeRobotWriter
from tests.data.helpers import write_dataset


def _set_value(root, column: str, row: int, change) -> pa.Table:
    """Replace one row's value of a column in the first data file (change: old value -> new); -> the old table."""
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    values = table[column].to_pylist()
    values[row] = change(values[row])
    pq.write_table(table.set_column(table.column_names.index(column), column, pa.array(values)), path)
    return table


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
    _set_value(root, "action", 7, lambda row: [*row[:2], float("nan"), *row[3:]])
    with pytest.raises(DatasetError, match=r"file-000.parquet.*'action'.*row 7"):
        LeRobotDataset(root)


def test_mismatched_lengths_are_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=5, video=False)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[1]["length"] = 9
    pq.write_table(pa.Table.from_pylist(rows), path)
    with pytest.raises(DatasetError, match=r"file-000.parquet: episode 1 has length 9 but rows 5..9"):
        LeRobotDataset(root)


def test_missing_column_is_named(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=5, video=False)
    path = root / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).drop(["action"]), path)
    with pytest.raises(DatasetError, match="missing column 'action'"):
        LeRobotDataset(root)


def test_missing_video_is_named_at_open(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=1, length=5)
    (root / "videos/observation.images.front/chunk-000/file-000.mp4").unlink()
    with pytest.raises(DatasetError, match=r"file-000.mp4: video file not found \(camera 'observation.images.front'"):
        LeRobotDataset(root)


FRONT = "observation.images.front"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def _edit_episodes(root, edit) -> None:
    path = root / EPISODES
    pq.write_table(edit(pq.read_table(path)), path)


def test_episode_rows_must_say_where_each_cameras_frames_are(tmp_path):
    """Without them every episode would read file 0 from 0 s: another episode's frames, silently."""
    root = write_dataset(tmp_path / "ds", episodes=3, length=5)
    _edit_episodes(root, lambda t: t.drop([f"videos/{FRONT}/from_timestamp"]))
    with pytest.raises(DatasetError, match=rf"file-000.parquet: no column 'videos/{FRONT}/from_timestamp'"):
        LeRobotDataset(root)


def test_video_lengths_are_checked_against_the_episodes_at_open(tmp_path):
    from acot.data.video import encode_video

    root = write_dataset(tmp_path / "ds", episodes=3, length=5)
    video = root / f"videos/{FRONT}/chunk-000/file-000.mp4"
    encode_video(video, np.zeros((12, 32, 32, 3), np.uint8), 10)  # 12 of the 15 frames
    with pytest.raises(DatasetError, match=r"file-000.mp4: holds 12 frames, but episode 2 \(rows 10..14.* 10..14 of"):
        LeRobotDataset(root)
    encode_video(video, np.zeros((15, 16, 32, 3), np.uint8), 10)
    with pytest.raises(DatasetError, match=r"file-000.mp4: frames are 16x32, but info.json gives camera"):
        LeRobotDataset(root)


def test_episode_and_video_spans_must_agree(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=5)
    col = f"videos/{FRONT}/to_timestamp"
    _edit_episodes(root, lambda t: t.set_column(t.column_names.index(col), col, pa.array([0.4, 1.0])))
    with pytest.raises(DatasetError, match=r"file-000.parquet: episode 0 has 5 rows but its .* spans 0.0000..0.4000 s"):
        LeRobotDataset(root)


def test_every_frame_needs_a_known_task(tmp_path):
    root = write_dataset(tmp_path / "ds", episodes=2, length=5, video=False)
    table = _set_value(root, "task_index", 3, lambda _: 7)
    path = root / "data/chunk-000/file-000.parquet"
    with pytest.raises(DatasetError, match=r"file-000.parquet: task_index values \[7\] are not in .*tasks.parquet"):
        LeRobotDataset(root)
    pq.write_table(table.drop(["task_index"]), path)
    with pytest.raises(DatasetError, match="missing column 'task_index'"):
        LeRobotDataset(root)


FEATURES = {
    FRONT: {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": [3], "names": None},
    "action": {"dtype": "float32", "shape": [2], "names": None},
}


def _episode(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None, None, None]
    return {FRONT: np.broadcast_to((t * 20 + seed * 50) % 256, (n, 32, 32, 3)).astype(np.uint8),
            "observation.state": rng.normal(size=(n, 3)), "action": rng.normal(size=(n, 2))}  # fmt: skip


def test_each_frame_has_its_own_task(tmp_path):
    tasks = [["open", "open", "close", "close", "open"], ["wave"] * 3, ["close", "wave", "wave", "open"]]
    with LeRobotWriter(tmp_path / "ds", fps=10, features=FEATURES) as w:
        for e, ts in enumerate(tasks):
            w.add_episode(_episode(len(ts), e), task=ts)
        w.finalize()
    ds = LeRobotDataset(tmp_path / "ds")
    assert ds.tasks == {0: "open", 1: "close", 2: "wave"}
    assert [ds.task(row) for row in range(len(ds))] == sum(tasks, [])
    assert [e.tasks for e in ds.episodes] == [("open", "close"), ("wave",), ("close", "wave", "open")]
    assert ds.column("task_index").tolist() == [0, 0, 1, 1, 0, 2, 2, 2, 1, 2, 2, 0]


def test_writer_starts_new_files_at_the_size_limits(tmp_path):
    lengths = (30, 25, 40, 20, 35)
    with LeRobotWriter(tmp_path / "ds", fps=10, features=FEATURES, data_file_mb=0.001, video_file_mb=0.0005) as w:
        for e, n in enumerate(lengths):
            w.add_episode(_episode(n, e), task=f"task {e % 2}")
        w.finalize()
    ds = LeRobotDataset(tmp_path / "ds")
    assert len(list((tmp_path / "ds/data").glob("*/*.parquet"))) >= 3
    files = [e.video[FRONT].path.name for e in ds.episodes]
    assert len(set(files)) >= 2 and files == sorted(files)
    want = np.concatenate([_episode(n, e)["action"] for e, n in enumerate(lengths)])
    np.testing.assert_array_equal(ds.column("action"), want.astype(np.float32))
    for e, ep in enumerate(ds.episodes):
        assert ep.video[FRONT].from_timestamp == 0 or files[e - 1] == files[e]
        for i in (0, ep.length - 1):
            img = ds.image(FRONT, ep.start + i).astype(int)
            assert np.abs(img - _episode(ep.length, e)[FRONT][i]).mean() < 3, (e, i)


def test_an_interrupted_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError, match="stop"):
        with LeRobotWriter(tmp_path / "ds", fps=10, features=FEATURES) as w:
            w.add_episode(_episode(5, 0), task="t")
            raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []


def test_bad_episodes_are_refused_by_name(tmp_path):
    w = LeRobotWriter(tmp_path / "ds", fps=10, features=FEATURES)
    with pytest.raises(ValueError, match=r"task: one non-empty string, or one per frame \(5\); got 2"):
        w.add_episode(_episode(5, 0), task=["a", "b"])
    bad = _episode(5, 0)
    bad["action"][2, 1] = np.nan
    with pytest.raises(ValueError, match=r"feature 'action': NaN/inf at frame 2"):
        w.add_episode(bad, task="t")
    with pytest.raises(ValueError, match=r"missing \['action'\]"):
        w.add_episode({k: v for k, v in _episode(5, 0).items() if k != "action"}, task="t")
    with pytest.raises(ValueError, match="no episodes were added"):
        w.finalize()
    with pytest.raises(ValueError, match="written by the writer itself"):
        LeRobotWriter(tmp_path / "ds2", fps=10, features=FEATURES | {"timestamp": {"dtype": "float32", "shape": [1]}})
