import dataclasses

import pytest
import torch
from helpers import UNDER_CENTRE, at, pattern, run, world

import sim
from sim import emitters


def test_public_api_shapes():
    w = sim.World(sim.SimConfig(resolution=8), batch_size=4, num_spheres=1, device="cpu")
    state = w.reset(positions=torch.tensor([50.0, 50.0, 30.0]).expand(4, 1, 3))
    state = w.step(state, torch.full((4, 8, 8), 0.5))
    assert state.positions.shape == state.velocities.shape == (4, 1, 3)
    assert state.velocity_x.shape == (4, 9, 8, 8) and state.velocity_z.shape == (4, 8, 8, 9)
    assert state.pressure.shape == state.smoke.shape == (4, 8, 8, 8) and state.step == 1
    assert sim.cell_speed(state).shape == (4, 8, 8, 8)


@pytest.mark.parametrize(
    "outputs, message",
    [
        (torch.full((2, 8, 8), 0.5)[:1], "shape"),
        (torch.full((2, 8, 7), 0.5), "shape"),
        (torch.full((2, 8, 8), float("nan")), "NaN"),
        (torch.full((2, 8, 8), 1.2), r"\[0, 1\]"),
        (torch.full((2, 8, 8), -0.1), r"\[0, 1\]"),
    ],
)
def test_bad_outputs_are_clear_errors(outputs, message):
    w = world(resolution=8, batch_size=2)
    state = w.reset(at(50, 50, 30, batch_size=2))
    with pytest.raises(ValueError, match=message):
        w.step(state, outputs)


def test_bad_reset_and_device_are_clear_errors():
    w = world(resolution=8, batch_size=2)
    with pytest.raises(ValueError, match="shape"):
        w.reset(at(50, 50, 30))
    with pytest.raises(ValueError, match="NaN"):
        w.reset(torch.full((2, 1, 3), float("nan")))
    with pytest.raises(ValueError, match="wind speed"):
        w.reset(at(50, 50, 30, batch_size=2), wind=torch.tensor([[0.0, 0.0], [5.0, 0.0]]))
    with pytest.raises(ValueError, match="unknown device"):
        sim.World(sim.SimConfig(resolution=8), device="tpu:banana")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            sim.World(sim.SimConfig(resolution=8), device="cuda")


def test_gradcheck_through_a_few_steps():
    """Emitter outputs and initial positions to final positions, float64 on a 6^3 grid."""
    w = world(resolution=6, dtype=torch.float64, viscosity=0.5)
    warm = w.reset(at(50, 45, 25, dtype=torch.float64))
    generator = torch.Generator().manual_seed(0)
    for _ in range(3):  # a moving fluid: at rest every backtrace sits on the upwind switch
        warm = w.step(warm, torch.rand(1, 8, 8, dtype=torch.float64, generator=generator))
    outputs = torch.rand(1, 8, 8, dtype=torch.float64, generator=generator).requires_grad_()
    positions = warm.positions.clone().requires_grad_()

    def final_positions(outputs, positions):
        state = dataclasses.replace(warm, positions=positions)
        for _ in range(3):
            state = sim.step(w.params, state, outputs)
        return state.positions

    assert torch.autograd.gradcheck(final_positions, (outputs, positions), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_rollout_gradient_matches_central_differences():
    """d(final position)/d(uniform output level) over 50 steps, against central finite differences."""
    w = world(resolution=8, dtype=torch.float64)
    start = w.reset(at(50, 50, 25, dtype=torch.float64))
    shape = pattern(UNDER_CENTRE, 1.0, dtype=torch.float64) + pattern([(2, 3), (2, 4)], 0.5, dtype=torch.float64)

    def final(level):
        state, _ = run(w, start, shape * level, 50)
        return state.positions[0, 0]

    level = torch.tensor(0.6, dtype=torch.float64, requires_grad=True)
    analytic = torch.stack([torch.autograd.grad(final(level)[a], level)[0] for a in (0, 2)])
    h = 1e-4
    with torch.no_grad():
        numeric = (final(level + h) - final(level - h))[[0, 2]] / (2 * h)
    assert analytic.abs().min() > 0.1  # the outputs really move the sphere
    assert torch.allclose(analytic, numeric, rtol=0.05)


def test_inflow_equals_outflow_in_steady_state():
    w = world(resolution=16, dtype=torch.float64)
    outputs = torch.rand(1, 8, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    state, _ = run(w, w.reset(at(50, 50, 25, dtype=torch.float64)), outputs, 120)
    vx, vy, vz = state.velocity
    inflow = vz[..., 0].sum()
    outflow = (vx[:, -1].sum() - vx[:, 0].sum()) + (vy[:, :, -1].sum() - vy[:, :, 0].sum()) + vz[..., -1].sum()
    expected = emitters.emitted_volume_rate(w.cfg, outputs) / w.cfg.cell_size**2
    assert float(inflow) == pytest.approx(float(expected[0]), rel=1e-9)
    assert float(outflow) == pytest.approx(float(inflow), rel=0.01)


def test_no_nan_over_2000_steps_of_random_outputs_with_wind():
    w = world(resolution=16, batch_size=2, num_spheres=2, smoke=True)
    wind = torch.tensor([[0.8, 0.3], [-0.2, -0.9]])
    state = w.reset(at(30, 40, 10, 70, 60, 30, batch_size=2), wind=wind)
    generator = torch.Generator().manual_seed(0)
    for _ in range(2000):
        state = w.step(state, torch.rand(2, 8, 8, generator=generator))
    for tensor in (state.positions, state.velocities, *state.velocity, state.pressure, state.smoke):
        assert torch.isfinite(tensor).all()
    assert (state.positions[..., 2] >= 10 - 1e-4).all()


def test_state_detach_cuts_the_graph():
    w = world(resolution=8)
    outputs = torch.full((1, 8, 8), 0.5, requires_grad=True)
    state = w.step(w.reset(at(50, 50, 30)), outputs)
    assert state.positions.requires_grad and not state.detach().positions.requires_grad
