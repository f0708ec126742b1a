"""Tests of pipeline.infer.fit and pipeline.infer.priors: recovery on the toy model, bad input, honest status."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.errors import InputError
from pipeline.infer.fit import (
    GLOBAL_ALGS,
    NOISE_AVERAGE,
    NOISE_ROUNDS,
    NOISE_RTOL,
    _noise_step,
    build_problem,
    fit_map,
    fit_with_correlation,
    read_centerline_csv,
    write_centerline_csv,
)
from pipeline.infer.likelihood import CenterlineData, Likelihood, LogPosterior
from pipeline.infer.priors import Parameter, ParameterSet
from pipeline.infer.toy_curves import ToyBounce, ToyDiffusion, simulate_observation

ROOT = Path(__file__).resolve().parent.parent
TRUTH = {"ell": math.sqrt(2 * 4.6e-10 * 86400.0), "h": 0.030, "z0": 0.033, "theta0": 0.002, "s_extra_px": 0.1}
LAM = 18.0


def fisher_covariance(like: Likelihood, params: ParameterSet, theta: dict) -> np.ndarray:
    """Inverse Fisher information (physical units) of the AR(1) Gaussian model, plus normal priors.

    J = d r / d theta by central differences of the residuals; F = J^T C^-1 J with the AR(1)
    covariance C_ij = sqrt(v_i v_j) exp(-|s_i - s_j| / lambda), built densely here (independent of
    the O(N) recursion in the likelihood).
    """
    r0, sig, _ = like.residuals(theta, 0)
    v = sig**2 + theta["s_extra_px"] ** 2
    s = like.datasets[0].s
    C = np.sqrt(np.outer(v, v)) * np.exp(-np.abs(s[:, None] - s[None, :]) / LAM)
    names = params.names
    J = np.empty((len(r0), len(names)))
    for k, n in enumerate(names):
        h = 1e-4 * (params[n].upper - params[n].lower)
        tp, tm = dict(theta), dict(theta)
        tp[n] += h
        tm[n] -= h
        J[:, k] = (like.residuals(tp, 0)[0] - like.residuals(tm, 0)[0]) / (2 * h)
    F = J.T @ np.linalg.solve(C, J)
    for k, n in enumerate(names):
        if params[n].prior == "normal":
            F[k, k] += 1 / params[n].sigma ** 2
    return np.linalg.inv(F)


@pytest.fixture(scope="module")
def toy_fit():
    m = ToyBounce()
    params = m.default_parameters(fixed={"s_extra_px": TRUTH["s_extra_px"]})
    obs = simulate_observation(m, TRUTH, np.random.default_rng(11), corr_length_px=LAM)
    like = Likelihood([CenterlineData(obs.points, obs.sigma, obs.s)], m, correlation="ar1", corr_length_px=LAM)
    res = fit_map(LogPosterior(params, like), params, seed=3)
    return m, params, like, res


def test_recovers_truth_within_fisher_errors(toy_fit):
    m, params, like, res = toy_fit
    assert res.converged, res.reason
    cov = fisher_covariance(like, params, TRUTH)
    sd = np.sqrt(np.diag(cov))
    for k, n in enumerate(params.names):
        # 4 sigma: a correct estimator fails this with probability 6e-5 per parameter
        assert abs(res.estimates[n] - TRUTH[n]) < 4 * sd[k], (n, res.estimates[n], TRUTH[n], sd[k])
    # the fit's Laplace sd (finite-difference Hessian at the MAP, internal coordinates: ln ell)
    # matches the Fisher sd at the truth; for a nearly linear model observed and expected
    # information agree to a few %, 25 % leaves room for the Hessian's finite differences
    for k, n in enumerate(params.names):
        lap = res.laplace_sd[n] * (res.estimates[n] if params[n].scale == "log" else 1.0)
        assert 0.75 < lap / sd[k] < 1.33, (n, lap, sd[k])
    # the MAP is at least as probable as the truth (it is the maximum)
    assert res.log_posterior >= LogPosterior(params, like)(params.from_dict(TRUTH)) - 1e-6


@pytest.mark.parametrize("alg", GLOBAL_ALGS)
def test_every_global_algorithm_reaches_the_map(toy_fit, alg):
    m, params, like, ref = toy_fit
    res = fit_map(LogPosterior(params, like), params, global_alg=alg, local_alg="LN_BOBYQA", n_starts=2, seed=1)
    assert res.converged and res.algorithm["global"] == alg
    # same optimum: within 0.05 in log posterior (a tenth of what one standard deviation costs)
    assert abs(res.objective - ref.objective) < 0.05


def test_tiny_maxeval_is_reported_as_not_converged(toy_fit, tmp_path):
    m, params, like, _ = toy_fit
    res = fit_map(LogPosterior(params, like), params, maxeval=30, n_starts=1)
    assert not res.converged
    assert res.estimates is None  # never a number presented as an estimate
    assert "MAXEVAL" in res.reason or "MAXEVAL" in res.status["local"]["name"]
    out = tmp_path / "fit.json"
    res.write_json(out)
    data = json.loads(out.read_text())
    assert data["converged"] is False and data["estimates"] is None and data["reason"]
    for key in ("bounds", "objective", "algorithm", "evaluations", "time_s", "status"):
        assert key in data
    assert not list(tmp_path.glob(".fit.json.*"))  # no temporary left behind


def test_bounds_excluding_prior_mass():
    with pytest.raises(InputError, match=r"fit.parameters.z0: bounds \[0.05, 0.06\] exclude the prior's mass \(mean 0.033, sd 0.001\)"):
        ParameterSet.from_config({"z0": {"prior": "normal", "mu": 0.033, "sigma": 0.001, "lower": 0.05, "upper": 0.06}})
    # lognormal: the message gives the distribution's own mean and sd
    with pytest.raises(InputError, match="exclude the prior's mass"):
        ParameterSet.from_config({"D": {"prior": "lognormal", "mu": 4.6e-10, "sigma": 0.1, "lower": 1e-9, "upper": 2e-9}})
    # a bound cutting the tail is fine
    ps = ParameterSet.from_config({"z0": {"prior": "normal", "mu": 0.033, "sigma": 0.001, "lower": 0.0325, "upper": 0.04}})
    assert ps.ndim == 1
    for bad, msg in [({"lower": 1, "upper": 0}, "below upper"), ({"lower": 0, "upper": 1, "prior": "normal"}, "needs both"),
                     ({"lower": 0, "upper": 1, "scale": "log"}, "lower > 0"), ({"lower": 0, "upper": 1, "fixed": 2}, "outside"),
                     ({"lower": 0, "upper": 1, "foo": 2}, "unknown key 'foo'"), ({"upper": 1}, "missing required key 'lower'")]:
        with pytest.raises(InputError, match=msg):
            ParameterSet.from_config({"a": bad})


def test_parameter_set_prior_and_mapping():
    p = [Parameter("a", "m", 1.0, 4.0, "loguniform", scale="log"),
         Parameter("b", "", -1.0, 1.0, "normal", mu=0.2, sigma=0.5),
         Parameter("c", "", 0.0, 1.0, fixed=0.5)]
    ps = ParameterSet(p)
    assert ps.names == ["a", "b"] and ps.ndim == 2
    x = ps.from_dict({"a": 2.0, "b": 0.1})
    assert x[0] == pytest.approx(math.log(2.0))
    assert ps.to_dict(x) == pytest.approx({"a": 2.0, "b": 0.1, "c": 0.5})
    # density of ln a under a loguniform prior is flat: 1 / ln(4); b: truncated normal
    from scipy import stats
    ref_b = stats.truncnorm.logpdf(0.1, (-1 - 0.2) / 0.5, (1 - 0.2) / 0.5, loc=0.2, scale=0.5)
    assert ps.log_prior(x) == pytest.approx(-math.log(math.log(4.0)) + ref_b, rel=1e-12)
    assert ps.log_prior(np.array([math.log(5.0), 0.0])) == -math.inf
    draws = ps.physical(ps.sample_prior(20000, 0))
    # loguniform median sqrt(1 * 4) = 2; 4 sd of the sample median (~1.2 / (2 f sqrt n)) ~ 0.02
    assert np.median(draws[:, 0]) == pytest.approx(2.0, abs=0.04)
    assert np.all((draws[:, 1] >= -1) & (draws[:, 1] <= 1))


def write_csv(path, obs):
    write_centerline_csv(path, obs.to_columns())


def test_centerline_csv_errors(tmp_path):
    f = tmp_path / "c.csv"
    f.write_text("")
    with pytest.raises(InputError, match=r"c.csv: empty centerline file"):
        read_centerline_csv(f)
    f.write_text("s_px,x_px,y_px,x_undist_px,y_undist_px,sx_px,sy_px,width_px,intensity,flags\n")
    with pytest.raises(InputError, match="header but no points"):
        read_centerline_csv(f)
    good = "0,1,2,1,2,0.5,0.5,3,1,0\n1,2,2,2,2,0.5,0.5,3,1,0\n2,3,2,3,2,0.5,0.5,3,1,0\n"
    f.write_text("s_px,x_px,y_px,x_undist_px,y_undist_px,sx_px,sy_px,width_px,intensity,flags\n" + good + "3,4,2,4,2,0.5\n")
    with pytest.raises(InputError, match=r"c.csv:5: expected 10 comma-separated values, got 6"):
        read_centerline_csv(f)
    f.write_text("s_px,x_px,y_px,x_undist_px,y_undist_px,sx_px,sy_px,width_px,intensity,flags\n" + good + "3,abc,2,4,2,0.5,0.5,3,1,0\n")
    with pytest.raises(InputError, match=r"c.csv:5: column x_px = 'abc' is not a number"):
        read_centerline_csv(f)
    f.write_text("s_px,x_px,y_px\n0,1,2\n")
    with pytest.raises(InputError, match=r"c.csv:1: header lacks column 'x_undist_px'"):
        read_centerline_csv(f)
    with pytest.raises(InputError, match="not found"):
        read_centerline_csv(tmp_path / "missing.csv")


def make_config(tmp_path, fit_section) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "bouncing_330.yaml").read_text())
    cfg["fit"] = fit_section
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


TOY_FIT_SECTION = {
    "parameters": {
        "ell": {"prior": "loguniform", "lower": 0.004, "upper": 0.014, "scale": "log", "unit": "m"},
        "h": {"prior": "uniform", "lower": 0.025, "upper": 0.035, "unit": "m"},
        "z0": {"prior": "normal", "mu": 0.033, "sigma": 0.001, "lower": 0.029, "upper": 0.037, "unit": "m"},
        "theta0": {"prior": "normal", "mu": 0.0, "sigma": 0.01, "lower": -0.03, "upper": 0.03, "unit": "rad"},
        "s_extra_px": {"prior": "loguniform", "lower": 0.02, "upper": 1.0, "scale": "log", "unit": "px"},
    },
    "likelihood": {"correlation": "ar1"},
}


def test_cli_path_with_toy_forward_time_series(tmp_path):
    # two photos of the same toy experiment, through the CSV files and the config the CLI reads
    m = ToyBounce()
    paths = []
    for k in range(2):
        obs = simulate_observation(m, TRUTH, np.random.default_rng(20 + k), corr_length_px=LAM)
        p = tmp_path / f"c{k}.csv"
        write_csv(p, obs)
        paths.append(p)
    cfgp = make_config(tmp_path, TOY_FIT_SECTION)
    cfg, fs, params, like = build_problem(paths, cfgp, forward=m)
    assert like.correlation == "ar1" and len(like.datasets) == 2
    res = fit_with_correlation(like, params, n_starts=2, maxeval=4000, seed=0)
    assert res.converged, res.reason
    assert "first_stage" in res.extra  # correlation length estimated from a first, independent-points fit
    lam = res.extra["likelihood"]["corr_length_px"]
    assert all(3 < c < 60 for c in lam)
    # the noise settings the fit used are a fixed point: estimated again at its optimum they move
    # by less than the rule that stopped the rounds
    used = {n: res.extra["likelihood"][n] for n in ("corr_length_px", "sigma_scale")}
    like.corr_length_px = like.sigma_scale = None
    again = like.estimate_noise(res.last_point)
    for n in used:
        assert np.all(np.abs(np.log(np.divide(again[n], used[n]))) < NOISE_RTOL), (n, again, used)
    assert 1 <= res.extra["noise_rounds"] < NOISE_ROUNDS
    # D to within 5 Laplace sd of the truth (ell in log coordinates)
    assert abs(math.log(res.estimates["ell"] / TRUTH["ell"])) < 5 * res.laplace_sd["ell"]


def test_config_fit_section_errors(tmp_path):
    bad = json.loads(json.dumps(TOY_FIT_SECTION))
    bad["likelihood"]["correlation"] = "ar2"
    with pytest.raises(InputError, match=r"fit.likelihood.correlation = 'ar2' must be one of ar1, thin, none"):
        build_problem([], make_config(tmp_path, bad), forward=ToyBounce())
    bad = json.loads(json.dumps(TOY_FIT_SECTION))
    bad["optimizer"] = {"algo": "x"}
    with pytest.raises(InputError, match="unknown key 'algo' in fit.optimizer"):
        build_problem([], make_config(tmp_path, bad), forward=ToyBounce())


def test_time_series_of_different_experiments(tmp_path):
    m = ToyBounce()
    paths = []
    for k, name in enumerate(["tank_a", "tank_b"]):
        p = tmp_path / f"c{k}.csv"
        write_csv(p, simulate_observation(m, TRUTH, k))
        (tmp_path / f"c{k}.csv.json").write_text(json.dumps({"config": {"name": name}}))
        paths.append(p)
    with pytest.raises(InputError, match="belongs to experiment 'tank_b'.*one experiment"):
        build_problem(paths, make_config(tmp_path, TOY_FIT_SECTION), forward=m)


def test_elapsed_times_from_exif_in_the_sidecars(tmp_path):
    from pipeline.infer.fit import elapsed_times
    paths = []
    for k, stamp in enumerate(["2024-03-02T09:00:00", "2024-03-02T21:00:00"]):
        p = tmp_path / f"c{k}.csv"
        p.write_text("s_px\n")
        (tmp_path / f"c{k}.json").write_text(json.dumps({"image": {"capture_time": stamp}}))
        paths.append(p)
    assert elapsed_times(paths, "2024-03-01T09:00:00") == [86400.0, 129600.0]
    with pytest.raises(InputError, match="before fit.start_time"):
        elapsed_times(paths, "2024-03-02T10:00:00")
    (tmp_path / "c1.json").write_text(json.dumps({"image": {"capture_time": None}}))
    with pytest.raises(InputError, match="no capture time"):
        elapsed_times(paths, "2024-03-01T09:00:00")


def test_schema_enums_are_the_choices_the_code_accepts():
    # configs/schema.json is the single source of the fit section; the code's own lists of choices
    # (which name the allowed values in its error messages) must be the schema's
    from pipeline import config
    from pipeline.infer import fit, likelihood, priors

    fs = config.schema()["properties"]["fit"]["properties"]
    par = fs["parameters"]["additionalProperties"]["properties"]
    assert fit.FIT_SCHEMA is config.schema()["properties"]["fit"]
    assert tuple(fs["optimizer"]["properties"]["global"]["enum"]) == fit.GLOBAL_ALGS
    assert tuple(fs["optimizer"]["properties"]["local"]["enum"]) == fit.LOCAL_ALGS
    assert tuple(fs["likelihood"]["properties"]["noise"]["enum"]) == likelihood.NOISE
    assert tuple(fs["likelihood"]["properties"]["correlation"]["enum"]) == likelihood.CORRELATION
    assert tuple(par["prior"]["enum"]) == priors.PRIORS and tuple(par["scale"]["enum"]) == priors.SCALES


@pytest.mark.parametrize("slope", [-1.5, -0.8, 0.85])
def test_noise_step_reaches_the_fixed_point_where_plain_iteration_does_not(slope):
    # a linear re-estimate map g(x) = x* + slope (x - x*): plain iteration x <- g(x) diverges in an
    # oscillation (slope -1.5), oscillates slowly (-0.8) or creeps (0.85); from a factor e away
    # none of them settles (re-estimate within NOISE_RTOL) in NOISE_ROUNDS rounds, the
    # damped/extrapolated steps do, at the fixed point
    star = np.array([math.log(20.0), math.log(1.5)])

    def g(x):
        return star + slope * (x - star)

    x = star + 1.0
    for _ in range(NOISE_ROUNDS):
        x = g(x)
    assert np.max(np.abs(g(x) - x)) > NOISE_RTOL
    x, d_prev, damping = star + 1.0, None, np.ones(2)
    for _ in range(NOISE_ROUNDS):
        d = g(x) - x
        if np.max(np.abs(d)) < NOISE_RTOL:
            break
        x = x + _noise_step(d, d_prev, damping)
        d_prev = d
    assert np.max(np.abs(g(x) - x)) < NOISE_RTOL, (slope, x, star)
    assert np.max(np.abs(x - star)) < NOISE_RTOL / abs(1 - slope)


def misfit_photo(corr_length_px: float = 5.0, amp_px: float = 1.0, wave_px: float = 200.0, seed: int = 1):
    """A single toy photo with sigma0 free whose curve the model cannot follow: a wave of
    ``amp_px`` along the beam on top of AR(1) noise (what an inexact camera leaves)."""
    m = ToyDiffusion()
    truth = {"D": 5.2e-10, "sigma0": 0.003, "h": 0.030, "z0": 0.033, "theta0": 0.002, "s_extra_px": 0.1}
    obs = simulate_observation(m.toy, {**truth, "ell": m.ell(truth)}, np.random.default_rng(seed),
                               corr_length_px=corr_length_px)
    tang = np.gradient(obs.truth_points, axis=0)
    tang /= np.linalg.norm(tang, axis=1)[:, None]
    normal = np.column_stack((-tang[:, 1], tang[:, 0]))
    pts = obs.points + (amp_px * np.sin(2 * np.pi * obs.s / wave_px))[:, None] * normal
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    return m, CenterlineData(pts, obs.sigma, s, name="misfit")


def test_oscillating_noise_settings_still_give_estimates(tmp_path):
    # With the 'thin' likelihood the fit is a step function of the correlation length (the
    # thinning step), and on this photo the plain alternation of fit and estimate cycled between
    # (31 px, 2.04) and (37 px, 2.17) for all 10 rounds: rrte fit used to report estimates: null
    m, data = misfit_photo()
    params = m.default_parameters()
    like = Likelihood([data], m, correlation="thin", corr_length_px=None, sigma_scale=None)
    res = fit_with_correlation(like, params, n_starts=2, maxeval=1500, seed=0)
    assert res.converged and res.estimates is not None, res.reason
    hist = res.extra["noise_history"]
    d = np.array([[math.log(h["estimate"]["corr_length_px"][0] / h["used"]["corr_length_px"][0])] for h in hist])
    assert np.any(d[1:] * d[:-1] < 0)  # the re-estimate overshot: an oscillation
    if res.extra.get("warnings"):
        # it did not settle: the settings are the geometric mean of the last rounds, said in a warning
        assert res.extra["noise_rounds"] == NOISE_ROUNDS and "did not settle" in res.reason
        tail = hist[-NOISE_AVERAGE:]
        for name in ("corr_length_px", "sigma_scale"):
            vals = [h[k][name][0] for h in tail for k in ("used", "estimate")]
            assert like.settings()[name][0] == pytest.approx(math.exp(np.mean(np.log(vals))), rel=1e-12)
    else:
        assert res.extra["noise_rounds"] < NOISE_ROUNDS
    out = tmp_path / "fit.json"
    res.write_json(out)
    saved = json.loads(out.read_text())
    assert saved["estimates"] is not None and saved["extra"].get("warnings") == res.extra.get("warnings")


def test_noise_rounds_that_never_settle_end_with_averaged_settings(monkeypatch):
    # the rule that ends every run: with too few rounds to settle, a last fit at the averaged
    # settings, a warning, and estimates
    import pipeline.infer.fit as fitmod

    monkeypatch.setattr(fitmod, "NOISE_ROUNDS", 2)
    m, data = misfit_photo(amp_px=2.0, wave_px=400.0, seed=0)
    params = m.default_parameters()
    like = Likelihood([data], m, correlation="ar1", corr_length_px=None, sigma_scale=None)
    res = fitmod.fit_with_correlation(like, params, n_starts=1, maxeval=1500, seed=0)
    assert res.converged and res.estimates is not None, res.reason
    assert res.extra["noise_rounds"] == 2 and len(res.extra["warnings"]) == 1
    assert "did not settle in 2 rounds" in res.extra["warnings"][0] and "warning:" in res.reason
    hist = res.extra["noise_history"]
    for name in ("corr_length_px", "sigma_scale"):
        vals = [h[k][name][0] for h in hist for k in ("used", "estimate")]
        assert like.sigma_scale is not None and like.settings()[name][0] == pytest.approx(
            math.exp(np.mean(np.log(vals))), rel=1e-12)
