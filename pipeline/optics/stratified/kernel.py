"""The Numba trace kernel of the stratified solver and the kernels that evaluate its result.

:func:`_trace_kernel` follows one ray through the scene's boxes, a step per box, each step a
function of its own that Numba inlines into the kernel:

* :func:`_straight_step`: a straight segment through a homogeneous box (:func:`_box_exit`: the
  face it leaves by, or a box of higher priority it enters);
* :func:`_curved_step`: legs through a graded box at the invariant beta = |(p_x, p_y)|, each from
  :func:`_next_leg` (the next turning point g = 0, :mod:`.turning`; the leg from the cache of
  this trace or integrated, :mod:`.legs`) and ended by :func:`_leg_end` (its far end, a vertical
  face, or ``max_length``); a level ray on an extremum of n is :func:`_level_step`;
* at the face, :func:`_interface_event` (Snell's law on the tangential momentum, which is kept
  exactly, and the Fresnel weights of :func:`pipeline.physics.fresnel.reflectance`; the branch
  by ``policy``) or :func:`_exit_event`.

It returns packed tables (:mod:`.layout`); :func:`_eval_kernel` and :func:`_xy_at_z_kernel`
evaluate them, :func:`_many_kernel` traces rays in parallel.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ...physics.fresnel import fresnel, reflectance
from .layout import (E_AW, E_AX, E_AXIS, E_AY, E_AZ, E_KIND, E_N1, E_N2, E_OPL, E_R, E_RF, E_RT, E_S, E_SIDE,
                     E_T, E_W, E_WIN, E_X, E_Y, E_Z, EXIT, L_B2, L_EO, L_ES, L_ET, L_HIT, L_LOT, L_NMAX, L_O,
                     L_P0, L_P1, L_REG, L_S, L_T, L_ZHI, L_ZLO, NEVC, NLEGC, NPANC, NPIEC, Q_BETA, Q_CO, Q_CS,
                     Q_CT, Q_DX, Q_DY, Q_DZ, Q_ERR, Q_EX, Q_EY, Q_HX, Q_HY, Q_KIND, Q_LEG, Q_MED, Q_N, Q_O0,
                     Q_O1, Q_REG, Q_S0, Q_S1, Q_SIG, Q_W, Q_X, Q_Y, Q_Z, Q_ZE, Q_ZS, REFLECT, REFRACT,
                     ST_EXIT, ST_MAX_EVENTS, ST_MAX_LEGS, ST_MAX_LENGTH, ST_STUCK, TIR, _HOM, _grow)
from .legs import _build_leg, _leg_at_z, _leg_invert
from .quadrature import _g, _nz
from .turning import _find_turn


@njit(cache=True, inline="always")
def _piece_row(pie, npie, curved, r, m, s0, s1, o0, o1, w, err):
    """Row npie of the piece table (grown if need be) with the columns common to both kinds of
    piece filled in; returns pie."""
    pie = _grow(pie, npie + 1)
    q = pie[npie]
    q[Q_KIND] = curved
    q[Q_REG] = r
    q[Q_S0] = s0
    q[Q_S1] = s1
    q[Q_O0] = o0
    q[Q_O1] = o1
    q[Q_W] = w
    q[Q_ERR] = err
    q[Q_MED] = m
    return pie


@njit(cache=True)
def _straight_piece(pie, npie, r, m, s, L, opl, n, w, P, dx, dy, dz):
    """Record a straight piece of length L from P along (dx, dy, dz) as row npie; returns pie."""
    pie = _piece_row(pie, npie, 0.0, r, m, s, s + L, opl, opl + n * L, w, 0.0)
    q = pie[npie]
    q[Q_X], q[Q_Y], q[Q_Z] = P[0], P[1], P[2]
    q[Q_DX], q[Q_DY], q[Q_DZ] = dx, dy, dz
    q[Q_N] = n
    return pie

# --------------------------------------------------------------------------- Numba: boxes


@njit(cache=True)
def _region_of(boxes, P):
    for i in range(boxes.shape[0]):
        b = boxes[i]
        if b[0] <= P[0] <= b[1] and b[2] <= P[1] <= b[3] and b[4] <= P[2] <= b[5]:
            return i
    return -1


@njit(cache=True)
def _region_after(boxes, P, ax, side):
    """First box containing P once it has crossed the face normal to axis ``ax`` going ``side``."""
    for i in range(boxes.shape[0]):
        b = boxes[i]
        ok = True
        for k in range(3):
            lo, hi = b[2 * k], b[2 * k + 1]
            if k == ax:
                if side > 0:
                    ok = lo <= P[k] < hi
                else:
                    ok = lo < P[k] <= hi
            else:
                ok = lo <= P[k] <= hi
            if not ok:
                break
        if ok:
            return i
    return -1


@njit(cache=True)
def _n2_at(kinds, pars, tab, off, m, z):
    n2, _, _ = _nz(kinds[m], pars[m], tab[off[m]:off[m + 1]], z)
    return n2


# --------------------------------------------------------------------------- Numba: the tracer
#
# The steps of _trace_kernel (module docstring) are inlined into it: one compiled function, as fast
# as the kernel written out.  The growable tables (pieces, legs, panels, the leg cache) go into a
# step and come back with their row counts, since growing one replaces the array.


@njit(cache=True, inline="always")
def _box_exit(boxes, r, P, dd):
    """Where a straight segment from P along the unit direction ``dd`` leaves box r: through one of
    its faces or into a box of higher priority (lower index) that it enters first.

    Returns (distance, axis, side, face coordinate); axis -1 when no face lies ahead.
    """
    b = boxes[r]
    ax = -1
    side = 0
    tmin = np.inf
    face = 0.0
    for i in range(3):
        if dd[i] > 0.0:
            t = (b[2 * i + 1] - P[i]) / dd[i]
            fc = b[2 * i + 1]
        elif dd[i] < 0.0:
            t = (b[2 * i] - P[i]) / dd[i]
            fc = b[2 * i]
        else:
            continue
        if t < tmin:
            tmin, ax, side, face = t, i, (1 if dd[i] > 0.0 else -1), fc
    for j in range(r):
        bj = boxes[j]
        tn = -np.inf
        tf = np.inf
        axn = -1
        fcn = 0.0
        for i in range(3):
            if dd[i] != 0.0:
                t1 = (bj[2 * i] - P[i]) / dd[i]
                t2 = (bj[2 * i + 1] - P[i]) / dd[i]
                f1 = bj[2 * i]
                if t1 > t2:
                    t1, t2 = t2, t1
                    f1 = bj[2 * i + 1]
                if t1 > tn:
                    tn, axn, fcn = t1, i, f1
                if t2 < tf:
                    tf = t2
            elif P[i] < bj[2 * i] or P[i] > bj[2 * i + 1]:
                tn = np.inf
        if 1e-15 < tn <= tf and tn < tmin:
            tmin, ax, face = tn, axn, fcn
            side = 1 if dd[axn] > 0.0 else -1
    return tmin, ax, side, face


@njit(cache=True, inline="always")
def _straight_step(boxes, r, m, kinds, pars, tab, off, P, p, pie, npie, s, opl, w, max_length):
    """Straight segment through homogeneous box r from P along p, to the face it leaves by (P
    ends on it) or to ``max_length``.

    Returns (pie, npie, s, opl, status, axis, side): status -1 while the ray goes on.
    """
    pm = math.sqrt(p[0] ** 2 + p[1] ** 2 + p[2] ** 2)
    d0, d1, d2 = p[0] / pm, p[1] / pm, p[2] / pm
    tmin, ax, side, face = _box_exit(boxes, r, P, (d0, d1, d2))
    if ax < 0:
        return pie, npie, s, opl, ST_STUCK, ax, side
    n = math.sqrt(_n2_at(kinds, pars, tab, off, m, P[2]))
    L = tmin
    trunc = s + L > max_length
    if trunc:
        L = max_length - s
    pie = _straight_piece(pie, npie, r, m, s, L, opl, n, w, P, d0, d1, d2)
    npie += 1
    P[0] += L * d0
    P[1] += L * d1
    P[2] += L * d2
    s += L
    opl += n * L
    if trunc:
        return pie, npie, s, opl, ST_MAX_LENGTH, ax, side
    P[ax] = face
    return pie, npie, s, opl, -1, ax, side


@njit(cache=True, inline="always")
def _horizontal_exit(b, P, beta, ex, ey):
    """Horizontal distance from P along (ex, ey) to the vertical face of box b it meets first.

    Returns (distance, axis, side); axis -1 (distance inf) for a vertical ray.
    """
    hexit = np.inf
    hax = -1
    hside = 0
    for i in range(2):
        e = ex if i == 0 else ey
        if beta == 0.0 or e == 0.0:
            continue
        t = (b[2 * i + 1] - P[i]) / e if e > 0.0 else (b[2 * i] - P[i]) / e
        if t < hexit:
            hexit, hax, hside = t, i, (1 if e > 0.0 else -1)
    return hexit, hax, hside


@njit(cache=True, inline="always")
def _level_step(b, r, m, P, p, pie, npie, s, opl, w, n, ex, ey, hexit, hax, hside, max_length):
    """A horizontal ray on an extremum of n (or a flat stretch) is a straight line: to the
    vertical face (P ends on it) or to ``max_length``.

    Returns (pie, npie, s, opl, status): status -1 while the ray goes on.
    """
    L = hexit
    trunc = s + L > max_length
    if trunc:
        L = max_length - s
    pie = _straight_piece(pie, npie, r, m, s, L, opl, n, w, P, ex, ey, 0.0)
    npie += 1
    P[0] += L * ex
    P[1] += L * ey
    s += L
    opl += n * L
    if trunc or hax < 0:
        return pie, npie, s, opl, (ST_MAX_LENGTH if trunc else ST_STUCK)
    P[hax] = b[2 * hax + 1] if hside > 0 else b[2 * hax]
    p[2] = 0.0
    return pie, npie, s, opl, -1


@njit(cache=True, inline="always")
def _cached_leg(cache, ncache, z, sigma, beta2, r, start_turn):
    """The leg this ray has already started from z going ``sigma`` with this beta in box r:
    (far end, whether it is a turning point, leg index), index -1 if none.

    Cache rows: z_start, sigma, beta2, region, start_turn, z_end, and +-(leg + 1) (+ for a leg
    that ends at a turning point).
    """
    for c in range(ncache):
        cc = cache[c]
        if (cc[0] == z and cc[1] == sigma and cc[2] == beta2 and cc[3] == r
                and cc[4] == (1.0 if start_turn else 0.0)):
            return cc[5], cc[6] >= 0.0, int(abs(cc[6])) - 1
    return 0.0, False, -1


@njit(cache=True, inline="always")
def _snap_turn(cache, ncache, ze, beta2, r, b):
    """A turning point met before with this beta (e.g. the laser's own horizontal start) instead
    of the new root ``ze`` when they agree to rounding.

    The root of g is fixed only to rounding; snapping onto the earlier one lets the legs repeat
    bitwise (cache).
    """
    tol = 64.0 * 2.2e-16 * max(abs(ze), b[5] - b[4])
    for c in range(ncache):
        cc = cache[c]
        if cc[2] == beta2 and cc[3] == r and cc[4] == 1.0 and abs(cc[0] - ze) <= tol:
            return cc[0]
    return ze


@njit(cache=True, inline="always")
def _find_leg(leg, nleg, zlo, zhi, beta2, r):
    """Index of a leg already integrated over [zlo, zhi] with this beta in box r, else -1."""
    for c in range(nleg):
        lr = leg[c]
        if lr[L_ZLO] == zlo and lr[L_ZHI] == zhi and lr[L_B2] == beta2 and lr[L_REG] == r:
            return c
    return -1


@njit(cache=True, inline="always")
def _new_leg(kind, par, tb, r, zlo, zhi, beta2, lo_t, hi_t, sigma, t_left, s_left, nodes, du, want_err,
             merge_nodes, pan, npan, leg, nleg):
    """Integrate the leg [zlo, zhi] (:func:`pipeline.optics.stratified.legs._build_leg`) and add
    its row to the leg table.

    Returns (pan, npan, leg, nleg, whether the leg was cut short: the ray ends inside it, a leg
    of its own, never reused).
    """
    pan, p0, np1, T, S, O, eT, eS, eO, zcut = _build_leg(
        kind, par, tb, zlo, zhi, beta2, lo_t, hi_t, nodes, du, want_err,
        pan, npan, merge_nodes, sigma, t_left, s_left)
    partial = not math.isnan(zcut)
    if partial:
        if sigma > 0:
            zhi, hi_t = zcut, False
        else:
            zlo, lo_t = zcut, False
    leg = _grow(leg, nleg + 1)
    lr = leg[nleg]
    lr[L_ZLO], lr[L_ZHI], lr[L_B2] = zlo, zhi, beta2
    lr[L_REG] = -1.0 if partial else r
    lr[L_P0], lr[L_P1] = p0, np1
    lr[L_T], lr[L_S], lr[L_O] = T, S, O
    lr[L_ET], lr[L_ES], lr[L_EO] = eT, eS, eO
    gl, _, _ = _g(kind, par, tb, zlo, beta2)
    gm, _, _ = _g(kind, par, tb, 0.5 * (zlo + zhi), beta2)
    gh, _, _ = _g(kind, par, tb, zhi, beta2)
    lr[L_NMAX] = math.sqrt(beta2 + max(gl, gm, gh, 0.0))
    lr[L_LOT] = 1.0 if lo_t else 0.0
    lr[L_HIT] = 1.0 if hi_t else 0.0
    return pan, np1, leg, nleg + 1, partial


@njit(cache=True, inline="always")
def _remember_leg(cache, ncache, z, sigma, beta2, r, start_turn, ze, is_turn, lid):
    """Add a cache row (:func:`_cached_leg`): this start leads to leg ``lid`` ending at ``ze``."""
    cache = _grow(cache, ncache + 1)
    cc = cache[ncache]
    cc[0], cc[1], cc[2], cc[3] = z, sigma, beta2, r
    cc[4] = 1.0 if start_turn else 0.0
    cc[5] = ze
    cc[6] = (lid + 1.0) if is_turn else -(lid + 1.0)
    return cache, ncache + 1


@njit(cache=True, inline="always")
def _next_leg(kind, par, tb, b, r, z, sigma, zface, beta2, beta, start_turn, h, hexit, s, max_length,
              nodes, du, want_err, merge_nodes, pan, npan, leg, nleg, cache, ncache):
    """The leg from height z going ``sigma``: to the next turning point (:func:`_find_turn`) or
    the horizontal face ``zface``, from the cache when this start was met before (legs of a
    bouncing beam repeat exactly), else integrated.

    Returns (far end, whether it is a turning point, leg index, whether the leg was cut short,
    pan, npan, leg, nleg, cache, ncache).
    """
    ze, is_turn, lid = _cached_leg(cache, ncache, z, sigma, beta2, r, start_turn)
    partial = False
    if lid < 0:
        ze, is_turn = _find_turn(kind, par, tb, beta2, z, sigma, zface, start_turn)
        if is_turn:
            ze = _snap_turn(cache, ncache, ze, beta2, r, b)
        zlo, zhi = min(z, ze), max(z, ze)
        lo_t = (start_turn if sigma > 0 else is_turn)
        hi_t = (is_turn if sigma > 0 else start_turn)
        lid = _find_leg(leg, nleg, zlo, zhi, beta2, r)
        if lid < 0:
            t_left = (hexit - h) / beta if beta > 0.0 else np.inf
            pan, npan, leg, nleg, partial = _new_leg(kind, par, tb, r, zlo, zhi, beta2, lo_t, hi_t, sigma,
                                                     t_left, max_length - s, nodes, du, want_err,
                                                     merge_nodes, pan, npan, leg, nleg)
            lid = nleg - 1
        if not partial:
            cache, ncache = _remember_leg(cache, ncache, z, sigma, beta2, r, start_turn, ze, is_turn, lid)
    return ze, is_turn, lid, partial, pan, npan, leg, nleg, cache, ncache


@njit(cache=True, inline="always")
def _leg_end(kind, par, tb, pan, lr, sigma, beta, h, hexit, s, max_length, partial, ze):
    """Where the ray leaves leg ``lr`` (entered at its z_lo end for ``sigma`` > 0, else at z_hi,
    horizontal distance h travelled in the box): its far end, a vertical face or ``max_length``.

    Returns (mode: 0 the whole leg, 1 a vertical face, 2 cut at max_length; z there; dT, dS, dO
    travelled on the leg; the cumulative (T, S, O) from z_lo where the ray entered it).
    """
    T, S, O = lr[L_T], lr[L_S], lr[L_O]
    if sigma > 0:
        cT0, cS0, cO0 = 0.0, 0.0, 0.0
    else:
        cT0, cS0, cO0 = T, S, O
    mode = 0
    zend = ze
    # cumulative integrals (from z_lo) at the leg's far end
    if sigma > 0:
        cT, cS, cO = T, S, O
    else:
        cT, cS, cO = 0.0, 0.0, 0.0
    dT = abs(cT - cT0)
    dS = abs(cS - cS0)
    face = beta > 0.0 and h + beta * dT >= hexit
    if partial and not face and not s + dS > max_length:
        # the ray ends inside a cut leg by construction: only rounding at the
        # budget's edge can hide which end it reaches first
        rt = beta * dT / (hexit - h) if beta > 0.0 and hexit > h else 0.0
        face = rt >= dS / (max_length - s)
    if face:
        mode = 1
        dT = (hexit - h) / beta
        zend, cT, cS, cO = _leg_invert(kind, par, tb, pan, lr, 0, cT0 + sigma * dT)
        dS = abs(cS - cS0)
    if s + dS > max_length or (partial and mode == 0):
        mode = 2
        dS = max_length - s
        zend, cT, cS, cO = _leg_invert(kind, par, tb, pan, lr, 1, cS0 + sigma * dS)
        dT = abs(cT - cT0)
    dO = abs(cO - cO0)
    if mode == 1:
        dS = abs(cS - cS0)
    return mode, zend, dT, dS, dO, cT0, cS0, cO0


@njit(cache=True)
def _curved_piece(pie, npie, r, m, s, dS, opl, dO, w, lr, hx, hy, z, ex, ey, beta, lid, sigma, zend, cT0, cS0,
                  cO0):
    """Record the stretch of leg ``lid`` travelled from height z (horizontal position (hx, hy))
    to ``zend`` as row npie; returns pie."""
    pie = _piece_row(pie, npie, 1.0, r, m, s, s + dS, opl, opl + dO, w, lr[L_NMAX] * lr[L_ET] + lr[L_ES])
    q = pie[npie]
    q[Q_HX] = hx
    q[Q_HY] = hy
    q[Q_ZS] = z
    q[Q_EX], q[Q_EY], q[Q_BETA] = ex, ey, beta
    q[Q_LEG] = lid
    q[Q_SIG] = sigma
    q[Q_ZE] = zend
    q[Q_CT], q[Q_CS], q[Q_CO] = cT0, cS0, cO0
    return pie


@njit(cache=True, inline="always")
def _curved_step(b, r, m, kind, par, tb, P, p, pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, w,
                 max_length, nodes, du, want_err, max_legs, merge_nodes, nlegs_used):
    """The ray through graded box r (bounds b) from P with momentum p: legs joined at turning
    points, to a face of the box (P ends on it, p is the momentum there) or to ``max_length``.

    beta = |(p_x, p_y)| and the horizontal direction are invariant; p_z = +-sqrt(g) follows.
    Returns (pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, status, axis,
    side): status -1 while the ray goes on.
    """
    beta2 = p[0] * p[0] + p[1] * p[1]
    beta = math.sqrt(beta2)
    if beta > 0.0:
        ex, ey = p[0] / beta, p[1] / beta
    else:
        ex, ey = 1.0, 0.0
    hexit, hax, hside = _horizontal_exit(b, P, beta, ex, ey)
    hx0, hy0 = P[0], P[1]
    z = P[2]
    h = 0.0
    g0, _, dg0 = _g(kind, par, tb, z, beta2)
    sigma = 1.0 if p[2] > 0.0 else (-1.0 if p[2] < 0.0 else 0.0)
    start_turn = False
    if g0 <= 0.0 or sigma == 0.0:
        start_turn = True
        sigma = 1.0 if dg0 > 0.0 else (-1.0 if dg0 < 0.0 else 0.0)
    if sigma == 0.0:
        pie, npie, s, opl, status = _level_step(b, r, m, P, p, pie, npie, s, opl, w, math.sqrt(g0 + beta2), ex,
                                                ey, hexit, hax, hside, max_length)
        return pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, status, hax, hside
    zero_legs = 0
    while True:
        nlegs_used += 1
        if nlegs_used > max_legs:
            return pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, ST_MAX_LEGS, -1, 0
        if zero_legs > 2:
            # turning back and forth on the spot: no direction lets the ray move
            return pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, ST_STUCK, -1, 0
        zface = b[5] if sigma > 0 else b[4]
        ze, is_turn, lid, partial, pan, npan, leg, nleg, cache, ncache = _next_leg(
            kind, par, tb, b, r, z, sigma, zface, beta2, beta, start_turn, h, hexit, s, max_length, nodes, du,
            want_err, merge_nodes, pan, npan, leg, nleg, cache, ncache)
        lr = leg[lid]
        mode, zend, dT, dS, dO, cT0, cS0, cO0 = _leg_end(kind, par, tb, pan, lr, sigma, beta, h, hexit, s,
                                                         max_length, partial, ze)
        if dS > 0.0 or mode != 0:
            pie = _curved_piece(pie, npie, r, m, s, dS, opl, dO, w, lr, hx0 + ex * h, hy0 + ey * h, z, ex, ey,
                                beta, lid, sigma, zend, cT0, cS0, cO0)
            npie += 1
        s += dS
        opl += dO
        h = hexit if mode == 1 else h + beta * dT
        if mode == 2:
            P[0], P[1], P[2] = hx0 + ex * h, hy0 + ey * h, zend
            return pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, ST_MAX_LENGTH, -1, 0
        if mode == 1:
            P[0], P[1], P[2] = hx0 + ex * h, hy0 + ey * h, zend
            P[hax] = b[2 * hax + 1] if hside > 0 else b[2 * hax]
            ge, _, _ = _g(kind, par, tb, zend, beta2)
            p[0], p[1] = beta * ex, beta * ey
            p[2] = sigma * math.sqrt(max(ge, 0.0))
            return pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, -1, hax, hside
        zero_legs = zero_legs + 1 if dS == 0.0 else 0
        z = ze
        if is_turn:
            sigma = -sigma
            start_turn = True
            continue
        P[0], P[1], P[2] = hx0 + ex * h, hy0 + ey * h, zface
        ge, _, _ = _g(kind, par, tb, zface, beta2)
        # keep the horizontal momentum bitwise: beta is invariant across z faces
        p[2] = sigma * math.sqrt(max(ge, 0.0))
        return pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, -1, 2, (1 if sigma > 0 else -1)


@njit(cache=True, inline="always")
def _exit_event(e, P, r, n1, w, s, opl, ax, side):
    """Fill event row e: the ray leaves the world from box r at P."""
    e[E_X], e[E_Y], e[E_Z] = P[0], P[1], P[2]
    e[E_KIND] = EXIT
    e[E_RF], e[E_RT] = r, -1
    e[E_N1], e[E_N2] = n1, n1
    e[E_R], e[E_T] = 0.0, 1.0
    e[E_WIN], e[E_W] = w, w
    e[E_S], e[E_OPL] = s, opl
    e[E_AX], e[E_AY], e[E_AZ], e[E_AW] = 0.0, 0.0, 0.0, 0.0
    e[E_AXIS], e[E_SIDE] = ax, side


@njit(cache=True, inline="always")
def _interface_event(e, P, p, ax, side, r, rt, n1sq, n2sq, w, s, opl, frac_s, policy):
    """Snell and Fresnel at the face (normal ``ax``) from box r into box rt at P: fill event row e
    and turn p into the momentum of the branch followed (``policy``; TIR reflects).

    The tangential momentum is kept exactly, the normal one is sqrt(n2^2 - p_t^2) on
    transmission.  Returns (the box the ray goes on in, its weight).
    """
    n1, n2 = math.sqrt(n1sq), math.sqrt(n2sq)
    pa = p[ax]
    pt2 = 0.0
    for i in range(3):
        if i != ax:
            pt2 += p[i] * p[i]
    pm = math.sqrt(pt2 + pa * pa)
    cos_i = abs(pa) / pm
    R, cos_t = reflectance(n1, n2, cos_i, frac_s)
    _, _, Ts, Tp, _ = fresnel(n1, n2, cos_i)
    e[E_X], e[E_Y], e[E_Z] = P[0], P[1], P[2]
    e[E_RF], e[E_RT] = r, rt
    e[E_N1], e[E_N2] = n1, n2
    e[E_WIN] = w
    e[E_S], e[E_OPL] = s, opl
    e[E_AXIS], e[E_SIDE] = ax, side
    if cos_t < 0.0:
        e[E_KIND] = TIR
        e[E_R], e[E_T] = 1.0, 0.0
        e[E_AX], e[E_AY], e[E_AZ], e[E_AW] = 0.0, 0.0, 0.0, 0.0
        p[ax] = -pa
    else:
        T = frac_s * Ts + (1.0 - frac_s) * Tp
        pat = math.copysign(math.sqrt(max(n2sq - pt2, 0.0)), pa)
        take_reflect = policy == 2 or (policy == 0 and R > T)
        e[E_R], e[E_T] = R, T
        if take_reflect:
            e[E_KIND] = REFLECT
            alt_w = w * T
            w = w * R
            alt_pm = math.sqrt(pt2 + pat * pat)
            for i in range(3):
                e[E_AX + i] = (pat if i == ax else p[i]) / alt_pm
            p[ax] = -pa
        else:
            e[E_KIND] = REFRACT
            alt_w = w * R
            w = w * T
            for i in range(3):
                e[E_AX + i] = (-pa if i == ax else p[i]) / pm
            p[ax] = pat
            r = rt
        e[E_AW] = alt_w
    e[E_W] = w
    return r, w


@njit(cache=True)
def _trace_kernel(boxes, box_medium, kinds, pars, tab, off, origin, direction, r0, w0, s0, opl0,
                  frac_s, policy, max_events, max_length, nodes, du, want_err, max_legs, merge_nodes):
    """Trace one ray: box by box, a straight or a curved step to the box's face, then the face's
    event, until the ray leaves the world or a limit is met.

    Returns (status, pieces, events, legs, panels, s, opl, weight, legs used), the tables packed
    as :mod:`.layout` describes.
    """
    pie = np.empty((32, NPIEC))
    npie = np.int64(0)
    ev = np.empty((min(max_events, 64) + 1, NEVC))
    nev = 0
    leg = np.empty((8, NLEGC))
    nleg = 0
    pan = np.empty((64, NPANC))  # grown per leg to its cell count
    npan = np.int64(0)
    cache = np.empty((16, 7))   # z_start, sigma, beta2, region, start_turn, z_end / is_turn, leg
    ncache = 0
    P = origin.copy()
    r = _region_of(boxes, P) if r0 < 0 else r0
    s = s0
    opl = opl0
    w = w0
    if r < 0:
        return ST_STUCK, pie[:0], ev[:0], leg[:0], pan[:0], s, opl, w, 0
    m = box_medium[r]
    nd = math.sqrt(direction[0] ** 2 + direction[1] ** 2 + direction[2] ** 2)
    n_or = math.sqrt(_n2_at(kinds, pars, tab, off, m, P[2]))
    p = np.empty(3)
    for i in range(3):
        p[i] = n_or * direction[i] / nd
    status = -1
    nlegs_used = 0
    while status < 0:
        m = box_medium[r]
        kind = kinds[m]
        if kind == _HOM:
            pie, npie, s, opl, status, ax, side = _straight_step(boxes, r, m, kinds, pars, tab, off, P, p, pie,
                                                                 npie, s, opl, w, max_length)
        else:
            (pie, npie, leg, nleg, pan, npan, cache, ncache, s, opl, nlegs_used, status, ax,
             side) = _curved_step(boxes[r], r, m, kind, pars[m], tab[off[m]:off[m + 1]], P, p, pie, npie, leg,
                                  nleg, pan, npan, cache, ncache, s, opl, w, max_length, nodes, du, want_err,
                                  max_legs, merge_nodes, nlegs_used)
        if status >= 0:
            break
        # ---------------------------------------------------------- the face
        rt = _region_after(boxes, P, ax, side)
        ev = _grow(ev, nev + 1)
        if rt < 0:
            n1 = math.sqrt(_n2_at(kinds, pars, tab, off, box_medium[r], P[2]))
            _exit_event(ev[nev], P, r, n1, w, s, opl, ax, side)
            nev += 1
            status = ST_EXIT
            break
        n1sq = _n2_at(kinds, pars, tab, off, box_medium[r], P[2])
        n2sq = _n2_at(kinds, pars, tab, off, box_medium[rt], P[2])
        if n1sq == n2sq:
            r = rt   # no optical interface (air to air)
            continue
        if nev >= max_events:
            status = ST_MAX_EVENTS
            break
        r, w = _interface_event(ev[nev], P, p, ax, side, r, rt, n1sq, n2sq, w, s, opl, frac_s, policy)
        nev += 1
    return status, pie[:npie], ev[:nev], leg[:nleg], pan[:npan], s, opl, w, nlegs_used


# --------------------------------------------------------------------------- Numba: evaluation


@njit(cache=True)
def _eval_kernel(pie, leg, pan, kinds, pars, tab, off, svals, pos, dirs, opls):
    """Exact position, unit direction and OPL at arc lengths ``svals``."""
    npie = pie.shape[0]
    for k in range(svals.shape[0]):
        sq = svals[k]
        lo, hi = 0, npie - 1
        while lo < hi:   # last piece starting at or before sq
            mid = (lo + hi + 1) // 2
            if pie[mid, Q_S0] <= sq:
                lo = mid
            else:
                hi = mid - 1
        q = pie[lo]
        ds = sq - q[Q_S0]
        if ds < 0.0:
            ds = 0.0
        if ds > q[Q_S1] - q[Q_S0]:
            ds = q[Q_S1] - q[Q_S0]
        if q[Q_KIND] == 0.0:
            pos[k, 0] = q[Q_X] + ds * q[Q_DX]
            pos[k, 1] = q[Q_Y] + ds * q[Q_DY]
            pos[k, 2] = q[Q_Z] + ds * q[Q_DZ]
            dirs[k, 0], dirs[k, 1], dirs[k, 2] = q[Q_DX], q[Q_DY], q[Q_DZ]
            opls[k] = q[Q_O0] + q[Q_N] * ds
            continue
        m = int(q[Q_MED])
        tb = tab[off[m]:off[m + 1]]
        lr = leg[int(q[Q_LEG])]
        sig = q[Q_SIG]
        z, cT, cS, cO = _leg_invert(kinds[m], pars[m], tb, pan, lr, 1, q[Q_CS] + sig * ds)
        hh = q[Q_BETA] * abs(cT - q[Q_CT])
        pos[k, 0] = q[Q_HX] + q[Q_EX] * hh
        pos[k, 1] = q[Q_HY] + q[Q_EY] * hh
        pos[k, 2] = z
        g, n2, dg = _g(kinds[m], pars[m], tb, z, lr[L_B2])
        n = math.sqrt(n2)
        pz = math.sqrt(max(g, 0.0))
        if g <= 0.0 or (lr[L_HIT] == 1.0 and z == lr[L_ZHI]) or (lr[L_LOT] == 1.0 and z == lr[L_ZLO]):
            pz = 0.0
        dirs[k, 0] = q[Q_BETA] * q[Q_EX] / n
        dirs[k, 1] = q[Q_BETA] * q[Q_EY] / n
        dirs[k, 2] = sig * pz / n
        opls[k] = q[Q_O0] + abs(cO - q[Q_CO])


@njit(cache=True)
def _xy_at_z_kernel(q, leg, pan, kinds, pars, tab, off, zs, out):
    m = int(q[Q_MED])
    tb = tab[off[m]:off[m + 1]]
    lr = leg[int(q[Q_LEG])]
    for k in range(zs.shape[0]):
        cT, _, _ = _leg_at_z(kinds[m], pars[m], tb, pan, lr, zs[k])
        hh = q[Q_BETA] * abs(cT - q[Q_CT])
        out[k, 0] = q[Q_HX] + q[Q_EX] * hh
        out[k, 1] = q[Q_HY] + q[Q_EY] * hh


@njit(cache=True, parallel=True)
def _many_kernel(boxes, box_medium, kinds, pars, tab, off, O, D, w0, frac_s, policy, max_events,
                 max_length, nodes, du, want_err, max_legs, merge_nodes, S, end, end_dir, length, opl,
                 weight, status, err, pts):
    """Rays in parallel (one per thread at a time): trace, then evaluate the end and S[i]."""
    m = S.shape[1]
    for i in prange(O.shape[0]):
        st, pie, ev, leg, pan, s, o, w, nl = _trace_kernel(
            boxes, box_medium, kinds, pars, tab, off, O[i], D[i], -1, w0, 0.0, 0.0, frac_s, policy,
            max_events, max_length, nodes, du, want_err, max_legs, merge_nodes)
        status[i] = st
        length[i] = s
        opl[i] = o
        weight[i] = w
        e = 0.0
        for k in range(pie.shape[0]):
            e += pie[k, Q_ERR]
        err[i] = e
        if pie.shape[0] == 0:
            end[i, :] = np.nan
            end_dir[i, :] = np.nan
            pts[i] = np.nan
            continue
        sv = np.empty(m + 1)
        sv[0] = s
        for k in range(m):
            sv[k + 1] = min(max(S[i, k], 0.0), s)
        pos = np.empty((m + 1, 3))
        dirs = np.empty((m + 1, 3))
        opls = np.empty(m + 1)
        _eval_kernel(pie, leg, pan, kinds, pars, tab, off, sv, pos, dirs, opls)
        end[i, :] = pos[0]
        end_dir[i, :] = dirs[0]
        pts[i] = pos[1:]
