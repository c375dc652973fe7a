"""The policies the playground can run: the controller API it relies on, and shipped policies loaded by name.

A request names a policy; only names listed under models/pretrained/ are loaded, never a path.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import torch

from models import tasks

TASKS = ("keep", "move", "two_objects")
SPHERES_PER_TASK = {task: tasks.get_task(task).eval.num_spheres for task in TASKS}
DEFAULT_POLICY = {task: tasks.get_task(task).policy for task in TASKS}  # the policy each task preset names
# The policies the README's results are of (each task preset's, energy among them); every other one under
# models/pretrained/ is an experiment of models/EXPERIMENTS.md.
SHIPPED_POLICIES = tuple(sorted({preset.policy for preset in tasks.TASKS.values()}))


class Policy(Protocol):
    """The controller API of models/ (see models.RecurrentConvController)."""

    def initial_hidden(self, batch_size: int) -> torch.Tensor: ...

    def __call__(self, positions, velocities, goals, hidden) -> tuple[torch.Tensor, torch.Tensor]: ...


PolicyLoader = Callable[[str], Policy]


class PolicyNotFoundError(ValueError):
    """The requested pretrained policy is not shipped (yet)."""


def available_policies() -> list[str]:
    """Names of the pretrained policies under models/pretrained/."""
    from models import pretrained

    return pretrained.available()


def why_it_cannot_drive(name: str, task: str, spheres: int | None, sees_flow: bool) -> str | None:
    """Why policy `name`, controlling `spheres` spheres (None: unknown) and maybe seeing the fluid, cannot drive
    `task` in the playground, or None if it can: the one rule for the policy list and for a switch of policy."""
    if sees_flow:
        return (
            f"policy '{name}' sees the fluid (flow_oracle, a diagnostic of models/EXPERIMENTS.md); the "
            "playground runs only policies that see the spheres' state"
        )
    if spheres is not None and spheres != SPHERES_PER_TASK[task]:
        return f"policy '{name}' controls {spheres} sphere(s) but task '{task}' has {SPHERES_PER_TASK[task]}"
    return None


def policies_for_task(task: str, experiments: bool = False) -> list[str]:
    """The policies the playground can run on `task`: those that control its number of spheres and see only the
    spheres' state. The shipped ones, the task's own first, or with `experiments` every one under
    models/pretrained/, the shipped ones first.

    A policy whose config cannot be read is left out here; choosing it by name gives the loader's error.
    """
    from models import pretrained

    fitting = []
    for name in available_policies():
        try:
            facts = pretrained.policy_facts(pretrained.PRETRAINED_DIR / name)
        except ValueError:
            continue
        if why_it_cannot_drive(name, task, facts.num_spheres, facts.sees_flow) is None:
            fitting.append(name)
    shipped = sorted((name for name in fitting if name in SHIPPED_POLICIES), key=lambda n: n != DEFAULT_POLICY[task])
    return shipped + [name for name in fitting if name not in SHIPPED_POLICIES] if experiments else shipped


def load_pretrained_policy(name: str, device: str = "cpu") -> Policy:
    """A shipped policy by name only (never a path from a request); a clear error when it is missing."""
    import models
    from models import pretrained

    names = pretrained.available()
    if name not in names:
        raise PolicyNotFoundError(
            f"no pretrained policy '{name}' in {pretrained.PRETRAINED_DIR} (available: {names or 'none'}); "
            f"train one with `fluid-streams train --task {name}` or pick an available one"
        )
    return models.load_pretrained(name, device=device)
