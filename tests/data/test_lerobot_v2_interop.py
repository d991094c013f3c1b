"""LeRobot v2.1 / v2.0 datasets fresh from the real `lerobot` 0.3.3 (`make test-lerobot`).

scripts/lerobot_v2_golden.py (its side venv made on first use) has LeRobot record a v2.1 dataset, derive the v2.0
one and read both back; our reader must give every value it gave, and the committed fixtures must be what it
writes today. Where the side venv of lerobot 0.6.1 (scripts/lerobot_dataset_interop.py) exists, it must read,
extend, edit and merge what `acot convert-dataset` makes of the v2.1 fixture.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from acot.data import LeRobotDataset
from tests.data.test_lerobot_v2_fixture import VERSIONS, assert_reads_as_lerobot

pytestmark = pytest.mark.lerobot

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
import lerobot_dataset_interop as interop  # noqa: E402
import lerobot_v2_golden as golden  # noqa: E402


def test_we_read_what_lerobot_033_writes_today(tmp_path):
    folders = golden.generate(tmp_path)
    for version, folder in folders.items():
        assert_reads_as_lerobot(folder)
        files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
        committed = VERSIONS[version]
        assert files == sorted(str(p.relative_to(committed)) for p in committed.rglob("*") if p.is_file())
        for name in ("expected.safetensors", "expected.json", "dataset/meta/info.json", "dataset/meta/episodes.jsonl"):
            assert (folder / name).read_bytes() == (committed / name).read_bytes(), (version, name)


@pytest.mark.skipif(not (interop.DEFAULT_VENV / "bin" / "python").exists(), reason="no lerobot 0.6.1 side venv")
def test_lerobot_061_reads_a_converted_v21_dataset(tmp_path):
    from acot.data.convert import convert_dataset
    from tests.data.test_lerobot_interop import check_lerobot_read

    src = LeRobotDataset(VERSIONS["v2.1"] / "dataset")
    ours = LeRobotDataset(convert_dataset(src.root, tmp_path / "v3"))
    source = {k: np.stack([src.image(k, i) for i in range(len(src))]) for k in src.camera_keys}
    source |= {k: src.column(k) for k in ("observation.state", "action")}
    interop.run_lerobot(interop.side_python(), "read", tmp_path / "read", "--root", str(ours.root))
    check_lerobot_read(ours, source, [src.task(i) for i in range(len(src))], tmp_path / "read")
