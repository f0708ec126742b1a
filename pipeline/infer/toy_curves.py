"""A fast analytic stand-in for the physical forward model, for tests and calibration checks.

The toy tank is a 2-D slice (x along the tank, z up) filled with a three-zone stratification:
a uniform sugar layer (index ``n_bottom``) at the bottom, a mixing zone in which ``n^2`` falls
linearly with height, and uniform water (``n_top``) above, under a flat free surface. Rays in a
medium whose ``n^2`` is linear in z are exact parabolas: with the invariant ``beta = n cos(theta)``
(DESIGN.md, "Stratified media"), ``beta^2 (1 + z'^2) = n(z)^2``, so ``z'' = (dn^2/dz) / (2 beta^2)``
is constant in the mixing zone and zero outside it. The beam therefore is an exact chain of
parabolic arcs and straight lines; it reflects off the bottom and (if it gets there) the free
surface, and off the far end wall of the tank, so that the returning beam crosses the outgoing
one: the curve is multi-valued in x, as the bounces and reflections of the real photos are.

Shape parameters (physically meaningful, SI):
``ell``     diffusion length ``sqrt(2 D t)`` (m): the Gaussian sigma of a diffused step. The linear
            ramp is given the same maximal gradient as the erf profile of that sigma, so its full
            width is ``sqrt(2 pi) ell``; derived ``D = ell^2 / (2 t)``.
``h``       height of the middle of the mixing zone (the initial layer height), m.
``z0``      laser entry height at ``x = 0``, m (nuisance).
``theta0``  laser elevation at entry inside the liquid, rad, positive up (nuisance).

Pixels: ``X = cx + k x``, ``Y = cy - k z`` with a fixed scale ``k`` (px/m), as for a calibrated,
distortion-free camera looking square onto the tank.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from numba import njit

from .priors import Parameter, ParameterSet

SQRT_2PI = math.sqrt(2.0 * math.pi)


@njit(cache=True)
def _path_kernel(ell, h, z0, theta0, n_b, n_t, H, L, U, n_samples, out):
    """Fill ``out`` (rows: u, z) with the exact beam path; return the number of vertices.

    ``u`` is the unfolded horizontal travel (x before the end-wall mirror); vertices are a uniform
    grid in u plus every piece boundary (bottom/surface bounces, zone crossings, end wall), so the
    polyline has its corners exactly where the beam has them.
    """
    W = SQRT_2PI * ell
    z1 = max(h - 0.5 * W, 0.0)
    z2 = min(h + 0.5 * W, H)
    # n^2 is continuous across the zone edges, so z' is too (only the mirrors flip it)
    nb2 = n_b * n_b
    nt2 = n_t * n_t
    g = (nt2 - nb2) / max(z2 - z1, 1e-12)  # d(n^2)/dz in the ramp (< 0)

    def n2_of(z):
        if z <= z1:
            return nb2
        if z >= z2:
            return nt2
        return nb2 + g * (z - z1)

    z = min(max(z0, 0.0), H)
    beta2 = n2_of(z) * math.cos(theta0) ** 2
    c = g / (2.0 * beta2)  # z'' in the ramp
    p = math.tan(theta0)
    du_grid = U / (n_samples - 1)
    u = 0.0
    k = 0
    out[0, k] = 0.0
    out[1, k] = z
    k += 1
    next_grid = 1
    cap = out.shape[1]
    eps = 1e-12
    while u < U - 1e-15 and k < cap - 1:
        # which zone are we moving in (at a boundary, the direction of motion decides)
        if z2 - z1 <= eps:
            in_ramp = False
        elif z1 + eps < z < z2 - eps:
            in_ramp = True
        elif abs(z - z1) <= eps:
            in_ramp = p > 0
        elif abs(z - z2) <= eps:
            in_ramp = p < 0
        else:
            in_ramp = False
        if in_ramp:
            curv = c
            # time (in u) to reach the top of the ramp, else the bottom of the ramp
            du = math.inf
            hit_top = False
            disc_top = p * p + 2.0 * curv * (z2 - z)
            if p > 0 and disc_top >= 0.0:
                # curv < 0: smaller positive root of curv/2 du^2 + p du - (z2 - z) = 0
                r = (-p + math.sqrt(disc_top)) / curv
                if r > 1e-15:
                    du = r
                    hit_top = True
            if not hit_top:
                disc_bot = p * p + 2.0 * curv * (z1 - z)
                du = (-p - math.sqrt(max(disc_bot, 0.0))) / curv
            z_end = z2 if hit_top else z1
            mirror = (hit_top and z2 >= H - eps) or ((not hit_top) and z1 <= eps)
        else:
            curv = 0.0
            if abs(p) < 1e-15:
                du = math.inf
                z_end = z
                mirror = False
            elif z <= z1 + eps:
                # bottom layer: towards the floor (p < 0) or up to the ramp (p > 0)
                z_end = 0.0 if p < 0 else z1
                du = (z_end - z) / p
                mirror = p < 0
            else:
                z_end = H if p > 0 else z2
                du = (z_end - z) / p
                mirror = p > 0
            if du < 0:
                du = 0.0
        u_end = min(u + du, U)
        # the end wall at u = L is a vertex too (the image polyline turns there)
        if u < L < u_end:
            u_end_piece = L
        else:
            u_end_piece = u_end
        # grid samples inside the piece
        while next_grid < n_samples and next_grid * du_grid < u_end_piece - 1e-15 and k < cap - 1:
            ug = next_grid * du_grid
            t = ug - u
            out[0, k] = ug
            out[1, k] = z + p * t + 0.5 * curv * t * t
            k += 1
            next_grid += 1
        t = u_end_piece - u
        z_new = z + p * t + 0.5 * curv * t * t
        p_new = p + curv * t
        reached_end = u_end_piece == u_end and u_end < U
        if reached_end:
            z_new = z_end  # snap onto the boundary to stop round-off from re-entering
        out[0, k] = u_end_piece
        out[1, k] = z_new
        k += 1
        if next_grid < n_samples and abs(next_grid * du_grid - u_end_piece) <= 1e-15:
            next_grid += 1
        u = u_end_piece
        z = z_new
        p = p_new
        if reached_end and mirror:
            p = -p
    return k


@dataclass
class ToyBounce:
    """Analytic bouncing-beam curve family; ``model(theta, i)`` returns the pixel polyline.

    Parameters
    ----------
    n_bottom, n_top : float
        Indices of the sugar layer and of the water (REFERENCES.md 1a: about 1.44 for 60 % sucrose,
        1.333 for water at 20 °C, 589 nm).
    liquid_height, tank_length : float
        Free-surface height and the position of the far end wall, m.
    travel : float
        Unfolded horizontal travel of the traced beam, in tank lengths (> 1 shows the returning beam).
    px_per_m, cx, cy : float
        Camera scale and the pixel of ``(x, z) = (0, 0)``.
    n_samples : int
        Uniform vertices along the travel (corners are added exactly).
    times : sequence of float
        Elapsed diffusion time per dataset, s, for the derived D.
    """

    n_bottom: float = 1.44
    n_top: float = 1.333
    liquid_height: float = 0.08
    tank_length: float = 0.40
    travel: float = 1.5
    px_per_m: float = 2500.0
    cx: float = 40.0
    cy: float = 240.0
    n_samples: int = 300
    times: tuple = (86400.0,)
    _buf: np.ndarray = field(default=None, repr=False)

    def path(self, theta: Mapping[str, float]) -> np.ndarray:
        """Beam path in the tank as ``(M, 2)`` array of ``(x, z)`` in m (x folded at the end wall)."""
        cap = self.n_samples + 64
        if self._buf is None or self._buf.shape[1] != cap:
            self._buf = np.empty((2, cap))
        U = self.travel * self.tank_length
        k = _path_kernel(float(theta["ell"]), float(theta["h"]), float(theta["z0"]), float(theta["theta0"]),
                         self.n_bottom, self.n_top, self.liquid_height, self.tank_length, U,
                         self.n_samples, self._buf)
        u = self._buf[0, :k]
        x = np.where(u <= self.tank_length, u, 2.0 * self.tank_length - u)
        return np.column_stack((x, self._buf[1, :k]))

    def __call__(self, theta: Mapping[str, float], dataset_index: int = 0) -> np.ndarray:
        """Predicted centerline in pixels, ``(M, 2)`` of ``(X, Y)``, in beam order."""
        xz = self.path(theta)
        out = np.empty_like(xz)
        out[:, 0] = self.cx + self.px_per_m * xz[:, 0]
        out[:, 1] = self.cy - self.px_per_m * xz[:, 1]
        return out

    def derived(self, values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Derived quantities from (arrays of) parameter values: ``D = ell^2 / (2 t)`` (m^2/s)."""
        ell = np.asarray(values["ell"], float)
        return {"D": ell**2 / (2.0 * float(self.times[0]))}

    @staticmethod
    def default_parameters(fixed: Mapping[str, float] | None = None) -> ParameterSet:
        """Priors of the toy problem, near the paper's bouncing scene (laser at 3.30 cm, DESIGN.md).

        ``ell`` 4-14 mm is ``sqrt(2 D t)`` for D = 4.6e-10 m^2/s (REFERENCES.md 2) over 5 h-2.5 days;
        ``s_extra_px`` is the likelihood's extra scatter.
        """
        fixed = dict(fixed or {})
        specs = [
            Parameter("ell", "m", 0.004, 0.014, "loguniform", scale="log"),
            Parameter("h", "m", 0.025, 0.035, "uniform"),
            Parameter("z0", "m", 0.029, 0.037, "normal", mu=0.033, sigma=0.001),
            Parameter("theta0", "rad", -0.03, 0.03, "normal", mu=0.0, sigma=0.01),
            Parameter("s_extra_px", "px", 0.02, 1.0, "loguniform", scale="log"),
        ]
        for p in specs:
            if p.name in fixed:
                p.fixed = float(fixed[p.name])
        return ParameterSet(specs)


def _resample_by_arclength(poly: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points at uniform arc-length spacing along ``poly``; returns (points, arc length, unit normals)."""
    seg = np.diff(poly, axis=0)
    ln = np.hypot(seg[:, 0], seg[:, 1])
    keep = ln > 0
    seg, ln = seg[keep], ln[keep]
    a = poly[:-1][keep]
    S = np.concatenate(([0.0], np.cumsum(ln)))
    s = np.arange(0.0, S[-1], spacing)
    j = np.clip(np.searchsorted(S, s, side="right") - 1, 0, len(ln) - 1)
    t = (s - S[j]) / ln[j]
    pts = a[j] + t[:, None] * seg[j]
    tang = seg[j] / ln[j, None]
    normal = np.column_stack((-tang[:, 1], tang[:, 0]))  # left normal, as in likelihood.signed distance
    return pts, s, normal


@dataclass
class SyntheticObservation:
    """A synthetic centerline with known truth (the columns the extraction stage writes)."""

    points: np.ndarray      # (N, 2) observed pixel coordinates
    s: np.ndarray           # (N,) observed arc length (cumulative distance between observed points)
    sigma: np.ndarray       # (N,) reported per-point standard error, px
    truth_points: np.ndarray
    outlier: np.ndarray     # (N,) bool
    meta: dict[str, Any]

    def to_columns(self) -> dict[str, np.ndarray]:
        """The centerline CSV columns (as seen = undistorted for this distortion-free camera)."""
        n = len(self.s)
        return {"s_px": self.s, "x_px": self.points[:, 0], "y_px": self.points[:, 1],
                "x_undist_px": self.points[:, 0], "y_undist_px": self.points[:, 1],
                "sx_px": self.sigma, "sy_px": self.sigma, "width_px": np.full(n, 3.0),
                "intensity": np.ones(n), "flags": self.outlier.astype(int)}


def ar1_noise(n: int, rho: float | np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Stationary AR(1) sequence of unit variance: ``e_i = rho_i e_{i-1} + sqrt(1 - rho_i^2) w_i``.

    ``rho`` is one value, or one per step (``n - 1`` values, e.g. ``exp(-diff(s) / lambda)`` for an
    Ornstein-Uhlenbeck process sampled at unevenly spaced arc lengths ``s``).
    """
    w = rng.standard_normal(n)
    rho = np.broadcast_to(np.asarray(rho, float), (max(n - 1, 0),))
    q = np.sqrt(1.0 - rho * rho)
    e = np.empty(n)
    e[0] = w[0]
    for i in range(1, n):
        e[i] = rho[i - 1] * e[i - 1] + q[i - 1] * w[i]
    return e


def simulate_observation(model: ToyBounce, theta: Mapping[str, float], rng: np.random.Generator | int | None = None, *,
                         spacing_px: float = 6.0, sigma_px: tuple[float, float] = (0.25, 0.6),
                         corr_length_px: float = 18.0, outlier_fraction: float = 0.0,
                         outlier_scale_px: float = 8.0, dataset_index: int = 0) -> SyntheticObservation:
    """Draw a noisy centerline from the toy model.

    Points are spaced ``spacing_px`` along the true curve and displaced along its normal by
    ``sqrt(sigma_i^2 + s_extra^2) e_i``, where ``e`` is a unit-variance AR(1) sequence with
    correlation ``exp(-spacing / corr_length)`` between neighbours (a sampled Ornstein-Uhlenbeck
    process, the correlation model of :mod:`pipeline.infer.likelihood`). ``sigma_i`` varies smoothly
    between the two values of ``sigma_px`` (heteroscedastic, as the extraction reports). A fraction
    ``outlier_fraction`` of points is replaced by uniform displacements of up to
    ``outlier_scale_px``. The arc length column is recomputed from the noisy points, as the
    extraction stage would.
    """
    rng = np.random.default_rng(rng)
    poly = model(theta, dataset_index)
    pts, s_true, normal = _resample_by_arclength(poly, spacing_px)
    n = len(s_true)
    lo, hi = sigma_px
    sigma = lo + (hi - lo) * 0.5 * (1.0 + np.sin(2 * np.pi * s_true / 400.0 + rng.uniform(0, 2 * np.pi)))
    s_extra = float(theta.get("s_extra_px", 0.0))
    rho = math.exp(-spacing_px / corr_length_px) if corr_length_px > 0 else 0.0
    e = ar1_noise(n, rho, rng)
    disp = np.sqrt(sigma**2 + s_extra**2) * e
    outlier = rng.random(n) < outlier_fraction
    disp[outlier] = rng.uniform(-outlier_scale_px, outlier_scale_px, outlier.sum())
    obs = pts + disp[:, None] * normal
    s_obs = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(obs, axis=0).T))))
    return SyntheticObservation(points=obs, s=s_obs, sigma=sigma, truth_points=pts, outlier=outlier,
                                meta={"theta": dict(theta), "spacing_px": spacing_px,
                                      "corr_length_px": corr_length_px, "rho": rho})


@dataclass
class ToyDiffusion:
    """:class:`ToyBounce` parametrised as the physical model is: ``D`` (m^2/s) and ``sigma0`` (m)
    instead of ``ell``, with ``ell^2 = 2 (D t + sigma0^2 / 2)`` at photo ``i``'s time ``times[i]``
    (the variance of a step smoothed by sigma0, then diffused for t), so that one photo constrains
    only ``D t + sigma0^2 / 2``, as in :mod:`pipeline.infer.identified`."""

    times: tuple = (86400.0,)
    toy: ToyBounce = field(default_factory=ToyBounce)

    def ell(self, theta: Mapping[str, float], dataset_index: int = 0) -> float:
        """The toy's ``ell`` of photo ``dataset_index``."""
        return math.sqrt(2.0 * float(theta["D"]) * self.times[dataset_index] + float(theta["sigma0"]) ** 2)

    def __call__(self, theta: Mapping[str, float], dataset_index: int = 0) -> np.ndarray:
        """Predicted centerline of photo ``dataset_index`` in pixels."""
        return self.toy({**theta, "ell": self.ell(theta, dataset_index)}, dataset_index)

    @staticmethod
    def default_parameters(fixed: Mapping[str, float] | None = None) -> ParameterSet:
        """:meth:`ToyBounce.default_parameters` with ``D`` (loguniform 1.5e-10-2e-9 m^2/s) and ``sigma0``
        (uniform 0.2-8 mm, the priors of the committed photo series) in place of ``ell``."""
        base = ToyBounce.default_parameters(fixed)
        specs = [Parameter("D", "m^2/s", 1.5e-10, 2e-9, "loguniform", scale="log"),
                 Parameter("sigma0", "m", 2e-4, 8e-3, "uniform")]
        for p in specs:
            if fixed and p.name in fixed:
                p.fixed = float(fixed[p.name])
        return ParameterSet(specs + [p for p in base.parameters if p.name != "ell"])
