"""The paper's control tasks as presets: how each draws its episodes, which policy serves it, its loss weight.

Goals lie where a user can drag one in the playground: x, y in [15, 85], z in [15, 50]. Starts are on the
table (resting, z = radius), at the goal, or in the air, at rest or moving. The wind is constant through an
episode, unobserved, of random horizontal direction and magnitude up to a fraction of the max emitter speed.

move and move_wind are served by one policy ("move"), trained on the union of the keep and move scenarios (GENERAL);
keep and keep_wind by "keep", a specialist trained on keep episodes only (KEEP); energy by "energy", the move
policy with its emitters gated off far from the sphere (models.reach); two_objects by its own policy. Each shipped
policy is averaged over its task's symmetries (models.symmetry); the README's Training section gives every one's
lineage and commands, its Results section why each was chosen.
"""

from __future__ import annotations

import dataclasses
import math

import torch

import sim

GOAL_LOW = (15.0, 15.0, 15.0)  # goal box, domain units
GOAL_HIGH = (85.0, 85.0, 50.0)
TABLE_MARGIN = 10.0  # table starts keep the sphere's centre this far from the table's edges
MAX_START_SPEED = 1.0  # moving starts: each velocity component uniform in +-this (units / time)
AIR_HEIGHT = (15.0, 60.0)  # in-the-air starts: centre height range
HEAD_ON_GAP = 20.0  # two spheres (radius 10) closer than this in y cannot pass in x without one stepping aside


@dataclasses.dataclass(frozen=True)
class Scenario:
    """How the initial conditions of a task's episodes are drawn."""

    num_spheres: int = 1  # K
    start_table: float = 1.0  # share of episodes starting at rest on the table, at random x, y
    start_goal: float = 0.0  # share starting at the goal, at rest (keep)
    start_air: float = 0.0  # share starting in the air at random, moving at up to MAX_START_SPEED
    fixed_goals: tuple[tuple[float, float, float], ...] | None = None  # per sphere; None: random goals
    wind_fraction: float = 0.0  # largest wind as a fraction of max_emitter_speed (0.2: the paper's 20%)
    wind_share: float = 1.0  # share of episodes with wind (the others have none)
    high_goal_share: float = 0.0  # share of episodes whose goal z is drawn from the upper half of the range only
    crossed_share: float | None = None  # two spheres: share starting crossed (x1 > x2); None: as drawn (~half)
    head_on_share: float = 0.0  # two spheres: share whose sphere 2 is moved to within HEAD_ON_GAP of sphere 1 in y
    # random goals from the goal box widened by this in x, y and at the top (units), so that in training the
    # evaluated box's edges are not the edges of what the policy has seen
    goal_margin: float = 0.0


@dataclasses.dataclass(frozen=True)
class Task:
    """One evaluated task: its episodes, the policy that serves it and how that policy is trained."""

    name: str
    kind: str  # metric set: "keep" (within 5 at every step), "move", "two_objects"
    eval: Scenario  # the episodes it is evaluated on
    policy: str  # the pretrained policy that serves it (models/pretrained/<policy>)
    train: Scenario  # the episodes its policy is trained on
    beta: float = 0.001  # weight of the emitted energy in the loss
    init_from: str | None = None  # pretrained policy to fine-tune from (energy: "move")


# One policy for keep / move, with and without wind: every start kind, wind in half of the episodes.
GENERAL = Scenario(start_table=0.5, start_goal=0.25, start_air=0.25, wind_fraction=0.2, wind_share=0.5)
AT_GOAL = Scenario(start_table=0.0, start_goal=1.0)  # keep: every episode starts at rest at its goal
# The keep specialist's training mix: keep episodes, wind in half of them.
KEEP = dataclasses.replace(AT_GOAL, wind_fraction=0.2, wind_share=0.5)
TWO_GOALS = ((-10.0, 50.0, 20.0), (110.0, 50.0, 20.0))

TASKS: dict[str, Task] = {
    t.name: t
    for t in [
        Task("keep", "keep", AT_GOAL, "keep", KEEP, init_from="energy_2000"),
        Task(
            "keep_wind", "keep", dataclasses.replace(AT_GOAL, wind_fraction=0.2), "keep", KEEP, init_from="energy_2000"
        ),
        Task("move", "move", Scenario(), "move", GENERAL),
        Task("move_wind", "move", Scenario(wind_fraction=0.2), "move", GENERAL),
        Task(
            "two_objects",
            "two_objects",
            Scenario(num_spheres=2, fixed_goals=TWO_GOALS),
            "two_objects",
            Scenario(num_spheres=2, fixed_goals=TWO_GOALS, start_table=0.8, start_air=0.2),
        ),
        Task("energy", "move", Scenario(), "energy", GENERAL, beta=0.02, init_from="move"),
    ]
}


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task '{name}'; choose one of {sorted(TASKS)}")
    return TASKS[name]


@dataclasses.dataclass(frozen=True)
class Episodes:
    """Initial conditions of B episodes.

    positions, velocities, goals: [B, K, 3] (domain units, units / time); wind: [B, 2] (units / time).
    """

    positions: torch.Tensor
    velocities: torch.Tensor
    goals: torch.Tensor
    wind: torch.Tensor

    def select(self, index) -> Episodes:
        """The episodes at `index` (a slice, or a tensor of indices) along the batch axis."""
        return Episodes(*(getattr(self, field.name)[index] for field in dataclasses.fields(self)))


def _uniform(shape, low, high, generator) -> torch.Tensor:
    low, high = torch.as_tensor(low, dtype=torch.float64), torch.as_tensor(high, dtype=torch.float64)
    return low + (high - low) * torch.rand(shape, generator=generator, dtype=torch.float64)


def _apart(points: torch.Tensor, draw, radius: float, chosen: torch.Tensor | None = None) -> torch.Tensor:
    """points [B, K, D] with the `chosen` episodes ([B] bool; None: all) whose spheres overlap (centres closer
    than 2 radii + 1) replaced by draw(n) [n, K, D] until none does. Episodes not chosen draw nothing."""
    chosen = torch.ones(points.shape[0], dtype=torch.bool) if chosen is None else chosen
    eye = torch.eye(points.shape[1], dtype=points.dtype) * 1e9
    for _ in range(1000):
        gap = (points[:, :, None] - points[:, None]).norm(dim=-1) + eye  # [B, K, K]
        overlapping = (gap < 2 * radius + 1.0).any(dim=(1, 2)) & chosen
        if not overlapping.any():
            return points
        points[overlapping] = draw(int(overlapping.sum()))
    raise ValueError(f"could not place {points.shape[1]} spheres of radius {radius} apart in 1000 draws")


def _table_positions(batch, spheres, radius, domain_size, generator) -> torch.Tensor:
    """Resting starts [B, K, 3]; spheres of one episode are redrawn until none overlap."""
    low, high = TABLE_MARGIN, domain_size - TABLE_MARGIN
    xy = _apart(
        _uniform((batch, spheres, 2), low, high, generator),
        lambda n: _uniform((n, spheres, 2), low, high, generator),
        radius,
    )
    z = torch.full((batch, spheres, 1), float(radius), dtype=xy.dtype)
    return torch.cat([xy, z], dim=-1)


def _air_positions(batch, spheres, domain_size, generator) -> torch.Tensor:
    """In-the-air starts [B, K, 3]: x, y kept 5 units further in than table starts, heights in AIR_HEIGHT."""
    low, high = TABLE_MARGIN + 5, domain_size - TABLE_MARGIN - 5
    return torch.cat(
        [_uniform((batch, spheres, 2), low, high, generator), _uniform((batch, spheres, 1), *AIR_HEIGHT, generator)],
        dim=-1,
    )


def _head_on(positions, in_air, share: float, radius: float, domain_size: float, generator) -> torch.Tensor:
    """positions [B, 2, 3] with a share of the episodes' sphere 2 moved in y to within HEAD_ON_GAP of sphere 1,
    inside its start kind's range (in_air [B]); an episode where that would overlap the spheres keeps its draw."""
    b = positions.shape[0]
    chosen = torch.rand(b, generator=generator, dtype=torch.float64) < share
    offset = _uniform((b,), -HEAD_ON_GAP, HEAD_ON_GAP, generator)
    margin = torch.where(in_air, TABLE_MARGIN + 5, TABLE_MARGIN)
    y = torch.maximum(torch.minimum(positions[:, 0, 1] + offset, domain_size - margin), margin)
    moved = positions.clone()
    moved[:, 1, 1] = y
    apart = (moved[:, 0] - moved[:, 1]).norm(dim=-1) >= 2 * radius + 1.0
    return torch.where((chosen & apart)[:, None, None], moved, positions)


def random_pushes(shape, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    """Velocity kicks [B, K, 3] for shape (B, K) (float64): directions uniform on the sphere, speeds uniform in
    [low, high] (units / time), for training and testing recovery from a disturbance."""
    direction = torch.randn(tuple(shape) + (3,), generator=generator, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return direction * _uniform(tuple(shape) + (1,), low, high, generator)


def pushed(state: sim.SimState, push: torch.Tensor) -> sim.SimState:
    """The state with `push` [B, K, 3] (units / time, e.g. from random_pushes) added to its spheres' velocities."""
    return dataclasses.replace(state, velocities=state.velocities + push.to(state.velocities))


def starts_crossed(positions: torch.Tensor) -> torch.Tensor:
    """[B] bool: two spheres at positions [B, 2, 3] stand crossed, sphere 1 right of sphere 2 (x1 > x2), so that
    on the way to the two objects' goals (sphere 1 left, sphere 2 right) their paths cross."""
    return positions[:, 0, 0] > positions[:, 1, 0]


def starts_head_on(positions: torch.Tensor) -> torch.Tensor:
    """[B] bool: two spheres at positions [B, 2, 3] stand less than HEAD_ON_GAP apart in y, so that if crossed
    one must step aside or over for the other to pass."""
    return (positions[:, 0, 1] - positions[:, 1, 1]).abs() < HEAD_ON_GAP


def sample_episodes(
    scenario: Scenario, batch_size: int, generator: torch.Generator, sim_cfg: sim.SimConfig | None = None
) -> Episodes:
    """Draw B episodes' initial conditions (float64 on the CPU; move them to the world's dtype/device).

    sim_cfg supplies the sphere radius, the table size and the largest wind (default sim.SimConfig()).
    """
    sim_cfg = sim_cfg or sim.SimConfig()
    sphere_radius, domain_size = sim_cfg.sphere_radius, sim_cfg.domain_size
    b, k = batch_size, scenario.num_spheres
    if not 0.0 <= scenario.high_goal_share <= 1.0:
        raise ValueError(f"high_goal_share must be in [0, 1], got {scenario.high_goal_share}")
    if scenario.crossed_share is not None and not (k == 2 and 0.0 <= scenario.crossed_share <= 1.0):
        raise ValueError(f"crossed_share needs two spheres and a share in [0, 1], got {scenario.crossed_share} for {k}")
    if scenario.head_on_share and not (k == 2 and 0.0 <= scenario.head_on_share <= 1.0):
        raise ValueError(f"head_on_share needs two spheres and a share in [0, 1], got {scenario.head_on_share} for {k}")
    margin = scenario.goal_margin
    goal_low = (GOAL_LOW[0] - margin, GOAL_LOW[1] - margin, GOAL_LOW[2])
    goal_high = (GOAL_HIGH[0] + margin, GOAL_HIGH[1] + margin, GOAL_HIGH[2] + margin)
    inside = min(goal_low) >= sphere_radius and max(goal_high) <= domain_size - sphere_radius
    if not (margin == 0 or (margin > 0 and inside)):
        raise ValueError(
            f"goal_margin must be >= 0 and keep every goal a sphere radius inside the domain, got {margin}"
        )
    if margin and scenario.fixed_goals is not None:
        raise ValueError(f"goal_margin widens the box of random goals; this scenario's goals are fixed, got {margin}")
    if scenario.fixed_goals is not None:
        if len(scenario.fixed_goals) != k:
            raise ValueError(f"scenario has {k} spheres but {len(scenario.fixed_goals)} fixed goals")
        goals = torch.tensor(scenario.fixed_goals, dtype=torch.float64).expand(b, k, 3).clone()
    else:
        goals = _uniform((b, k, 3), goal_low, goal_high, generator)
        if scenario.high_goal_share > 0:  # folding the lower half of z onto the upper keeps those goals uniform
            low, high = goal_low[2], goal_high[2]
            middle = (low + high) / 2
            high_goal = torch.rand(b, generator=generator, dtype=torch.float64) < scenario.high_goal_share
            folded = torch.where(goals[..., 2] < middle, goals[..., 2] + (middle - low), goals[..., 2])
            goals[..., 2] = torch.where(high_goal[:, None], folded, goals[..., 2])

    shares = torch.tensor([scenario.start_table, scenario.start_goal, scenario.start_air], dtype=torch.float64)
    if (shares < 0).any() or shares.sum() <= 0:
        raise ValueError(f"start shares must be >= 0 and not all zero, got {shares.tolist()}")
    kind = torch.multinomial(shares, b, replacement=True, generator=generator)  # [B]: 0 table, 1 goal, 2 air

    table = _table_positions(b, k, sphere_radius, domain_size, generator)
    air = _air_positions(b, k, domain_size, generator)
    # Only the episodes that start in the air redraw overlapping spheres, so that scenarios without air starts
    # (every evaluation of two objects) draw the same episodes as before air starts took several spheres.
    air = _apart(air, lambda n: _air_positions(n, k, domain_size, generator), sphere_radius, chosen=kind == 2)
    air_velocity = _uniform((b, k, 3), -MAX_START_SPEED, MAX_START_SPEED, generator)
    select = kind[:, None, None]
    positions = torch.where(select == 0, table, torch.where(select == 1, goals, air))
    velocities = torch.where(select == 2, air_velocity, torch.zeros_like(air_velocity))

    speed = _uniform((b,), 0.0, scenario.wind_fraction * sim_cfg.max_emitter_speed, generator)
    speed = speed * (torch.rand(b, generator=generator, dtype=torch.float64) < scenario.wind_share)
    angle = _uniform((b,), 0.0, 2 * math.pi, generator)
    wind = torch.stack([speed * torch.cos(angle), speed * torch.sin(angle)], dim=-1)
    if scenario.crossed_share is not None:  # drawn last, so the episodes are otherwise those drawn without it
        crossed = torch.rand(b, generator=generator, dtype=torch.float64) < scenario.crossed_share
        swap = (crossed != starts_crossed(positions))[:, None, None]  # [B, 1, 1]
        positions = torch.where(swap, positions.flip(1), positions)
        velocities = torch.where(swap, velocities.flip(1), velocities)
    if scenario.head_on_share:  # drawn after the order, so the crossed share holds and nothing before it changes
        positions = _head_on(positions, kind == 2, scenario.head_on_share, sphere_radius, domain_size, generator)
    return Episodes(positions=positions, velocities=velocities, goals=goals, wind=wind)
