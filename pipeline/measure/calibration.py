"""Camera calibration from ChArUco photos (``rrte calibrate``); marker pose is in :mod:`.markers`.

* :func:`calibrate`: ChArUco corners (``cv2.aruco.CharucoDetector``), matched to board points
  (``CharucoBoard.matchImagePoints``), then ``cv2.calibrateCameraExtended`` (Zhang's method with
  OpenCV's distortion model); refuses too few usable views, mixed image sizes and an RMS
  reprojection error above ``calibration.max_rms_px``. Its standard errors (OpenCV's
  ``stdDeviationsIntrinsics``, the corner scatter times the Jacobian's inverse) go into the camera
  file (``std_intrinsics``: fx, fy, cx, cy, k1, k2, p1, p2, k3, ...), where the fit reads them
  (:func:`read_standard_errors`). The full covariance of the estimated intrinsics
  (``covariance_intrinsics``, names in ``covariance_names``; :func:`intrinsic_covariance`, the same
  Jacobian with every view's pose marginalised) goes there too: fx, cx and the distortion
  coefficients are strongly correlated (cx with p2, k1 with k2 and fx), so the fit's camera
  nuisance parameters follow its principal axes (:func:`read_covariance`).
* ``distortion_model: auto``: k2 and k3 trade off on a dozen views (k3 soaks up noise and moves k2
  far from its true value), so k3 is estimated only where it predicts views left out of the
  calibration better: each view is held out in turn, the others calibrate, and the held-out view's
  corners are reprojected after solving its pose (:func:`held_out_rms`); k3 is kept if that error
  falls by more than :data:`K3_MIN_GAIN`.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..optics.camera import Camera, write_camera_yaml
from .markers import aruco_dictionary, gray8

BOARD_DEFAULTS: dict[str, Any] = {"squares_x": 7, "squares_y": 5, "square_length": 0.03, "marker_length": 0.022,
                                  "dictionary": "DICT_5X5_100", "legacy_pattern": False}
CALIBRATION_DEFAULTS: dict[str, Any] = {"board": BOARD_DEFAULTS, "max_rms_px": 1.0, "min_views": 4,
                                        "min_corners_per_view": 8, "distortion_model": "auto"}
#: Relative fall of the held-out reprojection error that k3 must bring to be estimated (auto)
K3_MIN_GAIN = 0.02
#: Order of OpenCV's stdDeviationsIntrinsics
STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")
_MODEL_FLAGS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p1p2": cv2.CALIB_FIX_K3,
    "k1k2p1p2k3": 0,
    "rational": cv2.CALIB_RATIONAL_MODEL,
}
_CHOICES = _MODEL_FLAGS.keys() | {"auto"}


def calibration_config(section: dict | None) -> dict:
    """The ``calibration`` section with defaults filled in."""
    sec = dict(section or {})
    unknown = sorted(set(sec) - set(CALIBRATION_DEFAULTS))
    if unknown:
        raise InputError(f"calibration.{unknown[0]}: unknown key; allowed keys are {', '.join(sorted(CALIBRATION_DEFAULTS))}.")
    out = {**CALIBRATION_DEFAULTS, **sec}
    board = dict(BOARD_DEFAULTS)
    extra = sorted(set(sec.get("board") or {}) - set(BOARD_DEFAULTS))
    if extra:
        raise InputError(f"calibration.board.{extra[0]}: unknown key; allowed keys are {', '.join(sorted(BOARD_DEFAULTS))}.")
    board.update(sec.get("board") or {})
    out["board"] = board
    if out["distortion_model"] not in _CHOICES:
        raise InputError(f"calibration.distortion_model = {out['distortion_model']!r} must be one of "
                         f"{', '.join(_MODEL_FLAGS)}, auto.")
    if board["marker_length"] >= board["square_length"]:
        raise InputError("calibration.board.marker_length: must be smaller than calibration.board.square_length.")
    return out


def make_board(board: dict) -> "cv2.aruco.CharucoBoard":
    """A ``cv2.aruco.CharucoBoard`` from the config's ``calibration.board`` description (m)."""
    b = {**BOARD_DEFAULTS, **(board or {})}
    cb = cv2.aruco.CharucoBoard((int(b["squares_x"]), int(b["squares_y"])), float(b["square_length"]),
                                float(b["marker_length"]), aruco_dictionary(b["dictionary"]))
    if b.get("legacy_pattern"):
        cb.setLegacyPattern(True)
    return cb


def detect_charuco(gray: np.ndarray, board: "cv2.aruco.CharucoBoard") -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners in one grey image: (object points (n, 3), image points (n, 2))."""
    det = cv2.aruco.CharucoDetector(board)
    cc, ci, _, _ = det.detectBoard(gray)
    if cc is None or ci is None or len(ci) == 0:
        return np.zeros((0, 3)), np.zeros((0, 2))
    obj, img = board.matchImagePoints(cc, ci)
    return np.asarray(obj, np.float64).reshape(-1, 3), np.asarray(img, np.float64).reshape(-1, 2)


def calibrate(images: Sequence[np.ndarray | str | os.PathLike], board: dict | "cv2.aruco.CharucoBoard",
              cfg: dict | None = None, names: Sequence[str] | None = None) -> tuple[Camera, float, list[float]]:
    """Intrinsics and distortion from ChArUco views.

    Parameters
    ----------
    images : sequence of arrays or paths
        Photos of the board (8-bit grey/RGB arrays, linear float arrays, or image files).
    board : dict or cv2.aruco.CharucoBoard
        Board description (``calibration.board``) or the board itself.
    cfg : dict, optional
        The ``calibration`` section (``max_rms_px``, ``min_views``, ``min_corners_per_view``,
        ``distortion_model``).
    names : sequence of str, optional
        Names for messages (default: file names or ``view <i>``).

    Returns
    -------
    camera : Camera
        Intrinsics and distortion; identity pose; the image size of the views.
    rms : float
        RMS reprojection error over all corners, px.
    per_view_errors : list of float
        RMS reprojection error of each used view, px.

    Raises
    ------
    InputError
        Mixed image sizes, fewer than ``min_views`` usable views, or RMS above ``max_rms_px``.
    """
    c = calibration_config(cfg if cfg is not None else {})
    cb = board if isinstance(board, cv2.aruco.CharucoBoard) else make_board(board)
    if names is None:
        names = [str(im) if isinstance(im, (str, os.PathLike)) else f"view {i}" for i, im in enumerate(images)]
    size = None
    objs, imgs, used = [], [], []
    for im, name in zip(images, names):
        g = gray8(im, name)
        if size is None:
            size, first = (g.shape[1], g.shape[0]), name
        elif (g.shape[1], g.shape[0]) != size:
            raise InputError(f"{name}: image is {g.shape[1]}x{g.shape[0]} px but {first} is {size[0]}x{size[1]}; "
                             "all calibration photos must come from one camera at one resolution.")
        o, p = detect_charuco(g, cb)
        if len(o) >= int(c["min_corners_per_view"]):
            objs.append(o.astype(np.float32))
            imgs.append(p.astype(np.float32))
            used.append(name)
    if len(used) < int(c["min_views"]):
        raise InputError(f"{names[0] if names else 'calibration'}: only {len(used)} of {len(names)} photos show at least "
                         f"{c['min_corners_per_view']} ChArUco corners; calibration needs at least {c['min_views']} usable views.")
    model = c["distortion_model"]
    held_out = {}
    if model == "auto":
        held_out = {m: held_out_rms(objs, imgs, size, m) for m in ("k1k2p1p2", "k1k2p1p2k3")}
        model = "k1k2p1p2k3" if held_out["k1k2p1p2k3"] < (1 - K3_MIN_GAIN) * held_out["k1k2p1p2"] else "k1k2p1p2"
    out = _calibrate_points(objs, imgs, size, model)
    rms, K, dist = float(out[0]), out[1], out[2]
    std = np.asarray(out[5], float).ravel()
    per_view = [float(v) for v in np.asarray(out[7]).ravel()]
    if not np.isfinite(rms) or rms > float(c["max_rms_px"]):
        raise InputError(f"{used[0]}: calibration RMS reprojection error {rms:.3f} px exceeds calibration.max_rms_px = "
                         f"{c['max_rms_px']} px; check the board description and remove blurred photos.")
    cam = Camera(K, dist.ravel(), np.zeros(3), np.zeros(3), size[0], size[1])
    names, cov = intrinsic_covariance(objs, imgs, cam, out[3], out[4], model)
    cam_info = {"views_used": used, "distortion_model": model, "std_intrinsics": std[:4 + max(dist.size, 5)],
                "held_out_rms_px": held_out, "covariance_names": names, "covariance_intrinsics": cov}
    calibrate.last_info = cam_info  # type: ignore[attr-defined]
    return cam, rms, per_view


def intrinsic_covariance(objs: list, imgs: list, cam: Camera, rvecs: Sequence, tvecs: Sequence,
                         model: str) -> tuple[list[str], np.ndarray]:
    """Covariance of the intrinsics a calibration estimated, every view's pose marginalised.

    The Gauss-Newton covariance ``s^2 (J^T J)^-1`` of all parameters (the intrinsics of ``model``
    and each view's rvec, tvec; J from ``cv2.projectPoints``, ``s^2`` the residual variance per
    coordinate with the parameters' degrees of freedom removed), restricted to the intrinsics; its
    diagonal is OpenCV's ``stdDeviationsIntrinsics`` squared.

    Returns
    -------
    names : list of str
        The estimated intrinsics, in :data:`STD_NAMES` order (fx, fy, cx, cy, k1, ...).
    cov : ndarray (n, n)
    """
    flags = _MODEL_FLAGS[model]
    nd = max(cam.dist.size, 5)
    fixed = {"k1": flags & cv2.CALIB_FIX_K1, "k2": flags & cv2.CALIB_FIX_K2, "k3": flags & cv2.CALIB_FIX_K3,
             "p1": flags & cv2.CALIB_ZERO_TANGENT_DIST, "p2": flags & cv2.CALIB_ZERO_TANGENT_DIST}
    if not flags & cv2.CALIB_RATIONAL_MODEL:
        fixed.update({"k4": 1, "k5": 1, "k6": 1})
    names = [n for n in STD_NAMES[:4 + nd] if not fixed.get(n)]
    cols = [STD_NAMES.index(n) for n in names]
    n_in, n_v = len(cols), len(objs)
    blocks, res = [], []
    for i, (o, p) in enumerate(zip(objs, imgs)):
        proj, jac = cv2.projectPoints(o, rvecs[i], tvecs[i], cam.K, cam.dist)
        res.append(proj.reshape(-1) - np.asarray(p, float).reshape(-1))
        blocks.append((jac[:, 6:6 + 4 + nd][:, cols], jac[:, :6]))
    m = sum(len(r) for r in res)
    J = np.zeros((m, n_in + 6 * n_v))
    row = 0
    for i, (ji, jp) in enumerate(blocks):
        J[row:row + len(ji), :n_in] = ji
        J[row:row + len(ji), n_in + 6 * i:n_in + 6 * i + 6] = jp
        row += len(ji)
    r = np.concatenate(res)
    s2 = float(r @ r) / max(m - J.shape[1], 1)
    cov = s2 * np.linalg.pinv(J.T @ J)[:n_in, :n_in]
    return names, 0.5 * (cov + cov.T)


def _calibrate_points(objs: list, imgs: list, size: tuple[int, int], model: str) -> tuple:
    """``cv2.calibrateCameraExtended`` of matched corners with the distortion ``model``."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    return cv2.calibrateCameraExtended(objs, imgs, size, None, None, flags=_MODEL_FLAGS[model], criteria=crit)


def held_out_rms(objs: list, imgs: list, size: tuple[int, int], model: str) -> float:
    """RMS reprojection error of each view left out of a calibration by the others, px.

    Each view's own pose is solved (``cv2.solvePnP``) with the intrinsics of the other views, so the
    error measures how well the lens model predicts corners it was not fitted to.
    """
    sq, n = 0.0, 0
    for i in range(len(objs)):
        rest_o, rest_i = objs[:i] + objs[i + 1:], imgs[:i] + imgs[i + 1:]
        out = _calibrate_points(rest_o, rest_i, size, model)
        K, dist = out[1], out[2]
        ok, rvec, tvec = cv2.solvePnP(objs[i], imgs[i], K, dist)
        if not ok:
            continue
        rvec, tvec = cv2.solvePnPRefineLM(objs[i], imgs[i], K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(objs[i], rvec, tvec, K, dist)
        sq += float(np.sum((proj.reshape(-1, 2) - imgs[i].reshape(-1, 2)) ** 2))
        n += len(objs[i])
    return math.sqrt(sq / max(n, 1))


def read_standard_errors(path: str | os.PathLike) -> dict[str, float]:
    """The standard errors ``rrte calibrate`` wrote into a camera file (``std_intrinsics``), by name
    (fx, fy, cx, cy, k1, ...), of the coefficients it estimated (a fixed one has none); empty for a
    camera file without them."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        node = fs.getNode("std_intrinsics")
        vals = [] if node.empty() else np.asarray(node.mat(), float).ravel()
    finally:
        fs.release()
    return {name: float(v) for name, v in zip(STD_NAMES, vals) if v > 0}


def read_covariance(path: str | os.PathLike) -> tuple[list[str], np.ndarray] | None:
    """The full covariance of the intrinsics ``rrte calibrate`` wrote into a camera file
    (``covariance_names``, ``covariance_intrinsics``), or None for a file without it."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        names = fs.getNode("covariance_names")
        cov = fs.getNode("covariance_intrinsics")
        if names.empty() or cov.empty():
            return None
        out = [n for n in names.string().split(";") if n], np.asarray(cov.mat(), float)
    finally:
        fs.release()
    if out[1].shape != (len(out[0]), len(out[0])):
        raise InputError(f"{path}: covariance_intrinsics is {out[1].shape[0]}x{out[1].shape[1]} but covariance_names names {len(out[0])}.")
    return out


# -- CLI ------------------------------------------------------------------------------------------
def calibrate_files(paths: Sequence[str | os.PathLike], section: dict | None, out: str | os.PathLike) -> tuple[Camera, float, list[float]]:
    """Calibrate from photo files and write the camera YAML (atomically); nothing is written on failure."""
    from ..atomic import check_writable
    check_writable(out)
    for p in paths:
        if not Path(p).is_file():
            raise InputError(f"{p}: calibration photo not found.")
    cfg = calibration_config(section)
    cam, rms, per_view = calibrate(list(paths), cfg["board"], cfg, names=[str(p) for p in paths])
    info = getattr(calibrate, "last_info", {})
    extra = {"per_view_errors": np.asarray(per_view), "n_views": float(len(per_view)),
             "distortion_model": info.get("distortion_model", cfg["distortion_model"]),
             "std_intrinsics": np.asarray(info["std_intrinsics"]), "views": ";".join(info.get("views_used", [])),
             "covariance_names": ";".join(info["covariance_names"]),
             "covariance_intrinsics": np.asarray(info["covariance_intrinsics"])}
    for m, v in (info.get("held_out_rms_px") or {}).items():
        extra[f"held_out_rms_px_{m}"] = v
    write_camera_yaml(out, cam, rms=rms, extra=extra)
    return cam, rms, per_view


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte calibrate``."""
    parser.add_argument("photos", nargs="+", help="photos of the ChArUco board (one camera, one resolution)")
    parser.add_argument("-c", "--config", required=True, help="config (YAML) with a 'calibration' section describing the board")
    parser.add_argument("-o", "--output", required=True, help="camera file to write (OpenCV FileStorage YAML)")


def command(args: argparse.Namespace) -> int:
    """Run ``rrte calibrate``; exit 0 or raise InputError (exit 2)."""
    from .. import config as config_mod
    cfg = config_mod.load(args.config)
    cam, rms, per_view = calibrate_files(args.photos, cfg.get("calibration"), args.output)
    print(f"{args.output}: fx={cam.K[0, 0]:.2f} fy={cam.K[1, 1]:.2f} cx={cam.K[0, 2]:.2f} cy={cam.K[1, 2]:.2f} "
          f"dist={np.array2string(cam.dist, precision=4)} ({getattr(calibrate, 'last_info', {}).get('distortion_model')}) "
          f"rms={rms:.3f} px from {len(per_view)} views")
    return 0
