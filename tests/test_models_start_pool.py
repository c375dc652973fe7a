"""Start pools: the states of a policy's own unfinished episodes, saved, loaded and trained from."""

import dataclasses
import json

import pytest
import torch
from torch import nn

import models
import sim
from models import evaluate, start_pool, train
from models.tasks import get_task, sample_episodes


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("policy") / "random_two"
    models.save_policy(models.RecurrentConvController(models.ControllerConfig(num_spheres=2)), path)
    return str(path)


def build(policy_dir, out, **kw):
    args = dict(
        policy=policy_dir,
        task="two_objects",
        out=str(out),
        episodes=4,
        save_steps=(5, 10),
        episode_steps=15,
        batch_size=2,
        resolution=8,
        threads=1,
    )
    start_pool.main(**{**args, **kw})
    return start_pool.load(out)


def test_the_pool_holds_the_states_of_the_policy_s_own_episodes(policy_dir, tmp_path):
    pool = build(policy_dir, tmp_path / "pool.pt")
    # Replay the same episodes: the pool's states at step 5 are where the rollout stands at step 5.
    scenario = dataclasses.replace(get_task("two_objects").train, crossed_share=0.75)
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=4, num_spheres=2)
    episodes = sample_episodes(scenario, 4, torch.Generator().manual_seed(1), world.cfg)
    positions, _ = evaluate.rollout(models.load_pretrained(policy_dir).eval(), world, episodes, 15)
    unfinished = start_pool.unfinished(positions[:, 5], episodes.goals.float(), "two_objects")
    at_5 = pool.step == 5
    assert int(at_5.sum()) == int(unfinished.sum()) > 0
    torch.testing.assert_close(pool.positions[at_5], positions[unfinished, 5], rtol=1e-5, atol=1e-4)
    assert pool.velocity_x.shape == (len(pool), 9, 8, 8) and pool.velocity_z.shape == (len(pool), 8, 8, 9)
    assert pool.velocity_z.abs().max() > 0  # the emitters' flow is in the saved fluid
    torch.testing.assert_close(pool.goals[0], torch.tensor(get_task("two_objects").eval.fixed_goals))


def test_a_state_from_the_pool_is_the_saved_one_in_the_world(policy_dir, tmp_path):
    pool = build(policy_dir, tmp_path / "pool.pt")
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=2)
    index = torch.tensor([len(pool) - 1, 0])
    state, goals = pool.start(world, index)
    assert torch.equal(state.positions, pool.positions[index]) and torch.equal(goals, pool.goals[index])
    assert torch.equal(state.velocity_y, pool.velocity_y[index]) and torch.equal(state.wind, pool.wind[index])
    coarse = sim.World(sim.SimConfig(resolution=16, smoke=False), batch_size=2, num_spheres=2)
    with pytest.raises(ValueError, match="at 8\\^3, the world runs 2 sphere\\(s\\) at 16\\^3"):
        pool.start(coarse, index)


def test_unfinished_means_not_yet_on_their_sides_or_not_yet_within_5():
    goals = torch.tensor([[[-10.0, 50, 20], [110, 50, 20]]]).expand(3, 2, 3)
    positions = torch.tensor(
        [[[10.0, 50, 20], [90, 50, 20]], [[10.0, 50, 20], [80, 50, 20]], [[20.0, 50, 20], [90, 50, 20]]]
    )
    assert start_pool.unfinished(positions, goals, "two_objects").tolist() == [False, True, True]
    one_goal = torch.tensor([[[50.0, 50, 30]], [[50.0, 50, 30]]])
    one_sphere = torch.tensor([[[53.0, 50, 30]], [[50.0, 56, 30]]])
    assert start_pool.unfinished(one_sphere, one_goal, "move").tolist() == [False, True]


def test_bad_pools_and_arguments_are_clear_errors(policy_dir, tmp_path):
    with pytest.raises(ValueError, match="no start pool at .*fluid-streams start-pool"):
        start_pool.load(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a pool")
    with pytest.raises(ValueError, match="corrupt.pt is corrupt or not a start pool"):
        start_pool.load(corrupt)
    with pytest.raises(ValueError, match="draws the evaluation episodes"):
        build(policy_dir, tmp_path / "p.pt", seed=evaluate.EVAL_SEED)
    with pytest.raises(ValueError, match="multiple of batch_size"):
        build(policy_dir, tmp_path / "p.pt", episodes=3)
    with pytest.raises(ValueError, match="save_steps \\[5, 20\\] must lie in"):
        build(policy_dir, tmp_path / "p.pt", save_steps=(5, 20))
    assert not (tmp_path / "p.pt").exists()


class StillPolicy(nn.Module):
    """Every emitter off: a resting sphere stays where it lies."""

    def initial_hidden(self, batch_size):
        return torch.zeros(batch_size, 1, 8, 8)

    def forward(self, positions, velocities, goals, h):
        return torch.zeros(positions.shape[0], 8, 8), h


def test_training_starts_its_episodes_from_the_pool_in_its_share_of_iterations(tmp_path):
    # One state: a sphere resting on the table at its goal, in still fluid.
    at_goal = torch.tensor([[[40.0, 60.0, 10.0]]])
    faces = [torch.zeros(1, 9, 8, 8), torch.zeros(1, 8, 9, 8), torch.zeros(1, 8, 8, 9)]
    pool = start_pool.StartPool(
        at_goal, torch.zeros(1, 1, 3), at_goal.clone(), *faces, torch.zeros(1, 2), torch.tensor([0]), torch.tensor([0])
    )
    path = tmp_path / "pool.pt"
    start_pool.save(pool, path, {})
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2)
    common = dict(resolution=8, final_resolution=8, min_steps=12, max_steps=12, backprop_steps=12, batch_size=2)
    cfg = train.TrainConfig(**common)
    for pool_given, expect_at_goal in ((True, True), (False, False)):
        generator = torch.Generator().manual_seed(0)
        given = start_pool.load(path) if pool_given else None
        _, distance, *_ = train._episode_loss(
            StillPolicy(), world, get_task("move").train, cfg, 0, generator, "cpu", given
        )
        assert bool((distance < 0.5).all()) == expect_at_goal, (pool_given, distance)
    base = dict(common, progress=False, init_from=None, iterations=1)
    with pytest.raises(ValueError, match="holds states at 8\\^3; train at that resolution"):
        train.main("move", train.TrainConfig(start_pool=str(path), **{**base, "resolution": 16}))
    with pytest.raises(ValueError, match="holds 1-sphere states; two_objects has 2"):
        train.main("two_objects", train.TrainConfig(start_pool=str(path), **base))
    with pytest.raises(ValueError, match="pool_share must be in \\[0, 1\\]"):
        train.main("move", train.TrainConfig(start_pool=str(path), pool_share=1.5, **base))
    for share, start in ((1.0, "pool"), (0.0, "drawn")):
        run_dir = tmp_path / f"run{share}"
        config = dict(base, iterations=2, start_pool=str(path), pool_share=share, run_dir=str(run_dir))
        train.main("move", train.TrainConfig(**config))
        log = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        assert [record["start"] for record in log] == [start, start]
