"""Simulator adapters (Meta-World by default, LIBERO optional), expert demonstrations and perturbations."""

import os

# Headless rendering: MuJoCo picks its GL backend when it is first imported, and every module here imports it
# (perturb.py at the top), so the default is set before any of them loads. A user's own MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")
