"""Camera calibration from ChArUco photos and camera pose from ArUco markers (``rrte calibrate``).

* :func:`calibrate`: ChArUco corners (``cv2.aruco.CharucoDetector``), matched to board points
  (``CharucoBoard.matchImagePoints``), then ``cv2.calibrateCameraExtended`` (Zhang's method with
  OpenCV's distortion model); refuses too few usable views, mixed image sizes and an RMS
  reprojection error above ``calibration.max_rms_px``.
* :func:`pose_from_markers`: ArUco markers fixed on the outer face of the front glass at known
  world positions -> ``cv2.solvePnP`` (IPPE for coplanar markers, then Levenberg-Marquardt
  refinement) -> world->camera pose and its RMS reprojection error.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from .camera import Camera, write_camera_yaml
from .errors import InputError
from .imageio import linear_to_srgb, read_image

BOARD_DEFAULTS: dict[str, Any] = {"squares_x": 7, "squares_y": 5, "square_length": 0.03, "marker_length": 0.022,
                                  "dictionary": "DICT_5X5_100", "legacy_pattern": False}
CALIBRATION_DEFAULTS: dict[str, Any] = {"board": BOARD_DEFAULTS, "max_rms_px": 1.0, "min_views": 4,
                                        "min_corners_per_view": 8, "distortion_model": "k1k2p1p2k3"}
_MODEL_FLAGS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p1p2": cv2.CALIB_FIX_K3,
    "k1k2p1p2k3": 0,
    "rational": cv2.CALIB_RATIONAL_MODEL,
}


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
    if out["distortion_model"] not in _MODEL_FLAGS:
        raise InputError(f"calibration.distortion_model = {out['distortion_model']!r} must be one of {', '.join(_MODEL_FLAGS)}.")
    if board["marker_length"] >= board["square_length"]:
        raise InputError("calibration.board.marker_length: must be smaller than calibration.board.square_length.")
    return out


def _dictionary(name: str):
    if not hasattr(cv2.aruco, name) or not name.startswith("DICT_"):
        raise InputError(f"dictionary = {name!r} is not an OpenCV ArUco dictionary (e.g. DICT_4X4_50, DICT_5X5_100).")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def make_board(board: dict) -> "cv2.aruco.CharucoBoard":
    """A ``cv2.aruco.CharucoBoard`` from the config's ``calibration.board`` description (m)."""
    b = {**BOARD_DEFAULTS, **(board or {})}
    cb = cv2.aruco.CharucoBoard((int(b["squares_x"]), int(b["squares_y"])), float(b["square_length"]),
                                float(b["marker_length"]), _dictionary(b["dictionary"]))
    if b.get("legacy_pattern"):
        cb.setLegacyPattern(True)
    return cb


def _gray8(image: np.ndarray | str | os.PathLike, name: str) -> np.ndarray:
    if isinstance(image, (str, os.PathLike)):
        img, meta = read_image(image)
        g = img if img.ndim == 2 else img @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        return np.round(linear_to_srgb(np.clip(g, 0, 1)) * 255).astype(np.uint8)
    a = np.asarray(image)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.dtype == np.uint8 else a @ np.array([0.2126, 0.7152, 0.0722])
    if a.dtype != np.uint8:
        a = np.round(linear_to_srgb(np.clip(a, 0, 1)) * 255).astype(np.uint8)
    return a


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
        g = _gray8(im, name)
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
    flags = _MODEL_FLAGS[c["distortion_model"]]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    out = cv2.calibrateCameraExtended(objs, imgs, size, None, None, flags=flags, criteria=crit)
    rms, K, dist = float(out[0]), out[1], out[2]
    per_view = [float(v) for v in np.asarray(out[7]).ravel()]
    if not np.isfinite(rms) or rms > float(c["max_rms_px"]):
        raise InputError(f"{used[0]}: calibration RMS reprojection error {rms:.3f} px exceeds calibration.max_rms_px = "
                         f"{c['max_rms_px']} px; check the board description and remove blurred photos.")
    cam = Camera(K, dist.ravel(), np.zeros(3), np.zeros(3), size[0], size[1])
    cam_info = {"views_used": used}
    calibrate.last_info = cam_info  # type: ignore[attr-defined]
    return cam, rms, per_view


def marker_corners_world(center: Sequence[float], size: float) -> np.ndarray:
    """World corners (ArUco order TL, TR, BR, BL) of a marker on the front glass's outer face.

    The face is a plane of constant y seen from -y (the camera side): the marker's image x runs
    along world +x and its image up along world +z.
    """
    cx, cy, cz = (float(v) for v in center)
    h = float(size) / 2.0
    return np.array([[cx - h, cy, cz + h], [cx + h, cy, cz + h], [cx + h, cy, cz - h], [cx - h, cy, cz - h]])


def markers_from_config(section: dict) -> list[dict]:
    """``markers.items`` as a list of ``{id, corners_world (4, 3)}`` (from ``corners`` or ``center``)."""
    sec = section or {}
    items = sec.get("items") or []
    if not items:
        raise InputError("markers.items: camera.pose = 'markers' needs at least one marker with its world position.")
    out = []
    for i, it in enumerate(items):
        if "corners" in it and it["corners"] is not None:
            cw = np.asarray(it["corners"], float)
            if cw.shape != (4, 3):
                raise InputError(f"markers.items[{i}].corners: must be 4 points of 3 coordinates (TL, TR, BR, BL), m.")
        elif "center" in it:
            cw = marker_corners_world(it["center"], it.get("size", sec.get("size", 0.02)))
        else:
            raise InputError(f"markers.items[{i}]: give either 'center' or 'corners'.")
        out.append({"id": int(it["id"]), "corners_world": cw})
    return out


def pose_from_markers(image: np.ndarray, camera: Camera, markers: list[dict], dictionary: str = "DICT_4X4_50",
                      source: str = "<image>") -> tuple[np.ndarray, np.ndarray, float]:
    """Camera pose from ArUco markers at known world positions.

    Parameters
    ----------
    image : ndarray
        The photo (8-bit or linear float, grey or RGB).
    camera : Camera
        Intrinsics and distortion (its pose is ignored).
    markers : list of dict
        ``{"id": int, "corners_world": (4, 3)}`` in ArUco corner order (TL, TR, BR, BL), m.
    dictionary : str
        ArUco dictionary name.

    Returns
    -------
    rvec, tvec : ndarray, shape (3,)
        World -> camera pose.
    reprojection_rms : float
        RMS distance between detected and reprojected marker corners, px.

    Raises
    ------
    InputError
        None of the configured markers is found in the image.
    """
    from .centerline import detect_markers
    g = _gray8(image, source)
    if (g.shape[1], g.shape[0]) != (camera.width, camera.height):
        raise InputError(f"{source}: image is {g.shape[1]}x{g.shape[0]} px but the camera is {camera.width}x{camera.height}.")
    ids, corners = detect_markers(g, dictionary)
    want = {m["id"]: np.asarray(m["corners_world"], float) for m in markers}
    obj, img = [], []
    for mid, c in zip(ids, corners):
        if int(mid) in want:
            obj.append(want[int(mid)])
            img.append(c)
    if not obj:
        raise InputError(f"{source}: none of the configured ArUco markers ({', '.join(map(str, sorted(want)))}, {dictionary}) "
                         f"was found in the image (found: {', '.join(map(str, sorted(ids.tolist()))) or 'none'}).")
    O = np.vstack(obj)
    P = np.vstack(img)
    # coplanar markers: IPPE gives the global solution; then refine all corners jointly
    centered = O - O.mean(axis=0)
    planar = np.linalg.svd(centered, compute_uv=False)[-1] < 1e-9 * max(1.0, np.abs(O).max())
    method = cv2.SOLVEPNP_IPPE if planar else (cv2.SOLVEPNP_SQPNP if len(O) >= 4 else cv2.SOLVEPNP_ITERATIVE)
    ok, rvec, tvec = cv2.solvePnP(O, P, camera.K, camera.dist, flags=method)
    if not ok:
        raise InputError(f"{source}: solvePnP found no pose for the detected markers.")
    rvec, tvec = cv2.solvePnPRefineLM(O, P, camera.K, camera.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(O, rvec, tvec, camera.K, camera.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - P) ** 2, axis=1))))
    return rvec.ravel(), tvec.ravel(), rms


# -- CLI ------------------------------------------------------------------------------------------
def calibrate_files(paths: Sequence[str | os.PathLike], section: dict | None, out: str | os.PathLike) -> tuple[Camera, float, list[float]]:
    """Calibrate from photo files and write the camera YAML (atomically); nothing is written on failure."""
    from .atomic import check_writable
    check_writable(out)
    for p in paths:
        if not Path(p).is_file():
            raise InputError(f"{p}: calibration photo not found.")
    cfg = calibration_config(section)
    cam, rms, per_view = calibrate(list(paths), cfg["board"], cfg, names=[str(p) for p in paths])
    used = getattr(calibrate, "last_info", {}).get("views_used", [])
    write_camera_yaml(out, cam, rms=rms, extra={"per_view_errors": np.asarray(per_view),
                                                "n_views": float(len(per_view)),
                                                "distortion_model": cfg["distortion_model"],
                                                "views": ";".join(used)})
    return cam, rms, per_view


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte calibrate``."""
    parser.add_argument("photos", nargs="+", help="photos of the ChArUco board (one camera, one resolution)")
    parser.add_argument("-c", "--config", required=True, help="config (YAML) with a 'calibration' section describing the board")
    parser.add_argument("-o", "--output", required=True, help="camera file to write (OpenCV FileStorage YAML)")


def command(args: argparse.Namespace) -> int:
    """Run ``rrte calibrate``; exit 0 or raise InputError (exit 2)."""
    from . import config as config_mod
    cfg = config_mod.load(args.config)
    cam, rms, per_view = calibrate_files(args.photos, cfg.get("calibration"), args.output)
    print(f"{args.output}: fx={cam.K[0, 0]:.2f} fy={cam.K[1, 1]:.2f} cx={cam.K[0, 2]:.2f} cy={cam.K[1, 2]:.2f} "
          f"dist={np.array2string(cam.dist, precision=4)} rms={rms:.3f} px from {len(per_view)} views")
    return 0
