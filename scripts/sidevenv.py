"""Shared by the scripts that run other people's code in a side venv (openpi_golden.py, official_acot_golden.py,
lerobot_golden.py, convert_jax_checkpoint.py): no side venv of its own; standard library only, since both sides
import it.

Each golden script runs twice, from one command line (`arguments`). The outer run, with the project's python,
makes the side venv (`ensure_venv`), takes the upstream's files from a bare git dir or a checkout (`extract`),
writes meta.json with what our side knows (`fixture_meta`), runs the script again with `--inner` in the side venv
(`run_inner`) and lists what was written (`report`). That inner run builds the other implementation, writes
golden.safetensors and adds its package versions to meta.json (`read_meta`, `write_meta`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tarfile
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path


def default_venv(variable: str, name: str) -> Path:
    """$variable if set, else ~/.cache/acot/<name>."""
    return Path(os.environ.get(variable, Path.home() / ".cache" / "acot" / name))


def run(cmd: Sequence[str], **kwargs) -> str:
    """Echo the command with a leading "+", run it -> its stdout, stripped (a non-zero exit raises)."""
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.run(cmd, check=True, text=True, stdout=subprocess.PIPE, **kwargs).stdout.strip()


# ------------------------------------------------------------------------------------------------ the side venv
def ensure_venv(venv: Path, check: str, install: Sequence[str], python: str | Callable[[], str] = "python3.11") -> Path:
    """-> the side venv's python. The venv is made with `python` if it does not exist (a callable is asked only
    then), and `pip install -q *install` runs in it when the Python snippet `check` fails there."""
    exe = venv / "bin" / "python"
    if not exe.exists():
        venv.parent.mkdir(parents=True, exist_ok=True)
        run([python() if callable(python) else python, "-m", "venv", str(venv)])
    try:
        run([str(exe), "-c", check])
    except subprocess.CalledProcessError:
        run([str(exe), "-m", "pip", "install", "-q", *install])
    return exe


def is_bare_git(path: Path) -> bool:
    return (path / "HEAD").is_file() and (path / "objects").is_dir() and not (path / "src").exists()


def extract(
    source: Path, dest_root: Path, name: str, paths: Sequence[str], *, option: str, needed: Sequence[str] = ()
) -> tuple[Path, str]:
    """`paths` (files or folders) of an upstream repo -> (dest_root/<name>-<commit[:12]> holding them, commit).

    `needed`: the files that must be there (default: `paths`, all files). From a bare git dir they come with `git
    archive` of HEAD, once per commit (again only if a needed file is missing). From a checkout (which must hold
    every needed file; `option` names the command-line flag in the error) they are copied afresh; the commit is
    HEAD's, with "-dirty" when `git status` shows changes under `paths`, or "unknown" where git cannot tell."""
    needed = needed or paths
    if is_bare_git(source):
        commit = run(["git", "--git-dir", str(source), "rev-parse", "HEAD"])
        dest = dest_root / f"{name}-{commit[:12]}"
        if not all((dest / f).is_file() for f in needed):
            with tempfile.TemporaryDirectory() as tmp:
                archive = Path(tmp) / f"{name}.tar"
                run(["git", "--git-dir", str(source), "archive", "-o", str(archive), commit, *paths])
                with tarfile.open(archive) as tar:
                    tar.extractall(dest, filter="data")
        return dest, commit
    missing = [f for f in needed if not (source / f).is_file()]
    if missing:
        raise SystemExit(f"{option} {source}: neither a bare git dir nor a checkout with {missing}")
    try:
        commit = run(["git", "-C", str(source), "rev-parse", "HEAD"])
        if run(["git", "-C", str(source), "status", "--porcelain", "--", *paths]):
            commit += "-dirty"
    except (subprocess.CalledProcessError, FileNotFoundError):
        commit = "unknown"
    dest = dest_root / f"{name}-{commit[:12]}"
    shutil.rmtree(dest, ignore_errors=True)
    for path in paths:
        if (source / path).is_dir():
            shutil.copytree(source / path, dest / path)
        else:
            (dest / path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source / path, dest / path)
    return dest, commit


# ------------------------------------------------------------------------------------------------ outer / inner
def arguments(doc: str, venv: Path, out: Path) -> argparse.ArgumentParser:
    """A golden script's command line, described by its docstring's first line: --venv, --out and the hidden
    --inner (the run inside the side venv); the script adds its own options."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--venv", default=str(venv), help="side venv (created if missing)")
    parser.add_argument("--out", default=str(out), help="fixture folder")
    parser.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    return parser


def fixture_meta(what: str, cfg, preset: str, overrides: dict, **more) -> dict:
    """meta.json as the outer run knows it: what made the fixture, our ModelConfig dict, the fields that replace
    make_config(preset, "tiny")'s (nested configs as their field dicts), then `more` in the order given."""
    as_json = {k: v.__dict__ if hasattr(v, "__dict__") else v for k, v in overrides.items()}
    return {"what": what, "config": cfg.to_dict(), f"overrides_of_make_config_{preset}_tiny": as_json, **more}


def read_meta(out: Path) -> dict:
    return json.loads((out / "meta.json").read_text())


def write_meta(out: Path, meta: dict) -> None:
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")


def run_inner(python: Path, script: str, out: Path, meta: dict, env: dict, *args: str) -> None:
    """Write meta.json into `out` (made if missing), then `script --inner --out out *args` with the side venv's
    python and environment `env`."""
    out.mkdir(parents=True, exist_ok=True)
    write_meta(out, meta)
    subprocess.run([str(python), script, "--inner", "--out", str(out), *args], check=True, env=env)


def report(out: Path, start: float) -> None:
    """Print the fixture's files and sizes, and the seconds since `start` (a time.perf_counter())."""
    sizes = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    print(f"wrote {out}: {sizes} ({sum(sizes.values()) / 1e6:.2f} MB) in {time.perf_counter() - start:.1f} s")
