"""The camera of a camera-SBC draw (pipeline/workflow/camera_sbc.py) measured the user's way:
ChArUco views through the draw's true lens calibrated by ``rrte calibrate``'s code must recover
the true intrinsics within a few of the standard errors the calibration reports, and the ArUco
marker pose must lie within its reported covariance."""

from scipy.stats import chi2

from pipeline.measure.markers import markers_from_config, solve_marker_pose
from pipeline.optics.camera import Camera
from pipeline.workflow import camera_sbc
from pipeline.workflow.synthetic_beam import marker_plane_scene


def test_draw_calibration_and_marker_pose_within_reported_errors(tmp_path):
    _, cam = camera_sbc.draw_truth(3)
    # the draw's camera is a lab's: distorted, off-centre, turned by up to 3 degrees
    assert cam["dist"][0] < -0.01 and abs(cam["K"][0, 2] - (camera_sbc.WIDTH - 1) / 2) > 0.0
    cal = camera_sbc.calibrate_views(cam, tmp_path, seed=3)
    sd = cal["std"]
    for name, got, want in (("fx", cal["K"][0, 0], cam["K"][0, 0]), ("cx", cal["K"][0, 2], cam["K"][0, 2]),
                            ("cy", cal["K"][1, 2], cam["K"][1, 2]), ("k1", cal["dist"][0], cam["dist"][0])):
        assert sd[name] > 0
        assert abs(got - want) < 4.0 * sd[name], (name, got, want, sd[name])
    # the standard errors are those of a few-view calibration, not zero and not huge
    assert 0.02 < sd["fx"] / cam["K"][0, 0] * 100 < 2.0
    # the markers of the bench seen through the true lens and pose: the pose solved with the true
    # intrinsics lies within its covariance (chi^2, 6 degrees of freedom, 99.9 %)
    true_cam = Camera(cam["K"], cam["dist"], cam["rvec"], cam["tvec"], camera_sbc.WIDTH, camera_sbc.HEIGHT)
    items = [{**m, "size": camera_sbc.MARKERS["size"]} for m in camera_sbc.MARKERS["items"]]
    img = marker_plane_scene(true_cam, items, plane_y=-0.005, ppm=4000.0, seed=3) / 255.0
    pose = solve_marker_pose(img, true_cam, markers_from_config(camera_sbc.MARKERS))
    assert sorted(pose.ids) == [0, 1, 2, 3]
    err = camera_sbc.camera_errors(cam, {**cal, "K": cam["K"], "dist": cam["dist"]},
                                   {"rvec": pose.rvec, "tvec": pose.tvec, "covariance": pose.covariance})
    assert err["pose_mahalanobis"] < chi2.ppf(0.999, 6), err
    assert err["centre_error_mm"] < 2.0, err
