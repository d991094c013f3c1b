"""Evaluation wall time of a Meta-World checkpoint with every frame rendered against frames rendered when read.

    python benchmarks/eval_speed.py CHECKPOINT [--tasks reach-v3 drawer-close-v3 --episodes 3 --runs 3]

Episodes run in this process on one torch thread (as each evaluation worker runs them), first with eager frames
(every control step renders its cameras), then with the evaluation's lazy frames (acot.sim.frames: a frame renders
its cameras when the policy reads it, on the steps that request a chunk). Printed per mode: the median wall time
over --runs, the renders per episode and the ratio to eager; and whether both modes ran the same episodes (success,
length and action-jump sums, compared exactly).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def run(policy, cfg, lazy: bool) -> tuple[float, int, list]:
    from acot.eval.rollout import make_env, run_episode
    from acot.sim.metaworld import MetaWorldEnv

    renders = 0
    real = MetaWorldEnv.render

    def counted(self, camera):
        nonlocal renders
        renders += 1
        return real(self, camera)

    MetaWorldEnv.render = counted
    episodes, seconds = [], 0.0
    try:
        for task in cfg.tasks:
            env = make_env(cfg, task, lazy_images=lazy)
            start = time.perf_counter()
            for e in range(cfg.episodes):
                episodes.append(run_episode(env, policy, e, cfg, record=False))
            seconds += time.perf_counter() - start
            env.close()
    finally:
        MetaWorldEnv.render = real
    outcome = [(r["task"], r["episode"], r["success"], r["length"], r["jumps"]) for r in episodes]
    return seconds, renders, outcome


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("checkpoint")
    ap.add_argument("--tasks", nargs="*", default=["reach-v3", "drawer-close-v3"])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    from acot.eval.rollout import EvalConfig, make_policy

    torch.set_num_threads(1)
    cfg = EvalConfig(tasks=tuple(args.tasks), episodes=args.episodes, videos=0)
    policy = make_policy(args.checkpoint)
    rows, outcomes = {}, {}
    for lazy in (False, True):
        times = []
        for _ in range(args.runs):
            seconds, renders, outcomes[lazy] = run(policy, cfg, lazy)
            times.append(seconds)
        rows[lazy] = (statistics.median(times), renders / (len(cfg.tasks) * cfg.episodes))
    n = len(cfg.tasks) * cfg.episodes
    print(f"{n} episodes ({', '.join(cfg.tasks)}; configurations 0-{cfg.episodes - 1}), median of {args.runs} runs\n")
    print("| frames | wall s | renders / episode | vs eager |")
    print("|---|---|---|---|")
    for lazy, name in ((False, "eager (every step)"), (True, "lazy (when read)")):
        seconds, renders = rows[lazy]
        print(f"| {name} | {seconds:.1f} | {renders:.0f} | {rows[False][0] / seconds:.2f}x |")
    print(f"\nsame episodes (success, length, jump sums): {'yes' if outcomes[False] == outcomes[True] else 'NO'}")


if __name__ == "__main__":
    main()
