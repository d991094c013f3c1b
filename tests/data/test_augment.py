"""Training augmentation as openpi's preprocess_observation (src/openpi/models/model.py) runs it through augmax:
RandomCrop(int(w * 0.95), int(h * 0.95)) + Resize + Rotate((-5, 5)) only for cameras without "wrist" in their
name, then ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5) (hue 0.1 and p=0.5 by default) for all."""

import math

import numpy as np
import pytest
import torch

from acot.config import make_config
from acot.data.pipeline import InputTransform
from acot.data.transforms import FeatureStats, Normalizer, crop_resize_rotate, jitter_colors, rgb_to_hsv

SIZE = 112  # the tiny model's image size: 95% per side is 106 px, 95% of the area (the old crop) 109 px


def checkerboard() -> np.ndarray:
    """Two colours in 8 px blocks: a pointwise colour map keeps exactly two colours, any resampling mixes them."""
    yy, xx = np.mgrid[:SIZE, :SIZE]
    board = ((yy // 8 + xx // 8) % 2).astype(bool)
    return np.where(board[..., None], [200, 60, 30], [20, 90, 180]).astype(np.uint8)


def transform(style: str = "openpi") -> InputTransform:
    model = make_config("acot", "tiny")  # cameras base_0_rgb, wrist_0_rgb
    stats = {"observation.state": FeatureStats(np.zeros(1), np.ones(1), -np.ones(1), np.ones(1))}
    cams = {"base_0_rgb": "front", "wrist_0_rgb": "wrist"}
    return InputTransform(model, Normalizer(stats), cams, "observation.state", False, augment_style=style)


def augmented(seed: int, style: str = "openpi") -> dict[str, torch.Tensor]:
    frame = {"front": checkerboard(), "wrist": checkerboard(), "prompt": "reach"}
    return transform(style)(frame, torch.Generator().manual_seed(seed))["images"]


def colours(img: torch.Tensor) -> int:
    return len(torch.unique(img.reshape(3, -1).T, dim=0))


def test_wrist_cameras_get_no_crop_or_rotation():
    original = transform()({"front": checkerboard(), "wrist": checkerboard(), "prompt": "reach"})["images"]
    for seed in range(4):
        images = augmented(seed)
        # Colour jitter only: a pointwise map, so every block keeps its place and the two colours stay two.
        board = torch.from_numpy(checkerboard()[..., 0] > 100)
        wrist = images["wrist_0_rgb"]
        assert wrist[:, board].unique(dim=1).shape[1] == 1 and wrist[:, ~board].unique(dim=1).shape[1] == 1
        assert colours(images["base_0_rgb"]) > 2  # resampled (cropped, resized, rotated)
        assert not torch.equal(images["base_0_rgb"], original["base_0_rgb"])


def test_all_cameras_style_augments_every_camera():
    assert colours(augmented(0, "all_cameras")["wrist_0_rgb"]) > 2


def test_colour_jitter_applies_to_about_half_the_images():
    original = transform()({"front": checkerboard(), "wrist": checkerboard(), "prompt": "reach"})["images"]
    same = [torch.allclose(augmented(seed)["wrist_0_rgb"], original["wrist_0_rgb"], atol=1e-5) for seed in range(60)]
    assert 15 <= sum(same) <= 45  # augmax's default p=0.5; the old jitter changed every image


def test_crop_is_95_percent_per_side():
    ramp = torch.arange(SIZE, dtype=torch.float32).repeat(3, SIZE, 1) / SIZE  # "c h w", value = column / SIZE
    out = crop_resize_rotate(ramp, dy=0.0, dx=0.0, angle=0.0)
    inner = out[0, SIZE // 2, 10:-10] * SIZE
    slope = (inner[-1] - inner[0]) / (len(inner) - 1)
    assert slope.item() == pytest.approx(int(SIZE * 0.95) / SIZE, abs=1e-4)  # 106 / 112, not 109 / 112
    # A centred crop keeps the centre; an offset of 3 px moves the sampled window by 3 px.
    shifted = crop_resize_rotate(ramp, dy=0.0, dx=3.0, angle=0.0)
    np.testing.assert_allclose((shifted - out)[0, :, 20:-20] * SIZE, 3.0, atol=1e-4)


def test_rotation_turns_about_the_centre_and_fills_black():
    img = torch.ones(3, SIZE, SIZE)
    out = crop_resize_rotate(img, 0.0, 0.0, math.radians(5.0))
    assert out[:, SIZE // 2, SIZE // 2].tolist() == pytest.approx([1, 1, 1])
    assert out[:, 0, 0].max() < 0.5  # the corner rotates in from outside the image: zeros, not the border


def test_jitter_amounts_follow_augmax():
    black, white = torch.zeros(3, 1, 1), torch.ones(3, 1, 1)
    # brightness b >= 0: v -> v (1 - b) + b; b < 0: v -> v (1 + b)
    assert jitter_colors(black, 0.3, 0.0, 0.0).flatten().tolist() == pytest.approx([0.3] * 3)
    assert jitter_colors(white, -0.3, 0.0, 0.0).flatten().tolist() == pytest.approx([0.7] * 3)
    # contrast: slope tan((c + 1) pi / 4) through 0.5, a bijection of [0, 1]
    grey = torch.linspace(0, 1, 11).repeat(3, 1)[:, None, :]
    out = jitter_colors(grey, 0.0, 0.4, 0.0)[0, 0]
    assert out[5].item() == pytest.approx(0.5) and out[0].item() == pytest.approx(0) and out[-1].item() == 1
    assert (out[6] - out[5]).item() == pytest.approx(0.1 * math.tan(1.4 * math.pi / 4), rel=1e-4)
    # hue turns by a fraction of the colour wheel; saturation is kept (augmax's saturation step has no effect)
    red = torch.tensor([0.8, 0.2, 0.2]).view(3, 1, 1)
    assert jitter_colors(red, 0.0, 0.0, 1 / 3).flatten().tolist() == pytest.approx([0.2, 0.8, 0.2], abs=1e-6)
    _, sat, _ = rgb_to_hsv(jitter_colors(red, 0.2, 0.3, 0.05))
    assert sat.item() == pytest.approx(rgb_to_hsv(red)[1].item())
