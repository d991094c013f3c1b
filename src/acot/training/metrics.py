"""Where training metrics go: metrics.jsonl (always), TensorBoard event files, and W&B in offline mode."""

from __future__ import annotations

import json
import os
from pathlib import Path


class MetricsLogger:
    """log(row) with row["step"] and scalar values; writes from rank 0 only (the caller decides)."""

    def __init__(self, out_dir: Path, tensorboard: bool = True, wandb: bool = False, config: dict | None = None):
        self.jsonl = (out_dir / "metrics.jsonl").open("a")
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(log_dir=str(out_dir / "tensorboard"))
        self.wandb = None
        if wandb:
            try:
                import wandb as wandb_lib
            except ImportError:
                raise ImportError("--wandb needs the wandb package: pip install wandb") from None
            # Offline: runs are written under out_dir/wandb and can be uploaded later with `wandb sync`.
            os.environ.setdefault("WANDB_MODE", "offline")
            self.wandb = wandb_lib.init(dir=str(out_dir), project="acot-vla", config=config, resume="allow")

    def log(self, row: dict) -> None:
        step = int(row["step"])
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()
        scalars = {k: float(v) for k, v in row.items() if k != "step"}
        if self.tb is not None:
            for key, value in scalars.items():
                self.tb.add_scalar(f"train/{key}", value, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log({f"train/{k}": v for k, v in scalars.items()}, step=step)

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
