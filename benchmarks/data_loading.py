"""Random-access training reads from a LIBERO-shaped LeRobot v3 dataset: the project's loader against lerobot's.

    python benchmarks/data_loading.py [--episodes 50 --frames 300 --size 256 --batches 16 --workers 2]

The dataset (two video cameras at `--size` px, an 8-dim state, a 7-dim action, one task; `--episodes` episodes of
`--frames` frames) is written once with the project's `LeRobotWriter` (LeRobot's default encoding: AV1, GOP 2,
CRF 30; one mp4 per camera until LeRobot's 200 MB file limit) under `--cache` and reused by later runs. Its images
are smooth patterns that move differently in every episode plus seeded noise, so the codec has real work to do.

Each loader then runs in a fresh process: a torch DataLoader with `--workers` workers, batches of `--batch` drawn
uniformly at random (the same rows for every loader), `--warmup` batches untimed, then `--batches` timed ones.
  acot-frames     acot.data.reader.LeRobotDataset: both cameras (uint8 "h w c"), state, action, task per row
  acot-train      acot.data.dataset.ACoTDataset as `acot train libero` builds it (resize-with-pad to 224 px,
                  augmentation, prompt tokens, normalized action chunks), its collate: what a training step gets
  lerobot         lerobot's LeRobotDataset(video_backend="pyav") from the side venv (~/.cache/acot/lerobot-venv,
                  Python 3.12 with lerobot[dataset]==0.6.1, see scripts/lerobot_dataset_interop.py): both cameras
                  (float "c h w"), state, action, task per row; skipped with a message when the venv is absent
samples/s is the median, over the timed batches, of `workers` batches' samples (one batch per worker) divided by
the time from the batch before them to the last of them; "mean" in the log is all timed samples over their time.
Peak memory is of the loader's whole process tree (its process and the workers), sampled every 20 ms from /proc by
this process: the largest sum of VmRSS (a shared page counts once per process that maps it, so the workers' copy
of their parent's imports counts again) and the largest sum of Pss (shared pages split between the processes:
the memory the tree really holds).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

CAMERAS = ("observation.images.image", "observation.images.wrist_image")  # LeRobot's LIBERO keys
STATE, ACTION, TASK = "observation.state", "action", "put the black bowl on the plate"
FPS = 10
Loader = Literal["acot-frames", "acot-train", "lerobot"]
LOADERS: tuple[Loader, ...] = ("acot-frames", "acot-train", "lerobot")


@dataclass(frozen=True)
class Config:
    cache: str = "runs/bench/data_loading"  # the dataset is written here once, in a folder named by its shape
    episodes: int = 50  # LIBERO-sized: 50 episodes of 300 frames
    frames: int = 300  # per episode
    size: int = 256  # camera height and width
    batch: int = 32  # samples per batch
    workers: int = 2  # DataLoader workers per loader
    warmup: int = 4  # untimed batches first (worker start, first file opens)
    batches: int = 16  # timed batches
    seed: int = 0  # of the images' noise and of the random rows
    # a venv with lerobot[dataset]==0.6.1 (Python 3.12): $ACOT_LEROBOT_VENV or the one the lerobot scripts make
    lerobot_venv: str = os.environ.get("ACOT_LEROBOT_VENV", "~/.cache/acot/lerobot-venv")
    loaders: tuple[Loader, ...] = LOADERS  # which to measure, in this order


# ------------------------------------------------------------------------------------------------ dataset
def episode_frames(episode: int, n: int, size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One episode: each camera a smooth pattern moving at the episode's own speed, plus noise; a slow state and
    action."""
    y, x = np.mgrid[:size, :size].astype(np.float32) / size
    speed = 1 + 0.1 * (episode % 7)
    out = {}
    for c, cam in enumerate(CAMERAS):
        images = np.empty((n, size, size, 3), dtype=np.uint8)
        for i in range(n):
            t = speed * i / FPS + episode + 3 * c
            r = np.sin(2 * np.pi * (3 * x + 0.5 * t)) + np.cos(2 * np.pi * (2 * y - 0.3 * t))
            g = np.sin(2 * np.pi * (x + y + 0.2 * t) * (2 + c))
            b = np.cos(2 * np.pi * np.hypot(x - 0.5 - 0.2 * math.sin(t), y - 0.5) * 4)
            noise = rng.integers(-12, 13, (size, size, 3), dtype=np.int8)  # uniform: 4x cheaper than normal
            img = np.stack([64 * r + 128, 100 * g + 128, 100 * b + 128], -1) + noise
            images[i] = np.clip(img, 0, 255).astype(np.uint8)
        out[cam] = images
    steps = np.arange(n)[:, None] / n
    out[STATE] = np.sin(2 * np.pi * (steps + np.arange(8) / 8 + episode / 50)).astype(np.float32)
    out[ACTION] = (np.cos(2 * np.pi * (steps + np.arange(7) / 7)) + rng.normal(0, 0.05, (n, 7))).astype(np.float32)
    return out


def build(cfg: Config) -> Path:
    """The dataset for `cfg`'s shape under cfg.cache: reused when complete (the writer moves a finished dataset
    into place only at the end), written otherwise."""
    from acot.data.reader import LeRobotDataset
    from acot.data.writer import LeRobotWriter

    cache = Path(cfg.cache)
    root = cache / f"libero_like_{cfg.episodes}x{cfg.frames}_{cfg.size}px_seed{cfg.seed}"
    if root.exists():
        ds = LeRobotDataset(root)  # checks every file against the metadata
        if len(ds) != cfg.episodes * cfg.frames:
            raise SystemExit(f"{root}: holds {len(ds)} frames, expected {cfg.episodes * cfg.frames}; remove it")
        print(f"dataset {root} (cached)", flush=True)
        return root
    for stale in cache.glob(f".{root.name}.*"):  # what an interrupted build left behind
        shutil.rmtree(stale, ignore_errors=True)
    features = {cam: {"dtype": "video", "shape": [cfg.size, cfg.size, 3], "names": ["height", "width", "channels"]}
                for cam in CAMERAS}  # fmt: skip
    features |= {STATE: {"dtype": "float32", "shape": [8], "names": None},
                 ACTION: {"dtype": "float32", "shape": [7], "names": None}}  # fmt: skip
    start = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    with LeRobotWriter(root, fps=FPS, features=features, robot_type="panda") as writer:
        for ep in range(cfg.episodes):
            writer.add_episode(episode_frames(ep, cfg.frames, cfg.size, rng), task=TASK)
            print(f"\rwriting episode {ep + 1}/{cfg.episodes}", end="", flush=True)
        writer.finalize()
    print(f"\rdataset {root}: written in {time.perf_counter() - start:.0f} s", flush=True)
    return root


def describe(root: Path) -> str:
    videos = sorted(root.glob("videos/*/*/*.mp4"))
    mb = sum(v.stat().st_size for v in videos) / 1e6
    info = json.loads((root / "meta/info.json").read_text())
    return (f"{info['total_episodes']} episodes, {info['total_frames']} frames, {len(videos)} mp4 files "
            f"({mb:.0f} MB), {len(list(root.glob('data/*/*.parquet')))} data file(s)")  # fmt: skip


# ------------------------------------------------------------------------------------------------ memory
def _tree(pid: int) -> list[int]:
    """pid and its descendants (the DataLoader workers), from /proc/PID/task/*/children."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo += [int(c) for c in task.read_text().split()]
            except OSError:  # exited meanwhile
                pass
    return out


def _kb(path: str, field: str) -> int:
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class TreeMemory(threading.Thread):
    """Samples the sum of VmRSS and of Pss over process `pid` and its descendants; keeps the peaks (MB).

    Runs in the benchmark's own process, outside the measured tree, so that tree forks its workers without a
    sampling thread of its own and its numbers hold nothing of the sampling."""

    def __init__(self, pid: int, every_s: float = 0.02):
        super().__init__(daemon=True)
        self.pid, self.every_s, self.rss, self.pss, self.processes = pid, every_s, 0.0, 0.0, 0
        self.main_rss = self.worker_rss = 0.0  # the largest VmRSS of the main process and of any one worker
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.is_set():
            pids = _tree(self.pid)
            self.processes = max(self.processes, len(pids))
            rss = [_kb(f"/proc/{p}/status", "VmRSS") / 1024 for p in pids]
            self.rss = max(self.rss, sum(rss))
            self.main_rss = max(self.main_rss, rss[0])
            self.worker_rss = max([self.worker_rss, *rss[1:]])
            self.pss = max(self.pss, sum(_kb(f"/proc/{p}/smaps_rollup", "Pss") for p in pids) / 1024)
            self._done.wait(self.every_s)

    def stop(self) -> dict:
        self._done.set()
        self.join()
        return {"rss_mb": self.rss, "pss_mb": self.pss, "processes": self.processes, "main_rss_mb": self.main_rss,
                "worker_rss_mb": self.worker_rss}  # fmt: skip


# ------------------------------------------------------------------------------------------------ measuring
class Frames:
    """The reader's raw frame fetch as a map-style dataset: both cameras, state, action, task of a row."""

    def __init__(self, root: str):
        from acot.data.reader import LeRobotDataset

        self.ds = LeRobotDataset(root)
        self.state, self.action = self.ds.column(STATE), self.ds.column(ACTION)

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, row: int) -> dict:
        import torch

        out = {cam: torch.from_numpy(self.ds.image(cam, row)) for cam in CAMERAS}
        return out | {STATE: torch.from_numpy(self.state[row]), ACTION: torch.from_numpy(self.action[row]),
                      "task": self.ds.task(row)}  # fmt: skip


def train_preset() -> dict:
    """The model and data settings of `acot train libero` as JSON (the loader's process then does not import the
    training stack, which `acot train`'s workers inherit from a main process that also holds the model)."""
    import dataclasses

    from acot.training.train import train_preset

    preset = train_preset("libero")
    return {"model": preset.model.to_dict(), "data": dataclasses.asdict(preset.data)}


def train_dataset(root: str, preset: dict):
    """ACoTDataset and collate as `acot train libero --data.root ROOT` builds them (statistics computed here)."""
    from acot.config import ModelConfig
    from acot.data.dataset import ACoTDataset, DataConfig, collate, compute_stats

    data = DataConfig(**(preset["data"] | {"root": root, "delta_mask": tuple(preset["data"]["delta_mask"])}))
    model = ModelConfig.from_dict(preset["model"])
    return ACoTDataset(data, model, compute_stats(data, model), train=True), collate


def lerobot_dataset(root: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("acot/bench", root=root, video_backend="pyav")


def check_sample(loader: str, batch, size: int, n: int) -> None:
    """What each loader returns for a batch: the shapes of its cameras (a benchmark of empty batches is none)."""
    if loader == "acot-train":
        obs, targets = batch
        shapes = [tuple(v.shape) for v in obs.images.values()] + [tuple(targets.actions.shape)]
        if shapes[0][0] != n:
            raise RuntimeError(f"{loader}: batch of {shapes[0][0]} samples, expected {n}")
        return
    want = (n, size, size, 3) if loader == "acot-frames" else (n, 3, size, size)
    for cam in CAMERAS:
        if tuple(batch[cam].shape) != want:
            raise RuntimeError(f"{loader}: {cam} batch {tuple(batch[cam].shape)}, expected {want}")


def measure(job: dict) -> dict:
    """One loader over the given batches of rows, in this process: its rates."""
    import torch

    torch.set_num_threads(1)
    loader, rows, workers = job["loader"], job["rows"], job["workers"]
    start = time.perf_counter()
    collate = None
    if loader == "acot-frames":
        ds = Frames(job["root"])
    elif loader == "acot-train":
        ds, collate = train_dataset(job["root"], job["preset"])
        seeds = np.random.default_rng(1).integers(0, 2**31, (len(rows), len(rows[0]))).tolist()
        rows = [list(zip(r, s, strict=True)) for r, s in zip(rows, seeds, strict=True)]  # (row, augment seed)
    else:
        ds = lerobot_dataset(job["root"])
    open_s = time.perf_counter() - start
    dl = torch.utils.data.DataLoader(ds, batch_sampler=rows, num_workers=workers, collate_fn=collate,
                                     persistent_workers=workers > 0)  # fmt: skip
    arrivals = [time.perf_counter()]
    for i, batch in enumerate(dl):
        arrivals.append(time.perf_counter())
        if i == 0:
            check_sample(loader, batch, job["size"], len(rows[0]))
    warm, n = job["warmup"], len(rows[0])
    timed = arrivals[warm:]  # from the arrival of the last warm-up batch
    span = max(workers, 1)
    rates = [span * n / (timed[i + span] - timed[i]) for i in range(len(timed) - span)]
    mean_rate = (len(timed) - 1) * n / (timed[-1] - timed[0])
    return {"loader": loader, "open_s": open_s, "first_batch_s": arrivals[1] - arrivals[0],
            "rate": statistics.median(rates), "mean_rate": mean_rate}  # fmt: skip


def run_loader(python: str, job: dict, env: dict | None = None) -> dict:
    """`measure(job)` in a fresh process of `python`, with the peak memory of its tree."""
    with tempfile.NamedTemporaryFile("w", suffix=".json") as f:
        json.dump(job, f)
        f.flush()
        proc = subprocess.Popen([python, __file__, "--measure", f.name], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
        try:
            memory = TreeMemory(proc.pid)
            memory.start()
            out, err = proc.communicate()
            mem = memory.stop()
        finally:
            if proc.poll() is None:  # interrupted here: do not leave the loader running
                proc.kill()
                proc.wait()
    if proc.returncode:
        raise SystemExit(f"{job['loader']} failed (exit {proc.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1]) | mem


def run_lerobot(cfg: Config, job: dict) -> dict | None:
    python = Path(cfg.lerobot_venv).expanduser() / "bin" / "python"
    if not python.exists():
        print(f"lerobot: skipped, no side venv at {python.parent.parent} (`make test-lerobot` makes it, or pass "
              "--lerobot-venv)")  # fmt: skip
        return None
    check = subprocess.run([str(python), "-c", "import lerobot.datasets.lerobot_dataset"], capture_output=True)
    if check.returncode:
        print(f"lerobot: skipped, {python} cannot import lerobot.datasets.lerobot_dataset")
        return None
    with tempfile.TemporaryDirectory(prefix="acot-bench-hf-") as hf:
        # Offline, with a throw-away Hugging Face cache: lerobot reads the local folder and nothing else.
        env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HOME=hf, HF_LEROBOT_HOME=str(Path(hf) / "lerobot"))
        env.pop("PYTHONPATH", None)
        return run_loader(str(python), job | {"loader": "lerobot"}, env)


def main(cfg: Config) -> None:
    for name in ("episodes", "frames", "size", "batch", "batches"):
        if getattr(cfg, name) <= 0:
            raise SystemExit(f"--{name} must be positive, got {getattr(cfg, name)}")
    if cfg.workers < 0 or cfg.warmup < 0:
        raise SystemExit("--workers and --warmup must be >= 0")
    root = build(cfg).resolve()
    print(describe(root))
    n = cfg.episodes * cfg.frames
    rows = np.random.default_rng(cfg.seed + 1).integers(0, n, (cfg.warmup + cfg.batches, cfg.batch)).tolist()
    job = {"root": str(root), "rows": rows, "workers": cfg.workers, "warmup": cfg.warmup, "size": cfg.size}
    print(f"{cfg.warmup} + {cfg.batches} batches of {cfg.batch} random rows, {cfg.workers} DataLoader workers, "
          f"{os.cpu_count()} CPUs\n", flush=True)  # fmt: skip
    results = {}
    for loader in cfg.loaders:
        if loader == "lerobot":
            r = run_lerobot(cfg, job)
        else:
            r = run_loader(sys.executable, job | {"loader": loader, "preset": train_preset()})
        if r is not None:
            results[loader] = r
            print(f"  {loader}: {r['rate']:.1f} samples/s (mean {r['mean_rate']:.1f}), open {r['open_s']:.1f} s, "
                  f"first batch {r['first_batch_s']:.1f} s, {r['processes']} processes, largest VmRSS: main "
                  f"{r['main_rss_mb']:.0f} MB, a worker {r['worker_rss_mb']:.0f} MB", flush=True)  # fmt: skip
    base = results.get("lerobot")
    print("\n| loader | samples/s | ratio vs lerobot | peak RSS (sum) | peak PSS (sum) |")
    print("|---|---:|---:|---:|---:|")
    for loader, r in results.items():
        ratio = f"{r['rate'] / base['rate']:.2f}" if base else "-"
        print(f"| {loader} | {r['rate']:.1f} | {ratio} | {r['rss_mb']:.0f} MB | {r['pss_mb']:.0f} MB |")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--measure":  # a loader's own process (also in the side venv)
        print(json.dumps(measure(json.loads(Path(sys.argv[2]).read_text()))))
    else:
        import tyro

        main(tyro.cli(Config))
