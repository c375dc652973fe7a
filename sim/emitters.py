"""The 8 x 8 emitters: square inlets in the floor that blow straight up.

Emitter (i, j) owns the floor tile x in [i, i+1] * tile, y in [j, j+1] * tile, and its inlet is the centred square
of side ``inlet_fraction * tile``. An inlet rarely lines up with the cells, so each floor face takes the fraction
of its area that the inlet covers: the emitted volume per time is then exactly
``output * max_emitter_speed * inlet area`` at any resolution. The coverage factorises over x and y, so imposing
the outputs on the floor is two small matrix products, ``E @ outputs @ E^T``.
"""

from __future__ import annotations

import torch

from sim.config import SimConfig


def inlet_coverage(cfg: SimConfig, device, dtype) -> torch.Tensor:
    """Fraction [N, G] of each floor cell's extent along one axis covered by each emitter's inlet."""
    cell_low = torch.arange(cfg.resolution, dtype=torch.float64) * cfg.cell_size
    cell_high = cell_low + cfg.cell_size
    tile_centre = (torch.arange(cfg.emitter_grid, dtype=torch.float64) + 0.5) * cfg.tile_size
    half_inlet = 0.5 * cfg.inlet_fraction * cfg.tile_size
    overlap = torch.minimum(cell_high[:, None], tile_centre[None] + half_inlet) - torch.maximum(
        cell_low[:, None], tile_centre[None] - half_inlet
    )
    return (overlap.clamp(min=0) / cfg.cell_size).to(device=device, dtype=dtype)


def floor_velocity(coverage: torch.Tensor, outputs: torch.Tensor, max_speed: float) -> torch.Tensor:
    """Upward velocity [B, N, N] of the floor faces for emitter outputs [B, G, G] in [0, 1]; 0 on the wall."""
    return max_speed * coverage @ outputs @ coverage.T


def apply_floor(velocity_z: torch.Tensor, floor: torch.Tensor) -> torch.Tensor:
    """Impose the floor faces' velocity [B, N, N] on velocity_z [B, N, N, N+1]."""
    return torch.cat([floor.unsqueeze(-1), velocity_z[..., 1:]], dim=-1)


def emitted_volume_rate(cfg: SimConfig, outputs: torch.Tensor) -> torch.Tensor:
    """Volume emitted per time [B] [units^3 / time] for outputs [B, G, G]."""
    inlet_area = (cfg.inlet_fraction * cfg.tile_size) ** 2
    return outputs.sum(dim=(-1, -2)) * cfg.max_emitter_speed * inlet_area
