"""The refracted projection of world points (``render.truth``) against independent constructions.

In a homogeneous tank the camera ray is three straight lines joined by Snell's law at the two
faces of the front glass; through the sucrose gradient it is the exact invariant solution of
``pipeline.optics.stratified``. Both are built here without the RK/DP tracer whose recorded
polyline ``truth`` interpolates.
"""

import numpy as np
from conftest import CONFIGS
from scipy.optimize import brentq

from pipeline import config
from pipeline.optics import camera as cammod
from pipeline.optics import scene as sc
from pipeline.optics import stratified as strat
from pipeline.optics import tracer as tr
from pipeline.physics import medium as md
from pipeline.render import truth


def _setup(liquid=None):
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cam = cammod.camera_from_config(cfg["camera"])
    scene = sc.tank_scene(cfg, liquid=liquid, extra_points=np.array([cam.center]))
    return cfg, cam, scene


def _snell(d, normal, n1, n2):
    """Refracted unit direction (vector form of Snell's law; ``normal`` against ``d``)."""
    cos_i = -d @ normal
    eta = n1 / n2
    cos_t = np.sqrt(1.0 - eta**2 * (1.0 - cos_i**2))
    return eta * d + (eta * cos_i - cos_t) * normal


def _points_in_liquid(cfg, k=7):
    t = cfg["tank"]
    rng = np.random.default_rng(3)
    return np.column_stack([rng.uniform(0.05, t["inner_length"] - 0.05, k),
                            rng.uniform(0.01, t["inner_width"] - 0.01, k),
                            rng.uniform(0.004, t["liquid_height"] - 0.004, k)])


def test_recorded_direction_after_an_interface_is_the_refracted_one():
    cfg, cam, scene = _setup(md.homogeneous(1.333))
    o, d = cam.pixel_rays(np.array([[cam.width / 2, cam.height * 0.6]]))
    p = tr.trace(scene, o[0], d[0], tr.TraceSettings(max_length=2.0))
    # each event appears twice: arriving and leaving direction, at the same point and arc length
    for e in p.events[p.events[:, tr.EV_TYPE] == tr.EVENT_REFRACT]:
        j = np.flatnonzero(np.all(p.points == e[tr.EV_X:tr.EV_Z + 1], axis=1))
        assert len(j) == 2 and p.s[j[0]] == p.s[j[1]]
        n1, n2 = e[tr.EV_N1], e[tr.EV_N2]
        ax = int(e[tr.EV_AXIS])
        normal = np.zeros(3)
        normal[ax] = -np.sign(p.directions[j[0], ax])
        assert np.allclose(p.directions[j[1]], _snell(p.directions[j[0]], normal, n1, n2), atol=1e-14)
        # the segment after the event is straight along the leaving direction
        k = j[1]
        chord = p.points[k + 1] - p.points[k]
        assert np.allclose(chord / np.linalg.norm(chord), p.directions[k], atol=1e-12)


def test_projection_in_water_equals_the_straight_line_construction():
    cfg, cam, scene = _setup(md.homogeneous(1.333))
    t = cfg["tank"]
    n_air, n_glass, n_w = t["air_index"], t["glass_index"], 1.333
    assert cam.center[1] < -t["wall_thickness"]  # the camera looks through the front glass
    axis = cam.R[2]
    worst = 0.0
    for X in _points_in_liquid(cfg):
        uv, miss, _ = truth.project_refracted(scene, cam, X, tol_m=1e-11)
        assert np.isfinite(uv).all()
        o, d = cam.pixel_rays(uv[None])
        o, d = o[0], d[0]
        # air -> outer face y = -wall -> glass -> inner face y = 0 -> water
        normal = np.array([0.0, -1.0, 0.0])
        a = o + (-t["wall_thickness"] - o[1]) / d[1] * d
        d1 = _snell(d, normal, n_air, n_glass)
        b = a + (0.0 - a[1]) / d1[1] * d1
        d2 = _snell(d1, normal, n_glass, n_w)
        P = b + ((X - b) @ axis) / (d2 @ axis) * d2  # on the plane through X normal to the axis
        worst = max(worst, float(np.linalg.norm(P - X)))
    assert worst < 1e-9, worst


def test_projection_through_the_gradient_equals_the_invariant_solution():
    cfg, cam, scene = _setup()
    axis = cam.R[2]
    worst = 0.0
    # and points just behind the front glass, on the first integration step after it
    near = _points_in_liquid(cfg, 4) * [1, 0, 1] + [0, 1e-4, 0]
    for X in np.vstack([_points_in_liquid(cfg), near]):
        uv, miss, _ = truth.project_refracted(scene, cam, X, tol_m=1e-11)
        assert np.isfinite(uv).all()
        o, d = cam.pixel_rays(uv[None])
        path = strat.trace_stratified(scene, o[0], d[0], max_length=2.0)
        g = lambda s: (path.point_at(s) - X) @ axis  # noqa: E731
        s_true = np.linalg.norm(X - cam.center)
        s_hit = brentq(g, 0.9 * s_true, 1.1 * s_true, xtol=1e-14)
        worst = max(worst, float(np.linalg.norm(path.point_at(s_hit) - X)))
    assert worst < 1e-9, worst


def test_beam_points_lie_on_the_exact_laser_path():
    # the laser's polyline, interpolated by the same Hermite cubics as the truth and the photons,
    # against the invariant solution, right after it enters the liquid through the end wall
    cfg, cam, scene = _setup()
    main = tr.trace(scene, cfg["laser"]["position"], cfg["laser"]["direction"],
                    tr.TraceSettings(rtol=1e-12, atol=1e-14, max_length=1.0))
    X, s = truth.beam_points(main, scene, 2e-4)
    exact = strat.trace_stratified(scene, cfg["laser"]["position"], cfg["laser"]["direction"], max_length=1.0)
    assert len(X) > 1000
    assert np.linalg.norm(X - exact.point_at(s), axis=1).max() < 1e-9


def test_unconverged_projections_are_not_visible():
    """Issue 14: a point whose Newton solve stopped short of ``tol_m`` has no true pixel; the
    ground truth must not mark it visible (nor let the distance channel draw through it)."""
    cfg, cam, scene = _setup()
    main = tr.trace(scene, cfg["laser"]["position"], cfg["laser"]["direction"], tr.settings_from_config(cfg))
    full = truth.ground_truth(cfg, scene, cam, main=main, spacing=5e-3)
    one = truth.ground_truth(cfg, scene, cam, main=main, spacing=5e-3, max_iter=1)
    px = np.array(one["beam_px"])
    conv, vis = np.array(one["converged"]), np.array(one["visible"])
    on_sensor = np.isfinite(px).all(1) & (px[:, 0] >= -0.5) & (px[:, 0] <= cam.width - 0.5) \
        & (px[:, 1] >= -0.5) & (px[:, 1] <= cam.height - 0.5)
    # one Newton step from the pinhole guess leaves points on the sensor but unconverged: the
    # case the old test (finite pixel on the sensor) marked visible
    assert np.sum(on_sensor & ~conv) > 5
    np.testing.assert_array_equal(vis, on_sensor & conv)
    # with the default iterations every point converges, and the visible ones are where the
    # refracted ray really meets the point (independent re-solve from the pinhole guess)
    assert all(full["converged"]) and sum(full["visible"]) > 20
    X = np.array(full["beam_xyz_m"])
    for i in np.flatnonzero(full["visible"])[::10]:
        u, miss, _ = truth.project_refracted(scene, cam, X[i])
        assert miss < 1e-9 and np.abs(u - np.array(full["beam_px"][i])).max() < 1e-4
    # the distance channel draws only between visible neighbours
    drawn = np.isfinite(truth.distance_channels(one, cam)[0]).sum()
    assert (drawn > 0) == bool(np.any(vis[:-1] & vis[1:]))
    assert drawn < np.isfinite(truth.distance_channels(full, cam)[0]).sum()
