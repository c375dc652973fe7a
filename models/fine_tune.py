"""Fine-tuning: what a run started from a pretrained policy (--init-from) carries over, and the ensemble a run
trains a member of (--alongside) and exports."""

from __future__ import annotations

import dataclasses
import pathlib

import torch

from models import pretrained
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.pursuit import SETTINGS as PURSUIT_SETTINGS
from models.symmetry import SymmetrisedPolicy

# Feature scales a fine-tune may change from its --init-from policy: the maps keep their meaning and shape,
# only their size changes (a larger velocity_horizon amplifies the velocity maps, say).
OBSERVATION_GAINS = (
    "length_scale",
    "speed_scale",
    "velocity_horizon",
    "error_scale",
    "error_speed_scale",
    "error_average_scale",
    "velocity_change_scale",
)
# Controller fields no weight depends on, which a fine-tune may change as well.
WEIGHTLESS_FIELDS = (
    "dropout",
    "emitter_reach",
    "emitter_reach_ramp",
    "emitter_reach_lift",
    "emitter_reach_lift_ramp",
    *PURSUIT_SETTINGS,
)


def with_changeable_fields(source: ControllerConfig, target: ControllerConfig) -> ControllerConfig:
    """source's config with target's OBSERVATION_GAINS and WEIGHTLESS_FIELDS: equal to target when the weights
    carry over."""
    gains = {name: getattr(target.scales, name) for name in OBSERVATION_GAINS}
    weightless = {name: getattr(target, name) for name in WEIGHTLESS_FIELDS}
    return dataclasses.replace(source, scales=dataclasses.replace(source.scales, **gains), **weightless)


def ensemble_alongside(name: str, trained: torch.nn.Module, device) -> EnsemblePolicy:
    """The ensemble of the frozen pretrained policy (or an ensemble's members) `name` and the trained policy, last,
    with an equal share: 1 / (n + 1) beside n members, which split the rest as their own weights say."""
    partner = pretrained.load_pretrained(name, device=device)
    partner.requires_grad_(False)  # stays in eval mode too: no dropout in the frozen members
    members = list(partner.members) if isinstance(partner, EnsemblePolicy) else [partner]
    weights = None
    if isinstance(partner, EnsemblePolicy) and partner.weights is not None:
        weights = [w * len(members) for w in partner.weights] + [1.0]
    try:
        ensemble = EnsemblePolicy([*members, trained], weights=weights)
    except ValueError as err:
        raise ValueError(f"--alongside {name}: {err}") from err
    ensemble.partner_names = partner.training_info.get("ensemble_of") or [name]
    return ensemble


def export_policy(shipped: torch.nn.Module, directory: pathlib.Path, training: dict) -> None:
    """Save the trained policy with `training` as its record; trained alongside others, the whole ensemble."""
    if not isinstance(shipped, EnsemblePolicy):
        pretrained.save_policy(shipped, directory, training)
        return
    trained = shipped.members[-1]
    trained.training_info = training
    member = f"{directory.name}/member_{len(shipped.members) - 1}"
    names = [*shipped.partner_names, f"a policy trained alongside them ({member})"]
    pretrained.save_policy(shipped, directory, {"ensemble_of": names, "sim": training["sim"]})


def start_from(policy: RecurrentConvController, init_from: str, controller: ControllerConfig) -> None:
    """Give `policy` (config `controller`) the weights of the pretrained policy `init_from`, a symmetrised one's
    shared weights: its config may differ only in the OBSERVATION_GAINS and WEIGHTLESS_FIELDS, a greater depth, more
    feature channels in groups of the same size, and memories switched on (RecurrentConvController.take_over starts
    those from the source's outputs)."""
    source = pretrained.load_controller(init_from)
    if isinstance(source, SymmetrisedPolicy):  # fine-tune the weights its averaged copies share
        source = source.policy
    widened = controller.feature_channels > source.config.feature_channels
    grown = dataclasses.replace(
        source.config,
        depth=max(source.config.depth, controller.depth),
        feature_channels=controller.feature_channels if widened else source.config.feature_channels,
        norm_groups=controller.norm_groups if widened else source.config.norm_groups,
        error_maps=source.config.error_maps or controller.error_maps,
        output_traces=source.config.output_traces or controller.output_traces,
        error_averages=source.config.error_averages or controller.error_averages,
        velocity_changes=source.config.velocity_changes or controller.velocity_changes,
        flow_oracle=source.config.flow_oracle or controller.flow_oracle,
    )
    if with_changeable_fields(grown, controller) != controller:
        changeable = ", ".join(OBSERVATION_GAINS + WEIGHTLESS_FIELDS)
        raise ValueError(
            f"--init-from {init_from}: its controller config {source.config} differs from "
            f"this run's {controller} (only {changeable} may differ, depth and feature_channels may grow, the "
            "latter with norm_groups keeping the group size, and the error maps, output traces, error averages, "
            "velocity changes and flow oracle may be switched on)"
        )
    policy.take_over(source)
