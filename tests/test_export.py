"""``rrte export`` (the posterior as ArviZ InferenceData) and the sampler's progress log lines."""

from __future__ import annotations

import json
from pathlib import Path

import emcee
import numpy as np
import pytest
import yaml

from pipeline import cli
from pipeline.infer.fit import load_inference_config, write_json
from pipeline.infer.priors import ParameterSet
from pipeline.infer.sample import sample_posterior

ROOT = Path(__file__).resolve().parent.parent
TRUTH = {"D": 4.6e-10, "h0": 0.03}
SD = {"D": 0.05, "h0": 2e-4}  # of ln D and of h0


class GaussInternal:
    """A Gaussian log posterior in the sampler's coordinates (ln D, h0): known answer, no physics."""

    def __init__(self):
        self.mu = np.array([np.log(TRUTH["D"]), TRUTH["h0"]])
        self.sd = np.array([SD["D"], SD["h0"]])

    def __call__(self, x):
        return float(-0.5 * np.sum(((np.asarray(x) - self.mu) / self.sd) ** 2))


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    raw = yaml.safe_load((ROOT / "configs" / "bouncing_330.yaml").read_text())
    raw["fit"] = {"parameters": {
        "D": {"prior": "loguniform", "lower": 1e-10, "upper": 2e-9, "scale": "log", "unit": "m^2/s"},
        "h0": {"prior": "uniform", "lower": 0.02, "upper": 0.04, "unit": "m"}}}
    cfg = tmp / "exp.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    _, fs = load_inference_config(cfg)
    params = ParameterSet.from_config(fs["parameters"])
    h5, js = tmp / "posterior.h5", tmp / "posterior.json"
    start = np.array([np.log(TRUTH["D"]), TRUTH["h0"]])
    post = sample_posterior(GaussInternal(), params, start, nwalkers=8, backend_path=h5, max_steps=400,
                            check_every=100, progress=False, seed=3, start_sd=np.array([0.01, 1e-5]))
    write_json(js, post.summary)
    return {"cfg": cfg, "h5": h5, "json": js, "summary": post.summary, "params": params}


def test_export_opens_in_arviz_with_names_units_and_the_summary_samples(chain, tmp_path):
    az = pytest.importorskip("arviz")
    out = tmp_path / "posterior.nc"
    assert cli.main(["export", str(chain["h5"]), "-c", str(chain["cfg"]), "--summary", str(chain["json"]),
                     "-o", str(out)]) == 0
    idata = az.from_netcdf(out)
    post, summ = idata.posterior, chain["summary"]
    assert set(post.data_vars) == {"D", "h0"}
    assert post["D"].attrs["units"] == "m^2/s" and post["h0"].attrs["units"] == "m"
    burn = summ["burn_in"]
    assert post.sizes["chain"] == 8 and post.sizes["draw"] == summ["n_steps"] - burn
    assert post.attrs["burn_in"] == burn
    # the very samples of the backend, in physical units (D, not ln D), walkers as chains
    raw = emcee.backends.HDFBackend(str(chain["h5"]), read_only=True).get_chain()
    assert np.allclose(post["D"].values, np.exp(raw[burn:, :, 0]).T, rtol=1e-12)
    assert np.array_equal(post["h0"].values, raw[burn:, :, 1].T)
    assert idata.sample_stats["lp"].shape == (8, summ["n_steps"] - burn)
    # az.summary reads them; its means sit on the known Gaussian within their Monte Carlo error
    tab = az.summary(idata, var_names=["D", "h0"], round_to="none")
    for name, mean_true, sd_true in (("D", TRUTH["D"] * np.exp(SD["D"] ** 2 / 2), TRUTH["D"] * SD["D"]),
                                     ("h0", TRUTH["h0"], SD["h0"])):
        row = tab.loc[name]
        assert abs(row["mean"] - mean_true) < 5 * sd_true / np.sqrt(row["ess_bulk"]), (name, row["mean"])
        assert row["sd"] == pytest.approx(sd_true, rel=0.25)
        # and agree with rrte sample's own summary of the same chain
        assert row["mean"] == pytest.approx(summ["parameters"][name]["mean"], rel=0.02 if name == "D" else 1e-3)


def test_export_refuses_a_mismatched_config(chain, tmp_path):
    pytest.importorskip("arviz")
    raw = yaml.safe_load(chain["cfg"].read_text())
    raw["fit"]["parameters"]["sigma0"] = {"prior": "uniform", "lower": 0.0005, "upper": 0.004}
    bad = tmp_path / "three.yaml"
    bad.write_text(yaml.safe_dump(raw))
    out = tmp_path / "x.nc"
    assert cli.main(["export", str(chain["h5"]), "-c", str(bad), "-o", str(out)]) == 2
    assert not out.exists()


def test_sampling_without_progress_bar_logs_step_tau_and_acceptance(capsys, chain):
    params = chain["params"]
    start = np.array([np.log(TRUTH["D"]), TRUTH["h0"]])
    sample_posterior(GaussInternal(), params, start, nwalkers=8, max_steps=120, check_every=1000, progress=False,
                     seed=1, start_sd=np.array([0.01, 1e-5]), log_every_s=1e-9)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("rrte sample: step")]
    assert len(lines) == 120  # a line every step at this interval; the default is every 10 s
    assert lines[0].startswith("rrte sample: step 1/120") and lines[-1].startswith("rrte sample: step 120/120")
    assert "acceptance" in lines[-1] and "tau_max ~" in lines[-1] and "steps/s" in lines[-1]
    tau = float(lines[-1].split("tau_max ~ ")[1].split()[0])
    assert 1.0 < tau < 60.0  # a running estimate of a 2-D Gaussian's tau (a few tens of steps at most)
