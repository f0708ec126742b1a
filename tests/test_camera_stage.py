"""The camera stage: rays through pixels, sub-pixel samples, thread-count independence, ray map."""

import numba
import numpy as np
import pytest
from conftest import CONFIGS

from pipeline import config
from pipeline.optics import camera as cammod
from pipeline.render import pixels as px
from pipeline.render import render


def _small_board(**render_keys):
    cfg = config.load(CONFIGS / "checkerboard.yaml")
    cfg["camera"].update(width=96, height=60, fx=450.0, cx=47.5, cy=59.5, target=[0.2, 0.05, 0.03])
    cfg["render"].update(render_keys)
    return cfg


def test_numba_pixel_rays_equal_the_cameras_with_distortion():
    cam = cammod.look_at([0.2, -0.6, 0.04], [0.2, 0.05, 0.04], fx=1800.0, width=1600, height=1000,
                         dist=[-0.21, 0.09, 0.001, -0.0007, -0.02])
    rng = np.random.default_rng(0)
    pix = rng.uniform([0, 0], [1600, 1000], (500, 2))
    _, ref = cam.pixel_rays(pix)
    assert np.abs(px.pixel_directions(cam, pix) - ref).max() < 1e-12


@pytest.mark.parametrize("filt", ["box", "tent", "gaussian"])
def test_sub_pixel_samples_integrate_edges_better_than_random_points(filt):
    # fraction of the filter's mass on one side of a random straight edge through the pixel:
    # exact (by a fine grid) vs the renderer's 4 x 4 jittered samples
    rng = np.random.default_rng(1)
    g = (np.arange(400) + 0.5) / 400 - 0.5
    gx, gy = np.meshgrid(g, g)
    if filt == "box":
        fine, wt = np.column_stack([gx.ravel(), gy.ravel()]), np.ones(gx.size)
    elif filt == "tent":
        fine = 2 * np.column_stack([gx.ravel(), gy.ravel()])
        wt = (1 - np.abs(fine[:, 0])) * (1 - np.abs(fine[:, 1]))
    else:  # to 5 sigma
        fine = 5 * px.GAUSSIAN_SIGMA * 2 * np.column_stack([gx.ravel(), gy.ravel()])
        wt = np.exp(-0.5 * (fine**2).sum(1) / px.GAUSSIAN_SIGMA**2)
    errs, iid = [], []
    for index in range(300):
        ang, off = rng.uniform(0, np.pi), rng.uniform(-0.3, 0.3)
        nrm = np.array([np.cos(ang), np.sin(ang)])
        exact = wt[fine @ nrm < off].sum() / wt.sum()
        s = px.sample_offsets(4, filt, seed=7, index=index)
        errs.append(np.mean(s @ nrm < off) - exact)
        iid.append(exact * (1 - exact) / 16)  # variance of 16 independent samples' estimate
    rms, rms_iid = float(np.sqrt(np.mean(np.square(errs)))), float(np.sqrt(np.mean(iid)))
    assert rms < 0.6 * rms_iid, (rms, rms_iid)
    assert abs(np.mean(errs)) < 3 * rms / np.sqrt(len(errs))  # unbiased
    off = px.sample_offsets(4, filt, seed=7, index=3)
    assert np.all(np.abs(off) <= {"box": 0.5, "tent": 1.0, "gaussian": 6 * px.GAUSSIAN_SIGMA}[filt])
    assert np.array_equal(px.sample_offsets(1, filt), np.zeros((1, 2)))  # one ray: the centre


@pytest.mark.parametrize("camera_rays", ["rk4", "exact"])
def test_the_image_does_not_depend_on_the_number_of_threads(camera_rays):
    cfg = _small_board(supersample=3, camera_rays=camera_rays)
    n0 = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = render.render(cfg, progress=False, want_map=True)
        numba.set_num_threads(n0)
        many = render.render(cfg, progress=False, want_map=True)
    finally:
        numba.set_num_threads(n0)
    assert np.array_equal(one["rgb"], many["rgb"])
    assert np.array_equal(one["raymap"], many["raymap"], equal_nan=True)
    assert many["stats"]["rays_per_px"] == 9 and many["stats"]["camera_tracer"] == camera_rays


def test_edge_pixels_get_the_full_samples_and_flat_ones_their_centre():
    """supersample 1, edge_supersample 8 against 8 x 8 everywhere (same seed, so the same samples):
    the edge pixels are the 8 x 8 render exactly, the others differ from it only by the radiance's
    smooth variation across a pixel, at a fraction of the rays."""
    def board(**keys):
        cfg = _small_board(**keys)
        cfg["render"]["background"]["edge_softness"] = 0.0  # hard edges
        return cfg

    full = render.render(board(supersample=8), progress=False)
    adaptive = render.render(board(supersample=1, edge_supersample=8), progress=False, want_map=True)
    centres = render.render(board(supersample=1), progress=False)["background"]
    a, b = adaptive["background"], full["background"]
    edges = render.edge_pixels(centres, "box")
    assert 0.05 < edges.mean() < 0.6
    assert np.array_equal(a[edges], b[edges])
    assert np.abs(a - b)[~edges].max() < 0.01 * b.max()
    assert np.abs(centres - b).max() > 0.1 * b.max()  # the test can tell: hard edges, one ray is far off
    s = adaptive["stats"]
    assert s["edge_pixel_fraction"] == edges.mean()
    assert s["rays_per_px"] == 1 + 64 * edges.mean() < 0.7 * 64
    assert np.isfinite(adaptive["raymap"][..., 0]).mean() > 0.5  # the pilot's centre rays are the map


def test_raymap_is_where_the_centre_ray_meets_the_planes():
    from pipeline.optics import tracer as tr
    from pipeline.render import truth
    cfg = _small_board(supersample=2, camera_rays="exact")
    res = render.render(cfg, progress=False, want_map=True)
    m, cam, scene = res["raymap"], res["camera"], res["scene"]
    plane_y = cfg["render"]["background"]["plane_y"]
    beam_y = cfg["laser"]["position"][1]
    # the map's rays are the exact solver's (a z-only tank); RK4 at 0.1 mm steps is the reference
    assert res["stats"]["camera_tracer"] == "exact"
    fine = tr.TraceSettings(method="rk4", step=1e-4, max_length=5.0, max_events=32, max_points=200_000)
    for r, c in [(5, 10), (30, 48), (55, 80)]:
        o, d = cam.pixel_rays(np.array([[c, r]], float))
        p = tr.trace(scene, o[0], d[0], fine)
        hit = truth.ray_plane_point(scene, o[0], d[0], np.array([0, plane_y, 0]), np.array([0, 1.0, 0]), fine)
        assert np.allclose(m[r, c, :3], hit, atol=1e-9, rtol=0)
        j = np.searchsorted(p.points[:, 1], plane_y)
        assert abs(np.interp(plane_y, p.points[j - 1:j + 1, 1], p.s[j - 1:j + 1]) - m[r, c, 3]) < 1e-9
        if np.isfinite(m[r, c, 4]):
            bp = truth.ray_plane_point(scene, o[0], d[0], np.array([0, beam_y, 0]), np.array([0, 1.0, 0]), fine)
            assert np.allclose(m[r, c, 4:7], bp, atol=1e-9, rtol=0)
    # the rows below the liquid surface see the beam plane, the others do not
    assert np.isfinite(m[-1, :, 4]).all() and not np.isfinite(m[0, :, 4]).any()


def test_simulate_raymap_writes_the_map_and_refuses_a_wrong_name(tmp_path):
    import subprocess
    import sys

    import yaml
    cfg = config.read_yaml(CONFIGS / "checkerboard.yaml")[0]
    cfg["camera"] = {"width": 48, "height": 30, "fx": 225.0, "cx": 23.5, "cy": 29.5, "target": [0.2, 0.05, 0.03]}
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(cfg))
    bad = tmp_path / "m.txt"
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "simulate", str(f), "-o", str(tmp_path / "i.exr"),
                        "--raymap", str(bad), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and ".npz" in r.stderr and not bad.exists()
    m = tmp_path / "m.npz"
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "simulate", str(f), "-o", str(tmp_path / "i.exr"),
                        "--raymap", str(m), "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    z = np.load(m)
    assert z["background_xyz_m"].shape == (30, 48, 3) and z["beam_plane_path_m"].shape == (30, 48)
    assert np.allclose(z["background_xyz_m"][..., 1], z["background_plane_y_m"])
    # path lengths: at least the straight distance from the camera to the plane
    cam = cammod.camera_from_config(cfg["camera"])
    assert np.all(z["background_path_m"] >= np.linalg.norm(z["background_xyz_m"] - cam.center, axis=2) - 1e-12)


def test_bos_exact_corners_invert_a_known_map():
    from pipeline.render import bos
    # a smooth known map pixel -> board (x, z): affine plus a gentle quadratic term
    H, W = 120, 160
    v, u = np.mgrid[0:H, 0:W].astype(float)
    x = 0.001 * u + 2e-7 * u * v
    z = 0.12 - 0.001 * v + 1e-7 * u * u
    rmap = np.stack([x, np.zeros_like(x), z], axis=2)
    bg = {"square": 0.01, "origin": [0.0, 0.0], "squares": [16, 12]}
    pix, board = bos.exact_corners(rmap, bg, np.ones((H, W), bool))
    assert len(pix) > 20
    a, b = pix[:, 0], pix[:, 1]
    assert np.abs(0.001 * a + 2e-7 * a * b - board[:, 0]).max() < 1e-12
    assert np.abs(0.12 - 0.001 * b + 1e-7 * a * a - board[:, 1]).max() < 1e-12
