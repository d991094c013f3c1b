"""Datasets: the LeRobot format on disk (format, reader, reader_v2, writer, video, stats), the training dataset and
its transforms. `LeRobotDataset` (reads codebase_version v3.0, v2.1 and v2.0), `LeRobotWriter` (writes v3.0) and
`DatasetError` are the public names of the reader, the writer and the error both raise; they are imported on first
use so that `acot.data.transforms` stays light."""

from __future__ import annotations

_PUBLIC = {"LeRobotDataset": "reader", "LeRobotWriter": "writer", "DatasetError": "format"}
__all__ = list(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(f"acot.data.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module 'acot.data' has no attribute {name!r}")
