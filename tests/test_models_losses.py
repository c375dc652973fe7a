"""The loss terms (models.losses) and the training flags that add them: each adds what it says, where it says,
in proportion to its weight, and a bad weight is refused."""

import math

import pytest
import torch
from helpers import TINY, shaped_loss

import sim
from models import losses, train
from models.controller import ControllerConfig, RecurrentConvController
from models.tasks import get_task


def test_smoothness_adds_a_penalty_on_the_emitters_step_to_step_change():
    torch.manual_seed(0)
    policy = RecurrentConvController(ControllerConfig()).eval()  # no dropout: the same episode each time
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2)

    def loss_and_change(smoothness):
        cfg = train.TrainConfig(**{**TINY, "smoothness": smoothness})
        generator = torch.Generator().manual_seed(5)
        with torch.no_grad():
            loss, _, _, change = train._episode_loss(
                policy, world, get_task("move").train, cfg, 0.001, generator, "cpu"
            )
        return loss.item(), change

    plain, change = loss_and_change(0.0)
    once, _ = loss_and_change(1.0)
    twice, _ = loss_and_change(2.0)
    assert (change > 0).all() and (change < 1).all()  # mean |u_k - u_{k-1}| of sigmoid outputs
    assert once > plain and twice - plain == pytest.approx(2 * (once - plain), rel=1e-4)
    with pytest.raises(ValueError, match="smoothness must be >= 0"):
        train.main("move", train.TrainConfig(smoothness=-1.0, **TINY))


def test_absolute_energy_norm_penalises_the_emitted_volume_itself():
    torch.manual_seed(0)
    policy = RecurrentConvController(ControllerConfig()).eval()
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2)

    def loss_and_volume(norm, beta):
        cfg = train.TrainConfig(**{**TINY, "energy_norm": norm})
        generator = torch.Generator().manual_seed(5)
        with torch.no_grad():
            loss, _, volume, _ = train._episode_loss(policy, world, get_task("move").train, cfg, beta, generator, "cpu")
        return loss.item(), volume

    plain, volume = loss_and_volume("absolute", 0.0)
    absolute, _ = loss_and_volume("absolute", 1.0)
    squared, _ = loss_and_volume("squared", 1.0)
    window, tiles = TINY["backprop_steps"], 64
    # sum_k sum_i u_k,i = window * tiles * (mean output), averaged over the batch
    assert absolute - plain == pytest.approx(window * tiles * volume.mean().item(), rel=1e-4)
    assert plain < squared < absolute  # outputs in (0, 1): u^2 < u
    with pytest.raises(ValueError, match="energy_norm must be"):
        train.main("move", train.TrainConfig(energy_norm="cubed", **TINY))


def test_straightness_adds_the_window_s_detour_in_proportion_to_its_weight():
    plain, once, twice = (shaped_loss("keep", straightness=weight) for weight in (0.0, 1.0, 2.0))
    assert once > plain  # the sphere is pushed about: its path is longer than its displacement
    assert twice - plain == pytest.approx(2 * (once - plain), rel=1e-2)  # the loss is float32: 1e-6 of 12
    with pytest.raises(ValueError, match="straightness must be >= 0"):
        train.main("move", train.TrainConfig(straightness=-1.0, **TINY))


def test_a_step_s_length_is_its_norm_with_a_gradient_at_rest():
    before = torch.tensor([[[0.0, 0.0, 10.0]]], dtype=torch.float64, requires_grad=True)
    assert losses.step_length(before, before + torch.tensor([3.0, 4.0, 0.0], dtype=torch.float64)).item() == (
        pytest.approx(5.0)
    )
    at_rest = losses.step_length(before, before.detach().clone().requires_grad_(True))
    assert at_rest.item() == pytest.approx(1e-6)
    (gradient,) = torch.autograd.grad(at_rest.sum(), before)
    assert torch.isfinite(gradient).all()


def test_excursion_adds_a_penalty_only_beyond_its_radius():
    def loss(excursion, radius=0.0):  # move starts on the table, far from the goal
        return shaped_loss("move", excursion=excursion, excursion_radius=radius)

    plain = loss(0.0)
    assert loss(1.0, radius=1000.0) == plain  # every sphere within the radius: nothing added
    once, twice = loss(1.0), loss(2.0)
    assert once > loss(1.0, radius=5.0) > plain
    assert twice - plain == pytest.approx(2 * (once - plain), rel=1e-4)
    with pytest.raises(ValueError, match="excursion and excursion_radius must be >= 0"):
        train.main("move", train.TrainConfig(excursion_radius=-1.0, **TINY))


def test_stillness_penalises_motion_only_near_the_goal():
    def loss(task, stillness, radius=10.0):
        return shaped_loss(task, stillness=stillness, stillness_radius=radius)

    # keep starts at the goal, so the falling spheres move within the radius; move starts far from it.
    plain = loss("keep", 0.0)
    once, twice = loss("keep", 1.0), loss("keep", 2.0)
    assert plain < loss("keep", 1.0, radius=5.0) < once
    assert twice - plain == pytest.approx(2 * (once - plain), rel=1e-4)
    assert loss("move", 1.0, radius=1.0) == loss("move", 0.0)  # every sphere beyond the radius: nothing added
    with pytest.raises(ValueError, match="stillness_radius > 0"):
        train.main("move", train.TrainConfig(stillness_radius=0.0, **TINY))


def test_absolute_stillness_weighs_the_speed_not_its_square():
    def added(weight, norm):
        return shaped_loss("keep", stillness=weight, stillness_norm=norm) - shaped_loss("keep", stillness=0.0)

    squared, absolute = added(1.0, "squared"), added(1.0, "absolute")
    assert absolute > 0 and squared > 0
    # the falling spheres are slower than 1 unit per time early on, so |v| outweighs |v|^2 there
    assert absolute > squared
    assert added(3.0, "absolute") == pytest.approx(3 * absolute, rel=1e-4)
    with pytest.raises(ValueError, match="stillness_norm must be 'squared' or 'absolute'"):
        train.main("move", train.TrainConfig(stillness_norm="cubic", **TINY))


def test_detached_stillness_slows_a_sphere_without_pushing_it_off_the_goal():
    goals = torch.tensor([[[50.0, 50.0, 30.0]]], dtype=torch.float64)

    def gradients(detach):
        positions = torch.tensor([[[53.0, 54.0, 30.0]]], dtype=torch.float64, requires_grad=True)  # 5 from the goal
        velocities = torch.tensor([[[0.03, 0.0, -0.04]]], dtype=torch.float64, requires_grad=True)
        cfg = train.TrainConfig(stillness=1.0, stillness_norm="absolute", stillness_detach=detach)  # radius 10
        term = losses.stillness_term(positions, velocities, goals, cfg)
        assert term.item() == pytest.approx(0.5 * 0.05)  # nearness 1 - 5/10 times the speed
        position_grad, velocity_grad = torch.autograd.grad(term.sum(), (positions, velocities), allow_unused=True)
        unused = position_grad is None  # detached, the positions are not in the graph at all
        return (torch.zeros(3, dtype=torch.float64) if unused else position_grad[0, 0]), velocity_grad[0, 0]

    position_grad, velocity_grad = gradients(detach=False)
    # descending the undetached term moves the sphere along x - g, away from its goal, by |v| / R per unit weight
    away = torch.tensor([3.0, 4.0, 0.0], dtype=torch.float64) / 5.0
    assert torch.allclose(-position_grad, 0.05 / 10.0 * away)
    detached_position_grad, detached_velocity_grad = gradients(detach=True)
    assert torch.equal(detached_position_grad, torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(detached_velocity_grad, velocity_grad)  # both ask the same slowing-down
    assert shaped_loss("keep", stillness=1.0, stillness_detach=True) == shaped_loss("keep", stillness=1.0)


def test_side_goal_error_counts_only_the_way_left_to_each_spheres_side():
    goals = torch.tensor([[[-10.0, 50.0, 20.0], [110.0, 50.0, 20.0]]]).expand(2, 2, 3)
    positions = torch.tensor([[[5.0, 0.0, 90.0], [95.0, 99.0, 10.0]], [[30.0, 50.0, 20.0], [60.0, 50.0, 20.0]]])
    side = losses.squared_goal_error(positions, goals, train.TrainConfig(goal_error="side", side_margin=5.0))
    # past the lines at x = 10 and 90 nothing counts, whatever the height; short of them only x does
    assert side.tolist() == [[0.0, 0.0], [400.0, 900.0]]
    distance = losses.squared_goal_error(positions, goals, train.TrainConfig())
    assert distance[1].tolist() == [40.0**2, 50.0**2]
    assert shaped_loss("two_objects", goal_error="side") < shaped_loss("two_objects")
    with pytest.raises(ValueError, match="goal_error 'side' needs the two_objects task"):
        train.main("move", train.TrainConfig(goal_error="side", **TINY))
    with pytest.raises(ValueError, match="side_margin must be >= 0"):
        train.main("two_objects", train.TrainConfig(goal_error="side", side_margin=-1.0, **TINY))


def test_absolute_distance_norm_pulls_as_hard_near_the_goal_as_far_from_it():
    goals = torch.zeros(1, 2, 3)
    positions = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]]], requires_grad=True)
    absolute = losses.goal_error_term(positions, goals, train.TrainConfig(distance_norm="absolute"))
    assert absolute[0, 0].item() == pytest.approx(5.0, abs=train.TrainConfig().distance_smoothing)
    assert absolute[0, 1].item() == 0.0
    (gradient,) = torch.autograd.grad(absolute.sum(), positions)
    assert gradient[0, 0].norm().item() == pytest.approx(1.0, rel=1e-3)  # the square's would be 10
    assert gradient[0, 1].tolist() == [0.0, 0.0, 0.0]  # finite at the goal itself
    assert losses.goal_error_term(positions, goals, train.TrainConfig())[0, 0].item() == pytest.approx(25.0)
    # move starts tens of units from its goal, where the norm is far below the square
    assert shaped_loss("move", distance_norm="absolute") < shaped_loss("move") / 5
    with pytest.raises(ValueError, match="distance_norm must be 'squared' or 'absolute'"):
        train.main("move", train.TrainConfig(distance_norm="cubed", **TINY))


def test_distance_smoothing_fades_the_pull_near_the_goal_only():
    goals = torch.zeros(1, 2, 3)
    positions = torch.tensor([[[0.5, 0.0, 0.0], [30.0, 40.0, 0.0]]], requires_grad=True)
    smooth = losses.goal_error_term(
        positions, goals, train.TrainConfig(distance_norm="absolute", distance_smoothing=2.0)
    )
    (gradient,) = torch.autograd.grad(smooth.sum(), positions)
    assert gradient[0, 0].norm().item() == pytest.approx(0.5 / math.hypot(0.5, 2.0))  # 0.24: half a unit off
    assert gradient[0, 1].norm().item() == pytest.approx(1.0, rel=1e-3)  # 50 units off: the norm's full pull
    assert smooth[0, 1].item() == pytest.approx(math.hypot(50.0, 2.0) - 2.0)
    with pytest.raises(ValueError, match="distance_smoothing must be > 0"):
        train.TrainConfig(distance_smoothing=0.0)


def test_path_weight_scales_only_the_running_error_term():
    def loss(weight):  # move starts on the table, far from the goal: every step's error counts
        return shaped_loss("move", path_weight=weight)

    without, once, twice = loss(0.0), loss(1.0), loss(2.0)
    assert without < once < twice
    assert twice - once == pytest.approx(once - without, rel=1e-4)
    with pytest.raises(ValueError, match="path_weight must be >= 0"):
        train.main("move", train.TrainConfig(path_weight=-1.0, **TINY))


def test_passing_asks_a_crossed_pair_to_step_aside_not_back():
    goals = torch.tensor([[[-10.0, 50.0, 20.0], [110.0, 50.0, 20.0]]], dtype=torch.float64)
    cfg = train.TrainConfig(passing=1.0, passing_width=25.0)

    def term(sphere_1, sphere_2):
        positions = torch.tensor([[sphere_1, sphere_2]], dtype=torch.float64, requires_grad=True)
        value = losses.passing_term(positions, goals, 10.0, cfg)
        return value.item(), torch.autograd.grad(value.sum(), positions)[0][0]

    # head-on: sphere 1 (bound left) stands right of sphere 2, 5 units apart in y
    value, grad = term([70.0, 52.0, 10.0], [30.0, 47.0, 10.0])
    assert value == pytest.approx(20.0**2)
    assert torch.equal(grad[:, 0], torch.zeros(2, dtype=torch.float64))  # nothing along x
    assert -grad[0, 1] > 0 > -grad[1, 1]  # descending it parts them in y, each on its own side
    assert term([70.0, 80.0, 10.0], [30.0, 47.0, 10.0])[0] == 0.0  # far enough apart across x: nothing
    assert term([30.0, 52.0, 10.0], [70.0, 47.0, 10.0])[0] == 0.0  # not crossed: nothing
    assert term([40.0, 52.0, 10.0], [50.0, 47.0, 10.0])[0] == pytest.approx(0.5 * 20.0**2)  # half a diameter past
    assert shaped_loss("two_objects", passing=1.0, passing_width=1000.0) > shaped_loss("two_objects")
    with pytest.raises(ValueError, match="passing needs two or more spheres"):
        train.main("move", train.TrainConfig(passing=1.0, **TINY))
    with pytest.raises(ValueError, match="passing_width > 0"):
        train.main("two_objects", train.TrainConfig(passing_width=0.0, **TINY))


def test_ceiling_penalises_only_height_above_it():
    def loss(ceiling, height=50.0):  # keep starts at its goal, at most 50 high, and the spheres fall at first
        return shaped_loss("keep", ceiling=ceiling, ceiling_height=height)

    plain = loss(0.0)
    assert loss(1.0) == plain  # nothing above 50
    once, twice = loss(1.0, height=10.0), loss(2.0, height=10.0)
    assert once > plain
    assert twice - plain == pytest.approx(2 * (once - plain), rel=1e-4)
    with pytest.raises(ValueError, match="ceiling must be >= 0"):
        train.main("move", train.TrainConfig(ceiling=-1.0, **TINY))


def test_flow_energy_counts_only_the_flow_the_emitters_built():
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=1)
    wind = torch.tensor([[0.8, -0.4], [0.0, 0.0]], dtype=world.dtype)
    state = world.reset(positions=torch.full((2, 1, 3), 50.0, dtype=world.dtype), wind=wind)
    speed = world.cfg.max_emitter_speed
    assert losses.flow_energy_term(state, speed).abs().max() < 1e-12  # at rest, or moving with the wind only
    for _ in range(5):
        state = world.step(state, torch.ones(2, 8, 8, dtype=world.dtype))
    built = losses.flow_energy_term(state, speed)
    assert (built > 1e-3).all() and (built < 1.0).all()  # the jets' flow, on average slower than the fastest jet

    plain = shaped_loss("move")
    # weights whose term stands well above the float32 rounding of a loss in the thousands
    once, twice = shaped_loss("move", flow_energy=1000.0), shaped_loss("move", flow_energy=2000.0)
    assert once > plain
    assert twice - plain == pytest.approx(2 * (once - plain), rel=1e-4)
    with pytest.raises(ValueError, match="flow_energy must be >= 0"):
        train.main("move", train.TrainConfig(flow_energy=-1.0, **TINY))
