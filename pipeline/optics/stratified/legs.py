"""Legs of a ray in a z-only medium: build one from its two halves, evaluate and invert it.

A leg is the stretch [z_lo, z_hi] between turning points or faces on which z is monotone.
:func:`_build_leg` integrates its two halves (:func:`pipeline.optics.stratified.quadrature._half`,
the half at the ray's start first, so that a ray ending inside it stops the quadrature there) and
turns the panels into cumulative (T, S, O) from z_lo; :func:`_leg_at_z` gives them at a height,
:func:`_leg_invert` the height where one of them reaches a value (safeguarded Newton from the
inverse of a cubic Hermite interpolant).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .layout import (L_B2, L_O, L_P0, L_P1, L_S, L_T, L_ZHI, L_ZLO, NPANC, P_CA, P_CELL, P_GA, P_NA, P_NN,
                     P_O, P_S, P_SG, P_T, P_UA, P_UB, P_ZA, P_ZL, _STRAT, _grow)
from .quadrature import _gauss, _half, _integrand


@njit(cache=True)
def _reverse_rows(pan, a, b):
    """Reverse rows a..b-1 of the panel table in place."""
    b -= 1
    while a < b:
        for c in range(NPANC):
            tmp = pan[a, c]
            pan[a, c] = pan[b, c]
            pan[b, c] = tmp
        a += 1
        b -= 1


@njit(cache=True)
def _swap_blocks(pan, a, m, b):
    """Rows a..m-1 and m..b-1 of the panel table trade places (in place, through a copy of the
    second block)."""
    tmp = pan[m:b].copy()
    nb = b - m
    for r in range(m - 1, a - 1, -1):
        for c in range(NPANC):
            pan[r + nb, c] = pan[r, c]
    for r in range(nb):
        for c in range(NPANC):
            pan[a + r, c] = tmp[r, c]


@njit(cache=True)
def _build_leg(kind, par, tab, z_lo, z_hi, beta2, lo_turn, hi_turn, nodes, du, want_err, pan, npan,
               merge_nodes, sigma, t_left, s_left):
    """Panels and cumulative integrals of the leg [z_lo, z_hi] travelled in direction ``sigma``.

    ``t_left``, ``s_left``: the ray parameter and arc length the ray has left (to a vertical
    face, to ``max_length``).  The half leg at the start is built first, and when the ray ends
    inside it the rest is not integrated: the leg is then cut short at a block of spline cells
    past the ray's end (the bench ray's leg runs to the turning point below the grid, a third
    of it past the ray's end).  Returns (pan, the leg's first row, the next free row, totals,
    errors, z where the leg was cut or nan)."""
    zm = 0.5 * (z_lo + z_hi)
    if kind == _STRAT:
        # cells inside the grid only (beyond it the end polynomials are single cells): an
        # oversized buffer would be fresh mmap'd memory, page-faulted on every trace
        zg0, zg1 = max(z_lo, par[0]), min(z_hi, par[0] + par[2] * par[1])
        nk = 0 if merge_nodes > 0 else max(int((zg1 - zg0) / par[1]), 0) + 4
    else:
        nk = 2 * (int(math.sqrt(0.5 * (z_hi - z_lo)) / du) + 2)
    pan = _grow(pan, npan + nk + 2 * 64)
    err = np.zeros(3)
    budget = np.array([t_left, s_left])
    unlimited = np.array([np.inf, np.inf])
    cut = np.nan
    p0 = npan
    if sigma > 0:
        pan, _, i1, _, ue = _half(kind, par, tab, z_lo, zm, 1.0, beta2, lo_turn, nodes, du, want_err, pan,
                                  npan, err, merge_nodes, budget)
        i2 = i1
        if ue >= 0.0:
            cut = z_lo + ue * ue
        else:
            pan = _grow(pan, i1 + nk + 2 * 64 + 4)
            pan, _, i2, ordered, _ = _half(kind, par, tab, z_hi, zm, -1.0, beta2, hi_turn, nodes, du,
                                           want_err, pan, i1, err, merge_nodes, unlimited)
            if not ordered:  # generated downward from z_hi
                _reverse_rows(pan, i1, i2)
    else:
        pan, p0, i1, ordered, ue = _half(kind, par, tab, z_hi, zm, -1.0, beta2, hi_turn, nodes, du,
                                         want_err, pan, npan, err, merge_nodes, budget)
        if not ordered:
            _reverse_rows(pan, p0, i1)
        i2 = i1
        if ue >= 0.0:
            cut = z_hi - ue * ue
        else:
            pan = _grow(pan, i1 + nk + 2 * 64 + 4)
            pan, _, i2, _, _ = _half(kind, par, tab, z_lo, zm, 1.0, beta2, lo_turn, nodes, du, want_err,
                                     pan, i1, err, merge_nodes, unlimited)
            _swap_blocks(pan, p0, i1, i2)  # [upper half, lower half] -> z order
    t = 0.0
    s = 0.0
    o = 0.0
    for r in range(p0, i2):
        dt, ds, do = pan[r, P_T], pan[r, P_S], pan[r, P_O]
        pan[r, P_T] = t
        pan[r, P_S] = s
        pan[r, P_O] = o
        t += dt
        s += ds
        o += do
    return pan, p0, i2, t, s, o, err[0], err[1], err[2], cut


@njit(cache=True)
def _partial(kind, par, tab, pan, r, x, beta2):
    """(T, S, O) from the lower-z end of panel r to the point whose variable is x."""
    za, sg, nn, cell = pan[r, P_ZA], pan[r, P_SG], int(pan[r, P_NN]), int(pan[r, P_CELL])
    ga, na, ca = pan[r, P_GA], pan[r, P_NA], int(pan[r, P_CA])
    if sg > 0:
        return _gauss(kind, par, tab, za, sg, beta2, pan[r, P_UA], x, nn, cell, ga, na, ca)
    return _gauss(kind, par, tab, za, sg, beta2, x, pan[r, P_UB], nn, cell, ga, na, ca)


@njit(cache=True, inline="always")
def _last_panel_at_or_below(pan, col, p0, p1, v):
    """The last panel r in [p0, p1) with pan[r, col] <= v (p0 if none), by bisection: the column
    (a panel's lower height or a cumulative integral) increases along the leg."""
    lo, hi = p0, p1 - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if pan[mid, col] <= v:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True)
def _leg_at_z(kind, par, tab, pan, legrow, z):
    """Cumulative (T, S, O) from the leg's z_lo to height z (clamped into the leg)."""
    p0, p1, beta2 = int(legrow[L_P0]), int(legrow[L_P1]), legrow[L_B2]
    if p1 <= p0 or z <= legrow[L_ZLO]:
        return 0.0, 0.0, 0.0
    if z >= legrow[L_ZHI]:
        return legrow[L_T], legrow[L_S], legrow[L_O]
    r = _last_panel_at_or_below(pan, P_ZL, p0, p1, z)
    za, sg = pan[r, P_ZA], pan[r, P_SG]
    x = math.sqrt(max(sg * (z - za), 0.0))
    x = min(max(x, pan[r, P_UA]), pan[r, P_UB])
    t, s, o = _partial(kind, par, tab, pan, r, x, beta2)
    return pan[r, P_T] + t, pan[r, P_S] + s, pan[r, P_O] + o


@njit(cache=True)
def _leg_invert(kind, par, tab, pan, legrow, q, target):
    """Height z where the cumulative integral q (0: T, 1: S, 2: O) from z_lo equals target.

    Returns z and the cumulative (T, S, O) there.  Safeguarded Newton inside the panel.
    """
    p0, p1, beta2 = int(legrow[L_P0]), int(legrow[L_P1]), legrow[L_B2]
    tot = legrow[L_T + q]
    if p1 <= p0 or target <= 0.0:
        return legrow[L_ZLO], 0.0, 0.0, 0.0
    if target >= tot:
        return legrow[L_ZHI], legrow[L_T], legrow[L_S], legrow[L_O]
    col = P_T + q
    r = _last_panel_at_or_below(pan, col, p0, p1, target)
    za, sg, ua, ub = pan[r, P_ZA], pan[r, P_SG], pan[r, P_UA], pan[r, P_UB]
    base = pan[r, col]
    nxt = pan[r + 1, col] if r + 1 < p1 else tot
    want = target - base
    width = nxt - base
    frac = want / width if width > 0.0 else 0.5
    a, b = ua, ub                       # bracket in the panel variable
    cell = int(pan[r, P_CELL])
    beta = math.sqrt(beta2)
    dsg = 1.0 if sg > 0 else -1.0       # d(partial)/dx = dsg * integrand
    ga, na, ca = pan[r, P_GA], pan[r, P_NA], int(pan[r, P_CA])
    # start from the inverse of the cubic Hermite interpolant of the cumulative integral across
    # the panel (values and integrands at both ends): off by ~(w / L)^4 / 384 of the panel for
    # a profile varying on a scale L, so one Newton step usually meets the test below
    wv = ub - ua
    if width > 0.0 and 0.0 < frac < 1.0:
        xl = ua if sg > 0 else ub       # the panel's lower-z end
        xh = ub if sg > 0 else ua
        f0 = _integrand(kind, par, tab, za, sg, beta, xl, cell, ga, na, ca)[q] * wv / width
        f1 = _integrand(kind, par, tab, za, sg, beta, xh, cell, ga, na, ca)[q] * wv / width
        # h(v) = f0 (v^3 - 2v^2 + v) + (3v^2 - 2v^3) + f1 (v^3 - v^2), h(0) = 0, h(1) = 1
        c3, c2, c1 = f0 + f1 - 2.0, 3.0 - 2.0 * f0 - f1, f0
        v = frac
        for _ in range(4):
            hv = ((c3 * v + c2) * v + c1) * v - frac
            dh = (3.0 * c3 * v + 2.0 * c2) * v + c1
            vn = v - hv / dh if dh > 0.0 else v
            v = min(max(vn, 0.0), 1.0)
        frac = v
    x = ua + frac * wv if sg > 0 else ub - frac * wv
    t = 0.0
    s = 0.0
    o = 0.0
    done = False
    for _ in range(60):
        t, s, o = _partial(kind, par, tab, pan, r, x, beta2)
        phi = (t if q == 0 else (s if q == 1 else o)) - want
        if (phi > 0.0) == (sg > 0):
            b = x
        else:
            a = x
        ft, fs, fo = _integrand(kind, par, tab, za, sg, beta, x, cell, ga, na, ca)
        f = ft if q == 0 else (fs if q == 1 else fo)
        xn = x - phi / (dsg * f) if f > 0.0 else 0.5 * (a + b)
        # Newton converges quadratically: after a step of 1e-8 panel widths the root is off by
        # ~(w f'/f) 1e-16 of the panel, at rounding; the integrals at the final point follow
        # to first order (the neglected term is as small).
        if abs(xn - x) <= 1e-6 * wv:
            if a <= xn <= b:
                dx = dsg * (xn - x)
                t += ft * dx
                s += fs * dx
                o += fo * dx
                x = xn
            done = True
            break
        if not (a < xn < b):
            xn = 0.5 * (a + b)
        x = xn
    if not done:
        t, s, o = _partial(kind, par, tab, pan, r, x, beta2)
    return za + sg * x * x, pan[r, P_T] + t, pan[r, P_S] + s, pan[r, P_O] + o
