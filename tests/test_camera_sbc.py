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


def test_pose_error_inherited_from_the_calibration_is_inside_the_fits_pose_covariance(tmp_path):
    # The pose solved with the calibrated intrinsics inherits their error (fx 0.1 % off moves the
    # camera ~0.6 mm along its axis): far outside the pose's own covariance, which holds the
    # intrinsics fixed, but inside it once the calibration's covariance is carried through
    # re-solving the pose from the same corners, as the fit's camera_lens_* parameters move it.
    import numpy as np

    from pipeline.infer.fit import _moved_lens
    from pipeline.measure.calibration import read_covariance
    from pipeline.measure.markers import solve_pnp

    seed = 5
    _, cam = camera_sbc.draw_truth(seed)
    cal = camera_sbc.calibrate_views(cam, tmp_path, seed=seed)
    true_cam = Camera(cam["K"], cam["dist"], cam["rvec"], cam["tvec"], camera_sbc.WIDTH, camera_sbc.HEIGHT)
    items = [{**m, "size": camera_sbc.MARKERS["size"]} for m in camera_sbc.MARKERS["items"]]
    img = marker_plane_scene(true_cam, items, plane_y=-0.005, ppm=4000.0, seed=seed) / 255.0
    cal_cam = Camera(cal["K"], cal["dist"], np.zeros(3), np.zeros(3), camera_sbc.WIDTH, camera_sbc.HEIGHT)
    pose = solve_marker_pose(img, cal_cam, markers_from_config(camera_sbc.MARKERS))
    names, cov = read_covariance(tmp_path / "camera.yaml")
    lam, V = np.linalg.eigh(cov)
    coupling = []
    for j in np.argsort(lam)[::-1]:
        e = np.zeros(9)
        e[[("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3").index(n) for n in names]] = V[:, j] * np.sqrt(lam[j])
        r2, t2, *_ = solve_pnp(pose.object_points, pose.image_points, _moved_lens(cal_cam, e))
        coupling.append(np.r_[r2 - pose.rvec, t2 - pose.tvec])
    err = camera_sbc.camera_errors(cam, cal, pose.to_dict(), np.array(coupling).T)
    assert err["pose_mahalanobis_fixed_intrinsics"] > chi2.ppf(0.999, 6), err
    assert err["pose_mahalanobis"] < chi2.ppf(0.999, 6), err
    # the camera centre's error against the standard deviation the same covariance gives it
    assert err["centre_error_mm"] < 3.0 * err["centre_sd_mm"], err


def test_the_photo_is_never_a_coarser_beam_model_than_the_fits():
    # The draw's photo is its "reality"; the fit's image-offset model renders the beam with the fit
    # config's render section (camera_sbc.FIT_SUB_RAYS). A photo rendered with fewer laser sub-rays, sparser
    # photons or a wider gather kernel than that model is a worse beam than the model of it
    # (16 sub-rays and a 1 mm kernel against this: D of draws 0-4 moved by up to 0.66 %, issue 17).
    from pipeline import config

    truth, cam = camera_sbc.draw_truth(0)
    photo = config.validate(camera_sbc.render_config(truth, cam, 0), "<photo>")["render"]
    model = config.validate(camera_sbc.fit_config(truth, 0, "camera.yaml"), "<fit>")["render"]
    assert photo["sub_rays"] >= model["sub_rays"], (photo["sub_rays"], model["sub_rays"])
    # photons per metre of beam (a null spacing is the renderer's rule for the sub-ray count)
    from pipeline.render.photons import photon_spacing
    assert photo["sub_rays"] / photon_spacing(photo) >= model["sub_rays"] / photon_spacing(model)
    assert photo["kernel_radius"] <= model["kernel_radius"]
    # and the sampler's cap lets a chain of the bench's size meet its own stopping rule: continued
    # from 400 steps, draws 0-5 reached it at 800-1100 steps with tau 35-50 (burn-in 2 tau)
    assert camera_sbc.SAMPLER["max_steps"] >= (camera_sbc.SAMPLER["target_tau"] + 2) * 50
