"""LeRobotDataset v3 on local disk, read and written with pyarrow and av (no `lerobot` dependency).

Layout (codebase_version v3.0):
    meta/info.json                                   features, fps, path templates, totals
    meta/stats.json                                  per-feature statistics (optional for reading)
    meta/tasks.parquet                               task string <-> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet         one row per episode: length, row range, file locations
    data/chunk-XXX/file-XXX.parquet                  one row per frame: state, action, indices, image columns
    videos/KEY/chunk-XXX/file-XXX.mp4                camera streams, episodes back to back

Anything malformed raises `DatasetError` naming the file and the problem.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


class DatasetError(ValueError):
    """A dataset on disk is missing something or is inconsistent; the message names the file."""


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found (is this a LeRobot v3 dataset folder?)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None


def _read_parquet(path: Path) -> pa.Table:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DatasetError(f"{path}: cannot read parquet ({exc})") from None


@dataclass(frozen=True)
class Episode:
    index: int
    length: int
    start: int  # first global frame row
    task: str
    video: dict[str, tuple[int, int, float]]  # camera -> (chunk, file, from_timestamp)


class LeRobotDataset:
    """Random access to the frames of a local LeRobot v3 dataset."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.info = _read_json(self.root / "meta/info.json")
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DatasetError(f"{self.root / 'meta/info.json'}: codebase_version {version!r}, expected v3.x")
        for key in ("features", "fps"):
            if key not in self.info:
                raise DatasetError(f"{self.root / 'meta/info.json'}: missing key {key!r}")
        self.fps = float(self.info["fps"])
        self.features: dict = self.info["features"]
        self.camera_keys = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.tasks = self._read_tasks()
        self.episodes = self._read_episodes()
        self._episode_pos = {e.index: i for i, e in enumerate(self.episodes)}
        self._columns, self._images = self._read_data()
        self._check()

    # ---------------------------------------------------------------------------------------------- reading
    def _read_tasks(self) -> dict[int, str]:
        path = self.root / "meta/tasks.parquet"
        table = _read_parquet(path)
        names = table.column_names
        if "task_index" not in names:
            raise DatasetError(f"{path}: no 'task_index' column (columns: {names})")
        text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text_col is None:
            raise DatasetError(f"{path}: no 'task' column or index (columns: {names})")
        return dict(zip(table["task_index"].to_pylist(), table[text_col].to_pylist(), strict=True))

    def _read_episodes(self) -> list[Episode]:
        files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta/episodes'}: no episode metadata files")
        episodes = []
        for path in files:
            rows = _read_parquet(path).to_pylist()
            for row in rows:
                for key in ("episode_index", "length", "dataset_from_index"):
                    if key not in row:
                        raise DatasetError(f"{path}: episode row without {key!r}")
                tasks = row.get("tasks") or []
                video = {
                    cam: (
                        int(row.get(f"videos/{cam}/chunk_index", 0)),
                        int(row.get(f"videos/{cam}/file_index", 0)),
                        float(row.get(f"videos/{cam}/from_timestamp", 0.0)),
                    )
                    for cam in self.camera_keys
                    if self.features[cam]["dtype"] == "video"
                }
                episodes.append(
                    Episode(
                        int(row["episode_index"]),
                        int(row["length"]),
                        int(row["dataset_from_index"]),
                        tasks[0] if tasks else "",
                        video,
                    )
                )
        return sorted(episodes, key=lambda e: e.index)

    def _read_data(self) -> tuple[dict[str, np.ndarray], dict[str, list]]:
        files = sorted((self.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'data'}: no data parquet files")
        tables = [(p, _read_parquet(p)) for p in files]
        columns: dict[str, list[np.ndarray]] = {}
        images: dict[str, list] = {k: [] for k in self.camera_keys if self.features[k]["dtype"] == "image"}
        for path, table in tables:
            for key in ("action", "episode_index", "frame_index", "index"):
                if key not in table.column_names:
                    raise DatasetError(f"{path}: missing column {key!r} (columns: {table.column_names})")
            for name in table.column_names:
                if name in images:
                    images[name].extend(table[name].to_pylist())
                    continue
                feat = self.features.get(name)
                if feat is None or feat.get("dtype") in ("string",):
                    continue
                arr = np.asarray(
                    table[name].to_pylist(), dtype=np.float64 if name not in INDEX_COLUMNS[1:] else np.int64
                )
                columns.setdefault(name, []).append(arr)
                if name in ("action", "observation.state") and not np.isfinite(arr).all():
                    row = int(np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))[0][0])
                    raise DatasetError(f"{path}: column {name!r} has NaN/inf (first at row {row})")
        return {k: np.concatenate(v) for k, v in columns.items()}, images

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
                    f"{self.root}: episode {ep.index} claims rows {ep.start}..{ep.start + ep.length - 1}, but the "
                    "data rows there belong to other episodes"
                )
        for cam, vals in self._images.items():
            if len(vals) != n:
                raise DatasetError(f"{self.root}: image column {cam!r} has {len(vals)} rows, expected {n}")

    # ---------------------------------------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self._columns["index"])

    def column(self, name: str) -> np.ndarray:
        if name not in self._columns:
            raise KeyError(f"dataset {self.root} has no column {name!r}; columns: {sorted(self._columns)}")
        return self._columns[name]

    def image(self, camera: str, row: int) -> np.ndarray:
        """uint8 "h w c" frame of `camera` at global row `row`."""
        if camera not in self.camera_keys:
            raise KeyError(f"dataset {self.root} has no camera {camera!r}; cameras: {self.camera_keys}")
        if camera in self._images:
            from PIL import Image

            cell = self._images[camera][row]
            data = cell["bytes"] if isinstance(cell, dict) else cell
            if data is None and isinstance(cell, dict) and cell.get("path"):
                data = (self.root / cell["path"]).read_bytes()
            return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        ep = self.episodes[self._episode_of(row)]
        chunk, file, start_ts = ep.video[camera]
        frames = _decode_video(self.root / VIDEO_PATH.format(video_key=camera, chunk_index=chunk, file_index=file))
        pos = int(round(start_ts * self.fps)) + (row - ep.start)
        if pos >= len(frames):
            raise DatasetError(f"video of {camera!r} has {len(frames)} frames, frame {pos} was requested")
        return frames[pos]

    def _episode_of(self, row: int) -> int:
        return self._episode_pos[int(self._columns["episode_index"][row])]


@lru_cache(maxsize=16)
def _decode_video(path: Path) -> np.ndarray:
    """All frames of one mp4 file as uint8 "n h w c" (small datasets: decode once, keep in memory)."""
    import av

    if not path.is_file():
        raise DatasetError(f"{path}: video file not found")
    try:
        with av.open(str(path)) as container:
            return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
    except av.error.FFmpegError as exc:
        raise DatasetError(f"{path}: cannot decode video ({exc})") from None


# -------------------------------------------------------------------------------------------------- writing
class LeRobotWriter:
    """Collects episodes and writes one LeRobot v3 dataset (one data file, one video file per camera).

    Writes into a temporary folder next to `root` and renames it into place at `finalize()`, so an interrupted
    write never leaves a half-written dataset at `root`; an existing `root` is never overwritten.
    """

    def __init__(
        self, root: str | Path, fps: int, features: dict[str, dict], robot_type: str = "unknown", video: bool = True
    ):
        self.root = Path(root)
        if self.root.exists():
            raise FileExistsError(f"{self.root} already exists; choose a new folder")
        self.fps, self.features, self.robot_type, self.video = fps, features, robot_type, video
        self.cameras = [k for k, f in features.items() if f["dtype"] in ("video", "image")]
        for cam in self.cameras:
            features[cam]["dtype"] = "video" if video else "image"
        self._episodes: list[tuple[dict[str, np.ndarray], str]] = []

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> None:
        lengths = {k: len(v) for k, v in frames.items()}
        missing = sorted(set(self.features) - set(frames))
        if missing:
            raise ValueError(f"episode is missing features {missing}")
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode features have different lengths: {lengths}")
        self._episodes.append((frames, task))

    def finalize(self) -> Path:
        self.root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{self.root.name}.", dir=self.root.parent))
        try:
            self._write(tmp)
            tmp.rename(self.root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return self.root

    def _write(self, out: Path) -> None:
        tasks: dict[str, int] = {}
        rows: dict[str, list] = {k: [] for k in [*self.features, *INDEX_COLUMNS]}
        ep_rows = []
        start = 0
        for ep_index, (frames, task) in enumerate(self._episodes):
            n = len(next(iter(frames.values())))
            task_index = tasks.setdefault(task, len(tasks))
            for key in self.features:
                if key in self.cameras and self.video:
                    continue
                if key in self.cameras:
                    rows[key].extend({"bytes": _png(img), "path": None} for img in frames[key])
                else:
                    rows[key].extend(np.asarray(frames[key], dtype=np.float32).reshape(n, -1).tolist())
            rows["timestamp"].extend((np.arange(n) / self.fps).tolist())
            rows["frame_index"].extend(range(n))
            rows["episode_index"].extend([ep_index] * n)
            rows["index"].extend(range(start, start + n))
            rows["task_index"].extend([task_index] * n)
            ep = {
                "episode_index": ep_index,
                "tasks": [task],
                "length": n,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                "data/chunk_index": 0,
                "data/file_index": 0,
            }
            for cam in self.cameras if self.video else []:
                ep |= {
                    f"videos/{cam}/chunk_index": 0,
                    f"videos/{cam}/file_index": 0,
                    f"videos/{cam}/from_timestamp": start / self.fps,
                    f"videos/{cam}/to_timestamp": (start + n) / self.fps,
                }
            ep_rows.append(ep)
            start += n
        data = {k: v for k, v in rows.items() if not (k in self.cameras and self.video)}
        (out / "data/chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(data), out / DATA_PATH.format(chunk_index=0, file_index=0))
        for cam in self.cameras if self.video else []:
            video = np.concatenate([frames[cam] for frames, _ in self._episodes])
            path = out / VIDEO_PATH.format(video_key=cam, chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True)
            encode_video(path, video, self.fps)
        (out / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(ep_rows), out / EPISODES_PATH)
        pq.write_table(pa.table({"task_index": list(tasks.values()), "task": list(tasks)}), out / "meta/tasks.parquet")
        features = dict(self.features)
        features |= {
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        }
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "fps": self.fps,
            "total_episodes": len(self._episodes),
            "total_frames": start,
            "total_tasks": len(tasks),
            "chunks_size": 1000,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None,
            "features": features,
        }
        (out / "meta/info.json").write_text(json.dumps(info, indent=2))
        stats = {}
        for key in self.features:
            if key in self.cameras:
                continue
            arr = np.asarray(data[key], dtype=np.float64)
            stats[key] = {
                "mean": arr.mean(0).tolist(),
                "std": arr.std(0).tolist(),
                "min": arr.min(0).tolist(),
                "max": arr.max(0).tolist(),
                "q01": np.quantile(arr, 0.01, axis=0).tolist(),
                "q99": np.quantile(arr, 0.99, axis=0).tolist(),
                "count": [len(arr)],
            }
        (out / "meta/stats.json").write_text(json.dumps(stats, indent=2))


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def encode_video(path: Path, frames: np.ndarray, fps: int) -> None:
    import av

    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18", "g": "2"}
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
