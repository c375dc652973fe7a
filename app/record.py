"""`fluid-streams record`: one episode, headless, to an MP4 (and a .viser 3D replay with its HTML player).

No browser: the MP4 is drawn on the server (app.frames); the 3D replay is the viser scene recorded through
viser's scene serializer from a server on a free localhost port that nobody needs to open.
"""

from __future__ import annotations

import collections
import math
import pathlib
import sys
import time

import numpy as np
from tqdm import tqdm

import sim
from app.frames import FrameRenderer, frame_from_snapshot
from app.policies import DEFAULT_POLICY
from app.recording import FPS, EpisodeWriter
from app.world_runner import HISTORY_STEPS, WorldRunner


def record_episode(
    runner: WorldRunner,
    steps: int,
    out: str | pathlib.Path,
    replay: bool = True,
    slice_field: str = "smoke",
    progress: bool = False,
) -> list[pathlib.Path]:
    """Step `runner` (not started) `steps` times, one video frame per step; returns the files written."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    out = pathlib.Path(out)
    if out.suffix != ".mp4":
        raise ValueError(f"out must end in .mp4, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    server = scene = serializer = None
    if replay:
        import viser

        from app.scene import PlaygroundScene

        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        scene = PlaygroundScene(server, runner)
        scene.update()
        serializer = server.get_scene_serializer()
    writer = EpisodeWriter(out, FrameRenderer(runner.cfg), serializer)
    trail: collections.deque = collections.deque(maxlen=HISTORY_STEPS)
    try:
        for frame in tqdm(range(steps), desc="recording", unit="step", disable=not progress):
            snapshot = runner.step_once()
            trail.append(snapshot.positions)
            writer.add(frame_from_snapshot(snapshot, np.stack(trail), frame, runner.cfg, slice_field))
            if scene is not None:
                scene.update()
                writer.tick(1.0 / FPS)
    finally:
        paths = writer.close()
        if server is not None:
            server.stop()
    return paths


def main(
    task: str = "move",
    steps: int = 600,
    out: str = "episode.mp4",
    policy: str | None = None,
    resolution: int = 32,
    device: str = "cpu",
    seed: int = 0,
    goal: tuple[float, float, float] | None = None,
    wind_strength: float = 0.0,
    wind_direction: float = 0.0,
    replay: bool = True,
) -> list[pathlib.Path]:
    """Record one episode headless: an MP4 (top and side view), plus a .viser 3D replay and its HTML player.

    Args:
        task: keep, move or two_objects.
        steps: Simulation steps, one video frame each (30 frames per second of video).
        out: Path of the MP4; the replay goes beside it with .viser and .html suffixes.
        policy: Pretrained policy; default: the task's.
        resolution: Simulation cells per axis.
        device: cpu or cuda.
        seed: Seed of the start and goal.
        goal: Goal [x y z] of a one-sphere task (x, y in [15, 85], z in [15, 50]); default: random.
        wind_strength: Side wind in percent of the max emitter speed (0-20).
        wind_direction: Direction the wind blows towards [degrees, 0 = +x].
        replay: Also write the .viser 3D replay and its HTML player.
    """
    try:
        cfg = sim.SimConfig(resolution=resolution)
        runner = WorldRunner(cfg, task=task, policy=policy or DEFAULT_POLICY.get(task), device=device, seed=seed)
        if not 0.0 <= wind_strength <= 20.0:
            raise ValueError(f"wind_strength must be in [0, 20] percent, got {wind_strength}")
        speed = wind_strength / 100.0 * cfg.max_emitter_speed
        angle = math.radians(wind_direction)
        runner.set_wind([speed * math.cos(angle), speed * math.sin(angle)])
        if goal is not None:
            runner.set_goals([goal])
        start = time.perf_counter()
        paths = record_episode(runner, steps, out, replay=replay, progress=True)
    except ValueError as err:
        sys.exit(f"fluid-streams record: {err}")
    seconds = time.perf_counter() - start
    print(
        f"recorded {steps} steps of '{task}' with policy '{runner.policy_name}' in {seconds:.1f} s: "
        + ", ".join(str(p) for p in paths)
    )
    return paths


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
