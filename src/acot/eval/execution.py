"""How a rollout executes chunks when inference takes `delay` control steps (EvalConfig.execution / .delay).

    sync   ChunkBroker: each chunk starts at the frame that asked for it; while it is computed the robot holds still
           (the simulator's `hold_action`) for `delay` steps, which count against the step limit like any other
    naive  AsyncChunkBroker(rtc=False): the current chunk keeps executing for the `delay` steps; the new chunk, made
           from the request's frame, takes over at its step `delay`, unguided
    rtc    AsyncChunkBroker(rtc=True): the same schedule; the new chunk is sampled by guided real-time chunking onto
           the old one's unexecuted remainder (acot.models.rtc; `rtc_reference` picks what an EAR model guides)

The delay is simulated (AsyncChunkBroker's `simulated_delay`): each request runs at once and its reply is used
`delay` steps later, so an episode is a deterministic function of (task, episode, seed). The first chunk of an
episode has nothing to run before it: in every mode the robot holds still for `delay` steps while it is computed.
At delay 0, naive is sync (the same requests from the same frames, each chunk from its step 0); rtc at delay 0 is
not: the new chunk's start is still guided toward the old chunk's remainder.

The action jump: mean |a_t - a_{t-1}| over the action dims between consecutive policy actions, split into the
steps where a new chunk's first executed action follows the previous chunk's last ("switch") and the other steps
("within"). Held steps are left out (sync's jump is from the old chunk's last action to the new chunk's first),
so the numbers measure the chunks' continuity; sync's stops show in the held steps and the episode length.
"""

from __future__ import annotations

import numpy as np

from acot.policy import AsyncChunkBroker, ChunkBroker, Policy

EXECUTIONS = ("sync", "naive", "rtc")
JUMP_KEYS = ("switch_sum", "switch_n", "within_sum", "within_n")


def make_broker(policy: Policy, replan: int, execution: str, delay: int) -> ChunkBroker | AsyncChunkBroker:
    """The broker that executes EXECUTION with a simulated inference delay of DELAY control steps."""
    if execution not in EXECUTIONS:
        raise ValueError(f"execution {execution!r}: choose one of {', '.join(EXECUTIONS)}")
    if execution == "sync":
        return ChunkBroker(policy, replan)
    return AsyncChunkBroker(policy, replan, rtc=execution == "rtc", initial_delay=delay, simulated_delay=delay)


def waits_for(reply: dict, execution: str) -> bool:
    """Whether the robot had nothing to execute while REPLY's chunk was computed: every sync chunk, and the first
    chunk of an asynchronous episode (the later ones carry the broker's measured "rtc_delay")."""
    return execution == "sync" or "rtc_delay" not in reply


def check_chunk(reply: dict, replan: int, delay: int, execution: str) -> None:
    """An asynchronous chunk must last until the next one arrives: `replan` steps, then `delay` while its successor
    is computed (the broker would otherwise switch early, at a shorter delay than the one simulated)."""
    steps = len(reply["actions"])
    if execution != "sync" and steps < replan + delay:
        raise ValueError(f"{execution} execution at delay {delay} with replan {replan} needs chunks of at least "
                         f"{replan + delay} steps; the policy returned {steps}: lower --replan or --delay")  # fmt: skip


def action_jumps(actions: np.ndarray, switches: np.ndarray) -> dict:
    """actions "t a" (the policy actions in the order executed), switches "t" (True where a_t is the first action
    of a chunk after the first chunk) -> {"switch_sum", "switch_n", "within_sum", "within_n"}: the sums and counts
    of mean_a |a_t - a_{t-1}| (t >= 1) at switch steps and at the others, so means pool exactly over episodes."""
    actions = np.asarray(actions, dtype=np.float64)
    switches = np.asarray(switches, dtype=bool)
    if actions.size == 0:  # an episode that ended while the first chunk was computed
        actions, switches = np.zeros((0, 1)), np.zeros(0, dtype=bool)
    if actions.ndim != 2 or switches.shape != actions.shape[:1]:
        raise ValueError(f"action_jumps: actions {actions.shape} must be (t, a) and switches {switches.shape} (t,)")
    step = np.abs(np.diff(actions, axis=0)).mean(axis=1) if len(actions) > 1 else np.zeros(0)
    at = switches[1:]
    return {"switch_sum": float(step[at].sum()), "switch_n": int(at.sum()),
            "within_sum": float(step[~at].sum()), "within_n": int((~at).sum())}  # fmt: skip


def pooled_jumps(jumps: list[dict]) -> dict:
    """Per-episode jump sums -> {"switch", "within", "ratio"} means over all their steps (NaN where none)."""
    total = {k: sum(j[k] for j in jumps) for k in JUMP_KEYS}
    switch = total["switch_sum"] / total["switch_n"] if total["switch_n"] else float("nan")
    within = total["within_sum"] / total["within_n"] if total["within_n"] else float("nan")
    ratio = switch / within if total["switch_n"] and total["within_n"] and within > 0 else float("nan")
    return {"switch": switch, "within": within, "ratio": ratio, **total}
