"""The flow oracle (models/flow_oracle.py): the fluid's velocity per tile column, how it turns with the table's
symmetries, and a controller that is given it through training, evaluation and the ensembles."""

import dataclasses

import pytest
import torch
from helpers import TINY

import sim
from models import pretrained, train
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.evaluate import rollout
from models.flow_oracle import flow_inputs, flow_maps
from models.symmetry import SymmetrisedPolicy, Symmetry, _flow_to_frame, _transform_vectors, task_symmetries
from models.tasks import get_task, sample_episodes

N = 16


def _state_with_flow():
    world = sim.World(sim.SimConfig(resolution=N, smoke=False), batch_size=2, num_spheres=1)
    state = world.reset(positions=torch.tensor([[[30.0, 60.0, 10.0]], [[70.0, 20.0, 30.0]]]))
    generator = torch.Generator().manual_seed(0)
    fields = ("velocity_x", "velocity_y", "velocity_z")
    return world, dataclasses.replace(
        state, **{name: torch.randn(getattr(state, name).shape, generator=generator) for name in fields}
    )


def test_flow_maps_average_each_tile_column_per_height_band():
    _, state = _state_with_flow()
    uniform = dataclasses.replace(
        state,
        velocity_x=torch.full_like(state.velocity_x, 2.5),
        velocity_y=torch.zeros_like(state.velocity_y),
        velocity_z=torch.zeros_like(state.velocity_z),
    )
    maps = flow_maps(uniform, grid=8, max_emitter_speed=5.0)
    assert maps.shape == (2, 9, 8, 8)
    torch.testing.assert_close(maps[:, 0::3], torch.full((2, 3, 8, 8), 0.5))  # x in every band, in jet speeds
    assert maps[:, 1::3].abs().max() == 0 and maps[:, 2::3].abs().max() == 0

    # An updraft in one column of cells, low down, shows on its tile only, in the lowest band only.
    column = torch.zeros_like(state.velocity_z)
    column[1, 5, 10, : N // 4] = 4.0  # the faces under and between cells (5, 10, 0..3): tile (2, 5), z below 25
    lifted = dataclasses.replace(uniform, velocity_x=torch.zeros_like(state.velocity_x), velocity_z=column)
    maps = flow_maps(lifted, grid=8, max_emitter_speed=5.0)
    nonzero = maps.nonzero().tolist()
    assert nonzero == [[1, 2, 2, 5]]  # episode 1, band 0's z, tile (2, 5)
    # cells 0-2 at 4, cell 3 at 2 (its top face still); 1 of the tile's 4 columns; in jet speeds
    assert maps[1, 2, 2, 5].item() == pytest.approx(3.5 / 4 / 5.0)

    with pytest.raises(ValueError, match="multiple of 8 and of 4"):
        coarse = sim.World(sim.SimConfig(resolution=12, smoke=False)).reset(positions=torch.tensor([[[50.0, 50, 10]]]))
        flow_maps(coarse, grid=8, max_emitter_speed=5.0)


def _turned(state: sim.SimState, s: Symmetry) -> sim.SimState:
    """The fluid of `state` as the frame of s sees it: x and y exchanged first, then mirrored."""
    vx, vy, vz = state.velocity  # [B, N+1, N, N], [B, N, N+1, N], [B, N, N, N+1]
    if s.swap_xy:
        vx, vy, vz = vy.transpose(1, 2), vx.transpose(1, 2), vz.transpose(1, 2)
    if s.mirror_x:
        vx, vy, vz = -vx.flip(1), vy.flip(1), vz.flip(1)
    if s.mirror_y:
        vx, vy, vz = vx.flip(2), -vy.flip(2), vz.flip(2)
    return dataclasses.replace(state, velocity_x=vx, velocity_y=vy, velocity_z=vz)


def test_flow_maps_turn_with_the_table_as_the_fluid_does():
    _, state = _state_with_flow()
    maps = flow_maps(state, grid=8, max_emitter_speed=5.0)
    for s in task_symmetries(1):
        expected = flow_maps(_turned(state, s), grid=8, max_emitter_speed=5.0)
        torch.testing.assert_close(_flow_to_frame(maps, s), expected)


def _oracle():
    torch.manual_seed(3)
    policy = RecurrentConvController(ControllerConfig(flow_oracle=True)).eval()
    with torch.no_grad():
        policy.flow_stem.weight.normal_(std=0.3)  # it starts at zero: give it something to see
    return policy


def test_a_policy_that_sees_the_fluid_needs_it_and_answers_it():
    policy = _oracle()
    world, state = _state_with_flow()
    goals = torch.tensor([[[50.0, 50.0, 30.0]], [[40.0, 60.0, 20.0]]])
    h = policy.initial_hidden(2)
    with pytest.raises(ValueError, match="sees the fluid"):
        policy(state.positions, state.velocities, goals, h)
    seen = flow_inputs(policy, world, state)
    outputs, _ = policy(state.positions, state.velocities, goals, h, **seen)
    calm, _ = policy(state.positions, state.velocities, goals, h, flow=torch.zeros_like(seen["flow"]))
    assert (outputs - calm).abs().max() > 1e-3
    # A policy that does not see the fluid is called with the API's four arguments only.
    assert flow_inputs(RecurrentConvController(ControllerConfig()), world, state) == {}


def test_the_symmetrised_oracle_is_equivariant_with_its_fluid():
    policy = SymmetrisedPolicy(_oracle(), task_symmetries(1))
    world, state = _state_with_flow()
    goals = torch.tensor([[[50.0, 45.0, 30.0]], [[40.0, 60.0, 20.0]]])
    flow = flow_maps(state, grid=8, max_emitter_speed=5.0)
    s = Symmetry(swap_xy=True, mirror_x=True, mirror_y=False, spheres=(0,))
    outputs, _ = policy(state.positions, state.velocities, goals, policy.initial_hidden(2), flow=flow)
    turned, _ = policy(
        _transform_vectors(state.positions, s, 100.0, True),
        _transform_vectors(state.velocities, s, 100.0, False),
        _transform_vectors(goals, s, 100.0, True),
        policy.initial_hidden(2),
        flow=_flow_to_frame(flow, s),
    )
    torch.testing.assert_close(turned, outputs.transpose(-1, -2).flip(-2))  # the outputs turned the same way


def test_an_oracle_trains_beside_a_frozen_partner_and_evaluates(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path / "pretrained")
    torch.manual_seed(8)
    source = RecurrentConvController(ControllerConfig())
    pretrained.save_policy(source, tmp_path / "source")
    config = train.TrainConfig(
        iterations=1,
        controller=ControllerConfig(flow_oracle=True),
        flow_oracle_lr_scale=10.0,
        alongside=str(tmp_path / "source"),
        export="oracle_pair",
        run_dir=str(tmp_path / "run"),
        **{**TINY, "init_from": str(tmp_path / "source")},
    )
    train.main("move", config)
    learnt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["policy"]
    assert learnt["flow_stem.weight"].abs().max() > 0  # it started at zero: the fluid reached the gradient

    pair = pretrained.load_policy(tmp_path / "pretrained" / "oracle_pair")
    assert isinstance(pair, EnsemblePolicy) and pair.sees_flow and not pair.members[0].sees_flow
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=1)
    episodes = sample_episodes(get_task("move").eval, 2, torch.Generator().manual_seed(0), world.cfg)
    positions, outputs = rollout(pair, world, episodes, steps=6)
    assert positions.shape == (2, 7, 1, 3) and torch.isfinite(outputs).all()

    with pytest.raises(ValueError, match="sees the fluid"):
        source.take_over(RecurrentConvController(ControllerConfig(flow_oracle=True)))
