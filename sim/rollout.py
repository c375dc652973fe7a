"""Rollouts: many steps of a World under a controller, kept apart from the physics.

``rollout`` runs a controller in the loop and returns the final state and the trajectory. With
``recompute=True`` each step is wrapped in activation checkpointing: backpropagation then keeps only each step's
input state (about 0.55 MB at 32^3 instead of about 6 MB of intermediate tensors) and recomputes the step's
interior during the backward pass, for roughly one extra forward step per step of the window.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.utils.checkpoint import checkpoint

from sim.state import SimState
from sim.world import World

# controller(state) -> emitter outputs [B, G, G] in [0, 1]
Controller = Callable[[SimState], torch.Tensor]


def advance(world: World, state: SimState, outputs: torch.Tensor, recompute: bool = False) -> SimState:
    """``world.step``, optionally recomputed in the backward pass instead of storing its intermediates."""
    if recompute and torch.is_grad_enabled():
        return checkpoint(world.step, state, outputs, use_reentrant=False)
    return world.step(state, outputs)


def rollout(
    world: World, state: SimState, controller: Controller, steps: int, recompute: bool = False
) -> tuple[SimState, torch.Tensor]:
    """Run ``steps`` steps; returns the final state and the sphere positions [B, steps, K, 3] after each step."""
    positions = []
    for _ in range(steps):
        state = advance(world, state, controller(state), recompute)
        positions.append(state.positions)
    return state, torch.stack(positions, dim=1)
