"""Test-time symmetrisation: a policy averaged over the symmetries of its task.

The scene is symmetric under the eight rotations and reflections of the square table (the dihedral group D4):
mirror x, mirror y, swap x and y, and their compositions. A task keeps a symmetry when the transformed goals are
the task's goals again, possibly with the spheres relabelled: random goals in the square goal box keep all
eight; two_objects' goals (-10, 50, 20) and (110, 50, 20) keep four (mirroring x swaps the spheres' roles).

A trained policy need not respect these symmetries (two_objects' sphere 1 reaches its side less often than
sphere 2). `SymmetrisedPolicy` runs one copy of the policy per symmetry on the transformed observations, each
with its own hidden state, maps each copy's emitter outputs back to the table and averages them: the averaged
policy is equivariant by construction, at the cost of one policy call per symmetry (the simulator step costs
far more at 32^3).

    fluid-streams symmetrise --policy keep_e20 --task keep --export keep_e20_sym   # a new pretrained policy
"""

from __future__ import annotations

import dataclasses
import itertools

import torch
import tyro
from torch import nn


@dataclasses.dataclass(frozen=True)
class Symmetry:
    """One element of D4 and the sphere relabelling it needs: state -> mirror_x(mirror_y(swap_xy(state)))."""

    swap_xy: bool  # exchange the x and y axes (applied first)
    mirror_x: bool  # x -> domain_size - x
    mirror_y: bool  # y -> domain_size - y
    spheres: tuple[int, ...]  # sphere k of the transformed state is sphere spheres[k] of the original


def _transform_vectors(v: torch.Tensor, s: Symmetry, domain_size: float, is_position: bool) -> torch.Tensor:
    """v [B, K, 3] in the table's frame -> the same vectors in the frame of symmetry s."""
    v = v[:, list(s.spheres)]
    if s.swap_xy:
        v = v[..., [1, 0, 2]]
    sign = torch.ones(3, dtype=v.dtype, device=v.device)
    shift = torch.zeros(3, dtype=v.dtype, device=v.device)
    for axis, mirrored in ((0, s.mirror_x), (1, s.mirror_y)):
        if mirrored:
            sign[axis] = -1.0
            shift[axis] = domain_size if is_position else 0.0
    return v * sign + shift


def _mirrored(u: torch.Tensor, s: Symmetry) -> torch.Tensor:
    """Emitter maps [B, G, G] (i along x) flipped along the axes that s mirrors."""
    dims = [d for d, mirrored in ((-2, s.mirror_x), (-1, s.mirror_y)) if mirrored]
    return u.flip(dims) if dims else u


def _outputs_to_table(u: torch.Tensor, s: Symmetry) -> torch.Tensor:
    """Emitter outputs [B, G, G] (i along x) chosen in the frame of s -> the same emitters on the table."""
    u = _mirrored(u, s)
    return u.transpose(-1, -2) if s.swap_xy else u


def _table_to_outputs(u: torch.Tensor, s: Symmetry) -> torch.Tensor:
    """The inverse of _outputs_to_table: emitter outputs [B, G, G] on the table -> the same in the frame of s."""
    return _mirrored(u.transpose(-1, -2) if s.swap_xy else u, s)


def _flow_to_frame(maps: torch.Tensor, s: Symmetry) -> torch.Tensor:
    """Flow maps [B, bands * 3, G, G] (models.flow_oracle, (x, y, z) per band) on the table -> the same in the frame
    of s: the tiles move as the emitter outputs do, and the components turn with them."""
    b, g = maps.shape[0], maps.shape[-1]
    parts = _table_to_outputs(maps.view(b, -1, 3, g, g), s)  # [B, bands, 3, G, G]
    if s.swap_xy:
        parts = parts[:, :, [1, 0, 2]]
    sign = parts.new_tensor([-1.0 if s.mirror_x else 1.0, -1.0 if s.mirror_y else 1.0, 1.0])
    return (parts * sign[:, None, None]).reshape(b, -1, g, g)


def task_symmetries(num_spheres: int, fixed_goals=None, domain_size: float = 100.0) -> list[Symmetry]:
    """The symmetries of D4 that map a task's goals onto themselves, the identity first.

    fixed_goals: per-sphere goals (K tuples of 3) or None for goals drawn from the symmetric goal box.
    """
    found = []
    for swap_xy, mirror_x, mirror_y in itertools.product((False, True), repeat=3):
        unlabelled = Symmetry(swap_xy, mirror_x, mirror_y, tuple(range(num_spheres)))
        if fixed_goals is None:
            found.append(unlabelled)
            continue
        goals = torch.tensor(fixed_goals, dtype=torch.float64)[None]  # [1, K, 3]
        moved = _transform_vectors(goals, unlabelled, domain_size, is_position=True)[0]  # [K, 3]
        for spheres in itertools.permutations(range(num_spheres)):
            # The policy sees sphere k's goal as fixed_goals[k]: relabel so that moved[spheres] is that again.
            if torch.allclose(moved[list(spheres)], goals[0]):
                found.append(dataclasses.replace(unlabelled, spheres=spheres))
                break
    return found


class SymmetrisedPolicy(nn.Module):
    """policy(positions, velocities, goals, h) -> (outputs, h), averaged over `symmetries`.

    Same call as the wrapped controller; its hidden state stacks one per symmetry: [S * B, C, G, G], C the
    controller's state channels (M_h, its output traces and error averages).
    """

    def __init__(self, policy: nn.Module, symmetries: list[Symmetry]):
        super().__init__()
        if not symmetries:
            raise ValueError("SymmetrisedPolicy needs at least one symmetry")
        spheres = policy.config.num_spheres
        for s in symmetries:
            if sorted(s.spheres) != list(range(spheres)):
                raise ValueError(f"symmetry {s} does not relabel the policy's {spheres} sphere(s)")
        self.policy = policy
        self.symmetries = list(symmetries)
        self.training_info = getattr(policy, "training_info", {})
        # _transform_vectors for every symmetry at once, as index, sign and shift tables: one batched op per
        # input instead of a few small ones per symmetry, the per-step cost of a held world (the playground).
        size = policy.config.scales.domain_size
        axes = [[1, 0, 2] if s.swap_xy else [0, 1, 2] for s in self.symmetries]
        signs = [[-1.0 if s.mirror_x else 1.0, -1.0 if s.mirror_y else 1.0, 1.0] for s in self.symmetries]
        shifts = [[size if s.mirror_x else 0.0, size if s.mirror_y else 0.0, 0.0] for s in self.symmetries]
        self.register_buffer("_sphere_order", torch.tensor([list(s.spheres) for s in self.symmetries]), False)
        self.register_buffer("_axis_order", torch.tensor(axes), False)  # [S, 3]
        self.register_buffer("_signs", torch.tensor(signs, dtype=torch.float64), False)  # [S, 3]
        self.register_buffer("_shifts", torch.tensor(shifts, dtype=torch.float64), False)  # [S, 3]

    @property
    def config(self):
        """The wrapped controller's ControllerConfig (one object: changing the controller's changes this)."""
        return self.policy.config

    def initial_hidden(self, batch_size: int, device=None, dtype=None) -> torch.Tensor:
        return self.policy.initial_hidden(len(self.symmetries) * batch_size, device=device, dtype=dtype)

    @property
    def sees_flow(self) -> bool:
        return self.policy.sees_flow

    def forward(self, positions, velocities, goals, h, flow=None):
        """positions, velocities, goals: [B, K, 3]; h: [S * B, C, G, G]; flow: None, or flow maps [B, 9, G, G]
        (models.flow_oracle) on the table -> outputs [B, G, G], h."""
        batched = [
            self._in_frames(positions, is_position=True),
            self._in_frames(velocities, is_position=False),
            self._in_frames(goals, is_position=True),
        ]  # 3 x [S * B, K, 3]
        seen = {}  # the controller API's four arguments only, unless the policy sees the fluid
        if flow is not None:
            seen["flow"] = torch.cat([_flow_to_frame(flow, s) for s in self.symmetries])  # [S * B, 9, G, G]
        outputs, h = self.policy(*batched, h, **seen)  # [S * B, G, G]
        per_symmetry = outputs.chunk(len(self.symmetries))
        back = [_outputs_to_table(u, s) for u, s in zip(per_symmetry, self.symmetries)]
        return torch.stack(back).mean(dim=0), h

    def _in_frames(self, v: torch.Tensor, is_position: bool) -> torch.Tensor:
        """v [B, K, 3] on the table -> [S * B, K, 3]: _transform_vectors for each symmetry, concatenated."""
        b, k = v.shape[:2]
        # .to(v): a wrapper built around a controller already on the GPU holds its tables on the CPU.
        spheres = self._sphere_order.to(v.device)[:, None, :, None].expand(-1, b, -1, 3)  # [S, B, K, 3]
        axes = self._axis_order.to(v.device)[:, None, None, :].expand(-1, b, k, -1)  # [S, B, K, 3]
        turned = v[None].expand(len(self.symmetries), -1, -1, -1).gather(2, spheres).gather(3, axes)
        shifts = self._shifts if is_position else torch.zeros_like(self._shifts)  # + 0 as there: -0.0 -> 0.0
        moved = turned * self._signs.to(v)[:, None, None] + shifts.to(v)[:, None, None]
        return moved.reshape(-1, k, 3)

    def shifted_traces(self, h: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """h [S * B, C, G, G] with every copy's output traces moved by `shift` [B, G, G] (on the table), seen in
        that copy's frame (RecurrentConvController.shifted_traces)."""
        frames = torch.cat([_table_to_outputs(shift, s) for s in self.symmetries])  # [S * B, G, G]
        return self.policy.shifted_traces(h, frames)


def main(policy: str, task: str, export: str) -> None:
    """Save `policy` averaged over `task`'s symmetries as models/pretrained/<export>/ (the same weights).

    Args:
        policy: pretrained policy name or directory.
        task: the task whose goals decide the symmetries (keep, move, two_objects, ...).
        export: name of the new pretrained policy.
    """
    from models import pretrained  # here, not at the top: models.pretrained imports this module
    from models.tasks import get_task

    scenario = get_task(task).eval
    net = pretrained.load_controller(policy)
    if isinstance(net, SymmetrisedPolicy):
        raise ValueError(f"policy '{policy}' is averaged over its symmetries already")
    symmetries = task_symmetries(scenario.num_spheres, scenario.fixed_goals, net.config.scales.domain_size)
    target = pretrained.PRETRAINED_DIR / export
    if target.exists():
        raise ValueError(f"{target} exists already; choose another --export name")
    training = {**net.training_info, "symmetrised_from": policy, "symmetrised_for": task}
    pretrained.save_policy(SymmetrisedPolicy(net, symmetries), target, training)
    print(f"saved {export}: {policy} averaged over {len(symmetries)} symmetries of {task}")


if __name__ == "__main__":
    tyro.cli(main)
