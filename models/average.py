"""Weight averaging: one policy whose weights are the mean of several fine-tunes of a common ancestor.

Fine-tunes that start from the same policy stay in one basin of the loss, and the mean of their weights often
does better than any one of them (Wortsman et al., "Model soups", 2022; Izmailov et al., "Averaging weights leads
to wider optima", 2018, SWA): where each run's last iterations wander around a good region at random, the mean
lands nearer its middle. Unlike symmetrisation (models.symmetry) this costs nothing at run time: the result is
one controller of the same size.

    fluid-streams average --policies keep_symtrain_more keep_symtrain_seed1 --export keep_soup

The policies must share their controller config and, if averaged over symmetries, the same symmetries.
"""

from __future__ import annotations

import torch
import tyro

from models import pretrained
from models.controller import RecurrentConvController
from models.symmetry import SymmetrisedPolicy


def _controller(policy) -> RecurrentConvController:
    return policy.policy if isinstance(policy, SymmetrisedPolicy) else policy


def _symmetries(policy) -> list | None:
    return policy.symmetries if isinstance(policy, SymmetrisedPolicy) else None


def average_policies(policies: list, names: list[str] | None = None):
    """The policy whose every weight is the mean of `policies`' (same config and symmetries; ValueError if not).

    names: what to call the policies in error messages (default: their positions).
    """
    names = names or [f"policy {i}" for i in range(len(policies))]
    if len(policies) < 2:
        raise ValueError(f"averaging needs at least two policies, got {len(policies)}")
    first = policies[0]
    for name, policy in zip(names[1:], policies[1:]):
        if _controller(policy).config != _controller(first).config:
            raise ValueError(f"{name} has another controller config than {names[0]}; only like policies average")
        if _symmetries(policy) != _symmetries(first):
            raise ValueError(f"{name} is averaged over other symmetries than {names[0]}")
    states = [_controller(p).state_dict() for p in policies]
    mean = {key: torch.stack([s[key].to(torch.float64) for s in states]).mean(dim=0) for key in states[0]}
    averaged = RecurrentConvController(_controller(first).config)
    averaged.load_state_dict({key: value.to(states[0][key].dtype) for key, value in mean.items()})
    averaged = averaged.to(next(_controller(first).parameters()).device).eval()
    symmetries = _symmetries(first)
    return averaged if symmetries is None else SymmetrisedPolicy(averaged, symmetries)


def main(policies: list[str], export: str) -> None:
    """Save the weight average of `policies` as models/pretrained/<export>/.

    Args:
        policies: two or more pretrained policy names or directories, fine-tunes of a common ancestor.
        export: name of the new pretrained policy.
    """
    target = pretrained.PRETRAINED_DIR / export
    if target.exists():
        raise ValueError(f"{target} exists already; choose another --export name")
    loaded = [pretrained.load_controller(name) for name in policies]
    averaged = average_policies(loaded, policies)
    sims = [p.training_info.get("sim") for p in loaded]
    if any(s != sims[0] for s in sims):
        raise ValueError("the policies were trained in different simulators; their weights do not average")
    training = {
        "averaged_from": list(policies),
        "trainings": [{k: v for k, v in p.training_info.items() if k != "sim"} for p in loaded],
        "sim": sims[0],
    }
    pretrained.save_policy(averaged, target, training)
    print(f"saved {export}: the weight average of {', '.join(policies)}")


if __name__ == "__main__":
    tyro.cli(main)
