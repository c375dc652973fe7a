import torch
from helpers import at, pattern, run, world

from sim.grid import divergence


def test_wind_field_is_kept_steady_without_obstacles():
    w = world(resolution=8, num_spheres=0)
    wind = torch.tensor([[0.6, -0.4]])
    state, _ = run(w, w.reset(torch.zeros(1, 0, 3), wind=wind), pattern([]), 30)
    assert torch.allclose(state.velocity_x, torch.full_like(state.velocity_x, 0.6), atol=1e-5)
    assert torch.allclose(state.velocity_y, torch.full_like(state.velocity_y, -0.4), atol=1e-5)
    assert divergence(state.velocity, w.cfg.cell_size).abs().max() < 1e-5


def test_wind_blows_a_hovering_sphere_downwind():
    w = world(resolution=16, batch_size=2)
    wind = torch.tensor([[0.0, 0.0], [0.0, w.cfg.max_wind_speed]])
    state = w.reset(at(50, 50, 30, batch_size=2), wind=wind)
    outputs = pattern([(3, 3), (3, 4), (4, 3), (4, 4)], 0.5, batch_size=2)
    _, trajectory = run(w, state, outputs, 100)
    calm, windy = trajectory[0, -1, 0], trajectory[1, -1, 0]
    assert windy[1] - calm[1] > 5
    assert abs(float(windy[0] - calm[0])) < 1


def test_changing_the_wind_mid_episode():
    w = world(resolution=8)
    state = w.reset(at(50, 50, 30))
    state = w.set_wind(state, torch.tensor([[-0.5, 0.0]]))
    state, _ = run(w, state, pattern([]), 40)
    assert state.velocity_x[:, -1].mean() < -0.3  # air now enters through the +x side
    assert state.positions[0, 0, 0] < 45  # and carries the falling sphere with it
