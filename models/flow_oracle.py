"""The fluid as a controller could see it: a diagnostic, not a policy of the task.

The task's controller sees only the spheres' state and goals (issue 3). two_objects fails mostly in the flow its
own first steps leave behind: with the fluid set at rest mid-episode the shipped pair brings both spheres to their
side in 95% of the episodes, not 86% (`fluid-streams eval --calm-step 320`, models/EXPERIMENTS.md). Whether a
policy could use that flow, if it knew it, is what `ControllerConfig.flow_oracle` measures: such a policy also
sees `flow_maps`, the fluid's velocity averaged over each emitter tile's column in three height bands, through a
convolution that starts at zero. Had it delivered more, an estimate of that flow from what the controller may see
(its own outputs and the spheres' motion) would have been worth building; given the flow, the shipped
two_objects', move's and keep's runs met their targets no better (models/EXPERIMENTS.md, "Seeing the fluid
itself does not help either"). The playground refuses such policies (app.world_runner).

    maps = flow_maps(state, grid=8, max_emitter_speed=5.0)   # [B, 9, 8, 8]: (band, x/y/z) per tile
"""

from __future__ import annotations

import torch

import sim

# The height bands, as fractions of the domain's height: below the goal box (z < 25 in a 100-unit domain), where
# the jets carry the spheres; the goal box (25-50); above it.
BAND_EDGES = (0.0, 0.25, 0.5, 1.0)
FLOW_MAP_CHANNELS = 3 * (len(BAND_EDGES) - 1)


def flow_maps(state: sim.SimState, grid: int, max_emitter_speed: float) -> torch.Tensor:
    """[B, 9, grid, grid]: the fluid's cell-centred velocity (x, y, z) averaged over each emitter tile's column in
    each height band of BAND_EDGES, in units of the fastest jet's; channel 3 * band + component.

    The velocities are taken at the cell centres, so every band sees whole cells; the resolution N must be a
    multiple of `grid` and of 4 (the bands' edges).
    """
    n = state.velocity_x.shape[-1]
    if n % grid or n % 4:
        raise ValueError(f"flow maps need a resolution that is a multiple of {grid} and of 4, got {n}")
    centred = sim.velocity_at_cells(state.velocity).permute(0, 4, 1, 2, 3)  # [B, 3, N, N, N] (component, x, y, z)
    cells = n // grid
    tiles = centred.reshape(-1, 3, grid, cells, grid, cells, n).mean(dim=(3, 5))  # [B, 3, G, G, N]
    edges = [round(fraction * n) for fraction in BAND_EDGES]
    bands = [tiles[..., low:high].mean(dim=-1) for low, high in zip(edges[:-1], edges[1:])]  # 3 x [B, 3, G, G]
    return torch.cat(bands, dim=1) / max_emitter_speed  # [B, 9, G, G]


def flow_inputs(policy, world: sim.World, state: sim.SimState) -> dict:
    """The keyword arguments that give `policy` this step's fluid: {"flow": flow_maps} if it sees the fluid, else
    none, so that every other policy is called with the controller API's four arguments only."""
    if not getattr(policy, "sees_flow", False):
        return {}
    return {"flow": flow_maps(state, policy.config.scales.grid, world.cfg.max_emitter_speed)}
