"""Signed offsets of an extracted centerline from a true curve, and whether their mean is a bias.

A fit of the diffusion profile averages the centres of ~1000 points per photo: an offset common
to a stretch of the beam that is a small fraction of a point's standard error still moves the
parameters (issue 17: +0.09 px over the widening 90 px of data_synthetic/lab_series/photo_0
moved D by +0.16 %). The RMS distance to the truth (:func:`.bench.compare_to_render_truth`) does
not see the sign; these functions measure the *signed* offset along the centerline's own normals
and compare its mean with the standard error that the centerline's own ``sigma_perp`` allows.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def signed_offsets(xy: np.ndarray, normals: np.ndarray, pieces: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Signed offset of each point from the nearest of the true ``pieces``, along its normal.

    Parameters
    ----------
    xy : ndarray, shape (N, 2)
        Extracted centres, px.
    normals : ndarray, shape (N, 2)
        Their unit normals (the centerline's ``nx``, ``ny``).
    pieces : sequence of ndarray, shape (M_j, 2)
        Dense polylines of the true curve (e.g. :func:`.bench.render_truth`'s ``pieces``).

    Returns
    -------
    offset : ndarray, shape (N,)
        ``(x - foot) . n`` with ``foot`` the nearest point of the nearest piece, px (NaN without pieces).
    distance : ndarray, shape (N,)
        Distance to that foot, px (``inf`` without pieces).
    """
    from ...workflow import synthetic_beam as sb  # not at import: workflow imports the extraction

    xy = np.asarray(xy, float).reshape(-1, 2)
    normals = np.asarray(normals, float).reshape(-1, 2)
    dist = np.full(len(xy), np.inf)
    off = np.full(len(xy), np.nan)
    for pc in pieces:
        pc = np.asarray(pc, float)
        if len(pc) < 2:
            continue
        dd, ss = sb.distance_to_polyline(xy, pc)
        st = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pc, axis=0).T))])
        foot = np.column_stack([np.interp(ss, st, pc[:, 0]), np.interp(ss, st, pc[:, 1])])
        better = dd < dist
        dist[better] = dd[better]
        off[better] = np.einsum("ij,ij->i", xy[better] - foot[better], normals[better])
    return off, dist


def offset_summary(s: np.ndarray, offset: np.ndarray, sigma: np.ndarray, corr_px: float = 10.0) -> dict:
    """Mean signed offset of a stretch of points and the standard error the data's own errors give it.

    Parameters
    ----------
    s : ndarray, shape (N,)
        Arc length of the points, px (non-decreasing).
    offset : ndarray, shape (N,)
        Their signed offsets from the truth (:func:`signed_offsets`), px.
    sigma : ndarray, shape (N,)
        Their standard errors across the beam (``sigma_perp``), px.
    corr_px : float
        Arc length over which the extraction's errors stay correlated: neighbouring windows share
        pixels and JPEG blocks (the likelihood's fitted AR(1) length on the lab series is 2-6 px,
        so one independent error per ~10 px is generous to the extraction).

    Returns
    -------
    dict
        ``n``, ``length_px`` (the arc covered: count times median spacing), ``mean_px``, ``sd_px``, ``median_sigma_px``, ``se_px`` (the standard
        error of the mean from the errors: ``median(sigma) / sqrt(max(1, length / corr_px))``)
        and ``z`` (``mean / se``): a mean offset beyond a few ``se`` is a bias of the centre
        estimator (or of the truth), not noise.
    """
    s, offset, sigma = (np.asarray(a, float) for a in (s, offset, sigma))
    ok = np.isfinite(offset) & np.isfinite(sigma)
    if ok.sum() < 2:
        return {"n": int(ok.sum()), "length_px": 0.0, "mean_px": float("nan"), "sd_px": float("nan"),
                "median_sigma_px": float("nan"), "se_px": float("nan"), "z": float("nan")}
    # the arc the points cover (a selection may be several stretches): their count times their spacing
    length = float(ok.sum() * np.median(np.diff(s[ok])))
    mean = float(offset[ok].mean())
    se = float(np.median(sigma[ok])) / np.sqrt(max(1.0, length / corr_px))
    return {"n": int(ok.sum()), "length_px": length, "mean_px": mean, "sd_px": float(offset[ok].std()),
            "median_sigma_px": float(np.median(sigma[ok])), "se_px": float(se), "z": mean / se}


#: a beam counts as widening where its (locally median) fitted width is at least this many times its
#: narrowest, over at least WIDENING_MIN_PX of arc: lab_series photo 0 widens 0.8 -> 2.9 px over
#: ~190 px (flagged; there the centre lies +0.087 px off the central ray), photos 1 and 2 at most
#: 1.95 and 1.66 times (not flagged; their offsets do not move D: docs/reliability.md)
WIDENING_RATIO = 2.0
WIDENING_MIN_PX = 30.0


def widening(s: np.ndarray, width: np.ndarray, ratio: float = WIDENING_RATIO,
             min_px: float = WIDENING_MIN_PX) -> dict | None:
    """The stretch where a beam is ``ratio`` times wider than its narrowest, if it is long enough.

    On such a stretch of data_synthetic/lab_series photo 0 the beam's image (extracted: +0.087 px;
    the renderer's clean image: +0.074 px) is not centred on the central ray the forward model
    predicts (issue 17, docs/reliability.md); no truth is needed to see the stretch, only the
    fitted widths.

    Parameters
    ----------
    s : ndarray, shape (N,)
        Arc length of the valid points, px.
    width : ndarray, shape (N,)
        Their fitted profile widths (the CSV's ``width_px``, a Gaussian sigma), px.

    Returns
    -------
    dict or None
        ``narrow_px`` (5th percentile of the running-median width), ``wide_px`` (its maximum),
        ``length_px`` (arc over ``ratio * narrow_px``), ``s_range_px``; None when that arc is
        shorter than ``min_px`` or there are too few points.
    """
    from scipy.ndimage import median_filter

    s, width = np.asarray(s, float), np.asarray(width, float)
    ok = np.isfinite(width) & (width > 0) & np.isfinite(s)
    if ok.sum() < 21:
        return None
    w = median_filter(width[ok], size=21, mode="nearest")  # a single odd fit is not a widening beam
    narrow = float(np.percentile(w, 5))
    wide = w >= ratio * narrow
    length = float(wide.sum() * np.median(np.diff(s[ok])))
    if length < min_px:
        return None
    sw = s[ok][wide]
    return {"narrow_px": narrow, "wide_px": float(w.max()), "length_px": length,
            "s_range_px": [float(sw.min()), float(sw.max())]}
