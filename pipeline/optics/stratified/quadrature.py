"""Quadrature of one leg of a ray in a z-only medium: the integrands of t, s, OPL in u, the rules.

Along a leg z is monotone and t = int dz / sqrt(g), s = int n dz / sqrt(g), OPL = int n^2 dz / sqrt(g)
with g = n(z)^2 - beta^2 (the package docstring, :mod:`pipeline.optics.stratified`, derives them).
Each half leg is integrated in u with z = z_anchor -+ u^2 (:func:`_integrand`: 2 u w / sqrt(g),
analytic at a turning point, g in its cancellation-free form), panel by panel: Gauss-Legendre
tables (:data:`_GLX`, :data:`_GLW`), one panel a spline cell through the SIMD-friendly
:func:`_cell_rules` / :func:`_cell_rows`, error-controlled merged panels (:func:`_merged_rows`),
geometric grading towards a near-grazing anchor, all assembled by :func:`_half`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ...physics import medium as md
from .layout import (_LIN, _MAXN, _SECH, _STRAT, P_CA, P_CELL, P_GA, P_NA, P_NN, P_O, P_S, P_SG, P_T,
                     P_UA, P_UB, P_ZA, P_ZL, _grow)

# --------------------------------------------------------------------------- Gauss-Legendre tables


def _gauss_table(nmax: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.zeros((nmax + 1, nmax))
    w = np.zeros((nmax + 1, nmax))
    for n in range(1, nmax + 1):
        xi, wi = np.polynomial.legendre.leggauss(n)
        x[n, :n] = xi
        w[n, :n] = wi
    return x, w


_GLX, _GLW = _gauss_table(_MAXN)

# --------------------------------------------------------------------------- Numba: integrands and rules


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
