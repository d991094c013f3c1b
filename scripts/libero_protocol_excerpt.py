"""Write tests/fixtures/official_libero_main/: excerpts of the two official LIBERO evaluation clients.

The lines of examples/libero/main.py (official ACoT-VLA and openpi, at fixed commits) that fix an evaluation
episode: step limits, settle (no-op) steps and their action, replanning, the seed and where the env is seeded,
and which initial state an episode starts from. tests/sim/test_libero_protocol.py parses the numbers out of them
and compares them with src/acot/sim/libero_protocol.py. Each line keeps its line number in the file.

Reads the files with `git show` from a checkout or bare git dir of each repository (no network; the defaults are
this machine's mirrors). Usage: python scripts/libero_protocol_excerpt.py [--acot DIR] [--openpi DIR]
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "official_libero_main"
PATH = "examples/libero/main.py"
# name -> (repository, commit, default git dir, line ranges of main.py at that commit, 1-based and inclusive)
SOURCES = {
    "acot": ("AgibotTech/ACoT-VLA", "64eb9bdc6e50e3505cf9e65ea398e9783d72d747",
             "/work/.mirror/AgibotTech+ACoT-VLA/repo",
             [(18, 19), (34, 34), (44, 45), (51, 51), (64, 75), (88, 108), (122, 129), (216, 223)]),
    "openpi": ("Physical-Intelligence/openpi", "15a9616a00943ada6c20a0f158e3adb39df2ccac",
               "/work/.mirror/Physical-Intelligence+openpi/repo",
               [(17, 18), (29, 29), (37, 38), (45, 45), (60, 71), (77, 97), (104, 111), (189, 196)]),
}  # fmt: skip


def excerpt(name: str, git_dir: str) -> str:
    repo, commit, _, ranges = SOURCES[name]
    text = subprocess.run(["git", "-C", git_dir, "show", f"{commit}:{PATH}"], capture_output=True, text=True,
                          check=True).stdout.splitlines()  # fmt: skip
    lines = [f"# Excerpt of {repo} {PATH} at commit {commit}: the lines that fix a LIBERO evaluation episode.",
             "# Each line is 'NUMBER| text' with its line number in that file. Regenerate with",
             "# scripts/libero_protocol_excerpt.py; read by tests/sim/test_libero_protocol.py."]  # fmt: skip
    for first, last in ranges:
        lines.append("...")
        lines += [f"{n:4d}| {text[n - 1]}".rstrip() for n in range(first, last + 1)]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name, (_, _, default, _) in SOURCES.items():
        parser.add_argument(f"--{name}", default=default, help=f"{name} checkout or bare git dir")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for name in SOURCES:
        path = OUT / f"{name}_main.txt"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(excerpt(name, getattr(args, name)))
        tmp.replace(path)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
