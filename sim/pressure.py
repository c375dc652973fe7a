"""Exact pressure projection by fast diagonalization.

The boundary conditions separate by axis: on x and y both ends are open (p = 0 at the ghost cell beyond the face),
on z the top is open and the floor is a wall (its face velocities are boundary conditions, so no pressure gradient
acts through it: a Neumann end). The discrete Laplacian is then a Kronecker sum L = Lx (+) Ly (+) Lz of 1D
second-difference matrices, each symmetric with eigenvectors Q and negative eigenvalues, so

    L^-1 r = (Qx (x) Qy (x) Qz) diag(1 / (lx_i + ly_j + lz_k)) (Qx (x) Qy (x) Qz)^T r,

six small matrix products: exact to round-off, differentiable by ordinary autograd, and no iteration.
The variable solved for is the pressure impulse P = dt p / rho_fluid (units^2 / time), the quantity whose
gradient is subtracted from the velocity.
"""

from __future__ import annotations

import dataclasses

import torch

from sim.grid import divergence


def second_difference(n: int, cell_size: float, neumann_low: bool, dtype=torch.float64) -> torch.Tensor:
    """1D pressure Laplacian [n, n] with p = 0 beyond the high end and beyond the low end unless neumann_low."""
    matrix = -2.0 * torch.eye(n, dtype=dtype)
    off = torch.ones(n - 1, dtype=dtype)
    matrix += torch.diag(off, 1) + torch.diag(off, -1)
    if neumann_low:
        matrix[0, 0] = -1.0
    return matrix / cell_size**2


@dataclasses.dataclass(frozen=True)
class PressureSolver:
    """Eigen-decomposition of the separable Laplacian.

    Attributes:
        open_basis: [N, N] eigenvectors (columns) of the x and y operator (open on both ends).
        floor_basis: [N, N] eigenvectors of the z operator (wall at the floor, open at the top).
        inverse_eigenvalues: [N, N, N] 1 / (lx_i + ly_j + lz_k) [units^2].
    """

    open_basis: torch.Tensor
    floor_basis: torch.Tensor
    inverse_eigenvalues: torch.Tensor

    @staticmethod
    def create(resolution: int, cell_size: float, device, dtype) -> PressureSolver:
        # Decomposed in float64 so that the float32 solve is limited only by the products' round-off.
        open_values, open_basis = torch.linalg.eigh(second_difference(resolution, cell_size, neumann_low=False))
        floor_values, floor_basis = torch.linalg.eigh(second_difference(resolution, cell_size, neumann_low=True))
        total = open_values[:, None, None] + open_values[None, :, None] + floor_values[None, None, :]
        return PressureSolver(
            open_basis=open_basis.to(device=device, dtype=dtype),
            floor_basis=floor_basis.to(device=device, dtype=dtype),
            inverse_eigenvalues=(1.0 / total).to(device=device, dtype=dtype),
        )

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """Solve L P = rhs for P [B, N, N, N]."""
        spectral = _transform(rhs, self.open_basis.T, self.floor_basis) * self.inverse_eigenvalues
        return _transform(spectral, self.open_basis, self.floor_basis.T)


def _transform(field: torch.Tensor, xy_matrix: torch.Tensor, z_matrix_right: torch.Tensor) -> torch.Tensor:
    """Apply ``xy_matrix`` along x and y and ``z_matrix_right`` (from the right) along z, with views only."""
    B, N = field.shape[0], field.shape[1]
    field = xy_matrix @ field.reshape(B, N, N * N)  # along x
    field = xy_matrix @ field.reshape(B * N, N, N)  # along y
    field = field.reshape(B * N * N, N) @ z_matrix_right  # along z
    return field.reshape(B, N, N, N)


def pressure_gradient(pressure: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differences of P across every face (not yet divided by the cell size), with P = 0 in the open ghosts.

    Returns x [B, N+1, N, N], y [B, N, N+1, N], z [B, N, N, N+1]; the floor faces (z index 0) are zero.
    """
    zero_x = torch.zeros_like(pressure[:, :1])
    zero_y = torch.zeros_like(pressure[:, :, :1])
    zero_z = torch.zeros_like(pressure[..., :1])
    padded_x = torch.cat([zero_x, pressure, zero_x], dim=1)
    padded_y = torch.cat([zero_y, pressure, zero_y], dim=2)
    grad_x = padded_x[:, 1:] - padded_x[:, :-1]
    grad_y = padded_y[:, :, 1:] - padded_y[:, :, :-1]
    # Floor: a wall, no gradient through it. Top: open.
    padded_z = torch.cat([pressure, zero_z], dim=3)
    grad_z = torch.cat([zero_z, padded_z[..., 1:] - padded_z[..., :-1]], dim=3)
    return grad_x, grad_y, grad_z


def project(
    solver: PressureSolver, velocity: tuple[torch.Tensor, ...], cell_size: float
) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, tuple[torch.Tensor, ...]]:
    """Make the velocity divergence-free, leaving the floor faces (wall and emitters) as they are.

    Returns the projected velocity, the pressure impulse P [B, N, N, N] and its face gradient (per unit length).
    """
    pressure = solver.solve(divergence(velocity, cell_size))
    gradient = tuple(g / cell_size for g in pressure_gradient(pressure))
    projected = tuple(v - g for v, g in zip(velocity, gradient))
    return projected, pressure, gradient
