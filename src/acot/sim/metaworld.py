"""Meta-World v3 as a language-conditioned, two-camera benchmark (the project's default, no downloads).

A frame has a flipped corner camera and the gripper camera (uint8 "h w 3"), the 4-dim proprio state (hand xyz,
gripper opening) and the instruction; actions are Meta-World's 4-dim (hand delta xyz, gripper) in [-1, 1].
Each task has 50 fixed configurations (object and goal positions) per benchmark seed: demonstrations use the
configurations of seed 0, evaluation those of seed 1, so evaluation episodes are unseen configurations, and
the held-out split those of seed 2, for measurements on dataset frames that must not touch evaluation.

Rendering goes through one `mujoco.Renderer` with shadows, multisampling and reflections off: 5-10x faster in
software rendering (measured in ENVIRONMENT.md) and the images keep everything the policy needs.
"""

from __future__ import annotations

import atexit
import functools
import weakref

import mujoco
import numpy as np

from acot.sim.frames import LazyFrame
from acot.sim.perturb import (
    Perturbation,
    SceneState,
    image_noise,
    perturb_background,
    perturb_camera,
    perturb_light,
    reword,
    unit,
)

MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")  # fmt: skip
# The quickstart's subset: one precise-target task and two articulated-object tasks, 2 cores, well under an hour.
DEFAULT_TASKS = ("reach-v3", "drawer-close-v3", "button-press-topdown-v3")

# Training instruction, then held-out paraphrases (used only by the language perturbation).
INSTRUCTIONS: dict[str, list[str]] = {
    "reach-v3": ["reach the goal position", "move the gripper to the target point", "touch the goal spot"],
    "push-v3": ["push the puck to the goal", "slide the puck onto the target", "shove the disc to the goal"],
    "pick-place-v3": ["pick up the puck and place it at the goal", "grab the puck and put it on the target",
                      "lift the disc and set it down at the goal"],
    "door-open-v3": ["open the door", "pull the door open", "swing the door open by its handle"],
    "drawer-open-v3": ["open the drawer", "pull the drawer out", "slide the drawer open"],
    "drawer-close-v3": ["close the drawer", "push the drawer shut", "slide the drawer closed"],
    "button-press-topdown-v3": ["press the button from the top", "push the button down", "press down on the button"],
    "peg-insert-side-v3": ["insert the peg into the hole from the side", "slide the peg into the hole",
                           "push the peg sideways into the slot"],
    "window-open-v3": ["open the window", "slide the window open", "push the window pane open"],
    "window-close-v3": ["close the window", "slide the window shut", "push the window pane closed"],
}  # fmt: skip
# Scripted experts whose class name does not follow the task name.
_POLICY_NAMES = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}
CAMERAS = ("corner2", "gripperPOV")
FLIPPED = ("corner", "corner2", "corner3", "corner4")  # these render upside down: rotated by 180 degrees
BACKGROUND = ["basic_floor", "table_wood", "table_col", "wall_metal"]
# Benchmark seeds of the splits: demonstrations, evaluation, and held-out configurations that evaluation never
# uses (for what is measured on dataset frames: action errors, noise scales).
SPLIT_SEEDS = {"train": 0, "eval": 1, "heldout": 2}
FPS = 80  # frame_skip 5 x timestep 2.5 ms


def instructions(task: str) -> list[str]:
    return INSTRUCTIONS.get(task) or [task.removesuffix("-v3").replace("-", " ")]


def camera_key(camera: str) -> str:
    return f"observation.images.{camera}"


def expert_for(task: str):
    import metaworld.policies as policies

    name = _POLICY_NAMES.get(task) or "Sawyer" + "".join(w.capitalize() for w in task[:-3].split("-")) + "V3Policy"
    if not hasattr(policies, name):
        raise ValueError(f"Meta-World has no scripted expert {name} for task {task!r}")
    return getattr(policies, name)()


def shift_layout(vec, low, high, level: int, rng: np.random.Generator, tries: int = 50) -> np.ndarray:
    """Object and goal positions (Meta-World's rand vec) shifted by 3 cm x level, possibly beyond the training
    range by up to half its width (never into the robot or off the table).

    Meta-World's resets loop `while |vec[:2] - vec[-3:-1]| < d` (d up to 0.25 m) on a frozen vector: a shift that
    brings object and goal closer than that would hang forever, so such draws are redrawn (deterministically);
    after `tries` failures the layout stays unshifted."""
    vec = np.asarray(vec, dtype=np.float64)
    span = high - low
    floor = min(float(np.linalg.norm(vec[:2] - vec[-3:-1])), 0.26) if len(vec) >= 5 else 0.0
    for _ in range(tries):
        shift = 0.03 * level * np.concatenate([unit(rng) for _ in range(int(np.ceil(len(vec) / 3)))])
        out = np.clip(vec + shift[: len(vec)], low - 0.5 * span, high + 0.5 * span)
        if len(vec) < 5 or np.linalg.norm(out[:2] - out[-3:-1]) >= floor:
            return out
    return vec


def _configs(task: str, seed: int) -> list:
    import metaworld

    return metaworld.MT1(task, seed=seed).train_tasks


_OPEN_RENDERERS: weakref.WeakSet[mujoco.Renderer] = weakref.WeakSet()
_EXIT_HOOK = False


def _close_open_renderers() -> None:
    for renderer in list(_OPEN_RENDERERS):
        renderer.close()


def open_renderer(model: mujoco.MjModel, size: int) -> mujoco.Renderer:
    """A renderer that is closed at interpreter exit if its env was not. MuJoCo's EGL backend terminates its display
    in an atexit handler registered when the first context is made; atexit runs handlers last-registered first, so
    closing here (registered after that) frees every context while the display still exists, instead of the
    renderers' __del__ printing EGLError tracebacks after it is gone."""
    global _EXIT_HOOK
    renderer = mujoco.Renderer(model, size, size)
    _OPEN_RENDERERS.add(renderer)
    if not _EXIT_HOOK:
        atexit.register(_close_open_renderers)
        _EXIT_HOOK = True
    return renderer


class MetaWorldEnv:
    """One Meta-World task. reset(episode) picks configuration `episode % 50` of the split's benchmark seed."""

    state_dim = action_dim = 4
    step_limit = 200  # evaluation episodes: Meta-World allows 500, its experts need at most ~100 on MT10

    def __init__(
        self,
        task: str,
        split: str = "train",
        cameras: tuple[str, ...] = CAMERAS,
        image_size: int = 112,
        perturbation: Perturbation | None = None,
        render: bool = True,
        max_steps: int | None = None,
        lazy_images: bool = False,
    ):
        """lazy_images: frames render their images when first read (sim.frames.LazyFrame), except under the image
        noise perturbation, whose noise stream is drawn per rendered frame."""
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        if task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"unknown Meta-World task {task!r}; MT10 is {', '.join(MT10)}")
        if split not in SPLIT_SEEDS:
            raise ValueError(f"split {split!r}: choose one of {', '.join(SPLIT_SEEDS)}")
        self.task, self.cameras, self.size, self.render_images = task, tuple(cameras), image_size, render
        self.lazy_images, self._stamp = lazy_images, 0
        self.perturbation = perturbation
        self.env = ALL_V3_ENVIRONMENTS[task]()
        self.configs = _configs(task, SPLIT_SEEDS[split])
        self.max_steps = max_steps or self.env.max_path_length
        self.expert = expert_for(task)
        model = self.env.model
        missing = [c for c in self.cameras if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if missing:
            raise ValueError(f"Meta-World has no camera {missing}")
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = 0
        self.scene = SceneState(model)
        self._hand_init = np.array(self.env.hand_init_pos, dtype=np.float64)
        self.renderer = open_renderer(model, image_size) if render else None
        self.instruction = self.prompt = instructions(task)[0]
        self._obs = None
        self._episode = 0

    @property
    def fps(self) -> int:
        return FPS

    @staticmethod
    def camera_key(camera: str) -> str:
        return camera_key(camera)

    def features(self) -> dict[str, dict]:
        """LeRobot v3 feature spec of the frames this env produces."""
        s = self.size
        image = {"dtype": "video", "shape": [s, s, 3], "names": ["height", "width", "channels"]}
        return {
            **{camera_key(c): dict(image) for c in self.cameras},
            "observation.state": {"dtype": "float32", "shape": [4], "names": ["hand_x", "hand_y", "hand_z", "grip"]},
            "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]},
        }

    # ------------------------------------------------------------------------------------------- episodes
    def reset(self, episode: int) -> dict:
        self._episode = episode
        p = self.perturbation
        self.scene.restore()
        self.env.hand_init_pos = self._hand_init.copy()
        self.env.set_task(self.configs[episode % len(self.configs)])
        rng = p.rng(episode) if p else None
        if p and p.dim == "robot":
            self.env.hand_init_pos = self._hand_init + 0.03 * p.level * unit(rng)
        if p and p.dim == "layout":
            space = self.env._random_reset_space
            self.env._last_rand_vec = shift_layout(self.env._last_rand_vec, space.low, space.high, p.level, rng)
        if p and p.dim == "camera":
            perturb_camera(self.env.model, [c for c in self.cameras if c != "gripperPOV"], p.level, rng)
        if p and p.dim == "light":
            perturb_light(self.env.model, p.level, rng)
        if p and p.dim == "background":
            perturb_background(self.env.model, BACKGROUND, p.level, rng)
        self.prompt = instructions(self.task)[0]
        if p and p.dim == "language":
            self.prompt = reword(self.prompt, instructions(self.task)[1:], p.level, rng)
        self._noise_rng = rng if p and p.dim == "noise" else None
        self._obs, _ = self.env.reset()
        self._stamp += 1
        return self.frame()

    def step(self, action: np.ndarray) -> tuple[dict, bool]:
        """-> (frame, success). Actions outside [-1, 1] are clipped, as Meta-World does."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (4,) or not np.isfinite(action).all():
            raise ValueError(f"Meta-World actions are 4 finite numbers, got {action}")
        self._obs, _, _, _, info = self.env.step(np.clip(action, -1, 1).astype(np.float32))
        self._stamp += 1
        return self.frame(), bool(info["success"])

    @staticmethod
    def hold_action(last: np.ndarray | None) -> np.ndarray:
        """The action that holds the arm still: a zero xyz delta (Meta-World moves the hand's mocap target by the
        delta, so the target stays where it is) with the gripper command kept: the last executed action's, clipped
        to [-1, 1] as the env clips it; before any action, -1 (open: the command under which reset settles the
        fingers)."""
        grip = -1.0 if last is None else float(np.clip(np.asarray(last, dtype=np.float64).reshape(-1)[3], -1, 1))
        return np.array([0.0, 0.0, 0.0, grip], dtype=np.float32)

    def expert_action(self) -> np.ndarray:
        return np.clip(self.expert.get_action(self._obs), -1, 1).astype(np.float32)

    @property
    def elapsed(self) -> int:
        return int(self.env.curr_path_length)

    # ------------------------------------------------------------------------------------------- frames
    def render(self, camera: str) -> np.ndarray:
        r = self.renderer
        r.update_scene(self.env.data, camera=camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        image = r.render()
        if camera in FLIPPED:
            image = image[::-1, ::-1]
        if self._noise_rng is not None:
            image = image_noise(image, self.perturbation.level, self._noise_rng)
        return np.ascontiguousarray(image)

    def frame(self) -> dict | LazyFrame:
        values = {"observation.state": self._obs[:4].astype(np.float32), "prompt": self.prompt}
        if not self.render_images:
            return values
        if self.lazy_images and self._noise_rng is None:
            images = {camera_key(c): functools.partial(self.render, c) for c in self.cameras}
            return LazyFrame(values, images, lambda: self._stamp)
        return {**{camera_key(c): self.render(c) for c in self.cameras}, **values}

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()
