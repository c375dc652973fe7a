"""The shared world's runner: commands validate and never break the world, the thread keeps its rate."""

import time

import numpy as np
import pytest

import models
import sim
from app.goals import GOAL_HIGH, GOAL_LOW, TWO_OBJECT_GOALS
from app.policies import PolicyNotFoundError
from app.world_runner import WorldRunner

CFG = sim.SimConfig(resolution=8, smoke=False)


def untrained(name: str) -> models.RecurrentConvController:
    """An untrained controller of the right size: tests need the policy API, not a good policy."""
    spheres = 2 if name == "two_objects" else 1
    return models.RecurrentConvController(models.ControllerConfig(num_spheres=spheres)).eval()


@pytest.fixture
def runner():
    runner = WorldRunner(CFG, task="move", load_policy=untrained, seed=1)
    yield runner
    runner.stop()


def test_step_once_advances_the_world(runner):
    before = runner.snapshot()
    after = runner.step_once()
    assert after.step == before.step + 1
    assert after.outputs.shape == (8, 8) and 0.0 <= after.outputs.min() and after.outputs.max() <= 1.0
    assert runner.history().positions.shape == (1, 1, 3)
    assert after.ms_per_step > 0


def test_move_starts_on_the_table_with_a_goal_in_the_region(runner):
    snapshot = runner.snapshot()
    assert np.allclose(snapshot.positions[:, 2], CFG.sphere_radius)
    assert ((snapshot.goals >= GOAL_LOW) & (snapshot.goals <= GOAL_HIGH)).all()


@pytest.mark.parametrize(
    "goals, message",
    [
        ([[np.nan, 50, 20]], "finite"),
        ([[10, 50, 20]], "x, y in"),
        ([[50, 50, 60]], "z in"),
        ([[50, 50, 20], [50, 50, 20]], "1 point"),
    ],
)
def test_bad_goals_are_refused_and_the_old_goal_stays(runner, goals, message):
    old = runner.snapshot().goals
    with pytest.raises(ValueError, match=message):
        runner.set_goals(goals)
    assert np.array_equal(runner.snapshot().goals, old)
    runner.step_once()  # the world still steps


def test_wind_is_applied_and_bounded(runner):
    runner.set_wind([0.3, -0.1])
    assert np.allclose(runner.snapshot().sim_state.wind.numpy(), [[0.3, -0.1]])
    with pytest.raises(ValueError, match="exceeds the maximum"):
        runner.set_wind([CFG.max_wind_speed * 1.01, 0.0])
    with pytest.raises(ValueError, match="finite"):
        runner.set_wind([np.inf, 0.0])
    assert np.allclose(runner.snapshot().wind, [0.3, -0.1])
    runner.step_once()


def test_task_switch_changes_sphere_count_and_goals(runner):
    runner.set_task("two_objects")
    snapshot = runner.step_once()
    assert snapshot.positions.shape == (2, 3)
    assert np.array_equal(snapshot.goals, TWO_OBJECT_GOALS)
    assert snapshot.policy == "two_objects"  # the move policy controls one sphere: switched to the task's own
    runner.set_task("keep")
    snapshot = runner.snapshot()
    assert np.allclose(snapshot.positions, snapshot.goals)  # keep starts at the goal
    with pytest.raises(ValueError, match="unknown task"):
        runner.set_task("juggle")


def test_policy_that_cannot_drive_the_task_is_refused(runner):
    with pytest.raises(ValueError, match="controls 2 sphere"):
        runner.set_policy("two_objects")
    assert runner.policy_name == "move"


def test_a_policy_that_sees_the_fluid_is_refused():
    oracle = models.RecurrentConvController(models.ControllerConfig(flow_oracle=True)).eval()
    runner = WorldRunner(CFG, task="move", load_policy=lambda name: oracle if name == "oracle" else untrained(name))
    try:
        with pytest.raises(ValueError, match="sees the fluid"):
            runner.set_policy("oracle")
        assert runner.policy_name == "move"
        runner.step_once()
    finally:
        runner.stop()


def test_missing_pretrained_policy_gives_a_clear_error():
    with pytest.raises(PolicyNotFoundError, match="no pretrained policy 'no_such_policy'.*fluid-streams train"):
        WorldRunner(CFG, task="move", policy="no_such_policy")


def test_thread_runs_near_its_target_rate_pauses_and_steps(runner):
    runner.set_speed(20.0)
    runner.start()
    time.sleep(1.5)
    rate = runner.snapshot().steps_per_second
    assert 5.0 <= rate <= 24.0  # 2 shared cores: a loose lower bound, but never well above the target
    runner.pause(True)
    time.sleep(0.2)
    paused_at = runner.snapshot().step
    time.sleep(0.3)
    assert runner.snapshot().step == paused_at
    runner.request_steps(3)
    deadline = time.monotonic() + 5.0
    while runner.snapshot().step < paused_at + 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert runner.snapshot().step == paused_at + 3
    runner.pause(False)
    with pytest.raises(ValueError, match="pause it"):
        runner.request_steps(1)
    with pytest.raises(ValueError, match="steps per second"):
        runner.set_speed(float("nan"))
