"""OpenCV pinhole camera: intrinsics, lens distortion and pose; projection and pixel rays.

Conventions (OpenCV): the pose ``(rvec, tvec)`` maps world to camera coordinates,
``X_cam = R(rvec) X_world + tvec``; the camera looks along its +z axis, image x to the right and
image y down; the centre of pixel ``(col, row)`` has coordinates ``(col, row)``, so the image
spans ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.  Distortion is OpenCV's
``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]])`` model.

Only the lens and the pose live here.  Refraction through the tank walls and the graded medium is
the tracer's job: :meth:`Camera.pixel_rays` gives the straight ray in air in front of the lens.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numba import njit

from ..atomic import atomic_path
from ..errors import InputError

#: Iterative undistortion: OpenCV's default (5 iterations) leaves ~0.1 px errors at the corners
#: of a strongly distorted lens; 100 iterations to 1e-14 make undistort(project(X)) exact.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
_VALID_DIST_LEN = (0, 4, 5, 8, 12, 14)


@dataclass
class Camera:
    """Pinhole camera with OpenCV distortion and a world->camera pose.

    Parameters
    ----------
    K : ndarray, shape (3, 3)
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist : ndarray, shape (k,)
        OpenCV distortion coefficients, k in {0, 4, 5, 8, 12, 14}.
    rvec, tvec : ndarray, shape (3,)
        Rodrigues rotation vector (rad) and translation (m), world -> camera.
    width, height : int
        Image size in pixels.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tvec: np.ndarray = field(default_factory=lambda: np.zeros(3))
    width: int = 0
    height: int = 0

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()
        self.rvec = np.asarray(self.rvec, dtype=np.float64).ravel()
        self.tvec = np.asarray(self.tvec, dtype=np.float64).ravel()
        self.width, self.height = int(self.width), int(self.height)
        if self.dist.size not in _VALID_DIST_LEN:
            raise InputError(f"camera.dist: has {self.dist.size} coefficients; OpenCV allows 0, 4, 5, 8, 12 or 14.")
        if self.rvec.size != 3 or self.tvec.size != 3:
            raise InputError("camera: rvec and tvec must each have 3 components.")
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise InputError(f"camera: focal lengths must be positive, got fx={self.K[0, 0]}, fy={self.K[1, 1]}.")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera: image size must be positive, got {self.width}x{self.height}.")

    # -- geometry ---------------------------------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        """World -> camera rotation matrix, shape (3, 3)."""
        return cv2.Rodrigues(self.rvec)[0]

    @property
    def center(self) -> np.ndarray:
        """Camera centre (projection centre) in world coordinates, m."""
        return -self.R.T @ self.tvec

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Project world points to (distorted) pixel coordinates.

        Parameters
        ----------
        points_world : ndarray, shape (N, 3)

        Returns
        -------
        ndarray, shape (N, 2)
            Pixel coordinates ``(x, y)`` as seen by the camera (with distortion).
        """
        pts = np.ascontiguousarray(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))
        if pts.shape[0] == 0:
            return np.zeros((0, 2))
        out, _ = cv2.projectPoints(pts, self.rvec, self.tvec, self.K, self.dist)
        return out.reshape(-1, 2)

    def normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates ``(x/z, y/z)`` of pixels, shape (N, 2)."""
        px = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
        if px.shape[0] == 0:
            return np.zeros((0, 2))
        return cv2.undistortPoints(px, self.K, self.dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Pixel coordinates an ideal (distortion-free) camera with the same K would see, (N, 2)."""
        xn = self.normalized(pixels)
        return xn @ self.K[:2, :2].T + self.K[:2, 2]

    def pixel_rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Straight world rays through (distorted) pixels.

        Parameters
        ----------
        pixels : ndarray, shape (N, 2)
            Pixel coordinates as seen (with distortion).

        Returns
        -------
        origins : ndarray, shape (N, 3)
            The camera centre, m (the same for every ray).
        directions : ndarray, shape (N, 3)
            Unit direction vectors in world coordinates.
        """
        xn = self.normalized(pixels)
        d_cam = np.column_stack([xn, np.ones(len(xn))])
        d_world = d_cam @ self.R  # R^T d for each row
        d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        origins = np.broadcast_to(self.center, d_world.shape).copy()
        return origins, d_world

    # -- pose helpers -----------------------------------------------------------------------------
    def with_pose(self, rvec: np.ndarray, tvec: np.ndarray) -> "Camera":
        """A copy of this camera with another pose."""
        return Camera(self.K.copy(), self.dist.copy(), np.asarray(rvec, float), np.asarray(tvec, float),
                      self.width, self.height)


def look_at(position, target, up=(0.0, 0.0, 1.0), fx: float = 2000.0, fy: float | None = None,
            cx: float | None = None, cy: float | None = None, width: int = 1600, height: int = 1000,
            dist=None) -> Camera:
    """Camera at ``position`` looking at ``target`` with image-up along ``up`` (world, m).

    Parameters
    ----------
    position, target : array_like, shape (3,)
        Camera centre and a point on the optical axis, m.
    up : array_like, shape (3,)
        World direction that appears up in the image (need not be orthogonal to the view axis).
    fx, fy : float
        Focal lengths in pixels (``fy`` defaults to ``fx``).
    cx, cy : float, optional
        Principal point, px; defaults to the image centre ``((width-1)/2, (height-1)/2)``.
    width, height : int
        Image size, px.
    dist : array_like, optional
        OpenCV distortion coefficients (default none).

    Returns
    -------
    Camera
    """
    position = np.asarray(position, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - position
    if np.linalg.norm(fwd) == 0:
        raise InputError("camera.target: coincides with camera.position; the view direction is undefined.")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-12:
        raise InputError("camera.up: is parallel to the view direction; choose another up vector.")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.vstack([right, down, fwd])
    rvec = cv2.Rodrigues(R)[0].ravel()
    tvec = -R @ position
    fy = fx if fy is None else fy
    cx = (width - 1) / 2.0 if cx is None else cx
    cy = (height - 1) / 2.0 if cy is None else cy
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(K, np.zeros(5) if dist is None else np.asarray(dist, float), rvec, tvec, width, height)


# -- the lens model in Numba ------------------------------------------------------------------
def lens_arrays(dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV distortion coefficients as :func:`_distort_kernel` takes them.

    Parameters
    ----------
    dist : array_like, shape (k,)
        k in {0, 4, 5, 8, 12, 14}: ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tau_x, tau_y]]]])``.

    Returns
    -------
    k14 : ndarray, shape (14,)
        The coefficients padded with zeros.
    tilt : ndarray, shape (3, 3)
        OpenCV's tilted-sensor matrix of (tau_x, tau_y) (``computeTiltProjectionMatrix``); the
        identity when both are 0, as in ``cv2.projectPoints``.
    """
    d = np.asarray(dist, dtype=np.float64).ravel()
    if d.size not in _VALID_DIST_LEN:
        raise InputError(f"camera.dist: has {d.size} coefficients; OpenCV allows 0, 4, 5, 8, 12 or 14.")
    k = np.zeros(14)
    k[:d.size] = d
    tilt = np.eye(3)
    if k[12] != 0.0 or k[13] != 0.0:
        cx_, sx_ = np.cos(k[12]), np.sin(k[12])
        cy_, sy_ = np.cos(k[13]), np.sin(k[13])
        rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx_, sx_], [0.0, -sx_, cx_]])
        rot_y = np.array([[cy_, 0.0, -sy_], [0.0, 1.0, 0.0], [sy_, 0.0, cy_]])
        rot_xy = rot_y @ rot_x
        proj_z = np.array([[rot_xy[2, 2], 0.0, -rot_xy[0, 2]], [0.0, rot_xy[2, 2], -rot_xy[1, 2]],
                           [0.0, 0.0, 1.0]])
        tilt = proj_z @ rot_xy
    return k, np.ascontiguousarray(tilt)


@njit(cache=True, inline="always", error_model="numpy")
def distort_point(x, y, k, tilt, fx, fy, cx, cy):
    """Pixel (u, v) of the undistorted normalised image point (x, y) through OpenCV's lens model,
    term by term as ``cv2.projectPoints`` evaluates it (rational radial, tangential, thin-prism,
    tilted sensor); ``k, tilt`` from :func:`lens_arrays`."""
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    a1 = 2 * x * y
    a2 = r2 + 2 * x * x
    a3 = r2 + 2 * y * y
    cdist = 1 + k[0] * r2 + k[1] * r4 + k[4] * r6
    icdist2 = 1.0 / (1 + k[5] * r2 + k[6] * r4 + k[7] * r6)
    xd0 = x * cdist * icdist2 + k[2] * a1 + k[3] * a2 + k[8] * r2 + k[9] * r4
    yd0 = y * cdist * icdist2 + k[2] * a3 + k[3] * a1 + k[10] * r2 + k[11] * r4
    v0 = tilt[0, 0] * xd0 + tilt[0, 1] * yd0 + tilt[0, 2]
    v1 = tilt[1, 0] * xd0 + tilt[1, 1] * yd0 + tilt[1, 2]
    v2 = tilt[2, 0] * xd0 + tilt[2, 1] * yd0 + tilt[2, 2]
    inv = 1.0 / v2 if v2 != 0.0 else 1.0
    return inv * v0 * fx + cx, inv * v1 * fy + cy


@njit(cache=True, error_model="numpy")
def _distort_kernel(q, k, tilt, fx, fy, cx, cy, out):
    """:func:`distort_point` of every row of q (N, 2); a non-finite q gives NaN."""
    for i in range(q.shape[0]):
        x, y = q[i, 0], q[i, 1]
        if not (math.isfinite(x) and math.isfinite(y)):
            out[i, 0] = out[i, 1] = np.nan
            continue
        out[i, 0], out[i, 1] = distort_point(x, y, k, tilt, fx, fy, cx, cy)


def distort_normalised(q: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels of undistorted normalised image coordinates ``(x/z, y/z)`` (N, 2) through the lens:
    ``cv2.projectPoints`` of the points (x, y, 1) with an identity pose, in Numba.

    Parameters
    ----------
    q : ndarray, shape (N, 2)
    K : ndarray, shape (3, 3)
        Camera matrix (its skew entry is ignored, as by OpenCV).
    dist : array_like
        OpenCV distortion coefficients (0, 4, 5, 8, 12 or 14).

    Returns
    -------
    ndarray, shape (N, 2)
        NaN where q is not finite.
    """
    k, tilt = lens_arrays(dist)
    q = np.ascontiguousarray(np.asarray(q, dtype=np.float64).reshape(-1, 2))
    out = np.empty_like(q)
    K = np.asarray(K, dtype=np.float64)
    _distort_kernel(q, k, tilt, K[0, 0], K[1, 1], K[0, 2], K[1, 2], out)
    return out


# -- FileStorage YAML ----------------------------------------------------------------------------
def write_camera_yaml(path: str | os.PathLike, cam: Camera, rms: float | None = None,
                      extra: dict[str, Any] | None = None) -> None:
    """Write ``cam`` as OpenCV FileStorage YAML, atomically.

    Keys: ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_coefficients``,
    ``rvec``, ``tvec``, and ``rms`` (reprojection error, px) when given; ``extra`` adds scalar,
    string or array entries (e.g. ``per_view_errors``).
    """
    with atomic_path(path) as tmp:
        # FileStorage picks the format from the file name's suffix.
        target = tmp if str(tmp).endswith((".yaml", ".yml")) else tmp.with_name(tmp.name + ".yaml")
        fs = cv2.FileStorage(str(target), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise InputError(f"{path}: cannot open for writing.")
        try:
            fs.write("image_width", int(cam.width))
            fs.write("image_height", int(cam.height))
            fs.write("camera_matrix", cam.K)
            fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
            fs.write("rvec", cam.rvec.reshape(3, 1))
            fs.write("tvec", cam.tvec.reshape(3, 1))
            if rms is not None:
                fs.write("rms", float(rms))
            for key, value in (extra or {}).items():
                if isinstance(value, str):
                    fs.write(key, value)
                elif np.ndim(value) == 0:
                    fs.write(key, float(value))
                else:
                    fs.write(key, np.atleast_2d(np.asarray(value, dtype=np.float64)))
        finally:
            fs.release()
        if target != tmp:
            os.replace(target, tmp)


def read_camera_yaml(path: str | os.PathLike) -> tuple[Camera, dict[str, Any]]:
    """Read a camera written by :func:`write_camera_yaml` (or by OpenCV's calibration samples).

    Returns
    -------
    camera : Camera
    info : dict
        ``rms`` (float or None) and any other scalar entries found.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: camera file not found.")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV's parser error surfaces as SystemError in cv2's bindings
        raise InputError(f"{path}: is not an OpenCV FileStorage YAML camera file.") from None
    if not fs.isOpened():
        raise InputError(f"{path}: is not an OpenCV FileStorage YAML camera file.")
    try:
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        if K is None or K.shape != (3, 3):
            raise InputError(f"{path}: has no 3x3 'camera_matrix' entry.")
        w = fs.getNode("image_width").real()
        h = fs.getNode("image_height").real()
        rvec = fs.getNode("rvec").mat()
        tvec = fs.getNode("tvec").mat()
        info: dict[str, Any] = {}
        node = fs.getNode("rms")
        info["rms"] = None if node.empty() else float(node.real())
        pve = fs.getNode("per_view_errors")
        if not pve.empty():
            info["per_view_errors"] = np.asarray(pve.mat()).ravel().tolist()
    finally:
        fs.release()
    cam = Camera(K, np.zeros(5) if dist is None else dist.ravel(),
                 np.zeros(3) if rvec is None else rvec.ravel(),
                 np.zeros(3) if tvec is None else tvec.ravel(), int(w), int(h))
    return cam, info


def camera_from_config(section: dict, base_dir: str | os.PathLike | None = None) -> Camera:
    """Build a :class:`Camera` from the config's ``camera`` section (defaults filled).

    Intrinsics come from ``calibration_file`` when given (a ``rrte calibrate`` output, path relative
    to ``base_dir``), else from ``fx, fy, cx, cy, dist``.  The pose is ``look_at``
    (``position``, ``target``, ``up``) or ``rvec_tvec``; ``markers`` means the pose is solved per
    image by :func:`pipeline.measure.markers.pose_from_markers`, so a placeholder identity pose is
    returned here.
    """
    sec = dict(section or {})
    width, height = int(sec.get("width", 1600)), int(sec.get("height", 1000))
    if sec.get("calibration_file"):
        cal = Path(sec["calibration_file"])
        if base_dir is not None and not cal.is_absolute():
            cal = Path(base_dir) / cal
        cal_cam, _ = read_camera_yaml(cal)
        if (cal_cam.width, cal_cam.height) != (width, height):
            raise InputError(
                f"camera.calibration_file: {cal} is for {cal_cam.width}x{cal_cam.height} images, "
                f"but camera.width x camera.height is {width}x{height}.")
        K, dist = cal_cam.K, cal_cam.dist
    else:
        fx = float(sec.get("fx", 2000.0))
        fy = float(sec.get("fy") or fx)
        cx = sec.get("cx")
        cy = sec.get("cy")
        K = np.array([[fx, 0.0, (width - 1) / 2.0 if cx is None else float(cx)],
                      [0.0, fy, (height - 1) / 2.0 if cy is None else float(cy)],
                      [0.0, 0.0, 1.0]])
        dist = np.asarray(sec.get("dist", [0.0] * 5), dtype=np.float64)
    pose = sec.get("pose", "look_at")
    if pose == "look_at":
        cam = look_at(sec.get("position", [0.2, -0.6, 0.04]), sec.get("target", [0.2, 0.05, 0.04]),
                      sec.get("up", [0.0, 0.0, 1.0]), fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                      width=width, height=height, dist=dist)
        return cam
    if pose == "rvec_tvec":
        if "rvec" not in sec or "tvec" not in sec:
            raise InputError("camera.pose: 'rvec_tvec' needs both camera.rvec and camera.tvec.")
        return Camera(K, dist, sec["rvec"], sec["tvec"], width, height)
    if pose == "markers":
        return Camera(K, dist, np.zeros(3), np.zeros(3), width, height)
    raise InputError(f"camera.pose = {pose!r} must be one of look_at, rvec_tvec, markers.")
