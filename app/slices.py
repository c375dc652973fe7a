"""Plume slices: a plane through the fluid, as values in [0, 1] and as a colour-mapped image.

Shared by the live scene (viser images) and the MP4 renderer. Values come from the sim state (smoke marker, or
fluid speed via `sim.cell_speed`), normalised so that 1 is a full emitter jet.
"""

from __future__ import annotations

import functools

import numpy as np

import sim

FIELDS = ("smoke", "speed")
AXES = ("vertical", "horizontal")


def field_volume(state, field: str, cfg: sim.SimConfig) -> np.ndarray:
    """[N, N, N] values in [0, 1] of episode 0, indexed [x, y, z]."""
    if field == "smoke":
        volume = state.smoke[0]
    elif field == "speed":
        volume = sim.cell_speed(state)[0] / cfg.max_emitter_speed
    else:
        raise ValueError(f"unknown slice field '{field}'; fields: {list(FIELDS)}")
    return np.clip(volume.detach().cpu().numpy(), 0.0, 1.0)


def cell_index(position: float, cfg: sim.SimConfig) -> int:
    """The cell layer containing `position` [units], clamped to the domain."""
    return int(np.clip(position / cfg.cell_size, 0, cfg.resolution - 1))


def vertical_slice(volume: np.ndarray, y: float, cfg: sim.SimConfig) -> np.ndarray:
    """The x-z plane at y, as an image: rows from the top of the domain down, columns along x. [N, N]"""
    return volume[:, cell_index(y, cfg), ::-1].T


def horizontal_slice(volume: np.ndarray, z: float, cfg: sim.SimConfig) -> np.ndarray:
    """The x-y plane at height z, as an image: rows along +y, columns along +x. [N, N]"""
    return volume[:, :, cell_index(z, cfg)].T


@functools.lru_cache(maxsize=8)
def colormap_lut(name: str) -> np.ndarray:
    """[256, 3] uint8 lookup table of a matplotlib colour map."""
    import matplotlib

    return (matplotlib.colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)


def to_rgb(values: np.ndarray, colormap: str = "magma") -> np.ndarray:
    """[..., 3] uint8 colours of values in [0, 1]."""
    index = (np.clip(np.nan_to_num(values), 0.0, 1.0) * 255).astype(np.intp)
    return colormap_lut(colormap)[index]


def to_rgba(values: np.ndarray, colormap: str = "magma", min_alpha: int = 30, max_alpha: int = 210) -> np.ndarray:
    """[H, W, 4] uint8 image of values in [0, 1]: faint where empty, never opaque: spheres show through."""
    alpha = (min_alpha + (max_alpha - min_alpha) * np.clip(np.nan_to_num(values), 0.0, 1.0) ** 0.5).astype(np.uint8)
    return np.concatenate([to_rgb(values, colormap), alpha[..., None]], axis=-1)
