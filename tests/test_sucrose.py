"""Tests for pipeline.physics.sucrose against the sources of REFERENCES.md §1a and §2.

Independent data used here (not the model's nodes):
* OIV-MA-AS2-02 Table II, every 1 % from 10 to 30 % plus 10.1 %, as reprinted in French law
  (etalab/lois-non-codifiees-et-reglements-francais, arrete-du-14-septembre-2011, annexe IV),
  REFERENCES.md 1a [OIV]. The model uses only the 5 % rows of this table.
* The [FIT] polynomial of REFERENCES.md 1a, inverted here with brentq.
* The Stokes–Einstein D(w) table of REFERENCES.md §2 (computed there by hand from the CRC rows).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq

from pipeline.errors import InputError
from pipeline.physics import sucrose

# OIV table II, % m/m -> n_D(20 °C, 589.3 nm), 5 decimals.
OIV = {
    10.0: 1.34782, 10.1: 1.34798, 11.0: 1.34937, 12.0: 1.35093, 13.0: 1.35250, 14.0: 1.35408,
    15.0: 1.35568, 16.0: 1.35729, 17.0: 1.35891, 18.0: 1.36054, 19.0: 1.36219, 20.0: 1.36384,
    21.0: 1.36551, 22.0: 1.36720, 23.0: 1.36889, 24.0: 1.37060, 25.0: 1.37233, 26.0: 1.37407,
    27.0: 1.37582, 28.0: 1.37758, 29.0: 1.37936, 30.0: 1.38115,
}
EPS5 = 5e-6  # half a unit in the 5th decimal: rounding of every 5-decimal value
H_NODE = 0.05  # node spacing of the model table (mass fraction)


def _pchip_truncation_estimate(lo: float, hi: float, order: int = 0) -> float:
    """Truncation error of the PCHIP on [lo, hi], estimated by its distance to the not-a-knot
    cubic spline through the same nodes (the spline is O(h^4) accurate, the PCHIP O(h^3), so the
    difference is dominated by the PCHIP's own error)."""
    cs = CubicSpline(sucrose.W_NODES, sucrose.N_NODES)
    w = np.linspace(lo, hi, 4001)
    if order == 0:
        return float(np.abs(cs(w) - sucrose.refractive_index(w)).max())
    return float(np.abs(cs(w, 1) - sucrose.refractive_index_derivative(w)).max())


def _value_tolerance() -> float:
    """Bound on |model - OIV| at non-node OIV points in 10..30 %.

    - the OIV value itself is rounded: EPS5;
    - node rounding (EPS5 each) propagates through the cubic Hermite form
      h00 y0 + h01 y1 + h (h10 d0 + h11 d1): |h00| + |h01| = 1 and max|h10| = max|h11| = 4/27;
      each PCHIP slope is a near-equal-weight harmonic mean of two secants, each perturbed by at
      most 2 EPS5 / h, so the slope terms add at most 2 * (4/27) * 2 EPS5 (1 % slack for the
      unequal weights);
    - the interpolation's own truncation error (spline comparison).
    """
    return EPS5 + EPS5 * (1.0 + 1.01 * 16.0 / 27.0) + _pchip_truncation_estimate(0.10, 0.30)


def test_table_is_strictly_increasing_and_interpolant_monotone():
    assert np.all(np.diff(sucrose.W_NODES) > 0)
    assert np.all(np.diff(sucrose.N_NODES) > 0)
    w = np.linspace(0.0, 0.85, 200_001)
    n = sucrose.refractive_index(w)
    assert np.all(np.diff(n) > 0)
    assert np.all(sucrose.refractive_index_derivative(w) > 0)


def test_matches_every_table_row_exactly():
    n = sucrose.refractive_index(sucrose.W_NODES)
    np.testing.assert_array_equal(n, sucrose.N_NODES)
    # the 5 %-rows of the OIV reprint are nodes, so they are reproduced exactly too
    for pct in (10.0, 15.0, 20.0, 25.0, 30.0):
        assert sucrose.refractive_index(pct / 100) == OIV[pct]
        assert sucrose.N_SOURCES[list(sucrose.W_NODES).index(pct / 100)] == "OIV"


@pytest.mark.parametrize("pct", [10.1, 11.0, 21.0, 29.0])
def test_oiv_examples_from_the_brief(pct):
    tol = _value_tolerance()
    assert tol < 1.6e-5  # the estimate itself is sane: about three roundings of the 5th decimal
    assert abs(float(sucrose.refractive_index(pct / 100)) - OIV[pct]) <= tol


def test_all_oiv_one_percent_rows():
    tol = _value_tolerance()
    pct = np.array(sorted(OIV))
    err = sucrose.refractive_index(pct / 100) - np.array([OIV[p] for p in pct])
    assert np.abs(err).max() <= tol, (np.abs(err).max(), tol)


def _fit_inverse(w: float) -> float:
    return brentq(lambda n: sucrose.brix_fit(n) - 100 * w, 1.30, 1.60, xtol=1e-15, rtol=1e-15)


def test_fit_polynomial_offset_at_oiv_rows():
    # REFERENCES.md 1a: the raw inversion of the fit is high by +0.00003 at 10/15/20/25/30 %.
    # That statement has 1e-5 resolution (+-5e-6) and the OIV values are rounded (+-5e-6).
    for pct in (10, 15, 20, 25, 30):
        d = _fit_inverse(pct / 100) - float(sucrose.refractive_index(pct / 100))
        assert abs(d - sucrose.FIT_OFFSET) <= 2 * EPS5, (pct, d)


def test_fit_polynomial_agreement_over_the_table():
    for w, n, src in zip(sucrose.W_NODES, sucrose.N_NODES, sucrose.N_SOURCES):
        fit = _fit_inverse(w) - sucrose.FIT_OFFSET
        if src.startswith("FIT"):
            # transcription check: the row is the corrected inversion rounded to 5 decimals
            assert abs(n - fit) <= EPS5 * (1 + 1e-9), (w, n, fit)
        elif src == "CRC" and w >= 0.70:
            # known disagreement (module comment): CRC is 8e-5 / 1.5e-4 below the fit at 70 / 80 %
            assert 0 < fit - n < 2e-4
        else:
            # CRC rounding (5e-5) + offset uncertainty (1e-5); for 5-decimal rows this is loose
            assert abs(n - fit) <= 5e-5 + 1e-5, (w, n, fit, src)


def test_derivative_matches_finite_differences():
    w = np.linspace(1e-4, 0.85 - 1e-4, 1701)
    h = 1e-6
    fd = (sucrose.refractive_index(w + h) - sucrose.refractive_index(w - h)) / (2 * h)
    d = sucrose.refractive_index_derivative(w)
    # central-difference truncation h^2 n'''/6 (|n'''| < 1e3 even across PCHIP's C2 kinks only
    # matters within h of a node, where it is bounded by the jump in n'' * h) + round-off
    # 2 * 1e-16 * 1.5 / h = 3e-10: 1e-7 relative is generous for both
    np.testing.assert_allclose(d, fd, rtol=1e-7, atol=0)


def test_derivative_vs_references_slopes():
    # REFERENCES.md 1a: ~0.00155 /wt% at 10-11 %, ~0.00167 at 20-21 %, ~0.00179 at 29-30 %,
    # derived from 1 %-differences of OIV. Compare the model's slope at the interval midpoints.
    # Tolerance, per wt%: the quoted slope's rounding (5e-6) + OIV rounding in the 1 %-difference
    # (2 EPS5 / 1 wt%) + node rounding through the Hermite derivative (max|h00'| = 1.5/h on two
    # values, max|h10'| = 1 on two slopes each off by <= 2 EPS5/h) + truncation (spline compare).
    hw = 100 * H_NODE  # node spacing in wt%
    tol = 5e-6 + 2 * EPS5 + (1.5 * 2 * EPS5 / hw + 2 * 2 * EPS5 / hw) + 0.01 * _pchip_truncation_estimate(
        0.10, 0.30, order=1
    )
    for mid, ref in ((10.5, 0.00155), (20.5, 0.00167), (29.5, 0.00179)):
        slope = 0.01 * float(sucrose.refractive_index_derivative(mid / 100))
        assert abs(slope - ref) <= tol, (mid, slope, ref, tol)
    # and every OIV 1 %-secant from 10 to 30 % (midpoint derivative = secant + O(h^2 n''') ~ 1e-9)
    for p in range(10, 30):
        sec = OIV[p + 1.0] - OIV[float(p)]
        slope = 0.01 * float(sucrose.refractive_index_derivative((p + 0.5) / 100))
        assert abs(slope - sec) <= tol - 5e-6, (p, slope, sec)


def test_inverse_round_trip():
    n = np.linspace(sucrose.N_NODES[0], sucrose.N_NODES[-1], 50_001)
    w = sucrose.mass_fraction(n)
    assert np.abs(sucrose.refractive_index(w) - n).max() <= 1e-12
    w0 = np.linspace(0, 0.85, 10_001)
    # dn/dw >= 0.14, so an index error <= 1e-15 maps to a w error <= 1e-14
    assert np.abs(sucrose.mass_fraction(sucrose.refractive_index(w0)) - w0).max() <= 1e-12
    # exact at nodes and scalar in, 0-d array out
    np.testing.assert_allclose(sucrose.mass_fraction(sucrose.N_NODES), sucrose.W_NODES, atol=1e-14, rtol=0)
    assert sucrose.mass_fraction(1.36384).shape == ()
    assert abs(float(sucrose.mass_fraction(1.36384)) - 0.20) < 1e-14


@pytest.mark.parametrize(
    "func, bad",
    [
        (sucrose.refractive_index, -0.01),
        (sucrose.refractive_index, 0.86),
        (sucrose.refractive_index, np.nan),
        (sucrose.refractive_index_derivative, 0.9),
        (sucrose.mass_fraction, 1.33),
        (sucrose.mass_fraction, 1.51),
        (sucrose.density, 0.85),
        (sucrose.viscosity, 0.71),
        (sucrose.diffusion_coefficient_stokes_einstein, 0.851),
    ],
)
def test_out_of_range_raises(func, bad):
    with pytest.raises(InputError, match=r"must lie in \["):
        func(np.array([0.3 if func is not sucrose.mass_fraction else 1.4, bad]))


def test_round_off_outside_range_is_accepted():
    assert sucrose.refractive_index(-1e-13) == sucrose.N_NODES[0]
    assert sucrose.refractive_index(0.85 + 1e-13) == sucrose.N_NODES[-1]


def test_density_and_viscosity_at_crc_rows():
    np.testing.assert_array_equal(sucrose.density(sucrose.W_RHO), sucrose.RHO_NODES)
    np.testing.assert_allclose(sucrose.viscosity(sucrose.W_ETA), sucrose.ETA_NODES, rtol=1e-14)
    # spot values straight from REFERENCES.md 1a (g/cm3 and mPa s)
    assert float(sucrose.density(0.60)) == pytest.approx(1286.4, abs=1e-9)
    assert float(sucrose.viscosity(0.50)) == pytest.approx(15.431e-3, rel=1e-12)
    w = np.linspace(0, 0.70, 7001)
    assert np.all(np.diff(sucrose.density(w)) > 0)
    assert np.all(np.diff(sucrose.viscosity(w)) > 0)


def test_stokes_einstein_matches_references_table():
    # REFERENCES.md §2 table, 1e-10 m2/s, each value rounded to its last printed digit
    # plus the rounding of D0 itself (0.456e-5 cm2/s, 3 digits: relative 0.0005/0.456).
    # The 30 % entry (1.44) is misrounded in REFERENCES.md: 4.56 * 1.002 / 3.187 = 1.4337; it is
    # checked with one unit of its last digit instead of half a unit.
    table = {0: (4.56, 0.005), 10: (3.42, 0.005), 20: (2.35, 0.005), 30: (1.44, 0.010),
             40: (0.74, 0.005), 50: (0.30, 0.005), 60: (0.078, 0.0005), 70: (0.0095, 0.00005)}
    for pct, (ref, half_unit) in table.items():
        d = float(sucrose.diffusion_coefficient_stokes_einstein(pct / 100)) / 1e-10
        assert abs(d - ref) <= half_unit + ref * 0.0005 / 0.456, (pct, d, ref)


def test_stokes_einstein_extrapolation_is_c1_and_decreasing():
    f = sucrose.diffusion_coefficient_stokes_einstein
    w0, h = 0.70, 1e-7
    lnd = lambda w: np.log(f(w))  # noqa: E731
    left = (lnd(w0) - lnd(w0 - h)) / h
    right = (lnd(w0 + h) - lnd(w0)) / h
    # one-sided differences differ by ~h * |d2 ln D| (< 1e3 * 1e-7) if the slope is continuous
    assert abs(left - right) < 1e-3 * abs(left)
    assert right == pytest.approx(-sucrose.LNETA_END_SLOPE, rel=1e-5)
    w = np.linspace(0, 0.85, 8501)
    assert np.all(np.diff(f(w)) < 0)
