import json

import pytest
import torch

import models
import sim
from models import evaluate
from models.tasks import get_task, sample_episodes


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("policy") / "random"
    models.save_policy(models.RecurrentConvController(models.ControllerConfig()), path)
    return str(path)


def run(policy_dir, out, **kw):
    args = dict(
        task="move",
        episodes=4,
        steps=10,
        long_steps=20,
        policy=policy_dir,
        resolution=8,
        batch_size=3,
        out_dir=str(out),
        progress=False,
    )
    return evaluate.main(**{**args, **kw})


def test_writes_metrics_and_figures(policy_dir, tmp_path):
    result = run(policy_dir, tmp_path)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved == result
    assert saved["steps_10"]["episodes"] == 4 and saved["steps_20"]["steps"] == 20
    assert 0 < saved["steps_10"]["emitted_volume_mean"] < 1
    for name in ("trajectories", "deviation", "final_distance", "path_excess"):
        assert (tmp_path / f"{name}.png").stat().st_size > 1000


def test_short_metrics_are_the_prefix_of_the_long_episodes(policy_dir, tmp_path):
    long = run(policy_dir, tmp_path / "a")
    short = run(policy_dir, tmp_path / "b", long_steps=0, batch_size=4)
    assert "steps_20" not in short
    short_metrics, long_metrics = flat(short["steps_10"]), flat(long["steps_10"])
    undefined = {key for key, value in short_metrics.items() if value is None}  # e.g. no sphere arrives
    assert undefined == {key for key, value in long_metrics.items() if value is None}
    defined = {key: value for key, value in short_metrics.items() if key not in undefined}
    assert defined == pytest.approx({key: long_metrics[key] for key in defined}, rel=1e-5)


def flat(summary: dict, prefix: str = "") -> dict:
    """One level of dotted keys, so pytest.approx can compare nested metrics (a list's items keyed by index)."""
    out = {}
    for key, value in summary.items():
        if isinstance(value, list) and value and isinstance(value[0], dict):
            value = dict(enumerate(value))
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def test_two_objects_and_keep_metrics(policy_dir, tmp_path):
    keep = run(policy_dir, tmp_path / "keep", task="keep", long_steps=0)
    assert "within_5_every_step" in keep["steps_10"]
    torch.manual_seed(0)
    two = tmp_path / "two"
    models.save_policy(models.RecurrentConvController(models.ControllerConfig(num_spheres=2)), two)
    result = run(str(two), tmp_path / "t", task="two_objects", long_steps=0)
    sides = result["steps_10"]
    assert 0 <= sides["on_their_sides"] <= min(sides["on_its_side_by_sphere"]) <= 1
    with pytest.raises(ValueError, match="controls 1 sphere"):
        run(policy_dir, tmp_path / "x", task="two_objects")


def test_symmetrised_evaluation_averages_over_the_task_symmetries(policy_dir, tmp_path):
    plain = run(policy_dir, tmp_path / "plain", long_steps=0)
    averaged = run(policy_dir, tmp_path / "averaged", long_steps=0, symmetrise=True)
    assert plain["symmetrised_over"] == 1 and averaged["symmetrised_over"] == 8
    assert averaged["steps_10"]["emitted_volume_mean"] != plain["steps_10"]["emitted_volume_mean"]


def test_min_goal_height_keeps_the_seeded_episodes_with_high_goals(policy_dir, tmp_path):
    full = sample_episodes(get_task("keep").eval, 6, torch.Generator().manual_seed(evaluate.EVAL_SEED))
    height = float(full.goals[:, 0, 2].median())
    expected = int((full.goals[:, 0, 2] >= height).sum())
    result = run(policy_dir, tmp_path / "high", task="keep", episodes=6, long_steps=0, min_goal_height=height)
    assert result["steps_10"]["episodes"] == expected < 6 and result["min_goal_height"] == height
    # Failures are named by their number among the seeded episodes: the same in the full set and the subset.
    # Pushed hard enough, some of the spheres leave their goal within the 10 steps.
    pushed = dict(task="keep", episodes=6, long_steps=0, push_speed=1.5, push_step=1)
    everything = run(policy_dir, tmp_path / "all", **pushed)["steps_10"]["failed_episodes"]
    high = run(policy_dir, tmp_path / "high_pushed", min_goal_height=height, **pushed)["steps_10"]["failed_episodes"]
    chosen = (full.goals[:, 0, 2] >= height).nonzero()[:, 0].tolist()
    assert 0 < len(high) < len(everything) < 6
    assert high == [i for i in everything if i in chosen]
    with pytest.raises(ValueError, match="every goal at z >= 51"):
        run(policy_dir, tmp_path / "none", task="keep", long_steps=0, min_goal_height=51.0)


def test_emitter_reach_gates_the_evaluated_policy(policy_dir, tmp_path):
    plain = run(policy_dir, tmp_path / "plain", long_steps=0)
    gated = run(policy_dir, tmp_path / "gated", long_steps=0, emitter_reach=15.0, emitter_reach_ramp=10.0)
    assert plain["emitter_reach"] == [0.0, 10.0] and gated["emitter_reach"] == [15.0, 10.0]
    assert gated["steps_10"]["emitted_volume_mean"] < 0.5 * plain["steps_10"]["emitted_volume_mean"]
    with pytest.raises(ValueError, match="emitter_reach must be >= 0"):
        run(policy_dir, tmp_path / "bad", long_steps=0, emitter_reach=-5.0)
    lifted = run(policy_dir, tmp_path / "lifted", long_steps=0, emitter_reach=15.0, emitter_reach_lift=1.0)
    assert gated["emitter_reach_lift"] == [0.0, 10.0] and lifted["emitter_reach_lift"] == [1.0, 10.0]
    # Every episode's sphere starts more than 6 units from its goal: lifted from the start, as the free policy.
    assert lifted["steps_10"]["emitted_volume_mean"] == pytest.approx(plain["steps_10"]["emitted_volume_mean"])


def test_a_push_changes_the_episodes_only_from_its_step(policy_dir, tmp_path):
    policy = models.load_pretrained(policy_dir)
    drawn = sample_episodes(get_task("keep").eval, 3, torch.Generator().manual_seed(1))
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=3)
    push = torch.tensor([[[1.0, 0.0, 0.0]], [[0.0, -1.0, 0.0]], [[0.0, 0.0, 1.0]]], dtype=torch.float64)
    plain, _ = evaluate.rollout(policy, world, drawn, 10)
    pushed, _ = evaluate.rollout(policy, world, drawn, 10, push=push, push_step=5)
    torch.testing.assert_close(pushed[:, :6], plain[:, :6])
    moved = (pushed[:, 6] - plain[:, 6])[:, 0]  # [B, 3]: each sphere went the way it was pushed
    assert moved[0, 0] > 0.1 and moved[1, 1] < -0.1 and moved[2, 2] > 0.1

    result = run(policy_dir, tmp_path / "pushed", task="keep", long_steps=0, push_speed=1.0, push_step=5)
    assert result["push"] == {"speed": 1.0, "step": 5}
    plain_result = run(policy_dir, tmp_path / "plain", task="keep", long_steps=0)
    assert plain_result["push"] is None
    assert result["steps_10"]["max_distance"]["mean"] > plain_result["steps_10"]["max_distance"]["mean"]
    with pytest.raises(ValueError, match="push_step must be in"):
        run(policy_dir, tmp_path / "late", long_steps=0, push_speed=1.0, push_step=10)
    with pytest.raises(ValueError, match="push_speed must be >= 0"):
        run(policy_dir, tmp_path / "bad", long_steps=0, push_speed=-1.0)


def test_calming_resetting_freezing_or_pausing_changes_the_episodes_only_from_its_step(policy_dir, tmp_path):
    policy = models.load_pretrained(policy_dir)
    drawn = sample_episodes(get_task("move").eval, 3, torch.Generator().manual_seed(2))
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=3)
    plain, plain_outputs = evaluate.rollout(policy, world, drawn, 12)
    calm, calm_outputs = evaluate.rollout(policy, world, drawn, 12, calm_step=6)
    forget, forget_outputs = evaluate.rollout(policy, world, drawn, 12, forget_step=6)
    for changed, outputs in ((calm, calm_outputs), (forget, forget_outputs)):
        torch.testing.assert_close(changed[:, :7], plain[:, :7])
        torch.testing.assert_close(outputs[:, :6], plain_outputs[:, :6])
        assert not torch.allclose(changed[:, 12], plain[:, 12])
    # The policy sees only the spheres, so its first output after the fluid is calmed is the plain one's.
    torch.testing.assert_close(calm_outputs[:, 6], plain_outputs[:, 6])
    assert not torch.allclose(forget_outputs[:, 6], plain_outputs[:, 6])

    state = evaluate.start_state(world, drawn)
    state = world.step(state, torch.ones(3, 8, 8))
    still = evaluate.calmed(world, state)
    assert still.step == state.step and torch.equal(still.positions, state.positions)
    assert still.velocity_z.abs().max() == 0 and state.velocity_z.abs().max() > 0

    frozen, frozen_outputs = evaluate.rollout(policy, world, drawn, 12, freeze_step=6)
    torch.testing.assert_close(frozen[:, :7], plain[:, :7])
    assert torch.equal(frozen_outputs[:, 6:], frozen_outputs[:, 5:6].expand(-1, 6, -1, -1))
    assert not torch.allclose(frozen_outputs[:, 6:], plain_outputs[:, 6:])

    paused, paused_outputs = evaluate.rollout(policy, world, drawn, 12, pause_step=4, pause_steps=3)
    torch.testing.assert_close(paused[:, :5], plain[:, :5])
    assert paused_outputs[:, 4:7].abs().max() == 0 and torch.equal(paused_outputs[:, :4], plain_outputs[:, :4])
    assert paused_outputs[:, 7:].abs().max() > 0  # the policy drives again, from where the pause left the spheres
    assert not torch.allclose(paused[:, 7:], plain[:, 7:])

    result = run(policy_dir, tmp_path / "calm", long_steps=0, calm_step=5, forget_step=7)
    assert result["calm_step"] == 5 and result["forget_step"] == 7
    for name in ("calm_step", "forget_step"):
        with pytest.raises(ValueError, match=f"{name} must be in"):
            run(policy_dir, tmp_path / "late", long_steps=0, **{name: 10})
    assert run(policy_dir, tmp_path / "frozen", long_steps=0, freeze_step=5)["freeze_step"] == 5
    for step in (0, 10):
        with pytest.raises(ValueError, match="freeze_step must be in"):
            run(policy_dir, tmp_path / "bad_freeze", long_steps=0, freeze_step=step)
    assert run(policy_dir, tmp_path / "paused", long_steps=0, pause_step=3, pause_steps=2)["pause"] == {
        "step": 3,
        "steps": 2,
    }
    with pytest.raises(ValueError, match="pause_step must be in"):
        run(policy_dir, tmp_path / "late_pause", long_steps=0, pause_step=10)
    with pytest.raises(ValueError, match="pause_steps must be >= 1"):
        run(policy_dir, tmp_path / "no_pause", long_steps=0, pause_step=3, pause_steps=0)
