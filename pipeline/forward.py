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
def _project_kernel(X, R, C, tw, ng, par, tab, q_init, nsteps, out):
    """Normalised image coords whose refracted ray meets each point X (Newton, FD Jacobian)."""
    J00 = J01 = J10 = J11 = 0.0
    have_j = False
    off0 = off1 = 0.0  # refraction offset of the previous point: neighbours shift alike
    for i in range(X.shape[0]):
        q0, q1 = q_init[i, 0] + off0, q_init[i, 1] + off1
        ok = False
        prev = np.inf
        for it in range(30):
            x, z = _ray_to_plane(q0, q1, R, C, tw, ng, par, tab, X[i, 1], nsteps)
            if not (np.isfinite(x) and np.isfinite(z)):
                break
            r0, r1 = x - X[i, 0], z - X[i, 2]
            err = math.sqrt(r0 * r0 + r1 * r1)
            if err < 1e-11:
                ok = True
                break
            if not have_j or err > 0.3 * prev:
                hq = 1e-7
                xa, za = _ray_to_plane(q0 + hq, q1, R, C, tw, ng, par, tab, X[i, 1], nsteps)
                xb, zb = _ray_to_plane(q0, q1 + hq, R, C, tw, ng, par, tab, X[i, 1], nsteps)
                J00, J10 = (xa - x) / hq, (za - z) / hq
                J01, J11 = (xb - x) / hq, (zb - z) / hq
                have_j = True
            det = J00 * J11 - J01 * J10
            if det == 0.0:
                break
            q0 -= (J11 * r0 - J01 * r1) / det
            q1 -= (-J10 * r0 + J00 * r1) / det
            prev = err
        out[i, 0] = q0 if ok else np.nan
        out[i, 1] = q1 if ok else np.nan
        if ok:
            off0, off1 = q0 - q_init[i, 0], q1 - q_init[i, 1]


class ForwardModel:
    """Callable ``model(theta, k) -> (M, 2)`` predicted centerline of photo k, in pixels as seen.

    Parameters
    ----------
    cfg : dict
        Validated config: tank, medium (the profile model and the values of fixed parameters),
        laser, camera, and ``fit.times`` (elapsed diffusion time of each photo, s; default the
        config's ``medium.time``).
    spacing : float
        Arc length between predicted points along the beam, m (the likelihood interpolates
        linearly between them: a 2 mm chord of a beam curving with radius >= 0.1 m is off the
        arc by < 5 um, ~0.01 px).
    coordinates : {'seen', 'undistorted'}
        Pixels with the lens distortion (as in the photo) or without it.
    """

    def __init__(self, cfg: dict, spacing: float = 2e-3, coordinates: str = "seen", nodes: int = 513):
        self.cfg = cfg
        self.spacing = spacing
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
        scene = sc.tank_scene(self.cfg, liquid=liquid, extra_points=np.array([self.cam.center]))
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

    def beam_points(self, theta: Mapping[str, float], k: int = 0) -> tuple[np.ndarray, md.Medium]:
        """3D points of the main branch inside the liquid: each liquid piece from its entry to its
        exit point (exactly), with points at most ``spacing`` apart in arc length."""
        path, scene, liquid = self.laser_path(theta, k)
        ev = path.events
        s_in = None  # the laser starts outside the tank (config check), so a piece opens at an entry
        pieces = []
        for e in ev:
            if e["region_to"] == sc.LIQUID and e["region_from"] != sc.LIQUID and e["kind"] == stratified.REFRACT:
                s_in = e["s"]
            elif e["region_from"] == sc.LIQUID and e["region_to"] != sc.LIQUID and e["kind"] == stratified.REFRACT:
                if s_in is not None:
                    pieces.append((s_in, e["s"]))
                s_in = None
        if s_in is not None:
            pieces.append((s_in, path.length))
        if not pieces:
            return np.zeros((0, 3)), liquid
        svals = np.concatenate([np.linspace(a, b, max(2, int(math.ceil((b - a) / self.spacing)) + 1))
                                for a, b in pieces if b > a])
        return path.point_at(svals), liquid

    def project(self, X: np.ndarray, liquid: md.Medium, theta: Mapping[str, float] | None = None,
                k: int = 0) -> np.ndarray:
        """Pixels at which the camera sees liquid points X (N, 3) through the graded liquid."""
        theta = theta or {}
        cam = self.cam
        C = cam.center.copy()
        C[0] += self._value(theta, "camera_dx", k, 0.0)
        C[2] += self._value(theta, "camera_dz", k, 0.0)
        R = np.ascontiguousarray(cam.R)
        # pinhole guess ignoring refraction, in normalised coordinates
        pc = (X - C) @ R.T
        q = np.ascontiguousarray(pc[:, :2] / pc[:, 2:3])
        out = np.empty_like(q)
        t = self.cfg["tank"]
        _project_kernel(np.ascontiguousarray(X), R, C, t["wall_thickness"], t["glass_index"], liquid.params,
                        liquid.table, q, 8, out)
        ok = np.isfinite(out).all(1)
        px = np.full((len(X), 2), np.nan)
        if ok.any():
            pts = np.column_stack([out[ok], np.ones(ok.sum())])
            dist = cam.dist if self.coordinates == "seen" else np.zeros(5)
            px[ok] = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, dist)[0].reshape(-1, 2)
        return px

    def __call__(self, theta: Mapping[str, float], k: int = 0) -> np.ndarray:
        X, liquid = self.beam_points(theta, k)
        px = self.project(X, liquid, theta, k)
        return px[np.isfinite(px).all(1)]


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
