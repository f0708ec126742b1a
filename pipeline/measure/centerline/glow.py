"""Step 6, inside the entry spot's glow: the beam's far end, a radial glow subtracted before the flank
fits, and the error the glow leaves."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .profile import _runs
from .result import FLAG_INVALID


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
