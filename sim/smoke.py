"""Smoke: a passive marker for the playground's plume slices.

The fluid entering through an inlet carries concentration 1 and mixes into the bottom cell layer at the rate it
enters; the marker is then advected like any other cell-centred quantity and leaves through the open sides.
It never acts on the flow, so by default it is kept out of the autograd graph (``SimConfig.smoke_gradients``).
"""

from __future__ import annotations

import torch

from sim.advection import advect
from sim.wind import smoke_pad


def emit(smoke: torch.Tensor, floor: torch.Tensor, dt: float, cell_size: float) -> torch.Tensor:
    """Mix inflow of concentration 1 into the bottom layer: floor [B, N, N] is the inflow speed."""
    fraction = (floor * dt / cell_size).clamp(0, 1)
    bottom = smoke[..., 0] + fraction * (1 - smoke[..., 0])
    return torch.cat([bottom.unsqueeze(-1), smoke[..., 1:]], dim=-1)


def advance(
    smoke: torch.Tensor,
    cell_velocity: torch.Tensor,
    floor: torch.Tensor,
    wind: torch.Tensor,
    dt: float,
    cell_size: float,
    scheme: str,
) -> torch.Tensor:
    """One step of smoke [B, N, N, N]: emission, then advection by the cell velocity [B, N, N, N, 3]."""
    emitted = emit(smoke, floor, dt, cell_size)
    displacement = tuple((cell_velocity * (dt / cell_size)).unbind(-1))
    return advect(emitted, displacement, smoke_pad(wind), scheme).clamp(0, 1)
