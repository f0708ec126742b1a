"""The extraction: :func:`extract` runs the steps of :mod:`pipeline.measure.centerline` in order."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ...optics.camera import Camera
from .background import _work_signal
from .colour import _check_colour, _colour_signals, _saturation
from .distractors import _masks, _reject_distractors, _straight_lines
from .guide import Guide, apply_guide, apply_regions
from .path import _beam_path
from .refine import _measure
from .result import FLAG_UNRESOLVED, Centerline
from .ridges import _ridge_points, _segments
from .settings import extract_config


def extract(image: np.ndarray, meta: dict | None = None, cfg: dict | None = None, camera: Camera | None = None,
            marker_dictionary: str = "DICT_4X4_50", source: str = "<image>",
            entry: tuple[np.ndarray, np.ndarray] | None = None, region: np.ndarray | None = None,
            guide: Guide | None = None, max_jump_px: float | None = None) -> Centerline:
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
    guide : Guide, optional
        The predicted beam (:func:`guide_from_fit`, :func:`guide_from_prior`): segments outside
        its tube are rejected, and the beam is the live segments in their order along it; the
        points where it predicts the image cannot localise the beam (its streaks cross or crowd
        it, :meth:`Guide.unresolved`) are flagged ``FLAG_UNRESOLVED``.
    max_jump_px : float, optional
        Longest jump through the bottom glass the image-only linking bridges, px (default
        2.5 ``max_gap_px``; ``extract_file`` passes the tank's bound, see :func:`_link`).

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
    img = np.asarray(image, dtype=np.float32)
    H, W = img.shape[:2]
    # 1. colour
    det, loc, loc_channels = _colour_signals(img, cfg, source)
    sat_loc, sat_all = _saturation(img, dict(meta or {}), cfg, loc_channels)
    # 2. background, on the work image
    f, sig, s_r = _work_signal(det, cfg)
    colour_ratio, noise_pix = _check_colour(img, sig, f, s_r, cfg, source)
    # 4a. masks: markers, saturated spots, region of interest, outside the predicted region
    masks = _masks(img, sat_all, cfg, f, region, marker_dictionary)
    # 3. ridges (less the long straight lines) and their segments
    cand, rd = _ridge_points(sig, s_r, float(cfg["min_snr"]), masks.search_w, float(cfg["min_relative_strength"]))
    cand, line_cands, L_line, keep = _straight_lines(cand, rd, cfg, f, (H, W), entry_dir)
    candidates, seg_data = _segments(cand, rd, loc, line_cands, cfg, f, s_r)
    # 4b. distractors
    keep_full = None if keep is None else (np.asarray(cfg["entry_pixel"], float), entry_dir, keep[2] * f)
    live = _reject_distractors(candidates, seg_data, line_cands, cfg, f, s_r, L_line, keep_full)
    # 4c. the user's and the physics' word
    live = apply_regions(candidates, live, cfg, (H, W))
    guide_note = None
    if guide is not None:
        live, overruled, guide_counts = apply_guide(candidates, live, guide, cfg, min_len=max(8.0, 4.0 * s_r) * f)
        guide_note = guide.source + (" (overruled by extract.keep)" if overruled else "")
        info_photo = guide.photo
        guide = None if overruled else guide
    # 5. path
    info: dict[str, Any] = {"colour_ratio": colour_ratio, "work_downscale": f, "ridge_scale_px": s_r * f, "noise_detection": noise_pix,
                            "n_candidates": len(candidates)}
    if guide_note is not None:
        info["guide"] = guide_note
        info["guide_photo"] = info_photo  # which photo's time the prediction is for
        # points of the candidate segments (their ridge points), not rows of the centerline CSV
        info["guide_rejected_segments"] = guide_counts["rejected_segments"]
        info["guide_rejected_points"] = guide_counts["rejected_points"]
    poly, bridge, piece, ext = _beam_path(candidates, live, cfg, masks, f, (H, W), source, info, guide, max_jump_px)
    # 6. sub-pixel centres at full resolution
    cl = _measure(loc, sat_loc, masks, poly, bridge, piece, ext, cfg, candidates, guide)
    cl.candidates = candidates
    cl.masks = masks.named
    cl.info.update(info)
    if guide is not None:
        cl.info["guide_unresolved_points"] = int(np.sum((cl.flags & FLAG_UNRESOLVED) != 0))
    if camera is not None:
        _undistort(cl, camera)
    cl.info["seconds"] = time.perf_counter() - t_start
    return cl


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
