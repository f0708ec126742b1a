"""The scene preview (``rrte simulate --preview``): the render with the tank drawn faintly, cropped
to the tank.

A render is black but for the beam: the model's glass scatters nothing. So that a person sees the
experiment, the preview draws the glass edges, the bottom and the liquid surface as thin dim lines
(and tints the liquid's front face), as a camera would see them under dim light: each edge is
sampled and every sample projected by :func:`pipeline.render.truth.project_refracted`, the camera
ray traced through the front glass and the graded liquid, so an edge seen through the liquid
bends and shifts as it does in a photo. The light is added to the auto-exposed render in linear
units (the beam is not dimmed), and the image is cropped to the tank's outline plus a margin. The
crop box is stored in the PNG as the text chunk ``rrte:crop`` (``x0 y0 x1 y1``, full-image pixel
columns and rows, the ends exclusive), so that a preview pixel ``(c, r)`` is the render's
``(c + x0, r + y0)``.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image
from PIL.PngImagePlugin import PngInfo

from ..atomic import atomic_path
from ..imageio import srgb_to_linear
from ..optics import camera as cammod
from ..optics import scene as sc
from . import photo, truth

#: sRGB (0-1) of each kind of edge: dim enough not to be mistaken for the beam (auto-exposed to
#: 0.9), bright enough to see on a screen; the bottom a little brighter than the walls, the liquid
#: surface bluish
EDGE_SRGB = {"glass": (0.24, 0.26, 0.28), "bottom": (0.32, 0.33, 0.34), "surface": (0.18, 0.28, 0.42)}
#: sRGB of the liquid's front face, a faint tint that sets the liquid apart from the headspace
LIQUID_SRGB = (0.02, 0.06, 0.10)
#: crop margin around the tank's outline, a fraction of the outline's larger side
CROP_MARGIN = 0.04


@dataclass(frozen=True)
class Edge:
    """A straight tank edge from ``a`` to ``b`` (world m) along world axis ``axis`` (0, 1, 2).

    ``part``: ``outer`` or ``inner`` (the glass box's outer and inner faces) or ``surface`` (the
    liquid's free surface); ``kind``: a key of :data:`EDGE_SRGB` (``bottom`` for the horizontal
    edges of the glass bottom's two faces).
    """

    part: str
    axis: int
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    kind: str


def _box_edges(part: str, lo: np.ndarray, hi: np.ndarray) -> list[Edge]:
    """The 12 edges of the box [lo, hi] (4 if it is flat in z: no zero-length edges)."""
    out = []
    for axis in range(3):
        if lo[axis] == hi[axis]:
            continue
        o1, o2 = [k for k in range(3) if k != axis]
        for c1 in sorted({lo[o1], hi[o1]}):
            for c2 in sorted({lo[o2], hi[o2]}):
                a, b = np.empty(3), np.empty(3)
                a[axis], b[axis] = lo[axis], hi[axis]
                a[o1] = b[o1] = c1
                a[o2] = b[o2] = c2
                kind = "surface" if part == "surface" else "bottom" if axis != 2 and a[2] == lo[2] else "glass"
                out.append(Edge(part, axis, tuple(map(float, a)), tuple(map(float, b)), kind))
    return out


def tank_edges(cfg: dict) -> list[Edge]:
    """The tank's edges (world frame of :func:`pipeline.optics.scene.tank_scene`): the glass box's
    outer and inner faces and the liquid surface's rectangle at z = ``liquid_height``."""
    t = cfg["tank"]
    L, W, Ht, Hl = t["inner_length"], t["inner_width"], t["inner_height"], t["liquid_height"]
    tw, tb = t["wall_thickness"], t["bottom_thickness"]
    return (_box_edges("outer", np.array([-tw, -tw, -tb]), np.array([L + tw, W + tw, Ht]))
            + _box_edges("inner", np.zeros(3), np.array([L, W, Ht]))
            + _box_edges("surface", np.array([0.0, 0.0, Hl]), np.array([L, W, Hl])))


def project_edges(cfg: dict, scene: sc.Scene, cam: cammod.Camera, samples: int = 16
                  ) -> list[tuple[Edge, np.ndarray]]:
    """Each tank edge and where the camera sees it, ``samples`` points from ``a`` to ``b`` (pixels,
    distorted as seen; NaN where no camera ray reaches the point)."""
    u = np.linspace(0.0, 1.0, samples)
    out = []
    for e in tank_edges(cfg):
        a, b = np.array(e.a), np.array(e.b)
        px = np.full((samples, 2), np.nan)
        guess, J = None, None
        for i, x in enumerate(a + u[:, None] * (b - a)):
            # 1e-7 m is ~0.03 px here; the edges need no more (the beam's truth uses 1e-9)
            px[i], _, J = truth.project_refracted(scene, cam, x, guess, tol_m=1e-7, jacobian=J)
            guess = px[i] if np.isfinite(px[i]).all() else None
        out.append((e, px))
    return out


def crop_box(edges: list[tuple[Edge, np.ndarray]], width: int, height: int, margin: float = CROP_MARGIN
             ) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the bounding box of the projected edges widened by ``margin`` of its
    larger side (at least 4 px) and clipped to the image; the whole image if no edge is seen."""
    pts = np.concatenate([p for _, p in edges]) if edges else np.zeros((0, 2))
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        return 0, 0, width, height
    lo, hi = pts.min(0), pts.max(0)
    m = max(4.0, margin * float(max(hi - lo)))
    x0, y0 = (max(int(v), 0) for v in np.floor(lo - m))
    x1, y1 = (int(v) for v in np.ceil(hi + m) + 1)
    x1, y1 = min(x1, width), min(y1, height)
    if x1 <= x0 or y1 <= y0:  # the tank lies outside the image
        return 0, 0, width, height
    return x0, y0, x1, y1


def _runs(px: np.ndarray) -> list[np.ndarray]:
    """The runs of two or more finite points of a projected edge (a point not seen breaks it)."""
    pieces = np.split(px, np.flatnonzero(~np.isfinite(px).all(1)))
    pieces = [p[np.isfinite(p).all(1)] for p in pieces]  # each piece but the first starts at a gap
    return [p for p in pieces if len(p) >= 2]


def _fixed(p: np.ndarray, shift: int) -> np.ndarray:
    """Pixel coordinates as the fixed-point int32 vertices of cv2's drawing functions."""
    return np.round(np.asarray(p) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)


def draw_tank(shape: tuple[int, int], edges: list[tuple[Edge, np.ndarray]]) -> np.ndarray:
    """sRGB layer (H, W, 3 floats in 0-1): the projected edges as 1-px anti-aliased lines of
    :data:`EDGE_SRGB`, over the liquid's front face tinted :data:`LIQUID_SRGB`."""
    layer = np.zeros((*shape, 3), np.uint8)
    shift = 4
    # the liquid's front face: the surface's front edge and the inner bottom's front edge (both
    # along x at y = 0, from x = 0 to L), joined into a polygon
    front = {e.part: p for e, p in edges
             if e.axis == 0 and e.a[1] == 0.0 and (e.part == "surface" or (e.part == "inner" and e.a[2] == 0.0))}
    if len(front) == 2 and all(np.isfinite(p).all() for p in front.values()):
        poly = np.concatenate([front["surface"], front["inner"][::-1]])
        cv2.fillPoly(layer, [_fixed(poly, shift)], tuple(round(255 * c) for c in LIQUID_SRGB), cv2.LINE_AA, shift)
    for e, px in edges:
        colour = tuple(round(255 * c) for c in EDGE_SRGB[e.kind])
        for run in _runs(px):
            cv2.polylines(layer, [_fixed(run, shift)], False, colour, 1, cv2.LINE_AA, shift)
    return layer.astype(np.float64) / 255.0


def preview_image(rgb: np.ndarray, cfg: dict, scene: sc.Scene, cam: cammod.Camera,
                  exposure: float | None = None) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """The preview (8-bit sRGB, cropped) of a render's linear ``rgb`` and its crop box.

    The render is exposed as :func:`pipeline.render.photo.to_srgb8` does (``exposure`` None: the
    bright end of the beam at 0.9); the tank's light is added to it in linear units.
    """
    H, W = rgb.shape[:2]
    k = photo.auto_exposure(rgb) if exposure is None else exposure
    edges = project_edges(cfg, scene, cam)
    img = photo.to_srgb8(np.clip(rgb * k, 0, 1) + srgb_to_linear(draw_tank((H, W), edges)), exposure=1.0)
    x0, y0, x1, y1 = box = crop_box(edges, W, H)
    return img[y0:y1, x0:x1], box


def write_preview(path, rgb: np.ndarray, cfg: dict, scene: sc.Scene, cam: cammod.Camera,
                  exposure: float | None = None) -> tuple[int, int, int, int]:
    """Write :func:`preview_image` as a PNG with its crop box (text chunk ``rrte:crop``); returns the box."""
    img, box = preview_image(rgb, cfg, scene, cam, exposure)
    info = PngInfo()
    info.add_text("rrte:crop", " ".join(map(str, box)))
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", pnginfo=info)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return box


def read_crop(path) -> tuple[int, int, int, int]:
    """The crop box a preview PNG was written with (:func:`write_preview`)."""
    with Image.open(path) as im:
        return tuple(int(v) for v in im.text["rrte:crop"].split())
