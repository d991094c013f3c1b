"""LIBERO adapter. The first tests run everywhere; those marked `libero` need the [libero] extra (make test-libero)."""

import sys

import numpy as np
import pytest

from acot.eval.rollout import EvalConfig
from acot.sim import libero as lb
from acot.sim.collect import CollectConfig
from acot.sim.perturb import DIMENSIONS, Perturbation
from tests.sim.frames import changed_keys


def test_task_names_expand_and_are_checked():
    assert lb.expand_tasks(["libero_goal"]) == tuple(f"libero_goal/{i}" for i in range(10))
    assert lb.expand_tasks(["libero_10/4", "libero_90/89"]) == ("libero_10/4", "libero_90/89")
    with pytest.raises(ValueError, match="suite must be one of"):
        lb.expand_tasks(["libero_kitchen"])
    with pytest.raises(ValueError, match="tasks 0-9"):
        lb.expand_tasks(["libero_spatial/10"])
    cfg = EvalConfig(sim="libero", tasks=("libero_object",))
    assert len(cfg.tasks) == 10 and cfg.image_size == 224 and cfg.cameras == lb.CAMERAS
    assert CollectConfig(sim="libero").tasks == lb.EXPERT_TASKS
    with pytest.raises(ValueError, match="simulator 'isaac'"):
        EvalConfig(sim="isaac")


def test_axis_angle_matches_a_reference_conversion():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for q in [*rng.normal(size=(20, 4)), np.array([0, 0, 0, 1.0]), np.array([1.0, 0, 0, 0])]:
        q = q / np.linalg.norm(q)
        q = q if q[3] >= 0 else -q  # the same rotation, angle in [0, pi]
        np.testing.assert_allclose(lb.quat2axisangle(q), Rotation.from_quat(q).as_rotvec(), atol=1e-6)


def test_paraphrases_are_new_wordings():
    text = "pick up the black bowl next to the ramekin and place it on the plate"
    out = lb.paraphrases(text)
    assert len(out) == 3 and len(set(out)) == 3 and text not in out
    assert out[0].startswith("grab the black bowl")


def test_missing_extra_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "libero", None)  # import libero -> ImportError
    with pytest.raises(ImportError, match=r"pip install 'acot-vla\[libero\]'"):
        lb.LiberoEnv("libero_spatial/0")


# ------------------------------------------------------------------------------------- with the simulator
libero = pytest.mark.libero
SIZE = 64
IMAGE, WRIST, STATE = "observation.images.image", "observation.images.wrist_image", "observation.state"


@pytest.fixture(scope="module")
def env():
    pytest.importorskip("libero.libero", reason=lb.INSTALL_HINT)
    e = lb.LiberoEnv("libero_spatial/0", "eval", image_size=SIZE)
    yield e
    e.close()


@libero
def test_env_renders_headless_with_openpi_conventions(env):
    frame = env.reset(0)
    assert set(frame) == {IMAGE, WRIST, STATE, "prompt"}
    assert frame["prompt"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    raw = env._obs
    for cam, key in zip(lb.CAMERAS, (IMAGE, WRIST), strict=True):
        img = frame[key]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and img.std() > 5
        np.testing.assert_array_equal(img, raw[f"{cam}_image"][::-1, ::-1])  # rotated by 180 degrees
    axis_angle = lb.quat2axisangle(raw["robot0_eef_quat"])
    want = np.concatenate([raw["robot0_eef_pos"], axis_angle, raw["robot0_gripper_qpos"]])
    np.testing.assert_allclose(frame[STATE], want, rtol=1e-6)
    assert env.elapsed == 0 and env.step_limit == 220  # settling steps do not count
    moved, ok = env.step(np.array([1.0, 0, 0, 0, 0, 0, -1]))
    assert not ok and env.elapsed == 1 and moved[STATE][0] > frame[STATE][0]  # +x action moves the hand +x
    with pytest.raises(ValueError, match="7 finite"):
        env.step(np.zeros(4))


@libero
def test_eval_episodes_start_from_the_official_initial_states(env):
    a, b = env.reset(3), env.reset(3)
    np.testing.assert_array_equal(a[IMAGE], b[IMAGE])
    c = env.reset(4)
    assert np.abs(a[IMAGE].astype(float) - c[IMAGE]).mean() > 0.5  # another layout


@libero
@pytest.mark.parametrize("task", ["libero_spatial/0", "libero_spatial/8"])
def test_scripted_expert_succeeds(task):
    from acot.sim.collect import run_expert

    env = lb.LiberoEnv(task, "train", render=False)
    wins = sum(run_expert(env, e) is not None for e in range(3))
    env.close()
    assert wins >= 0.9 * 3


EXPECTED = {
    "camera": {IMAGE},
    "robot": {IMAGE, WRIST, STATE},
    "language": {"prompt"},
    "light": {IMAGE, WRIST},
    "background": {IMAGE, WRIST},
    "noise": {IMAGE, WRIST},
    "layout": {IMAGE, WRIST},
}


@libero
def test_each_perturbation_changes_only_what_it_names(env):
    env.perturbation = None
    base = env.reset(2)
    objects = {k: v.copy() for k, v in env._obs.items() if k.endswith("_pos") and "robot0" not in k}  # world frame
    for dim in DIMENSIONS:
        env.perturbation = Perturbation(dim, 2, seed=7)
        first = env.reset(2)
        assert changed_keys(base, first, 1e-4) == EXPECTED[dim], dim
        moved = [k for k, v in objects.items() if np.abs(env._obs[k] - v).max() > 5e-3]
        assert bool(moved) == (dim == "layout"), (dim, moved)
        assert changed_keys(first, env.reset(2), 1e-4) == set(), dim  # deterministic
    env.perturbation = None
    assert changed_keys(base, env.reset(2), 1e-4) == set()  # every change undone


@libero
def test_collect_writes_a_lerobot_dataset_the_trainer_reads(tmp_path):
    from acot.data.reader import LeRobotDataset
    from acot.sim.collect import collect

    cfg = CollectConfig(out=str(tmp_path / "lib"), sim="libero", tasks=("libero_spatial/8",), episodes=1,
                        image_size=SIZE, workers=0)  # fmt: skip
    ds = LeRobotDataset(collect(cfg, progress=False))
    assert ds.camera_keys == [IMAGE, WRIST] and len(ds.episodes) == 1
    assert ds.episodes[0].task == "pick up the black bowl next to the plate and place it on the plate"
    assert ds.column("action").shape == (len(ds), 7) and ds.column(STATE).shape == (len(ds), 8)
    assert ds.image(IMAGE, 5).shape == (SIZE, SIZE, 3)
    assert set(np.unique(ds.column("action")[:, 6])) == {-1.0, 1.0}  # the gripper opens and closes


@libero
def test_rollout_runs_on_libero(tmp_path):
    from acot.eval.rollout import evaluate

    class Still:
        def infer(self, frame):
            assert frame[IMAGE].shape == (SIZE, SIZE, 3) and frame[STATE].shape == (8,)
            return {"actions": np.tile([0, 0, 0, 0, 0, 0, -1.0], (10, 1))}

    cfg = EvalConfig(sim="libero", tasks=("libero_spatial/1",), episodes=1, max_steps=12, videos=1,
                     image_size=SIZE)  # fmt: skip
    out = evaluate(Still(), cfg, tmp_path / "eval", progress=False)
    assert out["summary"]["overall"]["success_rate"] == 0 and out["episodes"][0]["length"] == 12
    assert (tmp_path / "eval" / "report.md").is_file()
