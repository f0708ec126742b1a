"""Index fields: values against their definitions, gradients against finite differences,
voxel splines against scipy.ndimage, config-built media against the diffusion profiles."""

import numpy as np
import pytest
from conftest import CONFIGS
from scipy.ndimage import map_coordinates

from pipeline import config
from pipeline.physics import diffusion
from pipeline.physics import medium as md

RNG = np.random.default_rng(7)


def _fd_half_grad(m, pts, h=1e-6):
    g = np.zeros_like(pts)
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        g[:, a] = (m.index(pts + e) ** 2 - m.index(pts - e) ** 2) / (4 * h)
    return g


MEDIA = {
    "linear_n2": md.linear_n2(1.4, -2.0),
    "sech": md.sech(1.45, 20.0, 0.01),
    "luneburg": md.luneburg([0.01, 0.0, 0.0], 0.05),
    "fisheye": md.fisheye([0.0, 0.01, 0.0], 0.05, 1.5),
    "voxel_cubic": md.voxel_grid(RNG.random((9, 8, 7)) * 0.1 + 1.3, [-0.05, -0.05, -0.05], [0.0125, 0.0143, 0.0167]),
}


@pytest.mark.parametrize("name", MEDIA)
def test_gradient_is_the_derivative_of_the_value(name):
    m = MEDIA[name]
    pts = RNG.uniform(-0.03, 0.03, (50, 3))
    g = m.half_grad_n2(pts)
    fd = _fd_half_grad(m, pts)
    # central differences with h = 1e-6 m: truncation ~ h^2 |n'''| and round-off ~ 1e-16/h
    assert np.abs(g - fd).max() < 1e-7 * max(1.0, np.abs(g).max())


def test_closed_form_values():
    p = RNG.uniform(-0.03, 0.03, (20, 3))
    np.testing.assert_allclose(MEDIA["linear_n2"].index(p), np.sqrt(1.96 - 2.0 * p[:, 2]), rtol=1e-15)
    np.testing.assert_allclose(MEDIA["sech"].index(p), 1.45 / np.cosh(20 * (p[:, 2] - 0.01)), rtol=1e-15)
    r2 = ((p - [0.01, 0, 0]) ** 2).sum(1)
    np.testing.assert_allclose(MEDIA["luneburg"].index(p), np.sqrt(2 - r2 / 0.05**2), rtol=1e-15)
    r2 = ((p - [0, 0.01, 0]) ** 2).sum(1)
    np.testing.assert_allclose(MEDIA["fisheye"].index(p), 1.5 / (1 + r2 / 0.05**2), rtol=1e-15)


def test_stratified_spline_interpolates_and_is_c2():
    z = np.linspace(0.0, 0.08, 101)
    n = 1.333 + 0.1 * np.exp(-z / 0.02)
    m = md.stratified(z, n, clamped=True)
    pts = np.c_[np.zeros_like(z), np.zeros_like(z), z]
    np.testing.assert_allclose(m.index(pts), n, atol=1e-15)
    # clamped ends: zero slope (the no-flux boundaries of a diffusing layer)
    assert abs(m.half_grad_n2(pts[:1])[0, 2]) < 1e-14 and abs(m.half_grad_n2(pts[-1:])[0, 2]) < 1e-14
    # the interpolation error of a C2 cubic spline is (5/384) h^4 max|f''''| (de Boor)
    zz = np.linspace(0.001, 0.079, 1000)
    exact = 1.333 + 0.1 * np.exp(-zz / 0.02)
    h = z[1] - z[0]
    bound = 5 / 384 * h**4 * 0.1 / 0.02**4
    inner = (zz > 0.01) & (zz < 0.07)  # away from the clamped ends, whose slope is not the exact one
    err = np.abs(m.index(np.c_[0 * zz, 0 * zz, zz]) - exact)
    assert err[inner].max() < bound


def test_clamped_spline_equals_scipy():
    # the Numba tridiagonal solve is the same interpolant as scipy's CubicSpline(bc_type='clamped'):
    # the spline is unique, so the two differ by round-off only (values ~1.4, gradients ~10/m)
    from scipy.interpolate import CubicSpline

    z = np.linspace(0.0, 0.08, 257)
    n = 1.333 + 0.1 * np.tanh((0.03 - z) / 0.004) + 1e-3 * np.sin(300 * z)
    m = md.stratified(z, n, clamped=True)
    ref = CubicSpline(z, n, bc_type="clamped")
    zz = np.linspace(0.0, 0.08, 5001)
    pts = np.c_[0 * zz, 0 * zz, zz]
    np.testing.assert_allclose(m.index(pts), ref(zz), rtol=0, atol=1e-14)
    np.testing.assert_allclose(m.half_grad_n2(pts)[:, 2], ref(zz) * ref(zz, 1), rtol=0, atol=1e-11)


def test_voxel_cubic_matches_scipy_ndimage():
    v = 1.3 + 0.1 * RNG.random((6, 7, 8))  # index-like values: the media report n = sqrt(n^2) >= 0
    m = md.voxel_grid(v, [0, 0, 0], [1, 1, 1])
    q = RNG.random((200, 3)) * [5, 6, 7]
    np.testing.assert_allclose(m.index(q), map_coordinates(v, q.T, order=3, mode="mirror"), atol=1e-13)


def test_voxel_linear_is_trilinear():
    v = 1.3 + 0.1 * RNG.random((4, 5, 6))
    m = md.voxel_grid(v, [0, 0, 0], [0.1, 0.1, 0.1], cubic=False)
    q = RNG.random((100, 3)) * [0.3, 0.4, 0.5]
    np.testing.assert_allclose(m.index(q), map_coordinates(v, (q / 0.1).T, order=1), atol=1e-14)


def test_voxel_grid_of_a_smooth_field_converges_at_fourth_order():
    def field(x, y, z):
        return 1.4 + 0.03 * np.sin(30 * x) * np.cos(20 * y) + 0.02 * z

    errs = []
    for nodes in (33, 65):  # h*30 = 0.19, 0.09 rad: in the asymptotic range
        ax = np.linspace(-0.1, 0.1, nodes)
        X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
        m = md.voxel_grid(field(X, Y, Z), [-0.1] * 3, [ax[1] - ax[0]] * 3)
        q = RNG.uniform(-0.05, 0.05, (500, 3))
        errs.append(np.abs(m.index(q) - field(*q.T)).max())
    assert 2 ** 3.5 < errs[0] / errs[1] < 2 ** 4.5


def test_liquid_from_config_follows_the_diffusion_profile():
    cfg = config.load(CONFIGS / "bouncing_330.yaml")
    m = md.liquid_from_config(cfg)
    z = np.linspace(0.0, 0.08, 997)
    exact = diffusion.index_profile(z, cfg["medium"], 0.08)
    got = m.index(np.c_[0 * z, 0 * z, z])
    assert np.abs(got - exact).max() < 1e-7  # 2049-node spline of a profile whose scale is ~9 mm
    assert got[0] == pytest.approx(1.4419, abs=2e-3) and got[-1] == pytest.approx(1.33299, abs=1e-5)
