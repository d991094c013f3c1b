"""Small LeRobot v3 datasets written by the tests themselves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from acot.data.writer import LeRobotWriter


def write_dataset(
    root: Path, episodes: int = 4, length: int = 24, size: int = 32, video: bool = True, seed: int = 0
) -> Path:
    rng = np.random.default_rng(seed)
    features = {
        "observation.images.front": {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "c"]},
        "observation.images.wrist": {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "c"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": None},
        "action": {"dtype": "float32", "shape": [4], "names": None},
    }
    writer = LeRobotWriter(root, fps=10, features=features, video=video)
    for e in range(episodes):
        t = np.arange(length)
        goal = rng.uniform(-1, 1, size=3)
        state = np.zeros((length, 4))
        state[:, :3] = goal[None] * (1 - np.exp(-t / 8))[:, None]
        state[:, 3] = (t > length // 2).astype(float)
        action = np.concatenate([state[1:], state[-1:]], axis=0) + rng.normal(0, 0.01, size=(length, 4))
        front = np.zeros((length, size, size, 3), dtype=np.uint8)
        front[..., 0] = np.uint8(127 + 120 * goal[0])
        front[..., 1] = np.uint8(127 + 120 * goal[1])
        wrist = np.repeat((t * 10 % 255).astype(np.uint8)[:, None, None, None], size, 1).repeat(size, 2).repeat(3, 3)
        writer.add_episode(
            {
                "observation.images.front": front,
                "observation.images.wrist": wrist,
                "observation.state": state,
                "action": action,
            },
            task=f"reach goal {e % 2}",
        )
    return writer.finalize()


def write_keyed_dataset(
    root: Path,
    lengths: tuple[int, ...] = (6, 9),
    cameras: tuple[str, ...] = ("observation.images.front", "observation.images.wrist"),
    state_key: str = "observation.state",
    action_key: str = "action",
    dims: tuple[int, int] = (4, 4),
    task: str = "pick",
    seed: int = 0,
) -> tuple[Path, dict[str, np.ndarray]]:
    """A small image (PNG) dataset under the given feature names -> (root, the float32 arrays written: "state",
    "action" of all frames in order, "lengths"). Camera i is filled with the value 40 * (i + 1). The reader needs an
    "action" column: under another ACTION_KEY, "action" holds zeros of the same size."""
    rng = np.random.default_rng(seed)
    features = {cam: {"dtype": "image", "shape": [16, 16, 3], "names": ["height", "width", "c"]} for cam in cameras}
    features[state_key] = {"dtype": "float32", "shape": [dims[0]], "names": None}
    features[action_key] = {"dtype": "float32", "shape": [dims[1]], "names": None}
    features["action"] = features[action_key]
    writer = LeRobotWriter(root, fps=10, features=features, video=False)
    states, actions = [], []
    for n in lengths:
        state = (rng.normal(size=(n, dims[0])) * (1 + seed) + seed).astype(np.float32)
        action = (rng.normal(size=(n, dims[1])) * 2 - seed).astype(np.float32)
        images = {cam: np.full((n, 16, 16, 3), 40 * (i + 1), dtype=np.uint8) for i, cam in enumerate(cameras)}
        frames = {**images, state_key: state, "action": np.zeros_like(action), action_key: action}
        writer.add_episode(frames, task=task)
        states.append(state)
        actions.append(action)
    writer.finalize()
    return root, {"state": np.concatenate(states), "action": np.concatenate(actions), "lengths": np.array(lengths)}
