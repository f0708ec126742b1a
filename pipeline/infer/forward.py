"""The forward model of the fit: parameters -> the beam centerline in image pixels.

For a parameter vector (diffusion coefficient D, initial mixing width sigma0, layer height h0,
bottom concentration w_bottom, and nuisance offsets of the laser and the camera) and a photo's
elapsed time t:

1. the index profile n(z) = n(w(z, t)) (``pipeline.physics.diffusion``, the config's profile
   model; n(w) the config's ``medium.index_table`` or the built-in sucrose table) on a C2 spline;
2. the laser path through the tank by the exact stratified solver (``pipeline.optics.stratified``):
   side-wall refraction, the curved legs, the bounces through the bottom glass;
3. each point of the path as the camera sees it: through the front glass AND through the graded
   liquid between the beam and the glass (camera rays bend by millimetres there; ignoring it
   biases D). In a z-only medium a camera ray keeps its horizontal momentum, so only its height
   needs integrating (z'' = (n^2)'/2 in Sharma's parameter, RK4); the pixel whose ray passes
   through the point is found by Newton's method in normalised image coordinates, then the
   lens distortion is applied (OpenCV's model, ``pipeline.optics.camera``).

One evaluation (:meth:`ForwardModel.__call__`) is a handful of Numba calls: the profile
(``diffusion.SeriesIndexProfile`` for the 'series' model) straight into the packed scene's
spline table, the stratified solver's trace and evaluation kernels, then one kernel each for the
refracted projection, the lens and the densified polyline. Everything that does not depend on
the parameters (camera matrices, lens coefficients, the packed tank, the laser, the heights) is
prepared once in ``__init__``. The public steps (:meth:`~ForwardModel.profile`,
:meth:`~ForwardModel.laser_path`, :meth:`~ForwardModel.beam_pieces`,
:meth:`~ForwardModel.project`) compute the same through the general entry points, for checks
and plots.

Parameter names understood in ``theta`` (each may carry a per-photo suffix ``_k``, which then
wins for photo k): ``D`` (m^2/s), ``sigma0`` (m), ``h0`` (m), ``w_bottom``, ``laser_dz`` (m),
``laser_tilt`` (rad, added to the elevation), ``camera_dx``, ``camera_dz`` (m, camera centre
offsets), and the camera's uncertainty in units of its standard errors (each N(0, 1) a priori):
``camera_fx``, ``camera_cx``, ``camera_cy``, ``camera_k1`` (the calibration's standard errors,
``fit.camera_intrinsics_sd``; fy moves with fx) and ``camera_pose_0`` ... ``camera_pose_5`` (the
principal components of the marker pose's covariance, largest first, ``fit.camera_poses``). Where
the calibration gave the full covariance of its intrinsics (``fit.camera_lens``: ``names`` of
:data:`LENS_ORDER` and ``axes``, its principal axes scaled by their standard deviations, largest
first), ``camera_lens_0`` ... move fx, fy, cx, cy and the distortion coefficients together along
those axes instead (their errors are strongly correlated: cx with p2, k1 with k2). A
change of the intrinsics also moves the marker pose the way re-solving it from the same marker
corners would (the ``coupling`` of :func:`pipeline.infer.fit.attach_camera_poses`), so that the
markers stay where the photo shows them. Anything not in ``theta`` takes the config's value.
"""

from __future__ import annotations

import math
from typing import Mapping

import cv2
import numpy as np
from numba import njit

from ..errors import InputError
from ..optics import camera as cammod
from ..optics import scene as sc
from ..optics import stratified
from ..physics import diffusion, index_table
from ..physics import medium as md

PHYSICAL = ("D", "sigma0", "h0", "w_bottom")
#: intrinsics moved by ``camera_<name>`` (in standard errors of the calibration)
CAMERA_INTRINSICS = ("fx", "cx", "cy", "k1")
CAMERA_POSE = tuple(f"camera_pose_{i}" for i in range(6))
#: what ``camera_lens_<i>`` move, in this order: the intrinsics a calibration estimates
LENS_ORDER = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
CAMERA_LENS = tuple(f"camera_lens_{i}" for i in range(len(LENS_ORDER)))
NUISANCE = ("laser_dz", "laser_tilt", "camera_dx", "camera_dz") + tuple(f"camera_{n}" for n in CAMERA_INTRINSICS) \
    + CAMERA_POSE + CAMERA_LENS
_CAM0 = 4 + 4  # index of camera_fx in the values tuple


@njit(cache=True, error_model="numpy", inline="always")
def _ray_start(q0, q1, y_target, R, C, tw, ng, par, tab, nsteps):
    """A camera ray through normalised coords (q0, q1) up to the liquid (front glass = the slab
    -tw < y < 0): its x at y = y_target (exact: p_x, p_y are constant in a z-only medium), its z
    and p_z where it enters the liquid and the RK4 step; ok = False if it cannot enter."""
    dx = R[0, 0] * q0 + R[1, 0] * q1 + R[2, 0]
    dy = R[0, 1] * q0 + R[1, 1] * q1 + R[2, 1]
    dz = R[0, 2] * q0 + R[1, 2] * q1 + R[2, 2]
    nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / nrm, dy / nrm, dz / nrm
    # air to the glass face y = -tw
    t = (-tw - C[1]) / dy
    x, z = C[0] + t * dx, C[2] + t * dz
    # glass: tangential p = (dx, dz) conserved (n_air = 1)
    pyg = math.sqrt(ng * ng - dx * dx - dz * dz)
    t = tw / pyg
    x, z = x + t * dx, z + t * dz
    # liquid: p_x, p_y constant; z'' = (n^2)'/2 = n n'
    n, _ = md._spline_n(par, tab, z)
    pyl2 = n * n - dx * dx - dz * dz
    if pyl2 <= 0.0:
        return np.nan, np.nan, 0.0, 0.0, False
    pyl = math.sqrt(pyl2)
    T = y_target / pyl
    return x + dx * T, z, dz, T / nsteps, True


@njit(cache=True, error_model="numpy", inline="always")
def _rk4_step(z, pz, h, par, tab):
    """One RK4 step of z'' = n n' in Sharma's parameter."""
    n1, d1 = md._spline_n(par, tab, z)
    k1z, k1p = pz, n1 * d1
    n2, d2 = md._spline_n(par, tab, z + 0.5 * h * k1z)
    k2z, k2p = pz + 0.5 * h * k1p, n2 * d2
    n3, d3 = md._spline_n(par, tab, z + 0.5 * h * k2z)
    k3z, k3p = pz + 0.5 * h * k2p, n3 * d3
    n4, d4 = md._spline_n(par, tab, z + h * k3z)
    k4z, k4p = pz + h * k3p, n4 * d4
    return (z + h / 6.0 * (k1z + 2 * k2z + 2 * k3z + k4z),
            pz + h / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p))


@njit(cache=True, error_model="numpy")
def _ray_to_plane(q0, q1, R, C, tw, ng, par, tab, y_target, nsteps):
    """World (x, z) where the camera ray through normalised coords (q0, q1) reaches y = y_target
    inside the liquid (NaN if it cannot enter it)."""
    x, z, pz, h, ok = _ray_start(q0, q1, y_target, R, C, tw, ng, par, tab, nsteps)
    if not ok:
        return np.nan, np.nan
    for _ in range(nsteps):
        z, pz = _rk4_step(z, pz, h, par, tab)
    return x, z


@njit(cache=True, error_model="numpy", inline="always")
def _spline_n2(par, tab, z):
    """n, dn/dz and d2n/dz2 of the STRATIFIED spline (the arithmetic of medium._spline_n for n, n')."""
    k = md._spline_cell(par, z)
    u = z - (par[0] + k * par[1])
    c = 4 * k
    c0, c1, c2, c3 = tab[c], tab[c + 1], tab[c + 2], tab[c + 3]
    n = c0 + u * (c1 + u * (c2 + u * c3))
    dn = c1 + u * (2.0 * c2 + 3.0 * u * c3)
    return n, dn, 2.0 * c2 + 6.0 * u * c3


@njit(cache=True, error_model="numpy", inline="always")
def _tl_stage(z, za, zb, pz, pza, pzb, c, h, ha, hb, k, par, tab):
    """The next RK4 stage (z + c h k_z, pz + c h k_p) of :func:`_ray_jacobian` and its tangents,
    from the previous stage k = (k_z, k_p, dk_z/dq0, dk_z/dq1, dk_p/dq0, dk_p/dq1)."""
    kz, kp, kza, kzb, kpa, kpb = k
    s = z + c * h * kz
    sa = za + c * (ha * kz + h * kza)
    sb = zb + c * (hb * kz + h * kzb)
    n, d, e = _spline_n2(par, tab, s)
    g = d * d + n * e
    return (pz + c * h * kp, n * d, pza + c * (ha * kp + h * kpa), pzb + c * (hb * kp + h * kpb), g * sa, g * sb)


@njit(cache=True, error_model="numpy")
def _ray_jacobian(q0, q1, R, C, tw, ng, par, tab, y_target, nsteps):
    """:func:`_ray_to_plane` (the same operations: x, z are bitwise its result) and its Jacobian
    d(x, z)/d(q0, q1), carried along by the chain rule (forward-mode differentiation of the same
    steps, so exact for the discretised ray: tested against finite differences).

    The tangents do not feed back into the ray's own chain of dependent spline look-ups, so the
    processor runs them in its gaps: ~1.25 plain integrations for the value and the Jacobian,
    where finite differences cost 3. Returns (x, z, dx/dq0, dx/dq1, dz/dq0, dz/dq1), NaN if the
    ray cannot enter the liquid."""
    ax = R[0, 0] * q0 + R[1, 0] * q1 + R[2, 0]
    ay = R[0, 1] * q0 + R[1, 1] * q1 + R[2, 1]
    az = R[0, 2] * q0 + R[1, 2] * q1 + R[2, 2]
    nrm = math.sqrt(ax * ax + ay * ay + az * az)
    dx, dy, dz = ax / nrm, ay / nrm, az / nrm
    # tangents of the unit direction: (da - d (d . da)) / nrm, for da = R[0] (q0) and R[1] (q1)
    pa = dx * R[0, 0] + dy * R[0, 1] + dz * R[0, 2]
    pb = dx * R[1, 0] + dy * R[1, 1] + dz * R[1, 2]
    dxa, dya, dza = (R[0, 0] - dx * pa) / nrm, (R[0, 1] - dy * pa) / nrm, (R[0, 2] - dz * pa) / nrm
    dxb, dyb, dzb = (R[1, 0] - dx * pb) / nrm, (R[1, 1] - dy * pb) / nrm, (R[1, 2] - dz * pb) / nrm
    t = (-tw - C[1]) / dy
    ta, tb = -t * dya / dy, -t * dyb / dy
    x, z = C[0] + t * dx, C[2] + t * dz
    xa, za = ta * dx + t * dxa, ta * dz + t * dza
    xb, zb = tb * dx + t * dxb, tb * dz + t * dzb
    pyg = math.sqrt(ng * ng - dx * dx - dz * dz)
    pga, pgb = -(dx * dxa + dz * dza) / pyg, -(dx * dxb + dz * dzb) / pyg
    t = tw / pyg
    ta, tb = -t * pga / pyg, -t * pgb / pyg
    x, z = x + t * dx, z + t * dz
    xa, za = xa + ta * dx + t * dxa, za + ta * dz + t * dza
    xb, zb = xb + tb * dx + t * dxb, zb + tb * dz + t * dzb
    n, dn, _ = _spline_n2(par, tab, z)
    pyl2 = n * n - dx * dx - dz * dz
    if pyl2 <= 0.0:
        return np.nan, np.nan, np.nan, np.nan, np.nan, np.nan
    pyl = math.sqrt(pyl2)
    pla = (n * dn * za - dx * dxa - dz * dza) / pyl
    plb = (n * dn * zb - dx * dxb - dz * dzb) / pyl
    T = y_target / pyl
    Ta, Tb = -T * pla / pyl, -T * plb / pyl
    xf = x + dx * T
    xfa, xfb = xa + dxa * T + dx * Ta, xb + dxb * T + dx * Tb
    h = T / nsteps
    ha, hb = Ta / nsteps, Tb / nsteps
    pz = dz
    pza, pzb = dza, dzb
    for _ in range(nsteps):
        # RK4 on (z, pz), f(z) = n n'; tangents by the chain rule, f'(z) = n'^2 + n n''
        n1, d1, e1 = _spline_n2(par, tab, z)
        g1 = d1 * d1 + n1 * e1
        k1 = (pz, n1 * d1, pza, pzb, g1 * za, g1 * zb)
        k2 = _tl_stage(z, za, zb, pz, pza, pzb, 0.5, h, ha, hb, k1, par, tab)
        k3 = _tl_stage(z, za, zb, pz, pza, pzb, 0.5, h, ha, hb, k2, par, tab)
        k4 = _tl_stage(z, za, zb, pz, pza, pzb, 1.0, h, ha, hb, k3, par, tab)
        sz = k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]
        sp = k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]
        za = za + ha / 6.0 * sz + h / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        zb = zb + hb / 6.0 * sz + h / 6.0 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
        pza = pza + ha / 6.0 * sp + h / 6.0 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4])
        pzb = pzb + hb / 6.0 * sp + h / 6.0 * (k1[5] + 2 * k2[5] + 2 * k3[5] + k4[5])
        z += h / 6.0 * sz
        pz += h / 6.0 * sp
    return xf, z, xfa, xfb, za, zb


#: A Newton step with the exact Jacobian from a miss r leaves a miss of ~kappa r^2. Measured on
#: the shipped scenes: kappa <= 40 /m; the kernel assumes 100 /m and raises it to any value it
#: observes within an evaluation.
_KAPPA0 = 100.0


@njit(cache=True, error_model="numpy")
def _project_kernel(X, first, R, C, tw, ng, par, tab, q_init, nsteps, tol, out):
    """Normalised image coords whose refracted ray meets each point X (Newton's method).

    Points come in beam order, ``first[i]`` marks the start of a liquid piece. The refraction
    offset (refracted minus pinhole coordinates) changes smoothly along a piece, so each point
    starts from the offset extrapolated (cubically) from its four predecessors, ~1e-6 m from the
    solution. Every ray integration brings its exact Jacobian (:func:`_ray_jacobian`); Newton's
    step from a miss r then leaves ~kappa r^2, and once that is below ``tol`` the step is taken
    without integrating again (kappa: ``_KAPPA0``, raised to any ratio miss / previous miss^2
    seen). ~1.1 integrations a point; ``test_projection_meets_its_tolerance`` checks the
    misses of the returned rays. Returns the number of ray integrations."""
    o = np.zeros((4, 2))  # offsets of the piece's last four points, newest first
    run = 0
    evals = 0
    kappa = _KAPPA0
    for i in range(X.shape[0]):
        if first[i]:
            run = 0
        if run >= 4:
            g0 = 4.0 * o[0, 0] - 6.0 * o[1, 0] + 4.0 * o[2, 0] - o[3, 0]
            g1 = 4.0 * o[0, 1] - 6.0 * o[1, 1] + 4.0 * o[2, 1] - o[3, 1]
        elif run == 3:
            g0, g1 = 3.0 * (o[0, 0] - o[1, 0]) + o[2, 0], 3.0 * (o[0, 1] - o[1, 1]) + o[2, 1]
        elif run == 2:
            g0, g1 = 2.0 * o[0, 0] - o[1, 0], 2.0 * o[0, 1] - o[1, 1]
        elif run == 1:
            g0, g1 = o[0, 0], o[0, 1]
        else:
            g0 = g1 = 0.0
        q0, q1 = q_init[i, 0] + g0, q_init[i, 1] + g1
        ok = False
        prev = np.inf
        for _ in range(30):
            x, z, j00, j01, j10, j11 = _ray_jacobian(q0, q1, R, C, tw, ng, par, tab, X[i, 1], nsteps)
            evals += 1
            if not (np.isfinite(x) and np.isfinite(z)):
                break
            r0, r1 = x - X[i, 0], z - X[i, 2]
            err = math.sqrt(r0 * r0 + r1 * r1)
            if prev < np.inf and prev * prev * kappa < err and prev < 1e-4:
                kappa = err / (prev * prev)  # a step left more than assumed: assume more from now on
            if err < tol:
                ok = True
                break
            det = j00 * j11 - j01 * j10
            if det == 0.0:
                break
            q0 -= (j11 * r0 - j01 * r1) / det
            q1 -= (-j10 * r0 + j00 * r1) / det
            if kappa * err * err < tol:
                ok = True
                break
            prev = err
        out[i, 0] = q0 if ok else np.nan
        out[i, 1] = q1 if ok else np.nan
        if ok:
            for k in range(3, 0, -1):
                o[k, 0], o[k, 1] = o[k - 1, 0], o[k - 1, 1]
            o[0, 0], o[0, 1] = q0 - q_init[i, 0], q1 - q_init[i, 1]
            run += 1
        else:
            run = 0
    return evals


@njit(cache=True, error_model="numpy")
def _refracted_normalised(X, first, R, C, tw, ng, par, tab, nsteps, tol, out):
    """Normalised image coordinates of the camera rays that meet the points X through the glass
    and the graded liquid (:func:`_project_kernel`, started from the pinhole projection); NaN
    where none was found."""
    q = np.empty((X.shape[0], 2))
    for i in range(X.shape[0]):
        d0, d1, d2 = X[i, 0] - C[0], X[i, 1] - C[1], X[i, 2] - C[2]
        pz = d0 * R[2, 0] + d1 * R[2, 1] + d2 * R[2, 2]
        q[i, 0] = (d0 * R[0, 0] + d1 * R[0, 1] + d2 * R[0, 2]) / pz
        q[i, 1] = (d0 * R[1, 0] + d1 * R[1, 1] + d2 * R[1, 2]) / pz
    return _project_kernel(X, first, R, C, tw, ng, par, tab, q, nsteps, tol, out)


@njit(cache=True)
def _liquid_samples(ev, s_start, length, spacing, c_kind, c_from, c_to, c_s, refract, liquid):
    """Arc lengths of the points of :meth:`ForwardModel.beam_pieces` from a path's raw event rows
    (columns ``c_*`` of ``pipeline.optics.stratified``): on each piece between consecutive events that
    runs inside the liquid, ``max(2, ceil(length / spacing) + 1)`` points uniform in arc length,
    ends exact. Returns (s, first) with ``first`` marking where each piece starts."""
    nev = ev.shape[0]
    total = 0
    for e in range(nev):
        a = ev[e, c_s]
        b = ev[e + 1, c_s] if e + 1 < nev else length
        after = ev[e, c_to] if int(ev[e, c_kind]) == refract else ev[e, c_from]
        if int(after) == liquid and b > a:  # a reflection stays on its side
            total += max(2, int(math.ceil((b - a) / spacing)) + 1)
    s = np.empty(total)
    first = np.zeros(total, np.bool_)
    j = 0
    for e in range(nev):
        a = ev[e, c_s]
        b = ev[e + 1, c_s] if e + 1 < nev else length
        after = ev[e, c_to] if int(ev[e, c_kind]) == refract else ev[e, c_from]
        if int(after) == liquid and b > a:
            count = max(2, int(math.ceil((b - a) / spacing)) + 1)
            first[j] = True
            for i in range(count):
                v = a + (b - a) * (i / (count - 1.0))
                s[j] = min(max(v, s_start), length)
                j += 1
    return s, first


@njit(cache=True)
def _visible_densified(px, first, passes):
    """Each piece's visible points (both pixel coordinates finite), densified ``passes`` times
    (:func:`densify`), concatenated in beam order."""
    n = px.shape[0]
    vis = np.empty(n, np.bool_)
    for r in range(n):
        vis[r] = math.isfinite(px[r, 0]) and math.isfinite(px[r, 1])
    # pieces: starts and visible counts, then the output size
    starts = np.empty(n + 1, np.int64)
    counts = np.zeros(n, np.int64)
    npc = 0
    for r in range(n):
        if r == 0 or first[r]:
            starts[npc] = r
            npc += 1
        if vis[r]:
            counts[npc - 1] += 1
    starts[npc] = n
    total = 0
    for p in range(npc):
        m = counts[p]
        total += (m - 1) * (1 << passes) + 1 if m >= 3 and passes > 0 else m
    out = np.empty((total, 2))
    pos = 0
    for p in range(npc):
        buf = np.empty((counts[p], 2))
        m = 0
        for r in range(starts[p], starts[p + 1]):
            if vis[r]:
                buf[m, 0], buf[m, 1] = px[r, 0], px[r, 1]
                m += 1
        if m >= 3:
            for _ in range(passes):
                nxt = np.empty((2 * buf.shape[0] - 1, 2))
                _midpoints(buf, nxt)
                buf = nxt
        for k in range(buf.shape[0]):  # not a slice assignment: its error formatting costs ~4 s of compile
            out[pos + k, 0], out[pos + k, 1] = buf[k, 0], buf[k, 1]
        pos += buf.shape[0]
    return out


@njit(cache=True)
def _midpoints(poly, out):
    n = poly.shape[0]
    for j in range(poly.shape[1]):
        for i in range(n):
            out[2 * i, j] = poly[i, j]
        if n >= 4:  # cubic through the first (last) four points
            out[1, j] = (5.0 * poly[0, j] + 15.0 * poly[1, j] - 5.0 * poly[2, j] + poly[3, j]) / 16.0
            out[2 * n - 3, j] = (5.0 * poly[n - 1, j] + 15.0 * poly[n - 2, j] - 5.0 * poly[n - 3, j]
                                 + poly[n - 4, j]) / 16.0
        else:  # three points: the parabola through them
            out[1, j] = (3.0 * poly[0, j] + 6.0 * poly[1, j] - poly[2, j]) / 8.0
            out[3, j] = (3.0 * poly[2, j] + 6.0 * poly[1, j] - poly[0, j]) / 8.0
        for i in range(1, n - 2):
            out[2 * i + 1, j] = (9.0 * (poly[i, j] + poly[i + 1, j]) - poly[i - 1, j] - poly[i + 2, j]) / 16.0


def densify(poly: np.ndarray, passes: int) -> np.ndarray:
    """Insert a midpoint between every two points of a curve sampled uniformly in arc length,
    ``passes`` times: the cubic through the four nearest points, weights (-1, 9, 9, -1)/16 inside
    and (5, 15, -5, 1)/16 in the end intervals.

    The inserted points err by (3/128) h^4 |f^(4)| inside and (5/128) h^4 |f^(4)| at the ends, far
    less than straight chords of the same length miss a curved beam by (h^2 kappa / 8).

    Parameters
    ----------
    poly : ndarray, shape (n, d)
        Points uniform in arc length (a curve with fewer than 3 points is returned as it is).
    passes : int
        Number of insertions; the result has ``(n - 1) * 2**passes + 1`` points.

    Returns
    -------
    ndarray, shape (m, d)
    """
    poly = np.ascontiguousarray(poly, dtype=float)
    for _ in range(passes):
        if len(poly) < 3:
            return poly
        out = np.empty((2 * len(poly) - 1, poly.shape[1]))
        _midpoints(poly, out)
        poly = out
    return poly


class ForwardModel:
    """Callable ``model(theta, k) -> (M, 2)`` predicted centerline of photo k, in pixels as seen.

    Parameters
    ----------
    cfg : dict
        Validated config: tank, medium (the profile model and the values of fixed parameters),
        laser, camera, and ``fit.times`` (elapsed diffusion time of each photo, s; default the
        config's ``medium.time``).
    spacing : float
        Arc length between the points projected exactly, m.
    densify : int
        Midpoint insertions (:func:`densify`) between the projected points: the likelihood
        measures distances to the chords of the returned polyline. Measured on the default
        scene against an exact projection every 0.25 mm: 2 mm chords miss the curve by up to
        0.0098 px; 4 mm spacing densified twice (1 mm chords, half the projections) by up to
        0.0057 px (RMS 0.0010 px).
    coordinates : {'seen', 'undistorted'}
        Pixels with the lens distortion (as in the photo) or without it.
    nodes : int
        Heights of the index-profile spline. Against 4097 nodes, 257 move the predicted beam by
        at most 2e-4 px on the default scene (4e-4 px at D = 2e-10 m^2/s, sigma0 = 1 mm) at half
        the cost of 513 (the spline and the laser-path quadrature are linear in it).

    Notes
    -----
    The config and these options are read once, at construction (build a new model to change
    them); the checks of the fixed settings happen there too. An evaluation checks only the
    parameters: a bad one raises the InputError of the general path (e.g. w_bottom outside
    [0, 0.85], h0 outside [0, H], a laser outside the scene); points no camera ray reaches drop
    out of the polyline, and a beam that misses the liquid gives an empty one.
    """

    #: Ray-integration (RK4) steps of a camera ray across the liquid, and Newton's tolerance on
    #: the miss at the beam, m. The spline index is only C2, so the RK4 error falls ~h^2, not h^4:
    #: on the default scene 6 steps are 1.3e-4 px from 64 (8 steps: 9e-5 px); 1e-9 m is 5e-6 px.
    RAY_STEPS = 6
    NEWTON_TOL = 1e-9

    def __init__(self, cfg: dict, spacing: float = 4e-3, coordinates: str = "seen", nodes: int = 257,
                 densify: int = 2):
        self.cfg = cfg
        self.spacing = spacing
        self.densify = int(densify)
        self.coordinates = coordinates
        self.nodes = nodes
        fit = cfg.get("fit") or {}
        self.times = list(fit.get("times") or [cfg["medium"]["time"]])
        self.cams = camera_poses(cfg)
        self.cam = self.cams[0]
        t = cfg["tank"]
        for cam in self.cams:
            if cam.center[1] >= -t["wall_thickness"]:
                raise InputError("camera.position: the forward model needs the camera in front of the front glass "
                                 f"(y < -{t['wall_thickness']} m), but it is at y = {cam.center[1]:.4g} m.")
        self.H = t["liquid_height"]
        self.z = np.linspace(0.0, self.H, nodes)
        self._scene = sc.tank_scene(cfg, liquid=md.homogeneous(1.0),
                                    extra_points=np.array([c.center for c in self.cams]))
        self.free_form = fit.get("profile", "physical") == "spline"
        self.knots = int(fit.get("spline_knots", 8))
        if not self.free_form and cfg["medium"]["model"] not in {"series", "erf", "fick"}:
            raise InputError(f"medium.model = {cfg['medium']['model']!r}: fitting needs a sucrose profile "
                             "model (series, erf or fick).")
        self._prepare()

    def _prepare(self) -> None:
        """Everything of an evaluation that does not depend on theta (see :meth:`__call__`)."""
        cfg, t, las = self.cfg, self.cfg["tank"], self.cfg["laser"]
        med = cfg["medium"]
        self._clamped = not self.free_form and med["model"] != "erf"
        self._series = None
        self._defaults = tuple(float(med.get(p, math.nan)) for p in PHYSICAL) + (0.0,) * len(NUISANCE)
        if not self.free_form:
            diffusion._medium_params(med)  # the fixed settings, checked once
            if med["model"] == "series":
                # the config's n(w) table passed in as a value (its arrays reach the Numba PCHIP)
                self._series = diffusion.SeriesIndexProfile(self.z, self.H, med["w_top"],
                                                            table=index_table.from_medium(med))
        # the tank packed once with a placeholder liquid: an evaluation only refills its spline table
        liquid = md.stratified(self.z, np.ones(self.nodes), clamped=True)
        scene = sc.Scene(self._scene.boxes, self._scene.box_medium, [liquid] + self._scene.media[1:],
                         self._scene.names)
        self._packed = stratified._packed(scene)
        self._table_len = len(liquid.table)
        o = np.array(las["position"], float)
        d = np.array(las["direction"], float)
        d /= np.linalg.norm(d)
        self._laser = (o, d)
        self._trace_opts = dict(frac_s=float(las["polarization_s"]), policy="dominant", max_events=200,
                                max_length=float(cfg["tracer"]["max_length"]), nodes=stratified.DEFAULT_NODES,
                                du=stratified.DEFAULT_DU, merge_nodes=stratified.DEFAULT_MERGE_NODES)
        stratified._check_options("trace_stratified", **self._trace_opts)
        opts = self._trace_opts
        self._trace_args = (opts["frac_s"], stratified.POLICIES[opts["policy"]], opts["max_events"],
                            opts["max_length"], opts["nodes"], opts["du"], False, 100000, opts["merge_nodes"])
        cam = self.cam
        self._Rs = [np.ascontiguousarray(c.R) for c in self.cams]
        self._Cs = [c.center for c in self.cams]
        self._R, self._C = self._Rs[0], self._Cs[0]
        self._prepare_camera_uncertainty()
        self._lens = cammod.lens_arrays(cam.dist if self.coordinates == "seen" else np.zeros(5))
        self._K = (float(cam.K[0, 0]), float(cam.K[1, 1]), float(cam.K[0, 2]), float(cam.K[1, 2]))
        self._glass = (float(t["wall_thickness"]), float(t["glass_index"]))
        st = stratified
        self._sample_args = (float(self.spacing), st.E_KIND, st.E_RF, st.E_RT, st.E_S, st.REFRACT, sc.LIQUID)
        self._keys: dict[int, tuple] = {}

    def _prepare_camera_uncertainty(self) -> None:
        """Standard errors of the intrinsics and, per pose, the principal axes of its covariance
        and its change with the intrinsics (from ``fit.camera_intrinsics_sd``, ``fit.camera_poses``)."""
        fit = self.cfg.get("fit") or {}
        sd = fit.get("camera_intrinsics_sd") or {}
        self._intr_sd = np.array([float(sd.get(n, 0.0)) for n in CAMERA_INTRINSICS])
        self._lens_axes = lens_axes(fit.get("camera_lens"))
        n_intr = len(CAMERA_INTRINSICS) + len(CAMERA_LENS)
        self._pose_axes, self._coupling = [], []
        poses = fit.get("camera_poses") if self.cfg["camera"].get("pose") == "markers" else None
        for p in poses or [None] * len(self.cams):
            cov = np.asarray(p["covariance"], float) if p and p.get("covariance") is not None else np.zeros((6, 6))
            lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
            order = np.argsort(lam)[::-1]
            self._pose_axes.append(V[:, order] * np.sqrt(np.clip(lam[order], 0.0, None)))
            A = np.zeros((6, n_intr))
            if p and p.get("coupling") is not None:  # columns: CAMERA_INTRINSICS, then CAMERA_LENS
                given = np.asarray(p["coupling"], float)
                A[:, :given.shape[1]] = given
            self._coupling.append(A)

    def _camera(self, k: int, values: tuple) -> tuple:
        """(R, C, (fx, fy, cx, cy), lens) of photo k's camera moved by the camera nuisance values."""
        j = self._pose(k)
        n_i, n_p = len(CAMERA_INTRINSICS), len(CAMERA_POSE)
        v = np.asarray(values[_CAM0:_CAM0 + n_i], float)
        u = np.asarray(values[_CAM0 + n_i:_CAM0 + n_i + n_p], float)
        w = np.asarray(values[_CAM0 + n_i + n_p:], float)
        C0 = self._Cs[j]
        if not (v.any() or u.any() or w.any()):
            return self._Rs[j], C0.copy(), self._K, self._lens
        cam = self.cams[j]
        d = v * self._intr_sd
        e = self._lens_axes @ w  # moves of LENS_ORDER
        fx, fy, cx, cy = self._K
        K = (fx + d[0] + e[0], fy * (1.0 + d[0] / fx) + e[1], cx + d[1] + e[2], cy + d[2] + e[3])
        lens = self._lens
        if d[3] or e[4:].any():
            kk = lens[0].copy()
            kk[0] += d[3]
            kk[[0, 1, 2, 3, 4]] += e[4:]
            lens = (kk, lens[1])
        pose = np.r_[cam.rvec, cam.tvec] + self._coupling[j] @ np.r_[v, w] + self._pose_axes[j] @ u
        R = cv2.Rodrigues(pose[:3])[0]
        return np.ascontiguousarray(R), -R.T @ pose[3:], K, lens

    def camera_at(self, theta: Mapping[str, float], k: int) -> cammod.Camera:
        """Photo k's camera as the fit sees it at ``theta``: its pose (``camera.pose: markers``: per
        photo or shared) moved by the camera nuisance parameters (intrinsics, lens axes, pose axes)
        as :meth:`_camera` moves them, with the camera's own distortion. The camera-centre offsets
        ``camera_dx``/``camera_dz`` are not applied (:func:`pipeline.workflow.report.render_config`
        adds them for a render)."""
        R, C, K, lens = self._camera(k, self._values(theta, k))
        base = self.cams[self._pose(k)]
        dist = base.dist.copy()
        # the lens moves are added to the coefficients in LENS order (k1, k2, p1, p2, k3 first)
        delta = np.asarray(lens[0], float) - np.asarray(self._lens[0], float)
        m = min(len(dist), len(delta))
        dist[:m] += delta[:m]
        Kmat = np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]])
        rvec = cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()
        return cammod.Camera(Kmat, dist, rvec, -np.asarray(R) @ np.asarray(C), base.width, base.height)

    def _value(self, theta: Mapping[str, float], name: str, k: int, default: float) -> float:
        key = f"{name}_{k}"
        if key in theta:
            return float(theta[key])
        return float(theta.get(name, default))

    def _values(self, theta: Mapping[str, float], k: int) -> tuple:
        """(D, sigma0, h0, w_bottom, laser_dz, laser_tilt, camera_dx, camera_dz) of photo k."""
        if not theta:
            return self._defaults
        keys = self._keys.get(k)
        if keys is None:
            keys = self._keys[k] = tuple(f"{p}_{k}" for p in PHYSICAL + NUISANCE)
        names = PHYSICAL + NUISANCE
        return tuple(float(theta[kk]) if kk in theta else float(theta.get(nm, df))
                     for kk, nm, df in zip(keys, names, self._defaults))

    def profile(self, theta: Mapping[str, float], k: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(z, n(z)) of photo k."""
        if self.free_form:
            return self.z, self.spline_profile(theta, k)
        if self._series is not None:
            D, sigma0, h0, w_bottom = self._values(theta, k)[:4]
            return self.z, self._series(D, sigma0, h0, w_bottom, float(self.times[k]))
        med = dict(self.cfg["medium"])
        for p in PHYSICAL:
            med[p] = self._value(theta, p, k, med[p])
        med["time"] = self.times[k]
        return self.z, diffusion.index_profile(self.z, med, self.H)

    def spline_profile(self, theta: Mapping[str, float], k: int = 0) -> np.ndarray:
        """Free-form monotone n(z) for model checking: n at the surface knot plus non-negative
        steps downward, joined by PCHIP (monotone, no overshoot)."""
        from scipy.interpolate import PchipInterpolator

        zk = np.linspace(0.0, self.H, self.knots)
        steps = np.array([self._value(theta, f"spline_dn_{j}", k, 0.0) for j in range(self.knots - 1)])
        if np.any(steps < 0):
            raise InputError("fit.parameters.spline_dn_*: index steps must be >= 0 (n falls with height).")
        n_top = self._value(theta, "spline_n_top", k, 1.333)
        nk = n_top + np.r_[np.cumsum(steps[::-1])[::-1], 0.0]
        return PchipInterpolator(zk, nk)(self.z)

    def _laser_ray(self, dz: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
        """Origin and unit direction of the laser, raised by ``dz`` and tilted by ``tilt``."""
        o0, d = self._laser
        o = o0.copy()
        o[2] += dz
        if tilt:
            h = math.hypot(d[0], d[1])
            el = math.atan2(d[2], h) + tilt
            d = np.array([d[0] / h * math.cos(el), d[1] / h * math.cos(el), math.sin(el)])
        return o, d

    def laser_path(self, theta: Mapping[str, float], k: int = 0):
        """The exact stratified laser path of photo k and the liquid it crossed."""
        z, n = self.profile(theta, k)
        liquid = md.stratified(z, n, clamped=self._clamped)
        base = self._scene  # the tank's boxes do not change with theta: only the liquid does
        scene = sc.Scene(base.boxes, base.box_medium, [liquid] + base.media[1:], base.names)
        o, d = self._laser_ray(self._value(theta, "laser_dz", k, 0.0), self._value(theta, "laser_tilt", k, 0.0))
        opts = self._trace_opts
        path = stratified.trace_stratified(scene, o, d, frac_s=opts["frac_s"], max_length=opts["max_length"],
                                           error_estimate=False)
        return path, scene, liquid

    def _samples(self, ev: np.ndarray, s_start: float, length: float) -> tuple[np.ndarray, np.ndarray]:
        """Arc lengths of the beam points from a path's raw events (:func:`_liquid_samples`)."""
        return _liquid_samples(ev, s_start, length, *self._sample_args)

    def beam_pieces(self, theta: Mapping[str, float], k: int = 0) -> tuple[list[np.ndarray], md.Medium]:
        """3D points of the main branch inside the liquid, one array per smooth liquid piece
        (from one event to the next: entry, exit, or a reflection inside the liquid, where the
        beam has a kink), points uniform in arc length at most ``spacing`` apart, ends exact."""
        path, scene, liquid = self.laser_path(theta, k)
        s, first = self._samples(path._ev, path.s_start, path.length)
        if not len(s):
            return [], liquid
        X = path.point_at(s)
        return np.split(X, np.flatnonzero(first)[1:]), liquid

    def beam_points(self, theta: Mapping[str, float], k: int = 0) -> tuple[np.ndarray, md.Medium]:
        """All points of :meth:`beam_pieces` in beam order, (N, 3)."""
        pieces, liquid = self.beam_pieces(theta, k)
        return (np.concatenate(pieces) if pieces else np.zeros((0, 3))), liquid

    def _pose(self, k: int) -> int:
        """Index of photo k's camera pose (one shared pose, or one per photo)."""
        return k if len(self._Rs) > 1 else 0

    def _camera_center(self, dx: float, dz: float, k: int = 0, C: np.ndarray | None = None) -> np.ndarray:
        C = (self._Cs[self._pose(k)] if C is None else C).copy()
        C[0] += dx
        C[2] += dz
        return C

    def _pixels(self, X: np.ndarray, first: np.ndarray, params: np.ndarray, table: np.ndarray,
                C: np.ndarray, k: int = 0, camera: tuple | None = None) -> np.ndarray:
        """Pixels (seen or undistorted, per ``coordinates``) at which the camera sees X; NaN where
        no camera ray reaches a point. ``camera``: (R, K, lens) of :meth:`_camera` (default photo
        k's camera as configured)."""
        R, K, lens = camera if camera is not None else (self._Rs[self._pose(k)], self._K, self._lens)
        q = np.empty((len(X), 2))
        tw, ng = self._glass
        _refracted_normalised(X, first, R, C, tw, ng, params, table, self.RAY_STEPS, self.NEWTON_TOL, q)
        px = np.empty_like(q)
        kk, tilt = lens
        cammod._distort_kernel(q, kk, tilt, *K, px)
        return px

    def project(self, X: np.ndarray, liquid: md.Medium, theta: Mapping[str, float] | None = None,
                k: int = 0, first: np.ndarray | None = None) -> np.ndarray:
        """Pixels at which the camera sees liquid points X (N, 3) through the graded liquid.

        ``first`` (bool, N) marks where a new smooth piece of the beam starts (Newton's warm
        start is not carried across); default: X is one piece."""
        theta = theta or {}
        X = np.ascontiguousarray(X, dtype=float)
        if first is None:
            first = np.zeros(len(X), np.bool_)
            first[:1] = True
        values = self._values(theta, k)
        R, C, K, lens = self._camera(k, values)
        return self._pixels(X, np.ascontiguousarray(first, np.bool_), liquid.params, liquid.table,
                            self._camera_center(values[6], values[7], k, C), k, (R, K, lens))

    def _liquid_table(self, theta: Mapping[str, float], k: int, values: tuple) -> np.ndarray:
        """The packed scene's spline table with photo k's liquid in front."""
        tab = self._packed[4].copy()
        L = self._table_len
        if self._series is not None:
            n = self._series(values[0], values[1], values[2], values[3], float(self.times[k]))
        else:
            n = self.profile(theta, k)[1]
        if self._clamped:
            md._clamped_spline(n, self._packed[3][0, 1], tab[:L])
        else:
            tab[:L] = md.stratified(self.z, n, clamped=False).table
        return tab

    def __call__(self, theta: Mapping[str, float], k: int = 0) -> np.ndarray:
        """Predicted centerline of photo k, (M, 2) pixels: the composition of :meth:`beam_pieces`,
        :meth:`project` and :func:`densify` (points the camera cannot see drop out), by direct
        calls of the kernels behind them."""
        values = self._values(theta, k)
        tab = self._liquid_table(theta, k, values)
        boxes, box_medium, kind, par, _, off = self._packed
        o, d = self._laser_ray(values[4], values[5])
        if not math.isfinite(float(d @ d)):
            raise InputError("trace_stratified: direction must be 3 finite numbers, not all zero.")
        if not math.isfinite(o[2]):
            raise InputError("trace_stratified: origin must be 3 finite coordinates.")
        r0 = stratified._region_of(boxes, o)
        if r0 < 0:
            raise InputError("trace_stratified: origin lies outside the scene's world box.")
        # trace_stratified(error_estimate=False) without its per-call checks (done in __init__)
        _, pie, ev, leg, pan, length, _, _, _ = stratified._trace_kernel(
            boxes, box_medium, kind, par, tab, off, o, d, r0, 1.0, 0.0, 0.0, *self._trace_args)
        s, first = self._samples(ev, 0.0, length)
        n = len(s)
        if not n:
            return np.zeros((0, 2))
        X = np.empty((n, 3))
        stratified._eval_kernel(pie, leg, pan, kind, par, tab, off, s, X, np.empty((n, 3)), np.empty(n))
        R, C, K, lens = self._camera(k, values)
        C = self._camera_center(values[6], values[7], k, C)
        return _visible_densified(self._pixels(X, first, par[0], tab, C, k, (R, K, lens)), first, self.densify)


def lens_axes(section: Mapping | None) -> np.ndarray:
    """``fit.camera_lens`` as a (len(LENS_ORDER), len(CAMERA_LENS)) matrix: column i is what
    ``camera_lens_i = 1`` adds to (fx, fy, cx, cy, k1, k2, p1, p2, k3); zeros without it."""
    A = np.zeros((len(LENS_ORDER), len(CAMERA_LENS)))
    if not section:
        return A
    axes = np.asarray(section["axes"], float)
    rows = [LENS_ORDER.index(n) for n in section["names"]]
    A[np.ix_(rows, range(axes.shape[1]))] = axes
    return A


def camera_poses(cfg: dict) -> list[cammod.Camera]:
    """The camera of each photo: the config's camera, or with ``camera.pose: markers`` the poses
    solved by ``rrte extract`` that :func:`pipeline.infer.fit.attach_camera_poses` put in
    ``fit.camera_poses`` (one per photo, or one shared)."""
    cam = cammod.camera_from_config(cfg["camera"])
    if cfg["camera"].get("pose") != "markers":
        return [cam]
    poses = (cfg.get("fit") or {}).get("camera_poses")
    if not poses:
        raise InputError("camera.pose = 'markers': the fit needs the pose solved from each photo's markers, which "
                         "rrte extract writes into the centerline's JSON sidecar; extract the photos with this config.")
    return [cam.with_pose(np.asarray(p["rvec"], float), np.asarray(p["tvec"], float)) for p in poses]


def build_forward_model(config: dict) -> ForwardModel:
    """The forward model of ``rrte fit`` / ``rrte sample`` for a validated config."""
    lk = (config.get("fit") or {}).get("likelihood") or {}
    return ForwardModel(config, coordinates=lk.get("coordinates", "seen"))


def derived_quantities(values: Mapping[str, float], cfg: dict) -> dict:
    """Derived quantities of posterior samples (arrays): the diffusion length sqrt(2 D t) of each photo."""
    out = {}
    times = (cfg.get("fit") or {}).get("times") or [cfg["medium"]["time"]]
    if "D" in values:
        for k, t in enumerate(times):
            out[f"diffusion_length_m_{k}"] = np.sqrt(2.0 * np.asarray(values["D"]) * t)
    return out
