"""Constants and packed row layouts of the stratified solver, shared by its kernels and its Python API.

The Numba kernels keep a trace in plain 2-D float tables (panels, legs, pieces, events): one row
each, the columns named by the ``P_*``, ``L_*``, ``Q_*`` and ``E_*`` indices below; the Python
API turns the event and piece rows into the structured ``EVENT_DTYPE`` / ``PIECE_DTYPE`` arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...physics import medium as md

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

#: Gauss-Legendre rules are tabulated up to _MAXN nodes (:mod:`.quadrature`).
_MAXN = 24

# --------------------------------------------------------------------------- packed layouts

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

#: what ``from .layout import *`` gives the package: the constants above (not the kind aliases)
__all__ = [name for name in list(globals()) if name[:1].isupper()]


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
