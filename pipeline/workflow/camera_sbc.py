"""Simulation-based calibration of D with the camera measured the way a user measures it (issue 17).

Every draw builds its own experiment and runs the user's path through it:

1. the physics from the prior (:data:`PRIORS`: D and the laser's height offset; the rest of the
   medium is the default scene's, known to the fit);
2. a true camera around a lab-like setup (:func:`true_camera`): focal length, principal point,
   radial and tangential distortion, the camera centre off the nominal by ~1 cm and the view
   turned by up to 3 degrees in yaw, pitch and roll;
3. ChArUco views rendered through that lens (:func:`pipeline.workflow.synthetic_beam.charuco_views`)
   and calibrated by ``rrte calibrate``'s code (``distortion_model: auto``,
   :func:`pipeline.measure.calibration.calibrate_files`);
4. the photo rendered by ``rrte simulate --photo`` through the true camera, with four ArUco markers
   on the front glass (:data:`MARKERS`);
5. ``rrte extract`` with the calibrated camera and ``camera.pose: markers`` (the pose and its
   covariance from :func:`pipeline.measure.markers.solve_marker_pose`), then ``rrte fit`` and
   ``rrte sample`` with ``fit.camera_uncertainty`` on (the camera's errors as nuisance
   parameters, :mod:`pipeline.infer.forward`).

The rank of the true D among the posterior draws and whether the central 68 % / 95 % intervals
contain it are recorded per draw, with what the camera measurement got wrong in units of its own
reported errors (intrinsics in the calibration's standard errors, the marker pose's error as a
Mahalanobis distance in its covariance) and how far the measured camera moves the beam at the
true parameters compared with the spread the posterior's camera nuisance parameters allow.

Per-draw work is small (640 x 400 photos, 8 calibration views, a chain of at most 2000 steps) and
every draw is one JSON file written atomically into the run's folder as it finishes, so a killed
run continues where it stopped (``python -m pipeline.workflow.camera_sbc --draws N --folder DIR``).
:func:`bench_camera_sbc` is the ``camera_sbc_*`` part of ``rrte bench infer``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import multiprocessing
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from .. import config

WIDTH, HEIGHT = 640, 400
#: nominal focal length (px): the default scene's 1280 px camera at half the resolution
FX = 800.0
#: the lab's nominal camera: 0.6 m in front of the tank's middle, looking at the laser's plane
POSITION, TARGET = (0.2, -0.6, 0.04), (0.2, 0.05, 0.04)
#: four 20 mm markers on the outer face of the front glass, above the beam at both ends
MARKERS = {"dictionary": "DICT_4X4_50", "size": 0.02, "items": [
    {"id": i, "center": [x, -0.005, z]} for i, (x, z) in enumerate([(0.04, 0.125), (0.36, 0.125),
                                                                    (0.04, 0.07), (0.36, 0.07)])]}
#: the fit's priors; the truth of each draw is drawn from them
PRIORS = {
    "D": {"prior": "loguniform", "lower": 2e-10, "upper": 1e-9, "scale": "log", "unit": "m^2/s"},
    "laser_dz": {"prior": "normal", "mu": 0.0, "sigma": 5e-4, "lower": -2e-3, "upper": 2e-3, "unit": "m"},
    "s_extra_px": {"prior": "loguniform", "lower": 0.01, "upper": 2.0, "scale": "log", "unit": "px"},
}
#: a 1.5 mm beam (1/e^2 radius) is ~1 px sigma at this scale, as the default scene's beam is at 1280 px
LASER_WAIST = 1.5e-3
#: the photo's render, the draw's "reality": its beam is never a coarser model than the fit's own
#: (the image-offset model renders with the render defaults, 96 sub-rays, 0.1 mm photon spacing,
#: 0.5 mm kernel): 384 sub-rays at the defaults' spacing and kernel. With 16 sub-rays and a 1 mm
#: kernel, as before, the photo's beam was a worse model than the fit's; going from that to this
#: moved draws 0-4's D by -0.15, +0.11, -0.32, -0.02, +0.66 % (the marker pose, solved from the new
#: photo, changing with it) against posterior sds of 0.12-0.30 %; over the 30 draws z RMS 1.36 ->
#: 0.99, coverage 0.53 / 0.83 -> 0.73 / 0.93 (with the 2000-step cap; docs/camera.md section 4).
#: The markers' paper reflects a tenth of the beam's peak radiance, as in a photo exposed for the beam.
#: 4 x 4 rays in the pixels near an edge, which a sensor integrates over: with one ray at each
#: pixel's centre the markers' edges are aliased and their corners come out 0.42 px rms off
#: (draws 0 and 1: the camera centre 2.2 and 7.3 mm off); with 4 x 4, 0.10-0.13 px (0.9-2.4 mm)
RENDER = {"sub_rays": 384, "photon_spacing": 1e-4, "kernel_radius": 5e-4, "edge_supersample": 4,
          "background": {"type": "checkerboard", "plane_y": 0.3, "origin": [5.0, 5.0], "square": 0.001,
                         "squares": [1, 1], "white": 0.003, "black": 0.0003, "wall": 0.0003,
                         "edge_softness": 0.3}}
N_VIEWS = 8
#: the fit's evaluation cap: with 4000 the first (uncorrelated) fit of draw 8 stopped at it (3381
#: evaluations of its local polish) and rrte sample refused the unconverged fit
MAXEVAL = 10000
#: 40 walkers: emcee needs twice the free parameters, and a draw's fit can have 18 (D, laser_dz,
#: s_extra_px, 9 lens axes, 6 pose axes; with 32, draw 7 of the camera SBC was refused).
#: A cap of 2000 steps: at 400 every chain stopped at the cap with tau estimated ~25; continued,
#: draws 0-5 met the 20 tau rule at 800-1100 steps with tau 35-50 (posterior sd of ln D +4 % on
#: average, z moved by at most 0.16: the short chains were not what made the intervals narrow)
SAMPLER = {"nwalkers": 40, "max_steps": 2000, "check_every": 50, "target_tau": 20, "tau_rtol": 0.2}
#: the fit's image-offset model renders the beam with 96 sub-rays (photons every 0.1 mm): the
#: setting the coverage in docs/camera.md was measured with. The default became 512 sub-rays
#: after it (docs/renderer.md); with it the photo (RENDER's 384) would be the coarser beam, and
#: one image-offset prediction of lab_series photo 0 took 6.5-6.7 s of CPU against 4.1-5.5 s
FIT_SUB_RAYS = 96


# ----------------------------------------------------------------------------- one draw's experiment
def true_camera(rng: np.random.Generator) -> dict[str, Any]:
    """A camera as a lab sets it up: intrinsics, distortion and a pose near the nominal one.

    Returns ``K`` (3, 3), ``dist`` (5,) and the world -> camera ``rvec``, ``tvec``.
    """
    from ..optics.camera import look_at

    fx = FX * math.exp(rng.normal(0.0, 0.03))
    cx = (WIDTH - 1) / 2 + rng.normal(0.0, 6.0)
    cy = (HEIGHT - 1) / 2 + rng.normal(0.0, 6.0)
    dist = np.array([rng.uniform(-0.12, -0.02), rng.uniform(0.0, 0.04), rng.normal(0.0, 5e-4),
                     rng.normal(0.0, 5e-4), 0.0])
    centre = np.array(POSITION) + rng.normal(0.0, [0.01, 0.02, 0.005])
    cam = look_at(centre, TARGET, fx=fx, width=WIDTH, height=HEIGHT)
    # yaw, pitch and roll about the camera's own axes: the view is not aimed exactly
    turn = cv2.Rodrigues(np.radians(rng.uniform(-3.0, 3.0, 3)))[0]
    R = turn @ cam.R
    K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
    return {"K": K, "dist": dist, "rvec": cv2.Rodrigues(R)[0].ravel(), "tvec": -R @ centre}


def _scene(truth: dict[str, float]) -> dict:
    """The default scene with the draw's physics and the bench's laser and markers."""
    raw, _ = config.read_yaml(config.DEFAULT_CONFIG)
    raw["name"] = "camera_sbc"
    raw["medium"]["D"] = float(truth["D"])
    raw["laser"]["waist"] = LASER_WAIST
    raw["markers"] = json.loads(json.dumps(MARKERS))
    raw["photo"] = {"capture_time": "2024-03-02T09:00:00"}
    return raw


def render_config(truth: dict[str, float], cam: dict[str, Any], seed: int) -> dict:
    """What ``rrte simulate`` renders: the true camera, the laser at its true height."""
    raw = _scene(truth)
    raw["laser"]["position"][2] += float(truth["laser_dz"])
    K = cam["K"]
    raw["camera"] = {"width": WIDTH, "height": HEIGHT, "fx": float(K[0, 0]), "fy": float(K[1, 1]),
                     "cx": float(K[0, 2]), "cy": float(K[1, 2]), "dist": [float(v) for v in cam["dist"]],
                     "pose": "rvec_tvec", "rvec": [float(v) for v in cam["rvec"]],
                     "tvec": [float(v) for v in cam["tvec"]]}
    raw["render"] = {**json.loads(json.dumps(RENDER)), "seed": seed}
    raw["photo"]["seed"] = seed
    return raw


def fit_config(truth: dict[str, float], seed: int, calibration_file: str | os.PathLike,
               sampler: dict | None = None) -> dict:
    """What the experimenter knows: the tank, laser and markers, the calibration file, the priors."""
    raw = _scene({**truth, "D": math.sqrt(PRIORS["D"]["lower"] * PRIORS["D"]["upper"])})
    raw["camera"] = {"width": WIDTH, "height": HEIGHT, "calibration_file": str(calibration_file), "pose": "markers"}
    raw["fit"] = {"parameters": json.loads(json.dumps(PRIORS)), "times": [raw["medium"]["time"]],
                  "likelihood": {"correlation": "ar1"}, "camera_uncertainty": True,
                  "optimizer": {"n_starts": 1, "maxeval": MAXEVAL, "seed": seed},
                  "sampler": {**SAMPLER, **(sampler or {}), "seed": seed}}
    raw["render"] = {"sub_rays": FIT_SUB_RAYS}
    return raw


def draw_truth(seed: int) -> tuple[dict[str, float], dict[str, Any]]:
    """The draw's physics (from :data:`PRIORS`) and its true camera."""
    from ..infer.priors import ParameterSet

    rng = np.random.default_rng([17, seed])
    params = ParameterSet.from_config({k: v for k, v in PRIORS.items() if k != "s_extra_px"})
    truth = params.to_dict(params.sample_prior(1, rng)[0])
    return truth, true_camera(rng)


def calibrate_views(cam: dict[str, Any], folder: Path, seed: int, n_views: int = N_VIEWS,
                    size: tuple[int, int] = (WIDTH, HEIGHT)) -> dict[str, Any]:
    """ChArUco views through the true lens, calibrated by ``rrte calibrate``'s code into
    ``folder/camera.yaml``; the calibrated intrinsics, their standard errors and the RMS."""
    from ..measure.calibration import (
        calibrate_files,
        calibration_config,
        make_board,
        read_standard_errors,
    )
    from ..optics.camera import read_camera_yaml
    from .synthetic_beam import charuco_views

    out = folder / "camera.yaml"
    if out.is_file():  # a resumed draw: calibrated already
        got, info = read_camera_yaml(out)
        return {"K": got.K, "dist": got.dist, "rms_px": float(info.get("rms") or math.nan),
                "std": read_standard_errors(out)}
    section = {"distortion_model": "auto"}
    board = make_board(calibration_config(section)["board"])
    images, _ = charuco_views(board, cam["K"], cam["dist"], size, n_views=n_views, seed=seed)
    paths = []
    for i, im in enumerate(images):
        p = folder / f"view_{i}.png"
        cv2.imwrite(str(p), im)
        paths.append(p)
    got, rms, _ = calibrate_files(paths, section, out)
    for p in paths:
        p.unlink()
    return {"K": got.K, "dist": got.dist, "rms_px": rms, "std": read_standard_errors(out)}


def camera_errors(cam: dict[str, Any], cal: dict[str, Any], pose: dict[str, Any],
                  coupling: np.ndarray | None = None) -> dict[str, float]:
    """What the camera measurement got wrong, in units of its own reported errors.

    ``z_fx``, ``z_cx``, ``z_cy``, ``z_k1``: calibrated minus true over the calibration's standard
    error; ``pose_mahalanobis``: the marker pose's error (rvec, tvec) in the covariance the fit
    gives it, the pose's own (the corners' scatter, intrinsics held fixed) plus the calibration's
    carried through re-solving the pose (``coupling``: the pose's change per unit of each
    ``camera_lens_*`` axis, :func:`pipeline.infer.fit.attach_camera_poses`), a chi^2 with 6
    degrees of freedom when both are honest; ``pose_mahalanobis_fixed_intrinsics``: in the pose's
    own covariance alone (the intrinsics' errors, which the pose inherits, then count as pose
    error); ``centre_error_mm``: the solved camera centre's distance from the true one, and
    ``centre_sd_mm``: its standard deviation from the same covariance (the root of the trace).
    """
    K, Kc, sd = cam["K"], cal["K"], cal["std"]
    out = {"z_fx": (Kc[0, 0] - K[0, 0]) / sd["fx"], "z_cx": (Kc[0, 2] - K[0, 2]) / sd["cx"],
           "z_cy": (Kc[1, 2] - K[1, 2]) / sd["cy"],
           "z_k1": (cal["dist"][0] - cam["dist"][0]) / sd["k1"] if "k1" in sd else math.nan}
    for i, name in ((2, "p1"), (3, "p2")):
        out[f"z_{name}"] = (cal["dist"][i] - cam["dist"][i]) / sd[name] if name in sd else math.nan
    e = np.r_[np.asarray(pose["rvec"]) - cam["rvec"], np.asarray(pose["tvec"]) - cam["tvec"]]
    own = np.asarray(pose["covariance"], float)
    A = np.zeros((6, 0)) if coupling is None else np.asarray(coupling, float)
    cov = own + A @ A.T
    out["pose_mahalanobis"] = float(e @ np.linalg.pinv(cov) @ e)
    out["pose_mahalanobis_fixed_intrinsics"] = float(e @ np.linalg.pinv(own) @ e)
    c0 = _centre(pose["rvec"], pose["tvec"])
    out["centre_error_mm"] = 1e3 * float(np.linalg.norm(c0 - _centre(cam["rvec"], cam["tvec"])))
    # the centre's Jacobian in (rvec, tvec) by central differences (C = -R^T t)
    J = np.zeros((3, 6))
    p0 = np.r_[pose["rvec"], pose["tvec"]]
    for j in range(6):
        h = np.zeros(6)
        h[j] = 1e-7
        J[:, j] = (_centre((p0 + h)[:3], (p0 + h)[3:]) - _centre((p0 - h)[:3], (p0 - h)[3:])) / 2e-7
    out["centre_sd_mm"] = 1e3 * float(math.sqrt(max(np.trace(J @ cov @ J.T), 0.0)))
    return {k: float(v) for k, v in out.items()}


def _centre(rvec, tvec) -> np.ndarray:
    R = cv2.Rodrigues(np.asarray(rvec, float))[0]
    return -R.T @ np.asarray(tvec, float)


def _rms_distance(points: np.ndarray, poly: np.ndarray) -> float:
    """RMS distance of one beam's points to another's polyline, px (pieces split at NaN rows)."""
    from .synthetic_beam import distance_to_polyline

    p = np.asarray(points, float)
    p = p[np.all(np.isfinite(p), axis=1)]
    q = np.asarray(poly, float)
    q = q[np.all(np.isfinite(q), axis=1)]
    if len(p) == 0 or len(q) < 2:
        return math.nan
    return float(np.sqrt(np.mean(distance_to_polyline(p, q)[0] ** 2)))


def _true_forward(render_cfg: dict, times: Sequence[float]):
    """The fit's forward model with the true camera (the render's), defaults filled in, as a
    function of theta: the render's config has the laser at its true height already, so theta's
    ``laser_dz`` is not added again (it was, before: the 'true' beam had the laser shifted twice,
    which put a spurious 0.1-1 px into ``camera_beam_shift_px``)."""
    from ..infer import forward

    tc = {k: v for k, v in render_cfg.items() if k not in ("render", "photo", "markers")}
    fm = forward.build_forward_model({**config.validate(tc, "<camera_sbc true camera>"), "fit": {"times": list(times)}})
    return lambda theta, k=0: fm({**theta, "laser_dz": 0.0}, k)


def beam_shift(fit_cfg: dict, true_cfg: dict, truth: dict[str, float], like: Any, names: Sequence[str]) -> dict:
    """How far the measured camera moves the predicted beam at the true physics, px RMS
    (``camera_beam_shift_px``), beside what one standard error of each camera nuisance parameter
    moves it, added in quadrature (``camera_prior_shift_px``): a ratio well above 1 is a camera
    error the posterior's camera parameters cannot explain."""

    theta = {k: float(truth[k]) for k in ("D", "laser_dz")}
    true_beam = np.asarray(_true_forward(true_cfg, fit_cfg["fit"]["times"])(theta, 0))
    fm = like.forward
    seen = np.asarray(fm(theta, 0))
    per = {}
    for n in names:
        if n.startswith("camera_"):
            per[n] = _rms_distance(np.asarray(fm({**theta, n: 1.0}, 0)), seen)
    prior = math.sqrt(sum(v ** 2 for v in per.values() if math.isfinite(v)))
    return {"camera_beam_shift_px": _rms_distance(seen, true_beam), "camera_prior_shift_px": prior,
            "camera_shift_per_sd_px": per}


def _signed_offsets(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance of each point from a polyline (left of its direction positive), px."""
    from .synthetic_beam import distance_to_polyline

    dist, s = distance_to_polyline(points, poly)
    seg = np.diff(poly, axis=0)
    s0 = np.r_[0.0, np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))]
    i = np.clip(np.searchsorted(s0, s) - 1, 0, len(seg) - 1)
    foot = poly[i] + seg[i] * ((s - s0[i]) / np.maximum(np.hypot(seg[i, 0], seg[i, 1]), 1e-12))[:, None]
    d = points - foot
    return np.sign(seg[i, 0] * d[:, 1] - seg[i, 1] * d[:, 0]) * dist


def camera_diagnosis(seed: int, folder: str | os.PathLike, sigma_px: float = 0.1,
                     corr_length_px: float = 3.5) -> dict[str, Any]:
    """Which camera error the posterior misses, without a render or a chain: the draw's camera
    calibrated as in :func:`run_draw`, its marker pose solved by the real marker code from a photo
    of the markers alone (:func:`pipeline.workflow.synthetic_beam.marker_plane_scene`, the
    independent plane renderer, through the true lens and pose), the fit's camera nuisance
    parameters set up by ``rrte fit``'s code from that pose; then, at the true physics, the
    measured camera's beam compared with the true camera's (signed offsets across the beam, px).

    Linearised, the offsets are explained by the camera parameters (units of their standard
    errors; ``camera_needed_sd``: the least-squares values without priors, ``camera_rms_after_px``:
    what is left) and by ln D and the laser height with the camera held at its measured value
    (``lnD_shift_camera_fixed``, the bias a fit that trusts the camera gets) or with the camera
    parameters free under their N(0, 1) priors and independent errors of ``sigma_px`` every
    ``corr_length_px`` (``lnD_shift_camera_free``, in its sd ``lnD_z_camera_free``).
    ``beam_offset_true_tangential_px``: the offset left with the calibration's p1, p2 replaced by
    the true ones (the pose re-solved with that lens).
    """
    from ..infer import fit as fitmod
    from ..measure.markers import markers_from_config, solve_marker_pose
    from ..optics.camera import Camera
    from .synthetic_beam import marker_plane_scene

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    truth, cam = draw_truth(seed)
    cal = calibrate_views(cam, d, seed)
    true_cam = Camera(cam["K"], cam["dist"], cam["rvec"], cam["tvec"], WIDTH, HEIGHT)
    items = [{**m, "size": MARKERS["size"]} for m in MARKERS["items"]]
    img = marker_plane_scene(true_cam, items, plane_y=MARKERS["items"][0]["center"][1], ppm=4000.0, seed=seed) / 255.0
    cal_cam = Camera(cal["K"], cal["dist"], np.zeros(3), np.zeros(3), WIDTH, HEIGHT)
    pose = solve_marker_pose(img, cal_cam, markers_from_config(MARKERS))
    # the fit's camera set-up reads the pose from the centerline's sidecar, as after rrte extract
    (d / "c.json").write_text(json.dumps({"pose_from_markers": pose.to_dict()}))
    (d / "experiment.yaml").write_text(yaml.safe_dump(fit_config(truth, seed, d / "camera.yaml")))
    cfg, fs = fitmod.load_inference_config(d / "experiment.yaml")
    fitmod.camera_setup(cfg, fs, [d / "c.csv"])
    fm = fitmod.get_forward_model(cfg)
    names = [n for n in fs["parameters"] if n.startswith("camera_")]
    theta = {k: float(truth[k]) for k in ("D", "laser_dz")}
    true_beam = np.asarray(_true_forward(render_config(truth, cam, seed), fs["times"])(theta, 0))
    true_beam = true_beam[np.all(np.isfinite(true_beam), axis=1)]

    def offsets(**change: float) -> np.ndarray:
        th = dict(theta)
        for k, v in change.items():
            th[k] = th.get(k, 0.0) + v
        p = np.asarray(fm(th, 0), float)
        return _signed_offsets(p[np.all(np.isfinite(p), axis=1)], true_beam)

    r0 = offsets()

    def diff(o: np.ndarray) -> np.ndarray:  # a moved beam can have a point more or less
        m = min(len(o), len(r0))
        return o[:m] - r0[:m]

    cols, labels = [], []
    for n in names:
        cols.append(diff(offsets(**{n: 1.0})))
        labels.append(n)
    dlnd = 0.01
    cols.append(diff(offsets(D=theta["D"] * math.expm1(dlnd))) / dlnd)
    cols.append(diff(offsets(laser_dz=1e-4)) / 1e-4)
    n = min(len(c) for c in cols)
    J, r = np.column_stack([c[:n] for c in cols]), r0[:n]
    # the same with the calibration's tangential coefficients replaced by the true ones (the pose
    # re-solved from the same photo with that lens): how much of the offset they make
    tang = cal_cam.dist.copy()
    tang[2:4] = cam["dist"][2:4]
    tang_cam = Camera(cal["K"], tang, np.zeros(3), np.zeros(3), WIDTH, HEIGHT)
    p2 = solve_marker_pose(img, tang_cam, markers_from_config(MARKERS))
    tc = render_config(truth, {"K": cal["K"], "dist": tang, "rvec": p2.rvec, "tvec": p2.tvec}, seed)
    tb = np.asarray(_true_forward(tc, fs["times"])(theta, 0))
    offset_tangential = _rms_distance(tb, true_beam)
    nc = len(names)
    u, *_ = np.linalg.lstsq(J[:, :nc], -r, rcond=None)
    phys, *_ = np.linalg.lstsq(J[:, nc:], -r, rcond=None)
    # camera free under N(0, 1) priors, D and the laser flat; data weight 1 / (sigma^2 corr length)
    w = 1.0 / (sigma_px ** 2 * corr_length_px)
    A = w * J.T @ J + np.diag(np.r_[np.ones(nc), 0.0, 0.0])
    both = np.linalg.solve(A, -w * J.T @ r)
    cov = np.linalg.inv(A)
    return {
        "seed": seed, "camera_errors": camera_errors(cam, cal, pose.to_dict(), fs["camera_poses"][0].get("coupling")),
        "calibration_std": cal["std"], "distortion_true": cam["dist"].tolist(), "distortion_cal": cal["dist"].tolist(),
        "beam_offset_rms_px": float(np.sqrt(np.mean(r ** 2))),
        "beam_offset_true_tangential_px": offset_tangential,
        "camera_needed_sd": dict(zip(labels, map(float, u))),
        "camera_rms_after_px": float(np.sqrt(np.mean((r + J[:, :nc] @ u) ** 2))),
        "lnD_shift_camera_fixed": float(phys[0]), "lnD_shift_camera_free": float(both[nc]),
        "lnD_sd_camera_free": float(math.sqrt(cov[nc, nc])),
        "lnD_z_camera_free": float(both[nc]) / float(math.sqrt(cov[nc, nc])),
    }


def _rrte(*argv: str) -> None:
    """``rrte ARGV`` in this process, its output swallowed; exit 0 or 1 (a warning) passes."""
    from .. import cli

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        code = cli.main(list(argv))
    if code not in (0, 1):
        raise RuntimeError(f"rrte {argv[0]} exited with {code}: {err.getvalue().strip()}")


def _lnd_summary(folder: Path, csv: Path, config_path: Path, ln_true: float) -> dict[str, Any]:
    """ln D's posterior in ``folder/chain.h5`` against the truth: mean, sd, z, interval hits."""
    from ..infer.chain import Chain
    from ..infer.fit import build_problem

    summary = json.loads((folder / "chain.json").read_text())
    _, fs, params, like = build_problem([csv], config_path)
    chain = Chain.open(folder / "chain.h5", summary["nwalkers"], params.ndim).chain
    flat = chain[summary["burn_in"]::summary["thin"]].reshape(-1, params.ndim)
    lnd = np.log(params.physical(flat)[:, params.names.index("D")])
    return {"summary": summary, "fs": fs, "params": params, "like": like, "lnd": lnd,
            "lnD_mean": float(np.mean(lnd)), "lnD_sd": float(np.std(lnd)),
            "z": float((np.mean(lnd) - ln_true) / np.std(lnd)), "rank": int(np.sum(lnd < ln_true)),
            "in68": bool(np.quantile(lnd, 0.16) <= ln_true <= np.quantile(lnd, 0.84)),
            "in95": bool(np.quantile(lnd, 0.025) <= ln_true <= np.quantile(lnd, 0.975))}


def true_camera_control(seed: int, folder: str | os.PathLike, sampler: dict | None = None) -> dict[str, Any]:
    """The control without camera error: a finished draw's extracted centreline fitted and sampled
    with the render's own camera (``camera.pose: rvec_tvec``, no camera nuisance parameters), in
    ``folder/true_camera/``. What stays off here is the render and the forward model disagreeing,
    not the camera. Returns ln D's posterior against the truth (``z``: mean minus truth over sd)."""
    d = Path(folder)
    out = d / "true_camera"
    out.mkdir(parents=True, exist_ok=True)
    truth, _ = draw_truth(seed)
    rcfg = yaml.safe_load((d / "render.yaml").read_text())
    cfg = fit_config(truth, seed, d / "camera.yaml", sampler)
    cfg["camera"] = rcfg["camera"]
    cfg["fit"]["camera_uncertainty"] = False
    from ..atomic import write_text

    write_text(out / "experiment.yaml", yaml.safe_dump(cfg))
    csv = out / "c.csv"
    if not csv.is_file():  # a rerun keeps c.csv, so it must never be left half-written
        side = json.loads((d / "c.json").read_text())
        side.pop("experiment", None)  # the points are the draw's; the config differs in its camera only
        write_text(out / "c.json", json.dumps(side))
        write_text(csv, (d / "c.csv").read_text())
    if not (out / "fit.json").is_file():
        _rrte("fit", str(csv), "-c", str(out / "experiment.yaml"), "-o", str(out / "fit.json"))
    if not (out / "chain.json").is_file():
        _rrte("sample", str(csv), "-c", str(out / "experiment.yaml"), "--fit", str(out / "fit.json"),
              "-o", str(out / "chain.h5"), "--workers", "1", "--no-progress")
    ln_true = math.log(truth["D"])
    got = _lnd_summary(out, csv, out / "experiment.yaml", ln_true)
    return {"seed": seed, "D_rel_error": math.expm1(got["lnD_mean"] - ln_true), "lnD_sd": got["lnD_sd"],
            "z": got["z"], "in68": got["in68"], "in95": got["in95"], "free": got["params"].names,
            "tau_max": got["summary"]["tau_max"], "n_steps": got["summary"]["n_steps"]}


def run_draw(seed: int, folder: str | os.PathLike, sampler: dict | None = None) -> dict[str, Any]:
    """One draw of the calibration, start to end, in ``folder`` (module docstring).

    Each stage is skipped where its output is already in ``folder`` (a killed draw resumes at the
    stage it was in; every stage writes its files atomically); the render's EXR is removed once
    extracted. Returns the draw's record (:func:`draw_record`).
    """
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    truth, cam = draw_truth(seed)
    rrte = _rrte
    times: dict[str, float] = json.loads((d / "times.json").read_text()) if (d / "times.json").is_file() else {}

    def stage(name: str, output: str, fn) -> None:
        if (d / output).is_file():
            return
        t = time.perf_counter()
        fn()
        times[f"{name}_s"] = time.perf_counter() - t
        (d / "times.json").write_text(json.dumps(times))

    stage("calibrate", "camera.yaml", lambda: calibrate_views(cam, d, seed))
    (d / "render.yaml").write_text(yaml.safe_dump(render_config(truth, cam, seed)))
    (d / "experiment.yaml").write_text(yaml.safe_dump(fit_config(truth, seed, d / "camera.yaml", sampler)))
    stage("render", "photo.jpg", lambda: rrte("simulate", str(d / "render.yaml"), "-o", str(d / "render.exr"),
                                              "--photo", str(d / "photo.jpg"), "--quiet"))
    stage("extract", "c.json", lambda: rrte("extract", str(d / "photo.jpg"), "-c", str(d / "experiment.yaml"),
                                            "-o", str(d / "c.csv")))
    (d / "render.exr").unlink(missing_ok=True)
    stage("fit", "fit.json", lambda: rrte("fit", str(d / "c.csv"), "-c", str(d / "experiment.yaml"),
                                          "-o", str(d / "fit.json")))
    stage("sample", "chain.json", lambda: rrte("sample", str(d / "c.csv"), "-c", str(d / "experiment.yaml"),
                                               "--fit", str(d / "fit.json"), "-o", str(d / "chain.h5"),
                                               "--workers", "1", "--no-progress"))
    return {**draw_record(seed, d), "times": {**times, "total_s": sum(times.values())}}


def draw_record(seed: int, folder: str | os.PathLike) -> dict[str, Any]:
    """A finished draw's figures from its files: the rank of the true D among the posterior
    draws, whether the central 68 / 95 % intervals hold it, the MAP's Laplace z, and what the
    camera measurement got wrong (:func:`camera_errors`, :func:`beam_shift`)."""
    d = Path(folder)
    truth, cam = draw_truth(seed)
    cal = calibrate_views(cam, d, seed)
    pose = json.loads((d / "c.json").read_text())["pose_from_markers"]
    ln_true = math.log(truth["D"])
    post = _lnd_summary(d, d / "c.csv", d / "experiment.yaml", ln_true)
    summary, fs, params, like, lnd = (post[k] for k in ("summary", "fs", "params", "like", "lnd"))
    fit = json.loads((d / "fit.json").read_text())
    # the MAP +- Laplace interval of ln D beside the posterior's (the fit's covariance is in ln D)
    z_map = ((math.log(fit["estimates"]["D"]) - ln_true) / fit["laplace_sd"]["D"]
             if fit.get("estimates") and fit.get("laplace_sd") else math.nan)
    rcfg = yaml.safe_load((d / "render.yaml").read_text())
    return {
        "seed": seed, "truth": truth,
        "camera_true": {k: np.asarray(v).tolist() for k, v in cam.items()},
        "calibration": {"K": cal["K"].tolist(), "dist": cal["dist"].tolist(), "rms_px": cal["rms_px"],
                        "std": cal["std"]},
        "marker_pose": {k: pose[k] for k in ("rvec", "tvec", "covariance", "reprojection_rms_px", "corner_sigma_px")},
        "camera_errors": camera_errors(cam, cal, pose, fs["camera_poses"][0].get("coupling")),
        **beam_shift({"fit": fs}, rcfg, truth, like, params.names),
        "free": params.names, "fit_converged": bool(fit.get("converged")), "fit_reason": fit.get("reason"),
        "fit_estimates": fit.get("estimates"), "laplace_z": z_map,
        "sample_converged": bool(summary["converged"]), "n_steps": summary["n_steps"], "tau_max": summary["tau_max"],
        "n_samples": len(lnd), "rank": post["rank"], "lnD_true": ln_true, "lnD_mean": post["lnD_mean"],
        "lnD_sd": post["lnD_sd"], "in68": post["in68"], "in95": post["in95"],
    }


# ----------------------------------------------------------------------------- many draws
def _worker(args: tuple[int, str, dict | None]) -> tuple[int, dict | None, str | None]:
    """Run one draw in its folder ``draw_<seed>/`` and store its record as ``draw_<seed>.json``
    (atomically); a draw that fails is stored too (its error), so a rerun skips it unless asked to
    retry, and a retried or killed draw resumes at the stage it stopped in."""
    from ..atomic import write_text

    seed, root, sampler = args
    out = Path(root) / f"draw_{seed:04d}.json"
    try:
        rec = run_draw(seed, Path(root) / f"draw_{seed:04d}", sampler)
    except Exception as exc:  # noqa: BLE001 -- a failed draw is a figure of the bench, not a crash of it
        rec = {"seed": seed, "error": f"{exc.__class__.__name__}: {exc}"}
    write_text(out, json.dumps(rec, default=float) + "\n")
    return seed, rec, rec.get("error")


def run_draws(draws: int, folder: str | os.PathLike, workers: int | None = None, sampler: dict | None = None,
              retry_failed: bool = False, progress: bool = True, first: int = 0) -> list[dict]:
    """Draws ``first .. draws-1`` in a process pool, each stored as it finishes; those already in
    ``folder`` are read back, not rerun (a killed run continues). Returns their records."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    records, todo = {}, []
    for seed in range(first, draws):
        p = root / f"draw_{seed:04d}.json"
        rec = json.loads(p.read_text()) if p.is_file() else None
        if rec is None or (retry_failed and "error" in rec):
            todo.append(seed)
        else:
            records[seed] = rec
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    bar = tqdm(total=draws - first, initial=draws - first - len(todo), desc="camera SBC draws", disable=not progress)
    # one draw per core, the pool being the parallelism: fresh (spawned) workers read one kernel
    # thread from the environment (this module names no kernel library, so that editing it leaves
    # the key of the kernel cache, see pipeline/__init__.py, alone)
    env = os.environ.get("NUMBA_NUM_THREADS")
    os.environ["NUMBA_NUM_THREADS"] = "1"
    try:
        if todo:
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
                futs = [ex.submit(_worker, (s, str(root), sampler)) for s in todo]
                for f in as_completed(futs):
                    seed, rec, err = f.result()
                    records[seed] = rec
                    bar.update(1)
                    if err:
                        bar.write(f"draw {seed}: {err}")
    finally:
        if env is None:
            os.environ.pop("NUMBA_NUM_THREADS", None)
        else:
            os.environ["NUMBA_NUM_THREADS"] = env
        bar.close()
    return [records[s] for s in sorted(records)]


def summarize(records: list[dict]) -> dict[str, Any]:
    """The bench's figures over the draws (failed draws counted, not used)."""
    ok = [r for r in records if "error" not in r]
    n = len(ok)
    out: dict[str, Any] = {"camera_sbc_draws": n, "camera_sbc_failed": len(records) - n}
    if not n:
        return out
    c68 = float(np.mean([r["in68"] for r in ok]))
    c95 = float(np.mean([r["in95"] for r in ok]))
    bias = np.array([(r["lnD_mean"] - r["lnD_true"]) / r["lnD_sd"] for r in ok])
    ranks = np.array([r["rank"] / r["n_samples"] for r in ok])
    keys = set.intersection(*(set(r["camera_errors"]) for r in ok))  # records of older runs lack some
    errs = {k: np.array([r["camera_errors"][k] for r in ok]) for k in sorted(keys)}
    ratio = np.array([r["camera_beam_shift_px"] / r["camera_prior_shift_px"] if r["camera_prior_shift_px"] else np.nan
                      for r in ok])
    out.update({
        "camera_sbc_coverage_68": c68, "camera_sbc_coverage_68_se": math.sqrt(c68 * (1 - c68) / n),
        "camera_sbc_coverage_95": c95, "camera_sbc_coverage_95_se": math.sqrt(c95 * (1 - c95) / n),
        "camera_sbc_d_bias_sd": float(np.mean(bias)), "camera_sbc_d_bias_sd_se": float(np.std(bias) / math.sqrt(n)),
        "camera_sbc_d_z_rms": float(np.sqrt(np.mean(bias ** 2))),
        "camera_sbc_rank_histogram": np.histogram(ranks, bins=5, range=(0.0, 1.0))[0].tolist(),
        "camera_sbc_d_rel_sd_median": float(np.median([r["lnD_sd"] for r in ok])),
        "camera_sbc_fit_converged": int(sum(r["fit_converged"] for r in ok)),
        "camera_sbc_sample_converged": int(sum(r["sample_converged"] for r in ok)),
        # the chains' length in their own autocorrelation times (the stopping rule asks 20)
        "camera_sbc_tau_max_median": float(np.median([r["tau_max"] for r in ok])),
        "camera_sbc_n_steps_median": float(np.median([r["n_steps"] for r in ok])),
        "camera_sbc_draw_s_median": float(np.median([r["times"]["total_s"] for r in ok])),
        # is the camera's measurement honest about its errors? z ~ N(0, 1), Mahalanobis ~ chi^2(6)
        "camera_sbc_calibration_z_rms": {k[2:]: float(np.sqrt(np.nanmean(v ** 2))) for k, v in errs.items()
                                         if k.startswith("z_")},
        "camera_sbc_pose_mahalanobis_median": float(np.median(errs["pose_mahalanobis"])),
        "camera_sbc_pose_mahalanobis_fixed_intrinsics_median": float(np.median(errs["pose_mahalanobis_fixed_intrinsics"]))
        if "pose_mahalanobis_fixed_intrinsics" in errs else math.nan,
        "camera_sbc_centre_error_mm_median": float(np.median(errs["centre_error_mm"])),
        "camera_sbc_centre_sd_mm_median": float(np.median(errs["centre_sd_mm"])) if "centre_sd_mm" in errs else math.nan,
        "camera_sbc_beam_shift_px_median": float(np.median([r["camera_beam_shift_px"] for r in ok])),
        "camera_sbc_shift_over_prior_median": float(np.nanmedian(ratio)),
    })
    return out


def rerecord(seeds: Sequence[int], folder: str | os.PathLike) -> None:
    """Recompute the record (:func:`draw_record`) of each finished draw among ``seeds``, its times
    kept; the draws' files are not touched."""
    from ..atomic import write_text

    for seed in seeds:
        p = Path(folder) / f"draw_{seed:04d}.json"
        if not p.is_file() or "error" in (old := json.loads(p.read_text())):
            continue
        write_text(p, json.dumps({**draw_record(seed, Path(folder) / f"draw_{seed:04d}"), "times": old["times"]},
                                 default=float) + "\n")


def true_camera_controls(seeds: Sequence[int], folder: str | os.PathLike, sampler: dict | None = None) -> dict[str, Any]:
    """:func:`true_camera_control` of the finished draws among ``seeds`` in ``folder`` (each stored
    as ``draw_<seed>/true_camera/record.json``), and their summary: ln D's z (mean and RMS; 0 and
    1 when the render and the forward model agree), the D error and the interval hits."""
    from ..atomic import write_text

    recs = []
    for seed in seeds:
        d = Path(folder) / f"draw_{seed:04d}"
        if not (d / "chain.json").is_file():
            continue
        out = d / "true_camera" / "record.json"
        if out.is_file():
            rec = json.loads(out.read_text())
        else:
            try:
                rec = true_camera_control(seed, d, sampler)
            except Exception as exc:  # noqa: BLE001 -- a failed control is a figure, not a crash
                rec = {"seed": seed, "error": f"{exc.__class__.__name__}: {exc}"}
            write_text(out, json.dumps(rec, default=float) + "\n")
        recs.append(rec)
    ok = [r for r in recs if "error" not in r]
    z = np.array([r["z"] for r in ok])
    return {"true_camera_draws": len(ok), "true_camera_failed": len(recs) - len(ok),
            "true_camera_z_mean": float(np.mean(z)) if len(z) else math.nan,
            "true_camera_z_rms": float(np.sqrt(np.mean(z ** 2))) if len(z) else math.nan,
            "true_camera_coverage_68": float(np.mean([r["in68"] for r in ok])) if ok else math.nan,
            "true_camera_coverage_95": float(np.mean([r["in95"] for r in ok])) if ok else math.nan,
            "per_draw": [{k: r.get(k) for k in ("seed", "D_rel_error", "lnD_sd", "z", "in95", "error")} for r in recs]}


def bench_camera_sbc(draws: int = 30, folder: str | os.PathLike | None = None, workers: int | None = None,
                     sampler: dict | None = None, progress: bool = True) -> dict[str, Any]:
    """``camera_sbc_*`` of ``rrte bench infer``: :func:`run_draws` then :func:`summarize`
    (``folder`` keeps the draws for a rerun; a temporary one otherwise)."""
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        root = folder or stack.enter_context(tempfile.TemporaryDirectory(prefix="rrte-camera-sbc-"))
        records = run_draws(draws, root, workers, sampler, progress=progress)
    return {**summarize(records), "camera_sbc_wall_s": time.perf_counter() - t0}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pipeline.workflow.camera_sbc --draws N --folder DIR``: run (or continue) the
    draws and print the summary as JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=30, help="number of draws (seeds 0 .. N-1)")
    ap.add_argument("--folder", default="camera_sbc", help="where the draws are stored (a rerun continues)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    ap.add_argument("--max-steps", type=int, default=None, help="cap of each draw's chain")
    ap.add_argument("--retry-failed", action="store_true", help="rerun draws stored as failed")
    ap.add_argument("--first", type=int, default=0, help="first seed (another process runs the ones before)")
    ap.add_argument("--summary-only", action="store_true", help="summarise every draw stored in the folder")
    ap.add_argument("--rerecord", action="store_true",
                    help="recompute the finished draws' records from their files (after a fix of the record)")
    ap.add_argument("--true-camera", action="store_true",
                    help="the control: refit and resample the finished draws with the render's camera")
    a = ap.parse_args(argv)
    if a.rerecord:
        rerecord(range(a.first, a.draws), a.folder)
    if a.true_camera:
        print(json.dumps(true_camera_controls(range(a.first, a.draws), a.folder,
                                              {"max_steps": a.max_steps} if a.max_steps else None), default=float))
        return 0
    sampler = {"max_steps": a.max_steps} if a.max_steps else None
    t0 = time.perf_counter()
    if not a.summary_only:
        run_draws(a.draws, a.folder, a.workers, sampler, retry_failed=a.retry_failed, first=a.first)
    records = [json.loads(p.read_text()) for p in sorted(Path(a.folder).glob("draw_*.json"))]
    print(json.dumps({**summarize(records), "camera_sbc_wall_s": time.perf_counter() - t0}, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
