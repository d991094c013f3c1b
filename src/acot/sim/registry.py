"""The simulators `acot collect` / `acot eval` can drive, and their defaults; one place to add another.

An environment has the surface of MetaWorldEnv / LiberoEnv: reset(episode) -> frame, step(action) ->
(frame, success), expert_action(), elapsed, step_limit, task, instruction, prompt, cameras, camera_key(camera),
fps, features(), close().
"""

from __future__ import annotations

from dataclasses import dataclass

from acot.sim.perturb import Perturbation

SIMULATORS = ("metaworld", "libero")
METAWORLD_REPLAN = 5  # actions executed from each chunk in a Meta-World evaluation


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


def check_protocol(sim: str, protocol: str) -> tuple[str, int]:
    """An evaluation protocol's name ("" = the simulator's default) -> (its name, its replan steps). Meta-World has
    one protocol, named ""."""
    if sim == "libero":
        from acot.sim.libero_protocol import get_protocol

        p = get_protocol(protocol)
        return p.name, p.replan_steps
    defaults(sim)
    if protocol:
        raise ValueError(f"protocol {protocol!r}: evaluation protocols are LIBERO's (acot, openpi); {sim} has one")
    return "", METAWORLD_REPLAN


def protocol_record(sim: str, protocol: str, tasks: tuple[str, ...], max_steps: int = 0, replan: int = 0) -> dict:
    """What a report keeps of the episode protocol: its name, step limits, settle steps, replanning, seeding.
    MAX_STEPS and REPLAN are a run's overrides (0: the protocol's)."""
    name, default_replan = check_protocol(sim, protocol)
    if sim == "libero":
        from acot.sim.libero_protocol import SUITE_TASKS, get_protocol

        suites = [s for s in SUITE_TASKS if any(t.split("/")[0] == s for t in tasks)]
        return get_protocol(name).record(suites, max_steps, replan)
    from acot.sim.metaworld import SPLIT_SEEDS, MetaWorldEnv

    return {"name": sim, "step_limits": {"every task": MetaWorldEnv.step_limit}, "max_steps_override": max_steps,
            "steps_run": {"every task": max_steps or MetaWorldEnv.step_limit}, "settle_steps": 0,
            "replan_steps": replan or default_replan, "protocol_replan_steps": default_replan,
            "replan_source": "protocol" if not replan or replan == default_replan else "override",
            "env_seed": f"none, episode k is configuration k % 50 of MT1 benchmark seed {SPLIT_SEEDS['eval']}",
            "initial_states": "MT1's evaluation configurations, unseen in training"}  # fmt: skip


def make_env(sim: str, task: str, split: str, cameras: tuple[str, ...], image_size: int,
             perturbation: Perturbation | None = None, render: bool = True, protocol: str = "",
             max_steps: int = 0, lazy_images: bool = False):  # fmt: skip
    """PROTOCOL and MAX_STEPS (an override of its step limit) apply to LIBERO; Meta-World has one protocol and its
    rollout caps episodes itself. LAZY_IMAGES: Meta-World frames render their images when first read
    (sim.frames); LIBERO's images come from its simulator's own step, rendered there."""
    if sim == "libero":
        from acot.sim.libero import LiberoEnv

        return LiberoEnv(task, split, cameras, image_size, perturbation, render, max_steps or None, protocol)
    defaults(sim)
    from acot.sim.metaworld import MetaWorldEnv

    return MetaWorldEnv(task, split, cameras, image_size, perturbation, render, lazy_images=lazy_images)
