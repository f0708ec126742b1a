"""The likelihood's slow residual component (pipeline/infer/long_range.py, issue 17)."""

import numpy as np
from scipy.stats import multivariate_normal

from pipeline.infer import long_range as lr
from pipeline.infer import residuals as rc
from pipeline.infer.likelihood import CenterlineData, Likelihood, ar1_gaussian_loglike


def _cov(s, v, lam, B, tau):
    return np.exp(-np.abs(s[:, None] - s[None, :]) / lam) * np.sqrt(v[:, None] * v[None, :]) + tau**2 * B @ B.T


def test_marginal_likelihood_equals_dense_gaussian():
    """AR(1) + Woodbury correction is the exact log density of N(0, S + tau^2 B B^T)."""
    rng = np.random.default_rng(1)
    s = np.sort(rng.uniform(0, 300, 200))
    v = rng.uniform(0.5, 2, 200) ** 2
    B = lr.basis(s, 32.0)
    assert np.allclose(B.sum(axis=1), 1.0)  # a partition of unity on the range
    for lam, tau in ((4.0, 0.7), (0.5, 3.0), (10.0, 0.01)):
        C = _cov(s, v, lam, B, tau)
        r = rng.multivariate_normal(np.zeros(len(s)), C)
        ll = ar1_gaussian_loglike(r, v, s, lam) + lr.loglike_correction(r, v, lr.ar1_phi(s, lam), B, tau)
        assert abs(ll - multivariate_normal(np.zeros(len(s)), C).logpdf(r)) < 1e-6
    assert lr.loglike_correction(r, v, lr.ar1_phi(s, 4.0), B, 0.0) == 0.0


def test_full_whitening_without_slow_component_is_the_ar1_innovations():
    rng = np.random.default_rng(2)
    s = np.cumsum(rng.uniform(0.5, 1.5, 150))
    sig = rng.uniform(0.05, 0.1, 150)
    r = rng.normal(0, 0.07, 150)
    u_ar1, _ = rc.innovations(r, sig, s, 3.0, 1.3, 0.0)
    u_full = lr.full_whiten(r, (1.3 * sig) ** 2, s, 3.0, None, 0.0)
    assert np.allclose(u_ar1, u_full, atol=1e-6)


def _line_likelihood(offsets, s, sigma, **kw):
    """Points at perpendicular ``offsets`` from a straight predicted line y = 0 along x = s."""
    pts = np.column_stack((s, offsets))
    data = CenterlineData(pts, np.full(len(s), sigma), s, name="line")
    line = np.array([[-50.0, 0.0], [s[-1] + 50.0, 0.0]])
    return Likelihood([data], lambda theta, i: line, correlation="ar1", **kw)


def test_estimate_noise_finds_the_slow_component_and_its_absence():
    """ML recovers a slow component's amplitude (0.05 px on 0.07 px AR(1) noise) within 40 %, and puts
    the amplitude near its floor when the residuals are AR(1) only; the diagnostic's kappa, whitened
    with the estimated model, is then near 1 where the AR(1)-only whitening detects correlation."""
    rng = np.random.default_rng(3)
    s = np.arange(0.0, 1000.0, 1.0)
    sigma, lam, tau = 0.07, 3.0, 0.05
    B = lr.basis(s, lr.KNOT_PX)
    phi = np.exp(-1.0 / lam)
    found, floor = [], []
    for rep in range(2):
        e = np.empty(len(s))
        e[0] = rng.normal()
        for i in range(1, len(s)):
            e[i] = phi * e[i - 1] + np.sqrt(1 - phi * phi) * rng.normal()
        white = sigma * e
        slow = B @ rng.normal(0, tau, B.shape[1])
        like = _line_likelihood(white + slow, s, sigma, corr_length_px=None, sigma_scale=None, long_sd_px=None)
        est = like.estimate_noise({})
        found.append(est["long_sd_px"][0])
        assert abs(est["corr_length_px"][0] / lam - 1) < 0.3 and abs(est["sigma_scale"][0] - 1) < 0.15
        r = like.residuals({}, 0)[0]
        st = like.settings()
        with_slow = rc.residual_correlation([(r, np.full(len(s), sigma), s)], st)
        without = rc.residual_correlation([(r, np.full(len(s), sigma), s)], {**st, "long_sd_px": [0.0]})
        assert without["detected"] and abs(with_slow["kappa"] - 1) < 3 * with_slow["kappa_sd"] + 0.05
        like0 = _line_likelihood(white, s, sigma, corr_length_px=None, sigma_scale=None, long_sd_px=None)
        floor.append(like0.estimate_noise({})["long_sd_px"][0])
    assert np.all(np.abs(np.array(found) / tau - 1) < 0.4), found
    assert np.all(np.array(floor) < 0.01), floor  # far below the slow component's 0.05 px
