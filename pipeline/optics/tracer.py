"""Curved-ray tracer: the ray equations of the seed, integrated through a scene of boxes.

Rays obey dx/ds = omega, d omega/ds = (grad n - (omega . grad n) omega)/n (DESIGN.md "Physics").
We integrate the equivalent optical-momentum form of Sharma et al. (Appl. Opt. 21, 1982):

    dx/dt = p,   dp/dt = grad(n^2 / 2),   p = n omega,   ds = |p| dt,

which is smooth, needs no normalisation of omega, and makes Snell's law at a planar interface a
statement about p alone (its tangential part is continuous). The state also carries the arc length
s and the optical path length (OPL, integral of n ds). The equivalence of both forms is tested
(tests/test_tracer.py) against scipy's ``solve_ivp`` on the omega form.

Integrators: fixed-step classical RK4 and adaptive Dormand-Prince 5(4) with error control
(Dormand & Prince, J. Comput. Appl. Math. 6, 1980; coefficients from Hairer, Norsett & Wanner,
Solving ODEs I, Table 5.2). Interfaces: a step that leaves the current box is cut back to the
exact crossing by Newton iteration on the step size (the crossing is found to ~1e-14 m), then Snell
refraction, Fresnel reflectance (``pipeline.physics.fresnel``) or total internal reflection is applied.
At a Fresnel split the ray follows one branch chosen by a policy and records the other one in its
event list, so that :func:`trace_branches` can trace both ("Trace both branches wherever Fresnel
splits a beam", DESIGN.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np
from numba import njit

from ..physics import medium as md
from ..physics.fresnel import reflectance
from .scene import Scene

# ---- event table columns
EV_X, EV_Y, EV_Z, EV_TYPE, EV_FROM, EV_TO, EV_AXIS, EV_N1, EV_N2, EV_R, EV_T, EV_W = range(12)
EV_S, EV_ADX, EV_ADY, EV_ADZ, EV_AW, EV_AREG, EV_OPL, EV_TAU = range(12, 20)
EV_FIELDS = 20
EVENT_REFRACT, EVENT_REFLECT, EVENT_TIR, EVENT_EXIT = 1, 2, 3, 4
EVENT_NAMES = {EVENT_REFRACT: "refract", EVENT_REFLECT: "reflect", EVENT_TIR: "tir", EVENT_EXIT: "exit"}

# ---- termination status
LEFT_WORLD, MAX_LENGTH, MAX_EVENTS, MAX_POINTS, MAX_STEPS, MAX_DEPTH = 0, 1, 2, 3, 4, 5
STATUS_NAMES = {LEFT_WORLD: "left_world", MAX_LENGTH: "max_length", MAX_EVENTS: "max_events",
                MAX_POINTS: "max_points", MAX_STEPS: "max_steps", MAX_DEPTH: "max_depth"}

# ---- branch policies at a Fresnel split
DOMINANT, TRANSMIT, REFLECT, RANDOM = 0, 1, 2, 3
POLICIES = {"dominant": DOMINANT, "transmit": TRANSMIT, "reflect": REFLECT, "random": RANDOM}

# ---- options vector
O_METHOD, O_H, O_RTOL, O_ATOL, O_SMAX, O_MAXEV, O_POLICY, O_FRACS, O_MAXSTEPS, O_RECORD, O_TAUMAX = range(11)
N_OPTS = 11
RK4, DP45 = 0, 1

_NUDGE = 1e-9  # m: how far past a face we probe to find the region a ray enters
_TOL_PLANE = 1e-14  # m: accuracy of a located crossing

# Dormand-Prince 5(4) tableau (Hairer, Norsett & Wanner, Table 5.2).
_A21 = 1.0 / 5.0
_A31, _A32 = 3.0 / 40.0, 9.0 / 40.0
_A41, _A42, _A43 = 44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0
_A51, _A52, _A53, _A54 = 19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0
_A61, _A62, _A63, _A64, _A65 = 9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0
_B1, _B3, _B4, _B5, _B6 = 35.0 / 384.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0
# error coefficients: b(5th) - b(4th)
_E1 = 35.0 / 384.0 - 5179.0 / 57600.0
_E3 = 500.0 / 1113.0 - 7571.0 / 16695.0
_E4 = 125.0 / 192.0 - 393.0 / 640.0
_E5 = -2187.0 / 6784.0 + 92097.0 / 339200.0
_E6 = 11.0 / 84.0 - 187.0 / 2100.0
_E7 = -1.0 / 40.0

NY = 9  # state: x, y, z, px, py, pz, s, opl, t (the Sharma parameter, for exact comparisons)


# The state is a 9-tuple of floats, not an array: Numba keeps tuples in registers, which makes a
# step about 3x faster than the same arithmetic on small arrays (measured: 80 vs 260 ns per RK4
# step on the sucrose spline).
@njit(cache=True, inline="always", error_model="numpy")
def _rhs(kind, par, tab, y):
    if kind == md.STRATIFIED:
        # the sucrose tank's medium, inlined: n2_half_grad's general evaluator (3D branches) is
        # not inlined and costs ~25 ns a call; same formulas as its STRATIFIED branch, same bits
        n, dn = md._spline_n(par, tab, y[2])
        n2, gx, gy, gz = n * n, 0.0, 0.0, n * dn
    else:
        n2, gx, gy, gz = md.n2_half_grad(kind, par, tab, y[0], y[1], y[2])
    # ds/dt = |p|; dOPL/dt = n |p| = n^2 on the exact solution (|p| = n), which saves a sqrt
    return (y[3], y[4], y[5], gx, gy, gz, math.sqrt(y[3] * y[3] + y[4] * y[4] + y[5] * y[5]), n2, 1.0)


@njit(cache=True, inline="always", error_model="numpy")
def _lin(y, h, a1, k1, a2, k2, a3, k3, a4, k4, a5, k5, a6, k6):
    """y + h * sum_j a_j k_j for 9-tuples (unused terms get a_j = 0 and fold away)."""
    return (
        y[0] + h * (a1 * k1[0] + a2 * k2[0] + a3 * k3[0] + a4 * k4[0] + a5 * k5[0] + a6 * k6[0]),
        y[1] + h * (a1 * k1[1] + a2 * k2[1] + a3 * k3[1] + a4 * k4[1] + a5 * k5[1] + a6 * k6[1]),
        y[2] + h * (a1 * k1[2] + a2 * k2[2] + a3 * k3[2] + a4 * k4[2] + a5 * k5[2] + a6 * k6[2]),
        y[3] + h * (a1 * k1[3] + a2 * k2[3] + a3 * k3[3] + a4 * k4[3] + a5 * k5[3] + a6 * k6[3]),
        y[4] + h * (a1 * k1[4] + a2 * k2[4] + a3 * k3[4] + a4 * k4[4] + a5 * k5[4] + a6 * k6[4]),
        y[5] + h * (a1 * k1[5] + a2 * k2[5] + a3 * k3[5] + a4 * k4[5] + a5 * k5[5] + a6 * k6[5]),
        y[6] + h * (a1 * k1[6] + a2 * k2[6] + a3 * k3[6] + a4 * k4[6] + a5 * k5[6] + a6 * k6[6]),
        y[7] + h * (a1 * k1[7] + a2 * k2[7] + a3 * k3[7] + a4 * k4[7] + a5 * k5[7] + a6 * k6[7]),
        y[8] + h * (a1 * k1[8] + a2 * k2[8] + a3 * k3[8] + a4 * k4[8] + a5 * k5[8] + a6 * k6[8]),
    )


@njit(cache=True, error_model="numpy")
def _rk4_step(kind, par, tab, y, h):
    k1 = _rhs(kind, par, tab, y)
    k2 = _rhs(kind, par, tab, _lin(y, h, 0.5, k1, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1))
    k3 = _rhs(kind, par, tab, _lin(y, h, 0.5, k2, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1))
    k4 = _rhs(kind, par, tab, _lin(y, h, 1.0, k3, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1))
    s = 1.0 / 6.0
    return _lin(y, h, s, k1, 2 * s, k2, 2 * s, k3, s, k4, 0.0, k1, 0.0, k1)


@njit(cache=True, error_model="numpy")
def _dp45_step(kind, par, tab, y, h, rtol, atol):
    """One Dormand-Prince step: (5th-order solution, scaled RMS error of the embedded estimate)."""
    k1 = _rhs(kind, par, tab, y)
    k2 = _rhs(kind, par, tab, _lin(y, h, _A21, k1, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1))
    k3 = _rhs(kind, par, tab, _lin(y, h, _A31, k1, _A32, k2, 0.0, k1, 0.0, k1, 0.0, k1, 0.0, k1))
    k4 = _rhs(kind, par, tab, _lin(y, h, _A41, k1, _A42, k2, _A43, k3, 0.0, k1, 0.0, k1, 0.0, k1))
    k5 = _rhs(kind, par, tab, _lin(y, h, _A51, k1, _A52, k2, _A53, k3, _A54, k4, 0.0, k1, 0.0, k1))
    k6 = _rhs(kind, par, tab, _lin(y, h, _A61, k1, _A62, k2, _A63, k3, _A64, k4, _A65, k5, 0.0, k1))
    yn = _lin(y, h, _B1, k1, 0.0, k2, _B3, k3, _B4, k4, _B5, k5, _B6, k6)
    k7 = _rhs(kind, par, tab, yn)
    zero = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    e = _lin(zero, h, _E1, k1, _E3, k3, _E4, k4, _E5, k5, _E6, k6, _E7, k7)
    err = 0.0
    for i in range(6):  # position and momentum decide the step; s and OPL follow them
        sc = atol + rtol * max(abs(y[i]), abs(yn[i]))
        err += (e[i] / sc) ** 2
    return yn, math.sqrt(err / 6.0)


@njit(cache=True, error_model="numpy")
def _step(method, kind, par, tab, y, h, rtol, atol):
    if method == RK4:
        return _rk4_step(kind, par, tab, y, h), 0.0
    return _dp45_step(kind, par, tab, y, h, rtol, atol)


@njit(cache=True, inline="always", error_model="numpy")
def _inside(boxes, b, x, y, z):
    return (boxes[b, 0] <= x <= boxes[b, 1] and boxes[b, 2] <= y <= boxes[b, 3]
            and boxes[b, 4] <= z <= boxes[b, 5])


@njit(cache=True, error_model="numpy")
def locate(boxes, x, y, z):
    """First box (priority order) containing the point, or -1."""
    for b in range(boxes.shape[0]):
        if _inside(boxes, b, x, y, z):
            return b
    return -1


@njit(cache=True, error_model="numpy")
def _in_region(boxes, region, x, y, z):
    if not _inside(boxes, region, x, y, z):
        return False
    for c in range(region):
        if (boxes[c, 0] < x < boxes[c, 1] and boxes[c, 2] < y < boxes[c, 3]
                and boxes[c, 4] < z < boxes[c, 5]):
            return False
    return True


@njit(cache=True, error_model="numpy")
def _straight_hit(boxes, region, x, d):
    """Distance along unit d to the next face where the region may change, its axis and plane."""
    tbest = np.inf
    abest = -1
    vbest = 0.0
    for a in range(3):
        if d[a] > 0.0:
            v = boxes[region, 2 * a + 1]
        elif d[a] < 0.0:
            v = boxes[region, 2 * a]
        else:
            continue
        t = (v - x[a]) / d[a]
        if t < tbest:
            tbest, abest, vbest = t, a, v
    if tbest < 0.0:
        tbest = 0.0
    for c in range(region):  # entering a box of higher priority
        t0, t1, ain = -np.inf, np.inf, -1
        miss = False
        for a in range(3):
            lo, hi = boxes[c, 2 * a], boxes[c, 2 * a + 1]
            if d[a] == 0.0:
                if not lo < x[a] < hi:
                    miss = True
                continue
            ta, tb = (lo - x[a]) / d[a], (hi - x[a]) / d[a]
            if ta > tb:
                ta, tb = tb, ta
            if ta > t0:
                t0, ain = ta, a
            t1 = min(t1, tb)
        if miss or ain < 0 or t1 <= t0 or t0 <= 1e-13 or t0 >= tbest:
            continue
        tbest, abest = t0, ain
        vbest = boxes[c, 2 * ain] if d[ain] > 0.0 else boxes[c, 2 * ain + 1]
    return tbest, abest, vbest


@njit(cache=True, error_model="numpy")
def _locate_crossing(method, kind, par, tab, y, h, yh, axis, value, rtol, atol):
    """Step size h* in (0, h] with x[axis](h*) == value: Newton on h, bisection-safeguarded.

    ``yh`` is the state after the full step h. Returns (h*, state at h*).
    """
    g0 = y[axis] - value
    g1 = yh[axis] - value
    lo, hi = 0.0, h
    hs = h * g0 / (g0 - g1) if g0 != g1 else 0.5 * h
    yn = yh
    for _ in range(60):
        yn, _e = _step(method, kind, par, tab, y, hs, rtol, atol)
        g = yn[axis] - value
        if abs(g) < _TOL_PLANE:
            break
        if (g > 0.0) == (g0 > 0.0):
            lo = hs
        else:
            hi = hs
        dg = yn[3 + axis]  # dx_axis/dt = p_axis
        hn = hs - g / dg if dg != 0.0 else 0.5 * (lo + hi)
        if not lo < hn < hi:
            hn = 0.5 * (lo + hi)
        if abs(hn - hs) <= 1e-17 * abs(h):
            break
        hs = hn
    return hs, yn


@njit(cache=True, error_model="numpy")
def _locate_length(method, kind, par, tab, y, h, yh, smax, rtol, atol):
    """Step size h* with s(h*) == smax; returns (h*, state at h*)."""
    lo, hi = 0.0, h
    hs = h * (smax - y[6]) / max(yh[6] - y[6], 1e-300)
    yn = yh
    for _ in range(60):
        yn, _e = _step(method, kind, par, tab, y, hs, rtol, atol)
        g = yn[6] - smax
        if abs(g) < _TOL_PLANE:
            break
        if g < 0.0:
            lo = hs
        else:
            hi = hs
        hn = hs - g / math.sqrt(yn[3] ** 2 + yn[4] ** 2 + yn[5] ** 2)  # ds/dt = |p|
        if not lo < hn < hi:
            hn = 0.5 * (lo + hi)
        hs = hn
    return hs, yn


@njit(cache=True, inline="always", error_model="numpy")
def _with(y, i, v):
    """The 9-tuple y with component i replaced by v."""
    return (v if i == 0 else y[0], v if i == 1 else y[1], v if i == 2 else y[2],
            v if i == 3 else y[3], v if i == 4 else y[4], v if i == 5 else y[5],
            v if i == 6 else y[6], v if i == 7 else y[7], v if i == 8 else y[8])


@njit(cache=True, inline="always", error_model="numpy")
def _splitmix(state):
    state[0] += np.uint64(0x9E3779B97F4A7C15)
    z = state[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, error_model="numpy")
def _record(y, w, tau, npts, pos, dirs, sarr, oarr, warr, tarr, targ, record):
    i = npts if record else 0
    if i >= pos.shape[0]:
        return False
    pn = math.sqrt(y[3] ** 2 + y[4] ** 2 + y[5] ** 2)
    for a in range(3):
        pos[i, a] = y[a]
        dirs[i, a] = y[3 + a] / pn
    sarr[i] = y[6]
    oarr[i] = y[7]
    warr[i] = w
    tarr[i] = tau
    targ[i] = y[8]
    return True


@njit(cache=True, error_model="numpy")
def trace_one(x0, d0, region, w0, s0, opl0, tau0, boxes, box_med, kinds, pars, tab, off, sigt,
              opts, rng, pos, dirs, sarr, oarr, warr, tarr, targ, ev):
    """Trace one ray; fill the polyline buffers and the event table.

    Returns (status, number of points, number of events, final region, integration steps). With
    opts[O_RECORD] == 0 only the final state is written, in row 0 of the buffers.
    """
    method = int(opts[O_METHOD])
    rtol, atol = opts[O_RTOL], opts[O_ATOL]
    smax_total = opts[O_SMAX]
    taumax = opts[O_TAUMAX]
    max_ev = min(int(opts[O_MAXEV]), ev.shape[0])
    policy = int(opts[O_POLICY])
    frac_s = opts[O_FRACS]
    max_steps = int(opts[O_MAXSTEPS])
    record = opts[O_RECORD] != 0.0
    y = np.empty(NY)  # the state between segments; curved segments step a tuple copy
    d = np.empty(3)
    w, tau = w0, tau0
    if region < 0:
        region = locate(boxes, x0[0], x0[1], x0[2])
    m = box_med[region]
    n2, _, _, _ = md.n2_half_grad(kinds[m], pars[m], tab[off[m]:off[m + 1]], x0[0], x0[1], x0[2])
    nd = math.sqrt(d0[0] ** 2 + d0[1] ** 2 + d0[2] ** 2)
    for a in range(3):
        y[a] = x0[a]
        y[3 + a] = math.sqrt(n2) * d0[a] / nd
    y[6], y[7], y[8] = s0, opl0, 0.0
    npts, nev, steps = 0, 0, 0
    h = opts[O_H]
    _record(y, w, tau, npts, pos, dirs, sarr, oarr, warr, tarr, targ, record)
    npts += 1
    status = LEFT_WORLD
    while True:
        m = box_med[region]
        kind, par, tabm = kinds[m], pars[m], tab[off[m]:off[m + 1]]
        axis = -1
        at_smax = False
        # Stop at the arc length limit, or where the optical depth reaches taumax (a photon's
        # sampled free flight), whichever comes first in this region.
        smax = smax_total
        depth_stop = False
        if sigt[m] > 0.0 and taumax < np.inf:
            s_tau = y[6] + (taumax - tau) / sigt[m]
            if s_tau < smax:
                smax, depth_stop = s_tau, True
        if kind == md.HOMOGENEOUS:
            n = par[0]
            pn = math.sqrt(y[3] ** 2 + y[4] ** 2 + y[5] ** 2)
            for a in range(3):
                d[a] = y[3 + a] / pn
            t, axis, vface = _straight_hit(boxes, region, y, d)
            if y[6] + t >= smax:
                t = smax - y[6]
                axis = -1
                at_smax = True
            for a in range(3):
                y[a] += t * d[a]
                y[3 + a] = n * d[a]
            y[6] += t
            y[7] += n * t
            y[8] += t / n
            tau += sigt[m] * t
            if axis >= 0:  # land exactly on the face
                y[axis] = vface
            steps += 1
        else:
            crossed = False
            yt = (y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8])
            while steps < max_steps:
                if method == DP45 and kind == md.STRATIFIED and abs(yt[5]) * h > par[1]:
                    # At most one spline cell of height per step: in the uniform liquid below or
                    # above a thin layer the error estimate sees no gradient at any stage, and an
                    # unbounded step would jump over the layer (issue 16: 0.11 m steps through a
                    # 0.36 mm layer, the ray rose to the surface instead of turning).
                    h = par[1] / abs(yt[5])
                yn, err = _step(method, kind, par, tabm, yt, h, rtol, atol)
                if method == DP45:
                    if err > 1.0:
                        h *= max(0.2, 0.9 * err ** -0.2)
                        continue
                    hnext = h * (min(5.0, 0.9 * err ** -0.2) if err > 0.0 else 5.0)
                else:
                    hnext = h
                steps += 1
                if yn[6] < smax and _in_region(boxes, region, yn[0], yn[1], yn[2]):
                    tau += sigt[m] * (yn[6] - yt[6])
                    yt = yn
                    h = hnext
                    if record:
                        for i in range(NY):
                            y[i] = yt[i]
                        if not _record(y, w, tau, npts, pos, dirs, sarr, oarr, warr, tarr, targ, record):
                            return MAX_POINTS, npts, nev, region, steps
                        npts += 1
                    continue
                # The step left the region or passed s_max: cut it back to the first event.
                hbest = h
                abest = -1
                vbest = 0.0
                ybest = yn
                for a in range(3):
                    for side in range(2):
                        v = boxes[region, 2 * a + side]
                        if (side == 0 and yn[a] < v) or (side == 1 and yn[a] > v):
                            hs, yc = _locate_crossing(method, kind, par, tabm, yt, h, yn, a, v, rtol, atol)
                            if hs < hbest:
                                hbest, abest, vbest, ybest = hs, a, v, yc
                for c in range(region):
                    if (boxes[c, 0] < yn[0] < boxes[c, 1] and boxes[c, 2] < yn[1] < boxes[c, 3]
                            and boxes[c, 4] < yn[2] < boxes[c, 5]):
                        for a in range(3):
                            for side in range(2):
                                v = boxes[c, 2 * a + side]
                                if (side == 0 and yt[a] <= v < yn[a]) or (side == 1 and yn[a] < v <= yt[a]):
                                    hs, yc = _locate_crossing(method, kind, par, tabm, yt, h, yn, a, v,
                                                              rtol, atol)
                                    if hs < hbest:
                                        hbest, abest, vbest, ybest = hs, a, v, yc
                if abest >= 0:
                    ybest = _with(ybest, abest, vbest)  # land exactly on the face
                if ybest[6] > smax:
                    hbest, ybest = _locate_length(method, kind, par, tabm, yt, hbest, ybest, smax,
                                                  rtol, atol)
                    abest = -1
                    at_smax = True
                tau += sigt[m] * (ybest[6] - yt[6])
                yt = ybest
                axis = abest
                crossed = True
                break
            for i in range(NY):
                y[i] = yt[i]
            if not crossed:
                status = MAX_STEPS
                break
        # ---- bookkeeping after a segment (straight) or a cut step (curved)
        if record:
            if not _record(y, w, tau, npts, pos, dirs, sarr, oarr, warr, tarr, targ, record):
                return MAX_POINTS, npts, nev, region, steps
            npts += 1
        if at_smax:
            status = MAX_DEPTH if depth_stop else MAX_LENGTH
            break
        if axis < 0:
            status = MAX_STEPS
            break
        pn = math.sqrt(y[3] ** 2 + y[4] ** 2 + y[5] ** 2)
        for a in range(3):
            d[a] = y[3 + a] / pn
        r2 = locate(boxes, y[0] + _NUDGE * d[0], y[1] + _NUDGE * d[1], y[2] + _NUDGE * d[2])
        if r2 < 0:
            if nev < max_ev:
                _event(ev, nev, y, EVENT_EXIT, region, -1, axis, 0.0, 0.0, 0.0, 0.0, w, d, 0.0, -1, tau)
                nev += 1
            status = LEFT_WORLD
            break
        m2 = box_med[r2]
        if m2 == box_med[region]:
            region = r2
            continue
        n1 = math.sqrt(md.n2_half_grad(kinds[m], pars[m], tab[off[m]:off[m + 1]], y[0], y[1], y[2])[0])
        n2v = math.sqrt(md.n2_half_grad(kinds[m2], pars[m2], tab[off[m2]:off[m2 + 1]], y[0], y[1], y[2])[0])
        if n1 == n2v:
            region = r2
            continue
        if nev >= max_ev:
            status = MAX_EVENTS
            break
        cos_i = abs(d[axis])
        R, cos_t = reflectance(n1, n2v, cos_i, frac_s)
        sgn = 1.0 if d[axis] > 0 else -1.0
        # reflected and transmitted directions (p tangential continuous: Snell's law)
        dr0, dr1, dr2 = d[0], d[1], d[2]
        if axis == 0:
            dr0 = -dr0
        elif axis == 1:
            dr1 = -dr1
        else:
            dr2 = -dr2
        if cos_t < 0.0:  # total internal reflection
            d[axis] = -d[axis]
            _event(ev, nev, y, EVENT_TIR, region, r2, axis, n1, n2v, 1.0, 0.0, w, d, 0.0, -1, tau)
            nev += 1
            for a in range(3):
                y[3 + a] = n1 * d[a]
            if record:  # the same point again, leaving with the reflected direction
                if not _record(y, w, tau, npts, pos, dirs, sarr, oarr, warr, tarr, targ, record):
                    return MAX_POINTS, npts, nev, region, steps
                npts += 1
            continue
        ratio = n1 / n2v
        dt = np.empty(3)
        for a in range(3):
            dt[a] = ratio * d[a]
        dt[axis] = sgn * cos_t
        T = 1.0 - R
        if policy == DOMINANT:
            take_reflect = R > T
        elif policy == TRANSMIT:
            take_reflect = False
        elif policy == REFLECT:
            take_reflect = True
        else:
            take_reflect = _splitmix(rng) < R
        stochastic = policy == RANDOM
        dr = np.empty(3)
        dr[0], dr[1], dr[2] = dr0, dr1, dr2
        if take_reflect:
            wa = 0.0 if stochastic else w * T
            if not stochastic:
                w *= R
            _event(ev, nev, y, EVENT_REFLECT, region, r2, axis, n1, n2v, R, T, w, dt, wa, r2, tau)
            for a in range(3):
                y[3 + a] = n1 * dr[a]
        else:
            wa = 0.0 if stochastic else w * R
            if not stochastic:
                w *= T
            _event(ev, nev, y, EVENT_REFRACT, region, r2, axis, n1, n2v, R, T, w, dr, wa, region, tau)
            for a in range(3):
                y[3 + a] = n2v * dt[a]
            region = r2
        nev += 1
        # The event's point is recorded twice: above with the direction that arrived, here with
        # the one that leaves (and the weight after the split), so that every segment of the
        # polyline has its own end tangents (cubic Hermite interpolation between the points).
        if record:
            if not _record(y, w, tau, npts, pos, dirs, sarr, oarr, warr, tarr, targ, record):
                return MAX_POINTS, npts, nev, region, steps
            npts += 1
        if w <= 0.0:
            break
    if not record:
        _record(y, w, tau, 0, pos, dirs, sarr, oarr, warr, tarr, targ, True)
        npts = 1
    elif npts > 0:
        warr[npts - 1] = w
    return status, npts, nev, region, steps


@njit(cache=True, inline="always", error_model="numpy")
def _event(ev, i, y, etype, rfrom, rto, axis, n1, n2, R, T, w, dalt, walt, ralt, tau):
    ev[i, EV_X] = y[0]
    ev[i, EV_Y] = y[1]
    ev[i, EV_Z] = y[2]
    ev[i, EV_TYPE] = etype
    ev[i, EV_FROM] = rfrom
    ev[i, EV_TO] = rto
    ev[i, EV_AXIS] = axis
    ev[i, EV_N1] = n1
    ev[i, EV_N2] = n2
    ev[i, EV_R] = R
    ev[i, EV_T] = T
    ev[i, EV_W] = w
    ev[i, EV_S] = y[6]
    ev[i, EV_ADX] = dalt[0]
    ev[i, EV_ADY] = dalt[1]
    ev[i, EV_ADZ] = dalt[2]
    ev[i, EV_AW] = walt
    ev[i, EV_AREG] = ralt
    ev[i, EV_OPL] = y[7]
    ev[i, EV_TAU] = tau


@njit(cache=True, parallel=True, error_model="numpy")
def _trace_many(x0s, d0s, regions, boxes, box_med, kinds, pars, tab, off, sigt, opts, seed,
                out_state, out_status, out_nev, out_steps):
    n = x0s.shape[0]
    for i in nb.prange(n):
        pos = np.empty((1, 3))
        dirs = np.empty((1, 3))
        s1 = np.empty(1)
        o1 = np.empty(1)
        w1 = np.empty(1)
        t1 = np.empty(1)
        g1 = np.empty(1)
        ev = np.empty((max(int(opts[O_MAXEV]), 1), EV_FIELDS))
        rng = np.empty(1, np.uint64)
        rng[0] = np.uint64(seed) * np.uint64(0x100000001B3) + np.uint64(i)
        st, npts, nev, reg, nsteps = trace_one(x0s[i], d0s[i], regions[i], 1.0, 0.0, 0.0, 0.0, boxes, box_med,
                                       kinds, pars, tab, off, sigt, opts, rng, pos, dirs, s1, o1, w1,
                                       t1, g1, ev)
        for a in range(3):
            out_state[i, a] = pos[0, a]
            out_state[i, 3 + a] = dirs[0, a]
        out_state[i, 6] = s1[0]
        out_state[i, 7] = o1[0]
        out_state[i, 8] = w1[0]
        out_state[i, 9] = t1[0]
        out_status[i] = st
        out_nev[i] = nev
        out_steps[i] = nsteps


# --------------------------------------------------------------------------- Python API


@dataclass
class TraceSettings:
    """How to integrate a ray (see ``tracer`` in configs/schema.json)."""

    method: str = "dp45"
    step: float = 2e-4
    rtol: float = 1e-10
    atol: float = 1e-12
    max_length: float = 3.0
    max_events: int = 200
    max_points: int = 200_000
    max_steps: int = 50_000_000
    policy: str = "dominant"
    frac_s: float = 0.5
    min_branch_weight: float = 0.01
    max_branches: int = 64

    def options(self, record: bool = True) -> np.ndarray:
        """The options vector of the Numba kernels."""
        o = np.zeros(N_OPTS)
        o[O_METHOD] = RK4 if self.method == "rk4" else DP45
        o[O_H] = self.step
        o[O_RTOL], o[O_ATOL] = self.rtol, self.atol
        o[O_SMAX] = self.max_length
        o[O_MAXEV] = self.max_events
        o[O_POLICY] = POLICIES[self.policy]
        o[O_FRACS] = self.frac_s
        o[O_MAXSTEPS] = self.max_steps
        o[O_RECORD] = 1.0 if record else 0.0
        o[O_TAUMAX] = np.inf
        return o


def settings_from_config(cfg: dict) -> TraceSettings:
    """TraceSettings from a validated config (its ``tracer`` and ``laser`` sections)."""
    t = cfg["tracer"]
    return TraceSettings(method=t["method"], step=t["step"], rtol=t["rtol"], atol=t["atol"],
                         max_length=t["max_length"], max_events=t["max_events"],
                         max_points=t["max_points"], frac_s=cfg["laser"]["polarization_s"],
                         min_branch_weight=t["min_branch_weight"], max_branches=t["max_branches"])


@dataclass
class Path:
    """One traced ray (one Fresnel branch).

    Attributes
    ----------
    points, directions : ndarray (N, 3)
        Polyline of the ray and unit directions there (every accepted integration step in graded
        media; segment ends in homogeneous ones). An interface event (refraction, reflection,
        TIR) appears as two rows at the same point and arc length: the direction that arrived,
        then the direction that leaves, so the segment after the event starts with the right
        tangent; the zero-length segment between them carries no path.
    s, opl : ndarray (N,)
        Arc length and optical path length from the laser, m.
    weight : ndarray (N,)
        Product of the Fresnel factors of the branch so far.
    optical_depth : ndarray (N,)
        Integral of sigma_t ds; the transmittance is ``weight * exp(-optical_depth)``.
    events : ndarray (k, EV_FIELDS)
        Interface events (columns ``EV_*``).
    status : str
        Why tracing stopped (``left_world``, ``max_length``, ...).
    parent : int
        Index of the path this branch split from (-1 for the laser ray).
    region : int
        Box the ray ended in.
    t : ndarray (N,)
        Sharma's optical parameter (dt = ds/n) from the start of this branch.
    """

    points: np.ndarray
    directions: np.ndarray
    s: np.ndarray
    opl: np.ndarray
    weight: np.ndarray
    optical_depth: np.ndarray
    events: np.ndarray
    status: str
    parent: int = -1
    region: int = -1
    t: np.ndarray | None = None
    children: list = field(default_factory=list)

    @property
    def transmittance(self) -> np.ndarray:
        """Fresnel weight times exp(-optical depth) along the path."""
        return self.weight * np.exp(-self.optical_depth)

    def event_table(self) -> list[dict]:
        """Events as a list of dicts (for JSON and humans)."""
        out = []
        for e in self.events:
            out.append(dict(type=EVENT_NAMES[int(e[EV_TYPE])], position=e[EV_X:EV_Z + 1].tolist(),
                            region_from=int(e[EV_FROM]), region_to=int(e[EV_TO]), axis=int(e[EV_AXIS]),
                            n1=e[EV_N1], n2=e[EV_N2], R=e[EV_R], T=e[EV_T], weight=e[EV_W],
                            s=e[EV_S], opl=e[EV_OPL]))
        return out


def trace(scene: Scene, origin: np.ndarray, direction: np.ndarray, settings: TraceSettings | None = None,
          *, region: int = -1, weight: float = 1.0, s0: float = 0.0, opl0: float = 0.0,
          tau0: float = 0.0, seed: int = 0) -> Path:
    """Trace one ray through ``scene`` and return its path.

    Parameters
    ----------
    scene : Scene
        Boxes and media (``scene.tank_scene(cfg)``).
    origin, direction : array_like (3,)
        Start point, m, and direction (any length > 0).
    settings : TraceSettings
        Integrator, tolerances, limits and branch policy.
    region : int
        Box the ray starts in (-1: locate it; give it when starting on a face).
    weight, s0, opl0, tau0 : float
        Initial Fresnel weight, arc length, optical path and optical depth (for branches).

    Returns
    -------
    Path
    """
    settings = settings or TraceSettings()
    boxes, box_med, kinds, pars, tab, off, sigt = scene.packed()
    x0 = np.asarray(origin, float)
    d0 = np.asarray(direction, float)
    if region < 0 and locate(boxes, *x0) < 0:
        raise ValueError(f"ray origin {x0.tolist()} is outside the scene")
    cap = settings.max_points
    pos, dirs = np.empty((cap, 3)), np.empty((cap, 3))
    s, opl, w, tau, tpar = (np.empty(cap) for _ in range(5))
    ev = np.zeros((max(settings.max_events, 1), EV_FIELDS))
    rng = np.array([seed], np.uint64)
    status, npts, nev, reg, _ = trace_one(x0, d0, region, weight, s0, opl0, tau0, boxes, box_med, kinds,
                                       pars, tab, off, sigt, settings.options(True), rng, pos, dirs,
                                       s, opl, w, tau, tpar, ev)
    return Path(pos[:npts].copy(), dirs[:npts].copy(), s[:npts].copy(), opl[:npts].copy(),
                w[:npts].copy(), tau[:npts].copy(), ev[:nev].copy(), STATUS_NAMES[status], region=reg,
                t=tpar[:npts].copy())


def trace_branches(scene: Scene, origin: np.ndarray, direction: np.ndarray,
                   settings: TraceSettings | None = None) -> list[Path]:
    """Trace the laser ray and every Fresnel branch stronger than ``settings.min_branch_weight``.

    The first path follows ``settings.policy``; at each of its Fresnel splits the branch not
    taken (recorded in the event table) is traced as a new path, breadth first, until
    ``settings.max_branches`` paths exist. Weights of all branches at a split add up to the
    weight that arrived there.
    """
    settings = settings or TraceSettings()
    paths = [trace(scene, origin, direction, settings)]
    queue = [0]
    while queue and len(paths) < settings.max_branches:
        i = queue.pop(0)
        for e in paths[i].events:
            if e[EV_AW] < settings.min_branch_weight or e[EV_AREG] < 0:
                continue
            if len(paths) >= settings.max_branches:
                break
            child = trace(scene, e[EV_X:EV_Z + 1], e[EV_ADX:EV_ADZ + 1], settings,
                          region=int(e[EV_AREG]), weight=e[EV_AW], s0=e[EV_S], opl0=e[EV_OPL],
                          tau0=e[EV_TAU])
            child.parent = i
            paths[i].children.append(len(paths))
            paths.append(child)
            queue.append(len(paths) - 1)
    return paths


def trace_many(scene: Scene, origins: np.ndarray, directions: np.ndarray,
               settings: TraceSettings | None = None, seed: int = 0) -> dict:
    """Trace many rays in parallel (Numba prange) and return their final states.

    Returns
    -------
    dict
        ``position`` (N,3), ``direction`` (N,3), ``s``, ``opl``, ``weight``, ``optical_depth``
        (N,), ``status`` (N,) int, ``events`` (N,) number of interface events, ``steps`` (N,)
        integration steps taken.
    """
    settings = settings or TraceSettings()
    boxes, box_med, kinds, pars, tab, off, sigt = scene.packed()
    x0 = np.ascontiguousarray(np.atleast_2d(origins), float)
    d0 = np.ascontiguousarray(np.broadcast_to(np.atleast_2d(directions), x0.shape), float)
    regions = np.array([locate(boxes, *p) for p in x0], np.int64)
    if np.any(regions < 0):
        raise ValueError("some ray origins are outside the scene")
    st = np.empty((len(x0), 10))
    status = np.empty(len(x0), np.int64)
    nev = np.empty(len(x0), np.int64)
    steps = np.empty(len(x0), np.int64)
    _trace_many(x0, d0, regions, boxes, box_med, kinds, pars, tab, off, sigt,
                settings.options(False), seed, st, status, nev, steps)
    return dict(position=st[:, :3], direction=st[:, 3:6], s=st[:, 6], opl=st[:, 7], weight=st[:, 8],
                optical_depth=st[:, 9], status=status, events=nev, steps=steps)
