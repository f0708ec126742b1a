"""The fit's forward model against the renderer's independent ground truth."""

import math

import numpy as np
import pytest
from conftest import CONFIGS

from pipeline import config
from pipeline.errors import InputError
from pipeline.infer import fit, forward
from pipeline.infer.likelihood import CenterlineData, Likelihood, LogPosterior
from pipeline.infer.priors import ParameterSet
from pipeline.optics import camera as cammod
from pipeline.optics import scene as sc
from pipeline.render import truth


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
    from pipeline.workflow.synthetic_beam import distance_to_polyline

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


# ------------------------------------------------------------------------------------------------
# the fast evaluation against the general entry points it replaces
def _composed(fm, theta, k):
    """fm(theta, k) the long way: the general steps (trace_stratified, point_at, project), then
    each piece's visible points densified."""
    pieces, liquid = fm.beam_pieces(theta, k)
    if not pieces:
        return np.zeros((0, 2))
    first = np.zeros(sum(map(len, pieces)), bool)
    first[np.r_[0, np.cumsum([len(p) for p in pieces])[:-1]]] = True
    px = fm.project(np.concatenate(pieces), liquid, theta, k, first)
    parts = np.split(px, np.flatnonzero(first)[1:])
    return np.concatenate([forward.densify(p[np.isfinite(p).all(1)], fm.densify) for p in parts])


THETAS = [{}, {"D": 3.1e-10, "sigma0": 0.004}, {"h0": 0.025, "w_bottom": 0.5},
          {"laser_dz": 0.002, "laser_tilt": 0.01, "camera_dx": 0.01, "camera_dz": -0.005},
          {"D": 5e-10, "D_1": 7e-10, "h0_1": 0.028, "camera_dz_1": 0.001}]


@pytest.mark.parametrize("variant", ["series", "distorted", "undistorted", "erf"])
def test_fast_evaluation_equals_the_general_steps(cfg, variant):
    import copy

    c = copy.deepcopy(cfg)
    c["fit"] = {"times": [43200.0, 86400.0]}
    if variant != "series":
        c["camera"]["dist"] = [-0.12, 0.05, 1e-3, -5e-4, 0.01, 0.02, -0.01, 0.003]
    if variant == "undistorted":
        c["fit"]["likelihood"] = {"coordinates": "undistorted"}
    if variant == "erf":
        c["medium"]["model"] = "erf"
    fm = forward.build_forward_model(c)
    for theta in THETAS:
        for k in (0, 1):
            got, ref = fm(theta, k), _composed(fm, theta, k)
            # the same kernels on the same inputs: equal to the bit (no rounding slack needed)
            assert got.shape == ref.shape and len(got) > 300
            np.testing.assert_array_equal(got, ref)


def test_fast_series_profile_equals_index_profile(cfg):
    from pipeline.physics import diffusion

    med, H = cfg["medium"], cfg["tank"]["liquid_height"]
    z = np.linspace(0.0, H, 257)
    fast = diffusion.SeriesIndexProfile(z, H, med["w_top"])
    # typical, nearly sharp (image sum), sharp (tau = 0), long times, a layer at the bottom
    for D, s0, h0, wb, t in [(4.6e-10, 2e-3, 0.03, 0.6, 86400.0), (1e-13, 1e-5, 0.03, 0.6, 1.0),
                             (0.0, 0.0, 0.03, 0.6, 0.0), (9e-10, 4e-3, 0.079, 0.85, 864000.0),
                             (4.6e-10, 2e-3, 0.0, 0.0, 86400.0), (1e-10, 1e-4, 0.04, 0.3, 3600.0)]:
        ref = diffusion.index_profile(z, dict(med, D=D, sigma0=s0, h0=h0, w_bottom=wb, time=t), H)
        # the same terms summed in the same order (loops swapped, not reordered): the same bits
        np.testing.assert_array_equal(fast(D, s0, h0, wb, t), ref)
    for bad in ({"w_bottom": 0.9}, {"h0": 0.1}, {"D": -1e-10}, {"sigma0": float("nan")}, {"time": -1.0}):
        p = {**dict(D=4.6e-10, sigma0=2e-3, h0=0.03, w_bottom=0.6, time=86400.0), **bad}
        with pytest.raises(InputError) as general:
            diffusion.index_profile(z, dict(med, **p), H)
        with pytest.raises(InputError) as quick:
            fast(**p)
        assert str(quick.value) == str(general.value)


def test_one_tau_cosine_sum_is_the_per_point_sum():
    from pipeline.physics import diffusion

    H = 0.08
    x = np.linspace(0.0, H, 257)
    for tau in (2e-6, 4e-5, 1e-8):  # 19 to 1200 terms: the re-anchoring every 64 terms included
        K = diffusion._cosine_terms_needed(H, tau, 0.6, 1e-12)
        q, a = diffusion._cosine_modes(K, H, 0.03, 0.6)
        swapped = np.empty(x.size)
        diffusion._cosine_sum_points(x, np.full(x.size, tau), q, a, swapped)
        one = np.empty(1)
        for i in range(0, x.size, 16):  # one point per call: the original point-by-point loop
            diffusion._cosine_sum_points(x[i:i + 1], np.array([tau]), q, a, one)
            assert swapped[i] == one[0]


def test_numba_refractive_index_is_the_scipy_pchip():
    from pipeline.physics import sucrose

    rng = np.random.default_rng(3)
    w = np.r_[rng.uniform(0.0, 0.85, 2000), sucrose.W_NODES, -1e-10, 0.85 + 1e-10, np.nextafter(0.05, 0)]
    out = np.empty(w.size)
    # scipy's interval rule and term order: the same bits
    np.testing.assert_array_equal(sucrose.refractive_index_into(w, out), sucrose.refractive_index(w))
    for bad in (0.86, -0.01, np.nan):
        with pytest.raises(InputError, match="sucrose mass fraction"):
            sucrose.refractive_index_into(np.array([0.3, bad]), np.empty(2))


@pytest.mark.parametrize("ncoef", [0, 4, 5, 8, 12, 14])
def test_numba_lens_model_is_cv2_projectPoints(ncoef):
    import cv2

    coef = [-0.12, 0.05, 1e-3, -5e-4, 0.01, 0.02, -0.01, 0.003, 1e-3, -2e-3, 5e-4, 1e-4, 0.01, -0.02]
    dist = np.array(coef[:ncoef])
    K = np.array([[1500.0, 0.0, 640.2], [0.0, 1490.0, 399.7], [0.0, 0.0, 1.0]])
    q = np.random.default_rng(ncoef).uniform(-0.4, 0.4, (500, 2))
    ref = cv2.projectPoints(np.c_[q, np.ones(len(q))], np.zeros(3), np.zeros(3), K,
                            dist if ncoef else None)[0].reshape(-1, 2)
    got = cammod.distort_normalised(q, K, dist)
    # the same ~30 double operations on pixels of magnitude <= 2000: rounding alone is below
    # 30 * 2000 * 2.2e-16 ~ 1e-11 px (measured: 0 without the tilt terms, 6e-14 px with them)
    assert np.abs(got - ref).max() <= 1e-9
    assert np.all(np.isnan(cammod.distort_normalised(np.array([[np.nan, 0.1]]), K, dist)))


def test_bad_parameters_at_evaluation_time(cfg):
    import pickle

    fm = forward.build_forward_model(cfg)
    with pytest.raises(InputError, match="medium.w_bottom: sucrose mass fraction must lie in"):
        fm({"w_bottom": 0.9}, 0)
    with pytest.raises(InputError, match="medium.h0: initial sugar-layer height"):
        fm({"h0": 0.1}, 0)
    with pytest.raises(InputError, match="medium.D: must be finite"):
        fm({"D": float("nan")}, 0)
    with pytest.raises(InputError, match="origin must be 3 finite"):
        fm({"laser_dz": float("nan")}, 0)
    # a laser above the liquid misses it: no centerline, which the likelihood scores as -inf
    assert fm({"laser_dz": 0.2}, 0).shape == (0, 2)
    # still picklable for the sampler's process pool, and the copy predicts the same
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(fm))({}, 0), fm({}, 0))


def test_liquid_samples_are_uniform_on_each_liquid_piece(cfg):
    from pipeline.optics import stratified

    fm = forward.build_forward_model(cfg)
    path, _, _ = fm.laser_path({"D": 3e-10}, 0)
    ev = path.events
    # the pieces written out with the structured events: after each event the ray is in
    # region_to (refraction) or still in region_from (reflection)
    after = np.where(ev["kind"] == stratified.REFRACT, ev["region_to"], ev["region_from"])
    ends = np.r_[ev["s"][1:], path.length]
    inside = (after == sc.LIQUID) & (ends > ev["s"])
    s, first = fm._samples(path._ev, path.s_start, path.length)
    starts = np.flatnonzero(first)
    assert len(starts) == inside.sum() >= 2
    for piece, a, b in zip(np.split(s, starts[1:]), ev["s"][inside], ends[inside]):
        assert piece[0] == a and piece[-1] == pytest.approx(b, abs=1e-15)
        step = np.diff(piece)
        assert step.max() <= fm.spacing and np.ptp(step) < 1e-15  # uniform within round-off
        assert len(piece) == max(2, int(np.ceil((b - a) / fm.spacing)) + 1)


def test_ray_jacobian_is_the_derivative_of_the_ray(cfg):
    """_ray_jacobian returns _ray_to_plane's x, z to the bit and their derivatives in (q0, q1):
    against central differences (step 1e-6: truncation ~1e-12 relative, rounding ~1e-10), to
    1e-7 relative, on rays through the graded layer and through the steep profile's edge."""
    fm = forward.build_forward_model(cfg)
    tw, ng = fm._glass
    for theta in ({}, {"D": 2e-10, "sigma0": 1e-3}):
        X, liquid = fm.beam_points(theta, 0)
        par, tab = liquid.params, liquid.table
        q = np.empty((len(X), 2))
        first = np.zeros(len(X), bool)
        first[0] = True
        forward._refracted_normalised(X, first, fm._R, fm._C, tw, ng, par, tab, fm.RAY_STEPS, 1e-12, q)
        for i in range(0, len(X), 7):
            q0, q1, y = q[i, 0], q[i, 1], X[i, 1]

            def ray(a, b):
                return np.array(forward._ray_to_plane(a, b, fm._R, fm._C, tw, ng, par, tab, y, fm.RAY_STEPS))

            x, z, j00, j01, j10, j11 = forward._ray_jacobian(q0, q1, fm._R, fm._C, tw, ng, par, tab, y,
                                                             fm.RAY_STEPS)
            assert (x, z) == tuple(ray(q0, q1))
            h = 1e-6
            J = np.column_stack([(ray(q0 + h, q1) - ray(q0 - h, q1)) / (2 * h),
                                 (ray(q0, q1 + h) - ray(q0, q1 - h)) / (2 * h)])
            np.testing.assert_allclose([[j00, j01], [j10, j11]], J, rtol=0, atol=1e-7 * np.abs(J).max())


def test_projection_meets_its_tolerance(cfg):
    """Newton's last step is taken without a check once kappa r^2 is below the tolerance: the
    rays through the returned coordinates must still meet their points within NEWTON_TOL, on
    the default scene and on parameters that bend the beam more."""
    fm = forward.build_forward_model(cfg)
    tw, ng = fm._glass
    for theta in ({}, {"D": 2e-10, "sigma0": 1e-3}, {"laser_tilt": -0.03, "h0": 0.02}, {"camera_dz": 0.01}):
        pieces, liquid = fm.beam_pieces(theta, 0)
        X = np.concatenate(pieces)
        first = np.zeros(len(X), bool)
        first[np.r_[0, np.cumsum([len(p) for p in pieces])[:-1]]] = True
        C = fm._C.copy()
        C[2] += theta.get("camera_dz", 0.0)
        q = np.empty((len(X), 2))
        evals = forward._refracted_normalised(X, first, fm._R, C, tw, ng, liquid.params, liquid.table,
                                              fm.RAY_STEPS, fm.NEWTON_TOL, q)
        assert np.isfinite(q).all()
        assert evals < 2 * len(X)  # the point of the exact Jacobian: ~1 integration a point
        for i in range(len(X)):
            x, z = forward._ray_to_plane(q[i, 0], q[i, 1], fm._R, C, tw, ng, liquid.params, liquid.table,
                                         X[i, 1], fm.RAY_STEPS)
            assert math.hypot(x - X[i, 0], z - X[i, 2]) < fm.NEWTON_TOL


def _marker_cfg(cfg, cov, sd):
    """The default scene's camera as a marker pose with covariance ``cov`` and intrinsics errors ``sd``."""
    import copy
    c = copy.deepcopy(cfg)
    cam = cammod.camera_from_config(cfg["camera"])
    c["camera"]["pose"] = "markers"
    c["fit"] = {"camera_poses": [{"rvec": cam.rvec.tolist(), "tvec": cam.tvec.tolist(), "covariance": cov.tolist()}],
                "camera_intrinsics_sd": sd}
    return c, cam


def test_camera_nuisance_parameters_move_the_camera_by_their_standard_errors(cfg):
    rng = np.random.default_rng(1)
    B = rng.normal(size=(6, 6)) * np.r_[[1e-4] * 3, [3e-4] * 3]
    cov = B @ B.T
    sd = {"fx": 4.0, "cx": 1.5, "cy": 1.2, "k1": 0.01}
    c, cam = _marker_cfg(cfg, cov, sd)
    fm = forward.ForwardModel(c)
    # intrinsics: one standard error each equals the camera with that intrinsic moved (fy with fx)
    for name, edit in (("fx", lambda s: s.update(fx=cam.K[0, 0] + 4.0, fy=cam.K[1, 1] * (1 + 4.0 / cam.K[0, 0]))),
                       ("cx", lambda s: s.update(cx=cam.K[0, 2] + 1.5)), ("cy", lambda s: s.update(cy=cam.K[1, 2] + 1.2)),
                       ("k1", lambda s: s.update(dist=[0.01, 0, 0, 0, 0]))):
        ref_cfg, _ = _marker_cfg(cfg, cov, sd)
        edit(ref_cfg["camera"])
        ref = forward.ForwardModel(ref_cfg)({})
        got = fm({f"camera_{name}": 1.0})
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() < 1e-6, name
        assert np.abs(got - fm({})).max() > 0.1  # one standard error visibly moves the beam
    # pose: camera_pose_i moves (rvec, tvec) along the covariance's i-th principal axis by its sd
    lam, V = np.linalg.eigh(cov)
    i = np.argmax(lam)
    for sign in (1.0, -1.0):
        moved = np.r_[cam.rvec, cam.tvec] + sign * V[:, i] * math.sqrt(lam[i])
        ref_cfg, _ = _marker_cfg(cfg, cov, sd)
        ref_cfg["fit"]["camera_poses"][0].update(rvec=moved[:3].tolist(), tvec=moved[3:].tolist())
        np.testing.assert_allclose(fm({"camera_pose_0": sign}), forward.ForwardModel(ref_cfg)({}), atol=1e-6)
    # the principal axes come largest first
    shifts = [np.sqrt(np.mean(np.sum((fm({f"camera_pose_{j}": 1.0}) - fm({})) ** 2, axis=1))) for j in range(6)]
    assert shifts[0] > shifts[5]


def test_lens_axes_move_the_intrinsics_together_along_the_calibration_covariance(cfg):
    """camera_lens_i moves (fx, fy, cx, cy, k1, k2, p1, p2) by the i-th scaled principal axis of
    the calibration's covariance: the beam equals that of a camera with those intrinsics."""
    import copy
    names = list(forward.LENS_ORDER[:8])
    rng = np.random.default_rng(3)
    B = rng.normal(size=(8, 8)) * np.r_[0.4, 0.4, 0.6, 0.4, 1e-3, 1e-2, 7e-5, 1e-4]
    cov = B.T @ B
    lam, V = np.linalg.eigh(cov)
    axes = V[:, ::-1] * np.sqrt(lam[::-1])
    c, cam = _marker_cfg(cfg, np.zeros((6, 6)), {})
    c["fit"]["camera_lens"] = {"names": names, "axes": axes.tolist()}
    fm = forward.ForwardModel(c)
    for i in (0, 3):
        e = dict(zip(names, 3.0 * axes[:, i]))
        ref_cfg = copy.deepcopy(c)
        ref_cfg["camera"].update(fx=cam.K[0, 0] + e["fx"], fy=cam.K[1, 1] + e["fy"], cx=cam.K[0, 2] + e["cx"],
                                 cy=cam.K[1, 2] + e["cy"], dist=[e["k1"], e["k2"], e["p1"], e["p2"], 0.0])
        ref = forward.ForwardModel(ref_cfg)({})
        got = fm({f"camera_lens_{i}": 3.0})
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() < 1e-6, i
        assert np.abs(got - fm({})).max() > 0.05
