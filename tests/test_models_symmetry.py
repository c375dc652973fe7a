"""Test-time symmetrisation: the task's symmetries, equivariance of the averaged policy, the output mapping."""

import json

import pytest
import torch
from torch import nn

import sim
from models import pretrained, symmetry
from models.controller import ControllerConfig, RecurrentConvController
from models.features import FeatureScales, footprint_mask
from models.symmetry import SymmetrisedPolicy, Symmetry, _outputs_to_table, _transform_vectors, task_symmetries
from models.tasks import TWO_GOALS


def _states(batch, spheres, seed=0):
    generator = torch.Generator().manual_seed(seed)
    positions = 15 + 70 * torch.rand(batch, spheres, 3, generator=generator, dtype=torch.float64)
    velocities = torch.randn(batch, spheres, 3, generator=generator, dtype=torch.float64)
    goals = 15 + 70 * torch.rand(batch, spheres, 3, generator=generator, dtype=torch.float64)
    return positions, velocities, goals


def test_random_goals_keep_all_eight_symmetries_and_two_objects_keep_four():
    random_goals = task_symmetries(1)
    assert len(random_goals) == 8 and random_goals[0] == Symmetry(False, False, False, (0,))
    two = task_symmetries(2, TWO_GOALS)
    assert len(two) == 4
    # Mirroring x sends sphere 1's goal (-10, ...) to sphere 2's (110, ...): those symmetries swap the spheres.
    assert {(s.swap_xy, s.mirror_x, s.mirror_y, s.spheres) for s in two} == {
        (False, False, False, (0, 1)),
        (False, False, True, (0, 1)),
        (False, True, False, (1, 0)),
        (False, True, True, (1, 0)),
    }
    for s in two:
        moved = _transform_vectors(torch.tensor(TWO_GOALS, dtype=torch.float64)[None], s, 100.0, True)[0]
        assert torch.allclose(moved, torch.tensor(TWO_GOALS, dtype=torch.float64))


class _FootprintPolicy(nn.Module):
    """Outputs sphere 0's footprint mask, an equivariant map: symmetrising it must change nothing."""

    def __init__(self):
        super().__init__()
        self.config = ControllerConfig(num_spheres=1)

    def initial_hidden(self, batch_size, device=None, dtype=None):
        return torch.zeros(batch_size, 1, 8, 8, dtype=torch.float64)

    def forward(self, positions, velocities, goals, h):
        return footprint_mask(positions[:, 0, :2], FeatureScales()), h


def test_outputs_are_mapped_back_onto_the_emitters_under_the_sphere():
    positions, velocities, goals = _states(3, 1)
    positions[0, 0, :2] = torch.tensor([20.0, 70.0], dtype=torch.float64)  # off every symmetry axis
    base = _FootprintPolicy()
    symmetrised = SymmetrisedPolicy(base, task_symmetries(1))
    h = symmetrised.initial_hidden(3)
    assert h.shape == (8 * 3, 1, 8, 8)
    outputs, _ = symmetrised(positions, velocities, goals, h)
    expected, _ = base(positions, velocities, goals, base.initial_hidden(3))
    torch.testing.assert_close(outputs, expected)
    # A wrong mapping would not be caught by a sphere on the diagonal; this one is not on it.
    assert not torch.allclose(expected[0], expected[0].T)


@pytest.mark.parametrize("spheres, fixed_goals", [(1, None), (2, TWO_GOALS)])
def test_the_symmetrised_controller_is_equivariant_though_the_controller_is_not(spheres, fixed_goals):
    torch.manual_seed(0)
    controller = RecurrentConvController(ControllerConfig(num_spheres=spheres)).double().eval()
    symmetries = task_symmetries(spheres, fixed_goals)
    symmetrised = SymmetrisedPolicy(controller, symmetries)
    positions, velocities, goals = _states(2, spheres, seed=1)
    if fixed_goals is not None:
        goals = torch.tensor(fixed_goals, dtype=torch.float64).expand(2, spheres, 3)
    with torch.no_grad():
        reference, _ = symmetrised(positions, velocities, goals, symmetrised.initial_hidden(2))
        plain, _ = controller(positions, velocities, goals, controller.initial_hidden(2))
        for s in symmetries[1:]:
            moved = [
                _transform_vectors(v, s, 100.0, is_position)
                for v, is_position in ((positions, True), (velocities, False), (goals, True))
            ]
            outputs, _ = symmetrised(*moved, symmetrised.initial_hidden(2))
            torch.testing.assert_close(_outputs_to_table(outputs, s), reference)
            plain_moved, _ = controller(*moved, controller.initial_hidden(2))
            assert not torch.allclose(_outputs_to_table(plain_moved, s), plain)
    assert ((reference >= 0) & (reference <= 1)).all()


def test_a_relabelling_of_the_wrong_sphere_count_is_rejected():
    controller = RecurrentConvController(ControllerConfig(num_spheres=2))
    with pytest.raises(ValueError, match="relabel"):
        SymmetrisedPolicy(controller, task_symmetries(1))
    with pytest.raises(ValueError, match="at least one"):
        SymmetrisedPolicy(controller, [])


@pytest.mark.parametrize(
    "symmetry, tolerance",
    [
        (Symmetry(swap_xy=False, mirror_x=True, mirror_y=True, spheres=(0,)), 1e-8),  # rotation by 180 degrees
        # The split advection (x, then y, then z) breaks the exchange of x and y slightly; the mirrors it keeps.
        (Symmetry(swap_xy=True, mirror_x=True, mirror_y=False, spheres=(0,)), 1e-3),  # rotation by 90 degrees
    ],
)
def test_a_transformed_episode_under_the_symmetrised_policy_is_the_transformed_original(symmetry, tolerance):
    """Closed loop over many steps: the hidden states of the copies trade places, the simulator is symmetric."""
    torch.manual_seed(0)
    controller = RecurrentConvController(ControllerConfig()).double().eval()
    symmetrised = SymmetrisedPolicy(controller, task_symmetries(1))
    start = torch.tensor([[[30.0, 62.0, 25.0]]], dtype=torch.float64)
    goal = torch.tensor([[[55.0, 40.0, 30.0]]], dtype=torch.float64)
    positions = torch.cat([start, _transform_vectors(start, symmetry, 100.0, True)])  # [2, 1, 3]
    goals = torch.cat([goal, _transform_vectors(goal, symmetry, 100.0, True)])
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=1, dtype=torch.float64)
    state = world.reset(positions=positions)
    h = symmetrised.initial_hidden(2)
    with torch.no_grad():
        for _ in range(30):
            outputs, h = symmetrised(state.positions, state.velocities, goals, h)
            state = world.step(state, outputs)
    assert (state.positions[0] - start[0]).norm() > 1.0  # the sphere moved
    transformed = _transform_vectors(state.positions[:1], symmetry, 100.0, True)
    torch.testing.assert_close(state.positions[1:], transformed, atol=tolerance, rtol=0)


def test_a_symmetrised_policy_saves_loads_and_exports_as_a_pretrained_one(tmp_path, monkeypatch):
    torch.manual_seed(0)
    controller = RecurrentConvController(ControllerConfig(num_spheres=2)).eval()
    symmetrised = SymmetrisedPolicy(controller, task_symmetries(2, TWO_GOALS))
    pretrained.save_policy(symmetrised, tmp_path / "p", {"task": "two_objects"})
    loaded = pretrained.load_pretrained(str(tmp_path / "p"))
    assert isinstance(loaded, SymmetrisedPolicy) and loaded.symmetries == symmetrised.symmetries
    positions, velocities, goals = (t.float() for t in _states(3, 2))
    with torch.no_grad():
        expected, _ = symmetrised(positions, velocities, goals, symmetrised.initial_hidden(3))
        got, _ = loaded(positions, velocities, goals, loaded.initial_hidden(3))
    torch.testing.assert_close(got, expected)

    config_path = tmp_path / "p" / pretrained.CONFIG_FILE
    config = json.loads(config_path.read_text())
    config["symmetries"][1]["spheres"] = [0]  # relabels one sphere of two
    config_path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match="config.json.*relabel"):
        pretrained.load_pretrained(str(tmp_path / "p"))
    config["symmetries"] = [{"swap_xy": True}]
    config_path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match="config.json.*'symmetries'"):
        pretrained.load_pretrained(str(tmp_path / "p"))

    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    pretrained.save_policy(RecurrentConvController(ControllerConfig()), tmp_path / "plain")
    symmetry.main(policy="plain", task="keep", export="plain_sym")
    exported = pretrained.load_pretrained("plain_sym")
    assert len(exported.symmetries) == 8 and exported.training_info["symmetrised_from"] == "plain"
    with pytest.raises(ValueError, match="exists already"):
        symmetry.main(policy="plain", task="keep", export="plain_sym")
    with pytest.raises(ValueError, match="already"):
        symmetry.main(policy="plain_sym", task="keep", export="twice")


@pytest.mark.parametrize("spheres, fixed_goals", [(1, None), (2, TWO_GOALS)])
def test_the_batched_frames_are_each_symmetry_s_transform_exactly(spheres, fixed_goals):
    symmetries = task_symmetries(spheres, fixed_goals)
    symmetrised = SymmetrisedPolicy(RecurrentConvController(ControllerConfig(num_spheres=spheres)), symmetries)
    positions, velocities, _ = _states(3, spheres, seed=2)
    velocities[0, 0, 0] = 0.0  # mirrored to -0.0 and back to 0.0 by the + 0 shift, as one symmetry at a time does
    for v, is_position in ((positions, True), (velocities, False), (positions.float(), True)):
        one_at_a_time = torch.cat([_transform_vectors(v, s, 100.0, is_position) for s in symmetries])
        batched = symmetrised._in_frames(v, is_position)
        assert batched.dtype == v.dtype and torch.equal(batched, one_at_a_time)
        assert torch.equal(batched.signbit(), one_at_a_time.signbit())
