"""The settings of a training run (models.train), saved in every checkpoint, and what a resumed run may change."""

from __future__ import annotations

import dataclasses
from typing import Literal

from models.controller import ControllerConfig
from sim.config import MAX_WIND_FRACTION

# The layers that learn at a scale of their own, and the TrainConfig field that sets it.
LAYER_LR_SCALES = {
    "error_stem": "error_maps_lr_scale",
    "trace_stem": "output_traces_lr_scale",
    "average_stem": "error_averages_lr_scale",
    "change_stem": "velocity_changes_lr_scale",
    "flow_stem": "flow_oracle_lr_scale",
}
# The fields that, when not None, replace those of the task's training scenario (models.tasks.Scenario).
SCENARIO_OVERRIDES = ("high_goal_share", "crossed_share", "head_on_share", "goal_margin", "wind_fraction", "wind_share")
# What a resumed run may change: how long it runs, where and how fast, and how it reports; everything else is the
# checkpoint's. (Another device or a compiled step changes the float rounding, not the run's settings.)
RESUME_OVERRIDES = (
    "stop_at",
    "device",
    "threads",
    "compile_step",
    "compile_policy",
    "run_dir",
    "checkpoint_minutes",
    "resume",
    "export",
    "progress",
)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (saved in every checkpoint)."""

    iterations: int = 2000  # total optimiser steps, the paper's 2000
    batch_size: int = 1  # episodes per process and iteration (a simulator step at 4 costs ~2.3x one at 1 on CPU)
    resolution: int = 32  # simulation grid (for the first iterations - final_iterations)
    final_resolution: int = 32  # grid for the last final_iterations (the paper's 32^3)
    final_iterations: int = 0  # iterations at final_resolution at the end of the run (curriculum)
    min_steps: int = 80  # shortest episode, steps
    max_steps: int = 280  # longest episode, steps (the length is uniform in [min_steps, max_steps])
    backprop_steps: int = 80  # truncated BPTT: gradients flow through the last this many steps
    recompute_physics: bool = False  # keep only each window step's input state, rerun the step in backward
    compile_step: bool = False  # run the simulator step through torch.compile (sim.World(compile_step=True))
    # run the policy through torch.compile too; with compile_step, iterations 2-3x faster (README, Training),
    # after a compile of a minute or two when the run starts
    compile_policy: bool = False
    lr: float = 1e-3  # Adam learning rate (the paper: stable in [1e-4, 1e-3])
    lr_final: float | None = None  # cosine decay to this at the last iteration (of `iterations`); None: constant lr
    # the error maps' convolution learns at this multiple of the learning rate: switched on in a fine-tune, it
    # starts at zero, while the rest need only small changes
    error_maps_lr_scale: float = 1.0
    output_traces_lr_scale: float = 1.0  # the same for the output traces' convolution
    error_averages_lr_scale: float = 1.0  # the same for the error averages' convolution
    velocity_changes_lr_scale: float = 1.0  # the same for the velocity changes' convolution
    flow_oracle_lr_scale: float = 1.0  # the same for the flow oracle's convolution (models.flow_oracle)
    grad_clip: float = 1.0  # max global gradient norm
    beta: float | None = None  # energy weight; None: the task's (0.001, energy 0.02)
    energy_norm: Literal["squared", "absolute"] = "squared"  # beta * sum_k |u_k|^2 (paper), or sum_k |u_k|_1
    smoothness: float = 0.0  # weight gamma of sum_k |u_k - u_{k-1}|^2, the emitters' step-to-step change
    excursion: float = 0.0  # weight epsilon of (1/N) sum_k max(|x_k - g| - excursion_radius, 0)^2
    excursion_radius: float = 3.0  # distance from the goal, units, beyond which the excursion term counts
    stillness: float = 0.0  # weight sigma of (1/N) sum_k max(1 - |x_k - g| / stillness_radius, 0) |v_k|^2
    stillness_radius: float = 10.0  # distance from the goal, units, within which the stillness term counts
    stillness_norm: Literal["squared", "absolute"] = "squared"  # weigh |v_k|^2, or |v_k| (the path length)
    stillness_detach: bool = False  # no gradient through the weight max(1 - |x_k - g| / R, 0): it pushes outward
    straightness: float = 0.0  # weight lambda of the window's detour: sum_k |x_k - x_{k-1}| - |x_N - x_0|
    passing: float = 0.0  # weight P of (1/N) sum_k max(passing_width - s_k, 0)^2, s_k: separation in y, z of a
    # pair of spheres not yet past each other in x (passing_term)
    passing_width: float = 25.0  # the separation across x, units, that a crossing pair is asked for (2 radii + 5)
    ceiling: float = 0.0  # weight C of (1/N) sum_k max(z_k - ceiling_height, 0)^2 per sphere
    ceiling_height: float = 50.0  # height, units, above which the ceiling term counts (the goals' highest: 50)
    flow_energy: float = 0.0  # weight phi of (1/N) sum_k flow_energy_term: the flow the emitters have built
    goal_error: Literal["distance", "side"] = "distance"  # |x - g|^2 (paper), or two objects' shortfall of its side
    distance_norm: Literal["squared", "absolute"] = "squared"  # the goal error squared (paper), or its norm
    # distance_norm "absolute": sqrt(error^2 + d^2) - d, quadratic within about d units of the goal (units)
    distance_smoothing: float = 0.1
    side_margin: float = 5.0  # goal_error "side": a sphere counts as delivered this far past its side line, units
    path_weight: float = 1.0  # w in alpha = w / N, the running error term's weight (the paper's w = 1)
    kick_speed: float = 0.0  # > 0: push each sphere at the window's start, random direction, speed in [0, this]
    start_pool: str | None = None  # models.start_pool file whose states start a share of the episodes
    pool_share: float = 0.5  # share of iterations whose episodes all start from start_pool (window only)
    episodes: str = "train"  # "train": the task's training mix of starts and winds; "eval": its evaluated
    high_goal_share: float | None = None  # share of episodes with goal z in the upper half; None: the task's (0)
    crossed_share: float | None = None  # two objects: share of starts with sphere 1 right of sphere 2; None: ~half
    head_on_share: float | None = None  # two objects: share of starts moved head-on (models.tasks); None: the task's
    goal_margin: float | None = None  # goal box widened by this in x, y and at the top (units); None: the task's
    wind_fraction: float | None = None  # largest wind, a fraction of the max emitter speed (<= 0.2); None: the task's
    wind_share: float | None = None  # share of episodes with wind; None: the task's
    symmetrise: bool = False  # train the policy averaged over the task's symmetries (models.symmetry), as shipped
    seed: int = 0  # seeds the initial weights and every iteration's episodes
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda", "cuda:N"
    threads: int = 1  # torch CPU threads per process (1 measured fastest on the 2-core machine)
    run_dir: str = ""  # checkpoints and logs; "" -> runs/<task>
    checkpoint_minutes: float = 5.0  # wall time between checkpoints (one is also written at the end)
    stop_at: int | None = None  # end this invocation after this iteration, with a checkpoint (resume later)
    resume: bool = False  # continue from run_dir/checkpoint.pt with its config (see RESUME_OVERRIDES)
    init_from: str | None = "task"  # pretrained policy to start from; "task": the task's (energy: move)
    # pretrained policy or ensemble that drives the emitters with this one, frozen, their outputs averaged: this
    # policy is trained as the member that completes it (the export is the whole ensemble); None: alone
    alongside: str | None = None
    export: str | None = None  # also save the policy to models/pretrained/<export>/ at every checkpoint
    progress: bool = True  # tqdm progress bar (rank 0)
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)  # architecture

    def __post_init__(self):
        """Checks every setting that does not depend on the task (models.train checks the rest)."""
        if not self.min_steps <= self.max_steps or self.backprop_steps < 1 or self.backprop_steps > self.min_steps:
            raise ValueError("need 1 <= backprop_steps <= min_steps <= max_steps")
        if self.goal_error not in ("distance", "side"):
            raise ValueError(f"goal_error must be 'distance' or 'side', got '{self.goal_error}'")
        for weight in (
            "side_margin",
            "path_weight",
            "smoothness",
            "straightness",
            "ceiling",
            "flow_energy",
            "kick_speed",
        ):
            if not getattr(self, weight) >= 0:  # `not >=` also refuses NaN
                raise ValueError(f"{weight} must be >= 0, got {getattr(self, weight)}")
        if not self.distance_smoothing > 0:
            raise ValueError(f"distance_smoothing must be > 0, got {self.distance_smoothing}")
        for norm in ("energy_norm", "stillness_norm", "distance_norm"):
            if getattr(self, norm) not in ("squared", "absolute"):
                raise ValueError(f"{norm} must be 'squared' or 'absolute', got '{getattr(self, norm)}'")
        if not (self.excursion >= 0 and self.excursion_radius >= 0):
            raise ValueError(
                f"excursion and excursion_radius must be >= 0, got {self.excursion}, {self.excursion_radius}"
            )
        if not (self.stillness >= 0 and self.stillness_radius > 0):
            raise ValueError(
                f"need stillness >= 0 and stillness_radius > 0, got {self.stillness}, {self.stillness_radius}"
            )
        if not (self.passing >= 0 and self.passing_width > 0):
            raise ValueError(f"need passing >= 0 and passing_width > 0, got {self.passing}, {self.passing_width}")
        for scale in LAYER_LR_SCALES.values():
            if not getattr(self, scale) > 0:
                raise ValueError(f"{scale} must be > 0, got {getattr(self, scale)}")
        if not 0.0 <= self.pool_share <= 1.0:
            raise ValueError(f"pool_share must be in [0, 1], got {self.pool_share}")
        if self.wind_fraction is not None and not 0.0 <= self.wind_fraction <= MAX_WIND_FRACTION:
            # the simulator refuses stronger winds (sim.SimConfig.max_wind_speed)
            raise ValueError(f"wind_fraction must be in [0, {MAX_WIND_FRACTION:g}] or None, got {self.wind_fraction}")
        if self.wind_share is not None and not 0.0 <= self.wind_share <= 1.0:
            raise ValueError(f"wind_share must be in [0, 1] or None, got {self.wind_share}")
        if self.episodes not in ("train", "eval"):
            raise ValueError(f"episodes must be 'train' or 'eval', got '{self.episodes}'")
