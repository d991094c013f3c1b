"""The one small interface between a policy and whatever drives it (a simulator rollout, a robot, a server).

    policy.infer(frame) -> {"actions": "t a" float32, "coarse_actions": "t_ref a" (EAR models), "policy_timing"}

A frame carries the dataset's keys (camera keys -> uint8 "h w c", the state key -> vector, "prompt" -> str);
the returned actions are in the dataset's action space, ready to execute. A frame may also carry "prev_actions"
("t' a", t' <= the chunk's steps, in the same action space: the previous chunk's steps from this frame's on, not
yet executed) with "inference_delay" (the control steps, at most t', that will run while this chunk is computed):
the chunk is then sampled by guided real-time chunking (acot.models.rtc) to continue those steps.
`AsyncChunkBroker` drives a policy so, requesting the next chunk while the current one executes.
`CheckpointPolicy` runs a trained checkpoint in this process with the same input/output transforms as training;
the serving client offers the same `infer`, so a rollout runs unchanged against a remote policy server. A frame is
checked once (`CheckpointPolicy.check`: the Validate step of acot.data.steps and the real-time chunking fields);
the server checks it before any work is spent on it and hands the checked frame on (`prepare(..., checked=True)`).
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections import deque
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
import torch

from acot.checkpoints import load_checkpoint_parts, load_weights, resolve_policy_path
from acot.data.pipeline import InputTransform, OutputTransform, collate_observations
from acot.data.steps import Validate, as_array
from acot.data.transforms import prompt_style_of, to_delta
from acot.models import ACoTPolicy
from acot.models.rtc import INFERENCE_DELAY, PREV_ACTIONS, RTCConfig, RTCRequest, check_rtc_fields, resample


class Policy(Protocol):
    metadata: dict

    def infer(self, frame: dict) -> dict: ...


class RTCPrefix(NamedTuple):
    """A request's previous chunk in the model's space: head steps "t' a_data" and, for the EAR, the same plan at
    the reference's spacing "t'' a_data" (normalized with the reference statistics); the delay in head steps."""

    actions: torch.Tensor
    reference: torch.Tensor
    delay: int


class Prepared(NamedTuple):
    """One request ready for a batch: the InputTransform sample, its noise "t a" / "t_ref a", the raw state, and
    its previous chunk for real-time chunking (None: sampled without)."""

    sample: dict
    noise: torch.Tensor
    ref_noise: torch.Tensor
    state: np.ndarray | None
    rtc: RTCPrefix | None = None


class RTCFields:
    """The step that checks a frame's real-time chunking fields (acot.models.rtc.check_rtc_fields) -> {} when it
    carries neither, else {"prev_actions": "t a" array, "inference_delay": int}. A list of equal-length lists of
    numbers (msgpack's and JSON's arrays) becomes an array first; anything else is refused as it is."""

    def __init__(self, steps: int, action_dim: int):
        self.steps, self.action_dim = steps, action_dim

    def __call__(self, frame: Mapping) -> dict:
        prev = frame.get(PREV_ACTIONS)
        if isinstance(prev, list | tuple):
            rows = all(isinstance(r, list | tuple) and all(type(x) in (int, float) for x in r) for r in prev)
            if rows and len({len(r) for r in prev}) == 1:
                prev = np.asarray(prev, dtype=np.float64)
        elif as_array(prev) is not None:  # a tensor, say
            prev = as_array(prev)
        fields = check_rtc_fields(prev, frame.get(INFERENCE_DELAY), self.steps, self.action_dim)
        return {} if fields is None else {PREV_ACTIONS: fields[0], INFERENCE_DELAY: fields[1]}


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
        rtc: RTCConfig | None = None,
    ):
        """rtc: the real-time chunking settings of requests that carry prev_actions (acot.models.rtc; None: its
        defaults)."""
        self.rtc = RTCConfig() if rtc is None else rtc
        self.path = checkpoint = resolve_policy_path(checkpoint)  # a run folder means its latest step
        self.cfg, self.spec, self.normalizer, config = load_checkpoint_parts(checkpoint)
        self.device = torch.device(device)
        self.model = ACoTPolicy(self.cfg)
        load_weights(checkpoint, self.model, weights)
        self.model.to(self.device).eval()
        if self.spec["tokenizer"] and (self.path / "tokenizer.json").is_file():  # an export carries its tokenizer
            self.spec = {**self.spec, "tokenizer": str(self.path)}
        s = self.spec
        # A checkpoint that records no prompt style was trained on the lowercase prompts (transforms.STYLE_NAMES).
        self.inputs = InputTransform(self.cfg, self.normalizer, s["cameras"], s["state_key"], s["use_state"],
                                     s["tokenizer"], prompt_style_of(s))  # fmt: skip
        self.outputs = OutputTransform(self.normalizer, s["action_key"], tuple(s["delta_mask"]))
        # The state is read for the model (use_state) and to undo delta actions.
        reads_state = s["use_state"] or any(s["delta_mask"])
        stats = self.normalizer.stats.get(s["state_key"])
        self.validate = Validate(self.inputs.validate.cameras, s["state_key"] if reads_state else None,
                                 None if stats is None else len(stats.mean))  # fmt: skip
        self.rtc_fields = RTCFields(self.cfg.head.horizon, self.outputs.action_dim)
        self.num_steps, self.ref_num_steps = num_steps, ref_num_steps
        self.generator = torch.Generator().manual_seed(seed)
        self._noise_lock = threading.Lock()
        self.metadata = {
            "policy": "acot-vla",
            "checkpoint": str(self.path),
            "preset": config.get("train", {}).get("model", ""),
            "frame_keys": self.validate.keys,
            "action_dim": s["action_dim"],
            "action_horizon": self.cfg.head.horizon,
            "action_shift": self.cfg.head.shift,
            "reference_horizon": self.cfg.reference.horizon if self.cfg.use_ear else 0,
            "reference_shift": self.cfg.reference.shift,
        }

    def check(self, frame: Mapping) -> dict:
        """A frame -> what this policy reads of it, checked: the observation (the Validate step, under the frame's
        keys) and the real-time chunking fields; a KeyError or ValueError naming the problem otherwise."""
        return {**self.validate(frame), **self.rtc_fields(frame)}

    def prepare(self, frame: Mapping, seed: int | None = None, checked: bool = False) -> Prepared:
        """One request's share of a batch: its model sample and its sampling noise. seed: this request's own noise
        stream (so its actions never depend on which other requests share its batch); None: the policy's stream.
        checked: the frame is what `check` returned (the server checks before preparing), so it is not checked
        again."""
        frame = frame if checked else self.check(frame)
        sample = self.inputs.prepare(frame)
        state = frame.get(self.spec["state_key"])
        rtc = self._rtc_prefix(frame, state)
        m = self.cfg
        with self._noise_lock:  # a torch.Generator is not safe to draw from in two threads at once
            g = self.generator if seed is None else torch.Generator().manual_seed(seed)
            noise = torch.randn(m.head.horizon, m.action_dim, generator=g)
            ref_noise = torch.randn(m.reference.horizon, m.action_dim, generator=g)
        return Prepared(sample, noise, ref_noise, state, rtc)

    def _rtc_prefix(self, frame: dict, state: np.ndarray | None) -> RTCPrefix | None:
        """The checked prev_actions / inference_delay (dataset action space) -> the model's space, as training's
        targets were made: deltas against this frame's state, normalized; None when the frame carries neither."""
        if PREV_ACTIONS not in frame:
            return None
        prev, delay = frame[PREV_ACTIONS].astype(np.float64), frame[INFERENCE_DELAY]
        ref = resample(torch.from_numpy(prev), self.cfg.head.shift, self.cfg.reference.shift).numpy()
        out = self.outputs
        keys = (out.action_key, out.normalizer.reference_key(out.action_key))
        model_space = []
        for chunk, key in zip((prev, ref), keys, strict=True):
            if out.delta_mask is not None:
                if state is None:
                    raise ValueError("delta actions need the raw state to express 'prev_actions' as deltas")
                chunk = to_delta(chunk, np.asarray(state, dtype=np.float64), out.delta_mask)
            model_space.append(torch.from_numpy(out.normalizer.normalize(key, chunk)).float())
        return RTCPrefix(*model_space, int(delay))

    @torch.no_grad()
    def sample(self, batch: list[Prepared]) -> list[dict]:
        """Prepared requests -> their normalized chunks {"actions": "t a", "coarse_actions": "t_ref a" or None}.
        Each request brings its own noise, so its chunk is the one it gets alone. Requests without a previous chunk
        run as one `sample_actions` call, exactly as without real-time chunking; those with one as another (their
        delays and remainder lengths may differ: the guidance is per sample)."""
        guided = [i for i, p in enumerate(batch) if p.rtc is not None]
        if not guided:
            return self._sample(batch)
        plain = [i for i, p in enumerate(batch) if p.rtc is None]
        out: list[dict] = [{}] * len(batch)
        for rows, rtc in ((plain, False), (guided, True)):
            if rows:
                for i, chunk in zip(rows, self._sample([batch[i] for i in rows], rtc), strict=True):
                    out[i] = chunk
        return out

    def _rtc_request(self, batch: list[Prepared]) -> RTCRequest:
        def stack(chunks: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
            steps = max(len(c) for c in chunks)
            padded = torch.zeros(len(chunks), max(steps, 1), chunks[0].shape[-1])
            for i, c in enumerate(chunks):
                padded[i, : len(c)] = c
            return padded.to(self.device), torch.tensor([len(c) for c in chunks])

        prev, lengths = stack([p.rtc.actions for p in batch])
        ref, ref_lengths = stack([p.rtc.reference for p in batch])
        return RTCRequest(prev, torch.tensor([p.rtc.delay for p in batch]), lengths, self.rtc, ref, ref_lengths)

    def _sample(self, batch: list[Prepared], rtc: bool = False) -> list[dict]:
        obs = collate_observations([p.sample for p in batch]).to(self.device)
        noise = torch.stack([p.noise for p in batch]).to(self.device)
        ref_noise = torch.stack([p.ref_noise for p in batch]).to(self.device)
        kw = dict(noise=noise, ref_noise=ref_noise, num_steps=self.num_steps, ref_num_steps=self.ref_num_steps)
        if rtc:  # eager, also where sample_actions was replaced by a compiled sampler (which takes no rtc)
            out = ACoTPolicy.sample_actions(self.model, obs, **kw, rtc=self._rtc_request(batch))
        else:
            out = self.model.sample_actions(obs, **kw)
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


class AsyncChunkBroker:
    """Executes chunks step by step while the next one is computed (asynchronous execution, Black et al. 2025).

    act(frame) -> (action "a", reply or None), one call per control step, as ChunkBroker. The first chunk is
    fetched synchronously. A chunk's step 0 is the step whose frame requested it; at its step `replan` the next
    chunk is requested in a background thread from that step's frame (so requests are `replan` steps apart, as
    ChunkBroker's), and the current chunk keeps executing meanwhile. The delay is measured in control steps: the
    act calls between the request and the one that finds its reply. The reply takes over at its step `delay`
    (the steps before it ran from the old chunk while waiting) and is returned on that step with "rtc_delay"
    added. If the old chunk runs out first, act blocks for the reply.

    rtc=True sends the unexecuted remainder of the current chunk ("prev_actions", from the request's step on) and
    the expected delay ("inference_delay": the largest of the last `delay_window` measured delays, `initial_delay`
    before any, at most the remainder's length), so the policy continues those steps (guided real-time chunking);
    rtc=False is naive asynchronous execution (the same schedule, the new chunk unguided).
    simulated_delay: run each request synchronously but switch to its reply only that many steps later, as if
    inference took that long (a deterministic schedule for benchmarks, tests and delayed rollouts; no thread);
    0: the reply takes over at the very step that asked for it, at its step 0 (inference took no time).
    """

    def __init__(
        self,
        policy: Policy,
        replan: int,
        *,
        rtc: bool = True,
        initial_delay: int = 0,
        delay_window: int = 5,
        simulated_delay: int | None = None,
    ):
        if replan <= 0 or initial_delay < 0 or delay_window <= 0 or (simulated_delay or 0) < 0:
            raise ValueError(f"AsyncChunkBroker: replan ({replan}) and delay_window ({delay_window}) must be "
                             f"positive, initial_delay ({initial_delay}) and simulated_delay ({simulated_delay}) "
                             ">= 0")  # fmt: skip
        self.policy, self.replan, self.rtc = policy, replan, rtc
        self.initial_delay, self.simulated_delay = initial_delay, simulated_delay
        self.delays: deque[int] = deque(maxlen=delay_window)
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="acot-broker") if simulated_delay is None else None
        self._chunk: np.ndarray | None = None
        self._pending: Future | None = None
        self.reset()

    def reset(self) -> None:
        """A new episode: the chunk in hand and any reply still coming are dropped (measured delays are kept)."""
        self.wait()
        self._chunk, self._pending = None, None
        self._index = self._step = self._requested_at = 0

    def wait(self, timeout: float | None = None) -> None:
        """Block until the request in flight (if any) has its reply (or failed: act raises it on its next call)."""
        if self._pending is not None:
            concurrent.futures.wait([self._pending], timeout)

    def close(self) -> None:
        self.wait()
        if self._executor is not None:
            self._executor.shutdown()

    def expected_delay(self) -> int:
        return max(self.delays) if self.delays else self.initial_delay

    def _arrived(self) -> bool:
        if self._pending is None or not self._pending.done():
            return False
        return self.simulated_delay is None or self._step - self._requested_at >= self.simulated_delay

    def _request(self, frame: dict) -> None:
        if self.rtc:
            rest = self._chunk[self._index :]
            frame = {**frame, "prev_actions": rest, "inference_delay": min(self.expected_delay(), len(rest))}
        if self._executor is not None:
            self._pending = self._executor.submit(self.policy.infer, frame)
        else:
            self._pending = Future()
            self._pending.set_result(self.policy.infer(frame))
        self._requested_at = self._step

    def _take(self) -> dict:
        """Switch to the pending reply at its step `rtc_delay` (the steps since its request) -> the reply."""
        reply = {**self._pending.result(), "rtc_delay": self._step - self._requested_at}
        self._pending = None
        self.delays.append(reply["rtc_delay"])
        self._chunk = np.asarray(reply["actions"])
        self._index = min(reply["rtc_delay"], len(self._chunk) - 1)
        return reply

    def act(self, frame: dict) -> tuple[np.ndarray, dict | None]:
        reply = None
        if self._chunk is None:
            reply = self.policy.infer(frame)
            self._chunk, self._index = np.asarray(reply["actions"]), 0
        elif self._pending is not None and (self._arrived() or self._index >= len(self._chunk)):
            # A reply is due; one that is not yet here when the old chunk is spent is waited for.
            reply = self._take()
        if self._pending is None and self._index >= self.replan:
            self._request(frame)
            if self.simulated_delay == 0:
                reply = self._take()
        action = self._chunk[self._index]
        self._index += 1
        self._step += 1
        return action, reply
