"""Open boundaries and the side wind: the ghost layer that advection reads beyond each side.

Every side but the floor is open. Where fluid leaves, the ghost copies the boundary value (zero gradient), so
outflow carries on undisturbed. On the upwind sides of a horizontal wind (x = 0 when wind_x > 0, and so on) the
ghost holds the wind itself, so ambient air at the wind's velocity keeps entering however the jets disturb the
flow near that side. A wind is constant through an episode and per batch element; the controller never sees
it. The floor's ghost copies too: no slip is imposed on the tangential components (a slip wall).
"""

from __future__ import annotations

import torch

from sim.grid import face_shape


def is_calm(wind: torch.Tensor) -> bool:
    """Whether no episode of the batch has wind, wind [B, 2] (then every ghost copies its boundary layer)."""
    return not bool(wind.any())


def inflow_pad(wind: torch.Tensor, inflow_value: torch.Tensor, calm: bool | None = None):
    """The ghost rule ``pad(field, axis)`` for a field [B, X, Y, Z] that takes ``inflow_value`` [B] upwind.

    Along x and y, each end's ghost is the inflow value in the batch elements where the wind blows in through
    that end, and a copy of the boundary layer elsewhere; along z both ends copy. ``calm``: whether no episode
    has wind (then every ghost copies); checked when None.
    """
    value = inflow_value.view(-1, 1, 1, 1)
    # Blend weights rather than torch.where, which is slow on the CPU: 1 where the wind blows in, else 0.
    blowing_in = [
        ((wind[:, a] > 0).to(wind.dtype).view(-1, 1, 1, 1), (wind[:, a] < 0).to(wind.dtype).view(-1, 1, 1, 1))
        for a in range(2)
    ]
    if calm is None:
        calm = is_calm(wind)

    def pad(field: torch.Tensor, axis: int) -> torch.Tensor:
        dim = axis + 1
        first = field.narrow(dim, 0, 1)
        last = field.narrow(dim, field.shape[dim] - 1, 1)
        if axis < 2 and not calm:
            low, high = blowing_in[axis]
            first = first + low * (value - first)
            last = last + high * (value - last)
        return torch.cat([first, field, last], dim=dim)

    return pad


def component_pad(wind: torch.Tensor, axis: int, calm: bool | None = None):
    """The ghost rule for the velocity component along ``axis``: the wind's own component comes in upwind."""
    return inflow_pad(wind, wind[:, axis] if axis < 2 else torch.zeros_like(wind[:, 0]), calm)


def smoke_pad(wind: torch.Tensor):
    """The ghost rule for smoke: clean air (0) comes in with the wind."""
    return inflow_pad(wind, torch.zeros_like(wind[:, 0]))


def uniform_wind(wind: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The wind as a velocity field: uniform, horizontal, divergence-free and tangent to the floor."""
    shapes = [face_shape(resolution, a) for a in range(3)]
    vx = wind[:, 0].view(-1, 1, 1, 1).expand(-1, *shapes[0]).clone()
    vy = wind[:, 1].view(-1, 1, 1, 1).expand(-1, *shapes[1]).clone()
    vz = wind.new_zeros((wind.shape[0], *shapes[2]))
    return vx, vy, vz
