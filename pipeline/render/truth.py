"""Ground truth of a rendered scene: the true 3D beam path and where the camera sees it.

The camera looks through the front glass and the graded liquid, so a point X of the beam is seen
at the pixel whose refracted camera ray passes through X, not at its pinhole projection. We find
that pixel by Newton's method on the pixel coordinates: trace the camera ray (tight tolerance),
intersect it with the plane through X normal to the optical axis, and drive the in-plane miss to
zero, with a finite-difference Jacobian. Converged points miss X by < 1e-9 m.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..optics import camera as cammod
from ..optics import scene as sc
from ..optics import tracer as tr
from . import photons as ph

_TIGHT = tr.TraceSettings(method="dp45", rtol=1e-11, atol=1e-13, max_length=5.0, max_events=32,
                          max_points=3000, policy="dominant")


@njit(cache=True, error_model="numpy")
def hermite_plane_u(P, D, s, j, nx, ny, nz, c0):
    """Fraction u of polyline interval j where its cubic Hermite interpolant (tangents =
    directions * length) meets the plane n . x = c0; Newton from the chord's crossing (the
    interval's ends straddle the plane)."""
    ds = s[j + 1] - s[j]
    p0 = nx * P[j, 0] + ny * P[j, 1] + nz * P[j, 2] - c0
    p1 = nx * P[j + 1, 0] + ny * P[j + 1, 1] + nz * P[j + 1, 2] - c0
    t0 = ds * (nx * D[j, 0] + ny * D[j, 1] + nz * D[j, 2])
    t1 = ds * (nx * D[j + 1, 0] + ny * D[j + 1, 1] + nz * D[j + 1, 2])
    c = -3 * p0 - 2 * t0 + 3 * p1 - t1
    d = 2 * p0 + t0 - 2 * p1 + t1
    u = p0 / (p0 - p1)
    for _ in range(30):
        f = p0 + u * (t0 + u * (c + u * d))
        df = t0 + u * (2 * c + 3 * u * d)
        du = f / df if df != 0.0 else 0.0
        u = min(1.0, max(0.0, u - du))
        if abs(du) < 1e-15:
            break
    return u


def ray_plane_point(scene: sc.Scene, origin: np.ndarray, direction: np.ndarray, plane_point: np.ndarray,
                    normal: np.ndarray, settings: tr.TraceSettings = _TIGHT) -> np.ndarray | None:
    """Where the traced (curved) ray first crosses the plane through ``plane_point`` with ``normal``."""
    p = tr.trace(scene, origin, direction, settings)
    g = (p.points - plane_point) @ normal
    idx = np.flatnonzero((g[:-1] < 0) & (g[1:] >= 0))
    if len(idx) == 0:
        return None
    j = idx[0]
    n = np.asarray(normal, float)
    u = hermite_plane_u(p.points, p.directions, p.s, j, n[0], n[1], n[2], float(n @ plane_point))
    ds = p.s[j + 1] - p.s[j]
    return ph.hermite(p.points[j], p.points[j + 1], p.directions[j] * ds, p.directions[j + 1] * ds, u)


def project_refracted(scene: sc.Scene, cam: cammod.Camera, X: np.ndarray, guess: np.ndarray | None = None,
                      tol_m: float = 1e-9, max_iter: int = 12, jacobian: np.ndarray | None = None
                      ) -> tuple[np.ndarray, float, np.ndarray | None]:
    """Pixel (distorted, as seen) whose refracted camera ray passes through world point ``X``.

    Newton's method; a ``jacobian`` (metres of miss per pixel) from a neighbouring point is
    reused while it keeps converging (it changes slowly along a beam), else re-estimated by
    finite differences. Returns the pixel (NaN if Newton fails), the remaining miss (m), and the
    Jacobian for the next point.
    """
    axis = cam.R[2]
    e1, e2 = cam.R[0], cam.R[1]
    u = cam.project(X[None])[0] if guess is None else np.asarray(guess, float).copy()

    def miss(uv):
        o, d = cam.pixel_rays(uv[None])
        P = ray_plane_point(scene, o[0], d[0], X, axis)
        if P is None:
            return None
        r = P - X
        return np.array([r @ e1, r @ e2])

    def fd_jacobian(uv, r):
        h = 1e-3
        ra, rb = miss(uv + [h, 0]), miss(uv + [0, h])
        if ra is None or rb is None:
            return None
        return np.column_stack([(ra - r) / h, (rb - r) / h])

    fail = (np.full(2, np.nan), np.inf, None)
    r = miss(u)
    J = jacobian
    prev = np.inf
    for _ in range(max_iter):
        if r is None:
            return fail
        err = float(np.hypot(*r))
        if err < tol_m:
            return u, err, J
        if J is None or err > 0.3 * prev:  # no Jacobian yet, or the reused one stopped helping
            J = fd_jacobian(u, r)
            if J is None:
                return fail
        prev = err
        u = u - np.linalg.solve(J, r)
        r = miss(u)
    if r is None:
        return fail
    return u, float(np.hypot(*r)), J


def beam_points(path: tr.Path, scene: sc.Scene, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of a traced branch in the liquid, every ``spacing`` of arc length: (points, s)."""
    P, D, s = path.points, path.directions, path.s
    out, ss = [], []
    for j in range(len(P) - 1):
        ds = s[j + 1] - s[j]
        if ds <= 0:
            continue
        if not ph.in_liquid(scene, ph.hermite(P[j], P[j + 1], D[j] * ds, D[j + 1] * ds, 0.5)[None])[0]:
            continue
        k0, k1 = int(np.ceil(s[j] / spacing)), int(np.floor(s[j + 1] / spacing))
        sk = np.arange(k0, k1 + 1) * spacing
        u = (sk - s[j]) / ds
        out.append(ph.hermite(P[j], P[j + 1], D[j] * ds, D[j + 1] * ds, u))
        ss.append(sk)
    if not out:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(out), np.concatenate(ss)


def ground_truth(cfg: dict, scene: sc.Scene, cam: cammod.Camera, main: tr.Path | None = None,
                 spacing: float | None = None, tol_m: float = 1e-9, max_iter: int = 12) -> dict:
    """JSON-able ground truth: the central laser ray's main branch in the liquid (3D, m) and its
    refracted projection (px), every ``spacing`` m of arc length (default ~1 px on the image).

    A point is ``visible`` only where its projection converged (the refracted ray misses it by
    less than ``tol_m``; :func:`project_refracted` with ``max_iter``) and lands on the sensor: an
    unconverged Newton solve leaves a pixel that is not where the point is seen."""
    if main is None:
        main = tr.trace(scene, cfg["laser"]["position"], cfg["laser"]["direction"], tr.settings_from_config(cfg))
    if spacing is None:
        depth = np.linalg.norm(np.asarray(cfg["laser"]["position"]) - cam.center)
        spacing = float(np.clip(depth / cam.K[0, 0], 2e-5, 2e-3))
    X, s = beam_points(main, scene, spacing)
    px = np.full((len(X), 2), np.nan)
    miss = np.full(len(X), np.inf)
    guess, J = None, None
    for i, x in enumerate(X):
        px[i], miss[i], J = project_refracted(scene, cam, x, guess, tol_m=tol_m, max_iter=max_iter, jacobian=J)
        guess = px[i] if np.all(np.isfinite(px[i])) else None
    converged = miss < tol_m
    ok = np.isfinite(px).all(1) & converged & (px[:, 0] >= -0.5) & (px[:, 0] <= cam.width - 0.5) \
        & (px[:, 1] >= -0.5) & (px[:, 1] <= cam.height - 0.5)
    depth_cam = (X - cam.center) @ cam.R[2]
    return dict(frame="world: x along the tank, y across, z up; origin inner bottom corner; m",
                beam_s_m=s.tolist(), beam_xyz_m=X.tolist(), beam_px=px.tolist(), visible=ok.tolist(),
                converged=converged.tolist(),
                depth_m=depth_cam.tolist(), miss_m_max=float(miss[np.isfinite(miss)].max()) if np.isfinite(miss).any() else None,
                pinhole_px=cam.project(X).tolist() if len(X) else [],
                events=main.event_table())


@njit(cache=True)
def _dist_kernel(px, depth, ok, H, W, reach, dist, dep):
    for k in range(px.shape[0] - 1):
        if not (ok[k] and ok[k + 1]):
            continue
        ax, ay, bx, by = px[k, 0], px[k, 1], px[k + 1, 0], px[k + 1, 1]
        ex, ey = bx - ax, by - ay
        L2 = ex * ex + ey * ey
        x0 = int(max(0, np.floor(min(ax, bx) - reach)))
        x1 = int(min(W - 1, np.ceil(max(ax, bx) + reach)))
        y0 = int(max(0, np.floor(min(ay, by) - reach)))
        y1 = int(min(H - 1, np.ceil(max(ay, by) + reach)))
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                t = ((x - ax) * ex + (y - ay) * ey) / L2 if L2 > 0 else 0.0
                t = min(1.0, max(0.0, t))
                dx, dy = x - ax - t * ex, y - ay - t * ey
                d = np.sqrt(dx * dx + dy * dy)
                if d < dist[y, x]:
                    dist[y, x] = d
                    dep[y, x] = depth[k] + t * (depth[k + 1] - depth[k])


def distance_channels(gt: dict, cam: cammod.Camera, reach: float = 24.0) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: distance (px) to the true centerline as seen, and its camera depth (m).

    Exact within ``reach`` px of the line; farther pixels get ``inf`` distance and NaN depth.
    """
    H, W = cam.height, cam.width
    dist = np.full((H, W), np.inf)
    dep = np.full((H, W), np.nan)
    px = np.asarray(gt["beam_px"], float).reshape(-1, 2)
    if len(px) >= 2:
        _dist_kernel(np.nan_to_num(px, nan=-1e9), np.asarray(gt["depth_m"], float),
                     np.asarray(gt["visible"], bool), H, W, reach, dist, dep)
    return dist, dep
