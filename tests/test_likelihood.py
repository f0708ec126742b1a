"""Tests of pipeline.infer.likelihood against independent computations (NumPy brute force, SciPy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from pipeline.errors import InputError
from pipeline.infer.likelihood import (
    CenterlineData,
    Likelihood,
    ar1_gaussian_loglike,
    ar1_student_loglike,
    estimate_correlation_length,
    student_log_norm,
    thinning_step,
    track_residuals,
)
from pipeline.infer.toy_curves import ToyBounce, simulate_observation


def brute_force_distance(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of every point to every segment (vectorised NumPy), the first and last segments
    extended to straight lines beyond the polyline's ends; returns (min distance, its sign)."""
    a = poly[:-1][None, :, :]
    d = np.diff(poly, axis=0)[None, :, :]
    p = points[:, None, :]
    lo = np.zeros(len(poly) - 1)
    hi = np.ones(len(poly) - 1)
    lo[0], hi[-1] = -np.inf, np.inf
    t = np.clip(np.sum((p - a) * d, axis=2) / np.sum(d * d, axis=2), lo, hi)
    q = a + t[..., None] * d - p
    dist = np.hypot(q[..., 0], q[..., 1])
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    cross = d[0, j, 0] * (points[:, 1] - poly[j, 1]) - d[0, j, 1] * (points[:, 0] - poly[j, 0])
    return dist[rows, j], np.where(cross >= 0, 1.0, -1.0)


def test_distance_matches_brute_force_with_open_window():
    # with a window larger than the curve, tracking reduces to the global nearest segment
    rng = np.random.default_rng(1)
    poly = np.cumsum(rng.normal(size=(60, 2)) * 10, axis=0)
    pts = poly[rng.integers(0, 59, 400)] + rng.normal(size=(400, 2)) * 8
    s = np.arange(400, dtype=float)
    sig = np.full((400, 2), 0.5)
    big = 1e12
    r, sg, pos = track_residuals(pts, s, sig, poly, big, 1.0, big, big)
    dist, sign = brute_force_distance(pts, poly)
    # same arithmetic up to rounding: 1e-9 px on coordinates of order 100 px
    np.testing.assert_allclose(np.abs(r), dist, rtol=0, atol=1e-9)
    far = dist > 1e-6  # the sign is meaningless for points on the curve
    assert np.all(np.sign(r[far]) == sign[far])
    np.testing.assert_allclose(sg, 0.5, rtol=1e-12)  # isotropic error projects to itself


def test_points_beyond_the_ends_are_measured_across_the_extended_end_segments():
    # a point 1 px past the end of a horizontal polyline and 0.01 px above its line: its residual is
    # +0.01 px (not the 1.00005 px to the end vertex), and it stays continuous, sign included, as
    # the end sweeps past the point's normal; the same before the start
    pts = np.array([[-1.0, -0.02], [5.0, 0.3], [11.0, 0.01]])
    s = np.array([0.0, 6.0, 12.0])
    sig = np.full((3, 2), 0.5)
    for end in (9.0, 10.9999, 11.0001, 13.0):
        poly = np.array([[0.0, 0.0], [5.0, 0.0], [end, 0.0]])
        r, _, pos = track_residuals(pts, s, sig, poly, 20.0, 1.5, 20.0, 0.25 * end)
        np.testing.assert_allclose(r, [-0.02, 0.3, 0.01], atol=1e-12)
        np.testing.assert_allclose(pos, [-1.0, 5.0, 11.0], atol=1e-12)
    # a window that stops short of the end still clamps to the window
    poly = np.array([[0.0, 0.0], [5.0, 0.0], [40.0, 0.0]])
    far = np.array([[-1.0, -0.02], [5.0, 0.3], [14.0, 0.01]])
    r, _, pos = track_residuals(far, s, sig, poly, 0.5, 1.0, 0.5, 10.0)
    assert pos[2] == pytest.approx(5.0 + 6.0 + 0.5) and r[2] == pytest.approx(math.hypot(2.5, 0.01))


def test_tracking_follows_a_branch_that_folds_back_over_the_incoming_one():
    # dataset 22 of the toy calibration in `rrte bench infer` (seed 1): a sharp profile (ell 4.9 mm)
    # whose beam comes back from the far wall 1-3 px above its incoming path. Tracked from the
    # previous match, one noisy return point matched the incoming branch and the window then
    # followed that branch backwards: 59 residuals over 5 sd at the truth, log likelihood -4.8e4.
    # Around the furthest match the return points keep to their own branch.
    from pipeline.infer.sample import toy_problem

    model, params = toy_problem(None, corr_parameter=True)
    rng = np.random.default_rng(1)
    for _ in range(23):
        truth = params.to_dict(params.sample_prior(1, rng)[0])
        obs = simulate_observation(model, truth, rng, spacing_px=6.0, corr_length_px=truth["corr_length_px"])
    L = Likelihood([CenterlineData(obs.points, obs.sigma, obs.s)], model, corr_length_px=truth["corr_length_px"])
    r, sig, pos = L.residuals(truth, 0)
    e = r / np.sqrt(sig**2 + truth["s_extra_px"] ** 2)
    assert np.all(np.diff(pos) > -20.0)  # never further back than the window's reach
    assert np.max(np.abs(e)) < 5.0, np.sum(np.abs(e) > 5.0)  # 255 unit-variance residuals: P(any > 5) ~ 1e-4


def test_projected_standard_error_uses_the_normal():
    poly = np.array([[0.0, 0.0], [100.0, 0.0]])  # horizontal: normal is y
    pts = np.array([[10.0, 1.0], [20.0, -2.0], [30.0, 0.5]])
    sig = np.array([[5.0, 0.3], [5.0, 0.4], [5.0, 0.5]])
    r, sg, pos = track_residuals(pts, np.array([0.0, 10.0, 20.0]), sig, poly, 20.0, 1.5, 20.0, 50.0)
    np.testing.assert_allclose(r, [1.0, -2.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(sg, sig[:, 1], atol=1e-12)
    np.testing.assert_allclose(pos, [10.0, 20.0, 30.0], atol=1e-12)


def test_tracking_keeps_points_on_their_branch_where_branches_cross():
    # X-shaped beam: out along the diagonal, down, back along the other diagonal; the third leg
    # crosses the first at (50, 50)
    poly = np.array([[0.0, 0.0], [100.0, 100.0], [100.0, 0.0], [0.0, 100.0]])
    L1 = math.hypot(100, 100)
    # points on the third leg, each nudged 3 px towards the first leg's side near the crossing
    u = np.linspace(0.05, 0.95, 37)  # includes u = 0.5, the crossing
    third = np.column_stack((100 - 100 * u, 100 * u))
    first_dir = np.array([1.0, 1.0]) / math.sqrt(2)
    pts_out = np.column_stack((np.linspace(2, 98, 30), np.linspace(2, 98, 30)))
    pts_down = np.column_stack((np.full(20, 100.0), np.linspace(95, 5, 20)))
    pts = np.vstack((pts_out, pts_down, third + 0.9 * first_dir))  # 0.9 px off the third leg
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))))
    sig = np.full((len(pts), 2), 0.5)
    r, _, pos = track_residuals(pts, s, sig, poly, 20.0, 1.5, 20.0, 30.0)
    third_pos = pos[50:]
    assert np.all(third_pos >= L1 + 100.0 - 1e-9), "a third-leg point snapped to the first leg"
    assert np.all(np.diff(pos) >= -1e-9)
    # brute force nearest snaps points near the crossing to the first leg: the test is not vacuous
    dist, _ = brute_force_distance(pts[50:], poly)
    assert np.any(dist < np.abs(r[50:]) - 1e-6)


def ar1_cov(v: np.ndarray, s: np.ndarray, lam: float) -> np.ndarray:
    return np.sqrt(np.outer(v, v)) * np.exp(-np.abs(s[:, None] - s[None, :]) / lam)


@pytest.mark.parametrize("lam", [0.5, 3.0, 40.0])
def test_ar1_loglike_equals_multivariate_normal(lam):
    rng = np.random.default_rng(2)
    n = 150
    s = np.cumsum(rng.uniform(0.5, 2.0, n))  # irregular spacing, as with gaps
    v = rng.uniform(0.1, 2.0, n)
    C = ar1_cov(v, s, lam)
    r = np.linalg.cholesky(C) @ rng.standard_normal(n)
    ref = stats.multivariate_normal(mean=np.zeros(n), cov=C).logpdf(r)
    got = ar1_gaussian_loglike(r, v, s, lam)
    # SciPy's eigendecomposition loses ~cond(C) * eps relative accuracy; cond <= ~1e5 here
    assert got == pytest.approx(ref, rel=1e-9, abs=1e-7)


def test_independent_limits():
    rng = np.random.default_rng(3)
    r = rng.normal(size=50)
    v = rng.uniform(0.2, 3.0, 50)
    s = np.arange(50.0)
    assert ar1_gaussian_loglike(r, v, s, 0.0) == pytest.approx(stats.norm.logpdf(r, scale=np.sqrt(v)).sum(), rel=1e-12)
    nu = 3.5
    ref = stats.t.logpdf(r, df=nu, scale=np.sqrt(v)).sum()
    assert ar1_student_loglike(r, v, s, 0.0, nu, student_log_norm(nu)) == pytest.approx(ref, rel=1e-12)


def test_student_ar1_tends_to_gaussian_ar1():
    rng = np.random.default_rng(4)
    n = 80
    s = np.cumsum(rng.uniform(0.5, 2.0, n))
    v = rng.uniform(0.1, 2.0, n)
    r = np.linalg.cholesky(ar1_cov(v, s, 4.0)) @ rng.standard_normal(n)
    nu = 1e8
    g = ar1_gaussian_loglike(r, v, s, 4.0)
    t = ar1_student_loglike(r, v, s, 4.0, nu, student_log_norm(nu))
    # log t_nu(u) - log N(u) = O((u^4 + 1) / nu) per point: about n * 10 / nu
    assert abs(t - g) < n * 10 / nu + 1e-6


def test_correlation_length_estimate_and_thinning():
    rng = np.random.default_rng(5)
    lam, ds, n = 12.0, 3.0, 40000
    rho = math.exp(-ds / lam)
    e = np.empty(n)
    e[0] = rng.normal()
    w = rng.normal(size=n) * math.sqrt(1 - rho**2)
    for i in range(1, n):
        e[i] = rho * e[i - 1] + w[i]
    s = np.arange(n) * ds
    est = estimate_correlation_length(e, np.ones(n), s)
    # sd of the lag-1 estimate ~ sqrt((1 - rho^2) / n); lambda = -ds / ln rho, d lambda / d rho = lambda / (rho |ln rho|)
    sd_lam = math.sqrt((1 - rho**2) / n) * lam / (rho * abs(math.log(rho)))
    assert abs(est - lam) < 5 * sd_lam
    # (1 + rho) / (1 - rho) = 7.0 for rho = 0.7788: keep every 8th point
    assert thinning_step(lam, ds) == math.ceil((1 + rho) / (1 - rho))
    assert thinning_step(0.0, ds) == 1


def test_likelihood_sums_datasets_and_options():
    m = ToyBounce()
    th = {"ell": 0.009, "h": 0.03, "z0": 0.033, "theta0": 0.0, "s_extra_px": 0.2}
    obs = [simulate_observation(m, th, k) for k in range(2)]
    data = [CenterlineData(o.points, o.sigma, o.s, name=f"d{k}") for k, o in enumerate(obs)]
    for corr in ("ar1", "thin", "none"):
        for noise in ("gaussian", "student_t"):
            both = Likelihood(data, m, correlation=corr, noise=noise, corr_length_px=18.0)
            singles = [Likelihood([d], m, correlation=corr, noise=noise, corr_length_px=18.0) for d in data]
            assert both(th) == pytest.approx(sum(L(th) for L in singles), rel=1e-12)
    # the AR(1) likelihood at the truth equals the SciPy density of the perpendicular residuals
    L = Likelihood(data[:1], m, correlation="ar1", corr_length_px=18.0)
    r, sig, _ = L.residuals(th, 0)
    v = sig**2 + th["s_extra_px"] ** 2
    ref = stats.multivariate_normal(np.zeros(len(r)), ar1_cov(v, data[0].s, 18.0)).logpdf(r)
    assert L(th) == pytest.approx(ref, rel=1e-8)
    # residuals at the truth are the simulated normal displacements (up to the curvature of the
    # curve over a displacement of ~1 px: < 0.01 px away from the bounce corners)
    err = np.hypot(*(obs[0].points - obs[0].truth_points).T)
    assert np.median(np.abs(np.abs(r) - err)) < 0.01


def test_bad_inputs():
    with pytest.raises(InputError, match="at least 3 points"):
        CenterlineData(np.zeros((2, 2)), np.ones(2), np.arange(2.0), name="x.csv")
    with pytest.raises(InputError, match="beam order"):
        CenterlineData(np.zeros((4, 2)), np.ones(4), np.array([0.0, 2, 1, 3]), name="x.csv")
    with pytest.raises(InputError, match="must be > 0"):
        CenterlineData(np.zeros((4, 2)), np.zeros(4), np.arange(4.0), name="x.csv")
    d = CenterlineData(np.zeros((4, 2)), np.ones(4), np.arange(4.0))
    with pytest.raises(InputError, match="correlation"):
        Likelihood([d], ToyBounce(), correlation="ar2")


def test_noise_estimate_recovers_correlation_length_and_error_scale():
    # OU residuals whose reported standard errors are 1.6x too small: over replicate datasets the
    # joint maximum-likelihood estimate of (lambda, k) must be centred on the truth, within 4
    # standard errors of the replicate mean (the spread of the replicates measures that error)
    m = ToyBounce()
    th = {"ell": 0.009, "h": 0.03, "z0": 0.033, "theta0": 0.0}
    lam_true, k_true = 18.0, 1.6
    est = []
    for seed in range(24):
        o = simulate_observation(m, th, seed, spacing_px=3.0, corr_length_px=lam_true)
        L = Likelihood([CenterlineData(o.points, o.sigma / k_true, o.s)], m, correlation="ar1", sigma_scale=None)
        assert L.noise_to_estimate([]) == ("corr_length_px", "sigma_scale")
        got = L.estimate_noise(th)
        assert L.corr_length_px == got["corr_length_px"] and L.sigma_scale == got["sigma_scale"]
        est.append((math.log(got["corr_length_px"][0]), math.log(got["sigma_scale"][0])))
    est = np.array(est)
    se = est.std(axis=0, ddof=1) / math.sqrt(len(est))
    assert np.all(np.abs(est.mean(axis=0) - np.log([lam_true, k_true])) < 4 * se), (est.mean(axis=0), se)
    # the error scale alone, with the correlation length fixed; and nothing to do when both are fixed
    L = Likelihood([CenterlineData(o.points, o.sigma / k_true, o.s)], m, correlation="ar1",
                   corr_length_px=lam_true, sigma_scale=None)
    assert L.noise_to_estimate([]) == ("sigma_scale",) and L.noise_to_estimate(["sigma_scale"]) == ()
    assert L.estimate_noise(th)["corr_length_px"] == [lam_true]
    assert abs(math.log(L.sigma_scale[0] / k_true)) < 4 * est[:, 1].std(ddof=1)
    # a fitted scale is read from theta; the stored one then plays no part
    assert L({**th, "sigma_scale": 2.0}) != L(th)
    L2 = Likelihood([CenterlineData(o.points, o.sigma / k_true * 2.0, o.s)], m, correlation="ar1",
                    corr_length_px=lam_true)
    assert L({**th, "sigma_scale": 2.0}) == pytest.approx(L2(th), rel=1e-12)
