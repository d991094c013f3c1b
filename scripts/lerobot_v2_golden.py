"""LeRobot v2.1 and v2.0 datasets that the real `lerobot` 0.3.3 recorded, with what its reader reads back.

Side venv: ~/.cache/acot/lerobot033-venv (override with --venv or $ACOT_LEROBOT033_VENV): Python 3.11 (--python)
with `pip install lerobot==0.3.3` (it pins torch < 2.8: a CUDA wheel of several GB, run on CPU). Videos are
decoded with its "pyav" backend (its default torchcodec needs a system FFmpeg). The inner run is offline, with a
throw-away Hugging Face cache.

Run with the project's python:
  scripts/lerobot_v2_golden.py [--out DIR]     regenerate tests/fixtures/lerobot_dataset_v21/ and _v20/ (or DIR/...)

v2.1: LeRobot's own recorder (`LeRobotDataset.create`, `add_frame(frame, task=...)`, `save_episode`; chunks_size
set to 2 so that the episodes span two chunk folders) writes lerobot_dataset_v21/dataset/: a video camera (AV1)
and an image camera (PNG in the parquet files; the copies it leaves under images/ are removed), state and action,
episodes that switch tasks mid-episode.

v2.0: no `lerobot` on the registry for Python 3.11 writes v2.0 (0.1.0 predates the format; 0.3.3 writes v2.1), so
lerobot_dataset_v20/dataset/ is that v2.1 dataset turned back into v2.0 the way the two differ (LeRobot's
v2.0 -> v2.1 converter: per-episode statistics replace meta/stats.json, and the version string): episodes_stats.jsonl
removed, meta/stats.json written by LeRobot's `aggregate_stats` / `write_stats` from those per-episode statistics,
codebase_version "v2.0". LeRobot 0.3.3 reads it through its v2.0 path (stats from meta/stats.json).

For each, what LeRobot's `LeRobotDataset` then reads back, row by row (every feature, each camera as uint8
"h w c", each row's task string, the episodes' tasks), goes to expected.safetensors / expected.json beside
dataset/. tests/data/test_lerobot_v2_fixture.py compares our reader with the committed fixtures;
tests/data/test_lerobot_v2_interop.py (`make test-lerobot`) with fresh ones.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sidevenv  # noqa: E402  (the side venv, meta.json and the re-run inside the venv)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "tests" / "fixtures"
DEFAULT_VENV = sidevenv.default_venv("ACOT_LEROBOT033_VENV", "lerobot033-venv")
LEROBOT = "0.3.3"
CHECK = f"import lerobot.datasets.lerobot_dataset, importlib.metadata as m; assert m.version('lerobot') == '{LEROBOT}'"
PACKAGES = ("lerobot", "datasets", "pandas", "pyarrow", "av", "numpy", "torch", "torchvision")
NAMES = {"v2.1": "lerobot_dataset_v21", "v2.0": "lerobot_dataset_v20"}
TASKS = ("pick up the red block", "put it in the bin", "press the green button")
SPEC = {
    "cameras": {"observation.images.front": ("video", 16, 32), "observation.images.wrist": ("image", 8, 16)},
    "numeric": {"observation.state": ("float32", 3), "action": ("float32", 2)},
    "episodes": [4, 6, 5, 3], "chunks_size": 2, "fps": 10,
}  # fmt: skip


# ------------------------------------------------------------------------------------------------ outer
def side_python(venv: str | Path = DEFAULT_VENV, python: str = "python3.11") -> Path:
    """The side venv's python, made and given lerobot 0.3.3 if needed."""
    return sidevenv.ensure_venv(Path(venv).expanduser(), CHECK, [f"lerobot=={LEROBOT}"], python=python)


def generate(out: Path, venv: str | Path = DEFAULT_VENV, python: str = "python3.11") -> dict[str, Path]:
    """Write out/lerobot_dataset_v21/ and out/lerobot_dataset_v20/ afresh -> {version: folder}."""
    exe = side_python(venv, python)
    folders = {v: out / name for v, name in NAMES.items()}
    for folder in folders.values():
        shutil.rmtree(folder, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="acot-lerobot033-hf-") as cache:
        env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HOME=cache, HF_LEROBOT_HOME=str(Path(cache) / "lerobot"),
                   PYTHONHASHSEED="0", SVT_LOG="1")  # fmt: skip
        subprocess.run([str(exe), __file__, "--inner", "--out", str(out)], check=True, env=env)
    return folders


# ------------------------------------------------------------------------------------------------ inner
def frame_values(episode: int, i: int, n: int) -> tuple[dict, str]:
    """Frame i of episode `episode` (n frames) and its task: smooth images (small videos), distinct numbers, a
    task that switches mid-episode in odd episodes."""
    import numpy as np

    values = {}
    for c, (key, (_, h, w)) in enumerate(SPEC["cameras"].items()):
        y, x = np.mgrid[:h, :w]
        img = np.stack([(x * 7 + i * 11 + c * 50) % 256, (y * 9 + episode * 37) % 256, (x + y + i * 5) % 256], -1)
        values[key] = img.astype(np.uint8)
    for c, (key, (dtype, size)) in enumerate(SPEC["numeric"].items()):
        values[key] = (np.sin(np.arange(size) * 0.25 + episode * 10 + i + c * 0.125) * 3).astype(dtype)
    return values, TASKS[(episode + (episode % 2) * (2 * i >= n)) % len(TASKS)]


def features_of() -> dict:
    feats = {k: {"dtype": d, "shape": (h, w, 3), "names": ["height", "width", "channels"]}
             for k, (d, h, w) in SPEC["cameras"].items()}  # fmt: skip
    return feats | {k: {"dtype": d, "shape": (n,), "names": None} for k, (d, n) in SPEC["numeric"].items()}


def save(arrays: dict, path: Path) -> None:
    import numpy as np
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(path))


def write_expected(root: Path, out: Path) -> None:
    """What LeRobot's reader gives for every row of the dataset at `root` -> out/expected.safetensors / .json."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("acot/v2", root=root, video_backend="pyav")
    items = [ds[i] for i in range(len(ds))]
    arrays = {}
    for key, ft in ds.meta.features.items():
        if ft["dtype"] in ("video", "image"):
            # LeRobot's float frames are uint8 / 255 (pyav decoding, PNG through ToTensor): exact back in uint8.
            arrays[key] = np.stack([(it[key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
                                    for it in items])  # fmt: skip
        elif ft["dtype"] not in ("string", "language"):
            arrays[key] = np.stack([np.asarray(it[key].numpy()) for it in items])
    save(arrays, out / "expected.safetensors")
    episodes = [{"episode_index": int(e["episode_index"]), "length": int(e["length"]), "tasks": sorted(e["tasks"])}
                for e in ds.meta.episodes.values()]  # fmt: skip
    expected = {"version": ds.meta.info["codebase_version"], "task": [it["task"] for it in items],
                "episodes": episodes}  # fmt: skip
    (out / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")


def record_v21(root: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create("acot/v2", fps=SPEC["fps"], features=features_of(), root=root, robot_type="sim",
                               use_videos=True, video_backend="pyav")  # fmt: skip
    ds.meta.info["chunks_size"] = SPEC["chunks_size"]  # written to info.json with the first episode
    for e, n in enumerate(SPEC["episodes"]):
        for i in range(n):
            frame, task = frame_values(e, i, n)
            ds.add_frame(frame, task=task)
        ds.save_episode()
    # The PNG files it keeps under images/ are embedded in the parquet files too; a dataset from a hub lacks them.
    shutil.rmtree(root / "images")


def to_v20(v21: Path, root: Path) -> None:
    """The v2.1 dataset as v2.0: meta/stats.json from its per-episode statistics, without them."""
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.utils import EPISODES_STATS_PATH, load_episodes_stats, load_info, write_info, write_stats

    shutil.copytree(v21, root)
    write_stats(aggregate_stats(list(load_episodes_stats(root).values())), root)
    (root / EPISODES_STATS_PATH).unlink()
    info = load_info(root)
    info["codebase_version"] = "v2.0"
    write_info(info, root)


def versions() -> dict:
    import importlib.metadata

    return {"versions": {p: importlib.metadata.version(p) for p in PACKAGES}, "python": sys.version.split()[0]}


def inner(out: Path) -> None:
    import logging

    import torch

    torch.set_num_threads(1)
    logging.getLogger().setLevel(logging.WARNING)
    folders = {v: out / name for v, name in NAMES.items()}
    record_v21(folders["v2.1"] / "dataset")
    to_v20(folders["v2.1"] / "dataset", folders["v2.0"] / "dataset")
    how = {"v2.1": "recorded by the real lerobot (create, add_frame(frame, task=...), save_episode)",
           "v2.0": "made from the v2.1 one as the formats differ (episodes_stats.jsonl -> meta/stats.json by "
                   "lerobot's aggregate_stats and write_stats; codebase_version v2.0; no lerobot for Python 3.11 "
                   "writes v2.0)"}  # fmt: skip
    for version, folder in folders.items():
        write_expected(folder / "dataset", folder)
        meta = {"what": f"a LeRobot {version} dataset {how[version]}, and what its LeRobotDataset reads back; made "
                "by scripts/lerobot_v2_golden.py", "spec": SPEC, **versions()}  # fmt: skip
        sidevenv.write_meta(folder, meta)


def main() -> None:
    parser = sidevenv.arguments(__doc__, DEFAULT_VENV, DEFAULT_OUT)
    parser.add_argument("--python", default="python3.11", help="Python 3.11 for a new side venv")
    args = parser.parse_args()
    if args.inner:
        inner(Path(args.out))
        return
    start = time.perf_counter()
    for folder in generate(Path(args.out), args.venv, args.python).values():
        sidevenv.report(folder, start)


if __name__ == "__main__":
    sys.exit(main())
