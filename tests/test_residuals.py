"""The residual-correlation diagnostic (pipeline.infer.residuals) against closed forms."""

import math

import numpy as np
import pytest
from scipy import signal

from pipeline.infer.likelihood import ar1_gaussian_loglike
from pipeline.infer.residuals import inflation, innovations, residual_correlation, widened


def _ar1(rng, s, lam):
    """Unit-variance OU process sampled at arc lengths ``s`` (exact transitions)."""
    x = np.empty(len(s))
    x[0] = rng.standard_normal()
    phi = np.exp(-np.diff(s) / lam)
    eps = rng.standard_normal(len(s) - 1) * np.sqrt(1 - phi**2)
    for i in range(1, len(s)):
        x[i] = phi[i - 1] * x[i - 1] + eps[i - 1]
    return x


def _ar1_uniform(rng, n, phi, shape):
    """``shape[0]`` unit-variance AR(1) series of ``n`` points at unit spacing (stationary start)."""
    e = rng.standard_normal((shape, n)) * math.sqrt(1 - phi * phi)
    e[:, 0] = rng.standard_normal(shape)
    return signal.lfilter([1.0], [1.0, -phi], e, axis=1)


def test_innovations_are_the_likelihoods_factorisation():
    rng = np.random.default_rng(1)
    s = np.cumsum(rng.uniform(0.5, 1.5, 500))
    sig = rng.uniform(0.03, 0.08, 500)
    r = 0.05 * _ar1(rng, s, 4.0)
    k, s_extra, lam = 1.3, 0.02, 4.0
    u, q = innovations(r, sig, s, lam, k, s_extra)
    v = (k * sig) ** 2 + s_extra**2
    ll = -0.5 * np.sum(u**2) - 0.5 * np.sum(np.log(2 * np.pi * v * q))
    assert ll == pytest.approx(ar1_gaussian_loglike(r, v, s, lam), rel=1e-12)


def test_exact_ar1_gives_one():
    rng = np.random.default_rng(2)
    photos = []
    for _ in range(12):
        s = np.cumsum(rng.uniform(0.6, 1.4, 2500))
        sig = rng.uniform(0.03, 0.1, len(s))
        photos.append((1.7 * sig * _ar1(rng, s, 3.0), sig, s))
    out = residual_correlation(photos, {"correlation": "ar1", "corr_length_px": [3.0] * 12,
                                        "sigma_scale": [1.7] * 12}, block_px=64.0)
    assert out["blocks"] > 400
    assert abs(out["kappa2"] - 1.0) < 3 * out["null_sd"]
    assert not out["detected"]


def _expected_kappa2(phi, phi_b, var_b, B):
    """E[(sum of B innovations)^2 / B] for unit AR(1) (phi) plus AR(1) (phi_b, var_b), whitened with phi."""
    c2 = 1.0 / (1 - phi * phi)
    k = np.arange(-(B - 1), B)
    gb = lambda j: var_b * phi_b ** np.abs(j)  # noqa: E731
    g = c2 * ((1 + phi * phi) * gb(k) - phi * gb(k - 1) - phi * gb(k + 1)) + (k == 0)
    return float(np.sum((B - np.abs(k)) * g) / B)


def test_slow_component_gives_the_closed_form():
    rng = np.random.default_rng(3)
    lam, L, var_b, B, n, m = 3.0, 30.0, 0.1, 64, 2048, 20
    phi, phi_b = math.exp(-1 / lam), math.exp(-1 / L)
    x = _ar1_uniform(rng, n, phi, m) + math.sqrt(var_b) * _ar1_uniform(rng, n, phi_b, m)
    s = np.arange(n, dtype=float)
    innov = [innovations(xi, np.ones(n), s, lam)[0] for xi in x]
    out = inflation([(u, s) for u in innov], block_px=B)
    want = _expected_kappa2(phi, phi_b, var_b, B)
    # asymptote (B >> L): 1 + var_b tau_b / tau_a, tau = (1 + phi) / (1 - phi)
    assert _expected_kappa2(phi, phi_b, var_b, 4096) == pytest.approx(
        1 + var_b * (1 + phi_b) / (1 - phi_b) * (1 - phi) / (1 + phi), rel=0.02)
    assert (want - 1) > 6 * out["null_sd"]  # the test can tell the slow component from none
    assert abs(out["kappa2"] - want) < 3 * out["kappa2_sd"]
    assert out["detected"]
    assert widened(5.0, [4.0, 7.0], out["kappa"]) == pytest.approx([5 - out["kappa"], 5 + 2 * out["kappa"]])


def test_fitted_parameters_are_counted():
    # white residuals of a least-squares fit of p smooth functions per photo: without the dof
    # correction the block sums come out low by p per photo
    rng = np.random.default_rng(4)
    n, m, p, B = 2048, 40, 4, 64
    s = np.arange(n, dtype=float)
    X = np.polynomial.legendre.legvander(np.linspace(-1, 1, n), p - 1)
    innov = []
    for _ in range(m):
        y = rng.standard_normal(n)
        innov.append((y - X @ np.linalg.lstsq(X, y, rcond=None)[0], s))
    out = inflation(innov, block_px=B, n_fitted=m * p)
    assert abs(out["kappa2"] - 1.0) < 3 * out["null_sd"]
    raw = inflation(innov, block_px=B)
    assert raw["kappa2"] == pytest.approx(out["kappa2"] * (out["dof"] / raw["dof"]))
