"""Evaluation harness: statistics on a scripted policy whose outcomes are known, and the report artifacts."""

import dataclasses
import json

import av
import numpy as np
import pytest

from acot.eval.rollout import EvalConfig, evaluate
from acot.eval.stats import mean_interval, summarize, wilson_interval
from acot.policy import ChunkBroker


class OraclePolicy:
    """Meta-World's scripted expert for the episodes in `good`, a frozen arm otherwise: known outcomes."""

    metadata = {"reference_shift": 2}

    def __init__(self, envs: dict, good: set[int]):
        self.envs, self.good, self.episode = envs, good, None

    def reset(self, seed: int) -> None:
        self.episode = seed % 100_003

    def infer(self, frame: dict) -> dict:
        env = self.envs[frame["prompt"]]
        action = env.expert_action() if self.episode in self.good else np.zeros(4, np.float32)
        return {"actions": action[None], "coarse_actions": np.repeat(action[None], 3, 0)}


def test_wilson_interval_matches_known_values():
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    m, lo, hi = mean_interval([0.5, 0.7, 0.6])  # sd 0.1, n 3, t(2) = 4.303
    assert (m, lo, hi) == pytest.approx((0.6, 0.6 - 4.303 * 0.1 / 3**0.5, 0.6 + 4.303 * 0.1 / 3**0.5))
    assert mean_interval([0.6, 0.6]) == pytest.approx((0.6, 0.6, 0.6)) and mean_interval([0.4]) == (0.4, 0.4, 0.4)


def test_broker_replans_on_schedule():
    calls = []

    class Counting:
        def infer(self, frame):
            calls.append(frame["t"])
            return {"actions": np.arange(10)[:, None] + 100 * len(calls)}

    broker = ChunkBroker(Counting(), replan=3)
    actions = [broker.act({"t": t})[0][0] for t in range(7)]
    assert calls == [0, 3, 6] and actions == [100, 101, 102, 200, 201, 202, 300]


def test_evaluation_statistics_on_known_outcomes(tmp_path, monkeypatch):
    from acot.eval import rollout
    from acot.sim import metaworld as mw

    envs = {}
    real_env = rollout.make_env

    def tracked(cfg, task):  # the oracle needs the env's raw state, which a frame does not carry
        env = real_env(cfg, task)
        envs[mw.instructions(task)[0]] = env
        return env

    monkeypatch.setattr(rollout, "make_env", tracked)
    good = {0, 2, 3}
    cfg = EvalConfig(tasks=("reach-v3", "drawer-close-v3"), episodes=4, max_steps=120, videos=1, image_size=48)
    out = evaluate(OraclePolicy(envs, good), cfg, tmp_path / "report", progress=False)
    s = out["summary"]
    for task in cfg.tasks:
        assert s["tasks"][task]["successes"] == 3 and s["tasks"][task]["episodes"] == 4
        assert s["tasks"][task]["ci95"] == pytest.approx(list(wilson_interval(3, 4)))
    assert s["overall"]["success_rate"] == 0.75
    failed = [r for r in out["episodes"] if not r["success"]]
    assert [r["episode"] for r in failed] == [1, 1] and all(r["length"] == 120 for r in failed)
    assert summarize(out["episodes"]) == s
    # Report artifacts: markdown table, results.json, a decodable MP4 and a plot per recorded episode.
    folder = tmp_path / "report"
    assert "| reach-v3 | 75.0% |" in (folder / "report.md").read_text()
    saved = json.loads((folder / "results.json").read_text())
    assert saved["summary"]["overall"]["successes"] == 6
    for task in cfg.tasks:
        with av.open(str(folder / f"videos/{task}_ep000.mp4")) as video:
            frames = [f for f in video.decode(video=0)]
        assert len(frames) == out["episodes"][0 if task == "reach-v3" else 4]["length"] + 1
        assert frames[0].width == 2 * 48
        assert (folder / f"plots/{task}_ep000.png").read_bytes()[:4] == b"\x89PNG"


def test_robustness_table_covers_seven_dimensions_and_resumes(tmp_path):
    from acot.eval.robustness import COLUMNS, robustness, robustness_table

    class Frozen:
        metadata = {}

        def infer(self, frame):
            return {"actions": np.zeros((5, 4), np.float32)}

    cfg = EvalConfig(tasks=("reach-v3",), episodes=1, max_steps=5, videos=0, image_size=32)
    rates = robustness(Frozen(), cfg, tmp_path, level=1, progress=False)
    assert set(rates) == {"clean", *COLUMNS} and all(r == 0.0 for r in rates.values())
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["clean", *COLUMNS])
    saved = json.loads((tmp_path / "camera/results.json").read_text())
    saved["summary"]["overall"]["success_rate"] = 1.0
    (tmp_path / "camera/results.json").write_text(json.dumps(saved))
    assert robustness(Frozen(), cfg, tmp_path, level=1, progress=False)["camera"] == 1.0  # read back, not rerun
    table = robustness_table({"frozen": rates})
    assert table.splitlines()[0].split("|")[2].strip() == "Clean" and "| frozen | 0.0 |" in table


def test_repack_renames_the_simulator_keys_the_policy_reads(tmp_path):
    """A policy trained on a dataset that names the cameras and state otherwise gets them under its own keys."""
    seen = []

    class Renamed:
        metadata = {"reference_shift": 2, "frame_keys": ["image", "state", "prompt"]}

        def infer(self, frame):
            seen.append(sorted(frame))
            return {"actions": np.zeros((5, 4), np.float32)}

    repack = {"observation.images.corner2": "image", "observation.state": "state"}
    cfg = EvalConfig(tasks=("reach-v3",), episodes=1, max_steps=6, videos=1, image_size=32, repack=repack)
    evaluate(Renamed(), cfg, tmp_path / "eval", progress=False)
    assert seen and all(keys == ["image", "observation.images.gripperPOV", "prompt", "state"] for keys in seen)
    bad = EvalConfig(tasks=("reach-v3",), episodes=1, max_steps=6, videos=0, image_size=32, repack={"image": "x"})
    with pytest.raises(ValueError, match=r"--repack renames \['image'\], which the metaworld frames lack"):
        evaluate(Renamed(), bad, None, progress=False)
    plain = dataclasses.replace(bad, repack={})
    with pytest.raises(ValueError, match=r"the policy reads \['image', 'state'\], which the metaworld frames do not"):
        evaluate(Renamed(), plain, None, progress=False)


def test_an_evaluation_sees_the_images_of_an_eagerly_rendered_one(monkeypatch):
    """Evaluation envs render lazily (sim.frames); a policy that acts on the pixels runs the same episodes, frame
    by frame, as with every frame rendered."""
    from acot.eval import rollout

    class Pixels:
        metadata = {"reference_shift": 2}

        def __init__(self):
            self.seen = []

        def infer(self, frame):
            assert type(frame) is dict  # a policy gets plain dicts, lazy frames or not
            means = [float(frame[k].mean()) for k in sorted(frame) if k.startswith("observation.images.")]
            self.seen.append([frame[k].tobytes() for k in sorted(frame) if k.startswith("observation.images.")])
            action = np.array([np.sin(means[0]), np.cos(means[1]), np.sin(means[0] + means[1]), 0.0], np.float32)
            return {"actions": np.repeat(action[None], 5, 0)}

    cfg = EvalConfig(tasks=("reach-v3",), episodes=2, max_steps=23, videos=0, image_size=32)
    lazy_policy = Pixels()
    lazy = evaluate(lazy_policy, cfg, None, progress=False)
    real = rollout.make_env
    monkeypatch.setattr(rollout, "make_env", lambda cfg, task: real(cfg, task, lazy_images=False))
    eager_policy = Pixels()
    eager = evaluate(eager_policy, cfg, None, progress=False)
    assert len(lazy_policy.seen) == 2 * 5 and lazy_policy.seen == eager_policy.seen
    ends = [[(e["success"], e["length"], e["jumps"]) for e in out["episodes"]] for out in (lazy, eager)]
    assert ends[0] == ends[1]
