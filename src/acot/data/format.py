"""The LeRobot dataset format on disk: paths, feature conventions, file-size defaults, the episode record the
reader builds, and the error every reader and writer raises.

Layout (codebase_version v3.0, as `lerobot` 0.6 writes it; the reader also opens v2.1 and v2.0, see
`acot.data.reader_v2`):
    meta/info.json                                   features, fps, path templates, totals, file size limits
    meta/stats.json                                  per-feature statistics (optional for reading)
    meta/tasks.parquet                               task_index column, the task string as the pandas index
    meta/episodes/chunk-XXX/file-XXX.parquet         one row per episode: length, row range, file locations,
                                                     per-episode stats/<feature>/<stat> columns
    data/chunk-XXX/file-XXX.parquet                  one row per frame: features, indices, image columns;
                                                     a frame's task is its task_index (episodes may hold several)
    videos/KEY/chunk-XXX/file-XXX.mp4                camera streams, episodes back to back

Anything malformed raises `DatasetError` naming the file and the problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
# LeRobot's defaults: files per chunk folder, and the size at which a new data / video file starts.
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)
# Datasets are encoded as LeRobot 0.6 encodes by default (AV1 by SVT-AV1, 2-frame GOPs, CRF 30, preset 12), so
# LeRobot can append to them with its defaults and merge them with datasets it recorded; recorded in info.json
# under features[camera]["info"] as LeRobot records its own. Rollout videos for people stay H.264 (encode_video).
DATASET_VIDEO = {"codec": "libsvtav1", "options": {"g": "2", "crf": "30", "preset": "12"}}
REPORT_VIDEO = {"codec": "libx264", "options": {"g": "2", "crf": "18"}}

IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


class DatasetError(ValueError):
    """A dataset on disk is missing something or is inconsistent; the message names the file."""


@dataclass(frozen=True)
class VideoSpan:
    """Where one episode's frames of one camera lie: a file and the time of the episode's first frame in it."""

    path: Path
    from_timestamp: float
    to_timestamp: float | None


@dataclass(frozen=True)
class Episode:
    index: int
    length: int
    start: int  # first global frame row
    tasks: tuple[str, ...]  # every task of the episode (a frame's own task is its task_index)
    video: dict[str, VideoSpan]  # camera -> its file and start time
    source: str = ""  # the episode metadata file (and line) this record came from

    @property
    def task(self) -> str:
        """The episode's first task (episodes LeRobot writes may hold several; see LeRobotDataset.task)."""
        return self.tasks[0] if self.tasks else ""


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DatasetError(f"{path}: cannot read parquet ({exc})") from None


def parquet_columns(path: Path) -> list[str]:
    try:
        return pq.read_schema(path).names
    except Exception as exc:
        raise DatasetError(f"{path}: cannot read parquet ({exc})") from None


def numeric_column(column: pa.ChunkedArray, path: Path, name: str, dtype: type) -> np.ndarray:
    """A numeric column (scalars or equal-length lists) -> "n" or "n d" array, without going through Python lists."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if arr.null_count:
        raise DatasetError(f"{path}: column {name!r} has {arr.null_count} empty (null) rows")
    kind = arr.type
    if not (pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind)):
        return arr.to_numpy(zero_copy_only=False).astype(dtype)
    flat = arr.flatten()
    if flat.null_count:
        raise DatasetError(f"{path}: column {name!r} has empty (null) values inside its rows")
    if pa.types.is_list(flat.type) or pa.types.is_fixed_size_list(flat.type):  # 2-D features: rare, keep it simple
        return np.asarray(arr.to_pylist(), dtype=dtype)
    if pa.types.is_fixed_size_list(kind):
        width = kind.list_size
    else:
        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        width = int(lengths[0]) if len(lengths) else 0
        if (lengths != width).any():
            row = int(np.argmax(lengths != width))
            raise DatasetError(f"{path}: column {name!r} has rows of different lengths ({width} in row 0, "
                               f"{int(lengths[row])} in row {row})")  # fmt: skip
    return flat.to_numpy(zero_copy_only=False).astype(dtype).reshape(len(arr), width)
