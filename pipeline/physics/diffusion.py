"""Sucrose concentration profiles w(z, t) in a tank of liquid depth H (REFERENCES.md §2, DESIGN.md).

Initial state: mass fraction ``w_bottom`` below the height ``h0`` and ``w_top`` above it, smeared by
a Gaussian of standard deviation ``sigma0`` (the initial mixing width). No flux through the bottom
(z = 0) or the free surface (z = H). Three models:

* :func:`profile_series` — exact solution for constant D (cosine series, or its image sum);
* :func:`profile_erf` — infinite-domain approximation (one erfc, no boundaries);
* :func:`solve_fick` — numerical solution of ∂w/∂t = ∂/∂z (D(w) ∂w/∂z) for concentration-dependent
  D, conservative finite volumes with Crank–Nicolson in time.

Exact solution. Extend the initial step evenly about z = 0 and periodically with period 2H; no-flux
walls are then automatic. The cosine coefficients of the step are
a0 = w_top + Δ h0/H and a_k = 2Δ sin(kπh0/H)/(kπ), Δ = w_bottom − w_top. Diffusion multiplies mode k
by exp(−(kπ/H)² D t) and the Gaussian smearing of the periodic extension multiplies it by
exp(−(kπ/H)² σ0²/2), so σ0 enters only through τ = D t + σ0²/2, exactly. By Poisson summation the
same function is the image sum
w = w_top + Δ Σ_m [Φ((z + h0 − 2mH)/s) − Φ((z − h0 − 2mH)/s)], s = √(2τ), Φ the normal CDF,
which converges in a few terms exactly where the cosine series needs many (small τ).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from numba import njit
from numpy.typing import ArrayLike
from scipy.interpolate import PchipInterpolator
from scipy.linalg import solve_banded
from scipy.special import erfc, ndtr

from ..errors import InputError
from . import index_table, sucrose

#: Most cosine terms the series will sum; beyond this (τ tiny: a nearly sharp step) the exact
#: image-sum form is used instead, which needs only a few images there (no Gibbs ringing either).
MAX_COSINE_TERMS = 20_000
_CHUNK = 2_000_000  # elements per (points × terms) block, to bound memory

_SQRT_2PI = math.sqrt(2.0 * math.pi)


# ------------------------------------------------------------------------------------------------
# validation helpers
def _finite(name: str, x: float) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {x!r}.") from None
    if not math.isfinite(v):
        raise InputError(f"{name}: must be finite, got {v}.")
    return v


def _check_geometry(H: float, h0: float, sigma0: float, D: float | None, prefix: str = "") -> tuple:
    H = _finite(prefix + "H", H)
    h0 = _finite(prefix + "h0", h0)
    sigma0 = _finite(prefix + "sigma0", sigma0)
    if H <= 0:
        raise InputError(f"{prefix}H: liquid depth must be positive, got {H:g} m.")
    if not 0.0 <= h0 <= H:
        raise InputError(f"{prefix}h0: initial sugar-layer height must lie in [0, H] = [0, {H:g}] m, got {h0:g} m.")
    if sigma0 < 0:
        raise InputError(f"{prefix}sigma0: initial mixing width must be >= 0, got {sigma0:g} m.")
    if D is not None:
        D = _finite(prefix + "D", D)
        if D < 0:
            raise InputError(f"{prefix}D: diffusion coefficient must be >= 0, got {D:g} m^2/s.")
    return H, h0, sigma0, D


def _check_z(z: ArrayLike, H: float, name: str = "z") -> np.ndarray:
    a = np.asarray(z, dtype=float)
    slack = 1e-12 * H
    if a.size and (not np.all(np.isfinite(a)) or a.min() < -slack or a.max() > H + slack):
        raise InputError(f"{name}: heights must lie within the liquid, [0, H] = [0, {H:g}] m.")
    return np.clip(a, 0.0, H)


def _check_t(t: ArrayLike, name: str = "t") -> np.ndarray:
    a = np.asarray(t, dtype=float)
    if a.size and (not np.all(np.isfinite(a)) or a.min() < 0):
        raise InputError(f"{name}: elapsed diffusion time must be finite and >= 0 s.")
    return a


# ------------------------------------------------------------------------------------------------
# the exact smeared step, three representations
@njit(cache=True)
def _cosine_tail(K: int, dW: float, alpha: float) -> float:
    """Bound on the cosine-series tail beyond K terms (see :func:`_cosine_terms_needed`)."""
    return 2 * abs(dW) / (math.pi * (K + 1)) * 0.5 * math.sqrt(math.pi / alpha) * math.erfc(K * math.sqrt(alpha))


@njit(cache=True)
def _cosine_terms_needed(H: float, tau: float, dW: float, tol: float) -> int:
    """Smallest K whose cosine-series tail is <= tol everywhere (points and cell averages).

    |a_k| <= 2|Δ|/(kπ) and |cos| <= 1 (also for the cell average of cos), so
    tail(K) <= 2|Δ|/(π (K+1)) Σ_{k>K} exp(−α k²) <= 2|Δ|/(π (K+1)) · ½√(π/α) erfc(K √α),
    α = (π/H)² τ. (Numba: the fit's hot path calls it once per evaluation.)
    """
    if dW == 0.0:
        return 0
    alpha = (math.pi / H) ** 2 * tau
    hi = 1
    while _cosine_tail(hi, dW, alpha) > tol:
        hi *= 2
        if hi > 64 * MAX_COSINE_TERMS:
            return hi
    lo = hi // 2
    while hi - lo > 1:  # tail is decreasing in K
        mid = (lo + hi) // 2
        if _cosine_tail(mid, dW, alpha) <= tol:
            hi = mid
        else:
            lo = mid
    return hi


@njit(cache=True)
def _cosine_modes(K, H, h0, dW):
    """Wavenumbers q_k = kπ/H and step coefficients a_k = 2Δ sin(q_k h0)/(kπ), k = 1..K."""
    q = np.empty(K)
    a = np.empty(K)
    for j in range(K):
        k = j + 1.0
        q[j] = k * math.pi / H
        a[j] = 2.0 * dW * math.sin(q[j] * h0) / (k * math.pi)
    return q, a


@njit(cache=True, error_model="numpy")
def _cosine_sum_one_tau(x, tau, q, a, out):
    """:func:`_cosine_sum_points` for one τ at every point, the same operations in the same order
    (so the same bits) with the loops swapped: terms outside, points inside, so that the points'
    independent rotations overlap instead of forming one long chain of dependent multiplies
    (measured 2.2 times faster on 257 heights and 19 terms)."""
    n = x.size
    th = np.empty(n)
    c1 = np.empty(n)
    s1 = np.empty(n)
    c = np.empty(n)
    sn = np.empty(n)
    for i in range(n):
        th[i] = q[0] * x[i]
        c1[i], s1[i] = math.cos(th[i]), math.sin(th[i])
        c[i], sn[i] = c1[i], s1[i]
        out[i] = 0.0
    for k in range(q.size):
        dk = a[k] * math.exp(-q[k] * q[k] * tau)
        if k % 64 == 63:
            for i in range(n):
                c[i], sn[i] = math.cos((k + 1) * th[i]), math.sin((k + 1) * th[i])
        for i in range(n):
            out[i] += dk * c[i]
            ci = c[i]
            c[i] = ci * c1[i] - sn[i] * s1[i]
            sn[i] = sn[i] * c1[i] + ci * s1[i]


@njit(cache=True, error_model="numpy")
def _cosine_sum_points(x, tau, q, a, out):
    """Σ_k a_k e^{−q_k² τ_i} cos(q_k x_i) for every point i (q_k = kπ/H).

    cos(k θ) by the rotation e^{i(k+1)θ} = e^{ikθ} e^{iθ} (one complex multiply a term instead of
    a cosine; its round-off grows like k ε, so it is re-anchored with an exact cos/sin every 64
    terms); the damping row is recomputed only when τ changes from one point to the next (one
    photo: one τ for every height, summed by :func:`_cosine_sum_one_tau`)."""
    K = q.size
    if x.size > 1 and np.all(tau == tau[0]):
        _cosine_sum_one_tau(x, tau[0], q, a, out)
        return
    damp = np.empty(K)
    last = np.nan
    for i in range(x.size):
        if tau[i] != last:
            last = tau[i]
            for k in range(K):
                damp[k] = a[k] * math.exp(-q[k] * q[k] * last)
        th = q[0] * x[i]
        c1, s1 = math.cos(th), math.sin(th)
        acc = 0.0
        c, sn = c1, s1
        for k in range(K):
            if k % 64 == 63:
                c, sn = math.cos((k + 1) * th), math.sin((k + 1) * th)
            acc += damp[k] * c
            c, sn = c * c1 - sn * s1, sn * c1 + c * s1
        out[i] = acc


def _cosine_sum(x: np.ndarray, tau: np.ndarray, H: float, h0: float, dW: float, K: int,
                xb: np.ndarray | None = None) -> np.ndarray:
    """Σ_k a_k e^{−(kπ/H)² τ} c_k, with c_k = cos(kπx/H), or its average over [x, xb] if xb given."""
    out = np.zeros(x.shape)
    if K == 0:
        return out
    q, a = _cosine_modes(K, H, h0, dW)
    if xb is None:
        _cosine_sum_points(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(tau, dtype=float), q, a, out)
        return out
    rows = max(1, _CHUNK // K)
    for i in range(0, x.size, rows):
        sl = slice(i, i + rows)
        damp = np.exp(-np.outer(tau[sl], q * q))
        width = (xb[sl] - x[sl])[:, None]
        basis = (np.sin(np.outer(xb[sl], q)) - np.sin(np.outer(x[sl], q))) / (q * width)
        out[sl] = (damp * basis) @ a
    return out


def _image_range(s_max: float, H: float, tol: float) -> range:
    """Images m with any chance of contributing more than ~tol: |shift| <= H + reach."""
    reach = s_max * math.sqrt(2.0 * max(1.0, -math.log(max(tol, 1e-300)))) + 10.0 * s_max
    M = 1 + int(math.ceil(reach / (2.0 * H)))
    return range(-M, M + 1)


def _image_sum(x: np.ndarray, s: np.ndarray, H: float, h0: float, dW: float, tol: float,
               xb: np.ndarray | None = None) -> np.ndarray:
    """Δ Σ_m [Φ((x+h0−2mH)/s) − Φ((x−h0−2mH)/s)], or its average over [x, xb]."""
    out = np.zeros(x.shape)
    if dW == 0.0 or x.size == 0:
        return out

    def G(u: np.ndarray) -> np.ndarray:  # ∫ Φ(u/s) du
        v = u / s
        return u * ndtr(v) + s * np.exp(-0.5 * v * v) / _SQRT_2PI

    for m in _image_range(float(s.max()), H, tol):
        c1, c2 = -h0 + 2 * m * H, h0 + 2 * m * H
        if xb is None:
            out += ndtr((x - c1) / s) - ndtr((x - c2) / s)
        else:
            out += (G(xb - c1) - G(x - c1) - G(xb - c2) + G(x - c2)) / (xb - x)
    return dW * out


def _smeared_step(x: np.ndarray, tau: np.ndarray, H: float, h0: float, w_bottom: float, w_top: float,
                  tol: float, xb: np.ndarray | None = None) -> np.ndarray:
    """Exact no-flux solution at points x (or averaged over cells [x, xb]) for times τ (same shape)."""
    dW = w_bottom - w_top
    out = np.empty(x.shape)
    sharp = tau <= 0.0
    if np.any(sharp):  # τ = 0: the true step (value (w_b + w_t)/2 exactly at z = h0)
        if xb is None:
            xs = x[sharp]
            out[sharp] = np.where(xs < h0, w_bottom, np.where(xs > h0, w_top, 0.5 * (w_bottom + w_top)))
        else:
            frac = np.clip((h0 - x[sharp]) / (xb[sharp] - x[sharp]), 0.0, 1.0)
            out[sharp] = w_top + dW * frac
    smooth = ~sharp
    if np.any(smooth):
        ts = tau[smooth]
        xbs = None if xb is None else xb[smooth]
        K = _cosine_terms_needed(H, float(ts.min()), dW, tol)
        if K <= MAX_COSINE_TERMS:
            out[smooth] = w_top + dW * h0 / H + _cosine_sum(x[smooth], ts, H, h0, dW, K, xbs)
        else:
            out[smooth] = w_top + _image_sum(x[smooth], np.sqrt(2.0 * ts), H, h0, dW, tol, xbs)
    return out


def profile_series(z: ArrayLike, t: ArrayLike, *, H: float, h0: float, sigma0: float, D: float,
                   w_bottom: float, w_top: float, tol: float = 1e-12) -> np.ndarray:
    """Exact w(z, t) for constant D in a no-flux layer [0, H] (cosine series).

    Parameters
    ----------
    z : array_like
        Heights above the inner bottom, m, within [0, H].
    t : array_like
        Elapsed times, s (>= 0); broadcast against ``z``.
    H : float
        Liquid depth, m.
    h0 : float
        Initial height of the sugar layer, m, in [0, H].
    sigma0 : float
        Initial mixing width (Gaussian standard deviation), m, >= 0.
    D : float
        Diffusion coefficient, m²/s, >= 0.
    w_bottom, w_top : float
        Initial mass fractions below and above ``h0``.
    tol : float, optional
        Bound on the truncation error (absolute, in w).

    Returns
    -------
    numpy.ndarray
        w with the broadcast shape of ``z`` and ``t``.

    Notes
    -----
    Only τ = D t + σ0²/2 matters. The number of terms K is the smallest whose tail bound
    2|Δ|/(π(K+1)) · ½√(π/α) erfc(K√α), α = (π/H)² τ, is below ``tol`` (a realistic tank after one
    day needs ~20). If that exceeds ``MAX_COSINE_TERMS`` (τ so small that the step is nearly sharp)
    the identical image sum is evaluated instead. τ = 0 (σ0 = 0 at t = 0) returns the true step,
    with the value (w_bottom + w_top)/2 exactly at z = h0; no series is summed, so there is no Gibbs
    ringing.
    """
    H, h0, sigma0, D = _check_geometry(H, h0, sigma0, D)
    zz, tt = np.broadcast_arrays(_check_z(z, H), _check_t(t))
    tau = D * tt + 0.5 * sigma0**2
    shape = zz.shape
    out = _smeared_step(zz.ravel().astype(float), np.ascontiguousarray(tau.ravel(), dtype=float), H, h0,
                        float(w_bottom), float(w_top), tol)
    return out.reshape(shape)


@njit(cache=True, error_model="numpy")
def _series_points(x, tau, H, h0, dW, w_top, tol, out):
    """The cosine series of :func:`_smeared_step` at heights x for one τ > 0, in one call.

    The same terms, coefficients and sums as the general path (so the same bits). Returns the
    number of terms, or -1 (out untouched) where more than ``MAX_COSINE_TERMS`` are needed."""
    K = _cosine_terms_needed(H, tau, dW, tol)
    if K > MAX_COSINE_TERMS:
        return -1
    base = w_top + dW * h0 / H
    if K == 0:
        for i in range(x.size):
            out[i] = base + 0.0
        return 0
    q, a = _cosine_modes(K, H, h0, dW)
    _cosine_sum_one_tau(x, tau, q, a, out)
    for i in range(x.size):
        out[i] = base + out[i]
    return K


class SeriesIndexProfile:
    """n(z) = ``table.refractive_index(profile_series(z, t, ...))`` on fixed heights, for many
    parameter sets (the fit evaluates it once per likelihood evaluation).

    The heights, H and w_top are checked once here; a call checks only its five scalars (one
    comparison each when they are valid) and sums the series and the PCHIP in two Numba calls.
    The result equals :func:`index_profile` of the 'series' model to the last bit, and a bad
    parameter raises the same InputError. The nearly sharp step (more than ``MAX_COSINE_TERMS``
    terms) and τ = 0 take the general path.

    Parameters
    ----------
    z : array_like
        Heights within [0, H], m.
    H : float
        Liquid depth, m.
    w_top : float
        Initial mass fraction above ``h0``.
    tol : float
        As in :func:`profile_series`.
    table : IndexTable, optional
        n(w) (:func:`pipeline.physics.index_table.from_medium`); default the built-in sucrose table.
    """

    def __init__(self, z: ArrayLike, H: float, w_top: float, tol: float = 1e-12,
                 table: index_table.IndexTable | None = None):
        self.table = table if table is not None else index_table.builtin()
        self.H = _check_geometry(H, 0.0, 0.0, None)[0]
        self.z = np.ascontiguousarray(_check_z(z, self.H), dtype=float).ravel()
        self.w_top = index_table.check_covers(self.table, "medium.w_top", _finite("medium.w_top", w_top))
        self._w_lo, self._w_hi = self.table.w_min, self.table.w_max
        self.tol = float(tol)

    def _check(self, D: float, sigma0: float, h0: float, w_bottom: float, time: float) -> None:
        # the messages of concentration(), raised in its order
        index_table.check_covers(self.table, "medium.w_bottom", _finite("medium.w_bottom", w_bottom))
        for key, x in (("h0", h0), ("sigma0", sigma0), ("D", D), ("time", time)):
            _finite(f"medium.{key}", x)
        if time < 0:
            raise InputError(f"medium.time: elapsed diffusion time must be >= 0, got {time:g} s.")
        _check_geometry(self.H, h0, sigma0, D, prefix="medium.")

    def __call__(self, D: float, sigma0: float, h0: float, w_bottom: float, time: float) -> np.ndarray:
        """n at the heights for these parameters (m^2/s, m, m, mass fraction, s)."""
        # NaN fails every comparison, so it takes the checking branch too
        if not (D >= 0.0 and sigma0 >= 0.0 and 0.0 <= h0 <= self.H and time >= 0.0
                and self._w_lo <= w_bottom <= self._w_hi and D * time < math.inf
                and sigma0 < math.inf):
            self._check(D, sigma0, h0, w_bottom, time)
        tau = D * time + 0.5 * sigma0**2
        w = np.empty(self.z.size)
        if not (tau > 0.0 and _series_points(self.z, tau, self.H, h0, w_bottom - self.w_top, self.w_top,
                                             self.tol, w) >= 0):
            w = profile_series(self.z, time, H=self.H, h0=h0, sigma0=sigma0, D=D, w_bottom=w_bottom,
                               w_top=self.w_top, tol=self.tol)
        return self.table.refractive_index_into(w, np.empty(self.z.size))


def profile_erf(z: ArrayLike, t: ArrayLike, *, h0: float, sigma0: float, D: float, w_bottom: float,
                w_top: float) -> np.ndarray:
    """Infinite-domain approximation: w_top + (w_bottom − w_top)/2 · erfc((z − h0)/√(2σ0² + 4Dt)).

    Exact for an unbounded liquid; in a tank its error is the missing image terms,
    ≈ |Δ|/2 [erfc((z + h0)/L) + erfc((2H − h0 − z)/L)], L = √(2σ0² + 4Dt).

    Parameters
    ----------
    z, t : array_like
        Heights (m) and times (s >= 0), broadcast together.
    h0, sigma0, D, w_bottom, w_top : float
        As in :func:`profile_series`.

    Returns
    -------
    numpy.ndarray
        w with the broadcast shape of ``z`` and ``t``. L = 0 gives the sharp step ((w_b + w_t)/2 at h0).
    """
    h0 = _finite("h0", h0)
    sigma0 = _finite("sigma0", sigma0)
    D = _finite("D", D)
    if sigma0 < 0 or D < 0:
        raise InputError("sigma0, D: initial mixing width and diffusion coefficient must be >= 0.")
    zz, tt = np.broadcast_arrays(np.asarray(z, dtype=float), _check_t(t))
    L = np.sqrt(2.0 * sigma0**2 + 4.0 * D * tt)
    x = zz - h0
    with np.errstate(divide="ignore", invalid="ignore"):
        arg = np.where(L > 0, x / np.where(L > 0, L, 1.0), np.sign(x) * np.inf)
    return w_top + 0.5 * (w_bottom - w_top) * erfc(arg)


# ------------------------------------------------------------------------------------------------
# numerical Fick solution
def _faces(z_nodes_or_nz: int | ArrayLike, H: float) -> np.ndarray:
    if np.isscalar(z_nodes_or_nz) and float(z_nodes_or_nz) == int(z_nodes_or_nz):
        nz = int(z_nodes_or_nz)
        if nz < 3:
            raise InputError(f"nz: need at least 3 finite-volume cells, got {nz}.")
        return np.linspace(0.0, H, nz + 1)
    f = np.asarray(z_nodes_or_nz, dtype=float)
    if (f.ndim != 1 or f.size < 4 or not np.all(np.isfinite(f)) or not np.all(np.diff(f) > 0)
            or abs(f[0]) > 1e-12 * H or abs(f[-1] - H) > 1e-12 * H):
        raise InputError("z_nodes: cell faces must be a strictly increasing 1-D array from 0 to H (>= 4 faces).")
    f = f.copy()
    f[0], f[-1] = 0.0, H
    return f


def solve_fick(z_nodes_or_nz: int | ArrayLike, t: ArrayLike, *, H: float, h0: float, sigma0: float,
               D_of_w: Callable[[np.ndarray], np.ndarray], w_bottom: float, w_top: float,
               dt: float | None = None, steps_per_day: int = 96, rannacher_steps: int = 2,
               picard_tol: float = 1e-12, picard_max: int = 20,
               info: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Numerical solution of ∂w/∂t = ∂/∂z (D(w) ∂w/∂z) on [0, H] with no-flux walls.

    Conservative cell-centred finite volumes; the flux through an interior face is
    D(w_face) (w_{i+1} − w_i)/(z_{i+1} − z_i) with w_face the mean of the two cells, and zero through
    the walls. Time stepping is Crank–Nicolson; for a nonlinear D the face diffusivities are taken
    at the half step, D((wⁿ + wⁿ⁺¹)/2), by Picard iteration to ``picard_tol`` (the first iterate,
    D(wⁿ), is the linearised scheme; a constant D converges after one solve). Every iterate solves
    one tridiagonal system (``scipy.linalg.solve_banded``). The first ``rannacher_steps`` steps are
    each replaced by two implicit-Euler half steps (Rannacher start), which damps the
    high-wavenumber content of a sharp initial step that Crank–Nicolson alone would leave ringing.

    Because the stiffness matrix is symmetric with zero row sums, Σ Δz_i w_i is conserved by every
    step to round-off, for any D(w).

    Parameters
    ----------
    z_nodes_or_nz : int or array_like
        Number of uniform cells, or the cell faces (strictly increasing, from 0 to H).
    t : array_like
        Output time(s), s: a scalar or a non-decreasing 1-D array, >= 0.
    H, h0, sigma0, w_bottom, w_top : float
        As in :func:`profile_series`.
    D_of_w : callable
        Vectorised D(w) in m²/s (arrays in, arrays out, >= 0).
    dt : float, optional
        Largest time step, s. Default: 86400 / ``steps_per_day``.
    steps_per_day : int, optional
        Sets the default ``dt`` (96 → 15 min).
    rannacher_steps : int, optional
        Number of initial steps done as implicit-Euler half-step pairs.
    picard_tol, picard_max : float, int
        Picard convergence tolerance (max-norm change in w) and iteration cap per step.
    info : dict, optional
        If given, filled with ``steps``, ``solves`` and ``max_picard`` (iterations in the worst step).

    Returns
    -------
    z : numpy.ndarray
        Cell centres, m, shape (nz,).
    w : numpy.ndarray
        Cell values (second-order approximations of cell averages), shape (nz,) for scalar ``t``,
        else (len(t), nz). The initial condition is the exact cell average of the smeared step.
    """
    H, h0, sigma0, _ = _check_geometry(H, h0, sigma0, None)
    faces = _faces(z_nodes_or_nz, H)
    t_arr = _check_t(t)
    scalar_t = t_arr.ndim == 0
    t_out = np.atleast_1d(t_arr).astype(float)
    if t_out.ndim != 1 or np.any(np.diff(t_out) < 0):
        raise InputError("t: output times must be a scalar or a non-decreasing 1-D array.")
    dt_max = 86400.0 / steps_per_day if dt is None else _finite("dt", dt)
    if dt_max <= 0:
        raise InputError(f"dt: time step must be positive, got {dt_max:g} s.")

    dz = np.diff(faces)
    zc = 0.5 * (faces[:-1] + faces[1:])
    hc = np.diff(zc)  # centre-to-centre distances across interior faces
    nz = zc.size
    w = _smeared_step(faces[:-1], np.full(nz, 0.5 * sigma0**2), H, h0, float(w_bottom), float(w_top),
                      1e-14, xb=faces[1:])

    def face_conductance(wc: np.ndarray) -> np.ndarray:
        d = np.asarray(D_of_w(0.5 * (wc[:-1] + wc[1:])), dtype=float)
        if d.shape != hc.shape:
            d = np.broadcast_to(d, hc.shape).astype(float)
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise InputError("D_of_w: diffusion coefficients must be finite and >= 0.")
        return d / hc

    def apply_K(g: np.ndarray, v: np.ndarray) -> np.ndarray:
        flux = g * np.diff(v)  # flux into cell i from i+1 (positive when v_{i+1} > v_i)
        out = np.zeros_like(v)
        out[:-1] += flux
        out[1:] -= flux
        return out

    def step(wn: np.ndarray, h: float, theta: float, stats: dict, guess: np.ndarray | None = None) -> np.ndarray:
        guess = wn if guess is None else guess
        g_prev = None
        for it in range(1, picard_max + 1):
            g = face_conductance(0.5 * (wn + guess) if theta < 1 else guess)
            if g_prev is not None and np.array_equal(g, g_prev):
                break  # D did not change: the previous solve is already the answer
            ab = np.zeros((3, nz))
            ab[0, 1:] = -theta * h * g
            ab[2, :-1] = -theta * h * g
            diag = dz.copy()
            diag[:-1] += theta * h * g
            diag[1:] += theta * h * g
            ab[1] = diag
            rhs = dz * wn + (1.0 - theta) * h * apply_K(g, wn)
            new = solve_banded((1, 1), ab, rhs, overwrite_ab=True, overwrite_b=True, check_finite=False)
            stats["solves"] += 1
            change = float(np.max(np.abs(new - guess)))
            guess, g_prev = new, g
            stats["max_picard"] = max(stats["max_picard"], it)
            if change <= picard_tol:
                break
        return guess

    stats = {"steps": 0, "solves": 0, "max_picard": 0}
    results = np.empty((t_out.size, nz))
    t_now = 0.0
    n_done = 0
    w_prev, h_prev = None, None
    for j, t_target in enumerate(t_out):
        span = t_target - t_now
        if span > 0:
            n = max(1, int(math.ceil(span / dt_max * (1 - 1e-12))))
            h = span / n
            for _ in range(n):
                if n_done < rannacher_steps:
                    w_new = step(step(w, 0.5 * h, 1.0, stats), 0.5 * h, 1.0, stats)
                else:
                    # Picard starts from the linear extrapolation of the last two steps; the guess
                    # only sets D, so it changes the iteration count, never conservation
                    guess = None if w_prev is None else w + (h / h_prev) * (w - w_prev)
                    w_new = step(w, h, 0.5, stats, guess)
                w_prev, h_prev, w = w, h, w_new
                n_done += 1
                stats["steps"] += 1
            t_now = t_target
        results[j] = w
    if info is not None:
        info.update(stats)
    return zc, (results[0] if scalar_t else results)


def cell_average_series(faces: ArrayLike, t: float, *, H: float, h0: float, sigma0: float, D: float,
                        w_bottom: float, w_top: float, tol: float = 1e-12) -> np.ndarray:
    """Exact cell averages of :func:`profile_series` over the cells between consecutive ``faces``.

    This is what a finite-volume solution approximates; used for the Fick initial condition and to
    compare :func:`solve_fick` with the exact solution.

    Parameters
    ----------
    faces : array_like
        Strictly increasing cell faces within [0, H].
    t : float
        Time, s.
    H, h0, sigma0, D, w_bottom, w_top, tol
        As in :func:`profile_series`.

    Returns
    -------
    numpy.ndarray
        Shape (len(faces) − 1,).
    """
    H, h0, sigma0, D = _check_geometry(H, h0, sigma0, D)
    f = _check_z(faces, H, "faces")
    tau = np.full(f.size - 1, D * float(_check_t(t)) + 0.5 * sigma0**2)
    return _smeared_step(f[:-1], tau, H, h0, float(w_bottom), float(w_top), tol, xb=f[1:])


# ------------------------------------------------------------------------------------------------
# config dispatch
_CONCENTRATION_MODELS = ("series", "erf", "fick")
#: Cells and time step that :func:`concentration` uses for ``model: fick``; with these the constant-D
#: solution matches the exact series to < 1e-5 in w for the realistic tank of the tests.
FICK_CELLS = 800
FICK_STEPS_PER_DAY = 96


def _medium_params(medium: dict) -> dict:
    if not isinstance(medium, dict):
        raise InputError("medium: expected a mapping of medium settings.")
    from ..config import schema  # local import: config imports heavy YAML machinery

    props = schema()["properties"]["medium"]["properties"]
    p = {"table": index_table.from_medium(medium)}
    for key in ("model", "w_bottom", "w_top", "h0", "sigma0", "D", "D_model", "time"):
        if key in medium:
            p[key] = medium[key]
        elif "default" in props.get(key, {}):
            p[key] = props[key]["default"]
        else:
            raise InputError(f"medium.{key}: required for a sucrose concentration model.")
    if p["model"] not in _CONCENTRATION_MODELS:
        raise InputError(
            f"medium.model: '{p['model']}' is not a sucrose concentration model; "
            f"expected one of {', '.join(_CONCENTRATION_MODELS)}."
        )
    if p["D_model"] not in ("constant", "stokes_einstein"):
        raise InputError(f"medium.D_model: expected 'constant' or 'stokes_einstein', got {p['D_model']!r}.")
    for key in ("w_bottom", "w_top"):  # the mass fractions the profile reaches: the table must cover them
        p[key] = index_table.check_covers(p["table"], f"medium.{key}", _finite(f"medium.{key}", p[key]))
    for key in ("h0", "sigma0", "D", "time"):
        p[key] = _finite(f"medium.{key}", p[key])
    if p["time"] < 0:
        raise InputError(f"medium.time: elapsed diffusion time must be >= 0, got {p['time']:g} s.")
    return p


def concentration(z: ArrayLike, medium: dict, H: float) -> np.ndarray:
    """Sucrose mass fraction w(z) at ``medium['time']`` for the config's ``medium`` section.

    Parameters
    ----------
    z : array_like
        Heights above the inner bottom, m, within [0, H].
    medium : dict
        Keys (configs/schema.json ``medium``; missing keys take the schema defaults): ``model`` in
        {"series", "erf", "fick"}, ``w_bottom``, ``w_top``, ``h0``, ``sigma0``, ``D``, ``D_model`` in
        {"constant", "stokes_einstein"} (used by "fick" only; "series" and "erf" always use ``D``),
        ``time``.
    H : float
        Liquid depth, m.

    Returns
    -------
    numpy.ndarray
        w, same shape as ``z``.

    Notes
    -----
    "fick" solves on ``FICK_CELLS`` uniform cells with ``FICK_STEPS_PER_DAY`` steps per day and
    carries the cell values to ``z`` with a monotone PCHIP through the cell centres and their mirror
    images in both walls (zero slope there, like the solution; no overshoot even for a sharp step,
    so w stays within the cell values' range; its error is far below the solver's). Stokes–Einstein
    D(w) is evaluated at w clipped to [0, 0.85], which only matters for round-off undershoot.
    """
    p = _medium_params(medium)
    H, h0, sigma0, D = _check_geometry(H, p["h0"], p["sigma0"], p["D"], prefix="medium.")
    zz = _check_z(z, H)
    common = dict(h0=h0, sigma0=sigma0, w_bottom=p["w_bottom"], w_top=p["w_top"])
    if p["model"] == "series":
        return profile_series(zz, p["time"], H=H, D=D, **common)
    if p["model"] == "erf":
        return profile_erf(zz, p["time"], D=D, **common)
    if p["D_model"] == "constant":
        def D_of_w(w: np.ndarray) -> np.ndarray:
            return np.full(np.shape(w), D)
    else:
        def D_of_w(w: np.ndarray) -> np.ndarray:
            return sucrose.diffusion_coefficient_stokes_einstein(np.clip(w, sucrose.W_MIN, sucrose.W_MAX))
    zc, wc = solve_fick(FICK_CELLS, p["time"], H=H, D_of_w=D_of_w, steps_per_day=FICK_STEPS_PER_DAY, **common)
    zs = np.concatenate([-zc[1::-1], zc, 2 * H - zc[:-3:-1]])
    ws = np.concatenate([wc[1::-1], wc, wc[:-3:-1]])
    return PchipInterpolator(zs, ws)(zz)


def index_profile(z: ArrayLike, medium: dict, H: float) -> np.ndarray:
    """Refractive index n(z) = table.refractive_index(concentration(z, medium, H)), the table
    being ``medium['index_table']`` or the built-in sucrose one (:mod:`pipeline.physics.index_table`).

    Parameters
    ----------
    z : array_like
        Heights above the inner bottom, m, within [0, H].
    medium : dict
        The config's ``medium`` section (see :func:`concentration`).
    H : float
        Liquid depth, m.

    Returns
    -------
    numpy.ndarray
        n at the table's temperature and wavelength, same shape as ``z``.
    """
    return index_table.from_medium(medium).refractive_index(concentration(z, medium, H))
