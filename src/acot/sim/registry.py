"""The simulators `acot collect` / `acot eval` can drive, and their defaults; one place to add another.

An environment has the surface of MetaWorldEnv / LiberoEnv: reset(episode) -> frame, step(action) ->
(frame, success), expert_action(), elapsed, step_limit, task, instruction, prompt, cameras, camera_key(camera),
fps, features(), close().
"""

from __future__ import annotations

from dataclasses import dataclass

from acot.sim.perturb import Perturbation

SIMULATORS = ("metaworld", "libero")


@dataclass(frozen=True)
class SimDefaults:
    tasks: tuple[str, ...]  # evaluated by default
    expert_tasks: tuple[str, ...]  # collected by default (where the scripted experts succeed)
    cameras: tuple[str, ...]
    image_size: int
    robot_type: str


def defaults(sim: str) -> SimDefaults:
    if sim == "metaworld":
        from acot.sim import metaworld as mw

        return SimDefaults(mw.DEFAULT_TASKS, mw.DEFAULT_TASKS, mw.CAMERAS, 112, "sawyer")
    if sim == "libero":
        from acot.sim import libero

        return SimDefaults(("libero_spatial",), libero.EXPERT_TASKS, libero.CAMERAS, libero.IMAGE_SIZE, "panda")
    raise ValueError(f"simulator {sim!r}: choose one of {', '.join(SIMULATORS)}")


def resolve(sim: str, tasks: tuple[str, ...], cameras: tuple[str, ...], image_size: int,
            collecting: bool = False) -> tuple[tuple[str, ...], tuple[str, ...], int]:  # fmt: skip
    """A config's (tasks, cameras, image size) with empty / zero entries replaced by the simulator's defaults
    (the expert tasks when collecting) and suites expanded."""
    d = defaults(sim)
    tasks = expand_tasks(sim, tuple(tasks) or (d.expert_tasks if collecting else d.tasks))
    return tasks, tuple(cameras) or d.cameras, image_size or d.image_size


def expand_tasks(sim: str, tasks: tuple[str, ...]) -> tuple[str, ...]:
    """Suite names -> their tasks (LIBERO); validates names without building anything."""
    defaults(sim)
    if sim == "libero":
        from acot.sim.libero import expand_tasks as expand

        return expand(tasks)
    from acot.sim.metaworld import MT10

    for task in tasks:
        if not task.endswith("-v3"):
            raise ValueError(f"task {task!r}: Meta-World v3 task names end in -v3 (e.g. {MT10[0]})")
    return tuple(tasks)


def instruction(sim: str, task: str) -> str:
    """The training instruction of a task (the dataset's task string)."""
    if sim == "libero":
        from acot.sim.libero import instruction as libero_instruction

        return libero_instruction(task)
    defaults(sim)
    from acot.sim.metaworld import instructions

    return instructions(task)[0]


def make_env(sim: str, task: str, split: str, cameras: tuple[str, ...], image_size: int,
             perturbation: Perturbation | None = None, render: bool = True):  # fmt: skip
    if sim == "libero":
        from acot.sim.libero import LiberoEnv

        return LiberoEnv(task, split, cameras, image_size, perturbation, render)
    defaults(sim)
    from acot.sim.metaworld import MetaWorldEnv

    return MetaWorldEnv(task, split, cameras, image_size, perturbation, render)
