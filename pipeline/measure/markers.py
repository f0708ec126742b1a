"""ArUco markers: detection, their world corners from the config, and the camera pose they give.

Used by calibration (``rrte calibrate``), extraction (``rrte extract`` masks the markers and solves
the pose of ``camera.pose: markers``) and the renderer (which draws them).

* :func:`detect_markers`: ``cv2.aruco.ArucoDetector`` with sub-pixel corner refinement.
* :func:`refine_marker_corners`: ArUco's corners of a blurred marker lie inside the true square
  (``cornerSubPix`` finds saddle points; a marker's corner is an L whose blur pulls it inward, by
  ~0.5 px for a 1 px blur). Each of the four outer edges is located instead, at sub-pixel, one
  point per pixel row or column from the sum of the linear intensities across it scaled between
  the black border and the white margin (the white part's length: exact for a straight edge under
  any symmetric blur or pixel footprint, and linear in the pixels so their noise averages out), the
  edge points are undistorted and a straight line is fitted to each side; the corners are where
  adjacent lines meet.
* :func:`solve_marker_pose`: markers fixed on the outer face of the front glass at known world
  positions -> ``cv2.solvePnP`` (IPPE for coplanar markers, then Levenberg-Marquardt refinement)
  -> world->camera pose, its covariance from the PnP Jacobian (the corners' scatter estimated from
  the reprojection residuals) and the RMS reprojection error. :func:`pose_from_markers` is its
  short form.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..imageio import linear_to_srgb, read_image, srgb_to_linear
from ..optics.camera import Camera, distort_normalised

#: Floor of the corner scatter assumed for the pose covariance, px: with a handful of markers the
#: reprojection residuals can come out smaller than the corners' real error by chance.
MIN_CORNER_SIGMA_PX = 0.05
#: Edge-line passes of :func:`refine_marker_corners` at most, and the move (px) below which they settled
REFINE_PASSES = 6
REFINE_SETTLED_PX = 0.05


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


def linear_gray(image: np.ndarray | str | os.PathLike) -> np.ndarray:
    """A linear-intensity float grey image (8-bit input is taken as sRGB-encoded, as photos are)."""
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image)[0]
    a = np.asarray(image)
    if a.ndim == 3:
        a = a[..., :3].astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    if np.asarray(image).dtype == np.uint8:
        return srgb_to_linear(np.asarray(a, np.float64) / 255.0).astype(np.float32)
    return np.asarray(a, np.float32)


def _edge_points(lin: np.ndarray, a: np.ndarray, b: np.ndarray, inward: np.ndarray, reach: float) -> np.ndarray:
    """Sub-pixel points of the straight edge from corner a to b, dark on the ``inward`` side.

    One point per pixel row (a steep side) or column (a flat one) over the middle 70 % of the
    side: across the edge, within ``reach`` px of the side a-b, the pixels' linear intensities
    scaled to 0 (the window's dark end) .. 1 (its bright end) sum to the bright part's length, so
    the edge lies that far in from the bright end. A pixel's value is the scene integrated
    against the pixel filter, so for a straight edge and any symmetric filter (a sensor's box,
    a lens's blur) this sum is exact whatever the edge's slope and sub-pixel phase, where a
    threshold crossing of interpolated pixels is biased by up to ~0.09 px on a one-pixel-sharp
    edge; and it is linear in the pixels, so their noise (a renderer's samples, a sensor's
    photons) averages out along the side instead of biasing it.
    """
    H, W = lin.shape
    n = -inward / np.linalg.norm(inward)  # outward: toward the white margin
    steep = abs(n[0]) >= abs(n[1])  # the edge runs more along y than x: sum along rows
    ax, ay = (a, b) if steep else (a[::-1], b[::-1])  # (across, along) coordinates of the corners
    across_sign = np.sign(n[0] if steep else n[1])  # +1: bright toward larger 'across'
    lo_t, hi_t = sorted((ax[1], ay[1]))
    span = hi_t - lo_t
    out = []
    for r in range(int(np.ceil(lo_t + 0.15 * span)), int(np.floor(lo_t + 0.85 * span)) + 1):
        x = ax[0] + (r - ax[1]) * (ay[0] - ax[0]) / (ay[1] - ax[1])  # the side's 'across' position here
        c0, c1 = int(round(x - reach)), int(round(x + reach))
        limit = W if steep else H
        if c0 < 0 or c1 >= limit or not 0 <= r < (H if steep else W):
            continue
        prof = (lin[r, c0:c1 + 1] if steep else lin[c0:c1 + 1, r]).astype(np.float64)
        if across_sign < 0:
            prof = prof[::-1]
        m = 2 if len(prof) >= 6 else 1  # the ends: dark inside, bright outside
        dark, bright = prof[:m].mean(), prof[-m:].mean()
        if not bright - dark > 0.2 * max(bright, 1e-12):  # no clear dark-to-bright edge here
            continue
        frac = (prof - dark) / (bright - dark)
        length = float(np.sum(frac))
        if not 0.0 < length < len(prof):
            continue
        # bright end's outer pixel boundary minus the bright length, in the 'across' coordinate
        pos = c1 + 0.5 - length if across_sign > 0 else c0 - 0.5 + length
        out.append((pos, r) if steep else (r, pos))
    return np.array(out, float).reshape(-1, 2)


def _line(q: np.ndarray) -> tuple[np.ndarray, float]:
    """Total-least-squares line through points q: unit normal m and offset c (m . x = c)."""
    c0 = q.mean(axis=0)
    m = np.linalg.svd(q - c0)[2][-1]
    return m, float(m @ c0)


def refine_marker_corners(lin: np.ndarray, corners: np.ndarray, camera: Camera | None = None) -> np.ndarray:
    """A detected marker's corners where its four fitted edge lines meet (see the module docstring).

    Parameters
    ----------
    lin : ndarray (H, W)
        Linear-intensity grey image (:func:`linear_gray`).
    corners : ndarray (4, 2)
        ArUco's corners (TL, TR, BR, BL), px.
    camera : Camera, optional
        Its lens: the lines are fitted in undistorted coordinates (straight there). Without it, in
        pixels.

    Returns
    -------
    ndarray (4, 2)
        The refined corners, px; ArUco's own where a side shows too few edge points.
    """
    c0 = np.asarray(corners, np.float64)
    side = float(np.mean(np.linalg.norm(c0 - np.roll(c0, -1, axis=0), axis=1)))
    # the black border is one cell of 6 (4x4 markers) or more: stay inside it (with ArUco's corners
    # ~0.5 px inside) and its white margin, and reach out of a blur of sigma ~1 px
    reach = float(np.clip(side / 9.0, 1.0, 6.0))
    # the dark and bright levels are read at the ends of each profile, which must be centred on the
    # edge: from ArUco's corners (~0.5 px inside) the bright end still sees the blur and the
    # crossing comes out inside; a pass from the previous pass's corners is centred. Passes are
    # repeated until they settle: ArUco's corners of a small marker in a JPEG can be 1-2.5 px off
    # (its sub-pixel refinement leaves them on whole pixels), and the passes converge from there
    # (a 24 px marker of the camera SBC: 2.55 px -> 0.85 -> 0.15 px off the truth)
    c = c0
    for _ in range(REFINE_PASSES):
        prev, c = c, _corners_from_edges(lin, c, camera, reach)
        if c is None:
            return c0
        if np.abs(c - prev).max() < REFINE_SETTLED_PX:
            break
    # refinement that did not settle, or ran far from ArUco's square, found some other edge
    if np.abs(c - prev).max() >= REFINE_SETTLED_PX or np.abs(c - c0).max() > 2.0 * reach:
        return c0
    return c


def _corners_from_edges(lin: np.ndarray, c: np.ndarray, camera: Camera | None, reach: float) -> np.ndarray | None:
    """One pass of :func:`refine_marker_corners` from corners c; None if a side has too few edge points."""
    centre = c.mean(axis=0)
    lines = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        mid = 0.5 * (a + b)
        pts = _edge_points(lin, a, b, centre - mid, reach)
        if len(pts) < 4:
            return None
        q = camera.normalized(pts) if camera is not None else pts
        lines.append(_line(q))
    out = []
    for i in range(4):  # corner i is where side i-1 (from corner i-1) meets side i
        (m1, c1), (m2, c2) = lines[i - 1], lines[i]
        A = np.array([m1, m2])
        if abs(np.linalg.det(A)) < 1e-12:
            return None
        out.append(np.linalg.solve(A, [c1, c2]))
    q = np.array(out)
    px = distort_normalised(q, camera.K, camera.dist) if camera is not None else q
    return px if np.all(np.isfinite(px)) else None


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


@dataclass
class MarkerPose:
    """A camera pose solved from markers.

    Attributes
    ----------
    rvec, tvec : ndarray (3,)
        World -> camera pose.
    covariance : ndarray (6, 6)
        Covariance of (rvec, tvec) from the PnP Jacobian, ``s^2 (J^T J)^-1`` with ``s`` the corner
        scatter (:attr:`corner_sigma_px`); it holds the camera's intrinsics fixed.
    reprojection_rms_px : float
        RMS distance between the (refined) corners and their reprojection.
    corner_sigma_px : float
        Scatter of one corner coordinate, from the residuals (floored at
        :data:`MIN_CORNER_SIGMA_PX`).
    object_points, image_points : ndarray (n, 3), (n, 2)
        The marker corners used: world (m) and image (px).
    ids : list of int
        The markers found.
    """

    rvec: np.ndarray
    tvec: np.ndarray
    covariance: np.ndarray
    reprojection_rms_px: float
    corner_sigma_px: float
    object_points: np.ndarray
    image_points: np.ndarray
    ids: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready form (the ``pose_from_markers`` entry of an extraction's sidecar)."""
        return {"rvec": self.rvec.tolist(), "tvec": self.tvec.tolist(), "covariance": self.covariance.tolist(),
                "reprojection_rms_px": self.reprojection_rms_px, "corner_sigma_px": self.corner_sigma_px,
                "object_points": self.object_points.tolist(), "image_points": self.image_points.tolist(),
                "ids": [int(i) for i in self.ids]}


def solve_pnp(object_points: np.ndarray, image_points: np.ndarray, camera: Camera,
              source: str = "<image>") -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """World -> camera pose from corners (IPPE for coplanar ones, then LM), its covariance, the
    RMS reprojection error and the corner scatter (see :class:`MarkerPose`)."""
    O = np.ascontiguousarray(object_points, np.float64).reshape(-1, 3)
    P = np.ascontiguousarray(image_points, np.float64).reshape(-1, 2)
    # coplanar markers: IPPE gives the global solution; then refine all corners jointly
    centered = O - O.mean(axis=0)
    planar = np.linalg.svd(centered, compute_uv=False)[-1] < 1e-9 * max(1.0, np.abs(O).max())
    methods = ([cv2.SOLVEPNP_IPPE] if planar else []) + ([cv2.SOLVEPNP_SQPNP] if len(O) >= 4 else []) \
        + [cv2.SOLVEPNP_ITERATIVE]
    for method in methods:  # IPPE can return NaN on some exactly planar layouts: then the next
        ok, rvec, tvec = cv2.solvePnP(O, P, camera.K, camera.dist, flags=method)
        if ok and np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec)):
            break
    else:
        raise InputError(f"{source}: solvePnP found no pose for the detected markers.")
    rvec, tvec = cv2.solvePnPRefineLM(O, P, camera.K, camera.dist, rvec, tvec,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    proj, J = cv2.projectPoints(O, rvec, tvec, camera.K, camera.dist)
    r = proj.reshape(-1, 2) - P
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    dof = max(1, r.size - 6)
    sigma = max(MIN_CORNER_SIGMA_PX, float(np.sqrt(np.sum(r ** 2) / dof)))
    Jp = J[:, :6]
    cov = sigma ** 2 * np.linalg.pinv(Jp.T @ Jp)
    return rvec.ravel(), tvec.ravel(), cov, rms, sigma


def solve_marker_pose(image: np.ndarray | str | os.PathLike, camera: Camera, markers: list[dict],
                      dictionary: str = "DICT_4X4_50", source: str = "<image>", refine: bool = True) -> MarkerPose:
    """Camera pose from ArUco markers at known world positions, with its covariance.

    Parameters
    ----------
    image : ndarray or path
        The photo (8-bit sRGB or linear float, grey or RGB).
    camera : Camera
        Intrinsics and distortion (its pose is ignored).
    markers : list of dict
        ``{"id": int, "corners_world": (4, 3)}`` in ArUco corner order (TL, TR, BR, BL), m.
    dictionary : str
        ArUco dictionary name.
    refine : bool
        Locate the corners from the fitted edge lines (:func:`refine_marker_corners`).

    Raises
    ------
    InputError
        None of the configured markers is found in the image.
    """
    if isinstance(image, (str, os.PathLike)):
        image = read_image(image)[0]
    g = gray8(image, source)
    if (g.shape[1], g.shape[0]) != (camera.width, camera.height):
        raise InputError(f"{source}: image is {g.shape[1]}x{g.shape[0]} px but the camera is {camera.width}x{camera.height}.")
    ids, corners = detect_markers(g, dictionary)
    want = {m["id"]: np.asarray(m["corners_world"], float) for m in markers}
    lin = linear_gray(image) if refine else None
    obj, img, found = [], [], []
    for mid, c in zip(ids, corners):
        if int(mid) in want:
            obj.append(want[int(mid)])
            img.append(refine_marker_corners(lin, c, camera) if refine else c)
            found.append(int(mid))
    if not obj:
        raise InputError(f"{source}: none of the configured ArUco markers ({', '.join(map(str, sorted(want)))}, {dictionary}) "
                         f"was found in the image (found: {', '.join(map(str, sorted(ids.tolist()))) or 'none'}).")
    O, P = np.vstack(obj), np.vstack(img)
    rvec, tvec, cov, rms, sigma = solve_pnp(O, P, camera, source)
    return MarkerPose(rvec, tvec, cov, rms, sigma, O, P, found)


def pose_from_markers(image: np.ndarray, camera: Camera, markers: list[dict], dictionary: str = "DICT_4X4_50",
                      source: str = "<image>") -> tuple[np.ndarray, np.ndarray, float]:
    """(rvec, tvec, RMS reprojection error in px) of :func:`solve_marker_pose`."""
    mp = solve_marker_pose(image, camera, markers, dictionary, source)
    return mp.rvec, mp.tvec, mp.reprojection_rms_px
