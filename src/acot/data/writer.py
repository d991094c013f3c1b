"""Writing a LeRobot v3 dataset with pyarrow and av, in the layout `lerobot` 0.6 writes and can extend."""

from __future__ import annotations

import io
import json
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from acot.data.format import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILE_MB,
    DATA_PATH,
    DATASET_VIDEO,
    EPISODES_PATH,
    IMAGE_TYPE,
    INDEX_COLUMNS,
    INDEX_FEATURES,
    STAT_NAMES,
    TASKS_PATH,
    VIDEO_FILE_MB,
    VIDEO_PATH,
)
from acot.data.stats import aggregate_stats, image_stats, vector_stats
from acot.data.video import VideoFile, video_info

_ARROW_TYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
                "bool": pa.bool_()}  # fmt: skip


def _data_schema(features: dict[str, dict]) -> pa.Schema:
    """The data files' schema as LeRobot writes it (Hugging Face datasets' types, with their `huggingface` schema
    metadata): image struct{bytes, path}, fixed-size lists for vectors, plain values for shape [1]."""
    fields, hf = [], {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            fields.append(pa.field(key, IMAGE_TYPE))
            hf[key] = {"_type": "Image"}
        elif list(ft["shape"]) == [1]:
            fields.append(pa.field(key, _ARROW_TYPES[ft["dtype"]]))
            hf[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            fields.append(pa.field(key, pa.list_(_ARROW_TYPES[ft["dtype"]], ft["shape"][0])))
            hf[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "List"}
    meta = {"huggingface": json.dumps({"info": {"features": hf}})}
    return pa.schema(fields, metadata=meta)


def _tasks_table(tasks: dict[str, int]) -> pa.Table:
    """meta/tasks.parquet as pandas writes LeRobot's tasks DataFrame: a task_index column and the task string as
    the index (a `task` column that the pandas metadata names as the index), written here without pandas."""
    column = lambda name, kind, numpy: {  # noqa: E731
        "name": name, "field_name": name, "pandas_type": kind, "numpy_type": numpy, "metadata": None
    }  # fmt: skip
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [column(None, "unicode", "object") | {"metadata": {"encoding": "UTF-8"}}],
        "columns": [column("task_index", "int64", "int64"), column("task", "unicode", "object")],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    metadata = {"pandas": json.dumps(pandas_meta)}
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())], metadata=metadata)
    return pa.table({"task_index": list(tasks.values()), "task": list(tasks)}, schema=schema)


def _nested(value: np.ndarray) -> list:
    return np.asarray(value).tolist()


def _stats_type(value: np.ndarray, count: bool) -> pa.DataType:
    kind: pa.DataType = pa.int64() if count else pa.float64()
    for _ in range(np.ndim(value)):
        kind = pa.list_(kind)
    return kind


class LeRobotWriter:
    """Writes one LeRobot v3 dataset episode by episode, in the layout `lerobot` 0.6 writes and can extend.

    Each `add_episode` is written at once (data rows as one parquet row group, frames into the open mp4 of each
    camera); a new data / video file starts once the current one has reached `data_file_mb` / `video_file_mb`
    (LeRobot's 100 / 200 MB by default). Everything goes into a temporary folder next to `root` that `finalize()`
    renames into place, so an interrupted write never leaves a half-written dataset at `root` (`abort()`, or
    leaving a `with` block by an exception, removes it); an existing `root` is never overwritten.

    Cameras are features of dtype "video" or "image" with shape [height, width, 3]; `video` True / False stores
    every camera as mp4 / as PNG in the data files, None keeps each camera's own dtype. Other features are 1-D.
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: dict[str, dict],
        robot_type: str = "unknown",
        video: bool | None = True,
        data_file_mb: float = DATA_FILE_MB,
        video_file_mb: float = VIDEO_FILE_MB,
    ):
        self.root = Path(root)
        if self.root.exists():
            raise FileExistsError(f"{self.root} already exists; choose a new folder")
        if data_file_mb <= 0 or video_file_mb <= 0:
            raise ValueError(f"file size limits must be positive, got {data_file_mb} and {video_file_mb} MB")
        self.fps, self.robot_type = int(fps), robot_type
        self.data_file_mb, self.video_file_mb = data_file_mb, video_file_mb
        self.features = json.loads(json.dumps(features))  # our own copy, JSON-shaped
        reserved = sorted(set(self.features) & set(INDEX_COLUMNS))
        if reserved:
            raise ValueError(f"features {reserved} are written by the writer itself; leave them out")
        self.cameras = [k for k, f in self.features.items() if f["dtype"] in ("video", "image")]
        for key, ft in self.features.items():
            shape = list(ft.get("shape") or [])
            if key in self.cameras:
                if len(shape) != 3 or shape[-1] != 3:
                    raise ValueError(f"camera {key!r}: shape {shape}, expected [height, width, 3]")
                if video is not None:
                    ft["dtype"] = "video" if video else "image"
            elif ft["dtype"] not in _ARROW_TYPES or len(shape) != 1:
                raise ValueError(f"feature {key!r}: dtype {ft['dtype']!r} shape {shape}; the writer takes 1-D "
                                 f"features of {sorted(_ARROW_TYPES)} and [h, w, 3] cameras")  # fmt: skip
            ft["shape"] = shape
            ft.setdefault("names", None)
            ft.pop("info", None)  # videos: recorded from the written file at finalize()
        self.features |= json.loads(json.dumps(INDEX_FEATURES))
        self._schema = _data_schema(self.features)
        self._tmp: Path | None = None
        self._tasks: dict[str, int] = {}
        self._rows: list[dict] = []  # episode metadata rows
        self._stats: list[dict] = []
        self._frames = 0
        self._data: tuple[pq.ParquetWriter, int] | None = None  # open data file, its arrow bytes so far
        self._data_index = (0, 0)
        self._videos: dict[str, VideoFile] = {}
        self._video_index = {k: (0, 0) for k in self.cameras if self.features[k]["dtype"] == "video"}

    # ---------------------------------------------------------------------------------------------- episodes
    def add_episode(self, frames: dict[str, np.ndarray], task: str | Sequence[str]) -> None:
        """One episode: every feature as an array of frames ("n ..."; cameras uint8 "n h w 3"), and its task, or
        one task per frame (LeRobot's episodes may switch tasks; each frame gets its own task_index)."""
        user = [k for k in self.features if k not in INDEX_COLUMNS]
        missing, extra = sorted(set(user) - set(frames)), sorted(set(frames) - set(user))
        if missing or extra:
            raise ValueError(f"episode features differ from the dataset's: missing {missing}, unknown {extra}")
        lengths = {k: len(frames[k]) for k in user}
        n = next(iter(lengths.values()))
        if len(set(lengths.values())) != 1 or n == 0:
            raise ValueError(f"episode features have different or zero lengths: {lengths}")
        tasks = [task] * n if isinstance(task, str) else list(task)
        if len(tasks) != n or not all(isinstance(t, str) and t for t in tasks):
            raise ValueError(f"task: one non-empty string, or one per frame ({n}); got {len(tasks)} entries")
        values = {k: self._checked(k, frames[k], n) for k in user}
        if self._tmp is None:
            self.root.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.root.name}.", dir=self.root.parent))
        ep_index, start = len(self._rows), self._frames
        task_index = np.array([self._tasks.setdefault(t, len(self._tasks)) for t in tasks], dtype=np.int64)
        frame_index = np.arange(n, dtype=np.int64)
        values |= {
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(n, ep_index, dtype=np.int64),
            "index": np.arange(start, start + n, dtype=np.int64),
            "task_index": task_index,
        }
        row = {"episode_index": ep_index, "tasks": list(dict.fromkeys(tasks)), "length": n}
        row |= self._write_data(values, n)
        row |= {"dataset_from_index": start, "dataset_to_index": start + n}
        for cam in self._video_index:
            row |= self._write_video(cam, values[cam])
        exact = values | {"timestamp": frame_index / self.fps}  # statistics of the times, not their float32 copies
        stats = {k: image_stats(v) if k in self.cameras else vector_stats(v) for k, v in exact.items()}
        row |= {f"stats/{k}/{s}": stat[s] for k, stat in stats.items() for s in STAT_NAMES}
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        self._rows.append(row)
        self._stats.append(stats)
        self._frames += n

    def _checked(self, key: str, value: np.ndarray, n: int) -> np.ndarray:
        ft = self.features[key]
        arr = np.asarray(value)
        if key in self.cameras:
            if arr.shape[1:] != tuple(ft["shape"]) or arr.dtype != np.uint8:
                raise ValueError(f"camera {key!r}: frames {arr.shape} {arr.dtype}, expected uint8 (n, {ft['shape']})")
            return arr
        arr = arr.reshape(n, -1) if arr.ndim == 1 else arr
        if arr.shape != (n, ft["shape"][0]):
            raise ValueError(f"feature {key!r}: shape {np.shape(value)}, expected ({n}, {ft['shape'][0]})")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ValueError(f"feature {key!r}: NaN/inf at frame {int(np.argwhere(~np.isfinite(arr))[0][0])}")
        return arr.astype(ft["dtype"])

    def _write_data(self, values: dict[str, np.ndarray], n: int) -> dict:
        columns = []
        for field in self._schema:
            v = values[field.name]
            if pa.types.is_struct(field.type):
                columns.append(pa.array([{"bytes": _png(img), "path": None} for img in v], type=field.type))
            elif pa.types.is_fixed_size_list(field.type):
                columns.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), type=field.type.value_type),
                                                                 field.type.list_size))  # fmt: skip
            else:
                columns.append(pa.array(v.reshape(-1), type=field.type))
        table = pa.Table.from_arrays(columns, schema=self._schema)
        if self._data is not None and self._data[1] >= self.data_file_mb * 2**20:
            self._data[0].close()
            self._data, self._data_index = None, _next_file(*self._data_index)
        if self._data is None:
            path = self._tmp / DATA_PATH.format(chunk_index=self._data_index[0], file_index=self._data_index[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data = (pq.ParquetWriter(path, self._schema, compression="snappy"), 0)
        self._data[0].write_table(table)  # one row group per episode, as LeRobot writes
        self._data = (self._data[0], self._data[1] + table.nbytes)
        return {"data/chunk_index": self._data_index[0], "data/file_index": self._data_index[1]}

    def _write_video(self, cam: str, images: np.ndarray) -> dict:
        video = self._videos.get(cam)
        if video is not None and video.size() >= self.video_file_mb * 2**20:
            video.close()
            video, self._video_index[cam] = None, _next_file(*self._video_index[cam])
        if video is None:
            chunk, file = self._video_index[cam]
            path = self._tmp / VIDEO_PATH.format(video_key=cam, chunk_index=chunk, file_index=file)
            video = self._videos[cam] = VideoFile(path, self.fps, *images.shape[1:3], DATASET_VIDEO)
        start = video.frames
        video.write(images)
        chunk, file = self._video_index[cam]
        return {
            f"videos/{cam}/chunk_index": chunk,
            f"videos/{cam}/file_index": file,
            f"videos/{cam}/from_timestamp": start / self.fps,
            f"videos/{cam}/to_timestamp": video.frames / self.fps,
        }

    # ---------------------------------------------------------------------------------------------- closing
    def finalize(self) -> Path:
        if not self._rows:
            raise ValueError(f"{self.root}: no episodes were added")
        try:
            self._close_files()
            self._write_meta(self._tmp)
            if self.root.exists():
                raise FileExistsError(f"{self.root} appeared while writing; the dataset was not written")
            self._tmp.rename(self.root)
        except BaseException:
            self.abort()
            raise
        self._tmp = None
        return self.root

    def abort(self) -> None:
        """Drop everything written so far (the temporary folder); `root` stays untouched."""
        try:
            self._close_files()
        finally:
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
                self._tmp = None

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, kind, value, tb) -> None:
        if kind is not None:
            self.abort()

    def _close_files(self) -> None:
        videos, self._videos = self._videos, {}
        data, self._data = self._data, None
        try:
            for video in videos.values():
                video.close()
        finally:
            if data is not None:
                data[0].close()

    def _write_meta(self, out: Path) -> None:
        for cam in self._video_index:  # as LeRobot: from the camera's first file
            first = out / VIDEO_PATH.format(video_key=cam, chunk_index=0, file_index=0)
            self.features[cam]["info"] = video_info(first, DATASET_VIDEO)
        path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        first = self._rows[0]
        columns = {}
        for key in first:
            values = [r[key] for r in self._rows]
            if key.startswith("stats/"):
                kind = _stats_type(first[key], key.endswith("/count"))
                columns[key] = pa.array([_nested(v) for v in values], type=kind)
            elif key == "tasks":
                columns[key] = pa.array(values, type=pa.list_(pa.string()))
            elif key.endswith("_timestamp"):
                columns[key] = pa.array(values, type=pa.float64())
            else:
                columns[key] = pa.array(values, type=pa.int64())
        pq.write_table(pa.table(columns), path)
        pq.write_table(_tasks_table(self._tasks), out / TASKS_PATH)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "fps": self.fps,
            "features": self.features,
            "total_episodes": len(self._rows),
            "total_frames": self._frames,
            "total_tasks": len(self._tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.data_file_mb,
            "video_files_size_in_mb": self.video_file_mb,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self._video_index else None,
            "robot_type": self.robot_type,
            "splits": {"train": f"0:{len(self._rows)}"},
        }
        (out / "meta/info.json").write_text(json.dumps(info, indent=4))
        stats = {k: {s: _nested(v) for s, v in st.items()} for k, st in aggregate_stats(self._stats).items()}
        (out / "meta/stats.json").write_text(json.dumps(stats, indent=4))


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file + 1 >= CHUNKS_SIZE else (chunk, file + 1)


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()
