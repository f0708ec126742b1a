"""``rrte bench bos``: a background-oriented-schlieren (BOS) scene, rendered and checked against
its exact ray map.

The scene of issue 14: a 0.5 x 0.1 m tank with 12 cm of liquid (the 24 h sucrose profile of
``configs/checkerboard.yaml``, and plain water), a checkerboard with hard edges 2 mm behind the
back glass, no laser, no scattering, seen at 1600 x 1000 px with fx = 2200 px. Each image is
rendered with ``rays_per_px`` multi-jittered camera rays per pixel and ``edge_rays_per_px`` in
the pixels near an edge, drawn from ``pixel_filter`` (:mod:`pipeline.render.pixels`; the bench's
choice, ``BENCH_*``, is a user's for corner detection); OpenCV's ``cornerSubPix`` locates the
board's corners in it after a smoothing by :data:`DETECT_BLUR`, and each is compared with where
the exact ray map (the pixel centres' camera rays, traced by the same tracer; ``rrte simulate
--raymap``) says that corner is seen. Only corners seen through the
liquid, away from its surface and the glass edges, are counted.

Figures: ``seconds_wall`` (the render, photons to image), ``cpu_over_wall`` (process CPU / wall
of the camera stage: about the number of cores when they are free), ``corner_rms_px_vs_raymap``,
``corner_max_px_vs_raymap``, ``corners``, ``rays_per_px``, and the machine's load average
(a shared machine's figures are pessimistic).
"""

from __future__ import annotations

import copy
import os
import time

import numpy as np

from .. import config
from . import render

_WIN = 7  # cornerSubPix half-window, px (squares are ~26 px)
#: sigma (px) of the Gaussian the image is smoothed by before cornerSubPix: the detector's
#: bilinear resampling and central differences alias on edges sharper than ~1 px (0.045 px rms
#: on exactly filtered sigma-0.5 corners, 0.020 after this; docs/renderer.md). A symmetric blur
#: leaves an X-junction's saddle where it is.
DETECT_BLUR = 1.0


def bos_config(water: bool = False, width: int = 1600, height: int = 1000, fx: float = 2200.0,
               rays_per_px: int = 16, pixel_filter: str = "box", edge_rays_per_px: int | None = None,
               sigma: float | None = None) -> dict:
    """The BOS scene (module docstring); ``water``: a homogeneous n = 1.333 liquid instead;
    ``edge_rays_per_px``: that many in the pixels near an edge (``render.edge_supersample``);
    ``sigma``: the Gaussian filter's (``render.pixel_filter_sigma``; None: its default)."""
    cfg = config.load(config.DEFAULT_CONFIG.with_name("checkerboard.yaml"))
    t = cfg["tank"]
    t.update(inner_length=0.5, inner_width=0.1, inner_height=0.15, liquid_height=0.12)
    if water:
        cfg["medium"].update(model="homogeneous", n0=1.333)
    k, ke = (int(round(np.sqrt(n))) if n else None for n in (rays_per_px, edge_rays_per_px))
    if k * k != rays_per_px or (ke and ke * ke != edge_rays_per_px):
        raise ValueError("rays_per_px must be a square (k x k jittered strata)")
    # a smaller image is a crop of the same view (same fx), for quick checks
    cfg["camera"].update(width=width, height=height, fx=fx, cx=None, cy=None,
                         position=[0.25, -0.75, 0.06], target=[0.25, 0.05, 0.06])
    cfg["render"].update(laser=False, supersample=k, pixel_filter=pixel_filter, edge_supersample=ke)
    if sigma is not None:
        cfg["render"]["pixel_filter_sigma"] = float(sigma)
    cfg["render"]["background"].update(type="checkerboard", plane_y=0.1 + t["wall_thickness"] + 0.002,
                                       origin=[-0.01, -0.01], square=0.01, squares=[52, 14], edge_softness=0.0)
    return cfg


def exact_corners(rmap: np.ndarray, bg: dict, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions of the board's inner corners from a ray map: a quadratic fit of the
    background hit (x, z) over the 5 x 5 pixel centres around each corner, solved by Newton.

    Returns the (k, 2) pixels and the (k, 2) board (x, z) of the corners whose detection window
    lies wholly in ``seen`` and on which the map is smooth (a quadratic to 1e-3 square): not
    across the liquid's surface or the bottom glass's edge.
    """
    xz = rmap[..., [0, 2]]
    H, W = seen.shape
    out, board = [], []
    dv, du = np.mgrid[-2:3, -2:3]
    A = np.column_stack([np.ones(25), du.ravel(), dv.ravel(), du.ravel() ** 2, du.ravel() * dv.ravel(),
                         dv.ravel() ** 2])
    sq, (ox, oz) = bg["square"], bg["origin"]
    for i in range(1, bg["squares"][0]):
        for j in range(1, bg["squares"][1]):
            X = np.array([ox + i * sq, oz + j * sq])
            d2 = np.nansum((xz - X) ** 2, axis=2)
            d2[~np.isfinite(xz).all(axis=2)] = np.inf
            r, c = np.unravel_index(np.argmin(d2), d2.shape)
            m = _WIN + 3
            if not (m <= r < H - m and m <= c < W - m) or not seen[r - m:r + m + 1, c - m:c + m + 1].all():
                continue
            if not _smooth(xz[r - m:r + m + 1, c - m:c + m + 1], 1e-3 * sq):
                continue  # the window spans the liquid's surface or the bottom's edge: no clean corner
            patch = xz[r - 2:r + 3, c - 2:c + 3].reshape(25, 2)
            coef = np.linalg.lstsq(A, patch, rcond=None)[0]
            u = np.zeros(2)
            for _ in range(20):
                a, b = u
                f = np.array([1, a, b, a * a, a * b, b * b]) @ coef - X
                J = np.array([[0, 1, 0, 2 * a, b, 0], [0, 0, 1, 0, a, 2 * b]]) @ coef
                step = np.linalg.solve(J.T, f)
                u -= step
                if np.abs(step).max() < 1e-12:
                    break
            out.append([c + u[0], r + u[1]])
            board.append(X)
    return np.array(out).reshape(-1, 2), np.array(board).reshape(-1, 2)


def _smooth(patch: np.ndarray, tol: float) -> bool:
    """Whether a (n, n, 2) patch of the map is a quadratic of the pixel position to ``tol`` (m)."""
    n = patch.shape[0]
    v, u = np.mgrid[0:n, 0:n] - (n - 1) / 2.0
    u, v = u.ravel(), v.ravel()
    A = np.column_stack([np.ones(n * n), u, v, u * u, u * v, v * v])
    y = patch.reshape(-1, 2)
    coef = np.linalg.lstsq(A, y, rcond=None)[0]
    return bool(np.abs(A @ coef - y).max() < tol)


def corner_offsets(img: np.ndarray, exact: np.ndarray, blur: float = DETECT_BLUR) -> np.ndarray:
    """OpenCV's sub-pixel corners of ``img`` smoothed by a Gaussian of ``blur`` px (0: none),
    started at the pixel nearest ``exact`` (k, 2), minus ``exact``."""
    import cv2

    g = img.astype(np.float32)
    g = (g - g.min()) / max(float(g.max() - g.min()), 1e-30)
    if blur > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur)
    start = np.round(exact).astype(np.float32).reshape(-1, 1, 2)
    det = cv2.cornerSubPix(g, start, (_WIN, _WIN), (-1, -1),
                           (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)).reshape(-1, 2)
    return det - exact


def corner_errors(img: np.ndarray, exact: np.ndarray) -> np.ndarray:
    """Distances (px) between OpenCV's sub-pixel corners (:func:`corner_offsets`) and ``exact``."""
    return np.hypot(*corner_offsets(img, exact).T)


def run_scene(cfg: dict) -> dict:
    """Render ``cfg`` (timed), then its ray map at one ray per pixel, and compare corners."""
    t0 = time.perf_counter()
    res = render.render(cfg, progress=False)
    wall = time.perf_counter() - t0
    cm = copy.deepcopy(cfg)
    cm["render"].update(supersample=1, edge_supersample=None)
    t1 = time.perf_counter()
    mres = render.render(cm, progress=False, want_map=True)
    t_map = time.perf_counter() - t1
    rmap = mres["raymap"]
    seen = np.isfinite(rmap[..., 4]) & np.isfinite(rmap[..., 0])  # through the liquid to the board
    exact, _ = exact_corners(rmap, cfg["render"]["background"], seen)
    err = corner_errors(res["rgb"][..., 1], exact)
    st = res["stats"]
    return dict(seconds_wall=wall, seconds_camera=st["seconds_camera"], cpu_over_wall=st["camera_cpu_over_wall"],
                threads=st["camera_threads"], rays_per_px=st["rays_per_px"],
                corner_rms_px_vs_raymap=float(np.sqrt(np.mean(err**2))) if len(err) else None,
                corner_max_px_vs_raymap=float(err.max()) if len(err) else None, corners=int(len(err)),
                edge_pixel_fraction=st["edge_pixel_fraction"],
                seconds_raymap=t_map, width=cfg["camera"]["width"], height=cfg["camera"]["height"])


#: the bench's anti-aliasing, a user's choice for corner detection on hard edges, chosen by
#: measurement (docs/renderer.md): the Gaussian filter of sigma BENCH_SIGMA px (Mitsuba's),
#: one ray in flat pixels and BENCH_EDGE_RAYS multi-jittered ones in the pixels near an edge;
#: the corners are found after smoothing by DETECT_BLUR
BENCH_FILTER, BENCH_SIGMA, BENCH_RAYS, BENCH_EDGE_RAYS = "gaussian", 0.5, 1, 36


def bench_bos(width: int = 1600, height: int = 1000, rays_per_px: int = BENCH_RAYS,
              edge_rays_per_px: int | None = BENCH_EDGE_RAYS, pixel_filter: str = BENCH_FILTER,
              sigma: float | None = BENCH_SIGMA) -> dict:
    """The BOS bench's JSON figures (module docstring): the sucrose scene, and ``water``."""
    kw = dict(width=width, height=height, rays_per_px=rays_per_px, edge_rays_per_px=edge_rays_per_px,
              pixel_filter=pixel_filter, sigma=sigma)
    small = bos_config(**{**kw, "width": 160, "height": 100})
    render.render(small, progress=False, want_map=True)  # compile the kernels outside the timings
    load0 = os.getloadavg()
    out = run_scene(bos_config(**kw))
    out["water"] = run_scene(bos_config(water=True, **kw))
    out["load_average_1min"] = [load0[0], os.getloadavg()[0]]
    out["cpu_count"] = os.cpu_count()
    out["pixel_filter"] = pixel_filter
    out["pixel_filter_sigma"] = sigma
    out["edge_rays_per_px"] = edge_rays_per_px
    out["camera_rays"] = out["water"]["camera_rays"] = small["render"]["camera_rays"]
    return out
