"""LeRobot v3 datasets both ways against the real `lerobot` 0.6.1: it writes and we read, we write and it reads.

Side venv: ~/.cache/acot/lerobot-venv (override with --venv or $ACOT_LEROBOT_VENV), the one scripts/lerobot_golden.py
makes: Python 3.12 (pyenv's 3.12.1, or --python; lerobot >= 0.5 needs it) with `pip install 'lerobot[dataset]==0.6.1'`
added when its dataset extra (datasets, pandas, av) is missing (it pulls torch 2.11 with CUDA wheels, ~5 GB, and runs
on CPU). Videos are decoded with LeRobot's "pyav" backend: its default torchcodec backend needs a system FFmpeg.
Each command runs again inside the side venv (--inner), offline, with a throw-away Hugging Face cache.

Run with the project's python:
  scripts/lerobot_dataset_interop.py fixture [--out DIR]   regenerate tests/fixtures/lerobot_dataset_v3/
  scripts/lerobot_dataset_interop.py write --out DIR       LeRobot writes the datasets of SPECS into DIR/<name>/
  scripts/lerobot_dataset_interop.py read --root DS --out DIR
                                                           LeRobot reads our dataset DS and runs its tools on it

`fixture` and `write`: LeRobot's own recorder (`LeRobotDataset.create` / `add_frame` / `save_episode`, with small
file-size limits so that data, video and episode metadata span several files, and episodes that switch tasks)
writes DIR/<name>/dataset/, then `LeRobotDataset.resume` appends more episodes (new files again); what LeRobot
then reads back from it, row by row (every feature, every camera as uint8 "h w c", the task string), goes to
expected.safetensors / expected.json beside it. tests/data/test_lerobot_fixture.py compares our reader with the
committed fixture; tests/data/test_lerobot_interop.py (`make test-lerobot`) with fresh ones.

`read`: LeRobot opens DS (what our writer or `acot collect` wrote) and reads every row, `delta_timestamps` windows,
its task index and stats; then resume + add_frame + save_episode, `dataset_tools.delete_episodes`,
`merge_datasets` (with itself, and with a dataset LeRobot records with the same features) and `recompute_stats`,
each on a copy under DIR/work/. What it read goes to DIR/read_<name>.safetensors and DIR/results.json;
tests/data/test_lerobot_interop.py checks it against DS and reads every dataset LeRobot made with our reader.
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
from lerobot_golden import DEFAULT_VENV, LEROBOT, find_python312  # noqa: E402  (the same side venv)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "lerobot_dataset_v3"
PACKAGES = ("lerobot", "datasets", "pandas", "pyarrow", "av", "numpy", "torch")
CHECK = f"import lerobot.datasets.lerobot_dataset, importlib.metadata as m; assert m.version('lerobot') == '{LEROBOT}'"
TASKS = ("pick up the red block", "put it in the bin", "press the green button")
INDEX = ("timestamp", "frame_index", "episode_index", "index", "task_index")

# What LeRobot records: cameras (key -> dtype, height, width), numeric features (key -> dtype, size), episode
# lengths before and after the resume, and the file-size limits (MB) that make it start new files.
SPECS = {
    "fixture": {
        "cameras": {"observation.images.front": ("video", 16, 32), "observation.images.wrist": ("image", 8, 16)},
        "numeric": {"observation.state": ("float32", 3), "action": ("float32", 2), "reward": ("float32", 1)},
        "episodes": [4, 6, 5], "resumed": [5], "data_mb": 0.015, "video_mb": 0.0025,
    },
    "video": {
        "cameras": {"observation.images.front": ("video", 24, 32), "observation.images.side": ("video", 32, 32),
                    "observation.images.wrist": ("image", 16, 32)},
        "numeric": {"observation.state": ("float32", 6), "action": ("float32", 4), "reward": ("float32", 1),
                    "observation.velocity": ("float64", 2), "observation.step": ("int64", 1)},
        "episodes": [6, 9, 7, 12, 5], "resumed": [8, 6], "data_mb": 0.002, "video_mb": 0.004,
    },
    "images": {
        "cameras": {"observation.images.top": ("image", 16, 32), "observation.images.wrist": ("image", 24, 24)},
        "numeric": {"observation.state": ("float32", 4), "action": ("float32", 3)},
        "episodes": [5, 8, 6], "resumed": [4], "data_mb": 0.003, "video_mb": 200,
    },
}  # fmt: skip


# ------------------------------------------------------------------------------------------------ outer
def side_python(venv: str | Path = DEFAULT_VENV, python: str | None = None) -> Path:
    """The side venv's python, made and given `lerobot[dataset]` if needed."""
    return sidevenv.ensure_venv(Path(venv).expanduser(), CHECK, [f"lerobot[dataset]=={LEROBOT}"],
                                python=lambda: python or find_python312())  # fmt: skip


def run_lerobot(python: Path, command: str, out: Path, *args: str) -> None:
    """`command` inside the side venv (offline, a throw-away Hugging Face cache, fixed set order)."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="acot-lerobot-hf-") as cache:
        env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HOME=cache, HF_LEROBOT_HOME=str(Path(cache) / "lerobot"),
                   PYTHONHASHSEED="0", SVT_LOG="1")  # fmt: skip
        subprocess.run([str(python), __file__, command, "--inner", "--out", str(out), *args], check=True, env=env)


def outer(args) -> None:
    start = time.perf_counter()
    python = side_python(args.venv, args.python)
    out = Path(args.out)
    if args.command != "fixture" and out.resolve() == DEFAULT_OUT.resolve():
        raise SystemExit(f"{args.command}: pass --out, a folder for what LeRobot writes (not the fixture)")
    if args.command == "fixture":
        shutil.rmtree(out, ignore_errors=True)
        run_lerobot(python, "fixture", out)
        sidevenv.report(out, start)
    elif args.command == "write":
        run_lerobot(python, "write", out)
    else:
        if not args.root:
            raise SystemExit("read: pass --root, the dataset for LeRobot to read")
        run_lerobot(python, "read", out, "--root", str(Path(args.root).resolve()))


# ------------------------------------------------------------------------------------------------ inner: writing
def frame_values(spec: dict, episode: int, i: int, n: int) -> dict:
    """Frame i of episode `episode` (n frames): smooth images (small videos), distinct numbers, a task that
    switches mid-episode in odd episodes."""
    import numpy as np

    values = {}
    for c, (key, (_, h, w)) in enumerate(spec["cameras"].items()):
        y, x = np.mgrid[:h, :w]
        img = np.stack([(x * 7 + i * 11 + c * 50) % 256, (y * 9 + episode * 37) % 256, (x + y + i * 5) % 256], -1)
        values[key] = img.astype(np.uint8)
    for c, (key, (dtype, size)) in enumerate(spec["numeric"].items()):
        base = np.arange(size) * 0.25 + episode * 10 + i + c * 0.125
        values[key] = (np.sin(base) * 3).astype(dtype) if dtype != "int64" else np.full(size, 100 * episode + i)
    values["task"] = TASKS[(episode + (episode % 2) * (2 * i >= n)) % len(TASKS)]
    return values


def features_of(spec: dict) -> dict:
    feats = {k: {"dtype": d, "shape": (h, w, 3), "names": ["height", "width", "channels"]}
             for k, (d, h, w) in spec["cameras"].items()}  # fmt: skip
    feats |= {k: {"dtype": d, "shape": (n,), "names": None} for k, (d, n) in spec["numeric"].items()}
    return feats


def record(ds, spec: dict, lengths: list[int], first: int) -> None:
    for e, n in enumerate(lengths, start=first):
        for i in range(n):
            ds.add_frame(frame_values(spec, e, i, n))
        ds.save_episode()
    ds.finalize()


def rows_as_read(ds) -> tuple[dict, list[str]]:
    """Every row as LeRobot returns it: features stacked over rows (cameras uint8 "n h w c"), and the tasks."""
    import numpy as np

    items = [ds[i] for i in range(len(ds))]
    out = {}
    for key, ft in ds.meta.features.items():
        if ft["dtype"] in ("video", "image"):
            # LeRobot's float frames are uint8 / 255 (pyav decoding, PNG through ToTensor): exact back in uint8.
            out[key] = np.stack([(it[key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8) for it in items])
        elif ft["dtype"] not in ("string", "language"):
            out[key] = np.stack([np.asarray(it[key].numpy()) for it in items])
    return out, [it["task"] for it in items]


def save(arrays: dict, path: Path) -> None:
    """safetensors.numpy.save_file writes an array's buffer as it lies: transposed views must be copied first."""
    import numpy as np
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(path))


def write_expected(ds, out: Path) -> None:
    arrays, tasks = rows_as_read(ds)
    save(arrays, out / "expected.safetensors")
    episodes = [{"episode_index": int(e["episode_index"]), "length": int(e["length"]), "tasks": sorted(e["tasks"])}
                for e in ds.meta.episodes]  # fmt: skip
    (out / "expected.json").write_text(json.dumps({"task": tasks, "episodes": episodes}, indent=1) + "\n")


def lerobot_write(spec: dict, out: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = out / "dataset"
    use_videos = any(d == "video" for d, _, _ in spec["cameras"].values())
    ds = LeRobotDataset.create("acot/interop", fps=10, features=features_of(spec), root=root, robot_type="sim",
                               use_videos=use_videos, video_backend="pyav", data_files_size_in_mb=spec["data_mb"],
                               video_files_size_in_mb=spec["video_mb"])  # fmt: skip
    record(ds, spec, spec["episodes"], 0)
    resumed = LeRobotDataset.resume("acot/interop", root=root, video_backend="pyav")
    record(resumed, spec, spec["resumed"], len(spec["episodes"]))
    write_expected(LeRobotDataset("acot/interop", root=root, video_backend="pyav"), out)


def versions() -> dict:
    import importlib.metadata

    return {"versions": {p: importlib.metadata.version(p) for p in PACKAGES}, "python": sys.version.split()[0]}


# ------------------------------------------------------------------------------------------------ inner: reading
def lerobot_read(root: Path, out: Path) -> None:
    """LeRobot reads our dataset at `root`, then extends, edits and merges copies of it (see the docstring)."""
    import numpy as np
    from lerobot.datasets import dataset_tools
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    work = out / "work"
    shutil.rmtree(work, ignore_errors=True)
    results: dict = {}
    opened = {}

    def read(name: str, path: Path) -> LeRobotDataset:
        ds = opened[name] = LeRobotDataset(f"acot/{name}", root=path, video_backend="pyav")
        arrays, tasks = rows_as_read(ds)
        save(arrays, out / f"read_{name}.safetensors")
        results[name] = {"root": str(path), "task": tasks, "episodes": ds.meta.total_episodes,
                         "tasks_index": ds.meta.tasks.index.tolist()}  # fmt: skip
        return ds

    ds = read("original", root)
    meta, fps = ds.meta, ds.meta.fps
    results["get_task_index"] = {t: meta.get_task_index(t) for t in meta.tasks.index}
    results["stats"] = {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in meta.stats.items()}

    # delta_timestamps: an action chunk and the previous camera frame, at an episode's first and last rows.
    cam = (meta.video_keys or meta.camera_keys)[0]
    delta = {"action": [0, 1 / fps, 2 / fps], cam: [-1 / fps, 0.0]}
    windows = LeRobotDataset("acot/original", root=root, video_backend="pyav", delta_timestamps=delta)
    ep0 = meta.episodes[0]
    rows = [0, int(ep0["dataset_to_index"]) - 1, int(ep0["dataset_to_index"])]
    arrays = {}
    for row in rows:
        item = windows[row]
        arrays[f"{row}/action"] = item["action"].numpy()
        arrays[f"{row}/action_is_pad"] = item["action_is_pad"].numpy()
        arrays[f"{row}/camera"] = (item[cam].numpy().transpose(0, 2, 3, 1) * 255).round().astype(np.uint8)
        arrays[f"{row}/camera_is_pad"] = item[f"{cam}_is_pad"].numpy()
    save(arrays, out / "delta.safetensors")
    results["delta"] = {"rows": rows, "camera": cam, "timestamps": delta}

    # resume + add_frame + save_episode, with LeRobot's default encoder: one task it knows, one new.
    shutil.copytree(root, work / "resumed")
    resumed = LeRobotDataset.resume("acot/resumed", root=work / "resumed", video_backend="pyav")
    added = {k: [] for k in meta.features if k not in INDEX}
    added_tasks = []
    for i in range(5):
        frame = {}
        for k, ft in meta.features.items():
            if k in INDEX:
                continue
            if ft["dtype"] in ("video", "image"):
                y, x = np.mgrid[: ft["shape"][0], : ft["shape"][1]]
                frame[k] = np.stack([(x * 5 + i * 13) % 256, (y * 11) % 256, 0 * x + 40 * i], -1).astype(np.uint8)
            else:
                frame[k] = np.full(ft["shape"], i + 0.5).astype(ft["dtype"])
            added[k].append(frame[k])
        frame["task"] = str(meta.tasks.index[0]) if i < 2 else "a task LeRobot added"
        added_tasks.append(frame["task"])
        resumed.add_frame(dict(frame))
    resumed.save_episode()
    resumed.finalize()
    save({k: np.stack(v) for k, v in added.items()}, out / "added.safetensors")
    results["added_task"] = added_tasks
    read("resumed", work / "resumed")

    # delete_episodes: episode 1 of the resumed copy (its files mix kept and deleted episodes: re-encoded).
    dataset_tools.delete_episodes(opened["resumed"], [1], output_dir=work / "deleted", repo_id="acot/deleted")
    read("deleted", work / "deleted")

    # merge_datasets: ours with the edited copy, and a dataset LeRobot records with our features with ours.
    dataset_tools.merge_datasets([opened["original"], opened["deleted"]], "acot/merged", output_dir=work / "merged")
    read("merged", work / "merged")
    features = {k: {f: v for f, v in ft.items() if f != "info"} for k, ft in meta.features.items() if k not in INDEX}
    native = LeRobotDataset.create("acot/native", fps=fps, features=features, root=work / "native",
                                   robot_type=meta.robot_type, use_videos=bool(meta.video_keys),
                                   video_backend="pyav")  # fmt: skip
    for e, n in enumerate((4, 3)):
        for i in range(n):
            frame = {}
            for k, ft in features.items():
                if ft["dtype"] in ("video", "image"):
                    frame[k] = np.full(ft["shape"], 30 * (e + 1) + 10 * i, dtype=np.uint8)
                else:
                    frame[k] = np.full(ft["shape"], -(e + 1) - i / 10).astype(ft["dtype"])
            native.add_frame(frame | {"task": TASKS[e]})
        native.save_episode()
    native.finalize()
    native = LeRobotDataset("acot/native", root=work / "native", video_backend="pyav")
    dataset_tools.merge_datasets([native, opened["original"]], "acot/merged_native", output_dir=work / "merged_native")
    read("merged_native", work / "merged_native")

    # recompute_stats on a copy (it rewrites meta/stats.json in place).
    shutil.copytree(root, work / "recomputed")
    again = dataset_tools.recompute_stats(LeRobotDataset("acot/recomputed", root=work / "recomputed",
                                                         video_backend="pyav"))  # fmt: skip
    results["recomputed"] = {k: {s: np.asarray(v).tolist() for s, v in st.items()}
                             for k, st in again.meta.stats.items()}  # fmt: skip
    results |= versions()
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


def inner(args) -> None:
    import logging

    import torch

    torch.set_num_threads(1)
    logging.getLogger().setLevel(logging.WARNING)
    out = Path(args.out)
    if args.command != "fixture" and out.resolve() == DEFAULT_OUT.resolve():
        raise SystemExit(f"{args.command}: pass --out, a folder for what LeRobot writes (not the fixture)")
    if args.command == "fixture":
        lerobot_write(SPECS["fixture"], out)
        meta = {"what": "a LeRobot v3 dataset recorded (create, add_frame, save_episode) and resumed by the real "
                "lerobot, with what its LeRobotDataset reads back; made by scripts/lerobot_dataset_interop.py",
                "spec": SPECS["fixture"], **versions()}  # fmt: skip
        sidevenv.write_meta(out, meta)
    elif args.command == "write":
        for name, spec in SPECS.items():
            lerobot_write(spec, out / name)
        sidevenv.write_meta(out, {"specs": SPECS, **versions()})
    else:
        lerobot_read(Path(args.root), out)


def main() -> None:
    parser = sidevenv.arguments(__doc__, DEFAULT_VENV, DEFAULT_OUT)
    parser.add_argument("command", choices=("fixture", "write", "read"))
    parser.add_argument("--root", default=None, help="read: the dataset LeRobot reads")
    parser.add_argument("--python", default=None, help="Python >= 3.12 for a new side venv (default pyenv 3.12.1)")
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
