import dataclasses

import pytest
import torch

import models
from models import fine_tune, pursuit
from models.ensemble import EnsemblePolicy
from models.features import integrated_offsets, pursued_goals, updated_lines
from models.symmetry import SymmetrisedPolicy


def _lines(starts, goals):
    """The held line state [B, 6K + 1] for starts and goals [B, K, 3]."""
    return torch.cat([starts.flatten(1), goals.flatten(1), torch.ones(starts.shape[0], 1)], dim=1)


def test_the_pursued_goal_runs_lead_units_ahead_on_the_line_and_stops_at_the_goal():
    starts = torch.tensor([[[10.0, 10.0, 10.0]]])
    goals = torch.tensor([[[50.0, 40.0, 10.0]]])  # 50 units away along (0.8, 0.6, 0)
    at_start = pursued_goals(starts, starts, goals, lead=5.0)
    assert torch.allclose(at_start, torch.tensor([[[14.0, 13.0, 10.0]]]))
    # off the line: the point ahead of the sphere's projection, not of the sphere
    aside = pursued_goals(torch.tensor([[[26.0, 22.0, 30.0]]]), starts, goals, lead=5.0)  # projection at 20 units
    assert torch.allclose(aside, torch.tensor([[[30.0, 25.0, 10.0]]]))
    near_end = pursued_goals(torch.tensor([[[48.0, 38.5, 10.0]]]), starts, goals, lead=5.0)
    assert torch.equal(near_end, goals)
    behind = pursued_goals(torch.tensor([[[0.0, 2.5, 10.0]]]), starts, goals, lead=5.0)  # 12.5 units behind
    assert torch.allclose(behind, starts)
    # a sphere at its goal already (keep): a line of no length, the goal itself
    assert torch.equal(pursued_goals(goals, goals, goals, lead=5.0), goals)


def test_a_line_starts_where_the_sphere_is_and_again_only_when_its_goal_moves():
    positions = torch.tensor([[[10.0, 20.0, 10.0], [80.0, 20.0, 10.0]]])
    goals = torch.tensor([[[50.0, 50.0, 30.0], [20.0, 50.0, 30.0]]])
    starts, held = updated_lines(torch.zeros(1, 13), positions, goals)  # none held yet
    assert torch.equal(starts, positions) and torch.equal(held, _lines(positions, goals))
    moved_on = positions + 5.0
    starts, held = updated_lines(held, moved_on, goals)
    assert torch.equal(starts, positions)  # the same goals: the same lines
    dragged = goals.clone()
    dragged[0, 1, 0] = 25.0
    starts, held = updated_lines(held, moved_on, dragged)
    assert torch.equal(starts[0, 0], positions[0, 0]) and torch.equal(starts[0, 1], moved_on[0, 1])
    assert torch.equal(held, _lines(starts, dragged))


def test_the_goal_integral_grows_near_the_goal_only_stays_bounded_and_restarts_with_a_new_goal():
    goals = torch.tensor([[[50.0, 50.0, 30.0], [20.0, 20.0, 20.0]]])  # [1, 2, 3]
    positions = torch.tensor([[[49.0, 50.0, 28.0], [60.0, 20.0, 20.0]]])  # near its goal; 40 units away
    state = torch.cat([torch.zeros(1, 6), goals.flatten(1)], dim=1)
    for step in range(1, 4):
        offsets, state = integrated_offsets(state, positions, goals, gain=0.1, radius=8.0, limit=10.0)
        assert torch.allclose(offsets[0, 0], step * 0.1 * torch.tensor([1.0, 0.0, 2.0]))
        assert torch.equal(offsets[0, 1], torch.zeros(3))  # far from its goal: no integral
    for _ in range(200):
        offsets, state = integrated_offsets(state, positions, goals, gain=0.1, radius=8.0, limit=10.0)
    assert torch.allclose(offsets[0, 0].norm(), torch.tensor(10.0))
    moved = goals.clone()
    moved[0, 0, 0] += 5.0  # only sphere 0's goal is dragged: its integral restarts from the new error alone
    offsets, state = integrated_offsets(state, positions, moved, gain=0.1, radius=8.0, limit=10.0)
    assert torch.allclose(offsets[0, 0], 0.1 * (moved[0, 0] - positions[0, 0]))
    assert torch.equal(state[:, 6:], moved.flatten(1))


def _episode(steps=4, batch=2):
    torch.manual_seed(1)
    positions = torch.rand(steps, batch, 1, 3) * 60 + 20
    velocities = torch.randn(steps, batch, 1, 3)
    goals = torch.tensor([[[70.0, 30.0, 40.0]], [[25.0, 75.0, 20.0]]])
    return positions, velocities, goals


def test_a_pursuing_controller_is_the_plain_one_shown_the_pursued_goals():
    torch.manual_seed(0)
    plain = models.RecurrentConvController(models.ControllerConfig(hidden_channels=8, error_maps=True)).eval()
    pursuing = models.RecurrentConvController(dataclasses.replace(plain.config, pursuit_lead=6.0)).eval()
    pursuing.load_state_dict(plain.state_dict())
    positions, velocities, goals = _episode()
    h_plain, h = plain.initial_hidden(2), pursuing.initial_hidden(2)
    assert h.shape[1] == h_plain.shape[1] + 7
    for x, v in zip(positions, velocities):
        seen = pursued_goals(x, positions[0], goals, lead=6.0)  # the line from where the episode began
        u_plain, h_plain = plain(x, v, seen, h_plain)
        u, h = pursuing(x, v, goals, h)
        assert torch.allclose(u, u_plain, atol=1e-6)
    # a lead longer than every line: the goal itself
    far = models.RecurrentConvController(dataclasses.replace(plain.config, pursuit_lead=500.0)).eval()
    far.load_state_dict(plain.state_dict())
    u_far, _ = far(positions[0], velocities[0], goals, far.initial_hidden(2))
    u_goal, _ = plain(positions[0], velocities[0], goals, plain.initial_hidden(2))
    assert torch.allclose(u_far, u_goal, atol=1e-6)


def test_smoothed_outputs_are_an_exponential_filter_of_the_plain_ones():
    torch.manual_seed(0)
    plain = models.RecurrentConvController(models.ControllerConfig(hidden_channels=8)).eval()
    smooth = models.RecurrentConvController(dataclasses.replace(plain.config, output_smoothing=0.75)).eval()
    smooth.load_state_dict(plain.state_dict())
    positions, velocities, goals = _episode()
    h_plain, h = plain.initial_hidden(2), smooth.initial_hidden(2)
    expected = torch.zeros(2, 8, 8)  # the emitters start off
    for x, v in zip(positions, velocities):
        u_plain, h_plain = plain(x, v, goals, h_plain)
        u, h = smooth(x, v, goals, h)
        expected = 0.75 * expected + 0.25 * u_plain
        assert torch.allclose(u, expected, atol=1e-6)
        assert 0.0 <= u.min() and u.max() <= 1.0


def test_a_damped_controller_is_the_plain_one_shown_its_goal_moved_back_by_the_velocity():
    torch.manual_seed(0)
    plain = models.RecurrentConvController(models.ControllerConfig(hidden_channels=8, error_maps=True)).eval()
    damped = models.RecurrentConvController(dataclasses.replace(plain.config, goal_damping=30.0)).eval()
    carrot = models.RecurrentConvController(dataclasses.replace(damped.config, pursuit_lead=6.0)).eval()
    for net in (damped, carrot):
        net.load_state_dict(plain.state_dict())
    positions, velocities, goals = _episode()
    h_plain, h_carrot_plain, h, h_carrot = (net.initial_hidden(2) for net in (plain, plain, damped, carrot))
    for x, v in zip(positions, velocities):
        moved = goals - 30.0 * v
        u_plain, h_plain = plain(x, v, moved, h_plain)
        u, h = damped(x, v, goals, h)
        assert torch.allclose(u, u_plain, atol=1e-6)
        # the moved goal moves with each change of velocity: the pursued line restarts where the sphere stands
        ahead = x + (moved - x) * (6.0 / (moved - x).norm(dim=-1, keepdim=True)).clamp(max=1.0)
        u_carrot_plain, h_carrot_plain = plain(x, v, ahead, h_carrot_plain)
        u_carrot, h_carrot = carrot(x, v, goals, h_carrot)
        assert torch.allclose(u_carrot, u_carrot_plain, atol=1e-6)


def test_an_integrating_controller_is_the_plain_one_shown_its_goal_moved_by_the_integral():
    torch.manual_seed(0)
    plain = models.RecurrentConvController(models.ControllerConfig(hidden_channels=8)).eval()
    config = dataclasses.replace(plain.config, goal_integral=0.05, goal_integral_radius=30.0, goal_integral_limit=4.0)
    integrating = models.RecurrentConvController(config).eval()
    integrating.load_state_dict(plain.state_dict())
    positions, velocities, goals = _episode(steps=6)
    h_plain, h = plain.initial_hidden(2), integrating.initial_hidden(2)
    assert h.shape[1] == h_plain.shape[1] + 6
    integral = torch.zeros(2, 1, 3)
    for x, v in zip(positions, velocities):
        error = goals - x
        integral = integral + torch.where(error.norm(dim=-1, keepdim=True) < 30.0, 0.05 * error, 0.0)
        integral = integral * (4.0 / integral.norm(dim=-1, keepdim=True).clamp_min(4.0))
        u_plain, h_plain = plain(x, v, goals + integral, h_plain)
        u, h = integrating(x, v, goals, h)
        assert torch.allclose(u, u_plain, atol=1e-5)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="pursuit_lead must be >= 0"):
        models.ControllerConfig(pursuit_lead=-1.0)
    with pytest.raises(ValueError, match=r"output_smoothing must be in \[0, 1\)"):
        models.ControllerConfig(output_smoothing=1.0)
    with pytest.raises(ValueError, match="goal_damping must be >= 0"):
        models.ControllerConfig(goal_damping=-1.0)
    with pytest.raises(ValueError, match=r"goal_integral must be in \[0, 1\)"):
        models.ControllerConfig(goal_integral=1.0)
    with pytest.raises(ValueError, match="goal_integral_radius must be > 0"):
        models.ControllerConfig(goal_integral_radius=0.0)
    with pytest.raises(ValueError, match="no such setting"):
        pursuit.with_pursuit(models.RecurrentConvController(models.ControllerConfig()), lead=6.0)


def test_the_command_exports_a_pursuing_policy_that_runs_averaged(saved_source):
    policy, root = saved_source
    settings = dict(pursuit_lead=7.0, output_smoothing=0.5, goal_damping=20.0, goal_integral=0.01)
    pursuit.main("source", export="pursuing", **settings)
    loaded = models.load_pretrained("pursuing")
    assert isinstance(loaded, SymmetrisedPolicy) and len(loaded.symmetries) == 8
    assert loaded.config == dataclasses.replace(policy.config, **settings)
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in loaded.policy.state_dict().items())
    positions, velocities, goals = _episode()
    h = loaded.initial_hidden(2)
    for x, v in zip(positions, velocities):
        u, h = loaded(x, v, goals, h)
    assert u.shape == (2, 8, 8) and torch.isfinite(h).all()
    off = dict(pursuit_lead=0.0, output_smoothing=0.0, goal_damping=0.0, goal_integral=0.0)
    assert pursuit.with_pursuit(loaded, **off).config == policy.config


def test_an_ensemble_pursues_with_every_member(saved_source):
    policy, root = saved_source
    pair = EnsemblePolicy([models.load_pretrained("source"), models.load_pretrained("source")])
    pursuit.with_pursuit(pair, pursuit_lead=7.0)
    assert all(member.config.pursuit_lead == 7.0 for member in pair.members)
    positions, velocities, goals = _episode()
    u, h = pair(positions[0], velocities[0], goals, pair.initial_hidden(2))
    single = pair.members[0]
    u_single, _ = single(positions[0], velocities[0], goals, single.initial_hidden(2))
    assert torch.allclose(u, u_single, atol=1e-6)


def test_a_pursuing_fine_tune_starts_from_a_plain_policys_weights(saved_source):
    policy, root = saved_source
    config = dataclasses.replace(policy.config, pursuit_lead=6.0, output_smoothing=0.5)
    tuned = models.RecurrentConvController(config)
    fine_tune.start_from(tuned, "source", config)
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in tuned.state_dict().items())
