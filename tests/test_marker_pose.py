"""The camera pose from ArUco markers: unbiased corners, a covariance that matches the scatter, and
the fit reading each photo's pose (or one shared pose) from the extraction's sidecars."""

import json

import numpy as np
import pytest
from conftest import CONFIGS

from pipeline import config
from pipeline.errors import InputError
from pipeline.infer.fit import attach_camera_poses
from pipeline.infer.forward import ForwardModel
from pipeline.measure import markers
from pipeline.optics.camera import look_at

TW = 0.005
SPOTS = [(0.03, 0.125), (0.37, 0.125), (0.03, 0.015), (0.37, 0.015)]


def _markers(size=0.02):
    return {"dictionary": "DICT_4X4_50", "size": size,
            "items": [{"id": k, "center": [x, -TW, z]} for k, (x, z) in enumerate(SPOTS)]}


def _centre(rvec, tvec):
    return look_at([0, -1, 0], [0, 0, 0]).with_pose(rvec, tvec).center


@pytest.fixture(scope="module")
def rendered():
    """Four 20 mm markers on the front glass, rendered by rrte from 1 m (fx 2000 px: 40 px markers),
    8 x 8 rays in the pixels near an edge: with 2 x 2 everywhere the edges' sampling noise alone
    (0.09 px rms in the corners) moves the camera 1.6 mm."""
    from pipeline.render import photo, render
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cfg["camera"].update(width=820, height=320, fx=2000.0, position=[0.205, -1.0, 0.072], target=[0.2, 0.05, 0.07],
                         up=[0.02, 0.0, 1.0])
    cfg["render"].update(laser=False, supersample=1, edge_supersample=8)
    cfg["markers"] = _markers()
    res = render.render(cfg, progress=False)
    return cfg, res["camera"], photo.to_srgb8(res["rgb"], exposure=10)


def test_refined_marker_corners_put_the_camera_within_0_3_mm(rendered):
    cfg, cam, img8 = rendered
    mk = markers.markers_from_config(cfg["markers"])
    refined = markers.solve_marker_pose(img8, cam, mk)
    aruco = markers.solve_marker_pose(img8, cam, mk, refine=False)
    assert sorted(refined.ids) == [0, 1, 2, 3]
    err = np.linalg.norm(_centre(refined.rvec, refined.tvec) - cam.center)
    assert err < 3e-4, err
    # the corners the pose came from are on the true projections to ~0.02 px (measured 0.018 max)
    world = {m["id"]: m["corners_world"] for m in mk}
    truth = np.vstack([cam.project(world[i]) for i in refined.ids])
    assert np.abs(refined.image_points - truth).max() < 0.06
    # ArUco's own corners lie inside the squares: the test can tell the difference
    assert np.abs(aruco.image_points - truth).max() > 0.3
    assert refined.reprojection_rms_px < 0.5 * aruco.reprojection_rms_px


def test_refined_corners_are_exact_on_sharp_and_blurred_edges_at_any_sub_pixel_phase():
    """A dark square box-filtered exactly (each pixel its covered fraction), with and without a
    lens-like blur: the edge sums locate its corners at every sub-pixel phase, where a half-way
    crossing of interpolated pixels is off by up to ~0.09 px on the one-pixel-sharp edges."""
    import cv2
    rng = np.random.default_rng(4)
    c = np.arange(90)
    overlap = lambda a, b: np.clip(np.minimum(c + 0.5, b) - np.maximum(c - 0.5, a), 0, 1)  # noqa: E731
    for trial in range(6):
        x0, y0 = 25 + rng.uniform(0, 1), 22 + rng.uniform(0, 1)
        x1, y1 = x0 + 40 + rng.uniform(0, 1), y0 + 40 + rng.uniform(0, 1)
        lin = (0.6 - 0.55 * np.outer(overlap(y0, y1), overlap(x0, x1))).astype(np.float32)
        if trial % 2:
            lin = cv2.GaussianBlur(lin, (0, 0), 0.8)
        truth = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])  # pixel (col, row) centred at (col, row)
        start = truth + rng.uniform(-0.5, 0.5, truth.shape)  # ArUco's corners: half a pixel off
        found = markers.refine_marker_corners(lin, start)
        # sharp: exact to rounding; blurred: the blur's tail beyond the window (~4 sigma) is left
        assert np.abs(found - truth).max() < (1e-3 if trial % 2 else 1e-6), (trial, found - truth)


def test_refinement_converges_from_aruco_corners_pixels_off():
    """ArUco's corners of a small marker in a JPEG can be 1-2.5 px off (seen in the camera SBC: a
    24 px marker, 2.55 px): the edge-line passes repeat until they settle and land near the
    square, where two passes and a guard against moving farther than the profile's reach kept
    ArUco's corners (measured there: the camera centre 6.2 -> 1.9 mm off)."""
    import cv2
    rng = np.random.default_rng(7)
    c = np.arange(60)
    overlap = lambda a, b: np.clip(np.minimum(c + 0.5, b) - np.maximum(c - 0.5, a), 0, 1)  # noqa: E731
    errs = []
    for trial in range(8):
        x0, y0 = 18 + rng.uniform(0, 1), 17 + rng.uniform(0, 1)
        x1, y1 = x0 + 24 + rng.uniform(0, 1), y0 + 24 + rng.uniform(0, 1)
        lin = cv2.GaussianBlur((0.4 - 0.36 * np.outer(overlap(y0, y1), overlap(x0, x1))).astype(np.float32), (0, 0), 0.8)
        truth = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        start = np.round(truth + rng.choice([-1, 1], truth.shape) * rng.uniform(2.3, 2.9, truth.shape))
        errs.append(np.abs(markers.refine_marker_corners(lin, start) - truth))
    errs = np.array(errs)
    # a 24 px marker's profiles reach 2.7 px either side of the edge, and the passes can settle
    # a few tenths off where the window's whole-pixel ends mix the blur into the levels (from
    # half a pixel off: 0.05 px rms, 0.14 max); the start was >= 2.3 px off
    assert errs.max() < 0.5, errs.max()
    assert np.sqrt(np.mean(errs ** 2)) < 0.2, np.sqrt(np.mean(errs ** 2))


def test_pose_covariance_is_the_scatter_of_repeated_solutions():
    cam = look_at([0.21, -1.0, 0.075], [0.2, 0.05, 0.07], up=[0.03, 0, 1], fx=2400.0, width=880, height=320,
                  dist=[-0.08, 0.02, 0, 0, 0])
    O = np.vstack([m["corners_world"] for m in markers.markers_from_config(_markers())])
    P0 = cam.project(O)
    rng = np.random.default_rng(3)
    sigma = 0.1
    sols, covs = [], []
    for _ in range(300):
        rvec, tvec, cov, _, s = markers.solve_pnp(O, P0 + rng.normal(0, sigma, P0.shape), cam)
        sols.append(np.r_[rvec, tvec])
        covs.append(cov)
    emp = np.cov(np.array(sols).T)
    rep = np.mean(covs, axis=0)
    # each component's standard deviation within 15 % (300 draws: ~4 % sampling error), and the
    # strong correlations (translation against rotation: the pose's weak direction) reproduced
    np.testing.assert_allclose(np.sqrt(np.diag(rep)), np.sqrt(np.diag(emp)), rtol=0.15)
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    strong = np.abs(corr(emp)) > 0.5
    assert strong.sum() > 6  # more than the diagonal
    assert np.abs(corr(rep) - corr(emp))[strong].max() < 0.05


def _sidecar(tmp_path, name, pose):
    csv = tmp_path / f"{name}.csv"
    csv.write_text("")
    (tmp_path / f"{name}.json").write_text(json.dumps({"pose_from_markers": pose.to_dict()}))
    return csv


def test_the_fit_reads_each_photos_pose_or_one_shared_pose(tmp_path):
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cfg["camera"].update(pose="markers", width=1280, height=800, fx=2400.0)
    base = look_at([0.2, -1.0, 0.05], [0.2, 0.05, 0.05], fx=2400.0, width=1280, height=800)
    moved = look_at([0.203, -1.0, 0.052], [0.2, 0.05, 0.05], fx=2400.0, width=1280, height=800)
    O = np.vstack([m["corners_world"] for m in markers.markers_from_config(_markers())])
    rng = np.random.default_rng(0)
    poses = []
    for cam in (base, moved):
        P = cam.project(O) + rng.normal(0, 0.05, (len(O), 2))
        r, t, cov, rms, s = markers.solve_pnp(O, P, cam)
        poses.append(markers.MarkerPose(r, t, cov, rms, s, O, P, [0, 1, 2, 3]))
    csvs = [_sidecar(tmp_path, f"p{i}", p) for i, p in enumerate(poses)]
    cfg["fit"] = {"times": [86400.0, 172800.0]}
    attach_camera_poses(cfg, csvs)
    fm = ForwardModel(cfg)
    assert len(fm.cams) == 2
    for cam, truth in zip(fm.cams, (base, moved)):
        assert np.linalg.norm(cam.center - truth.center) < 2e-3
    assert np.linalg.norm(fm.cams[1].center - fm.cams[0].center) > 2e-3  # the photos' own poses
    # a camera that did not move: one pose from the corners of both photos
    cfg["camera"]["marker_pose"] = "shared"
    attach_camera_poses(cfg, csvs[:1] * 2)
    shared = ForwardModel(cfg)
    assert len(shared.cams) == 1
    one = np.asarray(cfg["fit"]["camera_poses"][0]["covariance"])
    assert np.all(np.diag(one) < np.diag(poses[0].covariance))  # twice the corners: a tighter pose
    assert np.linalg.norm(shared.cams[0].center - base.center) < 2e-3
    # the two photos' beams are predicted through their own poses
    assert np.abs(fm({}, 1)[:5] - fm({}, 0)[:5]).max() > 1.0


def test_a_missing_marker_pose_is_a_clear_error(tmp_path):
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cfg["camera"]["pose"] = "markers"
    csv = tmp_path / "c.csv"
    csv.write_text("")
    with pytest.raises(InputError, match="has no JSON sidecar"):
        attach_camera_poses(cfg, [csv])
    (tmp_path / "c.json").write_text(json.dumps({"pose_from_markers": None}))
    with pytest.raises(InputError, match="has no marker pose"):
        attach_camera_poses(cfg, [csv])
    with pytest.raises(InputError, match="extract the photos with this config"):
        ForwardModel(cfg)


def test_intrinsics_errors_move_the_pose_so_the_markers_stay_put(tmp_path):
    """A changed focal length re-solves the pose from the same corners (the coupling): the markers
    then reproject where the photo shows them, and the camera moves along its axis."""
    from pipeline.infer.forward import CAMERA_INTRINSICS
    cfg, cam, O, P, csv = _calibrated_marker_photo(tmp_path)
    fs = {"parameters": {}, "camera_uncertainty": False}
    cfg["fit"] = fs
    from pipeline.infer.fit import camera_setup
    camera_setup(cfg, fs, [csv])
    assert fs["camera_intrinsics_sd"] == {"fx": 6.0, "cx": 2.0, "cy": 2.0, "k1": 0.01}
    fm = ForwardModel(cfg)
    j = CAMERA_INTRINSICS.index("fx")
    values = list(fm._values({}, 0))
    values[8 + j] = 1.0
    R, C, K, lens = fm._camera(0, tuple(values))
    from pipeline.optics.camera import Camera
    import cv2
    moved = Camera(np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]]), lens[0][:5], cv2.Rodrigues(R)[0], -R @ C,
                   1280, 800)
    assert np.abs(moved.project(O) - P).max() < 0.05  # the markers stay put
    assert abs(np.linalg.norm(C - cam.center) - 6.0 / 2400.0 * 1.0) < 2e-4  # ~1 m * dfx / fx along the axis


def test_camera_uncertainty_adds_the_camera_errors_the_beam_can_see(tmp_path):
    from pipeline.infer.fit import camera_setup
    cfg, cam, O, P, csv = _calibrated_marker_photo(tmp_path)
    added = {}
    for threshold in (0.0, 1e6):
        fs = {"parameters": {"D": {"prior": "uniform", "lower": 1e-10, "upper": 1e-9}}, "camera_uncertainty": True,
              "camera_min_shift_px": threshold}
        cfg["fit"] = fs
        camera_setup(cfg, fs, [csv])
        added[threshold] = sorted(set(fs["parameters"]) - {"D"})
    assert added[0.0] == sorted(["camera_fx", "camera_cx", "camera_cy", "camera_k1"] + [f"camera_pose_{i}" for i in range(6)])
    assert added[1e6] == []
    cfg["fit"] = fs = {"parameters": {}, "camera_uncertainty": True}
    cfg["camera"]["pose"] = "look_at"
    cfg["camera"]["calibration_file"] = None
    with pytest.raises(InputError, match="no known uncertainty"):
        camera_setup(cfg, fs, [csv])


def _calibrated_marker_photo(tmp_path):
    """A config with a calibration file (with standard errors) and pose: markers, and one
    centerline whose sidecar holds the pose solved from exactly projected marker corners."""
    from pipeline.optics.camera import write_camera_yaml
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cam = look_at([0.2, -1.0, 0.05], [0.2, 0.05, 0.05], fx=2400.0, width=1280, height=800)
    cal = tmp_path / "camera.yaml"
    write_camera_yaml(cal, cam, extra={"std_intrinsics": np.array([6.0, 6.0, 2.0, 2.0, 0.01, 0.02, 0, 0, 0])})
    cfg["camera"].update(pose="markers", width=1280, height=800, calibration_file=str(cal))
    O = np.vstack([m["corners_world"] for m in markers.markers_from_config(_markers())])
    P = cam.project(O)
    r, t, cov, rms, s = markers.solve_pnp(O, P, cam)
    csv = _sidecar(tmp_path, "p0", markers.MarkerPose(r, t, cov, rms, s, O, P, [0, 1, 2, 3]))
    return cfg, cam, O, P, csv
