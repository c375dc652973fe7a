"""The dynamic state of a batch of episodes."""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass(frozen=True)
class SimState:
    """One instant of B episodes with K spheres each at resolution N. Immutable: ``step`` returns a new one.

    Attributes:
        positions: [B, K, 3] sphere centres [units]; z is up, the table is z = 0.
        velocities: [B, K, 3] sphere velocities [units / time].
        velocity_x: [B, N+1, N, N] fluid velocity on the x faces [units / time].
        velocity_y: [B, N, N+1, N] fluid velocity on the y faces [units / time].
        velocity_z: [B, N, N, N+1] fluid velocity on the z faces; index 0 is the floor [units / time].
        pressure: [B, N, N, N] pressure impulse dt * p / rho_fluid of the last projection [units^2 / time].
        smoke: [B, N, N, N] passive marker concentration in [0, 1] (zeros when smoke is off).
        wind: [B, 2] horizontal side wind (x, y) [units / time], constant through an episode.
        emitter_outputs: [B, G, G] the outputs applied in the last step, in [0, 1].
        step: number of steps taken since reset.
    """

    positions: torch.Tensor
    velocities: torch.Tensor
    velocity_x: torch.Tensor
    velocity_y: torch.Tensor
    velocity_z: torch.Tensor
    pressure: torch.Tensor
    smoke: torch.Tensor
    wind: torch.Tensor
    emitter_outputs: torch.Tensor
    step: int = 0

    @property
    def velocity(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The three staggered fluid velocity components."""
        return self.velocity_x, self.velocity_y, self.velocity_z

    def detach(self) -> SimState:
        """The same state cut from the autograd graph (the start of a truncated-BPTT window)."""
        return dataclasses.replace(
            self,
            **{
                f.name: getattr(self, f.name).detach()
                for f in dataclasses.fields(self)
                if isinstance(getattr(self, f.name), torch.Tensor)
            },
        )
