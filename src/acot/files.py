"""Reading the project's JSON files (dataset metadata, checkpoint configs and statistics, LeRobot exports) with
errors that name the file (each caller passes the error class of its own domain), and writing the small ones a
resumed run reads back, atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path


def read_json(path: str | Path, error: type[Exception] = ValueError, missing: str = "file not found") -> dict:
    """-> the JSON object in PATH; a missing file raises error("PATH: <missing>"), bad JSON or a top level that is
    not an object raises error("PATH: not valid JSON (...)") / error("PATH: expected a JSON object ...")."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {missing}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def write_json(path: str | Path, data: dict, indent: int | None = 2) -> None:
    """Write DATA to PATH through a temporary file and a rename: a run killed mid-write leaves the old file (or
    none), never a truncated one that the resumed run cannot read."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=indent))
    os.replace(tmp, path)
