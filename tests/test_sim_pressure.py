import torch

from sim.grid import divergence, face_shape
from sim.pressure import PressureSolver, pressure_gradient, project


def random_velocity(N, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(B, *face_shape(N, a), generator=g, dtype=torch.float64) for a in range(3))


def test_divergence_after_projection_is_round_off():
    N, h = 12, 100 / 12
    solver = PressureSolver.create(N, h, "cpu", torch.float64)
    velocity = random_velocity(N)
    before = divergence(velocity, h).abs().max()
    projected, _, _ = project(solver, velocity, h)
    assert divergence(projected, h).abs().max() < 1e-12 * max(1.0, float(before))


def test_projection_keeps_the_floor_and_is_idempotent():
    N, h = 8, 12.5
    solver = PressureSolver.create(N, h, "cpu", torch.float64)
    velocity = random_velocity(N)
    projected, _, _ = project(solver, velocity, h)
    assert torch.equal(projected[2][..., 0], velocity[2][..., 0])
    twice, pressure, _ = project(solver, projected, h)
    assert pressure.abs().max() < 1e-10
    for a, b in zip(twice, projected):
        assert torch.allclose(a, b, atol=1e-12)


def dense_laplacian(N, h):
    """The pressure operator as a dense matrix, built column by column from the gradient and divergence."""
    columns = []
    for index in range(N**3):
        unit = torch.zeros(N**3, dtype=torch.float64)
        unit[index] = 1
        grad = tuple(g / h for g in pressure_gradient(unit.view(1, N, N, N)))
        columns.append(divergence(grad, h).flatten())
    return torch.stack(columns, dim=1)


def test_fast_solve_equals_dense_solve_on_8_cubed():
    N, h = 8, 12.5
    solver = PressureSolver.create(N, h, "cpu", torch.float64)
    rhs = torch.randn(1, N, N, N, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    dense = torch.linalg.solve(dense_laplacian(N, h), rhs.flatten()).view(1, N, N, N)
    assert torch.allclose(solver.solve(rhs), dense, rtol=1e-9, atol=1e-9)
