"""The goal region: commands outside it are refused with a message, dragged gizmos are clamped into it."""

import numpy as np
import pytest

from app.goals import GOAL_HIGH, GOAL_LOW, clamp_goal, validate_goals


def test_clamp_goal_keeps_dragged_goals_in_the_region():
    assert np.allclose(clamp_goal([0, 200, 5]), [15, 85, 15])
    assert np.allclose(clamp_goal([40, 50, 30]), [40, 50, 30])
    assert np.isfinite(clamp_goal([np.nan, 50, 30])).all()


def test_validate_goals_passes_goals_in_the_region_and_names_what_is_wrong_otherwise():
    corners = np.stack([GOAL_LOW, GOAL_HIGH])
    assert np.array_equal(validate_goals(corners.tolist(), 2), corners)
    for goals, message in (
        ([[50, 50, 30]], "2 point"),
        ([[50, 50, 30], [50, 50, float("nan")]], "finite"),
        ([[50, 50, 30], [50, 50, 51]], "z in"),
        ([[14, 50, 30], [50, 50, 30]], "x, y in"),
    ):
        with pytest.raises(ValueError, match=message):
            validate_goals(goals, 2)
