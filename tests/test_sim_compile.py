"""The compiled step (World(compile_step=True)): one graph once its branches are decided, the same physics.

Inductor itself takes a minute or more to compile a step on a cold cache, so these tests check what this project
controls: that dynamo captures the step whole, and that World decides the branches and counts the steps the way
the eager step does (with torch.compile stood in by the identity). `fluid-streams bench --compile-step` measures
the real thing.
"""

import dataclasses

import pytest
import torch
from helpers import at

import sim
import sim.world


@pytest.fixture
def uncompiled(monkeypatch):
    """World(compile_step=True) with torch.compile as the identity: its own code path, without inductor."""
    monkeypatch.setattr(torch, "compile", lambda function, **options: function)


def scene(batch_size=2, compile_step=False):
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size, 1, compile_step=compile_step)
    wind = torch.tensor([[0.6, -0.4], [0.0, 0.0]])  # one episode windy, one calm
    return world, world.reset(at(50, 50, 30, batch_size=batch_size), wind=wind)


@pytest.mark.parametrize("near, calm", [(True, True), (False, False)])
def test_the_step_is_one_graph_once_its_branches_are_given(near, calm):
    world, state = scene()
    explanation = torch._dynamo.explain(sim.world.step)(
        world.params, state, torch.full((2, 8, 8), 0.5), near=near, calm=calm
    )
    assert explanation.graph_break_count == 0 and explanation.graph_count == 1


def test_compiled_world_steps_as_the_eager_one(uncompiled):
    (eager, state), (compiled, same) = scene(), scene(compile_step=True)
    logits = torch.linspace(-2, 2, 64).view(1, 8, 8).expand(2, 8, 8)
    for k in range(15):
        outputs = torch.sigmoid(logits + 0.3 * k)
        state, same = eager.step(state, outputs), compiled.step(same, outputs)
    assert same.step == state.step == 15
    for name in ("positions", "velocities", "velocity_x", "velocity_z", "pressure"):
        assert torch.equal(getattr(same, name), getattr(state, name)), name


def test_fluid_faster_than_a_cell_per_step_takes_the_general_path(uncompiled):
    (eager, state), (compiled, _) = scene(), scene(compile_step=True)
    cells_per_step = eager.cfg.dt / eager.cfg.cell_size
    fast = dataclasses.replace(state, velocity_x=torch.full_like(state.velocity_x, 1.5 / cells_per_step))
    assert compiled.fluid_within_one_cell(state) and not compiled.fluid_within_one_cell(fast)
    outputs = torch.full((2, 8, 8), 0.5)
    stepped, expected = compiled.step(fast, outputs), eager.step(fast, outputs)
    assert torch.allclose(stepped.velocity_x, expected.velocity_x, atol=1e-5)
    assert torch.allclose(stepped.positions, expected.positions, atol=1e-5)


def test_compiled_step_carries_gradients(uncompiled):
    world, state = scene(compile_step=True)
    logits = torch.zeros(2, 8, 8, requires_grad=True)
    for _ in range(5):
        state = world.step(state, torch.sigmoid(logits))
    state.positions[..., 2].sum().backward()
    assert logits.grad.abs().sum() > 0  # the jets lift the spheres: more output, higher
