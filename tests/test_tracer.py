"""The curved-ray tracer against exact answers: closed-form media, the Snell invariant, Fresnel
and energy bookkeeping at interfaces, and the seed's omega-form of the ray equations."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.special import erfc

from pipeline.optics import scene as sc
from pipeline.optics import tracer as tr
from pipeline.physics import fresnel
from pipeline.physics import medium as md

TIGHT = dict(method="dp45", rtol=1e-14, atol=1e-16, step=1e-3)


def sucrose_like(nodes: int = 2049) -> md.Medium:
    # erf-shaped layer like a day-old 60 % sucrose layer (n 1.333 -> 1.442), see REFERENCES.md 1a
    z = np.linspace(0.0, 0.08, nodes)
    return md.stratified(z, 1.333 + 0.109 * 0.5 * erfc((z - 0.03) / 0.0095))


def tank_cfg(laser_z=0.033, direction=(1.0, 0.0, 0.0)):
    return {"tank": dict(inner_length=0.40, inner_width=0.10, inner_height=0.15, liquid_height=0.08,
                         wall_thickness=0.005, bottom_thickness=0.005, glass_index=1.5168, air_index=1.0),
            "laser": {"position": [-0.05, 0.05, laser_z], "direction": list(direction)}}


# ------------------------------------------------------------------ closed-form media


def sech_exact(n0, alpha, theta, t):
    beta = n0 * np.cos(theta)
    k = np.sqrt(n0**2 - beta**2) / beta
    return np.stack([beta * t, 0 * t, np.arcsinh(k * np.sin(alpha * beta * t)) / alpha], -1)


def test_sech_exact_periodic_ray():
    n0, alpha, th = 1.45, 20.0, 0.3
    S = sc.single_medium_scene(md.sech(n0, alpha), 2.0)
    p = tr.trace(S, np.zeros(3), [np.cos(th), 0, np.sin(th)], tr.TraceSettings(max_length=0.5, **TIGHT))
    assert p.status == "max_length" and p.s[-1] == pytest.approx(0.5, abs=1e-13)
    err = np.linalg.norm(p.points - sech_exact(n0, alpha, th, p.t), axis=1)
    assert err[-1] < 1e-9 and err.max() < 1e-9
    # the period in x is 2 pi / alpha for every amplitude: z returns to 0 there
    zero_cross = p.points[:-1, 0][np.diff(np.sign(p.points[:, 2])) != 0]
    assert len(zero_cross) >= 2


def test_linear_n2_exact_parabola_with_turning_point():
    n0, b, th = 1.40, -4.0, 0.25  # n^2 falls with height: the ray rises, turns, falls
    S = sc.single_medium_scene(md.linear_n2(n0, b), 2.0)
    d = np.array([np.cos(th), 0.0, np.sin(th)])
    p = tr.trace(S, np.zeros(3), d, tr.TraceSettings(max_length=0.5, **TIGHT))
    t = p.t
    p0 = n0 * d
    exact = np.stack([p0[0] * t, 0 * t, p0[2] * t + b * t**2 / 4], -1)
    assert np.abs(p.points - exact).max() < 1e-9
    assert p.points[:, 2].max() > 0 and p.points[-1, 2] < 0  # it turned


def test_fisheye_exact_circles():
    R, n0 = 0.04, 1.5
    S = sc.single_medium_scene(md.fisheye([0, 0, 0], R, n0), 2.0)
    x0 = np.array([0.03, 0.0, 0.01])
    d0 = np.array([0.2, 1.0, 0.3]) / np.linalg.norm([0.2, 1.0, 0.3])
    p = tr.trace(S, x0, d0, tr.TraceSettings(max_length=0.5, **TIGHT))
    # Maxwell: every ray through P also passes through -R^2 P/|P|^2; the ray is the circle through
    # P, that conjugate point, and tangent to d0 at P.
    q = -R**2 * x0 / x0.dot(x0)
    nrm = np.cross(d0, q - x0)
    nrm /= np.linalg.norm(nrm)
    # centre c in the plane: (c - P).d0 = 0, |c - P| = |c - Q|
    u = np.cross(nrm, d0)
    lam = (q - x0).dot(q - x0) / (2 * u.dot(q - x0))
    c, rho = x0 + lam * u, abs(lam)
    # exact point at the traced arc length s along that circle, turning the way d0 points
    e1, e2 = (x0 - c) / rho, d0
    ang = p.s / rho
    exact = c + rho * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    assert p.s[-1] > 2 * np.pi * rho  # more than one full circle
    assert np.linalg.norm(p.points - exact, axis=1).max() < 1e-9


def test_luneburg_focuses_parallel_rays_on_the_far_surface():
    R = 0.05
    S = sc.single_medium_scene(md.luneburg([0, 0, 0], R), 1.0)
    focus = np.array([R, 0.0, 0.0])
    for b in [0.0, 0.01, 0.025, 0.04]:
        p = tr.trace(S, [-2 * R, b, 0.0], [1, 0, 0], tr.TraceSettings(max_length=0.5, **TIGHT))
        # after leaving the lens the ray is straight: its distance to the focus
        x, d = p.points[-1], p.directions[-1]
        miss = np.linalg.norm(np.cross(focus - x, d))
        # the index gradient jumps at r = R; the step controller resolves the kink to ~rtol-level
        # accuracy per crossing, far below this 1e-7 m bound (0.1 um on a 5 cm lens)
        assert miss < 1e-7, (b, miss)


def _sech_error(h):
    n0, alpha, th = 1.45, 20.0, 0.3
    S = sc.single_medium_scene(md.sech(n0, alpha), 2.0)
    p = tr.trace(S, np.zeros(3), [np.cos(th), 0, np.sin(th)],
                 tr.TraceSettings(method="rk4", step=h, max_length=0.5))
    return np.linalg.norm(p.points[-1] - sech_exact(n0, alpha, th, p.t[-1]))


def test_rk4_convergence_order_is_four():
    hs = np.array([4e-3, 2e-3, 1e-3, 5e-4])
    errs = np.array([_sech_error(h) for h in hs])
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert order == pytest.approx(4.0, abs=0.2), (errs, order)


# ------------------------------------------------------------------ the seed's omega form


def omega_form(medium):
    """dx/ds = w, dw/ds = (grad n - (w.grad n) w)/n: the ray equations as written in the seed."""
    def rhs(s, y):
        x, w = y[:3], y[3:]
        n = medium.index(x[None])[0]
        gn = medium.half_grad_n2(x[None])[0] / n
        return np.concatenate([w, (gn - w.dot(gn) * w) / n])
    return rhs


@pytest.mark.parametrize("medium", [sucrose_like(), md.fisheye([0, 0, 0.03], 0.1, 1.4),
                                    md.voxel_grid(np.fromfunction(lambda i, j, k: 1.35 + 0.01 * np.sin(i / 3) * np.cos(k / 4) + 0.002 * j, (20, 20, 20)),
                                                  [-0.05, -0.05, 0.0], [0.005, 0.005, 0.005])],
                         ids=["sucrose", "fisheye", "voxel"])
def test_momentum_form_equals_seed_omega_form(medium):
    S = sc.single_medium_scene(medium, 2.0)
    x0 = np.array([0.0, 0.0, 0.036])
    d0 = np.array([1.0, 0.2, -0.05]) / np.linalg.norm([1.0, 0.2, -0.05])
    L = 0.05
    p = tr.trace(S, x0, d0, tr.TraceSettings(max_length=L, **TIGHT))
    ref = solve_ivp(omega_form(medium), (0, L), np.r_[x0, d0], method="DOP853", rtol=1e-13, atol=1e-15)
    # both integrate to ~1e-13 relative; they must agree far below any physical scale
    assert np.linalg.norm(p.points[-1] - ref.y[:3, -1]) < 1e-10
    assert np.linalg.norm(p.directions[-1] - ref.y[3:, -1]) < 1e-9


# ------------------------------------------------------------------ the tank


def test_snell_invariant_along_the_sucrose_profile():
    cfg = tank_cfg()
    liquid = sucrose_like()
    S = sc.tank_scene(cfg, liquid=liquid)
    p = tr.trace(S, cfg["laser"]["position"], cfg["laser"]["direction"],
                 tr.TraceSettings(max_length=2.0, **TIGHT))
    kinds = [e["type"] for e in p.event_table()]
    assert "tir" in kinds  # the bounce through the bottom glass happened
    inside = (p.points[:, 0] > 1e-9) & (p.points[:, 0] < 0.4 - 1e-9) & (p.points[:, 2] > 1e-12)
    n = liquid.index(p.points[inside])
    inv = n * np.hypot(p.directions[inside, 0], p.directions[inside, 1])
    beta = inv[0]
    # the bounces (liquid -> glass -> TIR -> liquid) keep it too: Snell's law at horizontal faces
    assert np.abs(inv / beta - 1).max() < 1e-10


def test_bounce_displacement_through_the_bottom_glass():
    # homogeneous liquid: the bounce is closed form. The beam refracts into the glass, is totally
    # reflected at glass/air and re-enters displaced by 2 t_g tan(theta_glass) (DESIGN.md).
    cfg = tank_cfg(laser_z=0.05, direction=(1.0, 0.0, -0.35))
    n_l, n_g, tg = 1.40, 1.5168, 0.005
    S = sc.tank_scene(cfg, liquid=md.homogeneous(n_l))
    p = tr.trace(S, cfg["laser"]["position"], cfg["laser"]["direction"], tr.TraceSettings(max_length=2.0))
    ev = p.event_table()
    down = next(i for i, e in enumerate(ev) if e["axis"] == 2 and e["region_from"] == sc.LIQUID)
    assert ev[down]["type"] == "refract" and ev[down + 1]["type"] == "tir"
    up = ev[down + 2]
    assert up["type"] == "refract" and up["region_to"] == sc.LIQUID
    # direction in the liquid after the wall: from the invariant across the vertical wall
    d = np.array(cfg["laser"]["direction"]) / np.linalg.norm(cfg["laser"]["direction"])
    sin_z = d[2] / n_l  # p_z = 1 * d_z is conserved across the vertical faces
    cos_l = np.sqrt(1 - sin_z**2)  # horizontal component in the liquid
    beta = n_l * cos_l
    tan_g = beta / np.sqrt(n_g**2 - beta**2)  # tan of the angle from the normal in the glass
    shift = up["position"][0] - ev[down]["position"][0]
    assert shift == pytest.approx(2 * tg * tan_g, abs=1e-12)


def test_fresnel_branches_conserve_energy():
    cfg = tank_cfg()
    S = sc.tank_scene(cfg, liquid=sucrose_like())
    st = tr.TraceSettings(max_length=1.5, min_branch_weight=0.0, max_branches=400, rtol=1e-9, atol=1e-11)
    paths = tr.trace_branches(S, cfg["laser"]["position"], cfg["laser"]["direction"], st)
    # every split sends R to one branch and T to the other: the weight leaving the scene, plus
    # the weight of branches still in flight at max_length / max_branches, is the laser's 1
    traced_children = {(i, c) for i, p in enumerate(paths) for c in p.children}
    untraced = 0.0
    for i, p in enumerate(paths):
        traced_at = {round(paths[c].s[0], 12) for (j, c) in traced_children if j == i}
        for e in p.events:
            if e[tr.EV_AW] > 0 and round(e[tr.EV_S], 12) not in traced_at:
                untraced += e[tr.EV_AW]
    total = sum(p.weight[-1] for p in paths) + untraced
    assert total == pytest.approx(1.0, abs=1e-12)


def test_parallel_batch_matches_single_rays():
    cfg = tank_cfg()
    S = sc.tank_scene(cfg, liquid=sucrose_like())
    st = tr.TraceSettings(method="rk4", step=2e-4, max_length=1.0)
    zs = np.linspace(0.02, 0.04, 7)
    org = np.array([[-0.05, 0.05, z] for z in zs])
    out = tr.trace_many(S, org, [1.0, 0.0, 0.0], st)
    for i, z in enumerate(zs):
        p = tr.trace(S, org[i], [1, 0, 0], st)
        assert np.array_equal(out["position"][i], p.points[-1])
        assert out["weight"][i] == p.weight[-1]


# ------------------------------------------------------------------ Fresnel


@pytest.mark.parametrize("n1,n2", [(1.0, 1.5168), (1.333, 1.5168), (1.5168, 1.0), (1.44, 1.333)])
def test_fresnel_r_plus_t_is_one(n1, n2):
    for ci in np.linspace(0.0, 1.0, 101):
        rs, rp, ts, tp, ct = fresnel.fresnel(n1, n2, ci)
        assert rs + ts == pytest.approx(1.0, abs=1e-14)
        assert rp + tp == pytest.approx(1.0, abs=1e-14)


def test_brewster_and_total_internal_reflection():
    n1, n2 = 1.0, 1.5168
    tb = fresnel.brewster_angle(n1, n2)
    assert fresnel.fresnel(n1, n2, np.cos(tb))[1] < 1e-30
    assert fresnel.fresnel(n1, n2, np.cos(tb + 0.01))[1] > 1e-6
    tc = fresnel.critical_angle(n2, n1)
    assert fresnel.fresnel(n2, n1, np.cos(tc + 1e-9))[:2] == (1.0, 1.0)
    assert fresnel.fresnel(n2, n1, np.cos(tc - 1e-6))[0] < 1.0
    # normal incidence closed form ((n1-n2)/(n1+n2))^2
    assert fresnel.fresnel(n1, n2, 1.0)[0] == pytest.approx(((n1 - n2) / (n1 + n2)) ** 2, rel=1e-14)


def test_ode_tracer_agrees_with_the_exact_invariant_solver_over_the_bouncing_path():
    from conftest import CONFIGS

    from pipeline import config
    from pipeline.optics import stratified
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    S = sc.tank_scene(cfg)
    o, d = cfg["laser"]["position"], cfg["laser"]["direction"]
    ode = tr.trace(S, o, d, tr.TraceSettings(max_length=1.5, rtol=1e-12, atol=1e-14, step=1e-3))
    exact = stratified.trace_stratified(S, o, d, max_length=1.5)
    kinds = [e["type"] for e in ode.event_table()]
    assert kinds.count("tir") >= 1  # the path includes a bounce through the bottom glass
    # every recorded point against the exact point at the same arc length
    dev = np.linalg.norm(ode.points - exact.point_at(ode.s), axis=1)
    assert dev.max() < 1e-8, dev.max()
    # and the interface events land in the same places
    ev_exact = exact.event_positions
    ev_ode = np.array([e["position"] for e in ode.event_table() if e["type"] != "exit"])
    n = min(len(ev_exact), len(ev_ode))
    assert n >= 6 and np.abs(ev_exact[:n] - ev_ode[:n]).max() < 1e-8
