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
