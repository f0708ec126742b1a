"""The forward model of the fit: parameters -> the beam centerline in image pixels.

For a parameter vector (diffusion coefficient D, initial mixing width sigma0, layer height h0,
bottom concentration w_bottom, and nuisance offsets of the laser and the camera) and a photo's
elapsed time t:

1. the index profile n(z) = n_sucrose(w(z, t)) (``pipeline.diffusion``, the config's profile
   model) on a C2 spline;
2. the laser path through the tank by the exact stratified solver (``pipeline.stratified``):
   side-wall refraction, the curved legs, the bounces through the bottom glass;
3. each point of the path as the camera sees it: through the front glass AND through the graded
   liquid between the beam and the glass (camera rays bend by millimetres there; ignoring it
   biases D). In a z-only medium a camera ray keeps its horizontal momentum, so only its height
   needs integrating (z'' = (n^2)'/2 in Sharma's parameter, RK4); the pixel whose ray passes
   through the point is found by Newton's method in normalised image coordinates, then the
   lens distortion is applied (``cv2.projectPoints``).

Parameter names understood in ``theta`` (each may carry a per-photo suffix ``_k``, which then
wins for photo k): ``D`` (m^2/s), ``sigma0`` (m), ``h0`` (m), ``w_bottom``, ``laser_dz`` (m),
``laser_tilt`` (rad, added to the elevation), ``camera_dx``, ``camera_dz`` (m, camera centre
offsets). Anything not in ``theta`` takes the config's value.
"""

from __future__ import annotations

import math
from typing import Mapping

import cv2
import numpy as np
from numba import njit

from . import camera as cammod, diffusion, medium as md, scene as sc, stratified
from .errors import InputError

PHYSICAL = ("D", "sigma0", "h0", "w_bottom")


@njit(cache=True, error_model="numpy")
def _ray_to_plane(q0, q1, R, C, tw, ng, par, tab, y_target, nsteps):
    """World (x, z) where the camera ray through normalised coords (q0, q1) reaches y = y_target
    inside the liquid (front glass = the slab -tw < y < 0)."""
    dx = R[0, 0] * q0 + R[1, 0] * q1 + R[2, 0]
    dy = R[0, 1] * q0 + R[1, 1] * q1 + R[2, 1]
    dz = R[0, 2] * q0 + R[1, 2] * q1 + R[2, 2]
    nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / nrm, dy / nrm, dz / nrm
    # air to the glass face y = -tw
    t = (-tw - C[1]) / dy
    x, z = C[0] + t * dx, C[2] + t * dz
    # glass: tangential p = (dx, dz) conserved (n_air = 1)
    pyg = math.sqrt(ng * ng - dx * dx - dz * dz)
    t = tw / pyg
    x, z = x + t * dx, z + t * dz
    # liquid: p_x, p_y constant; z'' = (n^2)'/2 = n n'
    n, _ = md._spline_n(par, tab, z)
    pyl2 = n * n - dx * dx - dz * dz
    if pyl2 <= 0.0:
        return np.nan, np.nan
    pyl = math.sqrt(pyl2)
    T = y_target / pyl
    x = x + dx * T
    h = T / nsteps
    pz = dz
    for _ in range(nsteps):
        n1, d1 = md._spline_n(par, tab, z)
        k1z, k1p = pz, n1 * d1
        n2, d2 = md._spline_n(par, tab, z + 0.5 * h * k1z)
        k2z, k2p = pz + 0.5 * h * k1p, n2 * d2
        n3, d3 = md._spline_n(par, tab, z + 0.5 * h * k2z)
        k3z, k3p = pz + 0.5 * h * k2p, n3 * d3
        n4, d4 = md._spline_n(par, tab, z + h * k3z)
        k4z, k4p = pz + h * k3p, n4 * d4
        z += h / 6.0 * (k1z + 2 * k2z + 2 * k3z + k4z)
        pz += h / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
    return x, z


@njit(cache=True, error_model="numpy")
def _project_kernel(X, first, R, C, tw, ng, par, tab, q_init, nsteps, tol, out):
    """Normalised image coords whose refracted ray meets each point X (Newton's method).

    Points come in beam order, ``first[i]`` marks the start of a liquid piece. The refraction
    offset (refracted minus pinhole coordinates) changes smoothly along a piece, so each point
    starts from the offset extrapolated (quadratically) from its three predecessors; the Jacobian is kept
    from point to point and refreshed by Broyden's update after every step (a finite-difference
    Jacobian only at a piece start or when convergence stalls): ~2 ray integrations a point
    instead of ~5. Returns the number of ray integrations."""
    J00 = J01 = J10 = J11 = 0.0
    have_j = False
    o0 = o1 = p0 = p1 = u0 = u1 = 0.0  # offsets of the last three points, newest first
    run = 0  # points converged so far in this piece
    evals = 0
    for i in range(X.shape[0]):
        if first[i]:
            run = 0
        if run >= 3:
            g0, g1 = 3.0 * (o0 - p0) + u0, 3.0 * (o1 - p1) + u1
        elif run == 2:
            g0, g1 = 2.0 * o0 - p0, 2.0 * o1 - p1
        elif run == 1:
            g0, g1 = o0, o1
        else:
            g0 = g1 = 0.0
            have_j = False
        q0, q1 = q_init[i, 0] + g0, q_init[i, 1] + g1
        ok = False
        prev = np.inf
        r0 = r1 = d0 = d1 = 0.0
        for it in range(30):
            x, z = _ray_to_plane(q0, q1, R, C, tw, ng, par, tab, X[i, 1], nsteps)
            evals += 1
            if not (np.isfinite(x) and np.isfinite(z)):
                break
            n0, n1 = x - X[i, 0], z - X[i, 2]
            if it > 0:  # Broyden: J += (dr - J d) d^T / (d . d)
                dd = d0 * d0 + d1 * d1
                e0 = (n0 - r0) - (J00 * d0 + J01 * d1)
                e1 = (n1 - r1) - (J10 * d0 + J11 * d1)
                J00 += e0 * d0 / dd
                J01 += e0 * d1 / dd
                J10 += e1 * d0 / dd
                J11 += e1 * d1 / dd
            r0, r1 = n0, n1
            err = math.sqrt(r0 * r0 + r1 * r1)
            if err < tol:
                ok = True
                break
            if not have_j or err > 0.25 * prev:
                hq = 1e-7
                xa, za = _ray_to_plane(q0 + hq, q1, R, C, tw, ng, par, tab, X[i, 1], nsteps)
                xb, zb = _ray_to_plane(q0, q1 + hq, R, C, tw, ng, par, tab, X[i, 1], nsteps)
                evals += 2
                J00, J10 = (xa - x) / hq, (za - z) / hq
                J01, J11 = (xb - x) / hq, (zb - z) / hq
                have_j = True
            det = J00 * J11 - J01 * J10
            if det == 0.0:
                break
            d0 = -(J11 * r0 - J01 * r1) / det
            d1 = -(-J10 * r0 + J00 * r1) / det
            q0 += d0
            q1 += d1
            prev = err
        out[i, 0] = q0 if ok else np.nan
        out[i, 1] = q1 if ok else np.nan
        if ok:
            u0, u1 = p0, p1
            p0, p1 = o0, o1
            o0, o1 = q0 - q_init[i, 0], q1 - q_init[i, 1]
            run += 1
        else:
            run = 0
    return evals


@njit(cache=True)
def _midpoints(poly, out):
    n = poly.shape[0]
    for j in range(poly.shape[1]):
        for i in range(n):
            out[2 * i, j] = poly[i, j]
        if n >= 4:  # cubic through the first (last) four points
            out[1, j] = (5.0 * poly[0, j] + 15.0 * poly[1, j] - 5.0 * poly[2, j] + poly[3, j]) / 16.0
            out[2 * n - 3, j] = (5.0 * poly[n - 1, j] + 15.0 * poly[n - 2, j] - 5.0 * poly[n - 3, j]
                                 + poly[n - 4, j]) / 16.0
        else:  # three points: the parabola through them
            out[1, j] = (3.0 * poly[0, j] + 6.0 * poly[1, j] - poly[2, j]) / 8.0
            out[3, j] = (3.0 * poly[2, j] + 6.0 * poly[1, j] - poly[0, j]) / 8.0
        for i in range(1, n - 2):
            out[2 * i + 1, j] = (9.0 * (poly[i, j] + poly[i + 1, j]) - poly[i - 1, j] - poly[i + 2, j]) / 16.0


def densify(poly: np.ndarray, passes: int) -> np.ndarray:
    """Insert a midpoint between every two points of a curve sampled uniformly in arc length,
    ``passes`` times: the cubic through the four nearest points, weights (-1, 9, 9, -1)/16 inside
    and (5, 15, -5, 1)/16 in the end intervals.

    The inserted points err by (3/128) h^4 |f^(4)| inside and (5/128) h^4 |f^(4)| at the ends, far
    less than straight chords of the same length miss a curved beam by (h^2 kappa / 8).

    Parameters
    ----------
    poly : ndarray, shape (n, d)
        Points uniform in arc length (a curve with fewer than 3 points is returned as it is).
    passes : int
        Number of insertions; the result has ``(n - 1) * 2**passes + 1`` points.

    Returns
    -------
    ndarray, shape (m, d)
    """
    poly = np.ascontiguousarray(poly, dtype=float)
    for _ in range(passes):
        if len(poly) < 3:
            return poly
        out = np.empty((2 * len(poly) - 1, poly.shape[1]))
        _midpoints(poly, out)
        poly = out
    return poly


class ForwardModel:
    """Callable ``model(theta, k) -> (M, 2)`` predicted centerline of photo k, in pixels as seen.

    Parameters
    ----------
    cfg : dict
        Validated config: tank, medium (the profile model and the values of fixed parameters),
        laser, camera, and ``fit.times`` (elapsed diffusion time of each photo, s; default the
        config's ``medium.time``).
    spacing : float
        Arc length between the points projected exactly, m.
    densify : int
        Midpoint insertions (:func:`densify`) between the projected points: the likelihood
        measures distances to the chords of the returned polyline. Measured on the default
        scene against an exact projection every 0.25 mm: 2 mm chords miss the curve by up to
        0.0098 px; 4 mm spacing densified twice (1 mm chords, half the projections) by up to
        0.0057 px (RMS 0.0010 px).
    coordinates : {'seen', 'undistorted'}
        Pixels with the lens distortion (as in the photo) or without it.
    nodes : int
        Heights of the index-profile spline. Against 4097 nodes, 257 move the predicted beam by
        at most 2e-4 px on the default scene (4e-4 px at D = 2e-10 m^2/s, sigma0 = 1 mm) at half
        the cost of 513 (the spline and the laser-path quadrature are linear in it).
    """

    #: Ray-integration (RK4) steps of a camera ray across the liquid, and Newton's tolerance on
    #: the miss at the beam, m. The spline index is only C2, so the RK4 error falls ~h^2, not h^4:
    #: on the default scene 6 steps are 1.3e-4 px from 64 (8 steps: 9e-5 px); 1e-9 m is 5e-6 px.
    RAY_STEPS = 6
    NEWTON_TOL = 1e-9

    def __init__(self, cfg: dict, spacing: float = 4e-3, coordinates: str = "seen", nodes: int = 257,
                 densify: int = 2):
        self.cfg = cfg
        self.spacing = spacing
        self.densify = int(densify)
        self.coordinates = coordinates
        self.nodes = nodes
        fit = cfg.get("fit") or {}
        self.times = list(fit.get("times") or [cfg["medium"]["time"]])
        self.cam = cammod.camera_from_config(cfg["camera"])
        t = cfg["tank"]
        if self.cam.center[1] >= -t["wall_thickness"]:
            raise InputError("camera.position: the forward model needs the camera in front of the front glass "
                             f"(y < -{t['wall_thickness']} m).")
        self.H = t["liquid_height"]
        self.z = np.linspace(0.0, self.H, nodes)
        self._scene = sc.tank_scene(cfg, liquid=md.homogeneous(1.0), extra_points=np.array([self.cam.center]))
        self.free_form = fit.get("profile", "physical") == "spline"
        self.knots = int(fit.get("spline_knots", 8))
        if not self.free_form and cfg["medium"]["model"] not in {"series", "erf", "fick"}:
            raise InputError(f"medium.model = {cfg['medium']['model']!r}: fitting needs a sucrose profile "
                             "model (series, erf or fick).")

    def _value(self, theta: Mapping[str, float], name: str, k: int, default: float) -> float:
        key = f"{name}_{k}"
        if key in theta:
            return float(theta[key])
        return float(theta.get(name, default))

    def profile(self, theta: Mapping[str, float], k: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(z, n(z)) of photo k."""
        if self.free_form:
            return self.z, self.spline_profile(theta, k)
        med = dict(self.cfg["medium"])
        for p in PHYSICAL:
            med[p] = self._value(theta, p, k, med[p])
        med["time"] = self.times[k]
        return self.z, diffusion.index_profile(self.z, med, self.H)

    def spline_profile(self, theta: Mapping[str, float], k: int = 0) -> np.ndarray:
        """Free-form monotone n(z) for model checking: n at the surface knot plus non-negative
        steps downward, joined by PCHIP (monotone, no overshoot)."""
        from scipy.interpolate import PchipInterpolator

        zk = np.linspace(0.0, self.H, self.knots)
        steps = np.array([self._value(theta, f"spline_dn_{j}", k, 0.0) for j in range(self.knots - 1)])
        if np.any(steps < 0):
            raise InputError("fit.parameters.spline_dn_*: index steps must be >= 0 (n falls with height).")
        n_top = self._value(theta, "spline_n_top", k, 1.333)
        nk = n_top + np.r_[np.cumsum(steps[::-1])[::-1], 0.0]
        return PchipInterpolator(zk, nk)(self.z)

    def laser_path(self, theta: Mapping[str, float], k: int = 0):
        """The exact stratified laser path of photo k and the liquid it crossed."""
        z, n = self.profile(theta, k)
        liquid = md.stratified(z, n, clamped=not self.free_form and self.cfg["medium"]["model"] != "erf")
        base = self._scene  # the tank's boxes do not change with theta: only the liquid does
        scene = sc.Scene(base.boxes, base.box_medium, [liquid] + base.media[1:], base.names)
        las = self.cfg["laser"]
        o = np.array(las["position"], float)
        o[2] += self._value(theta, "laser_dz", k, 0.0)
        d = np.array(las["direction"], float)
        d /= np.linalg.norm(d)
        tilt = self._value(theta, "laser_tilt", k, 0.0)
        if tilt:
            h = math.hypot(d[0], d[1])
            el = math.atan2(d[2], h) + tilt
            d = np.array([d[0] / h * math.cos(el), d[1] / h * math.cos(el), math.sin(el)])
        path = stratified.trace_stratified(scene, o, d, frac_s=las["polarization_s"],
                                           max_length=self.cfg["tracer"]["max_length"], error_estimate=False)
        return path, scene, liquid

    def beam_pieces(self, theta: Mapping[str, float], k: int = 0) -> tuple[list[np.ndarray], md.Medium]:
        """3D points of the main branch inside the liquid, one array per smooth liquid piece
        (from one event to the next: entry, exit, or a reflection inside the liquid, where the
        beam has a kink), points uniform in arc length at most ``spacing`` apart, ends exact."""
        path, scene, liquid = self.laser_path(theta, k)
        ev = path.events
        # the region the ray is in after each event (a reflection stays on its side)
        after = np.where(ev["kind"] == stratified.REFRACT, ev["region_to"], ev["region_from"])
        ends = np.r_[ev["s"][1:], path.length]
        inside = (after == sc.LIQUID) & (ends > ev["s"])
        if not inside.any():
            return [], liquid
        a, b = ev["s"][inside], ends[inside]
        count = np.maximum(2, np.ceil((b - a) / self.spacing).astype(np.int64) + 1)
        piece = np.repeat(np.arange(len(a)), count)
        frac = (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)) / (count[piece] - 1.0)
        X = path.point_at(a[piece] + (b - a)[piece] * frac)
        return np.split(X, np.cumsum(count)[:-1]), liquid

    def beam_points(self, theta: Mapping[str, float], k: int = 0) -> tuple[np.ndarray, md.Medium]:
        """All points of :meth:`beam_pieces` in beam order, (N, 3)."""
        pieces, liquid = self.beam_pieces(theta, k)
        return (np.concatenate(pieces) if pieces else np.zeros((0, 3))), liquid

    def project(self, X: np.ndarray, liquid: md.Medium, theta: Mapping[str, float] | None = None,
                k: int = 0, first: np.ndarray | None = None) -> np.ndarray:
        """Pixels at which the camera sees liquid points X (N, 3) through the graded liquid.

        ``first`` (bool, N) marks where a new smooth piece of the beam starts (Newton's warm
        start is not carried across); default: X is one piece."""
        theta = theta or {}
        cam = self.cam
        C = cam.center.copy()
        C[0] += self._value(theta, "camera_dx", k, 0.0)
        C[2] += self._value(theta, "camera_dz", k, 0.0)
        R = np.ascontiguousarray(cam.R)
        X = np.ascontiguousarray(X, dtype=float)
        if first is None:
            first = np.zeros(len(X), np.bool_)
            first[:1] = True
        # pinhole guess ignoring refraction, in normalised coordinates
        pc = (X - C) @ R.T
        q = np.ascontiguousarray(pc[:, :2] / pc[:, 2:3])
        out = np.empty_like(q)
        t = self.cfg["tank"]
        _project_kernel(X, np.ascontiguousarray(first, np.bool_), R, C, t["wall_thickness"], t["glass_index"],
                        liquid.params, liquid.table, q, self.RAY_STEPS, self.NEWTON_TOL, out)
        ok = np.isfinite(out).all(1)
        px = np.full((len(X), 2), np.nan)
        if ok.any():
            pts = np.column_stack([out[ok], np.ones(ok.sum())])
            dist = cam.dist if self.coordinates == "seen" else np.zeros(5)
            px[ok] = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, dist)[0].reshape(-1, 2)
        return px

    def __call__(self, theta: Mapping[str, float], k: int = 0) -> np.ndarray:
        pieces, liquid = self.beam_pieces(theta, k)
        if not pieces:
            return np.zeros((0, 2))
        sizes = [len(p) for p in pieces]
        first = np.zeros(sum(sizes), np.bool_)
        first[np.r_[0, np.cumsum(sizes)[:-1]]] = True
        px = self.project(np.concatenate(pieces), liquid, theta, k, first)
        out = []
        for p in np.split(px, np.cumsum(sizes)[:-1]):
            p = p[np.isfinite(p).all(1)]  # points the camera cannot see drop out
            out.append(densify(p, self.densify))
        return np.concatenate(out)


def build_forward_model(config: dict) -> ForwardModel:
    """The forward model of ``rrte fit`` / ``rrte sample`` for a validated config."""
    lk = (config.get("fit") or {}).get("likelihood") or {}
    return ForwardModel(config, coordinates=lk.get("coordinates", "seen"))


def derived_quantities(values: Mapping[str, float], cfg: dict) -> dict:
    """Derived quantities of posterior samples (arrays): the diffusion length sqrt(2 D t) of each photo."""
    out = {}
    times = (cfg.get("fit") or {}).get("times") or [cfg["medium"]["time"]]
    if "D" in values:
        for k, t in enumerate(times):
            out[f"diffusion_length_m_{k}"] = np.sqrt(2.0 * np.asarray(values["D"]) * t)
    return out
