"""Small scenes shared by the simulator tests."""

import torch

import sim


def world(resolution=16, batch_size=1, num_spheres=1, dtype=torch.float32, **overrides):
    cfg = sim.SimConfig(resolution=resolution, smoke=overrides.pop("smoke", False), **overrides)
    return sim.World(cfg, batch_size=batch_size, num_spheres=num_spheres, dtype=dtype)


def at(*position, batch_size=1, dtype=torch.float32):
    """Positions [B, K, 3] for K spheres given as (x, y, z) triples."""
    points = torch.tensor(position, dtype=dtype).view(1, -1, 3)
    return points.expand(batch_size, -1, -1).clone()


def pattern(cells, value=1.0, batch_size=1, dtype=torch.float32):
    """Emitter outputs [B, 8, 8]: ``value`` on the listed (i, j) emitters, 0 elsewhere."""
    outputs = torch.zeros(batch_size, 8, 8, dtype=dtype)
    for i, j in cells:
        outputs[:, i, j] = value
    return outputs


def run(w, state, outputs, steps):
    trajectory = []
    for _ in range(steps):
        state = w.step(state, outputs)
        trajectory.append(state.positions)
    return state, torch.stack(trajectory, dim=1)  # [B, T, K, 3]


UNDER_CENTRE = [(3, 3), (3, 4), (4, 3), (4, 4)]
