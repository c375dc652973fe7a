"""Emitter reach: a policy whose outputs fade to zero away from every sphere (ControllerConfig.emitter_reach).

The move shipped when the gate was added spent 70% of its fluid on tiles more than 30 units from its sphere
(models.metrics.volume_share_by_tile_distance). Multiplying its outputs by models.features.reach_gate (1 near a
sphere, a linear ramp down to 0 farther out) cuts that spending without retraining: the gate has no weights, it
is part of the controller's config, and a fine-tune may switch it on (`fluid-streams train --emitter-reach`).

    fluid-streams reach --policy move --emitter-reach 25 --emitter-reach-ramp 50 --export move_gated
    fluid-streams eval --task energy --policy move --emitter-reach 25 --emitter-reach-ramp 50   # without saving
"""

from __future__ import annotations

import dataclasses

import tyro

from models import pretrained
from models.controller import RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.symmetry import SymmetrisedPolicy


def with_emitter_reach(
    policy: RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy,
    reach: float | None = None,
    ramp: float | None = None,
    lift: float | None = None,
    lift_ramp: float | None = None,
) -> RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy:
    """The policy, same weights, with its outputs gated at `reach` / `ramp` (ControllerConfig.emitter_reach,
    .emitter_reach_ramp; reach 0 removes the gate) and the gate lifted beyond `lift` / `lift_ramp` of the goal
    (.emitter_reach_lift, .emitter_reach_lift_ramp; lift 0: never); None keeps the policy's own; an ensemble's
    every member. Changes `policy` in place."""
    if isinstance(policy, EnsemblePolicy):
        for member in policy.members:
            with_emitter_reach(member, reach, ramp, lift, lift_ramp)
        return policy
    inner = policy.policy if isinstance(policy, SymmetrisedPolicy) else policy
    fields = dict(
        emitter_reach=reach, emitter_reach_ramp=ramp, emitter_reach_lift=lift, emitter_reach_lift_ramp=lift_ramp
    )
    changes = {k: v for k, v in fields.items() if v is not None}
    inner.config = dataclasses.replace(inner.config, **changes)  # validated by ControllerConfig
    return policy


def main(
    policy: str,
    emitter_reach: float,
    export: str,
    emitter_reach_ramp: float | None = None,
    emitter_reach_lift: float | None = None,
    emitter_reach_lift_ramp: float | None = None,
) -> None:
    """Save `policy` with its outputs gated at `emitter_reach` as models/pretrained/<export>/ (the same weights).

    Args:
        policy: pretrained policy name or directory.
        emitter_reach: distance from the nearest sphere (domain units) at which the gate is at one half; 0: no gate.
        export: name of the new pretrained policy.
        emitter_reach_ramp: width of the gate's linear ramp (domain units); None: the policy's own.
        emitter_reach_lift: lift the gate while a sphere is farther than this from its goal (domain units); 0:
            never; None: the policy's own.
        emitter_reach_lift_ramp: width of the lift's linear ramp (domain units); None: the policy's own.
    """
    target = pretrained.PRETRAINED_DIR / export
    if target.exists():
        raise ValueError(f"{target} exists already; choose another --export name")
    gated = with_emitter_reach(
        pretrained.load_controller(policy),
        emitter_reach,
        emitter_reach_ramp,
        emitter_reach_lift,
        emitter_reach_lift_ramp,
    )
    training = {**gated.training_info, "emitter_reach_set_on": policy}
    pretrained.save_policy(gated, target, training)
    c = gated.config
    lifted = f", lifted beyond {c.emitter_reach_lift} of the goal" if c.emitter_reach_lift > 0 else ""
    print(f"saved {export}: {policy} with emitter reach {c.emitter_reach}, ramp {c.emitter_reach_ramp}{lifted}")


if __name__ == "__main__":
    tyro.cli(main)
