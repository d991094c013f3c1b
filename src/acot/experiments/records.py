"""Result records of the research grids: one small JSON file per trained cell, meant to be committed.

A cell's checkpoints and rollouts live under `runs/` and are lost with the machine; its record keeps what a report
is built from (each episode's outcome, the wall-clock, the held-out action errors, the robustness rates, and the
commit of the code that wrote the record) and what the numbers depend on (the preset, seed and recipe, the
training budget, the episode configurations, and content fingerprints of the fine-tuning data and of the base).
`acot grid` reads a matching record instead of training the cell again, so a report rebuilds from committed
records on a fresh clone and later seeds add to earlier ones.

A record made under other settings is an error, never silently replaced or reused. A fingerprint is checked
against the data or base on this machine when they are here; when they are not, every record of one report must
share it, so a report never mixes two bases or two datasets.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

from acot.files import read_json, write_json

VERSION = 1


class RecordError(ValueError):
    """A record that is unreadable, or made under other settings than the run that asks for it."""


def digest(paths: list[Path], root: Path) -> str:
    """sha256 over the relative names and bytes of PATHS (sorted) -> 16 hex digits."""
    h = hashlib.sha256()
    for path in sorted(paths):
        h.update(str(path.relative_to(root)).encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def data_fingerprint(root: Path) -> str:
    """What the demonstrations are: meta/info.json and every data parquet (states, actions, episode and task
    indices). Videos are left out: their encoder may write different bytes for the same rendered frames."""
    root = Path(root)
    files = [root / "meta" / "info.json", *(root / "data").rglob("*.parquet")]
    if not files[0].is_file() or len(files) == 1:
        raise RecordError(f"{root}: not a collected dataset (no meta/info.json or no data/**/*.parquet)")
    return digest(files, root)


def base_fingerprint(checkpoint: Path) -> str:
    """The weights --init-from takes from the base: a step folder's EMA weights, or an exported policy's
    model.safetensors (`acot export`, which holds those EMA weights). Hashed as tensors (sorted names, dtypes, shapes
    and values), not file bytes, so a base and its export share one fingerprint."""
    import torch
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from acot.checkpoints import CheckpointError, weights_file

    try:
        weights = weights_file(checkpoint, "ema")
        tensors = load_file(weights)
    except (CheckpointError, SafetensorError, OSError) as exc:
        raise RecordError(f"{checkpoint}: no base weights to fingerprint ({exc})") from None
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def code_version() -> str:
    """The git commit of this package's source ("+dirty" with uncommitted changes), or "" outside a checkout."""
    here = Path(__file__).resolve().parent
    try:
        run = [subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10)
               for args in (["rev-parse", "--short", "HEAD"], ["status", "--porcelain", "--", "."])]  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    if run[0].returncode != 0:
        return ""
    return run[0].stdout.strip() + ("+dirty" if run[1].stdout.strip() else "")


def record_path(folder: Path, cell_folder: str) -> Path:
    return Path(folder) / f"{cell_folder}.json"


def check_folders(records: Path, reports: str) -> None:
    """--records and --reports must be folders (or not exist yet), never files."""
    if records.exists() and not records.is_dir():
        raise RecordError(f"--records {records} is a file, not a folder of cell records")
    if reports and Path(reports).exists() and not Path(reports).is_dir():
        raise ValueError(f"--reports {reports} is a file, not a folder for the reports")


def read_record(path: Path) -> dict | None:
    """The record at PATH, None when there is none; a file that is not a record of this version is an error."""
    if not path.is_file():
        return None
    record = read_json(path, RecordError)
    if record.get("version") != VERSION or not isinstance(record.get("key"), dict):
        raise RecordError(f"{path}: not an acot cell record of version {VERSION} (move it away to rerun the cell)")
    outcomes = record.get("outcomes")
    if not isinstance(outcomes, list) or not all(isinstance(o, list) and len(o) == 3 for o in outcomes):
        raise RecordError(f"{path}: 'outcomes' must be a list of [task, episode, success]")
    return record


FINGERPRINTS = ("data", "base")


def check_key(path: Path, record: dict, key: dict) -> None:
    """Raise unless RECORD was made with KEY. A fingerprint that is None in KEY (its data or base is not on this
    machine) is not compared here; see `agreed_fingerprints`."""
    saved = record["key"]
    fields = sorted(set(saved) | set(key))
    differ = [k for k in fields if not (k in FINGERPRINTS and key.get(k) is None) and saved.get(k) != key.get(k)]
    if differ:
        detail = "; ".join(f"{k}: recorded {saved.get(k)!r}, now {key.get(k)!r}" for k in differ)
        raise RecordError(f"{path} was made under other settings ({detail}): move it away to rerun the cell, or "
                          "write this run's records to another folder (--records)")  # fmt: skip


def agreed_fingerprints(records: dict[str, dict]) -> dict[str, str | None]:
    """-> {"data": fp, "base": fp} shared by RECORDS (cell folder -> record); records of two datasets or two bases
    in one report are an error."""
    agreed: dict[str, str | None] = {}
    for name in FINGERPRINTS:
        seen = {r["key"].get(name) for r in records.values()} - {None}
        if len(seen) > 1:
            who = {fp: sorted(c for c, r in records.items() if r["key"].get(name) == fp) for fp in seen}
            raise RecordError(f"these records come from different {name} ({who}); one report needs one {name}")
        agreed[name] = next(iter(seen), None)
    return agreed


def write_record(path: Path, key: dict, result: dict) -> dict:
    """Write the record of a cell: KEY and the grid's RESULT ({"timing", "outcomes": {(task, episode): success},
    optional "action_errors" and "robustness"}) -> the record."""
    record = {"version": VERSION, "cell": path.stem, "recorded_by": code_version(), "key": key,
              "timing": result.get("timing", {}),
              "outcomes": [[t, int(e), bool(s)] for (t, e), s in sorted(result["outcomes"].items())]}  # fmt: skip
    for name in ("action_errors", "robustness"):
        if name in result:
            record[name] = result[name]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, json.loads(json.dumps(record, default=float)))
    return record


def record_result(record: dict) -> dict:
    """A record -> the grid's result dict (outcomes keyed by (task, episode))."""
    result = {"cell": record["cell"], "timing": record.get("timing", {}),
              "outcomes": {(t, int(e)): bool(s) for t, e, s in record["outcomes"]}}  # fmt: skip
    for name in ("action_errors", "robustness"):
        if name in record:
            result[name] = record[name]
    return result
