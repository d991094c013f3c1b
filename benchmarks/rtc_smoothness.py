"""How much the executed actions jump where one chunk hands over to the next: synchronous execution, naive
asynchronous execution and guided real-time chunking, at simulated inference delays.

    python benchmarks/rtc_smoothness.py [--preset pi05 --train-steps 600 --delays 1 2 3 --replan 5 --steps 60]

A model of `--preset` at a micro geometry (one 28 px camera, 2-layer width-64 VLM and expert; ~20 ms a training
step on one core), trained for `--train-steps` steps on a task whose action distribution is smooth and multimodal:
on one fixed observation, chunks of a circle a_i = (sin, cos)(2 pi i / 20 + phase) with the phase uniform, so any
phase is right and two chunks sampled from different noise disagree, as two plans of one scene can. Each mode
executes `--steps` control steps through acot.policy's brokers, requesting a chunk every `--replan` steps:
  sync    ChunkBroker: the robot waits for each chunk, which starts at the frame that asked for it
  naive   AsyncChunkBroker(rtc=False): the old chunk runs on for the delay; the new one takes over at its step
          `delay`, unguided
  rtc     AsyncChunkBroker(rtc=True): the same schedule; the new chunk is guided onto the old one's remainder
  rtc+ear (EAR presets) the same with RTCConfig(reference="ear_and_head"): the EAR's reference is guided too,
          toward the remainder resampled at the reference's spacing
The delay is simulated (`simulated_delay`: the reply is used that many steps after its request), so every run is
a deterministic function of its seed. Printed per mode and delay: the mean |a_t - a_{t-1}| (over the two action
dims) at the steps where a new chunk takes over and within chunks, and their ratio; averaged over `--seeds` seeds.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics

import numpy as np
import torch

from acot.config import GemmaConfig, VisionConfig, make_config
from acot.data.synthetic import random_observation
from acot.models import ACoTPolicy
from acot.models.rtc import RTCConfig, RTCRequest, resample
from acot.policy import AsyncChunkBroker, ChunkBroker
from acot.types import ActionTargets

DIMS = 2  # the circle's two action dims; the others are 0


def micro_config(preset: str):
    gemma = GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16, vocab_size=512)
    vision = VisionConfig(width=32, depth=1, mlp_dim=64, num_heads=2, patch_size=14, image_size=28)
    cfg = make_config(preset, "tiny")
    return dataclasses.replace(cfg, image_keys=("base_0_rgb",), vision=vision, llm=gemma, head_expert=gemma,
                               ear_expert=gemma if cfg.use_ear else None, max_token_len=8)  # fmt: skip


def circle(horizon: int, shift: int, dim: int, phase: torch.Tensor) -> torch.Tensor:
    """Chunks "b t a" of the circle from each phase, `shift` control steps per chunk step."""
    angle = 2 * math.pi * (torch.arange(horizon) * shift)[None] / 20 + phase[:, None]
    out = torch.zeros(len(phase), horizon, dim)
    out[..., 0], out[..., 1] = angle.sin(), angle.cos()
    return out


def train(cfg, obs, steps: int, batch: int = 64) -> ACoTPolicy:
    torch.manual_seed(0)
    model = ACoTPolicy(cfg)
    many = obs.map(lambda x: x.expand(batch, *x.shape[1:]).contiguous())
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    for _ in range(steps):
        phase = torch.rand(batch) * 2 * math.pi
        actions = circle(cfg.head.horizon, cfg.head.shift, cfg.action_dim, phase)
        ref = circle(cfg.reference.horizon, cfg.reference.shift, cfg.action_dim, phase) if cfg.use_ear else None
        ones = lambda x: None if x is None else torch.ones(x.shape[:2], dtype=torch.bool)  # noqa: E731
        loss = model.compute_loss(many, ActionTargets(actions, ones(actions), ref, ones(ref)))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    print(f"trained {steps} steps, final loss {loss.item():.4f}")
    return model.eval()


class ModelPolicy:
    """The model behind the Policy interface in its own (normalized) action space: a frame is {"step": i} plus the
    RTC fields; the observation is fixed, the noise drawn per request from the seeded generator."""

    metadata: dict = {}

    def __init__(self, model: ACoTPolicy, obs, seed: int, reference: str = "head_only"):
        self.model, self.obs, self.generator = model, obs, torch.Generator().manual_seed(seed)
        self.config = RTCConfig(reference=reference)

    def infer(self, frame: dict) -> dict:
        rtc = None
        if "prev_actions" in frame:
            prev = torch.as_tensor(frame["prev_actions"], dtype=torch.float32)[None]  # "1 t DIMS": zero-padded
            head, ref = self.model.cfg.head, self.model.cfg.reference
            prev_ref = resample(prev, head.shift, ref.shift)
            rtc = RTCRequest(prev, int(frame["inference_delay"]), config=self.config, prev_reference=prev_ref)
        out = self.model.sample_actions(self.obs, generator=self.generator, rtc=rtc)
        return {"actions": out["actions"][0, :, :DIMS].numpy()}


def jumps(broker, steps: int) -> tuple[float, float]:
    """-> mean |a_t - a_{t-1}| at the steps where a new chunk took over, and at the other steps."""
    actions, switched = [], []
    for i in range(steps):
        action, reply = broker.act({"step": i})
        actions.append(np.asarray(action))
        switched.append(reply is not None and i > 0)
    step = np.abs(np.diff(np.stack(actions), axis=0)).mean(axis=1)
    at = np.asarray(switched[1:])
    return float(step[at].mean()), float(step[~at].mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="pi05")
    parser.add_argument("--train-steps", type=int, default=600)
    parser.add_argument("--delays", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--replan", type=int, default=5)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = micro_config(args.preset)
    obs = random_observation(cfg, 1, torch.Generator().manual_seed(0))
    model = train(cfg, obs, args.train_steps)

    def broker(mode: str, delay: int, seed: int):
        policy = ModelPolicy(model, obs, seed, "ear_and_head" if mode == "rtc+ear" else "head_only")
        if mode == "sync":
            return ChunkBroker(policy, args.replan)
        return AsyncChunkBroker(policy, args.replan, rtc=mode != "naive", initial_delay=delay, simulated_delay=delay)

    print(f"{args.preset} micro, replan every {args.replan} steps, {args.steps} steps x {args.seeds} seeds")
    print(f"{'mode':<7} {'delay':>5} {'|da| at switch':>15} {'|da| within':>12} {'ratio':>6}")
    for delay in args.delays:
        for mode in ("sync", "naive", "rtc", "rtc+ear")[: 4 if cfg.use_ear else 3]:
            runs = [jumps(broker(mode, delay, seed), args.steps) for seed in range(args.seeds)]
            at, within = statistics.mean(r[0] for r in runs), statistics.mean(r[1] for r in runs)
            shown = "-" if mode == "sync" else str(delay)
            print(f"{mode:<7} {shown:>5} {at:>15.4f} {within:>12.4f} {at / within:>6.2f}")


if __name__ == "__main__":
    main()
