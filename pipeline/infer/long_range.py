"""A slow, long-range component of the residuals, marginalised in the likelihood (issue 17).

The AR(1) noise model of :mod:`pipeline.infer.likelihood` has one correlation length, a few px:
the extraction's noise smoothed along the beam. The residuals of real and rendered photos also
carry errors that vary over tens to hundreds of px (pixel locking in slow waves, a widening beam's
image off its central ray, the renderer's sub-ray sampling), which the short AR(1) cannot describe
and the posterior would count as independent evidence (``rrte report``'s residual correlation,
:mod:`pipeline.infer.residuals`: ``kappa`` 1.67 +- 0.19 on lab_series). This module adds them to
the noise model as a random smooth curve along the arc length:

    r = e + B a,   e ~ AR(1) (lambda, v_i),   a ~ N(0, tau^2 I),

with ``B`` the cubic B-spline basis of knot spacing ``knot_px`` on the observed arc length
(:func:`basis`) and ``tau`` (``long_sd_px``) its amplitude, estimated with the other noise settings
by maximum likelihood. ``a`` is integrated out (Woodbury):

    log N(r; 0, S + tau^2 B B^T) = log N(r; 0, S) + c^T M^-1 c / 2 - log det(tau^2 M) / 2,
    c = (W B)^T (W r),  M = I / tau^2 + (W B)^T (W B),

where ``W`` is the AR(1) whitening (``S^-1 = W^T W``, the innovations map), so that the cost stays
O(N m) for ``m`` basis functions. With ``tau = 0`` it is the AR(1) likelihood. The component
widens the posterior only as much as the residuals' slow structure asks for: where the data have
none the estimate of ``tau`` goes to its floor.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.interpolate import BSpline

#: default knot spacing of the slow component (px): shorter than the 64 px blocks on which the
#: residual-correlation diagnostic detects the correlation, longer than the AR(1) length (2-4 px)
KNOT_PX = 32.0
#: floor of the estimated amplitude (px): "no slow component" in log coordinates
TAU_FLOOR_PX = 1e-4


def basis(s: np.ndarray, knot_px: float = KNOT_PX) -> np.ndarray:
    """Cubic B-spline design matrix (N, m) on arc length ``s`` with knots every ``knot_px``.

    The knots span ``[min s, max s]`` evenly (at least one interval); the end knots are repeated
    so that the basis sums to 1 everywhere on the range.
    """
    s = np.asarray(s, float)
    if not knot_px > 0:
        raise ValueError(f"knot_px = {knot_px} must be > 0.")
    lo, hi = float(s.min()), float(s.max())
    n_int = max(1, int(math.ceil((hi - lo) / knot_px)))
    inner = np.linspace(lo, hi, n_int + 1)
    t = np.r_[[lo] * 3, inner, [hi] * 3]
    return BSpline.design_matrix(np.clip(s, lo, hi), t, 3).toarray()


def ar1_phi(s: np.ndarray, corr_length: float) -> np.ndarray:
    """The AR(1) transition coefficients ``phi_i`` (``phi_0 = 0``), as the likelihood's kernel has them
    (coincident points nearly, not exactly, perfectly correlated)."""
    s = np.asarray(s, float)
    phi = np.zeros(len(s))
    if corr_length > 0 and len(s) > 1:
        ds = np.maximum(np.diff(s), 1e-9 * corr_length)
        phi[1:] = np.exp(-ds / corr_length)
    return phi


def whiten(x: np.ndarray, v: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The AR(1) innovations map ``W x`` of a vector (N,)."""
    e = np.asarray(x, float) / np.sqrt(np.asarray(v, float))
    out = np.empty_like(e)
    out[0] = e[0]
    out[1:] = (e[1:] - phi[1:] * e[:-1]) / np.sqrt(1.0 - phi[1:] * phi[1:])
    return out


@njit(cache=True)
def _projections(r, v, phi, B):
    """``c = (W B)^T (W r)`` and ``G = (W B)^T (W B)``, using that a whitened B-spline row has at
    most 5 non-zeros (explicit loops: a BLAS product of these thin matrices spends its time in
    thread synchronisation on a loaded machine, 7x the whole estimate's time at load 14)."""
    n, m = B.shape
    c = np.zeros(m)
    G = np.zeros((m, m))
    row = np.empty(m)
    idx = np.empty(m, np.int64)
    for i in range(n):
        sd = math.sqrt(v[i])
        if i == 0:
            wr = r[0] / sd
        else:
            sdp = math.sqrt(v[i - 1])
            q = math.sqrt(1.0 - phi[i] * phi[i])
            wr = (r[i] / sd - phi[i] * r[i - 1] / sdp) / q
        k = 0
        for j in range(m):
            if i == 0:
                x = B[0, j] / sd
            else:
                x = (B[i, j] / sd - phi[i] * B[i - 1, j] / sdp) / q
            if x != 0.0:
                row[k] = x
                idx[k] = j
                k += 1
        for a in range(k):
            c[idx[a]] += row[a] * wr
            for b in range(k):
                G[idx[a], idx[b]] += row[a] * row[b]
    return c, G


def loglike_correction(r: np.ndarray, v: np.ndarray, phi: np.ndarray, B: np.ndarray, tau: float) -> float:
    """What the slow component adds to the AR(1) log-likelihood of ``r`` (module docstring); 0 for ``tau <= 0``."""
    if not tau > 0:
        return 0.0
    c, G = _projections(np.ascontiguousarray(r, dtype=float), np.ascontiguousarray(v, dtype=float),
                        np.ascontiguousarray(phi, dtype=float), np.ascontiguousarray(B, dtype=float))
    M = G + np.eye(B.shape[1]) / (tau * tau)
    try:
        L = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return -math.inf
    z = np.linalg.solve(L, c)
    logdet = 2.0 * float(np.sum(np.log(np.diag(L)))) + 2.0 * B.shape[1] * math.log(tau)
    return 0.5 * float(z @ z) - 0.5 * logdet


def full_whiten(r: np.ndarray, v: np.ndarray, s: np.ndarray, corr_length: float, B: np.ndarray | None,
                tau: float) -> np.ndarray:
    """``L^-1 r`` for the full covariance ``S + tau^2 B B^T = L L^T`` (dense Cholesky, O(N^3)):
    independent N(0, 1) if the noise model with its slow component is right (for diagnostics)."""
    s = np.asarray(s, float)
    sd = np.sqrt(np.asarray(v, float))
    if corr_length > 0:
        R = np.exp(-np.abs(s[:, None] - s[None, :]) / corr_length)
    else:
        R = np.eye(len(s))
    C = R * sd[:, None] * sd[None, :]
    if B is not None and tau > 0:
        C = C + tau * tau * (B @ B.T)
    C[np.diag_indices_from(C)] *= 1.0 + 1e-12
    L = np.linalg.cholesky(C)
    return np.linalg.solve(L, np.asarray(r, float))
