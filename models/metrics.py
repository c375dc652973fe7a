"""Evaluation metrics on recorded trajectories (paper, "Evaluation"; issue 3's targets).

Trajectories are tensors: positions [B, T+1, K, 3] (initial state then one row per step), goals [B, K, 3],
emitter outputs [B, T, G, G]. Each metric is a function of those, so it can be checked on hand-made paths.
Where the failures lie (by goal height, trip length, start order, ...) is models.breakdowns; metrics.json's
numbers for a set of episodes are put together by models.summary.
"""

from __future__ import annotations

import math

import torch

from models.features import FeatureScales, nearest_sphere_distance

WITHIN = 5.0  # domain units: the paper's tolerance
LEFT_SIDE, RIGHT_SIDE = 15.0, 85.0  # two objects: sphere 1 must end at x <= 15, sphere 2 at x >= 85


def distances(positions: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Euclidean distance to the goal at every recorded step: [B, T+1, K]."""
    return (positions - goals[:, None]).norm(dim=-1)


def final_distance(positions: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """[B, K]: distance to the goal after the last step."""
    return distances(positions, goals)[:, -1]


def max_distance(positions: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """[B, K]: the largest distance to the goal over the episode (keep: within 5 at every step)."""
    return distances(positions, goals).amax(dim=1)


def closest_distance(positions: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """[B, K]: the smallest distance to the goal over the episode (how close it came before any drift)."""
    return distances(positions, goals).amin(dim=1)


def _median_by_step(values: torch.Tensor, every: int) -> dict[str, float]:
    """values [B, T+1, K] -> their median over episodes and spheres at every `every`-th step and the last.

    Keyed by the step as a string, as JSON keeps it.
    """
    values = values.double()
    steps = sorted({*range(0, values.shape[1], every), values.shape[1] - 1})
    return {str(step): torch.quantile(values[:, step].flatten(), 0.5).item() for step in steps}


def median_distance_by_step(positions: torch.Tensor, goals: torch.Tensor, every: int = 50) -> dict[str, float]:
    """Median distance (over episodes and spheres) at every `every`-th step and the last: the course of a run."""
    return _median_by_step(distances(positions, goals), every)


def median_height_error_by_step(positions: torch.Tensor, goals: torch.Tensor, every: int = 50) -> dict[str, float]:
    """Median signed height error z - goal z by step: > 0 when the spheres drift above their goals."""
    return _median_by_step(positions[..., 2] - goals[:, None, :, 2], every)


def median_horizontal_distance_by_step(
    positions: torch.Tensor, goals: torch.Tensor, every: int = 50
) -> dict[str, float]:
    """Median distance to the goal in the xy plane by step: with the height error, which way a run fails."""
    return _median_by_step((positions[..., :2] - goals[:, None, :, :2]).norm(dim=-1), every)


def off_table(positions: torch.Tensor, domain_size: float = 100.0) -> torch.Tensor:
    """[B, K] bool: the sphere's centre ends outside the table's footprint (x or y outside [0, domain_size])."""
    return outside_table(positions[:, -1], domain_size)


def outside_table(points: torch.Tensor, domain_size: float = 100.0) -> torch.Tensor:
    """[...] bool for points [..., 3]: the centre lies outside the table's footprint [0, domain_size]^2."""
    xy = points[..., :2]
    return ((xy < 0) | (xy > domain_size)).any(dim=-1)


def path_excess_percent(positions: torch.Tensor, min_straight: float = 1.0) -> torch.Tensor:
    """[B, K]: 100 * (path length / straight-line distance from first to last point - 1).

    NaN where the straight-line distance is below `min_straight` (the ratio is meaningless, e.g. keep).
    """
    length = (positions[:, 1:] - positions[:, :-1]).norm(dim=-1).sum(dim=1)  # [B, K]
    straight = (positions[:, -1] - positions[:, 0]).norm(dim=-1)  # [B, K]
    excess = 100.0 * (length / straight.clamp_min(1e-12) - 1.0)
    return torch.where(straight >= min_straight, excess, torch.full_like(excess, math.nan))


def _steps_before_arrival(positions: torch.Tensor, goals: torch.Tensor, radius: float):
    """(arrived [B, K] bool, arrival [B, K] step index, before [B, T, K] bool): whether and at which step each
    sphere first comes within `radius` of its goal (0 if never), and which of its steps lie before that."""
    near = distances(positions, goals) < radius  # [B, T+1, K]
    arrived = near.any(dim=1)  # [B, K]
    arrival = near.double().argmax(dim=1)  # [B, K]: the first step within radius (0 if never)
    steps = torch.arange(positions.shape[1] - 1, device=positions.device)
    return arrived, arrival, steps[None, :, None] < arrival[:, None]


def sampled_every(positions: torch.Tensor, every: int) -> torch.Tensor:
    """positions [B, T+1, K, 3] kept at every `every`-th step and at the last: the path as frames recorded that
    often would show it."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    last = positions.shape[1] - 1
    kept = list(range(0, last, every)) + [last]
    return positions[:, kept]


def path_split_at_arrival(
    positions: torch.Tensor, goals: torch.Tensor, radius: float = WITHIN, min_straight: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the path excess comes from: the way to the goal, or the motion after reaching it.

    Returns (approach_excess, after_arrival_length), each [B, K]: the path excess in % of the path from the start
    to the first step within `radius` of the goal, measured against the straight line to that point (NaN where
    that line is shorter than `min_straight`), and the path length travelled from that step to the end, in
    domain units. Both are NaN for a sphere that never comes within `radius`.
    """
    steps = (positions[:, 1:] - positions[:, :-1]).norm(dim=-1)  # [B, T, K]
    arrived, arrival, before = _steps_before_arrival(positions, goals, radius)
    approach = (steps * before).sum(dim=1)
    after = (steps * ~before).sum(dim=1)
    index = arrival[:, None, :, None].expand(-1, 1, -1, 3)  # [B, 1, K, 3]
    straight = (positions.gather(1, index)[:, 0] - positions[:, 0]).norm(dim=-1)  # [B, K]
    excess = 100.0 * (approach / straight.clamp_min(1e-12) - 1.0)
    nan = torch.full_like(excess, math.nan)
    return torch.where(arrived & (straight >= min_straight), excess, nan), torch.where(arrived, after, nan)


def path_after_arrival_by_axis(
    positions: torch.Tensor, goals: torch.Tensor, radius: float = WITHIN
) -> tuple[torch.Tensor, torch.Tensor]:
    """(horizontal, vertical), each [B, K]: the path travelled from the first step within `radius` of the goal to
    the end, in the xy plane and along z (domain units; NaN for a sphere that never arrives). Tells a hover's
    drift across from its bobbing up and down; the two add up to at least path_split_at_arrival's length."""
    moves = positions[:, 1:] - positions[:, :-1]  # [B, T, K, 3]
    arrived, _, before = _steps_before_arrival(positions, goals, radius)
    after = (~before).double()
    horizontal = (moves[..., :2].norm(dim=-1) * after).sum(dim=1)
    vertical = (moves[..., 2].abs() * after).sum(dim=1)
    nan = torch.full_like(horizontal, math.nan)
    return torch.where(arrived, horizontal, nan), torch.where(arrived, vertical, nan)


def path_after_arrival_by_phase(
    positions: torch.Tensor, goals: torch.Tensor, radius: float = WITHIN, settle_steps: int = 100
) -> tuple[torch.Tensor, torch.Tensor]:
    """(settling, holding), each [B, K]: the path travelled in the `settle_steps` steps from the first step
    within `radius` of the goal, and from then to the end (domain units; NaN for a sphere that never arrives).
    Tells an arrived sphere's closing in on its goal, which a faster approach would shorten, from its drift
    while held; the two add up to path_split_at_arrival's length."""
    if settle_steps < 0:
        raise ValueError(f"settle_steps must be >= 0, got {settle_steps}")
    steps = (positions[:, 1:] - positions[:, :-1]).norm(dim=-1)  # [B, T, K]
    arrived, arrival, before = _steps_before_arrival(positions, goals, radius)
    step_index = torch.arange(steps.shape[1], device=positions.device)[None, :, None]  # [1, T, 1]
    holding_steps = step_index >= arrival[:, None] + settle_steps  # [B, T, K]
    settling = (steps * (~before & ~holding_steps)).sum(dim=1)
    holding = (steps * holding_steps).sum(dim=1)
    nan = torch.full_like(settling, math.nan)
    return torch.where(arrived, settling, nan), torch.where(arrived, holding, nan)


def emitted_volume(outputs: torch.Tensor) -> torch.Tensor:
    """[B]: mean emitter output over the episode and the 64 emitters (1 = every emitter full on)."""
    return outputs.flatten(1).mean(dim=1)


def volume_share_by_tile_distance(
    positions: torch.Tensor, outputs: torch.Tensor, domain_size: float = 100.0, edges=(10.0, 20.0, 30.0)
) -> dict[str, float]:
    """Where the emitted volume goes: its share from the tiles whose centre lies within each band of horizontal
    distance (units) to the nearest sphere, at the state the outputs were computed from. Keyed "0-10", ...,
    "30+" for the default edges. A policy that holds a sphere with the jets beneath it has most of its volume in
    the first bands; one that keeps every emitter half on, in the last, where most tiles are."""
    scales = FeatureScales(domain_size=domain_size, grid=outputs.shape[-1])
    nearest = nearest_sphere_distance(positions[:, :-1], scales)  # [B, T, G, G]: at the state the outputs saw
    bounds = (0.0, *edges, math.inf)
    total = outputs.sum().clamp_min(1e-12)
    return {
        (f"{low:g}-{high:g}" if high < math.inf else f"{low:g}+"): (
            outputs[(nearest >= low) & (nearest < high)].sum() / total
        ).item()
        for low, high in zip(bounds[:-1], bounds[1:])
    }


def emitter_change(outputs: torch.Tensor) -> torch.Tensor:
    """[B]: mean |u_k - u_{k-1}| over the steps and the emitters: 0 for steady jets, 1 for all-on/all-off flicker."""
    return (outputs[:, 1:] - outputs[:, :-1]).abs().flatten(1).mean(dim=1)


def velocity_reversal_share(positions: torch.Tensor) -> torch.Tensor:
    """[B, K]: share of steps whose displacement points against the previous one's (a sphere shaken back and forth
    at every step scores 1, a smooth path 0)."""
    steps = positions[:, 1:] - positions[:, :-1]  # [B, T, K, 3]
    return ((steps[:, 1:] * steps[:, :-1]).sum(dim=-1) < 0).double().mean(dim=1)


def on_its_side(positions: torch.Tensor) -> torch.Tensor:
    """[B, 2] bool: two objects, sphere 1 ends at x <= 15, sphere 2 at x >= 85."""
    final_x = positions[:, -1, :, 0]  # [B, K]
    return torch.stack([final_x[:, 0] <= LEFT_SIDE, final_x[:, 1] >= RIGHT_SIDE], dim=1)


def on_their_sides(positions: torch.Tensor) -> torch.Tensor:
    """[B] bool: two objects, both spheres end on their sides."""
    return on_its_side(positions).all(dim=1)
