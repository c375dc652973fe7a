"""The staggered (MAC) grid: where each quantity lives, and the discrete operators between them.

Every field is indexed [B, x, y, z]. Pressure and smoke live at the N^3 cell centres; the velocity component along
an axis lives on the faces normal to that axis, one more along that axis:

    velocity_x [B, N+1, N, N] at (i, j + 1/2, k + 1/2) * cell_size
    velocity_y [B, N, N+1, N] at (i + 1/2, j, k + 1/2) * cell_size
    velocity_z [B, N, N, N+1] at (i + 1/2, j + 1/2, k) * cell_size

so face k = 0 of velocity_z is the floor, and the outermost faces of every component are the open boundaries.
"""

from __future__ import annotations

import torch

AXES = (0, 1, 2)


def face_shape(resolution: int, axis: int) -> tuple[int, int, int]:
    """Shape (without batch) of the velocity component along ``axis``."""
    shape = [resolution] * 3
    shape[axis] += 1
    return tuple(shape)


def divergence(velocity: tuple[torch.Tensor, torch.Tensor, torch.Tensor], cell_size: float) -> torch.Tensor:
    """Net outflow per unit volume of each cell [B, N, N, N] [1 / time]."""
    vx, vy, vz = velocity
    flux = (vx[:, 1:] - vx[:, :-1]) + (vy[:, :, 1:] - vy[:, :, :-1]) + (vz[..., 1:] - vz[..., :-1])
    return flux / cell_size


def to_cells(component: torch.Tensor, axis: int) -> torch.Tensor:
    """Average a face component onto the cell centres [B, N, N, N]."""
    n = component.shape[axis + 1]
    return 0.5 * (component.narrow(axis + 1, 0, n - 1) + component.narrow(axis + 1, 1, n - 1))


def cells_to_faces(cells: torch.Tensor, axis: int) -> torch.Tensor:
    """Average a cell-centred field onto the faces normal to ``axis``; boundary faces take their one cell."""
    first = cells.narrow(axis + 1, 0, 1)
    last = cells.narrow(axis + 1, cells.shape[axis + 1] - 1, 1)
    padded = torch.cat([first, cells, last], dim=axis + 1)
    n = padded.shape[axis + 1]
    return 0.5 * (padded.narrow(axis + 1, 0, n - 1) + padded.narrow(axis + 1, 1, n - 1))


def velocity_at_faces(centred: list[torch.Tensor], component: torch.Tensor, axis: int) -> list[torch.Tensor]:
    """All three velocity components at the faces normal to ``axis``: three [B, *face_shape] tensors.

    ``centred`` holds the three components already averaged onto the cells; ``component`` is the one along
    ``axis``, which lives on these faces.
    """
    return [component if a == axis else cells_to_faces(centred[a], axis) for a in AXES]


def velocity_at_cells(velocity: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """Fluid velocity at the cell centres [B, N, N, N, 3]."""
    return torch.stack([to_cells(component, a) for a, component in enumerate(velocity)], dim=-1)


def laplacian(field: torch.Tensor, cell_size: float) -> torch.Tensor:
    """7-point Laplacian with zero-gradient (copied) ghost values on every side [same shape as field]."""
    padded = torch.nn.functional.pad(field.unsqueeze(1), (1, 1, 1, 1, 1, 1), mode="replicate").squeeze(1)
    centre = padded[:, 1:-1, 1:-1, 1:-1]
    total = (
        padded[:, 2:, 1:-1, 1:-1]
        + padded[:, :-2, 1:-1, 1:-1]
        + padded[:, 1:-1, 2:, 1:-1]
        + padded[:, 1:-1, :-2, 1:-1]
        + padded[:, 1:-1, 1:-1, 2:]
        + padded[:, 1:-1, 1:-1, :-2]
        - 6 * centre
    )
    return total / cell_size**2
