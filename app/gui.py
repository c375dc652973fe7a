"""The viser GUI: task and policy, run controls, wind, plume slices, live plots, recording, a status line.

Every control acts on the shared `WorldRunner`, so all browsers steer one world; `refresh()` (a scene-loop
hook) brings the controls back in line when the world was changed elsewhere (another browser, the JSON API). A
callback compares with the world before acting, so a value set by `refresh()` does not act twice.
"""

from __future__ import annotations

import math
import time

import numpy as np
import viser
import viser.uplot

from app import slices
from app.policies import TASKS, policies_for_task
from app.recording import Recorder, RecordingError
from app.scene import PlaygroundScene, SceneLoop, sphere_color
from app.world_runner import WorldRunner

PLOT_PERIOD = 0.2  # seconds between plot updates
STATUS_PERIOD = 0.25  # seconds between status and control refreshes
POLICY_LIST_PERIOD = 5.0  # seconds between re-readings of models/pretrained/ for the policy list (new exports)


class PlaygroundGui:
    def __init__(
        self,
        server: viser.ViserServer,
        runner: WorldRunner,
        scene: PlaygroundScene,
        loop: SceneLoop,
        recorder: Recorder | None = None,
    ):
        self.server, self.runner, self.scene, self.loop, self.recorder = server, runner, scene, loop, recorder
        self._last_status = self._last_plot = 0.0
        self._plot_spheres = -1
        self._policy_list: tuple[tuple, float, tuple[str, ...]] = ((), 0.0, ())  # (for what, when, names)
        gui = server.gui
        snapshot = runner.snapshot()
        self.gui_status = gui.add_markdown("starting ...")

        with gui.add_folder("Task"):
            self.gui_task = gui.add_dropdown("Task", TASKS, initial_value=snapshot.task)
            self.gui_policy = gui.add_dropdown(
                "Policy", self._policy_options(snapshot.task, snapshot.policy, False), initial_value=snapshot.policy
            )
            self.gui_experiments = gui.add_checkbox(
                "Experiment policies",
                initial_value=False,
                hint="also list the experiments of models/EXPERIMENTS.md that can drive this task",
            )
            self.gui_random_goal = gui.add_button("Random goal", icon=viser.Icon.DICE)
            self.gui_reset = gui.add_button("Reset", icon=viser.Icon.REFRESH)
        with gui.add_folder("Run"):
            self.gui_paused = gui.add_checkbox("Paused", initial_value=snapshot.paused)
            self.gui_step = gui.add_button(
                "Single step", icon=viser.Icon.PLAYER_TRACK_NEXT, disabled=not snapshot.paused
            )
            self.gui_speed = gui.add_slider(
                "Steps/s", min=1, max=120, step=1, initial_value=round(snapshot.target_steps_per_second)
            )
        with gui.add_folder("Wind"):
            self.gui_wind_on = gui.add_checkbox("Wind on", initial_value=False)
            self.gui_wind_strength = gui.add_slider(
                "Strength %",
                min=0.0,
                max=20.0,
                step=0.5,
                initial_value=10.0,
                hint="percent of the max emitter speed",
            )
            self.gui_wind_direction = gui.add_slider(
                "Direction deg",
                min=0,
                max=355,
                step=5,
                initial_value=0,
                hint="0 = towards +x, 90 = towards +y",
            )
        with gui.add_folder("Plume slices"):
            settings = scene.slice_settings
            self.gui_slice_field = gui.add_dropdown("Shows", slices.FIELDS, initial_value=settings.field)
            self.gui_vertical_on = gui.add_checkbox("Vertical (x-z)", initial_value=settings.vertical_visible)
            self.gui_vertical_y = gui.add_slider(
                "at y", min=0.0, max=runner.cfg.domain_size, step=1.0, initial_value=settings.vertical_y
            )
            self.gui_horizontal_on = gui.add_checkbox("Horizontal (x-y)", initial_value=settings.horizontal_visible)
            self.gui_horizontal_z = gui.add_slider(
                "at z", min=0.0, max=runner.cfg.domain_size, step=1.0, initial_value=settings.horizontal_z
            )
        self._plot_folder = gui.add_folder("Plots")
        self.gui_distance_plot = self.gui_output_plot = None
        with gui.add_folder("Recording"):
            self.gui_record = gui.add_button(
                "Start recording", icon=viser.Icon.PLAYER_RECORD, disabled=recorder is None
            )
            self.gui_download = gui.add_button("Download last MP4", icon=viser.Icon.DOWNLOAD, disabled=True)
            self.gui_record_status = gui.add_markdown("No recording yet.")
        self._connect()
        loop.hooks.append(lambda _seconds: self.refresh())

    # ------------------------------------------------------------------ callbacks
    def _connect(self) -> None:
        runner, scene = self.runner, self.scene

        @self.gui_task.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.target.value != runner.task:
                self._act(event, lambda: runner.set_task(event.target.value))

        @self.gui_experiments.on_update
        def _(event: viser.GuiEvent) -> None:
            snapshot = runner.snapshot()
            self.gui_policy.options = self._policy_options(snapshot.task, snapshot.policy, event.target.value)
            self.gui_policy.value = snapshot.policy

        @self.gui_policy.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.target.value != runner.policy_name:
                self._act(event, lambda: runner.set_policy(event.target.value))

        self.gui_random_goal.on_click(lambda event: self._act(event, runner.random_goals))
        self.gui_reset.on_click(lambda event: self._act(event, runner.reset))

        @self.gui_paused.on_update
        def _(event: viser.GuiEvent) -> None:
            self.gui_step.disabled = not event.target.value
            if event.target.value != runner.snapshot().paused:
                runner.pause(event.target.value)

        self.gui_step.on_click(lambda event: self._act(event, runner.request_steps))

        @self.gui_speed.on_update
        def _(event: viser.GuiEvent) -> None:
            if abs(event.target.value - runner.snapshot().target_steps_per_second) > 1e-9:
                self._act(event, lambda: runner.set_speed(event.target.value))

        for handle in (self.gui_wind_on, self.gui_wind_strength, self.gui_wind_direction):
            handle.on_update(self._on_wind)

        def on_slice(_event) -> None:
            settings = scene.slice_settings
            settings.field = self.gui_slice_field.value
            settings.vertical_visible = self.gui_vertical_on.value
            settings.vertical_y = float(self.gui_vertical_y.value)
            settings.horizontal_visible = self.gui_horizontal_on.value
            settings.horizontal_z = float(self.gui_horizontal_z.value)

        for handle in (
            self.gui_slice_field,
            self.gui_vertical_on,
            self.gui_vertical_y,
            self.gui_horizontal_on,
            self.gui_horizontal_z,
        ):
            handle.on_update(on_slice)

        self.gui_record.on_click(self._on_record)
        self.gui_download.on_click(self._on_download)

    def _act(self, event, action) -> None:
        """Run a command on the world; show the client what was wrong instead of failing silently."""
        try:
            action()
        except (ValueError, RecordingError) as err:
            if event.client is not None:
                event.client.add_notification("Not done", str(err), color="red", auto_close_seconds=8.0)

    def _wanted_wind(self) -> np.ndarray:
        if not self.gui_wind_on.value:
            return np.zeros(2)
        speed = self.gui_wind_strength.value / 100.0 * self.runner.cfg.max_emitter_speed
        angle = math.radians(self.gui_wind_direction.value)
        return speed * np.array([math.cos(angle), math.sin(angle)])

    def _on_wind(self, event: viser.GuiEvent) -> None:
        wind = self._wanted_wind()
        if not np.allclose(wind, self.runner.snapshot().wind, atol=1e-6):
            self._act(event, lambda: self.runner.set_wind(wind))

    def _on_record(self, event: viser.GuiEvent) -> None:
        recorder = self.recorder
        if recorder.recording is None:
            self._act(event, recorder.start)
        else:
            self._act(event, recorder.stop)
        self._refresh_recording()

    def _on_download(self, event: viser.GuiEvent) -> None:
        info = self.recorder.last if self.recorder else None
        if info is None or event.client is None:
            return
        mp4 = next(name for name in info.files if name.endswith(".mp4"))
        event.client.send_file_download(mp4, self.recorder.store.path(mp4).read_bytes())

    # ------------------------------------------------------------------ refresh (scene-loop thread)
    def refresh(self) -> None:
        now = time.perf_counter()
        if now - self._last_plot >= PLOT_PERIOD:
            self._last_plot = now
            self._refresh_plots()
        if now - self._last_status < STATUS_PERIOD:
            return
        self._last_status = now
        snapshot = self.runner.snapshot()
        state = "paused" if snapshot.paused else "running"
        viewers = len(self.server.get_clients())
        status = (
            f"**{state}** · {snapshot.steps_per_second:.1f} steps/s (target "
            f"{snapshot.target_steps_per_second:g}) · {snapshot.ms_per_step:.1f} ms/step · scene "
            f"{self.loop.measured_hz:.0f} Hz · step {snapshot.step} · viewers {viewers}"
        )
        if snapshot.error:
            status += f"\n\n**{snapshot.error}**"
        self.gui_status.content = status
        # A control the user touched in the last second may still have its callback in flight: leave it be.
        settled = lambda *handles: all(time.time() - h.update_timestamp > 1.0 for h in handles)  # noqa: E731
        if settled(self.gui_task):
            self.gui_task.value = snapshot.task
        options = self._policy_options(snapshot.task, snapshot.policy, self.gui_experiments.value)
        if settled(self.gui_policy):
            if tuple(self.gui_policy.options) != options:
                self.gui_policy.options = options
            self.gui_policy.value = snapshot.policy
        if settled(self.gui_paused):
            self.gui_paused.value = snapshot.paused
        self.gui_step.disabled = not snapshot.paused
        if settled(self.gui_speed) and abs(self.gui_speed.value - snapshot.target_steps_per_second) >= 0.5:
            self.gui_speed.value = float(np.clip(round(snapshot.target_steps_per_second), 1, 120))
        wind_handles = (self.gui_wind_on, self.gui_wind_strength, self.gui_wind_direction)
        if settled(*wind_handles) and not np.allclose(self._wanted_wind(), snapshot.wind, atol=1e-6):
            speed = float(np.linalg.norm(snapshot.wind))
            self.gui_wind_on.value = speed > 0
            if speed > 0:
                self.gui_wind_strength.value = round(200 * speed / self.runner.cfg.max_emitter_speed) / 2
                self.gui_wind_direction.value = round(math.degrees(math.atan2(*snapshot.wind[::-1])) / 5) * 5 % 360
        self._refresh_recording()

    def _refresh_recording(self) -> None:
        recorder = self.recorder
        if recorder is None:
            return
        self.gui_record.label = "Stop recording" if recorder.recording else "Start recording"
        self.gui_download.disabled = recorder.last is None
        if recorder.recording:
            self.gui_record_status.content = f"Recording **{recorder.recording}** ..."
        elif recorder.last is not None:
            self.gui_record_status.content = (
                f"Saved **{recorder.last.name}**: {recorder.last.frames} frames, "
                f"{recorder.last.bytes / 1e6:.1f} MB ({', '.join(recorder.last.files)})"
            )

    def _refresh_plots(self) -> None:
        history = self.runner.history()
        if len(history.steps) < 2:
            return
        count = history.distances.shape[1]
        if count != self._plot_spheres:
            self._build_plots(count, history)
            return
        self.gui_distance_plot.data = (
            history.steps.astype(float),
            *(history.distances[:, k] for k in range(count)),
        )
        self.gui_output_plot.data = (history.steps.astype(float), history.mean_output, history.max_output)

    def _build_plots(self, count: int, history) -> None:
        for plot in (self.gui_distance_plot, self.gui_output_plot):
            if plot is not None:
                plot.remove()
        x_axis = viser.uplot.Series(label="step")
        scales = {"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)}
        color = lambda k: "rgb({},{},{})".format(*sphere_color(k))  # noqa: E731
        with self._plot_folder:
            self.gui_distance_plot = self.server.gui.add_uplot(
                (history.steps.astype(float), *(history.distances[:, k] for k in range(count))),
                (
                    x_axis,
                    *(viser.uplot.Series(label=f"sphere {k + 1}", stroke=color(k), width=2) for k in range(count)),
                ),
                title="Distance to goal",
                scales=scales,
                aspect=1.6,
            )
            self.gui_output_plot = self.server.gui.add_uplot(
                (history.steps.astype(float), history.mean_output, history.max_output),
                (
                    x_axis,
                    viser.uplot.Series(label="mean", stroke="rgb(240,120,40)", width=2),
                    viser.uplot.Series(label="max", stroke="rgb(120,120,240)", width=1),
                ),
                title="Emitter output",
                scales=scales,
                aspect=1.6,
            )
        self._plot_spheres = count

    def _policy_options(self, task: str, current: str, experiments: bool) -> tuple[str, ...]:
        """The dropdown's names: the policies that can drive `task`, and the current one in any case."""
        wanted = (task, current, experiments)
        listed_for, listed_at, options = self._policy_list
        if wanted != listed_for or time.monotonic() - listed_at > POLICY_LIST_PERIOD:
            try:
                names = policies_for_task(task, experiments=experiments)
            except ImportError:
                names = []
            options = tuple(names) if current in names else (current, *names)
            self._policy_list = (wanted, time.monotonic(), options)
        return options
