"""Likelihood of observed beam centerlines given a predicted curve (issue 5).

Residuals
---------
Each observed point's residual is its signed perpendicular distance to the predicted polyline
(positive to the left of the direction of travel). A bouncing or reflected beam is multi-valued
in x and its branches may cross, so the nearest segment of the *whole* polyline can belong to the
wrong branch. The observed points come in beam order with an arc length ``s``; the kernel tracks
them along the predicted curve: point ``i`` may only match the part of the predicted polyline
whose arc length lies in the window

    [T_{i-1} - back,  T_{i-1} + factor * (s_i - s_{i-1}) + fwd]

around ``T_{i-1}``, the furthest predicted arc length matched by the points before ``i`` (the first
point searches ``[0, first_window * total length]``, i.e. near the laser entry). Branches that
cross are separated along the curve by far more than the window, so a point at a crossing keeps
to its own branch; a noisy point that matches a branch running close beside its own (a reflection
folding back over the incoming beam) does not drag the window back with it, because the window
follows the furthest match. And because the window follows the matches instead of a global map
``s -> S``, the arc-length inflation of a noisy observed polyline (a few % per pixel of jitter) and
gaps in the observation do not accumulate into a drift. ``factor > 1`` allows for gaps whose
chord is shorter than the arc they skip. Past the ends of the predicted polyline the end segments continue as
straight lines, so that a residual stays continuous as the predicted end moves.

Noise models
------------
Total variance of point ``i``: ``v_i = (k sigma_i)^2 + s_extra^2``, with ``sigma_i`` the extraction's
standard error projected on the predicted normal, ``k`` a scale on those errors (``sigma_scale``)
and ``s_extra`` a fitted scatter (parameter ``s_extra_px``, 0 if absent). Neighbouring points are
correlated (the extraction smooths along the beam); ``correlation`` selects how that is handled:

``'ar1'`` (default)  exact Gaussian likelihood of a stationary Ornstein-Uhlenbeck (continuous AR(1))
                     process sampled at the observed arc lengths: ``Corr(r_i, r_j) =
                     exp(-|s_i - s_j| / lambda)``, evaluated in O(N) by its Markov factorisation.
                     With ``noise='student_t'`` the innovations are Student-t (robust to outliers).
``'thin'``           keep every k-th residual, k = ceil of the integrated correlation length
                     ``(1 + rho) / (1 - rho)`` in points, and treat them as independent.
``'none'``           independent points (overconfident when neighbours are correlated).

``lambda`` (``corr_length_px``) and ``k`` (``sigma_scale``) are fitted parameters if the
:class:`~pipeline.infer.priors.ParameterSet` contains them; otherwise they are fixed, or estimated by
maximum likelihood from the residuals at a point estimate and then held fixed
(:meth:`Likelihood.estimate_noise`; :func:`pipeline.infer.fit.fit_with_correlation` alternates it with
the fit until both settle, damping an oscillation and averaging what does not settle). The
estimate maximises the same likelihood the fit uses, jointly in
``lambda`` and ``k``, because the two trade off: on a clean render the residuals are the
extraction's systematic errors (pixel locking, a few hundredths of a pixel in waves of 10-20 px,
and slower drifts), both larger and longer-ranged than the standard errors and the lag-1
autocorrelation suggest. On the test chain's clean render (tests/test_chain.py) the lag-1
estimate (5.2 px, ``k = 1``) gave a 95 % interval of D that missed the truth by 2.8 sd; the joint
estimate (11.7 px, ``k = 1.62``) puts it 1.6 sd away. On photo-like images, whose residuals are
the camera noise smoothed by the extraction, both agree (1.9 and 2.1 px; ``k`` 1.04, and
0.99-1.20 on the committed photo series). ``rrte bench infer`` checks the coverage of this
plug-in under ``plugin``. The coverage test (tests/test_sample.py) and ``bench_infer`` compare the
options on AR(1)-correlated synthetic data; ``'ar1'`` is the default because its intervals are
the honest ones there.

Errors slower than ``lambda`` (tens to hundreds of px) can be added as a random B-spline curve
along the arc length whose amplitude ``long_sd_px`` is marginalised exactly
(:mod:`pipeline.infer.long_range`; Gaussian noise only); ``long_sd_px: null`` estimates it with
``lambda`` and ``k``. It is off by default: on lab_series the estimate is 0.0001-0.02 px against
~0.07 px of AR(1) noise (docs/reliability.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
from numba import njit
from scipy import special

from ..errors import InputError
from . import long_range

ForwardModel = Callable[[Mapping[str, float], int], np.ndarray]

NOISE = ("gaussian", "student_t")
CORRELATION = ("ar1", "thin", "none")


@dataclass
class CenterlineData:
    """One observed centerline in beam order.

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        Pixel coordinates.
    sigma : ndarray, shape (N,) or (N, 2)
        Per-point standard errors (isotropic, or separate x and y), px.
    s : ndarray, shape (N,)
        Arc length from the laser entry (non-decreasing), px.
    name : str
        Source, for messages.
    offset_factor : ndarray, shape (N, K), optional
        A low-rank term ``U U^T`` (px^2) added to the points' noise covariance: the image-offset
        correction's own uncertainty (:mod:`pipeline.infer.offset_uncertainty`); None: none.
    """

    points: np.ndarray
    sigma: np.ndarray
    s: np.ndarray
    name: str = "<data>"
    offset_factor: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=float)
        n = len(self.points)
        sig = np.asarray(self.sigma, float)
        if sig.ndim == 1:
            sig = np.column_stack((sig, sig))
        self.sigma = np.ascontiguousarray(sig)
        self.s = np.ascontiguousarray(self.s, dtype=float)
        if self.points.shape != (n, 2) or self.sigma.shape != (n, 2) or self.s.shape != (n,):
            raise InputError(f"{self.name}: points, standard errors and arc length must have one row per point.")
        if n < 3:
            raise InputError(f"{self.name}: a centerline needs at least 3 points, got {n}.")
        if not (np.all(np.isfinite(self.points)) and np.all(np.isfinite(self.sigma)) and np.all(np.isfinite(self.s))):
            raise InputError(f"{self.name}: centerline contains non-finite values.")
        if np.any(self.sigma <= 0):
            raise InputError(f"{self.name}: standard errors must be > 0.")
        if np.any(np.diff(self.s) < 0):
            i = int(np.argmax(np.diff(self.s) < 0)) + 1
            raise InputError(f"{self.name}: arc length decreases at point {i}; points must be in beam order.")
        if self.offset_factor is not None:
            U = np.ascontiguousarray(self.offset_factor, dtype=float)
            if U.ndim != 2 or U.shape[0] != n or not np.all(np.isfinite(U)):
                raise InputError(f"{self.name}: the image-offset uncertainty term must be finite, one row per point.")
            self.offset_factor = U

    def __len__(self) -> int:
        return len(self.s)


# ----------------------------------------------------------------------------- kernels
@njit(cache=True)
def track_residuals(points, s_obs, sigma_xy, poly, back, factor, fwd, first_window):
    """Signed perpendicular residuals of ordered points to a polyline, tracked along its arc length.

    Parameters
    ----------
    points : (N, 2) float64
    s_obs : (N,) float64, observed arc length, non-decreasing
    sigma_xy : (N, 2) float64, standard errors in x and y
    poly : (M, 2) float64, predicted polyline in beam order
    back, factor, fwd : float, the tracking window (module docstring), px
    first_window : float, the first point searches arc length [0, first_window], px

    Returns
    -------
    r : (N,) signed distance (left of travel positive)
    sig : (N,) standard error projected on the matched segment's normal
    pos : (N,) predicted arc length of each match
    """
    n = points.shape[0]
    m = poly.shape[0]
    r = np.empty(n)
    sig = np.empty(n)
    pos = np.empty(n)
    S = np.empty(m)
    S[0] = 0.0
    for j in range(1, m):
        S[j] = S[j - 1] + math.hypot(poly[j, 0] - poly[j - 1, 0], poly[j, 1] - poly[j - 1, 1])
    top = -np.inf
    for i in range(n):
        if i == 0:
            lo = 0.0
            hi = first_window
        else:
            # around the furthest match so far, not the previous one: where a reflected branch runs
            # back within a few px of the incoming one, a noisy point may match the incoming branch,
            # and the window would then follow it back, never to reach the point's own branch again
            lo = top - back
            hi = top + factor * (s_obs[i] - s_obs[i - 1]) + fwd
        # segments [j, j+1] overlapping [lo, hi]
        j0 = np.searchsorted(S, lo, side="right") - 1
        if j0 < 0:
            j0 = 0
        j1 = np.searchsorted(S, hi, side="left")
        if j1 > m - 1:
            j1 = m - 1
        if j1 <= j0:
            j1 = min(j0 + 1, m - 1)
            j0 = max(j1 - 1, 0)
        px = points[i, 0]
        py = points[i, 1]
        best = np.inf
        bsign = 1.0
        bpos = 0.0
        bnx = 0.0
        bny = 1.0
        for j in range(j0, j1):
            ax = poly[j, 0]
            ay = poly[j, 1]
            dx = poly[j + 1, 0] - ax
            dy = poly[j + 1, 1] - ay
            ln = S[j + 1] - S[j]
            if ln <= 0.0:
                continue
            t = ((px - ax) * dx + (py - ay) * dy) / (ln * ln)
            # clamp to the segment and to the window; past the polyline's ends (when the window
            # reaches them) the end segments go on as straight lines: a point beyond an end is
            # measured across the extended line, because the distance to the end vertex flips sign
            # as the end sweeps past the point's normal, a jump of twice the overshoot
            tlo = -np.inf if (j == 0 and lo <= 0.0) else max(0.0, (lo - S[j]) / ln)
            thi = np.inf if (j == m - 2 and hi >= S[m - 1]) else min(1.0, (hi - S[j]) / ln)
            if thi < tlo:
                continue
            if t < tlo:
                t = tlo
            elif t > thi:
                t = thi
            qx = ax + t * dx - px
            qy = ay + t * dy - py
            d2 = qx * qx + qy * qy
            if d2 < best:
                best = d2
                cross = dx * (py - ay) - dy * (px - ax)
                bsign = 1.0 if cross >= 0.0 else -1.0
                bpos = S[j] + t * ln
                bnx = -dy / ln
                bny = dx / ln
        if best == np.inf:  # degenerate polyline: distance to its first vertex
            best = (px - poly[0, 0]) ** 2 + (py - poly[0, 1]) ** 2
            bpos = 0.0
        r[i] = bsign * math.sqrt(best)
        sig[i] = math.sqrt((bnx * sigma_xy[i, 0]) ** 2 + (bny * sigma_xy[i, 1]) ** 2)
        pos[i] = bpos
        top = max(top, bpos)
    return r, sig, pos


@njit(cache=True)
def _ou_phi(s, corr_length, i):
    if corr_length <= 0.0:
        return 0.0
    ds = s[i] - s[i - 1]
    if ds < 1e-9 * corr_length:
        ds = 1e-9 * corr_length  # coincident points: nearly, not exactly, perfectly correlated
    return math.exp(-ds / corr_length)


@njit(cache=True)
def ar1_gaussian_loglike(r, v, s, corr_length):
    """Exact log-likelihood of ``r ~ N(0, C)``, ``C_ij = sqrt(v_i v_j) exp(-|s_i - s_j| / corr_length)``.

    Markov factorisation of the Ornstein-Uhlenbeck process: with ``e_i = r_i / sqrt(v_i)`` and
    ``phi_i = exp(-(s_i - s_{i-1}) / corr_length)``, ``e_i | e_{i-1} ~ N(phi_i e_{i-1}, 1 - phi_i^2)``.
    ``corr_length <= 0`` gives independent points.
    """
    n = r.shape[0]
    ll = 0.0
    prev = 0.0
    for i in range(n):
        e = r[i] / math.sqrt(v[i])
        ll -= 0.5 * math.log(2.0 * math.pi * v[i])
        if i == 0:
            ll -= 0.5 * e * e
        else:
            phi = _ou_phi(s, corr_length, i)
            q = 1.0 - phi * phi
            u = e - phi * prev
            ll -= 0.5 * math.log(q) + 0.5 * u * u / q
        prev = e
    return ll


@njit(cache=True)
def ar1_student_loglike(r, v, s, corr_length, nu, log_norm):
    """Log-likelihood of an OU/AR(1) process with Student-t innovations of ``nu`` dof.

    ``u_i = (e_i - phi_i e_{i-1}) / sqrt(1 - phi_i^2) ~ t_nu`` (unit scale), ``e_i = r_i / sqrt(v_i)``;
    ``log_norm`` is ``log Gamma((nu+1)/2) - log Gamma(nu/2) - 0.5 log(nu pi)``. ``corr_length <= 0``
    gives independent Student-t points of scale ``sqrt(v_i)``.
    """
    n = r.shape[0]
    ll = 0.0
    prev = 0.0
    for i in range(n):
        e = r[i] / math.sqrt(v[i])
        if i == 0:
            q = 1.0
            u = e
        else:
            phi = _ou_phi(s, corr_length, i)
            q = 1.0 - phi * phi
            u = (e - phi * prev) / math.sqrt(q)
        ll += log_norm - 0.5 * (nu + 1.0) * math.log1p(u * u / nu) - 0.5 * math.log(v[i] * q)
        prev = e
    return ll


def student_log_norm(nu: float) -> float:
    """Log normalisation of the unit Student-t density."""
    return float(special.gammaln((nu + 1) / 2) - special.gammaln(nu / 2) - 0.5 * math.log(nu * math.pi))


def thinning_step(corr_length: float, spacing: float) -> int:
    """Points per independent residual: ceil of the integrated AR(1) time ``(1 + rho) / (1 - rho)``."""
    if corr_length <= 0 or spacing <= 0:
        return 1
    rho = math.exp(-spacing / corr_length)
    return max(1, math.ceil((1 + rho) / (1 - rho) - 1e-12))


def estimate_correlation_length(r: np.ndarray, v: np.ndarray, s: np.ndarray) -> float:
    """Correlation length (px) of residuals from their lag-1 autocorrelation.

    ``rho_1 = sum e_i e_{i+1} / sum e_i^2`` of the standardised, mean-removed residuals, converted
    with the median spacing: ``lambda = -median(ds) / ln(rho_1)``; 0 when ``rho_1 <= 0``.
    """
    e = np.asarray(r, float) / np.sqrt(v)
    e = e - e.mean()
    den = float(np.dot(e, e))
    if len(e) < 3 or den <= 0:
        return 0.0
    rho = float(np.dot(e[1:], e[:-1])) / den
    ds = float(np.median(np.diff(s)))
    if rho <= 0 or ds <= 0:
        return 0.0
    rho = min(rho, 1 - 1e-9)
    return -ds / math.log(rho)


# ----------------------------------------------------------------------------- likelihood
class Likelihood:
    """Log-likelihood of one or several centerlines for a forward model.

    Parameters
    ----------
    datasets : sequence of CenterlineData
        One per photo; photo ``i`` is compared with ``forward(theta, i)``.
    forward : callable
        ``forward(theta_dict, dataset_index) -> (M, 2)`` predicted polyline in pixels.
    noise : {'gaussian', 'student_t'}
    nu : float
        Student-t degrees of freedom.
    correlation : {'ar1', 'thin', 'none'}
        See the module docstring.
    corr_length_px : float or sequence of float, optional
        Fixed correlation length per dataset (px); estimated later if None and not a parameter.
    sigma_scale : float or sequence of float, optional
        Fixed scale ``k`` on each dataset's standard errors (1: as the extraction reports them);
        estimated later if None and not a parameter.
    window_back_px, window_factor, window_fwd_px, first_window : float
        The tracking window; ``first_window`` is a fraction of the predicted length.
    long_sd_px : float or sequence of float, optional
        Amplitude ``tau`` (px) of each dataset's slow residual component
        (:mod:`pipeline.infer.long_range`; 0: none); estimated later if None (Gaussian noise only).
    long_knot_px : float
        Knot spacing of that component's B-spline basis (px).
    """

    def __init__(self, datasets: Sequence[CenterlineData], forward: ForwardModel, *, noise: str = "gaussian",
                 nu: float = 4.0, correlation: str = "ar1", corr_length_px: float | Sequence[float] | None = None,
                 sigma_scale: float | Sequence[float] | None = 1.0, window_back_px: float = 20.0, window_factor: float = 1.5, window_fwd_px: float = 20.0,
                 first_window: float = 0.25, long_sd_px: float | Sequence[float] | None = 0.0,
                 long_knot_px: float = long_range.KNOT_PX):
        if noise not in NOISE:
            raise InputError(f"fit.likelihood.noise = {noise!r} must be one of {', '.join(NOISE)}.")
        if correlation not in CORRELATION:
            raise InputError(f"fit.likelihood.correlation = {correlation!r} must be one of {', '.join(CORRELATION)}.")
        if not nu > 0:
            raise InputError(f"fit.likelihood.nu = {nu} must be > 0.")
        self.datasets = list(datasets)
        if not self.datasets:
            raise InputError("fit: no centerline given.")
        self.forward = forward
        self.noise = noise
        self.nu = float(nu)
        self.correlation = correlation
        self.corr_length_px = self._per_dataset(corr_length_px, "corr_length_px")
        self.sigma_scale = self._per_dataset(sigma_scale, "sigma_scale")
        if self.sigma_scale is not None and not all(k > 0 for k in self.sigma_scale):
            raise InputError(f"fit.likelihood.sigma_scale = {sigma_scale} must be > 0.")
        self.window = (float(window_back_px), float(window_factor), float(window_fwd_px), float(first_window))
        self.long_sd_px = self._per_dataset(long_sd_px, "long_sd_px")
        if self.long_sd_px is not None and not all(t >= 0 for t in self.long_sd_px):
            raise InputError(f"fit.likelihood.long_sd_px = {long_sd_px} must be >= 0.")
        if noise != "gaussian" and self.long_sd_px is not None and any(t > 0 for t in self.long_sd_px):
            raise InputError("fit.likelihood.long_sd_px: the slow residual component needs noise: gaussian "
                             "(set long_sd_px: 0 with student_t).")
        if not long_knot_px > 0:
            raise InputError(f"fit.likelihood.long_knot_px = {long_knot_px} must be > 0.")
        self.long_knot_px = float(long_knot_px)
        self._basis: dict[int, np.ndarray] = {}
        self._phi: dict[int, tuple[float, int, np.ndarray]] = {}
        self._log_norm = student_log_norm(self.nu)
        self._spacing = [float(np.median(np.diff(d.s))) for d in self.datasets]

    def _per_dataset(self, value: float | Sequence[float] | None, name: str) -> list[float] | None:
        if value is None:
            return None
        if np.ndim(value) == 0:
            return [float(value)] * len(self.datasets)
        if len(value) != len(self.datasets):
            raise InputError(f"fit.likelihood.{name} has {len(value)} values for {len(self.datasets)} centerlines.")
        return [float(c) for c in value]

    def residuals(self, theta: Mapping[str, float], index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(r, sigma_perp, predicted arc length)`` of dataset ``index`` at ``theta``."""
        d = self.datasets[index]
        poly = np.ascontiguousarray(self.forward(theta, index), dtype=float)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 2 or not np.all(np.isfinite(poly)):
            nan = np.full(len(d), np.nan)
            return nan, nan, nan
        back, factor, fwd, first = self.window
        S_tot = float(np.sum(np.hypot(*np.diff(poly, axis=0).T)))
        return track_residuals(d.points, d.s, d.sigma, poly, back, factor, fwd, first * S_tot)

    def _corr(self, theta: Mapping[str, float], index: int) -> float:
        if self.correlation == "none":
            return 0.0
        if "corr_length_px" in theta:
            return float(theta["corr_length_px"])
        if self.corr_length_px is None:
            raise RuntimeError("correlation length not set: call estimate_correlation_length first "
                               "or make corr_length_px a parameter")
        return self.corr_length_px[index]

    def _scale(self, theta: Mapping[str, float], index: int) -> float:
        if "sigma_scale" in theta:
            return float(theta["sigma_scale"])
        if self.sigma_scale is None:
            raise RuntimeError("sigma_scale not set: call estimate_noise first or make sigma_scale a parameter")
        return self.sigma_scale[index]

    def _long(self, index: int) -> float:
        if self.noise != "gaussian":
            return 0.0
        if self.long_sd_px is None:
            raise RuntimeError("long_sd_px not set: call estimate_noise first")
        return self.long_sd_px[index]

    def long_basis(self, index: int) -> np.ndarray:
        """The slow component's basis on dataset ``index``'s observed arc length (cached)."""
        if index not in self._basis:
            self._basis[index] = long_range.basis(self.datasets[index].s, self.long_knot_px)
        return self._basis[index]

    def _noise_loglike(self, r: np.ndarray, v: np.ndarray, s: np.ndarray, lam: float, index: int,
                       thin: bool = True, tau: float | None = None) -> float:
        tau = self._long(index) if tau is None else tau
        # the slow component (amplitude tau) and the image-offset correction's uncertainty are both
        # low-rank terms of the covariance: one Woodbury correction with their columns side by side
        cols = [tau * self.long_basis(index)] if tau > 0 else []
        U = self.datasets[index].offset_factor
        if U is not None and self.noise == "gaussian":
            cols.append(U)
        B = None if not cols else (cols[0] if len(cols) == 1 else np.hstack(cols))
        if thin and self.correlation == "thin":
            k = thinning_step(lam, self._spacing[index])
            r, v, s = r[::k], v[::k], s[::k]
            B = None if B is None else B[::k]
            lam = 0.0
        if self.noise != "gaussian":
            return float(ar1_student_loglike(r, v, s, lam, self.nu, self._log_norm))
        ll = float(ar1_gaussian_loglike(r, v, s, lam))
        if B is None:
            return ll
        got = self._phi.get(index)
        if got is None or got[0] != lam or got[1] != len(s):
            got = self._phi[index] = (lam, len(s), long_range.ar1_phi(s, lam))
        return ll + long_range.loglike_correction(r, v, got[2], B, 1.0)

    def loglike_one(self, theta: Mapping[str, float], index: int) -> float:
        """Log-likelihood of dataset ``index``."""
        r, sig, _ = self.residuals(theta, index)
        if not np.all(np.isfinite(r)):
            return -math.inf
        s_extra = float(theta.get("s_extra_px", 0.0))
        k = self._scale(theta, index)
        v = (k * sig) ** 2 + s_extra * s_extra
        return self._noise_loglike(r, v, self.datasets[index].s, self._corr(theta, index), index)

    def __call__(self, theta: Mapping[str, float]) -> float:
        """Total log-likelihood: the sum over the datasets."""
        total = 0.0
        for i in range(len(self.datasets)):
            total += self.loglike_one(theta, i)
            if not math.isfinite(total):
                return -math.inf
        return total

    def noise_to_estimate(self, names: Sequence[str]) -> tuple[str, ...]:
        """Which of ``corr_length_px`` and ``sigma_scale`` are neither fixed nor in ``names`` (the free
        parameters), so that :meth:`estimate_noise` must supply them."""
        out = []
        if self.correlation != "none" and self.corr_length_px is None and "corr_length_px" not in names:
            out.append("corr_length_px")
        if self.sigma_scale is None and "sigma_scale" not in names:
            out.append("sigma_scale")
        if self.long_sd_px is None and self.noise == "gaussian" and "long_sd_px" not in names:
            out.append("long_sd_px")
        return tuple(out)

    def estimate_noise(self, theta: Mapping[str, float]) -> dict[str, list[float]]:
        """Estimate and store the noise settings not fixed or in ``theta``, by maximum likelihood at ``theta``.

        Each dataset's correlation length and error scale maximise this likelihood with the curve held
        at ``theta`` (jointly: module docstring), starting from the lag-1 estimate of the correlation
        length and ``k = 1``. A fixed or fitted one is held at its value.

        The slow component's amplitude ``long_sd_px`` (:mod:`pipeline.infer.long_range`), when not
        fixed, is estimated jointly with them (from 0.02 px; floor
        :data:`~pipeline.infer.long_range.TAU_FLOOR_PX`).

        Returns
        -------
        dict
            ``{'corr_length_px': [...], 'sigma_scale': [...], 'long_sd_px': [...]}``, one value per
            dataset (px, 1, px).
        """
        from scipy import optimize

        lam_known = self.correlation == "none" or "corr_length_px" in theta or self.corr_length_px is not None
        k_known = "sigma_scale" in theta or self.sigma_scale is not None
        tau_known = self.noise != "gaussian" or self.long_sd_px is not None
        s_extra = float(theta.get("s_extra_px", 0.0))
        lams, ks, taus = [], [], []
        for i, d in enumerate(self.datasets):
            lam = self._corr(theta, i) if lam_known else 0.0
            k = self._scale(theta, i) if k_known else 1.0
            tau = self._long(i) if tau_known else 0.02
            r, sig, _ = self.residuals(theta, i)
            if not np.all(np.isfinite(r)):
                lams.append(lam)
                ks.append(k)
                taus.append(tau if tau_known else 0.0)
                continue
            if not lam_known:
                lam = estimate_correlation_length(r, sig**2 + s_extra**2, d.s)
            # the correlation length lies between a hundredth of a point spacing (independent points)
            # and half the beam; the error scale within a factor 1000 either way
            # the slow component's amplitude from its floor to 10 px
            lo = np.array([math.log(0.01 * self._spacing[i]), math.log(1e-3), math.log(long_range.TAU_FLOOR_PX)])
            hi = np.array([math.log(0.5 * max(d.s[-1] - d.s[0], self._spacing[i])), math.log(1e3), math.log(10.0)])
            free = np.array([not lam_known, not k_known, not tau_known])
            if free.any():
                x0 = np.clip([math.log(max(lam, 1e-300)), math.log(k), math.log(max(tau, 1e-300))], lo, hi)

                def settings(x, lam=lam, k=k, tau=tau, x0=x0):
                    y = x0.copy()
                    y[free] = x
                    return ((math.exp(y[0]) if free[0] else lam), (math.exp(y[1]) if free[1] else k),
                            (math.exp(y[2]) if free[2] else tau))

                def nll(x, r=r, sig=sig, s=d.s, i=i):
                    lam_x, k_x, tau_x = settings(x)
                    # thinning's likelihood is a step function of lambda: estimate on the full AR(1) one
                    return -self._noise_loglike(r, (k_x * sig) ** 2 + s_extra * s_extra, s, lam_x, i, thin=False,
                                                tau=tau_x)

                best = optimize.minimize(nll, x0[free], method="Nelder-Mead", bounds=list(zip(lo[free], hi[free])),
                                         options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 3000})
                lam, k, tau = settings(best.x)
                if not tau_known and tau <= 1.01 * long_range.TAU_FLOOR_PX:
                    tau = long_range.TAU_FLOOR_PX  # at the floor: a fixed point, not a wandering one
            lams.append(lam)
            ks.append(k)
            taus.append(tau)
        if not lam_known:
            self.corr_length_px = lams
        if not k_known:
            self.sigma_scale = ks
        if not tau_known:
            self.long_sd_px = taus
        return {"corr_length_px": lams, "sigma_scale": ks, "long_sd_px": taus}

    def settings(self) -> dict:
        """JSON-ready description of the likelihood options."""
        back, factor, fwd, first = self.window
        return {"noise": self.noise, "nu": self.nu, "correlation": self.correlation,
                "corr_length_px": self.corr_length_px, "sigma_scale": self.sigma_scale,
                "long_sd_px": self.long_sd_px, "long_knot_px": self.long_knot_px, "window_back_px": back, "window_factor": factor,
                "window_fwd_px": fwd, "first_window": first,
                "n_points": [len(d) for d in self.datasets], "datasets": [d.name for d in self.datasets]}


class LogPosterior:
    """``log prior + log likelihood`` as a function of the free vector (internal coordinates).

    Picklable when its likelihood's forward model is, so it can be shipped to a process pool.
    """

    def __init__(self, params, likelihood: Likelihood):
        self.params = params
        self.likelihood = likelihood

    def __call__(self, theta: np.ndarray) -> float:
        lp = self.params.log_prior(theta)
        if not math.isfinite(lp):
            return -math.inf
        ll = self.likelihood(self.params.to_dict(theta))
        out = lp + ll
        return out if math.isfinite(out) else -math.inf
