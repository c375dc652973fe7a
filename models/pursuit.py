"""Pure pursuit: a policy that follows the straight line to its goal (ControllerConfig.pursuit_lead).

The move as trained (move_still1000d_errmaps) takes paths curved on the way in and while closing in
(models/EXPERIMENTS.md), though the simulator allows far straighter ones (`fluid-streams open-loop --objective
excess`). With a pursuit lead the policy is not shown its goal but a point that runs ahead of the sphere along
the line from where the sphere stood when that goal was set: the sphere's projection on the line plus `lead`
units, the goal itself once that passes it. The policy, trained to go to any goal, then keeps to the line. The
line's start and goal are carried in the hidden state, per sphere, so a goal moved in the playground starts a
new line from where the sphere is.

With output smoothing, each emitter's output is a share of its last one plus the rest of the network's (an
exponential filter of about 1 / (1 - share) steps), which damps the step-to-step jitter of a held sphere's jets.

Neither has weights: both are part of the controller's config, set without retraining. The shipped move is
move_still1000d_errmaps so set (its path excess 15.7% -> 9.2%, with wind 24.5% -> 11.0%):

    fluid-streams pursuit --policy move_still1000d_errmaps --pursuit-lead 6 --output-smoothing 0.5 \
        --export move_pursuit6
    fluid-streams eval --task move --policy move_still1000d_errmaps --pursuit-lead 5 --output-smoothing 0.5 \
        --long-steps 0   # another lead, without saving
"""

from __future__ import annotations

import dataclasses

import tyro

from models import pretrained
from models.controller import RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.symmetry import SymmetrisedPolicy

# The controller's fields that steer it along the way to its goal, none with weights (ControllerConfig).
SETTINGS = (
    "pursuit_lead",
    "output_smoothing",
    "goal_damping",
    "goal_integral",
    "goal_integral_radius",
    "goal_integral_limit",
)


def with_pursuit(
    policy: RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy, **settings: float | None
) -> RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy:
    """The policy, same weights, with the SETTINGS given (ControllerConfig's fields of those names; None keeps
    the policy's own), on an ensemble's every member. Changes `policy` in place."""
    unknown = set(settings) - set(SETTINGS)
    if unknown:
        raise ValueError(f"with_pursuit: no such setting {sorted(unknown)}; the settings are {list(SETTINGS)}")
    if isinstance(policy, EnsemblePolicy):
        for member in policy.members:
            with_pursuit(member, **settings)
        return policy
    inner = policy.policy if isinstance(policy, SymmetrisedPolicy) else policy
    changes = {k: v for k, v in settings.items() if v is not None}
    inner.config = dataclasses.replace(inner.config, **changes)  # validated by ControllerConfig
    return policy


def main(
    policy: str,
    export: str,
    pursuit_lead: float = 6.0,
    output_smoothing: float = 0.5,
    goal_damping: float = 30.0,
    goal_integral: float = 0.003,
    goal_integral_radius: float = 8.0,
    goal_integral_limit: float = 10.0,
) -> None:
    """Save `policy` pursuing its goals as models/pretrained/<export>/ (the same weights).

    Args:
        policy: pretrained policy name or directory.
        export: name of the new pretrained policy.
        pursuit_lead: how far ahead of the sphere, along the line to its goal, the goal it sees runs (domain
            units); 0: the goal itself.
        output_smoothing: the share of each emitter's last output in its next, in [0, 1); 0: none.
        goal_damping: the goal the policy sees is moved back by the sphere's velocity times this (time units),
            so that it steers from where the sphere is heading; 0: none.
        goal_integral: the share of the sphere's error to its goal added at each step to the integral that
            moves the goal it sees, in [0, 1); 0: none.
        goal_integral_radius: the integral grows only while the sphere is this near its goal (domain units).
        goal_integral_limit: the integral's length is kept below this (domain units).
    """
    settings = {name: value for name, value in locals().items() if name in SETTINGS}
    net = with_pursuit(pretrained.load_controller(policy), **settings)
    info = {**getattr(net, "training_info", {}), "pursuit_from": policy}
    pretrained.save_policy(net, pretrained.PRETRAINED_DIR / export, info)
    print(f"saved models/pretrained/{export} (" + ", ".join(f"{k} {v:g}" for k, v in settings.items()) + ")")


if __name__ == "__main__":
    tyro.cli(main)
