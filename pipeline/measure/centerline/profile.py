"""Step 6, sub-pixel centre: the Numba per-point Gaussian-plus-linear-background profile fit at full
resolution, its sandwich standard error with a measured noise model, normals along the curve."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from scipy.ndimage import gaussian_filter1d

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


def _width_trend(width: np.ndarray, ok: np.ndarray, degree: int = 2) -> np.ndarray:
    """The beam's width along the curve as a smooth trend: a robust polynomial of ``degree`` in
    the point index through ``log(width[ok])`` (points farther than 3 robust sd from it left out,
    twice).  A beam that widens along its length (a strong gradient: configs/bending.yaml widens
    from 0.75 to 4 px) is judged by its own width there, while a local bump (a glow around the
    entry spot) does not move the trend.  The valid widths' median where fewer than 20 are valid."""
    idx = np.nonzero(ok & np.isfinite(width) & (width > 0))[0]
    if len(idx) < 20:
        return np.full(len(width), float(np.median(width[idx])) if len(idx) else np.nan)
    u = idx / max(len(width) - 1, 1)
    y = np.log(width[idx])
    use = np.ones(len(idx), bool)
    for _ in range(3):
        c = np.polyfit(u[use], y[use], degree)
        r = y - np.polyval(c, u)
        sd = 1.4826 * float(np.median(np.abs(r[use]))) + 1e-6
        use = np.abs(r) <= 3.0 * sd
    return np.exp(np.polyval(c, np.arange(len(width)) / max(len(width) - 1, 1)))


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
