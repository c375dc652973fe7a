"""Evaluation metrics on recorded trajectories (paper, "Evaluation"; issue 3's targets).

Trajectories are tensors: positions [B, T+1, K, 3] (initial state then one row per step), goals [B, K, 3],
emitter outputs [B, T, G, G]. Each metric is a function of those, so it can be checked on hand-made paths.
"""

from __future__ import annotations

import math

import torch

from models.features import FeatureScales, nearest_sphere_distance
from models.tasks import GOAL_HIGH, GOAL_LOW, starts_crossed, starts_head_on

WITHIN = 5.0  # domain units: the paper's tolerance
LEFT_SIDE, RIGHT_SIDE = 15.0, 85.0  # two objects: sphere 1 must end at x <= 15, sphere 2 at x >= 85
# The goals' z range (models.tasks) in 5-unit bands: 15, 20, ..., 50.
GOAL_HEIGHT_EDGES = tuple(float(z) for z in range(int(GOAL_LOW[2]), int(GOAL_HIGH[2]) + 1, 5))
# Goal regions: "edge" goals lie within EDGE_BAND of the table's side in x or y (the goals' xy range is 15-85),
# "high" goals at or above HIGH_GOAL (the goals' z range is 15-50).
EDGE_BAND, HIGH_GOAL = 30.0, 30.0
# Trip lengths, start to goal (domain units), in bands: a mean final distance can hang on a few long trips.
TRIP_EDGES = (0.0, 20.0, 40.0, 60.0, math.inf)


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
    near = distances(positions, goals) < radius  # [B, T+1, K]
    arrived = near.any(dim=1)  # [B, K]
    arrival = near.double().argmax(dim=1)  # [B, K]: the first step within radius (0 if never)
    before = torch.arange(steps.shape[1], device=steps.device)[None, :, None] < arrival[:, None]  # [B, T, K]
    approach = (steps * before).sum(dim=1)
    after = (steps * ~before).sum(dim=1)
    index = arrival[:, None, :, None].expand(-1, 1, -1, 3)  # [B, 1, K, 3]
    straight = (positions.gather(1, index)[:, 0] - positions[:, 0]).norm(dim=-1)  # [B, K]
    excess = 100.0 * (approach / straight.clamp_min(1e-12) - 1.0)
    nan = torch.full_like(excess, math.nan)
    return torch.where(arrived & (straight >= min_straight), excess, nan), torch.where(arrived, after, nan)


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
    sides = on_its_side(positions)  # [B, 2]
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
    wrong_side = (final_x[:, 0] >= RIGHT_SIDE) | (final_x[:, 1] <= LEFT_SIDE)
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
    success = on_their_sides(positions)  # [B]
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
    final = final_distance(positions, goals)[:, 0]  # [B]
    return {
        name: {
            "episodes": int(in_band.sum()),
            "mean": final[in_band].double().mean().item(),
            "beyond_5": (final[in_band] >= WITHIN).double().mean().item(),
        }
        for name, in_band in _bands(trip_length(positions, goals)[:, 0], edges)
    }


def farthest_episodes(positions: torch.Tensor, goals: torch.Tensor, ids: list[int], count: int = 10) -> list[dict]:
    """One sphere: the `count` episodes that end farthest from their goals, farthest first, each
    {"episode": id, "final_distance": d, "trip": start-to-goal distance}."""
    final = final_distance(positions, goals)[:, 0].double()  # [B]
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
    lost = off_table(positions, domain_size)[:, 0]  # [B]
    if not lost.any():
        return {"episodes": 0}
    path, goal, emitted = positions[lost, :, 0], goals[lost, 0], outputs[lost]  # [n, T+1, 3], [n, 3], [n, T, G, G]
    outside = outside_table(path, domain_size)  # [n, T+1]
    exit_step = outside.int().argmax(dim=1)  # [n]
    before = torch.arange(path.shape[1])[None] < exit_step[:, None]  # [n, T+1]
    near = (path - goal[:, None]).norm(dim=-1) < WITHIN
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
    outside = error.norm(dim=-1) >= WITHIN  # [B, T+1]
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


def _stats(values: torch.Tensor) -> dict:
    values = values[torch.isfinite(values)].double()
    if values.numel() == 0:
        return {"median": None, "mean": None, "p90": None, "count": 0}
    return {
        "median": torch.quantile(values, 0.5).item(),  # interpolated; torch.median takes the lower
        "mean": values.mean().item(),
        "p90": torch.quantile(values, 0.9).item(),
        "count": values.numel(),
    }


def _numbered(chosen: torch.Tensor, ids: list[int]) -> list[int]:
    """The ids of the episodes where the [B] bool `chosen` is true."""
    return [ids[i] for i in chosen.nonzero()[:, 0].tolist()]


def summarise(
    positions: torch.Tensor,
    goals: torch.Tensor,
    outputs: torch.Tensor,
    task_kind: str,
    episode_ids: list[int] | None = None,
) -> dict:
    """All metrics for one set of episodes, as JSON-ready numbers.

    task_kind: "keep" (within 5 at every step; no path excess), "move" or "two_objects". episode_ids: each
    episode's number in its seeded set (default 0, 1, ...), by which keep and two_objects list their failures
    and move its farthest episodes, so that two policies can be compared episode by episode.
    """
    ids = list(range(positions.shape[0])) if episode_ids is None else episode_ids
    final = final_distance(positions, goals)  # [B, K]
    summary = {
        "episodes": positions.shape[0],
        "steps": positions.shape[1] - 1,
        "final_distance": _stats(final.flatten()),
        "within_5_final": (final < WITHIN).all(dim=1).double().mean().item(),
        "closest_distance": _stats(closest_distance(positions, goals).flatten()),
        "median_distance_by_step": median_distance_by_step(positions, goals),
        "median_height_error_by_step": median_height_error_by_step(positions, goals),
        "median_horizontal_distance_by_step": median_horizontal_distance_by_step(positions, goals),
        "off_table_final": off_table(positions).double().mean().item(),
        "emitted_volume_mean": emitted_volume(outputs).mean().item(),
        "volume_share_by_tile_distance": volume_share_by_tile_distance(positions, outputs),
        "emitter_change_mean": emitter_change(outputs).mean().item(),
        "velocity_reversal_share": velocity_reversal_share(positions).mean().item(),
    }
    one_sphere = positions.shape[2] == 1
    if one_sphere:
        summary["within_5_final_by_goal_height"] = share_by_goal_height((final < WITHIN)[:, 0], goals)
        summary["lost_spheres"] = lost_spheres(positions, goals, outputs)
    if task_kind == "keep":
        largest = max_distance(positions, goals)  # [B, K]
        held = (largest < WITHIN).all(dim=1)  # [B]
        summary["max_distance"] = _stats(largest.flatten())
        summary["within_5_every_step"] = held.double().mean().item()
        summary["failed_episodes"] = _numbered(~held, ids)
        if one_sphere:
            summary["within_5_every_step_by_goal_height"] = share_by_goal_height(held, goals)
            summary["within_5_every_step_by_goal_region"] = share_by_goal_region(held, goals)
            summary["first_exits"] = first_exits(positions, goals)
    else:
        summary["path_excess_percent"] = _stats(path_excess_percent(positions).flatten())
        approach_excess, after_arrival = path_split_at_arrival(positions, goals)
        summary["approach_excess_percent"] = _stats(approach_excess.flatten())
        summary["path_after_arrival"] = _stats(after_arrival.flatten())
        if one_sphere:
            summary["final_distance_by_trip_length"] = final_distance_by_trip_length(positions, goals)
            summary["farthest_episodes"] = farthest_episodes(positions, goals, ids)
    if task_kind == "two_objects":
        delivered = on_their_sides(positions)  # [B]
        summary["on_their_sides"] = delivered.double().mean().item()
        summary["failed_episodes"] = _numbered(~delivered, ids)
        summary["on_its_side_by_sphere"] = on_its_side(positions).double().mean(dim=0).tolist()
        summary["failures"] = two_objects_failures(positions)
        summary["on_their_sides_by_start_order"] = on_their_sides_by_start_order(positions)
    return summary
