"""Checkpoints: one folder per step, written atomically, no pickle.

    step_000100/
      model.safetensors      weights                ema.safetensors     EMA weights (used for eval and export)
      optimizer.safetensors  AdamW moments          train_state.json    step, scheduler, optimizer groups, RNG
      config.json            model + train config   norm_stats.json     the normalization the model was trained with

A checkpoint is written into a hidden temporary folder and renamed into place, so a crash mid-write leaves no
folder that looks like a checkpoint; `latest_checkpoint` only ever sees complete ones.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from acot.checkpoints import check_checkpoint, list_checkpoints, recorded_seconds


def _state_tensors(module_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().cpu() for k, v in module_state.items()}


def _optimizer_to_files(sd: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer state dict (integer parameter ids) -> safetensors tensors + JSON scalars."""
    tensors, scalars = {}, {}
    for pid, state in sd["state"].items():
        for key, value in state.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{key}"] = value.detach().contiguous().cpu()
            else:
                scalars[f"{pid}.{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _optimizer_from_files(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    for name, value in meta["scalars"].items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(
    out_dir: str | Path,
    step: int,
    model: dict[str, torch.Tensor],
    ema: dict[str, torch.Tensor],
    optimizer: dict,
    scheduler: dict,
    config: dict,
    norm_stats: dict,
    keep: int | None = None,
    train_s: float | None = None,
) -> Path:
    """model / ema: full state dicts; optimizer / scheduler: their `state_dict()` (integer parameter ids);
    train_s: the wall-clock spent training up to STEP, over every session that trained it (None: not known)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / f"step_{step:06d}"
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp_step_{step:06d}_", dir=out_dir))
    try:
        save_file(_state_tensors(model), tmp / "model.safetensors")
        save_file(_state_tensors(ema), tmp / "ema.safetensors")
        opt_tensors, opt_meta = _optimizer_to_files(optimizer)
        rng = {"torch_cpu": torch.get_rng_state()}
        if torch.cuda.is_available():
            rng["torch_cuda"] = torch.cuda.get_rng_state()
        save_file({**opt_tensors, **{f"rng.{k}": v for k, v in rng.items()}}, tmp / "optimizer.safetensors")
        state = {"step": step, "scheduler": scheduler, "optimizer": opt_meta}
        if train_s is not None:
            state["train_s"] = float(train_s)
        (tmp / "train_state.json").write_text(json.dumps(state))
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        (tmp / "norm_stats.json").write_text(json.dumps(norm_stats, indent=2))
        for f in tmp.iterdir():  # make the files durable before the folder becomes visible
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if keep:
        for old in list_checkpoints(out_dir)[:-keep]:
            shutil.rmtree(old)
    return final


def load_training_state(path: str | Path) -> dict:
    """-> {"step", "model", "ema", "optimizer", "scheduler"} state dicts and "train_s" (the training wall-clock up to
    it, None when the checkpoint does not record it), and restores the RNG."""
    path = check_checkpoint(path)
    state = json.loads((path / "train_state.json").read_text())
    blob = load_file(path / "optimizer.safetensors")
    rng = {k[4:]: v for k, v in blob.items() if k.startswith("rng.")}
    optimizer = _optimizer_from_files({k: v for k, v in blob.items() if not k.startswith("rng.")}, state["optimizer"])
    torch.set_rng_state(rng["torch_cpu"])
    if "torch_cuda" in rng and torch.cuda.is_available():
        torch.cuda.set_rng_state(rng["torch_cuda"])
    return {
        "step": int(state["step"]),
        "model": load_file(path / "model.safetensors"),
        "ema": load_file(path / "ema.safetensors"),
        "optimizer": optimizer,
        "scheduler": state["scheduler"],
        "train_s": recorded_seconds(state, path),
    }
