"""`acot convert-dataset`: the v2.1 / v2.0 datasets lerobot 0.3.3 wrote (tests/fixtures/lerobot_dataset_v2*) as v3.0
read back by our reader as the source reads (numbers, indices and tasks exactly, PNG cameras exactly, video cameras
within the encoder's loss); an existing destination is refused and a failed run leaves nothing behind."""

from __future__ import annotations

import numpy as np
import pytest

from acot.cli import main
from acot.data import LeRobotDataset
from acot.data import convert as convert_mod
from tests.data.test_lerobot_v2_fixture import VERSIONS

# AV1 (CRF 30) encoding the decoded 16x32 frames again: measured mean 1.7 levels (max 28 at the pattern's sharp
# edges); the neighbouring frame is 12.3 levels away on average, so a frame off by one fails.
VIDEO_MEAN_ATOL = 3.0


@pytest.mark.parametrize("version", VERSIONS)
def test_converted_dataset_reads_as_the_source(version, tmp_path, capsys):
    src = VERSIONS[version] / "dataset"
    main(["convert-dataset", str(src), str(tmp_path / "v3")])
    assert "wrote" in capsys.readouterr().out
    a, b = LeRobotDataset(src), LeRobotDataset(tmp_path / "v3")
    assert b.version == "v3.0" and len(a) == len(b) and a.camera_keys == b.camera_keys
    assert [(e.index, e.length, e.tasks) for e in a.episodes] == [(e.index, e.length, e.tasks) for e in b.episodes]
    assert [a.task(i) for i in range(len(a))] == [b.task(i) for i in range(len(b))]
    for key in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index"):
        np.testing.assert_array_equal(b.column(key), a.column(key), err_msg=key)
    for cam in a.camera_keys:
        x = np.stack([a.image(cam, i) for i in range(len(a))]).astype(int)
        y = np.stack([b.image(cam, i) for i in range(len(b))]).astype(int)
        if cam in a.video_keys:
            assert np.abs(x - y).mean() <= VIDEO_MEAN_ATOL, cam
        else:
            np.testing.assert_array_equal(x, y, err_msg=cam)


def test_an_existing_destination_is_refused(tmp_path):
    (tmp_path / "v3").mkdir()
    (tmp_path / "v3" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="already exists"):
        main(["convert-dataset", str(VERSIONS["v2.1"] / "dataset"), str(tmp_path / "v3")])
    assert [p.name for p in (tmp_path / "v3").iterdir()] == ["keep.txt"]


def test_a_failed_conversion_leaves_nothing(tmp_path, monkeypatch):
    calls = []
    original = convert_mod.LeRobotWriter.add_episode

    def add_episode(self, frames, task):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("interrupted")
        original(self, frames, task)

    monkeypatch.setattr(convert_mod.LeRobotWriter, "add_episode", add_episode)
    with pytest.raises(RuntimeError, match="interrupted"):
        convert_mod.convert_dataset(VERSIONS["v2.0"] / "dataset", tmp_path / "v3")
    assert list(tmp_path.iterdir()) == []
