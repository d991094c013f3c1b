import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering
torch.set_num_threads(1)  # two shared cores: one thread per process is faster and steadier


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
