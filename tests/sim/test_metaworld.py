"""Meta-World adapter: headless rendering, scripted experts, collected datasets, perturbations."""

import subprocess
import sys

import numpy as np
import pytest

from acot.data.reader import LeRobotDataset
from acot.sim import collect as collect_mod
from acot.sim import metaworld as mw
from acot.sim.collect import CollectConfig, collect
from acot.sim.perturb import DIMENSIONS, Perturbation
from tests.sim.frames import changed_keys

SIZE = 64
# The subprocess tests' deadline: a fresh MuJoCo process finishes in seconds alone, so it catches a hang, and
# a suite run beside a training (4.6x slower) still passes it.
DEADLINE_S = 300


@pytest.fixture(scope="module")
def env():
    e = mw.MetaWorldEnv("reach-v3", "train", image_size=SIZE)
    yield e
    e.close()


def test_env_renders_headless(env):
    frame = env.reset(0)
    assert set(frame) == {"observation.images.corner2", "observation.images.gripperPOV", "observation.state", "prompt"}
    for cam in env.cameras:
        img = frame[mw.camera_key(cam)]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and img.std() > 5  # a real picture
    assert frame["observation.state"].shape == (4,) and frame["prompt"] == "reach the goal position"
    nxt, _ = env.step(np.array([1.0, 0, 0, 0]))
    assert not np.allclose(nxt["observation.state"], frame["observation.state"])
    with pytest.raises(ValueError, match="4 finite"):
        env.step(np.array([np.nan, 0, 0, 0]))


def test_corner_camera_is_turned_upright(env):
    env.reset(0)
    raw = env.renderer
    raw.update_scene(env.env.data, camera="corner2")
    upside_down = raw.render()
    np.testing.assert_array_equal(env.render("corner2"), upside_down[::-1, ::-1])


def test_splits_use_different_configurations():
    train = mw.MetaWorldEnv("reach-v3", "train", render=False)
    test = mw.MetaWorldEnv("reach-v3", "eval", render=False)
    heldout = mw.MetaWorldEnv("reach-v3", "heldout", render=False)

    def layouts(env):
        out = []
        for i in range(50):
            env.reset(i)
            out.append(np.asarray(env.env._last_rand_vec).copy())
        return np.stack(out)

    a, b, c = layouts(train), layouts(test), layouts(heldout)
    for x in (a, b, c):
        assert len(np.unique(x.round(4), axis=0)) == 50  # 50 distinct goal positions per split
    for x, y in ((a, b), (a, c), (b, c)):  # no split shares a configuration with another
        assert np.abs(x[:, None] - y[None]).max(-1).min() > 1e-4
    with pytest.raises(ValueError, match="choose one of train, eval, heldout"):
        mw.MetaWorldEnv("reach-v3", "test", render=False)


@pytest.mark.parametrize("task", mw.DEFAULT_TASKS)
def test_scripted_expert_succeeds(task):
    env = mw.MetaWorldEnv(task, "train", render=False)
    wins = sum(collect_mod.run_expert(env, e) is not None for e in range(5))
    assert wins >= 0.9 * 5


def test_collect_writes_a_lerobot_dataset_and_resumes(tmp_path, monkeypatch):
    cfg = CollectConfig(out=str(tmp_path / "mw"), tasks=("reach-v3", "drawer-close-v3"), episodes=2,
                        image_size=SIZE, workers=0)  # fmt: skip
    # An interrupted run left one finished episode behind: it must be reused, not recollected.
    collect_mod._collect_one((cfg, "reach-v3", 0, str(tmp_path / "mw.parts")))
    calls = []
    real = collect_mod.run_expert
    monkeypatch.setattr(collect_mod, "run_expert", lambda env, e: calls.append((env.task, e)) or real(env, e))
    root = collect(cfg, progress=False)
    assert ("reach-v3", 0) not in calls and len(calls) == 3
    ds = LeRobotDataset(root)
    assert [e.task for e in ds.episodes] == ["reach the goal position"] * 2 + ["close the drawer"] * 2
    assert ds.camera_keys == ["observation.images.corner2", "observation.images.gripperPOV"]
    assert ds.image("observation.images.corner2", 3).shape == (SIZE, SIZE, 3)
    assert ds.column("action").shape == (len(ds), 4) and ds.column("observation.state").shape == (len(ds), 4)
    # Same as a direct expert rollout of episode 1 (deterministic, and the video decodes to what was rendered).
    env = mw.MetaWorldEnv("reach-v3", "train", image_size=SIZE)
    frames = real(env, 1)
    ep = ds.episodes[1]
    np.testing.assert_allclose(ds.column("action")[ep.start : ep.start + ep.length], frames["action"], atol=1e-6)
    decoded = ds.image("observation.images.gripperPOV", ep.start + 4).astype(float)
    assert np.abs(decoded - frames["observation.images.gripperPOV"][4]).mean() < 6  # lossy video, crf 18
    assert not (tmp_path / "mw.parts").exists()
    with pytest.raises(FileExistsError):
        collect(cfg, progress=False)


CORNER, WRIST, STATE = "observation.images.corner2", "observation.images.gripperPOV", "observation.state"
EXPECTED = {
    "camera": {CORNER},
    "robot": {CORNER, WRIST, STATE},
    "language": {"prompt"},
    "light": {CORNER, WRIST},
    "background": {CORNER, WRIST},
    "noise": {CORNER, WRIST},
    "layout": {CORNER, WRIST},
}


@pytest.mark.parametrize("dim", DIMENSIONS)
def test_each_perturbation_changes_only_what_it_names(dim):
    clean = mw.MetaWorldEnv("push-v3", "eval", image_size=SIZE)
    base = clean.reset(3)
    perturbed = mw.MetaWorldEnv("push-v3", "eval", image_size=SIZE, perturbation=Perturbation(dim, 2, seed=7))
    assert changed_keys(base, perturbed.reset(3)) == EXPECTED[dim]
    # Deterministic, and undone on the next reset of an unperturbed env state.
    again = mw.MetaWorldEnv("push-v3", "eval", image_size=SIZE, perturbation=Perturbation(dim, 2, seed=7))
    assert changed_keys(perturbed.reset(3), again.reset(3)) == set()
    perturbed.perturbation = None
    assert changed_keys(base, perturbed.reset(3)) == set()


def test_perturbation_specs_are_checked():
    assert str(Perturbation.parse("camera:3")) == "camera:3"
    assert Perturbation.parse("light").level == 2
    with pytest.raises(ValueError, match="choose one of"):
        Perturbation.parse("gravity:1")
    with pytest.raises(ValueError, match="level"):
        Perturbation.parse("camera:9")


def test_renders_headless_without_mujoco_gl_set():
    """The conftest sets MUJOCO_GL; a user's shell does not. Any entry point into acot.sim must still render."""
    import os

    code = ("from acot.eval.rollout import EvalConfig, make_env\n"
            "env = make_env(EvalConfig(tasks=('reach-v3',), image_size=32), 'reach-v3')\n"
            "print(env.reset(0)['observation.images.corner2'].std() > 5)")  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=DEADLINE_S)
    assert out.stdout.strip().splitlines()[-1:] == ["True"], out.stderr[-2000:]


def test_layout_shift_never_makes_metaworld_resets_hang():
    rng = np.random.default_rng(0)
    low, high = np.array([-0.1, 0.8, 0.05, -0.1, 0.8, 0.05]), np.array([0.1, 0.9, 0.3, 0.1, 0.9, 0.3])
    for _ in range(300):
        vec = rng.uniform(low, high)
        before = np.linalg.norm(vec[:2] - vec[-3:-1])
        out = mw.shift_layout(vec, low, high, 3, rng)
        assert np.linalg.norm(out[:2] - out[-3:-1]) >= min(before, 0.26) - 1e-12
    # The evaluation episodes that hung a robustness run before the guard, in a subprocess with a deadline.
    code = ("from acot.sim.metaworld import MetaWorldEnv\nfrom acot.sim.perturb import Perturbation\n"
            "for task in ('reach-v3', 'button-press-topdown-v3'):\n"
            "    env = MetaWorldEnv(task, 'eval', render=False, perturbation=Perturbation('layout', 2))\n"
            "    for e in range(10): env.reset(e)\nprint('done')")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=DEADLINE_S)
    assert out.stdout.strip().endswith("done"), out.stderr[-2000:]


def test_an_env_left_open_exits_without_egl_tracebacks():
    """MuJoCo terminates its EGL display at exit; a renderer freed after that prints EGLError tracebacks."""
    code = (
        "from acot.sim import metaworld as mw\n"
        "env = mw.MetaWorldEnv('reach-v3', 'train', image_size=32)\n"
        "env.reset(0)\n"
        "print('done')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=DEADLINE_S)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "done"
    assert "Exception ignored" not in out.stderr and "EGLError" not in out.stderr, out.stderr


def test_lazy_frames_hold_the_eager_images_and_render_only_what_is_read():
    """An evaluation's frames render on first read: the images equal an eagerly rendered twin's at the same step,
    only the read ones are rendered, and a read after the env has stepped on is an error."""
    from acot.sim.frames import LazyFrame

    eager = mw.MetaWorldEnv("pick-place-v3", "eval", image_size=SIZE)
    lazy = mw.MetaWorldEnv("pick-place-v3", "eval", image_size=SIZE, lazy_images=True)
    renders = []
    real_render = lazy.render
    lazy.render = lambda camera: renders.append(camera) or real_render(camera)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(12, 4))
    try:
        for episode in (3, 4):
            a, b = eager.reset(episode), lazy.reset(episode)
            for t in range(len(actions) + 1):
                assert isinstance(b, LazyFrame) and list(b) == list(a)
                if t % 5 == 0:  # the steps a rollout with replan 5 reads
                    for key in a:
                        np.testing.assert_array_equal(np.asarray(b[key]), np.asarray(a[key]), err_msg=f"{key} {t}")
                if t < len(actions):
                    (a, _), (b, _) = eager.step(actions[t]), lazy.step(actions[t])
        assert len(renders) == 2 * 2 * 3  # episodes x cameras x steps read
        stale = lazy.reset(0)
        renamed = stale.renamed({"observation.images.corner2": "image"})
        assert list(renamed)[0] == "image" and "observation.images.corner2" not in renamed
        lazy.step(actions[0])
        with pytest.raises(RuntimeError, match=r"'image' read after the simulator moved on"):
            renamed["image"]
        assert stale["prompt"] == lazy.prompt and stale["observation.state"].shape == (4,)  # the rest stays readable
        lazy.perturbation = eager.perturbation = Perturbation.parse("noise:2", 0)
        a, b = eager.reset(1), lazy.reset(1)  # image noise draws per rendered frame: rendered eagerly
        assert type(b) is dict and all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)
    finally:
        eager.close()
        lazy.close()
