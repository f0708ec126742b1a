"""How much correlation the likelihood's noise model leaves in the residuals (issue 17).

The likelihood (:mod:`pipeline.infer.likelihood`) models each photo's residuals as a stationary
AR(1) (Ornstein-Uhlenbeck) process along the arc length, of correlation length ``lambda`` and
variance ``v_i = (k sigma_i)^2 + s_extra^2``. If that model is right, its innovations

    u_i = (e_i - phi_i e_{i-1}) / sqrt(1 - phi_i^2),  e_i = r_i / sqrt(v_i),  phi_i = exp(-(s_i - s_{i-1}) / lambda)

are independent with unit variance (:func:`innovations`; ``sum -u_i^2/2 - log(2 pi v_i (1 - phi_i^2))/2``
*is* the likelihood's log density). Slow extraction errors (pixel locking in waves of tens of px,
drifts) that the short fitted ``lambda`` cannot describe stay in ``u`` as correlation at long lags.
The likelihood then counts them as independent evidence, and its intervals are too narrow by

    kappa = sqrt(S_u(0)),

the square root of the innovations' spectral density at zero frequency (1 for white unit-variance
``u``; it is ``mean(u^2)`` times their integrated autocorrelation time): the sandwich (misspecified
model) variance of a parameter whose sensitivity varies slowly along the curve, relative to the
model's. It is estimated by **batch means** (:func:`inflation`): the curve is cut into blocks of
``block_px`` of arc length and ``kappa^2 = sum_b (sum_{i in b} u_i)^2 / n_b / (B - p)``, over all
``B`` blocks of all photos; for white unit-variance ``u`` each term has expectation 1. That is the
triangular-window estimate of ``S_u(0)`` that counts correlation at lags up to about ``block_px``
(an autocorrelation sum with an automatic window, e.g. ``emcee.autocorr.integrated_time`` with
``c = 5``, stops at a few ``tau``, i.e. a few px, and misses a slow component of small variance).
``p`` is the number of curve parameters fitted to the same residuals: each removes about one slow
degree of freedom from them (as the ``n - p`` of an unbiased variance). With Gaussian block sums
``kappa^2 (B - p) / kappa_true^2`` is chi-square with ``B - p`` degrees of freedom, which gives the
standard error ``kappa^2 sqrt(2 / (B - p))``; correlation is *detected* when ``kappa^2`` exceeds 1
by more than two of those (computed at ``kappa = 1``).

This is a diagnostic, not a change of the posterior: ``rrte report`` states ``kappa`` and D's 95 %
interval widened by it (:func:`widened`), it does not widen the posterior itself. When the fit's
noise model has a slow component (``long_sd_px`` > 0, :mod:`pipeline.infer.long_range`), the
residuals are whitened with the full covariance instead (AR(1) plus the slow B-spline curve): then
``kappa`` measures the correlation that even that model leaves, and it is about 1 when the slow
component has taken up what the AR(1) misses.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import long_range

#: default block length of the batch means (px): the slow extraction errors seen on the lab series
#: (issue 17) are correlated at 20-50 px lags; a block must span them, and a beam of ~1500 px still
#: gives ~20 blocks per photo
BLOCK_PX = 64.0
#: noise settings of the likelihood that are not curve parameters (they do not remove residual dof)
NOISE_PARAMETERS = ("sigma_scale", "corr_length_px", "s_extra_px")


def innovations(r: np.ndarray, sigma: np.ndarray, s: np.ndarray, corr_length: float,
                sigma_scale: float = 1.0, s_extra: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """AR(1) innovations of residuals under the likelihood's noise model (module docstring).

    Parameters
    ----------
    r : ndarray, shape (N,)
        Signed residuals in beam order (:meth:`pipeline.infer.likelihood.Likelihood.residuals`), px.
    sigma : ndarray, shape (N,)
        Standard errors projected on the curve's normal, px.
    s : ndarray, shape (N,)
        Observed arc length, non-decreasing, px.
    corr_length : float
        The likelihood's ``corr_length_px`` (0 or less: independent points).
    sigma_scale, s_extra : float
        The likelihood's error scale ``k`` and extra scatter (px).

    Returns
    -------
    u : ndarray, shape (N,)
        Innovations, independent N(0, 1) if the noise model is right.
    q : ndarray, shape (N,)
        Their conditional variance factors ``1 - phi_i^2`` (1 for the first point).
    """
    v = (sigma_scale * np.asarray(sigma, float)) ** 2 + s_extra * s_extra
    # the likelihood's own transition coefficients, coincident points included
    phi = long_range.ar1_phi(s, float(corr_length))
    return long_range.whiten(r, v, phi), 1.0 - phi * phi


def block_sums(u: np.ndarray, s: np.ndarray, block_px: float) -> np.ndarray:
    """``(sum_{i in b} u_i)^2 / n_b`` for the blocks of ``block_px`` of arc length (empty ones dropped)."""
    if not block_px > 0:
        raise ValueError(f"block_px = {block_px} must be > 0.")
    s = np.asarray(s, float)
    b = np.floor((s - s[0]) / block_px).astype(np.int64)
    n = np.bincount(b)
    tot = np.bincount(b, weights=np.asarray(u, float))
    ok = n > 0
    return tot[ok] ** 2 / n[ok]


def inflation(innov: Sequence[tuple[np.ndarray, np.ndarray]], block_px: float = BLOCK_PX,
              n_fitted: int = 0) -> dict:
    """Batch-means estimate of the interval inflation ``kappa`` (module docstring).

    Parameters
    ----------
    innov : sequence of (u, s)
        Each photo's innovations (:func:`innovations`) and arc lengths (px).
    block_px : float
        Block length: correlation at lags up to about this is counted.
    n_fitted : int
        Curve parameters fitted to these residuals (0 for residuals at known parameters).

    Returns
    -------
    dict
        ``kappa``, ``kappa_sd``, ``kappa2``, ``kappa2_sd`` (standard errors from the chi-square of the
        block sums), ``null_sd`` (of ``kappa2`` when ``kappa = 1``), ``detected`` (``kappa2 > 1 + 2 null_sd``),
        ``blocks``, ``dof``, ``block_px``, ``mean_u2`` and ``per_photo`` (each photo's ``kappa``, without the
        dof correction: the fitted parameters are shared).
    """
    sums = [block_sums(u, s, block_px) for u, s in innov]
    allb = np.concatenate(sums) if sums else np.empty(0)
    dof = len(allb) - int(n_fitted)
    if dof < 2:
        raise ValueError(f"{len(allb)} blocks of {block_px:g} px for {n_fitted} fitted parameters: "
                         "too few to estimate the residual correlation.")
    k2 = float(allb.sum() / dof)
    rel = math.sqrt(2.0 / dof)
    k2 = max(k2, 0.0)
    kappa = math.sqrt(k2)
    return {"kappa": kappa, "kappa_sd": 0.5 * kappa * rel, "kappa2": k2, "kappa2_sd": k2 * rel, "null_sd": rel,
            "detected": bool(k2 > 1.0 + 2.0 * rel), "blocks": int(len(allb)), "dof": int(dof),
            "block_px": float(block_px),
            "mean_u2": float(np.mean(np.concatenate([np.asarray(u, float) ** 2 for u, _ in innov]))),
            "per_photo": [float(math.sqrt(np.mean(b))) for b in sums]}


def widened(center: float, interval: Sequence[float], kappa: float) -> list[float]:
    """An interval's distances from ``center`` multiplied by ``kappa`` (at least 1: never narrowed)."""
    k = max(1.0, float(kappa))
    lo, hi = float(interval[0]), float(interval[1])
    return [center - k * (center - lo), center + k * (hi - center)]


def residual_correlation(photos: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], settings: dict,
                         s_extra: float = 0.0, n_fitted: int = 0, block_px: float = BLOCK_PX) -> dict:
    """:func:`inflation` of a fit's residuals, whitened with the fit's noise settings.

    Parameters
    ----------
    photos : sequence of (r, sigma, s)
        Each photo's MAP residuals, projected standard errors and arc lengths (px); points without a
        match (non-finite ``r``) are dropped.
    settings : dict
        The likelihood's settings as the fit stored them (``fit.json``: ``extra.likelihood``, i.e.
        :meth:`pipeline.infer.likelihood.Likelihood.settings`): ``correlation``, per-photo
        ``corr_length_px`` and ``sigma_scale``.
    s_extra : float
        The fitted ``s_extra_px`` (0 if not a parameter).
    n_fitted, block_px
        As in :func:`inflation`.
    """
    n = len(photos)

    def per_photo(key: str, default: float) -> list[float]:
        v = settings.get(key)
        if v is None:
            return [default] * n
        return [float(x) for x in (v if np.ndim(v) else [v] * n)]

    lam = per_photo("corr_length_px", 0.0)
    if settings.get("correlation") == "none":
        lam = [0.0] * n
    ks = per_photo("sigma_scale", 1.0)
    taus = per_photo("long_sd_px", 0.0)
    knot = float(settings.get("long_knot_px") or long_range.KNOT_PX)
    innov = []
    for k, (r, sig, s) in enumerate(photos):
        ok = np.isfinite(r) & np.isfinite(sig)
        s_ok = np.asarray(s)[ok]
        if taus[k] > 0:
            B = long_range.basis(np.asarray(s, float), knot)[ok]  # the fit's basis: on all its points
            v = (ks[k] * np.asarray(sig)[ok]) ** 2 + s_extra * s_extra
            u = long_range.full_whiten(np.asarray(r)[ok], v, s_ok, lam[k], B, taus[k])
        else:
            u, _ = innovations(np.asarray(r)[ok], np.asarray(sig)[ok], s_ok, lam[k], ks[k], s_extra)
        innov.append((u, s_ok))
    out = inflation(innov, block_px, n_fitted)
    out["corr_length_px"] = lam
    out["long_sd_px"] = taus
    return out
