"""Step 6, across gaps: the curve predicted through a fully saturated bounce tip from fits of both sides,
and the scatter floor of the measured points."""

from __future__ import annotations

import math

import numpy as np

from .profile import _normals_pieces, _runs
from .result import FLAG_INVALID, FLAG_MASKED, FLAG_PREDICTED, FLAG_UNRESOLVED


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
    masked points (a marker hides the beam) or points a guide predicts unresolved (the beam's
    streaks cross there: the sides do not say where it is) and the open ends of the curve are left
    as they are.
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
        if a == 0 or k >= n or piece[a - 1] != piece[a] or piece[k] != piece[a] \
                or np.any(fl[a:b + 1] & (FLAG_MASKED | FLAG_UNRESOLVED)):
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
