"""The named input steps (acot.data.steps), each doing its one job, checked against hand-computed values; and
InputTransform as their composition, checking a frame once."""

import numpy as np
import pytest
import torch

from acot.config import make_config
from acot.data import steps
from acot.data.pipeline import InputTransform, model_steps
from acot.data.steps import Augment, Chunking, Compose, Images, Normalize, PadState, Prompt, Validate
from acot.data.transforms import ByteTokenizer, FeatureStats, Normalizer

STATE = "observation.state"
CAMS = {"base_0_rgb": "front"}  # the tiny model's wrist_0_rgb has no frame key: black and masked out


def normalizer() -> Normalizer:
    stats = {STATE: FeatureStats(np.array([1.0, 2.0]), np.array([2.0, 4.0]), np.array([-1.0, 0.0]), np.ones(2)),
             "action": FeatureStats(np.array([0.5]), np.array([0.5]), np.zeros(1), np.ones(1)),
             "coarse_actions": FeatureStats(np.array([1.0]), np.array([2.0]), np.zeros(1), np.ones(1))}  # fmt: skip
    return Normalizer(stats, "mean_std")


def good() -> dict:
    return {"front": np.full((20, 40, 3), 255, np.uint8), STATE: [3, 2.0], "prompt": "Pick_up", "extra": 1}


def test_validate_returns_the_checked_fields_only():
    v = Validate(("front",), STATE, 2)
    out = v(good())
    assert list(out) == ["front", STATE, "prompt"]  # "extra" dropped
    assert isinstance(out[STATE], np.ndarray) and out[STATE].tolist() == [3.0, 2.0]
    assert v.keys == ["front", STATE, "prompt"]
    assert Validate(("front",))({"front": good()["front"], "prompt": "x"}).keys() == {"front", "prompt"}


@pytest.mark.parametrize(
    "key, value, error, message",
    [
        ("front", None, KeyError, r"frame lacks \['front'\]; the policy reads \['front', 'observation.state'"),
        (STATE, None, KeyError, r"lacks \['observation.state'\]"),
        ("front", np.zeros((20, 40, 3), np.float32), ValueError, r"image 'front' must be uint8 .* got float32"),
        ("front", np.zeros((20, 40), np.uint8), ValueError, r"image 'front' must be uint8 \(h, w, 3\)"),
        ("front", np.zeros((0, 40, 3), np.uint8), ValueError, r"h, w > 0, got uint8 \(0, 40, 3\)"),
        ("front", [[[0, 0, 0]]], ValueError, "image 'front' must be uint8 .* got list"),
        (STATE, "ab", ValueError, r"state 'observation.state' must be a numeric vector of shape \(2,\), got str"),
        (STATE, [True, 1], ValueError, "must be a numeric vector"),
        (STATE, np.zeros(2, "datetime64[s]"), ValueError, r"\(integer or float\), got datetime64"),
        (STATE, np.zeros((1, 2)), ValueError, r"shape \(2,\) \(integer or float\), got float64 \(1, 2\)"),
        (STATE, np.zeros(3), ValueError, r"shape \(2,\), got float64 \(3,\): its normalization statistics have 2"),
        (STATE, np.array([0.0, np.inf]), ValueError, "'observation.state' must be finite, got NaN or infinite"),
        ("prompt", 3, ValueError, "prompt must be a string, got int"),
    ],
)
def test_validate_names_the_bad_key(key, value, error, message):
    frame = good()
    if value is None:
        del frame[key]
    else:
        frame[key] = value
    with pytest.raises(error, match=message):
        Validate(("front",), STATE, 2)(frame)


def test_validate_reads_tensors_and_any_length_without_statistics():
    frame = {"front": torch.zeros(4, 4, 3, dtype=torch.uint8), STATE: torch.arange(5), "prompt": ""}
    out = Validate(("front",), STATE)(frame)
    assert out["front"].shape == (4, 4, 3) and out[STATE].tolist() == [0, 1, 2, 3, 4]


def test_normalize_touches_its_keys_only():
    out = Normalize(normalizer(), (STATE,))({STATE: np.array([3.0, 6.0]), "prompt": "p"})
    np.testing.assert_allclose(out[STATE], [2 / (2 + 1e-6), 4 / (4 + 1e-6)])  # (x - mean) / (std + 1e-6)
    assert out["prompt"] == "p" and out[STATE].dtype == np.float64


def test_images_resize_with_pad_map_cameras_and_mask_the_missing_one():
    image = np.zeros((20, 40, 3), np.uint8)
    image[:, :, 0] = 255
    out = Images(CAMS, ("base_0_rgb", "wrist_0_rgb"), 8)({"front": image, "prompt": "p"})
    assert "front" not in out and out["prompt"] == "p"
    assert out["image_masks"] == {"base_0_rgb": True, "wrist_0_rgb": False}
    base = out["images"]["base_0_rgb"]
    assert base.shape == (3, 8, 8)
    # 20 x 40 -> 4 x 8 rows 2..5, black (-1) above and below; red 255 -> 1, the other channels 0 -> -1.
    assert (base[:, :2] == -1).all() and (base[:, 6:] == -1).all()
    assert (base[0, 2:6] == 1).all() and (base[1:, 2:6] == -1).all()
    assert (out["images"]["wrist_0_rgb"] == -1).all()


def test_augment_changes_present_cameras_only_and_takes_one_generator_per_camera():
    rng = np.random.default_rng(0)
    data = Images(CAMS, ("base_0_rgb", "wrist_0_rgb"), 16)({"front": rng.integers(0, 256, (16, 16, 3), np.uint8)})
    out = Augment("all_cameras", torch.Generator().manual_seed(3))(data)
    assert not torch.equal(out["images"]["base_0_rgb"], data["images"]["base_0_rgb"])
    assert torch.equal(out["images"]["wrist_0_rgb"], data["images"]["wrist_0_rgb"])  # masked out: untouched
    per_camera = Augment("all_cameras", {"base_0_rgb": torch.Generator().manual_seed(3)})(data)
    assert torch.equal(per_camera["images"]["base_0_rgb"], out["images"]["base_0_rgb"])


def test_prompt_writes_the_discretized_state_for_pi05_only():
    state = np.array([-1.0, 0.999])  # bins 0 and 255 of linspace(-1, 1, 257)[:-1]
    text = "Task: pick up, State: 0 255;\nAction: "
    ids = [1] + [b + 2 for b in text.encode()]  # ByteTokenizer: BOS 1, bytes + 2
    out = Prompt(ByteTokenizer(), 64, 258, "openpi", STATE)({"prompt": "pick_up", STATE: state})
    assert out["tokens"][: len(ids)].tolist() == ids and out["tokens"][len(ids) :].eq(0).all()
    assert out["token_mask"].sum() == len(ids) and out["prompt"] == "pick_up"
    pi0 = Prompt(ByteTokenizer(), 64, 258)({"prompt": "pick_up", STATE: state})
    assert pi0["tokens"][:9].tolist() == [1, *(b + 2 for b in b"pick up"), 10 + 2]  # the task, then "\n"


def test_pad_state_zero_pads_and_reads_no_state_when_told():
    out = PadState(STATE, 4)({STATE: np.array([0.5, -1.0])})
    assert out["state"].dtype == torch.float32 and out["state"].tolist() == [0.5, -1.0, 0.0, 0.0]
    assert PadState(None, 3)({STATE: np.ones(2)})["state"].tolist() == [0.0, 0.0, 0.0]


def test_chunking_cuts_deltas_normalizes_and_pads_both_chunks():
    actions = np.arange(10, dtype=np.float64)[:, None] * 10  # one action dim: 0, 10, ..., 90
    state = np.arange(10, dtype=np.float64)[:, None]
    chunking = Chunking("action", (3, 1), (2, 3), 2, "mask", (True,), normalizer())
    out = chunking(actions, state, row=7, episode_end=9)
    # head rows 7, 8, 8 (the last repeated, invalid under "mask"), minus state[7] = 7, then (x - 0.5) / 0.5.
    head = (np.array([70, 80, 80]) - 7 - 0.5) / (0.5 + 1e-6)
    np.testing.assert_allclose(out["actions"][:, 0], head, rtol=1e-6)
    assert out["actions"][:, 1].eq(0).all() and out["actions_valid"].tolist() == [True, True, False]
    ref = (np.array([70, 80]) - 7 - 1.0) / (2.0 + 1e-6)  # rows 7, min(10, 8); the reference's own statistics
    np.testing.assert_allclose(out["reference"][:, 0], ref, rtol=1e-6)
    assert out["reference_valid"].tolist() == [True, False]
    with pytest.raises(ValueError, match="acot stats"):
        Chunking("action", (3, 1), (2, 3), 2)(actions, state, 0, 9)


def test_input_transform_is_the_composition_and_validates_once(monkeypatch):
    model = make_config("pi05", "tiny")
    transform = InputTransform(model, normalizer(), CAMS, STATE, True)
    frame = {"front": np.random.default_rng(0).integers(0, 256, (30, 20, 3), np.uint8), STATE: [3, 6],
             "prompt": "pick"}  # fmt: skip
    calls = []
    check = Validate.__call__
    monkeypatch.setattr(Validate, "__call__", lambda self, f: calls.append(1) or check(self, f))
    sample = transform(frame)
    assert len(calls) == 1 and list(sample) == list(steps.SAMPLE_KEYS)
    by_hand = Compose((Validate(("front",), STATE, 2), Normalize(normalizer(), (STATE,)),
                       *model_steps(model, CAMS, STATE, ByteTokenizer())))(frame)  # fmt: skip
    for key in ("tokens", "token_mask", "state"):
        assert torch.equal(sample[key], by_hand[key])
    assert all(torch.equal(sample["images"][k], by_hand["images"][k]) for k in model.image_keys)
    assert transform.frame_keys == ["front", STATE, "prompt"]
    calls.clear()
    assert torch.equal(transform.prepare(transform.validate(frame))["tokens"], sample["tokens"])
    assert len(calls) == 1  # prepare does not check again
