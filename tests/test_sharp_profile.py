"""A sharp layer (issue 16): the renderer's adaptive tracer against an independent reference.

bouncing_330 with sigma0 = 0.1 mm, 60 s of diffusion (erfc width L = 0.36 mm) and the laser 0.6 mm
above h0. The independent reference is scipy's DOP853 at rtol 1e-12 on Sharma's ray equation with
the closed-form erfc profile (equal to the config's series profile to 5e-13 in w here), not the
spline. By the z-invariant n cos(elevation) = n(z0) and the reversibility of rays, the arch after
the bounce rises back to exactly z0 and turns there. Before the fix the dp45 step grew to 0.11 m
in the uniform liquid below the layer and stepped over the whole 0.36 mm layer (its embedded error
estimate sees no gradient at any stage), rising to the top of the tank (61 mm at x = 0.25 m).
"""

from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import erfc

from pipeline import config
from pipeline.optics import scene as sc
from pipeline.optics import stratified
from pipeline.optics import tracer as tr
from pipeline.physics import medium as md
from pipeline.physics import sucrose

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
Z0 = 0.0306


def _sharp_cfg() -> dict:
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    cfg["medium"]["sigma0"] = 1e-4
    cfg["medium"]["time"] = 60.0
    cfg["laser"]["position"][2] = Z0
    return cfg


def _bottom_hit_reference(med: dict) -> float:
    """x where the ray entering the liquid horizontally at (0, Z0) reaches the bottom (scipy)."""
    L = np.sqrt(2 * med["sigma0"] ** 2 + 4 * med["D"] * med["time"])

    def rhs(t, y):
        w = 0.5 * med["w_bottom"] * erfc((y[1] - med["h0"]) / L)
        dw = -med["w_bottom"] / (np.sqrt(np.pi) * L) * np.exp(-(((y[1] - med["h0"]) / L) ** 2))
        n = sucrose.refractive_index(np.array([w]))[0]
        dn = sucrose.refractive_index_derivative(np.array([w]))[0] * dw
        return [y[2], y[3], 0.0, n * dn]

    def bottom(t, y):
        return y[1]

    bottom.terminal = True
    n0 = sucrose.refractive_index(np.array([0.5 * med["w_bottom"] * erfc((Z0 - med["h0"]) / L)]))[0]
    sol = solve_ivp(rhs, [0.0, 1.0], [0.0, Z0, n0, 0.0], method="DOP853", rtol=1e-12, atol=1e-15,
                    events=bottom)
    return float(sol.y_events[0][0][0])


def test_sharp_layer_dp45_matches_reference_and_turns_at_launch_height():
    cfg = _sharp_cfg()
    scene = sc.tank_scene(cfg)
    o = np.array(cfg["laser"]["position"], float)
    d = np.array(cfg["laser"]["direction"], float)
    x_ref = _bottom_hit_reference(cfg["medium"])  # 82.722 mm

    exact = stratified.trace_stratified(scene, o, d, max_length=0.45)
    dp45 = tr.trace(scene, o, d, tr.settings_from_config(cfg))  # the renderer's settings (dp45, rtol 1e-10)
    ev_s = [e for e in exact.event_list() if e["kind"] == "refract"]
    ev_d = [e for e in dp45.event_table() if e["type"] == "refract"]
    # the first leg (entry to the bottom glass) against scipy on the closed-form profile
    assert abs(ev_s[2]["pos"][0] - x_ref) < 1e-6
    assert abs(ev_d[2]["position"][0] - x_ref) < 1e-6

    # after the bounce: the rising arch turns at Z0 (invariant), and dp45 follows the exact path
    liquid = (dp45.points[:, 0] > 0) & (dp45.points[:, 0] < 0.4) & (dp45.s < 0.45)
    P, s = dp45.points[liquid], dp45.s[liquid]
    assert P[:, 2].max() < Z0 + 1e-6
    assert np.abs(P - exact.point_at(s)).max() < 1e-7
    liq = md.liquid_from_config(cfg)  # the spline the tracers used
    inside = (P[:, 2] > 1e-9) & (P[:, 2] < cfg["tank"]["liquid_height"])  # not the bottom glass
    n = np.array([md.index_at(liq.kind, liq.params, liq.table, *x) for x in P[inside]])
    beta = n * np.hypot(*dp45.directions[liquid][inside, :2].T)
    assert np.ptp(beta) < 1e-7  # measured 1.9e-8 (2.2e-8 m from the exact path); 0.10 before the fix
