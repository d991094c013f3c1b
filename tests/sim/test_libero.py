"""LIBERO adapter. The first tests run everywhere; those marked `libero` need the [libero] extra (make test-libero)."""

import json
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
    assert env.elapsed == 0 and env.step_limit == 660  # the acot protocol's libero_spatial limit; settling is apart
    moved, ok = env.step(np.array([1.0, 0, 0, 0, 0, 0, -1]))
    assert not ok and env.elapsed == 1 and moved[STATE][0] > frame[STATE][0]  # +x action moves the hand +x
    with pytest.raises(ValueError, match="7 finite"):
        env.step(np.zeros(4))


def _official_episodes(task: str, episodes: int, size: int) -> list[dict]:
    """Episodes as the official clients start them (examples/libero/main.py of ACoT-VLA and openpi): LIBERO's env
    made with its defaults (hard resets), seeded with 7 once, then per episode reset, initial state k, 10 no-op
    steps. -> per episode: the observation after settling and the model's body positions (fixtures included)."""
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite_name, index = task.split("/")
    suite = benchmark.get_benchmark_dict()[suite_name]()
    info, init = suite.get_task(int(index)), suite.get_task_init_states(int(index))
    bddl = f"{get_libero_path('bddl_files')}/{info.problem_folder}/{info.bddl_file}"
    official = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=size, camera_widths=size)
    official.seed(7)
    out = []
    for k in range(episodes):
        official.reset()
        obs = official.set_init_state(init[k])
        for _ in range(10):
            obs, _, _, _ = official.step([0.0] * 6 + [-1.0])
        out.append(
            {
                "obs": {name: np.copy(v) for name, v in obs.items()},
                "body_pos": official.sim.model._model.body_pos.copy(),
            }
        )
    official.close()
    return out


@libero
def test_protocol_episodes_are_the_official_clients_episodes(env):
    """Seed, initial state and settling against LIBERO driven as the official clients drive it: episode k of a
    task equals theirs, in order or not, whatever else draws from numpy's global generator in between."""
    want = _official_episodes("libero_spatial/0", 2, SIZE)
    assert np.abs(want[0]["body_pos"] - want[1]["body_pos"]).max() > 1e-3  # the sequence moves the fixtures
    env.perturbation = None
    for k in (1, 0, 1):  # out of order (replayed from the seed), from the seed, in order
        np.random.rand(17)
        frame = env.reset(k)
        np.testing.assert_array_equal(env.model.body_pos, want[k]["body_pos"])
        for key in ("robot0_eef_pos", "robot0_gripper_qpos", "akita_black_bowl_1_pos", "plate_1_pos"):
            np.testing.assert_allclose(env._obs[key], want[k]["obs"][key], atol=1e-9, err_msg=f"episode {k} {key}")
        np.testing.assert_array_equal(frame[IMAGE], want[k]["obs"]["agentview_image"][::-1, ::-1])


@libero
def test_a_protocol_rollout_settles_first_and_seeds_with_7(env, monkeypatch):
    """10 no-op steps before the policy's first call, the step limit the run was configured with (an override,
    recorded), LIBERO's horizon counting the settle steps as in the official clients, and numpy seeded with 7."""
    import inspect

    from libero.libero.envs.env_wrapper import ControlEnv

    from acot.eval.rollout import run_episode
    from acot.sim.libero_protocol import PROTOCOLS

    assert inspect.signature(ControlEnv.__init__).parameters["horizon"].default == PROTOCOLS["acot"].horizon == 1000
    actions, seeds, first_call = [], [], []
    step, seed = env.env.step, env.env.seed
    monkeypatch.setattr(env.env, "step", lambda a: (actions.append(np.asarray(a, dtype=float)), step(a))[1])
    monkeypatch.setattr(env.env, "seed", lambda s: (seeds.append(s), seed(s))[1])

    class Zero:
        def infer(self, frame):
            first_call.append(first_call[0] if first_call else len(actions))
            return {"actions": np.zeros((10, 7))}

    env.perturbation = None
    cfg = EvalConfig(sim="libero", tasks=("libero_spatial/0",), episodes=3, max_steps=7, image_size=SIZE)
    assert cfg.protocol == "acot" and cfg.replan == 5 and env.step_limit == 660
    for k in range(3):
        actions.clear(), first_call.clear()
        result = run_episode(env, Zero(), k, cfg, record=False)
        assert result["step_limit"] == 7 and result["length"] == 7 and len(actions) == 10 + 7
        assert first_call[0] == 10 and len(first_call) == 2  # replanned after 5 actions
        np.testing.assert_array_equal(np.stack(actions[:10]), np.tile(lb.SETTLE_ACTION, (10, 1)))
    assert seeds and set(seeds) == {7}
    assert cfg.protocol_record()["steps_run"] == {"libero_spatial": 7}
    assert EvalConfig(sim="libero", tasks=("libero_spatial/0",)).protocol_record()["steps_run"] == {
        "libero_spatial": 660
    }

    monkeypatch.setattr(env.env.env, "horizon", 10 + 4)  # the horizon counts the settle steps
    env.reset(0)
    for _ in range(4):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="terminated episode"):
        env.step(np.zeros(7))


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
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["config"]["protocol"] == "acot" and saved["episodes"][0]["step_limit"] == 12
    assert saved["protocol"]["step_limits"] == {"libero_spatial": 660} and saved["protocol"]["max_steps_override"] == 12
    assert "Protocol acot" in (tmp_path / "eval" / "report.md").read_text()


@libero
def test_a_policy_trained_on_openpi_libero_keys_evaluates_with_repack(tmp_path):
    """README's paper block at the tiny size: physical-intelligence/libero names its features image, wrist_image,
    state and actions; training maps them onto the model's cameras, evaluation renames the adapter's keys."""
    from acot import cli
    from acot.data.writer import LeRobotWriter

    image = {"dtype": "image", "shape": [32, 32, 3], "names": ["height", "width", "channel"]}
    features = {"image": image, "wrist_image": image, "state": {"dtype": "float32", "shape": [8], "names": None},
                "actions": {"dtype": "float32", "shape": [7], "names": None}}  # fmt: skip
    writer = LeRobotWriter(tmp_path / "libero", fps=10, features=features, video=False)
    rng = np.random.default_rng(0)
    for n in (12, 15):
        frames = {"image": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
                  "wrist_image": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
                  "state": rng.normal(size=(n, 8)).astype(np.float32),
                  "actions": rng.normal(size=(n, 7)).astype(np.float32)}  # fmt: skip
        writer.add_episode(frames, task="put the bowl on the plate")
    writer.finalize()
    root, run = str(tmp_path / "libero"), str(tmp_path / "run")
    cli.main(["stats", "--root", root, "--state-key", "state", "--action-key", "actions"])
    cli.main(["train", "tiny", "--data.root", root, "--data.cameras", "base_0_rgb", "image", "wrist_0_rgb",
              "wrist_image", "--data.state-key", "state", "--data.action-key", "actions", "--steps", "2",
              "--batch-size", "2", "--save-every", "2", "--model.max-token-len", "160", "--out-dir", run])  # fmt: skip
    out = str(tmp_path / "eval")
    args = ["eval", run, "--sim", "libero", "--tasks", "libero_spatial/0", "--episodes", "1", "--max-steps", "6",
            "--videos", "0", "--workers", "1", "--image-size", str(SIZE), "--out", out]  # fmt: skip
    with pytest.raises(ValueError, match=r"the policy reads \['image', 'state', 'wrist_image'\]"):
        cli.main(args)
    cli.main([*args, "--repack", "observation.images.image", "image", "observation.images.wrist_image",
              "wrist_image", "observation.state", "state"])  # fmt: skip
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["config"]["protocol"] == "acot" and saved["episodes"][0]["length"] == 6
