"""Step 3, ridges: Hessian of the smoothed signal, Steger's sub-pixel maximum test, skeleton segments
(C. Steger, "An unbiased detector of curvilinear structures", IEEE PAMI 20(2), 1998), and segment geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d
from skimage.morphology import skeletonize

from .background import _background, _robust_sigma
from .result import Candidate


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


def _segments(cand: np.ndarray, rd: dict, loc: np.ndarray, line_cands: list, cfg: dict, f: int,
              s_r: float) -> tuple[list[Candidate], list]:
    """The ridge pixels ``cand`` as skeleton segments, each measured (length, contrast, SNR,
    width, colour purity) as a :class:`Candidate` in full-resolution px.

    The removed straight lines ``line_cands`` come first, already rejected.  Returns the
    candidates and, per candidate, its work-resolution points (None for the lines).
    """
    grown = cv2.dilate(cand.astype(np.uint8), np.ones((3, 3), np.uint8))
    skel = skeletonize(grown > 0)
    segs_px = _trace_segments(skel)
    D = 3.0 * math.sqrt(s_r ** 2 + (float(cfg["beam_sigma_px"]) / f) ** 2) + 1.0
    wh, ww = cand.shape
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
    return candidates, seg_data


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


def _tangents(pts: np.ndarray) -> np.ndarray:
    if len(pts) < 2:
        return np.tile([1.0, 0.0], (len(pts), 1))
    d = np.gradient(pts, axis=0)
    n = np.hypot(d[:, 0], d[:, 1])[:, None]
    return d / np.maximum(n, 1e-12)
