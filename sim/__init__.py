"""fluid-streams' differentiable 3D fluid simulator: emitters in the floor, spheres two-way coupled, side wind."""

from sim.config import SimConfig
from sim.grid import divergence, velocity_at_cells
from sim.state import SimState
from sim.world import SimParams, World, step


def cell_speed(state: SimState):
    """Fluid speed [B, N, N, N] at the cell centres [units / time], for plume slices."""
    return velocity_at_cells(state.velocity).norm(dim=-1)


__all__ = [
    "SimConfig",
    "SimParams",
    "SimState",
    "World",
    "cell_speed",
    "divergence",
    "step",
    "velocity_at_cells",
]
