import math

import pytest
import torch

from models.features import (
    ERROR_MAPS_PER_SPHERE,
    MAPS_PER_SPHERE,
    FeatureScales,
    footprint_mask,
    observation_maps,
    reach_gate,
    reach_lift,
)

SCALES = FeatureScales()
VELOCITY_MAP = 2  # channel of the xy velocity map within a sphere's seven


def maps_for(position, velocity, goal=(50.0, 50.0, 30.0)):
    as_tensor = lambda v: torch.tensor([[v]], dtype=torch.float64)  # noqa: E731
    return observation_maps(as_tensor(position), as_tensor(velocity), as_tensor(goal), SCALES)[0]


def test_shapes_for_any_number_of_spheres():
    for spheres in (1, 2, 3):
        x = torch.rand(4, spheres, 3) * 80 + 10
        maps = observation_maps(x, torch.randn(4, spheres, 3), x, SCALES)
        assert maps.shape == (4, MAPS_PER_SPHERE * spheres, 8, 8)
        assert MAPS_PER_SPHERE == 7


def test_mask_sums_to_the_footprint():
    area = math.pi * SCALES.sphere_radius**2
    for centre in ([50.0, 50.0], [31.3, 62.9], [20.0, 80.0]):
        mask = footprint_mask(torch.tensor([centre]), SCALES)[0]
        assert mask.min() >= 0 and mask.max() <= 1
        assert mask.sum().item() * SCALES.tile**2 == pytest.approx(area, rel=0.01)
    # At the table's corner only a quarter of the disc lies over the emitters.
    corner = footprint_mask(torch.tensor([[0.0, 0.0]]), SCALES)[0]
    assert corner.sum().item() * SCALES.tile**2 == pytest.approx(area / 4, rel=0.03)


def test_mask_covers_the_tiles_under_the_sphere():
    mask = footprint_mask(torch.tensor([[56.25, 56.25]]), SCALES)[0]  # centre of tile (4, 4)
    assert mask[4, 4] == pytest.approx(1.0)
    assert mask[0, 0] == 0 and mask[4, 7] == 0


def test_velocity_map_changes_sign_with_velocity():
    centres = (torch.arange(8, dtype=torch.float64) + 0.5) * SCALES.tile
    still = maps_for([40.0, 55.0, 30.0], [0.0, 0.0, 0.0])[VELOCITY_MAP]
    assert still.abs().max() == 0
    for axis in (0, 1):
        velocity = [0.0, 0.0, 0.0]
        velocity[axis] = 0.4
        forward = maps_for([40.0, 55.0, 30.0], velocity)[VELOCITY_MAP]
        velocity[axis] = -0.4
        backward = maps_for([40.0, 55.0, 30.0], velocity)[VELOCITY_MAP]
        # The first moment of the map along the moving axis points the way the sphere moves.
        assert moment(forward, axis, centres) > 0 > moment(backward, axis, centres)
        assert forward.abs().max() > 0.1
        assert torch.corrcoef(torch.stack([forward.flatten(), backward.flatten()]))[0, 1] < -0.5


def moment(velocity_map, axis, centres):
    """First moment of a map along one axis."""
    return (velocity_map.sum(dim=1 - axis) * centres).sum()


def test_height_vertical_velocity_and_goal_maps():
    maps = maps_for([56.25, 56.25, 40.0], [0.0, 0.0, -0.5], goal=[6.25, 50.0, 25.0])
    mask = maps[0]
    assert torch.allclose(maps[1], mask * 40.0 / SCALES.length_scale)
    assert torch.allclose(maps[3], mask * -0.5 / SCALES.speed_scale)
    assert maps[4][0, 3] == 0 and maps[4][7, 3] == pytest.approx(87.5 / SCALES.length_scale)  # |gx - x_i|
    assert torch.allclose(maps[4][:, 0], maps[4][:, 5])  # constant along y
    assert torch.allclose(maps[6], torch.full((8, 8), 25.0 / SCALES.length_scale, dtype=torch.float64))


def test_maps_are_differentiable_in_the_sphere_state():
    position = torch.tensor([[[43.0, 51.0, 30.0]]], requires_grad=True)
    velocity = torch.tensor([[[0.3, -0.2, 0.1]]], requires_grad=True)
    maps = observation_maps(position, velocity, torch.tensor([[[50.0, 50.0, 30.0]]]), SCALES)
    (maps * torch.randn_like(maps)).sum().backward()
    assert position.grad.abs().sum() > 0 and velocity.grad.abs().sum() > 0


def test_error_maps_follow_the_goal_offset_and_the_velocity_on_the_footprint_only():
    positions = torch.tensor([[[40.0, 60.0, 30.0], [70.0, 20.0, 25.0]]], dtype=torch.float64)
    velocities = torch.tensor([[[0.1, -0.05, 0.2], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    goals = positions + torch.tensor([[[1.0, -2.0, 0.5], [0.0, 0.0, 0.0]]], dtype=torch.float64)
    maps = observation_maps(positions, velocities, goals, SCALES, with_error_maps=True)
    assert maps.shape == (1, (MAPS_PER_SPHERE + ERROR_MAPS_PER_SPHERE) * 2, 8, 8)
    torch.testing.assert_close(maps[:, : 2 * MAPS_PER_SPHERE], observation_maps(positions, velocities, goals, SCALES))
    mask = maps[0, 0]
    errors = maps[0, 2 * MAPS_PER_SPHERE :].view(2, ERROR_MAPS_PER_SPHERE, 8, 8)
    offset = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64) / SCALES.error_scale
    speed = torch.tensor([0.1, -0.05], dtype=torch.float64) / SCALES.error_speed_scale
    for c, value in enumerate(torch.cat([offset, speed])):
        torch.testing.assert_close(errors[0, c], mask * torch.tanh(value))
    assert errors[1].abs().max() == 0  # the second sphere is at its goal and at rest
    assert (errors[0][:, mask == 0] == 0).all()
    mirrored = observation_maps(positions, -velocities, 2 * positions - goals, SCALES, with_error_maps=True)
    torch.testing.assert_close(mirrored[:, 2 * MAPS_PER_SPHERE :], -maps[:, 2 * MAPS_PER_SPHERE :])


def test_bad_input_is_a_value_error():
    x = torch.full((1, 1, 3), 50.0)
    with pytest.raises(ValueError, match="NaN"):
        observation_maps(x, x, torch.tensor([[[float("nan"), 50.0, 30.0]]]), SCALES)
    with pytest.raises(ValueError, match="shape"):
        observation_maps(x, x, torch.zeros(1, 2, 3), SCALES)


def test_reach_gate_is_on_near_the_nearest_sphere_and_off_beyond_reach():
    # Tile centres are 6.25 + 12.5 i; reach 20, ramp 10: on within 15 of a sphere, off beyond 25.
    positions = torch.tensor([[[6.25, 6.25, 10.0], [93.75, 50.0, 30.0]]], dtype=torch.float64)
    gate = reach_gate(positions, SCALES, reach=20.0, ramp=10.0)[0]
    assert gate.shape == (8, 8) and gate.min() >= 0 and gate.max() <= 1
    assert gate[0, 0] == 1 and gate[1, 0] == 1  # 0 and 12.5 from sphere 1
    assert gate[7, 3] == 1 and gate[6, 4] == 1  # 6.25 and 14.0 from sphere 2
    assert gate[1, 1] == pytest.approx((20.0 - math.hypot(12.5, 12.5)) / 10.0 + 0.5)  # on the ramp
    assert gate[2, 0] == 0 and gate[5, 4] == 0 and gate[3, 3] == 0  # 25, 25.8 and farther from both
    alone = [reach_gate(positions[:, [k]], SCALES, reach=20.0, ramp=10.0)[0] for k in range(2)]
    assert torch.equal(torch.maximum(*alone), gate)  # the nearest sphere decides


def test_reach_lift_follows_the_sphere_farthest_from_its_goal():
    goals = torch.tensor([[[50.0, 50.0, 30.0], [20.0, 20.0, 20.0]]], dtype=torch.float64).expand(4, 2, 3)
    far = torch.tensor([0.0, 28.0, 33.0, 50.0], dtype=torch.float64)  # sphere 2's distance; sphere 1 at its goal
    positions = goals.clone()
    positions[:, 1, 0] += far
    lift = reach_lift(positions, goals, lift=30.0, ramp=10.0)
    assert lift.shape == (4,)
    assert lift.tolist() == pytest.approx([0.0, 0.3, 0.8, 1.0])  # 0 up to 25, linear, 1 from 35
    assert torch.equal(reach_lift(positions.flip(1), goals.flip(1), lift=30.0, ramp=10.0), lift)


def test_reach_gate_is_differentiable_on_its_ramp():
    position = torch.tensor([[[6.25, 50.0, 20.0]]], dtype=torch.float64, requires_grad=True)
    gate = reach_gate(position, SCALES, reach=12.5, ramp=10.0)[0]
    assert gate[1, 3].item() == pytest.approx((12.5 - math.hypot(12.5, 6.25)) / 10.0 + 0.5)
    gate[1, 3].backward()
    assert position.grad[0, 0, 0] > 0 and position.grad[0, 0, 1] < 0  # towards tile (1, 3) opens it
