"""The LeRobot v2.1 and v2.0 layouts (what `lerobot` 0.1 to 0.3 write): their metadata -> the reader's tasks,
episodes and data files. `acot.data.reader.LeRobotDataset` reads the frames from there as it reads v3's.

    meta/info.json               features, fps, chunks_size, data_path / video_path templates, totals
    meta/tasks.jsonl             one {"task_index", "task"} per line
    meta/episodes.jsonl          one {"episode_index", "tasks", "length"} per line
    meta/episodes_stats.jsonl    v2.1: one {"episode_index", "stats"} per line
    meta/stats.json              v2.0: the dataset's statistics (v2.1 has none; its per-episode ones replace it)
    data/chunk-XXX/episode_XXXXXX.parquet         one file per episode: the frames in order, image columns as PNG
                                                  structs, each frame's own task_index
    videos/chunk-XXX/KEY/episode_XXXXXX.mp4       one file per camera per episode, its first frame at time 0

Episode e lies in chunk e // chunks_size. Frames are numbered through the episodes in episode_index order, as
LeRobot loads them. Anything malformed raises `DatasetError` naming the file, the line and the key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from acot.data.format import DatasetError, Episode, VideoSpan
from acot.files import read_json

V2_VERSIONS = ("v2.0", "v2.1")
V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V2_TASKS_PATH = "meta/tasks.jsonl"
V2_EPISODES_PATH = "meta/episodes.jsonl"
V2_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
V2_STATS_PATH = "meta/stats.json"


@dataclass(frozen=True)
class V2Layout:
    tasks: dict[int, str]
    episodes: list[Episode]  # in episode_index order
    data_files: list[Path]  # one per episode, in the same order
    tasks_file: Path
    stats: dict  # v2.1: episode_index -> its statistics; v2.0: the dataset's (meta/stats.json); {} if absent


def read_jsonl(path: Path, keys: tuple[str, ...]) -> list[tuple[int, dict]]:
    """-> (line number, object) for each non-empty line of a JSON-lines file, each holding `keys`."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{path}, line {n}: not valid JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise DatasetError(f"{path}, line {n}: expected a JSON object, got {type(obj).__name__}")
        missing = [k for k in keys if k not in obj]
        if missing:
            raise DatasetError(f"{path}, line {n}: no key {missing[0]!r} (keys: {sorted(obj)})")
        rows.append((n, obj))
    return rows


def _int(value, where: str, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise DatasetError(f"{where}: {key!r} is {value!r}, expected a non-negative integer")
    return value


def _path(root: Path, template: str, key: str, **fields) -> Path:
    try:
        return root / template.format(**fields)
    except (KeyError, IndexError, ValueError) as exc:
        raise DatasetError(f"{root / 'meta/info.json'}: {key!r} template {template!r} cannot be filled from "
                           f"{sorted(fields)} ({exc!r})") from None  # fmt: skip


def read_tasks(path: Path) -> dict[int, str]:
    tasks: dict[int, str] = {}
    for n, row in read_jsonl(path, ("task_index", "task")):
        index = _int(row["task_index"], f"{path}, line {n}", "task_index")
        if not isinstance(row["task"], str):
            raise DatasetError(f"{path}, line {n}: 'task' is {row['task']!r}, expected a string")
        if index in tasks:
            raise DatasetError(f"{path}, line {n}: task_index {index} appears twice")
        tasks[index] = row["task"]
    return tasks


def read_v2(root: Path, info: dict, video_keys: list[str]) -> V2Layout:
    """Tasks, episodes (rows, video files) and data files of the v2.x dataset at `root`, checked against each
    other and against info.json: every episode's parquet file exists and holds as many rows as episodes.jsonl
    says, no data file is left unlisted, every episode task is a known task, and the totals agree."""
    info_path = root / "meta/info.json"
    chunks_size = _int(info.get("chunks_size"), str(info_path), "chunks_size")
    if chunks_size == 0:
        raise DatasetError(f"{info_path}: 'chunks_size' is 0, expected the number of episodes per chunk folder")
    data_template = info.get("data_path") or V2_DATA_PATH
    video_template = info.get("video_path")
    if video_keys and not video_template:
        raise DatasetError(f"{info_path}: cameras {video_keys} are videos but 'video_path' is {video_template!r}")
    tasks_file = root / V2_TASKS_PATH
    tasks = read_tasks(tasks_file)
    known = set(tasks.values())

    episodes_file = root / V2_EPISODES_PATH
    rows = []
    for n, row in read_jsonl(episodes_file, ("episode_index", "length")):
        where = f"{episodes_file}, line {n}"
        index, length = _int(row["episode_index"], where, "episode_index"), _int(row["length"], where, "length")
        ep_tasks = row.get("tasks") or []
        if isinstance(ep_tasks, str):
            ep_tasks = [ep_tasks]
        unknown = [t for t in ep_tasks if t not in known]
        if unknown:
            raise DatasetError(f"{where}: episode {index} has tasks {unknown} that are not in {tasks_file}")
        rows.append((index, length, tuple(ep_tasks), where))
    if not rows:
        raise DatasetError(f"{episodes_file}: no episodes")
    rows.sort()
    seen = [r[0] for r in rows]
    if len(set(seen)) != len(seen):
        raise DatasetError(f"{episodes_file}: episode indices appear twice: "
                           f"{sorted({i for i in seen if seen.count(i) > 1})}")  # fmt: skip

    episodes, files, start = [], [], 0
    for index, length, ep_tasks, where in rows:
        chunk = index // chunks_size
        path = _path(root, data_template, "data_path", episode_chunk=chunk, episode_index=index)
        if not path.is_file():
            raise DatasetError(f"{path}: file not found (episode {index}, {where})")
        try:
            n_rows = pq.read_metadata(path).num_rows
        except Exception as exc:  # pyarrow raises several types for corrupt files
            raise DatasetError(f"{path}: cannot read parquet ({exc})") from None
        if n_rows != length:
            raise DatasetError(f"{path}: holds {n_rows} rows, but {where} gives episode {index} length {length}")
        video = {cam: VideoSpan(_path(root, video_template, "video_path", episode_chunk=chunk, video_key=cam,
                                      episode_index=index), 0.0, None) for cam in video_keys}  # fmt: skip
        episodes.append(Episode(index, length, start, ep_tasks, video, where))
        files.append(path)
        start += length

    listed = {p.resolve() for p in files}
    stray = sorted(p for p in (root / "data").rglob("*.parquet") if p.resolve() not in listed)
    if stray:
        raise DatasetError(f"{stray[0]}: a data file that {episodes_file} does not list ({len(stray)} such files)")
    for key, have in (("total_episodes", len(episodes)), ("total_frames", start), ("total_tasks", len(tasks))):
        if key in info and info[key] != have:
            raise DatasetError(f"{info_path}: {key!r} is {info[key]!r}, but the metadata files give {have}")
    return V2Layout(tasks, episodes, files, tasks_file, _read_stats(root, info["codebase_version"], seen))


def _read_stats(root: Path, version: str, episodes: list[int]) -> dict:
    """The statistics LeRobot stored (acot computes its own with `acot stats`; these are only checked to parse)."""
    if version == "v2.0":
        path = root / V2_STATS_PATH
        return read_json(path, DatasetError) if path.is_file() else {}
    path = root / V2_EPISODES_STATS_PATH
    if not path.is_file():
        return {}
    stats, known = {}, set(episodes)
    for n, row in read_jsonl(path, ("episode_index", "stats")):
        index = _int(row["episode_index"], f"{path}, line {n}", "episode_index")
        if index not in known:
            raise DatasetError(f"{path}, line {n}: statistics of episode {index}, which meta/episodes.jsonl lacks")
        stats[index] = row["stats"]
    return stats
