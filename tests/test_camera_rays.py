"""Camera rays by the exact stratified solver (pipeline/optics/stratified/polyline.py) against
fine RK4, Snell's invariant and the straight-line construction in plain water."""

import numpy as np
import pytest

from pipeline.optics import camera as cammod
from pipeline.optics import scene as sc
from pipeline.optics import tracer as tr
from pipeline.optics.stratified import polyline as spl
from pipeline.physics import medium as md
from pipeline.render import bos, render

FINE = tr.TraceSettings(method="rk4", step=1e-4, max_length=5.0, max_events=32, max_points=200_000)


def _bos_scene(water=False):
    cfg = bos.bos_config(water=water, width=1600, height=1000, rays_per_px=1)
    cam = cammod.camera_from_config(cfg["camera"])
    scene = sc.tank_scene(cfg, liquid=md.liquid_from_config(cfg), extra_points=np.array([cam.center]))
    return cfg, cam, scene


def _plane_hit(points, y):
    """Where a polyline first crosses y going +y (straight there: in air behind the tank)."""
    g = points[:, 1] - y
    j = np.flatnonzero((g[:-1] < 0) & (g[1:] >= 0))[0]
    t = g[j] / (g[j] - g[j + 1])
    return points[j] + t * (points[j + 1] - points[j])


# rows through the liquid: steep up and down, and near the camera's horizon (near-grazing legs)
PIXELS = [(400, 340), (800, 400), (1300, 470), (800, 500), (300, 505), (1200, 530), (800, 600), (300, 660)]


def test_exact_camera_rays_agree_with_fine_rk4_through_the_24h_sucrose_gradient():
    cfg, cam, scene = _bos_scene()
    plane_y = cfg["render"]["background"]["plane_y"]
    o, d = cam.pixel_rays(np.array(PIXELS, float))
    liquid = scene.media[scene.box_medium[sc.LIQUID]]
    lb = scene.boxes[sc.LIQUID]
    for i in range(len(o)):
        ex = spl.trace_camera_ray(scene, o[i], d[i], band=(0.0, 0.1), plane_y=0.05)
        ref = tr.trace(scene, o[i], d[i], FINE)
        assert np.abs(_plane_hit(ex["points"], plane_y) - _plane_hit(ref.points, plane_y)).max() < 1e-9
        # Snell's invariant n(z) |horizontal part of the direction| along the rows inside the liquid
        P, D = ex["points"], ex["directions"]
        inside = ((P[:, 0] > lb[0]) & (P[:, 0] < lb[1]) & (P[:, 1] > lb[2]) & (P[:, 1] < lb[3])
                  & (P[:, 2] > lb[4]) & (P[:, 2] < lb[5]))
        assert inside.sum() >= 40  # points every 2 mm across the 0.1 m of liquid
        inv = liquid.index(P[inside]) * np.hypot(D[inside, 0], D[inside, 1])
        assert np.ptp(inv) < 1e-10
        # the beam-plane point is on the plane, and on the fine RK4 ray
        k = np.flatnonzero(inside & (P[:, 1] == 0.05))
        assert len(k) == 1
        j = np.searchsorted(ref.points[:, 1], 0.05)
        assert ref.points[j - 1, 1] < 0.05 <= ref.points[j, 1]
        # the fine polyline's chord is within (step / 2)^2 kappa / 2 < 1e-8 m of the curve
        u = (0.05 - ref.points[j - 1, 1]) / (ref.points[j, 1] - ref.points[j - 1, 1])
        assert np.abs(P[k[0]] - (ref.points[j - 1] + u * (ref.points[j] - ref.points[j - 1]))).max() < 1e-8
        assert abs(ex["s"][k[0]] - (ref.s[j - 1] + u * (ref.s[j] - ref.s[j - 1]))) < 1e-8


def _slab_construction(o, d, faces, indices, plane_y):
    """Straight lines and Snell's law at the planes y = faces[i] (index indices[i] beyond it)."""
    p, v, n = np.array(o, float), np.array(d, float) / np.linalg.norm(d), 1.0
    for y, n2 in zip(list(faces) + [plane_y], list(indices) + [None]):
        p = p + (y - p[1]) / v[1] * v
        if n2 is not None:
            t = n * np.array([v[0], v[2]]) / n2  # tangential momentum, kept
            v = np.array([t[0], np.sqrt(1.0 - t @ t), t[1]])
            n = n2
    return p


def test_exact_camera_rays_in_water_are_the_straight_line_construction():
    cfg, cam, scene = _bos_scene(water=True)
    wall = cfg["tank"]["wall_thickness"]
    ng = scene.media[scene.box_medium[sc.GLASS]].index(np.zeros((1, 3)))[0]
    nw = scene.media[scene.box_medium[sc.LIQUID]].index(np.zeros((1, 3)))[0]
    plane_y = cfg["render"]["background"]["plane_y"]
    o, d = cam.pixel_rays(np.array(PIXELS, float))
    for i in range(len(o)):
        ex = spl.trace_camera_ray(scene, o[i], d[i])
        want = _slab_construction(o[i], d[i], [-wall, 0.0, 0.1, 0.1 + wall], [ng, nw, ng, 1.0], plane_y)
        assert np.abs(_plane_hit(ex["points"], plane_y) - want).max() < 1e-9
        assert ex["panels"] == 0  # straight segments only


def test_render_camera_rays_exact_agrees_with_the_rk4_default():
    cfg = bos.bos_config(width=64, height=40, rays_per_px=1)
    cfg["render"]["camera_rays"] = "exact"
    exact = render.render(cfg, progress=False, want_map=True)
    cfg["render"]["camera_rays"] = "rk4"
    rk4 = render.render(cfg, progress=False, want_map=True)
    assert (exact["stats"]["camera_tracer"], rk4["stats"]["camera_tracer"]) == ("exact", "rk4")
    a, b = exact["raymap"], rk4["raymap"]
    assert np.array_equal(np.isfinite(a), np.isfinite(b)) and np.isfinite(a[..., 4]).mean() > 0.5
    # RK4 at its 2 mm steps is within a few 1e-7 m (its own error), far below a pixel (~0.4 mm)
    assert 0 < np.nanmax(np.abs(a - b)) < 2e-6
    assert np.abs(exact["rgb"] - rk4["rgb"]).max() <= 1e-6 * exact["rgb"].max() or \
        np.mean(exact["rgb"] != rk4["rgb"]) < 0.01  # only a pixel centre on a hard edge may flip


def test_a_medium_that_is_not_z_only_keeps_rk4():
    scene = sc.single_medium_scene(md.luneburg(np.zeros(3), 0.05), 1.0)
    kinds = scene.packed()[2]
    assert not spl.is_z_only(kinds) and spl.is_z_only(_bos_scene()[2].packed()[2])
    assert not render.exact_camera_rays({"render": {"camera_rays": "exact"}}, kinds)
    with pytest.raises(ValueError, match="z only"):
        spl.trace_camera_ray(scene, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
