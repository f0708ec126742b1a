"""The extraction: :func:`extract` runs the steps of :mod:`pipeline.measure.centerline` in order."""

from __future__ import annotations

import math
import time
from typing import Any

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from skimage.morphology import skeletonize

from ...errors import InputError, NoBeamError
from ...imageio import srgb_to_linear
from ...optics.camera import Camera
from ..markers import detect_markers
from .background import _background, _robust_sigma
from .colour import _colour_signals
from .distractors import _classify, _remove_straight_lines, _to_gray8
from .glow import _subtract_spot_glow
from .path import _SPOT_BLOOM_PX, _chain_polyline, _extend_into_spots, _extend_open_ends, _link, _orient
from .refine import _refine
from .result import Candidate, Centerline
from .ridges import _arc, _end_dir, _ridge_points, _sample, _trace_segments
from .settings import extract_config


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
        # exit 3, not 2: a black, white or noise photo is a photo without a beam; the colour is
        # suggested only where something bright of another colour is in the image
        other = colour_ratio < 0.15 and peak_all > float(cfg["min_snr"]) * noise_smooth
        raise NoBeamError(
            f"{source}: no laser beam found: no pixel has a significant "
            f"{cfg['color'] if cfg['color'] not in ('weights', 'hue') else 'selected-colour'} signal "
            f"(extract.color = '{cfg['color']}')"
            + ("; the image's brightest features are another colour: set extract.color to the laser's colour."
               if other else "."))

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
