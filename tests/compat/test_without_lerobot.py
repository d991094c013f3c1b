"""In the default suite: acot never needs lerobot, and the plugin says how to get it when it is missing."""

import json
import subprocess
import sys

import pytest

from acot.training.from_lerobot import LeRobotCheckpointError, import_lerobot_policy

NO_LEROBOT = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "lerobot" or name.startswith("lerobot."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Block())
"""


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_LEROBOT + code], capture_output=True, text=True, timeout=120)


def test_acot_imports_without_lerobot():
    done = _python("import acot.cli, acot.policy, acot.training.from_lerobot; print(sorted(sys.modules))")
    assert done.returncode == 0, done.stderr
    assert not [m for m in eval(done.stdout) if m.split(".")[0] in ("lerobot", "lerobot_policy_acot")]


def test_the_plugin_names_the_extra_when_lerobot_is_missing():
    done = _python("import lerobot_policy_acot")
    assert done.returncode != 0
    assert "pip install 'acot-vla[lerobot]'" in done.stderr, done.stderr


def test_conversion_refuses_what_is_not_an_acot_lerobot_checkpoint(tmp_path):
    with pytest.raises(LeRobotCheckpointError, match="config.json: file not found: not a LeRobot"):
        import_lerobot_policy(tmp_path, tmp_path / "out")
    (tmp_path / "config.json").write_text(json.dumps({"type": "pi05"}))
    with pytest.raises(LeRobotCheckpointError, match="policy type 'pi05', not 'acot'"):
        import_lerobot_policy(tmp_path, tmp_path / "out")
    (tmp_path / "config.json").write_text("{")
    with pytest.raises(LeRobotCheckpointError, match="not valid JSON"):
        import_lerobot_policy(tmp_path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
