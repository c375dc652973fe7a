import math

import pytest
import torch

from models import metrics
from models.summary import summarise


def path(*points):
    """A one-sphere trajectory [1, T+1, 1, 3] through the given points."""
    return torch.tensor(points, dtype=torch.float64)[None, :, None, :]


def test_straight_path_has_no_excess_and_an_l_shaped_one_forty_percent():
    straight = path([0, 0, 10], [1, 0, 10], [3, 0, 10], [6, 0, 10])
    assert metrics.path_excess_percent(straight).item() == pytest.approx(0.0)
    corner = path([0, 0, 10], [3, 0, 10], [3, 4, 10])  # length 7, straight line 5
    assert metrics.path_excess_percent(corner).item() == pytest.approx(40.0)


def test_path_excess_is_undefined_without_displacement():
    loop = path([5, 5, 10], [6, 5, 10], [5, 5, 10])
    assert math.isnan(metrics.path_excess_percent(loop).item())


def test_path_excess_splits_into_the_approach_and_the_motion_after_arrival():
    goal = torch.tensor([[[10.0, 0.0, 10.0]]], dtype=torch.float64)
    # Straight in to 4 units from the goal (arrival at step 2), then 1 unit out and back again: 2 more units.
    traj = path([0, 0, 10], [3, 0, 10], [6, 0, 10], [6, 1, 10], [6, 0, 10])
    approach_excess, after_arrival = metrics.path_split_at_arrival(traj, goal)
    assert approach_excess.item() == pytest.approx(0.0) and after_arrival.item() == pytest.approx(2.0)
    detour = path([0, 0, 10], [0, 4, 10], [3, 4, 10], [6, 0, 10])  # 4 + 3 + 5 = 12 against a straight 6
    assert metrics.path_split_at_arrival(detour, goal)[0].item() == pytest.approx(100.0)
    never = path([0, 0, 10], [1, 0, 10])
    assert all(math.isnan(v.item()) for v in metrics.path_split_at_arrival(never, goal))
    started_there = path([9, 0, 10], [10, 0, 10])  # within 5 from the start: no approach to measure
    approach_excess, after_arrival = metrics.path_split_at_arrival(started_there, goal)
    assert math.isnan(approach_excess.item()) and after_arrival.item() == pytest.approx(1.0)


def test_path_after_arrival_splits_into_drift_and_bobbing():
    goal = torch.tensor([[[10.0, 0.0, 10.0]]], dtype=torch.float64)
    # Straight in to 4 units (arrival at step 2), then 1 across, 2 up, and 1 across with 1 down together.
    traj = path([0, 0, 10], [3, 0, 10], [6, 0, 10], [6, 1, 10], [6, 1, 12], [6, 0, 11])
    horizontal, vertical = metrics.path_after_arrival_by_axis(traj, goal)
    assert horizontal.item() == pytest.approx(2.0) and vertical.item() == pytest.approx(3.0)
    never = path([0, 0, 10], [1, 0, 10])
    assert all(math.isnan(v.item()) for v in metrics.path_after_arrival_by_axis(never, goal))


def test_path_after_arrival_splits_into_settling_and_holding():
    goal = torch.tensor([[[10.0, 0.0, 10.0]]], dtype=torch.float64)
    # Arrival at step 2 (4 units out); 2 settling steps of 1 and 2 units, then 2 held steps of 0.5 each.
    traj = path([0, 0, 10], [3, 0, 10], [6, 0, 10], [7, 0, 10], [9, 0, 10], [9, 0.5, 10], [9, 0, 10])
    settling, holding = metrics.path_after_arrival_by_phase(traj, goal, settle_steps=2)
    assert settling.item() == pytest.approx(3.0) and holding.item() == pytest.approx(1.0)
    after_arrival = metrics.path_split_at_arrival(traj, goal)[1]
    assert (settling + holding).item() == pytest.approx(after_arrival.item())
    settling, holding = metrics.path_after_arrival_by_phase(traj, goal, settle_steps=100)  # beyond the end
    assert settling.item() == pytest.approx(4.0) and holding.item() == 0.0
    never = path([0, 0, 10], [1, 0, 10])
    assert all(math.isnan(v.item()) for v in metrics.path_after_arrival_by_phase(never, goal))
    with pytest.raises(ValueError, match="settle_steps must be >= 0"):
        metrics.path_after_arrival_by_phase(traj, goal, settle_steps=-1)


def test_sampling_a_path_coarser_keeps_its_ends_and_drops_its_zigzag():
    zigzag = path([0, 0, 10], [1, 1, 10], [2, 0, 10], [3, 1, 10], [4, 0, 10])
    assert metrics.path_excess_percent(zigzag).item() == pytest.approx(100 * (math.sqrt(2) - 1))
    assert metrics.path_excess_percent(metrics.sampled_every(zigzag, 2)).item() == pytest.approx(0.0)
    assert metrics.sampled_every(zigzag, 3)[0, :, 0, 0].tolist() == [0.0, 3.0, 4.0]  # the last step is kept
    with pytest.raises(ValueError, match="every must be >= 1"):
        metrics.sampled_every(zigzag, 0)


def test_final_and_max_distance():
    goal = torch.tensor([[[3.0, 4.0, 10.0]]], dtype=torch.float64)
    traj = path([0, 0, 10], [3, 4, 22], [3, 4, 13])
    assert metrics.final_distance(traj, goal).item() == pytest.approx(3.0)
    assert metrics.max_distance(traj, goal).item() == pytest.approx(12.0)
    assert metrics.closest_distance(traj, goal).item() == pytest.approx(3.0)
    reach_then_drift = path([0, 0, 10], [3, 4, 10], [3, 4, 10], [3, 4, 20])
    assert metrics.closest_distance(reach_then_drift, goal).item() == pytest.approx(0.0)
    assert metrics.final_distance(reach_then_drift, goal).item() == pytest.approx(10.0)
    assert metrics.distances(traj, goal).shape == (1, 3, 1)


def test_two_objects_sides():
    positions = torch.zeros(3, 2, 2, 3, dtype=torch.float64)  # B=3, T+1=2, K=2
    positions[:, -1, 0, 0] = torch.tensor([10.0, 15.0, 20.0])
    positions[:, -1, 1, 0] = torch.tensor([90.0, 84.0, 95.0])
    assert metrics.on_their_sides(positions).tolist() == [True, False, False]
    assert metrics.on_its_side(positions).tolist() == [[True, True], [True, False], [False, True]]


def test_summaries():
    goals = torch.tensor([[[50.0, 50.0, 20.0]], [[50.0, 50.0, 20.0]]], dtype=torch.float64)
    positions = goals[:, None].repeat(1, 4, 1, 1)  # B=2, T+1=4
    positions[1, 2, 0, 0] += 6.0  # episode 2 strays 6 units at step 2, then comes back
    outputs = torch.zeros(2, 3, 8, 8, dtype=torch.float64)
    outputs[0] = 0.5
    keep = summarise(positions, goals, outputs, "keep")
    assert keep["within_5_final"] == 1.0 and keep["within_5_every_step"] == 0.5
    assert keep["emitted_volume_mean"] == pytest.approx(0.25)
    assert keep["final_distance"]["median"] == 0.0 and "path_excess_percent" not in keep
    assert keep["failed_episodes"] == [1]
    assert summarise(positions, goals, outputs, "keep", episode_ids=[4, 9])["failed_episodes"] == [9]

    positions[:, 0, 0, 0] -= 30.0  # both now start 30 units away in x
    move = summarise(positions, goals, outputs, "move")
    assert move["path_excess_percent"]["median"] == pytest.approx(100 * (42 / 30 - 1) / 2)
    assert move["approach_excess_percent"]["median"] == 0.0  # both go straight in; episode 2 strays after
    assert move["path_after_arrival"]["mean"] == pytest.approx(12.0 / 2)
    assert move["path_after_arrival_horizontal"]["mean"] == pytest.approx(12.0 / 2)
    assert move["path_after_arrival_vertical"]["mean"] == 0.0
    assert move["path_excess_percent_sampled_every"]["10"]["median"] == pytest.approx(0.0)  # first and last only
    assert move["final_distance"]["p90"] == 0.0 and move["steps"] == 3
    assert move["median_distance_by_step"] == {"0": 30.0, "3": 0.0}  # every 50 steps and the last
    assert metrics.median_distance_by_step(positions, goals, every=2) == {"0": 30.0, "2": 3.0, "3": 0.0}


def test_height_error_horizontal_distance_and_off_table():
    goals = torch.tensor([[[50.0, 50.0, 20.0]], [[90.0, 50.0, 20.0]]], dtype=torch.float64)
    positions = goals[:, None].repeat(1, 3, 1, 1)  # B=2, T+1=3
    positions[:, 1, 0, 2] += torch.tensor([4.0, 8.0])  # both rise above their goals at step 1
    positions[:, 2, 0, 0] += torch.tensor([3.0, 15.0])  # then drift along x; episode 2 off the table
    positions[:, 2, 0, 2] -= 2.0  # and sink below
    assert metrics.median_height_error_by_step(positions, goals, every=1) == {"0": 0.0, "1": 6.0, "2": -2.0}
    assert metrics.median_horizontal_distance_by_step(positions, goals, every=1) == {"0": 0.0, "1": 0.0, "2": 9.0}
    assert metrics.off_table(positions).tolist() == [[False], [True]]
    summary = summarise(positions, goals, torch.zeros(2, 2, 8, 8, dtype=torch.float64), "keep")
    assert summary["off_table_final"] == 0.5 and summary["median_height_error_by_step"]["2"] == -2.0


def test_emitter_change_and_velocity_reversals_tell_flicker_from_steady_control():
    steady = torch.full((1, 4, 8, 8), 0.3, dtype=torch.float64)
    flicker = torch.zeros(1, 4, 8, 8, dtype=torch.float64)
    flicker[:, 1::2] = 1.0  # all on at every other step
    assert metrics.emitter_change(steady).item() == 0.0
    assert metrics.emitter_change(flicker).item() == pytest.approx(1.0)
    assert metrics.emitter_change(torch.cat([steady, flicker])).shape == (2,)

    smooth = path([0, 0, 10], [1, 0, 10], [2, 0.5, 10], [3, 1, 10])
    shaken = path([0, 0, 10], [0, 0, 11], [0, 0, 10], [0, 0, 11])  # up, down, up
    half = path([0, 0, 10], [1, 0, 10], [0, 0, 10], [-1, 0, 10])  # turns back once in two chances
    assert metrics.velocity_reversal_share(smooth).item() == 0.0
    assert metrics.velocity_reversal_share(shaken).item() == 1.0
    assert metrics.velocity_reversal_share(half).item() == pytest.approx(0.5)
    summary = summarise(shaken, torch.tensor([[[0.0, 0.0, 10.0]]]), flicker[:, :3], "keep")
    assert summary["emitter_change_mean"] == pytest.approx(1.0) and summary["velocity_reversal_share"] == 1.0


def test_volume_share_by_tile_distance_tells_jets_beneath_the_sphere_from_jets_everywhere():
    at_corner_tile = path([6.25, 6.25, 10], [6.25, 6.25, 10])  # over tile (0, 0)'s centre; tiles 12.5 wide
    beneath = torch.zeros(1, 1, 8, 8, dtype=torch.float64)
    beneath[..., 0, 0] = 0.8
    everywhere = torch.full((1, 1, 8, 8), 0.5, dtype=torch.float64)
    assert metrics.volume_share_by_tile_distance(at_corner_tile, beneath) == {
        "0-10": 1.0,
        "10-20": 0.0,
        "20-30": 0.0,
        "30+": 0.0,
    }
    # tile distances 0; 12.5 (x2) and 17.7; 25 (x2) and 28.0 (x2); the other 56 tiles beyond 30
    assert metrics.volume_share_by_tile_distance(at_corner_tile, everywhere) == pytest.approx(
        {"0-10": 1 / 64, "10-20": 3 / 64, "20-30": 4 / 64, "30+": 56 / 64}
    )
    two_spheres = torch.cat([at_corner_tile, path([93.75, 6.25, 10], [93.75, 6.25, 10])], dim=2)  # tile (7, 0) too
    assert metrics.volume_share_by_tile_distance(two_spheres, everywhere)["0-10"] == pytest.approx(2 / 64)
    summary = summarise(at_corner_tile, torch.tensor([[[6.25, 6.25, 10.0]]]), beneath, "keep")
    assert summary["volume_share_by_tile_distance"]["0-10"] == 1.0
