"""Open-loop emitter sequences optimised through the simulator: what any controller could do on an episode.

    fluid-streams open-loop --task keep --policy keep_e20 --episodes 95 93 36 49 --steps 250

Draws the seeded evaluation episodes of `fluid-streams eval` (same seed, same order), picks some by index, rolls
the task's policy out on them for a warm start, then optimises each episode's T x 64 emitter outputs directly:
Adam on their logits, the gradient taken through the whole rollout (each step recomputed in the backward pass,
so 250 steps of 4 episodes fit in about 1.5 GB at 32^3). The loss counts how far each sphere strays beyond
`margin` units of its goal, at every step. An episode the optimiser holds within 5 units is one that some
sequence of outputs holds; one it cannot hold is evidence, not proof (the optimiser is local), that the
simulator does not allow it. Writes results/open_loop/<task>.json.

    fluid-streams open-loop --task keep --objective stillness --episodes 15 20 86 91 --steps 200

`--objective stillness` adds to that loss the path the sphere travels after its first `settle_steps` steps:
how still can any sequence of outputs hold a sphere? The path a held sphere travels is what the path-excess
metric counts after arrival. Writes results/open_loop/<task>_stillness.json.

    fluid-streams open-loop --task two_objects --objective sides --episodes 4 13 15 26 --steps 400

`--objective sides` (two_objects only) counts instead how far each sphere is short of its side (x <= 15 for
sphere 1, x >= 85 for sphere 2), beyond `margin` units, at every step: can any sequence of outputs bring a pair
that the policy does not, past each other and onto their sides? Writes results/open_loop/two_objects_sides.json.

    fluid-streams open-loop --task move --objective excess --episodes 0 2 3 9 --steps 350 --settle-steps 250

`--objective excess` (one-sphere tasks) weighs the path excess itself, as `fluid-streams eval` measures it (the
whole path against the straight line from its first point to its last, in %), and the straying only from step
`settle_steps` on, by when the sphere should have arrived: how straight can any sequence of outputs bring a
sphere to its goal and hold it there? Its reported max distance counts from step `settle_steps` on too. Run with
`--iterations 40 --lr 0.01` (models/EXPERIMENTS.md): over 600 steps at the default lr of 0.05 the optimiser
diverges. Writes results/open_loop/<task>_excess.json.
"""

from __future__ import annotations

import json
import pathlib
import time
from typing import Literal

import torch
import tyro

import sim
from models import metrics
from models.evaluate import EVAL_SEED, RESULTS_DIR, rollout, start_state
from models.losses import step_length
from models.pretrained import load_pretrained
from models.tasks import Episodes, get_task, sample_episodes
from sim.rollout import advance


def held_positions(world: sim.World, episodes: Episodes, logits: torch.Tensor) -> torch.Tensor:
    """The spheres' positions after each step under outputs sigmoid(logits) [B, T, G, G]: [B, T, K, 3]."""
    state = start_state(world, episodes)
    positions = []
    for k in range(logits.shape[1]):
        state = advance(world, state, torch.sigmoid(logits[:, k]), recompute=True)
        positions.append(state.positions)
    return torch.stack(positions, dim=1)


def straying_loss(distances: torch.Tensor, margin: float) -> torch.Tensor:
    """Per episode, mean over steps of max(d - margin, 0)^2 plus 1% of d^2 (a pull towards the goal inside)."""
    return (torch.relu(distances - margin) ** 2 + 0.01 * distances**2).mean(dim=(1, 2))  # [B]


def sides_loss(positions: torch.Tensor, margin: float) -> torch.Tensor:
    """Two objects, per episode: mean over steps of each sphere's shortfall of its side squared, the side taken
    `margin` units further out (sphere 1: x <= LEFT_SIDE - margin, sphere 2: x >= RIGHT_SIDE + margin)."""
    x = positions[..., 0]  # [B, T, 2]
    short = torch.stack([x[..., 0] - (metrics.LEFT_SIDE - margin), (metrics.RIGHT_SIDE + margin) - x[..., 1]], -1)
    return (torch.relu(short) ** 2).sum(dim=-1).mean(dim=1)  # [B]


def path_after(positions: torch.Tensor, settle_steps: int) -> torch.Tensor:
    """[B]: the length of the spheres' path [B, T, K, 3] from step `settle_steps` on, summed over the spheres.

    Measured as metrics.path_excess_percent measures a path, step by step; smoothed at rest (sqrt(|dx|^2 + 1e-12))
    so that a sphere at rest has a gradient.
    """
    held = positions[:, settle_steps:]  # [B, T - settle_steps, K, 3]
    return step_length(held[:, :-1], held[:, 1:]).sum(dim=(1, 2))


def path_excess_percent(start: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """[B]: metrics.path_excess_percent of the path from `start` [B, K, 3] through `positions` [B, T, K, 3],
    summed over the spheres, its step lengths smoothed at rest (losses.step_length)."""
    path = torch.cat([start[:, None], positions], dim=1)  # [B, T + 1, K, 3]
    length = step_length(path[:, :-1], path[:, 1:]).sum(dim=1)  # [B, K]
    straight = (path[:, -1] - path[:, 0]).norm(dim=-1).clamp_min(1e-6)  # [B, K]
    return (100.0 * (length / straight - 1.0)).sum(dim=1)


def main(
    task: str = "keep",
    episodes: tuple[int, ...] = (0,),
    steps: int = 250,
    iterations: int = 30,
    lr: float = 0.05,
    margin: float = 2.5,
    objective: Literal["straying", "stillness", "excess", "sides"] = "straying",
    settle_steps: int = 50,
    policy: str = "",
    resolution: int = 32,
    seed: int = EVAL_SEED,
    threads: int = 2,
    out: str = "",
) -> dict:
    """Optimise open-loop emitter outputs for some evaluation episodes of a task, from a policy's rollout.

    Args:
        task: a one-sphere task (keep, keep_wind, move, move_wind, energy); two_objects for "sides".
        episodes: indices into the task's 100 seeded evaluation episodes.
        steps: episode length to optimise.
        iterations: Adam steps.
        lr: Adam learning rate on the outputs' logits.
        margin: distance to the goal (domain units) from which straying is penalised; for "sides", how far
            beyond its side a sphere is asked to go.
        objective: "straying" (distance beyond the margin), "stillness" (that plus the path length travelled
            after `settle_steps`), "excess" (the path excess in %, plus the distance beyond the margin from
            `settle_steps` on) or "sides" (two_objects: each sphere's shortfall of its side).
        settle_steps: steps at the start whose motion the path after settling leaves out (the stillness term;
            reported for the one-sphere objectives), and whose straying the excess objective leaves out.
        policy: warm-start policy (pretrained name or directory); "" uses the task's.
        resolution: simulation grid (the evaluation's 32).
        seed: the evaluation's episode seed.
        threads: torch CPU threads.
        out: output JSON; "" -> results/open_loop/<task>.json.
    """
    spec = get_task(task)
    if objective == "sides" and spec.kind != "two_objects":
        raise ValueError(f"the sides objective is the two_objects task's, not '{task}''s")
    if objective != "sides" and spec.eval.num_spheres != 1:
        raise ValueError(
            f"the {objective} objective takes one-sphere tasks, '{task}' has {spec.eval.num_spheres} "
            "(two_objects: --objective sides)"
        )
    drawn_all = sample_episodes(
        spec.eval, 100, torch.Generator().manual_seed(seed), sim.SimConfig(resolution=resolution)
    )
    if not episodes or min(episodes) < 0 or max(episodes) >= drawn_all.goals.shape[0]:
        raise ValueError(f"episodes must be indices in 0..{drawn_all.goals.shape[0] - 1}, got {list(episodes)}")
    if steps < 1 or iterations < 0 or lr <= 0 or margin < 0:
        raise ValueError("steps must be >= 1, iterations >= 0, lr > 0 and margin >= 0")
    if objective != "sides" and not 0 <= settle_steps < steps - 1:
        raise ValueError(f"settle_steps must be in [0, steps - 1) = [0, {steps - 1}), got {settle_steps}")
    torch.set_num_threads(threads)
    drawn = drawn_all.select(torch.tensor(episodes))
    world = sim.World(
        sim.SimConfig(resolution=resolution, smoke=False), batch_size=len(episodes), num_spheres=spec.eval.num_spheres
    )
    net = load_pretrained(policy or spec.policy)
    _, policy_outputs = rollout(net, world, drawn, steps)  # [B, T, G, G]
    logits = torch.logit(policy_outputs.clamp(1e-3, 1 - 1e-3)).requires_grad_(True)
    optimiser = torch.optim.Adam([logits], lr=lr)
    goals = drawn.goals.to(world.device, world.dtype)
    start = drawn.positions.to(world.device, world.dtype)
    began, history, paths, excesses = time.monotonic(), [], [], []
    for iteration in range(iterations + 1):
        positions = held_positions(world, drawn, logits)  # [B, T, K, 3]
        if objective == "sides":
            history.append([[round(x, 2) for x in pair] for pair in positions.detach()[:, -1, :, 0].tolist()])
            print(f"iteration {iteration:3d}  final x of spheres 1 and 2 {history[-1]}", flush=True)
            loss = sides_loss(positions, margin)
        else:
            distances = (positions - goals[:, None]).norm(dim=-1)  # [B, T, 1]
            if objective == "excess":
                distances = distances[:, settle_steps:]  # the way there is the excess term's
            path = path_after(positions, settle_steps)  # [B]
            excess = path_excess_percent(start, positions)  # [B]
            history.append([round(d, 2) for d in distances.detach().amax(dim=(1, 2)).tolist()])
            paths.append([round(p, 3) for p in path.detach().tolist()])
            excesses.append([round(e, 2) for e in excess.detach().tolist()])
            print(
                f"iteration {iteration:3d}  max distance {history[-1]}  path after settling {paths[-1]}  "
                f"path excess % {excesses[-1]}",
                flush=True,
            )
            loss = straying_loss(distances, margin)
            if objective == "stillness":
                loss = loss + path
            elif objective == "excess":
                loss = loss + excess
        if iteration == iterations:
            break
        optimiser.zero_grad()
        loss.sum().backward()
        torch.nn.utils.clip_grad_norm_([logits], 10.0)  # the rollout's gradient can spike; Adam rescales anyway
        optimiser.step()
    result = {
        "task": task,
        "policy": policy or spec.policy,
        "episodes": list(episodes),
        "goals": drawn.goals.tolist() if objective == "sides" else drawn.goals[:, 0].tolist(),
        "steps": steps,
        "iterations": iterations,
        "lr": lr,
        "margin": margin,
        "objective": objective,
        "settle_steps": settle_steps,
        "resolution": resolution,
        "wall_seconds": round(time.monotonic() - began, 1),
        "optimised_volume": torch.sigmoid(logits.detach()).mean(dim=(1, 2, 3)).tolist(),
    }
    if objective == "sides":
        on_sides = [[x1 <= metrics.LEFT_SIDE and x2 >= metrics.RIGHT_SIDE for x1, x2 in xs] for xs in history]
        result |= {
            "policy_final_x": history[0],
            "optimised_final_x": history[-1],
            "policy_on_their_sides": on_sides[0],
            "optimised_on_their_sides": on_sides[-1],
            "final_x_by_iteration": history,
        }
    else:
        result |= {
            "policy_max_distance": history[0],
            "optimised_max_distance": history[-1],
            "held_within_5": [d < metrics.WITHIN for d in history[-1]],
            "max_distance_by_iteration": history,
            "policy_path_after_settling": paths[0],
            "optimised_path_after_settling": paths[-1],
            "path_after_settling_by_iteration": paths,
            "policy_path_excess_percent": excesses[0],
            "optimised_path_excess_percent": excesses[-1],
            "path_excess_percent_by_iteration": excesses,
        }
    suffix = "" if objective == "straying" else f"_{objective}"
    out_path = pathlib.Path(out) if out else RESULTS_DIR / "open_loop" / f"{task}{suffix}.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    tyro.cli(main)
