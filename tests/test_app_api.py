"""The JSON API: every route with valid and invalid input; a bad request gets a 4xx and the world runs on."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

import models
import sim
from app.api import create_app
from app.recording import Recorder, RecordingStore
from app.world_runner import WorldRunner

CFG = sim.SimConfig(resolution=8)


def untrained(name: str) -> models.RecurrentConvController:
    if name not in ("move", "two_objects"):
        raise ValueError(f"no pretrained policy '{name}'")
    spheres = 2 if name == "two_objects" else 1
    return models.RecurrentConvController(models.ControllerConfig(num_spheres=spheres)).eval()


@pytest.fixture
def world(tmp_path, monkeypatch):
    # The API offers the shipped policies; here two untrained stand-ins take their names.
    monkeypatch.setattr("app.api.available_policies", lambda: ["move", "two_objects"])
    monkeypatch.setattr(
        "app.api.policies_for_task", lambda task, experiments: ["two_objects" if task == "two_objects" else "move"]
    )
    runner = WorldRunner(CFG, task="move", load_policy=untrained, steps_per_second=20.0)
    store = RecordingStore(tmp_path / "recordings", max_bytes=50_000_000)
    recorder = Recorder(runner, store, max_frames=200)
    runner.start()
    client = TestClient(create_app(runner, store, recorder, viewer_url="http://127.0.0.1:8080"))
    yield client, runner
    if recorder.recording:
        recorder.stop()
    runner.stop()


def assert_still_running(runner):
    step = runner.snapshot().step
    deadline = time.monotonic() + 5.0
    while runner.snapshot().step == step and time.monotonic() < deadline:
        time.sleep(0.02)
    assert runner.snapshot().step > step, "the world stopped stepping"


def test_landing_page_info_and_docs(world):
    client, _ = world
    page = client.get("/")
    assert page.status_code == 200 and "fluid-streams" in page.text and "/api/recordings" in page.text
    assert client.get("/api/info").json()["viewer_url"] == "http://127.0.0.1:8080"
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/api/state", "/api/goals", "/api/wind", "/api/task", "/api/policy"} <= set(paths)


def test_state(world):
    client, _ = world
    state = client.get("/api/state").json()
    assert state["task"] == "move" and state["policy"] == "move" and state["policies"] == ["move"]
    assert len(state["positions"]) == 1 and len(state["goals"][0]) == 3
    assert np.array(state["emitter_outputs"]).shape == (8, 8)
    assert state["max_wind_speed"] == pytest.approx(CFG.max_wind_speed)


def test_set_goals(world):
    client, runner = world
    response = client.put("/api/goals", json={"goals": [[30, 60, 25]]})
    assert response.status_code == 200 and response.json()["goals"] == [[30, 60, 25]]
    for bad, fragment in [
        ({"goals": [[10, 60, 25]]}, "greater than or equal to 15"),
        ({"goals": [[30, 60, 70]]}, "less than or equal to 50"),
        ({"goals": [[30, 60]]}, "goals"),
        ({"goals": [[30, 60, 25], [40, 40, 40]]}, "1 point"),
        ({"goal": [30, 60, 25]}, "goals"),
    ]:
        response = client.put("/api/goals", json=bad)
        assert response.status_code == 422, bad
        assert fragment in response.text, response.text
    # NaN is not JSON, but Python clients send it as a bare token: it must be refused, not stored.
    response = client.put(
        "/api/goals", content=b'{"goals": [[NaN, 50, 20]]}', headers={"content-type": "application/json"}
    )
    assert response.status_code == 422 and "finite" in response.text
    assert runner.snapshot().goals.tolist() == [[30, 60, 25]]
    assert_still_running(runner)


def test_set_wind(world):
    client, runner = world
    assert client.put("/api/wind", json={"wind": [0.2, 0.1]}).json()["wind"] == [0.2, 0.1]
    response = client.put("/api/wind", json={"wind": [5.0, 0.0]})
    assert response.status_code == 422 and "exceeds the maximum" in response.json()["detail"]
    response = client.put("/api/wind", content=b'{"wind": [Infinity, 0]}', headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert client.put("/api/wind", json={"wind": [0.1]}).status_code == 422
    assert runner.snapshot().wind.tolist() == [0.2, 0.1]
    assert_still_running(runner)


def test_set_task_and_policy(world):
    client, runner = world
    state = client.put("/api/task", json={"task": "two_objects"}).json()
    assert state["task"] == "two_objects" and len(state["positions"]) == 2 and state["policy"] == "two_objects"
    assert state["policies"] == ["two_objects"]  # the list follows the task
    response = client.put("/api/task", json={"task": "juggle"})
    assert response.status_code == 422 and "keep" in response.text
    response = client.put("/api/policy", json={"policy": "move"})  # one sphere: cannot drive two objects
    assert response.status_code == 422 and "controls 1 sphere" in response.json()["detail"]
    response = client.put("/api/policy", json={"policy": "../../etc"})
    assert response.status_code == 422 and "unknown policy" in response.json()["detail"]
    assert "those for task 'two_objects': ['two_objects']" in response.json()["detail"]
    client.put("/api/task", json={"task": "move"})
    assert client.put("/api/policy", json={"policy": "move"}).status_code == 200
    assert_still_running(runner)


def test_pause_step_reset_speed(world):
    client, runner = world
    assert client.post("/api/step", json={"steps": 1}).status_code == 409  # running: nothing to step
    paused = client.post("/api/pause", json={"paused": True}).json()
    assert paused["paused"]
    step = runner.snapshot().step
    assert client.post("/api/step", json={"steps": 2}).status_code == 200
    deadline = time.monotonic() + 5.0
    while runner.snapshot().step < step + 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert runner.snapshot().step == step + 2
    assert client.post("/api/step", json={"steps": 0}).status_code == 422
    assert client.post("/api/step", json={"steps": "many"}).status_code == 422
    assert client.post("/api/reset", json={"seed": 3}).json()["step"] == 0
    assert client.post("/api/reset", json={"seed": -1}).status_code == 422
    assert client.put("/api/speed", json={"steps_per_second": 10}).json()["target_steps_per_second"] == 10
    assert client.put("/api/speed", json={"steps_per_second": 1e6}).status_code == 422
    assert client.post("/api/pause", json={"paused": "perhaps"}).status_code == 422
    client.post("/api/pause", json={"paused": False})
    assert_still_running(runner)


def test_recordings_start_stop_list_download(world):
    client, runner = world
    assert client.post("/api/recordings/stop").status_code == 409  # nothing to stop
    name = client.post("/api/recordings/start").json()["name"]
    assert client.post("/api/recordings/start").status_code == 409  # one at a time
    time.sleep(1.0)
    stopped = client.post("/api/recordings/stop").json()
    assert stopped["name"] == name and stopped["frames"] > 0 and f"{name}.mp4" in stopped["files"]
    listed = client.get("/api/recordings").json()
    assert [r["name"] for r in listed] == [name]
    video = client.get(f"/api/recordings/{name}.mp4")
    assert video.status_code == 200 and video.headers["content-type"] == "video/mp4" and len(video.content) > 1000
    for bad in [
        "../pyproject.toml",
        "..%2F..%2Fpyproject.toml",
        "episode-20990101-000000-01.mp4",
        "notes.txt",
        f"{name}.mp4.bak",
    ]:
        response = client.get(f"/api/recordings/{bad}")
        assert response.status_code == 404, bad
    assert_still_running(runner)
