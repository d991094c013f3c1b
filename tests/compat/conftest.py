"""tests/compat: the LeRobot plugin needs lerobot, which only the side venv of `make test-compat` has (Python 3.12,
scripts/compat_venv.py). Elsewhere its test modules are not even collected; test_without_lerobot.py runs everywhere."""

import importlib.util

if importlib.util.find_spec("lerobot") is None:
    collect_ignore_glob = ["test_lerobot_*.py"]
