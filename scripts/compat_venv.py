"""`make test-compat`: the default suite and the LeRobot plugin tests beside LeRobot 0.6.1, on its versions.

Side venv: the first run creates one under ~/.cache/acot/compat-venv (override with --venv or $ACOT_COMPAT_VENV):
Python 3.12 (pyenv's 3.12.x, or --python), `pip install 'lerobot[training]==0.6.1'` (lerobot-train's extra; it
pulls torch 2.11 with CUDA wheels, ~5 GB, and runs on CPU), transformers 5.5.4 (the newest of LeRobot's
transformers range, what `lerobot[pi]` installs; --transformers 5.4.0 tests the lower bound), then acot-vla from
this checkout as users install it (a wheel, not editable: `pip install '.[dev,lerobot]'`) and
packaging/lerobot_policy_acot (LeRobot's plugin discovery finds the policy through that distribution's name).
acot-vla is reinstalled from the working tree on every run, so the venv always tests the current code.

    .venv/bin/python scripts/compat_venv.py [--venv DIR] [--python PY] [--transformers V] [--only setup|default|compat]

Then, in the side venv, from the repository root: `pytest` (the default suite, its markers as pyproject.toml
sets them) and `pytest -m compat tests/compat` (lerobot-train with --policy.type=acot on a dataset LeRobot
wrote, reload, and the action chunk against acot's CheckpointPolicy).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sidevenv  # noqa: E402  (side venv creation shared with the golden scripts)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VENV = sidevenv.default_venv("ACOT_COMPAT_VENV", "compat-venv")
LEROBOT = "0.6.1"
TRANSFORMERS = "5.5.4"
PLUGIN_DIST = ROOT / "packaging" / "lerobot_policy_acot"


def find_python312() -> str:
    """pyenv's newest 3.12.x, else python3.12 on PATH."""
    try:
        root = Path(sidevenv.run(["pyenv", "root"]))
    except (subprocess.CalledProcessError, FileNotFoundError):
        root = Path.home() / ".pyenv"
    found = sorted((root / "versions").glob("3.12.*/bin/python"))
    if found:
        return str(found[-1])
    try:
        return sidevenv.run(["python3.12", "-c", "import sys; print(sys.executable)"])
    except (subprocess.CalledProcessError, FileNotFoundError):
        raise SystemExit("no Python 3.12 found (LeRobot 0.6.1 needs >= 3.12): pass --python") from None


def setup(venv: Path, python: str | None, transformers: str) -> Path:
    """-> the side venv's python, with LeRobot, the transformers version and acot-vla from this tree."""
    check = (f"import lerobot, accelerate, transformers; assert lerobot.__version__ == {LEROBOT!r}; "
             f"assert transformers.__version__ == {transformers!r}, transformers.__version__")  # fmt: skip
    exe = sidevenv.ensure_venv(
        venv, check, [f"lerobot[training]=={LEROBOT}", f"transformers=={transformers}"], python or find_python312
    )
    pip = [str(exe), "-m", "pip", "install", "-q"]
    # acot-vla's own dependencies inside its declared ranges, beside LeRobot's pins (nothing of LeRobot's moves).
    sidevenv.run([*pip, f"{ROOT}[dev,lerobot]", str(PLUGIN_DIST), f"lerobot[training]=={LEROBOT}",
                  f"transformers=={transformers}"])  # fmt: skip
    sidevenv.run([*pip, "--no-deps", "--force-reinstall", str(ROOT), str(PLUGIN_DIST)])  # the current tree
    print(sidevenv.run([str(exe), "-c", "import sys, torch, transformers, numpy, lerobot; print('python', "
                        "sys.version.split()[0], 'torch', torch.__version__, 'transformers', transformers.__version__, "
                        "'numpy', numpy.__version__, 'lerobot', lerobot.__version__)"]))  # fmt: skip
    return exe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--venv", default=str(DEFAULT_VENV), help="side venv (created if missing)")
    parser.add_argument("--python", default=None, help="Python >= 3.12 to create the venv with")
    parser.add_argument("--transformers", default=TRANSFORMERS, help="transformers version for the venv")
    parser.add_argument(
        "--only",
        choices=("setup", "default", "compat"),
        default=None,
        help="only make/update the venv, or run one of the two suites",
    )
    parser.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = parser.parse_args()
    exe = setup(Path(args.venv).expanduser(), args.python, args.transformers)
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    runs = {"default": [], "compat": ["-m", "compat", "tests/compat"]}
    failed = []
    for name, extra in runs.items():
        if args.only and name != args.only:
            continue
        cmd = [str(exe), "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra, *args.pytest_args]
        print("+", " ".join(cmd), flush=True)
        if subprocess.run(cmd, cwd=ROOT, env=env).returncode:
            failed.append(name)
    if failed:
        raise SystemExit(f"failed in {args.venv}: {', '.join(failed)}")


if __name__ == "__main__":
    main()
