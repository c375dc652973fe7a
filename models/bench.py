"""Benchmark of the controller's cost: ``fluid-streams bench-policy`` (or ``python -m models.bench``). Not a test.

For each architecture asked for (M_theta x M_h x depth): its parameter count, forward ms per control step at
batch 1 and at batch 16, and forward+backward ms per step over an unrolled window (the recurrent hidden state
carried through it, as in training). Compare with the simulator's own cost (``fluid-streams bench``): the
controller's share of a training iteration is what bounds its size. With ``--policies``, pretrained policies
instead, as the playground runs them (batch 1, every member and symmetry): the policy's share of a playground
step.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch
import tyro

from models import pretrained
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy


def _inputs(batch: int, spheres: int, generator: torch.Generator):
    positions = 15 + 70 * torch.rand(batch, spheres, 3, generator=generator)
    velocities = torch.randn(batch, spheres, 3, generator=generator)
    goals = 15 + 70 * torch.rand(batch, spheres, 3, generator=generator)
    return positions, velocities, goals


def forward_ms(policy: RecurrentConvController, batch: int, steps: int) -> float:
    positions, velocities, goals = _inputs(batch, policy.config.num_spheres, torch.Generator().manual_seed(0))
    h = policy.initial_hidden(batch)
    with torch.no_grad():
        policy(positions, velocities, goals, h)  # warm-up
        start = time.perf_counter()
        for _ in range(steps):
            _, h = policy(positions, velocities, goals, h)
    return (time.perf_counter() - start) / steps * 1e3


def backward_ms(policy: RecurrentConvController, window: int) -> float:
    """Forward+backward ms per step over `window` recurrent steps at batch 1."""
    positions, velocities, goals = _inputs(1, policy.config.num_spheres, torch.Generator().manual_seed(0))
    positions.requires_grad_(True)  # in training, gradients also flow back into the sphere state
    start = time.perf_counter()
    h = policy.initial_hidden(1)
    loss = 0.0
    for _ in range(window):
        outputs, h = policy(positions, velocities, goals, h)
        loss = loss + outputs.sum()
    loss.backward()
    return (time.perf_counter() - start) / window * 1e3


def measure(config: ControllerConfig, steps: int, window: int, repeats: int) -> dict:
    policy = RecurrentConvController(config).train()
    row = {
        "feature_channels": config.feature_channels,
        "hidden_channels": config.hidden_channels,
        "depth": config.depth,
        "parameters": sum(p.numel() for p in policy.parameters()),
    }
    row["forward_ms_b1"] = statistics.median(forward_ms(policy, 1, steps) for _ in range(repeats))
    row["forward_ms_b16"] = statistics.median(forward_ms(policy, 16, steps) for _ in range(repeats))
    row["forward_backward_ms_b1"] = statistics.median(backward_ms(policy, window) for _ in range(repeats))
    return row


def measure_pretrained(name: str, steps: int, repeats: int) -> dict:
    """Forward ms per step at batch 1 of a pretrained policy (by name or directory), as the playground runs it."""
    try:
        policy = pretrained.load_pretrained(name)
    except ValueError as err:
        raise SystemExit(f"bench-policy: {err}") from err
    if policy.sees_flow:
        raise SystemExit(f"bench-policy: policy {name!r} sees the fluid (a diagnostic); it is not run on its own")
    controllers = len(policy.members) if isinstance(policy, EnsemblePolicy) else 1
    return {
        "policy": name,
        "controllers": controllers,
        "forward_ms_b1": statistics.median(forward_ms(policy, 1, steps) for _ in range(repeats)),
    }


def format_policy_table(rows: list[dict]) -> str:
    lines = ["| policy | controllers | forward ms/step, B=1 |", "|---|---|---|"]
    lines += [f"| {r['policy']} | {r['controllers']} | {r['forward_ms_b1']:.2f} |" for r in rows]
    return "\n".join(lines)


def format_table(rows: list[dict]) -> str:
    lines = [
        "| M_theta | M_h | depth | parameters | forward ms/step, B=1 | forward ms/step, B=16 | fwd+bwd ms/step, B=1 |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['feature_channels']} | {r['hidden_channels']} | {r['depth']} | {r['parameters']:,} | "
            f"{r['forward_ms_b1']:.2f} | {r['forward_ms_b16']:.2f} | {r['forward_backward_ms_b1']:.2f} |"
        )
    return "\n".join(lines)


def main(
    sizes: tuple[str, ...] = ("16x8x2", "32x16x3", "64x16x3", "64x32x4", "128x32x4"),
    steps: int = 200,
    window: int = 80,
    repeats: int = 3,
    threads: int = 1,
    policies: tuple[str, ...] = (),
    out: Path = Path("bench_policy.json"),
) -> None:
    """Time the controller at several sizes, or pretrained policies.

    Args:
        sizes: architectures as M_theta x M_h x depth (feature channels, hidden channels, residual blocks).
        steps: forward steps per timing.
        window: recurrent steps unrolled for the forward+backward timing (training backpropagates 80).
        repeats: timings per number; the median is reported.
        threads: torch CPU threads.
        policies: pretrained policies (names or directories) to time instead of the sizes, as the playground runs
            them: forward at batch 1, with all their members and symmetries.
        out: JSON file for the rows.
    """
    torch.set_num_threads(threads)
    if policies:
        rows = [measure_pretrained(name, steps, repeats) for name in policies]
        print(f"torch {torch.__version__}, {threads} thread(s), median of {repeats}\n")
        print(format_policy_table(rows))
        out.write_text(json.dumps({"threads": threads, "torch": torch.__version__, "rows": rows}, indent=2))
        return
    rows = []
    for size in sizes:
        try:
            feature_channels, hidden_channels, depth = (int(part) for part in size.split("x"))
        except ValueError as err:
            raise SystemExit(f"bench-policy: size {size!r} is not M_THETAxM_HxDEPTH, e.g. 32x16x3") from err
        base = ControllerConfig()
        config = dataclasses.replace(
            base, feature_channels=feature_channels, hidden_channels=hidden_channels, depth=depth
        )
        rows.append(measure(config, steps, window, repeats))
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    print(f"\ntorch {torch.__version__}, {threads} thread(s), median of {repeats}\n")
    print(format_table(rows))
    out.write_text(json.dumps({"threads": threads, "torch": torch.__version__, "rows": rows}, indent=2))


if __name__ == "__main__":
    tyro.cli(main)
