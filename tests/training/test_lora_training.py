"""LoRA fine-tuning through `acot train --lora`: what trains, what AdamW holds, and an exact resume after the
training process is killed with SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from acot.cli import main
from acot.models.lora import is_lora_factor
from tests.data.helpers import write_dataset

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=3, length=20)
    main(["stats", "--root", str(root)])
    return root


def _args(dataset, out, steps=6) -> list[str]:
    return ["train", "tiny", "--model", "acot", "--lora", "llm,experts", "--lora-rank", "4", "--data.root",
            str(dataset), "--out-dir", str(out), "--steps", str(steps), "--batch-size", "4", "--save-every", "1",
            "--keep-checkpoints", "0", "--log-every", "1", "--decay-steps", str(steps), "--warmup-steps", "1",
            "--peak-lr", "1e-3", "--device", "cpu", "--no-tensorboard"]  # fmt: skip


def _losses(run: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def test_lora_trains_its_factors_and_resumes_exactly_after_sigkill(dataset, tmp_path):
    main(_args(dataset, tmp_path / "full"))
    config = json.loads((tmp_path / "full/step_000006/config.json").read_text())
    assert config["model"]["lora_llm"]["rank"] == 4 and config["model"]["lora_experts"]["rank"] == 4
    assert config["train"]["ema_decay"] == 0.0  # openpi's LoRA configs keep no EMA
    first, last = (load_file(tmp_path / f"full/step_00000{s}/model.safetensors") for s in (1, 6))
    factors = [k for k in last if is_lora_factor(k)]
    llm = [k for k in last if k.startswith("backbone.paligemma.language_model.") and not is_lora_factor(k)]
    assert factors and llm
    # The adapted stacks' own weights never move; their factors do; AdamW holds state for trainable tensors only.
    assert all(torch.equal(first[k], last[k]) for k in llm)
    assert any(not torch.equal(first[k], last[k]) for k in factors)
    moments = load_file(tmp_path / "full/step_000006/optimizer.safetensors")
    state = json.loads((tmp_path / "full/step_000006/train_state.json").read_text())
    trainable = sum(len(g["params"]) for g in state["optimizer"]["param_groups"])
    assert len([k for k in moments if k.endswith(".exp_avg")]) == trainable < len(last) - len(llm)

    # The same run in a process killed with SIGKILL once its third checkpoint exists, then resumed (one thread,
    # as the test process, so both runs reduce in the same order).
    path = str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    code = "import sys; from acot.cli import main; main(sys.argv[1:])"
    proc = subprocess.Popen([sys.executable, "-c", code, *_args(dataset, tmp_path / "killed")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 300
    while not (tmp_path / "killed/step_000003").is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (tmp_path / "killed").glob("step_*"))
    assert "step_000003" in done and "step_000006" not in done, done
    main([*_args(dataset, tmp_path / "killed"), "--resume"])
    ours, theirs = (load_file(tmp_path / f"{r}/step_000006/model.safetensors") for r in ("killed", "full"))
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in theirs)
    torch.testing.assert_close(torch.tensor(_losses(tmp_path / "killed")[-3:]),
                               torch.tensor(_losses(tmp_path / "full")[-3:]), rtol=0, atol=0)  # fmt: skip


def test_lora_flags_are_checked(dataset, tmp_path):
    with pytest.raises(SystemExit, match="unknown \\['head'\\]"):
        main(["train", "tiny", "--lora", "head", "--data.root", str(dataset)])
    with pytest.raises(SystemExit, match="LoRA rank without LoRA targets"):
        main(["train", "tiny", "--lora-rank", "8", "--data.root", str(dataset)])
    with pytest.raises(SystemExit, match="'x' is not a positive integer"):
        main(["train", "tiny", "--lora", "llm", "--lora-rank", "x", "--data.root", str(dataset)])
    assert not list(tmp_path.iterdir())
