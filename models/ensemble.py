"""Output ensembles: several trained policies drive the same emitters, and their outputs are averaged.

Each member keeps its own hidden state and sees the same spheres, so the ensemble costs the members' run time
together. Unlike a weight average (models.average), the members need not share a config or an ancestor, only
the number of spheres, the emitter grid and the size of the hidden state (their hidden states travel as one
tensor, stacked along the batch). Two keep policies that fail on different episodes (metrics.json,
`failed_episodes`) can hold more spheres together than either alone (models/EXPERIMENTS.md).

    fluid-streams ensemble --policies keep_bptt240_more keep_errmaps --export keep_pair

A saved ensemble is a directory with one sub-directory per member, each a policy as models.pretrained saves it.
"""

from __future__ import annotations

import torch
import tyro
from torch import nn


class EnsemblePolicy(nn.Module):
    """policy(positions, velocities, goals, h) -> (mean of the members' outputs, h), one control step."""

    def __init__(self, members: list[nn.Module]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two policies, got {len(members)}")
        first = members[0].config
        for i, member in enumerate(members[1:], start=1):
            c = member.config
            same = (c.num_spheres, c.scales.grid, c.state_channels) == (
                first.num_spheres,
                first.scales.grid,
                first.state_channels,
            )
            if not same:
                raise ValueError(
                    f"member {i} controls {c.num_spheres} sphere(s) on a {c.scales.grid}x{c.scales.grid} grid with "
                    f"{c.state_channels} hidden channels; member 0: {first.num_spheres}, {first.scales.grid}, "
                    f"{first.state_channels}; ensemble members must agree on these"
                )
        self.members = nn.ModuleList(members)
        # Hidden-state rows per episode for each member: 1, or its symmetry count for a SymmetrisedPolicy.
        self.rows_per_episode = [member.initial_hidden(1).shape[0] for member in members]

    @property
    def config(self):
        """The first member's ControllerConfig (the members agree on what the callers read of it)."""
        return self.members[0].config

    def initial_hidden(self, batch_size: int, device=None, dtype=None) -> torch.Tensor:
        """The members' initial hidden states, stacked: [sum_m rows_m * batch_size, M_h, G, G]."""
        return torch.cat([m.initial_hidden(batch_size, device=device, dtype=dtype) for m in self.members])

    def forward(self, positions, velocities, goals, h):
        """positions, velocities, goals: [B, K, 3]; h as initial_hidden(B) -> outputs [B, G, G], h."""
        batch = positions.shape[0]
        parts = h.split([rows * batch for rows in self.rows_per_episode])
        steps = [member(positions, velocities, goals, part) for member, part in zip(self.members, parts)]
        outputs = torch.stack([u for u, _ in steps]).mean(dim=0)
        return outputs, torch.cat([h_m for _, h_m in steps])


def main(policies: list[str], export: str) -> None:
    """Save the output ensemble of `policies` as models/pretrained/<export>/.

    Args:
        policies: two or more pretrained policy names or directories (none an ensemble itself).
        export: name of the new pretrained policy.
    """
    from models import pretrained  # here, not at the top: models.pretrained imports this module

    target = pretrained.PRETRAINED_DIR / export
    if target.exists():
        raise ValueError(f"{target} exists already; choose another --export name")
    members = [pretrained.load_pretrained(name) for name in policies]
    for name, member in zip(policies, members):
        if isinstance(member, EnsemblePolicy):
            raise ValueError(f"policy '{name}' is an ensemble already; name its members instead")
    ensemble = EnsemblePolicy(members)
    ensemble.training_info = {"ensemble_of": list(policies)}
    pretrained.save_policy(ensemble, target, ensemble.training_info)
    print(f"saved {export}: the outputs of {', '.join(policies)} averaged")


if __name__ == "__main__":
    tyro.cli(main)
