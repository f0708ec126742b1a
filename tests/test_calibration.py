"""ChArUco calibration and marker pose on synthetic views rendered through a known lens."""

import numpy as np
import pytest
from scipy.stats import chi2
from synth_images import charuco_views, marker_corners_world, marker_plane_scene

from pipeline.errors import InputError
from pipeline.measure.calibration import (
    BOARD_DEFAULTS,
    calibrate,
    calibrate_files,
    make_board,
    read_covariance,
    read_standard_errors,
)
from pipeline.measure.markers import markers_from_config, pose_from_markers
from pipeline.optics.camera import look_at, read_camera_yaml

K_TRUE = np.array([[1400.0, 0.0, 805.3], [0.0, 1395.0, 497.1], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
SIZE = (1600, 1000)


@pytest.fixture(scope="module")
def views():
    board = make_board(BOARD_DEFAULTS)
    ims, poses = charuco_views(board, K_TRUE, DIST_TRUE, SIZE, n_views=10, seed=1)
    return ims, poses


def test_calibration_recovers_intrinsics(views):
    ims, _ = views
    cam, rms, per_view = calibrate(ims, BOARD_DEFAULTS)
    # acceptance (issue 4): fx, fy within 0.5 %, k1 within 0.01
    assert abs(cam.K[0, 0] / K_TRUE[0, 0] - 1) < 0.005
    assert abs(cam.K[1, 1] / K_TRUE[1, 1] - 1) < 0.005
    assert abs(cam.dist[0] - DIST_TRUE[0]) < 0.01
    # corners are found to a fraction of a pixel on these anti-aliased, lightly blurred views
    assert rms < 0.5 and len(per_view) == len(ims) and max(per_view) < 0.5
    assert (cam.width, cam.height) == SIZE


def test_auto_distortion_model_adds_k3_only_where_held_out_views_support_it(views):
    ims, _ = views
    cam, _, _ = calibrate(ims, BOARD_DEFAULTS)  # distortion_model: auto
    info = calibrate.last_info
    # the truth has no k3: the held-out views do not improve with it, so it is left out
    assert info["distortion_model"] == "k1k2p1p2" and cam.dist[4] == 0.0
    assert set(info["held_out_rms_px"]) == {"k1k2p1p2", "k1k2p1p2k3"}
    # a lens with a strong k3: predicted better with it, so auto estimates it
    dist = np.array([-0.12, 0.05, 0.0, 0.0, -0.6])
    strong, _ = charuco_views(make_board(BOARD_DEFAULTS), K_TRUE, dist, SIZE, n_views=8, seed=2)
    calibrate(strong, BOARD_DEFAULTS)
    held = calibrate.last_info["held_out_rms_px"]
    assert calibrate.last_info["distortion_model"] == "k1k2p1p2k3", held
    assert held["k1k2p1p2k3"] < 0.9 * held["k1k2p1p2"]


def test_calibration_refusals(views, tmp_path):
    ims, _ = views
    with pytest.raises(InputError, match="at least 4 usable views"):
        calibrate(ims[:3], BOARD_DEFAULTS)
    with pytest.raises(InputError, match="exceeds calibration.max_rms_px"):
        calibrate(ims, BOARD_DEFAULTS, {"max_rms_px": 0.01})
    small = [im[:900, :1500] for im in ims[:1]]
    with pytest.raises(InputError, match="1500x900"):
        calibrate(list(ims[:5]) + small, BOARD_DEFAULTS)
    blank = [np.full((1000, 1600), 128, np.uint8)] * 5
    with pytest.raises(InputError, match="only 0 of 5"):
        calibrate(blank, BOARD_DEFAULTS)


def test_calibrate_files_writes_yaml_or_nothing(views, tmp_path):
    import cv2
    ims, _ = views
    paths = []
    for i, im in enumerate(ims[:6]):
        p = tmp_path / f"v{i}.png"
        cv2.imwrite(str(p), im)
        paths.append(p)
    out = tmp_path / "camera.yaml"
    cam, rms, _ = calibrate_files(paths, {"board": BOARD_DEFAULTS}, out)
    back, info = read_camera_yaml(out)
    np.testing.assert_allclose(back.K, cam.K)
    assert info["rms"] == pytest.approx(rms)
    # the standard errors are in the file, and the estimates are within 4 of them of the truth
    se = read_standard_errors(out)
    assert set(se) >= {"fx", "fy", "cx", "cy", "k1", "k2"} and all(v > 0 for v in se.values())
    for name, true, got in (("fx", K_TRUE[0, 0], cam.K[0, 0]), ("cx", K_TRUE[0, 2], cam.K[0, 2]),
                            ("cy", K_TRUE[1, 2], cam.K[1, 2]), ("k1", DIST_TRUE[0], cam.dist[0])):
        assert abs(got - true) < 4 * se[name], (name, got, true, se[name])
    # the full covariance (poses marginalised) has OpenCV's standard errors on its diagonal, and
    # the truth is inside its 99.9 % ellipsoid (chi^2 on the estimated intrinsics)
    names, cov = read_covariance(out)
    assert names == [n for n in se]
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [se[n] for n in names], rtol=1e-3)
    truth = dict(zip(("fx", "fy", "cx", "cy"), (K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2])))
    truth.update(zip(("k1", "k2", "p1", "p2", "k3"), list(DIST_TRUE) + [0.0] * (5 - len(DIST_TRUE))))
    got = dict(zip(("fx", "fy", "cx", "cy"), (cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2])))
    got.update(zip(("k1", "k2", "p1", "p2", "k3"), cam.dist))
    e = np.array([got[n] - truth[n] for n in names])
    assert float(e @ np.linalg.solve(cov, e)) < chi2.ppf(0.999, len(names))
    bad_out = tmp_path / "bad.yaml"
    with pytest.raises(InputError):
        calibrate_files(paths[:2], {"board": BOARD_DEFAULTS}, bad_out)
    assert not bad_out.exists()


MARKERS = [{"id": i, "center": [x, -0.005, z], "size": 0.025}
           for i, (x, z) in enumerate([(0.03, 0.12), (0.37, 0.12), (0.37, 0.0), (0.03, 0.0)])]


def test_pose_from_four_markers():
    cam = look_at([0.2, -0.5, 0.06], [0.2, 0.0, 0.05], fx=1400.0, fy=1395.0, cx=805.3, cy=497.1, dist=DIST_TRUE)
    # the scene's 8-bit values are linear intensities (not sRGB): hand them over as linear floats
    img = marker_plane_scene(cam, MARKERS, plane_y=-0.005) / 255.0
    items = markers_from_config({"items": MARKERS})
    np.testing.assert_allclose(items[0]["corners_world"], marker_corners_world(MARKERS[0]["center"], 0.025))
    rvec, tvec, rms = pose_from_markers(img, cam, items)
    # acceptance: the markers are put back within 0.3 px
    assert rms < 0.3
    solved = cam.with_pose(rvec, tvec)
    allc = np.vstack([m["corners_world"] for m in items])
    assert np.abs(solved.project(allc) - cam.project(allc)).max() < 0.3
    # corner noise of ~0.1 px over a 0.34 m baseline seen from 0.5 m: centre to about a millimetre
    assert np.linalg.norm(solved.center - cam.center) < 2e-3


def test_markers_not_found():
    cam = look_at([0.2, -0.5, 0.06], [0.2, 0.0, 0.05], fx=1400.0)
    with pytest.raises(InputError, match="none of the configured ArUco markers"):
        pose_from_markers(np.full((1000, 1600), 200, np.uint8), cam, markers_from_config({"items": MARKERS}))
    with pytest.raises(InputError, match="at least one marker"):
        markers_from_config({"items": []})


def test_synthetic_views_put_each_plane_point_where_cv2_projectPoints_does():
    # The calibration views' renderer (render_plane) against OpenCV's conventions: a plane whose
    # texture is a linear ramp of its own coordinate a (then b), seen through a lens with k1, k2,
    # p1, p2 and an off-centre principal point, and read back at the pixels cv2.projectPoints
    # gives (pixel (col, row)'s centre at (col, row), bilinear): the value read must be the a (b)
    # of the projected point. A pixel-centre convention off by half a pixel, a tangential term
    # with the wrong sign or a principal point applied differently moves it by >= 0.1 px; the
    # render itself (2 x 2 samples a pixel, remap's 1/32-texel weights) is good to ~0.005 px.
    import cv2

    from pipeline.optics.camera import Camera
    from pipeline.workflow.synthetic_beam import PlaneTexture, render_plane

    K = np.array([[800.0, 0.0, 331.7], [0.0, 800.0, 191.2], [0.0, 0.0, 1.0]])
    dist = np.array([-0.11, 0.035, 1.5e-3, -1.2e-3, 0.0])
    cam = look_at([0.05, -0.4, 0.03], [0.06, 0.0, 0.035], fx=800.0, width=640, height=400)
    cam = Camera(K, dist, cv2.Rodrigues(cv2.Rodrigues(np.array([0.02, -0.03, 0.01]))[0] @ cam.R)[0],
                 cam.tvec, 640, 400)
    n, ppm = 1400, 4000.0  # 0.35 m square texture, ~2.2 texels a pixel
    ramp = ((np.arange(n) + 0.5) / n).astype(np.float32)
    origin = np.array([-0.12, 0.0, 0.2])
    u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
    img_a = render_plane(cam, PlaneTexture(np.tile(ramp, (n, 1)), ppm, origin, u, v), background=0.0)
    img_b = render_plane(cam, PlaneTexture(np.tile(ramp[:, None], (1, n)), ppm, origin, u, v), background=0.0)
    rng = np.random.default_rng(3)
    ab = rng.uniform(0.03, 0.32, (400, 2))
    X = origin + ab[:, :1] * u + ab[:, 1:] * v
    pix = cam.project(X)
    inside = np.all((pix > 2) & (pix < np.array([637, 397])), axis=1)
    assert inside.sum() > 200
    pix, ab = pix[inside], ab[inside]
    maps = pix.astype(np.float32).reshape(-1, 1, 2)
    got = np.column_stack([cv2.remap(im, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR).ravel() for im in (img_a, img_b)])
    # texture value t <-> plane coordinate t * n / ppm; the error in pixels through the local
    # Jacobian of the projection (finite differences of cv2.projectPoints)
    err = got * n / ppm - ab
    h = 1e-6
    Ja = (cam.project(X[inside] + h * u) - pix) / h
    Jb = (cam.project(X[inside] + h * v) - pix) / h
    err_px = Ja * err[:, :1] + Jb * err[:, 1:]
    assert np.abs(err_px.mean(axis=0)).max() < 0.01, err_px.mean(axis=0)  # measured 0.0003 px
    assert np.abs(err_px).max() < 0.05, np.abs(err_px).max()
