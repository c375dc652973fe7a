import math

import pytest
import torch
from helpers import UNDER_CENTRE, at, pattern, run, world

from sim.spheres import face_axes, floor_contact, sphere_collisions, volume_fractions


def test_volume_fraction_integrates_to_the_sphere_volume():
    N, h = 32, 100 / 32
    axes = face_axes(N, h, 2, "cpu", torch.float64)
    phi = volume_fractions(at(50.3, 48.1, 40.0, dtype=torch.float64), axes, 10.0, h)
    # A linear ramp of width w across the surface adds pi R w^2 / 3 to the sharp sphere's volume.
    assert float(phi.sum() * h**3) == pytest.approx(4 / 3 * math.pi * 1000 + math.pi * 10 * h**2 / 3, rel=0.005)
    assert phi.min() >= 0 and phi.max() <= 1


def test_floor_contact_keeps_spheres_on_the_table():
    positions, velocities = floor_contact(at(10, 10, 7.0), torch.tensor([[[1.0, 0.0, -2.0]]]), 10.0)
    assert positions[0, 0, 2] == 10 and velocities[0, 0, 2] == 0 and velocities[0, 0, 0] == 1


def test_collisions_separate_and_conserve_momentum():
    positions = at(40, 50, 10, 55, 50, 10, 47, 60, 10)
    velocities = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0], [0, -1.0, 0]]])
    positions, after = sphere_collisions(positions, velocities, 10.0)
    distance = (positions[:, :, None] - positions[:, None]).norm(dim=-1) + torch.eye(3) * 100
    assert distance.min() >= 2 * 10 * 0.95
    assert torch.allclose(after.sum(1), velocities.sum(1), atol=1e-5)


def test_free_fall_lands_within_the_calibrated_window():
    """Vacuum free fall from z = 30 to 10 takes sqrt(2 * 20 / g) = 36.5 time = 73 steps; the fluid slows it."""
    w = world(resolution=16)
    state = w.reset(at(50, 50, 30))
    _, trajectory = run(w, state, pattern([]), 160)
    z = trajectory[0, :, 0, 2]
    landed = int((z <= 10 + 1e-4).nonzero()[0]) + 1
    assert 73 <= landed <= 150
    early = 30 - z[9]  # after 10 steps, under g: 0.5 g t^2 with t = 5 (a little less: added mass)
    assert 0.4 * 0.5 * 0.03 * 25 < early < 0.5 * 0.03 * 5.5**2


def test_full_output_under_a_sphere_lifts_it_and_lopsided_pushes_it():
    w = world(resolution=16)
    _, lifted = run(w, w.reset(at(50, 50, 10)), pattern(UNDER_CENTRE), 100)
    assert lifted[0, :, 0, 2].max() > 20
    _, pushed = run(w, w.reset(at(50, 50, 10)), pattern([(2, 3), (2, 4), (3, 3), (3, 4)]), 200)
    assert pushed[0, -1, 0, 0] - 50 > 10  # blown from its -x side, it moves toward +x


def test_half_output_holds_a_sphere_hovering():
    w = world(resolution=16)
    _, trajectory = run(w, w.reset(at(50, 50, 30)), pattern(UNDER_CENTRE, 0.5), 300)
    late = trajectory[0, 200:, 0, 2]
    assert late.min() > 11 and late.max() < 30  # off the table, not blown away
    assert (late.max() - late.min()) < 3


def test_symmetric_pattern_under_a_centred_sphere_gives_no_drift():
    w = world(resolution=16, dtype=torch.float64)
    _, trajectory = run(
        w, w.reset(at(50, 50, 20, dtype=torch.float64)), pattern(UNDER_CENTRE, 0.7, dtype=torch.float64), 150
    )
    assert (trajectory[0, :, 0, :2] - 50).abs().max() < 1e-8


def test_spheres_outside_the_domain_feel_no_fluid_and_fall_to_the_floor_plane():
    w = world(resolution=16, num_spheres=2)
    state = w.reset(at(-30, 50, 10, 130, 50, 30))
    state, _ = run(w, state, torch.ones(1, 8, 8), 150)
    assert torch.allclose(state.positions[0, 0], torch.tensor([-30.0, 50, 10]))
    assert torch.allclose(state.positions[0, 1], torch.tensor([130.0, 50, 10]))


def test_two_spheres_blown_together_never_overlap():
    w = world(resolution=16, num_spheres=2)
    state = w.reset(at(30, 50, 10, 70, 50, 10), velocities=torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0]]]))
    _, trajectory = run(w, state, pattern([(1, 4), (6, 4)]), 80)
    gap = (trajectory[0, :, 0] - trajectory[0, :, 1]).norm(dim=-1)
    assert gap.min() >= 20 * 0.95 - 1e-4
    assert gap.min() < 25  # they did meet
