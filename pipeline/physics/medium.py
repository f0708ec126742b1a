"""Index-of-refraction fields n(x) and their gradients, as Numba-callable evaluators.

The tracer integrates the ray equations in the optical-momentum form of Sharma et al.
(Appl. Opt. 21, 1982; DESIGN.md "Physics"): dx/dt = p, dp/dt = grad(n^2/2), so every medium
exposes ``n^2`` and ``grad(n^2)/2`` at a point, computed from the same function so that the
gradient is the exact derivative of the value (a tracer fed an inconsistent gradient cannot
conserve the Snell invariant).

A medium is a plain triple ``(kind, params, table)`` that Numba functions take as arguments:

================  ===========================================================================
kind              meaning (params; table)
================  ===========================================================================
HOMOGENEOUS       n = params[0]
STRATIFIED        C2 cubic spline of n(z) on a uniform grid (z0, dz, nseg, 1/dz; (nseg, 4) coefficients)
LINEAR_N2         n^2 = params[0] + params[1] z  (exact parabolic rays)
SECH              n = n0 sech(alpha (z - zc))  (n0, alpha, zc; exact periodic rays)
LUNEBURG          n = n_out sqrt(2 - r^2/R^2) inside r < R, n_out outside (cx, cy, cz, R, n_out)
FISHEYE           Maxwell fish-eye n = n0 / (1 + r^2/R^2)  (cx, cy, cz, R, n0; exact circles)
VOXEL_CUBIC       cubic B-spline of n on a 3D grid (ox, oy, oz, hx, hy, hz, nx, ny, nz; coefficients)
VOXEL_LINEAR      trilinear n on a 3D grid (same params; grid values)
================  ===========================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from numba import njit
from scipy.interpolate import CubicSpline
from scipy.ndimage import spline_filter

HOMOGENEOUS = 0
STRATIFIED = 1
LINEAR_N2 = 2
SECH = 3
LUNEBURG = 4
FISHEYE = 5
VOXEL_CUBIC = 6
VOXEL_LINEAR = 7

NPAR = 12
_EMPTY = np.zeros(1)


@dataclass
class Medium:
    """A refractive (and optionally scattering) medium.

    Attributes
    ----------
    kind : int
        One of the module constants (``STRATIFIED``, ``SECH``, ...).
    params : ndarray, shape (NPAR,)
        Kind-specific parameters (see the module docstring).
    table : ndarray
        Kind-specific table (spline coefficients, voxel values); a 1-element array if unused.
    sigma_s, sigma_a : float
        Scattering and absorption coefficients, 1/m.
    hg_g : float
        Henyey-Greenstein asymmetry parameter.
    """

    kind: int
    params: np.ndarray
    table: np.ndarray = field(default_factory=lambda: _EMPTY.copy())
    sigma_s: float = 0.0
    sigma_a: float = 0.0
    hg_g: float = 0.0

    @property
    def graded(self) -> bool:
        """True if n varies in space (the tracer must integrate curved rays)."""
        return self.kind != HOMOGENEOUS

    def index(self, points: np.ndarray) -> np.ndarray:
        """n at ``points`` (..., 3)."""
        pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        out = np.empty(len(pts))
        _index_many(self.kind, self.params, self.table, pts, out)
        return out.reshape(np.shape(points)[:-1])

    def half_grad_n2(self, points: np.ndarray) -> np.ndarray:
        """grad(n^2)/2 = n grad n at ``points`` (..., 3)."""
        pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        out = np.empty((len(pts), 3))
        _grad_many(self.kind, self.params, self.table, pts, out)
        return out.reshape(np.shape(points))


def _params(*values: float) -> np.ndarray:
    p = np.zeros(NPAR)
    p[: len(values)] = values
    return p


def homogeneous(n: float, **optics: float) -> Medium:
    """A medium of constant index ``n``."""
    return Medium(HOMOGENEOUS, _params(n), **optics)


def linear_n2(n0: float, slope: float, **optics: float) -> Medium:
    """n^2 = n0^2 + slope * z: rays are exact parabolas in the optical parameter t."""
    return Medium(LINEAR_N2, _params(n0 * n0, slope), **optics)


def sech(n0: float, alpha: float, z_center: float = 0.0, **optics: float) -> Medium:
    """n = n0 sech(alpha (z - z_center)): every ray is periodic with period 2 pi / alpha in x."""
    return Medium(SECH, _params(n0, alpha, z_center), **optics)


def luneburg(center: np.ndarray, radius: float, n_out: float = 1.0, **optics: float) -> Medium:
    """Luneburg lens: a parallel beam entering the sphere focuses on its far surface."""
    c = np.asarray(center, float)
    return Medium(LUNEBURG, _params(c[0], c[1], c[2], radius, n_out), **optics)


def fisheye(center: np.ndarray, radius: float, n0: float, **optics: float) -> Medium:
    """Maxwell's fish-eye n0/(1 + r^2/R^2): rays are circles; a point images onto -R^2 P/|P|^2."""
    c = np.asarray(center, float)
    return Medium(FISHEYE, _params(c[0], c[1], c[2], radius, n0), **optics)


def stratified(z: np.ndarray, n: np.ndarray, *, clamped: bool = False, **optics: float) -> Medium:
    """C2 cubic spline through samples n(z) on a uniform grid.

    Parameters
    ----------
    z : ndarray
        Uniformly spaced, increasing heights, m.
    n : ndarray
        Index at ``z``.
    clamped : bool
        Zero slope at both ends (the no-flux boundaries of a diffusing layer); otherwise
        not-a-knot.
    """
    z = np.asarray(z, float)
    n = np.asarray(n, float)
    dz = np.diff(z)
    if len(z) < 4 or np.any(dz <= 0) or np.ptp(dz) > 1e-9 * dz.mean():
        raise ValueError("stratified() needs at least 4 uniformly spaced, increasing heights")
    h = (z[-1] - z[0]) / (len(z) - 1)
    if clamped:  # the fit builds one of these per evaluation: solved in Numba, not by scipy
        coef = np.empty(4 * (len(z) - 1))
        _clamped_spline(n, h, coef)
    else:
        spline = CubicSpline(z, n, bc_type="not-a-knot")
        # scipy's PPoly stores the highest power first; reorder to c0 + c1 u + c2 u^2 + c3 u^3.
        coef = np.ascontiguousarray(spline.c[::-1].T).ravel()
    return Medium(STRATIFIED, _params(z[0], h, len(z) - 1, 1.0 / h), coef, **optics)


@njit(cache=True, error_model="numpy")
def _clamped_spline(y, h, coef):
    """Coefficients (c0, c1, c2, c3 per cell) of the C2 cubic spline through y on a uniform grid of
    spacing h with zero end slopes.

    The node slopes m solve m_{i-1} + 4 m_i + m_{i+1} = 3 (y_{i+1} - y_{i-1}) / h, m_0 = m_N = 0
    (C2 continuity; de Boor, *A Practical Guide to Splines*, ch. IV), a strictly diagonally
    dominant tridiagonal system, so the Thomas algorithm is stable without pivoting; each cell is
    then the cubic Hermite piece of its end values and slopes."""
    N = y.size - 1
    m = np.zeros(N + 1)
    cp = np.zeros(N + 1)
    for i in range(1, N):  # forward sweep
        rhs = 3.0 * (y[i + 1] - y[i - 1]) / h
        denom = 4.0 - cp[i - 1]
        cp[i] = 1.0 / denom
        m[i] = (rhs - m[i - 1]) / denom
    for i in range(N - 2, 0, -1):  # back substitution (m_N = 0)
        m[i] -= cp[i] * m[i + 1]
    for i in range(N):
        d = (y[i + 1] - y[i]) / h
        coef[4 * i] = y[i]
        coef[4 * i + 1] = m[i]
        coef[4 * i + 2] = (3.0 * d - 2.0 * m[i] - m[i + 1]) / h
        coef[4 * i + 3] = (m[i] + m[i + 1] - 2.0 * d) / (h * h)


def voxel_grid(values: np.ndarray, origin: np.ndarray, spacing: np.ndarray, *,
               cubic: bool = True, **optics: float) -> Medium:
    """An index field sampled on a regular 3D grid, values[i, j, k] at origin + (i, j, k) * spacing.

    ``cubic=True`` interpolates with a cubic B-spline (C2, so the gradient the tracer needs is
    smooth; mirror boundary as in ``scipy.ndimage.map_coordinates(mode='mirror')``);
    ``cubic=False`` is trilinear (a kinked gradient: fine for look-ups, poor for tracing).
    """
    v = np.asarray(values, float)
    if v.ndim != 3 or min(v.shape) < 2:
        raise ValueError("voxel_grid() needs a 3D array with at least 2 samples per axis")
    table = spline_filter(v, order=3, mode="mirror") if cubic else v
    o, h = np.asarray(origin, float), np.asarray(spacing, float)
    p = _params(o[0], o[1], o[2], h[0], h[1], h[2], *v.shape)
    return Medium(VOXEL_CUBIC if cubic else VOXEL_LINEAR, p, np.ascontiguousarray(table).ravel(), **optics)


# --------------------------------------------------------------------------- Numba evaluators


@njit(cache=True, inline="always", error_model="numpy")
def _spline_cell(par, z):
    """Cell of height z in a STRATIFIED spline, clamped to the grid: outside it the end
    polynomials extrapolate smoothly (RK stages can poke past an interface by a fraction of a
    step before the crossing is located)."""
    nseg = int(par[2])
    k = int(math.floor((z - par[0]) * par[3]))  # par[3] = 1/dz: a multiply, not a divide
    if k < 0:
        return 0
    if k >= nseg:
        return nseg - 1
    return k


@njit(cache=True, inline="always", error_model="numpy")
def _spline_n(par, table, z):
    k = _spline_cell(par, z)
    u = z - (par[0] + k * par[1])
    c = 4 * k
    c0, c1, c2, c3 = table[c], table[c + 1], table[c + 2], table[c + 3]
    n = c0 + u * (c1 + u * (c2 + u * c3))
    dn = c1 + u * (2.0 * c2 + 3.0 * u * c3)
    return n, dn


@njit(cache=True, inline="always", error_model="numpy")
def _mirror(i, n):
    period = 2 * (n - 1)
    i = abs(i) % period
    return period - i if i >= n else i


@njit(cache=True, inline="always", error_model="numpy")
def _bspline_w(t):
    # Cubic B-spline weights and derivative weights for the 4 nodes floor(x)-1 .. floor(x)+2.
    t2 = t * t
    t3 = t2 * t
    w0 = (1.0 - t) ** 3 / 6.0
    w1 = (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0
    w2 = (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0
    w3 = t3 / 6.0
    d0 = -0.5 * (1.0 - t) ** 2
    d1 = 1.5 * t2 - 2.0 * t
    d2 = -1.5 * t2 + t + 0.5
    d3 = 0.5 * t2
    return (w0, w1, w2, w3), (d0, d1, d2, d3)


@njit(cache=True, error_model="numpy")
def _voxel_cubic(par, table, x, y, z):
    nx, ny, nz = int(par[6]), int(par[7]), int(par[8])
    fx, fy, fz = (x - par[0]) / par[3], (y - par[1]) / par[4], (z - par[2]) / par[5]
    ix, iy, iz = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
    wx, dx = _bspline_w(fx - ix)
    wy, dy = _bspline_w(fy - iy)
    wz, dz = _bspline_w(fz - iz)
    n = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for a in range(4):
        ia = _mirror(ix - 1 + a, nx)
        for b in range(4):
            ib = _mirror(iy - 1 + b, ny)
            base = (ia * ny + ib) * nz
            wab = wx[a] * wy[b]
            dab_x = dx[a] * wy[b]
            dab_y = wx[a] * dy[b]
            for c in range(4):
                v = table[base + _mirror(iz - 1 + c, nz)]
                n += wab * wz[c] * v
                gx += dab_x * wz[c] * v
                gy += dab_y * wz[c] * v
                gz += wab * dz[c] * v
    return n, gx / par[3], gy / par[4], gz / par[5]


@njit(cache=True, error_model="numpy")
def _voxel_linear(par, table, x, y, z):
    nx, ny, nz = int(par[6]), int(par[7]), int(par[8])
    fx = min(max((x - par[0]) / par[3], 0.0), nx - 1.0)
    fy = min(max((y - par[1]) / par[4], 0.0), ny - 1.0)
    fz = min(max((z - par[2]) / par[5], 0.0), nz - 1.0)
    ix, iy, iz = min(int(fx), nx - 2), min(int(fy), ny - 2), min(int(fz), nz - 2)
    tx, ty, tz = fx - ix, fy - iy, fz - iz
    n = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for a in range(2):
        wa, da = (1.0 - tx, -1.0) if a == 0 else (tx, 1.0)
        for b in range(2):
            wb, db = (1.0 - ty, -1.0) if b == 0 else (ty, 1.0)
            for c in range(2):
                wc, dc = (1.0 - tz, -1.0) if c == 0 else (tz, 1.0)
                v = table[((ix + a) * ny + iy + b) * nz + iz + c]
                n += wa * wb * wc * v
                gx += da * wb * wc * v
                gy += wa * db * wc * v
                gz += wa * wb * dc * v
    return n, gx / par[3], gy / par[4], gz / par[5]


@njit(cache=True, error_model="numpy")
def n2_half_grad(kind, par, table, x, y, z):
    """Return (n^2, d(n^2/2)/dx, d(n^2/2)/dy, d(n^2/2)/dz) of the medium at (x, y, z)."""
    if kind == HOMOGENEOUS:
        return par[0] * par[0], 0.0, 0.0, 0.0
    if kind == STRATIFIED:
        n, dn = _spline_n(par, table, z)
        return n * n, 0.0, 0.0, n * dn
    if kind == LINEAR_N2:
        return par[0] + par[1] * z, 0.0, 0.0, 0.5 * par[1]
    if kind == SECH:
        a = par[1] * (z - par[2])
        s = 1.0 / math.cosh(a)
        n2 = par[0] * par[0] * s * s
        return n2, 0.0, 0.0, -n2 * par[1] * math.tanh(a)
    if kind == LUNEBURG:
        dx, dy, dz = x - par[0], y - par[1], z - par[2]
        q = (dx * dx + dy * dy + dz * dz) / (par[3] * par[3])
        no2 = par[4] * par[4]
        if q >= 1.0:
            return no2, 0.0, 0.0, 0.0
        k = -no2 / (par[3] * par[3])
        return no2 * (2.0 - q), k * dx, k * dy, k * dz
    if kind == FISHEYE:
        dx, dy, dz = x - par[0], y - par[1], z - par[2]
        r2 = par[3] * par[3]
        u = 1.0 + (dx * dx + dy * dy + dz * dz) / r2
        n2 = par[4] * par[4] / (u * u)
        k = -2.0 * n2 / (u * r2)
        return n2, k * dx, k * dy, k * dz
    if kind == VOXEL_CUBIC:
        n, gx, gy, gz = _voxel_cubic(par, table, x, y, z)
        return n * n, n * gx, n * gy, n * gz
    n, gx, gy, gz = _voxel_linear(par, table, x, y, z)
    return n * n, n * gx, n * gy, n * gz


@njit(cache=True, error_model="numpy")
def index_at(kind, par, table, x, y, z):
    """n at (x, y, z)."""
    n2, _, _, _ = n2_half_grad(kind, par, table, x, y, z)
    return math.sqrt(n2)


@njit(cache=True, parallel=True, error_model="numpy")
def _index_many(kind, par, table, pts, out):
    for i in nb.prange(pts.shape[0]):
        out[i] = index_at(kind, par, table, pts[i, 0], pts[i, 1], pts[i, 2])


@njit(cache=True, parallel=True, error_model="numpy")
def _grad_many(kind, par, table, pts, out):
    for i in nb.prange(pts.shape[0]):
        _, gx, gy, gz = n2_half_grad(kind, par, table, pts[i, 0], pts[i, 1], pts[i, 2])
        out[i, 0] = gx
        out[i, 1] = gy
        out[i, 2] = gz


# --------------------------------------------------------------------------- from a config


def liquid_from_config(cfg: dict) -> Medium:
    """The tank liquid described by ``cfg['medium']`` (a validated config)."""
    med, tank = cfg["medium"], cfg["tank"]
    optics = dict(sigma_s=med["sigma_s"], sigma_a=med["sigma_a"], hg_g=med["hg_g"])
    model = med["model"]
    if model == "homogeneous":
        return homogeneous(med["n0"], **optics)
    if model == "linear_n2":
        return linear_n2(med["n0"], med["n_slope"], **optics)
    if model == "sech":
        return sech(med["n0"], med["alpha"], med["z_center"], **optics)
    z = np.linspace(0.0, tank["liquid_height"], med["grid_nodes"])
    if model == "table":
        from scipy.interpolate import PchipInterpolator

        from .index_table import samples_from_medium

        # measured samples, perhaps few and uneven: monotone PCHIP (no overshoot between them)
        # carried onto the tracer's uniform spline grid; not-a-knot ends, as nothing says dn/dz = 0
        zs, ns, _ = samples_from_medium(med, tank["liquid_height"])
        return stratified(z, PchipInterpolator(zs, ns)(z), clamped=False, **optics)
    from . import diffusion  # sucrose profiles: series, erf, fick

    n = diffusion.index_profile(z, med, tank["liquid_height"])
    # Series and Fick profiles have no flux at the bottom and surface: dn/dz = 0 there exactly.
    return stratified(z, n, clamped=model != "erf", **optics)
