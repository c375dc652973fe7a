"""What readers of the shared world get: immutable numpy copies of one instant, and of the last steps."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """One consistent instant of the shared world, as numpy copies (K spheres, G x G emitters)."""

    step: int  # steps since the last reset
    task: str
    policy: str
    positions: np.ndarray  # [K, 3] sphere centres [units]
    velocities: np.ndarray  # [K, 3] [units / time]
    goals: np.ndarray  # [K, 3] [units]
    wind: np.ndarray  # [2] side wind (x, y) [units / time]
    outputs: np.ndarray  # [G, G] emitter outputs applied in the last step, in [0, 1]
    paused: bool
    target_steps_per_second: float
    steps_per_second: float  # measured over the last ~2 s of wall time (0 while paused)
    ms_per_step: float  # mean compute time of policy + sim step over the last steps [ms]
    error: str | None  # why the world stopped itself (e.g. the sim rejected an output), else None
    generation: int  # bumped by reset / task / policy changes, so views know to rebuild
    sim_state: Any = dataclasses.field(repr=False)  # the sim.SimState (fields like smoke, for the slices)

    @property
    def num_spheres(self) -> int:
        return self.positions.shape[0]

    @property
    def distances(self) -> np.ndarray:
        """[K] distance of each sphere to its goal [units]."""
        return np.linalg.norm(self.positions - self.goals, axis=-1)


@dataclasses.dataclass(frozen=True)
class History:
    """The last steps (T of them, `world_runner.HISTORY_STEPS` at most): for trails and plots."""

    steps: np.ndarray  # [T] step numbers
    positions: np.ndarray  # [T, K, 3]
    distances: np.ndarray  # [T, K] distance to goal [units]
    mean_output: np.ndarray  # [T] mean emitter output
    max_output: np.ndarray  # [T] max emitter output
