"""Step 4, distractors: straight lines (glass edges, the liquid surface), spots, rims, ghosts and
impure colours are told apart from the beam."""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from ...imageio import linear_to_srgb
from ..markers import detect_markers
from .result import Candidate
from .ridges import _end_dir, _line_fit, _median_curvature, _tangents

#: Growth (px) of a white-saturated spot's clipped core for the profile fit: bilinear demosaicing
#: spreads a clipped photosite over its 1-px neighbours and JPEG's 8x8 DCT rings about as far again
#: at a hard edge; pixels farther out are the beam's and the glow's own (the flank fit still drops
#: every pixel clipped in the laser's channel).
_SPOT_BLOOM_PX = 2


class Masks(NamedTuple):
    """What extraction keeps out: ``search`` (full resolution: no ridge is searched there; the
    spots' halos included) and ``search_w`` (the same on the work image), ``fit`` (no pixel is
    fitted there: the spots' clipped cores only), ``spot_halo`` and ``spot_core`` (uint8 H x W) and
    ``named`` ((name, polygon px) for the overlay and the sidecar)."""

    search: np.ndarray
    search_w: np.ndarray
    fit: np.ndarray
    spot_halo: np.ndarray
    spot_core: np.ndarray
    named: list


def _masks(img: np.ndarray, sat_all: np.ndarray, cfg: dict, f: int, region: np.ndarray | None,
           marker_dictionary: str) -> Masks:
    """Mask ArUco markers, white-saturated spots, what lies outside ``extract.roi`` and outside the
    predicted ``region`` (grown by two beam widths)."""
    H, W = img.shape[:2]
    wh, ww = H // f, W // f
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
    return Masks(excl_full, excl_w, excl_fit, spot_halo, spot_core, masks)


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


def _straight_lines(cand: np.ndarray, rd: dict, cfg: dict, f: int, shape: tuple[int, int],
                    entry_dir: np.ndarray | None):
    """Remove the long straight lines from the work image's ridge pixels ``cand``.

    Returns the remaining ridge mask, the lines' end points (work px), the minimum length of a
    straight line (full px) and the beam's start (entry, direction, tolerance; work px) that is
    kept whatever its straightness, or None.
    """
    H, W = shape
    # glass edges and the liquid surface span much of the tank; a quarter of the diagonal keeps the
    # nearly straight stretches of a beam (its horizontal entry, an inflection) out of the test
    L_line = float(cfg["straight_line_min_length_px"]) or 0.25 * math.hypot(W, H)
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
    return cand, line_cands, L_line, keep


def _to_gray8(img: np.ndarray) -> np.ndarray:
    g = img if img.ndim == 2 else img.mean(axis=2)
    g = linear_to_srgb(np.clip(g / max(float(np.percentile(g, 99.5)), 1e-12), 0, 1))
    return np.round(g * 255).astype(np.uint8)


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


def _reject_distractors(candidates: list[Candidate], seg_data: list, line_cands: list, cfg: dict, f: int,
                        s_r: float, L_line: float, keep_full) -> list[int]:
    """Set the ``reason`` of every candidate that is not the beam (:func:`_classify`, and the
    leftovers of a removed straight line: collinear with it); returns the indices of the rest."""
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
    return [i for i, c in enumerate(candidates) if not c.reason]
