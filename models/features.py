"""Observation maps: what the controller sees of each sphere, rendered onto the 8x8 emitter grid.

Per sphere, seven maps (paper, "Neural Network Controller Design"):
  0  soft footprint mask: the share of each emitter tile covered by the sphere's disc in the xy plane
  1  mask * z                                    (height)
  2  mask(xy + v_xy * horizon) - mask(xy)        (x and y velocity: the mask displaced by the velocity,
                                                 minus the mask, as in the paper's figure)
  3  mask * vz                                   (vertical velocity)
  4  |goal_x - x_i|, 5  |goal_y - y_j|, 6  |goal_z - 0|   (goal distance fields, tile centres at z = 0)
Each is scaled to order 1 by the constants in FeatureScales. Everything is differentiable with respect to
the positions and velocities: the mask is an anti-aliased coverage, averaged over sub-samples of each tile.

Optionally (ControllerConfig.error_maps), five more per sphere, after all spheres' seven: the goal's offset from
the sphere and the sphere's velocity, each times the mask and squashed by tanh, so that errors and speeds of a
fraction of a unit, which the maps above carry only as small changes of a tile's coverage, are of order 1:
  0-2  mask * tanh((goal - position) / error_scale)    (x, y, z)
  3-4  mask * tanh(v_xy / error_speed_scale)           (x, y)
"""

from __future__ import annotations

import dataclasses

import torch

MAPS_PER_SPHERE = 7
ERROR_MAPS_PER_SPHERE = 5
# a goal that moves by more than this (domain units) starts a new pursued line (updated_lines) and a new goal
# integral (integrated_offsets); a shorter line is none, its goal seen as it is (pursued_goals)
GOAL_MOVED = 1e-6


@dataclasses.dataclass(frozen=True)
class FeatureScales:
    """Static geometry and the scales that bring each map to order 1."""

    domain_size: float = 100.0  # side of the table in domain units; the grid covers [0, domain_size]^2
    grid: int = 8  # emitters per side; one map pixel per emitter tile
    sphere_radius: float = 10.0  # radius of every sphere, domain units
    subsamples: int = 8  # sub-samples per tile side for the anti-aliased footprint (8 -> 64 per tile)
    length_scale: float = 50.0  # heights and goal distances are divided by this (domain units)
    speed_scale: float = 1.0  # vertical speed divided by this (units / time) in map 3; spheres move at ~0.1-2
    velocity_horizon: float = 5.0  # time (10 steps) the mask is displaced by the velocity in map 2
    error_scale: float = 5.0  # goal offsets in the error maps are divided by this (domain units)
    error_speed_scale: float = 0.2  # horizontal speeds in the error maps are divided by this (units / time)
    # the controller's error averages (ControllerConfig.error_averages) are divided by this (domain units): a held
    # sphere's lasting offset is a unit or less
    error_average_scale: float = 2.0
    # the controller's velocity changes (ControllerConfig.velocity_changes) are divided by this (units per time,
    # per step): within 5 units of its goal a sphere under the shipped move changes its velocity by 0.0015 from
    # step to step in the median, 0.007 at p90 (its 600-step evaluation's positions, differenced twice)
    velocity_change_scale: float = 0.005

    @property
    def tile(self) -> float:
        return self.domain_size / self.grid


def _sample_points(scales: FeatureScales, device, dtype) -> torch.Tensor:
    """Sub-sample coordinates along one axis, [grid, subsamples], domain units (tile-major)."""
    n = scales.grid * scales.subsamples
    step = scales.domain_size / n
    coords = (torch.arange(n, device=device, dtype=dtype) + 0.5) * step
    return coords.view(scales.grid, scales.subsamples)


def footprint_mask(centres_xy: torch.Tensor, scales: FeatureScales) -> torch.Tensor:
    """Soft footprint of discs of radius `sphere_radius` on the tile grid.

    centres_xy: [..., 2] disc centres (domain units). Returns [..., grid, grid] with the covered share of
    each tile in [0, 1]; summed and multiplied by the tile area it gives the disc's area inside the table.
    """
    pts = _sample_points(scales, centres_xy.device, centres_xy.dtype)  # [G, S]
    dx = pts.view(1, -1) - centres_xy[..., 0:1]  # [..., G*S]
    dy = pts.view(1, -1) - centres_xy[..., 1:2]  # [..., G*S]
    dist = torch.sqrt(dx.unsqueeze(-1) ** 2 + dy.unsqueeze(-2) ** 2 + 1e-9)  # [..., G*S (x), G*S (y)]
    # Anti-aliased coverage: a linear ramp one sub-sample wide across the disc's edge keeps the mask
    # continuous (and its gradient non-zero) as the disc moves by less than a sub-sample.
    ramp = scales.domain_size / (scales.grid * scales.subsamples)
    coverage = torch.clamp((scales.sphere_radius - dist) / ramp + 0.5, 0.0, 1.0)
    g, s = scales.grid, scales.subsamples
    coverage = coverage.reshape(*coverage.shape[:-2], g, s, g, s)
    return coverage.mean(dim=(-3, -1))  # [..., G, G]


def tile_centres(scales: FeatureScales, device, dtype) -> torch.Tensor:
    """Centres of the emitter tiles along one axis, [grid], domain units."""
    return (torch.arange(scales.grid, device=device, dtype=dtype) + 0.5) * scales.tile


def nearest_sphere_distance(positions: torch.Tensor, scales: FeatureScales) -> torch.Tensor:
    """[..., G, G]: horizontal distance (domain units) from each tile centre to the nearest sphere centre.

    positions: [..., K, 2 or 3] (only x and y are read).
    """
    centres = tile_centres(scales, positions.device, positions.dtype)  # [G]
    dx = centres[:, None] - positions[..., 0, None, None]  # [..., K, G, 1]
    dy = centres[None, :] - positions[..., 1, None, None]  # [..., K, 1, G]
    # The 1e-9 keeps the gradient finite for a sphere right above a tile centre.
    return torch.sqrt(dx**2 + dy**2 + 1e-9).amin(dim=-3)


def reach_gate(positions: torch.Tensor, scales: FeatureScales, reach: float, ramp: float) -> torch.Tensor:
    """[B, G, G] in [0, 1] by each emitter tile's horizontal distance d to the nearest sphere centre (domain units):
    1 for d <= reach - ramp / 2, 0 for d >= reach + ramp / 2, linear between (one half at d = reach).

    positions: [B, K, 3]. Multiplying a policy's outputs by it switches off the emitters far from every sphere,
    which carry most of what a policy emits (models.metrics.volume_share_by_tile_distance).
    """
    return _ramp(reach - nearest_sphere_distance(positions, scales), ramp)


def reach_lift(positions: torch.Tensor, goals: torch.Tensor, lift: float, ramp: float) -> torch.Tensor:
    """[B] in [0, 1] by the largest distance D of a sphere from its goal (domain units): 0 for D <= lift - ramp / 2,
    1 for D >= lift + ramp / 2, linear between.

    positions, goals: [B, K, 3]. Lifting the reach gate by it (gate + (1 - gate) * lift) frees the far emitters
    while a sphere has a long way to go, which the gate alone strands (models/EXPERIMENTS.md).
    """
    farthest = (positions - goals).norm(dim=-1).amax(dim=-1)  # [B]
    return _ramp(farthest - lift, ramp)


def pursued_goals(positions: torch.Tensor, starts: torch.Tensor, goals: torch.Tensor, lead: float) -> torch.Tensor:
    """The goals a pursuing policy sees [B, K, 3]: on each line starts -> goals, `lead` units beyond the
    sphere's projection on it, and the goal itself beyond its end or where the line has no length."""
    line = goals - starts  # [B, K, 3]
    length = line.norm(dim=-1, keepdim=True)  # [B, K, 1]
    direction = line / length.clamp_min(GOAL_MOVED)
    along = ((positions - starts) * direction).sum(dim=-1, keepdim=True)  # [B, K, 1]: the projection's position
    ahead = starts + (along + lead).clamp(min=0.0).minimum(length) * direction
    return torch.where(length > GOAL_MOVED, ahead, goals)


def updated_lines(
    line_state: torch.Tensor, positions: torch.Tensor, goals: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(starts [B, K, 3], the lines held [B, 6K + 1]) from the lines held before (each sphere's start (3K), its
    goal (3K), then whether any is held yet): a new line from the sphere's present position for every sphere
    whose goal is new or has moved, the others' starts as they were."""
    k = positions.shape[1]
    starts, held_goals = line_state[:, : 3 * k].view(-1, k, 3), line_state[:, 3 * k : 6 * k].view(-1, k, 3)
    held = line_state[:, -1:, None] > 0.5  # [B, 1, 1]
    new = ~held | ((goals - held_goals).abs() > GOAL_MOVED).any(dim=-1, keepdim=True)  # [B, K, 1]
    starts = torch.where(new, positions, starts)
    return starts, torch.cat([starts.flatten(1), goals.flatten(1), torch.ones_like(line_state[:, -1:])], dim=1)


def integrated_offsets(
    integral_state: torch.Tensor,
    positions: torch.Tensor,
    goals: torch.Tensor,
    gain: float,
    radius: float,
    limit: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(offsets [B, K, 3], the integrals held [B, 6K]) from those held before (each sphere's integral (3K), then
    the goal it is of (3K)): the integral of each sphere's error to its goal, `gain` times the error added while
    the sphere is within `radius` of it, its length kept at most `limit`, and begun again at 0 for a goal that
    has moved."""
    k = positions.shape[1]
    held, held_goals = integral_state[:, : 3 * k].view(-1, k, 3), integral_state[:, 3 * k :].view(-1, k, 3)
    moved = ((goals - held_goals).abs() > GOAL_MOVED).any(dim=-1, keepdim=True)  # [B, K, 1]
    errors = goals - positions  # [B, K, 3]
    near = errors.norm(dim=-1, keepdim=True) < radius
    offsets = torch.where(moved, torch.zeros_like(held), held) + torch.where(near, gain * errors, 0.0)
    offsets = offsets * (limit / offsets.norm(dim=-1, keepdim=True).clamp_min(limit))
    return offsets, torch.cat([offsets.flatten(1), goals.flatten(1)], dim=1)


def _ramp(margin: torch.Tensor, width: float) -> torch.Tensor:
    """0 for margin <= -width / 2, 1 for margin >= width / 2, linear between: the gate's and the lift's ramp."""
    return torch.clamp(margin / width + 0.5, 0.0, 1.0)


def observation_maps(
    positions: torch.Tensor,
    velocities: torch.Tensor,
    goals: torch.Tensor,
    scales: FeatureScales,
    with_error_maps: bool = False,
) -> torch.Tensor:
    """The controller's input.

    positions, velocities, goals: [B, K, 3] (domain units, domain units / time). Returns [B, 7K, G, G],
    sphere k's maps in channels 7k .. 7k+6, map pixel (i, j) on emitter tile (i, j) (i along x); with
    with_error_maps, [B, 12K, G, G], sphere k's error maps in channels 7K + 5k .. 7K + 5k + 4.
    """
    for name, t in (("positions", positions), ("velocities", velocities), ("goals", goals)):
        if t.dim() != 3 or t.shape[-1] != 3:
            raise ValueError(f"{name} must have shape [B, K, 3], got {list(t.shape)}")
        # Skipped in a compiled policy (train / eval --compile-policy), where this host sync would split the graph:
        # there the inputs come from the simulator.
        if not torch.compiler.is_compiling() and not torch.isfinite(t).all():
            raise ValueError(f"{name} contains NaN or infinite values")
    if positions.shape != velocities.shape or positions.shape != goals.shape:
        raise ValueError(
            f"positions {list(positions.shape)}, velocities {list(velocities.shape)} and goals "
            f"{list(goals.shape)} must have the same shape [B, K, 3]"
        )
    batch, spheres, _ = positions.shape
    xy = positions[..., :2]
    ahead = xy + velocities[..., :2] * scales.velocity_horizon
    # One rendering call for both masks (now and displaced by the velocity): [2, B, K, G, G].
    masks = footprint_mask(torch.stack([xy, ahead]), scales)
    mask = masks[0]
    height = mask * (positions[..., 2, None, None] / scales.length_scale)
    vel_xy = masks[1] - mask
    vel_z = mask * (velocities[..., 2, None, None] / scales.speed_scale)

    centres = tile_centres(scales, positions.device, positions.dtype)  # [G]
    g = scales.grid
    goal_x = (goals[..., 0, None] - centres).abs() / scales.length_scale  # [B, K, G] along i
    goal_y = (goals[..., 1, None] - centres).abs() / scales.length_scale  # [B, K, G] along j
    goal_x = goal_x[..., :, None].expand(batch, spheres, g, g)
    goal_y = goal_y[..., None, :].expand(batch, spheres, g, g)
    goal_z = (goals[..., 2, None, None].abs() / scales.length_scale).expand(batch, spheres, g, g)

    maps = torch.stack([mask, height, vel_xy, vel_z, goal_x, goal_y, goal_z], dim=2)  # [B, K, 7, G, G]
    maps = maps.reshape(batch, spheres * MAPS_PER_SPHERE, g, g)
    if not with_error_maps:
        return maps
    offset = torch.tanh((goals - positions) / scales.error_scale)  # [B, K, 3]
    speed = torch.tanh(velocities[..., :2] / scales.error_speed_scale)  # [B, K, 2]
    errors = mask.unsqueeze(2) * torch.cat([offset, speed], dim=-1)[..., None, None]  # [B, K, 5, G, G]
    return torch.cat([maps, errors.reshape(batch, spheres * ERROR_MAPS_PER_SPHERE, g, g)], dim=1)
