"""ArUco markers: detection, their world corners from the config, and the camera pose they give.

Used by calibration (``rrte calibrate``), extraction (``rrte extract`` masks the markers and solves
the pose of ``camera.pose: markers``) and the renderer (which draws them).

* :func:`detect_markers`: ``cv2.aruco.ArucoDetector`` with sub-pixel corner refinement.
* :func:`pose_from_markers`: markers fixed on the outer face of the front glass at known world
  positions -> ``cv2.solvePnP`` (IPPE for coplanar markers, then Levenberg-Marquardt refinement)
  -> world->camera pose and its RMS reprojection error.
"""

from __future__ import annotations

import os
from typing import Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..imageio import linear_to_srgb, read_image
from ..optics.camera import Camera


def aruco_dictionary(name: str):
    if not hasattr(cv2.aruco, name) or not name.startswith("DICT_"):
        raise InputError(f"dictionary = {name!r} is not an OpenCV ArUco dictionary (e.g. DICT_4X4_50, DICT_5X5_100).")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def gray8(image: np.ndarray | str | os.PathLike, name: str) -> np.ndarray:
    """An 8-bit sRGB grey image from a file, an 8-bit image or a linear float image (for ArUco)."""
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


def detect_markers(gray8: np.ndarray, dictionary: str = "DICT_4X4_50") -> tuple[np.ndarray, list[np.ndarray]]:
    """ArUco markers in an 8-bit grey image: ids (n,) and corners [(4, 2)] in TL, TR, BR, BL order."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(d, params)
    corners, ids, _ = det.detectMarkers(gray8)
    if ids is None:
        return np.zeros(0, int), []
    return ids.ravel().astype(int), [c.reshape(4, 2).astype(np.float64) for c in corners]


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
    g = gray8(image, source)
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
