import pytest
import torch

import sim
from models import open_loop
from models.tasks import Episodes


def test_straying_loss_counts_distance_beyond_the_margin():
    distances = torch.tensor([[[1.0], [3.0]], [[2.5], [6.5]]])  # [B=2, T=2, K=1]
    loss = open_loop.straying_loss(distances, margin=2.5)
    assert loss.tolist() == pytest.approx([(0.25 + 0.01 * (1 + 9)) / 2, (16 + 0.01 * (6.25 + 42.25)) / 2])


def test_descending_the_open_loop_loss_holds_a_falling_sphere_closer():
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=1, num_spheres=1)
    start = torch.tensor([[[50.0, 50.0, 30.0]]], dtype=torch.float64)
    episodes = Episodes(positions=start, velocities=torch.zeros_like(start), goals=start, wind=torch.zeros(1, 2))
    logits = torch.full((1, 30, 8, 8), -3.0, requires_grad=True)  # emitters nearly off: the sphere falls
    optimiser = torch.optim.Adam([logits], lr=0.2)
    losses = []
    for _ in range(5):
        loss = open_loop.straying_loss(open_loop.held_distances(world, episodes, logits), margin=0.0).sum()
        losses.append(loss.item())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert all(later < earlier for earlier, later in zip(losses, losses[1:]))
    assert losses[-1] < 0.25 * losses[0]


def test_open_loop_rejects_bad_requests(tmp_path):
    with pytest.raises(ValueError, match="one-sphere"):
        open_loop.main(task="two_objects", out=str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="indices in 0..99"):
        open_loop.main(task="keep", episodes=(100,), out=str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="steps must be >= 1"):
        open_loop.main(task="keep", steps=0, out=str(tmp_path / "x.json"))


def test_open_loop_writes_its_result(tmp_path):
    out = tmp_path / "keep.json"
    result = open_loop.main(task="keep", episodes=(3, 5), steps=4, iterations=1, resolution=8, threads=1, out=str(out))
    assert out.exists() and len(result["max_distance_by_iteration"]) == 2
    assert result["policy_max_distance"] == result["max_distance_by_iteration"][0]
    assert len(result["held_within_5"]) == 2 and len(result["goals"]) == 2
