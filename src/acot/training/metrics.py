"""Where training metrics go: metrics.jsonl (always), TensorBoard event files, and W&B in offline mode."""

from __future__ import annotations

import json
import os
from pathlib import Path


def keep_rows_through(path: Path, step: int) -> None:
    """Cut metrics.jsonl back to the rows of steps up to STEP, where a run resumes: the rows after it are an
    interrupted session's, past its last checkpoint, and the resumed run logs those steps again. A torn last line
    (a kill mid-write) goes with them. The file is replaced atomically, and only when something is cut."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            break
        if not isinstance(row, dict) or not isinstance(row.get("step"), int) or row["step"] > step:
            break
        kept.append(line if line.endswith("\n") else line + "\n")
    if kept != lines:
        tmp = path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(kept))
        os.replace(tmp, path)


class MetricsLogger:
    """log(row) with row["step"] and scalar values; writes from rank 0 only (the caller decides). START is the
    step the run begins at (a resumed run's checkpoint): rows and TensorBoard events of later steps, left by an
    interrupted session, are dropped, so each step is logged once."""

    def __init__(
        self, out_dir: Path, tensorboard: bool = True, wandb: bool = False, config: dict | None = None, start: int = 0
    ):
        keep_rows_through(out_dir / "metrics.jsonl", start)
        self.jsonl = (out_dir / "metrics.jsonl").open("a")
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: TensorBoard hides the earlier files' events from this step on.
            self.tb = SummaryWriter(log_dir=str(out_dir / "tensorboard"), purge_step=start + 1)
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
