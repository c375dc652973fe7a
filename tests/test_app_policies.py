"""Shipped policies by name: every task's default is shipped, and a missing one gets an error that says what to do."""

import dataclasses

import pytest

import models
from app.policies import (
    DEFAULT_POLICY,
    SPHERES_PER_TASK,
    PolicyNotFoundError,
    available_policies,
    load_pretrained_policy,
    policies_for_task,
)
from models import pretrained


def test_every_task_default_is_shipped_and_drives_that_task():
    for task, name in DEFAULT_POLICY.items():
        assert name in available_policies()
        assert load_pretrained_policy(name).config.num_spheres == SPHERES_PER_TASK[task]


def test_a_missing_policy_or_a_path_is_refused_by_name():
    with pytest.raises(PolicyNotFoundError, match="no pretrained policy 'no_such_policy'.*fluid-streams train"):
        load_pretrained_policy("no_such_policy")
    with pytest.raises(PolicyNotFoundError, match="no pretrained policy"):
        load_pretrained_policy("models/pretrained/move")  # a path from a request is never loaded


def test_the_task_lists_offer_the_policies_that_can_drive_the_task_shipped_first(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    one, two = (models.ControllerConfig(num_spheres=n, hidden_channels=8) for n in (1, 2))
    for name, config in [
        ("move", one),
        ("keep", one),
        ("two_objects", two),
        ("a_move_experiment", one),
        ("a_flow_oracle", dataclasses.replace(one, flow_oracle=True)),
    ]:
        models.save_policy(models.RecurrentConvController(config), tmp_path / name)
    (tmp_path / "unreadable").mkdir()
    (tmp_path / "unreadable" / pretrained.CONFIG_FILE).write_text("{not json")

    assert policies_for_task("move") == ["move", "keep"]  # the task's own first; no experiment
    assert policies_for_task("keep") == ["keep", "move"]
    assert policies_for_task("move", experiments=True) == ["move", "keep", "a_move_experiment"]
    assert policies_for_task("two_objects", experiments=True) == ["two_objects"]
    assert "a_flow_oracle" in available_policies() and "unreadable" in available_policies()
