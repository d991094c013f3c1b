"""Against a dataset the real `lerobot` 0.6.1 recorded and resumed (tests/fixtures/lerobot_dataset_v3/, made by
scripts/lerobot_dataset_interop.py): our reader gives every value LeRobot's own reader gave, and our writer writes
the same files LeRobot writes (schemas, metadata, columns, per-episode statistics) for the same frames."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from safetensors.numpy import load_file

from acot.data.format import INDEX_COLUMNS
from acot.data.reader import LeRobotDataset
from acot.data.writer import LeRobotWriter

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_dataset_v3"
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
import lerobot_dataset_interop as interop  # noqa: E402  (the spec and frames LeRobot recorded; no side venv here)

SPEC = json.loads((FIXTURE / "meta.json").read_text())["spec"]


def test_we_read_every_value_lerobot_read():
    ds = LeRobotDataset(FIXTURE / "dataset")
    expected = load_file(str(FIXTURE / "expected.safetensors"))
    assert set(expected) == set(ds.features)
    for key, want in expected.items():
        got = np.stack([ds.image(key, i) for i in range(len(ds))]) if key in ds.camera_keys else ds.column(key)
        np.testing.assert_array_equal(got.reshape(want.shape).astype(want.dtype), want, err_msg=key)
    tasks = json.loads((FIXTURE / "expected.json").read_text())
    assert [ds.task(i) for i in range(len(ds))] == tasks["task"]
    assert [(e.index, e.length, sorted(e.tasks)) for e in ds.episodes] == [
        (e["episode_index"], e["length"], e["tasks"]) for e in tasks["episodes"]
    ]
    # What the fixture covers: several data, video and episode-metadata files, an episode switching tasks.
    assert len({e.video["observation.images.front"].path for e in ds.episodes}) == 2
    assert len(list((FIXTURE / "dataset/meta/episodes").glob("*/*.parquet"))) == 2
    assert len(set(tasks["task"][4:10])) == 2


def test_training_prompts_follow_each_frames_task():
    from acot.config import make_config
    from acot.data.dataset import ACoTDataset, DataConfig

    ds = ACoTDataset(DataConfig(root=str(FIXTURE / "dataset")), make_config("acot", "tiny"), None, train=False)
    tasks = json.loads((FIXTURE / "expected.json").read_text())["task"]
    assert [ds.frame(row)["prompt"] for row in range(len(ds))] == tasks


@pytest.fixture(scope="module")
def ours(tmp_path_factory) -> Path:
    """The fixture's episodes (the frames LeRobot recorded, by the same function) written by our writer."""
    info = json.loads((FIXTURE / "dataset/meta/info.json").read_text())
    features = {k: {f: v for f, v in ft.items() if f != "info"} for k, ft in info["features"].items()
                if k not in INDEX_COLUMNS}  # fmt: skip
    root = tmp_path_factory.mktemp("ours") / "dataset"
    with LeRobotWriter(root, fps=info["fps"], features=features, robot_type=info["robot_type"], video=None) as w:
        for e, n in enumerate(SPEC["episodes"] + SPEC["resumed"]):
            frames = [interop.frame_values(SPEC, e, i, n) for i in range(n)]
            w.add_episode({k: np.stack([f[k] for f in frames]) for k in features}, task=[f["task"] for f in frames])
        w.finalize()
    return root


def test_our_files_have_lerobots_schemas_and_metadata(ours):
    theirs = FIXTURE / "dataset"
    data = [pq.read_schema(r / "data/chunk-000/file-000.parquet") for r in (ours, theirs)]
    assert data[0].remove_metadata() == data[1].remove_metadata()  # image struct, fixed-size lists, float32 times
    hf = [json.loads(s.metadata[b"huggingface"])["info"]["features"] for s in data]
    assert hf[0] == hf[1]
    episodes = [pq.read_schema(r / "meta/episodes/chunk-000/file-000.parquet") for r in (ours, theirs)]
    assert episodes[0].names == episodes[1].names  # stats/<feature>/<stat>, meta/episodes/chunk_index, ...
    assert episodes[0].remove_metadata() == episodes[1].remove_metadata()
    tasks = [pq.read_schema(r / "meta/tasks.parquet") for r in (ours, theirs)]
    assert tasks[0].remove_metadata() == tasks[1].remove_metadata()
    pandas = [json.loads(s.metadata[b"pandas"]) for s in tasks]
    for key in ("index_columns", "column_indexes", "columns"):  # `task` is the index pandas restores
        assert pandas[0][key] == pandas[1][key], key
    info = [json.loads((r / "meta/info.json").read_text()) for r in (ours, theirs)]
    assert list(info[0]) == list(info[1])
    assert info[0]["features"] == info[1]["features"]  # the video encoding recorded as LeRobot records its own
    for key in ("codebase_version", "fps", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                "data_path", "video_path", "robot_type", "splits"):  # fmt: skip
        assert info[0][key] == info[1][key], key
    stats = [json.loads((r / "meta/stats.json").read_text()) for r in (ours, theirs)]
    assert {k: {s: np.shape(v) for s, v in st.items()} for k, st in stats[0].items()} == {
        k: {s: np.shape(v) for s, v in st.items()} for k, st in stats[1].items()
    }  # images "3 1 1", index columns too


def _episode_stats(root: Path) -> list[dict]:
    rows = []
    for path in sorted((root / "meta/episodes").glob("*/*.parquet")):
        rows += pq.read_table(path).to_pylist()
    return [{k: np.asarray(v, dtype=float) for k, v in r.items() if k.startswith("stats/")} for r in rows]


def test_our_statistics_are_lerobots(ours):
    """Per-episode stats columns and stats.json as LeRobot computed them from the same frames: min, max, mean and
    count to float32 rounding, std to what LeRobot's float32 sqrt(E[x^2] - E[x]^2) keeps (its numbers here are
    exactly that formula in float32; ours are exact, 2e-4 apart at most); quantiles within its histograms'
    resolution (5000 bins per episode)."""
    rtol = {"/min": 1e-6, "/max": 1e-6, "/mean": 1e-6, "/count": 0, "/std": 5e-4}
    for mine, theirs in zip(_episode_stats(ours), _episode_stats(FIXTURE / "dataset"), strict=True):
        assert mine.keys() == theirs.keys()
        for col, want in theirs.items():
            stat = col[col.rindex("/") :]
            if stat in rtol:
                np.testing.assert_allclose(mine[col], want, rtol=rtol[stat], atol=1e-7, err_msg=col)
            else:
                feature = col.split("/")[1]
                width = np.asarray(theirs[f"stats/{feature}/max"]) - np.asarray(theirs[f"stats/{feature}/min"])
                assert (np.abs(mine[col] - want) <= 2 * width / 5000 + 1e-9).all(), (col, mine[col], want)
    stats = [json.loads((r / "meta/stats.json").read_text()) for r in (ours, FIXTURE / "dataset")]
    for key, st in stats[1].items():
        for s in ("min", "max", "mean", "std", "count"):
            np.testing.assert_allclose(stats[0][key][s], st[s], rtol=rtol["/" + s], atol=1e-7, err_msg=f"{key}/{s}")


def test_what_we_wrote_reads_as_lerobots_recording(ours):
    mine, theirs = LeRobotDataset(ours), LeRobotDataset(FIXTURE / "dataset")
    assert mine.tasks == theirs.tasks and len(mine) == len(theirs)
    for key in ("observation.state", "action", "reward", "timestamp", "frame_index", "index", "task_index"):
        np.testing.assert_array_equal(mine.column(key), theirs.column(key), err_msg=key)
    wrist, front = "observation.images.wrist", "observation.images.front"
    rows = [(e, i, n) for e, n in enumerate(SPEC["episodes"] + SPEC["resumed"]) for i in range(n)]
    errors = []
    for row, (e, i, n) in enumerate(rows):
        assert np.array_equal(mine.image(wrist, row), theirs.image(wrist, row))  # PNG: lossless both ways
        source = interop.frame_values(SPEC, e, i, n)[front].astype(int)
        errors.append([np.abs(ds.image(front, row) - source).mean() for ds in (mine, theirs)])
    # LeRobot's encoder and settings (SVT-AV1, CRF 30, GOP 2), one stream instead of one per episode: as lossy.
    mean_error = np.mean(errors, axis=0)
    assert mean_error[0] < 1.2 * mean_error[1] + 0.5, mean_error
