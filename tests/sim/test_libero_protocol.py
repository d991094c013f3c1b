"""The LIBERO evaluation protocols against the official clients' own lines (tests/fixtures/official_libero_main/,
excerpts of examples/libero/main.py written by scripts/libero_protocol_excerpt.py), and how a protocol reaches an
evaluation's config and report. No simulator needed."""

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from acot.eval.report import protocol_text
from acot.eval.rollout import EvalConfig, episode_keys
from acot.sim import libero as lb
from acot.sim.libero_protocol import DEFAULT_PROTOCOL, PROTOCOLS, SUITE_TASKS

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "official_libero_main"
COMMITS = {"acot": "64eb9bdc6e50e3505cf9e65ea398e9783d72d747", "openpi": "15a9616a00943ada6c20a0f158e3adb39df2ccac"}


def _lines(name: str) -> tuple[str, dict[int, str]]:
    """-> (header, {line number in main.py: text})."""
    text = (FIXTURES / f"{name}_main.txt").read_text().splitlines()
    header = "\n".join(t for t in text if t.startswith("#"))
    body = {}
    for t in text:
        m = re.match(r"^\s*(\d+)\| ?(.*)$", t)
        if m:
            body[int(m.group(1))] = m.group(2)
    return header, body


def _number(expr: str):
    """The value of an arithmetic expression of literals ("220 * 3", "[0.0] * 6 + [-1.0]"); nothing else runs."""
    tree = ast.parse(expr.strip(), mode="eval")
    allowed = (ast.Expression, ast.BinOp, ast.Mult, ast.Add, ast.UnaryOp, ast.USub, ast.Constant, ast.List, ast.Load)
    bad = [type(n).__name__ for n in ast.walk(tree) if not isinstance(n, allowed)]
    assert not bad, f"not a literal expression: {expr!r} ({bad})"
    return eval(compile(tree, "<excerpt>", "eval"), {"__builtins__": {}})


def _field(body: dict[int, str], name: str) -> int:
    (value,) = [m.group(1) for t in body.values() if (m := re.match(rf"^\s*{name}: int = (\d+)", t))]
    return int(value)


def _line(body: dict[int, str], pattern: str) -> int:
    """The line number of the one line matching PATTERN."""
    found = [n for n, t in body.items() if re.search(pattern, t)]
    assert len(found) == 1, (pattern, found)
    return found[0]


def parse(name: str) -> dict:
    """The protocol as the official client's lines state it."""
    header, body = _lines(name)
    limits, suite = {}, None
    for n in sorted(body):
        m = re.match(r'^\s*(?:if|elif) args\.task_suite_name == "(\w+)":', body[n])
        if m:
            suite = m.group(1)
        elif suite and (m := re.match(r"^\s*max_steps = (.+)$", body[n])):
            limits[suite], suite = _number(m.group(1)), None
    (dummy,) = [m.group(1) for t in body.values() if (m := re.match(r"^LIBERO_DUMMY_ACTION = (.+)$", t))]
    return {"header": header, "body": body, "step_limits": limits, "settle_steps": _field(body, "num_steps_wait"),
            "replan_steps": _field(body, "replan_steps"), "env_seed": _field(body, "seed"),
            "settle_action": _number(dummy)}  # fmt: skip


@pytest.mark.parametrize("name", ["acot", "openpi"])
def test_the_protocol_table_is_the_official_clients(name):
    official, ours = parse(name), PROTOCOLS[name]
    assert COMMITS[name] in official["header"] and COMMITS[name] in ours.source
    assert official["step_limits"] == ours.step_limits and set(ours.step_limits) == set(SUITE_TASKS)
    assert official["settle_steps"] == ours.settle_steps
    assert official["replan_steps"] == ours.replan_steps
    assert official["env_seed"] == ours.env_seed
    np.testing.assert_array_equal(official["settle_action"], lb.SETTLE_ACTION)


@pytest.mark.parametrize("name", ["acot", "openpi"])
def test_the_official_clients_seed_once_per_task_and_reset_every_episode_in_order(name):
    """What the env's sequence (LiberoEnv._protocol_reset) follows: the env made and seeded per task, before the
    episode loop; a reset per episode; episode k from initial state k; settle steps on top of the step limit."""
    body = parse(name)["body"]
    task_loop = _line(body, r"^\s*for task_id in .*range\(num_tasks_in_suite\)")
    make_env = _line(body, r"= _get_libero_env\(task, \w+, args\.seed\)")
    episode_loop = _line(body, r"^\s*for episode_idx in .*range\(args\.num_trials_per_task\)")
    reset = _line(body, r"^\s*env\.reset\(\)$")
    init = _line(body, r"env\.set_init_state\(initial_states\[episode_idx\]\)")
    assert task_loop < make_env < episode_loop < reset < init
    seeded = _line(body, r"^\s*env\.seed\(seed\)")
    assert _line(body, r"^def _get_libero_env\(task, resolution, seed\):") < seeded
    settle_loop = _line(body, r"^\s*while t < max_steps \+ args\.num_steps_wait:")
    assert settle_loop < _line(body, r"if t < args\.num_steps_wait:")
    assert re.search(r"env\.step\(LIBERO_DUMMY_ACTION\)", "\n".join(body.values()))


def test_acot_runs_three_times_openpis_limits_capped_by_the_horizon():
    acot, openpi = PROTOCOLS["acot"], PROTOCOLS["openpi"]
    assert acot.step_limits == {s: 3 * n for s, n in openpi.step_limits.items()}
    assert DEFAULT_PROTOCOL == "acot"
    assert [acot.steps_run(s) for s in SUITE_TASKS] == [660, 840, 900, 990, 990]
    assert [openpi.steps_run(s) for s in SUITE_TASKS] == [220, 280, 300, 520, 400]
    assert acot.steps_run("libero_10", max_steps=12) == 12


def test_eval_configs_carry_the_protocol_and_reports_record_it():
    cfg = EvalConfig(sim="libero", tasks=("libero_spatial/0", "libero_10/1"))
    assert cfg.protocol == "acot" and cfg.replan == 5 and "protocol" in episode_keys(cfg)
    rec = cfg.protocol_record()
    assert rec["step_limits"] == {"libero_spatial": 660, "libero_10": 1560}
    assert rec["steps_run"] == {"libero_spatial": 660, "libero_10": 990}
    assert (rec["settle_steps"], rec["replan_steps"], rec["replan_source"]) == (10, 5, "protocol")
    assert rec["max_steps_override"] == 0
    assert "seeded with 7 once per task" in rec["env_seed"]
    text = protocol_text(rec)
    assert "Protocol acot (AgibotTech/ACoT-VLA" in text and "10 settle steps" in text and "libero_10 990" in text

    over = EvalConfig(sim="libero", tasks=("libero_goal/3",), protocol="openpi", replan=8, max_steps=12)
    rec = over.protocol_record()
    assert (rec["name"], rec["step_limits"], rec["steps_run"]) == ("openpi", {"libero_goal": 300}, {"libero_goal": 12})
    assert (rec["replan_steps"], rec["replan_source"], rec["max_steps_override"]) == (8, "override", 12)
    assert "--max-steps 12 overrides the protocol's libero_goal 300" in protocol_text(rec)
    assert "--replan overrides the protocol's 5" in protocol_text(rec)

    with pytest.raises(ValueError, match="LIBERO protocol 'paper': choose one of acot, openpi"):
        EvalConfig(sim="libero", protocol="paper")
    with pytest.raises(ValueError, match="at most 990"):
        EvalConfig(sim="libero", tasks=("libero_10/0",), max_steps=1000)
    with pytest.raises(ValueError, match="metaworld has one"):
        EvalConfig(tasks=("reach-v3",), protocol="acot")


def test_meta_world_configs_keep_their_episode_keys():
    """The grids' committed records key on EPISODE_KEYS of a Meta-World config: the protocol adds none there."""
    cfg = EvalConfig(tasks=("reach-v3",))
    assert cfg.protocol == "" and cfg.replan == 5 and "protocol" not in episode_keys(cfg)
    rec = cfg.protocol_record()
    assert (rec["name"], rec["settle_steps"], rec["steps_run"]) == ("metaworld", 0, {"every task": 200})


def test_saved_results_from_before_the_protocol_field(tmp_path):
    """A Meta-World results.json without a protocol is still reused; a LIBERO one is another protocol's episodes
    (an error naming it), never mixed in."""
    import dataclasses
    import json

    from acot.eval.rollout import evaluate_cached

    for cfg in (EvalConfig(tasks=("reach-v3",), episodes=1), EvalConfig(sim="libero", tasks=("libero_goal/0",))):
        folder = tmp_path / cfg.sim
        folder.mkdir()
        saved = json.loads(json.dumps({"config": dataclasses.asdict(cfg), "summary": {}, "episodes": []}))
        del saved["config"]["protocol"]
        (folder / "results.json").write_text(json.dumps(saved))
        if cfg.sim == "metaworld":
            assert evaluate_cached("unused", cfg, folder, progress=False) == saved
        else:
            with pytest.raises(ValueError, match=r"other \['protocol'\]"):
                evaluate_cached("unused", cfg, folder, progress=False)
