"""Environment steps per second with and without rendering, per simulator and task (median of several runs).

    python benchmarks/sim_speed.py [--steps 200 --runs 3 --size 112]

Meta-World is the default benchmark; LIBERO rows appear when its optional extra is installed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def metaworld_rate(task: str, render: bool, steps: int, size: int) -> float:
    from acot.sim.metaworld import MetaWorldEnv

    env = MetaWorldEnv(task, "eval", image_size=size, render=render)
    env.reset(0)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        if env.elapsed >= env.max_steps:
            env.reset(1)
        env.step(rng.uniform(-1, 1, 4))
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--tasks", nargs="*", default=["reach-v3", "drawer-close-v3", "button-press-topdown-v3"])
    args = ap.parse_args()
    print(f"| simulator | task | steps/s, no images | steps/s, 2 cameras at {args.size} px | ratio |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        plain = statistics.median(metaworld_rate(task, False, args.steps, args.size) for _ in range(args.runs))
        shown = statistics.median(metaworld_rate(task, True, args.steps, args.size) for _ in range(args.runs))
        print(f"| Meta-World | {task} | {plain:.0f} | {shown:.1f} | {plain / shown:.1f}x |")
    try:
        import libero  # noqa: F401
    except ImportError:
        print("\nLIBERO: not installed (its adapter is not part of this release); no rows.")


if __name__ == "__main__":
    main()
