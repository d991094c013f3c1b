"""`acot collect`: scripted-expert demonstrations written as an ordinary LeRobot v3 dataset.

Each successful episode is first saved as its own .npz under OUT.parts/ (written to a temporary name, then
renamed), so an interrupted collection resumes where it stopped; the LeRobot dataset is assembled from the
parts at the end, in the layout the `lerobot` library writes (its tools can read, extend, edit and merge it).
Episode k of a task uses configuration k of the training split, so the data are a pure function of (tasks,
episodes).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from acot.sim import registry


@dataclass(frozen=True)
class CollectConfig:
    """Empty tasks / cameras and a zero image size mean the simulator's defaults."""

    out: str = "data/metaworld"
    tasks: tuple[str, ...] = ()
    episodes: int = 25  # successful demonstrations per task
    image_size: int = 0
    cameras: tuple[str, ...] = ()
    workers: int = 2  # 0 = in this process
    max_attempts: int = 3  # give up on a task after episodes x max_attempts attempts
    sim: str = "metaworld"
    split: str = "train"  # "heldout": configurations evaluation never uses (action errors); "eval": its own starts

    def __post_init__(self) -> None:
        if self.episodes <= 0 or self.workers < 0 or self.max_attempts <= 0:
            raise ValueError("episodes and max_attempts must be positive, workers >= 0")
        if self.split not in ("train", "eval", "heldout"):
            raise ValueError(f"split {self.split!r}: choose 'train', 'eval' or 'heldout'")
        resolved = registry.resolve(self.sim, self.tasks, self.cameras, self.image_size, collecting=True)
        for name, value in zip(("tasks", "cameras", "image_size"), resolved, strict=True):
            object.__setattr__(self, name, value)


_ENVS: dict = {}


def _env(task: str, cfg: CollectConfig):
    key = (cfg.sim, task, cfg.split, cfg.image_size, cfg.cameras)
    if key not in _ENVS:
        _ENVS[key] = registry.make_env(cfg.sim, task, cfg.split, cfg.cameras, cfg.image_size)
    return _ENVS[key]


def run_expert(env, episode: int) -> dict[str, np.ndarray] | None:
    """One scripted episode; -> its frames (the action column is what the expert did) or None on failure."""
    frame = env.reset(episode)
    steps: list[dict] = []
    success = False
    while env.elapsed < env.max_steps and not success:
        action = env.expert_action()
        steps.append({**{k: v for k, v in frame.items() if k != "prompt"}, "action": action})
        frame, success = env.step(action)
    if not success:
        return None
    return {k: np.stack([s[k] for s in steps]) for k in steps[0]}


def _part_path(parts: Path, task: str, episode: int) -> Path:
    return parts / task / f"episode_{episode:05d}.npz"


def _collect_one(job: tuple[CollectConfig, str, int, str]) -> tuple[str, int, bool]:
    cfg, task, episode, parts = job
    path = _part_path(Path(parts), task, episode)
    frames = run_expert(_env(task, cfg), episode)
    if frames is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, **frames)
        os.replace(tmp, path)
    return task, episode, frames is not None


def collect(cfg: CollectConfig, progress: bool = True) -> Path:
    from acot.data.writer import LeRobotWriter

    out = Path(cfg.out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; remove it or choose another --out")
    parts = out.with_name(out.name + ".parts")
    done = {t: sorted(int(p.stem.split("_")[1]) for p in (parts / t).glob("episode_*.npz")) for t in cfg.tasks}
    tried = {t: (max(done[t]) + 1 if done[t] else 0) for t in cfg.tasks}
    bar = tqdm(total=cfg.episodes * len(cfg.tasks), initial=sum(min(len(v), cfg.episodes) for v in done.values()),
               desc="collect", disable=not progress, dynamic_ncols=True)  # fmt: skip
    pool = mp.get_context("spawn").Pool(cfg.workers) if cfg.workers > 0 else None
    run = pool.imap_unordered if pool is not None else map
    try:
        while True:
            jobs = []
            for t in cfg.tasks:
                need = cfg.episodes - len(done[t])
                if need > 0 and tried[t] < cfg.episodes * cfg.max_attempts:
                    jobs += [(cfg, t, e, str(parts)) for e in range(tried[t], tried[t] + need)]
                    tried[t] += need
            if not jobs:
                break
            for task, episode, ok in run(_collect_one, jobs):
                if ok:
                    done[task].append(episode)
                    bar.update(1)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    bar.close()
    short = {t: len(v) for t, v in done.items() if len(v) < cfg.episodes}
    if short:
        raise RuntimeError(f"the scripted expert succeeded too rarely: {short} of {cfg.episodes} episodes")
    env = registry.make_env(cfg.sim, cfg.tasks[0], "train", cfg.cameras, cfg.image_size, render=False)
    fps, features = env.fps, env.features()
    env.close()
    # Episode by episode (one in memory at a time); an error leaves no dataset at `out`, the parts stay for a rerun.
    with LeRobotWriter(out, fps=fps, features=features, robot_type=registry.defaults(cfg.sim).robot_type) as writer:
        for task in cfg.tasks:
            prompt = registry.instruction(cfg.sim, task)  # LIBERO builds its suite for this: once per task
            for episode in sorted(done[task])[: cfg.episodes]:
                with np.load(_part_path(parts, task, episode), allow_pickle=False) as data:
                    writer.add_episode({k: data[k] for k in data.files}, task=prompt)
        writer.finalize()
    shutil.rmtree(parts)
    return out
