"""`acot action-errors`: a checkpoint's action error on dataset frames, with and without a correct reference.

Training teacher-forces the head with the ground-truth reference; a rollout guides it with the EAR's own
reference. Comparing the two errors on the same frames, noise and weights shows how much the head relies on
the reference being right (and so how much the EAR's mistakes cost), something success rates alone cannot:

    head            the head's chunk guided by the EAR's reference (what a rollout executes)
    head_true_ref   the head's chunk guided by the ground-truth reference (as in training)
    reference       the EAR's reference against the ground-truth reference
    reference_rms   with per_dim=True: that error's root mean square per action dim (a list), the noise scale of
                    the `noisy_truth` head reference (`acot_ref_noise`, HeadReferenceConfig.noise_std) that
                    matches this EAR

Mean squared error in the normalized action space (quantile normalization maps the data's 1-99% range onto
[-1, 1]), over valid steps and the dataset's action dims. pi0.5-style checkpoints report `head` only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from acot.data.dataset import ACoTDataset, DataConfig, collate
from acot.policy import CheckpointPolicy


def _squared_errors(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, dims: int) -> torch.Tensor:
    """-> squared errors "b t a" over the first `dims` dims, zero at invalid steps."""
    return (pred[..., :dims] - target[..., :dims]).square() * valid[..., None]


def _mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, dims: int) -> tuple[float, float]:
    """-> (sum of squared errors, count) over valid steps and the first `dims` dims."""
    return float(_squared_errors(pred, target, valid, dims).sum()), float(valid.sum()) * dims


def action_errors(checkpoint: str | Path, root: str | Path, frames: int = 256, batch_size: int = 32,
                  seed: int = 0, per_dim: bool = False) -> dict[str, float | list[float]]:  # fmt: skip
    policy = CheckpointPolicy(checkpoint)
    s, cfg, model = policy.spec, policy.cfg, policy.model
    data = DataConfig(root=str(root), cameras=s["cameras"], state_key=s["state_key"], action_key=s["action_key"],
                      delta_mask=tuple(s["delta_mask"]), use_state=s["use_state"], tokenizer=s["tokenizer"],
                      augment=False)  # fmt: skip
    ds = ACoTDataset(data, cfg, policy.normalizer, train=False)
    dims = int(s["action_dim"])
    if ds.actions.shape[-1] != dims:
        raise ValueError(f"{root}: {ds.actions.shape[-1]}-dim {s['action_key']!r}, but {checkpoint} was trained on "
                         f"{dims}-dim actions; pass a dataset of the same embodiment")  # fmt: skip
    rows = np.unique(np.linspace(0, len(ds) - 1, min(frames, len(ds))).astype(int))
    gen = torch.Generator().manual_seed(seed)
    sums: dict[str, list[float]] = {}
    dim_sums, dim_count = torch.zeros(dims, dtype=torch.float64), 0.0

    def add(name: str, value: tuple[float, float]) -> None:
        acc = sums.setdefault(name, [0.0, 0.0])
        acc[0], acc[1] = acc[0] + value[0], acc[1] + value[1]

    for start in range(0, len(rows), batch_size):
        obs, targets = collate([ds[int(r)] for r in rows[start : start + batch_size]])
        obs, b = obs.to(policy.device), obs.batch_size
        noise = torch.randn(b, cfg.head.horizon, cfg.action_dim, generator=gen)
        ref_noise = torch.randn(b, cfg.reference.horizon, cfg.action_dim, generator=gen)
        out = model.sample_actions(obs, noise=noise, ref_noise=ref_noise)
        add("head", _mse(out["actions"].cpu(), targets.actions, targets.actions_valid, dims))
        if out["coarse_actions"] is not None:
            errors = _squared_errors(out["coarse_actions"].cpu(), targets.reference, targets.reference_valid, dims)
            add("reference", (float(errors.sum()), float(targets.reference_valid.sum()) * dims))
            dim_sums += errors.sum(dim=(0, 1)).double()
            dim_count += float(targets.reference_valid.sum())
            forced = model.sample_actions(obs, noise=noise, ref_noise=ref_noise, reference=targets.reference)
            add("head_true_ref", _mse(forced["actions"].cpu(), targets.actions, targets.actions_valid, dims))
    result: dict[str, float | list[float]] = {k: total / max(count, 1.0) for k, (total, count) in sums.items()}
    if per_dim and dim_count:
        result["reference_rms"] = (dim_sums / dim_count).sqrt().tolist()
    result["frames"] = float(len(rows))
    return result
