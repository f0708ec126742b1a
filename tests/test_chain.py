"""Parameter recovery through the whole chain: rrte simulate -> rrte extract -> rrte fit."""

import json
import math
import subprocess
import sys

import pytest
import yaml
from conftest import CONFIGS

TRUE_D = 4.6e-10


def _rrte(*args, cwd):
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    d = tmp_path_factory.mktemp("chain")
    cfg, _ = __import__("pipeline.config", fromlist=["read_yaml"]).read_yaml(CONFIGS / "bouncing_330.yaml")
    cfg["fit"] = {"parameters": {
        "D": {"prior": "loguniform", "lower": 1e-10, "upper": 2e-9, "scale": "log", "unit": "m^2/s"},
        "laser_dz": {"prior": "normal", "mu": 0.0, "sigma": 5e-4, "lower": -3e-3, "upper": 3e-3, "unit": "m"},
        "laser_tilt": {"prior": "normal", "mu": 0.0, "sigma": 2e-3, "lower": -1e-2, "upper": 1e-2, "unit": "rad"},
        "s_extra_px": {"prior": "loguniform", "lower": 1e-3, "upper": 2.0, "scale": "log", "unit": "px"}},
        "times": [cfg["medium"]["time"]]}
    (d / "exp.yaml").write_text(yaml.safe_dump(cfg))
    _rrte("simulate", "exp.yaml", "-o", "img.exr", "--photo", "photo.jpg", "--quiet", cwd=d)
    return d


@pytest.mark.parametrize("image", ["img.exr", "photo.jpg"])
def test_D_recovered_within_one_percent(experiment, image):
    d = experiment
    _rrte("extract", image, "-c", "exp.yaml", "-o", f"{image}.csv", cwd=d)
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "fit", f"{image}.csv", "-c", "exp.yaml", "-o",
                        f"{image}.fit.json"], cwd=d, capture_output=True, text=True)
    fit = json.loads((d / f"{image}.fit.json").read_text())
    assert r.returncode == 0 and fit["converged"], fit.get("reason")
    from pipeline.physics import index_table
    assert fit["index_table"] == index_table.builtin().record()  # the table the fit used
    D = fit["estimates"]["D"]
    assert abs(D / TRUE_D - 1) < 0.01
    # and the truth lies inside the (Laplace) 95 % interval of ln D
    sd = fit["laplace_sd"]["D"]
    assert abs(math.log(D / TRUE_D)) < 1.96 * sd, (D, sd)


def test_one_photo_posterior_with_cli_defaults():
    """Issue 5 for one photo-like photo (bench infer's one-photo path): the committed render
    extracted, fitted and sampled with the CLI's default optimizer and sampler settings. The chain
    must converge on its own criterion (> 50 tau, tau settled), and D must be within 1 % of the
    truth with the truth inside the 95 % interval; speed is reported by the bench, not tested."""
    from pipeline.workflow import bench

    # one process: the seeded chain is the pool's chain (test_sample's test_pool_gives_the_serial_chain;
    # here the same 3600 steps, tau and D median either way), and beside another pytest-xdist worker a
    # pool of os.cpu_count() = 2 only competes for the cores: 99 s wall, 79 s CPU with it against
    # 57 s, 55 s without (load 4-6, 2026-12-22)
    r = bench.bench_one_photo(workers=1)
    assert r["map_converged"] and r["posterior_converged"]
    assert r["posterior_steps"] > 50 * r["tau_max"]
    assert r["d_rel_error"] < 0.01 and r["d_ci95_contains_truth"]
    # 32 walkers x > 50 tau: the summary's effective sample size must be at least ~1600
    assert r["n_eff_min"] > 0.9 * r["nwalkers"] * 50
