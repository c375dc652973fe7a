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
Displacement = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def _interpolate_near(padded: torch.Tensor, displacement: torch.Tensor, dim: int) -> torch.Tensor:
    """Linear interpolation at index - displacement along ``dim`` of a padded field, |displacement| <= 1.

    Written as two fused multiply-adds on the positive and negative parts of the displacement, rather than a
    ``where`` between the two upwind differences: the same values, several times faster on the CPU.
    """
    n = padded.shape[dim] - 2
    differences = padded.narrow(dim, 1, n + 1) - padded.narrow(dim, 0, n + 1)  # q_{i} - q_{i-1}, i = 0..n
    behind, ahead = differences.narrow(dim, 0, n), differences.narrow(dim, 1, n)
    result = torch.addcmul(padded.narrow(dim, 1, n), displacement.clamp(min=0), behind, value=-1)
    return result.addcmul_(displacement.clamp(max=0), ahead, value=-1)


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


def within_one_cell(*displacements: Displacement, scale: float = 1.0) -> bool:
    """Whether every backtrace moves at most one cell per axis, so the fast interpolation applies.

    The displacements are in cells, or in other units times ``scale`` cells (velocities with dt / cell_size).
    """
    return bool(max(d.detach().abs().max() for displacement in displacements for d in displacement) * scale <= 1)


def _split_pass(field: torch.Tensor, displacement: Displacement, pad: Pad, order, near: bool) -> torch.Tensor:
    interpolate = _interpolate_near if near else _interpolate_far
    for axis in order:
        field = interpolate(pad(field, axis), displacement[axis], axis + 1)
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


def advect(
    field: torch.Tensor,
    displacement: Displacement,
    pad: Pad,
    scheme: str = "semi_lagrangian",
    near: bool | None = None,
) -> torch.Tensor:
    """Advect ``field`` [B, X, Y, Z] by ``displacement``, three [B, X, Y, Z] tensors u_axis dt / cell_size (cells).

    ``near`` says whether every displacement is within one cell (checked when None; a caller advecting several
    fields checks once with ``within_one_cell``). 'maccormack' corrects the step by half its round-trip error (the
    backward pass runs the axes in reverse order) and clamps the result to the local extrema, so it adds no new
    over- or undershoots.
    """
    if near is None:
        near = within_one_cell(displacement)
    forward = _split_pass(field, displacement, pad, (0, 1, 2), near)
    if scheme == "semi_lagrangian":
        return forward
    backward = _split_pass(forward, tuple(-d for d in displacement), pad, (2, 1, 0), near)
    corrected = forward + 0.5 * (field - backward)
    low, high = local_extrema(field, pad)
    return torch.maximum(torch.minimum(corrected, high), low)
