"""Exact laser paths through the tank when the liquid's index depends on z only.

In a medium n(z) the horizontal components of the optical momentum p = n omega are invariants
(Snell's law in the continuous limit, DESIGN.md "Physics": n cos(elevation) = beta), and with the
ray parameter t of Sharma et al. (Appl. Opt. 21, 1982; dx/dt = p, ds = n dt) the vertical motion
obeys p_z^2 = n(z)^2 - beta^2 = g(z).  Between turning points (g = 0) z is monotone and

    t = int dz / sqrt(g),   s = int n dz / sqrt(g),   OPL = int n^2 dz / sqrt(g),

the horizontal distance being beta * t along a fixed horizontal direction.  So a ray is not
integrated step by step: it is a sequence of *legs* (z monotone between two levels), each a
quadrature, joined at turning points and at the planar faces of the tank, where Snell's law (the
tangential momentum is conserved exactly, component by component) and the Fresnel equations act.

Quadrature (why it is exact to rounding, ~1e-15 m over a metre of path)
-----------------------------------------------------------------------
* Each leg [z_lo, z_hi] is split at its midpoint into two halves, each integrated in the variable
  u with z = z_end -+ u^2 anchored at its own end.  Near a turning point g ~ |g'| u^2, so the
  integrand 2 u w / sqrt(g) is analytic in u: the 1/sqrt|z - z_t| singularity disappears (the
  classical substitution for Abel-type integrals).  The turning point itself is found by a
  safeguarded Newton iteration on the spline cubic (or in closed form for the analytic media).
* A STRATIFIED medium is a C2 cubic spline: its third derivative jumps at every knot, which would
  cap the order of any rule spanning a knot.  Panels are therefore the spline cells (mapped to u),
  on each of which the integrand is analytic and a few-point Gauss-Legendre rule converges
  geometrically.  The analytic media use uniform panels in u.
* An end that is not a turning point but nearly grazing (g small at a face) has a complex
  singularity close to the real axis; the first panel is then graded geometrically towards the
  anchor and the panels near it get more nodes (``nodes + 6``), the standard hp-remedy.
* g = n^2 - beta^2 is evaluated as g(anchor) + [g(z) - g(anchor)] with the bracket in divided-
  difference form, so that the tiny g near a turning point keeps its relative precision.
* Error estimate: every panel is also integrated with one node fewer; the sum of the absolute
  differences bounds the error of the leg (the rules converge geometrically, so the lower rule's
  error dominates the higher rule's).  ``StratifiedPath.error_estimate`` adds up the resulting
  position bounds |p|_max dt + ds over all legs traversed.

Legs are cached within a trace: beta is conserved bitwise across horizontal faces (only p_z is
recomputed there), so every arch of a bouncing beam repeats the same legs, computed once.  A
leg's half at the ray's start is built first, cell block by cell block, and a ray that ends
inside it (at ``max_length`` or a vertical face) stops the quadrature a block past its end:
such a cut leg is the ray's own and is never reused.  A trace
of the paper's bouncing beam through the whole tank plus 500 points sampled on it takes ~0.13 ms
(``bench_invariant``).

Scenes are the axis-aligned boxes of :mod:`pipeline.optics.scene`.  A box filled with a z-only graded
medium (STRATIFIED, LINEAR_N2, SECH) must not be overlapped by a box of higher priority (true of
the tank's liquid); homogeneous boxes hold straight segments.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit, prange

from ..errors import InputError
from ..physics import medium as md
from ..physics.fresnel import fresnel, reflectance
from .scene import Scene

# --------------------------------------------------------------------------- public constants

REFRACT, REFLECT, TIR, EXIT = 0, 1, 2, 3
EVENT_NAMES = ("refract", "reflect", "TIR", "exit-world")
ST_EXIT, ST_MAX_EVENTS, ST_MAX_LENGTH, ST_MAX_LEGS, ST_STUCK = 0, 1, 2, 3, 4
STATUS_NAMES = ("exit-world", "max-events", "max-length", "max-legs", "stuck")
POLICIES = {"dominant": 0, "transmit": 1, "reflect": 2}
DEFAULT_NODES = 4
#: Panel width in u = sqrt(|z - z_end|) (m^0.5) for the analytic media (no knots).
DEFAULT_DU = 0.005
Z_ONLY_KINDS = (md.HOMOGENEOUS, md.STRATIFIED, md.LINEAR_N2, md.SECH)

EVENT_DTYPE = np.dtype([
    ("pos", float, 3), ("kind", np.int64), ("region_from", np.int64), ("region_to", np.int64),
    ("n1", float), ("n2", float), ("R", float), ("T", float), ("weight_in", float),
    ("weight", float), ("s", float), ("opl", float), ("alt_dir", float, 3),
    ("alt_weight", float), ("axis", np.int64), ("side", np.int64),
])
PIECE_DTYPE = np.dtype([
    ("curved", bool), ("region", np.int64), ("s0", float), ("s1", float), ("opl0", float),
    ("opl1", float), ("z0", float), ("z1", float), ("weight", float), ("error", float),
])

# --------------------------------------------------------------------------- packed layouts

_MAXN = 24


def _gauss_table(nmax: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.zeros((nmax + 1, nmax))
    w = np.zeros((nmax + 1, nmax))
    for n in range(1, nmax + 1):
        xi, wi = np.polynomial.legendre.leggauss(n)
        x[n, :n] = xi
        w[n, :n] = wi
    return x, w


_GLX, _GLW = _gauss_table(_MAXN)

# panel rows: variable range [UA, UB] (UA < UB), anchor ZA, z = ZA + SG u^2, node count NN,
# cumulative T, S, O from the leg's z_lo to the panel's lower-z end ZL.
# CELL: the spline cell the panel lies in (-1 for the analytic media); GA, NA, CA: g, n and
# spline cell at the anchor (GA = 0 at a turning point), for the cancellation-free g.
P_UA, P_UB, P_ZA, P_SG, P_NN, P_T, P_S, P_O, P_ZL, P_CELL, P_GA, P_NA, P_CA = range(13)
NPANC = 13
# leg rows
(L_ZLO, L_ZHI, L_B2, L_REG, L_P0, L_P1, L_T, L_S, L_O, L_ET, L_ES, L_EO, L_NMAX, L_LOT,
 L_HIT) = range(15)
NLEGC = 15
# piece rows (common part, then straight or curved part)
(Q_KIND, Q_REG, Q_S0, Q_S1, Q_O0, Q_O1, Q_W, Q_ERR, Q_MED) = range(9)
(Q_X, Q_Y, Q_Z, Q_DX, Q_DY, Q_DZ, Q_N) = range(9, 16)          # straight
(Q_HX, Q_HY, Q_ZS, Q_EX, Q_EY, Q_BETA, Q_LEG, Q_SIG, Q_ZE, Q_CT, Q_CS, Q_CO) = range(9, 21)
NPIEC = 21
# event rows
(E_X, E_Y, E_Z, E_KIND, E_RF, E_RT, E_N1, E_N2, E_R, E_T, E_WIN, E_W, E_S, E_OPL, E_AX, E_AY,
 E_AZ, E_AW, E_AXIS, E_SIDE) = range(20)
NEVC = 20

_STRAT = md.STRATIFIED
_LIN = md.LINEAR_N2
_SECH = md.SECH
_HOM = md.HOMOGENEOUS

# --------------------------------------------------------------------------- Numba: quadrature


@njit(cache=True, inline="always")
def _nz(kind, par, tab, z):
    """(n^2, d(n^2/2)/dz, n) of a z-only medium.

    The same formulas as :func:`pipeline.physics.medium.n2_half_grad` (and the same ``_spline_n``), so
    the values agree bitwise (tested); inlined here because the general evaluator, with its 3D
    branches, is not inlined by Numba and costs ~25 ns a call against ~4 ns.
    """
    if kind == _STRAT:
        n, dn = md._spline_n(par, tab, z)
        return n * n, n * dn, n
    if kind == _LIN:
        n2 = par[0] + par[1] * z
        return n2, 0.5 * par[1], math.sqrt(n2)
    if kind == _SECH:
        a = par[1] * (z - par[2])
        sc = 1.0 / math.cosh(a)
        n2 = par[0] * par[0] * sc * sc
        return n2, -n2 * par[1] * math.tanh(a), math.sqrt(n2)
    return par[0] * par[0], 0.0, abs(par[0])


@njit(cache=True, inline="always")
def _nz_cell(kind, par, tab, cell, z):
    """(n^2, n) with the spline cell known in advance (no floor division per node).

    The arithmetic is that of ``medium._spline_n`` for the same cell, so the values are
    bitwise those of :func:`pipeline.physics.medium.n2_half_grad` (tested).
    """
    if cell >= 0:
        u = z - (par[0] + cell * par[1])
        c = 4 * cell
        n = tab[c] + u * (tab[c + 1] + u * (tab[c + 2] + u * tab[c + 3]))
        return n * n, n
    n2, _, n = _nz(kind, par, tab, z)
    return n2, n


@njit(cache=True, inline="always")
def _g(kind, par, tab, z, beta2):
    """g = n^2 - beta^2, n^2 and dg/dz at height z."""
    n2, hz, _ = _nz(kind, par, tab, z)
    return n2 - beta2, n2, 2.0 * hz


@njit(cache=True, inline="always")
def _integrand(kind, par, tab, za, sg, beta, u, cell, ga, na, ca):
    """Integrands of t, s, OPL in the variable u (z = za + sg u^2); ``beta = sqrt(beta2)``.

    g is evaluated as g(za) + [g(z) - g(za)] with the bracket in a form free of cancellation
    (divided differences), with g(za) = 0 at a turning point: near the anchor g ~ |g'| u^2 is
    tiny, and n(z)^2 - beta^2 computed directly would lose ~1e-16 / g of it, enough to put a
    1e-12 m noise floor on a path with a few turning points.  In the other spline cells
    g = (n - beta)(n + beta) with n - beta = (c0 - beta) + w (c1 + ...): c0 - beta is exact
    (Sterbenz), so g keeps its relative precision up to the ratio of |n - beta| at the cell's
    knot to its value at z, ~1 outside the turning point's own cell.  ``cell`` < 0: look the
    cell up per node (a panel over several cells).
    """
    du2 = sg * u * u
    z = za + du2
    if kind == _STRAT:
        if cell == ca:
            z0c = par[0] + cell * par[1]
            wa = za - z0c
            w = z - z0c
            c = 4 * cell
            c1, c2, c3 = tab[c + 1], tab[c + 2], tab[c + 3]
            n = tab[c] + w * (c1 + w * (c2 + w * c3))
            dn = du2 * (c1 + c2 * (w + wa) + c3 * (w * w + w * wa + wa * wa))
            g = ga + dn * (n + na)
            n2 = n * n
        else:
            k = cell if cell >= 0 else md._spline_cell(par, z)
            w = z - (par[0] + k * par[1])
            c = 4 * k
            pw = w * (tab[c + 1] + w * (tab[c + 2] + w * tab[c + 3]))
            n = tab[c] + pw
            g = ((tab[c] - beta) + pw) * (n + beta)
            n2 = n * n
    elif kind == _LIN:
        n2 = par[0] + par[1] * z
        n = math.sqrt(n2)
        g = ga + par[1] * du2
    elif kind == _SECH:
        a = par[1] * (z - par[2])
        aa = par[1] * (za - par[2])
        ch, cha = math.cosh(a), math.cosh(aa)
        n2 = par[0] * par[0] / (ch * ch)
        n = math.sqrt(n2)
        # sech^2 a - sech^2 aa = -sinh(a + aa) sinh(a - aa) / (cosh^2 a cosh^2 aa)
        g = ga - n2 * math.sinh(a + aa) * math.sinh(par[1] * du2) / (cha * cha)
    else:
        n2 = par[0] * par[0]
        n = abs(par[0])
        g = ga
    if g < 1e-300:  # a node can only touch g = 0 through rounding at a turning point
        g = 1e-300
    f = 2.0 * u / math.sqrt(g)
    return f, f * n, f * n2


@njit(cache=True)
def _gauss(kind, par, tab, za, sg, beta2, a, b, nn, cell, ga, na, ca):
    """Gauss-Legendre (nn nodes) of the three integrands over u in [a, b]."""
    beta = math.sqrt(beta2)
    c = 0.5 * (a + b)
    h = 0.5 * (b - a)
    t = 0.0
    s = 0.0
    o = 0.0
    for i in range(nn):
        ft, fs, fo = _integrand(kind, par, tab, za, sg, beta, c + h * _GLX[nn, i], cell, ga, na, ca)
        w = _GLW[nn, i]
        t += w * ft
        s += w * fs
        o += w * fo
    return h * t, h * s, h * o


@njit(cache=True)
def _rho(kind, par, tab, za, sg, beta2, turn, ga, dga, u):
    """Relative departure of g from its leading behaviour at the anchor (constant g_a, or
    |g'_a| u^2 at a turning point): small means the integrand is nearly polynomial on [0, u]."""
    g, _, _ = _g(kind, par, tab, za + sg * u * u, beta2)
    if turn:
        ref = abs(dga) * u * u
    else:
        ref = ga
    if ref <= 0.0:
        return np.inf
    return abs(g / ref - 1.0)


@njit(cache=True)
def _breakpoint(kind, par, za, sg, um, du, kfirst, j):
    """j-th (j >= 1) panel end outward from the anchor, in u; ``um`` at the far end."""
    if kind == _STRAT:
        k = kfirst + int(sg) * (j - 1)
        nseg = int(par[2])
        if k < 1 or k > nseg - 1:
            return um
        d = sg * (par[0] + k * par[1] - za)
        if d <= 0.0:
            return um
        u = math.sqrt(d)
        return u if u < um else um
    u = j * du
    return u if u < um else um


@njit(cache=True)
def _integrate_rows(kind, par, tab, beta2, want_err, pan, i0, i1, err):
    """Fill the integrals of panel rows i0..i1-1 whose UA, UB, ZA, SG, NN are set.

    One tight loop (rather than a call per panel: passing arrays to a non-inlined Numba
    function costs reference counting on every call, more than the quadrature of a panel).
    """
    nseg = int(par[2])
    for i in range(i0, i1):
        a, b, za, sg, nn = pan[i, P_UA], pan[i, P_UB], pan[i, P_ZA], pan[i, P_SG], int(pan[i, P_NN])
        ga, na, ca = pan[i, P_GA], pan[i, P_NA], int(pan[i, P_CA])
        cell = -1
        if kind == _STRAT:
            um = 0.5 * (a + b)
            cell = int(math.floor((za + sg * um * um - par[0]) / par[1]))
            cell = min(max(cell, 0), nseg - 1)
        t, s, o = _gauss(kind, par, tab, za, sg, beta2, a, b, nn, cell, ga, na, ca)
        pan[i, P_CELL] = cell
        pan[i, P_T] = t
        pan[i, P_S] = s
        pan[i, P_O] = o
        pan[i, P_ZL] = za + a * a if sg > 0 else za - b * b
        if want_err:
            t1, s1, o1 = _gauss(kind, par, tab, za, sg, beta2, a, b, nn - 1, cell, ga, na, ca)
            err[0] += abs(t - t1)
            err[1] += abs(s - s1)
            err[2] += abs(o - o1)


#: A merged spline panel is accepted when the rule over the whole panel and the sum over its two
#: halves agree to MERGE_RTOL, relative, in each of T, S, O (all three integrands are positive).
MERGE_RTOL = 1e-12
#: Gauss-Legendre nodes of the merged spline panels (``trace_stratified(merge_nodes=...)``).
DEFAULT_MERGE_NODES = 0
_MERGE_KMAX = 1 << 16
_MERGE_K0 = 8


@njit(cache=True)
def _n_breaks(par, za, sg, um, kfirst):
    """M: the knots beyond the anchor's cell short of ``um`` are ``_breakpoint(j)``, j = 1..M."""
    nseg = int(par[2])
    zm = za + sg * um * um
    if sg > 0:
        M = min(int(math.ceil((zm - par[0]) / par[1])) - 1, nseg - 1) - kfirst + 1
    else:
        M = kfirst - max(int(math.floor((zm - par[0]) / par[1])) + 1, 1) + 1
    M = max(M, 0)
    # the closed form can be off by one through rounding: settle it on _breakpoint itself
    while M > 0 and _breakpoint(_STRAT, par, za, sg, um, 0.0, kfirst, M) >= um:
        M -= 1
    while _breakpoint(_STRAT, par, za, sg, um, 0.0, kfirst, M + 1) < um:
        M += 1
    return M


#: Spline cells integrated per block by :func:`_cell_rules`: the scratch stays in L1 cache, and
#: a half leg stops at the first block past the ray's remaining length (:func:`_cell_rows`).
_BLOCK = 64


@njit(cache=True, error_model="numpy")
def _cell_rules(par, tab, za, sg, beta, kfirst, j0, j1, U, xs, ws, W):
    """Gauss rule (nodes ``xs``, weights ``ws`` on [-1, 1]) over the spline cells of a half leg
    beyond the anchor's cell: row j spans [U[j], U[j + 1]] in u (the knots, then um).  Sums
    rows j0..j1-1 (at most ``W.shape[1]``) into W[8:11, j - j0] = (T, S, O).

    The same integrand as :func:`_integrand` off the anchor's cell.  The node loop is outside
    and the loop over cells inside, on per-cell arrays gathered into the scratch ``W`` first:
    the inner loop is then unit-stride and branch-free, and the compiler issues the square
    roots and divisions of four cells at once (AVX2).  Each cell's sum still runs over its
    nodes in order, so the result is bitwise that of a node-by-node loop.
    """
    z0, dz = par[0], par[1]
    nn = xs.shape[0]
    isg = 1 if sg > 0 else -1
    m = j1 - j0
    C, H, ZK, A0, A1, A2, A3, D0, T, S, O = W[0], W[1], W[2], W[3], W[4], W[5], W[6], W[7], W[8], W[9], W[10]
    nseg = int(par[2])
    for q in range(m):
        j = j0 + q
        ua = U[j]
        ub = U[j + 1]
        k = kfirst + isg * j
        if isg < 0:
            k -= 1
        k = min(max(k, 0), nseg - 1)
        C[q] = 0.5 * (ua + ub)
        H[q] = 0.5 * (ub - ua)
        ZK[q] = z0 + k * dz
        c4 = 4 * k
        A0[q], A1[q], A2[q], A3[q] = tab[c4], tab[c4 + 1], tab[c4 + 2], tab[c4 + 3]
        D0[q] = tab[c4] - beta
        T[q] = 0.0
        S[q] = 0.0
        O[q] = 0.0
    for i in range(nn):
        xi = xs[i]
        wi = ws[i]
        for q in range(m):
            h = H[q]
            u = C[q] + h * xi
            w = (za + sg * (u * u)) - ZK[q]
            pw = w * (A1[q] + w * (A2[q] + w * A3[q]))
            n = A0[q] + pw
            g = max((D0[q] + pw) * (n + beta), 1e-300)
            f = (h * wi) * (2.0 * u / math.sqrt(g))
            T[q] += f
            S[q] += f * n
            O[q] += f * (n * n)


@njit(cache=True)
def _cell_rows(par, tab, za, sg, beta2, um, kfirst, M, nodes, ga, na, ca, want_err, pan, i, top, err,
               budget):
    """One panel a spline cell (``nodes`` nodes) for the M cells from the first knot out to
    ``um`` (:func:`_n_breaks`), through the SIMD-friendly :func:`_cell_rules`, a block of cells
    at a time.

    Cell j goes to row i + j, or with ``top`` >= 0 to row top - j (z order for a half that
    runs downward: no reversal afterwards).  ``budget`` = (T, S) still to go on this half,
    running totals subtracted as blocks are done (callers pass inf for no limit): once either
    is used up the cells beyond that block are not integrated (the ray ends inside it).
    Returns (pan, the next free row, or with ``top`` the lowest row written; the u where the
    rows end when cut short, else -1)."""
    if M <= 0:
        return pan, (i if top < 0 else top + 1), -1.0
    beta = math.sqrt(beta2)
    pan = _grow(pan, (i + M) if top < 0 else (top + 1))
    isg = 1 if sg > 0 else -1
    nseg = int(par[2])
    # the knots in u, as _breakpoint computes them (same expression, same bits)
    U = np.empty(M + 1)
    for j in range(M):
        U[j] = math.sqrt(sg * (par[0] + (kfirst + isg * j) * par[1] - za))
    U[M] = um
    W = np.empty((11, min(M, _BLOCK)))
    xs, ws = _GLX[nodes, :nodes], _GLW[nodes, :nodes]
    m1 = nodes - 1
    done = M
    for j0 in range(0, M, _BLOCK):
        j1 = min(j0 + _BLOCK, M)
        _cell_rules(par, tab, za, sg, beta, kfirst, j0, j1, U, xs, ws, W)
        for j in range(j0, j1):
            ua = U[j]
            ub = U[j + 1]
            k = kfirst + isg * j
            if isg < 0:
                k -= 1
            q = i + j if top < 0 else top - j
            pan[q, P_UA], pan[q, P_UB], pan[q, P_ZA], pan[q, P_SG], pan[q, P_NN] = ua, ub, za, sg, nodes
            pan[q, P_T], pan[q, P_S], pan[q, P_O] = W[8, j - j0], W[9, j - j0], W[10, j - j0]
            pan[q, P_ZL] = za + ua * ua if sg > 0 else za - ub * ub
            pan[q, P_CELL] = min(max(k, 0), nseg - 1)
            pan[q, P_GA], pan[q, P_NA], pan[q, P_CA] = ga, na, ca
            budget[0] -= W[8, j - j0]
            budget[1] -= W[9, j - j0]
        if want_err:
            _cell_rules(par, tab, za, sg, beta, kfirst, j0, j1, U, _GLX[m1, :m1], _GLW[m1, :m1], W)
            for j in range(j0, j1):
                q = i + j if top < 0 else top - j
                err[0] += abs(pan[q, P_T] - W[8, j - j0])
                err[1] += abs(pan[q, P_S] - W[9, j - j0])
                err[2] += abs(pan[q, P_O] - W[10, j - j0])
        if j1 < M and (budget[0] < 0.0 or budget[1] < 0.0):
            done = j1
            break
    return pan, (i + done) if top < 0 else (top - done + 1), (U[done] if done < M else -1.0)


@njit(cache=True)
def _merged_rows(par, tab, za, sg, beta2, um, kfirst, nn, ga, na, ca, want_err, pan, i, err):
    """Error-controlled panels over several spline cells, from the first knot out to ``um``.

    A C2 cubic spline's integrand is C2 across a knot, its third derivative jumping by about
    dz |n''''| for the spline of a smooth profile.  Gauss-Legendre over K cells then converges
    geometrically in N down to an algebraic floor ~ (jumps) h^4 set by those knots (and by any
    kink the tabulated profile itself has), so the N- vs (N-1)-node difference no longer
    bounds the error.  The test is therefore the one that holds for both regimes: a panel of K
    cells is integrated whole and as its two halves (split at the middle knot); it is accepted
    when they agree to ``MERGE_RTOL`` and the halves are kept (two rows).  An h^4 error falls
    16-fold from whole to halves, a geometric one faster, so the kept value's error is below
    the difference by >= 15x; that difference is the panels' error estimate.  Otherwise K
    shrinks (step-size control on the h^4 law) down to one cell, where the integrand is
    analytic; a cell that still fails (only the end polynomial extrapolated beyond the grid
    is long enough) is bisected in u.  Panel ends are knots, so no node sits on a knot.

    Returns (pan, next free row).
    """
    M = _n_breaks(par, za, sg, um, kfirst)
    c = 1                                            # first cell of the next panel
    ua = _breakpoint(_STRAT, par, za, sg, um, 0.0, kfirst, 1)
    K = _MERGE_K0
    sub_b = -1.0                                     # > 0: bisecting inside cell c, trial end
    depth = 0
    have = False                                     # a rule over [ua, cub] known from a split
    cub, ct, cs, co = 0.0, 0.0, 0.0, 0.0
    while c <= M:
        if sub_b > 0.0:
            ub = sub_b
            um_ = 0.5 * (ua + ub)
        else:
            K = min(K, M - c + 1)
            ub = _breakpoint(_STRAT, par, za, sg, um, 0.0, kfirst, c + K) if c + K <= M else um
            if K >= 2:
                um_ = _breakpoint(_STRAT, par, za, sg, um, 0.0, kfirst, c + K // 2)
            else:
                um_ = 0.5 * (ua + ub)
        if have and cub == ub:
            t, s, o = ct, cs, co
        else:
            t, s, o = _gauss(_STRAT, par, tab, za, sg, beta2, ua, ub, nn, -1, ga, na, ca)
        tl, sl, ol = _gauss(_STRAT, par, tab, za, sg, beta2, ua, um_, nn, -1, ga, na, ca)
        tr, sr, orr = _gauss(_STRAT, par, tab, za, sg, beta2, um_, ub, nn, -1, ga, na, ca)
        th, sh, oh = tl + tr, sl + sr, ol + orr
        et, es, eo = abs(t - th), abs(s - sh), abs(o - oh)
        rel = max(et / th, es / sh, eo / oh) if th > 0.0 and sh > 0.0 and oh > 0.0 else np.inf
        ratio = (MERGE_RTOL / rel) ** 0.25 if rel > 0.0 else 4.0
        if not rel <= MERGE_RTOL and depth < 48:
            have, cub, ct, cs, co = True, um_, tl, sl, ol     # the left half is the next whole
            if sub_b < 0.0 and K > 1:
                K = K // 2
            else:
                sub_b = um_
                depth += 1
            continue
        # (depth 48 is not reached for a finite spline; the estimate records what is left)
        have = False
        pan = _grow(pan, i + 2)
        for r, (a, b, tt, ss, oo) in enumerate(((ua, um_, tl, sl, ol), (um_, ub, tr, sr, orr))):
            q = i + r
            pan[q, P_UA], pan[q, P_UB], pan[q, P_ZA], pan[q, P_SG], pan[q, P_NN] = a, b, za, sg, nn
            pan[q, P_T], pan[q, P_S], pan[q, P_O] = tt, ss, oo
            pan[q, P_ZL] = za + a * a if sg > 0 else za - b * b
            pan[q, P_CELL] = -1.0
            pan[q, P_GA], pan[q, P_NA], pan[q, P_CA] = ga, na, ca
        i += 2
        if want_err:
            err[0] += et
            err[1] += es
            err[2] += eo
        ua = ub
        depth = 0
        if sub_b > 0.0:
            cell_end = _breakpoint(_STRAT, par, za, sg, um, 0.0, kfirst, c + 1) if c + 1 <= M else um
            if ua >= cell_end:
                sub_b = -1.0
                c += 1
                K = 1
            else:
                sub_b = cell_end
        else:
            c += K
            K = max(1, min(_MERGE_KMAX, int(K * min(4.0, 0.8 * ratio))))
    return pan, i


@njit(cache=True)
def _half(kind, par, tab, za, zm, sg, beta2, turn, nodes, du, want_err, pan, i0, err, merge_nodes,
          budget):
    """Panels of the half leg from anchor ``za`` to ``zm`` (outward order) into rows i0...

    Returns (pan, first row, next free row, whether the rows are in z order, the u where the
    rows end if cut short, else -1).  A half that runs downward (``sg`` < 0) comes out in
    outward order, to be reversed, except on the one-panel-a-cell path, which writes it in z
    order (from row i0 + cells down; a half cut short then starts above i0).  ``budget`` =
    (T, S) the ray has left (inf: no limit): the one-panel-a-cell rows stop a block past it
    (:func:`_cell_rows`), the half then ends short of ``zm``.  ``err`` accumulates
    |I_N - I_{N-1}| for T, S, O.
    With ``merge_nodes`` > 0 the spline cells beyond the anchor's are merged into
    error-controlled panels of that many nodes (:func:`_merged_rows`).
    """
    um = math.sqrt(abs(zm - za))
    if um == 0.0:
        return pan, i0, i0, True, -1.0
    ga, _, dga = _g(kind, par, tab, za, beta2)
    nnear = min(nodes + 6, _MAXN)
    kfirst = 0
    if kind == _STRAT:
        f = (za - par[0]) / par[1]
        if sg > 0:
            kfirst = int(math.floor(f)) + 1
            if kfirst < 1:
                kfirst = 1
        else:
            kfirst = int(math.ceil(f)) - 1
            if kfirst > int(par[2]) - 1:
                kfirst = int(par[2]) - 1
        # a knot that coincides with the anchor (to rounding) is not a panel end
        if sg * (par[0] + kfirst * par[1] - za) <= 1e-9 * par[1]:
            kfirst += int(sg)
    i = i0
    u1 = _breakpoint(kind, par, za, sg, um, du, kfirst, 1)
    near = _rho(kind, par, tab, za, sg, beta2, turn, ga, dga, u1) > 0.01
    if near:
        # Geometric grading towards the anchor until g is within 1 % of its leading behaviour.
        levels = 0
        uj = u1
        while levels < 60:
            uj *= 0.5
            levels += 1
            if _rho(kind, par, tab, za, sg, beta2, turn, ga, dga, uj) <= 0.01:
                break
        pan[i, P_UA], pan[i, P_UB], pan[i, P_NN] = 0.0, uj, nnear
        i += 1
        for lev in range(levels, 0, -1):
            a = u1 * 0.5 ** lev
            pan[i, P_UA], pan[i, P_UB], pan[i, P_NN] = a, (2.0 * a if lev > 1 else u1), nnear
            i += 1
    fast = kind == _STRAT and not near and merge_nodes <= 0 and u1 < um
    M = 0
    down = False
    i_first = i0
    if fast:
        M = _n_breaks(par, za, sg, um, kfirst)
        # downward: the anchor's panel is the highest, the cells go below it in z order
        down = sg < 0 and M > 0
        if down:
            i = i_first = i0 + M
            pan = _grow(pan, i + 1)
    if not near:
        pan[i, P_UA], pan[i, P_UB], pan[i, P_NN] = 0.0, u1, nodes
        i += 1
    if not fast and (kind != _STRAT or merge_nodes <= 0):
        ua = u1
        j = 2
        while ua < um:
            ub = _breakpoint(kind, par, za, sg, um, du, kfirst, j)
            if ub > ua:
                pan[i, P_UA], pan[i, P_UB] = ua, ub
                pan[i, P_NN] = nnear if (near and ub - ua > 0.05 * ua) else nodes
                i += 1
                ua = ub
            j += 1
    pan[i_first:i, P_ZA] = za
    pan[i_first:i, P_SG] = sg
    # anchor data for the cancellation-free g: the anchor's cell is the one the first panel
    # starts in, on the side the half extends to
    ca = -1
    if kind == _STRAT:
        ca = int(math.floor((za + sg * 1e-6 * par[1] - par[0]) / par[1]))
        ca = min(max(ca, 0), int(par[2]) - 1)
    _, _, na = _nz(kind, par, tab, za)
    gstore = 0.0 if turn else ga
    pan[i_first:i, P_GA] = gstore
    pan[i_first:i, P_NA] = na
    pan[i_first:i, P_CA] = ca
    _integrate_rows(kind, par, tab, beta2, want_err, pan, i_first, i, err)
    uend = -1.0
    first = i0
    if fast:
        budget[0] -= pan[i_first, P_T]
        budget[1] -= pan[i_first, P_S]
        if down:
            pan, first, uend = _cell_rows(par, tab, za, sg, beta2, um, kfirst, M, nodes, gstore, na, ca,
                                          want_err, pan, np.int64(0), i_first - 1, err, budget)
        else:
            pan, i, uend = _cell_rows(par, tab, za, sg, beta2, um, kfirst, M, nodes, gstore, na, ca,
                                      want_err, pan, i, np.int64(-1), err, budget)
    elif kind == _STRAT and merge_nodes > 0 and u1 < um:
        pan, i = _merged_rows(par, tab, za, sg, beta2, um, kfirst, merge_nodes, gstore, na,
                              ca, want_err, pan, i, err)
    return pan, first, i, sg > 0 or down, uend


@njit(cache=True)
def _grow(a, need):
    if need <= a.shape[0]:
        return a
    cap = max(need, 2 * a.shape[0])
    b = np.empty((cap, a.shape[1]))
    # element loops: a slice assignment drags in Numba's broadcast-error formatting (~5 s of compile)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            b[i, j] = a[i, j]
    return b


@njit(cache=True)
def _straight_piece(pie, npie, r, m, s, L, opl, n, w, P, dx, dy, dz):
    """Record a straight piece of length L from P along (dx, dy, dz) as row npie; returns pie."""
    pie = _grow(pie, npie + 1)
    q = pie[npie]
    q[Q_KIND] = 0.0
    q[Q_REG] = r
    q[Q_S0] = s
    q[Q_S1] = s + L
    q[Q_O0] = opl
    q[Q_O1] = opl + n * L
    q[Q_W] = w
    q[Q_ERR] = 0.0
    q[Q_MED] = m
    q[Q_X], q[Q_Y], q[Q_Z] = P[0], P[1], P[2]
    q[Q_DX], q[Q_DY], q[Q_DZ] = dx, dy, dz
    q[Q_N] = n
    return pie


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


@njit(cache=True)
def _leg_at_z(kind, par, tab, pan, legrow, z):
    """Cumulative (T, S, O) from the leg's z_lo to height z (clamped into the leg)."""
    p0, p1, beta2 = int(legrow[L_P0]), int(legrow[L_P1]), legrow[L_B2]
    if p1 <= p0 or z <= legrow[L_ZLO]:
        return 0.0, 0.0, 0.0
    if z >= legrow[L_ZHI]:
        return legrow[L_T], legrow[L_S], legrow[L_O]
    lo, hi = p0, p1 - 1
    while lo < hi:  # last panel whose lower end is <= z
        mid = (lo + hi + 1) // 2
        if pan[mid, P_ZL] <= z:
            lo = mid
        else:
            hi = mid - 1
    r = lo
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
    lo, hi = p0, p1 - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if pan[mid, col] <= target:
            lo = mid
        else:
            hi = mid - 1
    r = lo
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


@njit(cache=True)
def _trace_kernel(boxes, box_medium, kinds, pars, tab, off, origin, direction, r0, w0, s0, opl0,
                  frac_s, policy, max_events, max_length, nodes, du, want_err, max_legs, merge_nodes):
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
        par = pars[m]
        tb = tab[off[m]:off[m + 1]]
        b = boxes[r]
        ax = -1
        side = 0
        if kind == _HOM:
            # ---------------------------------------------------------- straight segment
            pm = math.sqrt(p[0] ** 2 + p[1] ** 2 + p[2] ** 2)
            d0, d1, d2 = p[0] / pm, p[1] / pm, p[2] / pm
            dd = (d0, d1, d2)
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
            if ax < 0:
                status = ST_STUCK
                break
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
                status = ST_MAX_LENGTH
                break
            P[ax] = face
        else:
            # ---------------------------------------------------------- curved segment
            beta2 = p[0] * p[0] + p[1] * p[1]
            beta = math.sqrt(beta2)
            if beta > 0.0:
                ex, ey = p[0] / beta, p[1] / beta
            else:
                ex, ey = 1.0, 0.0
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
                # horizontal ray on an extremum of n (or a flat stretch): a straight line
                n = math.sqrt(g0 + beta2)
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
                    status = ST_MAX_LENGTH if trunc else ST_STUCK
                    break
                P[hax] = b[2 * hax + 1] if hside > 0 else b[2 * hax]
                ax, side = hax, hside
                p[2] = 0.0
            else:
                zero_legs = 0
                while True:
                    nlegs_used += 1
                    if nlegs_used > max_legs:
                        status = ST_MAX_LEGS
                        break
                    if zero_legs > 2:
                        # turning back and forth on the spot: no direction lets the ray move
                        status = ST_STUCK
                        break
                    zface = b[5] if sigma > 0 else b[4]
                    # -- turning point (cached: legs of a bouncing beam repeat exactly)
                    ze = 0.0
                    is_turn = False
                    lid = -1
                    partial = False
                    for c in range(ncache):
                        cc = cache[c]
                        if (cc[0] == z and cc[1] == sigma and cc[2] == beta2 and cc[3] == r
                                and cc[4] == (1.0 if start_turn else 0.0)):
                            ze = cc[5]
                            is_turn = cc[6] >= 0.0
                            lid = int(abs(cc[6])) - 1
                            break
                    if lid < 0:
                        ze, is_turn = _find_turn(kind, par, tb, beta2, z, sigma, zface, start_turn)
                        if is_turn:
                            # The root of g is fixed only to rounding; a turning point met before
                            # with this beta (e.g. the laser's own horizontal start) is the same
                            # point, and snapping onto it lets the legs repeat bitwise (cache).
                            tol = 64.0 * 2.2e-16 * max(abs(ze), b[5] - b[4])
                            for c in range(ncache):
                                cc = cache[c]
                                if cc[2] == beta2 and cc[3] == r and cc[4] == 1.0 and abs(cc[0] - ze) <= tol:
                                    ze = cc[0]
                                    break
                        zlo, zhi = min(z, ze), max(z, ze)
                        lo_t = (start_turn if sigma > 0 else is_turn)
                        hi_t = (is_turn if sigma > 0 else start_turn)
                        for c in range(nleg):
                            lr = leg[c]
                            if (lr[L_ZLO] == zlo and lr[L_ZHI] == zhi and lr[L_B2] == beta2
                                    and lr[L_REG] == r):
                                lid = c
                                break
                        partial = False
                        if lid < 0:
                            t_left = (hexit - h) / beta if beta > 0.0 else np.inf
                            pan, p0, np1, T, S, O, eT, eS, eO, zcut = _build_leg(
                                kind, par, tb, zlo, zhi, beta2, lo_t, hi_t, nodes, du, want_err,
                                pan, npan, merge_nodes, sigma, t_left, max_length - s)
                            partial = not math.isnan(zcut)
                            if partial:
                                # the ray ends inside: a leg of its own, never reused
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
                            lid = nleg
                            nleg += 1
                            npan = np1
                        if not partial:
                            cache = _grow(cache, ncache + 1)
                            cc = cache[ncache]
                            cc[0], cc[1], cc[2], cc[3] = z, sigma, beta2, r
                            cc[4] = 1.0 if start_turn else 0.0
                            cc[5] = ze
                            cc[6] = (lid + 1.0) if is_turn else -(lid + 1.0)
                            ncache += 1
                    lr = leg[lid]
                    T, S, O = lr[L_T], lr[L_S], lr[L_O]
                    if sigma > 0:
                        cT0, cS0, cO0 = 0.0, 0.0, 0.0
                    else:
                        cT0, cS0, cO0 = T, S, O
                    legerr = lr[L_NMAX] * lr[L_ET] + lr[L_ES]
                    # -- where does this leg end: vertical face, max length, or its end
                    mode = 0  # 0 full leg, 1 vertical face, 2 truncated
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
                        zend, cT, cS, cO = _leg_invert(kind, par, tb, pan, lr, 0,
                                                       cT0 + sigma * dT)
                        dS = abs(cS - cS0)
                    if s + dS > max_length or (partial and mode == 0):
                        mode = 2
                        dS = max_length - s
                        zend, cT, cS, cO = _leg_invert(kind, par, tb, pan, lr, 1,
                                                       cS0 + sigma * dS)
                        dT = abs(cT - cT0)
                    dO = abs(cO - cO0)
                    if mode == 1:
                        dS = abs(cS - cS0)
                    if dS > 0.0 or mode != 0:
                        pie = _grow(pie, npie + 1)
                        q = pie[npie]
                        q[Q_KIND] = 1.0
                        q[Q_REG] = r
                        q[Q_S0] = s
                        q[Q_S1] = s + dS
                        q[Q_O0] = opl
                        q[Q_O1] = opl + dO
                        q[Q_W] = w
                        q[Q_ERR] = legerr
                        q[Q_MED] = m
                        q[Q_HX] = hx0 + ex * h
                        q[Q_HY] = hy0 + ey * h
                        q[Q_ZS] = z
                        q[Q_EX], q[Q_EY], q[Q_BETA] = ex, ey, beta
                        q[Q_LEG] = lid
                        q[Q_SIG] = sigma
                        q[Q_ZE] = zend
                        q[Q_CT], q[Q_CS], q[Q_CO] = cT0, cS0, cO0
                        npie += 1
                    s += dS
                    opl += dO
                    h = hexit if mode == 1 else h + beta * dT
                    if mode == 2:
                        P[0], P[1], P[2] = hx0 + ex * h, hy0 + ey * h, zend
                        status = ST_MAX_LENGTH
                        break
                    if mode == 1:
                        P[0], P[1], P[2] = hx0 + ex * h, hy0 + ey * h, zend
                        P[hax] = b[2 * hax + 1] if hside > 0 else b[2 * hax]
                        ge, _, _ = _g(kind, par, tb, zend, beta2)
                        p[0], p[1] = beta * ex, beta * ey
                        p[2] = sigma * math.sqrt(max(ge, 0.0))
                        ax, side = hax, hside
                        break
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
                    ax, side = 2, (1 if sigma > 0 else -1)
                    break
                if status >= 0:
                    break
        # ---------------------------------------------------------- the face
        rt = _region_after(boxes, P, ax, side)
        ev = _grow(ev, nev + 1)
        if rt < 0:
            e = ev[nev]
            e[E_X], e[E_Y], e[E_Z] = P[0], P[1], P[2]
            e[E_KIND] = EXIT
            e[E_RF], e[E_RT] = r, -1
            n1 = math.sqrt(_n2_at(kinds, pars, tab, off, box_medium[r], P[2]))
            e[E_N1], e[E_N2] = n1, n1
            e[E_R], e[E_T] = 0.0, 1.0
            e[E_WIN], e[E_W] = w, w
            e[E_S], e[E_OPL] = s, opl
            e[E_AX], e[E_AY], e[E_AZ], e[E_AW] = 0.0, 0.0, 0.0, 0.0
            e[E_AXIS], e[E_SIDE] = ax, side
            nev += 1
            status = ST_EXIT
            break
        m1, m2 = box_medium[r], box_medium[rt]
        n1sq = _n2_at(kinds, pars, tab, off, m1, P[2])
        n2sq = _n2_at(kinds, pars, tab, off, m2, P[2])
        if n1sq == n2sq:
            r = rt   # no optical interface (air to air)
            continue
        if nev >= max_events:
            status = ST_MAX_EVENTS
            break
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
        e = ev[nev]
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


# --------------------------------------------------------------------------- Python API


@dataclass
class StratifiedPath:
    """The exact laser path through a scene of z-only media (result of :func:`trace_stratified`).

    Attributes
    ----------
    events : ndarray (structured, ``EVENT_DTYPE``; a property built on first use)
        One row per interface event in path order: ``pos`` (3,), ``kind`` (``REFRACT``,
        ``REFLECT``, ``TIR``, ``EXIT``; the branch followed), ``region_from``, ``region_to``
        (box indices, -1 outside the world), ``n1``, ``n2``, ``R``, ``T``, ``weight_in``,
        ``weight`` (after the event), ``s``, ``opl`` (arc length, optical path there), ``alt_dir``
        (unit direction of the branch not followed, zeros for TIR), ``alt_weight``, ``axis`` and
        ``side`` of the face (normal axis 0/1/2 and the crossing direction +-1).
    length, opl, weight : float
        Arc length (m) and optical path length (m) at the end, and the final Fresnel weight.
    s_start : float
        Arc length at the start (0 for a laser ray; the event's for a traced branch).
    status : str
        Why the path ended (``STATUS_NAMES``).
    error_estimate : float
        Bound on the quadrature's position error anywhere on the path, m (sum over the legs of
        max|p| |dT| + |dS| from the N vs N-1 node comparison; 0 if not estimated).
    nodes : int
        Gauss-Legendre nodes per regular panel.
    legs_evaluated : int
        Distinct monotone legs integrated (repeated arches reuse them).
    frac_s, policy : float, str
        Polarisation split and branch policy the path was traced with.
    """

    length: float
    opl: float
    s_start: float
    weight: float
    status: str
    error_estimate: float
    nodes: int
    legs_evaluated: int
    frac_s: float
    policy: str
    _ev: np.ndarray = field(repr=False)
    _pieces: np.ndarray = field(repr=False)
    _legs: np.ndarray = field(repr=False)
    _panels: np.ndarray = field(repr=False)
    _media: tuple = field(repr=False)

    # ------------------------------------------------------------------ structure
    @cached_property
    def events(self) -> np.ndarray:
        """Interface events in path order (structured array, ``EVENT_DTYPE``)."""
        ev = self._ev
        events = np.empty(len(ev), EVENT_DTYPE)
        events["pos"] = ev[:, E_X:E_Z + 1]
        for name, col in (("kind", E_KIND), ("region_from", E_RF), ("region_to", E_RT),
                          ("axis", E_AXIS), ("side", E_SIDE)):
            events[name] = ev[:, col].astype(np.int64)
        for name, col in (("n1", E_N1), ("n2", E_N2), ("R", E_R), ("T", E_T),
                          ("weight_in", E_WIN), ("weight", E_W), ("s", E_S), ("opl", E_OPL),
                          ("alt_weight", E_AW)):
            events[name] = ev[:, col]
        events["alt_dir"] = ev[:, E_AX:E_AZ + 1]
        return events

    @property
    def event_positions(self) -> np.ndarray:
        """(k, 3) positions of the events (cheap: no structured array)."""
        return self._ev[:, E_X:E_Z + 1].copy()

    @property
    def pieces(self) -> np.ndarray:
        """Straight segments and curved legs in path order (structured, ``PIECE_DTYPE``)."""
        q = self._pieces
        out = np.empty(len(q), PIECE_DTYPE)
        out["curved"] = q[:, Q_KIND] == 1.0
        out["region"] = q[:, Q_REG].astype(np.int64)
        out["s0"], out["s1"] = q[:, Q_S0], q[:, Q_S1]
        out["opl0"], out["opl1"] = q[:, Q_O0], q[:, Q_O1]
        curved = out["curved"]
        out["z0"] = np.where(curved, q[:, Q_ZS], q[:, Q_Z])
        out["z1"] = np.where(curved, q[:, Q_ZE], q[:, Q_Z] + (q[:, Q_S1] - q[:, Q_S0]) * q[:, Q_DZ])
        out["weight"] = q[:, Q_W]
        out["error"] = q[:, Q_ERR]
        return out

    @property
    def n_panels(self) -> int:
        """Quadrature panels evaluated for the whole path."""
        legs = self._legs
        return int((legs[:, L_P1] - legs[:, L_P0]).sum()) if len(legs) else 0

    def event_list(self) -> list[dict]:
        """The events as a list of plain dicts (``kind`` as its name)."""
        out = []
        for e in self.events:
            d = {k: (e[k].tolist() if np.ndim(e[k]) else e[k].item()) for k in EVENT_DTYPE.names}
            d["kind"] = EVENT_NAMES[int(e["kind"])]
            out.append(d)
        return out

    # ------------------------------------------------------------------ evaluation
    def _eval(self, s: np.ndarray):
        if len(self._pieces) == 0:
            raise InputError("StratifiedPath: the path is empty (the ray started on the world's boundary).")
        if isinstance(s, (float, int, np.floating, np.integer)) and not isinstance(s, bool):
            # one arc length (the commonest call: the end point) without the array round trip
            sf = float(s)
            if not math.isfinite(sf):
                raise InputError("StratifiedPath: arc lengths must be finite numbers.")
            s = np.array([min(max(sf, self.s_start), self.length)])
        else:
            s = np.ascontiguousarray(np.asarray(s, float).ravel())
            if not np.isfinite(s).all():
                raise InputError("StratifiedPath: arc lengths must be finite numbers.")
            s = np.clip(s, self.s_start, self.length)
        pos = np.empty((len(s), 3))
        dirs = np.empty((len(s), 3))
        opl = np.empty(len(s))
        kind, par, tab, off = self._media
        _eval_kernel(self._pieces, self._legs, self._panels, kind, par, tab, off, s, pos, dirs, opl)
        return pos, dirs, opl

    def point_at(self, s: float | np.ndarray) -> np.ndarray:
        """Exact position(s) at arc length ``s`` (m, clipped to [s_start, length]): (3,) or (N, 3)."""
        pos = self._eval(s)[0]
        return pos[0] if np.ndim(s) == 0 else pos.reshape(np.shape(s) + (3,))

    def direction_at(self, s: float | np.ndarray) -> np.ndarray:
        """Unit direction(s) of the ray at arc length ``s``."""
        d = self._eval(s)[1]
        return d[0] if np.ndim(s) == 0 else d.reshape(np.shape(s) + (3,))

    def opl_at(self, s: float | np.ndarray) -> np.ndarray | float:
        """Optical path length at arc length ``s``."""
        o = self._eval(s)[2]
        return float(o[0]) if np.ndim(s) == 0 else o.reshape(np.shape(s))

    def sample(self, ds_or_n: float | int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points along the whole path, uniformly spaced in arc length.

        Parameters
        ----------
        ds_or_n : int or float
            An int is a number of points (first at the start, last at the end); a float a
            spacing in metres (the end point is appended).

        Returns
        -------
        positions : ndarray (N, 3)
        s : ndarray (N,)
            Arc length of each point, m.
        opl : ndarray (N,)
            Optical path length of each point, m.
        """
        if isinstance(ds_or_n, (int, np.integer)) and not isinstance(ds_or_n, bool):
            if ds_or_n < 2:
                raise InputError("StratifiedPath.sample: the number of points must be at least 2.")
            s = np.linspace(self.s_start, self.length, int(ds_or_n))
        else:
            ds = float(ds_or_n)
            if not ds > 0.0 or not math.isfinite(ds):
                raise InputError("StratifiedPath.sample: the spacing must be a positive length in metres.")
            s = np.arange(self.s_start, self.length, ds)
            if len(s) == 0 or s[-1] < self.length:
                s = np.append(s, self.length)
        pos, _, opl = self._eval(s)
        return pos, s, opl

    def curved_pieces(self) -> np.ndarray:
        """Indices (into :attr:`pieces`) of the curved legs; z is monotone on each."""
        return np.flatnonzero(self._pieces[:, Q_KIND] == 1.0)

    def xy_at_z(self, piece: int, z: float | np.ndarray) -> np.ndarray:
        """Exact horizontal position (x, y) where curved leg ``piece`` is at height ``z``.

        ``z`` is clipped to the leg's z range.  Returns (2,) or (N, 2).
        """
        q = self._pieces[piece]
        if q[Q_KIND] != 1.0:
            raise InputError(f"StratifiedPath.xy_at_z: piece {piece} is a straight segment, not a curved leg.")
        zs = np.ascontiguousarray(np.atleast_1d(np.asarray(z, float)))
        lo, hi = min(q[Q_ZS], q[Q_ZE]), max(q[Q_ZS], q[Q_ZE])
        out = np.empty((len(zs), 2))
        _xy_at_z_kernel(q, self._legs, self._panels, *self._media, np.clip(zs, lo, hi), out)
        return out[0] if np.ndim(z) == 0 else out

    def crossings_at_z(self, z: float) -> np.ndarray:
        """All points (k, 3) where the curved legs of the path pass through height ``z``."""
        pts = []
        for k in self.curved_pieces():
            q = self._pieces[k]
            lo, hi = min(q[Q_ZS], q[Q_ZE]), max(q[Q_ZS], q[Q_ZE])
            if lo <= z <= hi and hi > lo:
                xy = self.xy_at_z(int(k), z)
                pts.append([xy[0], xy[1], z])
        return np.array(pts).reshape(-1, 3)


def _pack(scene: Scene) -> tuple:
    """``Scene.packed()`` less the scattering coefficients, built a few times faster (this is
    on the forward model's path: every evaluation of a fit packs a new liquid)."""
    media = scene.media
    kind = np.array([m.kind for m in media], np.int64)
    par = np.array([m.params for m in media], float)
    tabs = [m.table for m in media]
    off = np.empty(len(tabs) + 1, np.int64)
    off[0] = 0
    acc = 0
    for i, t in enumerate(tabs):
        acc += len(t)
        off[i + 1] = acc
    tab = np.concatenate(tabs).astype(float, copy=False)
    return (np.ascontiguousarray(scene.boxes, float), np.asarray(scene.box_medium, np.int64),
            kind, par, tab, off)


def _check_scene(scene: Scene) -> None:
    boxes = np.asarray(scene.boxes, float)
    for i, mi in enumerate(scene.box_medium):
        m = scene.media[int(mi)]
        name = scene.names[i] if i < len(scene.names) else str(i)
        if m.kind not in Z_ONLY_KINDS:
            raise InputError(f"scene box '{name}': the stratified solver needs a medium whose index "
                             f"depends on z only (homogeneous, stratified, linear_n2, sech), not kind {m.kind}.")
        if m.kind != md.HOMOGENEOUS:
            b = boxes[i]
            for j in range(i):
                c = boxes[j]
                if (c[0] < b[1] and b[0] < c[1] and c[2] < b[3] and b[2] < c[3]
                        and c[4] < b[5] and b[4] < c[5]):
                    raise InputError(f"scene box '{name}': a graded box must not be overlapped by a "
                                     f"box of higher priority ('{scene.names[j] if j < len(scene.names) else j}').")


_PACK_ATTR = "_stratified_packed"


def _fingerprint(scene: Scene) -> tuple:
    return (id(scene.boxes), id(scene.box_medium), id(scene.media), len(scene.media),
            tuple((id(m), m.kind, id(m.params), id(m.table)) for m in scene.media))


def _packed(scene: Scene) -> tuple:
    """Checked and packed arrays of ``scene``, cached on the object.

    Checking and packing cost ~5 us, as much as a short trace; a scene is reused for many rays
    (a beam's sub-rays, a sweep), so the result is kept on the Scene, keyed by the identity of
    its arrays and media: replacing any of them (``scene.media[0] = liquid``, a new ``boxes``
    array) repacks.  Changing the *values* of those arrays in place after tracing is not
    detected; build a new Scene (as ``tank_scene`` does) instead.
    """
    key = _fingerprint(scene)
    hit = scene.__dict__.get(_PACK_ATTR)
    if hit is not None and hit[0] == key:
        return hit[1]
    _check_scene(scene)
    packed = _pack(scene)
    scene.__dict__[_PACK_ATTR] = (key, packed)
    return packed


def _check_options(name: str, policy: str, frac_s: float, nodes: int, max_length: float, max_events: int,
                   du: float, merge_nodes: int) -> None:
    if policy not in POLICIES:
        raise InputError(f"{name}: policy must be one of {sorted(POLICIES)}, not {policy!r}.")
    if not 0.0 <= frac_s <= 1.0:
        raise InputError(f"{name}: frac_s must lie in [0, 1].")
    if not (isinstance(nodes, (int, np.integer)) and 2 <= nodes <= _MAXN - 6):
        raise InputError(f"{name}: nodes must be an integer in [2, {_MAXN - 6}].")
    if not (isinstance(merge_nodes, (int, np.integer)) and (merge_nodes == 0 or 2 <= merge_nodes <= _MAXN)):
        raise InputError(f"{name}: merge_nodes must be 0 (one panel a spline cell) or an integer in [2, {_MAXN}].")
    if not (max_length > 0.0 and math.isfinite(max_length)):
        raise InputError(f"{name}: max_length must be a positive length in metres.")
    if not (int(max_events) >= 1):
        raise InputError(f"{name}: max_events must be at least 1.")
    if not du > 0.0:
        raise InputError(f"{name}: du must be positive.")


def trace_stratified(scene: Scene, origin: np.ndarray, direction: np.ndarray, *, frac_s: float = 0.5,
                     policy: str = "dominant", max_events: int = 200, max_length: float = 3.0,
                     nodes: int = DEFAULT_NODES, du: float = DEFAULT_DU, weight: float = 1.0,
                     region: int | None = None, s0: float = 0.0, opl0: float = 0.0,
                     error_estimate: bool = True, max_legs: int = 100000,
                     merge_nodes: int = DEFAULT_MERGE_NODES) -> StratifiedPath:
    """Trace the exact path of a ray through a scene of z-only media.

    Straight lines in homogeneous boxes, invariant quadrature in graded ones, Snell refraction and
    Fresnel reflection at every face where the index jumps; at each split the branch chosen by
    ``policy`` is followed and the other one recorded in the event list.

    Parameters
    ----------
    scene : Scene
        Boxes and media (:func:`pipeline.optics.scene.tank_scene`).  Its checked, packed arrays are
        cached on it (see :func:`_packed`): build a new Scene rather than editing its arrays.
    origin, direction : array_like (3,)
        Start point (inside the world box) and direction (any length > 0).
    frac_s : float
        Fraction of the beam power that is s-polarised (Fresnel weights).
    policy : {'dominant', 'transmit', 'reflect'}
        Branch followed at a split: the larger of R and T, always the transmitted one, or always
        the reflected one.  Total internal reflection is R = 1 under every policy.
    max_events : int
        Interface events after which tracing stops.
    max_length : float
        Arc length (m) after which tracing stops (the last piece is cut there).
    nodes : int
        Gauss-Legendre nodes per regular quadrature panel (2..18); near-grazing ends use nodes + 6.
    du : float
        Panel width in u = sqrt|z - z_end| (m^0.5) for the analytic media.
    weight : float
        Initial weight of the ray.
    region : int, optional
        Box the ray starts in; default: the first box containing ``origin``.  Give it for a ray
        that starts on a face (a recorded branch: see :func:`trace_alternative`).
    s0, opl0 : float
        Arc length and optical path already travelled (``max_length`` counts from 0).
    error_estimate : bool
        Also integrate every panel with nodes - 1 to bound the quadrature error.
    max_legs : int
        Safety limit on the number of monotone legs.
    merge_nodes : int
        0 (default): one panel per spline cell, on which the integrand is analytic.  N >= 2:
        spline panels over several cells with N nodes each, accepted only where the whole-panel
        rule and its two halves agree to ``MERGE_RTOL`` (:func:`_merged_rows`).  This pays for
        splines of smooth profiles; on the sucrose profiles (whose n(w) table puts kinks into
        n(z)) panels stay at 2-4 cells and the default is faster.

    Returns
    -------
    StratifiedPath
    """
    o = np.asarray(origin, float).ravel()
    d = np.asarray(direction, float).ravel()
    # (x.x is finite exactly when every coordinate is, short of overflow: cheaper than isfinite)
    if o.shape != (3,) or not math.isfinite(float(o @ o)):
        raise InputError("trace_stratified: origin must be 3 finite coordinates.")
    dd = float(d @ d) if d.shape == (3,) else math.nan
    if not (math.isfinite(dd) and dd > 0.0):
        raise InputError("trace_stratified: direction must be 3 finite numbers, not all zero.")
    _check_options("trace_stratified", policy, frac_s, nodes, max_length, max_events, du, merge_nodes)
    boxes, box_medium, kind, par, tab, off = _packed(scene)
    if region is None:
        r0 = _region_of(boxes, o)
        if r0 < 0:
            raise InputError("trace_stratified: origin lies outside the scene's world box.")
    else:
        r0 = int(region)
        b = boxes[r0] if 0 <= r0 < len(boxes) else None
        if b is None or not (b[0] <= o[0] <= b[1] and b[2] <= o[1] <= b[3] and b[4] <= o[2] <= b[5]):
            raise InputError(f"trace_stratified: region {region} is not a box that contains the origin.")
    if not s0 < max_length:
        raise InputError("trace_stratified: s0 must be shorter than max_length.")
    st, pie, ev, leg, pan, s, opl, w, nlegs = _trace_kernel(
        boxes, box_medium, kind, par, tab, off, o, d, r0, float(weight), float(s0), float(opl0),
        float(frac_s), POLICIES[policy], int(max_events), float(max_length), int(nodes), float(du),
        bool(error_estimate), int(max_legs), int(merge_nodes))
    return StratifiedPath(
        length=float(s), opl=float(opl), s_start=float(s0), weight=float(w), status=STATUS_NAMES[st],
        error_estimate=float(pie[:, Q_ERR].sum()) if error_estimate and len(pie) else 0.0,
        nodes=int(nodes), legs_evaluated=len(leg), frac_s=float(frac_s), policy=policy, _ev=ev,
        _pieces=pie, _legs=leg, _panels=pan,
        _media=(kind, par, tab, off))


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


@dataclass
class StratifiedBatch:
    """Result of :func:`trace_stratified_many`: one row per ray.

    Attributes
    ----------
    end, end_direction : ndarray (N, 3)
        Exact position and unit direction at the end of each path (NaN for an empty path).
    length, opl, weight : ndarray (N,)
        Arc length, optical path length and Fresnel weight at the end.
    status : ndarray of int (N,)
        Why each path ended, an index into ``STATUS_NAMES``.
    error_estimate : ndarray (N,)
        Quadrature error bound of each path, m (0 unless requested).
    points : ndarray (N, M, 3)
        Positions at the arc lengths ``s_out`` (clipped to [0, length]); M = 0 without them.
    """

    end: np.ndarray
    end_direction: np.ndarray
    length: np.ndarray
    opl: np.ndarray
    weight: np.ndarray
    status: np.ndarray
    error_estimate: np.ndarray
    points: np.ndarray

    @property
    def status_names(self) -> list[str]:
        """``status`` as names."""
        return [STATUS_NAMES[int(k)] for k in self.status]


def trace_stratified_many(scene: Scene, origins: np.ndarray, directions: np.ndarray, *,
                          s_out: np.ndarray | None = None, frac_s: float = 0.5, policy: str = "dominant",
                          max_events: int = 200, max_length: float = 3.0, nodes: int = DEFAULT_NODES,
                          du: float = DEFAULT_DU, weight: float = 1.0, error_estimate: bool = False,
                          max_legs: int = 100000, merge_nodes: int = DEFAULT_MERGE_NODES) -> StratifiedBatch:
    """Trace many rays through a scene of z-only media in parallel (Numba ``prange``).

    Each ray is exactly the path :func:`trace_stratified` would trace from the same start with
    the same options (the same kernel, bit for bit); what comes back is its end and, optionally,
    points at given arc lengths, not the whole path object.  This is the call for sub-rays of
    a beam or parameter sweeps: no Python work per ray.

    Parameters
    ----------
    scene : Scene
        Boxes and media, as for :func:`trace_stratified`.
    origins, directions : array_like (N, 3)
        Start points (inside the world box) and directions (any length > 0); either may be a
        single (3,) row shared by all rays.
    s_out : array_like (M,) or (N, M), optional
        Arc lengths (m) at which to return positions: the same for every ray, or one row each.
    frac_s, policy, max_events, max_length, nodes, du, weight, max_legs, merge_nodes
        As for :func:`trace_stratified`.
    error_estimate : bool
        Also compute each path's quadrature error bound (costs about twice the quadrature).

    Returns
    -------
    StratifiedBatch
    """
    O = np.asarray(origins, float)
    D = np.asarray(directions, float)
    if O.ndim == 1:
        O = O[None, :]
    if D.ndim == 1:
        D = D[None, :]
    if O.ndim != 2 or O.shape[1] != 3 or D.ndim != 2 or D.shape[1] != 3:
        raise InputError("trace_stratified_many: origins and directions must be (N, 3) arrays (or one (3,) row).")
    N = max(len(O), len(D))
    if len(O) not in (1, N) or len(D) not in (1, N):
        raise InputError("trace_stratified_many: origins and directions must have the same number of rows.")
    O = np.ascontiguousarray(np.broadcast_to(O, (N, 3)))
    D = np.ascontiguousarray(np.broadcast_to(D, (N, 3)))
    if not np.isfinite(O).all():
        raise InputError("trace_stratified_many: origins must be finite coordinates.")
    dd = np.einsum("ij,ij->i", D, D)
    if not (np.isfinite(dd).all() and (dd > 0.0).all()):
        raise InputError("trace_stratified_many: directions must be finite and not all zero.")
    _check_options("trace_stratified_many", policy, frac_s, nodes, max_length, max_events, du, merge_nodes)
    boxes, box_medium, kind, par, tab, off = _packed(scene)
    inside = ((O[:, None, 0] >= boxes[:, 0]) & (O[:, None, 0] <= boxes[:, 1]) & (O[:, None, 1] >= boxes[:, 2])
              & (O[:, None, 1] <= boxes[:, 3]) & (O[:, None, 2] >= boxes[:, 4]) & (O[:, None, 2] <= boxes[:, 5]))
    out_rows = np.flatnonzero(~inside.any(axis=1))
    if len(out_rows):
        raise InputError(f"trace_stratified_many: origin {int(out_rows[0])} lies outside the scene's world box.")
    if s_out is None:
        S = np.zeros((N, 0))
    else:
        S = np.asarray(s_out, float)
        if S.ndim == 0:
            S = S[None]
        if S.ndim == 1:
            S = S[None, :]
        if S.ndim != 2 or S.shape[0] not in (1, N) or not np.isfinite(S).all():
            raise InputError("trace_stratified_many: s_out must be finite arc lengths, (M,) or (N, M).")
        S = np.ascontiguousarray(np.broadcast_to(S, (N, S.shape[1])))
    M = S.shape[1]
    end, end_dir = np.empty((N, 3)), np.empty((N, 3))
    length, opl, w, err = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    status = np.empty(N, np.int64)
    pts = np.empty((N, M, 3))
    _many_kernel(boxes, box_medium, kind, par, tab, off, O, D, float(weight), float(frac_s), POLICIES[policy],
                 int(max_events), float(max_length), int(nodes), float(du), bool(error_estimate), int(max_legs),
                 int(merge_nodes), S, end, end_dir, length, opl, w, status, err, pts)
    return StratifiedBatch(end=end, end_direction=end_dir, length=length, opl=opl, weight=w, status=status,
                           error_estimate=err if error_estimate else np.zeros(N), points=pts)


def trace_alternative(scene: Scene, path: StratifiedPath, event: int, **kwargs) -> StratifiedPath:
    """Trace the branch that ``path`` did not follow at event number ``event``.

    It starts at the event's position with the recorded direction and weight, in the region on
    the side it leaves into, with the arc length and optical path of the event; ``kwargs`` go to
    :func:`trace_stratified` (same ``frac_s`` and policy as the parent by default).
    """
    e = path.events[event]
    if not e["alt_weight"] > 0.0:
        raise InputError(f"trace_alternative: event {event} ({EVENT_NAMES[int(e['kind'])]}) has no other branch.")
    ax, side = int(e["axis"]), int(e["side"])
    going = 1 if e["alt_dir"][ax] > 0 else -1
    # the alternative of a refraction is the reflection (stays on the incoming side) and vice versa
    region = int(e["region_to"]) if going == side else int(e["region_from"])
    kwargs.setdefault("frac_s", path.frac_s)
    kwargs.setdefault("policy", path.policy)
    return trace_stratified(scene, e["pos"], e["alt_dir"], weight=float(e["alt_weight"]), region=region,
                            s0=float(e["s"]), opl0=float(e["opl"]), **kwargs)


# --------------------------------------------------------------------------- benchmark


def _bench_scene():
    """The paper's bouncing beam (configs/bouncing_330.yaml) with its sucrose profile."""

    from .. import config
    from . import scene as sc

    cfg = config.load(config.DEFAULT_CONFIG)
    try:
        liquid = md.liquid_from_config(cfg)
        profile = cfg["medium"]["model"]
    except ImportError:  # the diffusion module is not available: an erf-shaped stand-in
        from scipy.special import erfc

        H = cfg["tank"]["liquid_height"]
        z = np.linspace(0.0, H, cfg["medium"]["grid_nodes"])
        liquid = md.stratified(z, 1.333 + 0.109 * 0.5 * erfc((z - 0.03) / 0.0095), clamped=True)
        profile = "erf-stand-in"
    return cfg, sc.tank_scene(cfg, liquid=liquid), profile


def bench_invariant(points: int = 500, repeats: int = 200) -> dict:
    """Time the exact solver on the paper's bouncing beam (configs/bouncing_330.yaml): one trace
    of the whole path through the tank plus ``points`` samples uniform in arc length.

    The forward-model figure is without the quadrature error estimate (``error_estimate=False``,
    what a fit calls); the traced path is the same to the last bit with it.

    Returns
    -------
    dict
        ``invariant_seconds_per_path`` (trace + sampling, best of ``repeats`` after JIT
        warm-up), ``invariant_trace_seconds``, ``invariant_sample_seconds``,
        ``invariant_seconds_per_path_with_error_estimate``, ``invariant_points``,
        ``invariant_path_length_m``, ``invariant_events``, ``invariant_legs_evaluated``,
        ``invariant_panels``, ``invariant_error_estimate_m``, ``invariant_profile``.
    """
    cfg, scene, profile = _bench_scene()
    o = np.asarray(cfg["laser"]["position"], float)
    d = np.asarray(cfg["laser"]["direction"], float)
    fs = cfg["laser"]["polarization_s"]
    path = trace_stratified(scene, o, d, frac_s=fs, error_estimate=False)
    path.sample(points)
    checked = trace_stratified(scene, o, d, frac_s=fs, error_estimate=True)
    best = {"total": np.inf, "trace": np.inf, "sample": np.inf, "total_err": np.inf}
    for _ in range(repeats):
        t0 = time.perf_counter()
        path = trace_stratified(scene, o, d, frac_s=fs, error_estimate=False)
        t1 = time.perf_counter()
        path.sample(points)
        t2 = time.perf_counter()
        trace_stratified(scene, o, d, frac_s=fs, error_estimate=True).sample(points)
        t3 = time.perf_counter()
        best["total"] = min(best["total"], t2 - t0)
        best["trace"] = min(best["trace"], t1 - t0)
        best["sample"] = min(best["sample"], t2 - t1)
        best["total_err"] = min(best["total_err"], t3 - t2)
    return {
        "invariant_seconds_per_path": best["total"],
        "invariant_trace_seconds": best["trace"],
        "invariant_sample_seconds": best["sample"],
        "invariant_seconds_per_path_with_error_estimate": best["total_err"],
        "invariant_points": int(points),
        "invariant_path_length_m": path.length,
        "invariant_events": int(len(path.events)),
        "invariant_legs_evaluated": int(path.legs_evaluated),
        "invariant_panels": int(path.n_panels),
        "invariant_error_estimate_m": checked.error_estimate,
        "invariant_profile": profile,
    }
