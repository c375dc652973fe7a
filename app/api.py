"""The JSON API (FastAPI; OpenAPI docs at /docs) and the landing page at /.

Every request body is a Pydantic model, so a NaN or out-of-range goal or wind, an unknown task or policy, or a
recording name that is not one of ours gets a 4xx whose `detail` says what is wrong; the world keeps running.
422: the input is invalid; 404: no such recording; 409: not possible in the current state (say, stepping
while running, or stopping a recording that is not running).
"""

from __future__ import annotations

import pathlib
from typing import Annotated, Literal

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from app.goals import GOAL_HIGH, GOAL_LOW
from app.policies import TASKS, PolicyNotFoundError, available_policies, policies_for_task
from app.recording import MEDIA_TYPES, Recorder, RecordingError, RecordingInfo, RecordingStore
from app.world_runner import MAX_STEPS_PER_SECOND, WorldRunner

STATIC_DIR = pathlib.Path(__file__).resolve().parent.parent / "static"

Finite = Field(allow_inf_nan=False)
GoalX = Annotated[float, Field(ge=GOAL_LOW[0], le=GOAL_HIGH[0], allow_inf_nan=False)]
GoalY = Annotated[float, Field(ge=GOAL_LOW[1], le=GOAL_HIGH[1], allow_inf_nan=False)]
GoalZ = Annotated[float, Field(ge=GOAL_LOW[2], le=GOAL_HIGH[2], allow_inf_nan=False)]


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class GoalsIn(Body):
    goals: list[tuple[GoalX, GoalY, GoalZ]] = Field(
        min_length=1,
        description="one goal [x, y, z] per sphere: x, y in [15, 85], z in [15, 50]",
        examples=[[[30.0, 60.0, 30.0]]],
    )


class WindIn(Body):
    wind: tuple[Annotated[float, Finite], Annotated[float, Finite]] = Field(
        description="side wind (x, y) [units / time]; magnitude at most max_wind_speed (see /api/state)",
        examples=[[0.2, 0.0]],
    )


class TaskIn(Body):
    task: Literal[TASKS]  # type: ignore[valid-type]


class PolicyIn(Body):
    policy: str = Field(min_length=1, max_length=64, description="a name from /api/state's `policies`")


class PauseIn(Body):
    paused: bool = True


class StepIn(Body):
    steps: int = Field(default=1, ge=1, le=1000, description="steps to take while paused")


class ResetIn(Body):
    seed: int | None = Field(default=None, ge=0, le=2**32 - 1)


class SpeedIn(Body):
    steps_per_second: float = Field(ge=0.5, le=MAX_STEPS_PER_SECOND, allow_inf_nan=False)


class StateOut(BaseModel):
    step: int
    task: str
    policy: str
    policies: list[str] = Field(description="the policies that can drive this task, the shipped ones first")
    positions: list[list[float]]
    velocities: list[list[float]]
    goals: list[list[float]]
    distances: list[float]
    wind: list[float]
    max_wind_speed: float
    emitter_outputs: list[list[float]]
    paused: bool
    target_steps_per_second: float
    steps_per_second: float
    ms_per_step: float
    error: str | None
    recording: str | None


class RecordingOut(BaseModel):
    name: str
    files: list[str]
    bytes: int
    frames: int | None = None
    dropped_frames: int | None = None


def _recording_out(info: RecordingInfo) -> RecordingOut:
    return RecordingOut(
        name=info.name,
        files=info.files,
        bytes=info.bytes,
        frames=info.frames,
        dropped_frames=info.dropped_frames,
    )


def create_app(
    runner: WorldRunner,
    store: RecordingStore,
    recorder: Recorder | None = None,
    viewer_url: str | None = None,
) -> FastAPI:
    """The API of one shared world. `recorder` None: recording routes answer 409."""
    app = FastAPI(
        title="fluid-streams playground",
        description="Steer the shared world of the browser playground: spheres moved by 64 fluid jets.",
    )

    @app.exception_handler(RequestValidationError)
    async def validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # The default echoes the input back, and a NaN in it is not JSON: where and what is wrong is enough.
        errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors()]
        return JSONResponse(status_code=422, content={"detail": errors})

    def policies(task: str) -> list[str]:
        try:
            return policies_for_task(task, experiments=True)
        except ImportError:
            return []

    def state() -> StateOut:
        s = runner.snapshot()
        return StateOut(
            step=s.step,
            task=s.task,
            policy=s.policy,
            policies=names if s.policy in (names := policies(s.task)) else [s.policy, *names],
            positions=s.positions.tolist(),
            velocities=s.velocities.tolist(),
            goals=s.goals.tolist(),
            distances=s.distances.tolist(),
            wind=s.wind.tolist(),
            max_wind_speed=runner.cfg.max_wind_speed,
            emitter_outputs=s.outputs.tolist(),
            paused=s.paused,
            target_steps_per_second=s.target_steps_per_second,
            steps_per_second=s.steps_per_second,
            ms_per_step=s.ms_per_step,
            error=s.error,
            recording=recorder.recording if recorder else None,
        )

    def invalid(err: Exception) -> HTTPException:
        return HTTPException(status_code=422, detail=str(err))

    def needs_recorder() -> Recorder:
        if recorder is None:
            raise HTTPException(status_code=409, detail="recording is not available in this server")
        return recorder

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    @app.get("/api/info")
    def info() -> dict:
        """Where the 3D viewer is, and the goal region."""
        return {
            "viewer_url": viewer_url,
            "goal_low": GOAL_LOW.tolist(),
            "goal_high": GOAL_HIGH.tolist(),
            "tasks": list(TASKS),
            "resolution": runner.cfg.resolution,
        }

    @app.get("/api/state")
    def get_state() -> StateOut:
        return state()

    @app.put("/api/goals")
    def set_goals(body: GoalsIn) -> StateOut:
        try:
            runner.set_goals(np.array(body.goals))
        except ValueError as err:
            raise invalid(err) from err
        return state()

    @app.put("/api/wind")
    def set_wind(body: WindIn) -> StateOut:
        try:
            runner.set_wind(np.array(body.wind))
        except ValueError as err:
            raise invalid(err) from err
        return state()

    @app.put("/api/task")
    def set_task(body: TaskIn) -> StateOut:
        try:
            runner.set_task(body.task)
        except ValueError as err:
            raise invalid(err) from err
        return state()

    @app.put("/api/policy")
    def set_policy(body: PolicyIn) -> StateOut:
        if body.policy not in available_policies():
            raise HTTPException(
                status_code=422,
                detail=f"unknown policy '{body.policy}'; those for task '{runner.task}': {policies(runner.task)}",
            )
        try:
            runner.set_policy(body.policy)
        except (PolicyNotFoundError, ValueError) as err:
            raise invalid(err) from err
        return state()

    @app.post("/api/pause")
    def pause(body: PauseIn) -> StateOut:
        runner.pause(body.paused)
        return state()

    @app.post("/api/step")
    def step(body: StepIn) -> StateOut:
        try:
            runner.request_steps(body.steps)
        except ValueError as err:
            raise HTTPException(status_code=409, detail=str(err)) from err
        return state()

    @app.post("/api/reset")
    def reset(body: ResetIn) -> StateOut:
        runner.reset(body.seed)
        return state()

    @app.put("/api/speed")
    def set_speed(body: SpeedIn) -> StateOut:
        runner.set_speed(body.steps_per_second)
        return state()

    @app.post("/api/recordings/start")
    def start_recording() -> dict:
        try:
            return {"name": needs_recorder().start()}
        except RecordingError as err:
            raise HTTPException(status_code=409, detail=str(err)) from err

    @app.post("/api/recordings/stop")
    def stop_recording() -> RecordingOut:
        try:
            return _recording_out(needs_recorder().stop())
        except RecordingError as err:
            raise HTTPException(status_code=409, detail=str(err)) from err

    @app.get("/api/recordings")
    def list_recordings() -> list[RecordingOut]:
        return [_recording_out(r) for r in store.list()]

    @app.get("/api/recordings/{filename}")
    def download_recording(filename: str) -> FileResponse:
        try:
            path = store.path(filename)
        except ValueError as err:
            raise HTTPException(status_code=404, detail=str(err)) from err
        return FileResponse(
            path,
            media_type=MEDIA_TYPES[path.suffix[1:]],
            filename=path.name,
            content_disposition_type="inline",
        )

    return app
