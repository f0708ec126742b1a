"""Exact stratified-medium solver (pipeline.optics.stratified) against closed-form answers.

Tolerances: the quadrature is exact to rounding once converged (~1e-15 relative per leg, see the
convergence test), so positions over ~1 m of path carry ~1e-15 m of rounding per leg and the
closed-form references (evaluated in double precision) about as much; 1e-11 m is the accuracy
the solver promises (the lead's ODE-vs-invariant test needs 1e-8 m), i.e. a margin of ~1e3
over the rounding floor and a failure for any real bug (a wrong panel or turning point costs
>1e-9 m).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.special import erfc

from pipeline.errors import InputError
from pipeline.optics import scene as sc
from pipeline.optics import stratified as st
from pipeline.physics import medium as md

TOL = 1e-11  # m (see module docstring)
NG = 1.5168
TW = TB = 0.005
H = 0.08


def tank_cfg(L=1.0, laser=(-0.05, 0.05, 0.02), d=(1.0, 0.0, 0.0)):
    return {"tank": {"inner_length": L, "inner_width": 0.1, "inner_height": 0.15, "liquid_height": H,
                     "wall_thickness": TW, "bottom_thickness": TB, "glass_index": NG, "air_index": 1.0},
            "laser": {"position": list(laser), "direction": list(d)}}


def fresnel_angles(n1, n2, cos_i, frac_s=0.5):
    """Fresnel reflectance from the sine and tangent laws (Born & Wolf 1.5.3), independent of
    the amplitude form in pipeline.physics.fresnel."""
    ti = math.acos(min(cos_i, 1.0))
    st_ = n1 / n2 * math.sin(ti)
    if st_ >= 1.0:
        return 1.0
    tt = math.asin(st_)
    if ti == 0.0:
        r = ((n1 - n2) / (n1 + n2)) ** 2
        return r
    rs = (math.sin(ti - tt) / math.sin(ti + tt)) ** 2
    rp = (math.tan(ti - tt) / math.tan(ti + tt)) ** 2
    return frac_s * rs + (1 - frac_s) * rp


# --------------------------------------------------------------------------- evaluator


def test_inlined_evaluator_is_bitwise_medium_n2_half_grad():
    z = np.linspace(-0.01, 0.09, 1001)
    zz = np.linspace(0, H, 257)
    media = [md.stratified(zz, 1.333 + 0.109 * 0.5 * erfc((zz - 0.03) / 0.0095), clamped=True),
             md.linear_n2(1.44, -3.7), md.sech(1.44, 20.0, 0.04), md.homogeneous(1.333)]
    for m in media:
        for zi in z:
            n2, _, _, hz = md.n2_half_grad(m.kind, m.params, m.table, 0.0, 0.0, zi)
            a, b, n = st._nz(m.kind, m.params, m.table, zi)
            assert a == n2 and b == hz
            assert abs(n * n - n2) <= 4e-16 * n2


# --------------------------------------------------------------------------- LINEAR_N2: parabolas


A_LIN = 1.44 ** 2
B_LIN = (1.333 ** 2 - A_LIN) / H      # n = 1.44 at the bottom, 1.333 at the surface


def _S(beta, pz0, B, t):
    """Arc length along z = z0 + pz0 t + B t^2/4 (n^2 = beta^2 + p_z^2)."""
    def F(q):
        return 0.5 * (q * math.hypot(beta, q) + beta * beta * math.asinh(q / beta))
    return (2.0 / B) * (F(pz0 + 0.5 * B * t) - F(pz0))


def _O(beta, pz0, B, t):
    q = pz0 + 0.5 * B * t
    return beta * beta * t + (2.0 / B) * (q ** 3 - pz0 ** 3) / 3.0


def linear_reference(L, z0):
    """Closed-form laser path for a horizontal laser along x at height z0 (tank of length L).

    Returns beta, the arches (x_a, z_a, pz_a, s_a, opl_a, duration), the exact event positions
    (x, z) and the exact arc length at each event.
    """
    beta = math.sqrt(A_LIN + B_LIN * z0)
    t1 = math.sqrt(-4.0 * z0 / B_LIN)          # turning point -> bottom
    pzb = 0.5 * B_LIN * t1                       # (< 0) at the bottom
    pzg = math.sqrt(NG ** 2 - beta ** 2)
    dxg = TB * beta / pzg                        # one pass through the bottom glass
    dsg = TB * NG / pzg
    s = (0.05 - TW) + TW
    opl = (0.05 - TW) + NG * TW
    events = [(-TW, z0), (0.0, z0)]
    svals = [0.05 - TW, s]
    arches = [(0.0, z0, 0.0, s, opl, t1)]
    x = 0.0
    while True:
        xa, za, pza, sa, oa, dur = arches[-1]
        if xa + beta * dur >= L:
            break
        x = xa + beta * dur
        s = sa + _S(beta, pza, B_LIN, dur)
        opl = oa + _O(beta, pza, B_LIN, dur)
        events += [(x, 0.0), (x + dxg, -TB), (x + 2 * dxg, 0.0)]
        svals += [s, s + dsg, s + 2 * dsg]
        s += 2 * dsg
        opl += 2 * NG * dsg
        arches.append((x + 2 * dxg, 0.0, -pzb, s, opl, 2 * t1))
    xa, za, pza, sa, oa, dur = arches[-1]
    tw_ = (L - xa) / beta
    zw = za + pza * tw_ + 0.25 * B_LIN * tw_ ** 2
    pzw = pza + 0.5 * B_LIN * tw_
    events.append((L, zw))
    pxg = math.sqrt(NG ** 2 - pzw ** 2)
    events.append((L + TW, zw + TW * pzw / pxg))
    sw = sa + _S(beta, pza, B_LIN, tw_)
    svals += [sw, sw + TW * NG / pxg]
    return beta, arches, events, np.array(svals)


@pytest.fixture(scope="module")
def linear_path():
    L, z0 = 1.0, 0.012
    cfg = tank_cfg(L=L, laser=(-0.05, 0.05, z0))
    scene = sc.tank_scene(cfg, liquid=md.linear_n2(1.44, B_LIN))
    path = st.trace_stratified(scene, cfg["laser"]["position"], cfg["laser"]["direction"])
    return L, z0, path


def test_linear_n2_events_are_exact(linear_path):
    L, z0, path = linear_path
    beta, arches, ref, sref = linear_reference(L, z0)
    ev = path.events
    inner = ev[:-1]   # all but leaving the world
    assert len(arches) >= 4          # several bounces
    assert path.status == "exit-world"
    assert len(inner) == len(ref)
    got = inner["pos"][:, [0, 2]]
    err = np.abs(got - np.array(ref)).max()
    assert err < TOL
    assert np.abs(inner["s"] - sref).max() < TOL
    # the bottom bounce: liquid -> glass refraction, TIR underneath, re-entry (DESIGN.md)
    kinds = [st.EVENT_NAMES[k] for k in inner["kind"][2:5]]
    assert kinds == ["refract", "TIR", "refract"]
    assert np.all(np.abs(inner["pos"][:, 1] - 0.05) == 0.0)


def test_linear_n2_samples_are_exact(linear_path):
    L, z0, path = linear_path
    beta, arches, _, _ = linear_reference(L, z0)
    pos, s, opl = path.sample(2000)
    liquid = (pos[:, 0] >= 0) & (pos[:, 0] <= L) & (pos[:, 2] >= 0)
    checked = 0
    for xa, za, pza, sa, oa, dur in arches:
        sel = liquid & (pos[:, 0] >= xa) & (pos[:, 0] <= xa + beta * dur)
        t = (pos[sel, 0] - xa) / beta
        z_exact = za + pza * t + 0.25 * B_LIN * t ** 2
        s_exact = sa + np.array([_S(beta, pza, B_LIN, ti) for ti in t])
        o_exact = oa + np.array([_O(beta, pza, B_LIN, ti) for ti in t])
        assert np.abs(pos[sel, 2] - z_exact).max() < TOL
        assert np.abs(s[sel] - s_exact).max() < TOL
        assert np.abs(opl[sel] - o_exact).max() < TOL
        checked += sel.sum()
    assert checked > 1000
    # the laser's own turning point at the start, and those at the top of every arch
    n_tops = 0
    for xa, za, pza, sa, oa, dur in arches[1:]:
        t_top = -2.0 * pza / B_LIN
        if xa + beta * t_top > L:
            continue      # the far wall comes first
        n_tops += 1
        s_top = sa + _S(beta, pza, B_LIN, t_top)
        p = path.point_at(s_top)
        assert abs(p[0] - (xa + beta * t_top)) < TOL and abs(p[2] - z0) < TOL
        dz = path.direction_at(s_top)[2]
        assert abs(dz) < 1e-7   # p_z ~ sqrt(g) with g ~ 1e-16 rounding at the turning point
    assert n_tops >= 2


def test_linear_n2_xy_at_z_is_exact(linear_path):
    L, z0, path = linear_path
    beta, arches, _, _ = linear_reference(L, z0)
    legs = path.curved_pieces()
    pieces = path.pieces
    zq = np.linspace(0.001, z0 - 1e-6, 7)
    n_checked = 0
    for k in legs:
        pc = pieces[k]
        xy0 = path.point_at(pc["s0"])
        going_up = pc["z1"] > pc["z0"]
        xy = path.xy_at_z(int(k), zq)
        for zi, (x, y) in zip(zq, xy):
            if not (min(pc["z0"], pc["z1"]) <= zi <= max(pc["z0"], pc["z1"])):
                continue
            # exact: time from the piece start to height zi on the parabola through its start
            p0 = path.direction_at(pc["s0"]) * math.sqrt(A_LIN + B_LIN * pc["z0"])
            pz0 = 0.0 if abs(pc["z0"] - z0) < 1e-12 else p0[2]
            disc = pz0 ** 2 + B_LIN * (zi - pc["z0"])
            # first positive root of B t^2/4 + pz0 t - (zi - z0) = 0 (B < 0)
            r = math.sqrt(disc)
            t = (-pz0 + r) / (0.5 * B_LIN) if going_up else (-pz0 - r) / (0.5 * B_LIN)
            assert abs(x - (xy0[0] + beta * t)) < TOL
            n_checked += 1
    assert n_checked >= 10
    pts = path.crossings_at_z(0.005)
    assert len(pts) >= 4 and np.all(np.abs(pts[:, 2] - 0.005) == 0.0)


def test_linear_n2_side_wall_hit_with_oblique_horizontal_direction():
    """A horizontal ray (turning point at its start) heading obliquely hits the y = W wall."""
    cfg = tank_cfg(L=1.0)
    scene = sc.tank_scene(cfg, liquid=md.linear_n2(1.44, B_LIN))
    z0, phi = 0.05, math.atan(0.3)
    o = np.array([0.3, 0.05, z0])
    path = st.trace_stratified(scene, o, [math.cos(phi), math.sin(phi), 0.0], policy="transmit")
    e = path.events[0]
    beta = math.sqrt(A_LIN + B_LIN * z0)
    h = (0.1 - o[1]) / math.sin(phi)
    t = h / beta
    assert e["axis"] == 1 and e["pos"][1] == 0.1 and e["region_to"] == 2
    assert abs(e["pos"][0] - (o[0] + h * math.cos(phi))) < TOL
    assert abs(e["pos"][2] - (z0 + 0.25 * B_LIN * t * t)) < TOL
    assert abs(e["s"] - _S(beta, 0.0, B_LIN, t)) < TOL
    # Snell at the wall: p_x, p_z conserved, p_y from n_glass
    pz = 0.5 * B_LIN * t
    p_t = np.array([beta * math.cos(phi), math.sqrt(NG ** 2 - (beta * math.cos(phi)) ** 2 - pz ** 2), pz])
    assert np.abs(path.direction_at(e["s"] + 1e-4) - p_t / NG).max() < 1e-14


# --------------------------------------------------------------------------- SECH: periodic rays


def test_sech_rays_are_exact_periodic_with_oblique_horizontal_direction():
    n0, al, zc = 1.44, 20.0, 0.04
    elev, phi = math.radians(10.0), 0.05
    cfg = tank_cfg(L=1.0)
    scene = sc.tank_scene(cfg, liquid=md.sech(n0, al, zc))
    o = np.array([0.02, 0.03, zc])
    e = np.array([math.cos(phi), math.sin(phi)])
    d = np.array([math.cos(elev) * e[0], math.cos(elev) * e[1], math.sin(elev)])
    path = st.trace_stratified(scene, o, d)
    beta, pz0 = n0 * math.cos(elev), n0 * math.sin(elev)
    K = pz0 / beta
    pos, s, opl = path.sample(3000)
    inl = pos[:, 0] <= 1.0
    h = np.hypot(pos[inl, 0] - o[0], pos[inl, 1] - o[1])
    # horizontal motion on the straight line through o along e
    cross = (pos[inl, 0] - o[0]) * e[1] - (pos[inl, 1] - o[1]) * e[0]
    assert np.abs(cross).max() < TOL
    z_exact = zc + np.arcsinh(K * np.sin(al * h)) / al
    assert np.abs(pos[inl, 2] - z_exact).max() < TOL
    # arc length: ds = (n / beta) dh
    def n_of_h(hh):
        return n0 / math.cosh(math.asinh(K * math.sin(al * hh)))
    for hk, sk in list(zip(h, s[inl]))[::250]:
        ref, _ = quad(n_of_h, 0.0, hk, epsabs=1e-13, epsrel=1e-14, limit=200)
        assert abs(sk - ref / beta) < TOL
    # turning points: z = zc +- asinh(K)/alpha at h = (2k+1) pi / (2 alpha); period 2 pi / alpha
    pcs = path.pieces
    legs = pcs[pcs["curved"]]
    tops = []
    for pc in legs[:-1]:
        p = path.point_at(pc["s1"])
        hk = math.hypot(p[0] - o[0], p[1] - o[1])
        k = round((hk * 2 * al / math.pi - 1) / 2)
        assert abs(hk - (2 * k + 1) * math.pi / (2 * al)) < TOL
        assert abs(abs(p[2] - zc) - math.asinh(K) / al) < TOL
        tops.append(hk)
    assert len(tops) >= 5
    assert np.allclose(np.diff(tops[::2]), 2 * math.pi / al, atol=TOL, rtol=0)
    # far wall hit
    wall = path.events[0]
    assert wall["pos"][0] == 1.0
    hw = math.hypot(1.0 - o[0], wall["pos"][1] - o[1])
    assert abs(wall["pos"][2] - (zc + math.asinh(K * math.sin(al * hw)) / al)) < TOL


# --------------------------------------------------------------------------- HOMOGENEOUS liquid


def test_homogeneous_liquid_snell_fresnel_and_bottom_displacement():
    nl = 1.333
    cfg = tank_cfg(L=0.4, laser=(-0.05, 0.05, 0.07))
    scene = sc.tank_scene(cfg, liquid=md.homogeneous(nl))
    th = math.radians(30.0)                   # 30 degrees below the horizontal in air
    d = np.array([math.cos(th), 0.0, -math.sin(th)])
    o = np.array(cfg["laser"]["position"])
    path = st.trace_stratified(scene, o, d, frac_s=0.3)
    ev = path.events
    pz = -math.sin(th)                        # tangential to the side wall: conserved
    px_g, px_l = math.sqrt(NG ** 2 - pz ** 2), math.sqrt(nl ** 2 - pz ** 2)
    p1 = o + d * (-TW - o[0]) / d[0]                         # air -> glass
    p2 = p1 + np.array([TW, 0.0, TW * pz / px_g])            # glass -> liquid
    p3 = p2 + np.array([-p2[2] * px_l / pz, 0.0, -p2[2]])   # liquid -> bottom glass
    beta = px_l
    pzg = math.sqrt(NG ** 2 - beta ** 2)
    tan_g = beta / pzg                                       # tan of the angle in the glass
    p4 = p3 + np.array([TB * tan_g, 0.0, -TB])               # TIR under the glass
    p5 = p3 + np.array([2 * TB * tan_g, 0.0, 0.0])           # re-entry: displaced 2 t_g tan
    ref = np.array([p1, p2, p3, p4, p5])
    assert np.abs(ev["pos"][:5] - ref).max() < 1e-14
    assert [st.EVENT_NAMES[k] for k in ev["kind"][:5]] == ["refract"] * 3 + ["TIR", "refract"]
    assert abs((p5 - p3)[0] - 2 * TB * math.tan(math.asin(beta / NG))) < 1e-15
    cos_i = [abs(d[0]), px_g / NG, -pz / nl, pzg / NG, pzg / NG]
    n12 = [(1.0, NG), (NG, nl), (nl, NG), (NG, 1.0), (NG, nl)]
    for k in range(5):
        assert ev["n1"][k] == pytest.approx(n12[k][0], abs=1e-15)
        assert ev["n2"][k] == pytest.approx(n12[k][1], abs=1e-15)
        assert ev["R"][k] == pytest.approx(fresnel_angles(*n12[k], cos_i[k], 0.3), rel=1e-12, abs=1e-15)
    # straight pieces in the liquid: sampled points on the closed-form line
    pos, s, _ = path.sample(1e-3)
    seg = (s > ev["s"][1]) & (s < ev["s"][2])
    u = (pos[seg] - p2) / np.linalg.norm(p3 - p2)
    resid = u - np.outer(np.linalg.norm(pos[seg] - p2, axis=1), (p3 - p2) / np.linalg.norm(p3 - p2) ** 2)
    assert np.abs(resid).max() < 1e-14


# --------------------------------------------------------------------------- energy bookkeeping


@pytest.mark.parametrize("policy", ["dominant", "transmit", "reflect"])
def test_weights_of_both_branches_sum_to_the_incoming_weight(policy, linear_path):
    cfgs = [(tank_cfg(L=0.6, laser=(-0.05, 0.05, 0.06)), md.homogeneous(1.333), (1.0, 0.1, -0.4)),
            (tank_cfg(L=1.0, laser=(0.3, 0.05, 0.012)), md.linear_n2(1.44, B_LIN), (1.0, 0.3, 0.0))]
    for cfg, liq, d in cfgs:
        scene = sc.tank_scene(cfg, liquid=liq)
        path = st.trace_stratified(scene, cfg["laser"]["position"], d, policy=policy, max_events=50)
        ev = path.events
        assert len(ev) >= 2
        assert np.allclose(ev["weight"] + ev["alt_weight"], ev["weight_in"], rtol=2e-15, atol=0)
        assert np.all(ev["weight_in"][1:] == ev["weight"][:-1])
        split = ev["kind"] != st.EXIT
        assert np.allclose(ev["R"][split] + ev["T"][split], 1.0, rtol=0, atol=2e-15)
        alt = ev["alt_weight"] > 0
        assert np.allclose(np.linalg.norm(ev["alt_dir"][alt], axis=1), 1.0, atol=1e-15)
        if policy == "dominant":
            taken = np.where(ev["kind"] == st.REFLECT, ev["R"], np.where(ev["kind"] == st.EXIT, 1.0, ev["T"]))
            assert np.all(taken[split] >= np.minimum(ev["R"], ev["T"])[split])
        assert path.weight == ev["weight"][-1]


# --------------------------------------------------------------------------- convergence


def _linear_errors(nodes):
    L, z0 = 1.0, 0.012
    cfg = tank_cfg(L=L, laser=(-0.05, 0.05, z0))
    scene = sc.tank_scene(cfg, liquid=md.linear_n2(1.44, B_LIN))
    # coarse panels (du = 0.08 m^0.5: 1-2 per half leg) so that the rule's order shows
    path = st.trace_stratified(scene, cfg["laser"]["position"], cfg["laser"]["direction"], nodes=nodes, du=0.08)
    _, _, ref, sref = linear_reference(L, z0)
    ev = path.events[:len(ref)]
    # a position error and an arc-length error both displace the point at given s
    err = max(np.abs(ev["pos"][:, [0, 2]] - np.array(ref)).max(), np.abs(ev["s"] - sref).max())
    return err, path.error_estimate


def test_quadrature_converges_geometrically_and_the_estimate_bounds_the_error():
    errs, ests = [], []
    for nodes in range(2, 8):
        e, est = _linear_errors(nodes)
        errs.append(e)
        ests.append(est)
        # the estimate (N vs N-1 nodes, summed |differences| over all panels and legs) bounds
        # the quadrature error; 2e-15 m covers rounding (solver and closed form), which no
        # quadrature estimate can see
        assert e <= est + 2e-15
    # geometric convergence: from the 2-node rule (measurably wrong, > 1e-9 m) each node
    # gained divides the error by > 100 until it reaches rounding (~1e-15 m)
    assert errs[0] > 1e-9
    assert errs[1] < errs[0] / 100 and errs[2] < max(errs[1] / 100, 1e-14)
    assert max(errs[3:]) < 1e-14 and ests[-1] < 1e-14


def test_near_grazing_face_and_near_face_turning_point():
    """Rays whose turning point lies 1e-9 m beyond (grazing the surface: graded panels) or
    short of the liquid surface; closed-form hit/turn positions.

    (Closer to grazing the problem itself becomes ill-conditioned: the hit moves by
    beta * eps * n^2 / (|g'| sqrt(g_face)) for a rounding of the direction, ~2e-12 m here at
    1e-9 m and 2e-11 m at 1e-12 m, for any solver.)"""
    cfg = tank_cfg(L=1.0)
    scene = sc.tank_scene(cfg, liquid=md.linear_n2(1.44, B_LIN))
    z0 = 0.03
    for dz_t in (1e-9, -1e-9, 1e-6, -1e-6):
        zt = H + dz_t
        beta2 = A_LIN + B_LIN * zt            # g(zt) = 0
        pz0 = math.sqrt(A_LIN + B_LIN * z0 - beta2)
        n0 = math.sqrt(A_LIN + B_LIN * z0)
        d = np.array([math.sqrt(beta2), 0.0, pz0]) / n0
        o = np.array([0.1, 0.05, z0])
        path = st.trace_stratified(scene, o, d, max_events=3)
        beta = math.sqrt(beta2)
        if dz_t > 0:  # reaches the surface: TIR there (beta > 1)
            e = path.events[0]
            disc = pz0 ** 2 + B_LIN * (H - z0)
            t = (-pz0 + math.sqrt(disc)) / (0.5 * B_LIN)
            assert e["kind"] == st.TIR and e["pos"][2] == H
            assert abs(e["pos"][0] - (o[0] + beta * t)) < TOL
        else:          # turns 1e-9 below the surface and comes down to the bottom
            t_top = -2 * pz0 / B_LIN
            pcs = path.pieces
            assert pcs["curved"][0] and abs(pcs["z1"][0] - zt) < 1e-15
            p = path.point_at(pcs["s1"][0])
            assert abs(p[0] - (o[0] + beta * t_top)) < TOL
            t_b = (-pz0 - math.sqrt(pz0 ** 2 - B_LIN * z0)) / (0.5 * B_LIN)
            e = path.events[0]
            assert e["pos"][2] == 0.0 and abs(e["pos"][0] - (o[0] + beta * t_b)) < TOL
        assert path.error_estimate < TOL


# --------------------------------------------------------------------------- STRATIFIED (sucrose-like)


@pytest.fixture(scope="module")
def erf_scene():
    cfg = tank_cfg(L=1.0, laser=(-0.05, 0.05, 0.025))
    zz = np.linspace(0.0, H, 2049)
    liq = md.stratified(zz, 1.333 + 0.109 * 0.5 * erfc((zz - 0.03) / 0.0095), clamped=True)
    return cfg, sc.tank_scene(cfg, liquid=liq), liq


def test_stratified_converges_to_rounding_and_estimate_bounds_it(erf_scene):
    cfg, scene, _ = erf_scene
    o, d = cfg["laser"]["position"], cfg["laser"]["direction"]
    ref = st.trace_stratified(scene, o, d, nodes=12)
    sref = np.linspace(0, ref.length, 700)
    pref = ref.point_at(sref)
    assert (ref.events["kind"] == st.TIR).sum() >= 3          # several bounces
    for nodes in (3, 4, 6):
        path = st.trace_stratified(scene, o, d, nodes=nodes)
        err_ev = np.abs(path.events["pos"] - ref.events["pos"]).max()
        err_pt = np.abs(path.point_at(sref) - pref).max()
        # both paths carry the same rounding (~1e-15 m per leg); the estimate bounds the rest
        assert max(err_ev, err_pt) <= path.error_estimate + ref.error_estimate + 1e-14
        assert max(err_ev, err_pt) < TOL
    assert st.trace_stratified(scene, o, d).error_estimate < TOL


def test_stratified_against_solve_ivp(erf_scene):
    """One liquid arch of the spline medium integrated independently (Sharma's equations,
    DOP853) from the laser's horizontal start to the bottom."""
    cfg, scene, liq = erf_scene
    z0 = 0.025
    path = st.trace_stratified(scene, cfg["laser"]["position"], cfg["laser"]["direction"])
    hit = path.events[2]
    assert hit["pos"][2] == 0.0 and hit["region_from"] == 0
    n0 = float(liq.index(np.array([0.0, 0.0, z0])))

    def rhs(t, y):
        _, _, _, hz = md.n2_half_grad(liq.kind, liq.params, liq.table, 0.0, 0.0, y[1])
        return [y[2], y[3], 0.0, hz]

    def bottom(t, y):
        return y[1]
    bottom.terminal = True
    xs = []
    for rtol in (1e-10, 1e-12):
        sol = solve_ivp(rhs, (0, 1.0), [0.0, z0, n0, 0.0], method="DOP853", rtol=rtol, atol=1e-15,
                        events=bottom)
        xs.append(sol.y_events[0][0][0])
    # the ODE's own error is estimated by the change between its two tolerances
    ode_err = abs(xs[1] - xs[0])
    assert abs(hit["pos"][0] - xs[1]) < max(10 * ode_err, 1e-11)
    # and every sampled point of the path conserves the Snell invariant n cos(elevation)
    pos, s, _ = path.sample(500)
    liquid = (pos[:, 0] > 0) & (pos[:, 0] < 1.0) & (pos[:, 2] > 0)
    dirs = path.direction_at(s[liquid])
    n = liq.index(pos[liquid])
    inv = n * np.hypot(dirs[:, 0], dirs[:, 1])
    assert np.abs(inv / n0 - 1).max() < 1e-10


def test_vertical_ray_opl_is_the_integral_of_n(erf_scene):
    cfg, scene, liq = erf_scene
    o = np.array([0.2, 0.05, 0.12])
    path = st.trace_stratified(scene, o, [0.0, 0.0, -1.0], policy="transmit", max_events=4)
    ev = path.events
    assert np.all(ev["pos"][:, :2] == [0.2, 0.05])
    liq_in, liq_out = ev[0], ev[1]
    assert liq_in["pos"][2] == H and liq_out["pos"][2] == 0.0
    ref, _ = quad(lambda z: float(liq.index(np.array([0, 0, z]))), 0.0, H, epsabs=1e-14,
                  epsrel=1e-14, limit=500, points=np.linspace(0, H, 60)[1:-1])
    assert abs((liq_out["opl"] - liq_in["opl"]) - ref) < 1e-13
    assert abs((liq_out["s"] - liq_in["s"]) - H) < 1e-15


def test_recorded_branch_is_the_direct_beam_undisplaced(erf_scene):
    """At the bottom the faint direct reflection (alternative of the liquid -> glass refraction)
    leaves from the hit point with the same |p_z| as the displaced beam re-entering 2 t_g tan
    further on: in a z-only medium it is that beam shifted back by the displacement."""
    cfg, scene, _ = erf_scene
    path = st.trace_stratified(scene, cfg["laser"]["position"], cfg["laser"]["direction"])
    ev = path.events
    k = int(np.flatnonzero((ev["region_from"] == 0) & (ev["region_to"] == 2))[0])
    hit, reentry = ev[k], ev[k + 2]
    shift = reentry["pos"] - hit["pos"]
    assert shift[1] == 0.0 and shift[2] == 0.0 and shift[0] > 0.02
    alt = st.trace_alternative(scene, path, k)
    assert alt.s_start == hit["s"] and alt.weight <= hit["alt_weight"]
    assert alt.events["weight_in"][0] == hit["alt_weight"]
    ds = np.linspace(0.0, 0.15, 300)
    a = alt.point_at(hit["s"] + ds)
    b = path.point_at(reentry["s"] + ds) - shift
    assert np.abs(a - b).max() < TOL
    assert np.abs((alt.opl_at(hit["s"] + ds) - hit["opl"]) - (path.opl_at(reentry["s"] + ds) - reentry["opl"])).max() < TOL
    with pytest.raises(InputError):
        st.trace_alternative(scene, path, k + 1)        # TIR: no other branch


# --------------------------------------------------------------------------- API


def test_sampling_api_and_limits(erf_scene):
    cfg, scene, _ = erf_scene
    o, d = cfg["laser"]["position"], cfg["laser"]["direction"]
    path = st.trace_stratified(scene, o, d)
    pos, s, opl = path.sample(500)
    assert pos.shape == (500, 3) and s[0] == 0.0 and s[-1] == path.length
    assert np.all(np.diff(s) > 0) and np.all(np.diff(opl) > 0)
    assert np.allclose(path.point_at(s[123]), pos[123], atol=0, rtol=0)
    pos2, s2, _ = path.sample(0.01)
    assert s2[-1] == path.length and np.allclose(np.diff(s2)[:-1], 0.01)
    # consecutive samples: chord <= arc, and nearly equal away from the kinks at interfaces
    chord = np.linalg.norm(np.diff(pos2, axis=0), axis=1)
    assert np.all(chord <= np.diff(s2) + 1e-15) and np.median(chord / np.diff(s2)) > 0.99999
    cut = st.trace_stratified(scene, o, d, max_length=0.3)
    assert cut.status == "max-length" and cut.length == pytest.approx(0.3, abs=1e-15)
    assert np.allclose(cut.point_at(0.3), path.point_at(0.3), atol=1e-15)
    few = st.trace_stratified(scene, o, d, max_events=2)
    assert few.status == "max-events" and len(few.events) == 2
    lst = path.event_list()
    assert lst[0]["kind"] == "refract" and lst[-1]["kind"] == "exit-world"
    r = st.trace_stratified(scene, o, d, policy="reflect", max_events=1)
    assert r.events["kind"][0] == st.REFLECT and r.point_at(r.length)[0] < o[0] + 1e-12


def test_bad_input_raises_input_error(erf_scene):
    cfg, scene, liq = erf_scene
    o, d = cfg["laser"]["position"], cfg["laser"]["direction"]
    with pytest.raises(InputError):
        st.trace_stratified(scene, o, [0.0, 0.0, 0.0])
    with pytest.raises(InputError):
        st.trace_stratified(scene, [np.nan, 0, 0], d)
    with pytest.raises(InputError):
        st.trace_stratified(scene, [50.0, 0, 0], d)
    with pytest.raises(InputError):
        st.trace_stratified(scene, o, d, policy="random")
    with pytest.raises(InputError):
        st.trace_stratified(scene, o, d, nodes=1)
    lune = sc.tank_scene(cfg, liquid=md.luneburg(np.array([0.2, 0.05, 0.04]), 0.03))
    with pytest.raises(InputError):
        st.trace_stratified(lune, o, d)
    overl = sc.Scene(np.array([[0, 1, 0, 1, 0, 1], [0.5, 2, 0, 1, 0, 1], [-5, 5, -5, 5, -5, 5.0]]),
                     np.array([0, 1, 0]), [md.homogeneous(1.0), liq], ["a", "b", "world"])
    with pytest.raises(InputError):
        st.trace_stratified(overl, [-1.0, 0.5, 0.5], [1, 0, 0])
    with pytest.raises(InputError):
        st.trace_stratified(scene, o, d).sample(1)


def test_bench_invariant_reports_measured_figures():
    r = st.bench_invariant(points=100, repeats=3)
    assert r["invariant_points"] == 100
    assert 0 < r["invariant_trace_seconds"] <= r["invariant_seconds_per_path"]
    assert r["invariant_events"] >= 5 and r["invariant_error_estimate_m"] < TOL


# --------------------------------------------------------------------------- merged panels, batches


def test_merged_spline_panels_match_closed_form_parabola():
    """A spline of n = sqrt(A + B z) on 2049 knots is the LINEAR_N2 medium to ~1e-17 (cubic
    interpolation error dz^4 |n''''| / 384), so its rays are the closed-form parabolas
    z = z0 + pz0 t + B t^2 / 4, x = beta t; xy_at_z inverts that exactly.  Both the one-cell
    panels and the merged panels must reproduce them to TOL, and merging must actually happen
    (fewer panels), else the test would not exercise the merged path."""
    zz = np.linspace(0.0, H, 2049)
    spl = md.stratified(zz, np.sqrt(A_LIN + B_LIN * zz), clamped=False)
    scene = sc.single_medium_scene(spl, 1.0)
    z0, el = 0.02, 0.2
    n0 = math.sqrt(A_LIN + B_LIN * z0)
    beta, pz0 = n0 * math.cos(el), n0 * math.sin(el)
    z_top = z0 - pz0 ** 2 / B_LIN
    assert z_top < H                                   # the arch stays on the grid
    zq = np.linspace(z0, z_top, 41)[1:-1]
    t = (-pz0 + np.sqrt(pz0 ** 2 + B_LIN * (zq - z0))) / (0.5 * B_LIN)
    panels = {}
    for merge in (0, 5):
        path = st.trace_stratified(scene, [0.0, 0.0, z0], [math.cos(el), 0.0, math.sin(el)], max_length=0.5,
                                   merge_nodes=merge)
        xy = path.xy_at_z(0, zq)
        assert np.abs(xy[:, 0] - beta * t).max() < TOL and np.abs(xy[:, 1]).max() == 0.0
        assert path.pieces["error"][0] < TOL    # (later legs leave the grid: not compared)
        panels[merge] = path._legs[0, st.L_P1] - path._legs[0, st.L_P0]
    assert panels[5] < panels[0] / 3


def test_merged_panels_agree_with_one_cell_panels_on_the_sucrose_bounce(erf_scene):
    """Merged panels against the one-cell reference over several bounces of the erf profile and
    of the configured sucrose profile (whose n(w) table leaves kinks in n(z)).  Both carry their
    own error estimate; the difference must lie within them (plus rounding, ~1e-14 m) and TOL."""
    from pipeline import config
    from pipeline.workflow.bench import DEFAULT_CONFIG

    cfg = config.load(DEFAULT_CONFIG)
    scenes = [(erf_scene[1], erf_scene[0]["laser"]), (sc.tank_scene(cfg), cfg["laser"])]
    for scene, las in scenes:
        o, d = las["position"], las["direction"]
        ref = st.trace_stratified(scene, o, d, max_length=1.2)
        mer = st.trace_stratified(scene, o, d, max_length=1.2, merge_nodes=5)
        assert len(mer.events) == len(ref.events) and mer.n_panels < ref.n_panels
        s = np.linspace(0.0, ref.length, 400)
        dev = max(np.abs(mer.point_at(s) - ref.point_at(s)).max(),
                  np.abs(mer.events["pos"] - ref.events["pos"]).max())
        assert dev <= mer.error_estimate + ref.error_estimate + 1e-14
        assert dev < TOL


@pytest.mark.parametrize("merge", [0, 5])
def test_batch_is_the_single_ray_trace(erf_scene, merge):
    """trace_stratified_many runs the same kernel as trace_stratified, ray by ray in parallel:
    ends, points at given arc lengths, lengths, weights, statuses and error estimates must be
    those of single calls (1e-13 m allows for nothing but a different summation order)."""
    cfg, scene, _ = erf_scene
    o = np.asarray(cfg["laser"]["position"], float)
    n = 12
    origins = np.repeat(o[None, :], n, axis=0)
    origins[:, 2] += np.linspace(-0.004, 0.004, n)
    el = np.linspace(-0.03, 0.03, n)
    dirs = np.column_stack([np.cos(el), np.zeros(n), np.sin(el)])
    s_out = np.linspace(0.0, 1.5, 37)
    kw = dict(max_length=1.3, merge_nodes=merge, max_events=40)
    b = st.trace_stratified_many(scene, origins, dirs, s_out=s_out, error_estimate=True, **kw)
    assert b.points.shape == (n, len(s_out), 3)
    for i in range(n):
        p = st.trace_stratified(scene, origins[i], dirs[i], **kw)
        assert np.abs(b.end[i] - p.point_at(p.length)).max() <= 1e-13
        assert np.abs(b.end_direction[i] - p.direction_at(p.length)).max() <= 1e-13
        assert np.abs(b.points[i] - p.point_at(s_out)).max() <= 1e-13
        assert b.length[i] == p.length and b.weight[i] == p.weight and b.opl[i] == p.opl
        assert b.status_names[i] == p.status
        assert b.error_estimate[i] == pytest.approx(p.error_estimate, rel=1e-12, abs=1e-300)
    # one shared direction, per-ray s_out rows
    b2 = st.trace_stratified_many(scene, origins[:3], dirs[0], s_out=np.tile(s_out[:5], (3, 1)), **kw)
    p0 = st.trace_stratified(scene, origins[1], dirs[0], **kw)
    assert np.abs(b2.points[1] - p0.point_at(s_out[:5])).max() <= 1e-13


def test_batch_bad_input_and_scene_cache(erf_scene):
    cfg, scene, liq = erf_scene
    o = np.asarray(cfg["laser"]["position"], float)
    with pytest.raises(InputError):
        st.trace_stratified_many(scene, np.zeros((2, 2)), [1.0, 0, 0])
    with pytest.raises(InputError):
        st.trace_stratified_many(scene, [o, [50.0, 0, 0]], [1.0, 0, 0])
    with pytest.raises(InputError):
        st.trace_stratified_many(scene, [o, o], [[1.0, 0, 0], [0, 0, 0]])
    with pytest.raises(InputError):
        st.trace_stratified_many(scene, [o, o, o], [[1.0, 0, 0], [1.0, 0, 0]])
    with pytest.raises(InputError):
        st.trace_stratified(scene, o, [1.0, 0, 0], merge_nodes=1)
    # the packed arrays are cached on the scene and rebuilt when a medium is replaced
    a = st.trace_stratified(scene, o, [1.0, 0, 0], max_length=0.4).point_at(0.4)
    s2 = sc.Scene(scene.boxes, scene.box_medium, list(scene.media), scene.names)
    st.trace_stratified(s2, o, [1.0, 0, 0], max_length=0.4)
    s2.media[0] = md.homogeneous(1.4)
    b = st.trace_stratified(s2, o, [1.0, 0, 0], max_length=0.4).point_at(0.4)
    assert abs(b[2] - o[2]) < 1e-15 < abs(a[2] - o[2])     # a straight line now, not the arch


@pytest.mark.parametrize("elevation", [0.0, 0.02])
def test_leg_cut_at_the_rays_end_is_the_full_leg(erf_scene, elevation):
    """A ray that ends inside a leg (max_length, or a vertical face) integrates only the cells up
    to a block past its end (``_cell_rows``), so its leg is cut short: the point, direction and
    OPL at its end must be those of a longer trace that integrates the whole leg (1e-13 m:
    only the cumulative sums start from another cell), and it must really skip cells.

    Both rays reach a turning point at 3.3 cm (the horizontal one at once), where the leg down
    starts on the one-panel-a-cell path; they end in that leg's upper half, the half that is
    built first."""
    _, _, liq = erf_scene
    scene = sc.single_medium_scene(liq, 2.0)
    o = np.array([0.0, 0.05, 0.033])
    d = np.array([math.cos(elevation), 0.0, math.sin(elevation)])
    full = st.trace_stratified(scene, o, d, max_length=0.6)
    assert full.status == "max-length"
    dz = liq.params[1]
    for L in (0.03, 0.07):
        short = st.trace_stratified(scene, o, d, max_length=L)
        assert np.abs(short.point_at(L) - full.point_at(L)).max() <= 1e-13
        assert np.abs(short.direction_at(L) - full.direction_at(L)).max() <= 1e-13
        assert abs(short.opl_at(L) - full.opl_at(L)) <= 1e-13
        # cells from the turning point to the ray's end, plus at most one block of _BLOCK, plus
        # the short first leg of the rising ray (< 70 panels): far fewer than the whole leg's
        z_top = short._legs[-1, st.L_ZHI]
        cells = (z_top - short.point_at(L)[2]) / dz
        assert short.n_panels <= cells + st._BLOCK + 70 < full.n_panels
    # the same ray stopped by a vertical face at x = 8 cm: the exit point is where the long
    # trace crosses that plane (its x is monotone; the crossing found to rounding)
    from scipy.optimize import brentq

    boxes = np.array([[-2.0, 0.08, -2.0, 2.0, -2.0, 2.0], [-2.0, 2.0, -2.0, 2.0, -2.0, 2.0]])
    walled = sc.Scene(boxes, np.array([0, 1]), [liq, md.homogeneous(1.0)], ["liquid", "air"])
    exit_ = st.trace_stratified(walled, o, d, max_length=0.6, max_events=1)
    s_wall = brentq(lambda s: full.point_at(s)[0] - 0.08, 0.04, 0.2, xtol=1e-16)
    assert abs(exit_.events["s"][0] - s_wall) <= 1e-12
    assert np.abs(exit_.events["pos"][0] - full.point_at(s_wall)).max() <= 1e-12
    assert exit_.n_panels < full.n_panels
