"""Benchmark of the simulator: ``fluid-streams bench`` (or ``python -m sim.bench``). Not a test.

For each resolution: forward ms/step (B = 1, K = 1), forward+backward ms/step over an 80-step window, memory kept
for backpropagation per step, and batched forward throughput in episode-steps/s at B = 16, each at every thread
count asked for; the window is measured twice, storing every step's intermediates and recomputing them
(``sim.rollout``'s ``recompute``). With ``--compile-step`` the worlds run their step through ``torch.compile``
(``World(compile_step=True)``), each kind of call compiled once, untimed, before it is measured. Prints a table and
writes JSON.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from sim.config import SimConfig
from sim.rollout import advance
from sim.world import World


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _start(world: World, warmup_steps: int = 20):
    B = world.batch_size
    positions = torch.tensor([50.0, 50.0, 25.0]).expand(B, 1, 3)
    outputs = torch.full((B, world.cfg.emitter_grid, world.cfg.emitter_grid), 0.6, device=world.device)
    state = world.reset(positions)
    with torch.no_grad():
        for _ in range(warmup_steps):  # a developed flow, not the trivial one at rest
            state = world.step(state, outputs)
    return state, outputs


def forward_ms(world: World, steps: int) -> float:
    state, outputs = _start(world)
    _sync(world.device)
    start = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            state = world.step(state, outputs)
    _sync(world.device)
    return (time.perf_counter() - start) / steps * 1e3


def _state_mb(state) -> float:
    return sum(t.untyped_storage().nbytes() for t in vars(state).values() if isinstance(t, torch.Tensor)) / 2**20


def backward_window(world: World, window: int, recompute: bool) -> tuple[float, float]:
    """Forward+backward ms/step over ``window`` steps, and MB kept for the backward pass per step.

    Stored intermediates are counted as the distinct storages autograd saves; with recomputation, what the
    checkpoint keeps is each step's input state (its intermediates are freed and rebuilt in the backward pass).
    """
    state, outputs = _start(world)
    outputs = outputs.clone().requires_grad_()
    saved: dict[int, int] = {}

    def pack(tensor):
        storage = tensor.untyped_storage()
        saved[storage.data_ptr()] = storage.nbytes()
        return tensor

    _sync(world.device)
    start = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        for _ in range(window):
            state = advance(world, state, outputs, recompute)
    loss = (state.positions - 50).square().sum()
    loss.backward()
    _sync(world.device)
    elapsed = (time.perf_counter() - start) / window * 1e3
    kept = _state_mb(state) if recompute else sum(saved.values()) / 2**20 / window
    return elapsed, kept


def _median(measure, repeats: int):
    """The median over ``repeats`` runs of ``measure()`` (a number or a tuple of numbers), element-wise."""
    results = [measure() for _ in range(repeats)]
    if isinstance(results[0], tuple):
        return tuple(statistics.median(column) for column in zip(*results))
    return statistics.median(results)


def run(
    resolution: int,
    threads: int,
    device: str,
    steps: int,
    window: int,
    batch: int,
    repeats: int,
    compile_step: bool = False,
) -> dict:
    torch.set_num_threads(threads)
    cfg = SimConfig(resolution=resolution, smoke=False)  # the configuration training uses
    single = World(cfg, batch_size=1, num_spheres=1, device=device, compile_step=compile_step)
    batched = World(cfg, batch_size=batch, num_spheres=1, device=device, compile_step=compile_step)
    if compile_step:  # the first call of each kind compiles its graphs
        forward_ms(single, 2)
        backward_window(single, 5, recompute=False)
        forward_ms(batched, 2)
    forward = _median(lambda: forward_ms(single, steps), repeats)
    backward_window(single, 5, recompute=True)  # the first checkpointed window pays one-off set-up costs
    backward, memory = _median(lambda: backward_window(single, window, recompute=False), repeats)
    backward_recompute, memory_recompute = _median(lambda: backward_window(single, window, recompute=True), repeats)
    throughput = batch / _median(lambda: forward_ms(batched, max(steps // 4, 5)), repeats) * 1e3
    return {
        "resolution": resolution,
        "threads": threads,
        "device": device,
        "compiled": compile_step,
        "forward_ms_per_step": round(forward, 3),
        "forward_backward_ms_per_step": round(backward, 3),
        "kept_mb_per_step": round(memory, 3),
        "forward_backward_ms_per_step_recompute": round(backward_recompute, 3),
        "kept_mb_per_step_recompute": round(memory_recompute, 3),
        "batch": batch,
        "batched_episode_steps_per_s": round(throughput, 1),
    }


def format_table(rows: list[dict]) -> str:
    """The rows as a Markdown table (the README's)."""
    lines = [
        "| N | threads | step | forward ms/step | fwd+bwd ms/step | MB/step kept | fwd+bwd ms/step, recompute "
        "| MB/step kept, recompute | B | batched episode-steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['resolution']} | {r['threads']} | {'compiled' if r['compiled'] else 'eager'} | "
            f"{r['forward_ms_per_step']:.2f} | "
            f"{r['forward_backward_ms_per_step']:.2f} | {r['kept_mb_per_step']:.2f} | "
            f"{r['forward_backward_ms_per_step_recompute']:.2f} | {r['kept_mb_per_step_recompute']:.2f} | "
            f"{r['batch']} | {r['batched_episode_steps_per_s']:.1f} |"
        )
    return "\n".join(lines)


def main(
    resolutions: tuple[int, ...] = (16, 32, 64),
    threads: tuple[int, ...] = (1, 2),
    device: str = "cpu",
    steps: int = 100,
    window: int = 80,
    batch: int = 16,
    repeats: int = 3,
    compile_step: bool = False,
    out: Path = Path("bench.json"),
) -> list[dict]:
    """Measure the simulator and write a JSON report.

    Args:
        resolutions: grid sizes to measure.
        threads: torch intra-op thread counts to try (the best one per resolution is reported).
        device: 'cpu' or 'cuda'.
        steps: forward steps timed per measurement.
        window: backpropagation window (training uses 80).
        batch: batch size of the throughput measurement.
        repeats: each number is the median of this many runs (the machine may be shared).
        compile_step: run the step through torch.compile (sim.World(compile_step=True)).
        out: JSON file to write.
    """
    rows = [run(n, t, device, steps, window, batch, repeats, compile_step) for n in resolutions for t in threads]
    print(format_table(rows))
    best = {
        n: min((r for r in rows if r["resolution"] == n), key=lambda r: r["forward_backward_ms_per_step"])["threads"]
        for n in resolutions
    }
    print("best thread count (by forward+backward):", best)
    report = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "torch": torch.__version__,
        },
        "rows": rows,
        "best_threads": best,
    }
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
