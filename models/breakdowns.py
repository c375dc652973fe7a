"""Where a policy's failures lie: its episodes split by goal height and region, by trip length, by the two
spheres' start order, and how the spheres it loses leave (issue 3's evaluation, models/EXPERIMENTS.md).

Each breakdown is a function of recorded trajectories, as the metrics are (models.metrics: positions
[B, T+1, K, 3], goals [B, K, 3], outputs [B, T, G, G]), so it can be checked on hand-made paths.
"""

from __future__ import annotations

import math

import torch

from models import metrics
from models.tasks import GOAL_HIGH, GOAL_LOW, starts_crossed, starts_head_on

# The goals' z range (models.tasks) in 5-unit bands: 15, 20, ..., 50.
GOAL_HEIGHT_EDGES = tuple(float(z) for z in range(int(GOAL_LOW[2]), int(GOAL_HIGH[2]) + 1, 5))
# Goal regions: "edge" goals lie within EDGE_BAND of the table's side in x or y (the goals' xy range is 15-85),
# "high" goals at or above HIGH_GOAL (the goals' z range is 15-50).
EDGE_BAND, HIGH_GOAL = 30.0, 30.0
# Trip lengths, start to goal (domain units), in bands: a mean final distance can hang on a few long trips.
TRIP_EDGES = (0.0, 20.0, 40.0, 60.0, math.inf)


def two_objects_failures(
    positions: torch.Tensor, sphere_radius: float = 10.0, tolerance: float = 1.0, goal_top: float = GOAL_HIGH[2]
) -> dict:
    """How two-objects episodes fail: of the episodes in which not both spheres end on their side, the shares in
    which one of them does, in which the spheres touched (centres within 2 radii + `tolerance` at some step),
    in which a sphere left short of its side ends in the air (more than `tolerance` above resting height), in
    which a sphere rose above `goal_top` (the top of the goal box) at some step, and in which a sphere ends on
    the other's side (carried across with it, x >= 85 for sphere 1 or x <= 15 for sphere 2).

    Returns {"episodes": n, "one_on_its_side": ..., "touched": ..., "short_one_in_the_air": ..., "rose": ...,
    "wrong_side": ...},
    plus "touched" and "rose" over all episodes as "touched_all" and "rose_all"; n = 0 gives only
    {"episodes": 0, "touched_all": ..., "rose_all": ...}.
    """
    gap = (positions[:, :, 0] - positions[:, :, 1]).norm(dim=-1).amin(dim=1)  # [B]: closest centre distance
    touched = gap <= 2 * sphere_radius + tolerance
    sides = metrics.on_its_side(positions)  # [B, 2]
    failed = ~sides.all(dim=1)
    rose = (positions[..., 2] > goal_top).flatten(1).any(dim=1)  # [B]
    result = {
        "episodes": int(failed.sum()),
        "touched_all": touched.double().mean().item(),
        "rose_all": rose.double().mean().item(),
    }
    if not failed.any():
        return result
    in_the_air = positions[:, -1, :, 2] > sphere_radius + tolerance  # [B, 2]
    short_in_the_air = (in_the_air & ~sides).any(dim=1)
    final_x = positions[:, -1, :, 0]  # [B, 2]
    wrong_side = (final_x[:, 0] >= metrics.RIGHT_SIDE) | (final_x[:, 1] <= metrics.LEFT_SIDE)
    return {
        **result,
        "one_on_its_side": sides[failed].any(dim=1).double().mean().item(),
        "touched": touched[failed].double().mean().item(),
        "short_one_in_the_air": short_in_the_air[failed].double().mean().item(),
        "rose": rose[failed].double().mean().item(),
        "wrong_side": wrong_side[failed].double().mean().item(),
    }


def on_their_sides_by_start_order(positions: torch.Tensor) -> dict[str, dict]:
    """Two objects: both on their sides, split by the start order. "crossed": sphere 1 starts right of sphere 2
    (models.tasks.starts_crossed); "apart": it does not; the crossed split again into "crossed_head_on", less than
    HEAD_ON_GAP apart in y at the start (models.tasks.starts_head_on), and "crossed_offset". Each
    {"episodes": n, "share": ...} (share None if n = 0).
    """
    success = metrics.on_their_sides(positions)  # [B]
    crossed = starts_crossed(positions[:, 0])  # [B]
    head_on = starts_head_on(positions[:, 0])  # [B]
    result = {}
    splits = (
        ("crossed", crossed),
        ("apart", ~crossed),
        ("crossed_head_on", crossed & head_on),
        ("crossed_offset", crossed & ~head_on),
    )
    for name, chosen in splits:
        share = success[chosen].double().mean().item() if chosen.any() else None
        result[name] = {"episodes": int(chosen.sum()), "share": share}
    return result


def _bands(values: torch.Tensor, edges: tuple[float, ...]) -> list[tuple[str, torch.Tensor]]:
    """(name, [B] bool mask) per band [edges[i], edges[i + 1]) of `values` [B] holding at least one: the last band
    includes its top edge; named "low-high", or "low+" when the top edge is infinite."""
    bands = []
    for i, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        below_top = (values <= high) if i == len(edges) - 2 else (values < high)
        in_band = (values >= low) & below_top
        if in_band.any():
            bands.append((f"{low:g}+" if math.isinf(high) else f"{low:g}-{high:g}", in_band))
    return bands


def share_by_goal_height(
    success: torch.Tensor, goals: torch.Tensor, edges: tuple[float, ...] = GOAL_HEIGHT_EDGES
) -> dict[str, dict]:
    """success [B] bool, goals [B, 1, 3] -> {"15-20": {"episodes": n, "share": s}, ...}: which heights fail.

    One entry per band [edges[i], edges[i + 1]) with at least one episode; the last band includes its top edge.
    """
    return {
        name: {"episodes": int(in_band.sum()), "share": success[in_band].double().mean().item()}
        for name, in_band in _bands(goals[:, 0, 2], edges)
    }


def trip_length(positions: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """[B, K]: the straight distance from each sphere's start to its goal."""
    return (goals - positions[:, 0]).norm(dim=-1)


def final_distance_by_trip_length(
    positions: torch.Tensor, goals: torch.Tensor, edges: tuple[float, ...] = TRIP_EDGES
) -> dict[str, dict]:
    """One sphere: {"0-20": {"episodes": n, "mean": m, "beyond_5": s}, ...}, the final distance's mean and the
    share of episodes ending beyond 5 units, by the straight distance from the start to the goal, one entry per
    band with at least one episode (`_bands`: "60+" for the open last band).
    """
    final = metrics.final_distance(positions, goals)[:, 0]  # [B]
    return {
        name: {
            "episodes": int(in_band.sum()),
            "mean": final[in_band].double().mean().item(),
            "beyond_5": (final[in_band] >= metrics.WITHIN).double().mean().item(),
        }
        for name, in_band in _bands(trip_length(positions, goals)[:, 0], edges)
    }


def farthest_episodes(positions: torch.Tensor, goals: torch.Tensor, ids: list[int], count: int = 10) -> list[dict]:
    """One sphere: the `count` episodes that end farthest from their goals, farthest first, each
    {"episode": id, "final_distance": d, "trip": start-to-goal distance}."""
    final = metrics.final_distance(positions, goals)[:, 0].double()  # [B]
    trip = trip_length(positions, goals)[:, 0].double()  # [B]
    order = final.argsort(descending=True)[:count].tolist()
    return [{"episode": ids[i], "final_distance": final[i].item(), "trip": trip[i].item()} for i in order]


def share_by_goal_region(success: torch.Tensor, goals: torch.Tensor, domain_size: float = 100.0) -> dict[str, dict]:
    """success [B] bool, goals [B, 1, 3] -> {"centre, low": {"episodes": n, "share": s}, ...}.

    Crosses where the goal lies on the table (edge: within EDGE_BAND of a side in x or y; centre: the rest)
    with its height (low: z < HIGH_GOAL; high: the rest); regions without episodes are left out.
    """
    xy, z = goals[:, 0, :2], goals[:, 0, 2]
    to_side = torch.minimum(xy, domain_size - xy).amin(dim=-1)  # [B]
    regions = {}
    for place, at_place in (("centre", to_side >= EDGE_BAND), ("edge", to_side < EDGE_BAND)):
        for level, at_level in (("low", z < HIGH_GOAL), ("high", z >= HIGH_GOAL)):
            inside = at_place & at_level
            if inside.any():
                regions[f"{place}, {level}"] = {
                    "episodes": int(inside.sum()),
                    "share": success[inside].double().mean().item(),
                }
    return regions


def lost_spheres(
    positions: torch.Tensor, goals: torch.Tensor, outputs: torch.Tensor, domain_size: float = 100.0, rise: float = 10.0
) -> dict:
    """How spheres (one per episode) that end off the table got there.

    For every episode whose sphere ends outside the table's footprint: whether it had come within 5 units of its
    goal before it first left the footprint ("arrived_first"), whether it had risen more than `rise` units above
    its goal by then ("rose_above_goal"), the first step outside ("median_exit_step"), the highest it rose above
    its goal before it ("median_peak_above_goal"), and the mean emitter output over the steps it spent more than
    `rise` above its goal ("output_while_above", over the episodes that rose: the emitters can only push up, and
    a sphere above its goal comes down only as fast as the fluid beneath it slows). Shares are over the n lost
    episodes; n = 0 gives only {"episodes": 0}.
    """
    lost = metrics.off_table(positions, domain_size)[:, 0]  # [B]
    if not lost.any():
        return {"episodes": 0}
    path, goal, emitted = positions[lost, :, 0], goals[lost, 0], outputs[lost]  # [n, T+1, 3], [n, 3], [n, T, G, G]
    outside = metrics.outside_table(path, domain_size)  # [n, T+1]
    exit_step = outside.int().argmax(dim=1)  # [n]
    before = torch.arange(path.shape[1])[None] < exit_step[:, None]  # [n, T+1]
    near = (path - goal[:, None]).norm(dim=-1) < metrics.WITHIN
    height = path[..., 2] - goal[:, None, 2]  # [n, T+1]
    peak = height.masked_fill(~before, -math.inf).amax(dim=1)  # [n]
    above = (height > rise) & before  # [n, T+1]
    mean_output = emitted.flatten(2).mean(dim=2)  # [n, T], the output of step k acts on state k
    rose = above.any(dim=1)
    summary = {
        "episodes": int(lost.sum()),
        "arrived_first": (near & before).any(dim=1).double().mean().item(),
        "rose_above_goal": rose.double().mean().item(),
        "median_exit_step": torch.quantile(exit_step.double(), 0.5).item(),
        "median_peak_above_goal": torch.quantile(peak.double(), 0.5).item(),
    }
    if rose.any():
        weights = above[:, :-1].double()
        summary["output_while_above"] = ((mean_output * weights).sum() / weights.sum()).item()
    return summary


def first_exits(positions: torch.Tensor, goals: torch.Tensor, domain_size: float = 100.0) -> dict:
    """How held spheres (one per episode) first leave the 5-unit ball around their goal.

    For every episode that leaves it: the step, and the direction of the error at that step: "above" or "below"
    the goal when the height error is the larger part, otherwise "inward" (towards the table's centre) or
    "outward". Returns {"episodes": n, "median_step": s, "above": share, "below": ..., "inward": ..., "outward": ...}
    with the shares over the n episodes that left; n = 0 gives only {"episodes": 0}.
    """
    error = positions[:, :, 0] - goals[:, None, 0]  # [B, T+1, 3]
    outside = error.norm(dim=-1) >= metrics.WITHIN  # [B, T+1]
    left = outside.any(dim=1)  # [B]
    if not left.any():
        return {"episodes": 0}
    step = outside.int().argmax(dim=1)[left]  # [n], the first step outside
    at_exit = error[left].gather(1, step[:, None, None].expand(-1, 1, 3))[:, 0]  # [n, 3]
    towards_centre = domain_size / 2 - goals[left, 0, :2]  # [n, 2]
    vertical = at_exit[:, 2].abs() >= at_exit[:, :2].norm(dim=-1)
    inward = (at_exit[:, :2] * towards_centre).sum(dim=-1) > 0
    directions = {
        "above": vertical & (at_exit[:, 2] > 0),
        "below": vertical & (at_exit[:, 2] <= 0),
        "inward": ~vertical & inward,
        "outward": ~vertical & ~inward,
    }
    return {
        "episodes": int(left.sum()),
        "median_step": torch.quantile(step.double(), 0.5).item(),
        **{name: chosen.double().mean().item() for name, chosen in directions.items()},
    }
