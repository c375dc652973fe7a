"""With the pretrained move policy in the loop, a goal set through the JSON API is reached within the steps
a user would wait for.

Skipped, saying why, while no pretrained move policy is shipped. The episode is seeded and the simulator is
deterministic, so a pass here is reproducible, and a shipped policy that cannot reach these goals fails it.
"""

import pytest
from fastapi.testclient import TestClient

import sim
from app.api import create_app
from app.policies import available_policies
from app.recording import RecordingStore
from app.world_runner import WorldRunner

RESOLUTION = 32  # the policies are trained at 32^3; coarser grids have weaker jets (inlets narrower than a cell)
# 12 s at the playground's 30 steps/s: the shipped move, damped, comes in slower than it would undamped, for
# straighter paths (README, the move policy)
STEPS = 360
TOLERANCE = 5.0  # the paper's "within 5 units"


pytestmark = pytest.mark.skipif(
    "move" not in available_policies(), reason="no pretrained 'move' policy in models/pretrained"
)


@pytest.mark.parametrize("goal", [(30.0, 65.0, 30.0), (70.0, 35.0, 20.0)])
def test_goal_set_through_the_api_is_reached(tmp_path, goal):
    runner = WorldRunner(sim.SimConfig(resolution=RESOLUTION, smoke=False), task="move", policy="move", seed=5)
    client = TestClient(create_app(runner, RecordingStore(tmp_path)))
    assert client.put("/api/goals", json={"goals": [goal]}).status_code == 200
    distances = [runner.step_once().distances[0] for _ in range(STEPS)]
    final = client.get("/api/state").json()["distances"][0]
    closest = min(distances)
    assert final < TOLERANCE, f"sphere {final:.1f} units from goal {goal} after {STEPS} steps (closest {closest:.1f})"
