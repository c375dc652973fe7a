"""Output ensembles: several trained policies drive the same emitters, and their outputs are averaged.

Each member keeps its own hidden state and sees the same spheres, so the ensemble costs the members' run time
together. Unlike a weight average (models.average), the members need not share a config or an ancestor, only
the number of spheres and the emitter grid: their hidden states, of any size, travel as one tensor, each
episode's rows of every member stacked along the channels. Two keep policies that fail on different episodes
(metrics.json, `failed_episodes`) can hold more spheres together than either alone (models/EXPERIMENTS.md).

    fluid-streams ensemble --policies keep_bptt240_more keep_errmaps --export keep_pair

A member with output traces (models.controller) records in them the outputs it asks for, yet the emitters get
the members' mean, so its memory of the flow is wrong in an ensemble; with `--shared-traces` every member's traces
follow the mean instead (on keep it changed little: models/EXPERIMENTS.md, "keep_traces further").

`--weights` gives each member its share of the outputs (normalised to sum to 1; by default equal shares), so a
member weighs half beside three others without being listed three times, and without three times its run time
(two_objects_bag3w in models/EXPERIMENTS.md):

    fluid-streams ensemble --policies keep_bptt240_more models/pretrained/keep/member_1 --weights 2 3 --export keep_w23

A saved ensemble is a directory with one sub-directory per member, each a policy as models.pretrained saves it.
"""

from __future__ import annotations

import math

import torch
import tyro
from torch import nn


class EnsemblePolicy(nn.Module):
    """policy(positions, velocities, goals, h) -> (mean of the members' outputs, weighted if so, h), one step.

    shared_traces: every member's output traces follow the mean the emitters get, not its own outputs.
    weights: one per member, > 0, the members' shares of the mean once divided by their sum; None or all equal:
        the plain mean (the `weights` attribute is then None).
    """

    def __init__(self, members: list[nn.Module], shared_traces: bool = False, weights: list[float] | None = None):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two policies, got {len(members)}")
        self.weights = normalised_weights(weights, len(members))
        first = members[0].config
        for i, member in enumerate(members[1:], start=1):
            c = member.config
            if (c.num_spheres, c.scales.grid) != (first.num_spheres, first.scales.grid):
                raise ValueError(
                    f"member {i} controls {c.num_spheres} sphere(s) on a {c.scales.grid}x{c.scales.grid} grid; "
                    f"member 0: {first.num_spheres}, {first.scales.grid}; ensemble members must agree on these"
                )
        self.members = nn.ModuleList(members)
        self.shared_traces = shared_traces

    @property
    def state_shapes(self) -> list[tuple[int, int]]:
        """Each member's hidden state per episode: rows (1, or the symmetry count of a SymmetrisedPolicy) x
        channels, as its config says now (models.pursuit may change a member's channels in place)."""
        return [(len(getattr(m, "symmetries", ())) or 1, m.config.state_channels) for m in self.members]

    @property
    def config(self):
        """The first member's ControllerConfig: the members agree on its spheres and grid, not on the rest."""
        return self.members[0].config

    def initial_hidden(self, batch_size: int, device=None, dtype=None) -> torch.Tensor:
        """The members' initial hidden states: [batch_size, sum_m rows_m * channels_m, G, G]."""
        return self._joined([m.initial_hidden(batch_size, device=device, dtype=dtype) for m in self.members])

    @property
    def sees_flow(self) -> bool:
        """Whether some member sees the fluid (models.flow_oracle); the others ignore `flow`."""
        return any(member.sees_flow for member in self.members)

    def forward(self, positions, velocities, goals, h, flow=None):
        """positions, velocities, goals: [B, K, 3]; h as initial_hidden(B); flow: None, or the flow maps for the
        members that see the fluid -> outputs [B, G, G], h."""
        seen = {} if flow is None else {"flow": flow}
        steps = [
            member(positions, velocities, goals, part, **(seen if member.sees_flow else {}))
            for member, part in zip(self.members, self._split(h))
        ]
        outputs = torch.stack([u for u, _ in steps])  # [members, B, G, G]
        if self.weights is None:
            outputs = outputs.mean(dim=0)
        else:
            outputs = torch.tensordot(outputs.new_tensor(self.weights), outputs, dims=1)
        if self.shared_traces:
            steps = [(u, member.shifted_traces(h_m, outputs - u)) for member, (u, h_m) in zip(self.members, steps)]
        return outputs, self._joined([h_m for _, h_m in steps])

    def _joined(self, states: list[torch.Tensor]) -> torch.Tensor:
        """Members' states [rows_m * B, channels_m, G, G] (row r of episode b at r * B + b) -> [B, C, G, G]."""
        per_episode = []
        for state, (rows, channels) in zip(states, self.state_shapes):
            g = state.shape[-1]
            per_episode.append(state.reshape(rows, -1, channels, g, g).transpose(0, 1).flatten(1, 2))
        return torch.cat(per_episode, dim=1)

    def _split(self, h: torch.Tensor) -> list[torch.Tensor]:
        """The inverse of _joined."""
        shapes = self.state_shapes
        if h.dim() != 4 or h.shape[1] != sum(rows * channels for rows, channels in shapes):
            raise ValueError(
                f"hidden state must be [B, {sum(r * c for r, c in shapes)}, G, G] "
                f"(policy.initial_hidden(batch_size)), got {list(h.shape)}"
            )
        parts = h.split([rows * channels for rows, channels in shapes], dim=1)
        batch, g = h.shape[0], h.shape[-1]
        return [
            part.reshape(batch, rows, channels, g, g).transpose(0, 1).reshape(rows * batch, channels, g, g)
            for part, (rows, channels) in zip(parts, shapes)
        ]


def normalised_weights(weights: list[float] | None, members: int) -> tuple[float, ...] | None:
    """`weights` divided by their sum; None for None or equal weights (the plain mean). ValueError if any is not
    a finite number > 0 or their count is not `members`."""
    if weights is None:
        return None
    if not isinstance(weights, (list, tuple)):
        raise ValueError(f"ensemble weights must be a list of numbers, one per member, got {weights!r}")
    if len(weights) != members:
        raise ValueError(f"an ensemble of {members} policies needs {members} weights, got {len(weights)}")
    for w in weights:
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w <= 0:
            raise ValueError(f"ensemble weights must be finite numbers > 0, got {list(weights)!r}")
    if len(set(weights)) == 1:
        return None
    total = math.fsum(weights)
    return tuple(w / total for w in weights)


def shares_text(weights) -> str:
    """An ensemble's normalised weights as printed and tabled: "0.5, 0.167, 0.333"."""
    return ", ".join(f"{w:.3g}" for w in weights)


def main(policies: list[str], export: str, shared_traces: bool = False, weights: list[float] | None = None) -> None:
    """Save the output ensemble of `policies` as models/pretrained/<export>/.

    Args:
        policies: two or more pretrained policy names or directories (none an ensemble itself).
        export: name of the new pretrained policy.
        shared_traces: every member's output traces follow the outputs the emitters get, the members' mean.
        weights: one per policy, > 0: each member's share of the outputs, once divided by their sum; equal
            shares if not given.
    """
    from models import pretrained  # here, not at the top: models.pretrained imports this module

    target = pretrained.PRETRAINED_DIR / export
    if target.exists():
        raise ValueError(f"{target} exists already; choose another --export name")
    members = [pretrained.load_pretrained(name) for name in policies]
    for name, member in zip(policies, members):
        if isinstance(member, EnsemblePolicy):
            raise ValueError(f"policy '{name}' is an ensemble already; name its members instead")
    ensemble = EnsemblePolicy(members, shared_traces, weights)
    ensemble.training_info = {"ensemble_of": list(policies)}
    pretrained.save_policy(ensemble, target, ensemble.training_info)
    shared = ", their output traces following the mean" if shared_traces else ""
    shares = f" with shares {shares_text(ensemble.weights)}" if ensemble.weights else ""
    print(f"saved {export}: the outputs of {', '.join(policies)} averaged{shares}{shared}")


if __name__ == "__main__":
    tyro.cli(main)
