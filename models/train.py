"""Train a controller through the differentiable simulator (paper, "Training").

    fluid-streams train --task move --export move                  # one process
    torchrun --nproc-per-node 2 -m models.train --task move        # data-parallel (gloo on CPU, nccl on CUDA)

Each iteration draws a batch of episodes (models.tasks), runs an episode of random length in
[min_steps, max_steps] under the policy, the first steps without gradients, and backpropagates the loss of
eq. (loss) through the last `backprop_steps` (truncated BPTT):

    L = |x_N - g|^2 + alpha * sum_k |x_k - g|^2 + beta * sum_k |u_k|^2,   alpha = w / N, w = 1,

summed over spheres, averaged over the batch, k running over the backpropagated window of N steps. That loss and
the shaping terms of `--distance-norm`, `--path-weight`, `--energy-norm`, `--smoothness`, `--straightness`,
`--excursion`, `--stillness`, `--passing`, `--ceiling`, `--flow-energy` and `--goal-error` are described in
models.losses; the flags below change the episodes and how the run trains.
`--head-on-share S` moves sphere 2 of a share S of the training starts level with sphere 1 in y (models.tasks),
for more of those crossings.
`--goal-margin m` draws the training goals from the goal box widened by m units in x, y and at the top (not in
the paper; 0 by default): keep fails most at the box's edges (goals at z 45-50, low goals near a side; README,
Results), which are also the edges of the goals it was trained on.
`--kick-speed S` pushes every sphere at the start of the backpropagated window, in a random direction at a
speed uniform in [0, S] units per time (not in the paper; 0 by default): the keep policy fails by drifting off a
goal it has held for hundreds of steps (README, Results), but its windows mostly start with a sphere already
held in developed plumes, so little in them teaches a recovery; after a push every window is one. Measured,
it made keep hold fewer (README, Results).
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
from typing import Annotated

import torch
import tyro
from tqdm import tqdm

import sim
from models import fine_tune, losses, pretrained, run_files, start_pool
from models.controller import RecurrentConvController
from models.flow_oracle import flow_inputs
from models.symmetry import SymmetrisedPolicy, task_symmetries
from models.tasks import Scenario, get_task, pushed, random_pushes, sample_episodes
from models.train_config import LAYER_LR_SCALES, SCENARIO_OVERRIDES, TrainConfig
from sim.rollout import advance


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
            previous, h = policy(state.positions, state.velocities, goals, h, **flow_inputs(module, world, state))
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
    travelled = torch.zeros_like(path)  # sum_k |x_k - x_{k-1}|, [B]
    window_start = state.positions  # [B, K, 3]
    changes = 0  # terms in those sums: one fewer than the window's steps without a warm-up
    for _ in range(window):
        seen = flow_inputs(module, world, state)  # none unless the policy sees the fluid (models.flow_oracle)
        outputs, h = policy(state.positions, state.velocities, goals, h, **seen)  # [B, G, G]
        # Only the simulator step is recomputed: DDP's forward must not rerun inside the backward pass.
        before = state.positions
        state = advance(world, state, outputs, recompute=cfg.recompute_physics)
        squared = ((state.positions - goals) ** 2).sum(dim=-1)  # [B, K]
        if cfg.straightness > 0:
            travelled = travelled + losses.step_length(before, state.positions).sum(dim=1)
        path = path + losses.goal_error_term(state.positions, goals, cfg).sum(dim=1)
        if cfg.excursion > 0:  # the clamp keeps the norm's gradient finite at the goal itself
            beyond = torch.relu(squared.clamp_min(1e-12).sqrt() - cfg.excursion_radius)
            excursion = excursion + (beyond**2).sum(dim=1)
        if cfg.stillness > 0:
            motion = motion + losses.stillness_term(state.positions, state.velocities, goals, cfg)
        if cfg.ceiling > 0:
            height = height + (torch.relu(state.positions[..., 2] - cfg.ceiling_height) ** 2).sum(dim=1)
        if cfg.flow_energy > 0:
            flow = flow + losses.flow_energy_term(state, world.cfg.max_emitter_speed)
        if cfg.passing > 0:
            crowding = crowding + losses.passing_term(state.positions, goals, world.cfg.sphere_radius, cfg)
        energy = energy + (outputs**2 if cfg.energy_norm == "squared" else outputs).sum(dim=(1, 2))
        volume = volume + outputs.detach().mean(dim=(1, 2))
        if previous is not None:
            difference = outputs - previous  # [B, G, G]
            change = change + (difference**2).sum(dim=(1, 2))
            change_mean = change_mean + difference.detach().abs().mean(dim=(1, 2))
            changes += 1
        previous = outputs
    final = losses.goal_error_term(state.positions, goals, cfg).sum(dim=1)  # [B]
    shaping = (
        cfg.excursion * excursion
        + cfg.stillness * motion
        + cfg.passing * crowding
        + cfg.ceiling * height
        + cfg.flow_energy * flow
    )
    if cfg.straightness > 0:  # a length, as the final distance is: not divided by the window
        shortcut = losses.step_length(window_start, state.positions).sum(dim=1)  # [B]
        final = final + cfg.straightness * (travelled - shortcut)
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


def main(task: str = "move", config: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes] = TrainConfig()) -> dict:
    """Train a policy for a task (keep, keep_wind, move, move_wind, two_objects, energy).

    Returns the last iteration's metrics. Checkpoints go to config.run_dir (default runs/<task>).
    """
    spec = get_task(task)
    run_dir = pathlib.Path(config.run_dir or f"runs/{task}")
    checkpoint_path = run_dir / "checkpoint.pt"
    checkpoint = run_files.load_checkpoint(checkpoint_path) if config.resume else None
    cfg = config if checkpoint is None else run_files.resumed_config(checkpoint, config, task, checkpoint_path)
    if cfg.goal_error == "side" and spec.kind != "two_objects":
        raise ValueError(f"goal_error 'side' needs the two_objects task (each sphere to its side), not '{task}'")
    if cfg.alongside and cfg.export:
        if pretrained.policy_directory(cfg.alongside).resolve() == (pretrained.PRETRAINED_DIR / cfg.export).resolve():
            raise ValueError(
                f"--export {cfg.export} would overwrite --alongside {cfg.alongside}, which this run reads (and a "
                "resumed run reads again); export under another name"
            )
    scenario = spec.train if cfg.episodes == "train" else spec.eval
    overrides = {name: getattr(cfg, name) for name in SCENARIO_OVERRIDES if getattr(cfg, name) is not None}
    scenario = dataclasses.replace(scenario, **overrides)
    if cfg.passing > 0 and scenario.num_spheres < 2:
        raise ValueError(f"passing needs two or more spheres to pass each other; task '{task}' has one")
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
        fine_tune.start_from(policy, init_from, cfg.controller)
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
        shipped = fine_tune.ensemble_alongside(cfg.alongside, shipped, device)
    if cfg.compile_policy:
        shipped.compile(dynamic=False)  # in place: the state dict's names stay those checkpoints hold
    model = shipped
    if world_size > 1:
        model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None)

    worlds: dict[int, sim.World] = {}
    generator = torch.Generator()
    log_file = tb = None
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        log_file, tb = run_files.open_training_log(run_dir, start), run_files.tensorboard_writer(run_dir)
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
                compile_step=cfg.compile_step,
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
                run_files.save_checkpoint(checkpoint_path, policy, optimizer, iteration + 1, cfg, task, sim_cfg)
                if cfg.export:
                    fine_tune.export_policy(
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
                            "straightness": cfg.straightness,
                            "kick_speed": cfg.kick_speed,
                            "passing": [cfg.passing, cfg.passing_width],
                            "ceiling": [cfg.ceiling, cfg.ceiling_height],
                            "flow_energy": cfg.flow_energy,
                            "start_pool": [cfg.start_pool, cfg.pool_share],
                            "goal_error": [cfg.goal_error, cfg.side_margin],
                            "distance_norm": cfg.distance_norm,
                            "distance_smoothing": cfg.distance_smoothing,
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
                            "wind": [scenario.wind_fraction, scenario.wind_share],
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
