"""The scene's static parameters: one frozen dataclass, every field with its unit, default and reason.

Units are the paper's: lengths in domain units (the domain is 100 x 100 x 100), time in simulation time (one step
is ``dt``), velocities in domain units per time, densities relative to the fluid's (the fluid has density 1).
"""

from __future__ import annotations

import dataclasses
import math

ADVECTION_SCHEMES = ("semi_lagrangian", "maccormack")
MAX_WIND_FRACTION = 0.2  # the largest side wind as a fraction of the max emitter speed: the paper's 20%


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Parameters of the scene. Defaults reproduce the paper's setup (32^3 cells, dt = 0.5, radius 10)."""

    resolution: int = 32
    """Cells per axis (any N >= 4). The paper's 32 is its largest that fit training on one A100."""
    domain_size: float = 100.0
    """Side of the cubic domain [units]. The table is the square z = 0, 0 <= x, y <= domain_size."""
    dt: float = 0.5
    """Time step [time]. The paper's upper limit for stable training."""
    viscosity: float = 0.0
    """Kinematic viscosity [units^2 / time], explicit diffusion. 0 by default: the semi-Lagrangian scheme's own
    diffusion, about |u| * cell_size / 2 = 5 units^2 / time for a jet at 32^3, already dwarfs any physical value
    a jet of Reynolds number ~100 would need (about 0.3), and the explicit term costs 15% of a step."""
    advection: str = "semi_lagrangian"
    """'semi_lagrangian' (first order, robust) or 'maccormack' (second order with a min/max limiter, 2x cost)."""

    emitter_grid: int = 8
    """Emitters per side: an emitter_grid x emitter_grid array of inlets, one per floor tile."""
    inlet_fraction: float = 0.6
    """Inlet side as a fraction of the tile side (12.5 units for 8 tiles): 0.6 gives 7.5 x 7.5 inlets."""
    max_emitter_speed: float = 5.0
    """Inflow speed [units / time] at output 1. Calibrated with gravity 0.03 (``python -m sim.calibrate``): the four
    emitters under a resting sphere at full output throw it above z = 80 at 32^3 (z = 31 at 16^3); at a steady 0.5
    they hold it floating just above the table (z = 10.8 at 32^3, 13.7 at 16^3, after 300 steps). The jet's CFL
    number (0.8 at 32^3) keeps advection on its fast path."""

    sphere_radius: float = 10.0
    """Sphere radius [units], the paper's."""
    sphere_density: float = 1.0
    """Sphere density relative to the fluid. 1 is Carlson's rigid-fluid case, where the projection's pressure
    force is exactly momentum-conserving."""
    gravity: float = 0.03
    """Downward acceleration of the spheres [units / time^2], net of buoyancy. The fluid's own weight is a
    hydrostatic pressure that open boundaries at p = 0 would turn into spurious flow, so it is left out of the
    fluid (it does not move an incompressible fluid of uniform density). A sphere released at z = 30 would land
    after 73 steps in vacuum; the fluid's added mass and drag make it 99 (32^3) to 102 (16^3)."""
    soft_width: float = 1.0
    """Width of the sphere's soft boundary [cells]: the volume fraction ramps from 1 to 0 over this distance,
    which keeps the coupling differentiable in the sphere's position."""

    smoke: bool = True
    """Simulate a passive smoke marker (for plume slices). Off in training: it does not affect the physics."""
    smoke_gradients: bool = False
    """Keep smoke in the autograd graph. Smoke never feeds back into the flow, so its gradient is useless for
    control and costs memory."""

    def __post_init__(self) -> None:
        checks = [
            (isinstance(self.resolution, int) and self.resolution >= 4, "resolution must be an int >= 4"),
            (self.domain_size > 0, "domain_size must be > 0"),
            (self.dt > 0, "dt must be > 0"),
            (self.viscosity >= 0, "viscosity must be >= 0"),
            (self.advection in ADVECTION_SCHEMES, f"advection must be one of {ADVECTION_SCHEMES}"),
            (
                isinstance(self.emitter_grid, int) and self.emitter_grid >= 1,
                "emitter_grid must be an int >= 1",
            ),
            (0 < self.inlet_fraction <= 1, "inlet_fraction must be in (0, 1]"),
            (self.max_emitter_speed > 0, "max_emitter_speed must be > 0"),
            (0 < self.sphere_radius < self.domain_size / 2, "sphere_radius must be in (0, domain_size / 2)"),
            (self.sphere_density > 0, "sphere_density must be > 0"),
            (self.gravity >= 0, "gravity must be >= 0"),
            (self.soft_width > 0, "soft_width must be > 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"SimConfig: {message} (got {self})")
        # Explicit diffusion is stable only below this number (7-point Laplacian in 3D).
        if self.viscosity * self.dt / self.cell_size**2 > 1 / 6:
            raise ValueError(
                f"SimConfig: viscosity {self.viscosity} is too large for explicit diffusion at dt={self.dt} "
                f"and cell size {self.cell_size:.3g} (need viscosity * dt / cell_size^2 <= 1/6)"
            )

    @property
    def cell_size(self) -> float:
        """Edge of one cubic cell [units]."""
        return self.domain_size / self.resolution

    @property
    def tile_size(self) -> float:
        """Edge of one emitter's floor tile [units]."""
        return self.domain_size / self.emitter_grid

    @property
    def sphere_volume(self) -> float:
        """Volume of one sphere [units^3]."""
        return 4.0 / 3.0 * math.pi * self.sphere_radius**3

    @property
    def max_wind_speed(self) -> float:
        """Largest allowed side wind [units / time]: 20% of the max emitter speed, as in the paper."""
        return MAX_WIND_FRACTION * self.max_emitter_speed
