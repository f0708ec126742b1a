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


def coverage_check_power(n: int, c: float, alpha: float = 1e-3) -> float:
    """Probability that the coverage check of :func:`test_simulation_based_calibration_small` fails
    (the 68 % or the 95 % coverage of n datasets outside its :func:`binomial_region`) when every
    posterior sd is c times too small (c = 1: its false-alarm rate). Exact: the truth's distance
    from the posterior median, in reported sd, is N(0, c^2) per dataset, so the counts inside
    the 68 % and between the 68 % and 95 % interval are multinomial."""
    p68 = 2 * stats.norm.cdf(1 / c) - 1
    p95 = 2 * stats.norm.cdf(stats.norm.ppf(0.975) / c) - 1
    (lo68, hi68), (lo95, hi95) = binomial_region(n, 0.68, alpha), binomial_region(n, 0.95, alpha)
    keep = 0.0
    for a in range(n + 1):
        for b in range(n + 1 - a):
            if lo68 <= a / n <= hi68 and lo95 <= (a + b) / n <= hi95:
                keep += stats.multinomial.pmf([a, b, n - a - b], n, [p68, p95 - p68, 1 - p95])
    return 1.0 - keep


#: datasets of the small calibration; its power is asserted in test_small_calibration_has_its_power
SBC_N = 20


def test_small_calibration_has_its_power():
    # what the small calibration below can and cannot see (the full one, 100 datasets with every
    # parameter free, is `rrte bench infer`'s toy.coverage_*: power 0.98 against c = sqrt(2.4))
    assert coverage_check_power(SBC_N, 1.0) < 1e-3                  # false alarm (D alone)
    assert coverage_check_power(SBC_N, math.sqrt(6.0)) > 0.9        # sd too small by sqrt(6)
    assert coverage_check_power(SBC_N, 2.0) > 0.65                  # ... by 2
    assert coverage_check_power(SBC_N, math.sqrt(2.4)) < 0.25       # ... by sqrt(2.4): rarely seen
    assert coverage_check_power(100, math.sqrt(2.4)) > 0.95


def test_simulation_based_calibration_small():
    # small version of the bench (pipeline.infer.sample.calibration_run from `rrte bench infer`
    # runs 100 datasets, all parameters free): SBC_N prior draws of the decay length ell and the
    # layer height h (D = ell^2 / 2t), the laser height and angle, the extra scatter and the
    # correlation length (18 px, modelled: AR(1) likelihood) known; 12 px point spacing, 8
    # walkers, chains of 20 tau (ESS ~ 150: a 95 % interval's ends scatter by ~0.2 sd, which
    # lowers its coverage by ~0.005, far inside the region). Half the cost per dataset of the
    # four free parameters and 50 tau; the MAP fit, which only starts the chains, has 1000
    # evaluations, not the bench's 5000 (for two free parameters the same MAP: on the first 6
    # datasets of this seed the same log posterior to 3 digits, the same coverage, D medians within
    # 1e-3; 1.1 s instead of 1.75 s CPU per dataset, 2026-12-22, load ~10). The region
    # is the binomial one at a 1e-3 false-alarm rate ([0.30, 0.95] for 68 %, [0.75, 1] for 95 %);
    # the check fails with probability 0.92 when the posterior sd is too small by sqrt(6), the
    # upper end of what ignoring correlated neighbours costs, 0.70 by 2, but only 0.23 by
    # sqrt(2.4): that takes the bench (test_small_calibration_has_its_power). The pooled coverage
    # over ell and h uses the same region: averaging correlated indicators cannot increase the
    # variance of the fraction.
    r = calibration_run(SBC_N, seed=3, fixed={"z0": 0.033, "theta0": 0.0, "s_extra_px": 0.1, "corr_length_px": 18.0},
                        spacing_px=12.0, max_steps=3000, target_tau=20.0, tau_rtol=0.05, nwalkers=8,
                        map_maxeval=1000)
    for lvl, p in (("68", 0.68), ("95", 0.95)):
        lo, hi = binomial_region(SBC_N, p)
        assert lo <= r["coverage_" + lvl] <= hi, r
        assert lo <= r["coverage_" + lvl + "_pooled"] <= hi, r
    assert r["fits_not_converged"] <= 1


# ----------------------------------------------------------------------------- sampling along D t + sigma0^2/2
def ks_limit(n_eff: float, alpha: float = 1e-3) -> float:
    """KS statistic a correct sampler exceeds with probability alpha, for n_eff independent draws."""
    return float(stats.kstwo.isf(alpha, max(int(n_eff), 1)))


def test_identified_coordinates_keep_the_prior_of_d_and_sigma0():
    # the prior alone, sampled in (ln(D t + sigma0^2/2), sigma0, h): with the Jacobian of the
    # change of coordinates the draws are the prior of D and sigma0 (without it, D's marginal
    # would be weighted by tau / (t D), off by far more than the KS limit)
    from pipeline.infer.identified import IdentifiedParameterSet

    base = ParameterSet([Parameter("D", "m^2/s", 1.5e-10, 2e-9, "loguniform", scale="log"),
                         Parameter("sigma0", "m", 2e-4, 8e-3, "uniform"),
                         Parameter("h", "m", 0.025, 0.035, "normal", mu=0.03, sigma=0.002)])
    ps = IdentifiedParameterSet(base, 86400.0)
    z = ps.from_dict({"D": 5e-10, "sigma0": 3e-3, "h": 0.03})
    assert ps.to_dict(z) == pytest.approx({"D": 5e-10, "sigma0": 3e-3, "h": 0.03}, rel=1e-12)
    post = sample_posterior(ps.log_prior, ps, z, progress=False, seed=5, max_steps=20000, tau_rtol=0.05)
    s = post.summary
    assert s["converged"], s["reason"]
    D, sigma0, h = post.samples.T
    cdf = {"D": lambda x: np.log(x / 1.5e-10) / np.log(2e-9 / 1.5e-10),
           "sigma0": lambda x: (x - 2e-4) / (8e-3 - 2e-4),
           "h": lambda x: stats.truncnorm.cdf(x, -2.5, 2.5, loc=0.03, scale=0.002)}
    for name, x in (("D", D), ("sigma0", sigma0), ("h", h)):
        ks = stats.kstest(x, cdf[name]).statistic
        assert ks < ks_limit(s["parameters"][name]["ess"]), (name, ks, s["parameters"][name]["ess"])
    # the same test catches a prior without the Jacobian: reweight the draws by 1 / |J|
    w = 1.0 / np.exp([ps.log_jacobian(ps.from_dict({"D": a, "sigma0": b, "h": c})) for a, b, c in post.samples])
    idx = np.random.default_rng(0).choice(len(D), size=len(D), p=w / w.sum())
    assert stats.kstest(D[idx], cdf["D"]).statistic > ks_limit(s["parameters"]["D"]["ess"])


def test_single_photo_with_sigma0_free_mixes_along_the_ridge():
    # one toy photo sees D and sigma0 only through tau = D t + sigma0^2/2: in the identified
    # coordinates the chain reaches 50 tau well inside the cap, tau comes out narrow around the
    # truth, and sigma0 follows its exact conditional given tau, the prior along the ridge:
    # p(sigma0 | tau) ~ p_D(D) |dD/dtau| p(sigma0) ~ 1 / (tau - sigma0^2 / 2) for a loguniform D
    from pipeline.infer.fit import fit_map
    from pipeline.infer.identified import identified_summary, sampler_parameters
    from pipeline.infer.likelihood import CenterlineData, Likelihood, LogPosterior
    from pipeline.infer.toy_curves import ToyDiffusion, simulate_observation

    t = 86400.0
    m = ToyDiffusion(times=(t,))
    base = m.default_parameters({"s_extra_px": 0.1, "theta0": 0.002})
    truth = {"D": 5.2e-10, "sigma0": 0.003, "h": 0.030, "z0": 0.033, "theta0": 0.002, "s_extra_px": 0.1}
    obs = simulate_observation(m.toy, {**truth, "ell": m.ell(truth)}, np.random.default_rng(2), spacing_px=12.0,
                               corr_length_px=18.0)
    like = Likelihood([CenterlineData(obs.points, obs.sigma, obs.s)], m, correlation="ar1", corr_length_px=18.0)
    fit = fit_map(LogPosterior(base, like), base, n_starts=2, seed=0)
    ps = sampler_parameters(base, [t])
    assert ps.coordinates[0].startswith("ln(D t_ref")
    cov = ps.cov_from_base(np.asarray(fit.theta), np.asarray(fit.laplace_cov)) if fit.laplace_cov else None
    post = sample_posterior(LogPosterior(ps, like), ps, ps.from_base(np.asarray(fit.theta)), nwalkers=16,
                            progress=False, seed=1, max_steps=6000, tau_rtol=0.05,
                            start_sd=None if cov is None else np.sqrt(np.diag(cov)))
    s = post.summary
    assert s["converged"] and s["n_steps"] - s["burn_in"] > 50 * s["tau_max"], s["reason"]
    vals = dict(zip(post.names, post.samples.T))
    ident = identified_summary(vals, [t])
    tau_true = truth["D"] * t + truth["sigma0"] ** 2 / 2
    assert ident["name"] == "D t + sigma0^2/2" and ident["unit"] == "m^2"
    assert ident["q95"][0] < tau_true < ident["q95"][1]
    assert (ident["q95"][1] - ident["q95"][0]) / tau_true < 0.1  # a narrow combination ...
    sig = vals["sigma0"]
    assert np.ptp(sig) > 0.8 * (8e-3 - 2e-4)  # ... and sigma0 across its whole prior
    # the fit states the same combination: MAP and Laplace interval of ln tau (given sigma0) agree
    # with the posterior's to within the Monte Carlo and Laplace errors (a nearly Gaussian ln tau)
    from pipeline.infer.fit import identified_laplace_sd
    from pipeline.infer.identified import identified_from_fit

    fid = identified_from_fit(np.asarray(fit.theta), base, [t], identified_laplace_sd(fit, base, like, [t]))
    width = ident["q68"][1] - ident["q68"][0]
    assert abs(fid["median"] - ident["median"]) < 0.5 * width
    assert 0.7 < (fid["q68"][1] - fid["q68"][0]) / width < 1.4, (fid, ident)

    tau = ident["median"]
    grid = np.linspace(2e-4, 8e-3, 2001)
    dens = 1.0 / (tau - grid**2 / 2)
    dens[(tau - grid**2 / 2) / t < 1.5e-10] = 0.0  # D inside its prior bounds
    cdf = np.r_[0.0, np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(grid))]
    ks = stats.kstest(sig, lambda x: np.interp(x, grid, cdf / cdf[-1])).statistic
    assert ks < ks_limit(s["parameters"]["sigma0"]["ess"]), (ks, s["parameters"]["sigma0"]["ess"])


def test_identified_from_fit_carries_the_interval_to_later_photos():
    # at fixed sigma0 a change of D moves ln tau(t) by D t / tau(t) per unit ln D: the later photo's
    # Laplace sd of ln tau is the earliest one's times the ratio of those shares
    from pipeline.infer.identified import identified_from_fit, mixing_length_sq

    ps = ParameterSet([Parameter("D", "m^2/s", 1.5e-10, 2e-9, "loguniform", scale="log"),
                       Parameter("sigma0", "m", 2e-4, 8e-3, "uniform")])
    theta = ps.from_dict({"D": 5e-10, "sigma0": 4e-3})
    out = identified_from_fit(theta, ps, [172800.0, 86400.0], 0.01)
    assert out["t_s"] == 86400.0 and out["median"] == pytest.approx(5e-10 * 86400 + 8e-6, rel=1e-12)
    h = 1e-6
    dl = [math.log(mixing_length_sq(5e-10 * math.exp(h), 4e-3, t) / mixing_length_sq(5e-10, 4e-3, t)) / h
          for t in (86400.0, 172800.0)]
    later = next(p for p in out["per_photo"] if p["t_s"] == 172800.0)
    sd_later = math.log(later["q68"][1] / later["median"])
    assert sd_later == pytest.approx(0.01 * dl[1] / dl[0], rel=1e-5)
    assert math.log(out["q95"][1] / out["median"]) == pytest.approx(1.959964 * 0.01, rel=1e-6)
    assert identified_from_fit(theta, ps, [86400.0], None)["q68"] is None
