"""Sub-pixel laser-beam centerlines from photos and renders (``rrte extract``).

The method, in order:

1. *Colour*: a detection signal that is the laser colour's excess over the other channels (a grey
   or white line cancels) and a localisation signal that is the laser's own channel (full
   resolution luma in a JPEG, whose chroma is subsampled).  ``extract.color``: green, red, blue,
   white, explicit ``channel_weights``, or a hue distance.
2. *Background*: median of block means over ``background_scale_px``, subtracted from the detection
   signal (the profile fit models what is left as a local linear background).
3. *Ridges* on a downscaled work image (at most ``work_max_pixels``): Hessian of the
   Gaussian-smoothed signal at the beam's scale, Steger's sub-pixel maximum test along the
   Hessian normal (C. Steger, "An unbiased detector of curvilinear structures", IEEE PAMI 20(2),
   1998), a noise-relative strength threshold and a line-not-blob eigenvalue test; skeleton;
   segments split at junctions.
4. *Distractors*: ArUco markers (cv2.aruco) and white-saturated spots are masked; segments that are
   straight within ``straight_line_tolerance_px`` over ``straight_line_min_length_px`` (alone or
   with collinear pieces: glass edges, the liquid surface), too wide for the beam (glow, spots),
   curling tighter than ``min_curvature_radius_px`` (a spot's rim), or fainter and parallel to a
   brighter one within ``ghost_max_distance_px`` (reflections) are rejected.
5. *Path*: the longest segment is extended greedily at both ends by continuations or bounce
   corners (the ends' tangent lines meet ahead of both) within ``max_gap_px``, giving one ordered
   curve, oriented from ``entry_pixel`` / ``entry_side``.
6. *Sub-pixel centre* at full resolution: per point, a Gaussian-plus-linear-background fit of the
   pixels in a small window across the curve (saturated pixels left out: a flank fit), two passes;
   standard error from the fit's sandwich covariance with a measured noise model (variance vs
   intensity and the residual autocorrelation, see the kernel docstrings).

Performance: the ridge search runs on the work image; the full-resolution work is limited to the
pixels near the curve.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import io
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numba import njit, prange
from scipy.ndimage import gaussian_filter1d
from skimage.morphology import skeletonize

from .. import __version__
from ..atomic import atomic_path, check_writable, write_text
from ..errors import InputError, NoBeamError
from ..imageio import linear_to_srgb, read_image, srgb_to_linear
from ..optics.camera import Camera, camera_from_config
from .markers import detect_markers

# =================================================================================================
# numba kernels: the per-point profile fit
# =================================================================================================
# For every centerline point, the pixels of a small rectangle around it (``half_len`` along the
# tangent, ``half_w`` across) are fitted by Levenberg-Marquardt on the pixel values themselves (no
# interpolation, so pixel noise stays as independent as the sensor made it) with
#     m(d, tau) = A exp(-(d - mu0 - mu1 tau)^2 / (2 sigma^2)) + b0 + b1 d,
# d the signed distance along the normal and tau along the tangent.  The tilt mu1 absorbs an error
# of the assumed tangent; the linear background absorbs ambient light and the gradient of a broad
# glow (the glow's curvature is symmetric about the beam to first order, so it does not shift mu0).
# Saturated pixels are left out (flank fit).  Where another branch of the beam comes near (at a
# bounce) only the pixels closer to this branch's line than to the other one are used.
# The variance of mu0 is the sandwich w^T C w, w the mu0 row of (J^T J)^-1 J^T, and
# C_ij = sqrt(v_i v_j) rho(p_i - p_j): v a per-pixel noise variance model (a + b m + c m^2 fitted to
# the pooled residuals) and rho the residual autocorrelation measured at lags up to +-2 px (Bayer
# demosaicing and JPEG correlate neighbouring pixels).

NPAR = 6
LAG = 2  # autocorrelation lags -LAG..LAG in x and y


@njit(cache=True)
def _gather(img, usable, cx, cy, nx, ny, has_other, ox, oy, onx, ony, half_len, half_w,
            xs, ys, ds, ts, vs):
    """Collect the window's usable pixels; return their count."""
    h, w = img.shape
    tx, ty = -ny, nx
    ext = half_len + half_w + 1.0
    x0 = max(0, int(math.floor(cx - ext)))
    x1 = min(w - 1, int(math.ceil(cx + ext)))
    y0 = max(0, int(math.floor(cy - ext)))
    y1 = min(h - 1, int(math.ceil(cy + ext)))
    n = 0
    for yy in range(y0, y1 + 1):
        for xx in range(x0, x1 + 1):
            if not usable[yy, xx]:
                continue
            rx, ry = xx - cx, yy - cy
            d = rx * nx + ry * ny
            t = rx * tx + ry * ty
            if abs(d) > half_w or abs(t) > half_len:
                continue
            if has_other:
                dother = abs((xx - ox) * onx + (yy - oy) * ony)
                if dother < abs(d):
                    continue
            if n >= xs.shape[0]:
                return n
            xs[n] = xx
            ys[n] = yy
            ds[n] = d
            ts[n] = t
            vs[n] = img[yy, xx]
            n += 1
    return n


@njit(cache=True)
def _inv(M, out):
    """Gauss-Jordan inverse with partial pivoting; False if singular (no exceptions in prange)."""
    n = M.shape[0]
    a = M.copy()
    for i in range(n):
        for j in range(n):
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(n):
        piv, best = c, abs(a[c, c])
        for r in range(c + 1, n):
            if abs(a[r, c]) > best:
                piv, best = r, abs(a[r, c])
        if best < 1e-300:
            return False
        if piv != c:
            for j in range(n):
                a[c, j], a[piv, j] = a[piv, j], a[c, j]
                out[c, j], out[piv, j] = out[piv, j], out[c, j]
        d = a[c, c]
        for j in range(n):
            a[c, j] /= d
            out[c, j] /= d
        for r in range(n):
            if r != c:
                fct = a[r, c]
                if fct != 0.0:
                    for j in range(n):
                        a[r, j] -= fct * a[c, j]
                        out[r, j] -= fct * out[c, j]
    return True


@njit(cache=True)
def _model_jac(p, ds, ts, n, m, J):
    A, mu0, mu1, s, b0, b1 = p[0], p[1], p[2], p[3], p[4], p[5]
    for i in range(n):
        u = ds[i] - mu0 - mu1 * ts[i]
        g = math.exp(-0.5 * u * u / (s * s))
        m[i] = A * g + b0 + b1 * ds[i]
        J[i, 0] = g
        J[i, 1] = A * g * u / (s * s)
        J[i, 2] = J[i, 1] * ts[i]
        J[i, 3] = A * g * u * u / (s * s * s)
        J[i, 4] = 1.0
        J[i, 5] = ds[i]


@njit(cache=True)
def _fit_one(ds, ts, vs, n, sigma0, max_iter, p, m, J):
    """Levenberg-Marquardt; returns (status, rss). status 0 ok, 1 too few pixels, 2 singular."""
    if n < 12:
        return 1, 0.0
    vmin, vmax = 1e300, -1e300
    for i in range(n):
        vmin = min(vmin, vs[i])
        vmax = max(vmax, vs[i])
    p[0] = max(vmax - vmin, 1e-12)
    p[1] = 0.0
    p[2] = 0.0
    p[3] = sigma0
    p[4] = vmin
    p[5] = 0.0
    _model_jac(p, ds, ts, n, m, J)
    rss = 0.0
    for i in range(n):
        rss += (vs[i] - m[i]) ** 2
    lam = 1e-3
    JtJ = np.empty((NPAR, NPAR))
    Jtr = np.empty(NPAR)
    trial = np.empty(NPAR)
    Minv = np.empty((NPAR, NPAR))
    delta = np.empty(NPAR)
    conv = False
    for it in range(max_iter):
        for a in range(NPAR):
            Jtr[a] = 0.0
            for b in range(NPAR):
                JtJ[a, b] = 0.0
        for i in range(n):
            r = vs[i] - m[i]
            for a in range(NPAR):
                Jtr[a] += J[i, a] * r
                for b in range(a, NPAR):
                    JtJ[a, b] += J[i, a] * J[i, b]
        for a in range(NPAR):
            for b in range(a):
                JtJ[a, b] = JtJ[b, a]
        improved = False
        for _ in range(8):
            M = JtJ.copy()
            for a in range(NPAR):
                M[a, a] += lam * JtJ[a, a] + 1e-30
            if not _inv(M, Minv):
                return 2, rss
            for a in range(NPAR):
                acc = 0.0
                for b in range(NPAR):
                    acc += Minv[a, b] * Jtr[b]
                delta[a] = acc
            for a in range(NPAR):
                trial[a] = p[a] + delta[a]
            trial[3] = min(max(trial[3], 0.25), 6.0 * sigma0 + 2.0)
            if trial[0] <= 0.0:
                trial[0] = 0.5 * p[0]
            _model_jac(trial, ds, ts, n, m, J)
            rss_t = 0.0
            for i in range(n):
                rss_t += (vs[i] - m[i]) ** 2
            if rss_t <= rss:
                conv = abs(rss - rss_t) <= 1e-10 * (rss + 1e-300) or abs(delta[1]) < 1e-6
                for a in range(NPAR):
                    p[a] = trial[a]
                rss = rss_t
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved:
            _model_jac(p, ds, ts, n, m, J)
            break
        if conv:
            break
    _model_jac(p, ds, ts, n, m, J)
    return 0, rss


@njit(parallel=True, cache=True)
def fit_profiles(img, usable, cx, cy, nx, ny, has_other, ox, oy, onx, ony, half_len, half_w,
                 sigma0, max_pix, max_iter):
    """Pass 1: fit every window; accumulate residual statistics.

    Returns
    -------
    params : (N, 6) A, mu0, mu1, sigma, b0, b1
    stats : (N, 4) status, rss, npix, naive var(mu0) = rss/(n-6) [(J^T J)^-1]_11
    acf : (N, 2*LAG+1, 2*LAG+1) sums of residual products at each lag
    acfn : same shape, pair counts
    vm : (N, 6) sums for the variance-model regression: n, sum m, sum m^2, sum m^3, sum m^4,
         and (N, 3) sum r^2, sum m r^2, sum m^2 r^2 in ``vr``
    """
    N = cx.shape[0]
    params = np.zeros((N, NPAR))
    stats = np.zeros((N, 4))
    L = 2 * LAG + 1
    acf = np.zeros((N, L, L))
    acfn = np.zeros((N, L, L))
    vm = np.zeros((N, 5))
    vr = np.zeros((N, 3))
    for k in prange(N):
        xs = np.empty(max_pix, np.int64)
        ys = np.empty(max_pix, np.int64)
        ds = np.empty(max_pix)
        ts = np.empty(max_pix)
        vs = np.empty(max_pix)
        m = np.empty(max_pix)
        J = np.empty((max_pix, NPAR))
        p = np.empty(NPAR)
        n = _gather(img, usable, cx[k], cy[k], nx[k], ny[k], has_other[k], ox[k], oy[k], onx[k], ony[k],
                    half_len, half_w[k], xs, ys, ds, ts, vs)
        stats[k, 2] = n
        status, rss = _fit_one(ds, ts, vs, n, sigma0[k], max_iter, p, m, J)
        stats[k, 0] = status
        stats[k, 1] = rss
        if status != 0:
            continue
        for a in range(NPAR):
            params[k, a] = p[a]
        JtJ = np.zeros((NPAR, NPAR))
        for i in range(n):
            for a in range(NPAR):
                for b in range(NPAR):
                    JtJ[a, b] += J[i, a] * J[i, b]
        inv = np.empty((NPAR, NPAR))
        if not _inv(JtJ, inv):
            stats[k, 0] = 2
            continue
        dof = max(n - NPAR, 1)
        stats[k, 3] = rss / dof * inv[1, 1]
        # residual statistics (dof-corrected so that E[r^2] estimates the pixel variance)
        corr = n / dof
        # local grid of residuals for the lag products
        for i in range(n):
            r_i = vs[i] - m[i]
            mi = m[i]
            vm[k, 0] += 1.0
            vm[k, 1] += mi
            vm[k, 2] += mi * mi
            vm[k, 3] += mi * mi * mi
            vm[k, 4] += mi * mi * mi * mi
            r2 = r_i * r_i * corr
            vr[k, 0] += r2
            vr[k, 1] += mi * r2
            vr[k, 2] += mi * mi * r2
            for j in range(n):
                dx = xs[j] - xs[i]
                dy = ys[j] - ys[i]
                if abs(dx) <= LAG and abs(dy) <= LAG:
                    acf[k, dy + LAG, dx + LAG] += r_i * (vs[j] - m[j]) * corr
                    acfn[k, dy + LAG, dx + LAG] += 1.0
    return params, stats, acf, acfn, vm, vr


@njit(parallel=True, cache=True)
def sandwich_variance(img, usable, cx, cy, nx, ny, has_other, ox, oy, onx, ony, half_len, half_w,
                      params, stats, rho, vcoef, local_scale, max_pix):
    """Pass 2: var(mu0) = w^T C w with the correlated, heteroscedastic noise model."""
    N = cx.shape[0]
    out = np.full(N, np.nan)
    for k in prange(N):
        if stats[k, 0] != 0:
            continue
        xs = np.empty(max_pix, np.int64)
        ys = np.empty(max_pix, np.int64)
        ds = np.empty(max_pix)
        ts = np.empty(max_pix)
        vs = np.empty(max_pix)
        m = np.empty(max_pix)
        J = np.empty((max_pix, NPAR))
        n = _gather(img, usable, cx[k], cy[k], nx[k], ny[k], has_other[k], ox[k], oy[k], onx[k], ony[k],
                    half_len, half_w[k], xs, ys, ds, ts, vs)
        p = params[k].copy()
        _model_jac(p, ds, ts, n, m, J)
        JtJ = np.zeros((NPAR, NPAR))
        for i in range(n):
            for a in range(NPAR):
                for b in range(NPAR):
                    JtJ[a, b] += J[i, a] * J[i, b]
        inv = np.empty((NPAR, NPAR))
        if not _inv(JtJ, inv):
            continue
        w = np.zeros(n)
        sd = np.zeros(n)
        for i in range(n):
            acc = 0.0
            for a in range(NPAR):
                acc += inv[1, a] * J[i, a]
            w[i] = acc
            v = vcoef[0] + vcoef[1] * m[i] + vcoef[2] * m[i] * m[i]
            sd[i] = math.sqrt(max(v, 1e-30) * local_scale[k])
        var = 0.0
        for i in range(n):
            for j in range(n):
                dx = xs[j] - xs[i]
                dy = ys[j] - ys[i]
                if abs(dx) <= LAG and abs(dy) <= LAG:
                    var += w[i] * w[j] * sd[i] * sd[j] * rho[dy + LAG, dx + LAG]
        out[k] = var
    return out

# =================================================================================================
# configuration
# =================================================================================================
#: Defaults of the config's ``extract`` section (mirrors configs/schema_parts/camera_extract.json).
EXTRACT_DEFAULTS: dict[str, Any] = {
    "color": "green",
    "channel_weights": None,
    "hue_deg": 120.0,
    "hue_tolerance_deg": 30.0,
    "entry_side": "left",
    "entry_pixel": None,
    "beam_sigma_px": 2.0,
    "min_snr": 6.0,
    "min_length_px": 60.0,
    "background_scale_px": 64.0,
    "work_max_pixels": 2.0e6,
    "saturation_level": 0.98,
    "step_px": 1.0,
    "window_length_px": 3.0,
    "profile_halfwidth_sigma": 3.5,
    "min_relative_strength": 0.03,
    "straight_line_min_length_px": 0.0,
    "straight_line_tolerance_px": 0.75,
    "ghost_max_distance_px": 40.0,
    "ghost_max_intensity_ratio": 0.5,
    "max_gap_px": 40.0,
    "min_curvature_radius_px": 25.0,
    "mask_markers": True,
    "roi": None,
}

#: Flag bits in the centerline CSV.
FLAG_SATURATED = 1        # saturated core left out, flanks fitted
FLAG_NEAR_BRANCH = 2      # another branch of the beam within the window (pixels split between them)
FLAG_BRIDGE = 4           # initial position bridged a gap in the detected ridge (or ran on past its end)
FLAG_FIT_FAILED = 8       # too few pixels or a singular fit
FLAG_OUTLIER = 16         # fitted centre/width/amplitude implausible
FLAG_MASKED = 32          # inside a masked region (marker, white-saturated spot)
FLAG_OVERLAP = 64         # branches closer than 2.5 sigma: the two profiles cannot be separated
FLAG_PREDICTED = 128      # not measured: predicted across a short gap from the measured curve on both sides
#: A point with any of these flags is not a measurement; the fit stage must skip it.
FLAG_INVALID = FLAG_FIT_FAILED | FLAG_OUTLIER | FLAG_MASKED | FLAG_OVERLAP
FLAG_NAMES = {FLAG_SATURATED: "saturated_core_flank_fit", FLAG_NEAR_BRANCH: "near_other_branch",
              FLAG_BRIDGE: "bridged_gap", FLAG_FIT_FAILED: "fit_failed", FLAG_OUTLIER: "outlier",
              FLAG_MASKED: "masked", FLAG_OVERLAP: "branches_overlap",
              FLAG_PREDICTED: "predicted_across_gap"}

_PRESET_WEIGHTS = {
    # detection: colour excess (a grey/white line cancels); localisation: the laser's own channel,
    # which carries the full-resolution luma of a JPEG (its chroma is subsampled 2x).
    "green": ((-0.5, 1.0, -0.5), (0.0, 1.0, 0.0)),
    "red": ((1.0, -0.5, -0.5), (1.0, 0.0, 0.0)),
    "blue": ((-0.5, -0.5, 1.0), (0.0, 0.0, 1.0)),
    "white": ((1 / 3, 1 / 3, 1 / 3), (1 / 3, 1 / 3, 1 / 3)),
}


def extract_config(section: dict | None) -> dict:
    """The ``extract`` section with defaults filled in; unknown keys are an error."""
    sec = dict(section or {})
    unknown = sorted(set(sec) - set(EXTRACT_DEFAULTS))
    if unknown:
        raise InputError(f"extract.{unknown[0]}: unknown key; allowed keys are {', '.join(sorted(EXTRACT_DEFAULTS))}.")
    out = dict(EXTRACT_DEFAULTS)
    out.update({k: v for k, v in sec.items() if v is not None or k in ("channel_weights", "entry_pixel", "roi")})
    if out["color"] not in ("green", "red", "blue", "white", "weights", "hue"):
        raise InputError(f"extract.color = {out['color']!r} must be one of green, red, blue, white, weights, hue.")
    if out["color"] == "weights" and (out["channel_weights"] is None or len(out["channel_weights"]) != 3):
        raise InputError("extract.channel_weights: extract.color = 'weights' needs three channel weights [r, g, b].")
    if out["entry_side"] not in ("left", "right", "top", "bottom"):
        raise InputError(f"extract.entry_side = {out['entry_side']!r} must be one of left, right, top, bottom.")
    if out["beam_sigma_px"] <= 0:
        raise InputError("extract.beam_sigma_px: must be positive.")
    return out


# =================================================================================================
# results
# =================================================================================================
@dataclass
class Candidate:
    """A ridge segment found in the image (work-resolution points scaled to full-resolution px)."""

    points: np.ndarray
    length: float
    intensity: float
    snr: float
    width: float
    reason: str = ""
    purity: float = float("nan")  # colour excess / laser-channel brightness of the ridge (1: pure laser colour)


@dataclass
class Centerline:
    """An extracted beam centerline, one row per point in beam order from the entry."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    x_undist: np.ndarray
    y_undist: np.ndarray
    sigma_perp: np.ndarray
    sigma_x: np.ndarray
    sigma_y: np.ndarray
    sigma_x_undist: np.ndarray
    sigma_y_undist: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    width: np.ndarray
    intensity: np.ndarray
    flags: np.ndarray
    candidates: list[Candidate] = field(default_factory=list)
    masks: list[tuple[str, np.ndarray]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def valid(self) -> np.ndarray:
        """Rows that are measurements: no invalidating flag, not predicted across a gap."""
        return (self.flags & (FLAG_INVALID | FLAG_PREDICTED)) == 0

    @property
    def predicted(self) -> np.ndarray:
        """Rows predicted across a short gap (``FLAG_PREDICTED``): they keep the curve in one piece
        for a person and the overlay, but are not data (a fit must not count them again)."""
        return ((self.flags & FLAG_PREDICTED) != 0) & ((self.flags & FLAG_INVALID) == 0)

    def xy(self, valid_only: bool = True) -> np.ndarray:
        m = self.valid if valid_only else np.ones(len(self.x), bool)
        return np.column_stack([self.x[m], self.y[m]])

    COLUMNS = ("index", "s_px", "x_px", "y_px", "x_undist_px", "y_undist_px", "sigma_x_px", "sigma_y_px",
               "sigma_perp_px", "sigma_x_undist_px", "sigma_y_undist_px", "normal_x", "normal_y",
               "width_px", "intensity", "flags")

    def rows(self) -> np.ndarray:
        return np.column_stack([np.arange(len(self.x)), self.s, self.x, self.y, self.x_undist, self.y_undist,
                                self.sigma_x, self.sigma_y, self.sigma_perp, self.sigma_x_undist,
                                self.sigma_y_undist, self.nx, self.ny, self.width, self.intensity, self.flags])


# =================================================================================================
# signals
# =================================================================================================
def _colour_signals(img: np.ndarray, cfg: dict, path: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Detection signal, localisation signal (both float32 H x W) and the localisation channels."""
    color = cfg["color"]
    if img.ndim == 2 or img.shape[2] == 1:
        g = img if img.ndim == 2 else img[:, :, 0]
        if color not in ("white",) and not (color == "weights"):
            raise InputError(f"{path}: extract.color = '{color}' needs a colour image, but this image is greyscale; "
                             "use extract.color = 'white'.")
        return g.astype(np.float32), g.astype(np.float32), [0]
    if color == "hue":
        hsv_h = _hue_deg(img)
        d = np.abs(((hsv_h - float(cfg["hue_deg"])) + 180.0) % 360.0 - 180.0)
        chroma = img.max(axis=2) - img.min(axis=2)
        wgt = np.exp(-0.5 * (d / float(cfg["hue_tolerance_deg"])) ** 2).astype(np.float32)
        det = chroma * wgt
        loc = img.max(axis=2)
        return det.astype(np.float32), loc.astype(np.float32), [0, 1, 2]
    if color == "weights":
        wd = np.asarray(cfg["channel_weights"], np.float32)
        wl = wd
    else:
        wd, wl = (np.asarray(w, np.float32) for w in _PRESET_WEIGHTS[color])
    det = img[:, :, 0] * wd[0] + img[:, :, 1] * wd[1] + img[:, :, 2] * wd[2]
    loc = img[:, :, 0] * wl[0] + img[:, :, 1] * wl[1] + img[:, :, 2] * wl[2]
    return det.astype(np.float32), loc.astype(np.float32), [i for i in range(3) if wl[i] > 0]


def _hue_deg(img: np.ndarray) -> np.ndarray:
    mx = img.max(axis=2)
    mn = img.min(axis=2)
    c = np.maximum(mx - mn, 1e-12)
    r, g, b = img[:, :, 0], img[:, :, 1], img[:, :, 2]
    h = np.where(mx == r, ((g - b) / c) % 6.0, np.where(mx == g, (b - r) / c + 2.0, (r - g) / c + 4.0))
    return (60.0 * h).astype(np.float32)


def _robust_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0
    med = np.median(x)
    return float(1.4826 * np.median(np.abs(x - med)))


def _background(sig: np.ndarray, scale_px: float) -> np.ndarray:
    """Ambient background: median of block means (blocks ~scale/4), bilinearly interpolated back.

    A median over 5 x 5 blocks ignores a thin beam (it fills a few blocks of 25) and follows a
    smooth gradient; the profile fit's linear background takes what is left locally.
    """
    h, w = sig.shape
    b = max(2, int(round(scale_px / 4.0)))
    sh, sw = max(3, h // b), max(3, w // b)
    small = cv2.resize(sig, (sw, sh), interpolation=cv2.INTER_AREA)
    med = cv2.medianBlur(small.astype(np.float32), 5)
    return cv2.resize(med, (w, h), interpolation=cv2.INTER_LINEAR)


def _hessian(sig: np.ndarray, s: float):
    """Gaussian-smoothed image and its derivatives at scale ``s`` (central differences)."""
    G = cv2.GaussianBlur(sig, (0, 0), s, borderType=cv2.BORDER_REFLECT)
    kx = np.array([[-0.5, 0.0, 0.5]], np.float32)
    k2 = np.array([[1.0, -2.0, 1.0]], np.float32)
    kxy = np.array([[0.25, 0, -0.25], [0, 0, 0], [-0.25, 0, 0.25]], np.float32)
    Ix = cv2.filter2D(G, -1, kx, borderType=cv2.BORDER_REFLECT)
    Iy = cv2.filter2D(G, -1, kx.T, borderType=cv2.BORDER_REFLECT)
    Ixx = cv2.filter2D(G, -1, k2, borderType=cv2.BORDER_REFLECT)
    Iyy = cv2.filter2D(G, -1, k2.T, borderType=cv2.BORDER_REFLECT)
    Ixy = cv2.filter2D(G, -1, kxy, borderType=cv2.BORDER_REFLECT)
    return G, Ix, Iy, Ixx, Iyy, Ixy


def _ridge_points(sig: np.ndarray, s: float, min_snr: float, exclude: np.ndarray | None, min_rel: float):
    """Steger ridge points: bright-line pixels whose sub-pixel maximum lies inside the pixel."""
    G, Ix, Iy, Ixx, Iyy, Ixy = _hessian(sig, s)
    half_tr = 0.5 * (Ixx + Iyy)
    disc = np.sqrt(0.25 * (Ixx - Iyy) ** 2 + Ixy ** 2)
    l1 = half_tr - disc  # most negative eigenvalue: across a bright ridge
    l2 = half_tr + disc
    theta = 0.5 * np.arctan2(2.0 * Ixy, Ixx - Iyy) + 0.5 * np.pi  # eigenvector of l1
    nx, ny = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
    R = np.maximum(-l1, 0.0) * s * s
    noise_r = _robust_sigma(R[::3, ::3].ravel()) if R.size > 100 else 0.0
    # a noiseless render has no noise floor: fall back to a small fraction of the strongest ridge
    noise_r = max(noise_r, 1e-3 * float(np.percentile(R, 99.9)), 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(nx * Ix + ny * Iy) / np.where(l1 < 0, l1, -1e-30)
    ox, oy = t * nx, t * ny
    # JPEG flattens the chroma of smooth areas, so the measured noise can be far below the block
    # artefacts; a floor relative to the strongest ridges (the beam) keeps those out
    strong = float(np.percentile(R, 99.95))
    thr = max(min_snr * noise_r, min_rel * strong)
    cand = (R > thr) & (np.abs(ox) <= 0.5) & (np.abs(oy) <= 0.5) & (np.abs(l2) < 0.5 * np.abs(l1))
    if exclude is not None:
        cand &= ~exclude
    return cand, dict(G=G, l1=l1, nx=nx, ny=ny, ox=ox, oy=oy, R=R, noise_r=noise_r, threshold=thr)


def _is_beam_start(a: np.ndarray, d: np.ndarray, keep) -> bool:
    """Whether the line through ``a`` along ``d`` leaves the entry point along the laser."""
    if keep is None:
        return False
    e, de, dist = keep
    off = abs(float((e - a) @ np.array([-d[1], d[0]])))
    return off <= dist and abs(float(d @ de)) >= math.cos(math.radians(10.0))


def _remove_straight_lines(cand: np.ndarray, rd: dict, L_min: float, tol: float, keep=None):
    """Find long straight lines among the ridge pixels (Hough, then a least-squares check of their
    sub-pixel support) and remove their pixels; returns the mask and the lines' end points.

    A beam curving with curvature k stays within ``tol`` of a chord only over 2 sqrt(2 tol / k),
    far shorter than a glass edge or the liquid surface spanning the image.
    """
    ys, xs = np.nonzero(cand)
    if len(xs) < L_min / 2:
        return cand, []
    px = xs + rd["ox"][ys, xs]
    py = ys + rd["oy"][ys, xs]
    P = np.column_stack([px, py]).astype(np.float64)
    # standard Hough for candidate (rho, theta); the probabilistic variant splits a slightly tilted
    # one-pixel staircase into short pieces
    hl = cv2.HoughLines(cand.astype(np.uint8) * 255, 1.0, np.pi / 720, max(10, int(L_min / 2)))
    out = cand.copy()
    lines = []
    if hl is None:
        return cand, []
    removed = np.zeros(len(P), bool)
    band = 1.5  # support band around a line, work px
    # neighbouring (rho, theta) cells of one strong line come first; their support is gone once
    # the line is removed, so they cost little
    for rho, theta in hl.reshape(-1, 2)[:400].astype(float):
        a = rho * np.array([math.cos(theta), math.sin(theta)])
        d = np.array([-math.sin(theta), math.cos(theta)])
        nrm = np.array([-d[1], d[0]])
        for _ in range(3):  # refit to the sub-pixel support, then grow along the line
            rel = P - a
            u, v = rel @ d, rel @ nrm
            sup = (~removed) & (np.abs(v) <= band)
            if sup.sum() < 10:
                break
            uu = np.sort(u[sup])
            # the longest run of support without a gap larger than a few px
            gaps = np.nonzero(np.diff(uu) > max(6.0, 0.1 * L_min))[0]
            starts = np.concatenate([[0], gaps + 1])
            ends = np.concatenate([gaps, [len(uu) - 1]])
            k = int(np.argmax(uu[ends] - uu[starts]))
            lo, hi = uu[starts[k]], uu[ends[k]]
            sel = sup & (u >= lo) & (u <= hi)
            c = P[sel].mean(axis=0)
            _, _, vt = np.linalg.svd(P[sel] - c, full_matrices=False)
            d = vt[0]
            nrm = np.array([-d[1], d[0]])
            a = c
            uc = (P[sel] - c) @ d
            lo, hi = float(uc.min()), float(uc.max())
        else:
            rel = P - a
            u, v = rel @ d, rel @ nrm
            sel = (~removed) & (np.abs(v) <= band) & (u >= lo - 2) & (u <= hi + 2)
            # straight = no detectable bow: the sagitta of a quadratic fit over the run stays within
            # tol (a steep beam branch is nearly straight too, but bows by px over such lengths)
            us, vs_ = u[sel], v[sel]
            q2 = np.polyfit(us - 0.5 * (lo + hi), vs_, 2) if sel.sum() >= 10 else np.array([np.inf, 0, 0])
            sagitta = abs(q2[0]) * (0.5 * (hi - lo)) ** 2
            res = vs_ - np.polyval(q2, us - 0.5 * (lo + hi)) if np.isfinite(q2[0]) else vs_
            # an inflection of the beam has no quadratic bow but a cubic one
            q3 = np.polyfit((us - 0.5 * (lo + hi)) / max(0.5 * (hi - lo), 1e-9), vs_, 3) if sel.sum() >= 10 else np.array([np.inf, 0, 0, 0])
            bow3 = abs(q3[0]) * 0.4  # max |u^3 - 3u/5| on [-1, 1]: u^3 less its least-squares line
            if hi - lo >= L_min and sagitta <= tol and bow3 <= tol and np.sqrt(np.mean(res ** 2)) <= 0.6 \
                    and sel.sum() >= 0.5 * (hi - lo) and not _is_beam_start(a, d, keep):
                near = (~removed) & (np.abs(v) <= band + 1.0)
                drop = near & (u >= lo - 3) & (u <= hi + 3)
                # collinear pieces elsewhere on the same line (broken by a marker, a glow, a
                # crossing beam) go too, unless they are as short as a beam crossing it
                idx = np.nonzero(near & ~drop)[0]
                if len(idx):
                    order = idx[np.argsort(u[idx])]
                    brk = np.nonzero(np.diff(u[order]) > max(6.0, 0.1 * L_min))[0]
                    for run in np.split(order, brk + 1):
                        if u[run[-1]] - u[run[0]] >= 12.0:
                            drop[run] = True
                removed |= drop
                out[ys[drop], xs[drop]] = False
                lines.append(np.array([a + lo * d, a + hi * d]))
    return out, lines


def _trace_segments(skel: np.ndarray) -> list[np.ndarray]:
    """Split a skeleton at its junctions and order each piece's pixels (row, col) along it."""
    sk = skel.astype(np.uint8)
    nb = cv2.filter2D(sk, -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT) - sk
    simple = (sk > 0) & (nb <= 2)
    n, lab = cv2.connectedComponents(simple.astype(np.uint8), connectivity=8)
    if n <= 1:
        return []
    ys, xs = np.nonzero(lab)
    ll = lab[ys, xs]
    order = np.argsort(ll, kind="stable")
    ys, xs, ll = ys[order], xs[order], ll[order]
    bounds = np.searchsorted(ll, np.arange(1, n + 1))
    segs = []
    nbrs = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]
    for c in range(n - 1):
        a, b = bounds[c], bounds[c + 1]
        if b - a < 2:
            continue
        pts = set(zip(ys[a:b].tolist(), xs[a:b].tolist()))
        deg = {p: sum((p[0] + dy, p[1] + dx) in pts for dy, dx in nbrs) for p in pts}
        ends = [p for p, d in deg.items() if d <= 1]
        start = ends[0] if ends else next(iter(pts))
        path = [start]
        seen = {start}
        cur = start
        while True:
            nxt = None
            for dy, dx in nbrs:  # 4-neighbours first: a staircase then stays one pixel wide
                q = (cur[0] + dy, cur[1] + dx)
                if q in pts and q not in seen:
                    nxt = q
                    break
            if nxt is None:
                break
            path.append(nxt)
            seen.add(nxt)
            cur = nxt
        segs.append(np.array(path, dtype=np.int64))
    return segs


def _arc(pts: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


def _end_dir(pts: np.ndarray, at_end: bool, span: float = 6.0) -> np.ndarray:
    """Outward unit tangent at one end of a polyline, from the chord over ``span`` px."""
    s = _arc(pts)
    if at_end:
        j = int(np.searchsorted(s, s[-1] - span))
        d = pts[-1] - pts[min(j, len(pts) - 2)]
    else:
        j = int(np.searchsorted(s, span))
        d = pts[0] - pts[max(1, min(j, len(pts) - 1))]
    nrm = np.hypot(*d)
    return d / nrm if nrm > 0 else np.array([1.0, 0.0])


def _line_fit(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    d = vt[0]
    nrm = np.array([-d[1], d[0]])
    res = (pts - c) @ nrm
    return c, d, float(np.max(np.abs(res))) if len(res) else 0.0


def _median_curvature(pts: np.ndarray, span: float) -> float:
    s = _arc(pts)
    if s[-1] < 2 * span + 1:
        return 0.0
    t = np.arange(span, s[-1] - span, max(1.0, span / 2))
    x = np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])
    xa = np.interp(t - span, s, pts[:, 0]), np.interp(t - span, s, pts[:, 1])
    xb = np.interp(t + span, s, pts[:, 0]), np.interp(t + span, s, pts[:, 1])
    ax, ay = x[0] - xa[0], x[1] - xa[1]
    bx, by = xb[0] - x[0], xb[1] - x[1]
    ang = np.abs(np.arctan2(ax * by - ay * bx, ax * bx + ay * by))
    return float(np.median(ang / span))


def _sample(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    m = cv2.remap(img.astype(np.float32), pts[:, 0].astype(np.float32).reshape(-1, 1),
                  pts[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return m.ravel()


# =================================================================================================
# the entry point predicted from the config
# =================================================================================================
def predict_entry(config: dict, camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Entry pixel and image direction of the beam; see :func:`predict_beam_geometry`."""
    g = predict_beam_geometry(config, camera)
    return None if g is None else (g["entry_px"], g["entry_dir"])


def predict_beam_geometry(config: dict, camera: Camera | None = None, n_edge: int = 12) -> dict | None:
    """Pixel where the laser enters the liquid, and the beam's unit direction there, in the image.

    The laser ray is taken straight up to the inner face of the tank (the glass wall shifts an
    oblique ray by less than a millimetre; the liquid's gradient only starts bending it inside),
    and the point just inside the liquid is projected through the front glass and the liquid
    with the refracting projection of :func:`pipeline.render.truth.project_refracted` (a pinhole
    projection ignores that the camera looks through ~5 cm of liquid and misses by ~10 px on the
    shipped scenes); the pinhole projection is the fallback when that fails.

    Parameters
    ----------
    config : dict
        A full validated config (``laser``, ``tank``, ``camera``; ``medium`` for the refraction).
    camera : Camera, optional
        The camera to use instead of ``camera_from_config(config['camera'])`` (e.g. a marker pose).

    The beam stays in the vertical plane through the laser ray (the liquid is stratified in
    height, so its index gradient is vertical), inside the liquid: the image of that plane's
    liquid rectangle is where the main beam can be; reflections of it in the end walls and the
    surface lie outside.

    Returns
    -------
    dict or None
        ``entry_px``, ``entry_dir`` (unit) and ``region`` ((k, 2) polygon, px, the image of the
        laser plane's liquid rectangle); None when the config lacks a laser, a tank or a camera,
        or the laser misses the tank.
    """
    try:
        las, tank = config["laser"], config["tank"]
        cam = camera if camera is not None else camera_from_config(config["camera"])
        o = np.asarray(las["position"], float)
        d = np.asarray(las["direction"], float)
        d = d / np.linalg.norm(d)
        lo = np.zeros(3)
        hi = np.array([tank["inner_length"], tank["inner_width"], tank["liquid_height"]], float)
    except (KeyError, TypeError, ValueError, InputError):
        return None
    # slab intersection of the straight laser ray with the liquid box
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2))
    tmax = np.nanmin(np.maximum(t1, t2))
    if not (np.isfinite(tmin) and tmax > max(tmin, 0.0)):
        return None
    t_in = max(tmin, 0.0)
    step = min(2e-3, 0.25 * (tmax - t_in))
    X = [o + (t_in + 1e-5) * d, o + (t_in + step) * d]
    # the laser plane's liquid rectangle, 0.1 mm inside, its outline sampled along each edge
    region_pts = []
    dh = np.array([d[0], d[1], 0.0])
    if np.hypot(dh[0], dh[1]) > 1e-9:
        dh /= np.linalg.norm(dh)
        o2, lo2, hi2 = o[:2], lo[:2], hi[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a1, a2 = (lo2 - o2) / dh[:2], (hi2 - o2) / dh[:2]
        s0, s1 = np.nanmax(np.minimum(a1, a2)) + 1e-4, np.nanmin(np.maximum(a1, a2)) - 1e-4
        z0, z1 = 1e-4, hi[2] - 1e-4
        if np.isfinite(s0) and np.isfinite(s1) and s1 > s0:
            u = np.linspace(0.0, 1.0, n_edge, endpoint=False)
            for (sa, za), (sb, zb) in (((s0, z0), (s1, z0)), ((s1, z0), (s1, z1)), ((s1, z1), (s0, z1)),
                                       ((s0, z1), (s0, z0))):
                for w in u:
                    sv, zv = sa + w * (sb - sa), za + w * (zb - za)
                    region_pts.append(np.array([o[0] + sv * dh[0], o[1] + sv * dh[1], zv]))
    pts = np.array(X + region_pts)
    px = None
    try:
        from ..optics import scene as sc
        from ..physics import medium as md
        from ..render import truth
        scene = sc.tank_scene(config, liquid=md.liquid_from_config(config), extra_points=np.array([cam.center, o]))
        q = np.array([truth.project_refracted(scene, cam, x)[0] for x in pts], float)
        if np.all(np.isfinite(q[:2])):
            px = q
    except Exception:  # noqa: BLE001 - any failure of the refracting model: use the pinhole projection
        px = None
    if px is None:
        px = cam.project(pts)
    v = px[1] - px[0]
    nv = float(np.hypot(*v))
    if not np.all(np.isfinite(px[:2])) or nv <= 0:
        return None
    region = px[2:]
    region = region[np.all(np.isfinite(region), axis=1)]
    return {"entry_px": px[0], "entry_dir": v / nv, "region": region if len(region) >= 3 else None}


# =================================================================================================
# the extraction
# =================================================================================================


def _to_gray8(img: np.ndarray) -> np.ndarray:
    g = img if img.ndim == 2 else img.mean(axis=2)
    g = linear_to_srgb(np.clip(g / max(float(np.percentile(g, 99.5)), 1e-12), 0, 1))
    return np.round(g * 255).astype(np.uint8)


def extract(image: np.ndarray, meta: dict | None = None, cfg: dict | None = None, camera: Camera | None = None,
            marker_dictionary: str = "DICT_4X4_50", source: str = "<image>",
            entry: tuple[np.ndarray, np.ndarray] | None = None, region: np.ndarray | None = None) -> Centerline:
    """Extract the laser beam's centerline from a linear image.

    Parameters
    ----------
    image : ndarray, (H, W, 3) RGB or (H, W), linear
        As returned by :func:`pipeline.imageio.read_image`.
    meta : dict, optional
        Its metadata (``encoding``, ``saturation``) to locate clipped pixels.
    cfg : dict, optional
        The config's ``extract`` section (defaults filled by :func:`extract_config`).
    camera : Camera, optional
        When given, points are also reported undistorted.
    marker_dictionary : str
        ArUco dictionary of the markers to mask.
    source : str
        File name for messages.
    entry : (entry_px, direction_px), optional
        The predicted entry pixel and the beam's image direction there (:func:`predict_entry`);
        orders the curve when ``extract.entry_pixel`` is null, and a straight run of ridge leaving
        it along that direction is the beam's start, not a glass edge.
    region : ndarray (k, 2), optional
        Polygon (px) the beam lies in (:func:`predict_beam_geometry`); ridges farther outside
        than two beam widths are not searched.

    Returns
    -------
    Centerline

    Raises
    ------
    InputError
        The colour setting matches no pixel of the image.
    NoBeamError
        No beam-like curve was found (the returned-by-exception ``centerline`` attribute holds
        the candidates so an overlay can still be drawn).
    """
    t_start = time.perf_counter()
    cfg = extract_config(cfg)
    if cfg["entry_pixel"] is None and entry is not None:
        cfg["entry_pixel"] = [float(entry[0][0]), float(entry[0][1])]
    entry_dir = None if entry is None else np.asarray(entry[1], float)
    meta = dict(meta or {})
    img = np.asarray(image, dtype=np.float32)
    H, W = img.shape[:2]
    det, loc, loc_channels = _colour_signals(img, cfg, source)

    # -- saturation ------------------------------------------------------------------------------
    sat_val = float(meta.get("saturation", np.inf))
    if np.isfinite(sat_val):
        level = float(cfg["saturation_level"])
        thr = float(srgb_to_linear(level)) * sat_val if meta.get("encoding") == "srgb" else level * sat_val
        chans = img if img.ndim == 3 else img[:, :, None]
        sat_loc = np.zeros((H, W), bool)
        for c in loc_channels:
            sat_loc |= chans[:, :, c] >= thr
        sat_all = np.all(chans >= thr, axis=2)
    else:
        sat_loc = np.zeros((H, W), bool)
        sat_all = np.zeros((H, W), bool)

    # -- work resolution -------------------------------------------------------------------------
    f = max(1, int(math.ceil(math.sqrt(H * W / float(cfg["work_max_pixels"])))))
    wh, ww = H // f, W // f
    det_w = cv2.resize(det, (ww, wh), interpolation=cv2.INTER_AREA) if f > 1 else det.copy()
    bg = _background(det_w, float(cfg["background_scale_px"]) / f)
    sig = det_w - bg
    s_r = max(1.0, float(cfg["beam_sigma_px"]) / f)

    # colour matches nothing: no pixel stands out of the noise in the selected colour
    noise_pix = max(_robust_sigma((sig[:, 1:] - sig[:, :-1])[::2, ::2].ravel()) / math.sqrt(2.0), 1e-12)
    smooth = cv2.GaussianBlur(sig, (0, 0), s_r)
    noise_smooth = max(_robust_sigma(smooth[::3, ::3].ravel()), 1e-3 * float(np.abs(smooth).max()), 1e-12)
    strong = smooth > float(cfg["min_snr"]) * noise_smooth
    n_strong = int(strong.sum())
    # ... and the selected colour is a sizeable part of the image's brightest features (a red
    # setting on a green beam only sees demosaicing fringes and JPEG chroma errors)
    bright = (img.max(axis=2) if img.ndim == 3 else img)
    bright_w = cv2.resize(bright, (ww, wh), interpolation=cv2.INTER_AREA) if f > 1 else bright
    bright_s = cv2.GaussianBlur(bright_w - _background(bright_w, float(cfg["background_scale_px"]) / f), (0, 0), s_r)
    peak_sel = float(np.percentile(smooth, 99.99))
    peak_all = float(np.percentile(bright_s, 99.99))
    colour_ratio = peak_sel / peak_all if peak_all > 0 else 0.0
    if n_strong < 4 * s_r * s_r or float(smooth.max()) <= 0 or colour_ratio < 0.15:
        raise InputError(
            f"{source}: extract.color = '{cfg['color']}' matches nothing in the image (no pixel has a "
            f"significant {cfg['color'] if cfg['color'] not in ('weights', 'hue') else 'selected-colour'} "
            "signal); set extract.color to the laser's colour.")

    # -- masks: ArUco markers, white-saturated spots, region of interest -------------------------
    masks: list[tuple[str, np.ndarray]] = []
    excl_full = np.zeros((H, W), np.uint8)
    if cfg["mask_markers"]:
        gray_w = _to_gray8(cv2.resize(img, (ww, wh), interpolation=cv2.INTER_AREA) if f > 1 else img)
        ids, corners = detect_markers(gray_w, marker_dictionary)
        for mid, c in zip(ids, corners):
            cf = (c + 0.5) * f - 0.5
            ctr = cf.mean(axis=0)
            grown = ctr + (cf - ctr) * 1.35  # the white card margin of a printed marker
            cv2.fillPoly(excl_full, [np.round(grown).astype(np.int32)], 1)
            masks.append((f"aruco marker {mid}", cf))
    # A white-saturated spot (the entry spot where the laser crosses the wall, a reflection) is
    # masked in two sizes.  Ridge detection avoids its halo (the clipped core grown by 3 beam
    # sigmas: the rim of its glow makes ridges of its own).  The profile fit only avoids the
    # clipped core grown by the blooming of demosaicing and JPEG (_SPOT_BLOOM_PX): in the halo the
    # beam's unsaturated flanks are still there to fit, and the chain is extended into it
    # (_extend_into_spots) so that the beam is measured up to where the image holds it.
    spot_halo = np.zeros((H, W), np.uint8)
    spot_core = np.zeros((H, W), np.uint8)
    if sat_all.any():
        n, lab, st, _ = cv2.connectedComponentsWithStats(sat_all.astype(np.uint8), connectivity=8)
        rad = int(math.ceil(3.0 * float(cfg["beam_sigma_px"]) + 2))
        for i in range(1, n):
            x0, y0, bw, bh, area = st[i]
            if area < 4:
                continue
            blob = (lab[y0:y0 + bh, x0:x0 + bw] == i).astype(np.uint8)
            pad = rad + 1
            sub = np.zeros((bh + 2 * pad, bw + 2 * pad), np.uint8)
            sub[pad:pad + bh, pad:pad + bw] = blob
            core = cv2.dilate(sub, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * _SPOT_BLOOM_PX + 1,) * 2))
            sub = cv2.dilate(sub, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1)))
            ya, xa = y0 - pad, x0 - pad
            yb, xb = ya + sub.shape[0], xa + sub.shape[1]
            cy0, cx0 = max(ya, 0), max(xa, 0)
            cy1, cx1 = min(yb, H), min(xb, W)
            spot_halo[cy0:cy1, cx0:cx1] |= sub[cy0 - ya:cy1 - ya, cx0 - xa:cx1 - xa]
            spot_core[cy0:cy1, cx0:cx1] |= core[cy0 - ya:cy1 - ya, cx0 - xa:cx1 - xa]
            masks.append(("saturated spot", np.array([[x0, y0], [x0 + bw, y0], [x0 + bw, y0 + bh], [x0, y0 + bh]], float)))
    if cfg["roi"] is not None:
        x0, y0, x1, y1 = (int(round(v)) for v in cfg["roi"])
        roi = np.ones((H, W), np.uint8)
        roi[max(0, y0):max(0, y1), max(0, x0):max(0, x1)] = 0
        excl_full |= roi
    if region is not None:
        inside = np.zeros((H, W), np.uint8)
        cv2.fillPoly(inside, [np.round(np.asarray(region, float)).astype(np.int32)], 1)
        grow = int(math.ceil(2.0 * float(cfg["beam_sigma_px"]) + 2.0))
        inside = cv2.dilate(inside, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
        excl_full |= (1 - inside).astype(np.uint8)
        masks.append(("outside the laser plane's liquid", np.asarray(region, float)))
    excl_fit = excl_full | spot_core
    excl_full = excl_full | spot_halo
    excl_w = cv2.resize(excl_full, (ww, wh), interpolation=cv2.INTER_NEAREST) > 0 if f > 1 else excl_full > 0

    # -- ridges and segments ---------------------------------------------------------------------
    cand, rd = _ridge_points(sig, s_r, float(cfg["min_snr"]), excl_w, float(cfg["min_relative_strength"]))
    diag = math.hypot(W, H)
    # glass edges and the liquid surface span much of the tank; a quarter of the diagonal keeps the
    # nearly straight stretches of a beam (its horizontal entry, an inflection) out of the test
    L_line = float(cfg["straight_line_min_length_px"]) or 0.25 * diag
    keep = None
    if cfg["entry_pixel"] is not None and entry_dir is not None:
        # a line through the entry along the laser is the beam's start (the wall edge through the
        # entry runs across it); tolerance: a few beam widths and the predicted entry's error
        keep = ((np.asarray(cfg["entry_pixel"], float) + 0.5) / f - 0.5, entry_dir,
                (4.0 * float(cfg["beam_sigma_px"]) + 6.0) / f)
    line_cands = []
    if L_line > 0:
        cand, line_cands = _remove_straight_lines(cand, rd, L_line / f, max(0.3, float(cfg["straight_line_tolerance_px"]) / f),
                                                  keep=keep)
    grown = cv2.dilate(cand.astype(np.uint8), np.ones((3, 3), np.uint8))
    skel = skeletonize(grown > 0)
    segs_px = _trace_segments(skel)
    D = 3.0 * math.sqrt(s_r ** 2 + (float(cfg["beam_sigma_px"]) / f) ** 2) + 1.0
    loc_w = cv2.resize(loc, (ww, wh), interpolation=cv2.INTER_AREA) if f > 1 else loc
    G_loc = cv2.GaussianBlur(loc_w - _background(loc_w, float(cfg["background_scale_px"]) / f), (0, 0), s_r,
                             borderType=cv2.BORDER_REFLECT)
    candidates: list[Candidate] = [Candidate((p + 0.5) * f - 0.5, float(np.hypot(*(p[-1] - p[0]))) * f, 0.0, 0.0, 0.0,
                                             "straight line (glass edge or liquid surface)") for p in line_cands]
    seg_data = [None] * len(candidates)
    for sp in segs_px:
        r, c = sp[:, 0], sp[:, 1]
        ok = np.abs(rd["ox"][r, c]) <= 1.0
        px = c + np.where(ok, rd["ox"][r, c], 0.0)
        py = r + np.where(ok, rd["oy"][r, c], 0.0)
        pts = np.column_stack([px, py]).astype(np.float64)
        if len(pts) >= 5:
            pts = gaussian_filter1d(pts, 1.0, axis=0, mode="nearest")
        length = float(_arc(pts)[-1]) if len(pts) > 1 else 0.0
        nxs, nys = rd["nx"][r, c], rd["ny"][r, c]
        Gc = rd["G"][r, c]
        side = 0.5 * (_sample(rd["G"], pts + D * np.column_stack([nxs, nys])) +
                      _sample(rd["G"], pts - D * np.column_stack([nxs, nys])))
        inten = np.maximum(Gc - side, 0.0)
        # the same contrast in the laser's own channel: a grey or white line (the liquid surface in
        # room light, a marker card's edge) is bright there but has almost no colour excess
        side_l = 0.5 * (_sample(G_loc, pts + D * np.column_stack([nxs, nys])) +
                        _sample(G_loc, pts - D * np.column_stack([nxs, nys])))
        inten_l = np.maximum(G_loc[r, c] - side_l, 0.0)
        purity = float(np.median(inten) / max(float(np.median(inten_l)), 1e-30))
        width2 = inten / np.maximum(-rd["l1"][r, c], 1e-30) - s_r ** 2
        width = float(np.sqrt(max(np.median(width2), 0.01)))
        snr = float(np.median(rd["R"][r, c]) / rd["noise_r"])
        full = (pts + 0.5) * f - 0.5
        candidates.append(Candidate(full, length * f, float(np.median(inten)), snr, width * f, purity=purity))
        seg_data.append(pts)

    # -- reject distractors ----------------------------------------------------------------------
    keep_full = None if keep is None else (np.asarray(cfg["entry_pixel"], float), entry_dir, keep[2] * f)
    _classify(candidates, seg_data, cfg, f, s_r, L_line, keep_full)
    # leftovers of a removed line (pieces the Hough pass did not reach): collinear with it
    for c in candidates:
        if c.reason or len(c.points) < 3:
            continue
        for ln in line_cands:
            a = (ln[0] + 0.5) * f - 0.5
            d = ln[1] - ln[0]
            d = d / max(np.hypot(*d), 1e-12)
            off = np.abs((c.points - a) @ np.array([-d[1], d[0]]))
            if off.max() <= 2.5 * f and abs(float(_end_dir(c.points, True) @ d)) > math.cos(math.radians(5)):
                c.reason = "straight line (glass edge or liquid surface)"
                break
    live = [i for i, c in enumerate(candidates) if not c.reason]

    chain, links = _link(candidates, live, cfg)
    info: dict[str, Any] = {"colour_ratio": colour_ratio, "work_downscale": f, "ridge_scale_px": s_r * f, "noise_detection": noise_pix,
                            "n_candidates": len(candidates)}
    if not chain or sum(candidates[i].length for i in chain) < float(cfg["min_length_px"]):
        for i in live:
            candidates[i].reason = candidates[i].reason or "too short for a beam"
        err = NoBeamError(f"{source}: no laser beam found (no ridge of the selected colour longer than "
                          f"extract.min_length_px = {cfg['min_length_px']} px).")
        err.centerline = Centerline(*(np.zeros(0) for _ in range(15)), candidates=candidates, masks=masks, info=info)
        raise err
    for i in live:
        if i not in chain:
            candidates[i].reason = "not on the beam path"
    poly, bridge, piece = _chain_polyline(candidates, chain, links)
    poly, bridge, piece = _orient(poly, bridge, piece, cfg, W, H)
    if spot_halo.any():
        poly, bridge, piece = _extend_into_spots(poly, bridge, piece, spot_halo > 0, spot_core > 0,
                                                 reach=3.0 * float(cfg["beam_sigma_px"]) + 3.0 * f + 2.0)
    # the ridge detector stops a smoothing scale or so short of where a beam ends: continue the
    # open ends so that the fits reach the end, which _beam_end then measures
    poly, bridge, piece, ext = _extend_open_ends(poly, bridge, piece, excl_full > 0,
                                                 reach=6.0 * float(cfg["beam_sigma_px"]) + 2.0 * f)

    # -- sub-pixel refinement at full resolution -------------------------------------------------
    usable = (~cv2.dilate(sat_loc.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)) & (excl_fit == 0)
    distractors = [c.points for c in candidates if c.reason and c.reason != "short"
                   and not c.reason.startswith("straight")]
    loc_fit, glow = loc, None
    if spot_halo.any():
        loc_fit, glow = _subtract_spot_glow(loc, spot_halo > 0, spot_core > 0, ~usable, poly,
                                            band=4.0 * float(cfg["beam_sigma_px"]) + 2.0,
                                            reach=2.0 * float(cfg["beam_sigma_px"]))
    cl = _refine(loc_fit, usable, sat_loc, excl_fit > 0, poly, bridge, piece, cfg, distractors, glow=glow, ext=ext)
    cl.candidates = candidates
    cl.masks = masks
    cl.info.update(info)
    if camera is not None:
        _undistort(cl, camera)
    cl.info["seconds"] = time.perf_counter() - t_start
    return cl


#: Accepted colour purity of a beam ridge: its contrast in the detection signal (the laser colour's
#: excess over the other channels) over its contrast in the laser's own channel.  A laser beam is
#: nearly monochromatic: 0.9 for the synthetic beam, 0.84 for the renders, 0.77-0.81 after the
#: photo pipeline's demosaicing and JPEG chroma subsampling (measured here); white or grey lines
#: (the liquid surface in room light, marker cards) are below 0.22.  Above 1 the excess would need
#: the other channels to dip along the line, which no beam does: those ridges are chroma artefacts.
_PURITY_RANGE = (0.35, 2.0)


def _classify(cands: list[Candidate], pts_w: list, cfg: dict, f: int, s_r: float, L_straight: float,
              keep=None) -> None:
    """Set ``reason`` on candidates that are not the beam: short, straight lines, wide, rims, ghosts."""
    # shorter pieces are noise or debris of the skeleton at junctions; gaps are bridged instead
    min_seg = max(8.0, 4.0 * s_r) * f
    tol = float(cfg["straight_line_tolerance_px"])
    r_min = float(cfg["min_curvature_radius_px"])
    sig_beam = float(cfg["beam_sigma_px"])
    for c in cands:
        if c.length < min_seg:
            c.reason = "short"
        elif np.isfinite(c.purity) and not (_PURITY_RANGE[0] <= c.purity <= _PURITY_RANGE[1]):
            c.reason = "not the laser's colour (grey or white line)"
    # straight lines (liquid surface, glass edges): segments that are straight within tol, alone or
    # together with collinear pieces, over at least L_straight
    straight = []
    for i, c in enumerate(cands):
        if c.reason or c.length < 15.0:
            continue
        ctr, d, dev = _line_fit(c.points)
        if dev <= tol and not _is_beam_start(ctr, d, keep):
            straight.append((i, ctr, d))
    used = set()
    for a, (i, ci, di) in enumerate(straight):
        if i in used:
            continue
        group = [i]
        nrm = np.array([-di[1], di[0]])
        for j, cj, dj in straight[a + 1:]:
            if j in used or abs(float(di @ dj)) < math.cos(math.radians(2.0)):
                continue
            if np.max(np.abs((cands[j].points - ci) @ nrm)) <= 2 * tol:
                group.append(j)
        proj = np.concatenate([(cands[g].points - ci) @ di for g in group])
        if proj.max() - proj.min() >= L_straight:
            for g in group:
                cands[g].reason = "straight line (glass edge or liquid surface)"
                used.add(g)
    live = [i for i, c in enumerate(cands) if not c.reason]
    # wide ridges: glow around a bounce or a spot, a blob's rim
    widths = np.array([cands[i].width for i in live])
    lengths = np.array([cands[i].length for i in live])
    if len(live):
        ref = max(sig_beam, float(np.median(np.repeat(widths, np.maximum(1, (lengths / 5).astype(int))))))
    for i in live:
        c = cands[i]
        if c.width > 2.5 * ref + 1.0:
            c.reason = "too wide for the beam (glow or spot)"
        elif c.length >= 4 * r_min / 4 and _median_curvature(c.points, max(4.0, r_min / 4)) > 1.0 / r_min:
            c.reason = "curls tighter than the beam (rim of a spot)"
    # ghosts: a fainter line running parallel to a brighter one nearby
    live = [i for i, c in enumerate(cands) if not c.reason]
    if len(live) > 1:
        from scipy.spatial import cKDTree
        allp = np.vstack([cands[i].points for i in live])
        lab = np.concatenate([[k] * len(cands[i].points) for k, i in enumerate(live)])
        tang = np.vstack([_tangents(cands[i].points) for i in live])
        tree = cKDTree(allp)
        dmax = float(cfg["ghost_max_distance_px"])
        ratio = float(cfg["ghost_max_intensity_ratio"])
        inten = np.array([cands[i].intensity for i in live])
        for k, i in enumerate(live):
            p = cands[i].points
            tp = _tangents(p)
            nbr = tree.query_ball_point(p, dmax)
            hits = 0
            for q, lst in enumerate(nbr):
                for j in lst:
                    kj = lab[j]
                    if kj == k or inten[kj] <= 0 or inten[k] > ratio * inten[kj]:
                        continue
                    if abs(float(tp[q] @ tang[j])) > 0.97 and np.hypot(*(allp[j] - p[q])) > 2.5 * sig_beam:
                        hits += 1
                        break
            if hits >= 0.6 * len(p):
                cands[i].reason = "ghost (faint line parallel to the beam)"


def _tangents(pts: np.ndarray) -> np.ndarray:
    if len(pts) < 2:
        return np.tile([1.0, 0.0], (len(pts), 1))
    d = np.gradient(pts, axis=0)
    n = np.hypot(d[:, 0], d[:, 1])[:, None]
    return d / np.maximum(n, 1e-12)


def _link(cands: list[Candidate], live: list[int], cfg: dict) -> tuple[list[int], list[dict]]:
    """Greedy chaining of segments into the beam: continuations and bounce corners.

    Returns the chain of candidate indices (from one end) and, for each consecutive pair, the
    link (which ends, corner point or None).
    """
    if not live:
        return [], []
    max_gap = float(cfg["max_gap_px"])
    ghost_ratio = float(cfg["ghost_max_intensity_ratio"])
    ends = {}
    for i in live:
        p = cands[i].points
        ends[(i, 0)] = (p[0], _end_dir(p, False))
        ends[(i, 1)] = (p[-1], _end_dir(p, True))

    # a bounce through the bottom glass: the beam refracts into the glass, is totally reflected
    # at its underside and re-enters the liquid displaced along the tank by 2 t tan(theta_glass),
    # t the glass thickness (~2 cm for 5 mm glass at grazing incidence: 40-60 px on the shipped
    # scenes); the two legs are mirror images about the bottom, joined by no visible ridge
    max_jump = 2.5 * max_gap

    def glass_bounce(p, t, q, tq, g):
        u = (q - p) / g
        after = -tq
        b = t + after
        nb = float(np.hypot(*b))
        if nb < 1e-6:
            return None
        b = b / nb
        if (float(t @ u) <= 0.2 or float(after @ u) <= 0.2 or abs(float(u @ b)) < math.cos(math.radians(12))
                or abs(float(t @ b) - float(after @ b)) > 0.08 or float(t @ after) > math.cos(math.radians(10))):
            return None
        return g + 2.0, 0.5 * (p + q)

    def link_cost(e_from, e_to):
        p, t = ends[e_from]
        q, tq = ends[e_to]
        g = float(np.hypot(*(q - p)))
        if g > max_jump:
            return None
        if g > max_gap:
            r = glass_bounce(p, t, q, tq, g)
            return None if r is None else (r[0], r[1], True)
        if g < 2.0:
            return g, None, False
        u = (q - p) / g
        turn = float(t @ (-tq))
        if float(t @ u) > math.cos(math.radians(35)) and turn > math.cos(math.radians(35)):
            return g * (1.0 + 2.0 * (1.0 - turn)), None, False
        # bounce: the two ends' tangent lines meet ahead of both ends
        M = np.column_stack([t, -tq])
        if abs(np.linalg.det(M)) < 0.2:
            return None
        a, b = np.linalg.solve(M, q - p)
        # a piece may reach a few px past the corner (the skeleton runs into the glow at a bounce)
        back = -max(3.0, 0.75 * g)
        if back <= a <= 0.6 * max_gap and back <= b <= 0.6 * max_gap and turn < math.cos(math.radians(30)):
            return 1.5 * (max(a, 0) + max(b, 0)) + 2.0, p + a * t, False
        return glass_bounce(p, t, q, tq, g) and (*glass_bounce(p, t, q, tq, g), True)

    def extend(chain, links, at_front):
        while True:
            cur = chain[0] if at_front else chain[-1]
            # the free end of the current segment
            if len(chain) == 1:
                e_from = (cur, 0) if at_front else (cur, 1)
            else:
                prev_link = links[0] if at_front else links[-1]
                used_end = prev_link["ends"][1] if not at_front else prev_link["ends"][0]
                e_from = (cur, 1 - used_end[1])
            best = None
            for j in live:
                if j in chain:
                    continue
                # the beam is the brightest curve: a Fresnel branch leaving it (a few % at the bottom
                # or a far wall) is never its continuation; half the ghost ratio leaves room for
                # the beam's own attenuation and phase-function changes between pieces
                if cands[j].intensity < 0.5 * ghost_ratio * cands[cur].intensity:
                    continue
                for side in (0, 1):
                    r = link_cost(e_from, (j, side))
                    if r is None:
                        continue
                    # prefer long pieces: a short stray piece near a gap is a dead end more often
                    cost = r[0] - 0.3 * min(cands[j].length, 100.0)
                    if best is None or cost < best[0]:
                        best = (cost, j, side, r[1], r[2])
            if best is None:
                return
            _, j, side, corner, jump = best
            if at_front:
                chain.insert(0, j)
                links.insert(0, {"ends": ((j, side), e_from), "corner": corner, "jump": jump})
            else:
                chain.append(j)
                links.append({"ends": (e_from, (j, side)), "corner": corner, "jump": jump})

    # the beam is the brightest long ridge: a ghost can be as long, never as bright
    start = max(live, key=lambda i: cands[i].length * max(cands[i].intensity, 1e-12))
    chain, links = [start], []
    extend(chain, links, at_front=False)
    extend(chain, links, at_front=True)
    return chain, links


def _chain_polyline(cands, chain, links):
    """Concatenate the chained segments (oriented) and the bridges between them.

    Returns the polyline, its bridged points and a piece number per point: a jump through the
    bottom glass is not bridged (nothing is visible there); the piece number changes instead.
    """
    pieces, bridge, piece = [], [], []
    pid = 0
    for k, i in enumerate(chain):
        p = cands[i].points
        if k == 0:
            # orientation of the first segment: its linked end goes last
            if links:
                e = links[0]["ends"][0]
                if e[1] == 0:
                    p = p[::-1]
        else:
            e_in = links[k - 1]["ends"][1]
            if e_in[1] == 1:
                p = p[::-1]
            prev_end = pieces[-1][-1]
            corner = links[k - 1]["corner"]
            if links[k - 1].get("jump"):
                pid += 1
            else:
                br = [prev_end] + ([corner] if corner is not None else []) + [p[0]]
                br = np.array(br)
                dense = _densify(br, 0.5)[1:-1]
                if len(dense):
                    pieces.append(dense)
                    bridge.append(np.ones(len(dense), bool))
                    piece.append(np.full(len(dense), pid))
        pieces.append(p)
        bridge.append(np.zeros(len(p), bool))
        piece.append(np.full(len(p), pid))
    return np.vstack(pieces), np.concatenate(bridge), np.concatenate(piece)


def _densify(poly: np.ndarray, ds: float) -> np.ndarray:
    s = _arc(poly)
    if s[-1] <= 0:
        return poly[:1]
    t = np.linspace(0, s[-1], max(2, int(math.ceil(s[-1] / ds)) + 1))
    return np.column_stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])])


def _orient(poly, bridge, piece, cfg, W, H):
    """Put the end nearer the entry first."""
    if cfg["entry_pixel"] is not None:
        e = np.asarray(cfg["entry_pixel"], float)
        first_is_entry = np.hypot(*(poly[0] - e)) <= np.hypot(*(poly[-1] - e))
    else:
        side = cfg["entry_side"]
        key = {"left": lambda p: p[0], "right": lambda p: W - p[0], "top": lambda p: p[1],
               "bottom": lambda p: H - p[1]}[side]
        first_is_entry = key(poly[0]) <= key(poly[-1])
    if not first_is_entry:
        poly, bridge, piece = poly[::-1].copy(), bridge[::-1].copy(), piece.max() - piece[::-1]
    return poly, bridge, piece


#: Growth (px) of a white-saturated spot's clipped core for the profile fit: bilinear demosaicing
#: spreads a clipped photosite over its 1-px neighbours and JPEG's 8x8 DCT rings about as far again
#: at a hard edge; pixels farther out are the beam's and the glow's own (the flank fit still drops
#: every pixel clipped in the laser's channel).
_SPOT_BLOOM_PX = 2


def _extend_into_spots(poly: np.ndarray, bridge: np.ndarray, piece: np.ndarray, halo: np.ndarray,
                       core: np.ndarray, reach: float, span: float = 15.0):
    """Continue the chain's open ends straight into the halo of a saturated spot, up to its core.

    Ridge detection keeps out of a spot's halo, so the detected beam stops short of where the
    laser enters through its spot.  An end that reaches the halo within ``reach`` px along its
    outward tangent (over the last ``span`` px) is extended, 0.5 px at a time, while the line
    stays inside the halo and outside the clipped core.  The new points are initial positions only
    (flagged like a bridge): the profile fit decides whether the image holds the beam there.
    """
    H, W = halo.shape

    def walk(p, t):
        out, entered = [], False
        for k in range(1, 10 ** 4):
            q = p + 0.5 * k * t
            ix, iy = int(round(q[0])), int(round(q[1]))
            if not (0 <= ix < W and 0 <= iy < H) or core[iy, ix]:
                break
            if halo[iy, ix]:
                entered = True
            elif entered or 0.5 * k > reach:
                break
            out.append(q)
        return np.array(out) if entered and out else np.zeros((0, 2))

    # the points before the halo (if any) stay: they lie on the extended straight line
    return _walk_ends(poly, bridge, piece, walk, span)[:3]


def _walk_ends(poly: np.ndarray, bridge: np.ndarray, piece: np.ndarray, walk, span: float):
    """Add ``walk(end point, outward tangent)``'s points at both open ends of the chain (flagged
    as bridged, in the end pieces); returns poly, bridge, piece and the two added arrays."""
    first = piece == piece[0]
    last = piece == piece[-1]
    head = walk(poly[0], _end_dir(poly[first], False, span)) if first.sum() >= 2 else np.zeros((0, 2))
    tail = walk(poly[-1], _end_dir(poly[last], True, span)) if last.sum() >= 2 else np.zeros((0, 2))
    poly = np.vstack([head[::-1], poly, tail])
    bridge = np.concatenate([np.ones(len(head), bool), bridge, np.ones(len(tail), bool)])
    piece = np.concatenate([np.full(len(head), piece[0]), piece, np.full(len(tail), piece[-1])])
    return poly, bridge, piece, head, tail


def _extend_open_ends(poly: np.ndarray, bridge: np.ndarray, piece: np.ndarray, blocked: np.ndarray,
                      reach: float, span: float = 15.0):
    """Continue both open ends of the chain straight along their outward tangents by ``reach`` px.

    The walk (0.5 px steps) stops at the image border and in ``blocked`` pixels (masks, a
    saturated spot's halo: an end already run into a spot is not extended again).  The new points
    are initial positions only (flagged like a bridge); :func:`_beam_end` measures where the
    beam really ends and the points beyond are dropped.

    Returns the new polyline, bridge and piece arrays and the lengths (px) added at the head and
    at the tail.
    """
    H, W = blocked.shape

    def walk(p, t):
        out = []
        for k in range(1, int(2.0 * reach) + 1):
            q = p + 0.5 * k * t
            ix, iy = int(round(q[0])), int(round(q[1]))
            if not (0 <= ix < W and 0 <= iy < H) or blocked[iy, ix]:
                break
            out.append(q)
        return np.array(out).reshape(-1, 2)

    poly, bridge, piece, head, tail = _walk_ends(poly, bridge, piece, walk, span)
    return poly, bridge, piece, (0.5 * len(head), 0.5 * len(tail))


def _beam_end(loc: np.ndarray, usable: np.ndarray, xy: np.ndarray, ok: np.ndarray, sat_half: np.ndarray,
              sigma: float, reach: float, ref_px: float = 12.0) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Where the beam ends, along the outward tangent of its last measured centres.

    A Gaussian beam that stops at ``u_e`` (the line integral of a 2-D Gaussian along a path that
    ends there) has, at every distance ``d`` from its axis, the along-beam profile
    ``R(d) erfc((u - u_e) / (sigma sqrt 2)) / 2``: half its level at the end, whatever its width.
    ``R(d)`` is measured on the beam's usable (unclipped) pixels ``3 sigma`` to ``ref_px`` before
    the end of the interior centres ``xy[ok]`` (given in order towards the end), the background as
    the median of the pixels beyond the profile, and ``u_e`` is the least-squares step position
    over the pixels from there on (a grid of 0.05 px; the bright pixels weigh most).  The
    saturated core is left out like in the flank fits: the flanks end where the beam ends.

    Returns the frame (origin, outward unit tangent) and ``u_e``, or None when there is too
    little to measure (``u_e`` at the search's far bound means the beam runs on: no end seen).
    """
    from scipy.special import erfc
    j = np.nonzero(ok)[0]
    if len(j) < 6:
        return None
    c = xy[j]
    ds = np.hypot(*(c - c[-1]).T)
    c = c[ds <= ref_px]
    if len(c) < 6:
        return None
    t = c[-1] - c[0]
    if np.hypot(*t) < 0.5 * ref_px:
        return None
    t = t / np.hypot(*t)
    n = np.array([-t[1], t[0]])
    p0 = c[-1]
    # the interior centres' offsets from the tangent line (curvature, noise) are < 0.3 px here
    h = float(np.median(sat_half[j[-len(c):]]))
    dmax = h + 3.0 * sigma
    bg_out = dmax + 3.0 * sigma
    H, W = loc.shape
    R = ref_px + reach + bg_out + 2.0
    x0, x1 = max(0, int(p0[0] - R)), min(W - 1, int(p0[0] + R) + 1)
    y0, y1 = max(0, int(p0[1] - R)), min(H - 1, int(p0[1] + R) + 1)
    yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    rel = np.stack([xx - p0[0], yy - p0[1]], -1)
    u, d = rel @ t, np.abs(rel @ n)
    v = loc[y0:y1 + 1, x0:x1 + 1].astype(float)
    good = usable[y0:y1 + 1, x0:x1 + 1] & (u >= -ref_px) & (u <= reach + 2.0 * sigma)
    bgm = good & (d >= dmax + sigma) & (d <= bg_out)
    if bgm.sum() < 10:
        return None
    v = v - float(np.median(v[bgm]))
    prof = good & (d <= dmax)
    b = (2.0 * d).astype(int)
    ref = prof & (u <= -3.0 * sigma)
    nb = int(2.0 * dmax) + 2
    cnt = np.bincount(b[ref], minlength=nb)[:nb]
    Rb = np.bincount(b[ref], v[ref], minlength=nb)[:nb] / np.maximum(cnt, 1)
    keep_b = (cnt >= 3) & (Rb > 0.2 * max(float(Rb.max()), 1e-30))
    m = prof & (u > -3.0 * sigma) & keep_b[np.minimum(b, nb - 1)]
    if m.sum() < 10:
        return None
    um, vm, rm = u[m], v[m], Rb[b[m]]
    grid = np.arange(-3.0 * sigma, reach + 2.0 * sigma + 1e-9, 0.05)
    step = 0.5 * erfc((um[None, :] - grid[:, None]) / (sigma * math.sqrt(2.0)))
    cost = np.sum((vm[None, :] - rm[None, :] * step) ** 2, axis=1)
    return p0, t, float(grid[int(np.argmin(cost))])


def _subtract_spot_glow(loc: np.ndarray, halo: np.ndarray, core: np.ndarray, unusable: np.ndarray,
                        poly: np.ndarray, band: float, reach: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The laser channel with the radial glow of each saturated spot the beam runs into removed.

    A spot's glow (light scattered where the laser crosses the wall) is a broad blob under the
    first few beam widths of the beam; the profile model's linear background cannot absorb its
    curvature, so a fit there is widened and pulled.  Its radial profile about the clipped core's
    centroid is measured as the median of the usable pixels farther than ``band`` px from the
    beam's polyline (behind the entry and beside the beam), in 1-px rings, relative to the
    outermost ring (the local background), and subtracted within the disc it was measured on.
    Spots the beam does not reach are left alone.

    Returns the corrected channel and the mask (or None) of the pixels within ``reach`` px of
    where the subtracted glow exceeds 5 % of its peak: fits centred there depend on it.
    """
    from scipy.spatial import cKDTree
    H, W = loc.shape
    out = None
    n, lab, st, _ = cv2.connectedComponentsWithStats(halo.astype(np.uint8), connectivity=8)
    tree = cKDTree(poly)
    for i in range(1, n):
        x0, y0, bw, bh, _ = st[i]
        comp = lab[y0:y0 + bh, x0:x0 + bw] == i
        cy, cx = np.nonzero(comp & core[y0:y0 + bh, x0:x0 + bw])
        if len(cx) == 0:
            continue
        c = np.array([cx.mean() + x0, cy.mean() + y0])
        # the beam must pass through this halo
        if tree.query(c)[0] > 0.5 * math.hypot(bw, bh) + 1.0:
            continue
        R = 0.5 * math.hypot(bw, bh) + band
        xa, xb = max(0, int(c[0] - R - 2)), min(W - 1, int(c[0] + R + 2) + 1)
        ya, yb = max(0, int(c[1] - R - 2)), min(H - 1, int(c[1] + R + 2) + 1)
        yy, xx = np.mgrid[ya:yb + 1, xa:xb + 1]
        dbeam = tree.query(np.column_stack([xx.ravel(), yy.ravel()]))[0].reshape(xx.shape)
        sub = loc[ya:yb + 1, xa:xb + 1]
        off0 = (dbeam > band) & ~unusable[ya:yb + 1, xa:xb + 1]
        # the glow's centre: the clipped core's centroid is only good to a pixel or so (its edge is
        # noise and JPEG), and an off-centre profile would be subtracted lopsided across the
        # beam; the centre that makes the off-beam pixels most nearly radially symmetric (least
        # scatter about their 0.5-px ring means) is taken instead
        xo, yo, vo = xx[off0].astype(float), yy[off0].astype(float), sub[off0].astype(float)
        nr = int(2 * R) + 2

        def ring_scatter(cc):
            rr = np.hypot(xo - cc[0], yo - cc[1])
            keep = rr <= R
            b = (2.0 * rr[keep]).astype(int)
            cnt = np.bincount(b, minlength=nr)
            mean = np.bincount(b, vo[keep], minlength=nr) / np.maximum(cnt, 1)
            return float(np.sum((vo[keep] - mean[b]) ** 2)) / max(int(keep.sum()), 1)

        best = (ring_scatter(c), c)
        for h in (0.5, 0.25, 0.125):
            c0 = best[1]
            for dx in (-2 * h, -h, 0.0, h, 2 * h):
                for dy in (-2 * h, -h, 0.0, h, 2 * h):
                    cc = c0 + np.array([dx, dy])
                    v = ring_scatter(cc)
                    if v < best[0]:
                        best = (v, cc)
        c = best[1]
        r = np.hypot(xx - c[0], yy - c[1])
        off = off0 & (r <= R)
        nb = int(math.ceil(R))
        rb = np.minimum(r.astype(int), nb)
        prof = np.full(nb + 1, np.nan)
        for k in range(nb + 1):
            v = sub[off & (rb == k)]
            if len(v) >= 5:
                prof[k] = np.median(v)
        good = np.isfinite(prof)
        if good.sum() < 3:
            continue
        kk = np.nonzero(good)[0]
        bg = prof[kk[-1]]
        # rings with too few off-beam pixels take the profile of their neighbours; inside the
        # innermost measured ring the glow is held (those pixels are clipped anyway)
        g = np.interp(r, kk + 0.5, prof[kk] - bg, left=prof[kk[0]] - bg, right=0.0)
        g[r > R] = 0.0
        if out is None:
            out = loc.copy()
            gmask = np.zeros((H, W), np.uint8)
        out[ya:yb + 1, xa:xb + 1] -= g.astype(out.dtype)
        gmask[ya:yb + 1, xa:xb + 1] |= (g > 0.05 * max(float(g.max()), 1e-30)).astype(np.uint8)
    if out is None:
        return loc, None
    k = 2 * int(math.ceil(reach)) + 1
    return out, cv2.dilate(gmask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0


def _runs(mask: np.ndarray, piece: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` of the maximal runs of True in ``mask`` that stay within one piece."""
    out = []
    n, k = len(mask), 0
    while k < n:
        if not mask[k]:
            k += 1
            continue
        a = k
        while k < n and mask[k] and piece[k] == piece[a]:
            k += 1
        out.append((a, k))
    return out


def _glow_error(xy: np.ndarray, se: np.ndarray, fl: np.ndarray, nrm: np.ndarray, piece: np.ndarray,
                glow_pt: np.ndarray, step: float, half_px: float = 30.0) -> np.ndarray:
    """Standard errors of the centres measured under a subtracted spot glow, with its error added.

    What is left of the glow after the radial profile's subtraction (its asymmetry, the profile's
    own noise) shifts those centres together, which neither the noise model nor the scatter
    floor sees.  The centres of each run of such points are compared with a weighted quadratic
    through the valid centres of the same piece within ``half_px`` px beyond the run on either
    side (outside the glow); the common error ``f`` added in quadrature to the run's standard
    errors is the smallest that makes the RMS of the normalised differences (prediction variance
    included) 1.  The RMS, not a robust spread: a shared shift is what is to be caught.
    """
    ok = ((fl & FLAG_INVALID) == 0) & np.isfinite(se)
    se = se.copy()
    s = np.arange(len(xy)) * float(step)
    for a, k in _runs(glow_pt, piece):
        run = np.arange(a, k)
        run = run[ok[run]]
        if len(run) == 0:
            continue
        same = (piece == piece[a]) & ok & ~glow_pt
        near = same & (((s >= s[k - 1]) & (s <= s[k - 1] + half_px)) | ((s <= s[a]) & (s >= s[a] - half_px)))
        j = np.nonzero(near)[0]
        if len(j) < 8:
            se[run] = np.nan  # nothing to check them against: not a measurement to trust
            continue
        # frame at the clean end nearest the run: u along the tangent, v along the normal
        k0 = j[np.argmin(np.minimum(np.abs(s[j] - s[a]), np.abs(s[j] - s[k - 1])))]
        t = np.array([nrm[k0, 1], -nrm[k0, 0]])
        rel = xy - xy[k0]
        u, v = rel @ t / half_px, rel @ nrm[k0]
        w = 1.0 / se[j] ** 2
        V = np.column_stack([np.ones(len(j)), u[j], u[j] ** 2])
        try:
            C = np.linalg.inv(V.T @ (V * w[:, None]))
        except np.linalg.LinAlgError:
            se[run] = np.nan
            continue
        coef = C @ (V.T @ (w * v[j]))
        Vr = np.column_stack([np.ones(len(run)), u[run], u[run] ** 2])
        r = v[run] - Vr @ coef
        vp = np.einsum("ij,jk,ik->i", Vr, C, Vr)
        base = se[run] ** 2 + vp

        def rms(f):
            return float(np.sqrt(np.mean(r * r / (base + f * f))))

        f = 0.0
        if rms(0.0) > 1.0:
            lo, hi = 0.0, float(np.max(np.abs(r)))
            for _ in range(50):  # rms decreases monotonically with f
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if rms(mid) > 1.0 else (lo, mid)
            f = hi
        se[run] = np.sqrt(se[run] ** 2 + f * f)
    return se


def _resample_chain(poly, bridge, piece, step):
    """Resample each piece at ``step`` px of arc length (a glass jump is not resampled)."""
    out, brs, ids = [], [], []
    for k in np.unique(piece):
        m = piece == k
        pp = poly[m]
        s = _arc(pp)
        t = np.arange(0.0, s[-1] + 1e-9, step)
        out.append(np.column_stack([np.interp(t, s, pp[:, 0]), np.interp(t, s, pp[:, 1])]))
        brs.append(np.interp(t, s, bridge[m].astype(float)) > 0.5)
        ids.append(np.full(len(t), k))
    return np.vstack(out), np.concatenate(brs), np.concatenate(ids)


def _smooth_pieces(pts: np.ndarray, piece: np.ndarray, sigma: float) -> np.ndarray:
    out = pts.copy()
    for k in np.unique(piece):
        m = piece == k
        out[m] = gaussian_filter1d(pts[m], sigma, axis=0, mode="nearest")
    return out


def _normals_pieces(pts: np.ndarray, piece: np.ndarray, span: int) -> np.ndarray:
    out = np.empty_like(pts)
    for k in np.unique(piece):
        m = piece == k
        out[m] = _normals(pts[m], span)
    return out


def _normals(pts: np.ndarray, span: int) -> np.ndarray:
    n = len(pts)
    idx = np.arange(n)
    a = pts[np.clip(idx + span, 0, n - 1)] - pts[np.clip(idx - span, 0, n - 1)]
    a /= np.maximum(np.hypot(a[:, 0], a[:, 1]), 1e-12)[:, None]
    return np.column_stack([-a[:, 1], a[:, 0]])


def _refine(loc, usable, sat_loc, excluded, poly, bridge, piece, cfg, distractors=(), glow=None,
            ext=(0.0, 0.0)) -> Centerline:
    from scipy.spatial import cKDTree
    dtree = None
    if distractors:
        dpts = np.vstack(distractors)
        dnrm = np.vstack([_normals(p, 3) if len(p) > 1 else np.array([[0.0, 1.0]]) for p in distractors])
        # pieces of the beam itself that were not chained (debris at junctions) are not distractors
        dist_to_beam, _ = cKDTree(poly).query(dpts)
        keep = dist_to_beam > 2.0 * float(cfg["beam_sigma_px"]) + 1.5
        if keep.any():
            dpts, dnrm = dpts[keep], dnrm[keep]
            dtree = cKDTree(dpts)
    step = float(cfg["step_px"])
    sig0 = float(cfg["beam_sigma_px"])
    half_len = 0.5 * float(cfg["window_length_px"])
    hw_sig = float(cfg["profile_halfwidth_sigma"])
    pts, br, piece = _resample_chain(poly, bridge, piece, step)
    # light smoothing of the detected polyline (not across sharp bounce corners: span is short)
    pts = _smooth_pieces(pts, piece, max(1.0, 2.0 / step))
    H, W = loc.shape
    loc64 = np.ascontiguousarray(loc, dtype=np.float64)
    usable_c = np.ascontiguousarray(usable)
    sigma_est = np.full(len(pts), sig0)
    flags = np.zeros(len(pts), np.int64)
    flags[br] |= FLAG_BRIDGE
    result = None
    for it in range(2):
        span = max(1, int(round(3.0 / step)))
        nrm = _normals_pieces(pts, piece, span)
        # saturated half-width along the normal, for the flank window
        sat_half = _saturated_halfwidth(sat_loc, pts, nrm, 6.0 * sig0 + 10)
        half_w = hw_sig * sigma_est + sat_half
        # the other branch: nearest point of the curve farther than a window along the arc
        tree = cKDTree(pts)
        s = np.arange(len(pts)) * step
        has_o = np.zeros(len(pts), np.bool_)
        o = np.zeros((len(pts), 2))
        on = np.zeros((len(pts), 2))
        sep = np.full(len(pts), np.inf)
        sep_d = np.full(len(pts), np.inf)
        rad = float(np.max(half_w)) + 3.0 * sig0
        for k, lst in enumerate(tree.query_ball_point(pts, rad)):
            if len(lst) == 0:
                continue
            jj = np.asarray(lst)
            dd = np.hypot(pts[jj, 0] - pts[k, 0], pts[jj, 1] - pts[k, 1])
            # another branch: the curve between the two points has folded back on itself
            other = np.abs(s[jj] - s[k]) > 1.3 * dd + 2.0
            if not other.any():
                continue
            bj = jj[other][np.argmin(dd[other])]
            # the nearest point of the other branch (not its tangent line, which runs on past a bounce)
            sep[k] = float(dd[other].min())
            if sep[k] < half_w[k] + 3.0 * sig0:
                has_o[k] = True
                o[k] = pts[bj]
                on[k] = nrm[bj]
        if dtree is not None:
            # a rejected ridge (ghost, stray line) inside the window: split the pixels between them
            dd, jj = dtree.query(pts, distance_upper_bound=float(np.max(half_w)) + 3.0 * sig0)
            for k in np.nonzero(np.isfinite(dd))[0]:
                j = jj[k]
                d_line = float(dd[k])
                if d_line < half_w[k] + 3.0 * sig0 and d_line < sep[k]:
                    has_o[k] = True
                    o[k] = dpts[j]
                    # the pixels are split at the distractor's tangent line through its nearest
                    # point; for a smooth ridge the direction to that point is its normal, but
                    # at a corner or an end of the ridge (a ghost's bounce tip) the tangent line
                    # runs on past it and cuts off this beam's own pixels: there the line across
                    # the direction to the nearest point is the boundary between the two
                    u = (pts[k] - dpts[j]) / max(d_line, 1e-9)
                    on[k] = dnrm[j] if abs(float(u @ dnrm[j])) >= math.cos(math.radians(30.0)) else u
                    sep_d[k] = d_line
        max_pix = int((2 * half_len + 3) * (2 * float(np.max(half_w)) + 3) * 2.2) + 16
        args = (loc64, usable_c, np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
                np.ascontiguousarray(nrm[:, 0]), np.ascontiguousarray(nrm[:, 1]), has_o,
                np.ascontiguousarray(o[:, 0]), np.ascontiguousarray(o[:, 1]),
                np.ascontiguousarray(on[:, 0]), np.ascontiguousarray(on[:, 1]), half_len,
                np.ascontiguousarray(half_w))
        params, stats, acf, acfn, vm, vr = fit_profiles(*args, np.ascontiguousarray(sigma_est), max_pix, 60)
        fl = flags.copy()
        fail = stats[:, 0] != 0
        fl[fail] |= FLAG_FIT_FAILED
        A, mu0, sg = params[:, 0], params[:, 1], params[:, 3]
        good = ~fail
        med_sig = float(np.median(sg[good])) if good.any() else sig0
        bad = good & ((np.abs(mu0) > np.maximum(1.5, 0.75 * med_sig)) | (sg < 0.4 * med_sig) | (sg > 2.5 * med_sig)
                      | (A < 5.0 * np.sqrt(np.maximum(stats[:, 1] / np.maximum(stats[:, 2] - 6, 1), 0))))
        fl[bad] |= FLAG_OUTLIER
        fl[has_o] |= FLAG_NEAR_BRANCH
        fl[np.minimum(sep, sep_d) < 2.5 * med_sig] |= FLAG_OVERLAP
        fl[sat_half > 0] |= FLAG_SATURATED
        ix = np.clip(np.round(pts[:, 0]).astype(int), 0, W - 1)
        iy = np.clip(np.round(pts[:, 1]).astype(int), 0, H - 1)
        fl[excluded[iy, ix]] |= FLAG_MASKED
        ok = (fl & FLAG_INVALID) == 0
        new = pts + mu0[:, None] * nrm
        # a failed or implausible fit is no position: keep the point where the ridge put it
        new[~ok] = pts[~ok]
        result = (pts.copy(), nrm, params, stats, acf, acfn, vm, vr, fl, args, max_pix, new, ok, sat_half)
        if it == 0:
            # second pass: re-centre on the measured points, re-estimate tangents and widths
            upd = pts.copy()
            upd[ok] = new[ok]
            pts = _smooth_pieces(upd, piece, max(1.0, 1.5 / step))
            if ok.any():
                sigma_est = np.where(ok, np.clip(sg, 0.5 * sig0, 3 * sig0), float(np.median(sg[ok])))
                sigma_est = np.clip(gaussian_filter1d(sigma_est, 5.0, mode="nearest"), 0.5, None)
    pts0, nrm, params, stats, acf, acfn, vm, vr, fl, args, max_pix, new, ok, sat_half = result
    # -- the beam's ends: the open ends were extended past the detected ridge; measure where the
    # beam ends and drop the points beyond it.  No slack: on the photo-like images the measured end
    # lies 0.4-0.7 px beyond the true one (JPEG blurs the step in sRGB, which moves the linear
    # half level outward), so the last point kept is within 0.7 px of the end.  An end that cannot
    # be measured keeps only the detected ridge.
    beyond = np.zeros(len(pts0), bool)
    s_p = np.concatenate([_arc(pts0[piece == k]) for k in np.unique(piece)])  # arc within each piece
    for at_end, length in ((False, ext[0]), (True, ext[1])):
        if length <= 0:
            continue
        pc = piece == (piece[-1] if at_end else piece[0])
        idx = np.nonzero(pc)[0]
        sp = s_p[idx]
        e = (sp > sp[-1] - length + 1e-9) if at_end else (sp < length - 1e-9)
        order = idx if at_end else idx[::-1]
        e_ord = e if at_end else e[::-1]
        interior = order[~e_ord]
        med_sig = float(np.median(params[ok, 3])) if ok.any() else sig0
        be = None if len(interior) < 6 else _beam_end(loc64, usable_c, new[interior], ok[interior],
                                                      sat_half[interior], med_sig, reach=length)
        if be is None:
            beyond[order[e_ord]] = True
            continue
        p0, t, u_e = be
        ue = (new[order[e_ord]] - p0) @ t
        beyond[order[e_ord][ue > u_e]] = True
    fl[beyond] |= FLAG_OUTLIER
    ok = ok & ~beyond
    # -- noise model from the pooled residuals of the valid fits ---------------------------------
    rho, vcoef, local = _noise_model(acf, acfn, vm, vr, ok)
    glow_pt = np.zeros(len(pts0), bool)
    if glow is not None:
        glow_pt = glow[np.clip(np.round(pts0[:, 1]).astype(int), 0, H - 1), np.clip(np.round(pts0[:, 0]).astype(int), 0, W - 1)]
        # under a subtracted glow the profile model is only as good as the glow's radial symmetry:
        # a window's own excess of residuals over the noise model scales its variance (a Birge
        # ratio, never below the smoothed local scale)
        mm = vcoef[0] * vm[:, 0] + vcoef[1] * vm[:, 1] + vcoef[2] * vm[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            own = np.where(mm > 0, vr[:, 0] / mm, np.nan)
        local = np.where(glow_pt & np.isfinite(own), np.maximum(local, own), local)
    var = sandwich_variance(*args, params, stats, rho, vcoef, local, max_pix)
    # a non-finite or negative sandwich variance is a failed fit (flagged below), not a warning
    sigma_perp = np.sqrt(np.where(np.isfinite(var) & (var >= 0), var, np.nan))
    floor = _scatter_floor(new, sigma_perp, (fl & FLAG_INVALID) == 0, nrm, piece, step)
    sigma_perp = np.sqrt(sigma_perp ** 2 + floor ** 2)
    fl[~np.isfinite(sigma_perp) & ((fl & FLAG_INVALID) == 0)] |= FLAG_FIT_FAILED
    if glow_pt.any():
        sigma_perp = _glow_error(new, sigma_perp, fl, nrm, piece, glow_pt, step)
    # a fit ten times less precise than its neighbours' did not find this point's profile (a crossing
    # ghost, the edge of a glow): an outlier, left to the gap filling below
    okv = (fl & FLAG_INVALID) == 0
    if okv.sum() > 20:
        ref = np.pad(np.where(okv, sigma_perp, np.nan), 25, constant_values=np.nan)
        with np.errstate(all="ignore"), __import__("warnings").catch_warnings():
            __import__("warnings").simplefilter("ignore", RuntimeWarning)  # all-NaN windows: no reference
            loc_med = np.nanmedian(np.lib.stride_tricks.sliding_window_view(ref, 51), axis=1)
        fl[okv & (sigma_perp > 10.0 * np.nan_to_num(loc_med, nan=np.inf))] |= FLAG_OUTLIER
    keep = ~beyond
    new, sigma_perp, nrm, params, fl, piece = (a[keep] for a in (new, sigma_perp, nrm, params, fl, piece))
    new, sigma_perp, nrm, params, fl, n_pred = _fill_gaps(
        new, sigma_perp, nrm, params, fl, piece, step, max_gap=float(cfg["max_gap_px"]),
        fit_len=max(30.0, 15.0 * sig0), corr_pts=max(1.0, 2.0 * half_len / step), sig_beam=sig0)
    # never report a point outside the image (a centre fitted past the border of a cut-off beam)
    inside = (new[:, 0] >= -0.5) & (new[:, 0] <= W - 0.5) & (new[:, 1] >= -0.5) & (new[:, 1] <= H - 0.5)
    new, sigma_perp, nrm, params, fl = new[inside], sigma_perp[inside], nrm[inside], params[inside], fl[inside]
    measured = ((fl & FLAG_INVALID) == 0) & ((fl & FLAG_PREDICTED) == 0)
    x, y = new[:, 0], new[:, 1]
    xy = np.column_stack([x, y])
    sarc = _arc(xy)
    cl = Centerline(s=sarc, x=x, y=y, x_undist=x.copy(), y_undist=y.copy(), sigma_perp=sigma_perp,
                    sigma_x=sigma_perp * np.abs(nrm[:, 0]), sigma_y=sigma_perp * np.abs(nrm[:, 1]),
                    sigma_x_undist=sigma_perp * np.abs(nrm[:, 0]), sigma_y_undist=sigma_perp * np.abs(nrm[:, 1]),
                    nx=nrm[:, 0], ny=nrm[:, 1], width=params[:, 3], intensity=params[:, 0], flags=fl)
    cl.info.update({"unmodelled_error_floor_px": float(floor), "n_predicted": int(n_pred), "noise_autocorrelation": rho.tolist(), "noise_variance_model": list(map(float, vcoef)),
                    "n_points": int(len(x)), "n_valid": int(((fl & FLAG_INVALID) == 0).sum()),
                    "median_width_px": float(np.median(params[measured, 3])) if measured.any() else float("nan")})
    return cl


def _scatter_floor(xy: np.ndarray, se: np.ndarray, ok: np.ndarray, nrm: np.ndarray, piece: np.ndarray,
                   step: float, half_px: float = 30.0, gap_px: float = 4.0) -> float:
    """Error the noise model does not explain (demosaicing, JPEG, profile shape), from the data.

    Each valid centre is compared with the prediction of a weighted local quadratic through the
    valid centres of the same piece within ``half_px`` on both sides, leaving out those within
    ``gap_px`` (their windows share pixels and JPEG blocks with it, so their errors are
    correlated with its own).  Under the error model the residual has variance
    ``se_k^2 + f^2 + var(prediction)``; the floor ``f`` is the smallest value that makes the
    robust (median-absolute) standard deviation of the normalised residuals 1, so a few failed
    fits neither hide nor fake it.  A beam whose errors are all explained gets ``f = 0``.  Errors
    that vary slowly along the curve (over more than ``half_px``) are not seen this way.
    """
    idx = np.nonzero(ok & np.all(np.isfinite(xy), axis=1) & np.isfinite(se))[0]
    if len(idx) < 40:
        return 0.0
    s = np.arange(len(xy)) * float(step)  # points are resampled at ``step`` within a piece
    hw = max(8, int(round(half_px / step)))
    gap = max(1, int(round(gap_px / step)))
    se_ok = se[idx]
    # weights 1/se^2, capped so that no point dominates its neighbours (the floor is common to all)
    w_ok = 1.0 / np.maximum(se_ok, np.median(se_ok)) ** 2
    rr, vp, q, sek = [], [], [], []
    for c in range(0, len(idx), 2):
        k = idx[c]
        lo, hi = max(0, c - hw), min(len(idx), c + hw + 1)
        j = idx[lo:hi]
        ds = np.abs(s[j] - s[k])
        sel = (piece[j] == piece[k]) & (ds >= gap * step - 1e-9) & (ds <= hw * step + 1e-9)
        j = j[sel]
        if np.sum(j < k) < 6 or np.sum(j > k) < 6:
            continue  # interpolate, never extrapolate
        t = np.array([nrm[k, 1], -nrm[k, 0]])
        rel = xy[j] - xy[k]
        u = rel @ t / (hw * step)
        V = np.column_stack([np.ones_like(u), u, u * u])
        wj = w_ok[lo:hi][sel]
        try:
            Minv = np.linalg.inv(V.T @ (V * wj[:, None]))
        except np.linalg.LinAlgError:
            continue
        a = Minv @ (V.T @ (wj * (rel @ nrm[k])))
        B = Minv @ V.T  # prediction = B[0] @ (w v); its variance for independent errors of variance e_j^2:
        g = B[0] * wj  # sum_j g_j^2 e_j^2 with e_j^2 = se_j^2 + f^2
        rr.append(-a[0])  # the centre is the frame's origin
        vp.append(float(np.sum(g * g * se[j] ** 2)))
        q.append(float(np.sum(g * g)))
        sek.append(se[k])
    if len(rr) < 20:
        return 0.0
    rr, vp, q, sek = (np.asarray(x) for x in (rr, vp, q, sek))

    def robust_sd(f):
        z = rr / np.sqrt(sek ** 2 + vp + f * f * (1.0 + q))
        return 1.4826 * float(np.median(np.abs(z)))

    if robust_sd(0.0) <= 1.0:
        return 0.0
    lo_f, hi_f = 0.0, max(float(np.max(np.abs(rr))), 1e-6)
    for _ in range(50):  # robust_sd decreases monotonically with f
        mid = 0.5 * (lo_f + hi_f)
        lo_f, hi_f = (mid, hi_f) if robust_sd(mid) > 1.0 else (lo_f, mid)
    return float(hi_f)


class _SideFit:
    """Weighted quadratic v(u) = a0 + a1 u + a2 u^2 through one side's centres, in the frame of its
    end point (origin ``p``, ``t`` along the beam into the gap, ``n`` across)."""

    def __init__(self, pts: np.ndarray, se: np.ndarray, p: np.ndarray, t: np.ndarray, scale: float,
                 corr_pts: float):
        self.p, self.t = p, t
        self.n = np.array([-t[1], t[0]])
        rel = pts - p
        self.u_pts, self.v_pts = rel @ t, rel @ self.n
        self.scale = scale
        self.se = se
        self.corr_pts = corr_pts
        self.use = np.ones(len(pts), bool)
        self.refit()

    def basis(self, u):
        x = np.atleast_1d(np.asarray(u, float)) / self.scale
        return np.column_stack([np.ones_like(x), x, x * x])

    def refit(self) -> None:
        V = self.basis(self.u_pts[self.use])
        w = 1.0 / self.se[self.use] ** 2
        M = V.T @ (V * w[:, None])
        Minv = np.linalg.inv(M)
        self.a = Minv @ (V.T @ (w * self.v_pts[self.use]))
        r = self.v_pts[self.use] - V @ self.a
        dof = max(int(self.use.sum()) - 3, 1)
        # neighbouring centres share pixels (windows overlap over ``corr_pts`` points), so the
        # points carry about 1/corr_pts of the information their count suggests; and the scatter
        # may exceed the error model: never claim a prediction better than the data support
        self.cov = Minv * self.corr_pts * max(1.0, float(np.sum(w * r * r)) / dof)

    def point(self, u):
        u = np.atleast_1d(np.asarray(u, float))
        v = self.basis(u) @ self.a
        return self.p + u[:, None] * self.t + v[:, None] * self.n

    def tangent(self, u: float) -> np.ndarray:
        dv = (self.a[1] + 2.0 * self.a[2] * u / self.scale) / self.scale
        d = self.t + dv * self.n
        return d / np.hypot(*d)

    def sd(self, u):
        B = self.basis(u)
        return np.sqrt(np.einsum("ij,jk,ik->i", B, self.cov, B))

    def z(self) -> np.ndarray:
        """Normalised residuals of all the side's points (used or not)."""
        V = self.basis(self.u_pts)
        r = self.v_pts - V @ self.a
        return r / np.sqrt(self.se ** 2 + np.einsum("ij,jk,ik->i", V, self.cov, V))


def _side_fit(xy, se, ok, idx_side, toward_gap: bool, fit_len: float, corr_pts: float, max_trim: int,
              max_hole: int = 2):
    """Fit one side of a gap; drop the ragged edge (points next to the gap inconsistent with the
    rest, |z| > 3).  ``idx_side`` are the side's point indices ordered away from the gap.
    Returns (fit, number of edge points dropped) or (None, 0)."""
    # the side's stretch: valid points within fit_len of the edge, up to the next gap (an invalid run
    # of more than max_hole points: past it may lie the curve beyond the next bounce)
    okk = ok[idx_side]
    bad_run, stop = 0, len(idx_side)
    for m in range(len(idx_side)):
        bad_run = 0 if okk[m] else bad_run + 1
        if bad_run > max_hole:
            stop = m
            break
    sel = idx_side[:stop][okk[:stop]]
    if len(sel) < 8:
        return None, 0
    d_from_edge = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy[sel], axis=0).T))])
    sel = sel[d_from_edge <= fit_len]
    if len(sel) < 8:
        return None, 0
    pts = xy[sel]
    chord = pts[0] - pts[-1]  # from the far end toward the gap
    L = float(np.hypot(*chord))
    if L < 0.25 * fit_len:
        return None, 0
    t = chord / L
    try:
        f = _SideFit(pts, se[sel], pts[0], t, L, corr_pts)
        dropped = 0
        for _ in range(3):
            z = f.z()
            bad = np.abs(z) > 4.0  # outliers anywhere on the side are left out of its fit
            # the ragged edge: consecutive points from the gap outward that disagree (|z| > 3)
            k = 0
            while k < min(max_trim, len(z) - 8) and abs(z[k]) > 3.0:
                k += 1
            use = ~bad
            use[:k] = False
            if use.sum() < 8:
                return None, 0
            changed = (k != dropped) or np.any(use != f.use)
            dropped = k
            f.use = use
            f.refit()
            if not changed:
                break
    except np.linalg.LinAlgError:
        return None, 0
    return f, dropped


def _fill_gaps(xy, se, nrm, params, fl, piece, step, max_gap, fit_len, corr_pts, sig_beam):
    """Continue the curve through short gaps (saturated bounce tips, overlapping branches, failed
    fits) with a prediction from the measured curve on both sides.

    Each side's last ``fit_len`` px of valid centres is fitted by a weighted quadratic (ragged
    edge points inconsistent with it by more than 3 sigma are replaced too).  Where the two
    sides continue each other (tangents within 25 degrees) one cubic through both interpolates
    the gap; where they meet at a corner (a bounce) each side is extended to the two curves'
    intersection, which must lie ahead of both ends.  Gaps longer than ``max_gap`` px, gaps with
    masked points (a marker hides the beam) and the open ends of the curve are left as they are.
    The predicted points carry ``FLAG_PREDICTED``, the prediction's standard error (the side fit's
    covariance, inflated for the correlation of neighbouring centres and any excess scatter) and
    no width or intensity.

    Returns the new arrays and the number of predicted points.
    """
    ok = ((fl & FLAG_INVALID) == 0) & np.isfinite(se)
    n = len(xy)
    max_trim = int(round(4.0 * sig_beam / step)) + 2
    # a few valid points between two invalid runs (a lucky fit in a saturated tip) are no side to
    # fit: the runs are one gap
    island = max(3, int(round(2.0 * sig_beam / step)))
    for a, k in _runs(ok, piece):
        if a > 0 and k < n and not ok[a - 1] and not ok[k] and piece[a - 1] == piece[a] == piece[k] and k - a < island:
            ok[a:k] = False
    repl = []  # (first index replaced, last index replaced, new points, their sd)
    for a, k in _runs(~ok, piece):
        b = k - 1  # invalid run a..b
        if a == 0 or k >= n or piece[a - 1] != piece[a] or piece[k] != piece[a] or np.any(fl[a:b + 1] & FLAG_MASKED):
            continue
        if repl and a - 1 <= repl[-1][1]:
            continue
        same = np.nonzero(piece == piece[a])[0]
        left_idx = same[same < a][::-1]
        right_idx = same[same > b]
        fL, dL = _side_fit(xy, se, ok, left_idx, True, fit_len, corr_pts, max_trim, island)
        fR, dR = _side_fit(xy, se, ok, right_idx, True, fit_len, corr_pts, max_trim, island)
        if fL is None or fR is None:
            continue
        # ends of the measured curve after the ragged edges went
        iL = left_idx[ok[left_idx]][dL]
        iR = right_idx[ok[right_idx]][dR]
        pL, pR = xy[iL], xy[iR]
        uL0 = float((pL - fL.p) @ fL.t)
        uR0 = float((pR - fR.p) @ fR.t)
        tL, tR = fL.tangent(uL0), fR.tangent(uR0)
        chord = float(np.hypot(*(pR - pL)))
        if chord > max_gap or chord < 0.5 * step:
            continue
        if float(tL @ -tR) > math.cos(math.radians(25.0)):
            # a continuation: points of both sides in the chord frame, one cubic through them
            c = (pR - pL) / chord
            nc = np.array([-c[1], c[0]])
            P = np.vstack([fL.p + np.outer(fL.u_pts[fL.use], fL.t) + np.outer(fL.v_pts[fL.use], fL.n),
                           fR.p + np.outer(fR.u_pts[fR.use], fR.t) + np.outer(fR.v_pts[fR.use], fR.n)])
            S = np.concatenate([fL.se[fL.use], fR.se[fR.use]])
            u = (P - pL) @ c / chord
            v = (P - pL) @ nc
            V = np.column_stack([np.ones_like(u), u, u * u, u ** 3])
            w = 1.0 / S ** 2
            try:
                Minv = np.linalg.inv(V.T @ (V * w[:, None]))
            except np.linalg.LinAlgError:
                continue
            coef = Minv @ (V.T @ (w * v))
            r = v - V @ coef
            cov = Minv * corr_pts * max(1.0, float(np.sum(w * r * r)) / max(len(v) - 4, 1))
            m = max(1, int(round(chord / step)))
            uu = np.arange(1, m) / m
            if len(uu) == 0:
                continue
            B = np.column_stack([np.ones_like(uu), uu, uu * uu, uu ** 3])
            newp = pL + np.outer(uu * chord, c) + np.outer(B @ coef, nc)
            newsd = np.sqrt(np.einsum("ij,jk,ik->i", B, cov, B))
        else:
            # a corner: where the two sides' extensions meet, ahead of both ends
            M = np.column_stack([tL, tR])
            if abs(np.linalg.det(M)) < 0.1:
                continue
            g1, g2 = np.linalg.solve(M, pR - pL)
            u1, u2 = uL0 + g1, uR0 - g2
            conv = False
            for _ in range(20):
                F = fL.point(u1)[0] - fR.point(u2)[0]
                J = np.column_stack([fL.tangent(u1) * np.hypot(*((fL.point(u1 + 1e-3) - fL.point(u1))[0])) / 1e-3,
                                     -fR.tangent(u2) * np.hypot(*((fR.point(u2 + 1e-3) - fR.point(u2))[0])) / 1e-3])
                try:
                    du = np.linalg.solve(J, -F)
                except np.linalg.LinAlgError:
                    break
                u1, u2 = u1 + du[0], u2 + du[1]
                if np.hypot(*du) < 1e-9:
                    conv = True
                    break
            e1, e2 = u1 - uL0, u2 - uR0
            if not conv or e1 <= 0 or e2 <= 0 or e1 + e2 > 2.0 * chord + 4.0 * sig_beam or max(e1, e2) > max_gap:
                continue
            # points at ``step`` along the two extensions, the corner once
            n1 = max(1, int(round(e1 / step)))
            n2 = max(1, int(round(e2 / step)))
            ua = uL0 + e1 * np.arange(1, n1 + 1) / n1
            ub = uR0 + e2 * np.arange(n2 - 1, 0, -1) / n2
            newp = np.vstack([fL.point(ua), fR.point(ub)])
            newsd = np.concatenate([fL.sd(ua), fR.sd(ub)])
        if float(np.max(newsd)) > 0.25 * sig_beam:
            continue  # the sides do not pin the curve down across this gap: no prediction
        lo_i = min(iL + 1, a)
        hi_i = max(iR - 1, b)
        repl.append((lo_i, hi_i, newp, newsd))
    if not repl:
        return xy, se, nrm, params, fl, 0
    parts = {k: [] for k in ("xy", "se", "nrm", "params", "fl", "piece")}
    prev = 0
    npred = 0
    for lo_i, hi_i, P, sd in repl:
        for key, arr in (("xy", xy), ("se", se), ("nrm", nrm), ("params", params), ("fl", fl), ("piece", piece)):
            parts[key].append(arr[prev:lo_i])
        m = len(P)
        parts["xy"].append(P)
        parts["se"].append(sd)
        parts["nrm"].append(np.zeros((m, 2)))  # set from the new curve below
        pr = np.full((m, params.shape[1]), np.nan)
        parts["params"].append(pr)
        parts["fl"].append(np.full(m, FLAG_PREDICTED, fl.dtype))
        parts["piece"].append(np.full(m, piece[lo_i]))
        prev = hi_i + 1
        npred += m
    for key, arr in (("xy", xy), ("se", se), ("nrm", nrm), ("params", params), ("fl", fl), ("piece", piece)):
        parts[key].append(arr[prev:])
    out = {k: np.concatenate(v) for k, v in parts.items()}
    pred = (out["fl"] & FLAG_PREDICTED) != 0
    # normals of the predicted points from the new curve (one-sided at a corner: span 1)
    nn = _normals_pieces(out["xy"], out["piece"], 1)
    out["nrm"][pred] = nn[pred]
    return out["xy"], out["se"], out["nrm"], out["params"], out["fl"], npred


def _saturated_halfwidth(sat: np.ndarray, pts: np.ndarray, nrm: np.ndarray, reach: float) -> np.ndarray:
    if not sat.any():
        return np.zeros(len(pts))
    H, W = sat.shape
    out = np.zeros(len(pts))
    for sign in (1.0, -1.0):
        run = np.zeros(len(pts))
        alive = np.ones(len(pts), bool)
        for d in np.arange(0.0, reach, 0.5):
            q = pts + sign * d * nrm
            ix = np.clip(np.round(q[:, 0]).astype(int), 0, W - 1)
            iy = np.clip(np.round(q[:, 1]).astype(int), 0, H - 1)
            hit = sat[iy, ix] & alive
            run[hit] = d + 0.5
            alive &= sat[iy, ix] | (d < 1.0)
        out = np.maximum(out, run)
    return out


def _noise_model(acf, acfn, vm, vr, ok):
    """Residual autocorrelation (lags +-2) and variance model v = a + b m + c m^2 from valid fits."""
    L = acf.shape[1]
    if not ok.any():
        rho = np.zeros((L, L))
        rho[L // 2, L // 2] = 1.0
        return rho, np.array([1e-6, 0.0, 0.0]), np.ones(len(ok))
    num = acf[ok].sum(axis=0)
    cnt = np.maximum(acfn[ok].sum(axis=0), 1)
    cov = num / cnt
    rho = cov / cov[L // 2, L // 2]
    # normal equations of the quadratic regression of r^2 on m, pooled over the valid windows
    S = vm[ok].sum(axis=0)
    T = vr[ok].sum(axis=0)
    Mx = np.array([[S[0], S[1], S[2]], [S[1], S[2], S[3]], [S[2], S[3], S[4]]])
    try:
        coef = np.linalg.solve(Mx, T)
    except np.linalg.LinAlgError:
        coef = np.array([T[0] / max(S[0], 1), 0.0, 0.0])
    # the model must stay positive over the range of m seen; otherwise fall back to a constant
    mmax = S[1] / max(S[0], 1) * 4
    grid = np.linspace(0, max(mmax, 1e-12), 20)
    if np.any(coef[0] + coef[1] * grid + coef[2] * grid ** 2 <= 0):
        coef = np.array([T[0] / max(S[0], 1), 0.0, 0.0])
    # local rescaling: the ratio of each window's mean residual^2 to the model, smoothed along the
    # curve (the model is global; shot-noise levels and JPEG quantisation vary along the beam)
    mean_model = (coef[0] * vm[:, 0] + coef[1] * vm[:, 1] + coef[2] * vm[:, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(ok & (mean_model > 0), vr[:, 0] / mean_model, np.nan)
    w = np.where(np.isfinite(ratio), 1.0, 0.0)
    rs = gaussian_filter1d(np.nan_to_num(ratio) * w, 10.0, mode="nearest")
    ws = gaussian_filter1d(w, 10.0, mode="nearest")
    local = np.where(ws > 1e-3, rs / np.maximum(ws, 1e-12), 1.0)
    return rho, coef, local


def _undistort(cl: Centerline, cam: Camera) -> None:
    xy = np.column_stack([cl.x, cl.y])
    und = cam.undistort_pixels(xy)
    cl.x_undist, cl.y_undist = und[:, 0], und[:, 1]
    # propagate the perpendicular error through the undistortion's local Jacobian
    n = np.column_stack([cl.nx, cl.ny])
    h = 0.5
    d = cam.undistort_pixels(xy + h * n) - cam.undistort_pixels(xy - h * n)
    Jn = d / (2 * h)
    cl.sigma_x_undist = np.abs(Jn[:, 0]) * cl.sigma_perp
    cl.sigma_y_undist = np.abs(Jn[:, 1]) * cl.sigma_perp
    cl.info["undistorted"] = True


# =================================================================================================
# outputs: CSV, JSON sidecar, overlay
# =================================================================================================
def _sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_centerline_csv(path: str | os.PathLike, cl: Centerline) -> None:
    """Write the centerline CSV (header row, one row per point), atomically."""
    rows = cl.rows()
    buf = io.StringIO()
    buf.write(",".join(Centerline.COLUMNS) + "\n")
    for r in rows:
        vals = [str(int(r[0]))] + [f"{v:.6f}" if np.isfinite(v) else "nan" for v in r[1:-1]] + [str(int(r[-1]))]
        buf.write(",".join(vals) + "\n")
    write_text(path, buf.getvalue())


def read_centerline_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a centerline CSV into a dict of columns."""
    try:
        data = np.genfromtxt(path, delimiter=",", names=True, dtype=float)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read centerline CSV ({exc}).") from None
    data = np.atleast_1d(data)
    return {name: np.asarray(data[name]) for name in data.dtype.names}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (_dt.datetime, _dt.date)):
        return x.isoformat()
    if isinstance(x, Path):
        return str(x)
    return x


def draw_overlay(image: np.ndarray, cl: Centerline | None, max_width: int = 2400) -> np.ndarray:
    """8-bit BGR overlay: the image, the centerline (green: valid, red: flagged invalid), the
    rejected candidates (coloured by reason) and the masks (blue), with a legend."""
    img = np.asarray(image, np.float32)
    g = img if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)
    scale = float(np.percentile(g, 99.7)) or 1.0
    base = np.round(linear_to_srgb(np.clip(g / scale, 0, 1)) * 255).astype(np.uint8)[:, :, ::-1]
    H, W = base.shape[:2]
    z = min(1.0, max_width / W)
    if z < 1.0:
        base = cv2.resize(base, (int(W * z), int(H * z)), interpolation=cv2.INTER_AREA)
    out = (0.6 * base).astype(np.uint8)
    sh = 4  # fixed-point sub-pixel drawing

    def pl(pts, color, thick=1):
        if pts is None or len(pts) < 2:
            return
        pts = np.asarray(pts)[np.all(np.isfinite(pts), axis=1)]
        if len(pts) < 2:
            return
        p = np.round(((np.asarray(pts) + 0.5) * z - 0.5) * (1 << sh)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [p], False, color, thick, cv2.LINE_AA, shift=sh)

    colours = {"straight": (255, 255, 0), "ghost": (0, 255, 255), "wide": (0, 140, 255), "curls": (0, 140, 255),
               "not on": (200, 200, 200), "not the": (255, 0, 255), "short": (120, 120, 120), "too short": (200, 200, 200)}
    legend = {}
    if cl is not None:
        for c in cl.candidates:
            if not c.reason:
                continue
            key = next((k for k in colours if c.reason.startswith(k)), "short")
            if key == "short":
                continue
            pl(c.points, colours[key], 1)
            legend[c.reason] = colours[key]
        for name, poly in cl.masks:
            q = np.round(((np.asarray(poly) + 0.5) * z - 0.5) * (1 << sh)).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [q], True, (255, 80, 0), 1, cv2.LINE_AA, shift=sh)
            legend["masked: " + name.split(" ")[0] + " " + (name.split(" ")[1] if " " in name else "")] = (255, 80, 0)
        if len(cl.x):
            valid = cl.valid
            xy = np.column_stack([cl.x, cl.y])
            # draw runs of equal validity
            start = 0
            for i in range(1, len(xy) + 1):
                if i == len(xy) or valid[i] != valid[start]:
                    pl(xy[max(0, start - 1):i], (0, 255, 0) if valid[start] else (0, 0, 255), 1)
                    start = i
            legend["centerline (valid)"] = (0, 255, 0)
            legend["centerline (flagged)"] = (0, 0, 255)
    y = 18
    for text, col in list(legend.items())[:12]:
        cv2.putText(out, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
        y += 16
    if cl is None or not len(cl.x):
        cv2.putText(out, "NO LASER BEAM FOUND", (8, y + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 255), 2, cv2.LINE_AA)
    return out


def write_overlay(path: str | os.PathLike, image: np.ndarray, cl: Centerline | None) -> None:
    """Write the overlay PNG atomically."""
    ov = draw_overlay(image, cl)
    with atomic_path(path) as tmp:
        ok, buf = cv2.imencode(".png", ov)
        if not ok:
            raise InputError(f"{path}: cannot encode the overlay PNG.")
        Path(tmp).write_bytes(buf.tobytes())


def extract_file(image_path: str | os.PathLike, config: dict, out_csv: str | os.PathLike,
                 overlay: str | os.PathLike | None = None, config_source: str | None = None) -> Centerline:
    """Read an image, extract its centerline, write CSV + ``<csv>.json`` sidecar (+ overlay PNG).

    ``config`` is the full (validated) config dict; the ``extract``, ``camera`` and ``markers``
    sections are used.  Nothing is written but the overlay when no beam is found.
    """
    image_path = Path(image_path)
    check_writable(out_csv)
    sidecar_path = Path(str(out_csv)).with_suffix(Path(out_csv).suffix + ".json") if Path(out_csv).suffix != ".csv" \
        else Path(out_csv).with_suffix(".json")
    check_writable(sidecar_path)
    if overlay is not None:
        check_writable(overlay)
    img, meta = read_image(image_path)
    cfg = extract_config(config.get("extract"))
    cam = None
    pose_info = None
    markers_cfg = config.get("markers") or {}
    dictionary = markers_cfg.get("dictionary", "DICT_4X4_50")
    cam_sec = config.get("camera")
    if cam_sec:
        cam = camera_from_config(cam_sec, base_dir=Path(config_source).parent if config_source else None)
        if (cam.width, cam.height) != (img.shape[1], img.shape[0]):
            raise InputError(f"{image_path}: image is {img.shape[1]}x{img.shape[0]} px but camera.width x "
                             f"camera.height is {cam.width}x{cam.height}.")
        if cam_sec.get("pose") == "markers":
            from .markers import markers_from_config, pose_from_markers
            mk = markers_from_config(markers_cfg)
            rvec, tvec, rms = pose_from_markers(img, cam, mk, dictionary=dictionary, source=str(image_path))
            cam = cam.with_pose(rvec, tvec)
            pose_info = {"rvec": rvec.tolist(), "tvec": tvec.tolist(), "reprojection_rms_px": rms}
    entry, region = None, None
    if cam is not None:
        geo = predict_beam_geometry(config, cam)
        if geo is not None:
            entry, region = (geo["entry_px"], geo["entry_dir"]), geo["region"]
    try:
        cl = extract(img, meta, cfg, cam, marker_dictionary=dictionary, source=str(image_path), entry=entry,
                     region=region)
    except NoBeamError as err:
        if overlay is not None:
            write_overlay(overlay, img, getattr(err, "centerline", None))
        raise
    sidecar = {
        "input": str(image_path), "input_sha256": _sha256(image_path),
        "software": {"name": "rrte", "version": __version__},
        "config": {"extract": cfg, "camera": cam_sec, "markers": markers_cfg or None},
        "config_file": config_source,
        "image": {"width": img.shape[1], "height": img.shape[0], "format": meta.get("format"),
                  "encoding": meta.get("encoding"), "bit_depth": meta.get("bit_depth"),
                  "capture_time": meta.get("capture_time"), "camera_model": meta.get("camera_model")},
        "camera": None if cam is None else {"K": cam.K.tolist(), "dist": cam.dist.tolist(), "rvec": cam.rvec.tolist(),
                                            "tvec": cam.tvec.tolist()},
        "pose_from_markers": pose_info,
        "columns": list(Centerline.COLUMNS),
        "units": "pixels of the input image; OpenCV convention: pixel (col,row) centre at (col,row)",
        "standard_errors": "sigma_perp_px is the standard error across the beam (along normal_x, normal_y); "
                           "sigma_x/y are its components; points are 1 step apart but windows overlap, so "
                           "neighbouring errors are correlated over about window_length_px",
        "flags": {str(k): v for k, v in FLAG_NAMES.items()}, "invalid_mask": FLAG_INVALID | FLAG_PREDICTED,
        "rejected_candidates": [{"reason": c.reason, "length_px": c.length,
                                 "start": c.points[0].tolist(), "end": c.points[-1].tolist()}
                                for c in cl.candidates if c.reason and c.reason != "short"],
        "masks": [name for name, _ in cl.masks],
        "info": cl.info,
    }
    write_centerline_csv(out_csv, cl)
    write_text(sidecar_path, json.dumps(_jsonable(sidecar), indent=1))
    if overlay is not None:
        write_overlay(overlay, img, cl)
    return cl


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte extract``."""
    parser.add_argument("image", help="photo or render: EXR, PNG, TIFF, JPEG or camera RAW")
    parser.add_argument("-c", "--config", required=True, help="experiment config (YAML) with an 'extract' section")
    parser.add_argument("-o", "--output", required=True, help="centerline CSV to write (sidecar: same name, .json)")
    parser.add_argument("--overlay", help="PNG showing the image, the centerline and the rejected candidates")


def command(args: argparse.Namespace) -> int:
    """Run ``rrte extract``; exit 0, or raise InputError (2) / NoBeamError (3)."""
    from .. import config as config_mod
    cfg = config_mod.load(args.config)
    cl = extract_file(args.image, cfg, args.output, overlay=args.overlay, config_source=str(args.config))
    n_ok, n_pred = int(cl.valid.sum()), int(cl.predicted.sum())
    print(f"{args.output}: {n_ok} of {len(cl.x)} points measured ({n_pred} more predicted across gaps), "
          f"beam length {cl.s[-1]:.0f} px, median sigma_perp {np.nanmedian(cl.sigma_perp[cl.valid]):.3f} px")
    return 0


# =================================================================================================
# benchmark
# =================================================================================================
def bench_extract(seed: int = 7, include_24mp: bool = True) -> dict[str, Any]:
    """Measure accuracy and speed on synthetic images generated here (see pipeline.workflow.synthetic_beam).

    Returns
    -------
    dict
        ``rms_px_clean``, ``rms_px_photo`` (RMS perpendicular distance to the true centerline over
        valid points), ``completeness`` (photo: fraction of the true visible length recovered as
        measurements, :func:`pipeline.workflow.synthetic_beam.visible_truth`), ``completeness_whole_length``
        (the same over the whole true length),
        ``completeness_clean``, ``max_false_segment_px`` (photo), ``normalised_residual_std``
        (photo); ``rms_px_render_clean``, ``rms_px_render_photo``, ``completeness_render`` (photo),
        ``completeness_render_clean``, ``max_false_segment_px_render``,
        ``normalised_residual_std_render`` on a reduced render of configs/bouncing_330.yaml
        (:func:`bench_render_case`; absent when the repository's configs are not at hand);
        ``seconds_1600x1000`` and ``seconds_24mp`` (wall time of :func:`extract` on the
        decoded photo, this machine), and ``threads``.
    """
    from numba import get_num_threads

    from .. import config as config_mod
    from ..workflow import synthetic_beam as sb
    out: dict[str, Any] = {}
    cfg = extract_config({})
    scene = sb.BeamScene()
    clean, truth = sb.render_clean(scene)
    meta = {"encoding": "linear", "saturation": float("inf")}
    cl = extract(clean, meta, cfg)
    r = sb.compare_to_truth(cl.xy(), truth)
    out["rms_px_clean"] = r["rms_px"]
    out["completeness_clean"] = r["completeness"]
    ps = sb.photo_scene()
    jpg, truth = sb.photo_jpeg(ps, seed=seed)
    img = _decode_jpeg_bytes(jpg)
    meta = {"encoding": "srgb", "saturation": 1.0}
    t0 = time.perf_counter()
    cl = extract(img, meta, cfg)
    out["seconds_1600x1000"] = time.perf_counter() - t0
    # completeness over the visible length: the entry spot's clipped core hides the beam's first
    # ~6 px (pipeline.workflow.synthetic_beam.visible_truth)
    r = sb.compare_to_truth(cl.xy(), truth, visible=sb.visible_truth(ps))
    out["rms_px_photo"] = r["rms_px"]
    out["completeness"] = r["completeness"]
    # the same over the whole true length, the hidden core included (the stricter figure)
    out["completeness_whole_length"] = sb.compare_to_truth(cl.xy(), truth)["completeness"]
    out["max_false_segment_px"] = r["max_false_segment_px"]
    sgn = _signed_residuals(cl, truth)
    out["normalised_residual_std"] = float(np.std(sgn))
    if include_24mp:
        big = sb.photo_scene(scale=6000 / 1600).scaled(1.0, sigma=5.0)
        jpg, truth = sb.photo_jpeg(big, seed=seed + 1)
        img = _decode_jpeg_bytes(jpg)
        # the same tank photographed at 3.75x the resolution: pixel lengths of the config scale too
        z = 6000 / 1600
        cfg24 = extract_config({"beam_sigma_px": 5.0, **{k: EXTRACT_DEFAULTS[k] * z for k in (
            "ghost_max_distance_px", "max_gap_px", "min_length_px", "min_curvature_radius_px",
            "background_scale_px")}})
        t0 = time.perf_counter()
        cl = extract(img, meta, cfg24)
        out["seconds_24mp"] = time.perf_counter() - t0
        r = sb.compare_to_truth(cl.xy(), truth, visible=sb.visible_truth(big))
        out["rms_px_24mp"] = r["rms_px"]
        out["completeness_24mp"] = r["completeness"]
    # a physically based render of the shipped bouncing-beam scene (reduced size), if the repository's
    # configs are at hand
    cfg_path = config_mod.DEFAULT_CONFIG
    if cfg_path.is_file():
        import tempfile
        with tempfile.TemporaryDirectory() as td:
            rr = bench_render_case(cfg_path, td)
        out["rms_px_render_clean"] = rr["clean"]["rms_px"]
        out["rms_px_render_photo"] = rr["photo"]["rms_px"]
        out["completeness_render"] = rr["photo"]["completeness"]
        out["completeness_render_clean"] = rr["clean"]["completeness"]
        out["max_false_segment_px_render"] = max(rr["clean"]["max_false_segment_px"], rr["photo"]["max_false_segment_px"])
        out["normalised_residual_std_render"] = rr["photo"]["normalised_residual_std"]
    out["threads"] = int(get_num_threads())
    return out


def render_truth(exr_path: str | os.PathLike, config: dict) -> dict[str, Any]:
    """Ground truth of a render for :func:`compare_to_render_truth`.

    Returns
    -------
    dict
        ``pieces``: the visible true main-branch centerline (``truth.beam_px`` of the EXR header)
        split where it leaves the liquid (bottom glass, image border); ``others``: the projected
        centerlines of the render's other Fresnel branches (traced here from the central laser
        ray with the config's tracer settings, projected as :func:`pipeline.render.truth.ground_truth`
        projects the main one).
    """
    from ..imageio import header_json, read_exr
    from ..optics import camera as cm
    from ..optics import scene as sc
    from ..optics import tracer as tr
    from ..physics import medium as md
    from ..render import truth as tru
    _, attrs = read_exr(exr_path)
    t = header_json(attrs, "truth")
    px = np.asarray(t["beam_px"], float).reshape(-1, 2)
    vis = np.asarray(t["visible"], bool)
    pieces = _split_visible(px, vis)
    cam = cm.camera_from_config(config["camera"])
    scene = sc.tank_scene(config, liquid=md.liquid_from_config(config), extra_points=np.array([cam.center]))
    paths = tr.trace_branches(scene, np.asarray(config["laser"]["position"], float),
                              np.asarray(config["laser"]["direction"], float), tr.settings_from_config(config))
    others = []
    for path in paths[1:]:
        g = tru.ground_truth(config, scene, cam, main=path)
        others += _split_visible(np.asarray(g["beam_px"], float).reshape(-1, 2), np.asarray(g["visible"], bool))
    return {"pieces": pieces, "others": others}


def _split_visible(px: np.ndarray, vis: np.ndarray, jump: float = 3.0) -> list[np.ndarray]:
    out = []
    ok = vis & np.all(np.isfinite(px), axis=1)
    idx = np.nonzero(ok)[0]
    if len(idx) < 2:
        return out
    # truth points are ~1 px apart: a longer step is a crossing of the glass or the image border
    brk = np.nonzero((np.diff(idx) > 1) | (np.hypot(*np.diff(px[idx], axis=0).T) > jump))[0]
    for run in np.split(idx, brk + 1):
        if len(run) >= 2:
            out.append(px[run])
    return out


def compare_to_render_truth(cl: Centerline, truth: dict, overlap_px: float, match_px: float = 1.0) -> dict[str, Any]:
    """Figures of merit of an extracted centerline against a render's truth (:func:`render_truth`).

    ``rms_px``: RMS perpendicular distance of the valid points within ``match_px`` of a true
    piece; ``completeness``: fraction of the true visible length, less the stretches within
    ``overlap_px`` of another branch, that has a valid point within ``match_px``;
    ``max_false_segment_px``: longest run of valid points farther than ``match_px`` from the truth
    (arc length, runs broken by gaps over 2 px); ``normalised_residual_std``: sd of the signed
    residuals over ``sigma_perp``; ``outside_image``: points outside the image.
    """
    from scipy.spatial import cKDTree

    from ..workflow import synthetic_beam as sb
    pieces = truth["pieces"]
    m = cl.valid
    xy = np.column_stack([cl.x[m], cl.y[m]])
    nrm = np.column_stack([cl.nx[m], cl.ny[m]])
    d = np.full(len(xy), np.inf)
    res = np.full(len(xy), np.nan)
    for pc in pieces:
        dd, ss = sb.distance_to_polyline(xy, pc)
        st = _arc(pc)
        foot = np.column_stack([np.interp(ss, st, pc[:, 0]), np.interp(ss, st, pc[:, 1])])
        better = dd < d
        d[better] = dd[better]
        res[better] = np.einsum("ij,ij->i", xy[better] - foot[better], nrm[better])
    ok = d <= match_px
    run, worst = 0.0, 0.0
    for i in range(len(xy)):
        if ok[i]:
            run = 0.0
            continue
        step = float(np.hypot(*(xy[i] - xy[i - 1]))) if i > 0 else 0.0
        run = run + step if i > 0 and not ok[i - 1] and step <= 2.0 else 1.0
        worst = max(worst, run)
    tree = cKDTree(xy) if len(xy) else None
    others = [o for o in truth["others"] if len(o) >= 2]
    total = covered = 0.0
    for pc in pieces:
        mid = 0.5 * (pc[1:] + pc[:-1])
        seg = np.hypot(*np.diff(pc, axis=0).T)
        free = np.ones(len(mid), bool)
        for o in others:
            free &= sb.distance_to_polyline(mid, o)[0] > overlap_px
        hit = tree.query(mid)[0] <= match_px if tree is not None else np.zeros(len(mid), bool)
        total += float(seg[free].sum())
        covered += float(seg[free & hit].sum())
    z = res[ok] / cl.sigma_perp[m][ok]
    return {"rms_px": float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan"),
            "completeness": covered / total if total > 0 else 0.0, "max_false_segment_px": worst,
            "normalised_residual_std": float(np.std(z)) if len(z) > 2 else float("nan"),
            "true_length_px": total, "n_valid": int(m.sum()), "n_false": int((~ok).sum())}


def bench_render_case(config_path: str | os.PathLike, workdir: str | os.PathLike, width: int = 800,
                      height: int = 500, fx: float = 1500.0, sub_rays: int = 48) -> dict[str, Any]:
    """Render a smaller version of a scene config with ``rrte simulate`` and extract from it.

    Returns a dict with the figures of :func:`compare_to_render_truth` for the clean EXR
    (``clean``) and the photo-like JPEG (``photo``), and the paths used.
    """
    import yaml

    from .. import cli
    from .. import config as config_mod
    workdir = Path(workdir)
    raw = yaml.safe_load(Path(config_path).read_text())
    raw.setdefault("camera", {}).update({"width": int(width), "height": int(height), "fx": float(fx)})
    raw.setdefault("render", {})["sub_rays"] = int(sub_rays)
    cfg_path = workdir / "render_case.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    exr, jpg = workdir / "render_case.exr", workdir / "render_case.jpg"
    import contextlib
    import sys
    with contextlib.redirect_stdout(sys.stderr):  # keep a JSON-printing caller's stdout clean
        rc = cli.main(["simulate", str(cfg_path), "-o", str(exr), "--photo", str(jpg), "--quiet"])
    if rc:
        raise RuntimeError(f"rrte simulate {cfg_path} exited {rc}")
    cfg = config_mod.load(cfg_path)
    truth = render_truth(exr, cfg)
    overlap = 2.0 * 2.3548 * float(extract_config(cfg.get("extract"))["beam_sigma_px"])  # two FWHM
    out: dict[str, Any] = {"config": str(cfg_path), "exr": str(exr), "jpg": str(jpg), "truth": truth,
                           "overlap_px": overlap}
    for name, img_path in (("clean", exr), ("photo", jpg)):
        t0 = time.perf_counter()
        cl = extract_file(img_path, cfg, workdir / f"{name}.csv", overlay=workdir / f"{name}.png",
                          config_source=str(cfg_path))
        r = compare_to_render_truth(cl, truth, overlap)
        r["seconds"] = time.perf_counter() - t0
        r["outside_image"] = int(np.sum((cl.x < -0.5) | (cl.x > width - 0.5) | (cl.y < -0.5) | (cl.y > height - 0.5)))
        out[name] = r
        out[name + "_centerline"] = cl
    return out


def _decode_jpeg_bytes(buf: bytes) -> np.ndarray:
    from ..imageio import _SRGB_LUT8
    a = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    return _SRGB_LUT8[a[:, :, ::-1]]


def _signed_residuals(cl: Centerline, truth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(extracted - truth) . normal / sigma_perp over the valid points (or the rows in ``mask``)."""
    from ..workflow import synthetic_beam as sb
    m = cl.valid if mask is None else mask
    xy = np.column_stack([cl.x[m], cl.y[m]])
    d, s = sb.distance_to_polyline(xy, truth)
    st = _arc(truth)
    fx = np.interp(s, st, truth[:, 0])
    fy = np.interp(s, st, truth[:, 1])
    res = (xy[:, 0] - fx) * cl.nx[m] + (xy[:, 1] - fy) * cl.ny[m]
    return res / cl.sigma_perp[m]
