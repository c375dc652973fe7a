"""Start states taken from a policy's own unfinished episodes, to train it where it fails.

    fluid-streams start-pool --policy two_objects --task two_objects --out runs/two_objects_pool/pool.pt
    fluid-streams train --task two_objects --start-pool runs/two_objects_pool/pool.pt --pool-share 0.5 ...

The shipped two_objects policy delivers a lone sphere from still fluid, but not in the flow that the first part
of its episode leaves behind, which it cannot see: `fluid-streams eval --calm-step 320` sets that fluid at rest
and brings both spheres to their side in 96% of the episodes instead of 84% (models/EXPERIMENTS.md, "A deeper
controller"). Ordinary training windows seldom start in such flow. A start pool holds the full state (fluid,
spheres, wind, goals) of the policy's own episodes at chosen steps where the task is not done yet; training with
`--start-pool` begins a share of its windows there.

The episodes are drawn from the task's training mix with the pool's own seed, never the evaluation's.
At 32^3 a state takes 0.4 MiB (the README's pool: 338 states, 131 MiB), so pools are not committed: their
command rebuilds them.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import torch
import tyro

import sim
from models import metrics
from models.evaluate import EVAL_SEED, start_state
from models.flow_oracle import flow_inputs
from models.pretrained import load_pretrained
from models.tasks import get_task, sample_episodes

STATE_FIELDS = ("positions", "velocities", "velocity_x", "velocity_y", "velocity_z", "wind")  # of sim.SimState


@dataclasses.dataclass(frozen=True)
class StartPool:
    """P saved states of episodes with K spheres at resolution N.

    positions, velocities, goals: [P, K, 3] (units, units / time). velocity_x: [P, N+1, N, N],
    velocity_y: [P, N, N+1, N], velocity_z: [P, N, N, N+1]: the fluid on the faces (units / time).
    wind: [P, 2] (units / time). step: [P] int64, the step of its episode each state was taken at.
    solved: [P] bool, whether the collecting policy went on to finish that episode by its last step.
    """

    positions: torch.Tensor
    velocities: torch.Tensor
    goals: torch.Tensor
    velocity_x: torch.Tensor
    velocity_y: torch.Tensor
    velocity_z: torch.Tensor
    wind: torch.Tensor
    step: torch.Tensor
    solved: torch.Tensor

    def __len__(self) -> int:
        return self.positions.shape[0]

    @property
    def resolution(self) -> int:
        return self.velocity_x.shape[-1]

    def start(self, world: sim.World, index: torch.Tensor) -> tuple[sim.SimState, torch.Tensor]:
        """The states at `index` [B] as the world's (its dtype and device), and their goals [B, K, 3]."""
        if self.resolution != world.cfg.resolution or self.positions.shape[1] != world.num_spheres:
            raise ValueError(
                f"the start pool holds {self.positions.shape[1]}-sphere states at {self.resolution}^3, the world "
                f"runs {world.num_spheres} sphere(s) at {world.cfg.resolution}^3"
            )
        to_world = lambda name: getattr(self, name)[index].to(world.device, world.dtype)  # noqa: E731
        state = world.reset(positions=to_world("positions"), velocities=to_world("velocities"), wind=to_world("wind"))
        fluid = {name: to_world(name) for name in ("velocity_x", "velocity_y", "velocity_z")}
        return dataclasses.replace(state, **fluid), to_world("goals")


FIELDS = tuple(field.name for field in dataclasses.fields(StartPool))


def unfinished(positions: torch.Tensor, goals: torch.Tensor, kind: str) -> torch.Tensor:
    """[B] bool for positions and goals [B, K, 3]: two_objects, not both spheres on their side yet; the other
    tasks, some sphere WITHIN units or more from its goal."""
    if kind == "two_objects":
        return ~metrics.on_their_sides(positions[:, None])
    return ((positions - goals).norm(dim=-1) >= metrics.WITHIN).any(dim=1)


@torch.no_grad()
def collect(policy, world: sim.World, episodes, kind: str, save_steps: list[int], episode_steps: int) -> StartPool:
    """Run the episodes (as many as the world's batch) for episode_steps steps; keep the states at save_steps
    where the task is unfinished, each marked with whether the episode was finished by its end."""
    goals = episodes.goals.to(world.device, world.dtype)
    state = start_state(world, episodes)
    h = policy.initial_hidden(world.batch_size)
    taken = []  # (step, kept [B] bool, the state's fields at that step)
    for step in range(episode_steps + 1):
        if step in save_steps:
            keep = unfinished(state.positions, goals, kind)
            fields = {name: getattr(state, name) for name in STATE_FIELDS}
            taken.append((step, keep, fields))
        if step < episode_steps:
            u, h = policy(state.positions, state.velocities, goals, h, **flow_inputs(policy, world, state))
            state = world.step(state, u)
    solved = ~unfinished(state.positions, goals, kind)
    parts = {name: [] for name in FIELDS}
    for step, keep, fields in taken:
        for name, value in fields.items():
            parts[name].append(value[keep].float().cpu())
        parts["goals"].append(goals[keep].float().cpu())
        parts["step"].append(torch.full((int(keep.sum()),), step, dtype=torch.int64))
        parts["solved"].append(solved[keep].cpu())
    return StartPool(**{name: torch.cat(values) for name, values in parts.items()})


def save(pool: StartPool, path: pathlib.Path, info: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({**{name: getattr(pool, name) for name in FIELDS}, "info": json.dumps(info)}, tmp)
    tmp.replace(path)


def load(path: str | pathlib.Path) -> StartPool:
    """A pool saved by `save`, loaded with weights_only=True; a clear ValueError for a missing or corrupt file."""
    path = pathlib.Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        pool = StartPool(**{name: data[name] for name in FIELDS})
        size = len(pool)
        if size == 0 or any(getattr(pool, name).shape[0] != size for name in FIELDS):
            raise ValueError(f"fields of unequal or zero length: {[getattr(pool, n).shape[0] for n in FIELDS]}")
    except FileNotFoundError as err:
        raise ValueError(f"no start pool at {path}: build one with `fluid-streams start-pool`") from err
    except Exception as err:  # torch.load raises many kinds for a corrupt file
        raise ValueError(f"start pool {path} is corrupt or not a start pool: {err!r}") from err
    return pool


def main(
    policy: str,
    task: str,
    out: str,
    episodes: int = 192,
    save_steps: tuple[int, ...] = (240, 320, 400),
    episode_steps: int = 600,
    crossed_share: float | None = 0.75,
    seed: int = 1,
    batch_size: int = 96,
    resolution: int = 32,
    threads: int = 2,
) -> None:
    """Build a start pool from `policy`'s own episodes of `task` and save it to `out`.

    Args:
        policy: pretrained policy name or directory that plays the episodes.
        task: whose training mix of starts the episodes are drawn from (keep, move, two_objects, ...).
        out: file to write (a .pt of tensors, loaded with weights_only=True).
        episodes: how many episodes to play (a multiple of batch_size).
        save_steps: steps at which each unfinished episode's state is kept.
        episode_steps: how long each episode runs, to mark whether it was finished by then.
        crossed_share: two_objects: share of crossed starts (None: as drawn, about half).
        seed: seeds the episodes; not the evaluation's seed.
        batch_size: episodes simulated at once.
        resolution: simulation grid; training must run at the same.
        threads: torch CPU threads.
    """
    spec = get_task(task)
    if seed == EVAL_SEED:
        raise ValueError(f"seed {EVAL_SEED} draws the evaluation episodes; a start pool must not train on them")
    if episodes < 1 or episodes % batch_size:
        raise ValueError(f"episodes ({episodes}) must be a positive multiple of batch_size ({batch_size})")
    if not save_steps or not all(0 <= s <= episode_steps for s in save_steps):
        raise ValueError(f"save_steps {list(save_steps)} must lie in [0, episode_steps = {episode_steps}]")
    scenario = spec.train
    if spec.kind == "two_objects":
        scenario = dataclasses.replace(scenario, crossed_share=crossed_share)
    torch.set_num_threads(threads)
    net = load_pretrained(policy).eval()
    world = sim.World(
        sim.SimConfig(resolution=resolution, smoke=False), batch_size=batch_size, num_spheres=scenario.num_spheres
    )
    began = time.monotonic()
    generator = torch.Generator().manual_seed(seed)
    drawn = sample_episodes(scenario, episodes, generator, world.cfg)
    pools = [
        collect(net, world, drawn.select(slice(i, i + batch_size)), spec.kind, list(save_steps), episode_steps)
        for i in range(0, episodes, batch_size)
    ]
    pool = StartPool(**{name: torch.cat([getattr(p, name) for p in pools]) for name in FIELDS})
    info = dict(
        policy=policy,
        task=task,
        episodes=episodes,
        save_steps=list(save_steps),
        seed=seed,
        episode_steps=episode_steps,
        crossed_share=crossed_share,
        resolution=resolution,
    )
    save(pool, pathlib.Path(out), info)
    for step in save_steps:
        at = pool.step == step
        solved = pool.solved[at].double().mean().item() if at.any() else float("nan")
        print(f"step {step}: {int(at.sum())} of {episodes} episodes unfinished, {solved:.1%} of them finished later")
    size = pathlib.Path(out).stat().st_size / 2**20
    print(f"saved {len(pool)} states to {out} ({size:.0f} MiB) in {(time.monotonic() - began) / 60:.1f} minutes")


if __name__ == "__main__":
    tyro.cli(main)
