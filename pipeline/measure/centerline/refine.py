"""Step 6, the two passes: profile fits along the curve, the glow and gap treatment, flags and standard errors."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from .gaps import _fill_gaps, _scatter_floor
from .glow import _beam_end, _glow_error, _subtract_spot_glow
from .path import _resample_chain
from .profile import (
    _noise_model,
    _normals,
    _normals_pieces,
    _saturated_halfwidth,
    _smooth_pieces,
    _width_trend,
    fit_profiles,
    sandwich_variance,
)
from .result import (
    FLAG_BRIDGE,
    FLAG_FIT_FAILED,
    FLAG_INVALID,
    FLAG_MASKED,
    FLAG_NEAR_BRANCH,
    FLAG_OUTLIER,
    FLAG_OVERLAP,
    FLAG_PREDICTED,
    FLAG_SATURATED,
    FLAG_UNRESOLVED,
    Centerline,
)
from .ridges import _arc


def _measure(loc: np.ndarray, sat_loc: np.ndarray, masks, poly: np.ndarray, bridge: np.ndarray,
             piece: np.ndarray, ext: list[tuple[int, bool, float]], cfg: dict, candidates: list,
             guide=None) -> Centerline:
    """The sub-pixel centres along the linked curve at full resolution (:func:`_refine`), after the
    glow of the saturated spots the beam runs into is subtracted; the rejected candidates other
    than short pieces and straight lines are the distractors whose nearness is flagged; with a
    ``guide`` (:class:`.guide.Guide`) the points it predicts the image cannot localise are
    flagged ``FLAG_UNRESOLVED``."""
    usable = (~cv2.dilate(sat_loc.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)) & (masks.fit == 0)
    distractors = [c.points for c in candidates if c.reason and c.reason != "short"
                   and not c.reason.startswith("straight")]
    loc_fit, glow = loc, None
    sig_beam = float(cfg["beam_sigma_px"])
    if masks.spot_halo.any():
        loc_fit, glow = _subtract_spot_glow(loc, masks.spot_halo > 0, masks.spot_core > 0, ~usable, poly,
                                            band=4.0 * sig_beam + 2.0, reach=2.0 * sig_beam)
    return _refine(loc_fit, usable, sat_loc, masks.fit > 0, poly, bridge, piece, cfg, distractors, glow=glow, ext=ext,
                   guide=guide)


def _refine(loc, usable, sat_loc, excluded, poly, bridge, piece, cfg, distractors=(), glow=None,
            ext=(), guide=None) -> Centerline:
    """Profile fits along the linked curve in two passes (the second re-centred, with the widths of
    the first), the beam's ends, flags (those a ``guide`` predicts unresolved too), standard errors
    and the gaps filled: the Centerline."""
    dtree, dpts, dnrm = _distractor_tree(distractors, poly, cfg)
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
        has_o, o, on, sep, sep_d = _neighbours(pts, nrm, half_w, step, sig0, dtree, dpts, dnrm)
        max_pix = int((2 * half_len + 3) * (2 * float(np.max(half_w)) + 3) * 2.2) + 16
        args = (loc64, usable_c, np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
                np.ascontiguousarray(nrm[:, 0]), np.ascontiguousarray(nrm[:, 1]), has_o,
                np.ascontiguousarray(o[:, 0]), np.ascontiguousarray(o[:, 1]),
                np.ascontiguousarray(on[:, 0]), np.ascontiguousarray(on[:, 1]), half_len,
                np.ascontiguousarray(half_w))
        params, stats, acf, acfn, vm, vr = fit_profiles(*args, np.ascontiguousarray(sigma_est), max_pix, 60)
        fl = _flag_fits(params, stats, flags, has_o, sep, sep_d, sat_half, excluded, pts, sig0,
                        faint_window=max(5, int(round(30.0 / step))))
        mu0, sg = params[:, 1], params[:, 3]
        ok = (fl & FLAG_INVALID) == 0
        new = pts + mu0[:, None] * nrm
        # a failed or implausible fit is no position: keep the point where the ridge put it
        new[~ok] = pts[~ok]
        result = (pts.copy(), nrm, params, stats, acf, acfn, vm, vr, fl, args, max_pix, new, ok, sat_half)
        if it == 0:
            # second pass: re-centre on the measured points, re-estimate tangents and widths
            pts, sigma_est = second_pass_start(pts, nrm, mu0, sg, ok, piece, step, sig0, sigma_est)
    pts0, nrm, params, stats, acf, acfn, vm, vr, fl, args, max_pix, new, ok, sat_half = result
    # the open ends were extended past the detected ridge: drop the points beyond the beam's end
    beyond = _beyond_ends(loc64, usable_c, pts0, piece, ext, new, ok, params, sat_half, sig0)
    fl[beyond] |= FLAG_OUTLIER
    ok = ok & ~beyond
    if guide is not None:
        # the fitted centres the guide's fan says the image cannot localise (its streaks cross or
        # crowd the beam's within the fit's window, the glass cuts it at a bounce tip): flagged
        # after both passes, so that no other centre moves; no error model, floor or gap
        # prediction is made from them
        turn = ok & guide.unresolved(new, hw_sig * sigma_est + sat_half)
        fl[turn] |= FLAG_UNRESOLVED
        ok = ok & ~turn
    sigma_perp, floor, rho, vcoef = _standard_errors(args, params, stats, acf, acfn, vm, vr, ok, fl, glow, pts0, new, nrm,
                                         piece, step, max_pix)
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


def _distractor_tree(distractors, poly: np.ndarray, cfg: dict):
    """KD-tree of the rejected ridges' points (with their normals) that lie off the beam; None
    when there are none."""
    from scipy.spatial import cKDTree
    if not distractors:
        return None, None, None
    dpts = np.vstack(distractors)
    dnrm = np.vstack([_normals(p, 3) if len(p) > 1 else np.array([[0.0, 1.0]]) for p in distractors])
    # pieces of the beam itself that were not chained (debris at junctions) are not distractors
    dist_to_beam, _ = cKDTree(poly).query(dpts)
    keep = dist_to_beam > 2.0 * float(cfg["beam_sigma_px"]) + 1.5
    if not keep.any():
        return None, dpts, dnrm
    dpts, dnrm = dpts[keep], dnrm[keep]
    return cKDTree(dpts), dpts, dnrm


def nearest_other_branch(pts: np.ndarray, s: np.ndarray, radius: float,
                         which: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the nearest point of another branch of the curve within ``radius`` px: one the
    curve reaches only by folding back on itself (the arc between them more than 1.3 times their
    distance plus 2 px).

    Parameters
    ----------
    pts : (N, 2) array
        The curve's points, px.
    s : (N,) array
        Their arc length, px.
    radius : float
        How far to look, px.
    which : (N,) bool array, optional
        The points to look from (default: all).

    Returns
    -------
    index : (N,) int array
        The other branch's nearest point, -1 where there is none.
    distance : (N,) array
        Its distance, inf where there is none.
    """
    from scipy.spatial import cKDTree

    n = len(pts)
    index, distance = np.full(n, -1, np.int64), np.full(n, np.inf)
    ks = np.arange(n) if which is None else np.flatnonzero(which)
    if n == 0 or len(ks) == 0:
        return index, distance
    for k, lst in zip(ks, cKDTree(pts).query_ball_point(pts[ks], radius)):
        if len(lst) == 0:
            continue
        jj = np.asarray(lst)
        dd = np.hypot(pts[jj, 0] - pts[k, 0], pts[jj, 1] - pts[k, 1])
        other = np.abs(s[jj] - s[k]) > 1.3 * dd + 2.0
        if other.any():
            m = int(np.argmin(np.where(other, dd, np.inf)))
            index[k], distance[k] = jj[m], dd[m]
    return index, distance


def _neighbours(pts: np.ndarray, nrm: np.ndarray, half_w: np.ndarray, step: float, sig0: float, dtree, dpts, dnrm):
    """Per point, the nearest other branch of the curve or rejected ridge within its window: whether
    there is one, its point and the normal of the line the pixels are split at, and the distances
    to the other branch (``sep``) and to a distractor (``sep_d``)."""
    has_o = np.zeros(len(pts), np.bool_)
    o = np.zeros((len(pts), 2))
    on = np.zeros((len(pts), 2))
    sep_d = np.full(len(pts), np.inf)
    # the nearest point of the other branch (not its tangent line, which runs on past a bounce)
    bj, sep = nearest_other_branch(pts, np.arange(len(pts)) * step, float(np.max(half_w)) + 3.0 * sig0)
    for k in np.nonzero(sep < half_w + 3.0 * sig0)[0]:
        has_o[k] = True
        o[k] = pts[bj[k]]
        on[k] = nrm[bj[k]]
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
    return has_o, o, on, sep, sep_d


def second_pass_start(pts: np.ndarray, nrm: np.ndarray, mu: np.ndarray, width: np.ndarray, ok: np.ndarray,
                      piece: np.ndarray, step: float, sig0: float,
                      sigma_est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the second pass of profile fits starts and how wide its windows are, from the first.

    Parameters
    ----------
    pts, nrm : (N, 2) arrays
        The first pass's points and unit normals, px.
    mu, width : (N,) arrays
        Its fitted centres (offsets along ``nrm``) and widths (sd), px.
    ok : (N,) bool array
        The fits that count (valid, plausible).
    piece : (N,) int array
        Piece of the curve each point is on (no smoothing across pieces).
    step : float
        Spacing of the points, px (``extract.step_px``).
    sig0 : float
        The beam's nominal sd, px (``extract.beam_sigma_px``).
    sigma_est : (N,) array
        The first pass's window widths: kept where no fit counts.

    Returns
    -------
    pts : (N, 2) array
        The valid centres (the others where they were) smoothed along each piece.
    sigma_est : (N,) array
        The valid widths (clipped to 0.5-3 ``sig0``), a failed fit the trend of the valid ones
        around it (the beam may widen), smoothed over 5 points.

    Notes
    -----
    The fit's photo model (:func:`pipeline.infer.photo_offset.two_passes`) starts its second pass
    here too: on a thin asymmetric profile the window moves the centre, so the model must fit the
    window the extractor fitted.
    """
    upd = pts.copy()
    upd[ok] += mu[ok, None] * nrm[ok]
    pts = _smooth_pieces(upd, piece, max(1.0, 1.5 / step))
    if ok.any():
        sigma_est = np.where(ok, np.clip(width, 0.5 * sig0, 3 * sig0), _width_trend(width, ok))
        sigma_est = np.clip(gaussian_filter1d(sigma_est, 5.0, mode="nearest"), 0.5, None)
    return pts, sigma_est


def _flag_fits(params: np.ndarray, stats: np.ndarray, flags: np.ndarray, has_o: np.ndarray, sep: np.ndarray,
               sep_d: np.ndarray, sat_half: np.ndarray, excluded: np.ndarray, pts: np.ndarray,
               sig0: float, faint_window: int = 30) -> np.ndarray:
    """The flags of one pass's fits: failed, implausible (centre, width or amplitude, or far fainter
    than the beam within ``faint_window`` points: :func:`_faint`), near another branch,
    overlapping it, saturated core, masked."""
    H, W = excluded.shape
    fl = flags.copy()
    fail = stats[:, 0] != 0
    fl[fail] |= FLAG_FIT_FAILED
    A, mu0, sg = params[:, 0], params[:, 1], params[:, 3]
    good = ~fail
    # plausible against the beam's own width here: a beam in a strong gradient widens several
    # times along its length (configs/bending.yaml: 0.75 to 3.4 px)
    med_sig = _width_trend(sg, good) if good.any() else np.full(len(sg), sig0)
    bad = good & ((np.abs(mu0) > np.maximum(1.5, 0.75 * med_sig)) | (sg < 0.4 * med_sig) | (sg > 2.5 * med_sig)
                  | (A < 5.0 * np.sqrt(np.maximum(stats[:, 1] / np.maximum(stats[:, 2] - 6, 1), 0))))
    fl[bad] |= FLAG_OUTLIER
    # a flank fit's amplitude (clipped core) is no measure of the beam's brightness: left out
    fl[_faint(A, good & ~bad & (sat_half <= 0), faint_window)] |= FLAG_OUTLIER
    fl[has_o] |= FLAG_NEAR_BRANCH
    fl[np.minimum(sep, sep_d) < 2.5 * med_sig] |= FLAG_OVERLAP
    fl[sat_half > 0] |= FLAG_SATURATED
    ix = np.clip(np.round(pts[:, 0]).astype(int), 0, W - 1)
    iy = np.clip(np.round(pts[:, 1]).astype(int), 0, H - 1)
    fl[excluded[iy, ix]] |= FLAG_MASKED
    return fl


#: a fit whose amplitude is under this fraction of the beam's nearby (:func:`_faint`) is not the beam
FAINT_FRACTION = 0.3


def _faint(amplitude: np.ndarray, use: np.ndarray, window: int) -> np.ndarray:
    """Fits far fainter than the beam around them: amplitude under ``FAINT_FRACTION`` of the
    beam's level, the 75th percentile of the ``use`` fits' amplitudes within ``window`` of them (in
    their order along the curve), its maximum within ``window`` (a faint run at a piece's end fills
    its own window there; the beam before it sets the level).  Such a fit found something beside
    the beam, not the beam: on the split scene the curve crossed its second bounce on a faint line
    at 1/8 of the legs' amplitude, 13 px off the beam (docs/extraction.md).  A beam that fades
    along its length is followed (its neighbours fade with it)."""
    out = np.zeros(len(amplitude), bool)
    idx = np.flatnonzero(use)
    if len(idx) < 2 * window + 1:
        return out
    from scipy.ndimage import maximum_filter1d, percentile_filter
    level = percentile_filter(amplitude[idx], 75, size=2 * window + 1, mode="nearest")
    # the beam's level from either side: a faint run at a piece's end fills its own window there
    level = maximum_filter1d(level, size=2 * window + 1, mode="nearest")
    out[idx] = amplitude[idx] < FAINT_FRACTION * level
    return out


def _beyond_ends(loc64, usable_c, pts0, piece, ext, new, ok, params, sat_half, sig0) -> np.ndarray:
    """The points past where the beam ends, on the stretches the piece ends were extended by
    (``ext``: ``(piece, at_end, px added)`` per extended end, :func:`.path._extend_open_ends`).
    No slack: on the photo-like images the measured end lies 0.4-0.7 px beyond the true one (JPEG
    blurs the step in sRGB, which moves the linear half level outward), so the last point kept is
    within 0.7 px of the end.  An end that cannot be measured keeps only the detected ridge."""
    beyond = np.zeros(len(pts0), bool)
    s_p = np.zeros(len(pts0))
    for k in np.unique(piece):  # arc within each piece
        s_p[piece == k] = _arc(pts0[piece == k])
    med_sig = float(np.median(params[ok, 3])) if ok.any() else sig0
    for k, at_end, length in ext:
        if length <= 0:
            continue
        idx = np.nonzero(piece == k)[0]
        sp = s_p[idx]
        e = (sp > sp[-1] - length + 1e-9) if at_end else (sp < length - 1e-9)
        order = idx if at_end else idx[::-1]
        e_ord = e if at_end else e[::-1]
        interior = order[~e_ord]
        be = None if len(interior) < 6 else _beam_end(loc64, usable_c, new[interior], ok[interior],
                                                      sat_half[interior], med_sig, reach=length)
        if be is None:
            beyond[order[e_ord]] = True
            continue
        p0, t, u_e = be
        ue = (new[order[e_ord]] - p0) @ t
        beyond[order[e_ord][ue > u_e]] = True
    return beyond


def _standard_errors(args, params, stats, acf, acfn, vm, vr, ok, fl, glow, pts0, new, nrm, piece, step,
                     max_pix) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Standard errors across the beam: the sandwich variance with the noise model measured from the
    pooled residuals, the error floor from the curve's scatter, the subtracted glow's error; points
    whose error is not finite or ten times their neighbours' are flagged in ``fl`` (in place).
    Returns ``sigma_perp``, the floor and the noise model (autocorrelation, variance coefficients)."""
    H, W = args[0].shape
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
    return sigma_perp, floor, rho, vcoef
