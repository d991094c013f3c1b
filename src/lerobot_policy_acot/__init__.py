"""LeRobot policy plugin for ACoT-VLA: `--policy.type=acot` in lerobot-train / lerobot-eval.

Installed with `pip install 'acot-vla[lerobot]'`. LeRobot imports it through `--policy.discover_packages_path=
lerobot_policy_acot` (or, when a distribution named lerobot_policy_* is installed, by itself): importing it
registers the config type "acot"; LeRobot then finds `ACoTPolicy` in modeling_acot and
`make_acot_pre_post_processors` in processor_acot by their names. `import acot` never needs lerobot.
"""

try:
    import lerobot  # noqa: F401
except ImportError as exc:
    raise ImportError("lerobot_policy_acot needs lerobot: pip install 'acot-vla[lerobot]' (Python >= 3.12)") from exc

from .configuration_acot import ACoTConfig
from .modeling_acot import ACoTPolicy
from .processor_acot import make_acot_pre_post_processors

__all__ = ["ACoTConfig", "ACoTPolicy", "make_acot_pre_post_processors"]
