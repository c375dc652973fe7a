"""The calibration numbers quoted in SimConfig and the README: ``python -m sim.calibrate --resolutions 16 32``.

Free fall from z = 30 with every emitter off; the four emitters under a resting, centred sphere at full output
(highest z reached in 200 steps); the same four at a steady 0.5 and 0.6 starting from z = 30 (z after 300 steps);
a lopsided pattern, the four emitters just on the sphere's -x side at full output (x moved in 200 steps); and
the four under the centre at 0.6 with the sphere starting 1 or 4 units off centre in x at z = 30 (its x offset
every 50 steps), which shows whether the jets' sideways push restores a hovering sphere or throws it out;
and a sphere released at z = 30 above the middle of four emitters at 0.6 at the table's centre and towards its
+x side (its x drift every 50 steps), which shows how the open sides pull plumes near them.
"""

from __future__ import annotations

import torch

from sim.config import SimConfig
from sim.world import World

UNDER_CENTRE = [(3, 3), (3, 4), (4, 3), (4, 4)]
LOPSIDED = [(2, 3), (2, 4), (3, 3), (3, 4)]


def _pattern(cells, value: float) -> torch.Tensor:
    outputs = torch.zeros(1, 8, 8)
    for i, j in cells:
        outputs[0, i, j] = value
    return outputs


def _trajectory(world: World, start, outputs: torch.Tensor, steps: int) -> torch.Tensor:
    state = world.reset(torch.tensor(start).view(1, 1, 3))
    positions = []
    with torch.no_grad():
        for _ in range(steps):
            state = world.step(state, outputs)
            positions.append(state.positions[0, 0])
    return torch.stack(positions)  # [steps, 3]


# Four emitters around x = 50 (the centre), 75 and 87.5 (the last two tiles before the +x side), at y = 50.
PATCH_AT_X = {
    50.0: UNDER_CENTRE,
    75.0: [(5, 3), (5, 4), (6, 3), (6, 4)],
    87.5: [(6, 3), (6, 4), (7, 3), (7, 4)],
}
OFF_CENTRE_STEPS = 300
OFF_CENTRE_EVERY = 50


def _off_centre_offsets(world: World, offset: float) -> list[float]:
    """x offset from the centre of UNDER_CENTRE at 0.6, every OFF_CENTRE_EVERY steps (the first: the start)."""
    x = _trajectory(world, [50.0 + offset, 50.0, 30.0], _pattern(UNDER_CENTRE, 0.6), OFF_CENTRE_STEPS)[:, 0]
    x = torch.cat([torch.tensor([50.0 + offset]), x])
    return [round(float(v) - 50, 2) for v in x[::OFF_CENTRE_EVERY]]


def _patch_drifts(world: World) -> dict[float, list[float]]:
    """x drift of a sphere released at (x, 50, 30) above the PATCH_AT_X[x] emitters at 0.6, every 50 steps."""
    drifts = {}
    for x, cells in PATCH_AT_X.items():
        path = _trajectory(world, [x, 50.0, 30.0], _pattern(cells, 0.6), OFF_CENTRE_STEPS)[:, 0]
        drifts[x] = [round(float(v) - x, 2) for v in torch.cat([torch.tensor([x]), path])[::OFF_CENTRE_EVERY]]
    return drifts


def calibrate(resolution: int) -> dict:
    world = World(SimConfig(resolution=resolution, smoke=False))
    radius = world.cfg.sphere_radius
    fall = _trajectory(world, [50.0, 50.0, 30.0], _pattern([], 0.0), 200)[:, 2]
    landed = (fall <= radius + 1e-4).nonzero()
    lift = _trajectory(world, [50.0, 50.0, radius], _pattern(UNDER_CENTRE, 1.0), 200)[:, 2]
    hover = {
        level: float(_trajectory(world, [50.0, 50.0, 30.0], _pattern(UNDER_CENTRE, level), 300)[-1, 2])
        for level in (0.5, 0.6)
    }
    push = _trajectory(world, [50.0, 50.0, radius], _pattern(LOPSIDED, 1.0), 200)[-1, 0] - 50
    return {
        "resolution": resolution,
        "free_fall_landing_step": int(landed[0]) + 1 if len(landed) else None,
        "full_output_max_z": float(lift.max()),
        "hover_z_after_300": hover,
        "lopsided_push_x_200": float(push),
        "off_centre_x_every_50": {offset: _off_centre_offsets(world, offset) for offset in (1.0, 4.0)},
        "patch_drift_x_every_50": _patch_drifts(world),
    }


def main(resolutions: tuple[int, ...] = (16, 32)) -> list[dict]:
    """Print the calibration numbers at each resolution."""
    torch.set_num_threads(1)
    rows = [calibrate(n) for n in resolutions]
    for row in rows:
        print(row)
    return rows


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
