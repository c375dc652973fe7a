"""The shared world: one `sim.World` stepped in its own thread at a fixed rate, the policy in the loop.

Every browser, the JSON API and the recorder talk to one `WorldRunner`. Its commands (goals, wind, task,
policy, pause, step, reset, speed) are thread-safe and validate their input: bad input raises ValueError with
a message and leaves the running world untouched. Readers get immutable `Snapshot`s. The app holds no physics:
stepping is `sim.World.step`, control is the policy's forward pass.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from collections.abc import Callable

import numpy as np
import torch

import sim
from app.goals import GOAL_HIGH, GOAL_LOW, TWO_OBJECT_GOALS, validate_goals
from app.policies import (
    DEFAULT_POLICY,
    SPHERES_PER_TASK,
    TASKS,
    Policy,
    PolicyLoader,
    load_pretrained_policy,
    why_it_cannot_drive,
)
from app.snapshot import History, Snapshot

HISTORY_STEPS = 300  # trail length and plot window [steps]: 10 s at the default 30 steps/s
MAX_STEPS_PER_SECOND = 240.0
CATCH_UP_STEPS = 3  # a slow step may be made up by up to this many steps back to back, keeping the mean rate


class WorldRunner:
    """The world in its own thread at `target_steps_per_second`, or stepped by hand with `step_once()`."""

    def __init__(
        self,
        cfg: sim.SimConfig,
        task: str = "move",
        policy: str | None = None,
        load_policy: PolicyLoader | None = None,
        steps_per_second: float = 30.0,
        device: str = "cpu",
        seed: int = 0,
    ):
        self.cfg = cfg
        self.device = device
        self._load_policy = load_policy or (lambda name: load_pretrained_policy(name, device=device))
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()  # held by commands and through each step
        self._history_lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._listeners: list[Callable[[Snapshot], None]] = []
        self._thread: threading.Thread | None = None
        self._stop = False
        self._paused = False
        self._pending_steps = 0
        self._error: str | None = None
        self._generation = 0
        self._wind = np.zeros(2)
        self._target_rate = self._validate_rate(steps_per_second)
        self._step_times: collections.deque[float] = collections.deque(maxlen=120)
        self._compute_ms: collections.deque[float] = collections.deque(maxlen=30)
        self.compute_seconds = 0.0  # total time spent in policy + sim steps (for benchmarks)
        self._history: collections.deque[tuple] = collections.deque(maxlen=HISTORY_STEPS)
        self._task = self._validate_task(task)
        policy_name = policy or DEFAULT_POLICY[task]
        self._policy_name = policy_name
        self._policy = self._checked_policy(self._load_policy(policy_name), policy_name, self._task)
        self._reset_locked()

    # ------------------------------------------------------------------ reading
    @property
    def task(self) -> str:
        return self._task

    @property
    def policy_name(self) -> str:
        return self._policy_name

    def snapshot(self) -> Snapshot:
        """The latest state, without waiting for a step in progress (views read it at their own rate)."""
        return self._latest

    def history(self) -> History:
        with self._history_lock:
            rows = list(self._history)
        k = SPHERES_PER_TASK[self._task]
        if not rows:
            empty = np.zeros(0)
            return History(empty, np.zeros((0, k, 3)), np.zeros((0, k)), empty, empty)
        # A task change clears the history, but a row of another K must never reach a view.
        rows = [r for r in rows if r[1].shape[0] == rows[-1][1].shape[0]]
        return History(
            steps=np.array([r[0] for r in rows]),
            positions=np.stack([r[1] for r in rows]),
            distances=np.stack([r[2] for r in rows]),
            mean_output=np.array([r[3] for r in rows]),
            max_output=np.array([r[4] for r in rows]),
        )

    def add_listener(self, listener: Callable[[Snapshot], None]) -> None:
        """Call `listener(snapshot)` after every step, in the stepping thread (keep it cheap)."""
        with self._lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: Callable[[Snapshot], None]) -> None:
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    # ------------------------------------------------------------------ commands
    def set_goals(self, goals) -> None:
        with self._lock:
            array = validate_goals(goals, SPHERES_PER_TASK[self._task])
            self._goals = torch.as_tensor(array[None], dtype=torch.float32, device=self.device)
            self._publish()

    def set_goal(self, index: int, goal) -> None:
        """Move one sphere's goal (what a dragged gizmo does)."""
        with self._lock:
            goals = self._goals[0].cpu().numpy().astype(np.float64)
            if not 0 <= index < goals.shape[0]:
                raise ValueError(f"sphere index must be in [0, {goals.shape[0] - 1}], got {index}")
            goals[index] = goal
            self.set_goals(goals)

    def random_goals(self) -> np.ndarray:
        with self._lock:
            goals = self._rng.uniform(GOAL_LOW, GOAL_HIGH, size=(SPHERES_PER_TASK[self._task], 3))
            self.set_goals(goals)
            return goals

    def set_wind(self, wind) -> None:
        """Side wind (x, y) [units / time], magnitude at most cfg.max_wind_speed."""
        array = np.asarray(wind, dtype=np.float64)
        if array.shape != (2,):
            raise ValueError(f"wind must be [x, y], got shape {list(array.shape)}")
        if not np.isfinite(array).all():
            raise ValueError("wind must be finite numbers (got NaN or infinity)")
        speed = float(np.linalg.norm(array))
        if speed > self.cfg.max_wind_speed * (1 + 1e-9):
            raise ValueError(
                f"wind speed {speed:.4g} exceeds the maximum {self.cfg.max_wind_speed:g} "
                f"(20% of the max emitter speed {self.cfg.max_emitter_speed:g})"
            )
        with self._lock:
            self._wind = array
            wind_tensor = torch.as_tensor(array[None], dtype=self._state.wind.dtype, device=self.device)
            self._state = dataclasses.replace(self._state, wind=wind_tensor)
            self._publish()

    def set_task(self, task: str) -> None:
        """Switch task and reset; picks the task's default policy when the current one cannot drive it."""
        task = self._validate_task(task)
        with self._lock:
            if self._policy_controls(self._policy) not in (None, SPHERES_PER_TASK[task]):
                name = DEFAULT_POLICY[task]
                policy = self._checked_policy(self._load_policy(name), name, task)
                self._policy, self._policy_name = policy, name
            self._task = task
            self._reset_locked()

    def set_policy(self, name: str) -> None:
        policy = self._load_policy(name)  # outside the lock: reading weights must not stall the world
        with self._lock:
            self._policy = self._checked_policy(policy, name, self._task)
            self._policy_name = name
            self._hidden = self._policy.initial_hidden(1)
            self._generation += 1
            self._publish()

    def pause(self, paused: bool = True) -> None:
        with self._lock:
            self._paused = bool(paused)
            self._pending_steps = 0
            if not paused:
                self._error = None
            self._publish()
            self._wake.notify_all()

    def request_steps(self, count: int = 1) -> None:
        """Advance `count` steps while paused (the GUI's single step)."""
        if not 1 <= int(count) <= 1000:
            raise ValueError(f"step count must be in [1, 1000], got {count}")
        with self._lock:
            if not self._paused:
                raise ValueError("the world is running; pause it before stepping by hand")
            self._pending_steps += int(count)
            self._wake.notify_all()

    def reset(self, seed: int | None = None) -> None:
        with self._lock:
            if seed is not None:
                self._rng = np.random.default_rng(seed)
            self._reset_locked()

    def set_speed(self, steps_per_second: float) -> None:
        rate = self._validate_rate(steps_per_second)
        with self._lock:
            self._target_rate = rate
            self._publish()
            self._wake.notify_all()

    # ------------------------------------------------------------------ stepping
    def step_once(self) -> Snapshot:
        """Policy + one sim step, synchronously (headless recording, tests); returns the new snapshot."""
        with self._lock:
            start = time.perf_counter()
            with torch.no_grad():
                state = self._state
                outputs, self._hidden = self._policy(state.positions, state.velocities, self._goals, self._hidden)
                self._state = self._world.step(state, outputs.to(state.positions.dtype))
            now = time.perf_counter()
            self._compute_ms.append(1000.0 * (now - start))
            self.compute_seconds += now - start
            self._step_times.append(now)
            snapshot = self._publish()
            row = (
                snapshot.step,
                snapshot.positions,
                snapshot.distances,
                snapshot.outputs.mean(),
                snapshot.outputs.max(),
            )
            with self._history_lock:
                self._history.append(row)
            listeners = list(self._listeners)
        for listener in listeners:
            listener(snapshot)
        return snapshot

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the world is already running")
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="world-runner", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        with self._lock:
            self._stop = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        next_time = time.perf_counter()
        while True:
            with self._lock:
                while not self._stop and self._paused and self._pending_steps == 0:
                    self._wake.wait()
                if self._stop:
                    return
                if self._paused:
                    self._pending_steps -= 1
                period = 1.0 / self._target_rate
            try:
                self.step_once()
            except (ValueError, RuntimeError) as err:
                # The sim rejected a step (say a NaN output): stop stepping, keep serving, say why.
                with self._lock:
                    self._error = f"stepping stopped: {err}"
                    self._paused = True
                    self._publish()
                continue
            if self._paused:
                next_time = time.perf_counter()
                continue
            next_time += period
            delay = next_time - time.perf_counter()
            if delay > 0:
                with self._lock:
                    # Wakes early on speed, pause and stop commands.
                    self._wake.wait(delay)
            elif delay < -CATCH_UP_STEPS * period:
                next_time = time.perf_counter()  # far behind: give up the lost time rather than burst

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _validate_task(task: str) -> str:
        if task not in TASKS:
            raise ValueError(f"unknown task '{task}'; tasks: {list(TASKS)}")
        return task

    @staticmethod
    def _validate_rate(rate: float) -> float:
        rate = float(rate)
        if not (math.isfinite(rate) and 0.5 <= rate <= MAX_STEPS_PER_SECOND):
            raise ValueError(f"steps per second must be in [0.5, {MAX_STEPS_PER_SECOND:g}], got {rate}")
        return rate

    @staticmethod
    def _policy_controls(policy: Policy) -> int | None:
        config = getattr(policy, "config", None)
        return getattr(config, "num_spheres", None)

    def _checked_policy(self, policy: Policy, name: str, task: str) -> Policy:
        reason = why_it_cannot_drive(name, task, self._policy_controls(policy), getattr(policy, "sees_flow", False))
        if reason is not None:
            raise ValueError(reason)
        return policy

    def _start_positions(self, task: str, goals: np.ndarray) -> np.ndarray:
        r = self.cfg.sphere_radius
        if task == "keep":
            return goals.copy()
        count = SPHERES_PER_TASK[task]
        for _ in range(1000):
            xy = self._rng.uniform(GOAL_LOW[:2], GOAL_HIGH[:2], size=(count, 2))
            if count == 1 or np.linalg.norm(xy[0] - xy[1]) > 2 * r + 1:
                break
        return np.concatenate([xy, np.full((count, 1), r)], axis=1)  # resting on the table

    def _reset_locked(self) -> None:
        task = self._task
        count = SPHERES_PER_TASK[task]
        if task == "two_objects":
            goals = TWO_OBJECT_GOALS.copy()
        else:
            goals = self._rng.uniform(GOAL_LOW, GOAL_HIGH, size=(count, 3))
        positions = self._start_positions(task, goals)
        as_tensor = lambda a: torch.as_tensor(a[None], dtype=torch.float32, device=self.device)  # noqa: E731
        if getattr(self, "_world", None) is None or self._world.num_spheres != count:
            self._world = sim.World(self.cfg, batch_size=1, num_spheres=count, device=self.device)
        self._goals = as_tensor(goals)
        self._state = self._world.reset(
            positions=as_tensor(positions),
            velocities=as_tensor(np.zeros_like(goals)),
            wind=as_tensor(self._wind),
        )
        self._hidden = self._policy.initial_hidden(1)
        with self._history_lock:
            self._history.clear()
        self._step_times.clear()
        self._error = None
        self._generation += 1
        self._publish()

    def _measured_rate(self) -> float:
        times = [t for t in self._step_times if t > time.perf_counter() - 2.0]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def _publish(self) -> Snapshot:
        """Make the current state the one readers see (under _lock); a single reference swap for them."""
        self._latest = self._snapshot_locked()
        return self._latest

    def _snapshot_locked(self) -> Snapshot:
        state = self._state
        return Snapshot(
            step=int(state.step),
            task=self._task,
            policy=self._policy_name,
            positions=state.positions[0].detach().cpu().numpy().astype(np.float64),
            velocities=state.velocities[0].detach().cpu().numpy().astype(np.float64),
            goals=self._goals[0].cpu().numpy().astype(np.float64),
            wind=self._wind.copy(),
            outputs=state.emitter_outputs[0].detach().cpu().numpy().astype(np.float64),
            paused=self._paused,
            target_steps_per_second=self._target_rate,
            steps_per_second=0.0 if self._paused else self._measured_rate(),
            ms_per_step=float(np.mean(self._compute_ms)) if self._compute_ms else 0.0,
            error=self._error,
            generation=self._generation,
            sim_state=state,
        )
