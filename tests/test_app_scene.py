"""The viser side: the server starts on a free port, builds the scene, survives a viewer coming and going (and
dragging a goal out of bounds), then stops and frees its port."""

import socket
import time
from types import SimpleNamespace

import numpy as np
import pytest

import models
import sim
from app.bench import SimulatedViewers
from app.play import Playground, PlaygroundConfig
from app.scene import domain_edges, emitter_layout
from models import pretrained


def untrained(name: str) -> models.RecurrentConvController:
    spheres = 2 if name == "two_objects" else 1
    return models.RecurrentConvController(models.ControllerConfig(num_spheres=spheres)).eval()


def wait_for(condition, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        # As servers bind: closed connections in TIME_WAIT do not count, a listening socket does.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_scene_geometry_helpers():
    cfg = sim.SimConfig(resolution=8)
    layout = emitter_layout(cfg)
    assert layout.shape == (64, 3)
    assert np.allclose(layout[1], [6.25, 18.75, 0.0])  # emitter (0, 1): i along x, j along y
    edges = domain_edges(100.0)
    assert edges.shape == (12, 2, 3)
    assert np.allclose(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=-1), 100.0)


@pytest.fixture
def playground(tmp_path):
    config = PlaygroundConfig(
        viser_port=0,
        with_api=False,
        resolution=8,
        steps_per_second=20.0,
        recordings_dir=str(tmp_path / "recordings"),
    )
    playground = Playground(config, load_policy=untrained).start()
    yield playground
    playground.stop()


def test_viewer_connects_drags_a_goal_and_leaves(playground):
    server = playground.server
    port = server.get_port()
    assert port != 0 and not port_is_free(port)
    assert wait_for(lambda: playground.loop.frames_sent >= 3), "the scene loop sent no frames"

    with SimulatedViewers(playground.viewer_url, count=1) as viewer:
        assert wait_for(lambda: len(server.get_clients()) == 1)
        assert wait_for(lambda: viewer.frames[0] >= 3), "the viewer received no scene frames"
        # Drag the goal gizmo outside the allowed region, as the web client reports a drag.
        viewer.send({"type": "TransformControlsDragStartMessage", "name": "/goals/0", "owner": ""})
        drag = {"type": "TransformControlsUpdateMessage", "name": "/goals/0", "owner": ""}
        viewer.send({**drag, "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 200.0, 5.0)})
        viewer.send({"type": "TransformControlsDragEndMessage", "name": "/goals/0", "owner": ""})
        assert wait_for(lambda: np.allclose(playground.runner.snapshot().goals[0], [15.0, 85.0, 15.0]))
        gizmo = playground.scene._goals[0]
        assert np.allclose(gizmo.position, [15.0, 85.0, 15.0])  # the gizmo was clamped too
        sent = playground.loop.frames_sent
        assert wait_for(lambda: playground.loop.frames_sent > sent + 2)
        assert np.allclose(gizmo.position, [15.0, 85.0, 15.0])  # and no later frame moved it back
    assert wait_for(lambda: len(server.get_clients()) == 0)

    sent = playground.loop.frames_sent
    assert wait_for(lambda: playground.loop.frames_sent > sent + 2), "the scene stopped after the viewer left"
    playground.stop()
    assert wait_for(lambda: port_is_free(port), timeout=5.0), f"port {port} still taken after stop()"


def test_task_change_rebuilds_the_spheres(playground):
    playground.runner.set_task("two_objects")
    scene = playground.scene
    assert wait_for(lambda: len(scene._spheres) == 2 and len(scene._goals) == 2 and len(scene._trails) == 2)
    playground.scene.slice_settings.horizontal_visible = True
    playground.scene.slice_settings.field = "speed"
    sent = playground.loop.frames_sent
    assert wait_for(lambda: playground.loop.frames_sent > sent + 2)
    assert playground.scene.horizontal_slice.visible
    assert playground.scene.horizontal_slice.image.shape == (8, 8, 4)


def test_drag_callbacks_finishing_out_of_order_keep_the_last_position(playground):
    # viser runs a drag's callbacks on a thread pool; here its start finishes after its update and end.
    scene = playground.scene
    assert wait_for(lambda: len(scene._goals) == 1)
    gizmo = scene._goals[0]
    on_goal_moved = scene._goal_callback(0)
    gizmo.position = (30.0, 40.0, 20.0)  # where the viewer's last update message left the gizmo
    for phase in ("update", "end", "start"):
        on_goal_moved(SimpleNamespace(target=gizmo, phase=phase))
    assert np.allclose(playground.runner.snapshot().goals[0], [30.0, 40.0, 20.0])

    # The drag is over, so a goal the world sets itself (the API, say) moves the gizmo again.
    playground.runner.set_goal(0, np.array([50.0, 60.0, 30.0]))
    assert wait_for(lambda: np.allclose(gizmo.position, [50.0, 60.0, 30.0])), "the gizmo stayed marked as dragged"


def test_the_policy_list_follows_the_task_and_the_experiments_toggle(playground):
    gui = playground.gui
    assert gui.gui_policy.options[0] == "move" and "two_objects" not in gui.gui_policy.options
    shipped = gui.gui_policy.options
    gui.gui_experiments.value = True  # runs its callback, as a click in a viewer does
    every = gui.gui_policy.options
    assert every[: len(shipped)] == shipped and len(every) > len(shipped)
    facts = [pretrained.policy_facts(pretrained.PRETRAINED_DIR / name) for name in every]
    assert set(facts) == {pretrained.PolicyFacts(num_spheres=1, sees_flow=False)}  # no flow oracle
    gui.gui_experiments.value = False
    assert gui.gui_policy.options == shipped

    playground.runner.set_task("two_objects")  # elsewhere (the API, say): the list catches up on refresh
    assert wait_for(lambda: gui.gui_policy.options == ("two_objects",))
    assert gui.gui_policy.value == "two_objects"
