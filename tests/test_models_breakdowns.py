import pytest
import torch

from models import breakdowns
from models.summary import summarise


def path(*points):
    """A one-sphere trajectory [1, T+1, 1, 3] through the given points."""
    return torch.tensor(points, dtype=torch.float64)[None, :, None, :]


def test_two_objects_failures_tell_collisions_stranded_and_carried_spheres_apart():
    positions = torch.zeros(3, 3, 2, 3, dtype=torch.float64)  # B=3, T+1=3, K=2
    positions[..., 2] = 10.0  # resting on the table
    positions[:, :, 0, 0], positions[:, :, 1, 0] = 30.0, 70.0  # 40 apart
    positions[:, -1, 0, 0], positions[:, -1, 1, 0] = 5.0, 95.0  # episode 0: both on their side, never touching
    positions[1, 1, 1, 0] = 50.0  # episode 1: sphere 2 touches sphere 1 (gap 20), then sphere 1 ends short
    positions[1, -1, 0, 0] = 40.0
    positions[2, -1, 1] = torch.tensor([60.0, 0.0, 35.0])  # episode 2: sphere 2 ends short, held in the air
    positions[2, 1, 1, 2] = 55.0  # ... after rising above the goals' top (50) on the way
    positions[2, -1, 0, 0] = 90.0  # ... and sphere 1 ends on sphere 2's side
    failures = breakdowns.two_objects_failures(positions)
    assert failures == {
        "episodes": 2, "touched_all": pytest.approx(1 / 3), "rose_all": pytest.approx(1 / 3),
        "one_on_its_side": 0.5, "touched": 0.5, "short_one_in_the_air": 0.5, "rose": 0.5, "wrong_side": 0.5,
    }  # fmt: skip
    assert breakdowns.two_objects_failures(positions[:1]) == {"episodes": 0, "touched_all": 0.0, "rose_all": 0.0}
    summary = summarise(positions, torch.zeros(3, 2, 3), torch.zeros(3, 2, 8, 8), "two_objects")
    assert summary["failures"] == failures


def test_two_objects_success_by_start_order():
    positions = torch.zeros(3, 2, 2, 3, dtype=torch.float64)  # B=3, T+1=2, K=2
    positions[:, 0, 0, 0] = torch.tensor([30.0, 70.0, 80.0])  # episodes 1 and 2 start crossed
    positions[:, 0, 1, 0] = torch.tensor([70.0, 30.0, 20.0])
    positions[:, 0, 1, 1] = torch.tensor([0.0, 30.0, 5.0])  # episode 1 starts 30 apart in y, episode 2 head-on
    positions[:, -1, 0, 0] = torch.tensor([5.0, 5.0, 50.0])  # episode 2's sphere 1 ends short
    positions[:, -1, 1, 0] = 95.0
    split = breakdowns.on_their_sides_by_start_order(positions)
    assert split == {
        "crossed": {"episodes": 2, "share": 0.5},
        "apart": {"episodes": 1, "share": 1.0},
        "crossed_head_on": {"episodes": 1, "share": 0.0},
        "crossed_offset": {"episodes": 1, "share": 1.0},
    }
    only_apart = breakdowns.on_their_sides_by_start_order(positions[:1])
    assert only_apart["crossed"] == {"episodes": 0, "share": None}


def test_final_distance_by_trip_length_shows_which_trips_a_mean_hangs_on():
    goals = torch.tensor([[[50.0, 50.0, 20.0]]] * 3, dtype=torch.float64)
    positions = goals[:, None].repeat(1, 2, 1, 1)  # B=3, T+1=2: every sphere ends at its goal...
    positions[:, 0, 0, 0] -= torch.tensor([10.0, 50.0, 70.0])  # ...from trips of 10, 50 and 70 units
    positions[1, 1, 0, 1] += 2.0  # but the 50-unit trip ends 2 units off
    positions[2, 1, 0, 0] -= 30.0  # and the longest 30 units short
    bands = breakdowns.final_distance_by_trip_length(positions, goals)
    assert bands == {
        "0-20": {"episodes": 1, "mean": 0.0, "beyond_5": 0.0},
        "40-60": {"episodes": 1, "mean": 2.0, "beyond_5": 0.0},
        "60+": {"episodes": 1, "mean": 30.0, "beyond_5": 1.0},
    }
    farthest = breakdowns.farthest_episodes(positions, goals, ids=[5, 6, 7], count=2)
    assert [e["episode"] for e in farthest] == [7, 6]
    assert farthest[0]["final_distance"] == 30.0 and farthest[0]["trip"] == 70.0
    move = summarise(positions, goals, torch.zeros(3, 1, 8, 8, dtype=torch.float64), "move", [5, 6, 7])
    assert move["final_distance_by_trip_length"] == bands and move["farthest_episodes"][0]["episode"] == 7
    assert "farthest_episodes" not in summarise(positions, goals, torch.zeros(3, 1, 8, 8), "keep")


def test_share_by_goal_height_bands_the_goals_z():
    heights = torch.tensor([15.0, 17.0, 19.9, 20.0, 49.0, 50.0], dtype=torch.float64)
    goals = torch.stack([torch.full_like(heights, 50.0), torch.full_like(heights, 50.0), heights], dim=-1)[:, None]
    success = torch.tensor([True, False, False, True, True, False])
    bands = breakdowns.share_by_goal_height(success, goals)
    assert list(bands) == ["15-20", "20-25", "45-50"]  # empty bands are left out; 50 falls in the last
    assert bands["15-20"] == {"episodes": 3, "share": pytest.approx(1 / 3)}
    assert bands["45-50"] == {"episodes": 2, "share": 0.5}

    positions = goals[:, None].repeat(1, 3, 1, 1)  # B=6, T+1=3, all at their goals
    positions[[1, 2, 5], 1, 0, 0] += 6.0  # these stray at step 1 and come back
    summary = summarise(positions, goals, torch.zeros(6, 2, 8, 8, dtype=torch.float64), "keep")
    assert summary["within_5_every_step_by_goal_height"] == bands
    assert all(band["share"] == 1.0 for band in summary["within_5_final_by_goal_height"].values())
    two = summarise(positions.repeat(1, 1, 2, 1), goals.repeat(1, 2, 1), torch.zeros(6, 2, 8, 8), "keep")
    assert "within_5_every_step_by_goal_height" not in two  # one sphere's height per episode only


def test_share_by_goal_region_splits_edge_from_centre_and_low_from_high():
    goals = torch.tensor(
        [[50.0, 50.0, 20.0], [50.0, 50.0, 45.0], [84.0, 50.0, 45.0], [50.0, 20.0, 45.0], [70.0, 70.0, 29.9]],
        dtype=torch.float64,
    )[:, None]
    success = torch.tensor([True, True, False, True, False])
    regions = breakdowns.share_by_goal_region(success, goals)
    assert list(regions) == ["centre, low", "centre, high", "edge, high"]  # (70, 70) is 30 from the side
    assert regions["centre, low"] == {"episodes": 2, "share": 0.5}
    assert regions["edge, high"] == {"episodes": 2, "share": 0.5}


def test_first_exits_name_the_direction_a_held_sphere_leaves_in():
    goals = torch.tensor([[20.0, 50.0, 40.0], [20.0, 50.0, 40.0], [80.0, 50.0, 20.0], [50.0, 50.0, 30.0]])
    positions = goals[:, None, None].repeat(1, 5, 1, 1).double()  # B=4, T+1=5, K=1, all held
    positions[0, 2:, 0, 2] += 6.0  # rises out at step 2
    positions[1, 3:, 0, 0] += 5.5  # slides towards the centre (+x from x = 20) at step 3
    positions[2, 1:, 0, 0] += 7.0  # slides outwards (+x from x = 80) at step 1
    positions[2, 1:, 0, 2] -= 6.0  # and sinks, less than it slides
    exits = breakdowns.first_exits(positions, goals[:, None].double())
    assert exits == {
        "episodes": 3, "median_step": 2.0, "above": pytest.approx(1 / 3), "below": 0.0,
        "inward": pytest.approx(1 / 3), "outward": pytest.approx(1 / 3),
    }  # fmt: skip
    assert breakdowns.first_exits(positions[3:], goals[3:, None].double()) == {"episodes": 0}
    summary = summarise(positions, goals[:, None].double(), torch.zeros(4, 4, 8, 8), "keep")
    assert summary["first_exits"] == exits
    assert summary["within_5_every_step_by_goal_region"]["edge, high"] == {"episodes": 2, "share": 0.0}


def test_lost_spheres_tell_a_sphere_lifted_past_its_goal_from_one_that_never_arrived():
    goal = [50.0, 50.0, 30.0]
    lifted = path([50, 50, 10], [50, 50, 30], [50, 50, 45], [80, 50, 50], [101, 50, 40], [120, 50, 10])
    stray = path([95, 50, 10], [98, 50, 12], [101, 50, 12], [104, 50, 10], [106, 50, 10], [108, 50, 10])
    held = path([50, 50, 10], [50, 50, 30], [50, 50, 30], [50, 50, 30], [50, 50, 30], [50, 50, 30])
    positions = torch.cat([lifted, stray, held])
    goals = torch.tensor([goal] * 3, dtype=torch.float64)[:, None]
    outputs = torch.ones(3, 5, 8, 8, dtype=torch.float64)
    outputs[0, 2:] = 0.1  # the lifted sphere's emitters are nearly off from step 2 on
    lost = breakdowns.lost_spheres(positions, goals, outputs)
    assert lost["episodes"] == 2
    assert lost["arrived_first"] == 0.5 and lost["rose_above_goal"] == 0.5
    assert lost["median_exit_step"] == pytest.approx(3.0)  # steps 4 and 2
    assert lost["median_peak_above_goal"] == pytest.approx((20.0 + -18.0) / 2)
    assert lost["output_while_above"] == pytest.approx(0.1)  # steps 2 and 3: 15 and 20 above the goal
    assert breakdowns.lost_spheres(held, goals[2:], outputs[2:]) == {"episodes": 0}
    assert summarise(positions, goals, outputs, "move")["lost_spheres"] == lost
