"""Properties of aqueous sucrose at 20 °C: refractive index, density, viscosity, diffusion.

The refractive index is the "ICUMSA table" of the issue (ICUMSA SPS-3, 1974, 20 °C, sodium D line,
589 nm, relative to air). The ICUMSA document itself is paywalled; the values used here are its
reproductions, assembled row by row in ``_N_TABLE`` from ``/work/shared/REFERENCES.md`` §1a:

* [OIV]  OIV-MA-AS2-02 Table II, 5 decimals, 10–30 % (a reprint of the ICUMSA table; the ATAGO
  manual states the Brix↔n_D values "have been officially determined by ICUMSA ... 1974"),
* [CRC]  CRC Handbook 102nd ed., "Concentrative properties of aqueous solutions", 4 decimals,
* [FIT]  numerical inversion of the polynomial fitted "to the ICUMSA table" (Wikipedia "Brix"),
  minus 3e-5: REFERENCES.md found the raw inversion high by +0.00003 at all five OIV check points.

Best source per row: OIV where given, else CRC, else FIT − 3e-5. The rows are 5 % apart; denser
CRC rows (1 % and 2 %) are *not* used for the index, because their 4-decimal rounding (±5e-5)
over a 1 % step would put ±7 % noise on dn/dw, which is what bends the rays.

Density and viscosity are the CRC rows (same source, rows 1561–1600 of
``amosonabike/CRC-Solution-Properties-``, ``src/CRC Solution Properties.txt``). The
diffusion coefficient is a Stokes–Einstein *estimate* (REFERENCES.md §2), not a measurement.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import PchipInterpolator

from ..errors import InputError
from .index_table import IndexTable

W_MIN = 0.0
W_MAX = 0.85
#: Absolute slack on the w range: round-off in callers (series sums, finite volumes) may put
#: w a few ulps outside [0, 0.85]; such values are clipped, anything further is an error.
W_TOL = 1e-9

# ------------------------------------------------------------------------------------------------
# n_D(20 °C, 589 nm) vs mass fraction w. One row per 5 %. (w, n, source)
_N_TABLE: tuple[tuple[float, float, str], ...] = (
    # 0 %: water, Abbe measurement 1.33299 (Gerke, soeeol/SPIV-PLIF fluidprop.m, REFERENCES.md 1a);
    # also FIT − 3e-5 = 1.33298 and CRC header 1.3330: the three agree.
    (0.00, 1.33299, "water, Abbe (Gerke) = ICUMSA 0 %"),
    (0.05, 1.3403, "CRC"),  # REFERENCES.md 1a [CRC]
    (0.10, 1.34782, "OIV"),  # REFERENCES.md 1a [OIV], also etalab annexe IV
    (0.15, 1.35568, "OIV"),
    (0.20, 1.36384, "OIV"),
    (0.25, 1.37233, "OIV"),
    (0.30, 1.38115, "OIV"),
    (0.35, 1.39033, "FIT-3e-5"),  # raw inversion 1.390359 (REFERENCES.md 1a, re-derived here)
    (0.40, 1.3999, "CRC"),
    (0.45, 1.40979, "FIT-3e-5"),  # raw 1.409820
    (0.50, 1.4201, "CRC"),
    (0.55, 1.43082, "FIT-3e-5"),  # raw 1.430848
    (0.60, 1.4419, "CRC"),
    (0.65, 1.45350, "FIT-3e-5"),  # raw 1.453531
    # 70 % and 80 %: CRC sits 8e-5 and 1.5e-4 below FIT − 3e-5 (1.46548, 1.49075). Which one is
    # nearer ICUMSA cannot be decided from the sources at hand; the brief's rule (CRC over FIT) wins.
    (0.70, 1.4654, "CRC"),
    (0.75, 1.47790, "FIT-3e-5"),  # raw 1.477929
    (0.80, 1.4906, "CRC"),
    (0.85, 1.50402, "FIT-3e-5"),  # raw 1.504049
)
W_NODES = np.array([r[0] for r in _N_TABLE])
N_NODES = np.array([r[1] for r in _N_TABLE])
N_SOURCES = tuple(r[2] for r in _N_TABLE)

#: The [FIT] polynomial of REFERENCES.md 1a: °Brix (= 100 w) as a function of n_D.
FIT_COEFFS = (11758.74, -88885.21, 270177.93, -413145.80, 318417.95, -99127.4536)
FIT_OFFSET = 3e-5  # REFERENCES.md 1a: the raw inversion is high by +0.00003 vs [OIV]


def brix_fit(n: ArrayLike) -> np.ndarray:
    """°Brix from the [FIT] polynomial of REFERENCES.md 1a (an independent check, not the model)."""
    return np.polyval(FIT_COEFFS, np.asarray(n, dtype=float))


# ------------------------------------------------------------------------------------------------
# CRC rows, 20 °C: (mass %, density g/cm3, viscosity mPa s or None). REFERENCES.md 1a [CRC];
# rows 1561–1600 of amosonabike/CRC-Solution-Properties- "src/CRC Solution Properties.txt".
# 0 %: water 0.9982 g/cm3 (REFERENCES.md 1a, Flanagan/CRC) and 1.002 mPa s (CRC header note).
_CRC_ROWS: tuple[tuple[float, float, float | None], ...] = (
    (0.0, 0.9982, 1.002), (0.5, 1.0002, 1.015), (1, 1.0021, 1.028), (2, 1.0060, 1.055),
    (3, 1.0099, 1.084), (4, 1.0139, 1.114), (5, 1.0178, 1.146), (6, 1.0218, 1.179),
    (7, 1.0259, 1.215), (8, 1.0299, 1.254), (9, 1.0340, 1.294), (10, 1.0381, 1.336),
    (11, 1.0423, 1.381), (12, 1.0465, 1.429), (13, 1.0507, 1.480), (14, 1.0549, 1.534),
    (15, 1.0592, 1.592), (16, 1.0635, 1.653), (17, 1.0678, 1.719), (18, 1.0722, 1.790),
    (19, 1.0766, 1.865), (20, 1.0810, 1.945), (22, 1.0899, 2.124), (24, 1.0990, 2.331),
    (26, 1.1082, 2.573), (28, 1.1175, 2.855), (30, 1.1270, 3.187),
    # 32 %: the file gives 3.762 mPa s. Its log-slope from 30 % (8.3 per unit w) is twice that to
    # 34 % (3.7) while all neighbours lie at 5.5–7; interpolating ln(eta) gives ~3.59: a transcription
    # error (7 for 5?). Excluded from the viscosity table; the density of that row is kept.
    (32, 1.1366, None),
    (34, 1.1464, 4.052), (36, 1.1562, 4.621), (38, 1.1663, 5.315), (40, 1.1765, 6.162),
    (42, 1.1868, 7.234), (44, 1.1972, 8.596), (46, 1.2079, 10.301), (48, 1.2186, 12.515),
    (50, 1.2295, 15.431), (60, 1.2864, 58.487), (70, 1.3472, 481.561),
    (80, 1.4117, None), (84, 1.4383, None),
)
W_RHO = np.array([r[0] for r in _CRC_ROWS]) / 100.0
RHO_NODES = np.array([r[1] for r in _CRC_ROWS]) * 1000.0  # g/cm3 -> kg/m3
W_ETA = np.array([r[0] for r in _CRC_ROWS if r[2] is not None]) / 100.0
ETA_NODES = np.array([r[2] for r in _CRC_ROWS if r[2] is not None]) * 1e-3  # mPa s -> Pa s
ETA_WATER = 1.002e-3  # Pa s, 20 °C (CRC header note)

#: D of sucrose at infinite dilution, 20 °C: REFERENCES.md §2, derived from CRC's 25 °C value by
#: Stokes–Einstein, 0.5226e-5 cm2/s × (293.15/298.15) × (0.890/1.002) = 0.456e-5 cm2/s.
D0_20C = 4.56e-10  # m2/s

#: The built-in index table: the default of ``medium.index_table`` (pipeline.physics.index_table).
TABLE = IndexTable(W_NODES, N_NODES, source="ICUMSA SPS-3 (1974) sucrose, via OIV / CRC / fit (REFERENCES.md 1a)",
                   temperature_C=20.0, wavelength_nm=589.0, what="sucrose mass fraction",
                   range_name="ICUMSA table range", key="sucrose._N_TABLE", builtin=True)
_N_PCHIP = TABLE.pchip
_DN_PCHIP = TABLE.dpchip
_RHO_PCHIP = PchipInterpolator(W_RHO, RHO_NODES, extrapolate=False)
_LNETA_PCHIP = PchipInterpolator(W_ETA, np.log(ETA_NODES), extrapolate=False)
#: Log-slope used above the last viscosity row: the PCHIP end slope of ln(eta) at 0.70, so that
#: ln(eta) and D(w) stay continuous with a continuous derivative at 0.70.
LNETA_END_SLOPE = float(_LNETA_PCHIP.derivative()(W_ETA[-1]))


def _check_range(x: ArrayLike, lo: float, hi: float, name: str, what: str, tol: float) -> np.ndarray:
    """``x`` as a float array, clipped to [lo, hi] if within ``tol``; InputError otherwise."""
    a = np.asarray(x, dtype=float)
    if a.size and (not np.all(np.isfinite(a)) or a.min() < lo - tol or a.max() > hi + tol):
        bad = a[~np.isfinite(a) | (a < lo - tol) | (a > hi + tol)].ravel()[0]
        raise InputError(f"{name}: {what} must lie in [{lo:g}, {hi:g}], got {bad:.9g}.")
    return np.clip(a, lo, hi)


def refractive_index(w: ArrayLike) -> np.ndarray:
    """Refractive index n_D(20 °C, 589 nm, relative to air) of aqueous sucrose.

    Parameters
    ----------
    w : array_like
        Sucrose mass fraction, 0 ≤ w ≤ 0.85 (w = °Brix / 100).

    Returns
    -------
    numpy.ndarray
        n, same shape as ``w``: monotone PCHIP interpolation of the 5 %-spaced table ``_N_TABLE``
        (ICUMSA values via OIV / CRC / fit, see the module docstring). Exact at the table rows.

    Raises
    ------
    InputError
        If any ``w`` is outside [0, 0.85] (by more than ``W_TOL``) or not finite.
    """
    return TABLE.refractive_index(w)


def refractive_index_into(w: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`refractive_index` of a 1-D float array, written into ``out`` by one Numba call.

    The same PCHIP, range check and clipping, equal to :func:`refractive_index` to the last bit;
    no temporaries (the forward model evaluates ~257 heights per likelihood evaluation).

    Parameters
    ----------
    w : ndarray of float64, shape (n,)
        Sucrose mass fraction, C-contiguous.
    out : ndarray of float64, shape (n,)
        Receives n(w).

    Returns
    -------
    numpy.ndarray
        ``out``.

    Raises
    ------
    InputError
        As :func:`refractive_index`.
    """
    return TABLE.refractive_index_into(w, out)


def refractive_index_derivative(w: ArrayLike) -> np.ndarray:
    """dn/dw of :func:`refractive_index` (the same PCHIP, differentiated; per unit mass fraction).

    Parameters
    ----------
    w : array_like
        Sucrose mass fraction in [0, 0.85].

    Returns
    -------
    numpy.ndarray
        dn/dw, continuous in w (PCHIP is C1). Multiply by 0.01 for "per wt %".
    """
    return TABLE.derivative(w)


def mass_fraction(n: ArrayLike) -> np.ndarray:
    """Inverse of :func:`refractive_index`: the mass fraction w with refractive_index(w) == n.

    Safeguarded Newton iteration on the PCHIP piece that brackets each n (vectorised): starts
    from linear interpolation of the swapped table, keeps the bracket, falls back to bisection
    when a Newton step leaves it. Converges to ``refractive_index(w) - n`` ≲ 1e-15.

    Parameters
    ----------
    n : array_like
        Refractive index in [n(0), n(0.85)] = [1.33299, 1.50402].

    Returns
    -------
    numpy.ndarray
        w, same shape as ``n``.

    Raises
    ------
    InputError
        If any ``n`` is outside the table's range or not finite.
    """
    lo, hi = float(N_NODES[0]), float(N_NODES[-1])
    y = _check_range(n, lo, hi, "n", "refractive index (range of the ICUMSA table, 0..85 %)", 1e-12)
    flat = y.ravel()
    k = np.clip(np.searchsorted(N_NODES, flat, side="right") - 1, 0, len(N_NODES) - 2)
    a, b = W_NODES[k].copy(), W_NODES[k + 1].copy()
    x = np.interp(flat, N_NODES, W_NODES)
    for _ in range(60):
        f = _N_PCHIP(x) - flat
        done = np.abs(f) <= 4e-16
        if np.all(done):
            break
        # keep the bracket [a, b] with f(a) <= 0 <= f(b) (n increases with w)
        a = np.where(f < 0, x, a)
        b = np.where(f > 0, x, b)
        d = _DN_PCHIP(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = x - f / d
        outside = ~np.isfinite(xn) | (xn <= a) | (xn >= b)
        xn = np.where(outside, 0.5 * (a + b), xn)
        x = np.where(done, x, xn)
    return x.reshape(y.shape)


def density(w: ArrayLike) -> np.ndarray:
    """Density of aqueous sucrose at 20 °C, kg/m³ (CRC rows, PCHIP in w).

    Parameters
    ----------
    w : array_like
        Sucrose mass fraction in [0, 0.84] (the CRC range).

    Returns
    -------
    numpy.ndarray
        ρ in kg/m³, same shape as ``w``.
    """
    a = _check_range(w, 0.0, float(W_RHO[-1]), "w", "sucrose mass fraction (CRC density range)", W_TOL)
    return _RHO_PCHIP(a)


def viscosity(w: ArrayLike) -> np.ndarray:
    """Dynamic viscosity of aqueous sucrose at 20 °C, Pa·s (CRC rows, PCHIP of ln η in w).

    Parameters
    ----------
    w : array_like
        Sucrose mass fraction in [0, 0.70] (the CRC viscosity range).

    Returns
    -------
    numpy.ndarray
        η in Pa·s, same shape as ``w``. Interpolating ln η keeps the interpolant positive and close
        to the nearly exponential rise (η grows ~480-fold from water to 70 %).
    """
    a = _check_range(w, 0.0, float(W_ETA[-1]), "w", "sucrose mass fraction (CRC viscosity range)", W_TOL)
    return np.exp(_LNETA_PCHIP(a))


def diffusion_coefficient_stokes_einstein(w: ArrayLike) -> np.ndarray:
    """Mutual diffusion coefficient of sucrose in water at 20 °C, m²/s — DERIVED, NOT MEASURED.

    D(w) = D0 · η_water / η(w), with D0 = 4.56e-10 m²/s (REFERENCES.md §2: CRC's 25 °C
    infinite-dilution value scaled to 20 °C by Stokes–Einstein) and η(w) from :func:`viscosity`.
    This ignores the thermodynamic factor, so at low to moderate w it probably underestimates the
    mutual D (REFERENCES.md §2, unverified); no measured D(w) table at 20 °C was found.

    Above w = 0.70 (the last CRC viscosity row) ln η is extrapolated linearly with the last
    log-slope, taken as the PCHIP end slope of ln η at 0.70 (``LNETA_END_SLOPE`` ≈ 25 per unit w),
    which keeps D and dD/dw continuous. Real solutions above ~67 % are supersaturated at 20 °C and
    their viscosity rises faster still, so D there is likely overestimated.

    Parameters
    ----------
    w : array_like
        Sucrose mass fraction in [0, 0.85].

    Returns
    -------
    numpy.ndarray
        D in m²/s, same shape as ``w``.
    """
    a = _check_range(w, W_MIN, W_MAX, "w", "sucrose mass fraction (ICUMSA table range)", W_TOL)
    w_end = float(W_ETA[-1])
    ln_eta = np.where(
        a <= w_end,
        _LNETA_PCHIP(np.minimum(a, w_end)),
        np.log(ETA_NODES[-1]) + LNETA_END_SLOPE * (a - w_end),
    )
    return D0_20C * ETA_WATER / np.exp(ln_eta)
