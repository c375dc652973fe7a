import pytest
import torch

import sim
from models import metrics, open_loop
from models.tasks import Episodes


def test_straying_loss_counts_distance_beyond_the_margin():
    distances = torch.tensor([[[1.0], [3.0]], [[2.5], [6.5]]])  # [B=2, T=2, K=1]
    loss = open_loop.straying_loss(distances, margin=2.5)
    assert loss.tolist() == pytest.approx([(0.25 + 0.01 * (1 + 9)) / 2, (16 + 0.01 * (6.25 + 42.25)) / 2])


def test_path_after_settling_counts_only_the_later_steps_and_has_a_gradient_at_rest():
    # one sphere: 3 units along x over steps 0-3, then at rest for two steps
    xs = torch.tensor([0.0, 1.0, 2.0, 3.0, 3.0, 3.0], dtype=torch.float64)
    positions = torch.stack([xs, torch.zeros_like(xs), torch.zeros_like(xs)], dim=-1)[None, :, None]  # [1, 6, 1, 3]
    positions.requires_grad_(True)
    assert open_loop.path_after(positions, 0).item() == pytest.approx(3.0, abs=1e-5)
    assert open_loop.path_after(positions, 2).item() == pytest.approx(1.0, abs=1e-5)
    at_rest = open_loop.path_after(positions, 3)
    assert at_rest.item() == pytest.approx(0.0, abs=1e-5)
    at_rest.backward()
    assert torch.isfinite(positions.grad).all()


def test_descending_the_open_loop_loss_holds_a_falling_sphere_closer():
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=1, num_spheres=1)
    start = torch.tensor([[[50.0, 50.0, 30.0]]], dtype=torch.float64)
    episodes = Episodes(positions=start, velocities=torch.zeros_like(start), goals=start, wind=torch.zeros(1, 2))
    logits = torch.full((1, 30, 8, 8), -3.0, requires_grad=True)  # emitters nearly off: the sphere falls
    optimiser = torch.optim.Adam([logits], lr=0.2)
    losses = []
    for _ in range(5):
        loss = open_loop.straying_loss(
            (open_loop.held_positions(world, episodes, logits) - start).norm(dim=-1), 0.0
        ).sum()
        losses.append(loss.item())
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert all(later < earlier for earlier, later in zip(losses, losses[1:]))
    assert losses[-1] < 0.25 * losses[0]


def test_sides_loss_counts_each_spheres_shortfall_of_its_side_beyond_the_margin():
    # [B=1, T=2, K=2, 3]: step 0 both short (sphere 1 by 5 + 2, sphere 2 by 3 + 2), step 1 both on their sides
    positions = torch.zeros(1, 2, 2, 3)
    positions[0, :, 0, 0] = torch.tensor([20.0, 12.0])
    positions[0, :, 1, 0] = torch.tensor([82.0, 88.0])
    assert open_loop.sides_loss(positions, margin=2.0).tolist() == pytest.approx([(49 + 25) / 2])
    assert open_loop.sides_loss(positions, margin=0.0).tolist() == pytest.approx([(25 + 9) / 2])


def test_the_sides_objective_brings_the_two_spheres_towards_their_sides(tmp_path):
    out = tmp_path / "two_objects_sides.json"
    run = dict(task="two_objects", episodes=(4,), steps=20, iterations=3, lr=0.3, resolution=8, threads=1)
    result = open_loop.main(**run, objective="sides", out=str(out))
    assert out.exists() and len(result["final_x_by_iteration"]) == 4
    (x1_before, x2_before), (x1_after, x2_after) = result["policy_final_x"][0], result["optimised_final_x"][0]
    assert x1_after < x1_before and x2_after > x2_before
    assert result["optimised_on_their_sides"] == [False]  # 20 steps are too few to get there


def test_open_loop_rejects_bad_requests(tmp_path):
    with pytest.raises(ValueError, match="one-sphere tasks.*--objective sides"):
        open_loop.main(task="two_objects", out=str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="two_objects task's"):
        open_loop.main(task="keep", objective="sides", out=str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="indices in 0..99"):
        open_loop.main(task="keep", episodes=(100,), out=str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="steps must be >= 1"):
        open_loop.main(task="keep", steps=0, out=str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="settle_steps must be in"):
        open_loop.main(task="keep", steps=10, settle_steps=9, out=str(tmp_path / "x.json"))


def test_open_loop_writes_its_result(tmp_path):
    out = tmp_path / "keep.json"
    result = open_loop.main(
        task="keep", episodes=(3, 5), steps=4, settle_steps=1, iterations=1, resolution=8, threads=1, out=str(out)
    )
    assert out.exists() and len(result["max_distance_by_iteration"]) == 2
    assert result["policy_max_distance"] == result["max_distance_by_iteration"][0]
    assert len(result["held_within_5"]) == 2 and len(result["goals"]) == 2


def test_the_stillness_objective_reports_the_path_after_settling(tmp_path):
    out = tmp_path / "keep_stillness.json"
    run = dict(task="keep", episodes=(3,), steps=6, settle_steps=2, iterations=3, lr=0.3, resolution=8, threads=1)
    result = open_loop.main(**run, objective="stillness", out=str(out))
    assert out.exists() and result["objective"] == "stillness"
    assert len(result["path_after_settling_by_iteration"]) == 4
    assert result["policy_path_after_settling"] == result["path_after_settling_by_iteration"][0]
    assert result["optimised_path_after_settling"][0] >= 0.0
    straying = open_loop.main(**run, out=str(tmp_path / "keep.json"))
    assert straying["policy_path_after_settling"] == result["policy_path_after_settling"]  # same start
    # each objective does better at what it weighs: the path after settling, the distance to the goal
    assert result["optimised_path_after_settling"][0] < straying["optimised_path_after_settling"][0]
    assert straying["optimised_max_distance"][0] < result["optimised_max_distance"][0]


def test_the_excess_objective_straightens_the_path(tmp_path):
    out = tmp_path / "move_excess.json"
    run = dict(task="move", episodes=(0,), steps=24, settle_steps=12, iterations=4, lr=0.3, resolution=8, threads=1)
    result = open_loop.main(**run, objective="excess", out=str(out))
    assert out.exists() and result["objective"] == "excess"
    assert len(result["path_excess_percent_by_iteration"]) == 5
    assert result["policy_path_excess_percent"] == result["path_excess_percent_by_iteration"][0]
    assert result["optimised_path_excess_percent"][0] < result["policy_path_excess_percent"][0]


def test_the_open_loop_path_excess_is_the_evaluation_s():
    start = torch.tensor([[[0.0, 0.0, 10.0]]], dtype=torch.float64)
    positions = torch.tensor([[[[3.0, 0.0, 10.0]], [[3.0, 4.0, 10.0]]]], dtype=torch.float64)  # an L: 7 against 5
    assert open_loop.path_excess_percent(start, positions).item() == pytest.approx(40.0, abs=1e-4)
    full = torch.cat([start[:, None], positions], dim=1)
    assert open_loop.path_excess_percent(start, positions).item() == pytest.approx(
        metrics.path_excess_percent(full).item(), abs=1e-4
    )
