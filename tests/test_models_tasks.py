import dataclasses

import pytest
import torch

import sim
from models.tasks import GOAL_HIGH, GOAL_LOW, TASKS, get_task, random_pushes, sample_episodes, starts_head_on


def draw(name, batch=400, seed=0, train=False):
    task = get_task(name)
    return sample_episodes(task.train if train else task.eval, batch, torch.Generator().manual_seed(seed))


def test_goals_in_the_draggable_box_and_starts_on_the_table():
    e = draw("move")
    assert (e.goals >= torch.tensor(GOAL_LOW, dtype=e.goals.dtype)).all()
    assert (e.goals <= torch.tensor(GOAL_HIGH, dtype=e.goals.dtype)).all()
    assert (e.positions[..., 2] == 10.0).all() and (e.velocities == 0).all() and (e.wind == 0).all()


def test_keep_starts_at_the_goal_and_wind_up_to_twenty_percent():
    e = draw("keep_wind")
    assert torch.equal(e.positions, e.goals)
    speed = e.wind.norm(dim=-1)
    assert speed.max() <= sim.SimConfig().max_wind_speed + 1e-9 and speed.min() >= 0
    assert speed.max() > 0.7 * sim.SimConfig().max_wind_speed
    assert (e.wind[:, 0] < 0).any() and (e.wind[:, 1] < 0).any()  # every direction


def test_general_training_mix_covers_every_start_kind():
    e = draw("move", train=True)
    on_table = e.positions[..., 2] == 10.0
    at_goal = (e.positions == e.goals).all(dim=-1)
    moving = e.velocities.norm(dim=-1) > 0
    assert on_table.any() and at_goal.any() and moving.any()
    assert 0.3 < (e.wind.norm(dim=-1) > 0).double().mean() < 0.7


def test_keep_training_mix_starts_at_the_goal_with_wind_in_half():
    e = draw("keep", train=True)
    assert torch.equal(e.positions, e.goals) and (e.velocities == 0).all()
    assert 0.3 < (e.wind.norm(dim=-1) > 0).double().mean() < 0.7
    assert TASKS["keep"].init_from == TASKS["keep_wind"].init_from == "energy_2000"


def test_high_goal_share_moves_that_share_of_goals_to_the_upper_half():
    scenario = dataclasses.replace(TASKS["keep"].train, high_goal_share=0.5)
    e = sample_episodes(scenario, 4000, torch.Generator().manual_seed(0))
    z, middle = e.goals[..., 2], (GOAL_LOW[2] + GOAL_HIGH[2]) / 2
    assert 0.7 < (z >= middle).double().mean() < 0.8  # half uniform, half in the upper half: 75%
    assert z.min() >= GOAL_LOW[2] and z.max() <= GOAL_HIGH[2] and torch.equal(e.positions, e.goals)
    upper = z[z >= middle]
    assert abs(upper.mean().item() - (middle + GOAL_HIGH[2]) / 2) < 0.5  # still uniform up there
    with pytest.raises(ValueError, match="high_goal_share"):
        sample_episodes(dataclasses.replace(scenario, high_goal_share=1.5), 4, torch.Generator())


def test_goal_margin_widens_the_goal_box_in_x_y_and_at_the_top_only():
    scenario = dataclasses.replace(TASKS["keep"].train, goal_margin=5.0, high_goal_share=0.5)
    e = sample_episodes(scenario, 4000, torch.Generator().manual_seed(0))
    low, high = e.goals.amin(dim=(0, 1)), e.goals.amax(dim=(0, 1))  # [3]
    assert (low[:2] < torch.tensor(GOAL_LOW[:2]) - 4.5).all() and (low >= torch.tensor(GOAL_LOW) - 5.0).all()
    assert (high > torch.tensor(GOAL_HIGH) + 4.5).all() and (high <= torch.tensor(GOAL_HIGH) + 5.0).all()
    assert GOAL_LOW[2] <= low[2] < GOAL_LOW[2] + 0.5  # the goals' lowest stays where a user can drag one
    assert torch.equal(e.positions, e.goals)
    for margin in (-1.0, 6.0):  # 6: a goal at x = 9 would put the sphere through the domain's side
        with pytest.raises(ValueError, match="goal_margin"):
            sample_episodes(dataclasses.replace(scenario, goal_margin=margin), 4, torch.Generator())
    with pytest.raises(ValueError, match="goals are fixed"):
        sample_episodes(dataclasses.replace(TASKS["two_objects"].train, goal_margin=5.0), 4, torch.Generator())


def test_crossed_share_orders_that_share_of_two_sphere_starts_crossed():
    scenario = TASKS["two_objects"].train
    drawn = sample_episodes(scenario, 2000, torch.Generator().manual_seed(0))
    for share in (0.0, 0.25, 1.0):
        e = sample_episodes(dataclasses.replace(scenario, crossed_share=share), 2000, torch.Generator().manual_seed(0))
        crossed = (e.positions[:, 0, 0] > e.positions[:, 1, 0]).double().mean().item()
        assert abs(crossed - share) < 0.03
        # the same starts, only which sphere stands where: same pairs, same goals and winds
        assert torch.equal(e.positions.sort(dim=1).values, drawn.positions.sort(dim=1).values)
        assert torch.equal(e.goals, drawn.goals) and torch.equal(e.wind, drawn.wind)
    with pytest.raises(ValueError, match="crossed_share needs two spheres"):
        sample_episodes(dataclasses.replace(TASKS["move"].train, crossed_share=0.5), 4, torch.Generator())
    with pytest.raises(ValueError, match="crossed_share needs two spheres"):
        sample_episodes(dataclasses.replace(scenario, crossed_share=2.0), 4, torch.Generator())


def test_head_on_share_brings_that_share_of_two_sphere_starts_level_in_y():
    scenario = dataclasses.replace(TASKS["two_objects"].train, crossed_share=0.75)
    drawn = sample_episodes(scenario, 2000, torch.Generator().manual_seed(0))

    def level(e):
        return starts_head_on(e.positions).double().mean().item()

    e = sample_episodes(dataclasses.replace(scenario, head_on_share=0.5), 2000, torch.Generator().manual_seed(0))
    moved = (e.positions != drawn.positions).any(dim=-1)  # [B, K]
    # of the half chosen, those a few units apart in x would overlap once level, and keep their draw
    assert 0.3 < moved[:, 1].double().mean().item() < 0.5
    assert level(e.select(moved[:, 1])) == 1.0
    assert level(e) > level(drawn) + 0.15
    assert not moved[:, 0].any()  # only sphere 2 moves, only in y, and the order (crossed) is kept
    assert torch.equal(e.positions[..., [0, 2]], drawn.positions[..., [0, 2]])
    assert ((e.positions[:, 0] - e.positions[:, 1]).norm(dim=-1) >= 21.0).all()
    assert (e.positions[..., 1] >= 10.0).all() and (e.positions[..., 1] <= 90.0).all()
    assert torch.equal(e.goals, drawn.goals) and torch.equal(e.velocities, drawn.velocities)
    with pytest.raises(ValueError, match="head_on_share needs two spheres"):
        sample_episodes(dataclasses.replace(TASKS["move"].train, head_on_share=0.5), 4, torch.Generator())


def test_two_objects_fixed_goals_and_no_overlap():
    e = draw("two_objects")
    assert e.positions.shape == (400, 2, 3)
    assert torch.equal(e.goals[0], torch.tensor([[-10.0, 50.0, 20.0], [110.0, 50.0, 20.0]], dtype=e.goals.dtype))
    assert ((e.positions[:, 0] - e.positions[:, 1]).norm(dim=-1) >= 20.0).all()


def test_two_spheres_start_in_the_air_apart_and_moving():
    e = draw("two_objects", batch=2000, train=True)  # the training mix: a fifth of the episodes in the air
    airborne = (e.positions[..., 2] > 10.0).all(dim=1)  # [B]
    assert 0.15 < airborne.double().mean().item() < 0.25
    assert (e.velocities[airborne] != 0).all() and (e.velocities[~airborne] == 0).all()
    gap = (e.positions[:, 0] - e.positions[:, 1]).norm(dim=-1)
    assert (gap >= 21.0).all()  # 2 radii + 1 apart, in the air as on the table


def test_spheres_that_cannot_be_placed_apart_are_an_error():
    scenario = dataclasses.replace(TASKS["two_objects"].eval, num_spheres=30, fixed_goals=None)
    with pytest.raises(ValueError, match="could not place 30 spheres"):
        sample_episodes(scenario, 2, torch.Generator().manual_seed(0), sim.SimConfig(sphere_radius=25.0))


def test_evaluation_episodes_are_those_every_committed_result_was_measured_on():
    # Sums of the seeded evaluation draws (models.evaluate.EVAL_SEED), recorded from the draws behind results/:
    # a change to sample_episodes must not move them, or no evaluation compares with the earlier ones.
    from models.evaluate import EVAL_SEED

    for name, positions_sum, wind_sum in (
        ("move_wind", 11017.32242760824, 64.16137816256867),
        ("two_objects", 22241.29024624088, 0.0),
    ):
        e = sample_episodes(get_task(name).eval, 100, torch.Generator().manual_seed(EVAL_SEED))
        assert e.positions.sum().item() == pytest.approx(positions_sum, rel=1e-12)
        assert e.wind.abs().sum().item() == pytest.approx(wind_sum, rel=1e-12)


def test_seeded_and_reproducible():
    a, b, c = draw("move_wind", seed=3), draw("move_wind", seed=3), draw("move_wind", seed=4)
    assert torch.equal(a.positions, b.positions) and torch.equal(a.wind, b.wind)
    assert not torch.equal(a.goals, c.goals)


def test_presets():
    assert TASKS["energy"].beta == 0.02 and TASKS["energy"].init_from == "move"
    assert {t.policy for t in TASKS.values()} == {"keep", "move", "two_objects", "energy"}
    with pytest.raises(ValueError, match="unknown task"):
        get_task("fly")


def test_random_pushes_have_their_speeds_and_no_preferred_direction():
    pushes = random_pushes((500, 2), 0.0, 0.5, torch.Generator().manual_seed(1))
    assert pushes.shape == (500, 2, 3) and pushes.dtype == torch.float64
    speeds = pushes.norm(dim=-1)
    assert speeds.max() <= 0.5 and speeds.min() < 0.01 and speeds.max() > 0.49
    assert speeds.mean() == pytest.approx(0.25, abs=0.02)  # uniform in [0, 0.5]
    assert (pushes / speeds[..., None]).mean(dim=(0, 1)).abs().max() < 0.06
    exact = random_pushes((500, 2), 0.3, 0.3, torch.Generator().manual_seed(1))
    torch.testing.assert_close(exact.norm(dim=-1), torch.full((500, 2), 0.3, dtype=torch.float64))
