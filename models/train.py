"""Train a controller through the differentiable simulator (paper, "Training").

    fluid-streams train --task move --export move                  # one process
    torchrun --nproc-per-node 2 -m models.train --task move        # data-parallel (gloo on CPU, nccl on CUDA)

Each iteration draws a batch of episodes (models.tasks), runs an episode of random length in
[min_steps, max_steps] under the policy, the first steps without gradients, and backpropagates the loss of
eq. (loss) through the last `backprop_steps` (truncated BPTT):

    L = |x_N - g|^2 + alpha * sum_k |x_k - g|^2 + beta * sum_k |u_k|^2,   alpha = w / N, w = 1,

summed over spheres, averaged over the batch, k running over the backpropagated window of N steps.
`--distance-norm absolute` replaces |x - g|^2 in both distance terms by |x - g| (not in the paper; smoothed by
DISTANCE_SMOOTHING units at the goal so that its gradient stays finite): the square's gradient fades with the
error, so against an approach of tens of units a held sphere's wandering by a unit or two costs next to nothing,
and that wandering is most of the shipped move's path excess (README, Results); the norm pulls as hard at one
unit from the goal as at forty.
`--path-weight w` sets the running term's weight (not in the paper, whose w is 1): with w > 1 a window's mean
error weighs more than its last step's, so a sphere delivered sooner scores better than one delivered at the end.
`--energy-norm absolute` replaces the energy term by beta * sum_k sum_i u_k,i (not in the paper): the outputs
are >= 0, so this is the emitted volume itself, and unlike the square it does not spare weak jets: most of a
move policy's volume comes from jets far from its sphere (metrics.volume_share_by_tile_distance).
`--smoothness` adds gamma * sum_k |u_k - u_{k-1}|^2 (not in the paper; 0 by default): the trained policies
rock a held sphere back and forth from step to step (README, Results), which the path excess counts in full.
`--excursion` adds (epsilon / N) * sum_k max(|x_k - g| - r, 0)^2 per sphere, r = `--excursion-radius` (not in
the paper; 0 by default): the keep target counts an episode as failed at its first step beyond 5 units, however
brief, and the squared distance alone weighs such an excursion little against a near miss held throughout.
`--stillness` adds (sigma / N) * sum_k max(1 - |x_k - g| / R, 0) * |v_k|^2 per sphere, R = `--stillness-radius`
(not in the paper; 0 by default): near its goal a sphere should stop, and the slow wandering of an arrived
sphere, not its way there, makes most of the shipped move's path excess (README, Results); the weight fades
to 0 at R so that the way to the goal is not slowed. `--stillness-norm absolute` weighs |v_k| instead of
|v_k|^2 (the path length itself, per unit time): the square's gradient vanishes with the speed, so it hardly
sees an arrived sphere's slow drift (a few units over hundreds of steps), which is what the path excess counts.
`--stillness-detach` stops the gradient through the fading weight: its gradient pushes a moving sphere away from
the goal with a force sigma * |v| / R per step, against the distance term's 1 (absolute norm), and at sigma 300,
R 10 and an arrived sphere's |v| of about 0.05 units per time the push is the stronger (models/EXPERIMENTS.md);
detached, the term asks only for a slower sphere.
`--passing P` adds (P / N) * sum_k max(W - s_k, 0)^2 per pair of spheres not yet past each other, W =
`--passing-width`, s_k their separation across x (in y and z; not in the paper; 0 by default): two_objects fails
mostly where the spheres start crossed and head-on, less than a diameter apart in y, and its distance terms pull
each sphere straight at the other, so nothing in the loss asks for the detour that lets them pass. A pair counts
while the sphere bound left (the lower goal x) stands right of the other, fading out over a diameter once it has
passed; that weight passes no gradient, so the term asks the pair to step aside, not to back away from each
other.
`--head-on-share S` moves sphere 2 of a share S of the training starts level with sphere 1 in y (models.tasks),
for more of those crossings.
`--ceiling C --ceiling-height H` adds (C / N) * sum_k max(z_k - H, 0)^2 per sphere (not in the paper; 0 by
default): in most of two_objects' failures a sphere is lifted above the goal box and held up there by the flow
built under it, and the goal error's pull on z, 2 (z - g_z), is outweighed by its pull across the table until
the sphere is already high.
`--flow-energy F` adds (F / N) * sum_k flow_energy_term (not in the paper; 0 by default): the mean square of the
fluid's velocity less the wind's over the domain, in units of the fastest jet's. With its fluid set at rest
mid-episode the shipped two_objects brings both spheres to their side in 96% of the episodes, not 84% (README,
Results): the flow built by the episode's first part, which the policy cannot see, holds the sphere left behind.
The emission penalty charges a jet while it blows; this term charges the flow it leaves for as long as it lasts.
`--goal-margin m` draws the training goals from the goal box widened by m units in x, y and at the top (not in
the paper; 0 by default): keep fails most at the box's edges (goals at z 45-50, low goals near a side; README,
Results), which are also the edges of the goals it was trained on.
`--kick-speed S` pushes every sphere at the start of the backpropagated window, in a random direction at a
speed uniform in [0, S] units per time (not in the paper; 0 by default): the keep policy fails by drifting off a
goal it has held for hundreds of steps (README, Results), but its windows mostly start with a sphere already
held in developed plumes, so little in them teaches a recovery; after a push every window is one. Measured,
it made keep hold fewer (README, Results).
`--goal-error side` (two objects only; not in the paper) replaces |x_k - g|^2 in both distance terms by the
square of how far a sphere still stands from beyond its side line, max(x - (15 - m), 0) for the sphere whose goal
is left and max((85 + m) - x, 0) for the other, m = `--side-margin`: the task counts only whether each sphere
ends on its side (models.metrics.on_its_side), and its goals lie off the table, where no jet reaches, so the
squared distance keeps asking for a delivered sphere to be held at a point it cannot be held at, while the other
still needs pushing.
`--start-pool P --pool-share s` (not in the paper): in a share s of the iterations, every episode is a state drawn
from the file P (models.start_pool: fluid, spheres, wind and goals, taken from a policy's own unfinished
episodes) followed by one backpropagated window, without a warm-up; the policy's hidden state starts afresh
there. The two_objects policy fails in the flow its own first steps leave behind, which few ordinary windows
start in.
`--recompute-physics` stores only each backpropagated step's input state and reruns the simulator step in the
backward pass (activation checkpointing): longer windows and batches fit in memory for one more simulator
forward per backpropagated step.
`--symmetrise` trains the policy averaged over the task's symmetries (models.symmetry), the form the shipped
policies take, so the loss sees the controller that is evaluated.
`--alongside P` (not in the paper) trains the policy as a further member of an output ensemble (models.ensemble)
with the pretrained policy P, or P's members, which stay frozen: the loss sees the averaged outputs, so the new
member learns to mend what P gets wrong rather than to be good alone; the export is the whole ensemble (the
shipped keep's second member was trained so: models/EXPERIMENTS.md, keep_pair_cotrain).
Every iteration's randomness (episodes, length, dropout) is seeded by (seed, rank, iteration), so a resumed
run replays exactly what an uninterrupted one would have done. The policy sees only sphere state, so most
iterations can run on a coarse grid and the last `final_iterations` on the paper's 32^3 (curriculum).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Annotated, Literal

import torch
import tyro
from tqdm import tqdm

import sim
from models import pretrained, start_pool
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.metrics import LEFT_SIDE, RIGHT_SIDE
from models.pretrained import sim_mismatch
from models.symmetry import SymmetrisedPolicy, task_symmetries
from models.tasks import Scenario, get_task, pushed, random_pushes, sample_episodes
from sim.rollout import advance
from sim.wind import uniform_wind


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
    lr: float = 1e-3  # Adam learning rate (the paper: stable in [1e-4, 1e-3])
    lr_final: float | None = None  # cosine decay to this at the last iteration (of `iterations`); None: constant lr
    # the error maps' convolution learns at this multiple of the learning rate: switched on in a fine-tune, it
    # starts at zero, while the rest need only small changes
    error_maps_lr_scale: float = 1.0
    output_traces_lr_scale: float = 1.0  # the same for the output traces' convolution
    error_averages_lr_scale: float = 1.0  # the same for the error averages' convolution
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
    passing: float = 0.0  # weight P of (1/N) sum_k max(passing_width - s_k, 0)^2, s_k: separation in y, z of a
    # pair of spheres not yet past each other in x (passing_term)
    passing_width: float = 25.0  # the separation across x, units, that a crossing pair is asked for (2 radii + 5)
    ceiling: float = 0.0  # weight C of (1/N) sum_k max(z_k - ceiling_height, 0)^2 per sphere
    ceiling_height: float = 50.0  # height, units, above which the ceiling term counts (the goals' highest: 50)
    flow_energy: float = 0.0  # weight phi of (1/N) sum_k flow_energy_term: the flow the emitters have built
    goal_error: Literal["distance", "side"] = "distance"  # |x - g|^2 (paper), or two objects' shortfall of its side
    distance_norm: Literal["squared", "absolute"] = "squared"  # the goal error squared (paper), or its norm
    side_margin: float = 5.0  # goal_error "side": a sphere counts as delivered this far past its side line, units
    path_weight: float = 1.0  # w in alpha = w / N, the running error term's weight (the paper's w = 1)
    kick_speed: float = 0.0  # > 0: push each sphere at the window's start, random direction, speed in [0, this]
    start_pool: str | None = None  # models.start_pool file whose states start a share of the episodes
    pool_share: float = 0.5  # share of iterations whose episodes all start from start_pool (window only)
    episodes: str = "train"  # "train": the task's training mix of starts and winds; "eval": its evaluated
    high_goal_share: float | None = None  # share of episodes with goal z in the upper half; None: the task's (0)
    crossed_share: float | None = None  # two objects: share of starts with sphere 1 right of sphere 2; None: ~half
    head_on_share: float | None = None  # two objects: share of starts moved head-on (models.tasks); None: the task's
    goal_margin: float = 0.0  # goals drawn from the goal box widened by this in x, y and at the top (units)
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


DISTANCE_SMOOTHING = 0.1  # units: distance_norm "absolute" is sqrt(error^2 + this^2) - this


def goal_error_term(positions: torch.Tensor, goals: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """[B, K]: the loss's distance term per sphere, squared_goal_error or (cfg.distance_norm "absolute") its
    square root, smoothed at zero."""
    squared = squared_goal_error(positions, goals, cfg)
    if cfg.distance_norm == "squared":
        return squared
    return (squared + DISTANCE_SMOOTHING**2).sqrt() - DISTANCE_SMOOTHING


def squared_goal_error(positions: torch.Tensor, goals: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """[B, K]: each sphere's squared error, |x - g|^2 for positions and goals [B, K, 3], or (cfg.goal_error
    "side") the square of how far it stands short of cfg.side_margin past its side line: the line at x =
    LEFT_SIDE for a goal left of the table's centre line (x = (LEFT_SIDE + RIGHT_SIDE) / 2), RIGHT_SIDE otherwise."""
    if cfg.goal_error == "distance":
        return ((positions - goals) ** 2).sum(dim=-1)
    x, left = positions[..., 0], goals[..., 0] < (LEFT_SIDE + RIGHT_SIDE) / 2
    shortfall = torch.where(left, x - (LEFT_SIDE - cfg.side_margin), (RIGHT_SIDE + cfg.side_margin) - x)
    return torch.relu(shortfall) ** 2


def stillness_term(
    positions: torch.Tensor, velocities: torch.Tensor, goals: torch.Tensor, cfg: TrainConfig
) -> torch.Tensor:
    """[B]: one step's sum over spheres of max(1 - |x - g| / R, 0) * |v|^2 (or |v|, cfg.stillness_norm).

    positions, velocities, goals: [B, K, 3]. With cfg.stillness_detach the weight passes no gradient, so the term
    cannot be lowered by moving a sphere away from its goal, only by slowing it.
    """
    distance = ((positions - goals) ** 2).sum(dim=-1).clamp_min(1e-12).sqrt()  # [B, K]
    nearness = torch.relu(1.0 - distance / cfg.stillness_radius)  # [B, K]
    if cfg.stillness_detach:
        nearness = nearness.detach()
    speed_squared = (velocities**2).sum(dim=-1)  # [B, K]
    speed = speed_squared if cfg.stillness_norm == "squared" else speed_squared.clamp_min(1e-12).sqrt()
    return (nearness * speed).sum(dim=1)


def flow_energy_term(state: sim.SimState, max_emitter_speed: float) -> torch.Tensor:
    """[B]: the mean square of the fluid's velocity less the wind's, over every face, in units of the fastest jet's.

    The flow an episode builds up stays after the jets that built it have turned elsewhere, and the policy cannot
    see it (README, Results: two_objects with its fluid set at rest mid-episode).
    """
    resolution = state.velocity_x.shape[-1]
    built = [v - w for v, w in zip(state.velocity, uniform_wind(state.wind, resolution))]
    return sum(component.pow(2).mean(dim=(1, 2, 3)) for component in built) / max_emitter_speed**2


def passing_term(positions: torch.Tensor, goals: torch.Tensor, radius: float, cfg: TrainConfig) -> torch.Tensor:
    """[B]: one step's sum over sphere pairs still to pass each other of max(W - s, 0)^2, W = cfg.passing_width.

    positions, goals: [B, K, 3]. A pair (i, j) with i's goal left of j's (lower x) has to pass while i stands right
    of j; its weight is 1 there and fades to 0 as i gets a diameter (2 radius) past j, and is detached, so that
    the gradient moves the pair apart only across x. s is the pair's separation in the y-z plane.
    """
    x, goal_x = positions[..., 0], goals[..., 0]  # [B, K]
    bound_left_of = goal_x[:, :, None] < goal_x[:, None, :]  # [B, K, K]: i's goal left of j's
    ahead = (x[:, :, None] - x[:, None, :]).detach() / (2 * radius)  # [B, K, K]: x_i - x_j in diameters
    weight = (ahead + 1).clamp(0, 1) * bound_left_of
    across = positions[..., 1:]  # [B, K, 2]: y, z
    separation = ((across[:, :, None] - across[:, None, :]) ** 2).sum(dim=-1).add(1e-12).sqrt()  # [B, K, K]
    return (weight * torch.relu(cfg.passing_width - separation) ** 2).sum(dim=(1, 2))


def _episode_loss(
    policy, world: sim.World, scenario: Scenario, cfg: TrainConfig, beta: float, generator, device, pool=None
):
    """Run one batch of episodes, drawn from the scenario or, given a models.start_pool.StartPool `pool`, taken
    from it and run for one window; returns (loss, final distance [B, K], emitted volume [B], emitter change [B])
    for the backpropagated window (the volume: mean emitter output, as models.metrics.emitted_volume; the change:
    mean |u_k - u_{k-1}|, as models.metrics.emitter_change)."""
    dtype = world.dtype
    if pool is not None:
        state, goals = pool.start(world, torch.randint(len(pool), (cfg.batch_size,), generator=generator))
        steps = cfg.backprop_steps
    else:
        episodes = sample_episodes(scenario, cfg.batch_size, generator, world.cfg)
        steps = int(torch.randint(cfg.min_steps, cfg.max_steps + 1, (1,), generator=generator))
        goals = episodes.goals.to(device, dtype)
        state = world.reset(
            positions=episodes.positions.to(device, dtype),
            velocities=episodes.velocities.to(device, dtype),
            wind=episodes.wind.to(device, dtype),
        )
    module = policy.module if hasattr(policy, "module") else policy
    h = module.initial_hidden(cfg.batch_size)  # [B, state_channels, G, G]
    previous = None  # the last step's outputs [B, G, G], for the smoothness term

    with torch.no_grad():  # warm-up: no graph kept
        for _ in range(steps - cfg.backprop_steps):
            previous, h = policy(state.positions, state.velocities, goals, h)
            state = world.step(state, previous)
    state, h = state.detach(), h.detach()
    if cfg.kick_speed > 0:
        state = pushed(state, random_pushes(state.velocities.shape[:2], 0.0, cfg.kick_speed, generator))

    window = min(cfg.backprop_steps, steps)
    path = torch.zeros(cfg.batch_size, device=device, dtype=dtype)  # sum_k goal_error_term, [B]
    energy = torch.zeros_like(path)  # sum_k |u_k|^2 or sum_k |u_k|_1 (cfg.energy_norm), [B]
    volume = torch.zeros_like(path)  # sum_k mean(u_k), [B]
    change = torch.zeros_like(path)  # sum_k |u_k - u_{k-1}|^2, [B]
    change_mean = torch.zeros_like(path)  # sum_k mean(|u_k - u_{k-1}|), [B]
    excursion = torch.zeros_like(path)  # sum_k max(|x_k - g| - r, 0)^2, [B]
    motion = torch.zeros_like(path)  # sum_k max(1 - |x_k - g| / R, 0) |v_k|^2 or |v_k| (cfg.stillness_norm), [B]
    crowding = torch.zeros_like(path)  # sum_k passing_term, [B]
    height = torch.zeros_like(path)  # sum_k max(z_k - ceiling_height, 0)^2, [B]
    flow = torch.zeros_like(path)  # sum_k flow_energy_term, [B]
    changes = 0  # terms in those sums: one fewer than the window's steps without a warm-up
    for _ in range(window):
        outputs, h = policy(state.positions, state.velocities, goals, h)  # [B, G, G]
        # Only the simulator step is recomputed: DDP's forward must not rerun inside the backward pass.
        state = advance(world, state, outputs, recompute=cfg.recompute_physics)
        squared = ((state.positions - goals) ** 2).sum(dim=-1)  # [B, K]
        path = path + goal_error_term(state.positions, goals, cfg).sum(dim=1)
        if cfg.excursion > 0:  # the clamp keeps the norm's gradient finite at the goal itself
            beyond = torch.relu(squared.clamp_min(1e-12).sqrt() - cfg.excursion_radius)
            excursion = excursion + (beyond**2).sum(dim=1)
        if cfg.stillness > 0:
            motion = motion + stillness_term(state.positions, state.velocities, goals, cfg)
        if cfg.ceiling > 0:
            height = height + (torch.relu(state.positions[..., 2] - cfg.ceiling_height) ** 2).sum(dim=1)
        if cfg.flow_energy > 0:
            flow = flow + flow_energy_term(state, world.cfg.max_emitter_speed)
        if cfg.passing > 0:
            crowding = crowding + passing_term(state.positions, goals, world.cfg.sphere_radius, cfg)
        energy = energy + (outputs**2 if cfg.energy_norm == "squared" else outputs).sum(dim=(1, 2))
        volume = volume + outputs.detach().mean(dim=(1, 2))
        if previous is not None:
            difference = outputs - previous  # [B, G, G]
            change = change + (difference**2).sum(dim=(1, 2))
            change_mean = change_mean + difference.detach().abs().mean(dim=(1, 2))
            changes += 1
        previous = outputs
    final = goal_error_term(state.positions, goals, cfg).sum(dim=1)  # [B]
    shaping = (
        cfg.excursion * excursion
        + cfg.stillness * motion
        + cfg.passing * crowding
        + cfg.ceiling * height
        + cfg.flow_energy * flow
    )
    loss = (final + (cfg.path_weight * path + shaping) / window + beta * energy + cfg.smoothness * change).mean()
    return loss, (state.positions - goals).detach().norm(dim=-1), volume / window, change_mean / max(changes, 1)


def learning_rate(cfg: TrainConfig, iteration: int) -> float:
    """The learning rate of an iteration: cfg.lr, or a cosine from cfg.lr down to cfg.lr_final."""
    if cfg.lr_final is None:
        return cfg.lr
    progress = iteration / max(cfg.iterations - 1, 1)
    return cfg.lr_final + (cfg.lr - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * progress))


def _seed_iteration(seed: int, rank: int, iteration: int, generator: torch.Generator):
    """Per-iteration seeding: the run is reproducible and resumable at any iteration boundary."""
    value = (seed * 1_000_003 + rank) * 1_000_033 + iteration
    generator.manual_seed(value)
    torch.manual_seed(value + 1)


def _distributed() -> tuple[int, int]:
    """(rank, world size); initialises torch.distributed under torchrun."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return (torch.distributed.get_rank(), world_size) if world_size > 1 else (0, 1)


def _resolve_device(name: str, rank: int) -> torch.device:
    if name == "auto":
        name = f"cuda:{int(os.environ.get('LOCAL_RANK', rank))}" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def _save_checkpoint(
    path: pathlib.Path, policy, optimizer, iteration: int, cfg: TrainConfig, task: str, sim_cfg: sim.SimConfig
):
    data = {
        "policy": policy.state_dict(),
        "optimizer": optimizer.state_dict(),
        "iteration": iteration,
        "task": task,
        "train_config": json.dumps(dataclasses.asdict(cfg)),
        "sim_config": json.dumps(dataclasses.asdict(sim_cfg)),
    }
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    tmp.replace(path)


def _load_checkpoint(path: pathlib.Path) -> dict:
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("policy", "optimizer", "iteration", "task", "train_config", "sim_config"):
            if key not in data:
                raise KeyError(key)
        data["train_config"] = json.loads(data["train_config"])
        data["sim_config"] = json.loads(data["sim_config"])
    except FileNotFoundError as err:
        raise ValueError(f"--resume: no checkpoint at {path}") from err
    except Exception as err:  # torch.load raises many kinds for a corrupt file
        raise ValueError(f"checkpoint {path} is corrupt or not a training checkpoint: {err!r}") from err
    return data


# What a resumed run may change: how long it runs and how it reports; everything else is the checkpoint's.
RESUME_OVERRIDES = (
    "stop_at",
    "device",
    "threads",
    "run_dir",
    "checkpoint_minutes",
    "resume",
    "export",
    "progress",
)


def _resumed_config(checkpoint: dict, given: TrainConfig, task: str, path: pathlib.Path) -> TrainConfig:
    """The checkpoint's TrainConfig, with the command line's RESUME_OVERRIDES."""
    if checkpoint["task"] != task:
        raise ValueError(f"checkpoint {path} is for task '{checkpoint['task']}', not '{task}'")
    mismatch = sim_mismatch(
        checkpoint["sim_config"], sim.SimConfig(resolution=checkpoint["sim_config"]["resolution"], smoke=False)
    )
    if mismatch:
        raise ValueError(f"checkpoint {path} was trained with another simulator calibration: {mismatch}")
    saved = dict(checkpoint["train_config"])
    try:
        saved["controller"] = ControllerConfig.from_dict(saved["controller"])
        cfg = TrainConfig(**saved)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"checkpoint {path} holds an invalid training config: {err!r}") from err
    return dataclasses.replace(cfg, **{name: getattr(given, name) for name in RESUME_OVERRIDES})


def _training_log(run_dir: pathlib.Path, start_iteration: int):
    """The JSONL metrics log, dropping any lines past the checkpoint we resume from."""
    log_path = run_dir / "metrics.jsonl"
    kept = []
    if start_iteration > 0 and log_path.exists():
        kept = [
            line
            for line in log_path.read_text().splitlines()
            if line.strip() and json.loads(line)["iteration"] < start_iteration
        ]
    log_path.write_text("".join(line + "\n" for line in kept))
    return log_path.open("a")


# Feature scales a fine-tune may change from its --init-from policy: the maps keep their meaning and shape,
# only their size changes (a larger velocity_horizon amplifies the velocity maps, say).
OBSERVATION_GAINS = (
    "length_scale",
    "speed_scale",
    "velocity_horizon",
    "error_scale",
    "error_speed_scale",
    "error_average_scale",
)
# Controller fields no weight depends on, which a fine-tune may change as well.
WEIGHTLESS_FIELDS = ("dropout", "emitter_reach", "emitter_reach_ramp")
# The layers that learn at a scale of their own, and the TrainConfig field that sets it.
LAYER_LR_SCALES = {
    "error_stem": "error_maps_lr_scale",
    "trace_stem": "output_traces_lr_scale",
    "average_stem": "error_averages_lr_scale",
}


def _with_changeable_fields(source: ControllerConfig, target: ControllerConfig) -> ControllerConfig:
    """source's config with target's OBSERVATION_GAINS and WEIGHTLESS_FIELDS: equal to target when the weights
    carry over."""
    gains = {name: getattr(target.scales, name) for name in OBSERVATION_GAINS}
    weightless = {name: getattr(target, name) for name in WEIGHTLESS_FIELDS}
    return dataclasses.replace(source, scales=dataclasses.replace(source.scales, **gains), **weightless)


def _ensemble_alongside(name: str, trained: torch.nn.Module, device) -> EnsemblePolicy:
    """The ensemble of the frozen pretrained policy (or an ensemble's members) `name` and the trained policy, last."""
    partner = pretrained.load_pretrained(name, device=device)
    partner.requires_grad_(False)  # stays in eval mode too: no dropout in the frozen members
    members = list(partner.members) if isinstance(partner, EnsemblePolicy) else [partner]
    try:
        ensemble = EnsemblePolicy([*members, trained])
    except ValueError as err:
        raise ValueError(f"--alongside {name}: {err}") from err
    ensemble.partner_names = partner.training_info.get("ensemble_of") or [name]
    return ensemble


def _export(shipped: torch.nn.Module, directory: pathlib.Path, training: dict) -> None:
    """Save the trained policy with `training` as its record; trained alongside others, the whole ensemble."""
    if not isinstance(shipped, EnsemblePolicy):
        pretrained.save_policy(shipped, directory, training)
        return
    trained = shipped.members[-1]
    trained.training_info = training
    member = f"{directory.name}/member_{len(shipped.members) - 1}"
    names = [*shipped.partner_names, f"a policy trained alongside them ({member})"]
    pretrained.save_policy(shipped, directory, {"ensemble_of": names, "sim": training["sim"]})


def _tensorboard(run_dir: pathlib.Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


def main(task: str = "move", config: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = TrainConfig()) -> dict:
    """Train a policy for a task (keep, keep_wind, move, move_wind, two_objects, energy).

    Returns the last iteration's metrics. Checkpoints go to config.run_dir (default runs/<task>).
    """
    spec = get_task(task)
    run_dir = pathlib.Path(config.run_dir or f"runs/{task}")
    checkpoint_path = run_dir / "checkpoint.pt"
    checkpoint = _load_checkpoint(checkpoint_path) if config.resume else None
    cfg = config if checkpoint is None else _resumed_config(checkpoint, config, task, checkpoint_path)
    if not cfg.min_steps <= cfg.max_steps or cfg.backprop_steps < 1 or cfg.backprop_steps > cfg.min_steps:
        raise ValueError("need 1 <= backprop_steps <= min_steps <= max_steps")
    if cfg.goal_error not in ("distance", "side"):
        raise ValueError(f"goal_error must be 'distance' or 'side', got '{cfg.goal_error}'")
    if cfg.goal_error == "side" and spec.kind != "two_objects":
        raise ValueError(f"goal_error 'side' needs the two_objects task (each sphere to its side), not '{task}'")
    if not cfg.side_margin >= 0:
        raise ValueError(f"side_margin must be >= 0, got {cfg.side_margin}")
    if not cfg.path_weight >= 0:
        raise ValueError(f"path_weight must be >= 0, got {cfg.path_weight}")
    for norm in ("energy_norm", "stillness_norm", "distance_norm"):
        if getattr(cfg, norm) not in ("squared", "absolute"):
            raise ValueError(f"{norm} must be 'squared' or 'absolute', got '{getattr(cfg, norm)}'")
    if not cfg.smoothness >= 0:
        raise ValueError(f"smoothness must be >= 0, got {cfg.smoothness}")
    if not (cfg.excursion >= 0 and cfg.excursion_radius >= 0):
        raise ValueError(f"excursion and excursion_radius must be >= 0, got {cfg.excursion}, {cfg.excursion_radius}")
    if not (cfg.stillness >= 0 and cfg.stillness_radius > 0):
        raise ValueError(f"need stillness >= 0 and stillness_radius > 0, got {cfg.stillness}, {cfg.stillness_radius}")
    if not cfg.ceiling >= 0:
        raise ValueError(f"ceiling must be >= 0, got {cfg.ceiling}")
    if not cfg.flow_energy >= 0:
        raise ValueError(f"flow_energy must be >= 0, got {cfg.flow_energy}")
    if not (cfg.passing >= 0 and cfg.passing_width > 0):
        raise ValueError(f"need passing >= 0 and passing_width > 0, got {cfg.passing}, {cfg.passing_width}")
    for scale in LAYER_LR_SCALES.values():
        if not getattr(cfg, scale) > 0:
            raise ValueError(f"{scale} must be > 0, got {getattr(cfg, scale)}")
    if not cfg.kick_speed >= 0:
        raise ValueError(f"kick_speed must be >= 0, got {cfg.kick_speed}")
    if cfg.alongside and cfg.export:
        if pretrained.policy_directory(cfg.alongside).resolve() == (pretrained.PRETRAINED_DIR / cfg.export).resolve():
            raise ValueError(
                f"--export {cfg.export} would overwrite --alongside {cfg.alongside}, which this run reads (and a "
                "resumed run reads again); export under another name"
            )
    if cfg.episodes not in ("train", "eval"):
        raise ValueError(f"episodes must be 'train' or 'eval', got '{cfg.episodes}'")
    scenario = spec.train if cfg.episodes == "train" else spec.eval
    if cfg.high_goal_share is not None:
        scenario = dataclasses.replace(scenario, high_goal_share=cfg.high_goal_share)
    if cfg.crossed_share is not None:
        scenario = dataclasses.replace(scenario, crossed_share=cfg.crossed_share)
    if cfg.head_on_share is not None:
        scenario = dataclasses.replace(scenario, head_on_share=cfg.head_on_share)
    if cfg.goal_margin:
        scenario = dataclasses.replace(scenario, goal_margin=cfg.goal_margin)
    if cfg.passing > 0 and scenario.num_spheres < 2:
        raise ValueError(f"passing needs two or more spheres to pass each other; task '{task}' has one")
    if not 0.0 <= cfg.pool_share <= 1.0:
        raise ValueError(f"pool_share must be in [0, 1], got {cfg.pool_share}")
    pool = start_pool.load(cfg.start_pool) if cfg.start_pool else None
    if pool is not None and {cfg.resolution, cfg.final_resolution} != {pool.resolution}:
        raise ValueError(
            f"start pool {cfg.start_pool} holds states at {pool.resolution}^3; train at that resolution "
            f"(--resolution {pool.resolution} --final-resolution {pool.resolution})"
        )
    if pool is not None and pool.positions.shape[1] != scenario.num_spheres:
        raise ValueError(
            f"start pool {cfg.start_pool} holds {pool.positions.shape[1]}-sphere states; {task} has "
            f"{scenario.num_spheres} sphere(s)"
        )
    if cfg.controller.num_spheres != scenario.num_spheres:
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, num_spheres=scenario.num_spheres))
    if not config.resume and checkpoint_path.exists():  # a fresh run would overwrite it, log and export included
        raise ValueError(
            f"{run_dir} holds a run already ({checkpoint_path}): pass --resume to continue it, or choose another "
            "--run-dir"
        )
    rank, world_size = _distributed()
    device = _resolve_device(cfg.device, rank)
    torch.set_num_threads(cfg.threads)
    beta = spec.beta if cfg.beta is None else cfg.beta

    torch.manual_seed(cfg.seed)  # identical initial weights on every rank
    policy = RecurrentConvController(cfg.controller)
    init_from = spec.init_from if cfg.init_from == "task" else cfg.init_from
    if init_from and checkpoint is None:
        source = pretrained.load_controller(init_from)
        if isinstance(source, SymmetrisedPolicy):  # fine-tune the weights its averaged copies share
            source = source.policy
        grown = dataclasses.replace(
            source.config,
            depth=max(source.config.depth, cfg.controller.depth),
            error_maps=source.config.error_maps or cfg.controller.error_maps,
            output_traces=source.config.output_traces or cfg.controller.output_traces,
            error_averages=source.config.error_averages or cfg.controller.error_averages,
        )
        if _with_changeable_fields(grown, cfg.controller) != cfg.controller:
            changeable = ", ".join(OBSERVATION_GAINS + WEIGHTLESS_FIELDS)
            raise ValueError(
                f"--init-from {init_from}: its controller config {source.config} differs from "
                f"this run's {cfg.controller} (only {changeable} may differ, depth may grow and the error maps, "
                "output traces and error averages may be switched on)"
            )
        policy.take_over(source)
    policy.to(device).train()
    # One parameter group for the rest of the network, first (as checkpoints expect), and one for each layer
    # that learns at a scale of its own.
    scaled_layers = {layer: getattr(cfg, scale) for layer, scale in LAYER_LR_SCALES.items()}
    by_layer: dict[str, list] = {"": []}
    for name, parameter in policy.named_parameters():
        layer = name.split(".")[0]
        by_layer.setdefault(layer if layer in scaled_layers else "", []).append(parameter)
    groups = [{"params": params, "lr_scale": scaled_layers.get(layer, 1.0)} for layer, params in by_layer.items()]
    optimizer = torch.optim.Adam(groups, lr=cfg.lr)
    start = 0
    if checkpoint is not None:
        policy.load_state_dict(checkpoint["policy"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        start = int(checkpoint["iteration"])
    if cfg.stop_at is not None and cfg.stop_at <= start:
        raise ValueError(f"stop_at {cfg.stop_at} is not after iteration {start}, where this run stands")
    # The loss sees the averaged outputs; the gradient reaches the one set of weights its copies share.
    shipped = policy
    if cfg.symmetrise:
        size = cfg.controller.scales.domain_size
        shipped = SymmetrisedPolicy(policy, task_symmetries(scenario.num_spheres, scenario.fixed_goals, size))
    if cfg.alongside:
        shipped = _ensemble_alongside(cfg.alongside, shipped, device)
    model = shipped
    if world_size > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)

    worlds: dict[int, sim.World] = {}
    generator = torch.Generator()
    log_file = tb = None
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        log_file, tb = _training_log(run_dir, start), _tensorboard(run_dir)
    bar = tqdm(
        total=cfg.iterations,
        initial=start,
        disable=rank != 0 or not cfg.progress,
        mininterval=5.0,
        desc=f"train {task}",
    )
    last_checkpoint = time.monotonic()
    record: dict = {}
    end = cfg.iterations if cfg.stop_at is None else min(cfg.stop_at, cfg.iterations)
    for iteration in range(start, end):
        began = time.monotonic()
        final_stage = iteration >= cfg.iterations - cfg.final_iterations
        resolution = cfg.final_resolution if final_stage else cfg.resolution
        if resolution not in worlds:
            worlds[resolution] = sim.World(
                sim.SimConfig(resolution=resolution, smoke=False),
                batch_size=cfg.batch_size,
                num_spheres=scenario.num_spheres,
                device=device,
            )
        _seed_iteration(cfg.seed, rank, iteration, generator)
        # Only a run with a pool draws this, so runs without one replay the episodes they always did.
        from_pool = pool is not None and float(torch.rand(1, generator=generator)) < cfg.pool_share
        loss, distance, volume, change = _episode_loss(
            model, worlds[resolution], scenario, cfg, beta, generator, device, pool if from_pool else None
        )
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(cfg, iteration) * group["lr_scale"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()  # DDP averages the gradients over processes here
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        optimizer.step()

        record = {
            "iteration": iteration,
            "loss": loss.item(),
            "final_distance": distance.mean().item(),
            "emitted_volume": volume.mean().item(),
            "emitter_change": change.mean().item(),
            "grad_norm": grad_norm.item(),
            "lr": optimizer.param_groups[0]["lr"],
            "resolution": resolution,
            "start": "pool" if from_pool else "drawn",  # on rank 0
            "seconds": round(time.monotonic() - began, 3),
        }
        bar.update(1)
        bar.set_postfix(loss=f"{record['loss']:.1f}", dist=f"{record['final_distance']:.1f}", refresh=False)
        if rank == 0:
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()
            if tb is not None:
                for key in ("loss", "final_distance", "emitted_volume", "grad_norm"):
                    tb.add_scalar(key, record[key], iteration)
            done = iteration + 1 == end
            if done or time.monotonic() - last_checkpoint > 60 * cfg.checkpoint_minutes:
                sim_cfg = worlds[resolution].cfg
                _save_checkpoint(checkpoint_path, policy, optimizer, iteration + 1, cfg, task, sim_cfg)
                if cfg.export:
                    _export(
                        shipped,
                        pretrained.PRETRAINED_DIR / cfg.export,
                        {
                            "task": task,
                            "episodes": cfg.episodes,
                            "iterations": iteration + 1,
                            "resolution": resolution,
                            "batch_size": cfg.batch_size * world_size,
                            "beta": beta,
                            "energy_norm": cfg.energy_norm,
                            "smoothness": cfg.smoothness,
                            "excursion": [cfg.excursion, cfg.excursion_radius],
                            "stillness": [cfg.stillness, cfg.stillness_radius],
                            "stillness_norm": cfg.stillness_norm,
                            "stillness_detach": cfg.stillness_detach,
                            "kick_speed": cfg.kick_speed,
                            "passing": [cfg.passing, cfg.passing_width],
                            "ceiling": [cfg.ceiling, cfg.ceiling_height],
                            "flow_energy": cfg.flow_energy,
                            "start_pool": [cfg.start_pool, cfg.pool_share],
                            "goal_error": [cfg.goal_error, cfg.side_margin],
                            "distance_norm": cfg.distance_norm,
                            "path_weight": cfg.path_weight,
                            "lr": cfg.lr,
                            "lr_final": cfg.lr_final,
                            **{scale: getattr(cfg, scale) for scale in LAYER_LR_SCALES.values()},
                            "init_from": init_from,
                            "alongside": cfg.alongside,
                            "episode_steps": [cfg.min_steps, cfg.max_steps],
                            "high_goal_share": scenario.high_goal_share,
                            "crossed_share": scenario.crossed_share,
                            "head_on_share": scenario.head_on_share,
                            "goal_margin": scenario.goal_margin,
                            "backprop_steps": cfg.backprop_steps,
                            "seed": cfg.seed,
                            "symmetrised_in_training": cfg.symmetrise,
                            "sim": dataclasses.asdict(sim_cfg),
                        },
                    )
                last_checkpoint = time.monotonic()
    bar.close()
    if log_file is not None:
        log_file.close()
    if tb is not None:
        tb.close()
    return record


if __name__ == "__main__":
    tyro.cli(main)
