"""Tests of pipeline.infer.sample: correctness on a known Gaussian, resumable backend, status, calibration."""

from __future__ import annotations

import math

import emcee
import numpy as np
import pytest
from scipy import stats

from pipeline.errors import InputError
from pipeline.infer.priors import Parameter, ParameterSet
from pipeline.infer.sample import calibration_run, sample_posterior

MEAN = np.array([1.0, -2.0, 0.5])
COV = np.array([[1.0, 0.8, 0.1], [0.8, 1.0, 0.0], [0.1, 0.0, 0.25]])


class Gauss:
    """Correlated Gaussian log density (picklable, for the process pool)."""

    def __init__(self, mean, cov):
        self.mean, self.prec = np.asarray(mean), np.linalg.inv(cov)

    def __call__(self, x):
        d = np.asarray(x) - self.mean
        return -0.5 * d @ self.prec @ d


def gauss_params(ndim=3):
    return ParameterSet([Parameter(f"x{i}", "", -20.0, 20.0) for i in range(ndim)])


def test_gaussian_posterior_is_recovered():
    ps = gauss_params()
    post = sample_posterior(Gauss(MEAN, COV), ps, MEAN + 0.1, progress=False, seed=1, max_steps=20000)
    s = post.summary
    assert s["converged"] and not s["cap_hit"], s["reason"]
    assert s["n_steps"] - s["burn_in"] > 50 * s["tau_max"]
    for i, n in enumerate(ps.names):
        p = s["parameters"][n]
        sd = math.sqrt(COV[i, i])
        # Monte Carlo error of the median: sd * sqrt(pi / 2) / sqrt(n_eff); 5 of them
        assert abs(p["median"] - MEAN[i]) < 5 * sd * math.sqrt(math.pi / 2) / math.sqrt(p["ess"])
        for q, (lo, hi) in ((0.16, p["ci68"]), (0.025, p["ci95"])):
            z = stats.norm.ppf(q)
            # sd of a sample quantile: sqrt(q (1 - q) / n_eff) / pdf(z) (in units of sd); 5 of them
            tol = 5 * sd * math.sqrt(q * (1 - q) / p["ess"]) / stats.norm.pdf(z)
            assert abs(lo - (MEAN[i] + z * sd)) < tol and abs(hi - (MEAN[i] - z * sd)) < tol
    for key in ("acceptance_fraction", "tau", "tau_max", "n_eff_min", "burn_in", "thin", "n_samples", "reason"):
        assert key in s
    assert 0.1 < s["acceptance_fraction"] < 0.9


def test_resume_continues_to_the_same_total(tmp_path):
    ps = gauss_params(2)
    lp = Gauss(MEAN[:2], COV[:2, :2])
    kw = dict(nwalkers=8, check_every=20, progress=False, seed=4)
    a = tmp_path / "a.h5"
    first = sample_posterior(lp, ps, MEAN[:2], backend_path=a, max_steps=60, **kw)
    assert first.summary["n_steps"] == 60 and first.summary["cap_hit"] and not first.summary["converged"]
    assert "cap" in first.summary["reason"]
    chain60 = emcee.backends.HDFBackend(str(a), read_only=True).get_chain()
    second = sample_posterior(lp, ps, MEAN[:2] + 5.0, backend_path=a, max_steps=150, **kw)  # start ignored
    assert second.summary["resumed"] and second.summary["n_steps"] == 150
    chain150 = emcee.backends.HDFBackend(str(a), read_only=True).get_chain()
    np.testing.assert_array_equal(chain150[:60], chain60)
    # an uninterrupted run with the same seed gives the identical chain (random state is restored)
    b = tmp_path / "b.h5"
    sample_posterior(lp, ps, MEAN[:2], backend_path=b, max_steps=150, **kw)
    np.testing.assert_array_equal(emcee.backends.HDFBackend(str(b), read_only=True).get_chain(), chain150)
    # a third run on a finished-at-cap chain adds nothing
    third = sample_posterior(lp, ps, MEAN[:2], backend_path=a, max_steps=150, **kw)
    assert third.summary["n_steps"] == 150
    with pytest.raises(InputError, match="holds a chain of 8 walkers"):
        sample_posterior(lp, ps, MEAN[:2], backend_path=a, max_steps=200, nwalkers=10, progress=False)


def test_pool_gives_the_serial_chain():
    ps = gauss_params(2)
    lp = Gauss(MEAN[:2], COV[:2, :2])
    kw = dict(nwalkers=8, max_steps=40, check_every=20, progress=False, seed=2)
    serial = sample_posterior(lp, ps, MEAN[:2], **kw)
    pooled = sample_posterior(lp, ps, MEAN[:2], pool=2, **kw)
    np.testing.assert_array_equal(serial.samples, pooled.samples)


def test_bad_walker_count():
    with pytest.raises(InputError, match="at least 2 x 3"):
        sample_posterior(Gauss(MEAN, COV), gauss_params(), MEAN, nwalkers=4, progress=False)


def binomial_region(n: int, p: float, alpha: float = 1e-3) -> tuple[float, float]:
    """Central region of the coverage fraction of n independent datasets, false-alarm rate alpha."""
    return stats.binom.ppf(alpha / 2, n, p) / n, stats.binom.isf(alpha / 2, n, p) / n


def test_simulation_based_calibration_small():
    # small version of the bench (pipeline.infer.sample.bench_infer runs >= 100 datasets, all parameters
    # free): 20 prior draws, laser height and angle fixed, 12 px point spacing, 16 walkers, chains
    # of 50 tau with a 5 % tau-change rule. The tolerance is the binomial region for 20 datasets at
    # a 1e-3 false-alarm rate, e.g. [0.35, 0.95] for 68 %; it still catches the typical failure,
    # intervals too narrow by the sqrt(2.4-6) that ignoring correlated neighbours costs (coverage
    # of a "68 %" interval then < 0.35). The pooled coverage over the free parameters uses the same
    # region: averaging correlated indicators cannot increase the variance of the fraction.
    n = 20
    r = calibration_run(n, seed=3, fixed={"z0": 0.033, "theta0": 0.0}, spacing_px=12.0, max_steps=3000,
                        tau_rtol=0.05, nwalkers=16)
    for lvl, p in (("68", 0.68), ("95", 0.95)):
        lo, hi = binomial_region(n, p)
        assert lo <= r["coverage_" + lvl] <= hi, r
        assert lo <= r["coverage_" + lvl + "_pooled"] <= hi, r
    assert r["fits_not_converged"] <= 1
