"""Video frames of the world, drawn on the server without a browser: a top view and a side view side by side.

Top view (x right, y up): the table, the 8x8 emitters coloured by output, trails, spheres, goals ("+"), the
wind arrow. Side view (x right, z up): the smoke or speed in the x-z plane through the first sphere, the
emitters of that row as bars, spheres, goals, trails. A header names task and policy; a footer gives the step,
the frame number and the wind. Drawn with Pillow (a matplotlib dependency): a few milliseconds a frame.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from PIL import Image, ImageDraw, ImageFont

import sim
from app import slices
from app.scene import EMITTER_COLORMAP, sphere_color
from app.snapshot import Snapshot

PANEL = 480  # each view is PANEL x PANEL pixels; the frame is (2 PANEL) x PANEL, a multiple of 16 for H.264
PLOT = 380  # side of the plotted domain square in a panel [pixels]
LEFT, TOP = 50, 44  # where the domain square starts in a panel [pixels]; 50 px margins either side
BACKGROUND = (28, 30, 36)


@dataclasses.dataclass(frozen=True)
class FrameData:
    """What one video frame shows (K spheres, T trail points, G x G emitters, N x N slice cells)."""

    step: int
    frame: int  # index of this frame in its video
    task: str
    policy: str
    positions: np.ndarray  # [K, 3]
    goals: np.ndarray  # [K, 3]
    wind: np.ndarray  # [2] [units / time]
    outputs: np.ndarray  # [G, G] emitter outputs in [0, 1]
    trail: np.ndarray  # [T, K, 3] past positions, oldest first
    side_slice: np.ndarray  # [N, N] x-z plane at slice_y in [0, 1], rows from the top of the domain down
    slice_y: float  # y of the side view's plane [units]
    slice_field: str  # "smoke" or "speed"


def frame_from_snapshot(
    snapshot: Snapshot, trail: np.ndarray, frame: int, cfg: sim.SimConfig, slice_field: str = "smoke"
) -> FrameData:
    """Cut what the video needs out of a snapshot: the side view's plane runs through the first sphere."""
    slice_y = float(np.clip(snapshot.positions[0, 1], 0.0, cfg.domain_size))
    volume = slices.field_volume(snapshot.sim_state, slice_field, cfg)
    return FrameData(
        step=snapshot.step,
        frame=frame,
        task=snapshot.task,
        policy=snapshot.policy,
        positions=snapshot.positions,
        goals=snapshot.goals,
        wind=snapshot.wind,
        outputs=snapshot.outputs,
        trail=trail,
        side_slice=slices.vertical_slice(volume, slice_y, cfg),
        slice_y=slice_y,
        slice_field=slice_field,
    )


@functools.lru_cache(maxsize=4)
def _font(size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=size)


class FrameRenderer:
    """Draws FrameData into [PANEL, 2 PANEL, 3] uint8 RGB images."""

    def __init__(self, cfg: sim.SimConfig):
        self.cfg = cfg
        self.scale = PLOT / cfg.domain_size  # pixels per unit
        self.size = (2 * PANEL, PANEL)  # (width, height)

    def _to_pixels(self, a: float, b: float) -> tuple[float, float]:
        """Domain coordinates (horizontal a, vertical b) to a panel's pixel (column, row)."""
        return LEFT + a * self.scale, TOP + PLOT - b * self.scale

    def render(self, frame: FrameData) -> np.ndarray:
        image = Image.new("RGB", self.size, BACKGROUND)
        # Each view on its own canvas, so what lies outside (the two-object goals) is cut at the panel's edge.
        for index, draw_view in enumerate((self._draw_top, self._draw_side)):
            panel = Image.new("RGB", (PANEL, PANEL), BACKGROUND)
            draw_view(panel, ImageDraw.Draw(panel), frame)
            image.paste(panel, (index * PANEL, 0))
        self._draw_text(ImageDraw.Draw(image), frame)
        return np.asarray(image)

    def _draw_top(self, image: Image.Image, draw: ImageDraw.ImageDraw, frame: FrameData) -> None:
        cfg, g = self.cfg, self.cfg.emitter_grid
        x0, y1 = self._to_pixels(0.0, 0.0)
        x1, y0 = self._to_pixels(cfg.domain_size, cfg.domain_size)
        draw.rectangle((x0, y0, x1, y1), fill=(200, 195, 185))
        colors = slices.to_rgb(frame.outputs, EMITTER_COLORMAP)  # [G, G, 3]
        inset = 0.1 * cfg.tile_size
        for i in range(g):
            for j in range(g):
                a0, b1 = self._to_pixels(i * cfg.tile_size + inset, j * cfg.tile_size + inset)
                a1, b0 = self._to_pixels((i + 1) * cfg.tile_size - inset, (j + 1) * cfg.tile_size - inset)
                draw.rectangle((a0, b0, a1, b1), fill=tuple(int(c) for c in colors[i, j]))
        speed = float(np.linalg.norm(frame.wind))
        if speed > 1e-9:  # over the table's centre, under the spheres
            direction = frame.wind / speed
            length = 40.0 * speed / cfg.max_wind_speed
            centre = np.full(2, cfg.domain_size / 2)
            p0, p1 = (
                self._to_pixels(*(centre - direction * length / 2)),
                self._to_pixels(*(centre + direction * length / 2)),
            )
            draw.line((p0, p1), fill=(60, 120, 255), width=6)
            back = np.array(p1) - 16 * np.array([direction[0], -direction[1]])
            normal = 10 * np.array([direction[1], direction[0]])
            draw.polygon([p1, tuple(back + normal), tuple(back - normal)], fill=(60, 120, 255))
        self._draw_objects(draw, frame, axes=(0, 1))

    def _draw_side(self, image: Image.Image, draw: ImageDraw.ImageDraw, frame: FrameData) -> None:
        cfg = self.cfg
        plume = Image.fromarray(slices.to_rgb(frame.side_slice)).resize((PLOT, PLOT), Image.BILINEAR)
        image.paste(plume, (LEFT, TOP))
        x0, floor = self._to_pixels(0.0, 0.0)
        x1, _ = self._to_pixels(cfg.domain_size, 0.0)
        draw.rectangle((x0 - 4, floor, x1 + 4, floor + 6), fill=(200, 195, 185))
        row = slices.cell_index(frame.slice_y, cfg) * cfg.emitter_grid // cfg.resolution
        colors = slices.to_rgb(frame.outputs[:, row], EMITTER_COLORMAP)
        for i, output in enumerate(frame.outputs[:, row]):
            a0, b0 = self._to_pixels((i + 0.1) * cfg.tile_size, 2.0 + 10.0 * float(output))
            a1, _ = self._to_pixels((i + 0.9) * cfg.tile_size, 0.0)
            draw.rectangle((a0, b0, a1, floor), fill=tuple(int(c) for c in colors[i]))
        self._draw_objects(draw, frame, axes=(0, 2))

    def _draw_objects(self, draw: ImageDraw.ImageDraw, frame: FrameData, axes: tuple[int, int]) -> None:
        radius = self.cfg.sphere_radius * self.scale
        a, b = axes
        for k in range(frame.positions.shape[0]):
            color = sphere_color(k)
            if frame.trail.shape[0] >= 2:
                draw.line([self._to_pixels(p[a], p[b]) for p in frame.trail[:, k]], fill=color, width=2)
            cx, cy = self._to_pixels(frame.positions[k, a], frame.positions[k, b])
            draw.ellipse((cx - radius, cy - radius, cx + radius, cy + radius), fill=color, outline=(20, 20, 20))
            gx, gy = self._to_pixels(frame.goals[k, a], frame.goals[k, b])
            for width, fill in ((6, (255, 255, 255)), (3, color)):
                draw.line((gx - 9, gy, gx + 9, gy), fill=fill, width=width)
                draw.line((gx, gy - 9, gx, gy + 9), fill=fill, width=width)

    def _draw_text(self, draw: ImageDraw.ImageDraw, frame: FrameData) -> None:
        white, grey = (235, 235, 235), (170, 170, 180)
        title = f"fluid-streams   task {frame.task}   policy {frame.policy}"
        draw.text((LEFT, 12), title, fill=white, font=_font(16))
        side = f"side view: {frame.slice_field} in the x-z plane at y = {frame.slice_y:.0f}"
        draw.text((PANEL + LEFT, 12), side, fill=grey, font=_font(14))
        speed = float(np.linalg.norm(frame.wind))
        angle = float(np.degrees(np.arctan2(frame.wind[1], frame.wind[0]))) % 360
        wind = f"wind {speed:.2f} units/time towards {angle:.0f} deg" if speed > 1e-9 else "no wind"
        footer = f"step {frame.step}   frame {frame.frame}   {wind}"
        draw.text((LEFT, TOP + PLOT + 12), footer, fill=white, font=_font(15))
        draw.text(
            (PANEL + LEFT, TOP + PLOT + 12),
            "top view: x right, y up   side view: x right, z up",
            fill=grey,
            font=_font(14),
        )
