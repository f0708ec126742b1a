"""The tank as a set of axis-aligned boxes filled with media, packed for the Numba tracer.

Regions are boxes in priority order: a point belongs to the first box that contains it. For the
tank (world frame: x along the tank, y across, z up; origin at the inner bottom corner):

0. ``liquid``   [0, L] x [0, W] x [0, H_liquid]   graded sugar solution
1. ``headspace``[0, L] x [0, W] x [H_liquid, H_tank]  air above the free surface
2. ``glass``    the outer box of the tank walls and bottom
3. ``world``    a large air box; a ray leaving it is finished

Every face of every box is a planar interface (walls, bottom, the liquid surface); the tracer
applies Snell's law and the Fresnel equations where the index jumps across it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..physics import medium as md


@dataclass
class Scene:
    """Boxes (priority order) and the media that fill them.

    Attributes
    ----------
    boxes : ndarray, shape (nb, 6)
        ``xmin, xmax, ymin, ymax, zmin, zmax`` of each box, m; the last is the world.
    box_medium : ndarray of int, shape (nb,)
        Index into ``media`` for each box.
    media : list of Medium
    names : list of str
        A name per box, for events and error messages.
    """

    boxes: np.ndarray
    box_medium: np.ndarray
    media: list
    names: list = field(default_factory=list)

    def packed(self) -> tuple:
        """Arrays the Numba kernels take: (boxes, box_medium, kind, par, tab, off, sigma_t)."""
        kind = np.array([m.kind for m in self.media], np.int64)
        par = np.ascontiguousarray(np.stack([m.params for m in self.media]))
        off = np.zeros(len(self.media) + 1, np.int64)
        off[1:] = np.cumsum([len(m.table) for m in self.media])
        tab = np.concatenate([m.table for m in self.media]).astype(float)
        sig = np.array([m.sigma_s + m.sigma_a for m in self.media], float)
        return (np.ascontiguousarray(self.boxes, float), np.asarray(self.box_medium, np.int64),
                kind, par, tab, off, sig)

    def region_of(self, point: np.ndarray) -> int:
        """Index of the first box containing ``point`` (-1 outside the world)."""
        p = np.asarray(point, float)
        for i, b in enumerate(self.boxes):
            if b[0] <= p[0] <= b[1] and b[2] <= p[1] <= b[3] and b[4] <= p[2] <= b[5]:
                return i
        return -1


LIQUID, HEADSPACE, GLASS, WORLD = 0, 1, 2, 3


def tank_scene(cfg: dict, liquid: md.Medium | None = None, extra_points: np.ndarray | None = None,
               margin: float = 0.5) -> Scene:
    """Build the tank scene of a validated config.

    Parameters
    ----------
    cfg : dict
        Validated config (``pipeline.config.load``).
    liquid : Medium, optional
        The liquid; default: ``medium.liquid_from_config(cfg)``.
    extra_points : ndarray (k, 3), optional
        Points that must lie inside the world box (laser, camera), besides the tank.
    margin : float
        Air margin around the tank and the extra points, m.
    """
    t = cfg["tank"]
    L, W, Ht, Hl = t["inner_length"], t["inner_width"], t["inner_height"], t["liquid_height"]
    tw, tb = t["wall_thickness"], t["bottom_thickness"]
    if liquid is None:
        liquid = md.liquid_from_config(cfg)
    air = md.homogeneous(t["air_index"])
    glass = md.homogeneous(t["glass_index"])
    pts = [np.array([-tw, -tw, -tb]), np.array([L + tw, W + tw, Ht]), np.asarray(cfg["laser"]["position"], float)]
    if extra_points is not None:
        pts.extend(np.atleast_2d(extra_points))
    pts = np.array(pts)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    boxes = np.array([
        [0.0, L, 0.0, W, 0.0, Hl],
        [0.0, L, 0.0, W, Hl, Ht],
        [-tw, L + tw, -tw, W + tw, -tb, Ht],
        [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]],
    ])
    return Scene(boxes, np.array([0, 1, 2, 1]), [liquid, air, glass], ["liquid", "headspace", "glass", "world"])


def single_medium_scene(medium: md.Medium, half_size: float = 10.0, ambient: float | None = None) -> Scene:
    """A world box filled with one medium (closed-form verification media)."""
    boxes = np.array([[-half_size, half_size] * 3], float)
    return Scene(boxes, np.array([0]), [medium], ["world"])
