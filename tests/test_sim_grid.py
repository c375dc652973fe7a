import dataclasses

import torch
from helpers import pattern, run, world

from sim.grid import cells_to_faces, divergence, face_shape, laplacian, to_cells


def test_divergence_of_linear_field_is_its_trace():
    N, h = 6, 2.0
    x = torch.arange(N + 1, dtype=torch.float64) * h
    vx = (3 * x).view(1, N + 1, 1, 1).expand(1, N + 1, N, N)
    vy = torch.zeros(1, *face_shape(N, 1), dtype=torch.float64)
    z = torch.arange(N + 1, dtype=torch.float64) * h
    vz = (-1 * z).view(1, 1, 1, N + 1).expand(1, N, N, N + 1)
    assert torch.allclose(divergence((vx, vy, vz), h), torch.full((1, N, N, N), 2.0, dtype=torch.float64))


def test_face_cell_averaging_round_trip_of_constant():
    field = torch.full((2, 5, 5, 5), 1.5)
    for axis in range(3):
        faces = cells_to_faces(field, axis)
        assert faces.shape[1:] == face_shape(5, axis)
        assert torch.allclose(to_cells(faces, axis), field)


def test_laplacian_of_quadratic_interior():
    N, h = 8, 0.5
    x = (torch.arange(N, dtype=torch.float64) + 0.5) * h
    field = (x**2).view(1, N, 1, 1).expand(1, N, N, N)
    assert torch.allclose(laplacian(field, h)[:, 1:-1], torch.full((1, N - 2, N, N), 2.0, dtype=torch.float64))


def test_viscosity_diffuses_a_shear_layer():
    w = world(resolution=8, num_spheres=0, viscosity=2.0)
    state = w.reset(torch.zeros(1, 0, 3))
    bump = torch.zeros_like(state.velocity_x)
    bump[:, :, 3:5] = 1.0  # a jet along x in the middle y-slab
    state = dataclasses.replace(state, velocity_x=bump)
    state, _ = run(w, state, pattern([]), 5)
    profile = state.velocity_x[0, 4, :, 4]
    assert profile[3] < 1.0 and profile[1] > 0.0  # the peak spread out sideways
    assert torch.allclose(profile, profile.flip(0), atol=1e-5)
