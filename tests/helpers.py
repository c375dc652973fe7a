"""Small scenes shared by the simulator tests, and the tiny training settings shared by the training tests."""

import json

import torch

import sim
from models import train
from models.controller import ControllerConfig, RecurrentConvController
from models.tasks import get_task

# A training run small enough for a test: 8^3, episodes of 12-20 steps, no pretrained start.
TINY = dict(resolution=8, min_steps=12, max_steps=20, backprop_steps=12, batch_size=2, progress=False, init_from=None)


def read_log(run_dir):
    """A training run's metrics.jsonl, one dict per iteration."""
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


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


def shaped_loss(task: str, **shaping) -> float:
    """One seeded episode's loss under a fixed random policy at 8^3, with the given TrainConfig shaping terms."""
    torch.manual_seed(0)
    spheres = get_task(task).eval.num_spheres
    policy = RecurrentConvController(ControllerConfig(num_spheres=spheres)).eval()
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=spheres)
    cfg = train.TrainConfig(**{**TINY, **shaping})
    generator = torch.Generator().manual_seed(5)
    with torch.no_grad():
        return train._episode_loss(policy, world, get_task(task).eval, cfg, 0.001, generator, "cpu")[0].item()
