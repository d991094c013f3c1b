"""Rewriting any dataset the reader opens (LeRobot v3.0, v2.1 or v2.0) as a LeRobot v3.0 dataset.

Frame by frame through `LeRobotDataset` and `LeRobotWriter`: every numeric feature and every frame's own task are
kept exactly, image cameras stay PNG (lossless), video cameras are decoded and encoded again as the writer encodes
(AV1, so their pixels change by the encoder's loss). Episodes are renumbered 0, 1, ... in their order; statistics
are computed afresh from the frames. The writer works in a temporary folder beside DST and renames it into place
at the end, so nothing is left half-written, and an existing DST is refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acot.data.format import INDEX_COLUMNS
from acot.data.reader import LeRobotDataset
from acot.data.writer import LeRobotWriter


def convert_dataset(src: str | Path, dst: str | Path) -> Path:
    """The dataset at `src` written as LeRobot v3.0 at `dst` (which must not exist) -> `dst`."""
    dst = Path(dst)
    if dst.exists():
        raise FileExistsError(f"{dst} already exists; choose a new folder")
    ds = LeRobotDataset(src)
    features = {k: {f: v for f, v in ft.items() if f != "info"} for k, ft in ds.features.items()
                if k not in INDEX_COLUMNS and ft.get("dtype") not in ("string", "language")}  # fmt: skip
    robot = ds.info.get("robot_type") or "unknown"
    with LeRobotWriter(dst, fps=int(round(ds.fps)), features=features, robot_type=robot, video=None) as writer:
        for ep in ds.episodes:
            rows = range(ep.start, ep.start + ep.length)
            frames = {k: np.stack([ds.image(k, r) for r in rows]) if k in ds.camera_keys
                      else ds.column(k)[ep.start : ep.start + ep.length] for k in features}  # fmt: skip
            writer.add_episode(frames, task=[ds.task(r) for r in rows])
        return writer.finalize()
