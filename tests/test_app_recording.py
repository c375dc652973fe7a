"""Recordings: a headless episode gives an MP4 that decodes to the right frames, plus a 3D replay; the folder
hands out only its own files and has a size cap; a live recording in the playground writes all three files."""

import time

import imageio_ffmpeg
import numpy as np
import pytest

import models
import sim
from app import record
from app.frames import LEFT, PLOT, TOP, FrameRenderer, frame_from_snapshot
from app.play import Playground, PlaygroundConfig
from app.record import record_episode
from app.recording import RecordingError, RecordingStore
from app.scene import sphere_color
from app.world_runner import WorldRunner

CFG = sim.SimConfig(resolution=8)


def untrained(name: str) -> models.RecurrentConvController:
    spheres = 2 if name == "two_objects" else 1
    return models.RecurrentConvController(models.ControllerConfig(num_spheres=spheres)).eval()


def decode(path) -> tuple[tuple[int, int], list[np.ndarray]]:
    frames = imageio_ffmpeg.read_frames(str(path))
    meta = next(frames)
    width, height = meta["size"]
    return meta["size"], [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in frames]


def test_headless_recording_decodes_to_the_right_frames(tmp_path):
    runner = WorldRunner(CFG, task="two_objects", load_policy=untrained, seed=2)
    runner.set_wind([0.3, 0.0])
    paths = record_episode(runner, steps=12, out=tmp_path / "episode.mp4", replay=True)
    assert [p.name for p in paths] == ["episode.mp4", "episode.viser", "episode.html"]
    size, frames = decode(tmp_path / "episode.mp4")
    assert size == FrameRenderer(CFG).size == (960, 480)
    assert len(frames) == 12
    assert not np.array_equal(frames[0], frames[-1])  # the frame counter (at least) moves
    assert (tmp_path / "episode.viser").stat().st_size > 1000
    assert "__VISER_EMBED_DATA__" in (tmp_path / "episode.html").read_text()


def test_frame_shows_the_sphere_where_it_is():
    runner = WorldRunner(CFG, task="move", load_policy=untrained, seed=0)
    snapshot = runner.step_once()
    image = FrameRenderer(CFG).render(frame_from_snapshot(snapshot, snapshot.positions[None], 0, CFG))
    x, y = snapshot.positions[0, :2]
    column, row = int(LEFT + x * PLOT / 100), int(TOP + PLOT - y * PLOT / 100)
    assert np.abs(image[row, column].astype(int) - sphere_color(0)).max() < 10


def test_record_command_refuses_bad_input(tmp_path):
    with pytest.raises(SystemExit, match="no pretrained policy 'no_such_policy'"):
        record.main(task="move", policy="no_such_policy", steps=2, out=str(tmp_path / "x.mp4"), resolution=8)
    runner = WorldRunner(CFG, task="move", load_policy=untrained)
    with pytest.raises(ValueError, match=r"\.mp4"):
        record_episode(runner, steps=2, out=tmp_path / "x.avi", replay=False)


def test_store_serves_only_its_own_files_and_caps_its_size(tmp_path):
    store = RecordingStore(tmp_path, max_bytes=100)
    name = store.new_name()
    assert name != store.new_name()
    (tmp_path / f"{name}.mp4").write_bytes(b"x" * 150)
    (tmp_path / "secret.txt").write_text("not a recording")
    assert store.path(f"{name}.mp4") == tmp_path / f"{name}.mp4"
    for bad in ["secret.txt", f"../{name}.mp4", f"{name}.mp4/..", "/etc/passwd", f"{name[:-1]}9.mp4", ""]:
        with pytest.raises(ValueError):
            store.path(bad)
    assert [r.name for r in store.list()] == [name]
    with pytest.raises(RecordingError, match="cap"):
        store.check_space()


def test_live_recording_from_the_playground(tmp_path):
    config = PlaygroundConfig(
        viser_port=0, with_api=False, resolution=8, steps_per_second=30.0, recordings_dir=str(tmp_path)
    )
    playground = Playground(config, load_policy=untrained).start()
    try:
        name = playground.recorder.start()
        with pytest.raises(RecordingError, match="already recording"):
            playground.recorder.start()
        time.sleep(1.5)
        info = playground.recorder.stop()
    finally:
        playground.stop()
    assert info.name == name and sorted(info.files) == [f"{name}.html", f"{name}.mp4", f"{name}.viser"]
    size, frames = decode(tmp_path / f"{name}.mp4")
    assert size == (960, 480) and len(frames) == info.frames > 5
    assert info.dropped_frames == 0
