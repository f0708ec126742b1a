"""Tests for pipeline.physics.diffusion: exact series, erf approximation, numerical Fick solver, dispatch."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.interpolate import CubicSpline
from scipy.special import erfc

from pipeline.errors import InputError
from pipeline.physics import diffusion, sucrose

# the realistic tank of the issue
H, H0, SIGMA0, D, WB, WT = 0.08, 0.03, 0.002, 4.6e-10, 0.6, 0.0
DAY = 86400.0
EPS = np.finfo(float).eps
KW = dict(H=H, h0=H0, sigma0=SIGMA0, D=D, w_bottom=WB, w_top=WT)


def _const(d: float):
    return lambda w: np.full(np.shape(w), d)


def _se(w):
    return sucrose.diffusion_coefficient_stokes_einstein(np.clip(w, 0.0, 0.85))


# ------------------------------------------------------------------------------------------------
# exact series
def _image_bound(z, t, sigma0=SIGMA0, d=D):
    """|series − erf| <= |Δ|/2 [erfc((z+h0)/L) + erfc((2H−h0−z)/L)] + (farther images), L = √(2σ0²+4Dt).

    The erf model is the m = 0 term of the image sum minus its mirror at z = 0; the next terms are
    the mirror step at −h0 and the image at 2H − h0. The remaining images lie >= 2H − h0 further
    away; their sum is bounded by the same two terms' 1e-6 fraction here (distance ratio >= 2, L << H).
    """
    L = math.sqrt(2 * sigma0**2 + 4 * d * t)
    return abs(WB - WT) / 2 * (erfc((z + H0) / L) + erfc((2 * H - H0 - z) / L)) * (1 + 1e-6)


def test_series_matches_erf_far_from_walls_at_small_dt():
    z = np.linspace(0.01, 0.07, 601)
    t = 3600.0
    ws = diffusion.profile_series(z, t, **KW)
    we = diffusion.profile_erf(z, t, h0=H0, sigma0=SIGMA0, D=D, w_bottom=WB, w_top=WT)
    bound = _image_bound(z, t) + 2e-12 + 8 * EPS  # images + series tol + round-off
    assert np.all(np.abs(ws - we) <= bound)
    assert np.abs(ws - we).max() < 1e-11  # walls are >= 10 L away: the image term is ~1e-40 here


def test_series_minus_erf_is_the_image_term():
    # after 5 days the walls matter; the bound must hold everywhere and be attained near z = 0
    z = np.linspace(0.0, H, 801)
    t = 5 * DAY
    diff = np.abs(diffusion.profile_series(z, t, **KW)
                  - diffusion.profile_erf(z, t, h0=H0, sigma0=SIGMA0, D=D, w_bottom=WB, w_top=WT))
    bound = _image_bound(z, t) + 2e-12 + 8 * EPS
    assert np.all(diff <= bound)
    assert diff.max() > 1e-4  # a real effect, not round-off
    assert diff.max() >= 0.5 * bound.max()


def test_series_conserves_mass():
    for t in (0.0, 600.0, DAY, 20 * DAY):
        val, err = quad(lambda z: float(diffusion.profile_series(z, t, **KW)), 0, H, points=[H0],
                        epsabs=1e-15, epsrel=1e-13, limit=200)
        # truncation (tol = 1e-12 in w) integrates to <= 1e-12 H; plus the quadrature's own estimate
        assert abs(val - (H0 * WB + (H - H0) * WT)) <= 1e-12 * H + 10 * err + 1e-16


def test_series_no_flux_at_both_walls():
    h = 1e-4 * H
    t = DAY
    z0 = np.array([0.0, h, 2 * h])
    zH = H - z0
    w0 = diffusion.profile_series(z0, t, **KW)
    wH = diffusion.profile_series(zH, t, **KW)
    g0 = (-3 * w0[0] + 4 * w0[1] - w0[2]) / (2 * h)
    gH = (-3 * wH[0] + 4 * wH[1] - wH[2]) / (2 * h)
    # the one-sided stencil is exact for the even part to O(h^4 w^(5)) (w''' = 0 at the wall);
    # truncation (1e-12 per value) and round-off (eps |w|) enter through 8 / (2 h)
    tol = 8 * (1e-12 + EPS * WB) / (2 * h)
    interface_slope = abs(WB - WT) / math.sqrt(2 * math.pi * (2 * D * t + SIGMA0**2))
    assert abs(g0) <= tol and abs(gH) <= tol
    assert tol < 1e-6 * interface_slope


def test_time_shift_identity():
    z = np.linspace(0, H, 401)
    for t in (0.0, 3600.0, DAY):
        a = diffusion.profile_series(z, t, **KW)
        kw0 = dict(KW, sigma0=0.0)
        b = diffusion.profile_series(z, t + SIGMA0**2 / (2 * D), **kw0)
        assert np.abs(a - b).max() <= 2e-12 + 8 * EPS


def test_initial_smearing_is_gaussian_convolution_of_periodic_step():
    # independent check of "mode k is multiplied by exp(-(k pi/H)^2 sigma0^2/2)": convolve the
    # even-periodic extension of the step with a Gaussian by quadrature and compare at t = 0
    def ext_step(x):
        y = np.mod(x, 2 * H)
        y = np.where(y > H, 2 * H - y, y)
        return np.where(y < H0, WB, WT)

    def conv(z):
        f = lambda u: float(ext_step(z - u)) * math.exp(-0.5 * (u / SIGMA0) ** 2) / (SIGMA0 * math.sqrt(2 * math.pi))  # noqa: E731
        # the kernel beyond 12 sigma0 weighs < 1e-32; the extension jumps where z - u = +-h0 + 2 m H
        jumps = [z - sgn * H0 - 2 * m * H for m in (-1, 0, 1) for sgn in (-1, 1)]
        pts = [u for u in jumps if abs(u) < 12 * SIGMA0]
        v, e = quad(f, -12 * SIGMA0, 12 * SIGMA0, points=pts or None, epsabs=1e-14, limit=200)
        return v, e

    for z in (0.0, 0.001, 0.027, 0.029, 0.03, 0.031, 0.035, 0.079, 0.08):
        ref, err = conv(z)
        got = float(diffusion.profile_series(z, 0.0, **KW))
        assert abs(got - ref) <= 1e-12 + 10 * err + 1e-14, (z, got, ref)


def test_series_satisfies_the_pde():
    # w_t = D w_zz at interior points by central differences; the residual is pure truncation,
    # O(dt^2) + O(dz^2), so halving both steps' scales must cut it ~4x, and it must be tiny.
    z = np.linspace(0.005, 0.075, 141)
    t = DAY

    def residual(dz, dtt):
        wt = (diffusion.profile_series(z, t + dtt, **KW) - diffusion.profile_series(z, t - dtt, **KW)) / (2 * dtt)
        wzz = (diffusion.profile_series(z + dz, t, **KW) - 2 * diffusion.profile_series(z, t, **KW)
               + diffusion.profile_series(z - dz, t, **KW)) / dz**2
        return wt, wt - D * wzz

    wt, r1 = residual(4e-4, 4000.0)
    _, r2 = residual(2e-4, 2000.0)
    scale = np.abs(wt).max()
    assert np.abs(r2).max() <= 1e-3 * scale
    # second order: ratio 4 (allow observed order >= 1.8); round-off (1e-12/dz^2 ~ 2.5e-5 D...) is
    # far below the residuals here
    assert np.abs(r1).max() / np.abs(r2).max() >= 2 ** 1.8


def test_cosine_and_image_forms_agree():
    # both representations of the same function, at a tau where both converge quickly
    z = np.linspace(0, H, 257)
    tau = np.full(z.size, 2e-6)
    K = diffusion._cosine_terms_needed(H, 2e-6, WB - WT, 1e-14)
    assert 10 < K < diffusion.MAX_COSINE_TERMS
    a = WT + (WB - WT) * H0 / H + diffusion._cosine_sum(z, tau, H, H0, WB - WT, K)
    b = WT + diffusion._image_sum(z, np.sqrt(2 * tau), H, H0, WB - WT, 1e-14)
    assert np.abs(a - b).max() <= 2e-14 + 16 * EPS


def test_truncation_bound_is_honoured():
    z = np.linspace(0, H, 301)
    for t, tol in ((DAY, 1e-6), (DAY, 1e-10), (10.0, 1e-8)):
        ref = diffusion.profile_series(z, t, tol=1e-15, **KW)
        got = diffusion.profile_series(z, t, tol=tol, **KW)
        assert np.abs(got - ref).max() <= tol + 1e-15 + 8 * EPS


def test_sharp_and_nearly_sharp_steps():
    z = np.linspace(0, H, 801)
    kw = dict(KW, sigma0=0.0)
    w0 = diffusion.profile_series(z, 0.0, **kw)
    np.testing.assert_array_equal(w0, np.where(z < H0, WB, np.where(z > H0, WT, 0.5 * (WB + WT))))
    # tau = 1e-12 m^2 (s = 1.4 micron): far too many cosine terms, the image form takes over;
    # no Gibbs overshoot, and erf is exact there to round-off (walls are 2e4 s away)
    t = 1e-12 / D
    assert diffusion._cosine_terms_needed(H, D * t, WB - WT, 1e-12) > diffusion.MAX_COSINE_TERMS
    w = diffusion.profile_series(z, t, **kw)
    assert w.min() >= WT - 1e-15 and w.max() <= WB + 1e-15
    we = diffusion.profile_erf(z, t, h0=H0, sigma0=0.0, D=D, w_bottom=WB, w_top=WT)
    assert np.abs(w - we).max() <= 1e-15


def test_series_broadcasts_z_and_t():
    z = np.linspace(0, H, 11)[:, None]
    t = np.array([0.0, DAY, 2 * DAY])[None, :]
    w = diffusion.profile_series(z, t, **KW)
    assert w.shape == (11, 3)
    for j in range(3):
        # one call sums as many terms as its smallest tau needs: the two differ by <= 2 tol
        np.testing.assert_allclose(w[:, j], diffusion.profile_series(z[:, 0], t[0, j], **KW), atol=2e-12, rtol=0)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(h0=0.09), "h0"),
        (dict(H=-1.0), "H"),
        (dict(sigma0=-1e-3), "sigma0"),
        (dict(D=-1e-10), "D"),
    ],
)
def test_series_bad_parameters(kw, match):
    with pytest.raises(InputError, match=match):
        diffusion.profile_series(0.01, DAY, **dict(KW, **kw))


def test_series_bad_z_and_t():
    with pytest.raises(InputError, match="z"):
        diffusion.profile_series([0.01, 0.09], DAY, **KW)
    with pytest.raises(InputError, match="t"):
        diffusion.profile_series(0.01, -1.0, **KW)


# ------------------------------------------------------------------------------------------------
# numerical Fick
def test_fick_matches_series_for_constant_d_realistic_tank():
    nz, spd = diffusion.FICK_CELLS, diffusion.FICK_STEPS_PER_DAY
    info = {}
    t0 = time.perf_counter()
    z, w = diffusion.solve_fick(nz, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB,
                                w_top=WT, steps_per_day=spd, info=info)
    elapsed = time.perf_counter() - t0
    faces = np.linspace(0, H, nz + 1)
    exact_avg = diffusion.cell_average_series(faces, DAY, **KW)
    exact_pt = diffusion.profile_series(z, DAY, **KW)
    err_avg = np.abs(w - exact_avg).max()
    err_pt = np.abs(w - exact_pt).max()
    print(f"fick vs series: nz={nz} dz={H / nz * 1e3:.3f} mm, dt={DAY / spd:.0f} s, "
          f"{info['steps']} steps, {elapsed * 1e3:.1f} ms; max|dw| cell avg {err_avg:.2e}, centres {err_pt:.2e}")
    assert err_avg < 1e-5 and err_pt < 1e-5
    # mass: each solve rounds each of nz entries by ~eps; accumulated over the steps
    mass = np.sum(w * np.diff(faces))
    assert abs(mass - (H0 * WB + (H - H0) * WT)) <= info["steps"] * nz * EPS * H0 * WB


def test_fick_converges_at_second_order():
    errs = []
    for nz, spd in ((200, 24), (400, 48), (800, 96)):
        z, w = diffusion.solve_fick(nz, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB,
                                    w_top=WT, steps_per_day=spd)
        errs.append(np.abs(w - diffusion.cell_average_series(np.linspace(0, H, nz + 1), DAY, **KW)).max())
    # halving dz and dt: error / 4 for a second-order scheme (accept observed order >= 1.7)
    assert errs[0] / errs[1] >= 2 ** 1.7 and errs[1] / errs[2] >= 2 ** 1.7, errs


def test_fick_initial_condition_and_several_output_times():
    t = np.array([0.0, 0.5 * DAY, DAY])
    z, w = diffusion.solve_fick(400, t, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB, w_top=WT)
    assert w.shape == (3, 400)
    faces = np.linspace(0, H, 401)
    # the solver starts from the exact cell averages summed to 1e-14
    ic = diffusion.cell_average_series(faces, 0.0, tol=1e-14, **KW)
    np.testing.assert_allclose(w[0], ic, atol=2e-14 + 8 * EPS, rtol=0)
    z1, w1 = diffusion.solve_fick(400, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB, w_top=WT)
    # same step sequence -> same result (0.5 day and 1 day are both whole numbers of steps)
    np.testing.assert_allclose(w[2], w1, atol=1e-15, rtol=0)


def test_fick_nonuniform_grid():
    # smoothly varying spacing (+-8 %, monotone since 1 - 0.08 cos > 0): conservative and accurate
    u = np.linspace(0, 1, 501)
    faces = H * (u - 0.08 * np.sin(2 * np.pi * u) / (2 * np.pi))
    info = {}
    z, w = diffusion.solve_fick(faces, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB,
                                w_top=WT, info=info)
    exact = diffusion.cell_average_series(faces, DAY, **KW)
    # the FV flux is second order only on smooth grids; 501 faces -> dz <= 0.17 mm: same scale as the
    # uniform 800-cell test (1e-5) times (0.17/0.1)^2 ~ 3
    assert np.abs(w - exact).max() < 3e-5
    mass = np.sum(w * np.diff(faces))
    assert abs(mass - H0 * WB) <= info["steps"] * z.size * EPS * H0 * WB


def test_fick_stokes_einstein_mass_and_slow_bottom():
    info = {}
    t0 = time.perf_counter()
    z, ws = diffusion.solve_fick(800, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_se, w_bottom=WB, w_top=WT,
                                 info=info)
    elapsed = time.perf_counter() - t0
    _, wc = diffusion.solve_fick(800, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB, w_top=WT)
    dz = H / 800
    mass = np.sum(ws) * dz
    print(f"fick SE: {info['steps']} steps, {info['solves']} solves (<= {info['max_picard']} Picard/step), "
          f"{elapsed * 1e3:.0f} ms, mass error {mass - H0 * WB:.1e}")
    assert abs(mass - H0 * WB) <= info["solves"] * 800 * EPS * H0 * WB
    assert info["max_picard"] < 20  # Picard converged in every step

    def z_level(w, level):  # first height where w drops below level
        return z[np.argmax(w < level)]

    # downward spread of the transition: distance from h0 to where w = 0.9 w_bottom. With D(w) the
    # whole lower half (w >= 0.3) has D <= D_SE(0.3) = 1.43e-10 = 0.31 D, and a diffusive spread
    # scales as sqrt(D): expect at most sqrt(0.31) = 0.56 of the constant-D spread
    spread_se = H0 - z_level(ws, 0.9 * WB)
    spread_c = H0 - z_level(wc, 0.9 * WB)
    ratio_bound = math.sqrt(float(sucrose.diffusion_coefficient_stokes_einstein(0.3)) / D)
    print(f"spread below h0 to w = 0.54: SE {spread_se * 1e3:.2f} mm, constant D {spread_c * 1e3:.2f} mm")
    assert 0 < spread_se < ratio_bound * spread_c
    # below the transition the constant-D tail reaches further down: at 1.5 cm it has lost more sugar
    i = np.argmin(np.abs(z - 0.015))
    assert ws[i] > wc[i]


def test_fick_stokes_einstein_boltzmann_similarity():
    # In an unbounded liquid a sharp step (sigma0 = 0) with any D(w) evolves self-similarly:
    # w(h0 + x, t) = f(x / sqrt(t)), so w(h0 + 2x, 4t) = w(h0 + x, t). A tall tank (0.3 m, step in the
    # middle) makes the walls irrelevant (erfc(0.15 / sqrt(4 D0 4 days)) ~ 1e-17). The residual is pure
    # discretisation error: it must shrink at second order when dz and dt are halved.
    Ht, h0t = 0.3, 0.15
    x = np.linspace(-0.005, 0.02, 51)
    res = []
    for nz, spd in ((1500, 48), (3000, 96)):
        z, w = diffusion.solve_fick(nz, [DAY, 4 * DAY], H=Ht, h0=h0t, sigma0=0.0, D_of_w=_se, w_bottom=WB,
                                    w_top=WT, steps_per_day=spd)
        res.append(CubicSpline(z, w[0])(h0t + x) - CubicSpline(z, w[1])(h0t + 2 * x))
    r1, r2 = np.abs(res[0]).max(), np.abs(res[1]).max()
    print(f"Boltzmann similarity residual: {r1:.2e} (1500 cells) -> {r2:.2e} (3000 cells)")
    assert r1 / r2 >= 2 ** 1.7
    assert r2 < 2e-4  # 0.03 % of the step


def test_fick_bad_inputs():
    with pytest.raises(InputError, match="cells"):
        diffusion.solve_fick(2, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB, w_top=WT)
    with pytest.raises(InputError, match="faces"):
        diffusion.solve_fick(np.array([0, 0.05, 0.04, H]), DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D),
                             w_bottom=WB, w_top=WT)
    with pytest.raises(InputError, match="D_of_w"):
        diffusion.solve_fick(10, DAY, H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(-1.0), w_bottom=WB, w_top=WT)
    with pytest.raises(InputError, match="non-decreasing"):
        diffusion.solve_fick(10, [DAY, 0.0], H=H, h0=H0, sigma0=SIGMA0, D_of_w=_const(D), w_bottom=WB, w_top=WT)


# ------------------------------------------------------------------------------------------------
# config dispatch
MEDIUM = dict(model="series", w_bottom=WB, w_top=WT, h0=H0, sigma0=SIGMA0, D=D, D_model="constant", time=DAY)


def test_concentration_dispatch():
    z = np.linspace(0, H, 333)
    np.testing.assert_array_equal(diffusion.concentration(z, MEDIUM, H), diffusion.profile_series(z, DAY, **KW))
    np.testing.assert_array_equal(
        diffusion.concentration(z, dict(MEDIUM, model="erf"), H),
        diffusion.profile_erf(z, DAY, h0=H0, sigma0=SIGMA0, D=D, w_bottom=WB, w_top=WT),
    )
    # fick with constant D, evaluated at arbitrary heights (spline through the cell centres)
    wf = diffusion.concentration(z, dict(MEDIUM, model="fick"), H)
    assert np.abs(wf - diffusion.profile_series(z, DAY, **KW)).max() < 1e-5
    ws = diffusion.concentration(z, dict(MEDIUM, model="fick", D_model="stokes_einstein"), H)
    assert np.abs(ws - wf).max() > 0.01  # D(w) really is used
    n = diffusion.index_profile(z, MEDIUM, H)
    np.testing.assert_array_equal(n, sucrose.refractive_index(diffusion.profile_series(z, DAY, **KW)))
    assert np.all(np.diff(n) < 0)  # sugar below, water above: the index falls with height
    assert 1.3329 < n[-1] < n[0] < float(sucrose.refractive_index(WB))


def test_concentration_uses_schema_defaults():
    # schema defaults: w_top 0, sigma0 0, D 4.6e-10, D_model stokes_einstein, time 86400
    z = np.linspace(0, H, 50)
    got = diffusion.concentration(z, dict(model="series", w_bottom=WB, h0=H0), H)
    np.testing.assert_array_equal(got, diffusion.profile_series(z, DAY, **dict(KW, sigma0=0.0)))


@pytest.mark.parametrize(
    "medium, z, match",
    [
        (dict(MEDIUM, model="sech"), 0.01, "medium.model"),
        (dict(MEDIUM, D_model="arrhenius"), 0.01, "medium.D_model"),
        (dict(MEDIUM, w_bottom=0.9), 0.01, "medium.w_bottom"),
        (dict(MEDIUM, h0=0.1), 0.01, "medium.h0"),
        (dict(MEDIUM, time=-5.0), 0.01, "medium.time"),
        (MEDIUM, [0.01, 0.081], "z"),
        ("not a dict", 0.01, "medium"),
    ],
)
def test_concentration_bad_config(medium, z, match):
    with pytest.raises(InputError, match=match):
        diffusion.concentration(z, medium, H)
