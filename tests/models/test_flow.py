import torch

from acot.models.flow import euler_times, interpolate, masked_mse, sample_time, sincos_time_embedding, velocity_target


def test_time_distribution_is_scaled_beta_1p5_1():
    t = sample_time(200_000, generator=torch.Generator().manual_seed(0))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, P(x < 0.5) = 0.5 ** 1.5
    torch.testing.assert_close(t.mean(), torch.tensor(0.6 * 0.999 + 0.001), atol=3e-3, rtol=0)
    frac = ((t - 0.001) / 0.999 < 0.5).float().mean()
    torch.testing.assert_close(frac, torch.tensor(0.5**1.5), atol=3e-3, rtol=0)


def test_interpolation_endpoints_and_velocity():
    a, n = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    torch.testing.assert_close(interpolate(a, n, torch.ones(3)), n)
    torch.testing.assert_close(interpolate(a, n, torch.zeros(3)), a)
    # Euler integration of the true (constant) velocity from noise at t=1 lands exactly on the data.
    x = n.clone()
    for _t, dt in euler_times(7):
        x = x - dt * velocity_target(a, n)
    torch.testing.assert_close(x, a, rtol=1e-5, atol=1e-5)
    assert [round(t, 6) for t, _ in euler_times(4)] == [1.0, 0.75, 0.5, 0.25]


def test_masked_mse_ignores_padding_and_masked_dims():
    pred, target = torch.zeros(2, 3, 4), torch.ones(2, 3, 4)
    valid = torch.tensor([[True, True, False], [True, False, False]])
    target[~valid] = 100.0  # padded steps would dominate an unmasked mean
    assert masked_mse(pred, target, valid).item() == 1.0
    dims = torch.tensor([True, True, False, False])
    target[..., 2:] = 50.0
    assert masked_mse(pred, target, valid, dims).item() == 1.0
    assert masked_mse(pred, target, torch.zeros(2, 3, dtype=torch.bool)).item() == 0.0


def test_sincos_embedding_shape_and_range():
    e = sincos_time_embedding(torch.tensor([0.0, 0.5, 1.0]), 16)
    assert e.shape == (3, 16) and e.abs().max() <= 1.0
    assert not torch.allclose(e[1], e[2])
