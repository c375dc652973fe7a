"""Recording episodes: an MP4 (H.264, drawn on the server) and a .viser 3D replay with its HTML player.

One folder holds every recording; names are generated here (``episode-YYYYmmdd-HHMMSS-NN``), never taken from
a request, and a file is served only if its name has our pattern and it is in that folder. The folder has a
size cap (a new recording is refused once it is full) and each recording a frame cap (it stops by itself).
"""

from __future__ import annotations

import base64
import collections
import dataclasses
import pathlib
import queue
import re
import threading
import time

import imageio_ffmpeg
import numpy as np

from app.frames import FrameData, FrameRenderer, frame_from_snapshot
from app.snapshot import Snapshot
from app.world_runner import HISTORY_STEPS, WorldRunner

NAME_PATTERN = re.compile(r"episode-\d{8}-\d{6}-\d{2}")
FILE_PATTERN = re.compile(rf"({NAME_PATTERN.pattern})\.(mp4|viser|html)")
MEDIA_TYPES = {"mp4": "video/mp4", "viser": "application/octet-stream", "html": "text/html"}
FPS = 30


class RecordingError(RuntimeError):
    """A recording cannot start or stop now (already recording, folder full, nothing to stop)."""


def viser_player_html(scene_bytes: bytes) -> str:
    """viser's HTML player for a .viser recording (its embed mechanism, see StateSerializer.as_html)."""
    import viser

    client_html = (pathlib.Path(viser.__file__).parent / "client" / "build" / "index.html").read_text()
    inject = (
        f'<script>window.__VISER_EMBED_DATA__="{base64.b64encode(scene_bytes).decode("ascii")}";'
        "window.__VISER_EMBED_CONFIG__={darkMode:false};</script>"
    )
    head_end = client_html.index("</head>")
    return client_html[:head_end] + inject + client_html[head_end:]


class EpisodeWriter:
    """Writes one episode: MP4 frames as they come; with a viser serializer, a .viser and .html at close."""

    def __init__(self, mp4_path: pathlib.Path, renderer: FrameRenderer, serializer=None):
        self.mp4_path = pathlib.Path(mp4_path)
        self.renderer = renderer
        self.serializer = serializer
        self.frames = 0
        self._video = imageio_ffmpeg.write_frames(
            str(self.mp4_path),
            renderer.size,
            fps=FPS,
            codec="libx264",
            quality=None,
            macro_block_size=16,
            output_params=["-preset", "veryfast", "-crf", "26", "-movflags", "+faststart"],
        )
        self._video.send(None)  # start ffmpeg

    def add(self, frame: FrameData) -> None:
        self._video.send(np.ascontiguousarray(self.renderer.render(frame)))
        self.frames += 1

    def tick(self, seconds: float) -> None:
        """Advance the 3D replay's clock (scene messages in between land at this time)."""
        if self.serializer is not None and seconds > 0:
            self.serializer.insert_sleep(seconds)

    def close(self) -> list[pathlib.Path]:
        """Finish the files; returns the paths written."""
        self._video.close()
        paths = [self.mp4_path]
        if self.serializer is not None:
            scene_bytes = self.serializer.serialize()
            viser_path, html_path = self.mp4_path.with_suffix(".viser"), self.mp4_path.with_suffix(".html")
            viser_path.write_bytes(scene_bytes)
            html_path.write_text(viser_player_html(scene_bytes))
            paths += [viser_path, html_path]
        return paths


@dataclasses.dataclass(frozen=True)
class RecordingInfo:
    name: str
    files: list[str]  # file names inside the recordings folder
    bytes: int
    frames: int | None = None  # known for recordings made by this process
    dropped_frames: int | None = None


class RecordingStore:
    """The recordings folder: generated names, listing, safe lookup, size cap."""

    def __init__(self, folder: str | pathlib.Path, max_bytes: int = 1 << 30):
        self.folder = pathlib.Path(folder).resolve()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self._counter = 0
        self._lock = threading.Lock()

    def new_name(self) -> str:
        with self._lock:
            while True:
                self._counter = self._counter % 99 + 1
                name = f"episode-{time.strftime('%Y%m%d-%H%M%S')}-{self._counter:02d}"
                if not any(self.folder.glob(name + ".*")):
                    return name

    def _files(self) -> list[pathlib.Path]:
        return sorted(p for p in self.folder.iterdir() if p.is_file() and FILE_PATTERN.fullmatch(p.name))

    def used_bytes(self) -> int:
        return sum(p.stat().st_size for p in self._files())

    def check_space(self) -> None:
        used = self.used_bytes()
        if used >= self.max_bytes:
            raise RecordingError(
                f"the recordings folder {self.folder} holds {used / 1e6:.1f} MB, at its cap of "
                f"{self.max_bytes / 1e6:.1f} MB; delete old recordings first"
            )

    def list(self) -> list[RecordingInfo]:
        """Newest first."""
        groups: dict[str, list[pathlib.Path]] = collections.defaultdict(list)
        for path in self._files():
            groups[FILE_PATTERN.fullmatch(path.name).group(1)].append(path)
        return [
            RecordingInfo(name, [p.name for p in paths], sum(p.stat().st_size for p in paths))
            for name, paths in sorted(groups.items(), reverse=True)
        ]

    def path(self, filename: str) -> pathlib.Path:
        """The file of one of our recordings; ValueError for any other name (paths, other names, missing)."""
        if not isinstance(filename, str) or not FILE_PATTERN.fullmatch(filename):
            raise ValueError(
                f"'{filename}' is not the name of a recording (expected episode-YYYYmmdd-HHMMSS-NN."
                "mp4, .viser or .html)"
            )
        path = self.folder / filename
        if not path.is_file():
            raise ValueError(f"there is no recording file '{filename}'")
        return path


class Recorder:
    """Records the live world: frames come from the runner's thread, an encoder thread draws and encodes."""

    def __init__(
        self,
        runner: WorldRunner,
        store: RecordingStore,
        server=None,
        max_frames: int = 3600,
        slice_field: str = "smoke",
    ):
        self.runner = runner
        self.store = store
        self.server = server  # a viser server: also record the 3D scene
        self.max_frames = max_frames
        self.slice_field = slice_field
        self.renderer = FrameRenderer(runner.cfg)
        self._lock = threading.Lock()
        self._tick_lock = threading.Lock()
        self._writer: EpisodeWriter | None = None
        self._name: str | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=120)
        self._encoder: threading.Thread | None = None
        self._trail: collections.deque = collections.deque(maxlen=HISTORY_STEPS)
        self._frames = 0
        self._dropped = 0
        self._last_step = -1
        self.last: RecordingInfo | None = None

    @property
    def recording(self) -> str | None:
        """The name of the recording in progress, or None."""
        return self._name

    def start(self) -> str:
        with self._lock:
            if self._writer is not None:
                raise RecordingError(f"already recording '{self._name}'; stop it first")
            self.store.check_space()
            name = self.store.new_name()
            serializer = self.server.get_scene_serializer() if self.server is not None else None
            self._writer = EpisodeWriter(self.store.folder / f"{name}.mp4", self.renderer, serializer)
            self._name, self._frames, self._dropped = name, 0, 0
            self._trail.clear()
            self._last_step = -1
            self._queue = queue.Queue(maxsize=120)
            self._encoder = threading.Thread(
                target=self._encode, args=(self._writer, self._queue), name="recording-encoder", daemon=True
            )
            self._encoder.start()
            self.runner.add_listener(self._on_step)
            return name

    def scene_tick(self, seconds: float) -> None:
        """Called by the scene loop once a frame: keeps the 3D replay's timing."""
        with self._tick_lock:  # stop() must not serialize the replay between our check and the tick
            if self._writer is not None:
                self._writer.tick(seconds)

    def stop(self) -> RecordingInfo:
        with self._lock:
            if self._writer is None:
                raise RecordingError("not recording")
            self.runner.remove_listener(self._on_step)
            with self._tick_lock:
                writer, self._writer = self._writer, None
            self._queue.put(None)
            self._encoder.join()
            paths = writer.close()
            info = RecordingInfo(
                self._name,
                [p.name for p in paths],
                sum(p.stat().st_size for p in paths),
                frames=writer.frames,
                dropped_frames=self._dropped,
            )
            self._name, self._encoder = None, None
            self.last = info
            return info

    def _on_step(self, snapshot: Snapshot) -> None:
        if self._frames >= self.max_frames:
            return
        if snapshot.step <= self._last_step:
            self._trail.clear()  # a reset or a task change: the old trail no longer belongs
        self._last_step = snapshot.step
        self._trail.append(snapshot.positions)
        frame = frame_from_snapshot(snapshot, np.stack(self._trail), self._frames, self.runner.cfg, self.slice_field)
        try:
            self._queue.put(frame, timeout=0.05)  # never stall the world for long on a slow encoder
            self._frames += 1
        except queue.Full:
            self._dropped += 1
        if self._frames == self.max_frames:
            threading.Thread(target=self._stop_quietly, name="recording-cap", daemon=True).start()

    def _stop_quietly(self) -> None:
        try:
            self.stop()
        except RecordingError:
            pass  # stopped by hand meanwhile

    @staticmethod
    def _encode(writer: EpisodeWriter, frames: queue.Queue) -> None:
        while (frame := frames.get()) is not None:
            writer.add(frame)
