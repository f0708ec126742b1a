"""The image-offset correction's own uncertainty as a likelihood term (pipeline/infer/offset_uncertainty.py)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from pipeline.errors import InputError
from pipeline.infer import long_range as lr
from pipeline.infer import offset_uncertainty as ou
from pipeline.infer.image_offset import corrected_points
from pipeline.infer.likelihood import CenterlineData, Likelihood


def _geom(s, y, normal):
    pts = np.column_stack((s, y))
    return {"s": s, "seen": pts, "undist": pts.copy(), "normal": normal, "width": np.ones(len(s))}


def _line_like(points, s, sigma, **kw):
    data = CenterlineData(points, np.full(len(s), sigma), s, name="line")
    return Likelihood([data], lambda theta, i: np.array([[-50.0, theta["a"]], [s[-1] + 50.0, theta["a"]]]),
                      correlation="ar1", **kw)


def test_likelihood_with_the_term_is_the_dense_gaussian():
    """AR(1) noise + U U^T (+ the slow B-spline component beside it): the Likelihood's value is the
    exact log density of the dense covariance."""
    rng = np.random.default_rng(4)
    s = np.cumsum(rng.uniform(0.5, 1.5, 160))
    sigma, lam, tau = 0.07, 3.0, 0.03
    U = 0.05 * np.cumsum(rng.normal(size=(160, 5)), axis=0) / 10
    S = sigma**2 * np.exp(-np.abs(s[:, None] - s[None, :]) / lam)
    for long_sd in (0.0, tau):
        C = S + U @ U.T + (long_sd**2 * lr.basis(s, lr.KNOT_PX) @ lr.basis(s, lr.KNOT_PX).T if long_sd else 0.0)
        r = rng.multivariate_normal(np.zeros(len(s)), C)
        like = _line_like(np.column_stack((s, r)), s, sigma, corr_length_px=lam, long_sd_px=long_sd)
        like.datasets[0].offset_factor = U
        assert abs(like({"a": 0.0}) - multivariate_normal(np.zeros(len(s)), C).logpdf(r)) < 1e-6
        like.datasets[0].offset_factor = None
        assert abs(like({"a": 0.0}) - multivariate_normal(np.zeros(len(s)), C - U @ U.T).logpdf(r)) < 1e-6
    with pytest.raises(InputError, match="one row per point"):
        CenterlineData(np.column_stack((s, r)), np.full(len(s), sigma), s, offset_factor=U[:-1])


def test_residual_jacobian_is_the_residuals_change():
    """J_i is how the likelihood's own residual of the corrected point moves per px of offset, whichever
    way the CSV's normal points (it flips along this curve)."""
    s = np.linspace(0, 200, 201)
    y = 20 * np.sin(s / 40)
    t = np.column_stack((np.ones_like(s), 0.5 * np.cos(s / 40)))
    n = np.column_stack((-t[:, 1], t[:, 0])) / np.linalg.norm(t, axis=1, keepdims=True)
    n[100:] *= -1
    g = _geom(s, y, n)
    o = 0.1 * np.sin(s / 13)
    poly = np.column_stack((np.linspace(-10, 210, 2201), 20 * np.sin(np.linspace(-10, 210, 2201) / 40)))
    like = Likelihood([CenterlineData(corrected_points(g, o, "seen", None), np.full(len(s), 0.07), s)],
                      lambda th, i: poly, corr_length_px=2.0)
    r0 = like.residuals({}, 0)[0]
    like.datasets[0].points = corrected_points(g, o + 1e-3, "seen", None)
    J = ou.residual_jacobian(g, o, "seen", None)
    assert np.allclose((like.residuals({}, 0)[0] - r0) / 1e-3, J, atol=0.02)
    assert np.all(np.abs(J) > 0.95)


def test_intervals_cover_the_truth_with_the_term():
    """Against the truth: a line's height a = 0 seen through AR(1) noise and a smooth image-offset error
    (the photo's beam one realisation, the applied correction another, both random B-spline curves).
    With the correction's error in the covariance exactly, the 95 % interval of a holds the truth in
    ~95 % of 300 replicates; with the term estimated from K = 32 realisations about the applied one
    nearly so (a sample covariance weights the data a little too well: ~0.91 expected); without the
    term in about half."""
    rng = np.random.default_rng(5)
    s = np.arange(0.0, 600.0, 1.0)
    sigma, lam, amp, K = 0.07, 3.0, 0.04, 32
    B = lr.basis(s, 64.0)
    phi = np.exp(-1.0 / lam)
    g = _geom(s, np.zeros_like(s), np.tile([0.0, 1.0], (len(s), 1)))
    hit = {"estimated": 0, "exact": 0, "none": 0}
    n_rep = 300
    for _ in range(n_rep):
        e = np.empty(len(s))
        e[0] = rng.normal()
        for i in range(1, len(s)):
            e[i] = phi * e[i - 1] + np.sqrt(1 - phi * phi) * rng.normal()
        real = B @ rng.normal(0, amp, (B.shape[1], K + 2))  # the photo's, the applied one, K more
        photo, applied, others = real[:, 0], real[:, 1], real[:, 2:].T
        g["seen"] = np.column_stack((s, sigma * e + photo))  # the extracted centre follows the light
        like = _line_like(corrected_points(g, applied, "seen", None), s, sigma, corr_length_px=lam)
        for mode in hit:
            if mode == "estimated":
                ou.attach(like.datasets, [g], [applied], [others], "seen", [None])
            else:  # the photo's error less the applied one's: covariance 2 amp^2 B B^T
                like.datasets[0].offset_factor = np.sqrt(2.0) * amp * B if mode == "exact" else None
            # Gaussian and linear in a: three values give the exact mode and curvature
            f = np.array([like({"a": a}) for a in (-0.01, 0.0, 0.01)])
            curv = (f[0] - 2 * f[1] + f[2]) / 1e-4
            a_hat = -(f[2] - f[0]) / 0.02 / curv
            hit[mode] += abs(a_hat) < 1.96 / np.sqrt(-curv)
    frac = {k: v / n_rep for k, v in hit.items()}
    assert 0.92 <= frac["exact"] <= 0.98, frac
    assert 0.86 <= frac["estimated"] <= 0.98, frac
    assert frac["none"] < 0.7, frac


def test_record_round_trip_and_settings():
    """fit.json's record rebuilds the same term; the settings refuse Student-t noise and turn off at 0."""
    rng = np.random.default_rng(6)
    s = np.arange(0.0, 50.0)
    g = _geom(s, np.zeros_like(s), np.tile([0.0, 1.0], (len(s), 1)))
    applied = 0.01 * rng.normal(size=len(s))
    applied[3] = np.nan
    per = [applied + 0.01 * rng.normal(size=(4, len(s)))]
    spec = {**ou.DEFAULTS, "realisations": 4}
    rec = ou.record(per, [{"seed": k, "waist": 5e-4, "divergence": 5e-4} for k in range(4)], spec, [applied])
    a, b = (CenterlineData(g["seen"], np.full(len(s), 0.07), s) for _ in range(2))
    ou.attach([a], [g], [applied], per, "seen", [None])
    ou.apply(rec, [b], [g], [applied], "seen", [None])
    assert np.allclose(a.offset_factor, b.offset_factor, atol=1e-5) and a.offset_factor.shape == (len(s), 4)
    assert np.all(a.offset_factor[3] == 0.0)  # a point the correction did not move: no term
    assert rec["photos"][0]["rms_deviation_px"] == pytest.approx(0.01, rel=0.3)
    with pytest.raises(InputError, match="another number of points"):
        ou.apply(rec, [b], [_geom(s[:-1], s[:-1], g["normal"][:-1])], [applied[:-1]], "seen", [None])
    assert ou.settings({"image_offset_uncertainty": {"realisations": 0}}) is None
    assert ou.settings({"image_offsets": False}) is None
    assert ou.DEFAULTS["realisations"] == 0 and ou.settings({}) is None  # off unless asked for
    on = ou.settings({"image_offset_uncertainty": {"realisations": 8}})
    assert on["realisations"] == 8 and on["waist_rel_sd"] == ou.DEFAULTS["waist_rel_sd"]
    with pytest.raises(InputError, match="noise: gaussian"):
        ou.settings({"likelihood": {"noise": "student_t"}, "image_offset_uncertainty": {"realisations": 8}})


def test_share_of_the_variance_and_report_line():
    """The report's numbers from fit.json's rounds: D's sd (of ln D) 0.12 % -> 0.15 %: 36 % of the
    variance; the move in sd of ln D, not of D."""
    rounds = [{"round": 1, "estimates": {"D": 5.2e-10, "h0": 0.03}, "laplace_sd": {"D": 0.0012, "h0": 1e-5}},
              {"round": 2, "offset_uncertainty": True, "estimates": {"D": 5.2e-10 * np.exp(0.0003), "h0": 0.03 - 5e-6},
               "laplace_sd": {"D": 0.0015, "h0": 1.25e-5}}]
    unc = {**ou.DEFAULTS, "realisations": 8, "photos": [{"rms_deviation_px": 0.018}, {"rms_deviation_px": None}]}
    rec = {"rounds": rounds, "uncertainty": unc}
    d = ou.share(rec, "D")
    assert d["variance_share"] == pytest.approx(0.36) and d["shift_sd"] == pytest.approx(0.2)
    assert ou.share(rec, "h0", log_scale=False)["shift_sd"] == pytest.approx(-0.4)
    text = ou.report_text(rec)
    assert "0.018, - px" in text and "1.25 times" in text and "36 %" in text and "+0.20 sd" in text
    assert ou.share({"rounds": rounds[:1]}, "D") is None and ou.report_text({"rounds": rounds[:1], "uncertainty": unc}) is None
    assert "not in the posterior" in ou.report_text({"rounds": rounds[:1]})  # off: named instead
    rounds[1]["laplace_sd"]["D"] = 0.001  # narrower with the term (its noise settings re-estimated): no share told
    assert "0.83 times as wide and" in ou.report_text(rec)
