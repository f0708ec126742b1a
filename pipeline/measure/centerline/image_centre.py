"""The beam image's centre from a clean render's radiance across it: the truth of the render test scenes.

What the bars of the extraction tests (issue 16) compare against is the centre the fit's forward
model predicts for the photo: the central ray's projection plus the offset of the beam image's
Gaussian centre from it (:mod:`pipeline.infer.image_offset`: the extractor's model, a Gaussian plus a
linear background over ``extract.profile_halfwidth_sigma`` widths, fitted to the renderer's
noise-free beam radiance across the beam).  Where the beam is narrow and symmetric this is the
central ray; where it widens and skews (configs/bending.yaml past x ~ 600 of 800 px) it lies up to
~0.4 px off it, and where a sharp layer splits the beam (tests/data/split_scene) the bent part's
brightest streak lies px to tens of px off it.

:func:`image_centre` measures that centre on the renderer's own radiance at pixels sampled along
the normals of a starting curve (:func:`pipeline.render.render.radiance_at_pixels`: the camera rays
of those pixels through the render's photon map, nothing else of the image), with the config's
``render`` section: a render dense in sub-rays (docs/extraction.md, "Continuous beams") gives the
continuous beam a camera sees.  It shares nothing with the extractor's image processing (no
noise, no ridge search, no demosaicing) nor with the fan of :mod:`.fan` (no sub-ray curves, no
streak model): the starting curve only says where to look.
"""

from __future__ import annotations

import numpy as np

#: the profile is sampled every STEP_PX px along the normal (as pipeline.infer.image_offset does)
STEP_PX = 0.25


def curve_normals(curve: np.ndarray) -> np.ndarray:
    """Unit normals (N, 2) of a polyline (N, 2): its tangent (central differences) turned by +90 deg."""
    t = np.gradient(np.asarray(curve, float), axis=0)
    t /= np.maximum(np.hypot(*t.T), 1e-12)[:, None]
    return np.column_stack([-t[:, 1], t[:, 0]])


def image_centre(config: dict, curve: np.ndarray, search_px: float = 20.0,
                 normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The beam image's Gaussian centre across the beam at each point of ``curve``.

    Parameters
    ----------
    config : dict
        The render's config (loaded: defaults filled in); its camera, laser, medium and ``render``
        section are what is rendered.
    curve : (N, 2) array
        Image points (px) near the beam, in beam order; the profile is taken along its normals.
    search_px : float
        Half length (px) of the sampled profile along each normal.
    normals : (N, 2) array, optional
        Unit normals at the points (:func:`curve_normals` of ``curve`` by default); several curves
        at once are rendered with one photon map (the map of thousands of sub-rays takes minutes).

    Returns
    -------
    (centre, offset, sigma)
        ``centre`` (N, 2) px: the point moved along its normal by ``offset`` (N,) px; ``sigma``
        (N,) px the beam's sd there (from its full width at half maximum).  NaN rows where the fit
        fails or its centre lies farther than one sd (at least 1 px) from the point.

    Notes
    -----
    Two passes, as the extractor's: the window is ``extract.profile_halfwidth_sigma`` sds (from
    the half-maximum width) about the profile's peak nearest the point, then about the first
    pass's centre; the centre is that of :func:`pipeline.infer.image_offset.gaussian_centre`, the
    image-offset model's own fit.
    """
    from ...infer.image_offset import gaussian_centre
    from ...optics import camera as cm
    from ...optics import scene as sc
    from ...physics import medium as md
    from ...render import render as R
    from .settings import extract_config

    curve = np.asarray(curve, float)
    nrm = curve_normals(curve) if normals is None else np.asarray(normals, float)
    hw = float(extract_config(config.get("extract"))["profile_halfwidth_sigma"])
    cam = cm.camera_from_config(config["camera"])
    scene = sc.tank_scene(config, liquid=md.liquid_from_config(config), extra_points=np.array([cam.center]))
    u = np.arange(-search_px, search_px + 1e-9, STEP_PX)
    pix = (curve[:, None, :] + u[None, :, None] * nrm[:, None, :]).reshape(-1, 2)
    P = R.radiance_at_pixels(config, scene, cam, pix)[:, 0].reshape(len(curve), len(u))
    off = np.full(len(curve), np.nan)
    sig = np.full(len(curve), np.nan)
    for i, p in enumerate(P):
        if not np.any(p > 0):
            continue
        c = float(u[int(np.argmax(np.where(np.abs(u) <= 3.0 * STEP_PX + 1.0, p, -np.inf)))])
        for _ in range(2):  # the window about the nearest peak, then about the first pass's centre
            s = _half_max_sd(u, p, c)
            g = gaussian_centre(u - c, p, s, hw) if np.isfinite(s) else np.nan
            if not np.isfinite(g):
                c = np.nan
                break
            c += g
        if np.isfinite(c) and abs(c) <= max(s, 1.0):  # farther: the curve was not on this streak
            off[i], sig[i] = c, _half_max_sd(u, p, c)
    return curve + off[:, None] * nrm, off, sig


def _half_max_sd(u: np.ndarray, p: np.ndarray, c: float) -> float:
    """The sd (px) of a Gaussian with the profile's full width at half maximum about ``c``
    (its crossings of half the value there, linearly interpolated); NaN if it does not fall to
    half on both sides."""
    j = int(np.argmin(np.abs(u - c)))
    half = 0.5 * p[j]
    if not half > 0:
        return np.nan
    lo = np.flatnonzero(p[:j] < half)
    hi = np.flatnonzero(p[j:] < half)
    if not len(lo) or not len(hi):
        return np.nan
    a, b = lo[-1], j + hi[0]
    ua = u[a] + (half - p[a]) / (p[a + 1] - p[a]) * (u[a + 1] - u[a])
    ub = u[b - 1] + (half - p[b - 1]) / (p[b] - p[b - 1]) * (u[b] - u[b - 1])
    return float((ub - ua) / 2.3548)
