"""Where a user may put a goal: the region the policies are trained on, checked for commands, clamped for drags."""

from __future__ import annotations

import numpy as np

from models import tasks

GOAL_LOW = np.array(tasks.GOAL_LOW)
GOAL_HIGH = np.array(tasks.GOAL_HIGH)
# The paper's two-object task: push sphere 1 out on the left, sphere 2 out on the right.
TWO_OBJECT_GOALS = np.array(tasks.TWO_GOALS)


def validate_goals(goals, num_spheres: int) -> np.ndarray:
    """[K, 3] float array inside the goal region, or ValueError saying what is wrong."""
    array = np.asarray(goals, dtype=np.float64)
    if array.shape != (num_spheres, 3):
        raise ValueError(f"goals must be {num_spheres} point(s) [x, y, z], got shape {list(array.shape)}")
    if not np.isfinite(array).all():
        raise ValueError("goals must be finite numbers (got NaN or infinity)")
    outside = (array < GOAL_LOW) | (array > GOAL_HIGH)
    if outside.any():
        raise ValueError(
            f"goals must lie in x, y in [{GOAL_LOW[0]:g}, {GOAL_HIGH[0]:g}] and z in "
            f"[{GOAL_LOW[2]:g}, {GOAL_HIGH[2]:g}], got {array.tolist()}"
        )
    return array


def clamp_goal(goal) -> np.ndarray:
    """The nearest point of the goal region (for dragged gizmos); NaN maps to the region's centre."""
    array = np.nan_to_num(np.asarray(goal, dtype=np.float64), nan=50.0)
    return np.clip(array, GOAL_LOW, GOAL_HIGH)
