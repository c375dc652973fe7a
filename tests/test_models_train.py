"""Training runs on tiny grids: the loss goes down, resume replays exactly, DDP over 2 gloo processes."""

import json
import os
import pathlib
import subprocess
import sys

import pytest
import torch
from helpers import TINY, read_log, shaped_loss

import sim
from models import pretrained, train
from models.controller import ControllerConfig, RecurrentConvController
from models.symmetry import SymmetrisedPolicy, task_symmetries
from models.tasks import get_task, sample_episodes

ROOT = pathlib.Path(__file__).resolve().parent.parent


def held_out_loss(policy, seed=99):
    cfg = train.TrainConfig(resolution=16, min_steps=30, max_steps=30, backprop_steps=30, batch_size=4)
    world = sim.World(sim.SimConfig(resolution=16, smoke=False), batch_size=4)
    generator = torch.Generator().manual_seed(seed)
    policy.eval()
    with torch.no_grad():
        loss, *_ = train._episode_loss(policy, world, get_task("keep").eval, cfg, 0.001, generator, "cpu")
    return loss.item()


def test_training_at_16_lowers_the_loss(tmp_path):
    config = train.TrainConfig(
        iterations=8,
        resolution=16,
        min_steps=30,
        max_steps=30,
        backprop_steps=30,
        batch_size=2,
        lr=3e-3,
        episodes="eval",
        progress=False,
        init_from=None,
        run_dir=str(tmp_path),
    )
    train.main(task="keep", config=config)
    torch.manual_seed(config.seed)
    untrained = RecurrentConvController(config.controller)
    trained = RecurrentConvController(config.controller)
    trained.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=True)["policy"])
    before, after = held_out_loss(untrained), held_out_loss(trained)
    assert after < 0.8 * before, (before, after)
    assert len(read_log(tmp_path)) == 8


def test_resume_continues_exactly(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    train.main("move", train.TrainConfig(iterations=3, run_dir=str(straight), **TINY))
    train.main("move", train.TrainConfig(iterations=3, stop_at=2, run_dir=str(split), **TINY))
    assert torch.load(split / "checkpoint.pt", weights_only=True)["iteration"] == 2
    with pytest.raises(ValueError, match="stop_at 2 is not after iteration 2"):
        train.main("move", train.TrainConfig(stop_at=2, run_dir=str(split), resume=True, **TINY))
    # A resumed run takes its settings, its length included, from the checkpoint, not from these flags.
    changed = {**TINY, "batch_size": 1, "lr": 0.1}
    train.main("move", train.TrainConfig(iterations=5, run_dir=str(split), resume=True, **changed))
    a = torch.load(straight / "checkpoint.pt", weights_only=True)
    b = torch.load(split / "checkpoint.pt", weights_only=True)
    assert a["iteration"] == b["iteration"] == 3
    assert all(torch.equal(a["policy"][k], b["policy"][k]) for k in a["policy"])
    strip = lambda log: [{k: v for k, v in r.items() if k != "seconds"} for r in log]  # noqa: E731
    assert strip(read_log(straight)) == strip(read_log(split))


def test_compile_flags_reach_the_simulator_and_the_policy(tmp_path, monkeypatch):
    # torch.compile stood in by a recorder that returns the function unchanged: the compiled code paths (the
    # world's uncounted, pre-decided step; the policy compiled in place) run without inductor's minutes
    compiled = []
    monkeypatch.setattr(torch, "compile", lambda function, **options: compiled.append(function) or function)
    eager, flagged = tmp_path / "eager", tmp_path / "compiled"
    train.main("move", train.TrainConfig(iterations=2, run_dir=str(eager), **TINY))
    assert compiled == []
    flags = {"compile_step": True, "compile_policy": True}
    train.main("move", train.TrainConfig(iterations=2, stop_at=1, run_dir=str(flagged), **TINY, **flags))
    assert sim.world.step in compiled and len(compiled) == 2  # the step, and the policy's call
    # a resumed run may drop them (RESUME_OVERRIDES), and the run is the same either way
    train.main("move", train.TrainConfig(iterations=2, run_dir=str(flagged), resume=True, **TINY))
    strip = lambda log: [{k: v for k, v in r.items() if k != "seconds"} for r in log]  # noqa: E731
    assert strip(read_log(eager)) == strip(read_log(flagged))


def test_cosine_learning_rate_decays_from_lr_to_lr_final(tmp_path):
    config = train.TrainConfig(iterations=3, run_dir=str(tmp_path), lr=1e-3, lr_final=1e-4, **TINY)
    train.main("move", config)
    assert [r["lr"] for r in read_log(tmp_path)] == pytest.approx([1e-3, 5.5e-4, 1e-4])
    assert all(0.0 < r["emitted_volume"] < 1.0 for r in read_log(tmp_path))  # mean sigmoid output
    assert train.learning_rate(train.TrainConfig(lr=2e-3), 1500) == 2e-3  # no lr_final: constant


def test_recomputing_the_physics_in_backward_gives_the_same_gradients():
    torch.manual_seed(0)
    policy = RecurrentConvController(ControllerConfig()).eval()
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2)

    def gradients(recompute):
        cfg = train.TrainConfig(**{**TINY, "recompute_physics": recompute})
        policy.zero_grad()
        kept = []  # what autograd stores for the backward pass (the checkpointed steps store inside their own)
        with torch.autograd.graph.saved_tensors_hooks(lambda t: kept.append(t.numel()) or t, lambda t: t):
            loss, *_ = train._episode_loss(
                policy, world, get_task("move").eval, cfg, 0.001, torch.Generator().manual_seed(5), "cpu"
            )
        loss.backward()
        return loss.item(), [p.grad.clone() for p in policy.parameters()], sum(kept)

    stored_loss, stored, stored_size = gradients(False)
    recomputed_loss, recomputed, recomputed_size = gradients(True)
    assert recomputed_loss == stored_loss
    # 0.61 at 8^3 (the policy's share of what is stored shrinks with the grid: 32^3 keeps 0.64 MB a step, not 6.9)
    assert recomputed_size < 0.8 * stored_size, (recomputed_size, stored_size)
    assert any(g.abs().sum() > 0 for g in stored)
    for a, b in zip(stored, recomputed):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-8)


def test_kick_changes_the_window_seeded():
    plain = shaped_loss("keep")
    assert shaped_loss("keep", kick_speed=0.0) == plain
    assert shaped_loss("keep", kick_speed=0.5) != plain
    assert shaped_loss("keep", kick_speed=0.5) == shaped_loss("keep", kick_speed=0.5)  # seeded
    with pytest.raises(ValueError, match="kick_speed must be >= 0"):
        train.main("keep", train.TrainConfig(kick_speed=-1.0, **TINY))


def test_high_goal_share_overrides_the_task_mix(tmp_path, monkeypatch):
    drawn = []

    def recording(scenario, *args, **kwargs):
        episodes = sample_episodes(scenario, *args, **kwargs)
        drawn.append(episodes.goals[..., 2])
        return episodes

    monkeypatch.setattr(train, "sample_episodes", recording)
    train.main("keep", train.TrainConfig(iterations=2, run_dir=str(tmp_path), high_goal_share=1.0, **TINY))
    heights = torch.cat(drawn)
    assert len(drawn) == 2 and (heights >= 32.5).all()  # every goal in the upper half of [15, 50]


def test_crossed_share_overrides_the_two_objects_mix(tmp_path, monkeypatch):
    drawn = []

    def recording(scenario, *args, **kwargs):
        episodes = sample_episodes(scenario, *args, **kwargs)
        drawn.append(episodes.positions[:, :, 0])  # [B, 2]: the spheres' start x
        return episodes

    monkeypatch.setattr(train, "sample_episodes", recording)
    settings = {**TINY, "iterations": 2, "batch_size": 3, "run_dir": str(tmp_path), "crossed_share": 1.0}
    config = train.TrainConfig(**settings)
    train.main("two_objects", config)
    starts = torch.cat(drawn)
    assert len(drawn) == 2 and (starts[:, 0] > starts[:, 1]).all()


def test_wind_overrides_the_windless_two_objects_mix(tmp_path, monkeypatch):
    drawn = []

    def recording(scenario, *args, **kwargs):
        episodes = sample_episodes(scenario, *args, **kwargs)
        drawn.append(episodes.wind.norm(dim=-1))  # [B]: the episodes' wind speeds
        return episodes

    monkeypatch.setattr(train, "sample_episodes", recording)
    settings = {**TINY, "iterations": 2, "batch_size": 3, "run_dir": str(tmp_path), "export": "windy"}
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path / "pretrained")
    train.main("two_objects", train.TrainConfig(wind_fraction=0.1, wind_share=1.0, **settings))
    speeds = torch.cat(drawn)
    largest = 0.1 * sim.SimConfig().max_emitter_speed
    assert len(drawn) == 2 and (speeds > 0).all() and (speeds <= largest).all()
    assert pretrained.load_policy(tmp_path / "pretrained" / "windy").training_info["wind"] == [0.1, 1.0]
    for bad in ({"wind_fraction": 0.3}, {"wind_fraction": float("nan")}, {"wind_share": 1.5}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            train.TrainConfig(**bad)


def test_symmetrise_trains_and_exports_the_policy_averaged_over_the_task_symmetries(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path / "pretrained")
    config = train.TrainConfig(iterations=1, symmetrise=True, export="averaged", run_dir=str(tmp_path), **TINY)
    train.main("two_objects", config)
    exported = pretrained.load_policy(tmp_path / "pretrained" / "averaged")
    scenario = get_task("two_objects").train
    assert isinstance(exported, SymmetrisedPolicy)
    assert exported.symmetries == task_symmetries(2, scenario.fixed_goals)
    assert exported.training_info["symmetrised_in_training"] is True
    assert exported.training_info["episodes"] == "train"

    # The logged loss is that of the averaged controller from the same initial weights and seeds.
    torch.manual_seed(config.seed)
    policy = RecurrentConvController(ControllerConfig(num_spheres=2)).train()
    averaged = SymmetrisedPolicy(policy, task_symmetries(2, scenario.fixed_goals))
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=2)
    generator = torch.Generator()
    losses = []
    for candidate in (averaged, policy):
        train._seed_iteration(config.seed, 0, 0, generator)
        loss, *_ = train._episode_loss(candidate, world, scenario, config, 0.001, generator, "cpu")
        losses.append(loss.item())
    logged = read_log(tmp_path)[0]["loss"]
    assert logged == pytest.approx(losses[0], rel=1e-5)
    assert losses[1] != pytest.approx(losses[0], rel=1e-4)  # the plain controller's would differ


def test_a_fresh_run_refuses_a_run_directory_that_holds_a_run(tmp_path):
    train.main("move", train.TrainConfig(iterations=1, run_dir=str(tmp_path), **TINY))
    before = (tmp_path / "checkpoint.pt").read_bytes(), (tmp_path / "metrics.jsonl").read_text()
    with pytest.raises(ValueError, match="holds a run already.*--resume"):
        train.main("move", train.TrainConfig(iterations=2, run_dir=str(tmp_path), **TINY))
    assert ((tmp_path / "checkpoint.pt").read_bytes(), (tmp_path / "metrics.jsonl").read_text()) == before


def test_resume_rejects_a_corrupt_checkpoint(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint.pt is corrupt"):
        train.main("move", train.TrainConfig(iterations=1, run_dir=str(tmp_path), resume=True, **TINY))


def test_ddp_over_two_gloo_processes(tmp_path):
    ddp, single = tmp_path / "ddp", tmp_path / "single"
    tiny = [
        "--resolution",
        "8",
        "--min-steps",
        "12",
        "--max-steps",
        "20",
        "--backprop-steps",
        "12",
        "--batch-size",
        "2",
        "--no-progress",
        "--init-from",
        "None",
    ]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        "29517",
        "-m",
        "models.train",
        "--task",
        "move",
        "--iterations",
        "2",
        "--run-dir",
        str(ddp),
        *tiny,
    ]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    train.main("move", train.TrainConfig(iterations=2, run_dir=str(single), **TINY))
    ddp_log, single_log = read_log(ddp), read_log(single)
    assert len(ddp_log) == 2 and torch.load(ddp / "checkpoint.pt", weights_only=True)["iteration"] == 2
    # Rank 0 draws the same episodes as a single process; its gradient is averaged with rank 1's.
    assert ddp_log[0]["loss"] == pytest.approx(single_log[0]["loss"], rel=1e-6)
    assert ddp_log[0]["grad_norm"] != pytest.approx(single_log[0]["grad_norm"], rel=1e-3)


def test_resume_rejects_a_checkpoint_from_another_simulator_calibration(tmp_path):
    train.main("move", train.TrainConfig(iterations=1, run_dir=str(tmp_path), **TINY))
    data = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    old = json.loads(data["sim_config"])
    assert old == {**json.loads(data["sim_config"]), "resolution": 8, "smoke": False}
    data["sim_config"] = json.dumps({**old, "max_emitter_speed": 2.0})
    torch.save(data, tmp_path / "checkpoint.pt")
    with pytest.raises(ValueError, match="another simulator calibration.*max_emitter_speed"):
        train.main("move", train.TrainConfig(iterations=2, run_dir=str(tmp_path), resume=True, **TINY))
