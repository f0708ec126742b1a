"""Camera rays by the exact solver, written as the curved-ray tracer's polyline.

The camera stage (:mod:`pipeline.render.render`) shades a camera ray from the polyline that
:func:`pipeline.optics.tracer.trace_one` records: points, unit directions, arc length, OPL,
Fresnel weight and optical depth, an interface event as two rows at the same point (the
direction that arrived, then the one that leaves).  In a scene of z-only media the exact
invariant solver (:func:`.kernel._trace_kernel`: Snell's invariant kept exactly, legs by
quadrature, turning points) gives the same ray without integration steps;
:func:`camera_polyline` turns its pieces into that polyline, so every consumer (the beam
gather, the background and the ray map) reads it unchanged.

Which points a curved piece gets (each one an inversion of the leg's quadrature, the costly
part, so only where a consumer needs them):

* its two ends (faces, turning points);
* the point where it crosses the plane y = ``plane_y`` (the laser's plane: the ray map's
  beam-plane hit is then a polyline point, exact, not a cubic Hermite interpolant's root);
* points every ``step`` of arc length (at most) where its y lies in [``band_lo``, ``band_hi``]
  (the photon grid's slab, plus the kernel: where the gather interpolates the chords; the
  interpolation error there is the RK4 polyline's at the same spacing).

Homogeneous boxes hold straight segments, recorded at their ends, as the tracer records them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .kernel import _eval_kernel, _trace_kernel
from .layout import (DEFAULT_DU, DEFAULT_NODES, L_B2, L_HIT, L_LOT, L_ZHI, L_ZLO, Q_BETA, Q_CO, Q_CS, Q_CT,
                     Q_DX, Q_DY, Q_DZ, Q_EX, Q_EY, Q_HX, Q_HY, Q_KIND, Q_LEG, Q_MED, Q_O0, Q_O1, Q_S0, Q_S1,
                     Q_SIG, Q_W, Q_X, Q_Y, Q_Z, Q_ZS, Z_ONLY_KINDS)
from .legs import _leg_invert
from .quadrature import _g

#: the camera rays' quadrature: Gauss-Legendre nodes per panel (the solver's default, exact to
#: rounding) and no error estimate (it doubles the work and the camera never reads it)
CAMERA_NODES = DEFAULT_NODES


def is_z_only(kinds: np.ndarray) -> bool:
    """Whether a packed scene's media (``Scene.packed()[2]``) all depend on z only, so that the
    exact solver can trace its rays (:mod:`pipeline.optics.stratified`)."""
    return bool(np.all(np.isin(np.asarray(kinds), Z_ONLY_KINDS)))


@njit(cache=True, inline="always")
def _put(i, x, y, z, dx, dy, dz, s, o, w, tau, P, D, sa, oa, wa, ta, tp):
    """Row i of the polyline (False when the buffers are full)."""
    if i >= P.shape[0]:
        return False
    P[i, 0], P[i, 1], P[i, 2] = x, y, z
    D[i, 0], D[i, 1], D[i, 2] = dx, dy, dz
    sa[i] = s
    oa[i] = o
    wa[i] = w
    ta[i] = tau
    tp[i] = 0.0  # Sharma's parameter: no consumer of a camera ray reads it
    return True


@njit(cache=True, inline="always")
def _curved_point_at_t(q, leg, pan, kinds, pars, tab, off, dT, X):
    """Position, unit direction, arc length and OPL on curved piece q after ray parameter dT
    (horizontal distance beta dT) into X[0:8]."""
    m = int(q[Q_MED])
    tb = tab[off[m]:off[m + 1]]
    lr = leg[int(q[Q_LEG])]
    sig = q[Q_SIG]
    z, cT, cS, cO = _leg_invert(kinds[m], pars[m], tb, pan, lr, 0, q[Q_CT] + sig * dT)
    hh = q[Q_BETA] * dT  # the horizontal motion is exact in the ray parameter
    g, n2, _ = _g(kinds[m], pars[m], tb, z, lr[L_B2])
    n = math.sqrt(n2)
    pz = math.sqrt(max(g, 0.0))
    if g <= 0.0 or (lr[L_HIT] == 1.0 and z == lr[L_ZHI]) or (lr[L_LOT] == 1.0 and z == lr[L_ZLO]):
        pz = 0.0
    X[0] = q[Q_HX] + q[Q_EX] * hh
    X[1] = q[Q_HY] + q[Q_EY] * hh
    X[2] = z
    X[3] = q[Q_BETA] * q[Q_EX] / n
    X[4] = q[Q_BETA] * q[Q_EY] / n
    X[5] = sig * pz / n
    X[6] = q[Q_S0] + abs(cS - q[Q_CS])
    X[7] = q[Q_O0] + abs(cO - q[Q_CO])


@njit(cache=True)
def camera_polyline(boxes, box_med, kinds, pars, tab, off, sigt, x0, d0, max_length, max_events, frac_s,
                    step, band_lo, band_hi, plane_y, P, D, sa, oa, wa, ta, tp):
    """Trace one ray exactly (dominant branch at every face) into the polyline buffers of
    :func:`pipeline.optics.tracer.trace_one` (module docstring).

    Returns (number of points, quadrature panels evaluated).  ``plane_y`` NaN: no plane point;
    ``band_lo`` > ``band_hi``: no interior points.
    """
    st, pie, ev, leg, pan, s_end, opl_end, w_end, nl = _trace_kernel(
        boxes, box_med, kinds, pars, tab, off, x0, d0, -1, 1.0, 0.0, 0.0, frac_s, 0, max_events, max_length,
        CAMERA_NODES, DEFAULT_DU, False, 100000, 0)
    npie = pie.shape[0]
    if npie == 0:
        n = 0
        if _put(0, x0[0], x0[1], x0[2], d0[0], d0[1], d0[2], 0.0, 0.0, 1.0, 0.0, P, D, sa, oa, wa, ta, tp):
            n = 1
        return n, pan.shape[0]
    X = np.empty(8)
    one = np.empty(1)
    pos, dirs, opls = np.empty((1, 3)), np.empty((1, 3)), np.empty(1)
    npts = 0
    tau = 0.0
    lx, ly, lz = np.nan, np.nan, np.nan  # the last direction recorded
    for k in range(npie):
        q = pie[k]
        m = int(q[Q_MED])
        sig_t = sigt[m]
        s0 = q[Q_S0]
        w = q[Q_W]
        curved = q[Q_KIND] == 1.0
        # the piece's start: a new row unless the ray goes on in the direction last recorded
        # (a face without an index jump, a turning point between two legs)
        if curved:  # (Q_HX, Q_HY, Q_ZS), p_z = +-sqrt(g) there: no inversion needed
            g, n2, _ = _g(kinds[m], pars[m], tab[off[m]:off[m + 1]], q[Q_ZS], q[Q_BETA] * q[Q_BETA])
            n = math.sqrt(n2)
            X[0], X[1], X[2] = q[Q_HX], q[Q_HY], q[Q_ZS]
            X[3], X[4] = q[Q_BETA] * q[Q_EX] / n, q[Q_BETA] * q[Q_EY] / n
            X[5] = q[Q_SIG] * math.sqrt(max(g, 0.0)) / n
            X[6], X[7] = s0, q[Q_O0]
        else:
            X[0], X[1], X[2] = q[Q_X], q[Q_Y], q[Q_Z]
            X[3], X[4], X[5] = q[Q_DX], q[Q_DY], q[Q_DZ]
            X[6], X[7] = s0, q[Q_O0]
        if npts == 0 or X[3] != lx or X[4] != ly or X[5] != lz:
            if not _put(npts, X[0], X[1], X[2], X[3], X[4], X[5], X[6], X[7], w, tau, P, D, sa, oa, wa, ta, tp):
                return npts, pan.shape[0]
            npts += 1
        # the piece's end: a straight piece's direction is its own, a curved one's from the
        # solver's evaluation at its arc length; the point is where the next piece starts (on
        # the face exactly, as the solver put it) or, for the last, the evaluation's
        if curved or k == npie - 1:
            one[0] = q[Q_S1]
            _eval_kernel(pie[k:k + 1], leg, pan, kinds, pars, tab, off, one, pos, dirs, opls)
        else:
            dirs[0, 0], dirs[0, 1], dirs[0, 2] = q[Q_DX], q[Q_DY], q[Q_DZ]
            opls[0] = q[Q_O1]
        if k < npie - 1:
            qn = pie[k + 1]
            if qn[Q_KIND] == 1.0:
                pos[0, 0], pos[0, 1], pos[0, 2] = qn[Q_HX], qn[Q_HY], qn[Q_ZS]
            else:
                pos[0, 0], pos[0, 1], pos[0, 2] = qn[Q_X], qn[Q_Y], qn[Q_Z]
        if curved:
            beta = q[Q_BETA]
            ex, ey = q[Q_EX], q[Q_EY]
            Tend = ((pos[0, 0] - q[Q_HX]) * ex + (pos[0, 1] - q[Q_HY]) * ey) / beta if beta > 0.0 else 0.0
            # interior points: the plane crossing, and every `step` inside the band
            t_plane = np.inf
            if beta > 0.0 and ey != 0.0 and plane_y == plane_y:
                t_plane = (plane_y - q[Q_HY]) / (ey * beta)
                if not 0.0 < t_plane < Tend:
                    t_plane = np.inf
            t_hit = t_plane
            ta_, tb_ = 0.0, -1.0
            if band_lo <= band_hi and beta > 0.0 and Tend > 0.0:
                if ey != 0.0:
                    t1 = (band_lo - q[Q_HY]) / (ey * beta)
                    t2 = (band_hi - q[Q_HY]) / (ey * beta)
                    ta_, tb_ = max(min(t1, t2), 0.0), min(max(t1, t2), Tend)
                elif band_lo <= q[Q_HY] <= band_hi:
                    ta_, tb_ = 0.0, Tend
            nb = 0
            dT = 0.0
            if tb_ > ta_:
                _, n2a, _ = _g(kinds[m], pars[m], tab[off[m]:off[m + 1]], q[Q_ZS], 0.0)
                nb = int(math.ceil((tb_ - ta_) * math.sqrt(n2a) / step)) + 1
                dT = (tb_ - ta_) / (nb - 1) if nb > 1 else 0.0
            j = 0
            while True:  # the band's points and the plane's, in order
                tj = ta_ + j * dT if j < nb else np.inf
                if t_plane <= tj:
                    t = t_plane
                    t_plane = np.inf
                    if t == tj:
                        j += 1
                else:
                    t = tj
                    j += 1
                if t == np.inf:
                    break
                if not 0.0 < t < Tend:
                    continue
                _curved_point_at_t(q, leg, pan, kinds, pars, tab, off, t, X)
                if t == t_hit:
                    X[1] = plane_y  # on the plane to the bit: the ray map's beam-plane hit
                if not _put(npts, X[0], X[1], X[2], X[3], X[4], X[5], X[6], X[7], w,
                            tau + sig_t * (X[6] - s0), P, D, sa, oa, wa, ta, tp):
                    return npts, pan.shape[0]
                npts += 1
        tau += sig_t * (q[Q_S1] - s0)
        lx, ly, lz = dirs[0, 0], dirs[0, 1], dirs[0, 2]
        if not _put(npts, pos[0, 0], pos[0, 1], pos[0, 2], lx, ly, lz, q[Q_S1], opls[0], w, tau,
                    P, D, sa, oa, wa, ta, tp):
            return npts, pan.shape[0]
        npts += 1
    wa[npts - 1] = w_end
    return npts, pan.shape[0]


def trace_camera_ray(scene, origin: np.ndarray, direction: np.ndarray, *, max_length: float = 5.0,
                     max_events: int = 32, frac_s: float = 0.5, step: float = 2e-3,
                     band: tuple[float, float] = (1.0, 0.0), plane_y: float = math.nan,
                     max_points: int = 4096) -> dict:
    """One camera ray's polyline (:func:`camera_polyline`) as arrays, for tests and checks.

    Returns
    -------
    dict
        ``points``, ``directions`` (N, 3), ``s``, ``opl``, ``weight``, ``optical_depth`` (N,),
        ``panels`` (quadrature panels evaluated).
    """
    boxes, box_med, kinds, pars, tab, off, sigt = scene.packed()
    if not is_z_only(kinds):
        raise ValueError("trace_camera_ray: every medium of the scene must depend on z only")
    P, D = np.empty((max_points, 3)), np.empty((max_points, 3))
    s, o, w, ta, tp = (np.empty(max_points) for _ in range(5))
    n, npan = camera_polyline(boxes, box_med, kinds, pars, tab, off, sigt, np.asarray(origin, float),
                              np.asarray(direction, float), float(max_length), int(max_events), float(frac_s),
                              float(step), float(band[0]), float(band[1]), float(plane_y), P, D, s, o, w, ta, tp)
    return dict(points=P[:n].copy(), directions=D[:n].copy(), s=s[:n].copy(), opl=o[:n].copy(),
                weight=w[:n].copy(), optical_depth=ta[:n].copy(), panels=int(npan))

