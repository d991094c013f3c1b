"""The LIBERO-Plus robustness dimensions as run-time perturbations of a MuJoCo scene.

Seven dimensions, each with graded levels 1-3 and a fixed seed (a perturbation is a pure function of
(dimension, level, seed, episode), so a table is reproducible):

    camera      viewpoint: the scene camera moved (level x 4 cm) and its field of view scaled (level x 8%)
    robot       initial state: the hand's start position shifted (level x 3 cm)
    language    the instruction paraphrased (1), reworded (2), or padded with a distracting clause (3)
    light       light colour and intensity changed, ambient light added
    background  table/floor/wall colours changed; textures removed from level 2
    noise       Gaussian sensor noise on every camera image (std 4 / 8 / 16 grey levels)
    layout      object and goal positions shifted (level x 3 cm), possibly beyond the training range

Each dimension changes only what it names: image-side ones leave the state and prompt alone, `robot` and
`layout` change the start state (and so the images), `language` only the prompt. Tests check this.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

DIMENSIONS = ("camera", "robot", "language", "light", "background", "noise", "layout")
LEVELS = (1, 2, 3)


@dataclass(frozen=True)
class Perturbation:
    dim: str
    level: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.dim not in DIMENSIONS:
            raise ValueError(f"perturbation {self.dim!r}: choose one of {', '.join(DIMENSIONS)}")
        if self.level not in LEVELS:
            raise ValueError(f"perturbation level {self.level}: choose 1, 2 or 3")

    @classmethod
    def parse(cls, spec: str, seed: int = 0) -> Perturbation:
        """ "camera" or "camera:3"."""
        dim, _, level = spec.partition(":")
        try:
            return cls(dim.strip(), int(level) if level else 2, seed)
        except ValueError as exc:
            raise ValueError(f"--perturb {spec!r}: {exc}") from None

    def rng(self, episode: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, DIMENSIONS.index(self.dim), self.level, episode])

    def __str__(self) -> str:
        return f"{self.dim}:{self.level}"


def unit(rng: np.random.Generator, n: int = 3) -> np.ndarray:
    v = rng.normal(size=n)
    return v / (np.linalg.norm(v) + 1e-9)


class SceneState:
    """Snapshot of the model fields the perturbations touch; `restore()` undoes every perturbation."""

    FIELDS = ("cam_pos", "cam_fovy", "light_diffuse", "light_ambient", "light_specular", "mat_rgba", "mat_texid",
              "geom_rgba")  # fmt: skip

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.saved = {f: getattr(model, f).copy() for f in self.FIELDS}
        self.headlight = (model.vis.headlight.ambient.copy(), model.vis.headlight.diffuse.copy())

    def restore(self) -> None:
        for f, v in self.saved.items():
            getattr(self.model, f)[:] = v
        self.model.vis.headlight.ambient[:], self.model.vis.headlight.diffuse[:] = self.headlight


def perturb_camera(model: mujoco.MjModel, cameras: list[str], level: int, rng: np.random.Generator) -> None:
    for name in cameras:
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        model.cam_pos[cid] += 0.04 * level * unit(rng)
        model.cam_fovy[cid] *= 1 + 0.08 * level * rng.choice([-1.0, 1.0])


def perturb_light(model: mujoco.MjModel, level: int, rng: np.random.Generator) -> None:
    tint = np.clip(1 + 0.25 * level * rng.uniform(-1, 1, size=3), 0.2, 2.0)
    scale = 1 + 0.3 * level * rng.choice([-0.8, 1.0])
    model.light_diffuse[:] = np.clip(model.light_diffuse * tint * scale, 0, 1)
    model.light_ambient[:] = np.clip(model.light_ambient + 0.1 * level * tint, 0, 1)
    model.vis.headlight.diffuse[:] = np.clip(model.vis.headlight.diffuse * tint * scale, 0, 1)


def perturb_background(model: mujoco.MjModel, materials: list[str], level: int, rng: np.random.Generator) -> None:
    for name in materials:
        mid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
        if mid < 0:
            continue
        colour = rng.uniform(0, 1, size=3)
        model.mat_rgba[mid, :3] = (1 - 0.3 * level) * model.mat_rgba[mid, :3] + 0.3 * level * colour
        if level >= 2:
            model.mat_texid[mid] = -1
            model.mat_rgba[mid, :3] = colour


def image_noise(image: np.ndarray, level: int, rng: np.random.Generator) -> np.ndarray:
    std = {1: 4.0, 2: 8.0, 3: 16.0}[level]
    return np.clip(image.astype(np.float32) + rng.normal(0, std, size=image.shape), 0, 255).astype(np.uint8)


def reword(prompt: str, paraphrases: list[str], level: int, rng: np.random.Generator) -> str:
    """Level 1-2: one of the task's held-out paraphrases; 3: a paraphrase plus a distracting clause."""
    if not paraphrases:
        paraphrases = [f"please {prompt}"]
    if level == 1:
        return paraphrases[0]
    text = paraphrases[int(rng.integers(len(paraphrases)))]
    if level == 3:
        text += rng.choice([", and ignore everything else on the table", ", while the lights in the room flicker",
                            " as carefully as you can, the objects around do not matter"])  # fmt: skip
    return text
