import torch

from sim.advection import _interpolate_far, _interpolate_near, advect
from sim.wind import inflow_pad

CALM = torch.zeros(1, 2, dtype=torch.float64)


def test_near_and_far_interpolation_agree_with_and_without_wind():
    g = torch.Generator().manual_seed(0)
    field = torch.randn(2, 7, 6, 5, dtype=torch.float64, generator=g)
    winds = (
        torch.zeros(2, 2, dtype=torch.float64),
        torch.tensor([[0.5, -0.2], [-0.1, 0.0]], dtype=torch.float64),
    )
    for wind in winds:
        pad = inflow_pad(wind, wind[:, 0])
        for axis in range(3):
            d = torch.rand(2, 7, 6, 5, dtype=torch.float64, generator=g) * 2 - 1
            padded = pad(field, axis)
            assert torch.allclose(_interpolate_near(padded, d, axis + 1), _interpolate_far(padded, d, axis + 1))


def test_uniform_field_stays_uniform_and_linear_field_translates_exactly():
    pad = inflow_pad(CALM, torch.zeros(1, dtype=torch.float64))
    zero = torch.zeros(1, 8, 8, 8, dtype=torch.float64)
    displacement = (zero + 0.3, zero, zero - 2.5)  # z: beyond one cell, the gather path
    assert torch.allclose(
        advect(torch.full((1, 8, 8, 8), 2.0, dtype=torch.float64), displacement, pad),
        torch.full((1, 8, 8, 8), 2.0, dtype=torch.float64),
    )
    x = torch.arange(8, dtype=torch.float64).view(1, 8, 1, 1).expand(1, 8, 8, 8)
    moved = advect(x, displacement, pad)
    assert torch.allclose(moved[:, 1:], x[:, 1:] - 0.3)


def test_maccormack_adds_no_new_extrema_and_is_sharper():
    pad = inflow_pad(CALM, torch.zeros(1, dtype=torch.float64))
    field = torch.zeros(1, 16, 4, 4, dtype=torch.float64)
    field[:, 4:8] = 1.0
    zero = torch.zeros(1, 16, 4, 4, dtype=torch.float64)
    displacement = (zero + 0.4, zero, zero)
    plain, corrected = field, field
    for _ in range(10):
        plain = advect(plain, displacement, pad, "semi_lagrangian")
        corrected = advect(corrected, displacement, pad, "maccormack")
    assert corrected.min() >= 0 and corrected.max() <= 1
    assert corrected.max() > plain.max() - 1e-12
    assert (corrected**2).sum() > (plain**2).sum()  # less numerical diffusion


def test_advection_is_mirror_symmetric():
    g = torch.Generator().manual_seed(1)
    field = torch.rand(1, 6, 6, 6, dtype=torch.float64, generator=g)
    field = field + field.flip(1)
    dx, dy, dz = (torch.rand(1, 6, 6, 6, dtype=torch.float64, generator=g) - 0.5 for _ in range(3))
    displacement = (dx - dx.flip(1), dy + dy.flip(1), dz + dz.flip(1))
    pad = inflow_pad(CALM, torch.zeros(1, dtype=torch.float64))
    out = advect(field, displacement, pad)
    assert torch.allclose(out, out.flip(1))
