"""Semi-Lagrangian advection, split by axis (optionally MacCormack-corrected).

A quantity q at a point x is replaced by q(x - u dt). The backtrace is split into three one-dimensional passes,
along x, then y, then z (Lie splitting), each a linear interpolation along one axis. That is first-order
accurate like the unsplit trilinear backtrace, mirror-symmetric along every axis, and far cheaper: when a pass's
displacement is at most one cell (CFL <= 1, the normal case here) its interpolation is an upwind difference,

    q(i - d) = q_i - d * (q_i - q_{i-1})   if d >= 0,      q_i - d * (q_{i+1} - q_i)   if d < 0,

a handful of whole-array operations with no gather in the forward pass and no scatter in the backward pass.
Larger displacements take a gather along the axis, which gives the same values.

Boundary conditions come from the caller as ``pad(field, axis)``: the field with one ghost layer on each end of
``axis`` (see ``sim.wind``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

Pad = Callable[[torch.Tensor, int], torch.Tensor]


def _interpolate_near(padded: torch.Tensor, displacement: torch.Tensor, dim: int) -> torch.Tensor:
    """Linear interpolation at index - displacement along ``dim`` of a padded field, |displacement| <= 1."""
    n = padded.shape[dim] - 2
    differences = padded.narrow(dim, 1, n + 1) - padded.narrow(dim, 0, n + 1)  # q_{i} - q_{i-1}, i = 0..n
    behind, ahead = differences.narrow(dim, 0, n), differences.narrow(dim, 1, n)
    centre = padded.narrow(dim, 1, n)
    return centre - displacement * torch.where(displacement >= 0, behind, ahead)


def _interpolate_far(padded: torch.Tensor, displacement: torch.Tensor, dim: int) -> torch.Tensor:
    """Linear interpolation at any displacement; departure points beyond the ghosts take the ghost values."""
    n = padded.shape[dim] - 2
    shape = [1] * padded.dim()
    shape[dim] = n
    index = torch.arange(n, device=padded.device, dtype=padded.dtype).view(shape) + 1  # +1: skip the ghost
    departure = (index - displacement).clamp(0, n + 1)
    low = departure.floor().clamp(max=n)
    fraction = departure - low
    low = low.long()
    return torch.lerp(padded.gather(dim, low), padded.gather(dim, low + 1), fraction)


def interpolate_backtrace(padded: torch.Tensor, displacement: torch.Tensor, dim: int) -> torch.Tensor:
    """The field at index - displacement along ``dim`` (in cells), from a field padded along that dim."""
    if bool(displacement.detach().abs().max() <= 1):
        return _interpolate_near(padded, displacement, dim)
    return _interpolate_far(padded, displacement, dim)


def _split_pass(field: torch.Tensor, displacement: torch.Tensor, pad: Pad, order) -> torch.Tensor:
    for axis in order:
        field = interpolate_backtrace(pad(field, axis), displacement[..., axis], axis + 1)
    return field


def local_extrema(field: torch.Tensor, pad: Pad) -> tuple[torch.Tensor, torch.Tensor]:
    """Min and max over each point's 3x3x3 neighbourhood (ghosts included): the bounds of a CFL <= 1 backtrace."""
    padded = field
    for axis in range(3):
        padded = pad(padded, axis)
    volume = padded.unsqueeze(1)
    high = F.max_pool3d(volume, kernel_size=3, stride=1).squeeze(1)
    low = -F.max_pool3d(-volume, kernel_size=3, stride=1).squeeze(1)
    return low, high


def advect(field: torch.Tensor, displacement: torch.Tensor, pad: Pad, scheme: str = "semi_lagrangian") -> torch.Tensor:
    """Advect ``field`` [B, X, Y, Z] by ``displacement`` [B, X, Y, Z, 3] = u dt / cell_size (cells).

    'maccormack' corrects the step by half its round-trip error (the backward pass runs the axes in reverse
    order) and clamps the result to the local extrema, so it adds no new over- or undershoots.
    """
    forward = _split_pass(field, displacement, pad, (0, 1, 2))
    if scheme == "semi_lagrangian":
        return forward
    backward = _split_pass(forward, -displacement, pad, (2, 1, 0))
    corrected = forward + 0.5 * (field - backward)
    low, high = local_extrema(field, pad)
    return torch.maximum(torch.minimum(corrected, high), low)
