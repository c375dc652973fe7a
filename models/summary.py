"""metrics.json's numbers for one set of evaluated episodes: the metrics (models.metrics) and where the failures
lie (models.breakdowns), chosen by the task's kind, as JSON-ready numbers."""

from __future__ import annotations

import torch

from models import breakdowns, metrics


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
    final = metrics.final_distance(positions, goals)  # [B, K]
    summary = {
        "episodes": positions.shape[0],
        "steps": positions.shape[1] - 1,
        "final_distance": _stats(final.flatten()),
        "within_5_final": (final < metrics.WITHIN).all(dim=1).double().mean().item(),
        "closest_distance": _stats(metrics.closest_distance(positions, goals).flatten()),
        "median_distance_by_step": metrics.median_distance_by_step(positions, goals),
        "median_height_error_by_step": metrics.median_height_error_by_step(positions, goals),
        "median_horizontal_distance_by_step": metrics.median_horizontal_distance_by_step(positions, goals),
        "off_table_final": metrics.off_table(positions).double().mean().item(),
        "emitted_volume_mean": metrics.emitted_volume(outputs).mean().item(),
        "volume_share_by_tile_distance": metrics.volume_share_by_tile_distance(positions, outputs),
        "emitter_change_mean": metrics.emitter_change(outputs).mean().item(),
        "velocity_reversal_share": metrics.velocity_reversal_share(positions).mean().item(),
    }
    one_sphere = positions.shape[2] == 1
    if one_sphere:
        ended_within = (final < metrics.WITHIN)[:, 0]  # [B]
        summary["within_5_final_by_goal_height"] = breakdowns.share_by_goal_height(ended_within, goals)
        summary["lost_spheres"] = breakdowns.lost_spheres(positions, goals, outputs)
    if task_kind == "keep":
        largest = metrics.max_distance(positions, goals)  # [B, K]
        held = (largest < metrics.WITHIN).all(dim=1)  # [B]
        summary["max_distance"] = _stats(largest.flatten())
        summary["within_5_every_step"] = held.double().mean().item()
        summary["failed_episodes"] = _numbered(~held, ids)
        if one_sphere:
            summary["within_5_every_step_by_goal_height"] = breakdowns.share_by_goal_height(held, goals)
            summary["within_5_every_step_by_goal_region"] = breakdowns.share_by_goal_region(held, goals)
            summary["first_exits"] = breakdowns.first_exits(positions, goals)
    else:
        summary["path_excess_percent"] = _stats(metrics.path_excess_percent(positions).flatten())
        approach_excess, after_arrival = metrics.path_split_at_arrival(positions, goals)
        summary["approach_excess_percent"] = _stats(approach_excess.flatten())
        summary["path_after_arrival"] = _stats(after_arrival.flatten())
        horizontal, vertical = metrics.path_after_arrival_by_axis(positions, goals)
        summary["path_after_arrival_horizontal"] = _stats(horizontal.flatten())
        summary["path_after_arrival_vertical"] = _stats(vertical.flatten())
        settling, holding = metrics.path_after_arrival_by_phase(positions, goals)
        summary["path_after_arrival_settling"] = _stats(settling.flatten())  # its first 100 steps
        summary["path_after_arrival_holding"] = _stats(holding.flatten())
        # The paper's paths may be recorded frames, not steps: does the excess outlast a coarser sampling?
        summary["path_excess_percent_sampled_every"] = {
            str(every): _stats(metrics.path_excess_percent(metrics.sampled_every(positions, every)).flatten())
            for every in (10, 50)
        }
        if one_sphere:
            summary["final_distance_by_trip_length"] = breakdowns.final_distance_by_trip_length(positions, goals)
            summary["farthest_episodes"] = breakdowns.farthest_episodes(positions, goals, ids)
    if task_kind == "two_objects":
        delivered = metrics.on_their_sides(positions)  # [B]
        summary["on_their_sides"] = delivered.double().mean().item()
        summary["failed_episodes"] = _numbered(~delivered, ids)
        summary["on_its_side_by_sphere"] = metrics.on_its_side(positions).double().mean(dim=0).tolist()
        summary["failures"] = breakdowns.two_objects_failures(positions)
        summary["on_their_sides_by_start_order"] = breakdowns.on_their_sides_by_start_order(positions)
    return summary
