"""One frame from a long dataset video: decoding the whole mp4 and keeping it against seeking.

    python benchmarks/video_decode.py [--frames 3000 --size 224 --runs 3 --reads 200]

Writes one camera of `--frames` frames at `--size` px with the dataset writer (LeRobot's default encoding: AV1,
2-frame GOPs, CRF 30; one mp4, episodes of 300 frames back to back), then measures each reader in fresh processes
(so peak memory is its own): the time to the first frame of a random row (opening the dataset not included), the
median time of `--reads` further random rows, and the peak resident memory (VmHWM, reset just before) above the
process's memory before the first frame. Medians over `--runs` processes; the ratio is whole file / seek.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAM = "observation.images.cam"


def write(root: Path, frames: int, size: int) -> None:
    from acot.data.writer import LeRobotWriter

    features = {CAM: {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"]},
                "action": {"dtype": "float32", "shape": [2], "names": None}}  # fmt: skip
    rng = np.random.default_rng(0)
    y, x = np.mgrid[:size, :size]
    with LeRobotWriter(root, fps=10, features=features) as writer:
        for start in range(0, frames, 300):
            n = min(300, frames - start)
            t = (start + np.arange(n))[:, None, None]
            images = np.stack([(x + 2 * t) % 256, (y + 3 * t) % 256, (x + y + t) % 256], -1).astype(np.int16)
            images = np.clip(images + rng.integers(-8, 9, images.shape), 0, 255).astype(np.uint8)
            writer.add_episode({CAM: images, "action": np.zeros((n, 2))}, task="move")
        writer.finalize()


def whole_file_decode(path: Path) -> np.ndarray:
    """Whole-file decoding: every frame of the file as uint8 "n h w c", kept for later reads."""
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def memory_mb(field: str) -> float:
    """VmRSS (now) or VmHWM (peak since start or the last reset) of this process, Linux's /proc."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # Linux >= 4.0: VmHWM restarts from the current RSS


def measure(method: str, root: Path, reads: int, seed: int) -> dict:
    from acot.data.reader import LeRobotDataset

    ds = LeRobotDataset(root)
    rows = np.random.default_rng(seed).integers(0, len(ds), reads + 1).tolist()
    path = ds.episodes[0].video[CAM].path
    cache: dict = {}

    def frame(row: int) -> np.ndarray:
        if method == "seek":
            return ds.image(CAM, row)
        if "all" not in cache:
            cache["all"] = whole_file_decode(path)
        return cache["all"][row]  # one file, episodes back to back: the row is the frame

    before = memory_mb("VmRSS")
    reset_peak()
    start = time.perf_counter()
    first = frame(rows[0])
    first_s = time.perf_counter() - start
    times = []
    for row in rows[1:]:
        start = time.perf_counter()
        frame(row)
        times.append(time.perf_counter() - start)
    return {"first_s": first_s, "read_ms": 1e3 * statistics.median(times), "peak_mb": memory_mb("VmHWM") - before,
            "shape": list(first.shape)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--reads", type=int, default=200)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--root", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker, Path(args.root), args.reads, args.seed)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        start = time.perf_counter()
        write(root, args.frames, args.size)
        mp4 = next(root.glob("videos/*/*/*.mp4"))
        print(f"{args.frames} frames at {args.size} px: {mp4.stat().st_size / 1e6:.1f} MB mp4, written in "
              f"{time.perf_counter() - start:.1f} s\n")  # fmt: skip
        results = {}
        for method in ("whole_file", "seek"):
            runs = []
            for seed in range(args.runs + 1):  # the first process warms the file cache and is not counted
                cmd = [sys.executable, __file__, "--worker", method, "--root", str(root), "--reads", str(args.reads),
                       "--seed", str(seed)]  # fmt: skip
                runs.append(json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout))
            results[method] = {k: statistics.median(r[k] for r in runs[1:]) for k in ("first_s", "read_ms", "peak_mb")}
    whole, seek = results["whole_file"], results["seek"]
    print("| reader | first frame | further random frames (median) | peak memory above start |")
    print("|---|---|---|---|")
    print(f"| decode the whole file | {whole['first_s']:.2f} s | {whole['read_ms']:.3f} ms (cached) | "
          f"{whole['peak_mb']:.0f} MB |")  # fmt: skip
    print(f"| seek + decode forward | {1e3 * seek['first_s']:.1f} ms | {seek['read_ms']:.2f} ms | "
          f"{seek['peak_mb']:.1f} MB |")  # fmt: skip
    print(f"| ratio whole file / seek | {whole['first_s'] / seek['first_s']:.0f}x | - | "
          f"{whole['peak_mb'] / max(seek['peak_mb'], 0.1):.0f}x |")  # fmt: skip


if __name__ == "__main__":
    main()
