"""The fit's forward model against the renderer's independent ground truth."""

import numpy as np
import pytest

from pipeline import camera as cammod, config, fit, forward, scene as sc, truth
from pipeline.errors import InputError
from pipeline.likelihood import CenterlineData, Likelihood, LogPosterior
from pipeline.priors import ParameterSet

from conftest import CONFIGS


@pytest.fixture(scope="module")
def cfg():
    return config.load(CONFIGS / "bouncing_330.yaml")


def test_projection_matches_newton_on_full_3d_camera_rays(cfg):
    fm = forward.build_forward_model(cfg)
    X, liquid = fm.beam_points({}, 0)
    px = fm.project(X, liquid)
    scene = sc.tank_scene(cfg, liquid=liquid, extra_points=np.array([fm.cam.center]))
    idx = np.linspace(0, len(X) - 1, 7).astype(int)
    for i in idx:
        u, miss, _ = truth.project_refracted(scene, fm.cam, X[i])
        # two independent solvers (1D height ODE + closed-form glass vs the 3D DP45 tracer)
        assert miss < 1e-9 and np.abs(px[i] - u).max() < 1e-3
    # and refraction in the liquid matters: the pinhole projection is pixels away
    assert np.abs(fm.cam.project(X[idx]) - px[idx]).max() > 3.0


def test_densify_error_is_the_cubic_interpolation_bound():
    # a circle of radius R sampled uniformly in arc length: x = R sin(s/R), y = R (1 - cos(s/R));
    # every derivative is bounded by R^(1-k), so one midpoint pass errs by <= (5/128) h^4 / R^3
    R, h = 0.3, 0.02
    s = np.arange(0.0, 0.5 + 1e-12, h)
    circle = np.c_[R * np.sin(s / R), R * (1 - np.cos(s / R))]
    dense = forward.densify(circle, 1)
    assert len(dense) == 2 * len(circle) - 1
    err = np.abs(np.hypot(dense[:, 0], dense[:, 1] - R) - R)
    bound = 5 / 128 * h**4 / R**3
    assert err.max() < bound and err[1::2].max() > bound / 100  # the bound is tight, not vacuous
    np.testing.assert_array_equal(dense[::2], circle)  # the given points are kept exactly


def test_fast_polyline_matches_an_exact_fine_projection(cfg):
    """What the likelihood sees (exact projections every 4 mm, two midpoint passes, 6 RK4 steps a
    camera ray) against exact projections every 0.25 mm (64 RK4 steps, Newton to 1e-12 m)."""
    from pipeline.synthetic_beam import distance_to_polyline

    ref = forward.ForwardModel(cfg, spacing=0.25e-3, densify=0)
    ref.RAY_STEPS, ref.NEWTON_TOL = 64, 1e-12
    fine = ref({}, 0)
    fast = forward.build_forward_model(cfg)({}, 0)
    d, _ = distance_to_polyline(fine, fast)
    # a bias far below the extraction's accuracy on clean renders (0.016 px RMS): the likelihood
    # compares ~1000 points with the curve, so a one-sided chord error would add up
    assert np.abs(d).max() < 0.01 and np.sqrt(np.mean(d**2)) < 0.002


def test_polyline_starts_and_ends_on_the_liquid_faces(cfg):
    fm = forward.build_forward_model(cfg)
    X, _ = fm.beam_points({}, 0)
    assert X[0, 0] == pytest.approx(0.0, abs=1e-12)  # enters through the side wall at x = 0
    assert np.min(X[:, 2]) == pytest.approx(0.0, abs=1e-12)  # touches the bottom at the bounce


def test_recovers_D_from_the_renderers_ground_truth(cfg):
    """Observations = the renderer's truth projection (3D ODE tracer + Newton on camera rays)
    plus noise; the fit (exact stratified solver + fast projection) must find D."""
    cam = cammod.camera_from_config(cfg["camera"])
    scene = sc.tank_scene(cfg, extra_points=np.array([cam.center]))
    gt = truth.ground_truth(cfg, scene, cam, spacing=2e-3)
    vis = np.array(gt["visible"])
    px = np.array(gt["beam_px"])[vis]
    X = np.array(gt["beam_xyz_m"])[vis]
    px = px[X[:, 2] > 0.002]
    sig = 0.05
    obs = px + np.random.default_rng(1).normal(0, sig, px.shape)
    s = np.r_[0, np.cumsum(np.hypot(*np.diff(obs, axis=0).T))]
    data = CenterlineData(obs, np.full(len(obs), sig), s, "truth")
    params = ParameterSet.from_config({
        "D": {"prior": "loguniform", "lower": 1e-10, "upper": 2e-9, "scale": "log"},
        "laser_dz": {"prior": "normal", "mu": 0.0, "sigma": 5e-4, "lower": -3e-3, "upper": 3e-3},
        "s_extra_px": {"prior": "loguniform", "lower": 1e-3, "upper": 2.0, "scale": "log"}})
    like = Likelihood([data], forward.build_forward_model(cfg), correlation="none")
    res = fit.fit_map(LogPosterior(params, like), params, n_starts=2, maxeval=1500, seed=0)
    assert res.converged
    D = res.estimates["D"]
    # with 0.05 px noise on ~200 points the Laplace sd of D is ~1e-4 relative; 1e-3 is the
    # issue's 1 % target with a margin for the two solvers' ~1e-4 px disagreement
    assert D == pytest.approx(4.6e-10, rel=1e-3)


def test_non_sucrose_models_are_refused(cfg):
    bad = dict(cfg, medium=dict(cfg["medium"], model="sech"))
    with pytest.raises(InputError, match="sucrose profile"):
        forward.build_forward_model(bad)


def test_free_form_spline_profile_reproduces_a_physical_profile(cfg):
    """Model checking: the monotone free-form n(z), with its knots set from the physical profile,
    predicts the physical beam to within the PCHIP interpolation error."""
    import copy

    phys = forward.build_forward_model(cfg)
    z, n = phys.profile({}, 0)
    c2 = copy.deepcopy(cfg)
    c2["fit"] = {"profile": "spline", "spline_knots": 33, "parameters": {}}
    free = forward.build_forward_model(c2)
    zk = np.linspace(0, cfg["tank"]["liquid_height"], 33)
    nk = np.interp(zk, z, n)
    theta = {"spline_n_top": nk[-1], **{f"spline_dn_{j}": nk[j] - nk[j + 1] for j in range(32)}}
    n_free = free.profile(theta, 0)[1]
    assert np.all(np.diff(n_free) <= 1e-15)  # monotone
    assert np.abs(n_free - n).max() < 5e-5  # PCHIP of the ~9 mm-wide profile at 2.5 mm knots: 2.4e-5
    p_phys, p_free = phys({}, 0), free(theta, 0)
    assert len(p_free) > 100
    a, e = p_phys[:-1], np.diff(p_phys, axis=0)
    L2 = np.maximum((e**2).sum(1), 1e-12)
    t = np.clip(((p_free[:, None, :] - a) * e).sum(2) / L2, 0, 1)
    d = np.linalg.norm(p_free[:, None, :] - (a + t[..., None] * e), axis=2).min(1)
    # a 2.4e-5 index error moves the beam by a fraction of a pixel over the tank (measured 0.07 px
    # median, 0.20 px max)
    assert np.median(d) < 0.15 and d.max() < 0.5
    with pytest.raises(InputError, match=">= 0"):
        free({"spline_dn_0": -1e-3}, 0)
