"""The viser scene of the shared world: table, emitters, spheres, draggable goals, trails, plume slices, wind.

`PlaygroundScene.update()` sends one frame, all of it inside `server.atomic()`; `SceneLoop` calls it at a
fixed rate (20-30 Hz) in its own thread, decoupled from the world's stepping. Scene units are domain units.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np
import trimesh
import viser

from app import slices
from app.goals import GOAL_HIGH, GOAL_LOW, clamp_goal
from app.snapshot import Snapshot
from app.world_runner import WorldRunner

SPHERE_COLORS = ((255, 140, 40), (60, 160, 255), (120, 220, 90), (230, 80, 200))
EMITTER_COLORMAP = "plasma"
EMITTER_MAX_HEIGHT = 12.0  # bar height of an emitter at output 1 [units]
WIND_ARROW_LENGTH = 40.0  # arrow length at the maximum wind [units]


@dataclasses.dataclass
class SliceSettings:
    """What the plume slices show; changed by the GUI, read by the scene each frame."""

    field: str = "smoke"  # one of slices.FIELDS
    vertical_visible: bool = True
    vertical_y: float = 50.0  # y of the x-z plane [units]
    horizontal_visible: bool = False
    horizontal_z: float = 20.0  # height of the x-y plane [units]


def sphere_color(index: int) -> tuple[int, int, int]:
    return SPHERE_COLORS[index % len(SPHERE_COLORS)]


def domain_edges(size: float) -> np.ndarray:
    """[12, 2, 3] the edges of the cube [0, size]^3."""
    corners = np.array([[x, y, z] for x in (0, size) for y in (0, size) for z in (0, size)], dtype=np.float32)
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.count_nonzero(corners[a] != corners[b]) == 1]
    return np.stack([corners[[a, b]] for a, b in pairs])


def emitter_layout(cfg) -> np.ndarray:
    """[G*G, 3] centres of the emitter tiles on the floor, emitter (i, j) at row i * G + j."""
    g, tile = cfg.emitter_grid, cfg.tile_size
    i, j = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
    return np.stack([(i.ravel() + 0.5) * tile, (j.ravel() + 0.5) * tile, np.zeros(g * g)], axis=-1)


def emitter_mesh() -> trimesh.Trimesh:
    """A unit box standing on z = 0; instances are scaled to tile size and output height."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation((0.0, 0.0, 0.5))
    return box


class PlaygroundScene:
    """Builds the scene on `server` and keeps it in step with `runner`."""

    def __init__(self, server: viser.ViserServer, runner: WorldRunner):
        self.server = server
        self.runner = runner
        self.cfg = runner.cfg
        self.slice_settings = SliceSettings()
        # Open drags per sphere: viser runs a drag's start, update and end callbacks on a thread pool, so they
        # may finish out of order; a count, not a set, still ends at zero when a start runs after its end.
        self._drags: collections.Counter[int] = collections.Counter()
        self._drag_lock = threading.Lock()  # one callback at a time: the last to run reads the latest position
        self._lock = threading.Lock()
        self._drawn: tuple | None = None  # what the last frame showed, to skip identical frames
        self._generation = -1
        self._build_static()

    # ------------------------------------------------------------------ building
    def _build_static(self) -> None:
        cfg, scene = self.cfg, self.server.scene
        size = cfg.domain_size
        camera = self.server.initial_camera
        camera.position = (size * 0.5, -size * 1.15, size * 1.05)
        camera.look_at = (size * 0.5, size * 0.5, size * 0.2)
        camera.up = (0.0, 0.0, 1.0)
        camera.near, camera.far = 1.0, 20.0 * size
        scene.add_box(
            "/table",
            color=(200, 195, 185),
            dimensions=(size * 1.1, size * 1.1, 2.0),
            position=(size / 2, size / 2, -1.0),
        )
        scene.add_line_segments("/domain", domain_edges(size), colors=(110, 110, 120), thickness=0.4)
        layout = emitter_layout(cfg)
        self._emitter_base_scale = np.array([0.8 * cfg.tile_size, 0.8 * cfg.tile_size, 1.0])
        mesh = emitter_mesh()
        self.emitters = scene.add_batched_meshes_simple(
            "/emitters",
            mesh.vertices,
            mesh.faces,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(layout), 1)),
            batched_positions=layout,
            batched_scales=self._emitter_scales(np.zeros((cfg.emitter_grid, cfg.emitter_grid))),
            batched_colors=slices.to_rgb(np.zeros(len(layout)), EMITTER_COLORMAP),
            cast_shadow=False,
        )
        blank = np.zeros((cfg.resolution, cfg.resolution, 4), dtype=np.uint8)
        self.vertical_slice = scene.add_image(
            "/slices/vertical",
            blank,
            render_width=size,
            render_height=size,
            format="png",
            wxyz=(np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0),
            position=(size / 2, 50.0, size / 2),
            cast_shadow=False,
            receive_shadow=False,
        )
        self.horizontal_slice = scene.add_image(
            "/slices/horizontal",
            blank,
            render_width=size,
            render_height=size,
            format="png",
            position=(size / 2, size / 2, 20.0),
            visible=False,
            cast_shadow=False,
            receive_shadow=False,
        )
        self.wind_arrow = scene.add_arrows(
            "/wind",
            np.array([[[0, 0, 0], [1, 0, 0]]], dtype=np.float32),
            colors=(70, 130, 230),
            shaft_radius=1.0,
            head_radius=2.5,
            head_length=6.0,
            visible=False,
        )
        self._spheres: list = []
        self._goals: list = []
        self._world_goals: list = []  # per sphere, the goal of the last snapshot drawn
        self._markers: list = []
        self._trails: list = []

    def _build_spheres(self, snapshot: Snapshot) -> None:
        """(Re)create the per-sphere nodes: the sphere count changes with the task."""
        for handle in self._markers + self._goals + self._spheres + self._trails:
            handle.remove()
        scene, radius = self.server.scene, self.cfg.sphere_radius
        spheres, goals, markers, trails = [], [], [], []
        self._drags.clear()
        limits = tuple(zip(GOAL_LOW.tolist(), GOAL_HIGH.tolist(), strict=True))
        for k in range(snapshot.num_spheres):
            color = sphere_color(k)
            spheres.append(
                scene.add_icosphere(
                    f"/spheres/{k}",
                    radius=radius,
                    color=color,
                    subdivisions=3,
                    position=snapshot.positions[k],
                )
            )
            gizmo = scene.add_transform_controls(
                f"/goals/{k}",
                scale=25.0,
                disable_rotations=True,
                position=snapshot.goals[k],
                translation_limits=limits,
            )
            markers.append(scene.add_icosphere(f"/goals/{k}/marker", radius=2.5, color=color, subdivisions=2))
            gizmo.on_update(self._goal_callback(k))
            goals.append(gizmo)
            trails.append(
                scene.add_line_segments(
                    f"/trails/{k}",
                    np.zeros((1, 2, 3), dtype=np.float32),
                    colors=color,
                    thickness=0.6,
                    visible=False,
                )
            )
        self._spheres, self._goals, self._markers, self._trails = spheres, goals, markers, trails
        self._world_goals = [goal.copy() for goal in snapshot.goals]

    def _goal_callback(self, index: int) -> Callable:
        def on_goal_moved(event: viser.TransformControlsEvent) -> None:
            handle = event.target
            with self._drag_lock:
                if event.phase == "start":
                    self._drags[index] += 1
                elif event.phase == "end":
                    self._drags[index] -= 1
                wanted = np.asarray(handle.position, dtype=np.float64)
                goal = clamp_goal(wanted)
                if not np.allclose(goal, wanted):
                    handle.position = goal  # the gizmo never shows a goal the world did not take
                try:
                    self.runner.set_goal(index, goal)
                except ValueError:
                    pass  # a task change removed this sphere while it was being dragged

        return on_goal_moved

    # ------------------------------------------------------------------ per frame
    def _emitter_scales(self, outputs: np.ndarray) -> np.ndarray:
        heights = 0.4 + EMITTER_MAX_HEIGHT * outputs.reshape(-1)
        scales = np.tile(self._emitter_base_scale, (heights.size, 1))
        scales[:, 2] = heights
        return scales.astype(np.float32)

    def _wind_points(self, wind: np.ndarray) -> np.ndarray:
        size = self.cfg.domain_size
        length = WIND_ARROW_LENGTH * np.linalg.norm(wind) / self.cfg.max_wind_speed
        direction = np.append(wind / max(np.linalg.norm(wind), 1e-12), 0.0)
        centre = np.array([size / 2, size / 2, size * 0.8])
        return np.stack([centre - direction * length / 2, centre + direction * length / 2])[None].astype(np.float32)

    def update(self) -> bool:
        """Send one frame if anything changed; returns whether it did."""
        snapshot = self.runner.snapshot()
        settings = dataclasses.replace(self.slice_settings)
        drawn = (
            snapshot.generation,
            snapshot.step,
            tuple(snapshot.goals.ravel()),
            tuple(snapshot.wind),
            dataclasses.astuple(settings),
        )
        with self._lock:
            if drawn == self._drawn:
                return False
            self._drawn = drawn
            history = self.runner.history()
            with self.server.atomic():
                if snapshot.generation != self._generation or len(self._spheres) != snapshot.num_spheres:
                    self._build_spheres(snapshot)
                    self._generation = snapshot.generation
                self._update_world(snapshot, history)
                self._update_slices(snapshot, settings)
        return True

    def _update_world(self, snapshot: Snapshot, history) -> None:
        self.emitters.batched_scales = self._emitter_scales(snapshot.outputs)
        self.emitters.batched_colors = slices.to_rgb(snapshot.outputs.reshape(-1), EMITTER_COLORMAP)
        for k in range(snapshot.num_spheres):
            self._spheres[k].position = snapshot.positions[k]
            # The gizmo follows goals the world changed itself (reset, random goal, the API); comparing with the
            # last snapshot, not with the gizmo, keeps a snapshot taken just before a drag from undoing it.
            if not np.allclose(self._world_goals[k], snapshot.goals[k], atol=1e-6):
                self._world_goals[k] = snapshot.goals[k].copy()
                if self._drags[k] <= 0:
                    self._goals[k].position = snapshot.goals[k]
            trail = history.positions[:, k] if len(history.steps) >= 2 else None
            if trail is not None:
                self._trails[k].points = np.stack([trail[:-1], trail[1:]], axis=1).astype(np.float32)
            self._trails[k].visible = trail is not None
        windy = bool(np.linalg.norm(snapshot.wind) > 1e-9)
        if windy:
            self.wind_arrow.points = self._wind_points(snapshot.wind)
        self.wind_arrow.visible = windy

    def _update_slices(self, snapshot: Snapshot, settings: SliceSettings) -> None:
        self.vertical_slice.visible = settings.vertical_visible
        self.horizontal_slice.visible = settings.horizontal_visible
        if not (settings.vertical_visible or settings.horizontal_visible):
            return
        volume = slices.field_volume(snapshot.sim_state, settings.field, self.cfg)
        size = self.cfg.domain_size
        if settings.vertical_visible:
            self.vertical_slice.image = slices.to_rgba(slices.vertical_slice(volume, settings.vertical_y, self.cfg))
            self.vertical_slice.position = (size / 2, settings.vertical_y, size / 2)
        if settings.horizontal_visible:
            self.horizontal_slice.image = slices.to_rgba(
                slices.horizontal_slice(volume, settings.horizontal_z, self.cfg)
            )
            self.horizontal_slice.position = (size / 2, size / 2, settings.horizontal_z)


class SceneLoop:
    """Calls `scene.update()` and per-frame hooks at `rate_hz` in its own thread; measures its actual rate."""

    def __init__(self, scene: PlaygroundScene, rate_hz: float = 25.0):
        if not 1.0 <= rate_hz <= 60.0:
            raise ValueError(f"scene rate must be in [1, 60] Hz, got {rate_hz}")
        self.scene = scene
        self.rate_hz = rate_hz
        self.hooks: list[Callable[[float], None]] = []  # called with the seconds since the previous tick
        self._ticks: collections.deque[float] = collections.deque(maxlen=100)
        self.frames_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def measured_hz(self) -> float:
        """Frames actually sent per second over the last ~2 s."""
        ticks = [t for t in self._ticks if t > time.perf_counter() - 2.0]
        return (len(ticks) - 1) / (ticks[-1] - ticks[0]) if len(ticks) >= 2 else 0.0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="scene-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_time = last = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            if self.scene.update():
                self.frames_sent += 1
                self._ticks.append(now)
            for hook in self.hooks:
                hook(now - last)
            last = now
            next_time += period
            delay = next_time - time.perf_counter()
            if delay < -period:
                next_time = time.perf_counter()
            self._stop.wait(max(delay, 0.0))
