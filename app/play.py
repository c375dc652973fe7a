"""`fluid-streams play`: the viser viewer and the JSON API in one process, around one shared world.

The world steps in its own thread, the scene goes out at 20-30 Hz from another, viser serves the 3D viewer and
uvicorn the API and landing page. Both bind to 127.0.0.1 unless `--host` says otherwise. Ctrl-C stops
everything and frees both ports.
"""

from __future__ import annotations

import dataclasses
import socket
import sys
import threading
import time

import torch
import uvicorn
import viser

import sim
from app.api import create_app
from app.gui import PlaygroundGui
from app.policies import DEFAULT_POLICY, PolicyLoader
from app.recording import Recorder, RecordingStore
from app.scene import PlaygroundScene, SceneLoop
from app.world_runner import WorldRunner


@dataclasses.dataclass(frozen=True)
class PlaygroundConfig:
    host: str = "127.0.0.1"  # interface both servers bind to; 0.0.0.0 exposes them to the network
    viser_port: int = 8080  # 3D viewer (0: any free port)
    api_port: int = 8000  # JSON API and landing page (0: any free port)
    task: str = "move"  # keep, move or two_objects
    policy: str | None = None  # pretrained policy name; None: the task's default
    resolution: int = 32  # simulation cells per axis
    device: str = "cpu"
    steps_per_second: float = 30.0  # target sim rate
    scene_hz: float = 25.0  # scene update rate
    recordings_dir: str = "recordings"
    max_recordings_mb: float = 1024.0  # the recordings folder's size cap
    seed: int = 0
    with_api: bool = True  # False: viewer only (benchmarks)


def port_is_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        # As servers bind: closed connections in TIME_WAIT do not count, a listening socket does.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


class Playground:
    """Everything `play` runs, startable and stoppable from code (tests, benchmark)."""

    def __init__(self, config: PlaygroundConfig, load_policy: PolicyLoader | None = None):
        self.config = config
        cfg = sim.SimConfig(resolution=config.resolution)
        self.runner = WorldRunner(
            cfg,
            task=config.task,
            policy=config.policy,
            load_policy=load_policy,
            steps_per_second=config.steps_per_second,
            device=config.device,
            seed=config.seed,
        )
        self.server: viser.ViserServer | None = None
        self.api_server: uvicorn.Server | None = None
        self._api_thread: threading.Thread | None = None

    @property
    def viewer_url(self) -> str:
        return f"http://{self._display_host}:{self.server.get_port()}"

    @property
    def api_url(self) -> str:
        return f"http://{self._display_host}:{self.api_port}"

    @property
    def _display_host(self) -> str:
        return "localhost" if self.config.host in ("0.0.0.0", "::") else self.config.host

    def start(self) -> Playground:
        c = self.config
        if c.with_api and c.api_port and not port_is_free(c.host, c.api_port):
            raise OSError(f"port {c.api_port} on {c.host} is in use; pick another with --api-port")
        self.server = viser.ViserServer(host=c.host, port=c.viser_port, label="fluid-streams", verbose=False)
        self.scene = PlaygroundScene(self.server, self.runner)
        self.loop = SceneLoop(self.scene, c.scene_hz)
        self.store = RecordingStore(c.recordings_dir, max_bytes=int(c.max_recordings_mb * 1e6))
        self.recorder = Recorder(self.runner, self.store, server=self.server)
        self.loop.hooks.append(self.recorder.scene_tick)
        self.gui = PlaygroundGui(self.server, self.runner, self.scene, self.loop, self.recorder)
        self.runner.start()
        self.loop.start()
        if c.with_api:
            self.api_port = c.api_port or free_port(c.host)
            app = create_app(self.runner, self.store, self.recorder, viewer_url=self.viewer_url)
            self.api_server = uvicorn.Server(
                uvicorn.Config(app, host=c.host, port=self.api_port, log_level="warning", lifespan="off")
            )
            self._api_thread = threading.Thread(target=self.api_server.run, name="api", daemon=True)
            self._api_thread.start()
            deadline = time.monotonic() + 10.0
            while not self.api_server.started:
                if not self._api_thread.is_alive() or time.monotonic() > deadline:
                    raise OSError(f"the API server did not start on {c.host}:{self.api_port}")
                time.sleep(0.02)
        return self

    def stop(self) -> None:
        if self.api_server is not None:
            self.api_server.should_exit = True
            self._api_thread.join(timeout=10.0)
            self.api_server = None
        if getattr(self, "recorder", None) is not None and self.recorder.recording:
            self.recorder.stop()  # keep what was recorded
        if getattr(self, "loop", None) is not None:
            self.loop.stop()
        self.runner.stop()
        if self.server is not None:
            self.server.stop()
            self.server = None


def main(
    host: str = "127.0.0.1",
    viser_port: int = 8080,
    api_port: int = 8000,
    task: str = "move",
    policy: str | None = None,
    resolution: int = 32,
    device: str = "cpu",
    steps_per_second: float = 30.0,
    scene_hz: float = 25.0,
    recordings_dir: str = "recordings",
    max_recordings_mb: float = 1024.0,
    seed: int = 0,
    threads: int = 1,
) -> None:
    """Start the real-time playground: a 3D viewer (viser) and a JSON API, around one shared world.

    Args:
        host: Interface to bind both servers to; 0.0.0.0 exposes them to your network.
        viser_port: Port of the 3D viewer.
        api_port: Port of the JSON API and the landing page.
        task: keep, move or two_objects.
        policy: Pretrained policy (models/pretrained/<name>); default: the task's (move, or two_objects).
        resolution: Simulation cells per axis.
        device: cpu or cuda.
        steps_per_second: Target simulation rate.
        scene_hz: Scene update rate sent to the browsers.
        recordings_dir: Folder for recordings.
        max_recordings_mb: Size cap of the recordings folder.
        seed: Seed of the starts and goals.
        threads: torch threads for the world; 1 is fastest on 2 cores, where the scene, the servers (and a
            local browser) need the other one.
    """
    config = PlaygroundConfig(
        host=host,
        viser_port=viser_port,
        api_port=api_port,
        task=task,
        policy=policy or DEFAULT_POLICY.get(task),
        resolution=resolution,
        device=device,
        steps_per_second=steps_per_second,
        scene_hz=scene_hz,
        recordings_dir=recordings_dir,
        max_recordings_mb=max_recordings_mb,
        seed=seed,
        with_api=False,
    )
    torch.set_num_threads(threads)
    try:
        playground = Playground(config).start()
    except (ValueError, OSError) as err:
        sys.exit(f"fluid-streams play: {err}")
    # uvicorn runs in the main thread so that its signal handlers turn Ctrl-C into a clean shutdown.
    app = create_app(playground.runner, playground.store, playground.recorder, viewer_url=playground.viewer_url)
    if not port_is_free(host, api_port):
        playground.stop()
        sys.exit(f"fluid-streams play: port {api_port} on {host} is in use; pick another with --api-port")
    playground.api_port = api_port
    print(f"fluid-streams playground: {task}, policy {playground.runner.policy_name}, {resolution}^3, {device}")
    print(f"  3D viewer:      {playground.viewer_url}")
    print(f"  landing page:   {playground.api_url}/")
    print(f"  JSON API docs:  {playground.api_url}/docs")
    print("  Ctrl-C stops.", flush=True)
    try:
        uvicorn.Server(uvicorn.Config(app, host=host, port=api_port, log_level="warning", lifespan="off")).run()
    except KeyboardInterrupt:
        pass  # uvicorn re-raises the Ctrl-C it handled; the shutdown below is the answer to it
    finally:
        playground.stop()
        print("fluid-streams playground stopped.")


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
