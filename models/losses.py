"""The terms of a training episode's loss (paper, eq. (loss), and the shaping terms this project adds).

models.train (`_episode_loss`) computes, over the backpropagated window of N steps of every episode,

    L = |x_N - g|^2 + alpha * sum_k |x_k - g|^2 + beta * sum_k |u_k|^2,   alpha = w / N, w = 1,

summed over spheres and averaged over the batch, plus the shaping terms that the flags below add. The terms with
more to them than a line (the goal error, stillness, passing, flow energy) are functions here; the rest are
written out in `_episode_loss`.
`--distance-norm absolute` replaces |x - g|^2 in both distance terms by |x - g| (not in the paper; smoothed as
sqrt(|x - g|^2 + d^2) - d, d = `--distance-smoothing`, 0.1 units by default, so that its gradient stays finite):
the square's gradient fades with the error, so against an approach of tens of units a held sphere's wandering by
a unit or two costs next to nothing, and that wandering is most of the shipped move's path excess (README,
Results); the norm pulls as hard at one unit from the goal as at forty. A larger d makes the pull fade within
about d units of the goal, as the square's does everywhere, so that a held sphere is not pulled at full strength
back and forth across its goal.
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
`--straightness S` adds S * (sum_k |x_k - x_{k-1}| - |x_N - x_0|) per sphere, x_0 its position at the window's
start (not in the paper; 0 by default): the window's detour, the path excess in units. Unlike the stillness
term it does not charge a sphere for moving straight, at its goal or far from it, only for turning, and it
counts everywhere: after arriving, the shipped move's spheres still close in on their goals for about 100 steps
along curved paths (4.0 units, median, where 2.4 would do), then drift while held (2.8 units).
`--passing P` adds (P / N) * sum_k max(W - s_k, 0)^2 per pair of spheres not yet past each other, W =
`--passing-width`, s_k their separation across x (in y and z; not in the paper; 0 by default): two_objects fails
mostly where the spheres start crossed and head-on, less than a diameter apart in y, and its distance terms pull
each sphere straight at the other, so nothing in the loss asks for the detour that lets them pass. A pair counts
while the sphere bound left (the lower goal x) stands right of the other, fading out over a diameter once it has
passed; that weight passes no gradient, so the term asks the pair to step aside, not to back away from each
other.
`--ceiling C --ceiling-height H` adds (C / N) * sum_k max(z_k - H, 0)^2 per sphere (not in the paper; 0 by
default): in most of two_objects' failures a sphere is lifted above the goal box and held up there by the flow
built under it, and the goal error's pull on z, 2 (z - g_z), is outweighed by its pull across the table until
the sphere is already high.
`--flow-energy F` adds (F / N) * sum_k flow_energy_term (not in the paper; 0 by default): the mean square of the
fluid's velocity less the wind's over the domain, in units of the fastest jet's. With its fluid set at rest
mid-episode the shipped two_objects brings both spheres to their side in 95% of the episodes, not 86% (README,
Results): the flow built by the episode's first part, which the policy cannot see, holds the sphere left behind.
The emission penalty charges a jet while it blows; this term charges the flow it leaves for as long as it lasts.
`--goal-error side` (two objects only; not in the paper) replaces |x_k - g|^2 in both distance terms by the
square of how far a sphere still stands from beyond its side line, max(x - (15 - m), 0) for the sphere whose goal
is left and max((85 + m) - x, 0) for the other, m = `--side-margin`: the task counts only whether each sphere
ends on its side (models.metrics.on_its_side), and its goals lie off the table, where no jet reaches, so the
squared distance keeps asking for a delivered sphere to be held at a point it cannot be held at, while the other
still needs pushing.
"""

from __future__ import annotations

import torch

import sim
from models.metrics import LEFT_SIDE, RIGHT_SIDE
from models.train_config import TrainConfig
from sim.wind import uniform_wind


def goal_error_term(positions: torch.Tensor, goals: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """[B, K]: the loss's distance term per sphere, squared_goal_error or (cfg.distance_norm "absolute") its
    square root, smoothed within about cfg.distance_smoothing units of zero."""
    squared = squared_goal_error(positions, goals, cfg)
    if cfg.distance_norm == "squared":
        return squared
    smoothing = cfg.distance_smoothing
    return (squared + smoothing**2).sqrt() - smoothing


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


def step_length(before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
    """|after - before| per sphere, [..., K] for positions [..., K, 3], smoothed at zero (sqrt(|dx|^2 + 1e-12)) so
    that a sphere at rest has a gradient."""
    return (((after - before) ** 2).sum(dim=-1) + 1e-12).sqrt()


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
