"""Steering without weights: the goal a policy sees moved so that it keeps to the line and holds still.

Four settings of the controller's config (SETTINGS; the integral's with its radius and limit), none with
weights, so set without retraining:

- Pursuit (ControllerConfig.pursuit_lead): the policy is shown, instead of its goal, a point `lead` units ahead of
  the sphere's projection on the straight line from where it stood when that goal was set, the goal itself once
  that passes it. A policy trained to go to any goal then keeps to the line. The line is carried in the hidden
  state, so a goal moved in the playground starts a new one from where the sphere is.
- Output smoothing (.output_smoothing): each emitter's output is a share of its last one plus the rest of the
  network's, which damps the step-to-step jitter of a held sphere's jets.
- Goal damping (.goal_damping): the goal is moved back by the sphere's velocity times a time, so that the policy
  steers as if the sphere were where it is heading. The policy as trained sways about its goal with a period of
  100 steps or more and drifts across its line in a wind; this damps both. The goal so moved changes with the
  velocity, so the pursued line restarts at every step: the pursuit becomes a point `lead` units towards it.
- Goal integral (.goal_integral): the goal is moved as well by the integral of the sphere's error, grown while the
  sphere is near its goal, which steers out the lasting offset that the damping would leave (the policy's own,
  or an unseen wind's). It starts again from 0 when the goal moves.

The shipped move is move_still1000d_errmaps pursuing 8 units ahead, smoothed at 0.5, damped by 45 time units and
integrating at 0.003 (`move_pid`: path excess 15.7% -> 4.7%, with wind 24.5% -> 5.9%, on the evaluation's
episodes; models/EXPERIMENTS.md, "Damping the goal" and "The gate widened"):

    fluid-streams pursuit --policy move_still1000d_errmaps --pursuit-lead 8 --output-smoothing 0.5 \
        --goal-damping 45 --goal-integral 0.003 --export move_pid
    fluid-streams eval --task move --policy move_still1000d_errmaps --pursuit-lead 6 --output-smoothing 0.5 \
        --goal-damping 30 --long-steps 0   # other settings (move_damped, shipped before), without saving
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
    goal_damping: float = 0.0,
    goal_integral: float = 0.0,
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
