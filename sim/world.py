"""One simulation step as a chain of pure calls, and ``World``, which checks inputs and holds the static parts.

step(params, state, outputs) -> state:
    advect the velocity by itself          (sim.advection, boundary ghosts from sim.wind)
    diffuse it (viscosity)                 (sim.grid.laplacian)
    blend it toward the spheres            (sim.spheres)
    impose the emitters on the floor       (sim.emitters)
    project it divergence-free             (sim.pressure)
    move the spheres: pressure + gravity   (sim.spheres)
    resolve floor and sphere contacts      (sim.spheres)
    advance the smoke                      (sim.smoke)

The step branches on tensor values in two places: the advection's fast path when every backtrace stays within
one cell, and the ghosts' inflow when some episode has wind. ``World(compile_step=True)`` decides both before the
step and runs it through ``torch.compile`` (one fused graph, no host sync inside): 3x faster forward and backward
at 32^3 on the CPU (README, Benchmark), its values the eager step's up to float rounding.
"""

from __future__ import annotations

import dataclasses

import torch

from sim import emitters, smoke, spheres
from sim.advection import advect, within_one_cell
from sim.config import SimConfig
from sim.grid import laplacian, to_cells, velocity_at_cells, velocity_at_faces
from sim.pressure import PressureSolver, project
from sim.state import SimState
from sim.wind import component_pad, is_calm, uniform_wind


@dataclasses.dataclass(frozen=True)
class SimParams:
    """What stays fixed for a World: the config and tensors derived from it once.

    Attributes:
        cfg: the scene's parameters.
        solver: the pressure solver's eigen-decomposition.
        coverage: [N, G] inlet coverage of the floor cells along one axis.
        face_axes: per velocity axis, the 1D face coordinates [units] along x, y, z.
    """

    cfg: SimConfig
    solver: PressureSolver
    coverage: torch.Tensor
    face_axes: tuple[list[torch.Tensor], ...]

    @staticmethod
    def create(cfg: SimConfig, device, dtype) -> SimParams:
        return SimParams(
            cfg=cfg,
            solver=PressureSolver.create(cfg.resolution, cfg.cell_size, device, dtype),
            coverage=emitters.inlet_coverage(cfg, device, dtype),
            face_axes=tuple(spheres.face_axes(cfg.resolution, cfg.cell_size, a, device, dtype) for a in range(3)),
        )


def self_advect(velocity, wind: torch.Tensor, cfg: SimConfig, near: bool | None = None, calm: bool | None = None):
    """Advect each velocity component along the flow, the upwind sides' ghosts bringing in the wind.

    near: every backtrace moves at most one cell per axis; calm: no episode has wind. Each is checked when None.
    """
    centred = [to_cells(component, axis) for axis, component in enumerate(velocity)]
    scale = cfg.dt / cfg.cell_size
    displacements = [
        tuple(v * scale for v in velocity_at_faces(centred, component, axis)) for axis, component in enumerate(velocity)
    ]
    if near is None:
        near = within_one_cell(*displacements)
    return tuple(
        advect(component, displacement, component_pad(wind, axis, calm), cfg.advection, near)
        for axis, (component, displacement) in enumerate(zip(velocity, displacements))
    )


def diffuse(velocity, cfg: SimConfig):
    """Explicit viscous diffusion u += nu dt lap(u)."""
    if cfg.viscosity == 0:
        return velocity
    return tuple(v + cfg.viscosity * cfg.dt * laplacian(v, cfg.cell_size) for v in velocity)


def step(
    params: SimParams, state: SimState, outputs: torch.Tensor, near: bool | None = None, calm: bool | None = None
) -> SimState:
    """Advance every episode by one time step under emitter outputs [B, G, G] in [0, 1]. Differentiable.

    near, calm: the two branches (module docstring), decided by the caller or, when None, here.
    """
    cfg = params.cfg
    velocity = self_advect(state.velocity, state.wind, cfg, near, calm)
    velocity = diffuse(velocity, cfg)

    width = cfg.soft_width * cfg.cell_size
    phis = [spheres.volume_fractions(state.positions, params.face_axes[a], cfg.sphere_radius, width) for a in range(3)]
    velocity = tuple(
        spheres.blend_velocity(v, phi, state.velocities[..., a]) for a, (v, phi) in enumerate(zip(velocity, phis))
    )
    floor = emitters.floor_velocity(params.coverage, outputs, cfg.max_emitter_speed)
    velocity = (*velocity[:2], emitters.apply_floor(velocity[2], floor))
    velocity, pressure, gradient = project(params.solver, velocity, cfg.cell_size)

    gravity = torch.tensor([0.0, 0.0, -cfg.gravity], device=outputs.device, dtype=outputs.dtype)
    velocities = state.velocities + spheres.pressure_velocity_change(phis, gradient, cfg) + gravity * cfg.dt
    positions = state.positions + velocities * cfg.dt
    positions, velocities = spheres.sphere_collisions(positions, velocities, cfg.sphere_radius)
    positions, velocities = spheres.floor_contact(positions, velocities, cfg.sphere_radius)

    marker = state.smoke
    if cfg.smoke:
        if cfg.smoke_gradients:
            marker = smoke.advance(
                marker, velocity_at_cells(velocity), floor, state.wind, cfg.dt, cfg.cell_size, cfg.advection
            )
        else:
            with torch.no_grad():
                marker = smoke.advance(
                    marker,
                    velocity_at_cells(velocity).detach(),
                    floor.detach(),
                    state.wind,
                    cfg.dt,
                    cfg.cell_size,
                    cfg.advection,
                )

    vx, vy, vz = velocity
    return SimState(
        positions=positions,
        velocities=velocities,
        velocity_x=vx,
        velocity_y=vy,
        velocity_z=vz,
        pressure=pressure,
        smoke=marker,
        wind=state.wind,
        emitter_outputs=outputs,
        step=state.step + 1,
    )


def _resolve_device(device) -> torch.device:
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"unknown device {device!r}: use 'cpu', 'cuda' or 'cuda:N'") from error
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available on this machine")
    if resolved.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {device!r}: use 'cpu', 'cuda' or 'cuda:N'")
    return resolved


class World:
    """B episodes of the scene with K spheres each: checks inputs, then calls the pure ``step``.

    >>> world = World(SimConfig(), batch_size=4, num_spheres=1)
    >>> state = world.reset(positions=torch.tensor([50., 50., 30.]).expand(4, 1, 3))
    >>> state = world.step(state, torch.full((4, 8, 8), 0.5))

    compile_step: run the step through ``torch.compile`` (module docstring). The first step of each batch shape
    then compiles for a minute or two (kernels are cached on disk for later processes), so it pays for runs of
    many thousand steps: training and evaluation, not the playground.
    """

    def __init__(
        self,
        cfg: SimConfig | None = None,
        batch_size: int = 1,
        num_spheres: int = 1,
        device="cpu",
        dtype: torch.dtype = torch.float32,
        compile_step: bool = False,
    ):
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if not isinstance(num_spheres, int) or num_spheres < 0:
            raise ValueError(f"num_spheres must be a non-negative int, got {num_spheres!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.cfg = cfg if cfg is not None else SimConfig()
        self.batch_size = batch_size
        self.num_spheres = num_spheres
        self.device = _resolve_device(device)
        self.dtype = dtype
        self.params = SimParams.create(self.cfg, self.device, dtype)
        self._compiled_step = None
        if compile_step:
            # One graph per combination of the two branches, grad mode, whether the state requires grad (a
            # truncated-BPTT window's first step does not) and batch size: more than dynamo's default of 8.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 32)
            # dynamic=False: a World's shapes never change, and static shapes compile to the fastest kernels.
            self._compiled_step = torch.compile(step, dynamic=False)

    def _check(self, name: str, value, shape: tuple[int, ...]) -> torch.Tensor:
        if not isinstance(value, torch.Tensor):
            try:
                value = torch.as_tensor(value, dtype=self.dtype)
            except (TypeError, ValueError, RuntimeError) as error:
                raise ValueError(
                    f"{name} must be a tensor of shape {list(shape)}, got {type(value).__name__}"
                ) from error
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} must have shape {list(shape)}, got {list(value.shape)}")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} contains NaN or infinite values")
        return value.to(device=self.device, dtype=self.dtype)

    def reset(self, positions, velocities=None, wind=None) -> SimState:
        """Fluid at rest (moving with the wind, if any), spheres at ``positions`` [B, K, 3].

        velocities: [B, K, 3] initial sphere velocities (default 0). wind: [B, 2] horizontal side wind (default 0),
        each at most ``cfg.max_wind_speed`` in magnitude.
        """
        B, K, N, G = self.batch_size, self.num_spheres, self.cfg.resolution, self.cfg.emitter_grid
        positions = self._check("positions", positions, (B, K, 3))
        velocities = (
            torch.zeros_like(positions) if velocities is None else self._check("velocities", velocities, (B, K, 3))
        )
        wind = self.check_wind(wind)
        vx, vy, vz = uniform_wind(wind, N)
        cells = torch.zeros((B, N, N, N), device=self.device, dtype=self.dtype)
        return SimState(
            positions=positions,
            velocities=velocities,
            velocity_x=vx,
            velocity_y=vy,
            velocity_z=vz,
            pressure=cells,
            smoke=cells.clone(),
            wind=wind,
            emitter_outputs=torch.zeros((B, G, G), device=self.device, dtype=self.dtype),
        )

    def check_wind(self, wind) -> torch.Tensor:
        """Validate a wind [B, 2]: finite and at most ``cfg.max_wind_speed`` in magnitude. None means no wind."""
        if wind is None:
            return torch.zeros((self.batch_size, 2), device=self.device, dtype=self.dtype)
        wind = self._check("wind", wind, (self.batch_size, 2))
        speed = float(wind.norm(dim=-1).max())
        if speed > self.cfg.max_wind_speed * (1 + 1e-6):
            raise ValueError(
                f"wind speed {speed:.4g} exceeds the maximum {self.cfg.max_wind_speed:.4g} (20% of max_emitter_speed)"
            )
        return wind

    def set_wind(self, state: SimState, wind) -> SimState:
        """Change the wind of running episodes to ``wind`` [B, 2].

        The ambient air changes with it: the difference between the new and the old wind is added to the whole
        velocity field (a uniform, divergence-free field, so the flow stays consistent), and from then on the new
        upwind sides bring it in.
        """
        wind = self.check_wind(wind)
        change = uniform_wind(wind - state.wind, self.cfg.resolution)
        vx, vy, vz = (v + dv for v, dv in zip(state.velocity, change))
        return dataclasses.replace(state, velocity_x=vx, velocity_y=vy, velocity_z=vz, wind=wind)

    def step(self, state: SimState, outputs) -> SimState:
        """Advance by one step under emitter outputs [B, G, G] in [0, 1]."""
        G = self.cfg.emitter_grid
        outputs = self._check("outputs", outputs, (self.batch_size, G, G))
        low, high = float(outputs.detach().min()), float(outputs.detach().max())
        if low < 0 or high > 1:
            raise ValueError(f"emitter outputs must lie in [0, 1], got values in [{low:.4g}, {high:.4g}]")
        if state.positions.shape != (self.batch_size, self.num_spheres, 3):
            raise ValueError(
                f"state has positions of shape {list(state.positions.shape)}, this world expects "
                f"[{self.batch_size}, {self.num_spheres}, 3]"
            )
        if self._compiled_step is None:
            return step(self.params, state, outputs)
        # The step counter, a Python int, would be compiled in as a constant, one graph per value: it is counted
        # out here instead.
        advanced = self._compiled_step(
            self.params,
            dataclasses.replace(state, step=0),
            outputs,
            near=self.fluid_within_one_cell(state),
            calm=is_calm(state.wind),
        )
        return dataclasses.replace(advanced, step=state.step + 1)

    def fluid_within_one_cell(self, state: SimState) -> bool:
        """Whether the fastest fluid moves at most one cell per step: then so does every backtrace, whose
        displacements are averages of the velocity (a bound that can send an edge case down the general path,
        which gives the same values)."""
        return within_one_cell(state.velocity, scale=self.cfg.dt / self.cfg.cell_size)
