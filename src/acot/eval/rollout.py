"""`acot eval`: roll a policy out in a simulator with fixed seeds and report success with confidence intervals.

The policy is anything with `infer(frame)` (acot.policy.Policy): a checkpoint in this process, or a remote
policy server through the websocket client, so the same rollout runs against both. Episodes run in worker
processes when `workers > 1`; each episode's outcome is a pure function of (task, episode, seed), whichever
worker runs it.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from acot.eval.execution import EXECUTIONS, action_jumps, check_chunk, make_broker, waits_for
from acot.eval.stats import summarize
from acot.models.rtc import RTC_REFERENCES, RTCConfig
from acot.policy import Policy
from acot.sim import registry
from acot.sim.frames import ReadsFrames, renamed
from acot.sim.perturb import Perturbation


@dataclass(frozen=True)
class EvalConfig:
    """Empty tasks / cameras / protocol and a zero image size, replan or step limit mean the simulator's (and its
    protocol's) defaults. The protocol, the replanning it implies and each suite's step limit go into every report
    (`protocol_record`), with the overrides named as such."""

    tasks: tuple[str, ...] = ()  # Meta-World task names, or LIBERO SUITE or SUITE/INDEX
    episodes: int = 10  # per task; episode k uses configuration k of the evaluation split (unseen in training)
    replan: int = 0  # actions executed from each chunk before the policy is asked again; 0: the protocol's (5)
    max_steps: int = 0  # 0: Meta-World 200 (its experts need at most ~100 here), LIBERO the protocol's suite limit
    workers: int = 1
    perturb: str = ""  # DIM[:LEVEL], e.g. "camera:2"; "" = none
    seed: int = 0  # policy noise and perturbation seed
    videos: int = 1  # episodes per task saved as MP4 + reference-trajectory plot
    image_size: int = 0
    cameras: tuple[str, ...] = ()
    sim: str = "metaworld"
    # torch threads of a policy run in the rollout process(es): with a software renderer alternating with the
    # policy, one thread is fastest (LIBERO, 2 busy cores: 127 ms per chunk vs 571 ms with 2 threads); 0 = leave
    policy_threads: int = 1
    compile: bool = False  # a checkpoint's model compiled (acot.models.compile) in each process that runs it
    # LIBERO: the official client whose episodes to run (sim/libero_protocol.py): "acot" (the default: the paper's
    # numbers) or "openpi"; Meta-World has one protocol ("")
    protocol: str = ""
    # simulator key -> the policy's frame key, for a policy trained on a dataset that names them otherwise (e.g.
    # physical-intelligence/libero's "image", "wrist_image", "state" for the LIBERO adapter's LeRobot keys)
    repack: dict[str, str] = field(default_factory=dict)
    # How chunks are executed when inference takes `delay` control steps (acot.eval.execution): "sync" (the robot
    # holds still meanwhile), "naive" (asynchronous: the old chunk runs on) or "rtc" (asynchronous, the new chunk
    # guided onto the old one's remainder). rtc_reference: what a checkpoint with an EAR guides (RTCConfig.reference;
    # "" = RTCConfig's default).
    execution: str = "sync"
    delay: int = 0
    rtc_reference: str = ""

    def __post_init__(self) -> None:
        if self.episodes <= 0 or self.replan < 0 or self.max_steps < 0 or self.workers <= 0:
            raise ValueError("episodes and workers must be positive, replan and max_steps >= 0")
        if self.execution not in EXECUTIONS:
            raise ValueError(f"execution {self.execution!r}: choose one of {', '.join(EXECUTIONS)}")
        if self.delay < 0:
            raise ValueError(f"delay {self.delay}: the control steps one inference takes, >= 0")
        if self.rtc_reference and (self.execution != "rtc" or self.rtc_reference not in RTC_REFERENCES):
            raise ValueError(f"rtc_reference {self.rtc_reference!r}: one of {', '.join(RTC_REFERENCES)}, with "
                             "execution 'rtc' only")  # fmt: skip
        if (self.execution != "sync" or self.delay) and self.sim != "metaworld":
            raise ValueError(f"execution {self.execution!r} at delay {self.delay}: delayed execution is defined for "
                             "Meta-World only (its hold-still action)")  # fmt: skip
        if self.perturb:
            Perturbation.parse(self.perturb)
        resolved = registry.resolve(self.sim, self.tasks, self.cameras, self.image_size)
        for name, value in zip(("tasks", "cameras", "image_size"), resolved, strict=True):
            object.__setattr__(self, name, value)
        protocol, replan = registry.check_protocol(self.sim, self.protocol)
        object.__setattr__(self, "protocol", protocol)
        object.__setattr__(self, "replan", self.replan or replan)
        record = self.protocol_record()
        if self.max_steps and any(self.max_steps > n for n in record["steps_run"].values()):
            raise ValueError(
                f"max_steps {self.max_steps}: LIBERO's env stops after {record['horizon']} steps, "
                f"{record['settle_steps']} of them settling; at most {min(record['steps_run'].values())}"
            )

    def protocol_record(self) -> dict:
        """The episode protocol as reports keep it (registry.protocol_record), this run's overrides named."""
        return registry.protocol_record(self.sim, self.protocol, self.tasks, self.max_steps, self.replan)

    def perturbation(self) -> Perturbation | None:
        return Perturbation.parse(self.perturb, self.seed) if self.perturb else None


def make_env(cfg: EvalConfig, task: str, lazy_images: bool = True):
    """The episodes' simulator. lazy_images: its frames render their images when first read (sim.frames), so
    only the steps that request a chunk render; the images are the ones an eager frame holds at that step."""
    return registry.make_env(cfg.sim, task, "eval", cfg.cameras, cfg.image_size, cfg.perturbation(),
                             protocol=cfg.protocol, max_steps=cfg.max_steps, lazy_images=lazy_images)  # fmt: skip


def run_episode(env, policy: Policy, episode: int, cfg: EvalConfig, record: bool) -> dict:
    """One rollout; with `record`, also the camera frames, every chunk's EAR reference and the executed actions.
    cfg.execution / cfg.delay: how chunks are executed while inference takes that many steps (eval.execution); the
    result's "jumps" are the action-jump sums, "held" the steps the robot held still."""
    if hasattr(policy, "reset"):
        policy.reset(cfg.seed * 100_003 + episode)
    broker = make_broker(ReadsFrames(policy), cfg.replan, cfg.execution, cfg.delay)
    frame = env.reset(episode)
    missing = sorted(set(cfg.repack) - set(frame))
    if missing:
        raise ValueError(f"--repack renames {missing}, which the {cfg.sim} frames lack; their keys: {sorted(frame)}")
    wanted = getattr(policy, "metadata", {}).get("frame_keys")
    unmet = sorted(set(wanted or ()) - {cfg.repack.get(k, k) for k in frame})
    if unmet:
        raise ValueError(f"the policy reads {unmet}, which the {cfg.sim} frames do not hold (their keys: "
                         f"{sorted(frame)}): map them with --repack SIM_KEY FRAME_KEY ...")  # fmt: skip
    success, latency, executed, chunks, video = False, [], [], [], []
    policy_actions, switches, held = [], [], 0
    limit = cfg.max_steps or env.step_limit

    def execute(action: np.ndarray) -> None:
        nonlocal frame, success
        if record:
            video.append(np.concatenate([frame[env.camera_key(c)] for c in env.cameras], axis=1))
        executed.append(np.asarray(action, dtype=np.float32))
        frame, success = env.step(action)

    while env.elapsed < limit and not success:
        start = time.perf_counter()
        action, reply = broker.act(renamed(frame, cfg.repack) if cfg.repack else frame)
        if reply is not None:
            latency.append((time.perf_counter() - start) * 1000)
            check_chunk(reply, cfg.replan, cfg.delay, cfg.execution)
            if record:
                chunks.append({"step": env.elapsed, "actions": np.asarray(reply["actions"]).tolist(),
                               "coarse_actions": np.asarray(reply.get("coarse_actions", [])).tolist()})  # fmt: skip
            if cfg.delay and waits_for(reply, cfg.execution):  # the robot holds still while the chunk is computed
                for _ in range(cfg.delay):
                    if env.elapsed >= limit or success:
                        break
                    execute(env.hold_action(executed[-1] if executed else None))
                    held += 1
                if env.elapsed >= limit or success:
                    break
        switches.append(reply is not None and bool(policy_actions))
        policy_actions.append(np.asarray(action, dtype=np.float64))
        execute(action)
    jumps = action_jumps(policy_actions, switches)
    result = {"task": env.task, "episode": episode, "success": success, "length": env.elapsed,
              "step_limit": limit, "latency_ms": latency, "prompt": env.prompt, "jumps": jumps,
              "held": held}  # fmt: skip
    if record:
        video.append(np.concatenate([frame[env.camera_key(c)] for c in env.cameras], axis=1))
        ref_shift = getattr(policy, "metadata", {}).get("reference_shift", 2)
        result["recording"] = {"video": np.stack(video), "executed": np.stack(executed), "chunks": chunks,
                               "ref_shift": ref_shift}  # fmt: skip
    return result


# ----------------------------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(policy_spec: str, threads: int, compile: bool = False, rtc_reference: str = "") -> None:
    import torch

    torch.set_num_threads(threads or 1)  # one process per core already
    _WORKER["policy"] = make_policy(policy_spec, compile, rtc_reference)


def _worker_episode(job: tuple[EvalConfig, str, int, bool]) -> dict:
    cfg, task, episode, record = job
    key = ("env", task)
    if key not in _WORKER:
        _WORKER[key] = make_env(cfg, task)
    return run_episode(_WORKER[key], _WORKER["policy"], episode, cfg, record)


def make_policy(spec: str, compile: bool = False, rtc_reference: str = "") -> Policy:
    """A checkpoint folder, or ws://host:port[?api_key=...] for a remote policy server (compile: the checkpoint's
    model compiled here; a server compiles its own with `acot serve --compile`). rtc_reference: the checkpoint's
    RTCConfig.reference ("" = the default); a server has its own (`acot serve --rtc-reference`)."""
    if spec.startswith(("ws://", "wss://")):
        if rtc_reference:
            raise ValueError(f"rtc_reference {rtc_reference!r} applies to a checkpoint; the policy server at "
                             f"{spec} guides as its `acot serve --rtc-reference` says")  # fmt: skip
        from acot.serving.client import PolicyClient

        return PolicyClient.from_url(spec)
    from acot.policy import CheckpointPolicy

    policy = CheckpointPolicy(spec, rtc=RTCConfig(reference=rtc_reference) if rtc_reference else None)
    if compile:
        from acot.models.compile import compile_checkpoint_policy

        compile_checkpoint_policy(policy)
    return policy


def evaluate(policy: Policy | str, cfg: EvalConfig, out_dir: str | Path | None = None, progress: bool = True) -> dict:
    """policy: a Policy object (runs in this process) or a spec string for make_policy (runs in workers).

    -> {"summary": ..., "episodes": [...]}; with out_dir, also writes results.json, report.md, videos and plots.
    """
    jobs = [(cfg, t, e, e < cfg.videos) for t in cfg.tasks for e in range(cfg.episodes)]
    own = getattr(getattr(policy, "rtc", None), "reference", cfg.rtc_reference)  # a policy object's own setting
    if cfg.rtc_reference and not isinstance(policy, str) and own != cfg.rtc_reference:
        raise ValueError(f"rtc_reference {cfg.rtc_reference!r}, but the policy given guides {own!r}: pass a "
                         "checkpoint path, or a policy made with that RTCConfig")  # fmt: skip
    results = []
    bar = tqdm(total=len(jobs), desc="eval", disable=not progress, dynamic_ncols=True)
    if isinstance(policy, str) and cfg.workers > 1:
        init = (policy, cfg.policy_threads, cfg.compile, cfg.rtc_reference)
        with mp.get_context("spawn").Pool(cfg.workers, _init_worker, init) as pool:
            for r in pool.imap_unordered(_worker_episode, jobs):
                results.append(r)
                bar.update(1)
    else:
        import torch

        threads = torch.get_num_threads()
        if cfg.policy_threads:
            torch.set_num_threads(cfg.policy_threads)
        env = None
        try:
            policy = make_policy(policy, cfg.compile, cfg.rtc_reference) if isinstance(policy, str) else policy
            for _, task, episode, record in jobs:  # grouped by task: one simulator open at a time
                if env is None or env.task != task:
                    if env is not None:
                        env.close()
                    env = make_env(cfg, task)
                results.append(run_episode(env, policy, episode, cfg, record))
                bar.update(1)
        finally:
            torch.set_num_threads(threads)
            if env is not None:
                env.close()
    bar.close()
    order = {(t, e): i for i, (_, t, e, _) in enumerate(jobs)}
    results.sort(key=lambda r: order[(r["task"], r["episode"])])
    out = {"config": asdict(cfg), "protocol": cfg.protocol_record(), "summary": summarize(results), "episodes": results}
    if out_dir is not None:
        from acot.eval.report import write_report

        write_report(out, Path(out_dir))
    for r in results:
        r.pop("recording", None)
    return out


# What decides an episode's outcome besides the policy: saved results are reused only when these agree (and, on
# LIBERO, the protocol: episode_keys). The grids' records keep these keys.
EPISODE_KEYS = ("tasks", "episodes", "replan", "max_steps", "perturb", "seed", "image_size", "cameras", "sim")
# How chunks are executed, and the defaults that results saved without these keys were made with.
EXECUTION_DEFAULTS = {"execution": "sync", "delay": 0, "rtc_reference": ""}


def episode_keys(cfg: EvalConfig) -> tuple[str, ...]:
    """EPISODE_KEYS, LIBERO's protocol, and the execution keys where they differ from their defaults (so a default
    configuration keys exactly as before they existed)."""
    delayed = any(getattr(cfg, k) != v for k, v in EXECUTION_DEFAULTS.items())
    protocol = ("protocol",) if cfg.sim == "libero" else ()
    return EPISODE_KEYS + protocol + (tuple(EXECUTION_DEFAULTS) if delayed else ())


def evaluate_cached(policy: Policy | str, cfg: EvalConfig, out_dir: Path, progress: bool = True) -> dict:
    """OUT_DIR/results.json ({"config", "summary", "episodes"}) when an earlier run evaluated the same episode
    configurations there; otherwise evaluate into OUT_DIR. Saved results of other episodes are an error, never
    reused: a comparison must never mix different episodes."""
    done = Path(out_dir) / "results.json"
    if not done.is_file():
        return evaluate(policy, cfg, out_dir, progress=progress)
    saved = json.loads(done.read_text())
    want = json.loads(json.dumps(asdict(cfg)))  # tuples -> lists, as saved
    was = saved.get("config", {})
    was = {**EXECUTION_DEFAULTS, **was} if isinstance(was, dict) else {}  # saved before the execution keys existed
    differ = [k for k in dict.fromkeys(episode_keys(cfg) + tuple(EXECUTION_DEFAULTS)) if was.get(k) != want[k]]
    if differ:
        was = [was.get(k) for k in differ]
        raise ValueError(
            f"{done} was evaluated with other {differ} ({was} vs {[want[k] for k in differ]}): remove "
            "it or choose another output folder"
        )
    return saved
