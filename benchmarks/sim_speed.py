"""Environment steps per second with and without rendering, per simulator and task (median of several runs).

    python benchmarks/sim_speed.py [--steps 200 --runs 3 --size 0] [--libero-tasks libero_spatial/0 ...]

Meta-World is the default benchmark; LIBERO rows appear when its optional extra is installed. --size 0 renders
each simulator at its default (Meta-World 112 px, LIBERO 224 px). Env creation and reset are not timed.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time

import numpy as np


def rate(sim: str, task: str, render: bool, steps: int, size: int) -> float:
    from acot.sim import registry

    d = registry.defaults(sim)
    env = registry.make_env(sim, task, "eval", d.cameras, size or d.image_size, render=render)
    env.reset(0)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        if env.elapsed >= env.step_limit:
            env.reset(1)
        env.step(rng.uniform(-1, 1, env.action_dim))
    out = steps / (time.perf_counter() - start)
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--size", type=int, default=0)
    ap.add_argument("--tasks", nargs="*", default=["reach-v3", "drawer-close-v3", "button-press-topdown-v3"])
    ap.add_argument("--libero-tasks", nargs="*", default=["libero_spatial/0", "libero_10/0"])
    args = ap.parse_args()
    rows = [("metaworld", t) for t in args.tasks]
    if importlib.util.find_spec("libero") is not None:  # not imported here: MuJoCo's GL backend is chosen later
        rows += [("libero", t) for t in args.libero_tasks]
    else:
        print("LIBERO: not installed (pip install -e '.[libero]'); Meta-World rows only.\n")
    print("| simulator | task | steps/s, no images | steps/s, 2 cameras | px | ratio |")
    print("|---|---|---|---|---|---|")
    for sim, task in rows:
        plain = statistics.median(rate(sim, task, False, args.steps, args.size) for _ in range(args.runs))
        shown = statistics.median(rate(sim, task, True, args.steps, args.size) for _ in range(args.runs))
        px = args.size or {"metaworld": 112, "libero": 224}[sim]
        print(f"| {sim} | {task} | {plain:.0f} | {shown:.1f} | {px} | {plain / shown:.1f}x |", flush=True)


if __name__ == "__main__":
    main()
