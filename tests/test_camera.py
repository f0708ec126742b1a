"""Camera model: projection against an independent implementation of OpenCV's lens model,
rays through pixels, look_at conventions, YAML round trip, bad input."""

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.optics.camera import Camera, camera_from_config, look_at, read_camera_yaml, write_camera_yaml


def _manual_project(X, K, dist, R, t):
    """OpenCV's pinhole + Brown-Conrady model written out (k1, k2, p1, p2, k3)."""
    k1, k2, p1, p2, k3 = dist
    Xc = X @ R.T + t
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.column_stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])


@pytest.fixture
def cam():
    return look_at([0.2, -0.5, 0.06], [0.2, 0.05, 0.04], fx=1500.0, fy=1490.0, cx=801.3, cy=498.7,
                   width=1600, height=1000, dist=[-0.11, 0.04, 0.001, -0.0005, 0.002])


def test_project_matches_independent_model(cam):
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(0, 0.4, 50), rng.uniform(0, 0.1, 50), rng.uniform(0, 0.08, 50)])
    # both evaluate the same closed form in double precision: agreement to ~1e-9 px
    np.testing.assert_allclose(cam.project(X), _manual_project(X, cam.K, cam.dist, cam.R, cam.tvec), atol=1e-8)


def test_look_at_conventions():
    c = look_at([0.0, -1.0, 0.0], [0.0, 0.0, 0.0], fx=1000.0, width=1001, height=801)
    # target on the optical axis -> principal point; +x world appears right, +z world appears up
    p = c.project(np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.01]]))
    np.testing.assert_allclose(p[0], [500.0, 400.0], atol=1e-9)
    assert p[1, 0] > 500.0 and abs(p[1, 1] - 400.0) < 1e-9
    assert p[2, 1] < 400.0 and abs(p[2, 0] - 500.0) < 1e-9
    np.testing.assert_allclose(c.center, [0.0, -1.0, 0.0], atol=1e-12)


def test_pixel_rays_pass_through_the_points(cam):
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(0, 0.4, 40), rng.uniform(0, 0.1, 40), rng.uniform(0, 0.08, 40)])
    o, d = cam.pixel_rays(cam.project(X))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    # distance of each point from its ray; undistortion is iterated to 1e-14, so ~1e-12 m
    v = X - o
    dist = np.linalg.norm(v - (v * d).sum(1)[:, None] * d, axis=1)
    assert dist.max() < 1e-9
    np.testing.assert_allclose(o, np.broadcast_to(cam.center, o.shape))


def test_undistort_pixels_inverts_distortion(cam):
    ideal = Camera(cam.K, np.zeros(5), cam.rvec, cam.tvec, cam.width, cam.height)
    X = np.array([[0.02, 0.05, 0.07], [0.38, 0.02, 0.01], [0.2, 0.05, 0.04]])
    np.testing.assert_allclose(cam.undistort_pixels(cam.project(X)), ideal.project(X), atol=1e-8)


def test_yaml_round_trip(tmp_path, cam):
    p = tmp_path / "camera.yaml"
    write_camera_yaml(p, cam, rms=0.123, extra={"per_view_errors": np.array([0.1, 0.2])})
    back, info = read_camera_yaml(p)
    np.testing.assert_allclose(back.K, cam.K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.dist, cam.dist, atol=1e-15)
    np.testing.assert_allclose(back.rvec, cam.rvec, atol=1e-15)
    np.testing.assert_allclose(back.tvec, cam.tvec, atol=1e-15)
    assert (back.width, back.height) == (1600, 1000)
    assert info["rms"] == pytest.approx(0.123) and info["per_view_errors"] == pytest.approx([0.1, 0.2])
    assert p.read_text().startswith("%YAML")
    assert [x.name for x in tmp_path.iterdir()] == ["camera.yaml"]  # no temp file left


def test_yaml_bad_inputs(tmp_path, cam):
    with pytest.raises(InputError, match="not found"):
        read_camera_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nfoo: 1\n")
    with pytest.raises(InputError, match="camera_matrix"):
        read_camera_yaml(bad)
    with pytest.raises(InputError, match="does not exist"):
        write_camera_yaml(tmp_path / "nope" / "c.yaml", cam)


def test_camera_from_config(tmp_path, cam):
    c = camera_from_config({"width": 800, "height": 600, "fx": 900.0, "pose": "look_at",
                            "position": [0, -1, 0], "target": [0, 0, 0]})
    assert c.K[0, 2] == pytest.approx(399.5) and c.K[1, 1] == pytest.approx(900.0)
    c2 = camera_from_config({"width": 1600, "height": 1000, "fx": 1000.0, "pose": "rvec_tvec",
                             "rvec": [0.1, 0.2, 0.3], "tvec": [0.0, 0.0, 1.0]})
    np.testing.assert_allclose(c2.rvec, [0.1, 0.2, 0.3])
    write_camera_yaml(tmp_path / "cal.yaml", cam)
    c3 = camera_from_config({"width": 1600, "height": 1000, "calibration_file": "cal.yaml"}, base_dir=tmp_path)
    np.testing.assert_allclose(c3.K, cam.K)
    with pytest.raises(InputError, match="1600x1000"):
        camera_from_config({"width": 800, "height": 600, "calibration_file": "cal.yaml"}, base_dir=tmp_path)
    with pytest.raises(InputError, match="rvec"):
        camera_from_config({"pose": "rvec_tvec"})
    with pytest.raises(InputError, match="coefficients"):
        Camera(np.eye(3), np.zeros(3), width=10, height=10)
    with pytest.raises(InputError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 1], up=[0, 0, 1])
