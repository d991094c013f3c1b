"""The one small interface between a policy and whatever drives it (a simulator rollout, a robot, a server).

    policy.infer(frame) -> {"actions": "t a" float32, "coarse_actions": "t_ref a" (EAR models), "policy_timing"}

A frame carries the dataset's keys (camera keys -> uint8 "h w c", the state key -> vector, "prompt" -> str);
the returned actions are in the dataset's action space, ready to execute. `CheckpointPolicy` runs a trained
checkpoint in this process with the same input/output transforms as training; the serving client offers the
same `infer`, so a rollout runs unchanged against a remote policy server.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
import torch

from acot.config import ModelConfig
from acot.data.dataset import collate_observations
from acot.data.pipeline import InputTransform, OutputTransform
from acot.data.transforms import Normalizer
from acot.files import read_json
from acot.models import ACoTPolicy
from acot.training.checkpoint import CheckpointError, load_weights, resolve_policy_path, weights_file


class Policy(Protocol):
    metadata: dict

    def infer(self, frame: dict) -> dict: ...


class Prepared(NamedTuple):
    """One request ready for a batch: the InputTransform sample, its noise "t a" / "t_ref a", the raw state."""

    sample: dict
    noise: torch.Tensor
    ref_noise: torch.Tensor
    state: np.ndarray | None


def load_checkpoint_parts(path: str | Path) -> tuple[ModelConfig, dict, Normalizer, dict]:
    """-> (model config, inputs spec, normalizer, whole config.json) of a checkpoint or exported policy, with
    errors naming the file."""
    weights_file(path)
    path = Path(path)
    config = read_json(path / "config.json", CheckpointError)
    try:
        model_cfg = ModelConfig.from_dict(config["model"])
        spec = config["inputs"]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path / 'config.json'}: malformed checkpoint config ({exc!r})") from None
    normalizer = Normalizer.from_json(read_json(path / "norm_stats.json", CheckpointError), str(path))
    return model_cfg, spec, normalizer, config


class CheckpointPolicy:
    """A trained checkpoint in this process. weights: "ema" (default, as the paper evaluates) or "model"."""

    def __init__(
        self,
        checkpoint: str | Path,
        weights: str = "ema",
        device: str = "cpu",
        num_steps: int | None = None,
        ref_num_steps: int | None = None,
        seed: int = 0,
    ):
        self.path = checkpoint = resolve_policy_path(checkpoint)  # a run folder means its latest step
        self.cfg, self.spec, self.normalizer, config = load_checkpoint_parts(checkpoint)
        self.device = torch.device(device)
        self.model = ACoTPolicy(self.cfg)
        load_weights(checkpoint, self.model, weights)
        self.model.to(self.device).eval()
        if self.spec["tokenizer"] and (self.path / "tokenizer.json").is_file():  # an export carries its tokenizer
            self.spec = {**self.spec, "tokenizer": str(self.path)}
        s = self.spec
        # Checkpoints from before prompt styles were recorded were trained on the legacy (lower-cased) prompts.
        self.inputs = InputTransform(self.cfg, self.normalizer, s["cameras"], s["state_key"], s["use_state"],
                                     s["tokenizer"], s.get("prompt_style", "legacy"))  # fmt: skip
        self.outputs = OutputTransform(self.normalizer, s["action_key"], tuple(s["delta_mask"]))
        self.num_steps, self.ref_num_steps = num_steps, ref_num_steps
        self.generator = torch.Generator().manual_seed(seed)
        self._noise_lock = threading.Lock()
        self.metadata = {
            "policy": "acot-vla",
            "checkpoint": str(self.path),
            "preset": config.get("train", {}).get("model", ""),
            "frame_keys": self.inputs.frame_keys,
            "action_dim": s["action_dim"],
            "action_horizon": self.cfg.head.horizon,
            "action_shift": self.cfg.head.shift,
            "reference_horizon": self.cfg.reference.horizon if self.cfg.use_ear else 0,
            "reference_shift": self.cfg.reference.shift,
        }

    def prepare(self, frame: dict, seed: int | None = None) -> Prepared:
        """One request's share of a batch: its model sample and its sampling noise. seed: this request's own noise
        stream (so its actions never depend on which other requests share its batch); None: the policy's stream."""
        sample = self.inputs(frame)
        m = self.cfg
        with self._noise_lock:  # a torch.Generator is not safe to draw from in two threads at once
            g = self.generator if seed is None else torch.Generator().manual_seed(seed)
            noise = torch.randn(m.head.horizon, m.action_dim, generator=g)
            ref_noise = torch.randn(m.reference.horizon, m.action_dim, generator=g)
        return Prepared(sample, noise, ref_noise, frame.get(self.spec["state_key"]))

    @torch.no_grad()
    def sample(self, batch: list[Prepared]) -> list[dict]:
        """Prepared requests -> their normalized chunks {"actions": "t a", "coarse_actions": "t_ref a" or None}, in
        one `sample_actions` call. Each request brings its own noise, so its chunk is the one it gets alone."""
        obs = collate_observations([p.sample for p in batch]).to(self.device)
        noise = torch.stack([p.noise for p in batch]).to(self.device)
        ref_noise = torch.stack([p.ref_noise for p in batch]).to(self.device)
        out = self.model.sample_actions(obs, noise=noise, ref_noise=ref_noise, num_steps=self.num_steps,
                                        ref_num_steps=self.ref_num_steps)  # fmt: skip
        actions, coarse = out["actions"].float().cpu().numpy(), out.get("coarse_actions")
        coarse = None if coarse is None else coarse.float().cpu().numpy()
        return [{"actions": a, "coarse_actions": None if coarse is None else coarse[i]} for i, a in enumerate(actions)]

    def finish(self, prepared: Prepared, chunk: dict) -> dict:
        """A normalized chunk -> the reply in the dataset's action space (deltas undone against the raw state)."""
        reply = {"actions": self.outputs(chunk["actions"], prepared.state)}
        if chunk["coarse_actions"] is not None:
            reply["coarse_actions"] = self.outputs.reference(chunk["coarse_actions"], prepared.state)
        return reply

    def infer_batch(self, frames: list[dict], seeds: list[int | None] | None = None) -> list[dict]:
        """Noise is drawn per frame in order, so frame i gets what it would get from `infer` called in turn."""
        start = time.perf_counter()
        prepared = [self.prepare(f, s) for f, s in zip(frames, seeds or [None] * len(frames), strict=True)]
        chunks = self.sample(prepared)
        ms = (time.perf_counter() - start) * 1000 / len(frames)
        return [{**self.finish(p, c), "policy_timing": {"infer_ms": ms}} for p, c in zip(prepared, chunks, strict=True)]

    def infer(self, frame: dict, seed: int | None = None) -> dict:
        return self.infer_batch([frame], [seed])[0]

    def reset(self, seed: int) -> None:
        """Reseed the sampling noise (the evaluation does this per episode, so results do not depend on which
        worker ran which episode)."""
        self.generator.manual_seed(seed)


def as_numpy_frame(frame: dict) -> dict:
    """Lists from JSON/msgpack -> numpy arrays, leaving strings alone."""
    return {k: v if isinstance(v, str) else np.asarray(v) for k, v in frame.items()}


class ChunkBroker:
    """Executes a policy's action chunks step by step, re-querying every `replan` steps (openpi's broker).

    act(frame) -> (action "a", reply or None); the reply (with the chunk and the EAR reference) comes back on
    the steps where a new chunk was fetched.
    """

    def __init__(self, policy: Policy, replan: int):
        if replan <= 0:
            raise ValueError(f"replan must be positive, got {replan}")
        self.policy, self.replan = policy, replan
        self.reset()

    def reset(self) -> None:
        self._chunk: np.ndarray | None = None
        self._index = 0

    def act(self, frame: dict) -> tuple[np.ndarray, dict | None]:
        reply = None
        if self._chunk is None or self._index >= min(self.replan, len(self._chunk)):
            reply = self.policy.infer(frame)
            self._chunk, self._index = np.asarray(reply["actions"]), 0
        action = self._chunk[self._index]
        self._index += 1
        return action, reply
