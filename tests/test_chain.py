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
        "times": [cfg["medium"]["time"]],
        # the correction's uncertainty term renders the beam 8 more times: tests/test_offset_uncertainty.py
        "image_offset_uncertainty": {"realisations": 0}}
    (d / "exp.yaml").write_text(yaml.safe_dump(cfg))
    _rrte("simulate", "exp.yaml", "-o", "img.exr", "--photo", "photo.jpg", "--quiet", cwd=d)
    return d


def _fitted(d, image):
    """rrte extract + rrte fit of one image of the experiment (once per module): (exit code, fit JSON)."""
    out = d / f"{image}.fit.json"
    if not out.exists():
        _rrte("extract", image, "-c", "exp.yaml", "-o", f"{image}.csv", cwd=d)
        r = subprocess.run([sys.executable, "-m", "pipeline.cli", "fit", f"{image}.csv", "-c", "exp.yaml", "-o",
                            out.name], cwd=d, capture_output=True, text=True)
        (d / f"{image}.fit.rc").write_text(str(r.returncode))
    return int((d / f"{image}.fit.rc").read_text()), json.loads(out.read_text())


def test_fit_records_image_offsets_and_sample_applies_them(experiment):
    """rrte fit (fit.image_offsets on by default) writes the predicted image offsets per point;
    rrte sample --fit reads them: the corrected data are the CSV's points less offset x normal, and
    a fit whose offsets belong to other points is refused with a message, not a traceback."""
    import numpy as np

    from pipeline.infer import fit as fitmod
    from pipeline.infer import image_offset, offset_uncertainty

    d = experiment
    rc, fit = _fitted(d, "photo.jpg")
    assert rc == 0
    rec = fit["extra"]["image_offsets"]
    geom = image_offset.centerline_geometry(d / "photo.jpg.csv")
    (ph,) = rec["photos"]
    off = np.array([np.nan if v is None else v for v in ph["offset_px"]], float)
    assert len(off) == len(geom["s"]) and np.isfinite(off).mean() > 0.95
    assert ph["max_abs_px"] == pytest.approx(np.nanmax(np.abs(off)), abs=1e-5) and ph["max_abs_px"] < 0.5
    assert [r["round"] for r in rec["rounds"]] == [0, 1] and rec["seconds"] > 0
    # what sample applies: the CSV's points moved along the normal by -offset, in the fit's coordinates
    cfg, fs, params, like = fitmod.build_problem([d / "photo.jpg.csv"], d / "exp.yaml")
    raw = like.datasets[0].points.copy()
    image_offset.apply_record(rec, like.datasets, [d / "photo.jpg.csv"], cfg, fs["likelihood"]["coordinates"])
    moved = np.einsum("ij,ij->i", like.datasets[0].points - raw, geom["normal"])
    ok = np.isfinite(off)
    assert np.allclose(moved[ok], -off[ok], atol=2e-3)  # undistorted coordinates: the map's local scale
    assert like.datasets[0].offset_factor is None  # realisations: 0, no uncertainty term recorded
    # a record with the correction's uncertainty (pipeline.infer.offset_uncertainty) gives the data its term
    spec = {**offset_uncertainty.DEFAULTS, "realisations": 2}
    unc = offset_uncertainty.record([off[None, :] + [[0.01], [-0.02]]], [{}, {}], spec, [off])
    image_offset.apply_record(dict(rec, uncertainty=unc), like.datasets, [d / "photo.jpg.csv"], cfg,
                              fs["likelihood"]["coordinates"])
    U = like.datasets[0].offset_factor
    assert U.shape == (len(off), 2)
    # its columns are how the likelihood's own residuals move when the offsets move by +0.01 px
    theta = params.to_dict(np.asarray(fit["theta"], float))
    r0 = like.residuals(theta, 0)[0]
    moved_rec = dict(rec, photos=[dict(ph, offset_px=[None if v is None else v + 0.01 for v in ph["offset_px"]])])
    image_offset.apply_record(moved_rec, like.datasets, [d / "photo.jpg.csv"], cfg, fs["likelihood"]["coordinates"])
    dr = like.residuals(theta, 0)[0] - r0
    assert np.quantile(np.abs(dr - np.sqrt(2) * U[:, 0])[ok], 0.99) < 5e-4, np.abs(dr - np.sqrt(2) * U[:, 0])[ok].max()
    bad = dict(fit, extra=dict(fit["extra"], image_offsets=dict(rec, photos=[dict(ph, s_px=ph["s_px"][:-1])])))
    (d / "bad.fit.json").write_text(json.dumps(bad))
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "sample", "photo.jpg.csv", "-c", "exp.yaml", "-o",
                        "bad.h5", "--fit", "bad.fit.json", "--max-steps", "10", "--no-progress"],
                       cwd=d, capture_output=True, text=True)
    assert r.returncode == 2 and "image_offsets of photo 0 were computed for other points" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_report_residual_correlation_is_of_the_corrected_points(experiment):
    """rrte report's residual correlation whitens the residuals the fit fitted: the CSV's points less
    the image offsets fit.json records (issue 17; of the raw CSV points it read x1.67 on lab_series
    where the fitted residuals give x0.96)."""
    import types

    import numpy as np

    from pipeline.infer import fit as fitmod
    from pipeline.infer import image_offset
    from pipeline.infer.residuals import NOISE_PARAMETERS, residual_correlation
    from pipeline.workflow import report

    d = experiment
    rc, fit = _fitted(d, "photo.jpg")
    assert rc == 0
    cfg, fs, params, like = fitmod.build_problem([d / "photo.jpg.csv"], d / "exp.yaml")
    theta = params.to_dict(np.asarray(fit["theta"], float))
    photos = [types.SimpleNamespace(centerline=types.SimpleNamespace(path=d / "photo.jpg.csv"),
                                    map_curve=np.asarray(like.forward(theta, 0)))]
    coords = fs["likelihood"]["coordinates"]
    n_fit = sum(n not in NOISE_PARAMETERS for n in params.names)  # s_extra_px is the noise's

    def kappa():
        trip = [(*like.residuals(theta, 0)[:2], like.datasets[0].s)]
        return residual_correlation(trip, fit["extra"]["likelihood"], s_extra=theta.get("s_extra_px", 0.0),
                                    n_fitted=n_fit)["kappa"]

    raw = kappa()
    image_offset.apply_record(fit["extra"]["image_offsets"], like.datasets, [d / "photo.jpg.csv"], cfg, coords)
    corrected = kappa()
    got = report._residual_correlation(photos, fit, theta, params.names, [], coords, like.window, cfg)
    assert got["kappa"] == pytest.approx(corrected, rel=1e-9)
    assert abs(corrected - raw) > 0.05  # the photo's offsets are not negligible (1.21 raw, 0.89 corrected)


@pytest.mark.parametrize("image", ["img.exr", "photo.jpg"])
def test_D_recovered_within_one_percent(experiment, image):
    d = experiment
    rc, fit = _fitted(d, image)
    assert rc == 0 and fit["converged"], fit.get("reason")
    from pipeline.physics import index_table
    assert fit["index_table"] == index_table.builtin().record()  # the table the fit used
    D = fit["estimates"]["D"]
    assert abs(D / TRUE_D - 1) < 0.01
    # and the truth lies inside the (Laplace) 95 % interval of ln D
    sd = fit["laplace_sd"]["D"]
    assert abs(math.log(D / TRUE_D)) < 1.96 * sd, (D, sd)


def test_one_photo_posterior_with_cli_defaults():
    """Issue 5 for one photo-like photo (bench infer's one-photo path, sigma0 free as a user with
    one photo has it): the committed render extracted, fitted and sampled with the CLI's default
    optimizer and sampler settings, in the coordinates ``rrte sample`` uses for one photo
    (ln(D t + sigma0^2/2), sigma0, ...; docs/single_photo.md). The chain must converge on its own
    criterion (> 50 tau, tau settled); what one photo measures, tau = D t + sigma0^2/2, must be
    within 1 % of the truth with the truth inside its 95 % interval, and D's 95 % interval (the
    prior of sigma0 mapped through the ridge) must contain the truth; speed is reported by the
    bench, not tested."""
    from pipeline.workflow import bench

    # sigma0 free rather than fixed at its truth (issue 15): the same CLI defaults, and the chain
    # converges after 2100 steps instead of 3600 (docs/single_photo.md), 41 s CPU for this test
    # instead of 72 s (2026-12-22, load ~9). With sigma0 known, tau within 1 % would be D within
    # 1.1 % (D t is 91 % of tau here); D itself is recovered within 1 % by test_D_recovered_within_one_percent.
    # One process: the seeded chain is the pool's chain (test_sample's test_pool_gives_the_serial_chain),
    # and beside another pytest-xdist worker a pool of os.cpu_count() = 2 only competes for the cores
    # (99 s wall, 79 s CPU with it against 57 s, 55 s without, sigma0 fixed, load 4-6, 2026-12-22)
    r = bench.bench_one_photo(workers=1, sigma0_free=True)
    assert r["map_converged"] and r["posterior_converged"]
    assert r["sampler_coordinates"] is not None  # sampled along the ridge, as rrte sample does
    assert r["posterior_steps"] > 50 * r["tau_max"]
    assert r["identified_rel_error"] < 0.01 and r["identified_q95_contains_truth"], r["identified"]
    assert r["d_ci95_contains_truth"], (r["d_ci95"], r["d_true"])
    # 32 walkers x > 50 tau: the summary's effective sample size must be at least ~1600
    assert r["n_eff_min"] > 0.9 * r["nwalkers"] * 50
