"""Shipped policies by name: every task's default is shipped, and a missing one gets an error that says what to do."""

import pytest

from app.policies import (
    DEFAULT_POLICY,
    SPHERES_PER_TASK,
    PolicyNotFoundError,
    available_policies,
    load_pretrained_policy,
)


def test_every_task_default_is_shipped_and_drives_that_task():
    for task, name in DEFAULT_POLICY.items():
        assert name in available_policies()
        assert load_pretrained_policy(name).config.num_spheres == SPHERES_PER_TASK[task]


def test_a_missing_policy_or_a_path_is_refused_by_name():
    with pytest.raises(PolicyNotFoundError, match="no pretrained policy 'no_such_policy'.*fluid-streams train"):
        load_pretrained_policy("no_such_policy")
    with pytest.raises(PolicyNotFoundError, match="no pretrained policy"):
        load_pretrained_policy("models/pretrained/move")  # a path from a request is never loaded
