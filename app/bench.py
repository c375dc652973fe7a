"""`fluid-streams bench-play`: sim steps/s with the policy in the loop, and scene updates/s, with N viewers.

A viewer here is a simulated browser tab: a websocket client on localhost that speaks viser's protocol,
decodes every message window the server sends (zstd + msgpack, as the web client does) and counts the scene
frames it receives (windows that move sphere 1). It does no WebGL rendering, so it measures what the server
can deliver, not what a browser can draw. `--chromium-viewers` adds rows with real headless Chromium tabs on
the same machine, whose software WebGL competes with the world for the same cores.
"""

from __future__ import annotations

import asyncio
import tempfile
import threading
import time

import msgspec
import viser
import websockets
import zstandard

FRAME_NODE = "/spheres/0"
CAMERA_MESSAGE = {
    "type": "ViewerCameraMessage",
    "wxyz": (1.0, 0.0, 0.0, 0.0),
    "position": (50.0, -65.0, 105.0),
    "fov": 1.0,
    "near": 1.0,
    "far": 2000.0,
    "image_height": 720,
    "image_width": 1280,
    "look_at": (50.0, 50.0, 20.0),
    "up_direction": (0.0, 0.0, 1.0),
}


def decode_window(data: bytes) -> list[dict]:
    """The messages of one server -> client websocket frame (viser's hybrid zstd + msgpack format)."""
    decompressed_size = int.from_bytes(data[0:8], "little")
    compressed_size = int.from_bytes(data[8:16], "little")
    payload = zstandard.ZstdDecompressor().decompress(
        data[16 : 16 + compressed_size], max_output_size=decompressed_size
    )
    return msgspec.msgpack.decode(payload)["messages"]


def is_scene_frame(messages: list[dict]) -> bool:
    return any(m.get("type") == "SetPositionMessage" and m.get("name") == FRAME_NODE for m in messages)


class SimulatedViewers:
    """`count` websocket viewers of a viser server, in their own thread and event loop."""

    def __init__(self, url: str, count: int = 1):
        self.url = url.replace("http://", "ws://")
        self.count = count
        self.frames = [0] * count  # scene frames received by each viewer
        self.windows = [0] * count  # websocket frames received by each viewer
        self.connected = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._connections: list = []
        self._thread = threading.Thread(
            target=self._loop.run_until_complete, args=(self._main(),), name="simulated-viewers", daemon=True
        )

    def __enter__(self) -> SimulatedViewers:
        self._thread.start()
        if not self.connected.wait(20.0):
            raise TimeoutError(f"{self.count} simulated viewers could not connect to {self.url}")
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)

    def send(self, message: dict, viewer: int = 0) -> None:
        """Send a client -> server message (e.g. a gizmo drag) from one viewer."""
        payload = msgspec.msgpack.encode(message)
        asyncio.run_coroutine_threadsafe(self._connections[viewer].send(payload), self._loop).result(5.0)

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        protocol = f"viser-v{viser.__version__}"
        self._connections = [
            await websockets.connect(self.url, subprotocols=[protocol], max_size=None) for _ in range(self.count)
        ]
        for connection in self._connections:
            # The web client reports its camera first; viser counts a viewer as connected from then on.
            await connection.send(msgspec.msgpack.encode(CAMERA_MESSAGE))
        self.connected.set()
        readers = [asyncio.create_task(self._read(i, c)) for i, c in enumerate(self._connections)]
        await self._stop.wait()
        for connection in self._connections:
            await connection.close()
        await asyncio.gather(*readers, return_exceptions=True)

    async def _read(self, index: int, connection) -> None:
        async for data in connection:
            self.windows[index] += 1
            if is_scene_frame(decode_window(data)):
                self.frames[index] += 1


# Headless Chromium as this machine runs it: no sandbox (root), no GPU, none of its background network calls.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class ChromiumViewers:
    """`count` tabs of headless Chromium (Debian's `chromium`) showing the viewer: real WebGL (software) load."""

    def __init__(self, url: str, count: int = 1, executable: str = "/usr/bin/chromium"):
        self.url, self.count, self.executable = url, count, executable
        self.frames = None  # a browser's received frames are not counted

    def __enter__(self) -> ChromiumViewers:
        from playwright.sync_api import sync_playwright

        self._playwright = sync_playwright().start()
        try:
            self._browser = self._playwright.chromium.launch(executable_path=self.executable, args=CHROMIUM_ARGS)
            for _ in range(self.count):
                page = self._browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(self.url)
                page.wait_for_selector("canvas", state="attached", timeout=60_000)
        except Exception:
            self._playwright.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._browser.close()
        self._playwright.stop()


def measure(playground, viewers, seconds: float) -> dict:
    """Steps/s, ms/step, scene frames/s sent and (simulated viewers) the slowest one's received frames/s."""
    runner = playground.runner

    def counters():
        frames = list(viewers.frames) if viewers is not None and viewers.frames is not None else None
        return time.perf_counter(), runner.snapshot().step, runner.compute_seconds, playground.loop.frames_sent, frames

    time.sleep(min(3.0, seconds / 3))  # settle: connection backlog, first renders
    t0, step0, compute0, sent0, received0 = counters()
    time.sleep(seconds)
    t1, step1, compute1, sent1, received1 = counters()
    elapsed, steps = t1 - t0, max(step1 - step0, 1)
    received = None
    if received0 is not None:
        received = min(b - a for a, b in zip(received0, received1, strict=True)) / elapsed
    return {
        "steps_per_second": (step1 - step0) / elapsed,
        "ms_per_step": 1000.0 * (compute1 - compute0) / steps,
        "scene_hz_sent": (sent1 - sent0) / elapsed,
        "scene_hz_received_min": received,
    }


def main(
    resolution: int = 32,
    viewers: tuple[int, ...] = (0, 1, 5),
    chromium_viewers: tuple[int, ...] = (),
    seconds: float = 10.0,
    steps_per_second: float = 30.0,
    scene_hz: float = 25.0,
    task: str = "move",
    policy: str | None = None,
    untrained: bool = False,
    device: str = "cpu",
    threads: int = 1,
) -> list[dict]:
    """Measure the playground: sim steps/s (policy in the loop) and scene updates/s with 0, 1 and 5 viewers.

    Args:
        resolution: Simulation cells per axis.
        viewers: Numbers of simulated viewers (websocket clients that decode all they get) to measure with.
        chromium_viewers: Numbers of real headless Chromium tabs (software WebGL, same machine) to measure with.
        seconds: Measuring time per row (after a few seconds to settle).
        steps_per_second: Target sim rate of the world thread (the playground's default is 30).
        scene_hz: Scene update rate of the scene thread.
        task: keep, move or two_objects.
        policy: Pretrained policy; default: the task's.
        untrained: Use an untrained controller of the same architecture (before pretrained policies exist).
        device: cpu or cuda.
        threads: torch threads for the world (as `play`'s option).
    """
    import os

    import torch

    torch.set_num_threads(threads)

    from app.play import Playground, PlaygroundConfig
    from app.policies import DEFAULT_POLICY

    load_policy = None
    if untrained:
        import models

        def load_policy(name: str):
            spheres = 2 if name == "two_objects" else 1
            return models.RecurrentConvController(models.ControllerConfig(num_spheres=spheres)).to(device).eval()

    config = PlaygroundConfig(
        viser_port=0,
        with_api=False,
        task=task,
        policy=policy or DEFAULT_POLICY[task],
        resolution=resolution,
        device=device,
        steps_per_second=steps_per_second,
        scene_hz=scene_hz,
        recordings_dir=tempfile.mkdtemp(prefix="bench-play-"),  # nothing is recorded; keep the real folder clean
    )
    playground = Playground(config, load_policy=load_policy).start()
    rows = []
    try:
        for kind, counts, make in (
            ("simulated", viewers, SimulatedViewers),
            ("chromium", chromium_viewers, ChromiumViewers),
        ):
            for count in counts:
                if count == 0:
                    rows.append({"viewers": "none", **measure(playground, None, seconds)})
                    continue
                with make(playground.viewer_url, count) as connected:
                    rows.append({"viewers": f"{count} {kind}", **measure(playground, connected, seconds)})
    finally:
        playground.stop()
    what = "untrained controller (same architecture)" if untrained else f"policy '{playground.runner.policy_name}'"
    print(
        f"\nplayground benchmark: {resolution}^3, task {task}, {what}, target {steps_per_second:g} steps/s, "
        f"scene loop {scene_hz:g} Hz, {device}, {torch.get_num_threads()} torch threads, {os.cpu_count()} cores, "
        f"{seconds:g} s a row"
    )
    print("| viewers | sim steps/s | ms/step (policy + sim) | scene frames/s sent | received, slowest viewer |")
    print("|---|---|---|---|---|")
    for row in rows:
        received = "-" if row["scene_hz_received_min"] is None else f"{row['scene_hz_received_min']:.1f}"
        print(
            f"| {row['viewers']} | {row['steps_per_second']:.1f} | {row['ms_per_step']:.1f} | "
            f"{row['scene_hz_sent']:.1f} | {received} |"
        )
    return rows


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
