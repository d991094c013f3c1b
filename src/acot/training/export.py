"""`acot export`: a training checkpoint as a self-contained policy folder.

    OUT/config.json        model config, the training run's config, and the input spec (cameras, keys, deltas)
    OUT/model.safetensors  the EMA weights (what the paper evaluates)
    OUT/norm_stats.json    the normalization the model was trained with
    OUT/tokenizer.json     the prompt tokenizer, when the run used a local one (the byte tokenizer needs none)

`acot serve OUT`, `acot eval OUT` and `CheckpointPolicy(OUT)` load it like a checkpoint. Written to a temporary
folder and renamed into place; an existing OUT is never overwritten.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from safetensors.torch import load_file, save_file

from acot.training.checkpoint import check_checkpoint, latest_checkpoint


def export_policy(checkpoint: str | Path, out: str | Path, weights: str = "ema") -> Path:
    src = Path(checkpoint)
    if src.is_dir() and not (src / "train_state.json").is_file():  # a run folder: its latest checkpoint
        src = latest_checkpoint(src) or src
    src = check_checkpoint(src)
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose a new folder")
    config = json.loads((src / "config.json").read_text())
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        tensors = load_file(src / f"{weights}.safetensors")
        save_file(tensors, tmp / "model.safetensors", metadata={"source": str(src), "weights": weights})
        tokenizer = config.get("inputs", {}).get("tokenizer", "")
        if tokenizer:
            file = Path(tokenizer) / "tokenizer.json" if Path(tokenizer).is_dir() else Path(tokenizer)
            if not file.is_file():
                raise FileNotFoundError(f"{file}: the run's tokenizer is gone; it cannot be exported")
            shutil.copy(file, tmp / "tokenizer.json")
        config["exported_from"] = {"checkpoint": str(src), "weights": weights}
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        shutil.copy(src / "norm_stats.json", tmp / "norm_stats.json")
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
