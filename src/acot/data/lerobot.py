"""LeRobotDataset v3 on local disk, read and written with pyarrow and av (no `lerobot` dependency).

Layout (codebase_version v3.0, as `lerobot` 0.6 writes it):
    meta/info.json                                   features, fps, path templates, totals, file size limits
    meta/stats.json                                  per-feature statistics (optional for reading)
    meta/tasks.parquet                               task_index column, the task string as the pandas index
    meta/episodes/chunk-XXX/file-XXX.parquet         one row per episode: length, row range, file locations,
                                                     per-episode stats/<feature>/<stat> columns
    data/chunk-XXX/file-XXX.parquet                  one row per frame: features, indices, image columns;
                                                     a frame's task is its task_index (episodes may hold several)
    videos/KEY/chunk-XXX/file-XXX.mp4                camera streams, episodes back to back

Reading checks at open what training needs: the episode rows' `videos/<camera>/...` columns, the task of every
frame, and every video's frame count and size (from the container, nothing decoded). Frames are decoded on demand
by seeking to the keyframe before them and decoding forward, with a few open files per process, so memory does
not grow with the video length and DataLoader workers each keep their own decoders.

Anything malformed raises `DatasetError` naming the file and the problem.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from acot.files import read_json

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


class DatasetError(ValueError):
    """A dataset on disk is missing something or is inconsistent; the message names the file."""


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DatasetError(f"{path}: cannot read parquet ({exc})") from None


def _parquet_columns(path: Path) -> list[str]:
    try:
        return pq.read_schema(path).names
    except Exception as exc:
        raise DatasetError(f"{path}: cannot read parquet ({exc})") from None


def _numeric(column: pa.ChunkedArray, path: Path, name: str, dtype: type) -> np.ndarray:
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
    source: str = ""  # the episode metadata file this row came from

    @property
    def task(self) -> str:
        """The episode's first task (episodes LeRobot writes may hold several; see LeRobotDataset.task)."""
        return self.tasks[0] if self.tasks else ""


class LeRobotDataset:
    """Random access to the frames of a local LeRobot v3 dataset."""

    def __init__(self, root: str | Path, max_open_videos: int = 8):
        self.root = Path(root)
        self.info = read_json(self.root / "meta/info.json", DatasetError, "not found: not a LeRobot v3 dataset folder?")
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DatasetError(f"{self.root / 'meta/info.json'}: codebase_version {version!r}, expected v3.x")
        for key in ("features", "fps"):
            if key not in self.info:
                raise DatasetError(f"{self.root / 'meta/info.json'}: missing key {key!r}")
        self.fps = float(self.info["fps"])
        self.features: dict = self.info["features"]
        self.camera_keys = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.video_keys = [k for k in self.camera_keys if self.features[k]["dtype"] == "video"]
        self.tasks = self._read_tasks()
        self.episodes = self._read_episodes()
        self._episode_pos = {e.index: i for i, e in enumerate(self.episodes)}
        self._columns, self._images = self._read_data()
        self._check()
        self._check_videos()
        self._videos = _VideoFiles(max_open_videos)

    # ---------------------------------------------------------------------------------------------- reading
    def _read_tasks(self) -> dict[int, str]:
        path = self.root / TASKS_PATH
        table = _read_parquet(path)
        names = table.column_names
        if "task_index" not in names:
            raise DatasetError(f"{path}: no 'task_index' column (columns: {names})")
        # LeRobot stores the task string as the pandas index: a column named "task" with pandas metadata.
        text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text_col is None:
            raise DatasetError(f"{path}: no 'task' column or index (columns: {names})")
        return dict(zip(table["task_index"].to_pylist(), table[text_col].to_pylist(), strict=True))

    def _read_episodes(self) -> list[Episode]:
        files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta/episodes'}: no episode metadata files")
        template = self.info.get("video_path") or VIDEO_PATH
        video_cols = {cam: [f"videos/{cam}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
                      for cam in self.video_keys}  # fmt: skip
        episodes = []
        for path in files:
            have = _parquet_columns(path)
            need = ["episode_index", "length", "dataset_from_index"] + [c for cols in video_cols.values() for c in cols]
            missing = [c for c in need if c not in have]
            if missing:
                why = " (the episode rows must say which file and time hold each camera's frames)" if any(
                    c.startswith("videos/") for c in missing) else ""  # fmt: skip
                raise DatasetError(f"{path}: no column {missing[0]!r}{why}; missing {missing}, columns: {have}")
            ends = [f"videos/{cam}/to_timestamp" for cam in self.video_keys]
            optional = [c for c in ("tasks", "dataset_to_index", *ends) if c in have]
            for row in _read_parquet(path, columns=need + optional).to_pylist():
                nulls = [k for k in need if row[k] is None]
                if nulls:
                    raise DatasetError(f"{path}: episode {row['episode_index']} has no value in column {nulls[0]!r}")
                video = {}
                for cam, (chunk, file, start) in video_cols.items():
                    rel = template.format(video_key=cam, chunk_index=int(row[chunk]), file_index=int(row[file]))
                    end = row.get(f"videos/{cam}/to_timestamp")
                    video[cam] = VideoSpan(self.root / rel, float(row[start]), None if end is None else float(end))
                ep = Episode(int(row["episode_index"]), int(row["length"]), int(row["dataset_from_index"]),
                             tuple(row.get("tasks") or ()), video, str(path))  # fmt: skip
                end = row.get("dataset_to_index")
                if end is not None and int(end) - ep.start != ep.length:
                    raise DatasetError(
                        f"{path}: episode {ep.index} has length {ep.length} but rows {ep.start}..{int(end) - 1} "
                        "(dataset_from_index..dataset_to_index)"
                    )
                episodes.append(ep)
        episodes.sort(key=lambda e: e.index)
        seen = [e.index for e in episodes]
        if len(set(seen)) != len(seen):
            raise DatasetError(f"{self.root / 'meta/episodes'}: episode indices appear twice: "
                               f"{sorted({i for i in seen if seen.count(i) > 1})}")  # fmt: skip
        return episodes

    def _read_data(self) -> tuple[dict[str, np.ndarray], dict[str, pa.ChunkedArray]]:
        files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'data'}: no data parquet files")
        columns: dict[str, list[np.ndarray]] = {}
        images: dict[str, list] = {k: [] for k in self.camera_keys if self.features[k]["dtype"] == "image"}
        for path in files:
            table = _read_parquet(path)
            for key in ("action", "episode_index", "frame_index", "index", "task_index", *images):
                if key not in table.column_names:
                    raise DatasetError(f"{path}: missing column {key!r} (columns: {table.column_names})")
            for name in table.column_names:
                if name in images:
                    images[name].extend(table[name].chunks)
                    continue
                kind = (self.features.get(name) or {}).get("dtype", "string")  # columns info.json lacks: skipped
                if name not in INDEX_COLUMNS and kind in ("string", "language", "video", "image"):
                    continue
                arr = _numeric(table[name], path, name, np.int64 if name in INDEX_COLUMNS[1:] else np.float64)
                columns.setdefault(name, []).append(arr)
                if name in ("action", "observation.state") and not np.isfinite(arr).all():
                    row = int(np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))[0][0])
                    raise DatasetError(f"{path}: column {name!r} has NaN/inf (first at row {row})")
            unknown = sorted(set(columns["task_index"][-1].tolist()) - set(self.tasks))
            if unknown:
                raise DatasetError(f"{path}: task_index values {unknown} are not in {self.root / TASKS_PATH} "
                                   f"(which has {sorted(self.tasks)})")  # fmt: skip
        try:
            chunks = {k: pa.chunked_array(v, type=v[0].type if v else _IMAGE_TYPE) for k, v in images.items()}
        except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
            raise DatasetError(f"{self.root / 'data'}: image columns differ between files ({exc})") from None
        return {k: np.concatenate(v) for k, v in columns.items()}, chunks

    def _check(self) -> None:
        n = len(self._columns["index"])
        total = sum(e.length for e in self.episodes)
        if total != n:
            raise DatasetError(f"{self.root}: episode lengths sum to {total} frames but the data files hold {n} rows")
        for name, arr in self._columns.items():
            if len(arr) != n:
                raise DatasetError(f"{self.root}: column {name!r} has {len(arr)} rows, expected {n}")
        for ep in self.episodes:
            rows = self._columns["episode_index"][ep.start : ep.start + ep.length]
            if len(rows) != ep.length or (rows != ep.index).any():
                raise DatasetError(
                    f"{ep.source}: episode {ep.index} claims rows {ep.start}..{ep.start + ep.length - 1}, but the "
                    "data rows there belong to other episodes"
                )
        for cam, vals in self._images.items():
            if len(vals) != n:
                raise DatasetError(f"{self.root}: image column {cam!r} has {len(vals)} rows, expected {n}")

    def _check_videos(self) -> None:
        """Every video file exists, has the camera's size and holds every frame the episodes say it holds.

        Read from the container's metadata (frame count, duration, size): nothing is decoded."""
        for cam in self.video_keys:
            by_file: dict[Path, list[Episode]] = {}
            for ep in self.episodes:
                by_file.setdefault(ep.video[cam].path, []).append(ep)
            for path, eps in by_file.items():
                frames, height, width = _probe_video(path, f"camera {cam!r}, episodes {[e.index for e in eps][:5]}")
                shape, names = self.features[cam].get("shape"), self.features[cam].get("names") or []
                if shape and "height" in names and "width" in names:
                    want = (shape[names.index("height")], shape[names.index("width")])
                    if want != (height, width):
                        raise DatasetError(f"{path}: frames are {height}x{width}, but info.json gives camera "
                                           f"{cam!r} the shape {list(shape)} {names}")  # fmt: skip
                for ep in eps:
                    self._check_span(cam, ep, frames)

    def _check_span(self, cam: str, ep: Episode, frames: int) -> None:
        span = ep.video[cam]
        first = round(span.from_timestamp * self.fps)
        if span.to_timestamp is not None:
            n = round((span.to_timestamp - span.from_timestamp) * self.fps)
            if n != ep.length:
                raise DatasetError(
                    f"{ep.source}: episode {ep.index} has {ep.length} rows but its {cam!r} video spans "
                    f"{span.from_timestamp:.4f}..{span.to_timestamp:.4f} s of {span.path} "
                    f"({n} frames at {self.fps:g} fps)"
                )
        if first + ep.length > frames:
            raise DatasetError(
                f"{span.path}: holds {frames} frames, but episode {ep.index} "
                f"(rows {ep.start}..{ep.start + ep.length - 1}, from {ep.source}) needs frames "
                f"{first}..{first + ep.length - 1} of camera {cam!r}"
            )

    # ---------------------------------------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self._columns["index"])

    def column(self, name: str) -> np.ndarray:
        if name not in self._columns:
            raise KeyError(f"dataset {self.root} has no column {name!r}; columns: {sorted(self._columns)}")
        return self._columns[name]

    def task(self, row: int) -> str:
        """The task of the frame at global row `row` (its own task_index: an episode may switch tasks)."""
        return self.tasks[int(self._columns["task_index"][row])]

    def image(self, camera: str, row: int) -> np.ndarray:
        """uint8 "h w c" frame of `camera` at global row `row`."""
        if camera not in self.camera_keys:
            raise KeyError(f"dataset {self.root} has no camera {camera!r}; cameras: {self.camera_keys}")
        if camera in self._images:
            from PIL import Image

            cell = self._images[camera][row].as_py()
            data = cell["bytes"] if isinstance(cell, dict) else cell
            if data is None and isinstance(cell, dict) and cell.get("path"):
                data = (self.root / cell["path"]).read_bytes()
            return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        ep = self.episodes[self._episode_of(row)]
        span = ep.video[camera]
        # As LeRobot: the frame shown at the episode's start time in the file plus the row's timestamp.
        if "timestamp" in self._columns:
            t = span.from_timestamp + float(self._columns["timestamp"][row])
        else:
            t = span.from_timestamp + float(self._columns["frame_index"][row]) / self.fps
        try:
            return self._videos.frame(span.path, t, self.fps)
        except DatasetError as exc:
            raise DatasetError(f"camera {camera!r}, row {row} (episode {ep.index}, frame {row - ep.start}): {exc}") \
                from None  # fmt: skip

    def _episode_of(self, row: int) -> int:
        return self._episode_pos[int(self._columns["episode_index"][row])]


# -------------------------------------------------------------------------------------------------- video
def _probe_video(path: Path, what: str) -> tuple[int, int, int]:
    """(frames, height, width) of a video file from its container metadata."""
    import av

    if not path.is_file():
        raise DatasetError(f"{path}: video file not found ({what})")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: no video stream ({what})")
            stream = container.streams.video[0]
            frames = stream.frames
            if not frames:  # containers without a frame count: from the duration
                rate = float(stream.average_rate or stream.base_rate or 0)
                if stream.duration is not None:
                    frames = round(float(stream.duration * stream.time_base) * rate)
                elif container.duration is not None:
                    frames = round(container.duration / av.time_base * rate)
            return int(frames), stream.codec_context.height, stream.codec_context.width
    except av.error.FFmpegError as exc:
        raise DatasetError(f"{path}: cannot open video ({exc}; {what})") from None


_REFORMAT_THREADS = True  # PyAV >= 16 takes `threads`; LeRobot 0.6.1 pins PyAV < 16, which does not


def _to_rgb(reformatter, frame) -> np.ndarray:
    """One decoded frame -> "h w 3" uint8, single-threaded conversion where this PyAV allows it."""
    global _REFORMAT_THREADS
    if _REFORMAT_THREADS:
        try:
            return reformatter.reformat(frame, format="rgb24", threads=1).to_ndarray()
        except TypeError:
            _REFORMAT_THREADS = False
    return reformatter.reformat(frame, format="rgb24").to_ndarray()


class _VideoDecoder:
    """One open video file: seek to the keyframe at or before a time, decode forward to it.

    Holds the container, the codec's own reference frames and the last frame returned, never the decoded file. A
    request at most a GOP (the keyframe spacing seen so far) ahead of the last one decodes on without a new seek:
    that costs no more frames than the seek would."""

    def __init__(self, path: Path):
        import av

        self.path, self.pid = path, os.getpid()
        try:
            self.container = av.open(str(path))
        except FileNotFoundError:
            raise DatasetError(f"{path}: video file not found") from None
        except av.error.FFmpegError as exc:
            raise DatasetError(f"{path}: cannot open video ({exc})") from None
        if not self.container.streams.video:
            raise DatasetError(f"{path}: no video stream")
        self.stream = self.container.streams.video[0]
        self.time_base = float(self.stream.time_base)
        # No helper threads, neither decoding nor converting (DataLoader workers are the parallelism): a process
        # forked while a decoder thread is mid-work inherits its locks without the thread; and PyAV's default RGB
        # converter is cached per thread with a pool of swscale threads, which a forked worker would wait for
        # forever. So one single-threaded converter per decoder, each decoder owned by one process.
        self.stream.codec_context.thread_count = 1
        self._rgb = av.video.reformatter.VideoReformatter()
        self._frames = None  # the decoding iterator since the last seek
        self._time: float | None = None  # time of the last frame taken from it
        self._image: np.ndarray | None = None
        self._back = 0.0  # how far before the target the last seek went
        self._key: float | None = None  # time of the last keyframe decoded since the seek
        self.gop = 0  # the longest keyframe spacing seen, in frames
        self.decoded = 0  # frames decoded since open (what the seeking saves is visible in tests)
        self.seeks = 0
        self.lock = threading.Lock()

    def frame(self, t: float, fps: float) -> np.ndarray:
        """uint8 "h w c" frame shown at time `t` (seconds): the frame whose time is within half a frame of it."""
        import av

        tol = 0.5 / fps
        if self._time is not None and abs(self._time - t) < tol:
            return self._image
        ahead = self._frames is not None and self._time is not None and 0 < t - self._time <= max(self.gop, 1) / fps
        try:
            if not ahead:
                self._seek(t, back=0.0)
            return self._decode_to(t, fps)
        except av.error.FFmpegError as exc:
            self._frames = self._time = None
            raise DatasetError(f"{self.path}: cannot decode video at {t:.4f} s ({exc})") from None

    def _seek(self, t: float, back: float) -> None:
        self.container.seek(max(0, int((t - back) / self.time_base)), backward=True, any_frame=False,
                            stream=self.stream)  # fmt: skip
        self.seeks += 1
        self._frames, self._time, self._back, self._key = self.container.decode(self.stream), None, back, None

    def _decode_to(self, t: float, fps: float) -> np.ndarray:
        tol = 0.5 / fps
        fresh = self._time is None  # just after a seek: the first frame says whether it landed early enough
        while True:
            frame = next(self._frames, None)
            if frame is None:
                self._frames = self._time = None
                raise DatasetError(f"{self.path}: ends before {t:.4f} s")
            self.decoded += 1
            if frame.pts is None:
                continue
            ft = float(frame.pts) * self.time_base
            if frame.key_frame:
                if self._key is not None:
                    self.gop = max(self.gop, round((ft - self._key) * fps))
                self._key = ft
            if fresh and ft > t + tol and self._back < t:
                # The seek landed past the target (an index by decode time, reordered frames): start earlier.
                self._seek(t, back=max(2 * self._back, 1.0))
                continue
            fresh = False
            if ft < t - tol:
                continue
            if ft > t + tol:
                self._frames = self._time = None
                raise DatasetError(f"{self.path}: no frame at {t:.4f} s (the next one is at {ft:.4f} s)")
            self._time, self._image = ft, _to_rgb(self._rgb, frame)
            return self._image

    def close(self) -> None:
        self._frames = None
        self.container.close()


class _VideoFiles:
    """The open video files of one process, the least recently used closed first.

    Not shared between processes: a DataLoader worker (forked or spawned) starts with none of its own."""

    def __init__(self, max_open: int = 8):
        self.max_open = max(1, max_open)
        self._open: OrderedDict[Path, _VideoDecoder] = OrderedDict()
        self._pid = os.getpid()
        self._lock = threading.Lock()

    def decoder(self, path: Path) -> _VideoDecoder:
        with self._lock:
            if self._pid != os.getpid():  # inherited through fork: the parent's decoders are not ours to use
                self._open, self._pid = OrderedDict(), os.getpid()
            dec = self._open.pop(path, None) or _VideoDecoder(path)
            self._open[path] = dec
            while len(self._open) > self.max_open:
                self._open.popitem(last=False)[1].close()
            return dec

    def frame(self, path: Path, t: float, fps: float) -> np.ndarray:
        dec = self.decoder(path)
        with dec.lock:
            return dec.frame(t, fps)

    def __len__(self) -> int:
        return len(self._open) if self._pid == os.getpid() else 0

    def __getstate__(self) -> dict:
        return {"max_open": self.max_open}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["max_open"])


# -------------------------------------------------------------------------------------------------- statistics
def _vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-episode statistics of a numeric feature "n d": each "d"; count "1".

    Quantiles are the inverse empirical distribution (the smallest value with at least q of the frames at or
    below it), which LeRobot's 5000-bin histograms approximate."""
    x = values.astype(np.float64).reshape(len(values), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0, method="inverted_cdf")
    return out


def _image_sample(n: int, limit: int = 100) -> np.ndarray:
    """Frames of an n-frame episode that its image statistics use: all of them up to `limit`, else `limit`
    evenly spaced ones (LeRobot takes int(n^0.75) of longer episodes: the same frames up to 470)."""
    return np.unique(np.round(np.linspace(0, n - 1, min(n, limit))).astype(np.int64))


def _image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of uint8 "n h w c" frames in [0, 1], shaped "c 1 1" as LeRobot stores them; count
    is the number of frames. Frames of 300 px or more are strided to about 150 px first (as LeRobot does)."""
    sample = images[_image_sample(len(images))]
    step = max(sample.shape[1:3]) // 150 if max(sample.shape[1:3]) >= 300 else 1
    sample = sample[:, ::step, ::step]
    channels = sample.shape[-1]
    hist = np.stack([np.bincount(sample[..., c].ravel(), minlength=256) for c in range(channels)]).astype(np.float64)
    levels = np.arange(256) / 255.0
    total = hist.sum(1)
    mean = hist @ levels / total
    out = {
        "min": levels[np.argmax(hist > 0, axis=1)],
        "max": levels[255 - np.argmax(hist[:, ::-1] > 0, axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(hist @ levels**2 / total - mean**2, 0.0)),
    }
    cdf = np.cumsum(hist, axis=1)
    for name, q in QUANTILES.items():
        out[name] = levels[np.argmax(cdf >= q * total[:, None], axis=1)]
    shaped = {k: v.reshape(channels, 1, 1) for k, v in out.items()}
    return {**{k: shaped[k] for k in ("min", "max", "mean", "std")}, "count": np.array([len(sample)]),
            **{k: shaped[k] for k in QUANTILES}}  # fmt: skip


def aggregate_stats(episodes: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from per-episode ones, as LeRobot aggregates them: min of mins, max of maxes, the
    count-weighted mean, the pooled variance, and count-weighted means of the quantiles."""
    out = {}
    for key in dict.fromkeys(k for ep in episodes for k in ep):
        parts = [ep[key] for ep in episodes if key in ep]
        counts = np.array([float(p["count"][0]) for p in parts])
        w = counts.reshape(-1, *([1] * np.ndim(parts[0]["mean"]))) / counts.sum()
        mean = sum(wi * p["mean"] for wi, p in zip(w, parts, strict=True))
        var = sum(wi * (p["std"] ** 2 + (p["mean"] - mean) ** 2) for wi, p in zip(w, parts, strict=True))
        stats = {
            "min": np.min([p["min"] for p in parts], axis=0),
            "max": np.max([p["max"] for p in parts], axis=0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(counts.sum())]),
        }
        for q in QUANTILES:
            stats[q] = sum(wi * p[q] for wi, p in zip(w, parts, strict=True))
        out[key] = stats
    return out


# -------------------------------------------------------------------------------------------------- writing
_ARROW_TYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
                "bool": pa.bool_()}  # fmt: skip
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _data_schema(features: dict[str, dict]) -> pa.Schema:
    """The data files' schema as LeRobot writes it (Hugging Face datasets' types, with their `huggingface` schema
    metadata): image struct{bytes, path}, fixed-size lists for vectors, plain values for shape [1]."""
    fields, hf = [], {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            fields.append(pa.field(key, _IMAGE_TYPE))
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


class _VideoFile:
    """One mp4 being written: frames 1/fps apart from time 0, yuv420p, `encoding` = {"codec", "options"}."""

    def __init__(self, path: Path, fps: int, height: int, width: int, encoding: dict):
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only, not its banner for every file
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps, self.frames, self.bytes, self.packets = path, fps, 0, 0, 0
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(encoding["codec"], rate=fps, options=dict(encoding["options"]))
        self.stream.height, self.stream.width = height, width
        self.stream.pix_fmt = "yuv420p"

    def write(self, images: np.ndarray) -> None:
        import av

        for img in images:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="rgb24")
            frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
            self.frames += 1
            self._mux(self.stream.encode(frame))

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.packets += 1
            self.container.mux(packet)

    def size(self) -> float:
        """Bytes written, plus the frames the encoder still holds (SVT-AV1 looks ahead) at the average so far."""
        return self.bytes + (self.frames - self.packets) * (self.bytes / self.packets if self.packets else 0.0)

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()


def encode_video(path: Path, frames: np.ndarray, fps: int, encoding: dict = REPORT_VIDEO) -> None:
    """uint8 "n h w c" frames -> an mp4 at `path` (H.264 by default, for rollout videos people watch)."""
    video = _VideoFile(Path(path), fps, *frames.shape[1:3], encoding)
    try:
        video.write(frames)
    finally:
        video.close()


def _video_info(path: Path, encoding: dict) -> dict:
    """features[camera]["info"] as LeRobot records it for its own videos: what the file's stream says, then the
    encoder settings."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {
            "video.height": stream.height, "video.width": stream.width, "video.codec": stream.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt, "video.fps": int(stream.base_rate), "video.channels": 3,
            "has_audio": bool(container.streams.audio),
        }  # fmt: skip
    options = {k: int(v) for k, v in encoding["options"].items()}
    return info | {
        "video.g": options.get("g"), "video.crf": options.get("crf"), "video.preset": options.get("preset"),
        "video.fast_decode": 0, "video.video_backend": "pyav", "video.extra_options": {}, "is_depth_map": False,
    }  # fmt: skip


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
        self._videos: dict[str, _VideoFile] = {}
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
        stats = {k: _image_stats(v) if k in self.cameras else _vector_stats(v) for k, v in exact.items()}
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
            video = self._videos[cam] = _VideoFile(path, self.fps, *images.shape[1:3], DATASET_VIDEO)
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
            self.features[cam]["info"] = _video_info(first, DATASET_VIDEO)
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
