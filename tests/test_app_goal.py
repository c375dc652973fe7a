"""With the pretrained move policy in the loop, a goal set through the JSON API is reached within the steps
a user would wait for.

Skipped, saying why, while no pretrained move policy is shipped. While the shipped one is a snapshot of a training
run that has not finished its iterations, the test still runs but is expected to fail (xfail, not strict): it
reports XPASS as soon as the snapshot is good enough, and becomes a plain test once training is complete.
"""

import pytest
from fastapi.testclient import TestClient

import models
import sim
from app.api import create_app
from app.recording import RecordingStore
from app.world_runner import WorldRunner, available_policies
from models.train import TrainConfig

RESOLUTION = 32  # the policies are trained at 32^3; coarser grids have weaker jets (inlets narrower than a cell)
STEPS = 300  # 10 s at the playground's 30 steps/s
TOLERANCE = 5.0  # the paper's "within 5 units"


def _training_progress() -> tuple[int, int]:
    trained = models.load_pretrained("move").training_info.get("iterations", 0)
    return trained, TrainConfig().iterations


def _unfinished_snapshot() -> bool:
    trained, planned = _training_progress()
    return trained < planned


pytestmark = pytest.mark.skipif(
    "move" not in available_policies(), reason="no pretrained 'move' policy in models/pretrained"
)


@pytest.mark.parametrize("goal", [(30.0, 65.0, 30.0), (70.0, 35.0, 20.0)])
def test_goal_set_through_the_api_is_reached(tmp_path, goal, request):
    if _unfinished_snapshot():
        trained, planned = _training_progress()
        request.applymarker(
            pytest.mark.xfail(
                reason=f"the shipped 'move' policy is a training snapshot ({trained} of {planned} iterations)",
                strict=False,
            )
        )
    runner = WorldRunner(sim.SimConfig(resolution=RESOLUTION, smoke=False), task="move", policy="move", seed=5)
    client = TestClient(create_app(runner, RecordingStore(tmp_path)))
    assert client.put("/api/goals", json={"goals": [goal]}).status_code == 200
    distances = [runner.step_once().distances[0] for _ in range(STEPS)]
    final = client.get("/api/state").json()["distances"][0]
    closest = min(distances)
    assert final < TOLERANCE, f"sphere {final:.1f} units from goal {goal} after {STEPS} steps (closest {closest:.1f})"
