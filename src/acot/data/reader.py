"""Reading a local LeRobot dataset (codebase_version v3.0, v2.1 or v2.0) with pyarrow and av, no `lerobot`
dependency.

The layouts differ in where episodes, tasks and frames are listed (v3: parquet metadata, several episodes per data
and video file; v2.x: `meta/*.jsonl`, one parquet and one mp4 per camera per episode, read by
`acot.data.reader_v2`); past that one class serves them all. Reading checks at open what training needs: every
episode's rows and files, the task of every frame, and every video's frame count and size (from the container,
nothing decoded). Frames are decoded on demand (`acot.data.video`), so memory does not grow with the video length
and DataLoader workers each keep their own decoders. Anything malformed raises `DatasetError` naming the file and
the problem.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pyarrow as pa

from acot.data.format import (
    IMAGE_TYPE,
    INDEX_COLUMNS,
    TASKS_PATH,
    VIDEO_PATH,
    DatasetError,
    Episode,
    VideoSpan,
    numeric_column,
    parquet_columns,
    read_parquet,
)
from acot.data.reader_v2 import V2_VERSIONS, read_v2
from acot.data.video import VideoFiles, probe_video
from acot.files import read_json

__all__ = ["Episode", "LeRobotDataset", "VideoSpan"]


class LeRobotDataset:
    """Random access to the frames of a local LeRobot dataset (v3.x, v2.1 or v2.0; `version` says which)."""

    def __init__(self, root: str | Path, max_open_videos: int = 8):
        self.root = Path(root)
        info_path = self.root / "meta/info.json"
        self.info = read_json(info_path, DatasetError, "not found: not a LeRobot dataset folder?")
        self.version = str(self.info.get("codebase_version", ""))
        if not (self.version.startswith("v3") or self.version in V2_VERSIONS):
            raise DatasetError(f"{info_path}: codebase_version {self.version!r}, expected v3.x, v2.1 or v2.0")
        for key in ("features", "fps"):
            if key not in self.info:
                raise DatasetError(f"{info_path}: missing key {key!r}")
        self.fps = float(self.info["fps"])
        self.features: dict = self.info["features"]
        self.camera_keys = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.video_keys = [k for k in self.camera_keys if self.features[k]["dtype"] == "video"]
        if self.version.startswith("v3"):
            self._tasks_file = self.root / TASKS_PATH
            self.tasks = self._read_tasks()
            self.episodes = self._read_episodes()
            files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
            if not files:
                raise DatasetError(f"{self.root / 'data'}: no data parquet files")
        else:
            layout = read_v2(self.root, self.info, self.video_keys)
            self._tasks_file, self.tasks, self.episodes = layout.tasks_file, layout.tasks, layout.episodes
            files = layout.data_files
        self._episode_pos = {e.index: i for i, e in enumerate(self.episodes)}
        self._columns, self._images = self._read_data(files)
        self._check()
        self._check_videos()
        self._videos = VideoFiles(max_open_videos)

    # ---------------------------------------------------------------------------------------------- reading
    def _read_tasks(self) -> dict[int, str]:
        path = self.root / TASKS_PATH
        table = read_parquet(path)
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
            have = parquet_columns(path)
            need = ["episode_index", "length", "dataset_from_index"] + [c for cols in video_cols.values() for c in cols]
            missing = [c for c in need if c not in have]
            if missing:
                why = " (the episode rows must say which file and time hold each camera's frames)" if any(
                    c.startswith("videos/") for c in missing) else ""  # fmt: skip
                raise DatasetError(f"{path}: no column {missing[0]!r}{why}; missing {missing}, columns: {have}")
            ends = [f"videos/{cam}/to_timestamp" for cam in self.video_keys]
            optional = [c for c in ("tasks", "dataset_to_index", *ends) if c in have]
            for row in read_parquet(path, columns=need + optional).to_pylist():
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

    def _read_data(self, files: list[Path]) -> tuple[dict[str, np.ndarray], dict[str, pa.ChunkedArray]]:
        """The data files' rows in order: numeric columns as arrays, image columns as arrow cells."""
        columns: dict[str, list[np.ndarray]] = {}
        images: dict[str, list] = {k: [] for k in self.camera_keys if self.features[k]["dtype"] == "image"}
        skip = ("string", "language", "video", "image")
        numeric = [k for k, f in self.features.items() if f.get("dtype") not in skip]
        required = dict.fromkeys(["episode_index", "frame_index", "index", "task_index", *numeric, *images])
        required.pop("timestamp", None)  # optional: frame_index / fps stands in for it
        for path in files:
            table = read_parquet(path)
            for key in required:
                if key not in table.column_names:
                    raise DatasetError(f"{path}: missing column {key!r} (columns: {table.column_names})")
            for name in table.column_names:
                if name in images:
                    images[name].extend(table[name].chunks)
                    continue
                kind = (self.features.get(name) or {}).get("dtype", "string")  # columns info.json lacks: skipped
                if name not in INDEX_COLUMNS and kind in ("string", "language", "video", "image"):
                    continue
                arr = numeric_column(table[name], path, name, np.int64 if name in INDEX_COLUMNS[1:] else np.float64)
                columns.setdefault(name, []).append(arr)
                if name in ("action", "observation.state") and not np.isfinite(arr).all():
                    row = int(np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))[0][0])
                    raise DatasetError(f"{path}: column {name!r} has NaN/inf (first at row {row})")
            unknown = sorted(set(columns["task_index"][-1].tolist()) - set(self.tasks))
            if unknown:
                raise DatasetError(f"{path}: task_index values {unknown} are not in {self._tasks_file} "
                                   f"(which has {sorted(self.tasks)})")  # fmt: skip
        try:
            chunks = {k: pa.chunked_array(v, type=v[0].type if v else IMAGE_TYPE) for k, v in images.items()}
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
                frames, height, width = probe_video(path, f"camera {cam!r}, episodes {[e.index for e in eps][:5]}")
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
            return np.array(Image.open(io.BytesIO(data)).convert("RGB"))  # writable, as decoded video frames are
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
