"""LIBERO evaluation protocols: how the official LIBERO clients run an evaluation episode.

  acot    the official ACoT-VLA client, AgibotTech/ACoT-VLA examples/libero/main.py (commit
          64eb9bdc6e50e3505cf9e65ea398e9783d72d747), which measured the paper's LIBERO numbers: three times
          openpi's step limits
  openpi  openpi's LIBERO client, Physical-Intelligence/openpi examples/libero/main.py (commit
          15a9616a00943ada6c20a0f158e3adb39df2ccac): the longest training demonstration of each suite plus a margin

Both clients, and so both protocols here:
  - hold still with the gripper open for 10 steps at the start of each episode (objects drop and settle); those
    steps do not count against the step limit
  - execute 5 actions of each predicted chunk before asking the policy again
  - start episode k of a task from the task's official initial state k
  - seed numpy's global generator with 7 once per task, right after making the env (`env.seed(7)`), then reset
    before every episode in order. LIBERO's resets draw the fixtures' placements (which the initial states do not
    restore) from that generator, so episode k sees the generator after k + 1 resets from seed 7
  - make LIBERO's env with its default horizon of 1000 steps, settling included: the step after it raises inside
    robosuite, which the clients catch and count as a failure. A limit above horizon - settle steps therefore runs
    990 steps (acot's libero_10 1560 and libero_90 1200).

tests/sim/test_libero_protocol.py pins these numbers to excerpts of both files (tests/fixtures/official_libero_main/).
"""

from __future__ import annotations

from dataclasses import dataclass, field

SUITE_TASKS = {"libero_spatial": 10, "libero_object": 10, "libero_goal": 10, "libero_10": 10, "libero_90": 90}
DEFAULT_PROTOCOL = "acot"  # the one the paper's LIBERO numbers were measured with


@dataclass(frozen=True)
class LiberoProtocol:
    name: str
    source: str  # repository, file and commit the numbers come from
    step_limits: dict[str, int] = field(hash=False)  # per suite, policy steps after settling
    settle_steps: int = 10  # no-op steps (gripper open) before the policy's first call
    replan_steps: int = 5  # actions executed from each chunk
    env_seed: int = 7  # numpy's global generator, seeded once per task; episodes reset in order after it
    horizon: int = 1000  # LIBERO's env default (ControlEnv), settle steps included

    def __post_init__(self) -> None:
        if set(self.step_limits) != set(SUITE_TASKS):
            raise ValueError(f"protocol {self.name!r}: step limits for {sorted(SUITE_TASKS)}, got {self.step_limits}")

    def steps_run(self, suite: str, max_steps: int = 0) -> int:
        """Policy steps an episode of SUITE can take: the limit (MAX_STEPS overrides it), capped by the horizon."""
        return min(max_steps or self.step_limits[suite], self.horizon - self.settle_steps)

    def record(self, suites: list[str], max_steps: int = 0, replan: int = 0) -> dict:
        """What a report keeps of the protocol an evaluation ran under; MAX_STEPS / REPLAN are the run's overrides
        (0: none), recorded beside the protocol's own values."""
        return {
            "name": self.name,
            "source": self.source,
            "step_limits": {s: self.step_limits[s] for s in suites},
            "max_steps_override": max_steps,
            "steps_run": {s: self.steps_run(s, max_steps) for s in suites},
            "horizon": self.horizon,
            "settle_steps": self.settle_steps,
            "replan_steps": replan or self.replan_steps,
            "protocol_replan_steps": self.replan_steps,
            "replan_source": "protocol" if not replan or replan == self.replan_steps else "override",
            "env_seed": f"numpy's global generator seeded with {self.env_seed} once per task, episode k after k + 1 "
            "resets",
            "initial_states": "the official ones, episode k from state k",
        }


PROTOCOLS = {
    "acot": LiberoProtocol(
        "acot",
        "AgibotTech/ACoT-VLA examples/libero/main.py @ 64eb9bdc6e50e3505cf9e65ea398e9783d72d747",
        {"libero_spatial": 660, "libero_object": 840, "libero_goal": 900, "libero_10": 1560, "libero_90": 1200},
    ),
    "openpi": LiberoProtocol(
        "openpi",
        "Physical-Intelligence/openpi examples/libero/main.py @ 15a9616a00943ada6c20a0f158e3adb39df2ccac",
        {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
    ),
}
# Demonstration collection (split "train") caps episodes at the longest human demonstration plus a margin.
COLLECT_STEP_LIMITS = PROTOCOLS["openpi"].step_limits


def get_protocol(name: str) -> LiberoProtocol:
    """A protocol by name ("" for the default); an unknown name is an error listing the choices."""
    name = name or DEFAULT_PROTOCOL
    if name not in PROTOCOLS:
        raise ValueError(f"LIBERO protocol {name!r}: choose one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]
