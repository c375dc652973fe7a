"""Rigid spheres two-way coupled to the fluid, and their contacts.

The fluid sees each sphere as a solid moving with it: a soft volume fraction phi in [0, 1] on the faces (1 inside,
0 outside, a linear ramp ``soft_width`` cells wide across the surface) blends the fluid velocity toward the
sphere's before the projection. The projection then finds the pressure that stops fluid from passing through the
solid, and the sphere feels that pressure's force (paper, eq. 3),

    f = -(surface integral of p n) = -(volume integral of grad p) ~ -sum over faces of phi grad p dV,

plus gravity. With P = dt p / rho_fluid the velocity change is dv = -sum(phi grad P) dV / (density * volume),
which for density 1 is Carlson et al.'s rigid fluid: the momentum the projection takes from the fluid is the
momentum the sphere gains. Outside the domain there are no faces, so no fluid force; the floor plane continues.
Rotation is omitted, as in the paper.
"""

from __future__ import annotations

import torch

from sim.config import SimConfig

# Keeps the distance's gradient finite when a face centre coincides with a sphere centre.
_DISTANCE_EPS = 1e-12


def face_axes(resolution: int, cell_size: float, axis: int, device, dtype) -> list[torch.Tensor]:
    """The 1D coordinates [units] of the faces normal to ``axis`` along x, y and z."""
    coords = []
    for a in range(3):
        n, offset = (resolution + 1, 0.0) if a == axis else (resolution, 0.5)
        coords.append((torch.arange(n, device=device, dtype=dtype) + offset) * cell_size)
    return coords


def volume_fractions(positions: torch.Tensor, axes: list[torch.Tensor], radius: float, width: float) -> torch.Tensor:
    """Soft volume fraction [B, K, X, Y, Z] of each sphere at points on the grid given by 1D ``axes``.

    positions: [B, K, 3] sphere centres; width: ramp width [units]. Weights are normalised so that where spheres'
    ramps overlap their sum never exceeds 1.
    """
    squared = 0
    for a, coords in enumerate(axes):
        delta = coords.view(*([1, 1] + [-1 if b == a else 1 for b in range(3)])) - positions[..., a].view(
            *positions.shape[:2], 1, 1, 1
        )
        squared = squared + delta**2
    distance = torch.sqrt(squared + _DISTANCE_EPS)
    phi = ((radius / width + 0.5) - distance / width).clamp(0, 1)
    if positions.shape[1] < 2:
        return phi
    total = phi.sum(dim=1, keepdim=True)
    return phi / total.clamp(min=1)


def blend_velocity(component: torch.Tensor, phi: torch.Tensor, sphere_velocity: torch.Tensor) -> torch.Tensor:
    """Blend one velocity component [B, X, Y, Z] toward the spheres' [B, K] by their fractions [B, K, X, Y, Z]."""
    solid = phi.sum(dim=1)
    target = torch.einsum("bkxyz,bk->bxyz", phi, sphere_velocity)
    return component * (1 - solid) + target


def pressure_velocity_change(
    phis: list[torch.Tensor], gradient: tuple[torch.Tensor, ...], cfg: SimConfig
) -> torch.Tensor:
    """Velocity change [B, K, 3] of each sphere from the pressure impulse's face gradient."""
    cell_volume = cfg.cell_size**3
    mass = cfg.sphere_density * cfg.sphere_volume
    parts = [-torch.einsum("bkxyz,bxyz->bk", phi, grad) for phi, grad in zip(phis, gradient)]
    return torch.stack(parts, dim=-1) * (cell_volume / mass)


def floor_contact(positions: torch.Tensor, velocities: torch.Tensor, radius: float):
    """Keep spheres on or above the table plane z = radius (inelastic: downward velocity is removed)."""
    z, vz = positions[..., 2], velocities[..., 2]
    below = z < radius
    positions = torch.cat([positions[..., :2], torch.where(below, torch.full_like(z, radius), z)[..., None]], -1)
    velocities = torch.cat([velocities[..., :2], torch.where(below, vz.clamp(min=0), vz)[..., None]], -1)
    return positions, velocities


def sphere_collisions(positions: torch.Tensor, velocities: torch.Tensor, radius: float, iterations: int = 3):
    """Separate overlapping spheres and remove their approaching normal velocity (inelastic, equal masses).

    Each pass pushes every overlapping pair apart symmetrically to contact; a few passes resolve chains of three
    or more spheres, leaving any overlap far below the 5%-of-radius tolerance.
    """
    K = positions.shape[1]
    if K < 2:
        return positions, velocities
    off_diagonal = ~torch.eye(K, dtype=torch.bool, device=positions.device)
    for _ in range(iterations):
        delta = positions[:, None, :, :] - positions[:, :, None, :]  # [B, K, K, 3]: from k to l
        distance = torch.sqrt((delta**2).sum(-1) + _DISTANCE_EPS)  # [B, K, K]
        normal = delta / distance[..., None]
        overlap = (2 * radius - distance).clamp(min=0) * off_diagonal  # [B, K, K]
        positions = positions - 0.5 * (overlap[..., None] * normal).sum(dim=2)
        relative = velocities[:, None, :, :] - velocities[:, :, None, :]
        approach = ((relative * normal).sum(-1)).clamp(max=0) * (overlap > 0)  # [B, K, K], <= 0
        velocities = velocities + 0.5 * (approach[..., None] * normal).sum(dim=2)
    return positions, velocities
