"""Turning points of a ray in a z-only medium: the next height where g = n(z)^2 - beta^2 = 0.

In closed form for LINEAR_N2 and SECH (polished by Newton on the evaluator itself); for a
STRATIFIED spline cell by cell, each cell's cubic n(z) - beta split into monotone pieces and its
first root found by bracketed Newton (:func:`_cell_root`, :func:`_cubic_root`), with whole cells
skipped where a coefficient bound proves n > beta.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .layout import _LIN, _SECH, _STRAT
from .quadrature import _g

# --------------------------------------------------------------------------- Numba: turning points


@njit(cache=True, inline="always")
def _cub(d0, c1, c2, c3, w):
    return d0 + w * (c1 + w * (c2 + w * c3))


@njit(cache=True)
def _cubic_root(d0, c1, c2, c3, wp, wq):
    """Root of the cubic between wp (f > 0) and wq (f <= 0): Newton kept inside the bracket."""
    pos, neg = wp, wq
    fp, fq = _cub(d0, c1, c2, c3, wp), _cub(d0, c1, c2, c3, wq)
    w = wp + (wq - wp) * (fp / (fp - fq)) if fp - fq > 0.0 else 0.5 * (wp + wq)
    for _ in range(100):
        f = _cub(d0, c1, c2, c3, w)
        if f > 0.0:
            pos = w
        else:
            neg = w
        df = c1 + w * (2.0 * c2 + 3.0 * c3 * w)
        lo, hi = min(pos, neg), max(pos, neg)
        wn = w - f / df if df != 0.0 else 0.5 * (lo + hi)
        if not (lo < wn < hi):
            wn = 0.5 * (lo + hi)
        if abs(wn - w) <= 1e-17 + 1e-15 * abs(w) or hi - lo <= 1e-17 + 1e-15 * abs(w):
            return wn
        w = wn
    return w


@njit(cache=True)
def _cell_root(d0, c1, c2, c3, wa, wb, allow_start):
    """First root of n - beta (the cubic) travelling from wa to wb, where n - beta > 0 just
    before wa.  Returns (found, w).  ``allow_start`` False skips a root at wa itself (a leg that
    starts at a turning point)."""
    fa = _cub(d0, c1, c2, c3, wa)
    if fa <= 0.0 and allow_start:
        return True, wa
    L = abs(wb - wa)
    W = max(abs(wa), abs(wb))
    V = (abs(c1) + 2.0 * abs(c2) * W + 3.0 * abs(c3) * W * W) * L
    if fa - V > 0.0:
        return False, 0.0
    # split into monotone pieces at the critical points of the cubic
    cr = np.empty(2)
    nc = 0
    A, B, C = 3.0 * c3, 2.0 * c2, c1
    lo, hi = min(wa, wb), max(wa, wb)
    if A != 0.0:
        disc = B * B - 4.0 * A * C
        if disc > 0.0:
            sq = math.sqrt(disc)
            qq = -0.5 * (B + math.copysign(sq, B))
            r1 = qq / A
            r2 = C / qq if qq != 0.0 else r1
            for rr in (r1, r2):
                if lo < rr < hi:
                    cr[nc] = rr
                    nc += 1
    elif B != 0.0:
        rr = -C / B
        if lo < rr < hi:
            cr[0] = rr
            nc = 1
    if nc == 2 and (cr[0] - cr[1]) * (wb - wa) > 0.0:
        cr[0], cr[1] = cr[1], cr[0]
    wp = wa
    fp = fa if fa > 0.0 else 1.0   # the start counts as the positive side
    for k in range(nc + 1):
        wq = cr[k] if k < nc else wb
        fq = _cub(d0, c1, c2, c3, wq)
        if fp > 0.0 and fq <= 0.0:
            if k == 0 and fa <= 0.0:
                # started (numerically) at the root and the cubic never became positive on the
                # first piece: the leg has zero length
                return True, wa
            return True, _cubic_root(d0, c1, c2, c3, wp, wq)
        wp, fp = wq, fq
    return False, 0.0


@njit(cache=True)
def _find_turn(kind, par, tab, beta2, z, sigma, zface, start_turn):
    """Next height beyond z (direction sigma) where g = 0, before the face; else the face.

    Returns (z_end, is_turn).
    """
    if beta2 <= 0.0:
        return zface, False
    if kind == _LIN:
        A, B = par[0], par[1]
        if start_turn or sigma * B >= 0.0:
            return zface, False
        zt = (beta2 - A) / B
        if sigma * (zt - z) > 0.0 and sigma * (zt - zface) <= 0.0:
            return zt, True
        return zface, False
    if kind == _SECH:
        n0, al, zc = par[0], par[1], par[2]
        beta = math.sqrt(beta2)
        if beta >= n0:
            return zface, False
        d = math.acosh(n0 / beta) / al
        zt = zc + d if sigma > 0 else zc - d
        # polish on the evaluator itself, so g(zt) = 0 to rounding for the integrand
        for _ in range(3):
            g, _, dg = _g(kind, par, tab, zt, beta2)
            if dg == 0.0:
                break
            zn = zt - g / dg
            if abs(zn - zt) > 1e-3 * (d + 1e-300):
                break
            zt = zn
        if start_turn and abs(zt - z) <= 1e-12 * (abs(d) + 1e-300):
            return zface, False
        if sigma * (zt - z) > 0.0 and sigma * (zt - zface) <= 0.0:
            return zt, True
        return zface, False
    if kind == _STRAT:
        beta = math.sqrt(beta2)
        z0, dz, nseg = par[0], par[1], int(par[2])
        k = int(math.floor((z - z0) / dz))
        k = min(max(k, 0), nseg - 1)
        first = True
        skip_start = start_turn   # until the first non-empty stretch has been examined
        while True:
            zc = z0 + k * dz
            cell_lo = zc if k > 0 else -np.inf
            cell_hi = zc + dz if k < nseg - 1 else np.inf
            if sigma > 0:
                a = z if first else cell_lo
                b = min(cell_hi, zface)
            else:
                a = z if first else cell_hi
                b = max(cell_lo, zface)
            c = 4 * k
            if (b - a) * sigma > 0.0:
                # (an empty stretch: the start lies on a knot and the cell behind it is skipped)
                found, w = _cell_root(tab[c] - beta, tab[c + 1], tab[c + 2], tab[c + 3],
                                      a - zc, b - zc, not skip_start)
                skip_start = False
                if found:
                    zt = zc + w
                    if sigma * (zt - z) < 0.0:
                        zt = z
                    return zt, True
            if b == zface:
                return zface, False
            k += int(sigma)
            if k < 0 or k > nseg - 1:
                return zface, False
            first = False
            # Skip whole cells where n > beta provably: |n - c0| <= |c1| h + |c2| h^2 + |c3| h^3
            # on an inner cell of width h, so c0 - beta above that bound excludes a root (three
            # coefficient loads a cell; the exact test below runs only near a turning point).
            while 0 < k < nseg - 1:
                zc = z0 + k * dz
                if sigma > 0:
                    if zc + dz >= zface:
                        break
                elif zc <= zface:
                    break
                c = 4 * k
                if tab[c] - beta <= (abs(tab[c + 1]) + (abs(tab[c + 2]) + abs(tab[c + 3]) * dz) * dz) * dz:
                    break
                k += int(sigma)
    return zface, False
